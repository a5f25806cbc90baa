"""Scoring replayed depth against a ground-truth depth topic: stamp matching, files, previews.

Why a module of its own: replay only hands over messages (input images, ground truth, predicted depth);
this module pairs a prediction with the ground truth whose stamp equals the prediction's reference stamp
(within ``tolerance_s``), whichever of the two arrives first, and keeps the bookkeeping bounded. The metric
math is riav_core.evaluation.metrics (nearest-neighbour resize of the prediction to the ground truth's
size, valid ground truth in [min_depth, max_depth], overall = mean of per-frame metrics), never redone here.

Ground truth encodings: ``32FC1`` in metres (NaN/0 invalid) and ``16UC1`` in millimetres (0 invalid), as raw
Images or as ``compressedDepth`` PNG CompressedImages (riav_ros.messages.image_codec).

Files, next to the output bag ``OUT`` (``<stem>`` = OUT without ``.mcap``; ``evaluation_paths``)::

    <stem>_metrics.json    config, counts, overall metrics, one entry per prediction
    <stem>_metrics.csv     one row per prediction (status, stamp, metrics), then an 'overall' row
    <stem>_previews/       reference | gt | prediction | |error| PNGs of the first, middle and last scored frame

They follow the output rules of riav_ros.bag.output_safety: an existing file (or symlink) is refused unless
``overwrite``, and every file is written to a temporary file and renamed into place, never through a link.
"""
from __future__ import annotations

import csv
import io
import json
import math
import re
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
from sensor_msgs.msg import Image

from riav_core.evaluation.metrics import METRIC_NAMES, MetricsAccumulator, MetricsConfig
from riav_core.evaluation.preview import render_preview
from riav_core.text import clip_repr
from riav_ros.bag.output_safety import prepare_output_dir, write_atomically
from riav_ros.messages.conversions import ConversionError, image_to_numpy
from riav_ros.messages.image_codec import any_image_to_rgb8, compressed_depth_to_metres, is_compressed

__all__ = ["GT_ENCODINGS", "GT_TOLERANCE_S", "FrameScore", "EvaluationResult", "DepthEvaluator", "GroundTruthIntake",
           "ground_truth_metres", "stamp_ns", "output_stem", "evaluation_paths", "EvaluationPaths", "write_results"]

GT_ENCODINGS = ("32FC1", "16UC1")
# Unmatched messages kept (oldest evicted first): ground truth comes for every frame but predictions only for
# keyframes, so these bound memory; 64 frames are 2-4 s of lag between a prediction and its ground truth.
_GT_BUFFER = 64
_IMAGE_BUFFER = 16  # the reference image is needed only until its prediction, which follows it closely
_PREVIEW_NAME = re.compile(r"[0-2]_(first|middle|last)_\d+\.\d{9}\.png")  # what _write_previews names


def ground_truth_metres(msg: Image | Any) -> np.ndarray:
    """32FC1 metres or 16UC1 millimetres (raw, or compressedDepth PNG) -> float32 metres, invalid pixels NaN."""
    if is_compressed(msg):
        return compressed_depth_to_metres(msg)
    if msg.encoding not in GT_ENCODINGS:
        raise ConversionError("gt_encoding",
                              f"ground truth must be 32FC1 (m) or 16UC1 (mm), not {clip_repr(msg.encoding)}")
    raw = image_to_numpy(msg)
    depth = raw.astype(np.float32) * np.float32(0.001) if msg.encoding == "16UC1" else raw.astype(np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(np.nan))


def output_stem(output: str | Path) -> Path:
    """``out/run.mcap`` or the bag directory ``out/run`` -> ``out/run`` (prefix of the metrics files)."""
    output = Path(output)
    return output.with_suffix("") if output.suffix == ".mcap" else output


@dataclass(frozen=True)
class EvaluationPaths:
    metrics_json: Path
    metrics_csv: Path
    previews: Path  # a directory


def evaluation_paths(output: str | Path) -> EvaluationPaths:
    """Where the evaluation of the output bag ``output`` goes (see the module docstring)."""
    stem = output_stem(output)
    return EvaluationPaths(stem.parent / f"{stem.name}_metrics.json", stem.parent / f"{stem.name}_metrics.csv",
                           stem.parent / f"{stem.name}_previews")


def stamp_ns(msg: Any) -> int:
    """The header stamp of a message (or of anything with a ``header``) in nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


#: Largest stamp difference (s) between an image or prediction and the ground-truth map paired with it: the
#: ground truth of a recording is stamped with its image, so anything more is another frame.
GT_TOLERANCE_S = 1e-3


class GroundTruthIntake:
    """A ground-truth depth topic as it arrives, for whatever pairs it with frames by stamp.

    Each message is decoded to metres (counted in ``messages``; one that cannot be decoded is counted in
    ``errors`` and dropped). A map nothing has claimed yet is held by its stamp until ``claim`` takes it;
    beyond ``limit`` held maps the oldest is evicted. Why one class: riav-replay's scoring and riav-finetune's
    supervision read the topic alike, with the same tolerance on both sides of the match.
    """

    def __init__(self, tolerance_s: float, limit: int = _GT_BUFFER) -> None:
        self.tolerance_ns = int(round(tolerance_s * 1e9))
        self.limit = limit
        self.messages = 0
        self.errors = 0
        self._held: OrderedDict[int, Any] = OrderedDict()

    def read(self, msg: Image | Any) -> tuple[int, np.ndarray] | None:
        """(stamp in ns, ground_truth_metres) of one message; None when it cannot be decoded."""
        self.messages += 1
        try:
            depth = ground_truth_metres(msg)
        except ConversionError:
            self.errors += 1
            return None
        return stamp_ns(msg), depth

    def nearest(self, stamps: Mapping[int, Any], stamp: int) -> int | None:
        """The key of ``stamps`` that a map stamped ``stamp`` belongs to (nearest within the tolerance)."""
        return _nearest(stamps, stamp, self.tolerance_ns)

    def hold(self, stamp: int, depth: Any) -> None:
        _put(self._held, stamp, depth, self.limit)

    def claim(self, stamp: int) -> Any | None:
        """The held map nearest to ``stamp`` within the tolerance, no longer held; None if there is none."""
        match = self.nearest(self._held, stamp)
        return None if match is None else self._held.pop(match)


@dataclass
class FrameScore:
    """One prediction: ``status`` is 'scored', 'few_valid_pixels' (at most min_valid_pixels) or 'no_ground_truth'."""

    stamp_ns: int
    status: str
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def stamp(self) -> str:
        return f"{self.stamp_ns // 1_000_000_000}.{self.stamp_ns % 1_000_000_000:09d}"


@dataclass
class EvaluationResult:
    """Everything the metrics files hold; ``overall`` is the per-frame mean over scored frames."""

    config: MetricsConfig
    frames: list[FrameScore]
    overall: dict[str, float]
    ground_truth_messages: int
    ground_truth_errors: int
    previews: list[Path] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(1 for f in self.frames if f.status == status)

    @property
    def scored(self) -> int:
        return self.count("scored")

    def to_json(self) -> dict[str, Any]:
        return {"config": asdict(self.config), "predictions": len(self.frames), "scored": self.scored,
                "few_valid_pixels": self.count("few_valid_pixels"),
                "no_ground_truth": self.count("no_ground_truth"),
                "ground_truth_messages": self.ground_truth_messages,
                "ground_truth_errors": self.ground_truth_errors,
                "overall": {k: _json_float(v) for k, v in self.overall.items()},
                "per_prediction": [{"stamp": f.stamp, "status": f.status,
                                    **{k: _json_float(v) for k, v in f.metrics.items()}} for f in self.frames],
                "previews": [p.name for p in self.previews]}


def _json_float(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


@dataclass
class _Preview:
    stamp_ns: int
    rgb: np.ndarray  # (H, W, 3) uint8, the reference image
    gt: np.ndarray
    pred: np.ndarray


class DepthEvaluator:
    """Pairs predictions with ground truth by stamp and accumulates the paper's metrics.

    Feed ``add_image`` (reference images, for previews), ``add_ground_truth`` and ``add_prediction`` in any
    order; ``finish()`` turns what is still unmatched into 'no_ground_truth' rows. ``middle_stamp_ns`` picks
    which scored prediction is the 'middle' preview (the one nearest to it; without it only the first and
    the last are written). ``overwrite`` lets the previews replace those of an earlier run in ``preview_dir``.
    """

    def __init__(self, config: MetricsConfig = MetricsConfig(), *, tolerance_s: float = GT_TOLERANCE_S,
                 preview_dir: Path | None = None, middle_stamp_ns: int | None = None,
                 overwrite: bool = False) -> None:
        self.config = config
        self.overwrite = overwrite
        self.preview_dir = preview_dir
        self.middle_stamp_ns = middle_stamp_ns
        self._acc = MetricsAccumulator(config)
        self.ground_truth = GroundTruthIntake(tolerance_s)
        self._pending: OrderedDict[int, np.ndarray] = OrderedDict()
        self._images: OrderedDict[int, Image] = OrderedDict()
        self._rows: dict[int, FrameScore] = {}
        self._previews: dict[str, _Preview] = {}

    # -- inputs --------------------------------------------------------------------------------------

    def add_image(self, msg: Image) -> None:
        if self.preview_dir is not None:
            _put(self._images, stamp_ns(msg), msg, _IMAGE_BUFFER)

    def add_ground_truth(self, msg: Image) -> None:
        read = self.ground_truth.read(msg)
        if read is None:
            return
        stamp, gt = read
        match = self.ground_truth.nearest(self._pending, stamp)
        if match is None:
            self.ground_truth.hold(stamp, gt)
        else:
            self._score(match, self._pending.pop(match), gt)

    def add_prediction(self, msg: Image) -> None:
        """A predicted depth message, 32FC1 m or 16UC1 mm (depth_encoding), stamped with its reference image's header."""
        stamp = stamp_ns(msg)
        pred = ground_truth_metres(msg)  # the same REP 118 decoding as the ground truth: 16UC1 is millimetres
        gt = self.ground_truth.claim(stamp)
        if gt is None:
            evicted = _put(self._pending, stamp, pred, _GT_BUFFER)
            if evicted is not None:
                self._rows[evicted] = FrameScore(evicted, "no_ground_truth")
        else:
            self._score(stamp, pred, gt)

    # -- scoring ---------------------------------------------------------------------------------

    def _score(self, stamp: int, pred: np.ndarray, gt: np.ndarray) -> None:
        before = len(self._acc)
        self._acc.update(pred, gt)
        if len(self._acc) == before:
            self._rows[stamp] = FrameScore(stamp, "few_valid_pixels")
            return
        self._rows[stamp] = FrameScore(stamp, "scored", dict(self._acc.frames[-1]))
        self._keep_preview(stamp, pred, gt)

    def _keep_preview(self, stamp: int, pred: np.ndarray, gt: np.ndarray) -> None:
        """Remember at most three frames: the first scored, the one nearest the middle stamp, the latest."""
        if self.preview_dir is None or stamp not in self._images:
            return
        try:
            rgb = any_image_to_rgb8(self._images[stamp])
        except ConversionError:
            return
        frame = _Preview(stamp, rgb, gt, pred)
        self._previews.setdefault("first", frame)
        self._previews["last"] = frame
        if self.middle_stamp_ns is not None:
            current = self._previews.get("middle")
            if current is None or abs(stamp - self.middle_stamp_ns) < abs(current.stamp_ns - self.middle_stamp_ns):
                self._previews["middle"] = frame

    def finish(self) -> EvaluationResult:
        """Close the books: unmatched predictions count as 'no_ground_truth'; previews are written."""
        for stamp in list(self._pending):
            self._rows[stamp] = FrameScore(stamp, "no_ground_truth")
        self._pending.clear()
        frames = [self._rows[s] for s in sorted(self._rows)]
        return EvaluationResult(self.config, frames, self._acc.mean(), self.ground_truth.messages,
                                self.ground_truth.errors, self._write_previews())

    def _write_previews(self) -> list[Path]:
        if self.preview_dir is None or not self._previews:
            return []
        prepare_output_dir(self.preview_dir, self.overwrite, replaced=_PREVIEW_NAME)
        paths, seen = [], set()
        for index, label in enumerate(("first", "middle", "last")):
            frame = self._previews.get(label)
            if frame is None or frame.stamp_ns in seen:
                continue
            seen.add(frame.stamp_ns)
            image = frame.rgb.transpose(2, 0, 1).astype(np.float32) / 255.0
            name = f"{index}_{label}_{FrameScore(frame.stamp_ns, '').stamp}.png"
            bgr = render_preview(image, frame.gt, frame.pred, colour_range=self.config.score_range)
            png = cv2.imencode(".png", bgr)[1].tobytes()
            paths.append(write_atomically(self.preview_dir / name, png, overwrite=self.overwrite))
        return paths


def _put(buffer: OrderedDict, key: int, value: Any, limit: int) -> int | None:
    """Insert into a bounded FIFO buffer; returns the evicted key, if any."""
    buffer[key] = value
    if len(buffer) > limit:
        return buffer.popitem(last=False)[0]
    return None


def _nearest(buffer: Mapping[int, Any], stamp: int, tolerance_ns: int) -> int | None:
    """The buffered key nearest to ``stamp`` within the tolerance (exact match first, it is the usual case)."""
    if stamp in buffer:
        return stamp
    best = min(buffer, key=lambda s: abs(s - stamp), default=None)
    return best if best is not None and abs(best - stamp) <= tolerance_ns else None


# -------------------------------------------------------------------------------------------- files

def write_results(result: EvaluationResult, output: str | Path, overwrite: bool = False) -> list[Path]:
    """``<stem>_metrics.json`` and ``<stem>_metrics.csv`` next to the output bag; returns their paths.

    An existing file is refused unless ``overwrite``; each file is replaced atomically, never written through."""
    paths = evaluation_paths(output)
    table = io.StringIO(newline="")
    writer = csv.writer(table)
    writer.writerow(["row", "stamp", "status", *METRIC_NAMES])
    for i, frame in enumerate(result.frames):
        writer.writerow([i, frame.stamp, frame.status, *(_csv_value(frame.metrics.get(k)) for k in METRIC_NAMES)])
    writer.writerow(["overall", "", f"{result.scored} scored", *(_csv_value(result.overall[k]) for k in METRIC_NAMES)])
    text = json.dumps(result.to_json(), indent=2) + "\n"
    return [write_atomically(paths.metrics_json, text.encode("utf-8"), overwrite),
            write_atomically(paths.metrics_csv, table.getvalue().encode("utf-8"), overwrite)]


def _csv_value(value: float | None) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value:.6g}"
