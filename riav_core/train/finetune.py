"""Fine-tuning a checkpoint on the user's own posed recordings, with or without ground-truth depth.

    sequences = [PosedSequence(images, K, cam_to_world, depth=None), ...]
    result = finetune(sequences, FinetuneConfig(init_checkpoint="", out_dir="runs/ft", output="ft.pt", steps=200))

Why: synthetic pre-training leaves a domain gap on real video; a robot's own recordings of its own world close
it. Samples (reference + measurement frames) are the ones the node predicts at run time: each sequence's poses
go through the DeepVideoMVS keyframe buffer (`keyframes.simulate`, the node's KeyframeBuffer), optionally plus
the DVMVS training crawler's triplets; a sequence may also bring its own rows (riav-finetune records the
pipeline's jobs). With depth on every training reference the authors' supervised objective is used
(losses.total_loss), otherwise the self-supervised photometric one (self_supervised.py).

The held-out tail of every sequence (the last `val_fraction` of its keyframe predictions) validates: mean
minimum reprojection error, plus abs-rel/δ when it has ground truth. The start checkpoint is validated first,
and `output` holds validated weights that never score worse than the start's (`output_choice`): with ground
truth the best abs-rel so far; without, the newest weights whose photometric error is no worse than the
start's, because the photometric error flattens long before depth stops improving; or, on request, the weight
average (SWA) of the validated weights from half-way through the run on, which smooths out the step-to-step
wander of a constant learning rate.
Everything else is riav-train's Trainer: resumable from out_dir/last.pt, SIGTERM-safe, log.csv.

Resuming: out_dir is never trusted. Its last.pt is read as tensors and plain data only (no code in it runs),
and it is resumed only when it records the same run (`run_identity`: the start checkpoint's sha256, the
training data, the output and every configuration field but the budget and where it runs); anything else is
refused (RunStateError, naming what differs) unless `overwrite`, which starts afresh and removes only the
files a run writes (trainer.RUN_FILES).
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from riav_core import keyframes
from riav_core.model.checkpoint import DEFAULT_WEIGHTS, load_model, save_checkpoint
from riav_core.data import datasets
from riav_core.evaluation.metrics import MetricsAccumulator, MetricsConfig
from riav_core.export.onnx_file import file_sha256
from riav_core.geometry import resize_intrinsics
from riav_core.text import clip_repr
from riav_core.train.augment import color_augment
from riav_core.train.self_supervised import SelfSupervisedConfig, self_supervised_loss, validation_photometric_error
from riav_core.train.run_state import RunStateError, identity_differences, plain, summarise
from riav_core.train.trainer import RUN_FILES, TRAIN_STATE_FORMAT, TrainConfig, Trainer, load_train_state

SUPERVISION = ("auto", "supervised", "self_supervised")
#: What `output` holds: "best" = the lowest validation score so far; "latest" = the newest validated weights
#: that score no worse than the start; "average" = as latest, but from `average_start` of the run on the weight
#: average (SWA) of the weights at every validation since then; "auto" = best when depth is validated
#: (abs-rel), latest when only the photometric error is.
OUTPUT_CHOICES = ("auto", "best", "latest", "average")
#: Where the average begins when output_choice is "average" and `average_start` is not given.
DEFAULT_AVERAGE_START = 0.5
#: `steps` of a run limited only by time (max_minutes): a budget no run reaches.
UNBOUNDED_STEPS = 10**9
TRAINABLE = ("all", "no_features", "refinement")
#: Modules trained by each `trainable` choice (prefixes of parameter names; "all" trains everything).
_TRAINED_PREFIXES = {"refinement": ("depth.update_block.", "depth.prob_net.", "depth.context_zqr_convs.")}
_FROZEN_PREFIXES = {"no_features": ("depth.feature_extractor.", "depth.feature_shrinker.")}


@dataclass
class PosedSequence:
    """One recording in memory: frames in time order with their intrinsics and camera-to-world poses.

    images [N,H,W,3] uint8 (or float in [0,1]) RGB; K [3,3] or [N,3,3] pixels at the images' size;
    cam_to_world [N,4,4] metres, OpenCV optical axes (NaN rows = no pose); depth [N,H,W] metres of ground
    truth (0 or NaN = invalid), or None; stamps [N] seconds (needed only by a keyframe timeout rule).
    `samples` are explicit (reference, measurement…) frame-index rows; None lets the keyframe buffer choose.
    """

    images: np.ndarray
    K: np.ndarray
    cam_to_world: np.ndarray
    depth: np.ndarray | None = None
    stamps: np.ndarray | None = None
    samples: Sequence[tuple[int, ...]] | None = None
    name: str = ""

    def __post_init__(self) -> None:
        n = len(self.images)
        if np.asarray(self.images).ndim != 4 or np.asarray(self.images).shape[-1] != 3:
            raise ValueError(f"images must be [N,H,W,3], got shape {np.asarray(self.images).shape}")
        if np.asarray(self.cam_to_world).shape != (n, 4, 4):
            raise ValueError(f"cam_to_world must be [{n},4,4], got {np.asarray(self.cam_to_world).shape}")
        if np.asarray(self.K).shape not in ((3, 3), (n, 3, 3)):
            raise ValueError(f"K must be [3,3] or [{n},3,3], got {np.asarray(self.K).shape}")
        if self.depth is not None and np.asarray(self.depth).shape != np.asarray(self.images).shape[:3]:
            raise ValueError(f"depth must be [N,H,W] = {np.asarray(self.images).shape[:3]}, "
                             f"got {np.asarray(self.depth).shape}")
        if self.stamps is not None and len(self.stamps) != n:
            raise ValueError(f"got {len(self.stamps)} stamps for {n} frames")

    def __len__(self) -> int:
        return len(self.images)

    def intrinsics(self, frame: int) -> np.ndarray:
        K = np.asarray(self.K, dtype=np.float64)
        return K if K.ndim == 2 else K[frame]


@dataclass
class FinetuneConfig(TrainConfig):
    """TrainConfig with fine-tuning defaults, plus how samples are chosen, validated and supervised."""

    #: The authors' training rate; the rate of every fine-tuning run measured in docs/finetune.md.
    lr: float = 1e-4
    lr_milestones: tuple[float, ...] = ()  #: constant learning rate
    checkpoint_every: int = 25             #: also how often the held-out tail is validated
    log_every: int = 5
    preview_every: int = 0
    #: The pose net's input is warped with the model's own depth, as at run time (real ground truth has holes).
    gt_pose_input_prob: float = 0.0
    output: str = "finetuned.pt"          #: the kept checkpoint (output_choice; project format, load_model reads it)
    #: "auto": supervised when every training reference has ground truth, else self-supervised.
    supervision: str = "auto"
    val_fraction: float = 0.2              #: held-out tail of each sequence's keyframe predictions
    val_max_samples: int = 16              #: validation samples used (evenly spaced over the held-out tails)
    val_iters: int = 0                     #: GRU iterations at validation (0 = `iters`)
    n_measurement_frames: int = 2          #: measurement frames per sample, the node's n_measurement_frames
    keyframe_config: keyframes.KeyframeConfig = field(default_factory=keyframes.KeyframeConfig)
    crawler_samples: bool = False          #: also train on the DVMVS crawler's triplets (2 measurement frames)
    #: Which parameters learn: "all", "no_features" (F-Net frozen), "refinement" (GRU and heads only).
    #: F-Net frozen is the measured best on a few minutes of recordings: fewer weights to fit to their noise.
    trainable: str = "no_features"
    smoothness_weight: float = 1e-3        #: self-supervised edge-aware smoothness weight
    #: Supervised: keep the recordings' metric scale. Pre-training scales the world (×0.67–1.5) so that one
    #: network serves every scene; a robot's own recordings have one scale, and fitting it pays (docs/finetune.md).
    scale_augment: bool = False
    output_choice: str = "auto"            #: which validated weights `output` holds (OUTPUT_CHOICES)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.supervision not in SUPERVISION:
            raise ValueError(f"supervision must be one of {SUPERVISION}, got {self.supervision!r}")
        if self.output_choice not in OUTPUT_CHOICES:
            raise ValueError(f"output_choice must be one of {OUTPUT_CHOICES}, got {self.output_choice!r}")
        if self.lr_milestones and self.steps >= UNBOUNDED_STEPS:
            raise ValueError("lr_milestones are fractions of the run: they need a step budget")
        if self.output_choice == "average":
            if self.average_start is None:
                self.average_start = DEFAULT_AVERAGE_START
            if self.steps >= UNBOUNDED_STEPS:
                raise ValueError("output_choice 'average' starts at a fraction of the run: it needs a step budget")
        if self.trainable not in TRAINABLE:
            raise ValueError(f"trainable must be one of {TRAINABLE}, got {self.trainable!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.crawler_samples and self.n_measurement_frames != 2:
            raise ValueError("crawler_samples gives triplets: it needs n_measurement_frames = 2")


# ------------------------------------------------------------------------------------------ samples

def keyframe_rows(sequence: PosedSequence, n_measurement_frames: int,
                  config: keyframes.KeyframeConfig = keyframes.KeyframeConfig()) -> list[tuple[int, ...]]:
    """(reference, measurement…) of every prediction the node's keyframe buffer makes on this sequence with
    exactly `n_measurement_frames` measurement frames, in time order (explicit `samples` win)."""
    if sequence.samples is not None:
        rows = [tuple(int(i) for i in row) for row in sequence.samples]
    else:
        poses = np.asarray(sequence.cam_to_world, dtype=np.float64)
        stamps = None if sequence.stamps is None else [float(s) for s in sequence.stamps]
        rows = [(ref, *meas) for ref, meas in keyframes.simulate(poses, n_measurement_frames, stamps=stamps,
                                                                 **dataclasses.asdict(config))]
    bad = [row for row in rows if not all(0 <= i < len(sequence) for i in row)]
    if bad:
        raise ValueError(f"sample {bad[0]} indexes outside the sequence's {len(sequence)} frames")
    return [row for row in rows if len(row) == n_measurement_frames + 1]


def split_tail(rows: Sequence[tuple[int, ...]], val_fraction: float) -> tuple[list[tuple[int, ...]], int]:
    """Validation rows = the last `val_fraction` of the time-ordered predictions (at least one when the
    fraction is > 0 and there are two or more); returns them and the first held-out frame index."""
    if val_fraction <= 0 or len(rows) < 2:
        return [], math.inf
    held = min(len(rows) - 1, max(1, round(val_fraction * len(rows))))
    tail = list(rows[-held:])
    return tail, min(row[0] for row in tail)


def build_samples(sequences: Sequence[PosedSequence], config: FinetuneConfig
                  ) -> tuple[list[tuple[int, ...]], list[tuple[int, ...]]]:
    """Training and validation rows (sequence index, reference, measurement…).

    Training rows use only frames before the held-out tail, so no validation reference is ever trained on.
    """
    train, val = [], []
    for s, sequence in enumerate(sequences):
        rows = keyframe_rows(sequence, config.n_measurement_frames, config.keyframe_config)
        tail, first_held = split_tail(rows, config.val_fraction)
        candidates = list(rows)
        if config.crawler_samples:
            candidates += [tuple(t) for t in datasets.training_triplets(np.asarray(sequence.cam_to_world))]
        train += [(s, *row) for row in candidates if max(row) < first_held]
        val += [(s, *row) for row in tail]
    return train, val


def has_ground_truth(sequence: PosedSequence, frame: int, min_valid_pixels: int = 100) -> bool:
    if sequence.depth is None:
        return False
    depth = np.asarray(sequence.depth[frame])
    return int((np.isfinite(depth) & (depth > 0)).sum()) > min_valid_pixels


class FinetuneDataset(Dataset):
    """The training-sample dict of datasets.py (images, depth, intrinsics, cam_to_world, frame_indices) from
    in-memory sequences, resized to the training size; depth is zeros (invalid) where there is none."""

    def __init__(self, sequences: Sequence[PosedSequence], rows: Sequence[tuple[int, ...]], height: int,
                 width: int) -> None:
        self.sequences = list(sequences)
        self.rows = [tuple(int(v) for v in row) for row in rows]
        self.size_hw = (int(height), int(width))

    def __len__(self) -> int:
        return len(self.rows)

    def _image(self, sequence: PosedSequence, frame: int) -> tuple[np.ndarray, np.ndarray]:
        image = np.asarray(sequence.images[frame])
        image = image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else image.astype(np.float32)
        K = resize_intrinsics(sequence.intrinsics(frame), image.shape[1::-1], self.size_hw[::-1])
        return datasets.resize_image(image, self.size_hw), K

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        s, *frames = self.rows[index]
        sequence = self.sequences[s]
        views = [self._image(sequence, f) for f in frames]
        if sequence.depth is None:
            depth = np.zeros(self.size_hw, dtype=np.float32)
        else:
            depth = np.nan_to_num(np.asarray(sequence.depth[frames[0]], dtype=np.float32), nan=0.0, posinf=0.0)
            depth = datasets.resize_depth(np.where(depth > 0, depth, 0.0).astype(np.float32), self.size_hw)
        return {"images": torch.from_numpy(np.stack([v[0] for v in views])).permute(0, 3, 1, 2).contiguous(),
                "depth": torch.from_numpy(np.ascontiguousarray(depth))[None],
                "intrinsics": torch.from_numpy(np.stack([v[1] for v in views])).float(),
                "cam_to_world": torch.from_numpy(np.asarray(sequence.cam_to_world)[frames]).float(),
                "frame_indices": torch.as_tensor(frames, dtype=torch.long)}


# ------------------------------------------------------------------------------------------ resuming

#: FinetuneConfig fields a resumed run may change: its budget, where it runs, how often it reports, and the
#: fields `prepare` takes from the start checkpoint (whose sha256 the identity holds instead).
_FREE_ON_RESUME = frozenset({"steps", "max_minutes", "device", "num_threads", "num_workers", "out_dir", "resume",
                             "log_every", "preview_every", "init_checkpoint", "variant", "min_depth", "max_depth"})


def sequences_sha256(sequences: Sequence[PosedSequence]) -> str:
    """A hash of everything a run trains and validates on: frames, intrinsics, poses, depth, stamps, samples."""
    digest = hashlib.sha256()
    for sequence in sequences:
        for name in ("images", "K", "cam_to_world", "depth", "stamps"):
            value = getattr(sequence, name)
            if value is None:
                digest.update(f"{name}:none;".encode())
                continue
            array = np.ascontiguousarray(value)
            digest.update(f"{name}:{array.dtype.str}:{array.shape};".encode())
            digest.update(memoryview(array).cast("B"))
        rows = None if sequence.samples is None else [[int(i) for i in row] for row in sequence.samples]
        digest.update(json.dumps(rows).encode() + b";")
    return digest.hexdigest()


def run_identity(config: FinetuneConfig, sequences: Sequence[PosedSequence] | None = None,
                 source: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What makes two runs the same run, as plain data: the start checkpoint's sha256 (the same file under
    another path is the same start), the training data's (when `sequences` are given), the resolved output
    path, every config field not in _FREE_ON_RESUME, and the caller's `source` entries (riav-finetune: the
    bags and topics, known before any bag is read)."""
    identity: dict[str, Any] = {"checkpoint_sha256": file_sha256(config.init_checkpoint or DEFAULT_WEIGHTS)}
    if sequences is not None:
        identity["data_sha256"] = sequences_sha256(sequences)
    identity.update({k: v for k, v in dataclasses.asdict(config).items() if k not in _FREE_ON_RESUME})
    identity["output"] = str(Path(config.output).resolve())
    for key, value in (source or {}).items():
        if key in identity:
            raise ValueError(f"source entry {key!r} would hide the run's own {key!r}")
        identity[key] = value
    return plain(identity)


def recorded_identity(out_dir: str | Path) -> dict[str, Any]:
    """The identity out_dir/last.pt records ({} for a state written without one), read without running any of
    its code (load_train_state); RunStateError for a file that is no training state or holds other objects."""
    path = Path(out_dir) / "last.pt"
    try:
        state = load_train_state(path, mmap=True)
    except (ValueError, OSError) as err:
        raise RunStateError(f"{out_dir} cannot be resumed: {err}") from None
    if state.get("format") != TRAIN_STATE_FORMAT:
        raise RunStateError(f"{out_dir} cannot be resumed: its last.pt is not a training state "
                            f"(format {clip_repr(state.get('format'))})")
    return identity_in(state)


def identity_in(state: Mapping[str, Any]) -> dict[str, Any]:
    """The run identity a fine-tuning state records ({} for one written without it)."""
    identity = (state.get("finetune") or {}).get("identity") if isinstance(state.get("finetune"), dict) else None
    return identity if isinstance(identity, dict) else {}


def plan_resume(out_dir: str | Path, identity: Mapping[str, Any], overwrite: bool = False,
                resume: bool = True) -> bool:
    """True: resume out_dir's last.pt; False: start afresh. Changes nothing.

    An empty or missing out_dir starts afresh. With `resume`, a last.pt that records the same identity (every
    key of `identity`) resumes. Anything else refuses (RunStateError saying why) unless `overwrite`, which
    starts afresh (`clear_run_files` then removes what an earlier run wrote, and nothing else).
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir() or not any(not _is_left_over(entry) for entry in out_dir.iterdir()):
        return False
    afresh = "pass overwrite=True / --overwrite to start afresh, or choose another out_dir / --work-dir"
    if resume and os.path.lexists(out_dir / "last.pt"):
        try:
            differences = identity_differences(recorded_identity(out_dir), identity)
        except RunStateError as err:
            if overwrite:
                return False
            raise RunStateError(f"{err}; {afresh}") from None
        if not differences:
            return True
        if overwrite:
            return False
        raise RunStateError(f"{out_dir} holds a fine-tuning run with another configuration: "
                            f"{summarise(differences)}. Not resuming it: {afresh}")
    if overwrite:
        return False
    reason = "holds no fine-tuning run to resume" if resume else "holds files and resume is off"
    raise RunStateError(f"{out_dir} is not empty and {reason}; {afresh}")


def _is_left_over(path: Path) -> bool:
    """A temporary file of an interrupted atomic write of a run file (`.last.pt.<random>.tmp`, atomic_file)."""
    name = path.name
    return (name.startswith(".") and name.endswith(".tmp") and not path.is_dir()
            and any(name.startswith(f".{run_file}.") for run_file in RUN_FILES))


def clear_run_files(out_dir: str | Path) -> list[Path]:
    """Remove the files a run writes in out_dir (trainer.RUN_FILES, and temporary files a killed run left of
    them; a symlink itself, never its target)."""
    out_dir = Path(out_dir)
    paths = [out_dir / name for name in RUN_FILES]
    if out_dir.is_dir():
        paths += sorted(entry for entry in out_dir.iterdir() if _is_left_over(entry))
    removed = []
    for path in paths:
        if path.is_symlink() or path.is_file():
            path.unlink()
            removed.append(path)
    return removed


# ------------------------------------------------------------------------------------------ trainer

def replaces_output(choice: str, score: float, kept: float | None, start: float | None) -> bool:
    """Whether weights validating at `score` (lower is better) replace those in the output, which validated
    at `kept`; `start` is the start checkpoint's score. None: nothing validated yet (the start writes first)."""
    if kept is None or start is None:
        return True
    if not math.isfinite(score):
        return False
    if choice == "best":
        return score < kept
    if choice in ("latest", "average"):
        return score <= start
    raise ValueError(f"choice must be 'best', 'latest' or 'average', got {choice!r}")


def train_mode_except_frozen(model: torch.nn.Module) -> None:
    """Train mode, except modules whose own parameters are all frozen: their BatchNorm statistics stay the
    start's (a frozen F-Net whose running statistics drifted would no longer be the F-Net that was frozen)."""
    model.train()
    for module in model.modules():
        own = list(module.parameters(recurse=False))
        if own and not any(p.requires_grad for p in own):
            module.eval()


class FinetuneTrainer(Trainer):
    """Trainer with the self-supervised objective, frozen parts, and validation that keeps the best weights."""

    def __init__(self, config: FinetuneConfig, train_set: FinetuneDataset, val_set: FinetuneDataset,
                 supervised: bool, model: Any = None, identity: Mapping[str, Any] | None = None) -> None:
        """`identity`: the run's run_identity, recorded in last.pt (computed from the config and data if None)."""
        self.supervised = supervised
        self.identity = dict(identity) if identity is not None else run_identity(config, train_set.sequences)
        self.val_set = val_set
        self.validations: list[dict[str, float]] = []
        self.best: dict[str, float] | None = None
        self.self_supervised_config = SelfSupervisedConfig(smoothness_weight=config.smoothness_weight)
        super().__init__(config, train_set, model)
        self._freeze()
        self.criterion = "abs_rel" if any(
            has_ground_truth(val_set.sequences[s], ref) for s, ref, *_ in val_set.rows) else "photometric"
        self.output_choice = config.output_choice if config.output_choice != "auto" else (
            "best" if self.criterion == "abs_rel" else "latest")

    # -- which parameters learn ----------------------------------------------------------------------
    def _is_trained(self, name: str) -> bool:
        choice = self.config.trainable
        if choice in _TRAINED_PREFIXES:
            return name.startswith(_TRAINED_PREFIXES[choice])
        return not name.startswith(_FROZEN_PREFIXES.get(choice, ()))

    def _freeze(self) -> None:
        for name, parameter in self.model.named_parameters():
            parameter.requires_grad_(self._is_trained(name))
        self._set_train_mode()

    def _set_train_mode(self) -> None:
        train_mode_except_frozen(self.model)

    # -- objective -----------------------------------------------------------------------------------
    def _loss(self, batch):
        if self.supervised:
            return super()._loss(batch)
        cfg = self.config
        batch = {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in batch.items()}
        images = color_augment(batch["images"]) if cfg.color_augment else batch["images"]
        amp_dtype = self._amp_dtype
        with torch.autocast(self.device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            out = self.net(images, batch["intrinsics"], batch["cam_to_world"], iters=cfg.iters,
                           depth_range=(cfg.min_depth, cfg.max_depth))
        loss, parts = self_supervised_loss(out, batch, cfg.iters, self.self_supervised_config)
        self._last = (batch, out["depth"].detach())
        return loss, {"loss": float(loss.detach()), **parts}

    def log_keys(self) -> list[str]:
        if self.supervised:
            return super().log_keys()
        return ["step", "loss", "photometric", "smoothness", "kept_pixels", "grad_norm", "lr", "seconds"]

    # -- validation and the best checkpoint ----------------------------------------------------------
    def validation_rows(self) -> list[int]:
        """Evenly spaced indices into the validation set (at most val_max_samples)."""
        n = len(self.val_set)
        keep = min(n, max(1, self.config.val_max_samples))
        return sorted({int(round(i * (n - 1) / max(keep - 1, 1))) for i in range(keep)}) if n else []

    def validate(self, model: torch.nn.Module | None = None) -> dict[str, float]:
        """Photometric error (and depth metrics where there is ground truth) of `model` (default: the weights
        being trained) on the held-out tails."""
        cfg = self.config
        model = self.model if model is None else model
        accumulator = MetricsAccumulator(MetricsConfig(min_depth=cfg.min_depth, max_depth=cfg.max_depth))
        photometric = []
        model.eval()
        try:
            with torch.no_grad():
                for index in self.validation_rows():
                    sample = {k: v[None].to(self.device) for k, v in self.val_set[index].items()}
                    out = model(sample["images"], sample["intrinsics"], sample["cam_to_world"],
                                iters=cfg.val_iters or cfg.iters, depth_range=(cfg.min_depth, cfg.max_depth))
                    photometric.append(validation_photometric_error(out, sample))
                    if bool((sample["depth"] > 0).any()):
                        accumulator.update(out["depth"][0].cpu(), sample["depth"][0].cpu())
        finally:
            self._set_train_mode()
        means = accumulator.mean() if len(accumulator) else {}
        return {"step": self.step, "photometric": float(np.nanmean(photometric)) if photometric else math.nan,
                "abs_rel": means.get("abs_rel", math.nan), "a1": means.get("a1", math.nan),
                "scored": len(accumulator)}

    def validate_and_keep_best(self) -> dict[str, float]:
        """Validate, and write the weights to the output when `output_choice` says they replace what it holds;
        `best` is always the validation of the weights in the output."""
        row = self.validate()
        self.validations.append(row)
        candidate, weights = row, self.model
        if self.output_choice == "average" and self._add_to_average():
            weights = self.average.to_model(copy.deepcopy(self.model))
            candidate = row["average"] = {**self.validate(weights), "averaged_checkpoints": self.average.count}
        kept = self.best[self.criterion] if self.best else None
        start = self.validations[0][self.criterion] if self.best else None
        # With nothing held out the output follows the latest weights.
        if replaces_output(self.output_choice, candidate[self.criterion], kept, start) or not len(self.val_set):
            self.best = candidate
            self._write_best(weights)
        if self.rank == 0:
            print(f"riav-finetune: validation at step {self.step}: photometric {row['photometric']:.4f}"
                  + (f", abs-rel {row['abs_rel']:.4f}, delta<1.25 {row['a1']:.4f}" if row["scored"] else "")
                  + (f"; average of {candidate['averaged_checkpoints']}: photometric {candidate['photometric']:.4f}"
                     + (f", abs-rel {candidate['abs_rel']:.4f}" if candidate["scored"] else "")
                     if candidate is not row else "")
                  + f" (output: step {self.best['step']}, {self.output_choice})", flush=True)
        return row

    def _write_best(self, weights: torch.nn.Module) -> None:
        # save_checkpoint writes atomically: never a half-written checkpoint under the output name. A resumed run
        # has the start's sha256 (run_identity), so finetuned_from names the file the weights came from.
        save_checkpoint(weights, self.config.output, metadata={
            "steps": self.step, "finetuned_from": self.config.init_checkpoint or str(DEFAULT_WEIGHTS),
            "finetuned_from_sha256": self.identity.get("checkpoint_sha256"),
            "supervision": "supervised" if self.supervised else "self_supervised", "validation": self.best,
            "train_config": dataclasses.asdict(self.config)})

    def save(self) -> None:
        if not self.stop_requested and not (self.validations and self.validations[-1]["step"] == self.step):
            self.validate_and_keep_best()
        super().save()

    def run_identity(self) -> dict[str, Any]:
        return self.identity

    def recorded_identity(self, state: Mapping[str, Any]) -> Mapping[str, Any]:
        return identity_in(state)

    def extra_state(self) -> dict[str, Any]:
        return {"finetune": {"validations": self.validations, "best": self.best, "identity": self.identity}}

    def restore_extra_state(self, state: dict[str, Any]) -> None:
        saved = state.get("finetune") or {}
        self.validations = list(saved.get("validations", []))
        self.best = saved.get("best")

    def run(self) -> list[dict[str, float]]:
        if not self.validations:  # the start's score: the output is never worse than what training began with
            self.validate_and_keep_best()
        return super().run()


# ------------------------------------------------------------------------------------------ entry point

@dataclass
class FinetuneResult:
    trainer: FinetuneTrainer
    train_samples: int
    val_samples: int
    supervised: bool

    @property
    def best(self) -> dict[str, float] | None:
        return self.trainer.best


def choose_supervision(sequences: Sequence[PosedSequence], train_rows: list[tuple[int, ...]], supervision: str
                       ) -> tuple[bool, list[tuple[int, ...]]]:
    """(supervised?, the rows to train on): "auto" supervises when every training reference has ground truth;
    supervised training leaves out the rows whose reference has none (unmatched stamps, empty maps)."""
    with_depth = [has_ground_truth(sequences[s], ref) for s, ref, *_ in train_rows]
    supervised = all(with_depth) if supervision == "auto" else supervision == "supervised"
    if not supervised:
        return False, list(train_rows)
    kept = [row for row, ok in zip(train_rows, with_depth) if ok]
    if not kept:
        raise ValueError("supervised fine-tuning needs ground truth: no training reference has any")
    return True, kept


def prepare(sequences: Sequence[PosedSequence], config: FinetuneConfig, overwrite: bool = False,
            source: Mapping[str, Any] | None = None) -> FinetuneResult:
    """Samples, objective and trainer for a run (nothing trained yet); `run()` on `.trainer` trains.

    The start checkpoint fixes the variant and the planes. `out_dir` is resumed only when it holds this run
    (plan_resume; `source`: the caller's extra identity entries, see run_identity), otherwise refused unless
    `overwrite`, which starts afresh; `output` is refused if it exists and this is not a resumed run of
    `out_dir` (it is not ours to replace) unless `overwrite`.
    """
    identity = run_identity(config, sequences, source)
    resuming = plan_resume(config.out_dir, identity, overwrite, config.resume)
    if os.path.lexists(config.output) and not (resuming or overwrite):
        raise FileExistsError(f"{config.output} already exists and {config.out_dir} holds no run to resume "
                              "(pass overwrite=True / --overwrite to replace it)")
    train_rows, val_rows = build_samples(sequences, config)
    if not train_rows:
        raise ValueError("no training samples: the keyframe buffer chose no prediction with "
                         f"{config.n_measurement_frames} measurement frames before the held-out tail "
                         "(the recording is too short or the camera hardly moved)")
    supervised, train_rows = choose_supervision(sequences, train_rows, config.supervision)
    start = load_model(config.init_checkpoint or None)  # the Trainer moves it to the training device
    config = dataclasses.replace(config, variant=start.variant, min_depth=start.config.min_depth,
                                 max_depth=start.config.max_depth,
                                 init_checkpoint=config.init_checkpoint or str(DEFAULT_WEIGHTS), resume=resuming)
    train_set = FinetuneDataset(sequences, train_rows, config.height, config.width)
    val_set = FinetuneDataset(sequences, val_rows, config.height, config.width)
    if not resuming and overwrite:
        clear_run_files(config.out_dir)  # an earlier run's log and state must not mix with this one's
    trainer = FinetuneTrainer(config, train_set, val_set, supervised, start, identity)
    return FinetuneResult(trainer, len(train_rows), len(val_rows), supervised)


def finetune(sequences: Sequence[PosedSequence], config: FinetuneConfig, overwrite: bool = False) -> FinetuneResult:
    """Fine-tune on in-memory sequences; the best checkpoint is `config.output` (see the module docstring)."""
    result = prepare(sequences, config, overwrite)
    result.trainer.run()
    return result
