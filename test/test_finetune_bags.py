"""riav-finetune on a tiny recorded bag: the node's samples, both objectives learning, round trip, resume, SIGTERM."""
from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import riav_core
from riav_core import keyframes
from riav_core.data import synthetic
from riav_core.train.finetune import FinetuneConfig, prepare
from riav_core.train.trainer import TRAIN_STATE_FORMAT
from riav_ros.tools import finetune as cli
from riav_ros.tools.demo import DEMO_TOPICS, START_NS, make_demo_bag
from riav_ros.pipeline.params import NodeParams

SEED, FRAMES, FPS, WIDTH, HEIGHT = 10**6 + 5001, 45, 15.0, 96, 64
PARAMS = NodeParams(inference_width=WIDTH, inference_height=HEIGHT, gru_iters=1)
SELF_SUPERVISED = dataclasses.replace(DEMO_TOPICS, gt_depth=None)


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return make_demo_bag(tmp_path_factory.mktemp("bag") / "tiny.mcap", seed=SEED, frames=FRAMES, width=WIDTH,
                         height=HEIGHT, fps=FPS).path


@pytest.fixture(scope="module")
def model():
    return riav_core.load_model()


def _stamp(frame: int) -> float:
    return (START_NS + int(round(frame * 1e9 / FPS))) / 1e9


def test_bag_samples_are_the_nodes_keyframe_jobs(bag, model):
    sequence, samples = cli.read_bag_samples(bag, DEMO_TOPICS, PARAMS, model)
    _, poses = synthetic.sequence_poses(SEED, FRAMES, FPS)
    expected = [(ref, *meas) for ref, meas in keyframes.simulate(poses.double().numpy(), 2)]
    assert len(expected) >= 5
    got = [tuple(sequence.stamps[i] for i in row) for row in sequence.samples]
    assert got == [tuple(pytest.approx(_stamp(f), abs=1e-6) for f in row) for row in expected]
    assert sequence.images.shape[1:] == (HEIGHT, WIDTH, 3)
    references = {row[0] for row in sequence.samples}
    assert all(np.isfinite(sequence.depth[i]).all() and (sequence.depth[i] > 0).mean() > 0.9 for i in references)
    assert samples.ground_truth.messages == FRAMES and samples.ground_truth.errors == 0


def _objective(trainer) -> float:
    """The training loss over every training sample, without augmentation or an optimiser step."""
    with torch.no_grad():
        return float(np.mean([trainer._loss({k: v[None] for k, v in trainer.dataset[i].items()})[0].item()
                              for i in range(len(trainer.dataset))]))


@pytest.mark.slow
@pytest.mark.parametrize("topics", [SELF_SUPERVISED, DEMO_TOPICS], ids=["self_supervised", "supervised"])
def test_loss_decreases_on_a_tiny_bag(bag, model, topics, tmp_path, single_torch_thread):
    sequence, _ = cli.read_bag_samples(bag, topics, PARAMS, model)
    config = FinetuneConfig(out_dir=str(tmp_path / "run"), output=str(tmp_path / "out.pt"), height=HEIGHT,
                            width=WIDTH, steps=3, lr=1e-4, iters=1, val_iters=1, val_fraction=0.5,
                            color_augment=False, scale_augment=False, checkpoint_every=100)
    result = prepare([sequence], config)
    assert result.supervised == (topics.gt_depth is not None)
    before = _objective(result.trainer)
    result.trainer.run()
    assert _objective(result.trainer) < 0.97 * before


def _run_cli(bag: Path, output: Path, *extra: str) -> int:
    return cli.main([str(bag), "-o", str(output), "--size", f"{WIDTH}x{HEIGHT}", "-p", "gru_iters:=1",
                     "--train-iters", "1", "--val-fraction", "0.3", "--threads", "1", "-q", *extra])


def _state(run_dir: Path) -> dict:
    return torch.load(run_dir / "last.pt", map_location="cpu", weights_only=True)


@pytest.mark.slow
def test_sigterm_saves_then_the_same_command_resumes_and_the_output_round_trips(bag, tmp_path,
                                                                                 single_torch_thread):
    output, run_dir = tmp_path / "tuned.pt", tmp_path / "tuned.run"
    proc = subprocess.Popen(
        [str(Path(sys.executable).with_name("riav-finetune")), str(bag), "-o", str(output), "--size",
         f"{WIDTH}x{HEIGHT}", "-p", "gru_iters:=1", "--train-iters", "1", "--val-fraction", "0.3", "--steps", "100000",
         "--threads", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + 300
    while not any("validation at step 0" in line for line in lines) and time.monotonic() < deadline:
        assert proc.poll() is None, "".join(lines)
        time.sleep(0.5)
    assert output.exists(), "".join(lines)                             # the start's validation wrote the output
    time.sleep(1.0)                                                    # into the training steps
    proc.send_signal(signal.SIGTERM)
    try:
        assert proc.wait(120) == 130, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(5)
    state = _state(run_dir)
    stopped = state["step"]
    assert state["format"] == TRAIN_STATE_FORMAT and [v["step"] for v in state["finetune"]["validations"]] == [0]

    assert _run_cli(bag, output, "--steps", str(stopped + 2)) == 0    # the same command again: resumes
    state = _state(run_dir)
    assert state["step"] == stopped + 2
    assert [v["step"] for v in state["finetune"]["validations"]] == [0, stopped + 2]
    log_steps = [int(line.split(",")[0]) for line in (run_dir / "log.csv").read_text().splitlines()[1:]]
    assert log_steps[-1] == stopped + 2 and len(set(log_steps)) == len(log_steps)
    # Round trip: load_model reads the output, and it validates as the run recorded (fp16 weights).
    tuned = riav_core.load_model(output)
    assert (tuned.config.train_width, tuned.config.train_height) == (WIDTH, HEIGHT)
    best = state["finetune"]["best"]
    sequence, _ = cli.read_bag_samples(bag, SELF_SUPERVISED, PARAMS, tuned)
    again = prepare([sequence], FinetuneConfig(init_checkpoint=str(output), out_dir=str(tmp_path / "check"),
                                               output=str(tmp_path / "check.pt"), height=HEIGHT, width=WIDTH,
                                               iters=1, val_iters=1, val_fraction=0.3))
    assert again.trainer.validate()["photometric"] == pytest.approx(best["photometric"], rel=2e-3)
    # A file the tool did not write is never replaced.
    foreign = tmp_path / "foreign.pt"
    foreign.write_bytes(b"keep")
    assert _run_cli(bag, foreign, "--steps", "1") == 1 and foreign.read_bytes() == b"keep"


def test_progress_line_shows_loss_and_eta():
    import io

    times = iter([100.0, 110.0, 110.0, 112.0])
    stream = io.StringIO()
    bar = cli.TrainingProgress(stream, first_step=0, steps=10, minutes=None, clock=lambda: next(times))
    bar({"step": 1, "loss": 0.5, "seconds": 10.0})      # t = 110 s: 1 step in 10 s, 9 left
    bar({"step": 2, "loss": 0.3, "seconds": 2.0})       # t = 112 s: within 10 s of the last line, not printed
    assert stream.getvalue() == ("finetune step 1/10 | loss 0.5000 (mean of last 1) | 10.0 s/step | "
                                 "ETA 1.5 min\n")
    timed = cli.TrainingProgress(io.StringIO(), first_step=0, steps=None, minutes=1.0,
                                 clock=iter([130.0, 145.0]).__next__)
    assert timed.eta_s(3) == pytest.approx(45.0)        # 15 s of a 1-minute budget used


@pytest.mark.slow
def test_lr_milestones_halve_the_rate_at_their_fraction_of_the_steps(bag, tmp_path, single_torch_thread):
    output = tmp_path / "decayed.pt"
    assert _run_cli(bag, output, "--steps", "4", "--lr", "1e-4", "--lr-milestones", "0.5") == 0
    state = _state(tmp_path / "decayed.run")
    assert state["step"] == 4
    # Step 4 of 4 is past the milestone at 2: 1e-4 halved once.
    rates = [group["lr"] for group in state["optimizer"]["param_groups"]]
    assert rates == pytest.approx([5e-5] * len(rates))


@pytest.mark.parametrize("extra", [["--steps", "4", "--lr-milestones", "1.5"], ["--steps", "4", "--lr-milestones",
                                   "half"], ["--minutes", "1", "--lr-milestones", "0.5"]],
                         ids=["beyond_the_run", "not_a_number", "without_steps"])
def test_lr_milestones_are_fractions_of_a_step_budget(extra, capsys):
    with pytest.raises(SystemExit) as stopped:
        cli._parse_args(["bag.mcap", "-o", "out.pt", *extra])
    assert stopped.value.code == 2 and "--lr-milestones" in capsys.readouterr().err
