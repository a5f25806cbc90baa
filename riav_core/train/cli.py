"""`riav-train --config train.yaml [-s key=value ...]`: train on synthetic data or a dataset folder.

Runs on CPU, on one GPU, or on several with `torchrun --nproc_per_node=N -m riav_core.train.cli ...`
(DistributedDataParallel; each process reads WORLD_SIZE/RANK/LOCAL_RANK from torchrun).
"""
from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

import yaml

from ..text import clip_repr
from .trainer import TrainConfig, Trainer


def parse_overrides(items: list[str]) -> dict:
    values = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise SystemExit(f"override {clip_repr(item)} is not key=value")
        values[key.strip()] = yaml.safe_load(raw)
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="riav-train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, help="YAML file with TrainConfig fields")
    parser.add_argument("-s", "--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one field (YAML value), e.g. -s steps=200 -s out_dir=runs/x")
    args = parser.parse_args(argv)
    values = {}
    if args.config:
        values = yaml.safe_load(args.config.read_text()) or {}
    values.update(parse_overrides(args.set))
    config = TrainConfig.from_dict(values)
    trainer = Trainer(config)
    # SIGTERM (kill, a scheduler's stop) must end like Ctrl-C: through the trainer's `finally`, which saves
    # last.pt and model.pt. Background jobs ignore SIGINT, so this is the one way to stop them cleanly. The
    # flag stops the loop even if CPython swallows the SystemExit inside an internal callback.
    def stop(signum: int, frame) -> None:
        trainer.stop_requested = True
        sys.exit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    print(f"riav-train: {config.variant} at {config.height}x{config.width}, {config.iters} iterations, "
          f"steps {trainer.step}->{config.steps}, device {trainer.device}, out {config.out_dir}", flush=True)
    trainer.run()
    return 128 + signal.SIGTERM if trainer.stop_requested else 0


if __name__ == "__main__":
    sys.exit(main())
