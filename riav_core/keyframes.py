"""Keyframe and measurement-frame selection for a live camera stream (the DeepVideoMVS rules).

RIAV-MVS is evaluated with the DeepVideoMVS keyframe buffer ("key" protocol): a 30 Hz stream is thinned to
frames that moved enough, and each new keyframe is predicted from the older buffered keyframes whose baseline
is closest to the optimum. This module re-implements those rules in pure NumPy, so that the ROS node, the
offline replay, the benchmark and the training sampler make exactly the same choices as DeepVideoMVS.

Conventions
- Poses are 4x4 **camera-to-world** matrices (T_world_camera, the optical frame's pose in the map/world frame),
  in metres. Passing world-to-camera extrinsics silently changes the translation measure. Translations must be
  metric (not up-to-scale SLAM) because every threshold is metric; for other units, scale the thresholds.
- A pose is invalid when any element is NaN or +/-inf (DeepVideoMVS's "pose not available").
- Measures: rotation measure = sqrt(2 (1 - min(3, tr R) / 3)) = ||R - I||_F / sqrt(3) (dimensionless,
  ~0.8165 * angle in radians), translation measure = distance between the camera centres (metres),
  combined = sqrt(t^2 + R^2) (metres and the dimensionless measure added without weighting, as upstream).
- Penalty of a measurement frame: w |t - optimal_t|^2 + |R - optimal_R|^2 with w = 5 for baselines shorter
  than optimal_t and 1 otherwise; the n lowest penalties are chosen (the same np.argpartition set as
  upstream), best first.

Decision codes (`KeyframeDecision`; 0 to 5 are DeepVideoMVS's `try_new_keyframe` return codes):
    0 FIRST          valid pose, empty buffer: stored as the first keyframe, no prediction
    1 KEYFRAME       combined distance to the last keyframe >= threshold: stored, predict depth for it
    2 SKIPPED        valid pose too close to the last keyframe: dropped
    3 TRACKING_LOST  invalid pose that made tracking lost: buffer cleared, reset recurrent state
    4 STILL_LOST     invalid pose, tracking lost and buffer already empty: nothing
    5 INVALID        invalid pose, not (yet) lost: nothing, buffer kept
    6 RESTARTED      valid pose after more than `tracking_lost_timeout_s` without one (a silent topic):
                     buffer cleared, frame stored as the new first keyframe, no prediction, reset state
    7 KEYFRAME_NO_PREDICTION  stored as a keyframe, but fewer than `min_measurement_frames` measurement
                     frames are available: do not predict

Choices where DeepVideoMVS leaves room, and what this module does:
- Tracking loss: on the 31st consecutive invalid pose (`tracking_lost_frames=30`, "over a second" at 30 Hz);
  the optional time rule `tracking_lost_timeout_s` also covers streams that are not 30 Hz and silent topics.
- The first prediction after a (re)start uses 1 measurement frame (`min_measurement_frames=1`); 2 reproduces
  RIAV-MVS's "key" evaluation rows, which all have exactly 2 sources.
- Buffer contents: any payload (images, cached features, frame indices).
"""
from __future__ import annotations

import copy
import dataclasses
import enum
import math
from collections import deque
from typing import Any, NamedTuple, Sequence

import numpy as np

# Reference defaults (dvmvs/config.py::Config and dvmvs/keyframe_buffer.py).
DEFAULT_BUFFER_SIZE = 30                # keyframes
DEFAULT_KEYFRAME_POSE_DISTANCE = 0.1    # combined measure (metres (+) dimensionless)
DEFAULT_OPTIMAL_T_SCORE = 0.15          # metres
DEFAULT_OPTIMAL_R_SCORE = 0.0           # dimensionless rotation measure
DEFAULT_SHORT_BASELINE_WEIGHT = 5.0     # penalty weight when the baseline is shorter than optimal
DEFAULT_PENALTY_EXPONENT = 2.0          # the reference's "degree"
DEFAULT_TRACKING_LOST_FRAMES = 30       # cleared when the consecutive invalid count exceeds this (31st)

class KeyframeDecision(enum.IntEnum):
    """What `try_new_keyframe` did with a frame; 0-5 are numbered as the reference's return codes."""

    FIRST = 0
    KEYFRAME = 1
    SKIPPED = 2
    TRACKING_LOST = 3
    STILL_LOST = 4
    INVALID = 5
    RESTARTED = 6
    KEYFRAME_NO_PREDICTION = 7

    @property
    def predicts(self) -> bool:
        """True only when depth should be predicted for this frame (the reference's code 1)."""
        return self is KeyframeDecision.KEYFRAME

    @property
    def resets_state(self) -> bool:
        """True when the buffer was cleared, so recurrent state (LSTM, previous depth/pose) must be reset."""
        return self in (KeyframeDecision.TRACKING_LOST, KeyframeDecision.RESTARTED)

    @property
    def stored(self) -> bool:
        """True when the frame's payload was added to the buffer."""
        return self in (KeyframeDecision.FIRST, KeyframeDecision.KEYFRAME, KeyframeDecision.RESTARTED,
                        KeyframeDecision.KEYFRAME_NO_PREDICTION)


# --------------------------------------------------------------------------------------------------------------
# Measures


def is_pose_valid(cam_to_world: np.ndarray) -> bool:
    """A pose is usable unless some element is NaN or +/-inf (ScanNet marks lost tracking with -inf matrices)."""
    return bool(np.isfinite(cam_to_world).all())


def _as_pose(cam_to_world: np.ndarray) -> np.ndarray:
    """Private float64 copy of a 4x4 pose, so a caller reusing its array cannot change the buffer."""
    pose = np.array(cam_to_world, dtype=np.float64, copy=True)
    if pose.shape != (4, 4):
        raise ValueError(f"expected a 4x4 camera-to-world matrix, got shape {pose.shape}")
    return pose


def _measures(reference: np.ndarray, measurement: np.ndarray) -> tuple[np.float64, np.float64, np.float64]:
    """(combined, rotation, translation) with the reference's exact operation order (bit-identical values)."""
    relative = np.dot(np.linalg.inv(reference), measurement)
    rotation_measure = np.sqrt(2.0 * (1.0 - min(3.0, np.trace(relative[:3, :3])) / 3.0))
    translation_measure = np.linalg.norm(relative[:3, 3])
    combined = np.sqrt(translation_measure ** 2 + rotation_measure ** 2)
    return combined, rotation_measure, translation_measure


def pose_distance(reference_cam_to_world: np.ndarray,
                  measurement_cam_to_world: np.ndarray) -> tuple[float, float, float]:
    """DeepVideoMVS pose distance between two camera-to-world poses: (combined, rotation, translation).

    rotation = sqrt(2 (1 - min(3, tr R_rel) / 3)) (dimensionless; 7.02 deg -> 0.100), translation = ||t_rel||
    in metres (the distance between the camera centres), combined = sqrt(translation^2 + rotation^2), where
    T_rel = inv(reference) @ measurement. Symmetric in its arguments; invariant to the choice of world frame.
    """
    combined, rotation_measure, translation_measure = _measures(
        np.asarray(reference_cam_to_world, dtype=np.float64), np.asarray(measurement_cam_to_world, dtype=np.float64))
    return float(combined), float(rotation_measure), float(translation_measure)


def measurement_penalty(rotation_measure: float, translation_measure: float,
                        optimal_t_score: float = DEFAULT_OPTIMAL_T_SCORE,
                        optimal_R_score: float = DEFAULT_OPTIMAL_R_SCORE,
                        short_baseline_weight: float = DEFAULT_SHORT_BASELINE_WEIGHT,
                        exponent: float = DEFAULT_PENALTY_EXPONENT) -> float:
    """Cost of using a frame as a measurement frame: |R - R_opt|^e + w |t - t_opt|^e (lower is better).

    w = `short_baseline_weight` (5) when the baseline is shorter than `optimal_t_score` (metres), else 1:
    a short baseline gives a poorly conditioned cost volume, so it costs more than a long one.
    """
    return float(_penalty(np.float64(rotation_measure), np.float64(translation_measure), optimal_t_score,
                          optimal_R_score, short_baseline_weight, exponent))


def _penalty(rotation_measure: np.float64, translation_measure: np.float64, optimal_t_score: float,
             optimal_R_score: float, short_baseline_weight: float, exponent: float) -> np.float64:
    """The reference `calculate_penalty`, same operations in the same order."""
    rotation_penalty = np.abs(rotation_measure - optimal_R_score) ** exponent
    t_diff = translation_measure - optimal_t_score
    if t_diff < 0.0:
        translation_penalty = short_baseline_weight * (np.abs(t_diff) ** exponent)
    else:
        translation_penalty = np.abs(t_diff) ** exponent
    return rotation_penalty + translation_penalty


# --------------------------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class KeyframeConfig:
    """Every constant of the keyframe buffer; the defaults reproduce DeepVideoMVS exactly."""

    buffer_size: int = DEFAULT_BUFFER_SIZE
    """Keyframes kept (FIFO: a new keyframe evicts the oldest). Candidates per prediction = buffer_size - 1."""
    keyframe_pose_distance: float = DEFAULT_KEYFRAME_POSE_DISTANCE
    """A frame becomes a keyframe when its combined measure to the last keyframe is >= this (~0.1 m or ~7 deg)."""
    optimal_t_score: float = DEFAULT_OPTIMAL_T_SCORE
    """Preferred camera-centre distance between reference and measurement frame, metres."""
    optimal_R_score: float = DEFAULT_OPTIMAL_R_SCORE
    """Preferred rotation measure (dimensionless); 0 makes any rotation a cost."""
    short_baseline_weight: float = DEFAULT_SHORT_BASELINE_WEIGHT
    """Penalty weight for baselines shorter than `optimal_t_score` (1 for longer ones)."""
    penalty_exponent: float = DEFAULT_PENALTY_EXPONENT
    """Exponent of both penalty terms."""
    tracking_lost_frames: int | None = DEFAULT_TRACKING_LOST_FRAMES
    """Tracking is lost when more than this many consecutive polled poses are invalid (frames; the reference's
    "over a second" at 30 Hz). None disables the frame rule."""
    tracking_lost_timeout_s: float | None = None
    """Optional time rule, seconds: tracking is lost when no valid pose arrived for more than this long. Checked
    on invalid poses (clears the buffer: TRACKING_LOST) and on the next valid pose after a silent gap
    (RESTARTED). 1.0 is DeepVideoMVS's intent for topics that are not 30 Hz. Needs `stamp` on every call."""
    min_measurement_frames: int = 1
    """A new keyframe is only predicted (KEYFRAME) with at least this many measurement frames, otherwise it is
    stored without prediction (KEYFRAME_NO_PREDICTION). 2 reproduces RIAV-MVS's "key" evaluation rows."""

    def __post_init__(self) -> None:
        if self.buffer_size < 1:
            raise ValueError(f"buffer_size must be >= 1, got {self.buffer_size}")
        if not self.keyframe_pose_distance >= 0.0:
            raise ValueError(f"keyframe_pose_distance must be >= 0, got {self.keyframe_pose_distance}")
        if not (self.optimal_t_score >= 0.0 and self.optimal_R_score >= 0.0):
            raise ValueError("optimal_t_score and optimal_R_score must be >= 0")
        if not (self.short_baseline_weight > 0.0 and self.penalty_exponent > 0.0):
            raise ValueError("short_baseline_weight and penalty_exponent must be > 0")
        if self.tracking_lost_frames is not None and self.tracking_lost_frames < 0:
            raise ValueError(f"tracking_lost_frames must be >= 0 or None, got {self.tracking_lost_frames}")
        if self.tracking_lost_timeout_s is not None and not self.tracking_lost_timeout_s > 0.0:
            raise ValueError(f"tracking_lost_timeout_s must be > 0 or None, got {self.tracking_lost_timeout_s}")
        if not 1 <= self.min_measurement_frames <= max(self.buffer_size - 1, 1):
            raise ValueError(f"min_measurement_frames must be in [1, buffer_size - 1], "
                             f"got {self.min_measurement_frames}")


class _LossClock:
    """Consecutive-invalid-pose bookkeeping (the frame rule and the optional time rule)."""

    def __init__(self, frames_limit: int | None, timeout_s: float | None) -> None:
        self.frames_limit = frames_limit
        self.timeout_s = timeout_s
        self.reset()

    def reset(self) -> None:
        self.invalid_count = 0
        self.last_valid_stamp: float | None = None
        self.first_invalid_stamp: float | None = None

    def _checked_stamp(self, stamp: float | None) -> float | None:
        if self.timeout_s is None:
            return None if stamp is None else float(stamp)
        if stamp is None or not math.isfinite(stamp):
            raise ValueError("tracking_lost_timeout_s is set: pass a finite `stamp` (seconds) with every frame")
        return float(stamp)

    def on_valid(self, stamp: float | None) -> bool:
        """Record a valid pose; True when it arrives more than the timeout after the previous valid pose."""
        stamp = self._checked_stamp(stamp)
        gap = (self.timeout_s is not None and self.last_valid_stamp is not None
               and stamp - self.last_valid_stamp > self.timeout_s)
        self.invalid_count = 0
        self.first_invalid_stamp = None
        self.last_valid_stamp = stamp
        return gap

    def on_invalid(self, stamp: float | None) -> bool:
        """Record an invalid pose; True when tracking is (still) lost. The counter is not reset by a clear."""
        stamp = self._checked_stamp(stamp)
        self.invalid_count += 1
        if self.first_invalid_stamp is None:
            self.first_invalid_stamp = stamp
        lost = self.frames_limit is not None and self.invalid_count > self.frames_limit
        if self.timeout_s is not None:
            origin = self.last_valid_stamp if self.last_valid_stamp is not None else self.first_invalid_stamp
            lost = lost or stamp - origin > self.timeout_s
        return lost


class _Entry(NamedTuple):
    cam_to_world: np.ndarray
    frame: Any


class KeyframeProposal(NamedTuple):
    """`KeyframeBuffer.decide`'s answer: the decision, and the state `commit` installs with it."""

    decision: KeyframeDecision
    pose: np.ndarray
    clock: _LossClock
    generation: int


class Measurement(NamedTuple):
    """A chosen measurement frame with the numbers behind the choice (for diagnostics)."""

    frame: Any
    cam_to_world: np.ndarray
    penalty: float
    rotation_measure: float
    translation_measure: float


# --------------------------------------------------------------------------------------------------------------
# Keyframe buffer


class KeyframeBuffer:
    """Online DeepVideoMVS keyframe buffer: call `try_new_keyframe` for every frame, in order.

    After a KEYFRAME decision, `get_best_measurement_frames(n)` gives the payloads of the n buffered keyframes
    (excluding the newest one, the reference) with the lowest penalty. Constructor arguments are the
    `KeyframeConfig` fields (first four positional, in the reference's order); `from_config` takes the object.
    """

    def __init__(self, buffer_size: int = DEFAULT_BUFFER_SIZE,
                 keyframe_pose_distance: float = DEFAULT_KEYFRAME_POSE_DISTANCE,
                 optimal_t_score: float = DEFAULT_OPTIMAL_T_SCORE,
                 optimal_R_score: float = DEFAULT_OPTIMAL_R_SCORE,
                 **options: Any) -> None:
        self._config = KeyframeConfig(buffer_size=buffer_size, keyframe_pose_distance=keyframe_pose_distance,
                                      optimal_t_score=optimal_t_score, optimal_R_score=optimal_R_score, **options)
        self._entries: deque[_Entry] = deque(maxlen=self._config.buffer_size)
        self._clock = _LossClock(self._config.tracking_lost_frames, self._config.tracking_lost_timeout_s)
        self.tracking_lost_count = 0
        """Lifetime number of TRACKING_LOST clears (kept by `reset`)."""
        self.restart_count = 0
        """Lifetime number of RESTARTED clears (kept by `reset`)."""
        self._generation = 0  # bumped by every commit and reset: a proposal belongs to one buffer state

    @classmethod
    def from_config(cls, config: KeyframeConfig) -> KeyframeBuffer:
        return cls(**dataclasses.asdict(config))

    @property
    def config(self) -> KeyframeConfig:
        return self._config

    @property
    def invalid_count(self) -> int:
        """Consecutive invalid poses polled since the last valid one (not reset by a tracking-lost clear)."""
        return self._clock.invalid_count

    @property
    def frames(self) -> tuple[Any, ...]:
        """Payloads of the buffered keyframes, oldest first."""
        return tuple(entry.frame for entry in self._entries)

    @property
    def last_keyframe_pose(self) -> np.ndarray | None:
        """Camera-to-world pose of the newest keyframe (the reference after a KEYFRAME), or None when empty."""
        return self._entries[-1].cam_to_world.copy() if self._entries else None

    def __len__(self) -> int:
        return len(self._entries)

    def reset(self) -> None:
        """Forget all keyframes and the invalid-pose history (e.g. a bag restart); the next frame is FIRST."""
        self._entries.clear()
        self._clock.reset()
        self._generation += 1

    def try_new_keyframe(self, cam_to_world: np.ndarray, frame: Any = None,
                         stamp: float | None = None) -> KeyframeDecision:
        """Offer the next frame of the stream. `stamp` (seconds) is needed only by `tracking_lost_timeout_s`."""
        proposal = self.decide(cam_to_world, stamp)
        self.commit(proposal, frame)
        return proposal.decision

    def decide(self, cam_to_world: np.ndarray, stamp: float | None = None) -> KeyframeProposal:
        """What offering this frame would do, without doing it: the buffer is unchanged until `commit`.

        Why: a stored frame needs its payload (an undistorted, resized image) first, and preparing it may fail;
        a frame whose preparation failed is simply never committed, as if it had not arrived.
        """
        cfg = self._config
        pose = _as_pose(cam_to_world)
        clock = copy.copy(self._clock)
        if not is_pose_valid(pose):
            if clock.on_invalid(stamp):
                decision = KeyframeDecision.TRACKING_LOST if self._entries else KeyframeDecision.STILL_LOST
            else:
                decision = KeyframeDecision.INVALID
        elif clock.on_valid(stamp):
            decision = KeyframeDecision.RESTARTED if self._entries else KeyframeDecision.FIRST
        elif not self._entries:
            decision = KeyframeDecision.FIRST
        # Upstream passes the new pose first; keep the order so the value is bit-identical.
        elif not _measures(pose, self._entries[-1].cam_to_world)[0] >= cfg.keyframe_pose_distance:
            decision = KeyframeDecision.SKIPPED
        elif len(self._entries) < cfg.min_measurement_frames:
            decision = KeyframeDecision.KEYFRAME_NO_PREDICTION
        else:
            decision = KeyframeDecision.KEYFRAME
        return KeyframeProposal(decision, pose, clock, self._generation)

    def commit(self, proposal: KeyframeProposal, frame: Any = None) -> None:
        """Apply a `decide` result, storing `frame` as the payload when the decision stores one.

        A proposal is valid only for the buffer state it was made on (the next `commit` or `reset` ends it).
        """
        if proposal.generation != self._generation:
            raise RuntimeError("stale keyframe proposal: the buffer changed after decide(); decide again")
        decision = proposal.decision
        if decision in (KeyframeDecision.TRACKING_LOST, KeyframeDecision.RESTARTED):
            self._entries.clear()
            if decision is KeyframeDecision.TRACKING_LOST:
                self.tracking_lost_count += 1
            else:
                self.restart_count += 1
        if decision.stored:
            self._entries.append(_Entry(proposal.pose, frame))
        self._clock = proposal.clock
        self._generation += 1

    def _candidates(self) -> list[tuple[int, np.float64, np.float64, np.float64]]:
        """(buffer position, penalty, rotation, translation) of every past keyframe, oldest first."""
        cfg = self._config
        if len(self._entries) < 2:
            return []
        entries = list(self._entries)
        reference = entries[-1].cam_to_world
        candidates = []
        for position, entry in enumerate(entries[:-1]):
            _, rotation_measure, translation_measure = _measures(reference, entry.cam_to_world)
            penalty = _penalty(rotation_measure, translation_measure, cfg.optimal_t_score, cfg.optimal_R_score,
                               cfg.short_baseline_weight, cfg.penalty_exponent)
            candidates.append((position, penalty, rotation_measure, translation_measure))
        return candidates

    def get_best_measurements(self, n: int) -> list[Measurement]:
        """The min(n, candidates) lowest-penalty measurement frames for the newest keyframe, with their numbers.

        The set is exactly DeepVideoMVS's `np.argpartition(penalties, n - 1)[:n]`, sorted by penalty (ties: older
        first). Past keyframes only; the newest keyframe is the reference and never a candidate.
        """
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        candidates = self._candidates()
        n_eff = min(int(n), len(candidates))
        if n_eff == 0:
            return []
        penalties = np.array([candidate[1] for candidate in candidates], dtype=np.float64)
        chosen = sorted((int(k) for k in np.argpartition(penalties, n_eff - 1)[:n_eff]),
                        key=lambda k: (penalties[k], k))
        entries = list(self._entries)
        result = []
        for k in chosen:
            position, penalty, rotation_measure, translation_measure = candidates[k]
            entry = entries[position]
            result.append(Measurement(entry.frame, entry.cam_to_world.copy(), float(penalty),
                                      float(rotation_measure), float(translation_measure)))
        return result

    def get_best_measurement_frames(self, n: int) -> list[Any]:
        """Payloads of `get_best_measurements(n)`, best (lowest penalty) first."""
        return [measurement.frame for measurement in self.get_best_measurements(n)]


# --------------------------------------------------------------------------------------------------------------
# Offline helpers


def _as_trajectory(cam_to_world: np.ndarray, stamps: Sequence[float] | None) -> np.ndarray:
    poses = np.asarray(cam_to_world, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"expected [N, 4, 4] camera-to-world poses, got shape {poses.shape}")
    if stamps is not None and len(stamps) != len(poses):
        raise ValueError(f"got {len(stamps)} stamps for {len(poses)} poses")
    return poses


def simulate(cam_to_world: np.ndarray, n_measurement_frames: int = 2, *,
             stamps: Sequence[float] | None = None, **params: Any) -> list[tuple[int, list[int]]]:
    """Replay a trajectory through `KeyframeBuffer(**params)`: one (reference index, measurement indices) per
    prediction, i.e. the rows of a DeepVideoMVS "keyframe" index file (TRACKING LOST lines omitted), with the
    measurement frames best first.

    Invalid poses are NaN (or inf) matrices and keep their index. `stamps` (seconds, one per frame) are only
    needed with `tracking_lost_timeout_s`.
    """
    poses = _as_trajectory(cam_to_world, stamps)
    buffer = KeyframeBuffer(**params)
    predictions: list[tuple[int, list[int]]] = []
    for index, pose in enumerate(poses):
        stamp = None if stamps is None else float(stamps[index])
        if buffer.try_new_keyframe(pose, frame=index, stamp=stamp).predicts:
            predictions.append((index, [int(k) for k in buffer.get_best_measurement_frames(n_measurement_frames)]))
    return predictions
