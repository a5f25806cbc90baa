"""The training loop: AdamW, gradient clipping, step schedule, colour augmentation, checkpoint + resume,
CSV log and preview images; CPU, CUDA (optional autocast) and torchrun (DistributedDataParallel).

State lives in `out_dir`: `last.pt` (everything needed to resume), `model.pt` (the project's inference
checkpoint, float16), `log.csv`, `previews/step_XXXXXX.png`, and with `average_start` set
`model_averaged.pt` (the weight average of the checkpoints from that point of the run on, see averaging.py).
"""
from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import math
import os
import pickle
import random
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from riav_core.atomic_file import torch_save_atomically
from riav_core.geometry import relative_poses
from riav_core.model.checkpoint import build_model, load_model, save_checkpoint
from riav_core.model.config import DEFAULT_ITERS
from riav_core.model.riavmvs import RIAVMVS
from riav_core.text import clip_repr, first_line
from riav_core.train.augment import color_augment, scale_augment
from riav_core.train.averaging import WeightAverage
from riav_core.train.batchnorm import recalibrate_batchnorm, set_batchnorm_momentum
from riav_core.train.losses import LossConfig, pose_errors, pose_loss, total_loss
from riav_core.train.matching import matching_loss
from riav_core.train.run_state import RunStateError, identity_differences, summarise

TRAIN_STATE_FORMAT = "riav_ros.train_state/1"
#: The files a run writes in `out_dir` (previews aside): what starting a run afresh may remove, nothing else.
RUN_FILES = ("last.pt", "model.pt", "model_averaged.pt", "log.csv")
OBJECTIVES = ("paper", "matching", "pose")
#: TrainConfig fields a resumed run may change: its budget, where it runs and how often it reports.
FREE_ON_RESUME = frozenset({"steps", "max_minutes", "device", "num_threads", "num_workers", "out_dir", "resume",
                            "checkpoint_every", "log_every", "preview_every"})


class MatchingStage(nn.Module):
    """The model seen through `matching_volume`, so DistributedDataParallel can wrap matching pre-training."""

    def __init__(self, model: RIAVMVS):
        super().__init__()
        self.model = model

    def forward(self, images, intrinsics, cam_to_world, depth_range):
        return self.model.matching_volume(images, intrinsics, cam_to_world, depth_range)


@dataclass
class TrainConfig:
    """Every training knob in one place (YAML keys have the same names)."""

    variant: str = "full"
    height: int = 128                      #: training resolution, pixels (multiple of 32)
    width: int = 160
    num_views: int = 3                     #: reference + sources per sample
    batch_size: int = 1
    #: Batches whose gradients one optimiser step averages (effective batch = batch_size × this); `steps`
    #: counts optimiser steps. Why: a CPU or a small GPU holds one 320x256 sample, and batch-1 steps wander.
    grad_accumulation: int = 1
    iters: int = 4                         #: GRU iterations per depth pass during training
    steps: int = 4000
    lr: float = 1e-4
    weight_decay: float = 5e-5
    grad_clip: float = 1.0
    #: Step schedule: the learning rate halves at these fractions of `steps` (the paper: epochs 4, 8, 15 of 20).
    lr_milestones: tuple[float, ...] = (0.2, 0.4, 0.75)
    lr_factor: float = 0.5
    warmup_steps: int = 0
    min_depth: float = 0.25
    max_depth: float = 20.0
    #: Data: "synthetic" or a folder of scenes in the DeepVideoMVS export layout.
    data: str = "synthetic"
    synthetic_seed_offset: int = 0         #: training seeds are offset + sample index (the benchmark uses 10**6+)
    synthetic_frames: int = 120            #: trajectory length a sample's views are drawn from
    #: Share of synthetic sequences sampled like the node's test-time keyframe buffer instead of the paper's
    #: crawler (see SyntheticDatasetConfig.keyframe_share); synthetic data only.
    keyframe_sample_share: float = 0.0
    #: RealismConfig fields for the synthetic images, e.g. {read_noise_std: 0.01, jpeg_quality: 85} (realism.py).
    realism: dict[str, Any] = field(default_factory=dict)
    #: SceneConfig fields of the synthetic rooms, e.g. {glossy_prob: 0.3, multiscale_texture_prob: 0.5,
    #: low_texture_prob: 0.15} (synthetic/config.py); empty = the renderer's defaults.
    scene: dict[str, Any] = field(default_factory=dict)
    pose_noise_rotation_deg: float = 0.0   #: noise on the *given* poses (what the pose net learns to fix)
    pose_noise_translation_m: float = 0.0
    #: A second source mixed into `data` (a scene folder, or rgbd_folder:PATH[@START:END]); its samples make up
    #: `real_share` of the training samples and get the same given-pose noise (riav_core/data/mixing.py).
    real_data: str = ""
    real_share: float = 0.0
    #: riav-fit-registration JSON for the frame-NNNNNN folders of `data` and `real_data`: depth registered into
    #: the colour camera, the colour K and colour-camera poses ("" = the files as they are).
    registration: str = ""
    gt_pose_input_prob: float = 0.4        #: warp the pose-net input with ground truth this often (else pass 1)
    color_augment: bool = True
    scale_augment: bool = True
    clamp_prediction: bool = False         #: see LossConfig.clamp_prediction
    matching_weight: float = 0.0           #: see LossConfig.matching_weight
    amp: str = "none"                      #: "none", "bf16" or "fp16" autocast
    device: str = "auto"
    num_threads: int = 0                   #: torch CPU threads (0 = torch default)
    num_workers: int = 0
    out_dir: str = "runs/train"
    init_checkpoint: str = ""              #: start from these weights (project or official format)
    resume: bool = True                    #: continue from out_dir/last.pt when it exists
    checkpoint_every: int = 100
    log_every: int = 10
    preview_every: int = 250
    seed: int = 0
    #: "paper": the authors' objective on the whole model. "matching": matching pre-training of F-Net alone
    #: (two-hot cross-entropy on the cost volume, see matching.py), the stand-in for an ImageNet start.
    #: "pose": the pose net alone, supervised by the true relative poses (losses.pose_loss) from the given
    #: (noisy) ones and depth pass 1; the depth net, BatchNorm statistics included, stays as it started.
    objective: str = "paper"
    #: BatchNorm momentum for F-Net while training (0 = keep MnasNet's 0.0003, right only for a pretrained
    #: start; from scratch its running statistics lag far behind, see batchnorm.py).
    feature_bn_momentum: float = 0.0
    #: After a completed run, re-measure every BatchNorm's statistics over this many training samples before
    #: the final checkpoint is written (0 = off).
    bn_recalibration_samples: int = 0
    max_minutes: float = 0.0               #: stop (after checkpointing) when this wall time is used; 0 = no limit
    #: Weight averaging (SWA): from this fraction of `steps` on, every checkpoint written is added to a running
    #: mean of the weights, saved as model_averaged.pt beside model.pt. None = off.
    average_start: float | None = None

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TrainConfig":
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"unknown training options: {unknown}")
        typed = {}
        for key, value in values.items():
            default = names[key].default
            typed[key] = tuple(value) if isinstance(default, tuple) else value
        return cls(**typed)

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.grad_accumulation < 1:
            raise ValueError(f"grad_accumulation is a number of batches (>= 1), got {self.grad_accumulation}")
        if self.average_start is not None and not 0.0 <= self.average_start <= 1.0:
            raise ValueError(f"average_start is a fraction of the run (0-1) or None, got {self.average_start}")
        if self.objective == "pose" and self.bn_recalibration_samples:
            raise ValueError("objective 'pose' keeps the depth net's BatchNorm statistics as they started; "
                             "bn_recalibration_samples would re-measure them")
        if bool(self.real_data) != (0.0 < self.real_share < 1.0):
            raise ValueError(f"real_data and a real_share in (0, 1) go together, got real_data "
                             f"{clip_repr(self.real_data)} and real_share {clip_repr(self.real_share)}")


def learning_rate(config: TrainConfig, step: int) -> float:
    """Linear warm-up, then a step schedule (×lr_factor at each milestone fraction of the run)."""
    scale = 1.0
    if config.warmup_steps and step < config.warmup_steps:
        scale = (step + 1) / config.warmup_steps
    passed = sum(step >= m * config.steps for m in config.lr_milestones)
    return config.lr * scale * config.lr_factor ** passed


def build_dataset(config: TrainConfig) -> Dataset:
    """The training samples of `config.data`, with `config.real_data` mixed in at `config.real_share`."""
    primary = _source_dataset(config, config.data)
    if not config.real_data:
        return primary
    from riav_core.data.mixing import MixedDataset

    if config.real_data == "synthetic":
        raise ValueError("real_data must be recorded scenes (a folder or rgbd_folder:PATH), not synthetic")
    return MixedDataset(primary, _source_dataset(config, config.real_data), config.real_share,
                        (config.pose_noise_rotation_deg, config.pose_noise_translation_m), config.seed)


def _source_dataset(config: TrainConfig, source: str) -> Dataset:
    """Synthetic sequences (seeds offset + i), or every scene at or under `source` (DVMVS poses.txt scenes
    and frame-NNNNNN folders; ``rgbd_folder:PATH@START:END`` limits the frame numbers).

    Synthetic seeds must stay below the benchmark's first seed, or the held-out figures would be scored on
    training scenes; an offset override that reaches it is refused rather than trained on.
    """
    from riav_core.data import datasets, realism, rgbd_folder, synthetic
    from riav_core.evaluation.benchmark import TRAINING_SEED_LIMIT

    sample = datasets.SampleConfig(height=config.height, width=config.width)
    if source == "synthetic":
        noise = synthetic.NoiseConfig(pose_rotation_deg=config.pose_noise_rotation_deg,
                                      pose_translation_m=config.pose_noise_translation_m)
        camera = _options(realism.RealismConfig, config.realism, "realism")
        scene = _options(synthetic.SceneConfig, config.scene, "scene")
        data_config = datasets.SyntheticDatasetConfig(num_frames=config.synthetic_frames, sample=sample, noise=noise,
                                                      keyframe_share=config.keyframe_sample_share, realism=camera,
                                                      scene=scene)
        samples = config.steps * config.batch_size * config.grad_accumulation
        sequences = max(1, samples // data_config.samples_per_sequence + 1)
        if config.synthetic_seed_offset < 0 or config.synthetic_seed_offset + sequences > TRAINING_SEED_LIMIT:
            raise ValueError(f"synthetic_seed_offset {config.synthetic_seed_offset} + {sequences} sequences leaves the "
                             f"training seeds [0, {TRAINING_SEED_LIMIT}); seeds from {TRAINING_SEED_LIMIT} on are the "
                             "held-out benchmark's and validation's")
        return datasets.SyntheticDataset(range(config.synthetic_seed_offset, config.synthetic_seed_offset + sequences),
                                         data_config)
    if config.keyframe_sample_share and config.data != "synthetic":
        raise ValueError("keyframe_sample_share applies to synthetic data only; scene folders use the crawler")
    if source.startswith(datasets.RGBD_FOLDER_PREFIX):
        folder, frames = datasets.parse_rgbd_folder_spec(source)
    else:
        folder, frames = Path(source), None
    registration = rgbd_folder.read_registration(config.registration) if config.registration else None
    dataset = datasets.SceneDataset(datasets.read_scenes(folder, frames, registration), sample)  # FileNotFoundError
    if len(dataset) == 0:
        raise ValueError(f"{folder}: the crawler found no training triplets (too few frames or too little motion)")
    return dataset


def _options(cls: type, values: dict[str, Any], what: str) -> Any:
    """`cls(**values)` for a mapping from YAML (lists become tuples); unknown keys are one error naming them."""
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"unknown {what} options: {clip_repr(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def _device(config: TrainConfig) -> torch.device:
    if config.device == "auto":
        if dist.is_initialized() and torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(config.device)


def _batches(loader: DataLoader, sampler: DistributedSampler | None) -> Iterator[dict]:
    epoch = 0
    while True:
        if sampler is not None:
            sampler.set_epoch(epoch)
        yield from loader
        epoch += 1


def load_train_state(path: Path, mmap: bool = False) -> dict[str, Any]:
    """Read `last.pt` without running code from it: tensors and plain Python data only (weights_only).

    A training state is nothing else (state dicts, RNG states, the config as a dict), so no allow-list is
    needed; a file holding any other object, e.g. one planted to run code when unpickled, is refused, and so
    is one that is no torch file at all or is cut short (ValueError either way). `mmap`: map the tensors
    instead of reading them, for a look at the small entries of a large state.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as exc:
        raise ValueError(f"{path}: refusing to load it: it holds more than tensors and plain data "
                         f"({first_line(exc)})") from None
    except (RuntimeError, EOFError, ValueError) as exc:  # no torch file, or a truncated one
        raise ValueError(f"{path}: cannot read it as a training state ({first_line(exc)})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path} is not a training state (a {type(state).__name__}, not a dict)")
    return state


class Trainer:
    """One training run; `run()` trains until `config.steps` (resuming where `last.pt` left off)."""

    def __init__(self, config: TrainConfig, dataset: Dataset | None = None, model: RIAVMVS | None = None):
        """`model`: the already loaded `init_checkpoint` (saves reading it twice); trained in place."""
        self.config = config
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        if self.distributed and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        self.rank = dist.get_rank() if self.distributed else 0
        if config.num_threads:
            torch.set_num_threads(config.num_threads)
        self.device = _device(config)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        torch.manual_seed(config.seed + self.rank)
        random.seed(config.seed + self.rank)
        self.out_dir = Path(config.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.dataset = dataset if dataset is not None else build_dataset(config)

        if config.init_checkpoint:
            self.model: RIAVMVS = model if model is not None else load_model(config.init_checkpoint,
                                                                             variant=config.variant)
            started = self.model.config.trained_depth_range
            if started != (config.min_depth, config.max_depth) and self.rank == 0:
                # Said aloud: a config that forgot min/max_depth would otherwise retrain on other planes unnoticed.
                print(f"riav-train: {config.init_checkpoint} was trained on {started[0]:g}-{started[1]:g} m planes; "
                      f"this run uses {config.min_depth:g}-{config.max_depth:g} m (min_depth/max_depth)", flush=True)
            # The checkpoints this run writes must record the range and size it trains at, not the start's.
            self.model.config = self.model.config.with_(min_depth=config.min_depth, max_depth=config.max_depth,
                                                        train_height=config.height, train_width=config.width)
        else:
            self.model = build_model(config.variant, min_depth=config.min_depth, max_depth=config.max_depth,
                                     train_height=config.height, train_width=config.width,
                                     default_iters=max(config.iters, DEFAULT_ITERS))
        self.model.to(self.device).train()
        if config.feature_bn_momentum:
            set_batchnorm_momentum(self.model.depth.feature_extractor, config.feature_bn_momentum)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.step = 0
        self.history: list[dict[str, float]] = []
        self.average: WeightAverage | None = WeightAverage() if config.average_start is not None else None
        self._averaged_step = -1                #: the step last added to `average` (never add one twice)
        #: Set to stop: the loop ends after the current step, then saves. ``stop_event`` is the same request from
        #: a signal handler or another thread (riav_core.stop_signal.StopRequest.event).
        self.stop_requested = False
        self.stop_event: threading.Event | None = None
        #: Called with every step's row (loss parts, seconds, step) after the step: progress bars, monitors.
        self.on_step: Callable[[dict[str, float]], None] | None = None
        self._resume()
        if config.objective == "pose" and not (self.model.config.use_pose_net and not self.distributed):
            raise ValueError(f"objective 'pose' needs a variant with a pose net (this is {self.model.variant}) "
                             "and one process (it trains without DistributedDataParallel)")
        trained = MatchingStage(self.model) if config.objective == "matching" else self.model
        self.net = (DistributedDataParallel(trained, device_ids=[self.device.index] if self.device.type == "cuda"
                                            else None, find_unused_parameters=True)
                    if self.distributed else trained)
        self.loss_config = LossConfig(clamp_prediction=config.clamp_prediction,
                                      matching_weight=config.matching_weight)

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested or (self.stop_event is not None and self.stop_event.is_set())

    @stop_requested.setter
    def stop_requested(self, value: bool) -> None:
        self._stop_requested = value

    # ---------------------------------------------------------------------------------------------------------
    def _resume(self) -> None:
        path = self.out_dir / "last.pt"
        if not (self.config.resume and path.exists()):
            return
        state = load_train_state(path)
        if state.get("format") != TRAIN_STATE_FORMAT:
            raise ValueError(f"{path} is not a training state ({state.get('format')})")
        recorded = self.recorded_identity(state)
        differences = identity_differences(recorded, self.run_identity()) if recorded else []
        if differences:
            raise RunStateError(f"{path} belongs to a run with another configuration: {summarise(differences)}. "
                                "Not resuming it: choose another out_dir, or set resume false to start over there")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        torch.set_rng_state(state["torch_rng"])
        random.setstate(state["python_rng"])
        if self.average is not None and state.get("average"):
            self.average = WeightAverage.restore(state["average"]["weights"])
            self._averaged_step = int(state["average"]["step"])
        self.restore_extra_state(state)

    def run_identity(self) -> dict[str, Any]:
        """What makes two sittings one run: every config field but those a resumed run may change."""
        return {k: v for k, v in dataclasses.asdict(self.config).items() if k not in FREE_ON_RESUME}

    def recorded_identity(self, state: Mapping[str, Any]) -> Mapping[str, Any]:
        """The identity a last.pt recorded: the config it was written with ({} if none)."""
        recorded = state.get("train_config")
        return recorded if isinstance(recorded, Mapping) else {}

    def extra_state(self) -> dict[str, Any]:
        """Entries a subclass adds to last.pt (e.g. fine-tuning's validation history); restored on resume."""
        return {}

    def restore_extra_state(self, state: dict[str, Any]) -> None:
        """Take back what `extra_state` stored, from a resumed last.pt."""

    def save(self) -> None:
        if self.rank != 0:
            return
        self._add_to_average()
        averaging = self.average is not None and self._averaged_step == self.step  # also when added by a subclass
        state = {"format": TRAIN_STATE_FORMAT, "model": self.model.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "step": self.step,
                 "train_config": dataclasses.asdict(self.config), "torch_rng": torch.get_rng_state(),
                 "python_rng": random.getstate()}
        if self.average is not None and self.average.count:
            state["average"] = {"weights": self.average.export(), "step": self._averaged_step}
        state.update(self.extra_state())
        torch_save_atomically(state, self.out_dir / "last.pt")  # never a half-written resume file
        save_checkpoint(self.model, self.out_dir / "model.pt",
                        metadata={"steps": self.step, "train_config": dataclasses.asdict(self.config)})
        if averaging:
            averaged = self.average.to_model(copy.deepcopy(self.model))
            save_checkpoint(averaged, self.out_dir / "model_averaged.pt",
                            metadata={"steps": self.step, "averaged_checkpoints": self.average.count,
                                      "train_config": dataclasses.asdict(self.config)})

    def _add_to_average(self) -> bool:
        """Add the current weights to the running average when the run is past `average_start`; True if they
        were added now (once per step, whoever asks first)."""
        start = self.config.average_start
        if self.average is None or self.step < start * self.config.steps or self.step == self._averaged_step:
            return False
        self.average.add(self.model.state_dict())
        self._averaged_step = self.step
        return True

    # ---------------------------------------------------------------------------------------------------------
    def train_step(self, batch: Mapping[str, torch.Tensor] | Sequence[Mapping[str, torch.Tensor]]) -> dict[str, float]:
        """One optimiser step. Given a list of batches, their gradients are accumulated (the mean of their
        losses) into one step, as one batch of all of them would give (up to BatchNorm's batch statistics)."""
        batches = [batch] if isinstance(batch, Mapping) else list(batch)
        if not batches:
            raise ValueError("train_step needs at least one batch")
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(self.config, self.step)
        self.optimizer.zero_grad(set_to_none=True)
        rows = []
        for index, one in enumerate(batches):
            # DDP all-reduces gradients on every backward unless told not to: only the last one needs it.
            last = index == len(batches) - 1
            with self.net.no_sync() if self.distributed and not last else contextlib.nullcontext():
                loss, row = self._loss(one)
                (loss / len(batches)).backward()
            rows.append(row)
        row = {key: float(np.mean([r[key] for r in rows if key in r])) for key in rows[-1]}
        row["grad_norm"] = float(self._optimise(row))
        row["lr"] = self.optimizer.param_groups[0]["lr"]
        return row

    def _loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """The training loss of one batch (augmented here) and its logged parts."""
        cfg = self.config
        batch = {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in batch.items()}
        if cfg.scale_augment:
            batch = scale_augment(batch, (cfg.min_depth, cfg.max_depth))
        images = color_augment(batch["images"]) if cfg.color_augment else batch["images"]
        if cfg.objective == "matching":
            return self._matching_loss(batch, images)
        if cfg.objective == "pose":
            return self._pose_loss(batch, images)
        pose_input_depth = None
        if self.model.config.use_pose_net and random.random() < cfg.gt_pose_input_prob:
            pose_input_depth = batch["depth"]
        amp_dtype = self._amp_dtype
        with torch.autocast(self.device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            out = self.net(images, batch["intrinsics"], batch.get("cam_to_world_noisy", batch["cam_to_world"]), iters=cfg.iters,
                           depth_range=(cfg.min_depth, cfg.max_depth), pose_input_depth=pose_input_depth)
        loss, parts = total_loss(out, batch, (cfg.min_depth, cfg.max_depth), cfg.iters, self.loss_config)
        final = out["depth"].detach()
        gt = batch["depth"]
        valid = (gt >= cfg.min_depth) & (gt <= cfg.max_depth)
        abs_rel = ((final - gt).abs() / gt.clamp(min=1e-6))[valid].mean().item() if valid.any() else float("nan")
        self._last = (batch, final)
        return loss, {"loss": float(loss.detach()), **parts, "abs_rel": abs_rel}

    @property
    def _amp_dtype(self) -> torch.dtype | None:
        return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.config.amp)

    def _optimise(self, row: dict[str, float]) -> torch.Tensor:
        """Clip the accumulated gradient and step (skipped on a non-finite gradient, which `row` records)."""
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        if torch.isfinite(grad_norm):
            self.optimizer.step()
        else:
            row["skipped_nonfinite"] = 1.0
        self.step += 1
        return grad_norm

    def _pose_loss(self, batch: dict[str, torch.Tensor], images: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """The pose objective on one batch: pass 1 and the pose net from the given poses, as at test time (pass 1's
        depth warps the pose-net input, ground truth `gt_pose_input_prob` of the time), against the true poses."""
        cfg = self.config
        pose_input_depth = batch["depth"] if random.random() < cfg.gt_pose_input_prob else None
        self.model.depth.eval()  # not trained: in train mode its BatchNorm statistics would still move
        given = batch.get("cam_to_world_noisy", batch["cam_to_world"])
        out = self.model.pose_pass(images, batch["intrinsics"], given, cfg.iters, (cfg.min_depth, cfg.max_depth),
                                   pose_input_depth)
        truth = relative_poses(batch["cam_to_world"])
        loss = pose_loss(out["relative_pose_corrected"], truth)
        self._last = (batch, out["depth_pass1"])  # the depth the pose net saw, for previews
        with torch.no_grad():
            rotation, translation = pose_errors(out["relative_pose_corrected"], truth)
            given_rotation, given_translation = pose_errors(out["relative_pose"], truth)
        return loss, {"loss": float(loss.detach()), "rotation_deg": math.degrees(float(rotation.mean())),
                      "translation_cm": 100 * float(translation.mean()),
                      "given_rotation_deg": math.degrees(float(given_rotation.mean())),
                      "given_translation_cm": 100 * float(given_translation.mean())}

    def _matching_loss(self, batch: dict[str, torch.Tensor], images: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """Matching pre-training's loss on one batch, with the true poses (the pose net is not part of it)."""
        cfg = self.config
        amp_dtype = self._amp_dtype
        with torch.autocast(self.device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            volume, bins = self.net(images, batch["intrinsics"], batch["cam_to_world"], (cfg.min_depth, cfg.max_depth))
        loss, parts = matching_loss(volume, batch["depth"], bins)
        winner = bins[volume.detach().argmax(1, keepdim=True)]                 # winner-take-all depth at 1/4
        self._last = (batch, torch.nn.functional.interpolate(winner, size=batch["depth"].shape[-2:], mode="nearest"))
        return loss, {"loss": float(loss.detach()), "matching": float(loss.detach()), **parts}

    def run(self) -> list[dict[str, float]]:
        cfg = self.config
        sampler = DistributedSampler(self.dataset, shuffle=True, seed=cfg.seed) if self.distributed else None
        loader = DataLoader(self.dataset, batch_size=cfg.batch_size, shuffle=sampler is None, sampler=sampler,
                            num_workers=cfg.num_workers, drop_last=True,
                            generator=torch.Generator().manual_seed(cfg.seed + self.step))
        log_path = self.out_dir / "log.csv"
        writer = None
        start = time.monotonic()
        window: list[dict[str, float]] = []
        batches = _batches(loader, sampler)
        try:
            while self.step < cfg.steps and not self.stop_requested:
                tick = time.monotonic()
                row = self.train_step([next(batches) for _ in range(cfg.grad_accumulation)])
                row["seconds"] = time.monotonic() - tick
                row["step"] = self.step
                window.append(row)
                self.history.append(row)
                if self.on_step is not None:
                    self.on_step(row)
                if self.rank == 0 and (self.step % cfg.log_every == 0 or self.step == cfg.steps):
                    writer = self._log(log_path, window, writer)
                    window = []
                if self.step % cfg.checkpoint_every == 0:
                    self.save()
                if self.rank == 0 and cfg.preview_every and self.step % cfg.preview_every == 0:
                    self._preview()
                if cfg.max_minutes and time.monotonic() - start > 60 * cfg.max_minutes:
                    break
            if self.step >= cfg.steps and cfg.bn_recalibration_samples and self.rank == 0:
                self.recalibrate_batchnorm(cfg.bn_recalibration_samples)
        finally:
            self.save()
            if writer is not None:
                writer[1].close()
        return self.history

    def recalibrate_batchnorm(self, samples: int) -> int:
        """Population BatchNorm statistics over `samples` training samples (fixed choice, no augmentation),
        measured with the forward this run trains; the weights do not change."""
        cfg = self.config
        picks = torch.randperm(len(self.dataset), generator=torch.Generator().manual_seed(cfg.seed))[:samples]
        depth_range = (cfg.min_depth, cfg.max_depth)

        def batches():
            for index in picks.tolist():
                sample = self.dataset[index]
                yield {k: v[None].to(self.device) for k, v in sample.items() if torch.is_tensor(v)}

        def forward(model: RIAVMVS, batch: dict) -> None:
            if cfg.objective == "matching":
                model.matching_volume(batch["images"], batch["intrinsics"], batch["cam_to_world"], depth_range)
            else:
                model(batch["images"], batch["intrinsics"], batch.get("cam_to_world_noisy", batch["cam_to_world"]),
                      iters=cfg.iters, depth_range=depth_range)

        used = recalibrate_batchnorm(self.model, batches(), forward)
        self.model.train()
        print(f"riav-train: BatchNorm statistics re-measured over {used} samples", flush=True)
        return used

    def log_keys(self) -> list[str]:
        """Columns of log.csv and the printed log line."""
        columns = {"matching": ["step", "loss", "matching", "plane_error", "peak_probability"],
                   "pose": ["step", "loss", "rotation_deg", "translation_cm", "given_rotation_deg",
                            "given_translation_cm"]}
        default = ["step", "loss", "sequence", "softargmin", "photometric", "matching", "abs_rel"]
        return columns.get(self.config.objective, default) + ["grad_norm", "lr", "seconds"]

    def _log(self, path: Path, window: list[dict[str, float]], writer):
        keys = self.log_keys()
        mean = {}
        for k in keys:
            values = [r[k] for r in window if k in r and not math.isnan(r[k])]
            mean[k] = float(np.mean(values)) if values else float("nan")
        mean["step"] = window[-1]["step"]
        if writer is None:
            new = not path.exists()
            handle = path.open("a", newline="")
            writer = (csv.DictWriter(handle, fieldnames=keys), handle)
            if new:
                writer[0].writeheader()
        writer[0].writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in mean.items()})
        writer[1].flush()
        print(" ".join(f"{k}={mean[k]:.4g}" for k in keys if not math.isnan(mean[k])), flush=True)
        return writer

    def _preview(self) -> None:
        from riav_core.evaluation.preview import save_preview

        batch, depth = self._last
        save_preview(self.out_dir / "previews" / f"step_{self.step:06d}.png", batch["images"][0, 0],
                     batch["depth"][0, 0], depth[0, 0], (self.config.min_depth, self.config.max_depth))
