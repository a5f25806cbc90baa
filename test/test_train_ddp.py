"""Training as a process: torchrun with two DDP processes over gloo on the CPU, and a clean stop on SIGTERM."""
from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from riav_core import load_model


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_torchrun_two_processes_train_and_checkpoint(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "riav_core.train.cli", "-s", "variant=base", "-s", "height=64", "-s", "width=64", "-s", "iters=2",
           "-s", "steps=2", "-s", "log_every=1", "-s", f"out_dir={tmp_path}", "-s", "preview_every=0",
           "-s", "num_threads=1", "-s", "synthetic_frames=60", "-s", "resume=false"]
    # Own process group, so a hung rendezvous cannot leave worker processes behind.
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, stderr[-2000:]
    assert stdout.count("riav-train: base at 64x64") == 2                 # both ranks started
    rows = list(csv.DictReader(Path(tmp_path, "log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2]                       # only rank 0 logs
    assert load_model(tmp_path / "model.pt").variant == "base"


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_sigterm_stops_training_cleanly_and_saves_state(tmp_path):
    """A background job cannot be Ctrl-C'd (it ignores SIGINT); SIGTERM must still leave a resumable state: the
    step in flight finishes and is logged, then last.pt and model.pt are saved at that step, exit 130."""
    from riav_core.train.trainer import load_train_state

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "riav_core.train.cli", "-s", "objective=matching", "-s", "height=64",
           "-s", "width=64", "-s", "steps=100000", "-s", "log_every=1", "-s", f"out_dir={tmp_path}",
           "-s", "preview_every=0", "-s", "checkpoint_every=100000", "-s", "num_threads=1",
           "-s", "synthetic_frames=60"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        while not (line := proc.stdout.readline()).startswith("step=1 "):
            assert line, proc.stderr.read()[-2000:]
        proc.send_signal(signal.SIGTERM)
        rest, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, stderr[-2000:]
    logged = [int(text.split()[0].removeprefix("step=")) for text in [line, *rest.splitlines()]
              if text.startswith("step=")]
    assert logged == list(range(1, len(logged) + 1))              # every completed step logged once
    state = load_train_state(tmp_path / "last.pt")                # torch.load(..., weights_only=True)
    assert state["step"] == len(logged)                          # saved at the step it stopped, not a checkpoint's
    assert [int(r["step"]) for r in csv.DictReader(Path(tmp_path, "log.csv").open())] == logged
    assert f"stopped by SIGTERM after step {len(logged)}" in stderr
    assert load_model(tmp_path / "model.pt").variant == "full"
