"""ONNX files exported on first use and kept, verified and bounded, under the user's cache directory.

    $XDG_CACHE_HOME/riav_ros/onnx/   (default ~/.cache/riav_ros/onnx/)
      <variant>-<model key[:16]>-T<iters>-<W>x<H>-N<views>-opset<K>.onnx   the graph (fp32)
      <same stem>-int8-<calibration[:8]>.onnx                           its int8 copy (riav_core.export.quantize)
      <same stem>.json                                               its record: key fields, sha256, last use
      <same stem>.trt/                                               TensorRT engines built from this graph

The model key is a sha256 over everything the graph depends on but the spec: the source of the riav_core
modules the exported graph is built from (found by following their imports), the torch and onnx versions, the
weights and the variant; the name adds the spec. An int8 graph's key adds its precision, the identity of its
calibration set and of the quantiser (riav_core.export.quantize's source, the onnxruntime version). A changed
model source, exporter, weight, calibration set or quantiser therefore never reuses an old file.

On every load the record must name the expected key fields and the file's own sha256 (streamed) must match it;
a file without a record, with another record or with other bytes is deleted (it carries this cache's name in
this cache's directory, so this cache wrote it) and exported again. A symbolic link in place of an entry is
neither used nor deleted: CacheError says which path to remove. Every file is written to a temporary name in
the same directory and renamed into place, so a reader never sees a partial file and a kill leaves no half
entry. The cache keeps at most CacheLimits.max_entries entries and max_bytes bytes (graphs plus engines); the
least recently used go first, never the one just stored. Files whose names this cache does not write are
never touched.
"""
from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import json
import logging
import os
import re
import shutil
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import torch

from riav_core.atomic_file import write_bytes_atomically
from riav_core.model.riavmvs import RIAVMVS
from riav_core.text import clip_repr
from riav_core.export.onnx_file import ExportSpec, export_onnx, file_sha256
from riav_core.export.quantize import CalibrationSet, quantize_graph, quantizer_sha256

log = logging.getLogger(__name__)

#: Version of the record layout; a record of another format is treated as foreign to this cache.
RECORD_FORMAT = 1
#: The modules whose code the exported graph is traced from; their riav_core imports are followed from here.
GRAPH_ROOT_MODULES = ("riav_core.export.graph", "riav_core.export.onnx_file")
_ENTRY_NAME = re.compile(r"^[a-z0-9_]+-[0-9a-f]{16}-T\d+-\d+x\d+-N\d+-opset\d+(-int8-[0-9a-f]{8})?$")
_MAX_RECORD_BYTES = 64 * 1024


class CacheError(RuntimeError):
    """A cache entry that cannot be used or replaced safely (the message names the path)."""


@dataclass(frozen=True)
class CacheLimits:
    """How much the ONNX cache may hold; the least recently used entries go first."""

    max_entries: int = 8
    max_bytes: int = 2 * 1024 ** 3

    def validate(self) -> None:
        if self.max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {self.max_entries}")
        if self.max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1, got {self.max_bytes}")


@dataclass(frozen=True)
class CacheEntry:
    """The paths of one cached graph, its record and its TensorRT engine directory."""

    onnx: Path
    record: Path
    engines: Path
    fields: dict[str, Any]

    @property
    def key(self) -> str:
        return self.fields["key"]


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "riav_ros" / "onnx"


# -------------------------------------------------------------------------------------------- identity

def _riav_core_imports(path: Path, module: str) -> set[str]:
    """The riav_core modules `module` (source at `path`) imports, relative or absolute."""
    package = module.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_bytes(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            names = [base] + [f"{base}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        found.update(name for name in names if name.split(".")[0] == "riav_core" and _is_module(name))
    return found


def _is_module(name: str) -> bool:
    """Whether `name` is an importable module (not a class or function imported from one)."""
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # a parent that is a module, not a package
        return False


def graph_source_files(roots: Iterable[str] = GRAPH_ROOT_MODULES) -> list[Path]:
    """The .py files of the riav_core modules the exported graph is built from (the roots and their imports)."""
    todo, seen, files = list(roots), set(), {}
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        spec = importlib.util.find_spec(name) if _is_module(name) else None
        if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
            continue
        path = Path(spec.origin)
        files[name] = path
        todo.extend(_riav_core_imports(path, name if path.name != "__init__.py" else f"{name}.__init__"))
    return [files[name] for name in sorted(files)]


def sources_sha256(files: Iterable[Path]) -> str:
    """sha256 over the names and bytes of source files (independent of their order and install location)."""
    digest = hashlib.sha256()
    labelled = sorted((f"{path.parent.name}/{path.name}", path) for path in map(Path, files))
    for label, path in labelled:  # the label (package/file), not the install location, enters the hash
        data = path.read_bytes()
        digest.update(f"{label}:{len(data)}:".encode())
        digest.update(data)
    return digest.hexdigest()


@functools.lru_cache(maxsize=1)
def model_code_sha256() -> str:
    """The code identity of the exported graph in this process (computed once)."""
    return sources_sha256(graph_source_files())


def _onnx_version() -> str:
    import onnx

    return onnx.__version__


def entry_fields(variant: str, weights_hash: str, spec: ExportSpec) -> dict[str, Any]:
    """Everything a cached graph depends on, plus `model_key` (the sha256 of the code, versions, weights and
    variant: shared by every spec of one model) and `key` (the sha256 of all of it)."""
    fields: dict[str, Any] = {
        "format": RECORD_FORMAT, "code_sha256": model_code_sha256(), "torch": torch.__version__,
        "onnx": _onnx_version(), "weights_sha256": weights_hash, "variant": variant}
    fields["model_key"] = _json_sha256(fields)
    fields.update(iters=spec.iters, width=spec.width, height=spec.height, views=spec.views, opset=spec.opset)
    if spec.precision != "fp32":  # fp32 records keep the fields (and names) they have always had
        fields.update(precision=spec.precision, calibration=(spec.calibration or CalibrationSet()).identity(),
                      quantizer=quantizer_sha256())
    fields["key"] = _json_sha256(fields)
    return fields


def _json_sha256(values: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()


def entry_stem(fields: dict[str, Any]) -> str:
    """The file name (without extension): the model key's start and the spec, readable in a listing."""
    stem = (f"{fields['variant']}-{fields['model_key'][:16]}-T{fields['iters']}-{fields['width']}x"
            f"{fields['height']}-N{fields['views']}-opset{fields['opset']}")
    if "precision" in fields:
        stem += f"-{fields['precision']}-{fields['calibration'][:8]}"
    return stem


# -------------------------------------------------------------------------------------------- the files

def _kind(path: Path) -> str:
    """'missing', 'link', 'file', 'dir' or 'other', without following a link."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return "missing"
    if stat.S_ISLNK(mode):
        return "link"
    return "file" if stat.S_ISREG(mode) else "dir" if stat.S_ISDIR(mode) else "other"


def _tree_bytes(path: Path) -> int:
    total = 0
    for root, _, names in os.walk(path):  # os.walk does not descend into linked directories
        for name in names:
            try:
                info = os.lstat(os.path.join(root, name))
            except FileNotFoundError:
                continue
            total += info.st_size if stat.S_ISREG(info.st_mode) else 0
    return total


class OnnxCache:
    """The verified, bounded cache of exported graphs in one directory."""

    def __init__(self, directory: str | Path | None = None, limits: CacheLimits = CacheLimits()) -> None:
        limits.validate()
        self.directory = Path(directory) if directory is not None else default_cache_dir()
        self.limits = limits

    def entry(self, variant: str, weights_hash: str, spec: ExportSpec) -> CacheEntry:
        fields = entry_fields(variant, weights_hash, spec)
        stem = entry_stem(fields)
        return CacheEntry(self.directory / f"{stem}.onnx", self.directory / f"{stem}.json",
                          self.directory / f"{stem}.trt", fields)

    def get(self, model: RIAVMVS, spec: ExportSpec, weights_hash: str, checkpoint_sha256: str = "",
            exporter: Callable[..., Any] | None = None) -> CacheEntry:
        """The verified entry for (model, spec), exported now when missing or not valid.

        exporter: called like export_onnx (default); riav_core.export.child_export.export_in_child exports in
        a child process. Without one, an int8 spec whose fp32 graph is cached is quantised from that graph.
        """
        entry = self.entry(model.variant, weights_hash, spec)
        if self.lookup(entry):
            return entry
        started = time.monotonic()
        source = self.entry(model.variant, weights_hash, spec.float_spec) if spec.precision != "fp32" else None
        if source is not None and exporter is None and self.lookup(source):  # quantise the cached fp32 graph
            quantize_graph(source.onnx, entry.onnx, spec.calibration or CalibrationSet())
        else:
            (exporter or export_onnx)(model, entry.onnx, spec, checkpoint_sha256=checkpoint_sha256,
                                      weights_hash=weights_hash)
        self.record(entry)
        log.info("exported %s in %.1f s", entry.onnx, time.monotonic() - started)
        self.evict(keep=entry)
        return entry

    def lookup(self, entry: CacheEntry) -> bool:
        """True when the entry is there and verified (its last use is then updated); a bad one is deleted."""
        self._refuse_links(entry)
        if _kind(entry.onnx) == "missing" and _kind(entry.record) == "missing":
            return False
        problem = self._problem(entry)
        if problem is None:
            self.record(entry, touch_only=True)
            return True
        log.warning("ONNX cache entry %s discarded (%s); exporting it again", entry.onnx.name, problem)
        self.discard(entry)
        return False

    def record(self, entry: CacheEntry, *, touch_only: bool = False) -> None:
        """Write the record of the graph at entry.onnx (its key fields, size and sha256) with the use time now.

        touch_only: keep the size and hash of the existing record (a verified hit) and only update the use time.
        """
        self._refuse_links(entry)
        if touch_only:
            values = self._read_record(entry.record)
        else:
            values = dict(entry.fields, onnx_sha256=file_sha256(entry.onnx), onnx_bytes=entry.onnx.stat().st_size,
                          created=time.time())
        values["last_used"] = time.time()
        write_bytes_atomically(entry.record, json.dumps(values, sort_keys=True, indent=1).encode())

    def discard(self, entry: CacheEntry) -> None:
        """Delete an entry's graph, record and engines (links excepted: they are never followed or deleted)."""
        for path in (entry.onnx, entry.record):
            if _kind(path) == "file":
                path.unlink(missing_ok=True)
        if _kind(entry.engines) == "dir":
            shutil.rmtree(entry.engines, ignore_errors=True)

    def evict(self, keep: CacheEntry | None = None) -> list[str]:
        """Delete least recently used entries until both limits hold; returns the stems deleted."""
        entries = self._entries()
        total = sum(size for _, size, _ in entries)
        count = len(entries)
        gone: list[str] = []
        for stem, size, _ in sorted(entries, key=lambda item: item[2]):
            if count <= self.limits.max_entries and total <= self.limits.max_bytes:
                break
            if keep is not None and stem == keep.onnx.stem:
                continue
            d = self.directory
            self.discard(CacheEntry(d / f"{stem}.onnx", d / f"{stem}.json", d / f"{stem}.trt", {}))
            count, total = count - 1, total - size
            gone.append(stem)
        if gone:
            log.info("ONNX cache over its limits (%d entries, %d bytes): removed %s", self.limits.max_entries,
                     self.limits.max_bytes, ", ".join(gone))
        return gone

    # -- helpers ---------------------------------------------------------------------------------------------

    @staticmethod
    def _refuse_links(entry: CacheEntry) -> None:
        for path in (entry.onnx, entry.record, entry.engines):
            if _kind(path) == "link":
                raise CacheError(f"{path} is a symbolic link; the ONNX cache neither uses nor replaces links: "
                                 "remove it")

    @staticmethod
    def _read_record(path: Path) -> dict[str, Any]:
        with open(path, "rb") as f:
            data = f.read(_MAX_RECORD_BYTES + 1)
        if len(data) > _MAX_RECORD_BYTES:
            raise ValueError(f"record larger than {_MAX_RECORD_BYTES} bytes")
        values = json.loads(data)
        if not isinstance(values, dict):
            raise ValueError("record is not a JSON object")
        return values

    def _problem(self, entry: CacheEntry) -> str | None:
        """Why the entry cannot be used, or None when it is valid."""
        if _kind(entry.onnx) != "file":
            return "graph missing"
        if _kind(entry.record) != "file":
            return "record missing"
        try:
            values = self._read_record(entry.record)
        except (OSError, ValueError) as err:
            return f"record unreadable: {clip_repr(str(err))}"
        different = sorted(k for k, v in entry.fields.items() if values.get(k) != v)
        if different:
            return f"record is for another {', '.join(different)}"
        if values.get("onnx_bytes") != entry.onnx.stat().st_size:
            return "graph size differs from its record"
        if values.get("onnx_sha256") != file_sha256(entry.onnx):
            return "graph sha256 differs from its record"
        return None

    def _entries(self) -> list[tuple[str, int, float]]:
        """(stem, bytes, last use) of every entry in the directory, links and foreign names excepted."""
        stems: set[str] = set()
        try:
            names = os.listdir(self.directory)
        except FileNotFoundError:
            return []
        for name in names:
            stem, ext = os.path.splitext(name)
            if ext in (".onnx", ".json", ".trt") and _ENTRY_NAME.match(stem):
                stems.add(stem)
        out = []
        for stem in stems:
            onnx_path, record, engines = (self.directory / f"{stem}{ext}" for ext in (".onnx", ".json", ".trt"))
            if "link" in (_kind(onnx_path), _kind(record), _kind(engines)):
                continue
            size = onnx_path.stat().st_size if _kind(onnx_path) == "file" else 0
            if _kind(engines) == "dir":
                size += _tree_bytes(engines)
            try:
                last_used = float(self._read_record(record).get("last_used", 0.0))
            except (OSError, ValueError, TypeError):
                last_used = 0.0  # no readable record: the first to go
            out.append((stem, size, last_used))
        return out


def cached_export(model: RIAVMVS, spec: ExportSpec, weights_hash: str, cache_dir: str | Path | None = None,
                  checkpoint_sha256: str = "") -> Path:
    """The verified cached ONNX file for (weights, spec) in `cache_dir`, exported now if needed."""
    return OnnxCache(cache_dir).get(model, spec, weights_hash, checkpoint_sha256).onnx
