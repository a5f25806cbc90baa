"""Matching pre-training: plane targets on hand-computed depths, the loss's known answers, the model's volume,
and a few steps that sharpen the volume on a fixed batch."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from riav_core.data.datasets import parse_rgbd_folder_spec
from riav_core.model.checkpoint import build_model
from riav_core.geometry import inverse_depth_bins
from riav_core.train.matching import matching_loss, plane_position, quarter_resolution_depth, two_hot_targets

BINS = inverse_depth_bins(0.25, 20.0, 64)


def test_plane_position_of_the_planes_is_their_index():
    assert torch.allclose(plane_position(BINS, BINS), torch.arange(64.0), atol=1e-4)


def test_two_hot_targets_on_a_plane_and_between_two():
    on_plane = BINS[17].view(1, 1, 1, 1)
    t = two_hot_targets(on_plane, BINS)
    assert t[0, 17, 0, 0].item() == pytest.approx(1.0, abs=1e-4) and t.sum().item() == pytest.approx(1.0)
    # a quarter of the way from plane 30 to 31 in inverse depth
    inv = 0.75 / BINS[30] + 0.25 / BINS[31]
    t = two_hot_targets((1.0 / inv).view(1, 1, 1, 1), BINS)
    assert t[0, 30, 0, 0].item() == pytest.approx(0.75, abs=1e-4)
    assert t[0, 31, 0, 0].item() == pytest.approx(0.25, abs=1e-4)
    assert (t > 0).sum().item() == 2


def test_two_hot_targets_keep_the_expected_plane_and_clamp_the_ends():
    depth = torch.tensor([0.3, 0.9, 2.2, 5.0, 19.9]).view(1, 1, 1, 5)
    t = two_hot_targets(depth, BINS)
    expected = (t * torch.arange(64.0).view(1, -1, 1, 1)).sum(1, keepdim=True)
    assert torch.allclose(expected, plane_position(depth, BINS), atol=1e-4)
    ends = two_hot_targets(torch.tensor([0.1, 50.0]).view(1, 1, 1, 2), BINS)
    assert ends[0, 0, 0, 0] == 1 and ends[0, 63, 0, 1] == 1


def test_quarter_resolution_reads_the_pixels_the_volume_sees():
    depth = torch.arange(64.0).view(1, 1, 8, 8)
    assert torch.equal(quarter_resolution_depth(depth), torch.tensor([[[[0.0, 4.0], [32.0, 36.0]]]]))


def test_matching_loss_known_answers():
    gt = torch.full((1, 1, 8, 8), float(BINS[20]))
    gt[..., 4:, :] = 0.0                                      # invalid rows are ignored
    flat = torch.zeros(1, 64, 2, 2)
    loss, stats = matching_loss(flat, gt, BINS)
    assert loss.item() == pytest.approx(math.log(64), rel=1e-5)       # uniform softmax: CE = ln D
    assert stats["peak_probability"] == pytest.approx(1 / 64, rel=1e-5)
    sharp = torch.zeros(1, 64, 2, 2)
    sharp[:, 20] = 30.0
    loss, stats = matching_loss(sharp, gt, BINS)
    # float32 rounding of the plane position leaves ~2e-6 of the target on the neighbour (× 30 logits)
    assert loss.item() < 1e-3 and stats["plane_error"] == pytest.approx(0.0, abs=1e-3)
    wrong = torch.zeros(1, 64, 2, 2)
    wrong[:, 40] = 30.0
    assert matching_loss(wrong, gt, BINS)[1]["plane_error"] == pytest.approx(20.0, abs=1e-3)


def test_matching_volume_is_the_volume_the_first_pass_uses():
    torch.manual_seed(0)
    model = build_model("full")
    images = torch.rand(1, 3, 3, 64, 64)
    K = torch.tensor([[48.0, 0, 32], [0, 48.0, 32], [0, 0, 1]]).expand(1, 3, 3, 3).clone()
    poses = torch.eye(4).repeat(1, 3, 1, 1)
    poses[0, 1, 0, 3], poses[0, 2, 1, 3] = 0.1, -0.08
    with torch.no_grad():
        volume, bins = model.matching_volume(images, K, poses, (0.25, 20.0))
        out = model(images, K, poses, iters=1, depth_range=(0.25, 20.0), keep_debug=True)
    assert volume.shape == (1, 64, 16, 16) and torch.equal(bins, BINS)
    assert torch.allclose(volume, out["cost_volume_pass1"], atol=1e-6)


@pytest.mark.slow
def test_matching_steps_sharpen_the_volume_on_a_fixed_batch(tmp_path, single_torch_thread):
    from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
    from riav_core.train.trainer import TrainConfig, Trainer

    data = SyntheticDataset([7], SyntheticDatasetConfig(num_frames=60, samples_per_sequence=1,
                                                        sample=SampleConfig(height=64, width=64)))
    batch = {k: v[None] for k, v in data[0].items()}
    config = TrainConfig(objective="matching", height=64, width=64, steps=15, lr=1e-3, warmup_steps=2,
                         lr_milestones=(0.8,), out_dir=str(tmp_path),
                         color_augment=False, scale_augment=False, preview_every=0, checkpoint_every=1000,
                         resume=False)
    torch.manual_seed(0)
    trainer = Trainer(config, dataset=data)
    before = trainer.model.state_dict()["depth.cnet.conv1.weight"].clone()
    rows = [trainer.train_step(batch) for _ in range(15)]
    assert all(math.isfinite(r["loss"]) for r in rows)
    assert [rows[0]["lr"], rows[5]["lr"], rows[14]["lr"]] == pytest.approx([5e-4, 1e-3, 5e-4])   # the schedule
    assert rows[-1]["loss"] < 0.8 * rows[0]["loss"], [r["loss"] for r in rows]
    assert rows[-1]["peak_probability"] > 1.5 * rows[0]["peak_probability"]
    # only the matching features learn: the context net has no gradient in this stage
    assert torch.equal(trainer.model.state_dict()["depth.cnet.conv1.weight"], before)


def test_unknown_objective_is_a_clear_error():
    from riav_core.train.trainer import TrainConfig

    with pytest.raises(ValueError, match="objective"):
        TrainConfig(objective="imagenet")


def test_total_loss_adds_the_weighted_matching_term_only_when_asked():
    from riav_core.train.losses import LossConfig, total_loss

    gt = torch.full((1, 1, 8, 8), 2.0)
    out = {"depth_iters": [gt, gt.clone()], "softargmin_depth": torch.full((1, 1, 2, 2), 2.0),
           "cost_volume": torch.zeros(1, 64, 2, 2)}
    batch = {"depth": gt}
    plain, parts = total_loss(out, batch, (0.25, 20.0), 1)
    assert "matching" not in parts and plain.item() == pytest.approx(0.0, abs=1e-6)
    weighted, parts = total_loss(out, batch, (0.25, 20.0), 1, LossConfig(matching_weight=0.5))
    assert parts["matching"] == pytest.approx(0.5 * math.log(64), rel=1e-5)
    assert weighted.item() == pytest.approx(0.5 * math.log(64), rel=1e-5)


TRAINING_CONFIG_DIR = Path(__file__).parents[1] / "config" / "train"
SHIPPED_TRAINING_CONFIGS = sorted(p.name for p in TRAINING_CONFIG_DIR.glob("*.yaml"))


def test_every_recipe_stage_is_shipped_and_each_starts_from_the_previous_one():
    import yaml

    stages = ["1_matching.yaml", "2_whole_model.yaml", "3_matching_continue.yaml", "4_whole_model_continue.yaml",
              "5_plane_range.yaml", "6_pose_noise.yaml", "7_finetune_320.yaml"]
    # from the packaged weights, the end of stage 7
    continuations = ["8_real_pose_noise.yaml", "9_pose_net.yaml", "gpu.yaml"]
    assert set(stages) | set(continuations) == set(SHIPPED_TRAINING_CONFIGS)
    values = [yaml.safe_load((TRAINING_CONFIG_DIR / name).read_text()) for name in stages]
    assert "init_checkpoint" not in values[0]
    for previous, current in zip(values, values[1:]):
        assert current["init_checkpoint"] == previous["out_dir"] + "/model.pt"
    for name in continuations:
        assert yaml.safe_load((TRAINING_CONFIG_DIR / name).read_text())["init_checkpoint"] == \
            "riav_core/weights/riav_default.pt"


@pytest.mark.parametrize("name", SHIPPED_TRAINING_CONFIGS)
def test_shipped_training_configs_parse_and_never_train_on_benchmark_seeds(name):
    import yaml

    from riav_core.evaluation.benchmark import TRAINING_SEED_LIMIT
    from riav_core.train.trainer import TrainConfig, build_dataset

    values = yaml.safe_load((TRAINING_CONFIG_DIR / name).read_text())
    config = TrainConfig.from_dict(values)
    assert config.steps > 0 and config.height % 32 == 0 and config.width % 32 == 0
    if "matching" in name:
        assert config.objective == "matching"
    elif "pose_net" in name:
        assert config.objective == "pose" and config.gt_pose_input_prob == 0.0   # pass 1's depth, as at test time
    else:
        assert config.objective == "paper" and config.matching_weight > 0
    if config.real_data:  # real frames: only the part of the recording before its held-out tail
        folder, frames = parse_rgbd_folder_spec(config.real_data)
        assert folder == Path("data/real/redkitchen") and frames is not None and frames.end <= 800
        assert config.registration and (TRAINING_CONFIG_DIR.parents[1] / config.registration).is_file()
        config = dataclasses.replace(config, real_data="", real_share=0.0)   # the synthetic part alone
    if config.data == "synthetic":
        assert max(build_dataset(config).seeds) < TRAINING_SEED_LIMIT
