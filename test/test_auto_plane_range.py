"""Auto plane range: percentiles with margins, clamping to the outer range, the minimum ratio and the resets."""
from __future__ import annotations

import math

import numpy as np
import pytest

from riav_core.auto_plane_range import AutoPlaneRange, AutoPlaneRangeConfig

OUTER = (0.4, 10.0)
NARROW = AutoPlaneRangeConfig(near_margin=0.7, far_margin=1.5, min_ratio=4.0)


def _two_depths(near: float, far: float) -> np.ndarray:
    depth = np.full((16, 16), far, dtype=np.float32)
    depth[:8] = near                                   # half the pixels near, half far: every percentile is known
    return depth


def test_without_an_estimate_the_planes_are_the_outer_range():
    assert AutoPlaneRange().current(OUTER) == OUTER


def test_range_is_the_percentiles_with_margins():
    auto = AutoPlaneRange(NARROW)
    auto.update(_two_depths(1.0, 4.0))
    assert auto.current(OUTER) == pytest.approx((1.0 * 0.7, 4.0 * 1.5))
    default = AutoPlaneRange()                          # margins 0.5 / 2.0: 0.5-8 m, 16x (above the 8x minimum)
    default.update(_two_depths(1.0, 4.0))
    assert default.current(OUTER) == pytest.approx((0.5, 8.0))


def test_range_is_clamped_to_the_outer_range():
    auto = AutoPlaneRange(NARROW)
    auto.update(_two_depths(0.45, 9.0))                 # 0.315 and 13.5 m lie outside 0.4-10 m
    assert auto.current(OUTER) == pytest.approx(OUTER)


def test_a_flat_scene_keeps_a_minimum_ratio_about_its_centre():
    auto = AutoPlaneRange(NARROW)
    auto.update(np.full((8, 8), 2.0))                   # 1.4-3.0 m is a ratio of 2.14 only
    centre = math.sqrt(1.4 * 3.0)
    assert auto.current(OUTER) == pytest.approx((centre / 2, centre * 2))
    auto.update(np.full((8, 8), 9.0))                   # widening would pass 10 m: the ratio is kept below it
    assert auto.current(OUTER) == pytest.approx((2.5, 10.0))


def test_low_confidence_or_too_few_valid_pixels_reset_to_the_outer_range():
    auto = AutoPlaneRange(NARROW)
    auto.update(_two_depths(1.0, 4.0), confidence=np.full((16, 16), 0.9))
    assert auto.current(OUTER) != OUTER
    auto.update(_two_depths(1.0, 4.0), confidence=np.full((16, 16), 0.1))
    assert auto.current(OUTER) == OUTER and auto.resets == 1
    auto.update(_two_depths(1.0, 4.0))
    holes = _two_depths(1.0, 4.0)
    holes[:12] = np.nan                                 # 25 % valid
    auto.update(holes)
    assert auto.current(OUTER) == OUTER and auto.resets == 2
