"""The built-in demo: a synthetic posed RGB-D bag, replayed through the depth pipeline and scored.

    riav-make-demo-bag demo.mcap [--seed 1000007 --frames 150 --width 320 --height 256 --fps 15
                                  --pose-noise-deg 0 --pose-noise-m 0 --threads N --overwrite]
    riav-demo [--output-dir demo_output] [--checkpoint PATH] [-p name:=value ...] [--threads 1]

Why synthetic: a fresh clone has no dataset, but riav_core.data.synthetic renders rooms with exact depth and
poses. The demo seed is held out (training uses seeds below 10**6), so the scores are on an unseen scene.

The bag holds, per frame and all at the frame's stamp (log time = header stamp, frames at ``fps`` from a
fixed start): ``/camera/camera_info`` (K, zero plumb_bob distortion), ``/camera/pose`` (PoseStamped of the
optical frame in ``world``, with the optional pose noise), ``/camera/depth/ground_truth`` (32FC1 metres)
and ``/camera/image_raw`` (rgb8), written in that order so a replay sees pose and ground truth first.
Camera messages use the frame id ``camera_optical_frame``.

riav-demo makes the bag in the output directory if it is not there yet, replays it with the packaged
default weights at the demo's inference settings (DEMO_PARAMS, chosen so the whole demo runs in a few
minutes on 2 CPU cores), writes the depth bag, metrics and previews, and prints an accuracy table.
"""
from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence, TextIO

import numpy as np
import torch
from builtin_interfaces.msg import Time
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from std_msgs.msg import Header

from riav_core.model.checkpoint import DEFAULT_WEIGHTS
from riav_core.data.synthetic import NoiseConfig, make_sequence
from riav_core.evaluation.metrics import METRIC_NAMES
from riav_core.stop_signal import INTERRUPTED_EXIT_CODE, StopRequest
from riav_ros.bag import BagWriter
from riav_ros.messages.conversions import cam_to_world_to_pose_msg, depth_to_image, make_camera_info, numpy_to_image
from riav_ros.pipeline.params import ParamError
from riav_ros.tools.replay import ReplaySummary, ReplayTopics, make_params, parse_overrides, replay

__all__ = ["DEMO_SEED", "DEMO_TOPICS", "DEMO_PARAMS", "DemoBag", "make_demo_bag", "make_demo_bag_main",
           "run_demo", "format_table", "main"]

DEMO_SEED = 10**6 + 7  # never a training seed (those are < 10**6)
DEMO_TOPICS = ReplayTopics(image="/camera/image_raw", camera_info="/camera/camera_info", pose="/camera/pose",
                           gt_depth="/camera/depth/ground_truth")
CAMERA_FRAME, WORLD_FRAME = "camera_optical_frame", "world"
START_NS = 1_700_000_000 * 1_000_000_000  # the first frame's stamp (a plausible wall-clock epoch)
# Inference settings of riav-demo: 160x128 and the default weights' training iterations (4, not the node's 12).
# A quarter of the node's pixels and a third of its iterations keep the README's first command short on a small
# CPU (docs/replay.md gives its time). The weights are sharper at 320x256 (their last training stage), see
# MODEL_CARD.
DEMO_PARAMS: dict[str, Any] = {"inference_width": 160, "inference_height": 128, "gru_iters": 4}
BAG_NAME, OUTPUT_NAME = "demo_input.mcap", "demo_depth.mcap"


@dataclass(frozen=True)
class DemoBag:
    """What make_demo_bag wrote."""

    path: Path
    seed: int
    frames: int
    width: int
    height: int
    fps: float

    @property
    def duration_s(self) -> float:
        return (self.frames - 1) / self.fps if self.frames else 0.0


def _stamp_ns(index: int, fps: float) -> int:
    return START_NS + int(round(index * 1e9 / fps))


def make_demo_bag(output: str | Path, *, seed: int = DEMO_SEED, frames: int = 150, width: int = 320,
                  height: int = 256, fps: float = 15.0, pose_noise_deg: float = 0.0, pose_noise_m: float = 0.0,
                  topics: ReplayTopics = DEMO_TOPICS, overwrite: bool = False, batch: int = 8,
                  chunk_size: int = 4 << 20, progress: TextIO | None = None) -> DemoBag:
    """Render sequence ``seed`` with make_sequence and write it as a bag (layout in the module docstring).

    Frames are rendered ``batch`` at a time (same pixels as one call: noise is drawn per frame index), so
    memory stays flat whatever ``frames`` is. ``chunk_size`` is passed to BagWriter (tests use small chunks).
    """
    if frames < 1 or width < 8 or height < 8 or fps <= 0:
        raise ValueError("frames must be >= 1, width/height >= 8 and fps > 0")
    noise = NoiseConfig(pose_rotation_deg=pose_noise_deg, pose_translation_m=pose_noise_m)
    sensor_qos = QoSProfile(history=qos_profile_sensor_data.history, depth=qos_profile_sensor_data.depth,
                            reliability=qos_profile_sensor_data.reliability,
                            durability=qos_profile_sensor_data.durability)
    started = time.monotonic()
    with BagWriter(output, overwrite=overwrite, chunk_size=chunk_size) as writer:
        writer.add_topic(topics.camera_info, "sensor_msgs/msg/CameraInfo", qos=sensor_qos)
        writer.add_topic(topics.pose, "geometry_msgs/msg/PoseStamped")
        if topics.gt_depth:
            writer.add_topic(topics.gt_depth, "sensor_msgs/msg/Image", qos=sensor_qos)
        writer.add_topic(topics.image, "sensor_msgs/msg/Image", qos=sensor_qos)
        for first in range(0, frames, batch):
            indices = list(range(first, min(first + batch, frames)))
            seq = make_sequence(seed, frames, height=height, width=width, fps=fps, noise=noise,
                                frame_indices=indices)
            K = seq.K.double().cpu().numpy()
            rgb = (seq.images * 255.0).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
            depth = seq.depths[:, 0].cpu().numpy()
            poses = seq.cam_to_world_noisy.double().cpu().numpy()
            for j, index in enumerate(indices):
                t_ns = _stamp_ns(index, fps)
                sec, nanosec = divmod(t_ns, 1_000_000_000)
                camera = Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=CAMERA_FRAME)
                world = Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=WORLD_FRAME)
                writer.write(topics.camera_info, make_camera_info(camera, K, width, height), t_ns)
                writer.write(topics.pose, cam_to_world_to_pose_msg(poses[j], world), t_ns)
                if topics.gt_depth:
                    gt = np.where(depth[j] > 0, depth[j], np.float32(np.nan))
                    writer.write(topics.gt_depth, depth_to_image(gt, camera), t_ns)
                writer.write(topics.image, numpy_to_image(rgb[j], "rgb8", camera), t_ns)
            if progress is not None:
                done = indices[-1] + 1
                rate = done / max(time.monotonic() - started, 1e-9)
                progress.write(f"demo bag: rendered {done}/{frames} frames ({rate:.1f} frames/s)\n")
                progress.flush()
    return DemoBag(Path(output), seed, frames, width, height, fps)


def make_demo_bag_main(argv: Sequence[str] | None = None) -> int:
    """``riav-make-demo-bag OUTPUT.mcap [...]``."""
    ap = argparse.ArgumentParser(prog="riav-make-demo-bag", description="Write the synthetic demo bag "
                                 "(rgb8 images, camera_info, PoseStamped, 32FC1 ground-truth depth).")
    ap.add_argument("output", help="bag to write: a '.mcap' path (bare file) or a directory")
    ap.add_argument("--seed", type=int, default=DEMO_SEED, help=f"sequence seed (default {DEMO_SEED}, held out)")
    ap.add_argument("--frames", type=int, default=150, help="number of frames (default 150 = 10 s at 15 fps)")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--pose-noise-deg", type=float, default=0.0, help="std of the rotation error per pose")
    ap.add_argument("--pose-noise-m", type=float, default=0.0, help="std per axis of the position error")
    ap.add_argument("--overwrite", action="store_true", help="replace OUTPUT if it exists")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads for rendering "
                    "(default: torch's choice; 1 is much faster on an oversubscribed machine)")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    try:
        bag = make_demo_bag(args.output, seed=args.seed, frames=args.frames, width=args.width, height=args.height,
                            fps=args.fps, pose_noise_deg=args.pose_noise_deg, pose_noise_m=args.pose_noise_m,
                            overwrite=args.overwrite, progress=sys.stderr)
    except FileExistsError:
        print(f"riav-make-demo-bag: {args.output} already exists; pass --overwrite to replace it", file=sys.stderr)
        return 1
    except (ValueError, IsADirectoryError) as err:
        print(f"riav-make-demo-bag: {err}", file=sys.stderr)
        return 1
    print(f"wrote {bag.path}: {bag.frames} frames {bag.width}x{bag.height} at {bag.fps:g} fps "
          f"({bag.duration_s:.1f} s), seed {bag.seed}")
    return 0


# ----------------------------------------------------------------------------------------------- riav-demo

def format_table(summary: ReplaySummary) -> str:
    """The accuracy table riav-demo prints: metrics x overall, then predictions, latency and throughput."""
    ev = summary.evaluation
    rows: list[tuple[str, str]] = []
    if ev is not None:
        for name in METRIC_NAMES:
            value = ev.overall[name]
            rows.append((name, "n/a" if not math.isfinite(value) else f"{value:.4f}"))
        rows.append(("scored predictions", f"{ev.scored} / {len(ev.frames)}"))
    lat = summary.latency_median_p95_ms
    rows += [("frames / keyframes", f"{summary.frames} / {summary.keyframes}"),
             ("predictions", str(summary.predictions)),
             ("latency median / p95", f"{lat[0]:.0f} / {lat[1]:.0f} ms"),
             ("predictions per second", f"{summary.predictions_per_s:.2f}"),
             ("bag-s per wall-s", f"{summary.bag_s_per_wall_s:.3f}")]
    width = max(len(r[0]) for r in rows)
    value_width = max(len(r[1]) for r in rows + [("", "overall")])
    lines = [f"{'metric'.ljust(width)} | {'overall'.rjust(value_width)}", f"{'-' * width}-+-{'-' * value_width}"]
    lines += [f"{k.ljust(width)} | {v.rjust(value_width)}" for k, v in rows]
    return "\n".join(lines)


def run_demo(output_dir: str | Path = "demo_output", *, checkpoint: str | None = None,
             overrides: dict[str, Any] | None = None, progress: TextIO | None = None,
             bag_kwargs: dict[str, Any] | None = None, stop: threading.Event | None = None) -> ReplaySummary:
    """Make the demo bag if absent, replay it with the evaluation; ``bag_kwargs`` go to make_demo_bag;
    ``stop`` set ends the replay early with a finished output (riav_core.stop_signal)."""
    output_dir = Path(output_dir)
    bag = output_dir / BAG_NAME
    params = make_params(overrides=overrides, base={**DEMO_PARAMS, "checkpoint": checkpoint or ""})
    if not bag.exists():  # rendered under another name first: an interrupted render is never reused
        partial = output_dir / f"partial_{BAG_NAME}"
        make_demo_bag(partial, progress=progress, overwrite=True, **(bag_kwargs or {}))
        partial.replace(bag)
    return replay(bag, output_dir / OUTPUT_NAME, topics=DEMO_TOPICS, params=params, overwrite=True,
                  progress=progress, stop=stop)


def main(argv: Sequence[str] | None = None) -> int:
    """``riav-demo [--output-dir demo_output] [--checkpoint PATH] [-p name:=value ...]``."""
    ap = argparse.ArgumentParser(prog="riav-demo", description="Make the synthetic demo bag, replay it through "
                                 "the depth pipeline with the default weights and print the accuracy table.")
    ap.add_argument("--output-dir", default="demo_output", help="where the bags, metrics and previews go")
    ap.add_argument("--checkpoint", help="model checkpoint (default: the packaged default weights)")
    ap.add_argument("-p", dest="overrides", action="append", default=[], metavar="NAME:=VALUE",
                    help="node parameter, e.g. -p gru_iters:=8 (repeatable)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (default 1: on a busy 2-core machine, 2 spinning OpenMP threads run "
                         "several times slower; use 2 on an idle one)")
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    if args.checkpoint is None and not DEFAULT_WEIGHTS.exists():
        print(f"riav-demo: no default weights are packaged yet ({DEFAULT_WEIGHTS} is missing).\n"
              f"  Train them (docs/training.md) or pass a model:\n"
              f"  riav-demo --checkpoint PATH", file=sys.stderr)
        return 2
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        print(f"riav-demo: checkpoint not found: {args.checkpoint}", file=sys.stderr)
        return 2
    started = time.monotonic()
    stop = StopRequest()  # SIGINT and SIGTERM alike: the output bag and the metrics are still finished
    restore_handlers = stop.install()
    try:
        summary = run_demo(args.output_dir, checkpoint=args.checkpoint, overrides=parse_overrides(args.overrides),
                           progress=sys.stderr, stop=stop.event)
    except ParamError as err:
        print(f"riav-demo: parameter error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # while the bag renders or the model loads: nothing of the output written yet
        print("riav-demo: interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    finally:
        restore_handlers()
    print(summary.format())
    print()
    print(format_table(summary))
    print(f"\ndemo finished in {time.monotonic() - started:.0f} s; outputs in {args.output_dir}/")
    return INTERRUPTED_EXIT_CODE if summary.interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
