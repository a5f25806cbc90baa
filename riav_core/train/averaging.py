"""Weight averaging (SWA, Izmailov et al. 2018): the mean of checkpoints taken along one run.

Why: with batch-1 steps the weights wander around a minimum rather than settle in it; consecutive snapshots of
a run differ on the validation scenes by more than a whole run's gain. Their mean sits nearer the centre of
that region. The packaged weights are such a mean: on validation scenes the mean of the six checkpoints after
the learning-rate drop of the recipe's final run beat every single one of them.

Floating-point tensors (weights and BatchNorm running statistics) are averaged; integer ones
(`num_batches_tracked`) are taken from the last checkpoint added.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Mapping, Sequence

import torch

from riav_core.model.checkpoint import CheckpointError, load_model, save_checkpoint
from riav_core.model.riavmvs import RIAVMVS
from riav_core.text import clip_repr


class WeightAverage:
    """A running mean of state dicts, in float32 whatever the inputs' precision (float16 files stay exact)."""

    def __init__(self) -> None:
        self.count = 0
        self._mean: dict[str, torch.Tensor] = {}

    def add(self, state: Mapping[str, torch.Tensor]) -> None:
        if self.count and set(state) != set(self._mean):
            missing, extra = sorted(set(self._mean) - set(state)), sorted(set(state) - set(self._mean))
            raise CheckpointError(f"cannot average state dicts with different keys (missing {missing[:5]}, "
                                  f"extra {extra[:5]})")
        for key, value in state.items():
            value = value.detach().cpu()
            if self.count and value.shape != self._mean[key].shape:
                raise CheckpointError(f"cannot average {key}: shape {tuple(value.shape)} against "
                                      f"{tuple(self._mean[key].shape)}")
            if not value.is_floating_point():
                self._mean[key] = value.clone()
            elif not self.count:
                self._mean[key] = value.float().clone()
            else:
                self._mean[key] += (value.float() - self._mean[key]) / (self.count + 1)
        self.count += 1

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The mean so far (float32 for floating-point entries)."""
        if not self.count:
            raise ValueError("no state dicts have been added")
        return {key: value.clone() for key, value in self._mean.items()}

    def to_model(self, model: RIAVMVS) -> RIAVMVS:
        """Load the mean into `model` (in place, each tensor in the model's own dtype) and return it."""
        model.load_state_dict(self.state_dict())
        return model

    # Resume support: the trainer stores these in its last.pt.
    def export(self) -> dict:
        return {"count": self.count, "mean": self._mean}

    @classmethod
    def restore(cls, saved: Mapping) -> "WeightAverage":
        average = cls()
        average.count = int(saved["count"])
        average._mean = dict(saved["mean"])
        return average


def average_checkpoints(paths: Sequence[str | Path]) -> RIAVMVS:
    """The model whose weights are the mean of these checkpoints, which must describe the same model."""
    if not paths:
        raise ValueError("no checkpoints to average")
    average = WeightAverage()
    model = None
    for path in paths:
        loaded = load_model(path)
        if model is not None and loaded.config.to_dict() != model.config.to_dict():
            raise CheckpointError(f"{path} has another model configuration than {paths[0]}: "
                                  f"{_config_difference(model.config.to_dict(), loaded.config.to_dict())}")
        if model is None:
            model = loaded
        average.add(loaded.state_dict())
    return average.to_model(model)


def _config_difference(first: dict, second: dict) -> str:
    keys = sorted(k for k in set(first) | set(second) if first.get(k) != second.get(k))
    return ", ".join(f"{k}: {clip_repr(first.get(k))} vs {clip_repr(second.get(k))}" for k in keys)


def _metadata(path: str | Path) -> dict:
    """What a checkpoint records about its training (the averaged file keeps the steps and the last config)."""
    metadata = torch.load(path, map_location="cpu", weights_only=True).get("metadata", {})
    return metadata if isinstance(metadata, dict) else {}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="riav-average-checkpoints",
                                     description="Write the weight average (SWA) of checkpoints of one run.")
    parser.add_argument("checkpoints", nargs="+", type=Path, help="checkpoints of the same model, e.g. snapshots")
    parser.add_argument("--out", type=Path, required=True, help="where to write the averaged checkpoint")
    parser.add_argument("--float32", action="store_true", help="store float32 (default: float16, as packaged)")
    parser.add_argument("--note", default="", help="free text kept in the checkpoint's metadata")
    args = parser.parse_args(argv)
    try:
        model = average_checkpoints(args.checkpoints)
    except (CheckpointError, FileNotFoundError) as exc:
        print(f"riav-average-checkpoints: {exc}", file=sys.stderr)
        return 2
    recorded = [_metadata(p) for p in args.checkpoints]
    metadata = {"averaged_from": [str(p) for p in args.checkpoints],
                "averaged_steps": [m.get("steps") for m in recorded]}
    if "train_config" in recorded[-1]:
        metadata["train_config"] = recorded[-1]["train_config"]
    if args.note:
        metadata["note"] = args.note
    save_checkpoint(model, args.out, half=not args.float32, metadata=metadata)
    print(f"riav-average-checkpoints: mean of {len(args.checkpoints)} checkpoints -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
