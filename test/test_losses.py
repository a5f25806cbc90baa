"""The training objective on hand-computed cases, and a few optimiser steps that reduce it on a fixed batch."""
from __future__ import annotations

import math

import pytest
import torch

from riav_core.geometry import pose_from_axis_angle
from riav_core.train.augment import color_augment, scale_augment
from riav_core.train.losses import (inverse_depth_l1, photometric_error, photometric_loss, pose_errors, pose_loss,
                                    sequence_loss, sequence_weights, softargmin_loss, ssim_dissimilarity,
                                    warp_for_loss)


def test_sequence_weights_have_the_authors_off_by_one():
    w = sequence_weights(4, 0.9)
    assert w == pytest.approx([0.9 ** 2, 0.9, 1.0, 1 / 0.9])
    assert sequence_weights(8)[-1] == pytest.approx(1 / 0.9) and sequence_weights(8)[0] == pytest.approx(0.9 ** 6)


def test_inverse_depth_l1_hand_computed():
    gt = torch.tensor([[[[1.0, 2.0], [4.0, 30.0]]]])
    pred = torch.tensor([[[[2.0, 2.0], [2.0, 1.0]]]])
    valid = ((gt >= 0.25) & (gt <= 20)).float()            # the 30 m pixel is outside the range
    # |1 − 0.5| + 0 + |0.25 − 0.5| over 3 valid pixels
    assert inverse_depth_l1(pred, gt, valid).item() == pytest.approx(0.75 / 3)


def test_sequence_loss_weights_iterations_and_skips_initial_depth():
    gt = torch.full((1, 1, 2, 2), 2.0)
    initial = torch.full_like(gt, 100.0)                    # unsupervised: must not count
    preds = [initial, torch.full_like(gt, 1.0), torch.full_like(gt, 4.0)]   # errors 0.5 and 0.25
    expected = 0.9 ** 0 * 0.5 + 0.9 ** -1 * 0.25
    assert sequence_loss(preds, gt, (0.25, 20.0)).item() == pytest.approx(expected)
    # clamping protects against the 0.001 m clip: error becomes |1/2 − 1/0.25| instead of |1/2 − 1000|
    clipped = [initial, torch.full_like(gt, 0.001), torch.full_like(gt, 2.0)]
    assert sequence_loss(clipped, gt, (0.25, 20.0), clamp_prediction=True).item() == pytest.approx(3.5)
    assert sequence_loss(clipped, gt, (0.25, 20.0)).item() == pytest.approx(999.5, rel=1e-4)


def test_softargmin_loss_upsamples_and_masks_zero_gt():
    quarter = torch.full((1, 1, 2, 2), 4.0)
    gt = torch.full((1, 1, 8, 8), 2.0)
    gt[..., :4, :] = 0                                      # half the pixels have no ground truth
    assert softargmin_loss(quarter, gt, num_iters=4).item() == pytest.approx(0.9 ** 2 * 0.25)


def test_ssim_is_zero_for_identical_and_bounded():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 3, 16, 16, generator=g)
    assert ssim_dissimilarity(x, x).abs().max().item() < 1e-5
    y = torch.rand(1, 3, 16, 16, generator=g)
    d = ssim_dissimilarity(x, y)
    assert d.min() >= 0 and d.max() <= 1 and d.mean() > 0.2
    # L1 part: constant offset 0.1 on flat images gives SSIM ≈ 0 dissimilarity-wise small, L1 = 0.1
    flat = torch.full((1, 3, 8, 8), 0.5)
    err = photometric_error(flat + 0.1, flat)
    assert err.mean().item() == pytest.approx(0.85 * ssim_dissimilarity(flat + 0.1, flat).mean().item() + 0.015,
                                              rel=1e-5)


def test_photometric_warp_is_identity_for_identity_pose_and_min_over_sources():
    g = torch.Generator().manual_seed(1)
    ref = torch.rand(1, 3, 24, 32, generator=g)
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    depth = torch.full((1, 1, 24, 32), 2.0)
    warped, mask = warp_for_loss(ref, depth, torch.eye(4)[None], K[None], K[None])
    assert torch.allclose(warped, ref, atol=1e-5)
    assert mask[0, 0, 2:-2, 2:-2].all() and mask[0, 0, 0].sum() == 0       # 2-px border excluded
    noise = torch.rand(1, 3, 24, 32, generator=g)
    sources = torch.stack([noise, ref], 1)                  # second source matches exactly
    T = torch.eye(4).expand(1, 2, 4, 4)
    intr = K.expand(1, 3, 3, 3)
    assert photometric_loss(ref, sources, depth, T, intr).item() < 1e-5


def test_scale_augment_scales_depth_and_translation_consistently():
    c2w = pose_from_axis_angle(torch.zeros(1, 3, 3), torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]]]))
    batch = {"depth": torch.full((1, 1, 4, 4), 2.0), "cam_to_world": c2w, "cam_to_world_noisy": c2w.clone()}
    out = scale_augment(batch, (0.25, 20.0))
    s = out["depth"][0, 0, 0, 0].item() / 2.0
    assert 0.666 <= s <= 1.5
    assert torch.allclose(out["cam_to_world"][..., :3, 3], c2w[..., :3, 3] * s, atol=1e-6)
    assert torch.allclose(out["cam_to_world"][..., :3, :3], c2w[..., :3, :3])
    assert batch["depth"][0, 0, 0, 0] == 2.0                 # input untouched


def test_color_augment_keeps_range_and_skips_dark_images():
    dark = torch.full((1, 3, 3, 8, 8), 0.1)                  # mean 25.5 on a 0-255 scale: left alone
    assert torch.equal(color_augment(dark), dark)
    mid = torch.rand(2, 3, 3, 8, 8, generator=torch.Generator().manual_seed(2)) * 0.5 + 0.25
    out = color_augment(mid)
    assert out.min() >= 0 and out.max() <= 1 and not torch.equal(out, mid)


@pytest.mark.slow
def test_a_few_training_steps_reduce_the_loss_on_a_fixed_batch(tmp_path):
    from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
    from riav_core.train.trainer import TrainConfig, Trainer

    data = SyntheticDataset([5], SyntheticDatasetConfig(num_frames=60, samples_per_sequence=1,
                                                        sample=SampleConfig(height=64, width=64)))
    batch = {k: v[None] for k, v in data[0].items()}
    config = TrainConfig(variant="full", height=64, width=64, iters=2, steps=12, lr=1e-3, out_dir=str(tmp_path),
                         color_augment=False, scale_augment=False, clamp_prediction=True, preview_every=0,
                         checkpoint_every=1000, resume=False, gt_pose_input_prob=1.0)
    torch.manual_seed(0)
    trainer = Trainer(config, dataset=data)
    losses = [trainer.train_step(batch)["loss"] for _ in range(12)]
    assert all(math.isfinite(v) for v in losses)
    assert sum(losses[-3:]) / 3 < 0.6 * sum(losses[:3]) / 3, losses
    trainer.save()
    assert (tmp_path / "last.pt").exists() and (tmp_path / "model.pt").exists()
    resumed = Trainer(TrainConfig(**{**config.__dict__, "resume": True}), dataset=data)
    assert resumed.step == 12
    assert torch.equal(resumed.model.state_dict()["depth.cnet.conv1.weight"],
                       trainer.model.state_dict()["depth.cnet.conv1.weight"])


@pytest.mark.slow
def test_gradient_accumulation_steps_on_the_mean_gradient_of_its_batches(tmp_path):
    from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
    from riav_core.train.trainer import TrainConfig, Trainer

    data = SyntheticDataset([5], SyntheticDatasetConfig(num_frames=60, samples_per_sequence=2,
                                                        sample=SampleConfig(height=64, width=64)))
    first, second = ({k: v[None] for k, v in data[i].items()} for i in (0, 1))
    config = TrainConfig(variant="full", height=64, width=64, iters=2, steps=10, out_dir=str(tmp_path),
                         color_augment=False, scale_augment=False, preview_every=0, checkpoint_every=1000,
                         resume=False, gt_pose_input_prob=1.0, grad_clip=1e9, grad_accumulation=2)
    torch.manual_seed(0)
    trainer = Trainer(config, dataset=data)
    start = {k: v.clone() for k, v in trainer.model.state_dict().items()}

    def gradients_after(batch) -> dict[str, torch.Tensor]:
        trainer.model.load_state_dict(start)
        row = trainer.train_step(batch)
        assert math.isfinite(row["loss"]) and "skipped_nonfinite" not in row
        return {n: p.grad.clone() for n, p in trainer.model.named_parameters() if p.grad is not None}

    accumulated = gradients_after([first, second])
    alone = [gradients_after(first), gradients_after(second)]
    assert trainer.step == 3                                  # one optimiser step per call, whatever its batches
    names = sorted(accumulated)
    assert names == sorted(alone[0]) and len(names) > 100
    flat = lambda grads: torch.cat([grads[n].flatten() for n in names])
    mean, one, other = flat(accumulated), flat(alone[0]), flat(alone[1])
    assert (one - other).norm() > 0.1 * one.norm()           # the two batches pull differently...
    assert (mean - (one + other) / 2).norm() < 1e-4 * mean.norm()   # ...and the step follows their mean


def test_the_run_loop_feeds_grad_accumulation_batches_to_each_step(tmp_path):
    from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
    from riav_core.train.trainer import TrainConfig, Trainer, build_dataset

    with pytest.raises(ValueError, match="grad_accumulation"):
        TrainConfig(grad_accumulation=0)
    small = TrainConfig(steps=10, grad_accumulation=4)                  # 40 samples at 8 per sequence
    assert len(build_dataset(small).seeds) == 6
    data = SyntheticDataset([6], SyntheticDatasetConfig(num_frames=60, samples_per_sequence=4,
                                                        sample=SampleConfig(height=64, width=64)))
    config = TrainConfig(objective="matching", height=64, width=64, steps=2, out_dir=str(tmp_path), preview_every=0,
                         checkpoint_every=1000, resume=False, log_every=1, grad_accumulation=3)
    trainer = Trainer(config, dataset=data)
    step, sizes = trainer.train_step, []

    def recording_step(batches):
        sizes.append(len(batches))
        return step(batches)

    trainer.train_step = recording_step
    trainer.run()
    assert trainer.step == 2 and sizes == [3, 3]


def test_clamped_predictions_still_receive_gradient():
    gt = torch.full((1, 1, 2, 2), 2.0)
    pred = torch.full((1, 1, 2, 2), 0.001, requires_grad=True)
    loss = sequence_loss([pred.detach(), pred], gt, (0.25, 20.0), clamp_prediction=True)
    loss.backward()
    assert pred.grad is not None and bool((pred.grad < 0).all())   # gradient says: increase the depth


def test_a_stop_request_ends_the_run_after_the_current_step_and_saves(tmp_path):
    """`stop_requested` (what riav-train's and riav-finetune's signal handler request) ends the loop after the
    current step with the state saved at that step."""
    from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
    from riav_core.train.trainer import TrainConfig, Trainer

    data = SyntheticDataset([6], SyntheticDatasetConfig(num_frames=60, samples_per_sequence=4,
                                                        sample=SampleConfig(height=64, width=64)))
    config = TrainConfig(objective="matching", height=64, width=64, steps=50, out_dir=str(tmp_path),
                         preview_every=0, checkpoint_every=1000, resume=False, log_every=1)
    trainer = Trainer(config, dataset=data)
    step = trainer.train_step

    def step_then_request_stop(batch):
        row = step(batch)
        trainer.stop_requested = trainer.step >= 2
        return row

    trainer.train_step = step_then_request_stop
    trainer.run()
    assert trainer.step == 2
    assert torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=True)["step"] == 2


def test_pose_loss_and_errors_hand_computed():
    # 0.1 rad about z and (3, 0, 4) cm against the identity: |R - I|_F = 2·sqrt(2)·sin(0.05) = 0.1413615,
    # translation 0.05 m; a second view that is exact adds nothing but halves the mean.
    T = torch.eye(4).repeat(1, 2, 1, 1)
    T[0, 0] = pose_from_axis_angle(torch.tensor([0.0, 0.0, 0.1]), torch.tensor([0.03, 0.0, 0.04]))
    truth = torch.eye(4).repeat(1, 2, 1, 1)
    assert pose_loss(T, truth).item() == pytest.approx((0.1413615 + 0.05) / 2, abs=1e-6)
    assert pose_loss(T, truth, translation_weight=10.0).item() == pytest.approx((0.1413615 + 0.5) / 2, abs=1e-6)
    angle, distance = pose_errors(T, truth)
    assert angle[0].tolist() == pytest.approx([0.1, 0.0], abs=1e-3)
    assert distance[0].tolist() == pytest.approx([0.05, 0.0], abs=1e-7)


@pytest.mark.slow
def test_the_pose_objective_trains_the_pose_net_alone_towards_the_true_poses(tmp_path):
    from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
    from riav_core.data.synthetic import NoiseConfig
    from riav_core.train.trainer import TrainConfig, Trainer

    data = SyntheticDataset([5], SyntheticDatasetConfig(num_frames=60, samples_per_sequence=1,
                                                        noise=NoiseConfig(pose_rotation_deg=1.0,
                                                                          pose_translation_m=0.02),
                                                        sample=SampleConfig(height=64, width=64)))
    batch = {k: v[None] for k, v in data[0].items()}
    assert not torch.equal(batch["cam_to_world_noisy"], batch["cam_to_world"])
    config = TrainConfig(variant="pose", height=64, width=64, iters=2, steps=15, lr=1e-3, out_dir=str(tmp_path),
                         color_augment=False, scale_augment=False, preview_every=0, checkpoint_every=1000,
                         resume=False, gt_pose_input_prob=0.0, objective="pose")
    torch.manual_seed(0)
    trainer = Trainer(config, dataset=data)
    start = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    rows = [trainer.train_step(batch) for _ in range(15)]
    # The given poses err by the same amount every step; the corrected ones approach the truth.
    assert rows[0]["given_rotation_deg"] == pytest.approx(rows[-1]["given_rotation_deg"])
    assert rows[-1]["loss"] < 0.5 * rows[0]["loss"], [r["loss"] for r in rows]
    assert rows[-1]["rotation_deg"] < rows[-1]["given_rotation_deg"]
    changed = {k for k, v in trainer.model.state_dict().items() if not torch.equal(v, start[k])}
    assert changed and all(k.startswith(("pose_encoder.", "pose.")) for k in changed), sorted(changed)[:5]
    assert any(k.startswith("pose_encoder.") and k.endswith("running_mean") for k in changed)
    with pytest.raises(ValueError, match="needs a variant with a pose net"):
        Trainer(TrainConfig(**{**config.__dict__, "variant": "base"}), dataset=data)
