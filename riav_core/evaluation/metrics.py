"""The paper's depth metrics, computed the way RIAV-MVS's test script does.

Per frame: the prediction is resized to the ground truth's size with nearest-neighbour interpolation
(``torch.nn.functional.interpolate(mode='nearest')``, as test.py does), pixels count when the ground truth lies in
[min_depth, max_depth] (defaults 0.25-20 m, the ScanNet test range), and frames with at most
``min_valid_pixels`` such pixels are skipped (test.py's GT_POINTS_THRED = 100).

Overall numbers are the **mean of per-frame metrics** (NaN-aware), not metrics over all pixels pooled: test.py
averages its per-frame error rows, so frames weigh equally whatever their number of valid pixels. RMSE
overall is therefore the mean of per-frame RMSEs.

Metrics (d = prediction, g = ground truth, both metres): abs_rel = mean |d−g|/g, abs = mean |d−g|,
sq_rel = mean (d−g)²/g, rmse = sqrt(mean (d−g)²), rmse_log = sqrt(mean (ln d − ln g)²),
a1/a2/a3 = fraction with max(d/g, g/d) < 1.25, 1.25², 1.25³. The prediction is not clamped (RIAV's depth
is already within its bins); non-positive predictions count as failures via clamping to 1e-6 m.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

METRIC_NAMES: tuple[str, ...] = ("abs_rel", "abs", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
_TINY_DEPTH_M = 1e-6


@dataclass(frozen=True)
class MetricsConfig:
    """Which ground-truth pixels and frames are scored."""

    min_depth: float = 0.25  # metres, ground truth below is ignored
    max_depth: float = 20.0  # metres, ground truth above is ignored
    min_valid_pixels: int = 100  # frames with this many valid pixels or fewer are skipped

    @property
    def score_range(self) -> tuple[float, float]:
        """(min_depth, max_depth): the ground-truth depths scored, metres."""
        return self.min_depth, self.max_depth


def _as_tensor_2d(depth: Tensor | np.ndarray) -> Tensor:
    """[H,W], [1,H,W] or [1,1,H,W] depth -> float64 tensor [H,W]."""
    t = torch.as_tensor(np.asarray(depth) if not isinstance(depth, Tensor) else depth.detach())
    t = t.to(device="cpu", dtype=torch.float64)
    while t.dim() > 2:
        if t.shape[0] != 1:
            raise ValueError(f"expected one depth map, got shape {tuple(t.shape)}")
        t = t[0]
    return t


def resize_nearest(prediction: Tensor | np.ndarray, size_hw: tuple[int, int]) -> Tensor:
    """Nearest-neighbour resize of a depth map [H,W] to ``size_hw``, exactly like F.interpolate(mode='nearest')."""
    pred = _as_tensor_2d(prediction)
    if tuple(pred.shape) == tuple(size_hw):
        return pred
    return torch.nn.functional.interpolate(pred[None, None], size=tuple(size_hw), mode="nearest")[0, 0]


def depth_metrics(
    prediction: Tensor | np.ndarray, ground_truth: Tensor | np.ndarray, config: MetricsConfig = MetricsConfig()
) -> dict[str, float] | None:
    """Metrics of one frame (dict keyed by METRIC_NAMES), or None if the frame has too few valid pixels."""
    gt = _as_tensor_2d(ground_truth)
    pred = resize_nearest(prediction, tuple(gt.shape))
    valid = torch.isfinite(gt) & (gt >= config.min_depth) & (gt <= config.max_depth)
    if int(valid.sum()) <= config.min_valid_pixels:
        return None
    g = gt[valid]
    d = torch.nan_to_num(pred[valid], nan=_TINY_DEPTH_M, posinf=1e6).clamp_min(_TINY_DEPTH_M)
    diff = d - g
    ratio = torch.maximum(d / g, g / d)
    return {
        "abs_rel": float((diff.abs() / g).mean()),
        "abs": float(diff.abs().mean()),
        "sq_rel": float((diff**2 / g).mean()),
        "rmse": float(torch.sqrt((diff**2).mean())),
        "rmse_log": float(torch.sqrt(((torch.log(d) - torch.log(g)) ** 2).mean())),
        "a1": float((ratio < 1.25).double().mean()),
        "a2": float((ratio < 1.25**2).double().mean()),
        "a3": float((ratio < 1.25**3).double().mean()),
    }


class MetricsAccumulator:
    """Collects per-frame metrics; ``mean()`` is the per-frame average the paper reports (see module doc)."""

    def __init__(self, config: MetricsConfig = MetricsConfig()) -> None:
        self.config = config
        self.frames: list[dict[str, float]] = []
        self.skipped = 0

    def update(self, prediction: Tensor | np.ndarray, ground_truth: Tensor | np.ndarray) -> None:
        """Add one frame ([H,W]/[1,H,W]) or a batch ([B,1,H,W] or [B,H,W] with B > 1)."""
        pred = prediction if isinstance(prediction, Tensor) else torch.as_tensor(np.asarray(prediction))
        gt = ground_truth if isinstance(ground_truth, Tensor) else torch.as_tensor(np.asarray(ground_truth))
        if gt.dim() == 4 or (gt.dim() == 3 and gt.shape[0] > 1):
            for p, g in zip(pred, gt):
                self.update(p, g)
            return
        metrics = depth_metrics(pred, gt, self.config)
        if metrics is None:
            self.skipped += 1
        else:
            self.frames.append(metrics)

    def __len__(self) -> int:
        return len(self.frames)

    def mean(self) -> dict[str, float]:
        """Mean over scored frames of each metric (NaN-aware); NaN everywhere if nothing was scored."""
        if not self.frames:
            return {name: math.nan for name in METRIC_NAMES}
        table = np.array([[frame[name] for name in METRIC_NAMES] for frame in self.frames], dtype=np.float64)
        with np.errstate(all="ignore"):
            return dict(zip(METRIC_NAMES, np.nanmean(table, axis=0).tolist()))

    def format(self) -> str:
        """One line, e.g. for logs: 'abs_rel 0.0812 | abs 0.1420 | … (N frames)'."""
        mean = self.mean()
        return " | ".join(f"{name} {mean[name]:.4f}" for name in METRIC_NAMES) + f" ({len(self)} frames)"
