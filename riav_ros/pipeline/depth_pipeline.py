"""DepthPipeline: ROS messages in, depth/points/camera_info messages out, shared by the live node and replay.

    pipeline = DepthPipeline(NodeParams(...), sink=lambda key, msg: ..., model=riav_core.build_model("base"))
    pipeline.on_camera_info(info); pipeline.on_pose(pose); pipeline.on_image(image)
    pipeline.process_pending()        # offline / replay: run the queued prediction now, in input order

Flow: FrameSynchronizer (image + camera_info + interpolated pose) -> KeyframeBuffer (DeepVideoMVS rules;
only KEYFRAME decisions are predicted) -> a latest-wins job slot of one -> the model -> output messages
handed to ``sink(key, msg)`` with key in OUTPUT_KEYS, every message stamped with the reference image's header.

The live node runs the slot from a worker thread (``start_worker``) so ROS callbacks never wait for the
model: a keyframe that arrives while the previous job is still queued replaces it and is counted as an
``inference_busy`` drop. Replay calls ``process_pending()`` after every input message instead, which
gives one prediction per keyframe, deterministically; with ``run_inline = True`` a job runs inside the call
that completed it, so even an input completing several frames at once (a late pose) drops none. Only the
outputs in ``wanted_outputs`` (the node sets it from subscriber counts; by default every output but the
ON_REQUEST_OUTPUTS) and enabled by the ``publish_*`` parameters are computed; when none is wanted the model
does not run at all.

Online adaptation (``adapt``, riav_core.adapt): the pipeline owns an OnlineLearner, created when adaptation
is first turned on (a pipeline that never adapts pays nothing). Before every prediction the model takes the
newest adopted weights (``slot.apply_if_newer``: never mid-prediction); after a keyframe prediction its views
go to the learner's buffer. With a worker the learner trains on its own thread and, on a CPU, only while no
job waits in the slot; without one (replay) ``adapt_steps_per_keyframe`` synchronous steps follow each
prediction, so a replay with adaptation is as deterministic as one without. Pipelines that run one model
(several cameras, ``use_worker``) share one learner: one set of adopted weights reaches the model, trained on
every camera's keyframes, and it yields while any of them has a job waiting.
"""
from __future__ import annotations

import logging
import math
import threading
import time
import traceback
import weakref
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, NamedTuple

import cv2
import numpy as np
import torch
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from riav_core.adapt import OnlineLearner
from riav_core.adapt.learner import Scorer
from riav_core.auto_plane_range import AutoPlaneRange
from riav_core.geometry import resize_intrinsics
from riav_core.keyframes import KeyframeBuffer, KeyframeDecision
from riav_core.pose_alignment import PoseAlignmentConfig
from riav_core.pose_correction import PoseCorrectionConfig, correct_poses_from_matches
from riav_core.text import clip_repr
from riav_ros.pipeline.backend import (DepthBackend, check_device, make_backend, prediction_details,
                                       use_background_exports)
from riav_ros.messages.conversions import (CameraModel, depth_to_image, depth_to_pointcloud, make_camera_info,
                                           numpy_to_image, transform_from_xyz_quat)
from riav_ros.messages.image_codec import depth_to_compressed_depth
from riav_ros.pipeline.inference_worker import InferenceWorker, JobSlot
from riav_ros.pipeline.params import ON_REQUEST_OUTPUTS, OUTPUT_KEYS, NodeParams, ParamError
from riav_ros.inputs.frame_checks import PoseFrameCheck
from riav_ros.inputs.sync import FrameSynchronizer, SyncedFrame
from riav_ros.inputs.tf_live import LiveTransforms

__all__ = ["DepthPipeline", "PipelineStats", "StatsSnapshot", "Keyframe", "Undistorter", "load_model_for",
           "check_device", "mask_low_confidence"]

Sink = Callable[[str, Any], None]
# depth/camera_info and image_rect go out with a prediction: alone they do not make the model run
_MODEL_OUTPUTS = frozenset({"depth", "depth/compressedDepth", "points", "confidence"})
_DEPTH_OUTPUTS = frozenset({"depth", "depth/compressedDepth"})  # what the outputs diagnostic counts as depth
_RATE_WINDOW_S = 5.0  # rates in diagnostics count the messages of the last 5 s
INPUT_NAMES = ("image", "camera_info", "pose")
#: What pose_alignment:=true runs: the alignment at its measured defaults (riav_core.pose_alignment).
POSE_ALIGNMENT = PoseAlignmentConfig()
#: What pose_correction:=true runs (riav_core.pose_correction at its measured defaults).
POSE_CORRECTION = PoseCorrectionConfig()


# ------------------------------------------------------------------------------------------- statistics

def median_p95(samples: Iterable[float]) -> tuple[float, float]:
    """(median, 95th percentile) of the samples, NaN for none: the one summary every latency report uses."""
    values = np.asarray(list(samples), dtype=np.float64)
    if values.size == 0:
        return math.nan, math.nan
    return float(np.median(values)), float(np.percentile(values, 95))


def _rate_and_age(times: deque[float], now: float) -> tuple[float, float]:
    """(Hz over the last _RATE_WINDOW_S, seconds since the last event; inf when there was none)."""
    recent = [t for t in times if now - t <= _RATE_WINDOW_S]
    span = recent[-1] - recent[0] if len(recent) > 1 else 0.0
    return (len(recent) - 1) / span if span > 0 else 0.0, now - times[-1] if times else math.inf


class _Window:
    """The last ``size`` samples of a duration, summarised as median and p95 in milliseconds."""

    def __init__(self, size: int = 200) -> None:
        self.samples: deque[float] = deque(maxlen=size)

    def add(self, seconds: float) -> None:
        self.samples.append(seconds)

    def summary(self) -> tuple[float, float]:
        return median_p95(seconds * 1e3 for seconds in self.samples)


@dataclass(frozen=True)
class StatsSnapshot:
    """A consistent copy of PipelineStats at one instant: plain values, safe to read from any thread."""

    now: float
    input_counts: dict[str, int]
    input_rates_hz: dict[str, float]
    input_ages_s: dict[str, float]  # seconds since the last message (inf: never received)
    synced_frames: int
    decisions: dict[str, int]  # KeyframeDecision name -> count
    predictions: int
    outputs: dict[str, int]
    skipped_no_subscribers: int
    drops: dict[str, int]
    resets: int
    end_to_end_ms: tuple[float, float]  # (median, p95)
    model_ms: tuple[float, float]
    last_prediction: dict[str, Any]
    depth_published: int = 0  # predictions whose depth went out (depth/image and/or compressedDepth)
    depth_rate_hz: float = 0.0
    depth_age_s: float = math.inf  # seconds since the last depth went out (inf: never)


class PipelineStats:
    """Counters and latency windows for diagnostics, updated from the executor and the worker thread."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self.start_time = clock()
        self._input_counts: Counter[str] = Counter()
        self._input_times: dict[str, deque[float]] = {name: deque(maxlen=100) for name in INPUT_NAMES}
        self._synced = 0
        self._decisions: Counter[str] = Counter()
        self._predictions = 0
        self._outputs: Counter[str] = Counter()
        self._skipped = 0
        self._drops: Counter[str] = Counter()
        self._resets = 0
        self._end_to_end = _Window()
        self._model = _Window()
        self._last_prediction: dict[str, Any] = {}
        self._depth_times: deque[float] = deque(maxlen=100)
        self._depth_published = 0

    def input(self, name: str) -> None:
        with self._lock:
            self._input_counts[name] += 1
            self._input_times[name].append(self._clock())

    def drop(self, reason: str) -> None:
        with self._lock:
            self._drops[reason] += 1

    def synced(self) -> None:
        with self._lock:
            self._synced += 1

    def decision(self, decision: KeyframeDecision) -> None:
        with self._lock:
            self._decisions[decision.name] += 1

    def reset(self) -> None:
        with self._lock:
            self._resets += 1

    def skipped(self) -> None:
        with self._lock:
            self._skipped += 1

    def output(self, key: str) -> None:
        with self._lock:
            self._outputs[key] += 1

    def depth_published(self) -> None:
        """One prediction's depth went out, in whichever transports were wanted."""
        with self._lock:
            self._depth_published += 1
            self._depth_times.append(self._clock())

    def prediction(self, *, end_to_end_s: float, model_s: float, **details: Any) -> None:
        with self._lock:
            self._predictions += 1
            self._end_to_end.add(end_to_end_s)
            self._model.add(model_s)
            self._last_prediction = dict(details, model_ms=model_s * 1e3, end_to_end_ms=end_to_end_s * 1e3)

    def snapshot(self) -> StatsSnapshot:
        with self._lock:
            now = self._clock()
            rates, ages = {}, {}
            for name, times in self._input_times.items():
                rates[name], ages[name] = _rate_and_age(times, now)
            depth_rate, depth_age = _rate_and_age(self._depth_times, now)
            return StatsSnapshot(
                now=now, input_counts={n: self._input_counts[n] for n in INPUT_NAMES}, input_rates_hz=rates,
                input_ages_s=ages, synced_frames=self._synced, decisions=dict(self._decisions),
                predictions=self._predictions, outputs=dict(self._outputs), skipped_no_subscribers=self._skipped,
                drops=dict(self._drops), resets=self._resets, end_to_end_ms=self._end_to_end.summary(),
                model_ms=self._model.summary(), last_prediction=dict(self._last_prediction),
                depth_published=self._depth_published, depth_rate_hz=depth_rate, depth_age_s=depth_age)


# ------------------------------------------------------------------------------------ image preparation

class UnsupportedDistortion(ValueError):
    """camera_info has non-zero coefficients of a model OpenCV cannot undistort here."""


class Undistorter:
    """Removes lens distortion with OpenCV, keeping K (the output is an ideal pinhole image with the same K).

    Remap tables are cached per camera, so the cost per frame is one cv2.remap.
    """

    PINHOLE_MODELS = frozenset({"plumb_bob", "rational_polynomial"})
    FISHEYE_MODELS = frozenset({"equidistant", "fisheye"})

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._maps: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def supports(cls, camera: CameraModel) -> bool:
        return not camera.has_distortion or camera.distortion_model in cls.PINHOLE_MODELS | cls.FISHEYE_MODELS

    def __call__(self, rgb: np.ndarray, camera: CameraModel) -> np.ndarray:
        if not camera.has_distortion:
            return rgb
        if not self.supports(camera):
            raise UnsupportedDistortion(f"distortion model {clip_repr(camera.distortion_model)} with non-zero D")
        height, width = rgb.shape[:2]
        key = (camera.distortion_model, tuple(camera.D), tuple(camera.K.ravel()), width, height)
        if key != self._key:
            if camera.distortion_model in self.FISHEYE_MODELS:
                self._maps = cv2.fisheye.initUndistortRectifyMap(camera.K, camera.D, np.eye(3), camera.K,
                                                                 (width, height), cv2.CV_32FC1)
            else:
                self._maps = cv2.initUndistortRectifyMap(camera.K, camera.D, None, camera.K, (width, height),
                                                         cv2.CV_32FC1)
            self._key = key
        return cv2.remap(rgb, self._maps[0], self._maps[1], interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)


@dataclass(frozen=True)
class Keyframe:
    """A prepared keyframe: the buffer's payload, a reference once and a measurement frame after that."""

    header: Header
    stamp: float
    cam_to_world: np.ndarray
    receipt_time: float
    rgb: np.ndarray  # (H, W, 3) uint8, undistorted, camera resolution
    K: np.ndarray  # camera-resolution intrinsics (of the undistorted image)
    rgb_small: np.ndarray  # (h, w, 3) uint8 at inference resolution
    K_small: np.ndarray
    tensor: torch.Tensor  # (3, h, w) float32 in [0, 1]


class _Active(NamedTuple):
    """The parameters in force and the plane range they resolve to, swapped as one (the worker reads both)."""

    params: NodeParams
    planes: tuple[float, float]  # metres


@dataclass
class _Job:
    reference: Keyframe
    measurements: list[Keyframe] = field(default_factory=list)


class _Throttled:
    """Per-reason log throttling: the first message of a kind goes out at once, repeats once per period.

    ``warning`` and ``error`` call the logger from separate lines on purpose: rclpy keys a logger's
    severity by call site and raises if one site logs at two severities.
    """

    def __init__(self, logger: Any, period_s: float = 5.0, clock: Callable[[], float] = time.monotonic) -> None:
        self._logger = logger
        self._period = period_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()
        self._lock = threading.Lock()  # the executor and the worker both log

    def warning(self, key: str, text: str) -> None:
        if (due := self._due(key, text)) is not None:
            self._logger.warning(due)

    def error(self, key: str, text: str) -> None:
        if (due := self._due(key, text)) is not None:
            self._logger.error(due)

    def _due(self, key: str, text: str) -> str | None:
        """``text`` (with the count of repeats it stands for) if ``key`` may be logged now, else None."""
        with self._lock:
            now = self._clock()
            if now - self._last.get(key, -math.inf) < self._period:
                self._suppressed[key] += 1
                return None
            self._last[key] = now
            repeats = self._suppressed.pop(key, 0)
        return text + (f" ({repeats} more since the last report)" if repeats else "")


def load_model_for(params: NodeParams) -> Any:
    """The model named by the parameters: ``checkpoint`` (empty = packaged default weights) on ``device``."""
    import riav_core

    return riav_core.load_model(params.checkpoint or None, device=params.device)


# -------------------------------------------------------------------------------------------- pipeline

class _SharedLearner:
    """The online learner of one predicting model and the pipelines that run that model (several cameras)."""

    def __init__(self, learner: OnlineLearner) -> None:
        self.learner = learner
        self.pipelines: weakref.WeakSet[DepthPipeline] = weakref.WeakSet()

    def should_yield(self) -> bool:
        """Any of the pipelines is stopping or has a keyframe waiting for the model."""
        return any(pipeline._wants_the_cpu() for pipeline in list(self.pipelines))


#: One learner per predicting model (weakly keyed: it goes with the model), so cameras sharing a model never
#: write two learners' weights into it, and its weights are copied once.
_SHARED_LEARNERS: "weakref.WeakKeyDictionary[Any, _SharedLearner]" = weakref.WeakKeyDictionary()


class DepthPipeline:
    """Sync -> keyframes -> model -> output messages; see the module docstring for the threading model."""

    def __init__(self, params: NodeParams, sink: Sink, model: Any | None = None, *, logger: Any | None = None,
                 clock: Callable[[], float] = time.monotonic, adapt_scorer: Scorer | None = None) -> None:
        """``adapt_scorer``: the learner's validation score (default: the photometric one; tests inject one)."""
        check_device(params.device)
        if params.torch_threads:
            torch.set_num_threads(params.torch_threads)
        self._sink = sink
        self._clock = clock
        self._log = _Throttled(logger or logging.getLogger("riav_ros.pipeline.depth_pipeline"), clock=clock)
        self.stats = PipelineStats(clock)
        # A backend another pipeline already made (several cameras, one model) is used as it is.
        shared = model is not None and hasattr(model, "background_exports")
        self.model: DepthBackend = model if shared else make_backend(
            params, model if model is not None else load_model_for(params))
        self._check_model_params(params)
        self._active = _Active(params, params.depth_range(self.model.config.trained_depth_range))
        self.device = torch.device(params.device)
        self.wanted_outputs: frozenset[str] = frozenset(OUTPUT_KEYS) - frozenset(ON_REQUEST_OUTPUTS)
        self._undistort = Undistorter()
        # pose_source tf: poses from live /tf + /tf_static (on_transforms) instead of the pose topic
        self.transforms = (LiveTransforms(params.world_frame, params.camera_frame, params.tf_buffer_duration)
                           if params.pose_source == "tf" else None)
        self.frame_check = PoseFrameCheck(identity_extrinsic=self._pose_from_camera(params) is None)
        self._image_frame = ""  # the newest image's header.frame_id, for frame_check
        self._sync = FrameSynchronizer(
            max_pose_gap=params.max_pose_gap, max_time_jump=params.max_time_jump,
            pose_buffer_size=params.pose_buffer_size, pose_from_camera=self._pose_from_camera(params),
            rectified_input=params.input_rectified, max_image_pixels=params.max_image_pixels,
            pose_lookup=self.transforms.pose_at if self.transforms is not None else None,
            on_drop=self._on_sync_drop, on_reset=self._on_sync_reset)
        self.keyframes = self._make_keyframe_buffer(params)
        self.auto_range = AutoPlaneRange()  # depth_range_mode auto: the planes follow the previous prediction
        self.last_planes = self.depth_range  # the plane range (metres) of the latest prediction
        self._inference = InferenceWorker()  # this pipeline's own; use_worker shares one between cameras
        self._job_slot: JobSlot = self._inference.slot("", self._run, self._count_worker_error)
        self._serving = False  # between start_worker and stop_worker
        self.run_inline = False  # replay: run each job in the submitting call (no worker, no slot, no drops)
        #: Fine-tuning: each keyframe job (reference, measurement keyframes) goes here instead of to the model.
        self.job_sink: Callable[[Keyframe, list[Keyframe]], None] | None = None
        self._adapt_scorer = adapt_scorer
        self._adapt_log = logger or logging.getLogger("riav_ros.pipeline.depth_pipeline")
        self._learner: OnlineLearner | None = None
        self._shared_learner: _SharedLearner | None = None
        self._sync_learner(params)

    # -- configuration -----------------------------------------------------------------------------

    @property
    def params(self) -> NodeParams:
        return self._active.params

    @property
    def depth_range(self) -> tuple[float, float]:
        """The planes the next prediction uses (metres), resolved when the parameters were set."""
        return self._active.planes

    @property
    def model_info(self) -> dict[str, str]:
        """Static facts for diagnostics."""
        params = self.params
        return {"model_variant": str(self.model.variant),
                "checkpoint": params.checkpoint or "(default weights)", "device": str(self.device),
                "backend": params.backend,
                "inference_size": f"{params.inference_width}x{params.inference_height}"}

    @staticmethod
    def _pose_from_camera(params: NodeParams) -> np.ndarray | None:
        T = transform_from_xyz_quat(params.camera_from_pose_frame)
        return None if np.allclose(T, np.eye(4)) else T

    @staticmethod
    def _make_keyframe_buffer(params: NodeParams) -> KeyframeBuffer:
        return KeyframeBuffer(
            buffer_size=params.keyframe_buffer_size, keyframe_pose_distance=params.keyframe_pose_distance,
            optimal_t_score=params.optimal_t_score, optimal_R_score=params.optimal_R_score,
            tracking_lost_timeout_s=params.tracking_lost_timeout or None)

    def _check_model_params(self, params: NodeParams) -> None:
        """Refuse what the loaded model cannot do: silently ignoring min_confidence would publish unfiltered
        depth, silently ignoring pose_alignment would trust the given poses."""
        if params.min_confidence > 0 and not self.model.has_confidence:
            raise ParamError(f"min_confidence={params.min_confidence:g} needs a model with a confidence head, but "
                             f"the {self.model.variant} variant has none (set min_confidence to 0 or load a "
                             f"full-variant checkpoint)")
        if params.pose_alignment and not self.model.config.use_pose_net:
            raise ParamError(f"pose_alignment needs a variant with a pose net (pose or full), but the "
                             f"{self.model.variant} variant has one depth pass only")

    def update_params(self, params: NodeParams) -> None:
        """Apply runtime-changeable parameters; the next prediction uses them (read-only ones must not differ)."""
        self._check_model_params(params)
        planes = params.depth_range(self.model.config.trained_depth_range)  # a crossed range is refused
        old, self._active = self.params, _Active(params, planes)
        self._sync.max_pose_gap = params.max_pose_gap
        self._sync.max_time_jump = params.max_time_jump
        self._sync.max_image_pixels = params.max_image_pixels
        self._sync.pose_from_camera = self._pose_from_camera(params)
        self.frame_check.identity_extrinsic = self._sync.pose_from_camera is None
        keyframe_fields = ("keyframe_pose_distance", "optimal_t_score", "optimal_R_score", "tracking_lost_timeout")
        if any(getattr(old, name) != getattr(params, name) for name in keyframe_fields):
            self._rebuild_keyframe_buffer(params)
        self._sync_learner(params)

    def _rebuild_keyframe_buffer(self, params: NodeParams) -> None:
        """New thresholds: re-offer the stored keyframes, oldest first, so history survives the change."""
        kept = self.keyframes.frames
        self.keyframes = self._make_keyframe_buffer(params)
        for keyframe in kept:
            self.keyframes.try_new_keyframe(keyframe.cam_to_world, keyframe, keyframe.stamp)

    # -- online adaptation -------------------------------------------------------------------------

    @property
    def learner(self) -> OnlineLearner | None:
        """The online learner (None until ``adapt`` is first true)."""
        return self._learner

    def _sync_learner(self, params: NodeParams) -> None:
        """Create (or join) the model's learner at the first ``adapt`` true; pause or resume it; start its
        thread beside a worker."""
        if params.adapt and self._learner is None:
            shared = _SHARED_LEARNERS.get(self.model)
            if shared is None:
                shared = _SharedLearner(OnlineLearner(self.model, params.adapt_config(),  # type: ignore[arg-type]
                                                      log=self._adapt_log.warning, scorer=self._adapt_scorer,
                                                      clock=self._clock))
                _SHARED_LEARNERS[self.model] = shared
            shared.pipelines.add(self)
            self._learner = shared.learner
            self._shared_learner = shared
        if self._learner is None:
            return
        self._learner.set_paused(not params.adapt)
        if self._worker is not None and not self._learner.running:
            self._learner.start(self._shared_learner.should_yield)

    def _wants_the_cpu(self) -> bool:
        """Stopping, or (on a CPU) a keyframe waiting for inference: the learner leaves the cores to it."""
        return self._stopping or (self.device.type == "cpu" and self._slot is not None)

    def reset_adaptation(self) -> str:
        """adapt_reset: the start weights back in use from the next prediction; the answer says what happened."""
        if self._learner is None:
            return "adaptation has not run: the start weights are in use"
        self._learner.reset()
        return f"the start weights are in use from the next prediction (reset {self._learner.resets})"

    def adaptation_status(self) -> dict[str, Any] | None:
        """The learner's snapshot for the adaptation diagnostics; None while adaptation never ran."""
        return None if self._learner is None else self._learner.snapshot()

    def close_adaptation(self, timeout: float = 10.0) -> bool:
        """Stop the learner thread and save the adopted weights (adapt_checkpoint); False when the thread was
        still inside a step after ``timeout`` seconds (the weights in use are saved all the same)."""
        return True if self._learner is None else self._learner.close(timeout)

    def _adapt_after(self, job: _Job) -> None:
        """A keyframe was predicted: its views to the learner; without a learner thread, the synchronous steps."""
        learner = self._learner
        views = [job.reference, *job.measurements]
        try:
            learner.observe(np.stack([v.rgb_small for v in views]), np.stack([v.K_small for v in views]),
                            np.stack([v.cam_to_world for v in views]))
            if not learner.running:
                learner.step_now()
        except Exception as err:  # noqa: BLE001 - counted with the learner's errors; predictions go on
            learner.errors += 1
            learner.last_error = f"{type(err).__name__}: {clip_repr(str(err))}"
            self._log.error("adapt_error", f"adaptation failed after the prediction at {job.reference.stamp:.3f} s: "
                            f"{learner.last_error}")

    # -- inputs (executor thread) ------------------------------------------------------------------

    def on_camera_info(self, msg: CameraInfo) -> None:
        self.stats.input("camera_info")
        self._sync.add_camera_info(msg)

    def on_pose(self, msg: Any) -> None:
        """PoseStamped or Odometry of the pose frame (see camera_from_pose_frame) in the world frame."""
        self.stats.input("pose")
        warning = self.frame_check.check(msg, self._image_frame)
        if warning is not None:
            self._log.warning("pose_frames", warning)
        self._handle_synced(self._sync.add_pose(msg))

    def on_transforms(self, msg: Any, topic: str = "/tf") -> None:
        """pose_source tf: one TFMessage from ``topic`` (/tf, or /tf_static: static); counted as pose input."""
        self.stats.input("pose")
        if self.transforms is None:
            return
        self.transforms.add(msg, topic)
        self._handle_synced(self._sync.retry_pending())

    @property
    def input_warnings(self) -> list[str]:
        """Input problems the counters do not show (frame mix-ups on the pose topic), for diagnostics."""
        return self.frame_check.warnings

    def on_image(self, msg: Image, receipt_time: float | None = None) -> None:
        """``receipt_time`` (this pipeline's clock) defaults to now; it is the start of the end-to-end latency."""
        self.stats.input("image")
        self._image_frame = msg.header.frame_id or self._image_frame
        now = self._clock() if receipt_time is None else receipt_time
        self._handle_synced(self._sync.add_image(msg, now))

    def reset(self, reason: str) -> None:
        """Forget poses, pending images and keyframes (e.g. the replay tool starting another bag)."""
        self._sync.reset(reason)

    def _on_sync_drop(self, reason: str, detail: str) -> None:
        self.stats.drop(reason)
        self._log.warning(reason, f"dropped input ({reason}): {detail}")

    def _on_sync_reset(self, reason: str) -> None:
        self.stats.reset()
        self.keyframes.reset()
        self.auto_range.reset()
        if self.transforms is not None:
            self.transforms.clear()
        self._log.warning("time_jump", f"{reason}: pose, image and keyframe buffers were reset")

    def _handle_synced(self, frames: Iterable[SyncedFrame]) -> None:
        for frame in frames:
            self.stats.synced()
            if not Undistorter.supports(frame.camera):
                self.stats.drop("unsupported_distortion")
                self._log.warning("unsupported_distortion",
                                  f"camera_info distortion model {clip_repr(frame.camera.distortion_model)} has "
                                  f"non-zero coefficients and is not supported (use plumb_bob, rational_polynomial "
                                  f"or equidistant, or rectified images): frame dropped")
                continue
            # decide -> prepare -> commit: only a prepared frame enters the buffer, and a frame that cannot be
            # prepared leaves it as it was (dropped, as if it had never arrived).
            proposal = self.keyframes.decide(frame.cam_to_world, frame.stamp)
            decision = proposal.decision
            keyframe = None
            if decision.stored:
                try:
                    keyframe = self._prepare(frame)
                except Exception as err:  # a frame OpenCV cannot process must not stop the stream
                    self.stats.drop("preprocess_error")
                    self._log.error("preprocess_error", f"could not prepare frame at {frame.stamp:.3f} s: "
                                    f"{clip_repr(err)}")
                    continue
            self.keyframes.commit(proposal, keyframe)
            self.stats.decision(decision)
            if decision.resets_state:
                self.auto_range.reset()
            if decision is KeyframeDecision.KEYFRAME:
                measurements = self.keyframes.get_best_measurement_frames(self.params.n_measurement_frames)
                self._submit(_Job(keyframe, measurements))

    def _prepare(self, frame: SyncedFrame) -> Keyframe:
        """Undistort, resize to the inference size and scale K; done once per keyframe, reused as measurement."""
        params = self.params
        rgb = self._undistort(frame.rgb, frame.camera)
        height, width = rgb.shape[:2]
        size = (params.inference_width, params.inference_height)
        shrink = size[0] < width and size[1] < height
        small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return Keyframe(frame.header, frame.stamp, frame.cam_to_world, frame.receipt_time, rgb, frame.camera.K,
                        small, resize_intrinsics(frame.camera.K, (width, height), size),
                        torch.from_numpy(small).permute(2, 0, 1).to(torch.float32).div_(255.0))

    # -- the job slot ------------------------------------------------------------------------------

    def use_worker(self, worker: InferenceWorker, camera: str) -> None:
        """Have ``worker`` serve this pipeline (before ``start_worker``): several cameras on one model take
        turns on one inference thread, each with its own latest-wins slot."""
        self._inference = worker
        self._job_slot = worker.slot(camera, self._run, self._count_worker_error)

    @property
    def _worker(self) -> InferenceWorker | None:
        """The inference worker while its thread runs; None in replay or once stopped."""
        return self._inference if self._inference.running else None

    @property
    def _stopping(self) -> bool:
        """The worker is stopping: a prediction that ends now is not published (the publishers may be gone)."""
        return self._inference.stopping

    @property
    def _slot(self) -> _Job | None:
        """The job waiting for the worker, if any."""
        return self._job_slot.job

    def _count_worker_error(self) -> None:
        self.stats.drop("model_error")

    def _submit(self, job: _Job) -> None:
        if self.job_sink is not None:
            self.job_sink(job.reference, job.measurements)
            return
        if self.run_inline and self._worker is None:
            self._run(job)
            return
        if self._job_slot.put(job):
            self.stats.drop("inference_busy")

    def _take(self) -> _Job | None:
        return self._job_slot.take()

    def process_pending(self) -> int:
        """Run the queued prediction, if any, in the calling thread; returns how many ran (0 or 1)."""
        job = self._take()
        if job is None:
            return 0
        self._run(job)
        return 1

    def start_worker(self) -> None:
        """Run predictions on a background thread from now on (live node)."""
        use_background_exports(self.model, True)  # the worker never waits for an export it can run around
        self._inference.start()  # a no-op when another camera's pipeline started the shared worker
        self._serving = True
        self._sync_learner(self.params)

    def stop_worker(self, timeout: float = 10.0) -> bool:
        """Stop the worker after its current prediction; the queued job, if any, is discarded.

        Returns False when a prediction was still running after ``timeout`` seconds (the thread is a
        daemon; its result is discarded when it ends).
        """
        if not self._serving:
            return True
        self._serving = False
        stopped = self._inference.stop(timeout)  # True at once when another camera's pipeline stopped it
        use_background_exports(self.model, False)
        return self.close_adaptation(timeout) and stopped

    # -- prediction and outputs (worker thread, or the caller of process_pending) ------------------------

    def _enabled_outputs(self, params: NodeParams) -> set[str]:
        enabled = {"depth": params.publish_depth, "depth/camera_info": params.publish_depth,
                   "depth/compressedDepth": params.publish_depth, "points": params.publish_points,
                   "confidence": params.publish_confidence and self.model.has_confidence,
                   "image_rect": True, "image_rect/camera_info": True}
        return {key for key in self.wanted_outputs if enabled.get(key, False)}

    @property
    def depth_wanted(self) -> bool:
        """A depth output is subscribed and enabled, so depth is expected to flow (the outputs diagnostic)."""
        return bool(self._enabled_outputs(self.params) & _DEPTH_OUTPUTS)

    def _run(self, job: _Job) -> None:
        active = self._active  # read once: a parameter change applies from the next prediction
        params = active.params
        outputs = self._enabled_outputs(params)
        reference = job.reference
        if not outputs & _MODEL_OUTPUTS:
            self.stats.skipped()
            return
        try:
            started = self._clock()
            depth, confidence = self._predict(job, active)
            model_s = self._clock() - started
        except Exception as err:  # one bad frame (or a model bug on odd input) must not stop the node
            self.stats.drop("model_error")
            self._log.error("model_error", f"prediction for the image at {reference.stamp:.3f} s failed: "
                            f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=3)}")
            return
        if self._stopping:  # shutting down: the publishers may already be gone
            return
        try:
            self._publish(reference, depth, confidence, outputs, params)
        except Exception as err:
            self.stats.drop("publish_error")
            self._log.error("publish_error", f"could not publish the outputs for {reference.stamp:.3f} s: "
                            f"{type(err).__name__}: {err}")
        else:
            self.stats.prediction(end_to_end_s=self._clock() - reference.receipt_time, model_s=model_s,
                                  stamp=f"{reference.header.stamp.sec}.{reference.header.stamp.nanosec:09d}",
                                  **prediction_details(self.model, params.gru_iters, len(job.measurements)),
                                  planes_m=f"{self.last_planes[0]:.2f}-{self.last_planes[1]:.2f}")
        if self._learner is not None:  # after the outputs: adaptation never delays them
            self._adapt_after(job)

    def _predict(self, job: _Job, active: _Active) -> tuple[np.ndarray, np.ndarray | None]:
        views = [job.reference, *job.measurements]
        images = torch.stack([v.tensor for v in views])[None].to(self.device)  # [1, N, 3, h, w]
        intrinsics = torch.from_numpy(np.stack([v.K_small for v in views])[None]).to(self.device, torch.float32)
        poses = torch.from_numpy(np.stack([v.cam_to_world for v in views])[None]).to(self.device, torch.float32)
        params, planes = active
        if params.pose_correction:
            poses = correct_poses_from_matches(images, intrinsics, poses, POSE_CORRECTION)[0]
        if params.depth_range_mode == "auto":
            planes = self.auto_range.current(planes)
        if self._learner is not None:  # the newest adopted weights, whole, between two predictions
            self._learner.slot.apply_if_newer(self.model)  # type: ignore[arg-type]
        with torch.inference_mode():
            out = self.model(images, intrinsics, poses, iters=params.gru_iters, depth_range=planes,
                             precision=params.precision,
                             pose_alignment=POSE_ALIGNMENT if params.pose_alignment else None)
        depth = out["depth"][0, 0].float().cpu().numpy()
        confidence = out.get("confidence")
        if confidence is not None:
            confidence = confidence[0, 0].float().cpu().numpy()
        if params.depth_range_mode == "auto":
            self.auto_range.update(depth, confidence)
        self.last_planes = planes
        return depth, confidence

    def _publish(self, reference: Keyframe, depth: np.ndarray, confidence: np.ndarray | None, outputs: set[str],
                 params: NodeParams) -> None:
        if params.output_resolution == "camera":
            height, width = reference.rgb.shape[:2]
            depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_LINEAR)
            if confidence is not None:
                confidence = cv2.resize(confidence, (width, height), interpolation=cv2.INTER_LINEAR)
            K, rgb = reference.K, reference.rgb
        else:
            K, rgb = reference.K_small, reference.rgb_small
        depth = np.where(np.isfinite(depth) & (depth > 0.0), depth, np.float32(np.nan)).astype(np.float32)
        if params.min_confidence > 0 and confidence is not None:
            depth = mask_low_confidence(depth, confidence, params.min_confidence)
        header = reference.header
        if "depth" in outputs:
            self._emit("depth", depth_to_image(depth, header, params.depth_encoding))
        if "depth/compressedDepth" in outputs:
            # 32FC1: the quantisation is fitted to this depth map, so every valid pixel keeps a value
            self._emit("depth/compressedDepth", depth_to_compressed_depth(depth, header, params.depth_encoding))
        if outputs & _DEPTH_OUTPUTS:
            self.stats.depth_published()
        if "depth/camera_info" in outputs:
            self._emit("depth/camera_info", make_camera_info(header, K, depth.shape[1], depth.shape[0]))
        if "image_rect" in outputs:
            self._emit("image_rect", numpy_to_image(rgb, "rgb8", header))
        if "image_rect/camera_info" in outputs:
            self._emit("image_rect/camera_info", make_camera_info(header, K, rgb.shape[1], rgb.shape[0]))
        if "points" in outputs:
            self._emit("points", depth_to_pointcloud(depth, K, header, rgb, stride=params.points_stride,
                                                     min_depth=params.points_min_depth,
                                                     max_depth=params.points_max_depth))
        if "confidence" in outputs and confidence is not None:
            self._emit("confidence", depth_to_image(confidence, header))

    def _emit(self, key: str, msg: Any) -> None:
        self._sink(key, msg)
        self.stats.output(key)


def mask_low_confidence(depth: np.ndarray, confidence: np.ndarray, min_confidence: float) -> np.ndarray:
    """``depth`` with NaN wherever ``confidence`` is below ``min_confidence`` (or NaN), as isaac_ros_ess thresholds.

    NaN is the one invalid value downstream: depth_to_image writes it as NaN (32FC1) or 0 (16UC1), and the
    point cloud drops it.
    """
    keep = np.asarray(confidence) >= np.float32(min_confidence)  # NaN compares False: masked too
    return np.where(keep, depth, np.float32(np.nan)).astype(np.float32)
