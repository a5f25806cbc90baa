"""Fine-tuning from in-memory sequences: the node's samples, the held-out tail, resizing, the kept checkpoint."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

import riav_core
from riav_core import keyframes
from riav_core.data import synthetic
from riav_core.train.finetune import (FinetuneConfig, FinetuneDataset, PosedSequence, build_samples,
                                      choose_supervision, prepare, replaces_output, split_tail,
                                      train_mode_except_frozen)

SEED = 10**6 + 5000  # held out: never a training seed


@pytest.fixture(scope="module")
def sequence() -> PosedSequence:
    seq = synthetic.make_sequence(SEED, 45, 64, 96, fps=15.0)
    images = (seq.images * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return PosedSequence(images, seq.K.double().numpy(), seq.cam_to_world.double().numpy(),
                         depth=seq.depths[:, 0].numpy(), name="seed")


def test_samples_are_the_keyframe_buffers_predictions_and_the_tail_is_held_out(sequence):
    expected = [(ref, *meas) for ref, meas in keyframes.simulate(sequence.cam_to_world, 2) if len(meas) == 2]
    assert len(expected) >= 5
    train, val = build_samples([sequence], FinetuneConfig(val_fraction=0.3))
    held = round(0.3 * len(expected))
    assert [row[1:] for row in val] == expected[-held:]
    first_held = min(row[0] for row in expected[-held:])
    assert [row[1:] for row in train] == [row for row in expected if max(row) < first_held]
    assert all(max(row[1:]) < first_held for row in train)         # no held-out frame is ever trained on


def test_split_tail_keeps_one_training_row():
    rows = [(5, 1, 2), (9, 5, 2), (12, 9, 5)]
    assert split_tail(rows, 0.9) == (rows[1:], 9)                   # never everything: one row stays to train
    assert split_tail(rows, 0.0) == ([], float("inf"))


def test_dataset_resizes_images_intrinsics_and_depth(sequence):
    dataset = FinetuneDataset([sequence], [(0, 20, 10, 5)], height=32, width=64)
    item = dataset[0]
    assert item["images"].shape == (3, 3, 32, 64) and item["depth"].shape == (1, 32, 64)
    K = sequence.K
    sx, sy = 64 / 96, 32 / 64
    # Pixel centres: cx' = (cx + 0.5)·s − 0.5 (area-averaging resize keeps centres aligned).
    expected = [[K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5], [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]]
    assert item["intrinsics"][1].flatten().tolist() == pytest.approx(np.ravel(expected), rel=1e-6)
    # Nearest depth: output pixel (r, c) reads input (2r + 1, floor((c + 0.5)·1.5)).
    assert item["depth"][0, 3, 10].item() == pytest.approx(float(sequence.depth[20][7, 15]))
    assert torch.equal(item["frame_indices"], torch.tensor([20, 10, 5]))


def test_supervision_follows_the_ground_truth(sequence):
    rows = [(0, 20, 10, 5), (0, 25, 20, 10)]
    assert choose_supervision([sequence], rows, "auto") == (True, rows)
    assert choose_supervision([sequence], rows, "self_supervised") == (False, rows)
    holes = dataclasses.replace(sequence, depth=sequence.depth.copy())
    holes.depth[25] = np.nan                                        # no ground truth for one reference
    assert choose_supervision([holes], rows, "auto") == (False, rows)
    assert choose_supervision([holes], rows, "supervised") == (True, rows[:1])
    with pytest.raises(ValueError, match="ground truth"):
        choose_supervision([dataclasses.replace(sequence, depth=None)], rows, "supervised")


def test_output_of_another_run_is_not_replaced(sequence, tmp_path):
    output = tmp_path / "mine.pt"
    output.write_bytes(b"not yours")
    config = FinetuneConfig(out_dir=str(tmp_path / "run"), output=str(output), steps=1)
    with pytest.raises(FileExistsError):
        prepare([sequence], config)
    assert output.read_bytes() == b"not yours"


@pytest.mark.slow
def test_a_destructive_step_leaves_the_output_at_the_start_weights(sequence, tmp_path, single_torch_thread):
    """The output never validates worse than the start: one step at lr 1e-2 wrecks the weights and is not kept."""
    config = FinetuneConfig(out_dir=str(tmp_path / "run"), output=str(tmp_path / "out.pt"), steps=1, lr=1e-2,
                            iters=1, val_iters=1, val_fraction=0.3, val_max_samples=2, checkpoint_every=1,
                            supervision="self_supervised", color_augment=False, trainable="no_features")
    result = prepare([sequence], config)
    start = {k: v.clone() for k, v in result.trainer.model.state_dict().items()}
    result.trainer.run()
    first, last = result.trainer.validations[0], result.trainer.validations[-1]
    assert (first["step"], last["step"]) == (0, 1)
    assert last["photometric"] > first["photometric"] and result.best["step"] == 0
    kept = riav_core.load_model(tmp_path / "out.pt").state_dict()
    trained = result.trainer.model.state_dict()
    changed = [k for k in start if start[k].is_floating_point() and not torch.equal(start[k], trained[k])]
    assert changed and not any(k.startswith("depth.feature_extractor.") for k in changed)   # F-Net frozen
    for key in changed:
        assert torch.allclose(kept[key], start[key].half().float(), atol=1e-3)             # the start's (fp16)


def test_the_output_holds_the_best_or_the_latest_weights_never_worse_than_the_start():
    # Validation scores (lower is better) of the start, then of three later checkpoints.
    scores = [0.100, 0.090, 0.095, 0.120]
    for choice, expected_kept in (("best", [0.100, 0.090, 0.090, 0.090]), ("latest", [0.100, 0.090, 0.095, 0.095]),
                                  ("average", [0.100, 0.090, 0.095, 0.095])):  # scores of the averages
        kept, start, history = None, None, []
        for score in scores:
            if replaces_output(choice, score, kept, start):
                kept = score
            start = scores[0] if start is None else start
            history.append(kept)
        assert history == expected_kept, choice
    assert not replaces_output("latest", math.nan, 0.09, 0.10) and not replaces_output("best", math.inf, 0.09, 0.1)
    assert replaces_output("latest", 0.10, 0.09, 0.10)               # equal to the start still counts as no worse
    with pytest.raises(ValueError, match="output_choice"):
        FinetuneConfig(output_choice="newest")


@pytest.mark.slow
def test_average_output_is_the_mean_of_the_weights_validated_since_average_start(sequence, tmp_path,
                                                                                single_torch_thread):
    """--keep average: from step 2 of 4 on, each validation also scores the running mean of the weights of the
    validations so far; the output holds the newest mean that scores no worse than the start."""
    config = FinetuneConfig(out_dir=str(tmp_path / "run"), output=str(tmp_path / "out.pt"), steps=4, lr=1e-3,
                            iters=1, val_iters=1, val_fraction=0.3, val_max_samples=2, checkpoint_every=1,
                            supervision="self_supervised", color_augment=False, trainable="no_features",
                            output_choice="average")
    assert config.average_start == 0.5
    result = prepare([dataclasses.replace(sequence, depth=None)], config)   # chosen by the photometric error
    trainer = result.trainer
    start = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    weights_at = {}
    trainer.on_step = lambda row: weights_at.update({trainer.step: {k: v.detach().clone().float() for k, v in
                                                                    trainer.model.state_dict().items()}})
    trainer.run()
    rows = trainer.validations
    assert [r["step"] for r in rows] == [0, 1, 2, 3, 4]
    assert ["average" in r for r in rows] == [False, False, True, True, True]
    assert [r["average"]["averaged_checkpoints"] for r in rows[2:]] == [1, 2, 3]
    # The rule, applied here to the recorded scores: before step 2 as "latest", then the averages.
    candidates = [rows[0], rows[1]] + [r["average"] for r in rows[2:]]
    kept_step = max(c["step"] for c in candidates if c["photometric"] <= rows[0]["photometric"])
    assert result.best["step"] == kept_step
    kept = riav_core.load_model(tmp_path / "out.pt").state_dict()
    if kept_step >= 2:
        expected = {k: torch.stack([weights_at[s][k] for s in range(2, kept_step + 1)]).mean(0) for k in start}
    else:
        expected = {k: (start if kept_step == 0 else weights_at[1])[k].float() for k in start}
    for key, value in expected.items():
        if value.is_floating_point():
            assert torch.allclose(kept[key].float(), value, atol=1e-5, rtol=1e-3), key  # float16 file
    averaged_file = riav_core.load_model(tmp_path / "run" / "model_averaged.pt").state_dict()
    mean_all = {k: torch.stack([weights_at[s][k] for s in (2, 3, 4)]).mean(0) for k in start}
    floats = [k for k in start if start[k].is_floating_point()]
    assert all(torch.allclose(averaged_file[k].float(), mean_all[k], atol=1e-5, rtol=1e-3) for k in floats)
    # The mean is told apart from the last weights at this tolerance (so the checks above can fail).
    assert not all(torch.allclose(weights_at[4][k], mean_all[k], atol=1e-5, rtol=1e-3) for k in floats)
    with pytest.raises(ValueError, match="step budget"):
        FinetuneConfig(output_choice="average", steps=10**9, max_minutes=5.0)


def test_auto_keeps_the_best_depth_and_the_latest_photometric(sequence, tmp_path):
    common = dict(out_dir=str(tmp_path / "run"), output=str(tmp_path / "out.pt"), steps=1, val_fraction=0.3)
    supervised = prepare([sequence], FinetuneConfig(**common, supervision="supervised"))
    assert (supervised.trainer.criterion, supervised.trainer.output_choice) == ("abs_rel", "best")
    bare = dataclasses.replace(sequence, depth=None)
    photometric = prepare([bare], FinetuneConfig(**common, supervision="self_supervised"), overwrite=True)
    assert (photometric.trainer.criterion, photometric.trainer.output_choice) == ("photometric", "latest")
    chosen = prepare([sequence], FinetuneConfig(**common, supervision="supervised", output_choice="latest"),
                     overwrite=True)
    assert chosen.trainer.output_choice == "latest"


def test_crawler_triplets_are_added_before_the_tail_only(sequence):
    from riav_core.data.datasets import training_triplets

    config = FinetuneConfig(val_fraction=0.3)
    plain, val = build_samples([sequence], config)
    both, _ = build_samples([sequence], dataclasses.replace(config, crawler_samples=True))
    first_held = min(row[1] for row in val)
    crawler = [row for row in training_triplets(sequence.cam_to_world) if max(row) < first_held]
    assert crawler and both == plain + [(0, *row) for row in crawler]


@pytest.mark.parametrize("scale_augment", [None, True], ids=["default", "scale_augment"])
def test_supervised_fine_tuning_keeps_the_recorded_metric_scale_unless_asked(sequence, tmp_path, scale_augment,
                                                                           single_torch_thread):
    asked = {} if scale_augment is None else {"scale_augment": scale_augment}
    config = FinetuneConfig(out_dir=str(tmp_path / "run"), output=str(tmp_path / "out.pt"), height=32, width=64,
                            steps=1, iters=1, val_iters=1, supervision="supervised", color_augment=False, **asked)
    trainer = prepare([sequence], config).trainer
    sample = trainer.dataset[0]
    with torch.no_grad():
        trainer._loss({k: v[None] for k, v in sample.items()})
    seen, _ = trainer._last
    valid = sample["depth"][None] > 0
    ratio = seen["depth"][valid] / sample["depth"][None][valid]
    translation = sample["cam_to_world"][None, :, :3, 3]
    if not scale_augment:
        assert torch.equal(seen["depth"], sample["depth"][None])
        assert torch.equal(seen["cam_to_world"], sample["cam_to_world"][None])
    else:                       # the whole world × one factor s: depths and camera positions alike
        s = float(ratio[0])
        assert s != pytest.approx(1.0, abs=1e-3) and 0.66 <= s <= 1.5
        assert ratio.tolist() == pytest.approx([s] * ratio.numel(), rel=1e-5)
        assert seen["cam_to_world"][..., :3, 3].flatten().tolist() == pytest.approx(
            (translation * s).flatten().tolist(), rel=1e-5, abs=1e-6)


def test_lr_milestones_of_a_time_limited_run_are_refused():
    with pytest.raises(ValueError, match="step budget"):
        FinetuneConfig(lr_milestones=(0.5,), steps=10**9, max_minutes=5.0)
    assert FinetuneConfig(lr_milestones=(0.5,), steps=400).lr_milestones == (0.5,)


def test_frozen_modules_keep_their_batchnorm_statistics_in_train_mode():
    torch.manual_seed(0)
    frozen, trained = torch.nn.BatchNorm2d(3), torch.nn.BatchNorm2d(3)
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 3, 1), frozen, trained)
    for parameter in frozen.parameters():
        parameter.requires_grad_(False)
    train_mode_except_frozen(model)
    assert model.training and model[0].training and trained.training and not frozen.training
    model(torch.randn(2, 3, 4, 4) * 5 + 3)
    assert torch.equal(frozen.running_mean, torch.zeros(3)) and torch.equal(frozen.running_var, torch.ones(3))
    assert not torch.equal(trained.running_mean, torch.zeros(3))   # the learning module's statistics move
