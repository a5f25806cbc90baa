"""ONNX files exported on first use and kept under the user's cache directory.

    $XDG_CACHE_HOME/riav_ros/onnx/   (default ~/.cache/riav_ros/onnx/)
      <variant>-<weights sha256[:16]>-T<iters>-<W>x<H>-N<views>-opset<K>-v<project version>.onnx

The name holds everything the graph is fixed to, so a file is valid for exactly the runs that ask for its name
and is never rewritten once there. It is written atomically (see export_onnx), so concurrent users at worst both
export it, and a reader never sees a partial file.
"""
from __future__ import annotations

import logging
import os
import re
import time
from pathlib import Path

from ..model import RIAVMVS
from .onnx_file import ExportSpec, export_onnx, project_version

log = logging.getLogger(__name__)


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "riav_ros" / "onnx"


def cache_file_name(variant: str, weights_hash: str, spec: ExportSpec) -> str:
    version = re.sub(r"[^A-Za-z0-9.+-]", "_", project_version())
    return (f"{variant}-{weights_hash[:16]}-T{spec.iters}-{spec.width}x{spec.height}-N{spec.views}"
            f"-opset{spec.opset}-v{version}.onnx")


def cached_export(model: RIAVMVS, spec: ExportSpec, weights_hash: str, cache_dir: str | Path | None = None,
                  checkpoint_sha256: str = "") -> Path:
    """The cached ONNX file for (weights, spec), exported now if it is not there yet."""
    path = Path(cache_dir or default_cache_dir()) / cache_file_name(model.variant, weights_hash, spec)
    if not path.exists():
        started = time.monotonic()
        export_onnx(model, path, spec, checkpoint_sha256=checkpoint_sha256, weights_hash=weights_hash)
        log.info("exported %s in %.1f s", path, time.monotonic() - started)
    return path
