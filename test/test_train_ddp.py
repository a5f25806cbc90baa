"""Training under torchrun: two processes, DistributedDataParallel over gloo on the CPU, two steps."""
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
