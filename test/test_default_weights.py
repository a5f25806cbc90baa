"""The packaged default weights: what they are, that their BatchNorm statistics fit the features (the eval-mode
bug this guards against left the cost volume flat), and that they read depth from the cost volume on unseen
synthetic frames far better than the best constant depth per frame."""
from __future__ import annotations

import pytest
import torch

from riav_core import load_model
from riav_core.model.checkpoint import DEFAULT_WEIGHTS
from riav_core.evaluation import benchmark as bm
from riav_core.evaluation.metrics import MetricsAccumulator

pytestmark = pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no packaged default weights")

# Unseen scenes (the benchmark's range starts at 10**6; these seeds are past the 8 it uses by default).
# Measured with the packaged weights (4 iterations, 1 thread, 160x128): abs-rel 0.115, δ<1.25 0.866; the
# per-frame best constant depth (the GT median) scores 0.241 / 0.61, and weights whose cost volume never learned
# to match scored abs-rel 0.58, so the bounds below separate a matching model from a prior-only one.
# Eval/train-mode volume cross-entropy on frame 0: 1.75 / 1.72 (peak probability 0.31).
ABS_REL_BOUND, A1_BOUND = 0.2, 0.75
HELD_OUT = bm.BenchmarkConfig(num_sequences=2, first_seed=bm.TRAINING_SEED_LIMIT + 50, num_frames=90,
                              height=128, width=160, max_predictions=8)


@pytest.fixture(scope="module")
def model():
    return load_model()


def test_default_weights_file_and_metadata(model):
    assert DEFAULT_WEIGHTS.stat().st_size <= 60 * 2**20
    assert model.variant == "full" and not model.training
    assert (model.config.min_depth, model.config.max_depth) == (0.4, 10.0)


@pytest.fixture(scope="module")
def frames():
    return list(bm.build_benchmark(HELD_OUT))


def test_eval_mode_volume_matches_as_sharply_as_train_mode(model, frames, single_torch_thread):
    """BatchNorm running statistics left near their start (MnasNet's 0.0003 momentum) made the eval-mode
    volume flat (peak probability 1/64) while train mode matched; measured statistics make the two agree."""
    from riav_core.train.matching import matching_loss

    sample = frames[0]
    losses = {}
    try:
        for mode in ("train", "eval"):
            model.train(mode == "train")
            with torch.no_grad():
                volume, bins = model.matching_volume(sample.images, sample.intrinsics, sample.cam_to_world)
            losses[mode] = matching_loss(volume, sample.depth, bins)
    finally:
        model.eval()
    (train_ce, _), (eval_ce, eval_stats) = losses["train"], losses["eval"]
    assert eval_stats["peak_probability"] > 6 / 64, eval_stats
    assert float(eval_ce) < 1.15 * float(train_ce), (float(eval_ce), float(train_ce))


@pytest.mark.slow
def test_default_weights_beat_the_best_constant_depth_on_unseen_frames(model, frames, single_torch_thread):
    learned, constant = MetricsAccumulator(HELD_OUT.metrics_config), MetricsAccumulator(HELD_OUT.metrics_config)
    for sample in frames:
        with torch.inference_mode():
            depth = model(sample.images, sample.intrinsics, sample.cam_to_world, iters=4)["depth"]
        gt = sample.depth
        learned.update(depth[0], gt[0])
        constant.update(torch.full_like(gt[0], float(gt[gt > 0].median())), gt[0])   # an oracle's constant
    assert len(learned) == len(frames) >= 6
    model_abs_rel, constant_abs_rel = learned.mean()["abs_rel"], constant.mean()["abs_rel"]
    assert model_abs_rel < ABS_REL_BOUND and model_abs_rel < 0.8 * constant_abs_rel, (model_abs_rel, constant_abs_rel)
    assert learned.mean()["a1"] > A1_BOUND
