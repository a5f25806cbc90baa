"""Depth metrics on hand-made depth maps with known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from riav_core.evaluation.metrics import METRIC_NAMES, MetricsAccumulator, MetricsConfig, depth_metrics, resize_nearest


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def _gt(h: int = 16, w: int = 20) -> torch.Tensor:
    return torch.linspace(0.5, 8.0, h * w, dtype=torch.float64).reshape(h, w)


def test_uniform_ten_percent_overestimate():
    gt = _gt()
    m = depth_metrics(1.1 * gt, gt)
    assert m["abs_rel"] == pytest.approx(0.1)
    assert m["abs"] == pytest.approx(0.1 * float(gt.mean()))
    assert m["sq_rel"] == pytest.approx(0.01 * float(gt.mean()))
    assert m["rmse"] == pytest.approx(0.1 * math.sqrt(float((gt**2).mean())))
    assert m["rmse_log"] == pytest.approx(math.log(1.1))
    assert (m["a1"], m["a2"], m["a3"]) == (1.0, 1.0, 1.0)


def test_delta_thresholds():
    gt = _gt()
    pred = gt.clone()
    pred[:8] *= 1.7  # between 1.25² = 1.5625 and 1.25³ = 1.953
    m = depth_metrics(pred, gt)
    assert (m["a1"], m["a2"], m["a3"]) == (0.5, 0.5, 1.0)
    under = depth_metrics(gt / 1.3, gt)  # symmetric ratio: 1.3 under is as bad as 1.3 over
    assert (under["a1"], under["a2"]) == (0.0, 1.0)
    assert depth_metrics(gt, gt)["abs_rel"] == 0.0


def test_only_valid_ground_truth_in_range_counts():
    gt = _gt(32, 40)
    gt[0, :] = 0.0  # invalid
    gt[1, :] = 25.0  # beyond max_depth
    gt[2, :] = 0.1  # below min_depth
    gt[3, :] = float("nan")
    pred = 1.2 * gt
    pred[:4] = 123.0  # garbage where the ground truth is not scored
    assert depth_metrics(pred, gt)["abs_rel"] == pytest.approx(0.2)
    narrow = depth_metrics(pred, gt, MetricsConfig(min_depth=0.25, max_depth=4.0))
    assert narrow["abs_rel"] == pytest.approx(0.2)


def test_prediction_resized_nearest_to_ground_truth():
    pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    up = resize_nearest(pred, (4, 4))
    expected = torch.tensor([[1, 1, 2, 2], [1, 1, 2, 2], [3, 3, 4, 4], [3, 3, 4, 4]], dtype=torch.float64)
    assert torch.equal(up, expected)
    gt = torch.full((16, 20), 2.0, dtype=torch.float64)
    small = torch.full((1, 1, 8, 10), 2.2)  # batch/channel dims of size 1 are accepted
    assert depth_metrics(small, gt)["abs_rel"] == pytest.approx(0.1)


def test_frames_with_few_valid_pixels_are_skipped():
    gt = torch.zeros(16, 20)
    gt[:5, :20] = 2.0  # exactly 100 valid pixels: not more than the threshold
    assert depth_metrics(gt, gt) is None
    gt[5, 0] = 2.0
    assert depth_metrics(gt, gt) is not None


def test_accumulator_averages_frames_not_pixels():
    acc = MetricsAccumulator()
    small_gt = torch.zeros(16, 20)
    small_gt[:6] = 3.0  # 120 valid pixels
    acc.update(small_gt * 1.1, small_gt)
    big_gt = _gt(32, 40)  # 1280 valid pixels
    acc.update(big_gt * 1.3, big_gt)
    acc.update(torch.ones(4, 4), torch.ones(4, 4))  # too few pixels: skipped
    assert len(acc) == 2 and acc.skipped == 1
    mean = acc.mean()
    assert mean["abs_rel"] == pytest.approx(0.2), "(0.1 + 0.3) / 2, whatever the pixel counts"
    assert mean["a1"] == pytest.approx(0.5)
    assert set(mean) == set(METRIC_NAMES)
    assert "abs_rel 0.2000" in acc.format()


def test_accumulator_batches_and_numpy():
    gt = torch.stack([_gt(), _gt() * 2])[:, None]  # [B,1,H,W]
    acc = MetricsAccumulator()
    acc.update(gt * 1.1, gt)
    acc.update(np.asarray(gt[0, 0] * 0.9), np.asarray(gt[0, 0]))
    assert len(acc) == 3
    assert acc.mean()["abs_rel"] == pytest.approx(0.1)
    assert math.isnan(MetricsAccumulator().mean()["rmse"])
