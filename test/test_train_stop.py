"""riav-train stopped by a signal: the optimiser step in flight finishes, last.pt and model.pt are saved, exit 130."""
from __future__ import annotations

import csv
import signal

import pytest
import torch
from torch.optim.optimizer import register_optimizer_step_pre_hook

from riav_core import load_model
from riav_core.train import cli
from riav_core.stop_signal import INTERRUPTED_EXIT_CODE
from riav_core.train.trainer import load_train_state

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def _tiny_run(out_dir) -> list[str]:
    return ["-s", "variant=base", "-s", "height=32", "-s", "width=32", "-s", "iters=1", "-s", "steps=50",
            "-s", "synthetic_frames=30", "-s", "log_every=1", "-s", "checkpoint_every=1000", "-s", "preview_every=0",
            "-s", "color_augment=false", "-s", "scale_augment=false", "-s", "resume=false", "-s", f"out_dir={out_dir}"]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_inside_an_optimiser_step_lets_that_step_finish_and_saves_it(tmp_path, signum):
    """The signal is raised in the main thread from inside AdamW.step of step 2 (after its pre-hooks, before any
    parameter moves). A handler that raised there would abandon the update half done; the run must instead
    complete step 2, stop, and save a state in which the model, the AdamW moments and the step counter agree."""
    before_second_step: list[torch.Tensor] = []
    steps_seen = []

    def signal_during_second_step(optimizer, args, kwargs) -> None:
        steps_seen.append(1)
        if len(steps_seen) == 2:
            before_second_step.extend(p.detach().clone() for g in optimizer.param_groups for p in g["params"])
            signal.raise_signal(signum)

    hook = register_optimizer_step_pre_hook(signal_during_second_step)
    try:
        code = cli.main(_tiny_run(tmp_path))
    finally:
        hook.remove()
    assert code == INTERRUPTED_EXIT_CODE == 130
    assert len(steps_seen) == 2                                   # no third step after the signal
    state = load_train_state(tmp_path / "last.pt")                # weights_only=True
    assert state["step"] == 2
    # AdamW counts its own steps per parameter: 2 everywhere means the second update ran to its end.
    assert {float(s["step"]) for s in state["optimizer"]["state"].values()} == {2.0}
    names = [name for name, _ in load_model(tmp_path / "model.pt").named_parameters()]  # AdamW's order
    assert len(names) == len(before_second_step)
    moved = [not torch.equal(before_second_step[i], state["model"][name]) for i, name in enumerate(names)]
    assert sum(moved) > len(moved) // 2                           # last.pt holds the weights after step 2
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2]
