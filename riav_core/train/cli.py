"""`riav-train --config train.yaml [-s key=value ...]`: train on synthetic data or a dataset folder.

``data: rgbd_folder:PATH[@START:END]`` trains on frame-NNNNNN folders (7-Scenes, the tsdf-fusion samples):
PATH is one such folder or a folder of them, START:END limits the frame numbers (e.g. @0:800, so that
`riav-eval --data PATH --frame-range 800:` scores frames the run never saw); supervised by their depth.

Runs on CPU, on one GPU, or on several with `torchrun --nproc_per_node=N -m riav_core.train.cli ...`
(DistributedDataParallel; each process reads WORLD_SIZE/RANK/LOCAL_RANK from torchrun).

Exit status: 0 done, 130 stopped by SIGINT or SIGTERM (after the current step, with last.pt and model.pt
saved: the same command resumes).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from riav_core.data import datasets
from riav_core.text import clip_repr
from riav_core.stop_signal import INTERRUPTED_EXIT_CODE, StopRequest
from riav_core.train.run_state import RunStateError
from riav_core.train.trainer import TrainConfig, Trainer, build_dataset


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
    try:
        dataset = build_dataset(config)
    except (OSError, ValueError) as err:
        raise SystemExit(f"riav-train: data {clip_repr(config.data)}: {err}") from None
    if isinstance(dataset, datasets.SceneDataset):
        skipped = sum(len(scene.skipped_repeats) for scene in dataset.scenes)
        print(f"riav-train: {len(dataset)} triplets from {len(dataset.scenes)} folder(s), "
              f"{skipped} repeated frames skipped", flush=True)
    # SIGINT and SIGTERM (kill, a scheduler's stop; background jobs ignore SIGINT) end the run after the
    # current optimiser step, through the trainer's save of last.pt and model.pt (riav_core.stop_signal).
    stop = StopRequest()
    try:
        with stop.installed():
            trainer = Trainer(config, dataset=dataset)
            trainer.stop_event = stop.event
            print(f"riav-train: {config.variant} at {config.height}x{config.width}, {config.iters} iterations, "
                  f"steps {trainer.step}->{config.steps}, device {trainer.device}, out {config.out_dir}", flush=True)
            with stop.deferred():
                trainer.run()
    except RunStateError as err:  # out_dir/last.pt is another run's: say which fields differ, train nothing
        raise SystemExit(f"riav-train: {err}") from None
    except KeyboardInterrupt:  # outside trainer.run (setting up): no step to finish
        print(f"riav-train: interrupted ({stop.name}) before training", file=sys.stderr, flush=True)
        return INTERRUPTED_EXIT_CODE
    if stop.event.is_set():
        print(f"riav-train: stopped by {stop.name} after step {trainer.step}; state saved in {config.out_dir} "
              "(run the command again to resume)", file=sys.stderr, flush=True)
        return INTERRUPTED_EXIT_CODE
    return 0


if __name__ == "__main__":
    sys.exit(main())
