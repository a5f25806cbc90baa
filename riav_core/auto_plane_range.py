"""Depth planes that follow the scene: the next prediction's range from the previous prediction's depth.

Why: the cost volume spreads its 64 planes uniformly in inverse depth over the checkpoint's range (e.g.
0.25-20 m). A room seen from 1-5 m uses a fraction of them; narrowing the planes to what the scene holds gives
each metre more planes (on real video, 0.4-10 m -> 0.5-6.5 m lowered abs-rel by 8 %).

Rule: after every prediction the range becomes [p_low · near_margin, p_high · far_margin] of the predicted depth
(robust percentiles), clamped to the outer range (the checkpoint's, or the configured min/max) and widened to at
least `min_ratio` between far and near. A scene that moves past an edge is clamped there by the model, so the
next range grows by the margin again: the range recovers in a few keyframes. It resets to the outer range when
the estimate cannot be trusted: tracking loss, a time jump, or a prediction whose mean confidence is low.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AutoPlaneRangeConfig:
    low_percentile: float = 2.0      #: of the valid predicted depths
    high_percentile: float = 98.0
    #: Wide margins: on the synthetic benchmark 0.7 / 1.5 / 4 cost more accuracy than 0.5 / 2 / 8 (the packaged
    #: weights' GRU learned its steps on 0.4-10 m planes, so narrow planes change what an index step means).
    near_margin: float = 0.5         #: near plane = low percentile × this
    far_margin: float = 2.0          #: far plane = high percentile × this
    min_ratio: float = 8.0           #: far / near at least this, so the planes never collapse onto one depth
    min_confidence: float = 0.3      #: mean confidence (full variant) below which the range resets
    min_valid_fraction: float = 0.5  #: predictions with fewer valid pixels reset the range

    def __post_init__(self) -> None:
        if not 0 <= self.low_percentile < self.high_percentile <= 100:
            raise ValueError("need 0 <= low_percentile < high_percentile <= 100")
        if not (0 < self.near_margin <= 1 <= self.far_margin) or self.min_ratio <= 1:
            raise ValueError("need 0 < near_margin <= 1 <= far_margin and min_ratio > 1")


class AutoPlaneRange:
    """The plane range for the next prediction; `update` after each prediction, `reset` on tracking loss."""

    def __init__(self, config: AutoPlaneRangeConfig = AutoPlaneRangeConfig()) -> None:
        self.config = config
        self._estimate: tuple[float, float] | None = None
        self._lock = threading.Lock()   # predictions update from the worker, resets come from the executor
        self.resets = 0

    def current(self, outer: tuple[float, float]) -> tuple[float, float]:
        """The range to use now: the estimate clamped to `outer` (metres), or `outer` itself."""
        with self._lock:
            estimate = self._estimate
        if estimate is None:
            return float(outer[0]), float(outer[1])
        return _clamped(estimate, outer, self.config.min_ratio)

    def reset(self) -> None:
        with self._lock:
            if self._estimate is not None:
                self.resets += 1
            self._estimate = None

    def update(self, depth: np.ndarray, confidence: np.ndarray | None = None) -> None:
        """Estimate the next range from a prediction (metres; NaN/0 invalid) and its confidence map."""
        cfg = self.config
        depth = np.asarray(depth, dtype=np.float64)
        valid = np.isfinite(depth) & (depth > 0)
        low_confidence = confidence is not None and not float(np.nanmean(confidence)) >= cfg.min_confidence
        if low_confidence or valid.mean() < cfg.min_valid_fraction:
            self.reset()
            return
        low, high = np.percentile(depth[valid], [cfg.low_percentile, cfg.high_percentile])
        with self._lock:
            self._estimate = (float(low) * cfg.near_margin, float(high) * cfg.far_margin)


def _clamped(estimate: tuple[float, float], outer: tuple[float, float], min_ratio: float) -> tuple[float, float]:
    """`estimate` inside `outer`, widened about its geometric centre to far/near >= min_ratio (within outer)."""
    lo_outer, hi_outer = float(outer[0]), float(outer[1])
    lo, hi = max(estimate[0], lo_outer), min(estimate[1], hi_outer)
    if hi / max(lo, 1e-9) < min_ratio:
        centre = np.sqrt(max(lo, 1e-9) * max(hi, 1e-9))
        half = np.sqrt(min_ratio)
        lo, hi = centre / half, centre * half
        if lo < lo_outer:
            lo, hi = lo_outer, lo_outer * min_ratio
        if hi > hi_outer:
            lo, hi = hi_outer / min_ratio, hi_outer
        lo, hi = max(lo, lo_outer), min(hi, hi_outer)
    return float(lo), float(hi)
