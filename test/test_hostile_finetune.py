"""Fine-tuning against a hostile or stale work directory: no code from it runs, another run is never resumed,
and no write goes through a planted link or leaves half a file."""
from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import riav_core
from riav_core.atomic_file import torch_save_atomically
from riav_core.data import synthetic
from riav_core.export import file_sha256
from riav_core.train.finetune import FinetuneConfig, PosedSequence, RunStateError, prepare
from riav_core.train.trainer import TRAIN_STATE_FORMAT, load_train_state
from riav_ros.tools import finetune as cli
from riav_ros.tools.demo import make_demo_bag

pytestmark = pytest.mark.usefixtures("single_torch_thread")

WIDTH, HEIGHT = 96, 64


class _TouchesWhenUnpickled:
    """A planted object: unpickling it calls Path.touch(marker), a side effect a test can see."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return pathlib.Path.touch, (pathlib.Path(self.marker),)


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return make_demo_bag(tmp_path_factory.mktemp("bag") / "tiny.mcap", seed=10**6 + 5002, frames=30, width=WIDTH,
                         height=HEIGHT, fps=15.0).path


@pytest.fixture(scope="module")
def sequence() -> PosedSequence:
    seq = synthetic.make_sequence(10**6 + 5003, 30, HEIGHT, WIDTH, fps=15.0)
    images = (seq.images * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return PosedSequence(images, seq.K.double().numpy(), seq.cam_to_world.double().numpy(), name="seed")


def _run_cli(bag: Path, output: Path, checkpoint: Path, *extra: str) -> int:
    return cli.main([str(bag), "-o", str(output), "--checkpoint", str(checkpoint), "--size", f"{WIDTH}x{HEIGHT}",
                     "-p", "gru_iters:=1", "--train-iters", "1", "--val-fraction", "0.3", "--threads", "1", "-q",
                     *extra])


def _config(tmp_path: Path, checkpoint: Path, **changes) -> FinetuneConfig:
    return FinetuneConfig(**{**dict(init_checkpoint=str(checkpoint), out_dir=str(tmp_path / "run"),
                                    output=str(tmp_path / "out.pt"), height=HEIGHT, width=WIDTH, steps=1, iters=1,
                                    val_iters=1, val_fraction=0.3, val_max_samples=1, color_augment=False,
                                    supervision="self_supervised"), **changes})


def _plant(kind: str, path: Path, marker: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "torch_save":      # a training state with one object more
        torch.save({"format": TRAIN_STATE_FORMAT, "step": 7, "note": _TouchesWhenUnpickled(marker)}, path)
    elif kind == "bare_pickle":   # torch.load's legacy format: a plain pickle stream
        path.write_bytes(pickle.dumps({"format": TRAIN_STATE_FORMAT, "note": _TouchesWhenUnpickled(marker)}, protocol=2))
    else:                         # no torch file at all
        path.write_bytes(b"PK\x03\x04 cut short")


@pytest.mark.parametrize("kind", ["torch_save", "bare_pickle", "garbage"])
def test_a_planted_last_pt_runs_no_code_and_the_work_dir_is_refused(kind, bag, tiny_checkpoint, tmp_path, capsys):
    marker = tmp_path / "MARKER"
    if kind != "garbage":         # the payload is live: loading it the unsafe way does create the marker
        _plant(kind, tmp_path / "probe.pt", marker)
        with contextlib.suppress(Exception):   # the legacy reader fails after unpickling the payload
            torch.load(tmp_path / "probe.pt", weights_only=False)
        assert marker.exists()
        marker.unlink()
    run_dir = tmp_path / "out.run"
    _plant(kind, run_dir / "last.pt", marker)
    planted = (run_dir / "last.pt").read_bytes()
    status = _run_cli(bag, tmp_path / "out.pt", tiny_checkpoint, "--steps", "1")
    err = capsys.readouterr().err
    assert not marker.exists()
    assert status == 2
    assert "cannot be resumed" in err and "--overwrite" in err and "Traceback" not in err
    assert (run_dir / "last.pt").read_bytes() == planted and not (tmp_path / "out.pt").exists()
    with pytest.raises(ValueError, match="refusing to load|cannot read"):
        load_train_state(run_dir / "last.pt")
    assert not marker.exists()


@pytest.mark.slow
def test_the_cli_resumes_only_its_own_run_and_overwrite_starts_afresh(bag, tiny_checkpoint, tmp_path, capsys):
    output, run_dir = tmp_path / "tuned.pt", tmp_path / "tuned.run"
    assert _run_cli(bag, output, tiny_checkpoint, "--steps", "2") == 0
    written = output.read_bytes()
    assert torch.load(output, weights_only=True)["metadata"]["finetuned_from"] == str(tiny_checkpoint)
    state_bytes = (run_dir / "last.pt").read_bytes()

    # Another start checkpoint (different weights) or another bag: refused, naming what differs; nothing written.
    other = tmp_path / "other.pt"
    model = riav_core.load_model(tiny_checkpoint)
    with torch.no_grad():
        next(model.parameters()).add_(0.5)
    riav_core.save_checkpoint(model, other)
    copied_bag = tmp_path / "copy.mcap"
    shutil.copyfile(bag, copied_bag)
    capsys.readouterr()
    for args, named in (((bag, output, other), "start checkpoint (sha256)"), ((copied_bag, output, tiny_checkpoint), "bags"),
                        ((bag, output, tiny_checkpoint, "--lr", "3e-4"), "lr")):
        assert _run_cli(*args[:3], "--steps", "3", *args[3:]) == 2
        err = capsys.readouterr().err
        assert f"{named}:" in err and "another configuration" in err and "Traceback" not in err
        assert output.read_bytes() == written and (run_dir / "last.pt").read_bytes() == state_bytes

    # The same start under another path is the same run: it resumes to the new total.
    copied = tmp_path / "same_weights.pt"
    shutil.copyfile(tiny_checkpoint, copied)
    assert _run_cli(bag, output, copied, "--steps", "3") == 0
    assert load_train_state(run_dir / "last.pt")["step"] == 3
    assert torch.load(output, weights_only=True)["metadata"]["finetuned_from_sha256"] == file_sha256(copied)

    # --overwrite starts afresh: a new state and log, the other checkpoint recorded; foreign files stay.
    (run_dir / "notes.txt").write_text("mine")
    assert _run_cli(bag, output, other, "--steps", "1", "--overwrite") == 0
    state = load_train_state(run_dir / "last.pt")
    assert state["step"] == 1 and [v["step"] for v in state["finetune"]["validations"]] == [0, 1]
    logged = [int(line.split(",")[0]) for line in (run_dir / "log.csv").read_text().splitlines()[1:]]
    assert logged == [1]
    assert (run_dir / "notes.txt").read_text() == "mine"
    metadata = torch.load(output, weights_only=True)["metadata"]
    assert (metadata["finetuned_from"], metadata["finetuned_from_sha256"]) == (
        str(other), file_sha256(other))


@pytest.mark.slow
def test_prepare_resumes_the_same_run_and_refuses_another(sequence, tiny_checkpoint, tmp_path):
    first = prepare([sequence], _config(tmp_path, tiny_checkpoint))
    first.trainer.step = 3
    first.trainer.save()
    again = prepare([sequence], _config(tmp_path, tiny_checkpoint, steps=5))
    assert again.trainer.step == 3                                            # a new budget is the same run
    brighter = dataclasses.replace(sequence, images=np.minimum(sequence.images.astype(np.int16) + 1, 255)
                                   .astype(np.uint8))
    refusals = {"lr: 0.0001 there, 0.001 now": ([sequence], _config(tmp_path, tiny_checkpoint, lr=1e-3)),
                "training data": ([brighter], _config(tmp_path, tiny_checkpoint)),
                "output": ([sequence], _config(tmp_path, tiny_checkpoint, output=str(tmp_path / "o2.pt")))}
    for named, (sequences, config) in refusals.items():
        with pytest.raises(RunStateError, match="another configuration") as refused:
            prepare(sequences, config)
        assert named in str(refused.value)
    with pytest.raises(RunStateError, match="bags: not recorded there"):    # the caller's own identity entries
        prepare([sequence], _config(tmp_path, tiny_checkpoint), source={"bags": ["/b.mcap"]})
    (tmp_path / "run" / "notes.txt").write_text("mine")
    fresh = prepare([sequence], _config(tmp_path, tiny_checkpoint, lr=1e-3), overwrite=True)
    assert fresh.trainer.step == 0 and not (tmp_path / "run" / "last.pt").exists()
    assert (tmp_path / "run" / "notes.txt").read_text() == "mine"
    with pytest.raises(RunStateError, match="holds no fine-tuning run"):       # a foreign directory
        prepare([sequence], _config(tmp_path, tiny_checkpoint))


@pytest.mark.slow
def test_no_write_follows_a_planted_symlink(sequence, tiny_checkpoint, tmp_path):
    result = prepare([sequence], _config(tmp_path, tiny_checkpoint))
    run_dir = tmp_path / "run"
    victims = {}
    for link in (tmp_path / "out.pt.tmp", run_dir / "last.pt.tmp", run_dir / "model.pt"):
        victim = tmp_path / f"victim_{link.name}"
        victim.write_bytes(b"keep me")
        link.symlink_to(victim)
        victims[link] = victim
    result.trainer.run()
    for link, victim in victims.items():
        assert victim.read_bytes() == b"keep me", link
    assert not (run_dir / "model.pt").is_symlink()
    assert riav_core.load_model(run_dir / "model.pt").variant == "base"
    assert riav_core.load_model(tmp_path / "out.pt").variant == "base"


def test_a_failed_checkpoint_write_leaves_the_old_file_whole(tiny_checkpoint, tmp_path):
    path = tmp_path / "model.pt"
    shutil.copyfile(tiny_checkpoint, path)
    before = path.read_bytes()
    model = riav_core.load_model(tiny_checkpoint)
    with pytest.raises(Exception):   # a lambda cannot be pickled: the write fails after it began
        riav_core.save_checkpoint(model, path, metadata={"note": lambda: None})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]   # no temporary file left behind
    torch_save_atomically({"a": torch.ones(2)}, path)
    assert torch.equal(torch.load(path, weights_only=True)["a"], torch.ones(2))
    assert (path.stat().st_mode & 0o777) == 0o666 & ~_umask()           # as open() would create it


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_a_temporary_file_a_killed_run_left_is_no_foreign_content(sequence, tiny_checkpoint, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    left = run_dir / ".last.pt.k1ll3d.tmp"            # what a kill -9 during the first save leaves
    left.write_bytes(b"half")
    prepare([sequence], _config(tmp_path, tiny_checkpoint))             # starts, as in an empty directory
    (run_dir / "notes.tmp").write_text("mine")                           # not a run file's temporary name
    with pytest.raises(RunStateError, match="holds no fine-tuning run"):
        prepare([sequence], _config(tmp_path, tiny_checkpoint))
    prepare([sequence], _config(tmp_path, tiny_checkpoint), overwrite=True)
    assert sorted(p.name for p in run_dir.iterdir()) == ["notes.tmp"]
