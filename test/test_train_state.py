"""The training state last.pt: a resume restores it, and a file that would run code when unpickled is refused."""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest
import torch

from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
from riav_core.train.run_state import RunStateError
from riav_core.train.trainer import TrainConfig, Trainer

pytestmark = pytest.mark.usefixtures("single_torch_thread")


class _MakesADirectoryWhenUnpickled:
    """Stands for a planted object: unpickling it calls os.mkdir(marker), a visible side effect."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.mkdir, (str(self.marker),)


def _config(out_dir: Path, resume: bool) -> TrainConfig:
    return TrainConfig(variant="base", height=32, width=32, iters=1, steps=5, out_dir=str(out_dir),
                       preview_every=0, checkpoint_every=1000, resume=resume, color_augment=False,
                       scale_augment=False)


@pytest.fixture(scope="module")
def data() -> SyntheticDataset:
    return SyntheticDataset([5], SyntheticDatasetConfig(num_frames=30, samples_per_sequence=1,
                                                        sample=SampleConfig(height=32, width=32)))


@pytest.mark.slow
def test_resume_restores_the_saved_state_and_a_planted_object_in_last_pt_is_refused(tmp_path, data):
    trainer = Trainer(_config(tmp_path, resume=False), dataset=data)
    trainer.step = 3
    with torch.no_grad():
        next(trainer.model.parameters()).add_(0.25)  # weights that differ from a fresh build
    trainer.save()
    resumed = Trainer(_config(tmp_path, resume=True), dataset=data)
    assert resumed.step == 3
    for name, value in trainer.model.state_dict().items():
        assert torch.equal(resumed.model.state_dict()[name], value), name

    marker = tmp_path / "code_ran"
    state = torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=True)
    state["train_config"] = {"note": _MakesADirectoryWhenUnpickled(marker)}
    torch.save(state, tmp_path / "last.pt")
    with pytest.raises(ValueError, match="refusing to load"):
        Trainer(_config(tmp_path, resume=True), dataset=data)
    assert not marker.exists()


@pytest.mark.slow
def test_a_resume_under_another_configuration_is_refused_naming_the_field_and_a_new_budget_resumes(tmp_path, data):
    first = Trainer(_config(tmp_path, resume=False), dataset=data)
    first.step = 2
    first.save()
    other_lr = dataclasses.replace(_config(tmp_path, resume=True), lr=3e-4)
    with pytest.raises(RunStateError, match=r"lr: 0\.0001 there, 0\.0003 now") as refused:
        Trainer(other_lr, dataset=data)
    assert "another out_dir" in str(refused.value)
    other_size = dataclasses.replace(_config(tmp_path, resume=True), height=64, variant="full")
    with pytest.raises(RunStateError, match="variant: 'base' there, 'full' now; height: 32 there, 64 now"):
        Trainer(other_size, dataset=data)
    # A sitting may change its budget, threads and reporting: those resume.
    longer = dataclasses.replace(_config(tmp_path, resume=True), steps=9, max_minutes=30.0, num_threads=1,
                                 log_every=1)
    assert Trainer(longer, dataset=data).step == 2
    # Starting over in the same out_dir stays possible.
    assert Trainer(dataclasses.replace(other_lr, resume=False), dataset=data).step == 0
