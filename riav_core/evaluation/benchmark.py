"""A fixed, held-out synthetic benchmark and the evaluation loop every depth method goes through.

Why: a number is only comparable across checkpoints, baselines and pose-noise levels when the frames, the
keyframe choice and the scoring are frozen. The benchmark renders procedural sequences with seeds the
training never draws (training uses seeds < TRAINING_SEED_LIMIT), replays each true trajectory through the
DeepVideoMVS keyframe buffer (`keyframes.simulate`, exactly `n_measurement_frames` measurement frames per
prediction, as RIAV-MVS's "key" evaluation), and scores each prediction with the paper's metrics
(`metrics.MetricsAccumulator`: per-frame means).

Protocol choices:
- Selection runs on the *true* poses, so the same predictions are scored at every pose-noise level (a paired
  comparison); the methods get the *given* (optionally noisy) poses.
- Images are stored as 8 bits per channel, as a camera delivers them (and the cache is 4x smaller).
- A method must predict every pixel: zero/invalid predictions count as failures (metrics clamp them).
- With `max_predictions`, predictions are taken round-robin over the sequences (every scene stays
  represented), so a capped benchmark is a subset of the full one.

A method is any callable `(images [1,N,3,H,W] in [0,1], intrinsics [1,N,3,3], cam_to_world [1,N,4,4]) ->
depth [1,1,H,W]` metres; `model_method` and `plane_sweep_method` adapt the learned model and the baseline.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Protocol, Sequence

import numpy as np
import torch
from torch import Tensor

from riav_core import keyframes
from riav_core.data import realism, synthetic
from riav_core.evaluation.metrics import METRIC_NAMES, MetricsAccumulator, MetricsConfig
from riav_core.evaluation.plane_sweep import plane_sweep_depth
from riav_core.model.config import DEFAULT_ITERS
from riav_core.pose_alignment import PoseAlignmentConfig
from riav_core.pose_correction import PoseCorrectionConfig, correct_poses_from_matches

TRAINING_SEED_LIMIT = 10**6  # synthetic training draws seeds below this; the benchmark only at or above it
CACHE_VERSION = 1  # bump when rendering or the stored layout changes, so stale caches are not reused
DEFAULT_CACHE_DIR = Path(os.environ.get("RIAV_CACHE_DIR", Path.home() / ".cache" / "riav_ros"))

Method = Callable[[Tensor, Tensor, Tensor], Tensor]
Selection = list[tuple[int, tuple[int, ...]]]  # (reference, measurement frames) per prediction
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BenchmarkConfig:
    """Everything that defines the benchmark's frames; two equal configs give bit-identical inputs."""

    num_sequences: int = 8
    first_seed: int = TRAINING_SEED_LIMIT  # sequence k uses seed first_seed + k
    num_frames: int = 240  # trajectory length per sequence (8 s at 30 fps: ~28 predictions each)
    fps: float = 30.0
    height: int = 256
    width: int = 320
    score_range: tuple[float, float] = (0.25, 20.0)  # metres: ground truth scored (the paper's range; planes are the model's)
    n_measurement_frames: int = 2
    pose_rotation_deg: float = 0.0  # std of the rotation error of each given pose
    pose_translation_m: float = 0.0  # std per axis of the camera-centre error of each given pose
    image_noise_std: float = 0.0  # additive pixel noise (images in [0, 1])
    iters: int = DEFAULT_ITERS  # GRU iterations the learned model is evaluated with (not part of the frames)
    max_predictions: int | None = None  # cap, taken round-robin over sequences
    #: Keep only predictions whose largest true baseline (m) lies in [lo, hi), before the cap: a validation set
    #: that samples the rare little-parallax predictions densely enough to tell two checkpoints apart there.
    baseline_band_m: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.first_seed < TRAINING_SEED_LIMIT:
            raise ValueError(f"benchmark seeds must be >= {TRAINING_SEED_LIMIT} (training uses the ones below), "
                             f"got first_seed={self.first_seed}")
        if self.num_sequences < 1 or self.num_frames < 2 or self.n_measurement_frames < 1:
            raise ValueError("need num_sequences >= 1, num_frames >= 2 and n_measurement_frames >= 1")
        if self.max_predictions is not None and self.max_predictions < 1:
            raise ValueError(f"max_predictions must be >= 1 or None, got {self.max_predictions}")
        if not 0 < self.score_range[0] < self.score_range[1]:
            raise ValueError(f"score_range must satisfy 0 < min < max, got {self.score_range}")
        if self.baseline_band_m is not None and not 0 <= self.baseline_band_m[0] < self.baseline_band_m[1]:
            raise ValueError(f"baseline_band_m must satisfy 0 <= lo < hi, got {self.baseline_band_m}")

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(range(self.first_seed, self.first_seed + self.num_sequences))

    @property
    def metrics_config(self) -> MetricsConfig:
        return MetricsConfig(min_depth=self.score_range[0], max_depth=self.score_range[1])

    def frames_key(self) -> str:
        """Hash of what changes the frames (the fields but `iters`, the renderer's and the keyframe buffer's source)."""
        fields = dataclasses.asdict(self)
        fields.pop("iters")
        if fields["baseline_band_m"] is None:  # the unfiltered benchmark keeps the key (and cache) it always had
            fields.pop("baseline_band_m")
        fields.update(version=CACHE_VERSION, renderer=renderer_fingerprint(), selection=selection_fingerprint())
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


def renderer_fingerprint(package: Path = Path(synthetic.__file__).parent) -> str:
    """Hash of every module of ``package``, the synthetic generator (names and sources, sorted): an edit to any
    part of it must never be served frames cached from an older one."""
    digest = hashlib.sha256()
    for module in sorted(package.glob("*.py")):
        digest.update(module.name.encode() + b"\0" + module.read_bytes())
    return digest.hexdigest()[:12]


def selection_fingerprint() -> str:
    """Hash of keyframes.py: the cached predictions were chosen by it, so an edited buffer must choose again."""
    return hashlib.sha256(Path(keyframes.__file__).read_bytes()).hexdigest()[:12]


@dataclass(frozen=True)
class EvalSample:
    """One prediction: the views a method gets (reference first) and the reference's ground truth."""

    sequence: str
    reference: int  # frame index of the reference in its sequence
    measurements: tuple[int, ...]  # frame indices of the measurement frames, best penalty first
    images: Tensor  # [1,N,3,H,W] float in [0,1]
    intrinsics: Tensor  # [1,N,3,3] pixels
    cam_to_world: Tensor  # [1,N,4,4] the given poses
    depth: Tensor  # [1,1,H,W] ground-truth metres, 0 = invalid
    true_cam_to_world: Tensor | None = None  # [1,N,4,4] where known (synthetic): what the given poses should be


class EvalSet(Protocol):
    """What `evaluate_method` scores: the synthetic benchmark or a dataset folder (datasets_eval)."""

    metrics_config: MetricsConfig

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[EvalSample]: ...


# --------------------------------------------------------------------------------------------------------
# Selection and rendering
# --------------------------------------------------------------------------------------------------------


def select_predictions(cam_to_world: np.ndarray, n_measurement_frames: int = 2) -> Selection:
    """(reference, measurement frames) of every DVMVS-buffer prediction with exactly n measurement frames."""
    rows = keyframes.simulate(np.asarray(cam_to_world, dtype=np.float64), n_measurement_frames,
                              min_measurement_frames=n_measurement_frames)
    return [(ref, tuple(meas)) for ref, meas in rows if len(meas) == n_measurement_frames]


def cap_round_robin(per_sequence: Sequence[Sequence], limit: int | None) -> list[list]:
    """Keep at most `limit` items in total, taking one per sequence in turn; each list keeps its order."""
    if limit is None:
        return [list(items) for items in per_sequence]
    kept = [0] * len(per_sequence)
    total, depth = 0, 0
    while total < limit and any(kept[s] < len(items) for s, items in enumerate(per_sequence)):
        for s, items in enumerate(per_sequence):
            if total < limit and depth < len(items):
                kept[s] += 1
                total += 1
        depth += 1
    return [list(items[:k]) for items, k in zip(per_sequence, kept)]


@dataclass
class RenderedSequence:
    """The frames of one benchmark sequence that some prediction uses."""

    name: str
    frame_indices: list[int]  # trajectory indices of the stored rows
    images: Tensor  # [F,3,H,W] uint8
    depths: Tensor  # [F,1,H,W] float32 metres
    cam_to_world: Tensor  # [F,4,4] given (possibly noisy) poses
    cam_to_world_true: Tensor  # [F,4,4]
    K: Tensor  # [3,3]
    predictions: Selection

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class SyntheticBenchmark:
    """The rendered benchmark: iterate it for `EvalSample`s (in sequence, then frame order)."""

    def __init__(self, config: BenchmarkConfig, sequences: list[RenderedSequence]) -> None:
        self.config = config
        self.sequences = sequences
        self.metrics_config = config.metrics_config

    def __len__(self) -> int:
        return sum(len(s.predictions) for s in self.sequences)

    def __iter__(self) -> Iterator[EvalSample]:
        for seq in self.sequences:
            row = {frame: i for i, frame in enumerate(seq.frame_indices)}
            for reference, measurements in seq.predictions:
                idx = torch.tensor([row[f] for f in (reference, *measurements)])
                yield EvalSample(
                    sequence=seq.name, reference=reference, measurements=measurements,
                    images=(seq.images[idx].float() / 255.0)[None],
                    intrinsics=seq.K.expand(len(idx), 3, 3)[None].clone(),
                    cam_to_world=seq.cam_to_world[idx][None].clone(),
                    depth=seq.depths[row[reference]][None].clone(),
                    true_cam_to_world=seq.cam_to_world_true[idx][None].clone())


def render_sequence(config: BenchmarkConfig, seed: int, predictions: Selection,
                    camera: realism.RealismConfig = realism.RealismConfig(),
                    scene: synthetic.SceneConfig = synthetic.SceneConfig()) -> RenderedSequence:
    """The frames of sequence `seed` that `predictions` use; `camera` and `scene` (defaults: the benchmark's
    ideal frames) render the same predictions with camera effects or other surfaces, to measure what they cost."""
    frames = sorted({f for ref, meas in predictions for f in (ref, *meas)})
    noise = synthetic.NoiseConfig(pose_rotation_deg=config.pose_rotation_deg,
                                  pose_translation_m=config.pose_translation_m, image_std=config.image_noise_std)
    if frames:
        seq = realism.render_realistic(seed, config.num_frames, config.height, config.width, config.fps, camera,
                                       frame_indices=frames, noise=noise, scene_config=scene)
        images = (seq.images.clamp(0, 1) * 255.0).round().to(torch.uint8)
        depths, given, true, K = seq.depths.float(), seq.cam_to_world_noisy, seq.cam_to_world, seq.K
    else:  # no prediction in this sequence (e.g. after a cap): store nothing
        images = torch.zeros(0, 3, config.height, config.width, dtype=torch.uint8)
        depths = torch.zeros(0, 1, config.height, config.width)
        given = true = torch.zeros(0, 4, 4)
        K = synthetic.default_intrinsics(config.height, config.width)
    return RenderedSequence(f"seed{seed}", frames, images, depths, given.float().cpu(), true.float().cpu(),
                            K.float().cpu(), predictions)


def _selection_baseline(cam_to_world: np.ndarray, reference: int, measurements: Sequence[int]) -> float:
    """The largest camera-centre distance (m) from the reference to a measurement frame (true poses)."""
    return max((keyframes.pose_distance(cam_to_world[reference], cam_to_world[m])[2] for m in measurements),
               default=0.0)


def benchmark_selections(config: BenchmarkConfig) -> list[Selection]:
    """The predictions of each of `config.seeds`: keyframe choices on the true poses, the baseline band, the cap."""
    selections = []
    for seed in config.seeds:
        _, poses = synthetic.sequence_poses(seed, config.num_frames, config.fps)
        poses_np = poses.double().cpu().numpy()
        selection = select_predictions(poses_np, config.n_measurement_frames)
        if config.baseline_band_m is not None:
            lo, hi = config.baseline_band_m
            selection = [(ref, meas) for ref, meas in selection
                         if lo <= _selection_baseline(poses_np, ref, meas) < hi]
        selections.append(selection)
    return cap_round_robin(selections, config.max_predictions)


def build_benchmark(config: BenchmarkConfig = BenchmarkConfig(),
                    cache_dir: str | Path | None = None) -> SyntheticBenchmark:
    """Select and render the benchmark; with `cache_dir`, reuse (or write) `benchmark_<hash>.pt` there."""
    path = Path(cache_dir) / f"benchmark_{config.frames_key()}.pt" if cache_dir is not None else None
    if path is not None and path.exists():
        try:
            stored = torch.load(path, map_location="cpu", weights_only=True)
            if stored.get("version") == CACHE_VERSION:
                return SyntheticBenchmark(config, [_sequence_from_dict(d) for d in stored["sequences"]])
        except Exception as exc:  # unreadable or foreign file: render again and overwrite
            log.warning("ignoring benchmark cache %s: %s", path, exc)
    selections = benchmark_selections(config)
    sequences = [render_sequence(config, seed, preds) for seed, preds in zip(config.seeds, selections)]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        torch.save({"version": CACHE_VERSION, "sequences": [s.to_dict() for s in sequences]}, tmp)
        tmp.replace(path)
    return SyntheticBenchmark(config, sequences)


def _sequence_from_dict(d: dict) -> RenderedSequence:
    d = dict(d)
    d["predictions"] = [(int(ref), tuple(int(m) for m in meas)) for ref, meas in d["predictions"]]
    d["frame_indices"] = [int(f) for f in d["frame_indices"]]
    return RenderedSequence(**d)


# --------------------------------------------------------------------------------------------------------
# Methods and the evaluation loop
# --------------------------------------------------------------------------------------------------------


def model_method(model: torch.nn.Module, iters: int = DEFAULT_ITERS, depth_range: tuple[float, float] | None = None,
                 precision: str = "fp32", pose_alignment: PoseAlignmentConfig | None = None) -> Method:
    """The learned model as a method; runs on the model's device, returns CPU depth (so timing includes sync).

    depth_range: the planes in metres; None = the range the checkpoint was trained with. pose_alignment: see
    RIAVMVS.forward.
    """
    device = next(model.parameters()).device

    def run(images: Tensor, intrinsics: Tensor, cam_to_world: Tensor) -> Tensor:
        with torch.inference_mode():
            out = model(images.to(device), intrinsics.to(device), cam_to_world.to(device), iters=iters,
                        depth_range=depth_range, precision=precision, pose_alignment=pose_alignment)
        return out["depth"].float().cpu()

    return run


def pose_corrected(method: Method, config: PoseCorrectionConfig = PoseCorrectionConfig()) -> Method:
    """`method` on poses corrected from image features first (riav_core.pose_correction); the correction's time
    counts in the method's."""

    def run(images: Tensor, intrinsics: Tensor, cam_to_world: Tensor) -> Tensor:
        return method(images, intrinsics, correct_poses_from_matches(images, intrinsics, cam_to_world, config)[0])

    return run


def plane_sweep_method(depth_range: tuple[float, float] = (0.25, 20.0), num_planes: int = 64, window: int = 7,
                       device: str | torch.device = "cpu") -> Method:
    """The classical baseline on the same depth range, plane count (the model's coarse bins) and poses."""

    def run(images: Tensor, intrinsics: Tensor, cam_to_world: Tensor) -> Tensor:
        with torch.inference_mode():
            depth = plane_sweep_depth(images.to(device), intrinsics.to(device), cam_to_world.to(device),
                                      depth_range=depth_range, num_planes=num_planes, window=window)
        return depth.float().cpu()

    return run


def latency_stats(seconds: Sequence[float]) -> dict[str, float]:
    """Median (the headline: robust to first-call warm-up and to other jobs on the machine), mean, p90, total."""
    if not seconds:
        return {"median_s": float("nan"), "mean_s": float("nan"), "p90_s": float("nan"), "total_s": 0.0, "count": 0}
    return {"median_s": statistics.median(seconds), "mean_s": statistics.fmean(seconds),
            "p90_s": float(np.percentile(seconds, 90)), "total_s": float(sum(seconds)), "count": len(seconds)}


#: Edges (metres) of the baseline bands riav-eval reports apart: below 3 cm a keyframe is nearly rotation-only
#: and no method has geometry to match; above 8 cm the training samples' typical baseline.
BASELINE_BANDS_M: tuple[float, ...] = (0.03, 0.08)


def largest_baseline(cam_to_world: Tensor) -> float:
    """[1,N,4,4] given poses, reference first -> the largest distance (m) from the reference's camera centre to a
    measurement frame's (the keyframe buffer's translation measure): how much parallax the prediction can use."""
    poses = cam_to_world[0].detach().double().cpu().numpy()
    return _selection_baseline(poses, 0, range(1, len(poses)))


def metrics_by_baseline(rows: Sequence[dict], edges: Sequence[float] = BASELINE_BANDS_M) -> list[dict[str, Any]]:
    """Per-frame means of the scored rows in each baseline band [lo, hi): label, lo, hi, predictions, metrics.

    Rows without `baseline_m` (bag evaluations do not know the given poses' baselines) are left out."""
    bounds = [0.0, *edges, math.inf]
    bands = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        scored = [r["metrics"] for r in rows
                  if r.get("metrics") is not None and r.get("baseline_m") is not None and lo <= r["baseline_m"] < hi]
        label = f"< {100 * hi:g} cm" if lo == 0 else (f">= {100 * lo:g} cm" if hi == math.inf
                                                       else f"{100 * lo:g}-{100 * hi:g} cm")
        means = {m: statistics.fmean(f[m] for f in scored) if scored else float("nan") for m in METRIC_NAMES}
        bands.append({"band": label, "lo_m": lo, "hi_m": hi, "predictions": len(scored), **means})
    return bands


def evaluate_method(method: Method, benchmark: EvalSet | Iterable[EvalSample],
                    metrics_config: MetricsConfig | None = None,
                    progress: Callable[[int, int], None] | None = None) -> tuple[list[dict], dict, dict]:
    """Run `method` on every sample: (per-prediction rows, overall means, latency stats).

    A row holds the sequence, reference, measurement frames, the largest baseline of the given poses
    (`baseline_m`), the call's seconds and the metrics (None when the frame had too few valid GT pixels and is
    skipped, as the authors' test.py does). Overall = per-frame means
    plus `predictions` (scored) and `skipped`.
    """
    config = metrics_config or getattr(benchmark, "metrics_config", MetricsConfig())
    accumulator = MetricsAccumulator(config)
    rows, seconds = [], []
    total = len(benchmark) if hasattr(benchmark, "__len__") else 0
    for i, sample in enumerate(benchmark):
        start = time.perf_counter()
        depth = method(sample.images, sample.intrinsics, sample.cam_to_world)
        elapsed = time.perf_counter() - start
        if tuple(depth.shape[-2:]) != tuple(sample.depth.shape[-2:]) or depth.dim() != 4:
            raise ValueError(f"method returned depth of shape {tuple(depth.shape)}, expected [1,1,H,W] "
                             f"with H,W = {tuple(sample.depth.shape[-2:])}")
        scored = len(accumulator)
        accumulator.update(depth[0], sample.depth[0])
        metrics = accumulator.frames[-1] if len(accumulator) > scored else None
        rows.append({"sequence": sample.sequence, "reference": sample.reference,
                     "measurements": list(sample.measurements), "baseline_m": largest_baseline(sample.cam_to_world),
                     "seconds": elapsed, "metrics": metrics})
        seconds.append(elapsed)
        if progress is not None:
            progress(i + 1, total)
    overall = dict(accumulator.mean(), predictions=len(accumulator), skipped=accumulator.skipped)
    return rows, overall, latency_stats(seconds)


def relative_improvement(model_value: float, baseline_value: float) -> float:
    """(baseline − model) / baseline: > 0 when the model's error is lower (e.g. 0.3 = 30 % lower abs-rel)."""
    return (baseline_value - model_value) / baseline_value if baseline_value else float("nan")


__all__ = ["TRAINING_SEED_LIMIT", "BenchmarkConfig", "EvalSample", "EvalSet", "SyntheticBenchmark",
           "RenderedSequence", "build_benchmark", "benchmark_selections", "render_sequence", "select_predictions", "cap_round_robin", "model_method",
           "plane_sweep_method", "pose_corrected", "evaluate_method", "latency_stats", "BASELINE_BANDS_M", "largest_baseline",
           "metrics_by_baseline", "relative_improvement", "METRIC_NAMES",
           "DEFAULT_CACHE_DIR", "renderer_fingerprint", "selection_fingerprint"]
