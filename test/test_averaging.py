"""Weight averaging (SWA): the offline averager, its command line and the trainer's running average."""
from __future__ import annotations

import torch

from riav_core import CheckpointError, build_model, load_model, save_checkpoint
from riav_core.train.averaging import WeightAverage, average_checkpoints, main as average_main

KEY = "depth.cnet.conv1.weight"


def _perturbed(seed: int, scale: float = 0.05):
    """A base model whose floating-point tensors are shifted by seeded noise, and whose step counters differ."""
    model = build_model("base")
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, value in model.state_dict().items():
            if value.is_floating_point():
                value.add_(scale * torch.randn(value.shape, generator=generator))
            else:
                value.fill_(seed)
    return model


def test_running_mean_equals_the_mean_of_all_states():
    states = [_perturbed(seed).state_dict() for seed in (1, 2, 3)]
    average = WeightAverage()
    for state in states:
        average.add(state)
    mean = average.state_dict()
    assert average.count == 3
    running_var = next(k for k in mean if k.endswith("running_var"))
    for key in (KEY, running_var):
        expected = torch.stack([s[key] for s in states]).mean(0)
        assert torch.allclose(mean[key], expected, atol=1e-6), key
    integer_keys = [k for k, v in states[0].items() if not v.is_floating_point()]
    assert integer_keys and all(int(mean[k].flatten()[0]) == 3 for k in integer_keys)   # the last one added


def test_mismatched_states_are_refused():
    average = WeightAverage()
    average.add(build_model("base").state_dict())
    try:
        average.add(build_model("full").state_dict())
    except CheckpointError as exc:
        assert "different keys" in str(exc)
    else:
        raise AssertionError("a full model's state was averaged into a base model's")
    try:
        WeightAverage().state_dict()
    except ValueError:
        pass
    else:
        raise AssertionError("an empty average returned a state")


def test_checkpoints_average_through_float16_files_and_the_cli(tmp_path):
    models = [_perturbed(seed) for seed in (4, 5)]
    paths = [save_checkpoint(m, tmp_path / f"step{i}.pt", metadata={"steps": 10 * (i + 1)})
             for i, m in enumerate(models)]
    halves = [load_model(p).state_dict()[KEY].float() for p in paths]    # what the float16 files hold
    averaged = average_checkpoints(paths)
    assert torch.allclose(averaged.state_dict()[KEY], (halves[0] + halves[1]) / 2, atol=1e-6)

    out = tmp_path / "averaged.pt"
    assert average_main([str(p) for p in paths] + ["--out", str(out), "--note", "test"]) == 0
    raw = torch.load(out, map_location="cpu", weights_only=True)
    assert raw["metadata"]["averaged_steps"] == [10, 20] and raw["metadata"]["note"] == "test"
    reloaded = load_model(out).state_dict()[KEY]
    assert torch.allclose(reloaded, averaged.state_dict()[KEY], atol=1e-3)   # float16 rounding only
    assert not torch.allclose(reloaded, halves[0], atol=1e-3)


def test_checkpoints_of_other_models_are_refused_by_the_cli(tmp_path, capsys):
    first = save_checkpoint(build_model("base"), tmp_path / "a.pt")
    second = save_checkpoint(build_model("base", min_depth=0.4), tmp_path / "b.pt")
    assert average_main([str(first), str(second), "--out", str(tmp_path / "c.pt")]) == 2
    assert "min_depth" in capsys.readouterr().err and not (tmp_path / "c.pt").exists()


def test_the_trainer_averages_its_checkpoints_from_average_start_on_and_resumes_the_average(tmp_path):
    from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
    from riav_core.train.trainer import TrainConfig, Trainer

    class RecordingTrainer(Trainer):
        """Keeps a copy of the weights at every checkpoint, to check the average against."""
        def save(self) -> None:
            self.saved = getattr(self, "saved", {})
            self.saved[self.step] = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
            super().save()

    data = SyntheticDataset([7], SyntheticDatasetConfig(num_frames=60, samples_per_sequence=4,
                                                        sample=SampleConfig(height=64, width=64)))
    config = TrainConfig(objective="matching", height=64, width=64, steps=4, lr=1e-3, out_dir=str(tmp_path),
                         preview_every=0, checkpoint_every=1, resume=False, log_every=1, average_start=0.5)
    trainer = RecordingTrainer(config, dataset=data)
    trainer.run()
    trained = next(k for k in trainer.saved[4] if k.startswith("depth.feature") and k.endswith("weight"))
    assert sorted(trainer.saved) == [1, 2, 3, 4]
    expected = torch.stack([trainer.saved[step][trained] for step in (2, 3, 4)]).mean(0)   # steps >= 0.5 * 4
    written = torch.load(tmp_path / "model_averaged.pt", map_location="cpu", weights_only=True)
    assert written["metadata"]["averaged_checkpoints"] == 3 and written["metadata"]["steps"] == 4
    assert torch.allclose(load_model(tmp_path / "model_averaged.pt").state_dict()[trained], expected, atol=1e-3)
    assert not torch.allclose(expected, trainer.saved[4][trained], atol=1e-4)     # the average is not the last

    resumed = Trainer(TrainConfig(**{**config.__dict__, "resume": True, "steps": 6}), dataset=data)
    assert resumed.average.count == 3 and resumed._averaged_step == 4
    resumed.run()
    written = torch.load(tmp_path / "model_averaged.pt", map_location="cpu", weights_only=True)
    assert written["metadata"]["averaged_checkpoints"] == 5 and written["metadata"]["steps"] == 6


def test_average_start_must_be_a_fraction():
    from riav_core.train.trainer import TrainConfig

    for bad in (-0.1, 1.5):
        try:
            TrainConfig(average_start=bad)
        except ValueError as exc:
            assert "average_start" in str(exc)
        else:
            raise AssertionError(f"average_start={bad} was accepted")
    assert TrainConfig.from_dict({"average_start": None}).average_start is None
