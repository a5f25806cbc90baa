"""Every parameter of the depth node in one typed, documented dataclass.

``NodeParams`` is the single source of truth: the node declares its ROS parameters (type, range,
description, read-only flag) from ``NodeParams.specs()``, validates every change through
``NodeParams.with_changes`` and hands the resulting immutable object to the pipeline. The replay tool and
the tests build the same object directly. ``config/riav_node.yaml`` mirrors the defaults.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import re
from dataclasses import dataclass, field
from typing import Any, Iterable

from riav_core.model.config import DEFAULT_ITERS
from riav_core.model.precision import ALL_PRECISIONS, backend_precision_reason
from riav_core.text import clip_repr

__all__ = ["ParamError", "ParamSpec", "NodeParams", "OUTPUT_KEYS", "OUTPUT_TOPICS", "ON_REQUEST_OUTPUTS"]

# Output streams of the pipeline (the keys its sink receives) and their relative topic names, which follow
# image_transport: an image on '<base>/image' with its camera_info beside it on '<base>/camera_info', a
# transport's payload on '<image topic>/<transport>'. The colour the model saw goes to 'rgb/image_rect' (the
# depth_image_proc naming), so image_transport finds its own camera_info at 'rgb/camera_info' and never the
# node's input 'camera_info'.
OUTPUT_KEYS = ("depth", "depth/camera_info", "points", "confidence", "depth/compressedDepth", "image_rect",
               "image_rect/camera_info")
OUTPUT_TOPICS = {"depth": "depth/image", "depth/camera_info": "depth/camera_info", "points": "points",
                 "confidence": "confidence/image", "depth/compressedDepth": "depth/image/compressedDepth",
                 "image_rect": "rgb/image_rect", "image_rect/camera_info": "rgb/camera_info"}
# Outputs computed only on request: the node when something subscribes, the replay tool with --extra-output.
ON_REQUEST_OUTPUTS = ("depth/compressedDepth", "image_rect", "image_rect/camera_info")


class ParamError(ValueError):
    """A parameter value or combination that the node refuses; the message is the reason shown to the caller."""


@dataclass(frozen=True)
class ParamSpec:
    """Metadata of one parameter, enough to build a rcl_interfaces ParameterDescriptor."""

    name: str
    default: Any
    description: str
    runtime: bool  # False: read-only after start-up
    min: float | None = None
    max: float | None = None
    step: float | None = None  # integer parameters only
    choices: tuple[str, ...] | None = None
    element: type | None = None  # array parameters: the type of their items (float or str)

    @property
    def constraints(self) -> str:
        """Human-readable constraint text for ParameterDescriptor.additional_constraints."""
        parts = []
        if self.min is not None:
            parts.append(f"range [{self.min}, {self.max}]" + (f" step {self.step}" if self.step else ""))
        if self.choices:
            parts.append("one of " + ", ".join(self.choices))
        if not self.runtime:
            parts.append("read-only after start-up")
        return "; ".join(parts)


def _p(default: Any, description: str, *, runtime: bool = False, min: float | None = None,
       max: float | None = None, step: float | None = None, choices: tuple[str, ...] | None = None,
       element: type = float) -> Any:
    meta = {"description": description, "runtime": runtime, "min": min, "max": max, "step": step,
            "choices": choices}
    if isinstance(default, list):
        meta["element"] = element
        return field(default_factory=lambda: tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


# Parameters every rclpy node has or reads (rclpy's own, and the QoS overrides of QOS_OVERRIDES in
# riav_ros/node/cameras.py).
ROS_OWNED_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
ROS_OWNED_PREFIXES = ("qos_overrides.",)

_DEVICE = re.compile(r"^(cpu|mps|cuda(:\d+)?)$")
_CAMERA_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$")  # a relative ROS name
MAX_CAMERAS = 16
_PROVIDER = re.compile(r"^[A-Za-z]\w*ExecutionProvider$")


@dataclass(frozen=True)
class NodeParams:
    """Parameters of riav-depth-node; names are the ROS parameter names, units in the descriptions."""

    # -- model -------------------------------------------------------------------------------------
    checkpoint: str = _p("", "Model checkpoint path; empty = the project's default weights")
    device: str = _p("cpu", "Torch device for inference (cpu, cuda, cuda:N, mps)")
    torch_threads: int = _p(0, "Torch CPU threads for inference; 0 = torch's default (one per core)", min=0,
                            max=256, step=1)
    backend: str = _p("torch", "Inference backend: torch, or onnxruntime (the model exported to ONNX on first use "
                      "per GRU iteration count and size, cached under $XDG_CACHE_HOME/riav_ros/onnx)",
                      choices=("torch", "onnxruntime"))
    onnx_providers: str = _p("TensorrtExecutionProvider,CUDAExecutionProvider,CPUExecutionProvider",
                             "onnxruntime execution providers in order of preference, comma-separated (those the "
                             "installed build lacks are skipped; GPU ones are used only with a cuda device)")
    precision: str = _p("fp32", "Numeric precision of inference: fp32, or bf16/fp16 autocast where the device runs "
                        "them natively (refused on a CPU without AVX512-BF16/AMX instead of running emulated; "
                        "torch backend only), or int8 (backend onnxruntime, device cpu: the statically quantised "
                        "graph, calibrated on synthetic keyframes when first used)", runtime=True,
                        choices=ALL_PRECISIONS)
    inference_width: int = _p(320, "Model input width in pixels (images are resized to it; multiple of 32)",
                              min=32, max=2048, step=32)
    inference_height: int = _p(256, "Model input height in pixels (multiple of 32)", min=32, max=2048, step=32)
    gru_iters: int = _p(DEFAULT_ITERS, "GRU refinement iterations per prediction (applied to the next prediction)",
                        runtime=True, min=1, max=64, step=1)
    min_depth: float = _p(0.0, "Nearest depth hypothesis in metres; 0 = the range the checkpoint was trained "
                          "for", runtime=True, min=0.0, max=100.0)
    max_depth: float = _p(0.0, "Farthest depth hypothesis in metres; 0 = the range the checkpoint was trained "
                          "for", runtime=True, min=0.0, max=1000.0)
    depth_range_mode: str = _p("fixed", "fixed: planes over min_depth-max_depth; auto: planes follow the previous "
                               "prediction's depth percentiles within that range (reset on tracking loss, time "
                               "jumps, low confidence)", runtime=True, choices=("fixed", "auto"))
    pose_alignment: bool = _p(False, "Align each given pose photometrically to the first depth pass before the "
                              "pose net (riav_core.pose_alignment): a guard against SLAM-level pose error, the same "
                              "depth where the poses are right; 0.4-1.9 s more per prediction at 320x256 on 2 CPU "
                              "threads; torch backend, pose and full variants", runtime=True)
    pose_correction: bool = _p(False, "Re-estimate each measurement frame's rotation and baseline direction "
                               "relative to the reference from SIFT matches before the model (riav_core."
                               "pose_correction; the given poses keep the baseline length): for SLAM or VIO poses "
                               "off by about a degree; about 0.2 s more per prediction at 320x256; any backend",
                               runtime=True)
    # -- keyframes (DeepVideoMVS rules) ------------------------------------------------------------
    keyframe_buffer_size: int = _p(30, "Keyframes kept for measurement-frame selection", min=2, max=200, step=1)
    keyframe_pose_distance: float = _p(0.1, "Combined pose distance from the last keyframe that makes a new "
                                       "keyframe (metres + rotation measure)", runtime=True, min=0.0, max=10.0)
    optimal_t_score: float = _p(0.15, "Preferred baseline to measurement frames in metres", runtime=True,
                                min=0.0, max=10.0)
    optimal_R_score: float = _p(0.0, "Preferred rotation measure to measurement frames", runtime=True,
                                min=0.0, max=2.0)
    tracking_lost_timeout: float = _p(1.0, "Seconds without a usable pose after which the keyframe buffer "
                                      "restarts (0 disables)", runtime=True, min=0.0, max=3600.0)
    n_measurement_frames: int = _p(2, "Measurement frames per prediction (fewer right after a (re)start)",
                                   runtime=True, min=1, max=8, step=1)
    # -- synchronisation ---------------------------------------------------------------------------
    max_pose_gap: float = _p(0.1, "Largest time between the two poses bracketing an image, seconds",
                             runtime=True, min=0.001, max=10.0)
    max_time_jump: float = _p(5.0, "A forward stamp jump larger than this (seconds) resets the buffers, "
                              "as does any backwards jump", runtime=True, min=0.1, max=86400.0)
    pose_buffer_size: int = _p(400, "Poses kept for interpolation", min=2, max=100000, step=1)
    pose_msg_type: str = _p("PoseStamped", "Message type on the pose topic", choices=("PoseStamped", "Odometry"))
    camera_from_pose_frame: tuple = _p([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                                       "Static pose of the camera optical frame in the frame the pose topic "
                                       "describes, [x y z qx qy qz qw] (identity: the pose is the optical frame)",
                                       runtime=True)
    pose_source: str = _p("topic", "Where camera poses come from: topic (pose_msg_type on 'pose') or tf (/tf and "
                          "/tf_static: world_frame <- camera frame at each image stamp)", choices=("topic", "tf"))
    world_frame: str = _p("map", "pose_source tf: the fixed frame poses are looked up in")
    camera_frame: str = _p("", "pose_source tf: the frame looked up in world_frame (then camera_from_pose_frame is "
                           "applied); empty = each image's header.frame_id")
    tf_buffer_duration: float = _p(10.0, "pose_source tf: seconds of transforms kept behind each frame's newest "
                                   "(tf2's cache time)", min=0.1, max=3600.0)
    # -- input streams -----------------------------------------------------------------------------
    cameras: tuple = _p([], "Camera names relative to the node's namespace, one stream each on one model (camera "
                        "'front' reads front/image, front/camera_info, front/pose and publishes under front/); "
                        "empty = one unnamed stream at the namespace root", element=str)
    image_transport: str = _p("raw", "Image input: raw (sensor_msgs/Image on 'image') or compressed "
                              "(sensor_msgs/CompressedImage on '<image>/compressed', JPEG or PNG)",
                              choices=("raw", "compressed"))
    input_rectified: bool = _p(False, "The images are rectified (image_rect): use P[0:3, 0:3] of camera_info as "
                               "the intrinsics and never undistort")
    max_image_pixels: int = _p(0, "Largest image (width x height) converted or decoded; a larger one is dropped as "
                               "image_too_large, read from the JPEG/PNG header before any pixel is decoded. 0 = "
                               "automatic: 4x the largest camera_info width x height seen, 33000000 before any",
                               runtime=True, min=0, max=2**30, step=1)
    # -- QoS ---------------------------------------------------------------------------------------
    input_reliability: str = _p("best_effort", "Reliability of the input subscriptions",
                                choices=("best_effort", "reliable"))
    input_queue_depth: int = _p(5, "Keep-last depth of the input subscriptions", min=1, max=1000, step=1)
    output_queue_depth: int = _p(2, "Keep-last depth of the (reliable) output publishers", min=1, max=100, step=1)
    # -- outputs -----------------------------------------------------------------------------------
    output_resolution: str = _p("model", "Resolution of depth/points/confidence: model input size, or "
                                "upsampled back to the camera's", runtime=True, choices=("model", "camera"))
    publish_depth: bool = _p(True, "Publish depth/image and depth/camera_info", runtime=True)
    publish_points: bool = _p(True, "Publish the coloured point cloud", runtime=True)
    publish_confidence: bool = _p(True, "Publish confidence (full-variant models only)", runtime=True)
    points_stride: int = _p(1, "Keep every N-th pixel in both directions in the point cloud (organised)",
                            runtime=True, min=1, max=64, step=1)
    points_min_depth: float = _p(0.0, "Points nearer than this (metres) are NaN", runtime=True, min=0.0, max=1000.0)
    points_max_depth: float = _p(10.0, "Points farther than this (metres) are NaN", runtime=True,
                                 min=0.01, max=1000.0)
    depth_encoding: str = _p("32FC1", "Encoding of depth/image and depth/image/compressedDepth (REP 118): 32FC1 "
                             "metres (NaN invalid) or 16UC1 millimetres (0 invalid, also beyond 65.535 m)",
                             runtime=True, choices=("32FC1", "16UC1"))
    min_confidence: float = _p(0.0, "Pixels whose confidence is below this are invalid in depth and points "
                               "(0 = off; needs a full-variant model, refused with a base one)", runtime=True,
                               min=0.0, max=1.0)
    # -- diagnostics -------------------------------------------------------------------------------
    diagnostics_period: float = _p(1.0, "Seconds between /diagnostics messages", min=0.05, max=60.0)
    stale_input_timeout: float = _p(2.0, "Seconds without data on an input before diagnostics warn",
                                    runtime=True, min=0.1, max=3600.0)
    # -- online adaptation (riav_core.adapt; NodeParams.adapt_config maps adapt_<field> onto AdaptConfig) --
    adapt: bool = _p(False, "Online self-supervised adaptation: train a copy of the weights on recent keyframes "
                     "and predict with it when it validates no worse on held-out keyframes; false pauses learning "
                     "and keeps the adopted weights (torch backend only)", runtime=True)
    adapt_threads: int = _p(0, "CPU threads of the learner thread; 0 = the process's count (inference keeps its "
                            "own)", min=0, max=256, step=1)
    adapt_validate_every: int = _p(25, "Learner steps between validations on the held-out keyframes (a swap "
                                   "happens only at a validation)", min=1, max=1000000, step=1)
    adapt_holdout_every: int = _p(5, "Every N-th keyframe prediction is held out for validation, never trained on",
                                  min=2, max=1000, step=1)
    adapt_holdout_count: int = _p(8, "Held-out keyframe predictions kept (oldest out)", min=1, max=10000, step=1)
    adapt_buffer_count: int = _p(48, "Training keyframe predictions kept (oldest out)", min=1, max=100000, step=1)
    adapt_buffer_bytes: int = _p(128 * 2**20, "Bytes of image data the adaptation buffer keeps, training and "
                                 "held-out together (oldest out)", min=1, max=2**40, step=1)
    adapt_iters: int = _p(4, "GRU iterations of a learner step and of a validation", min=1, max=64, step=1)
    adapt_lr: float = _p(1e-4, "Learning rate of the learner (AdamW)", min=1e-9, max=1.0)
    adapt_steps_per_keyframe: int = _p(1, "riav-replay --adapt: learner steps after each keyframe prediction "
                                       "(synchronous, deterministic); the node's learner runs whenever inference "
                                       "is idle instead", min=1, max=1000, step=1)
    adapt_seed: int = _p(0, "Seed of the learner's sample order and augmentation", min=0, max=2**31 - 1, step=1)
    adapt_checkpoint: str = _p("", "Where the adopted weights are saved (atomically, after every swap and at "
                               "shutdown); empty = nowhere. Never replaces a file adaptation did not write")
    adapt_resume: bool = _p(True, "When adaptation starts, continue from adapt_checkpoint if it holds weights "
                            "adaptation saved")

    def __post_init__(self) -> None:
        """Every NodeParams is valid: whoever holds one (the pipeline, the node) need not check it again."""
        self.validate()

    # -- metadata ----------------------------------------------------------------------------------

    @classmethod
    def specs(cls) -> list[ParamSpec]:
        """One ParamSpec per field, in declaration order."""
        out = []
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else list(f.default_factory())
            out.append(ParamSpec(name=f.name, default=default, **f.metadata))
        return out

    @classmethod
    def spec(cls, name: str) -> ParamSpec:
        for s in cls.specs():
            if s.name == name:
                return s
        raise ParamError(f"unknown parameter {clip_repr(name)}")

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def refuse_unknown(cls, given: Iterable[str]) -> None:
        """ParamError naming the first given parameter that is neither a NodeParams field nor one rclpy owns.

        Why: a misspelt ``-p gru_iter:=4`` or params-file key is otherwise silently ignored, and the node runs
        with a default the user believes they changed.
        """
        known = cls.names()
        for name in sorted(given):
            if name in known or name in ROS_OWNED_PARAMETERS or name.startswith(ROS_OWNED_PREFIXES):
                continue
            close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]}?" if close else "; riav-depth-node --help lists every parameter"
            raise ParamError(f"unknown parameter {clip_repr(name)}{hint}")

    def as_dict(self) -> dict[str, Any]:
        """Plain values (tuples as lists), as they appear in a parameters file."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "NodeParams":
        """Defaults overridden by ``values`` (every key must be a parameter), validated."""
        return cls().with_changes(values, allow_read_only=True)

    def depth_range(self, trained: tuple[float, float]) -> tuple[float, float]:
        """The model's planes in metres: min_depth / max_depth where set, else the checkpoint's ``trained`` range.

        Why a 0 default: a checkpoint's planes are part of what it learned (the official ScanNet models use
        0.25-20 m, the packaged synthetic ones their own), so the node follows the loaded model unless told.
        """
        lo = self.min_depth if self.min_depth > 0 else float(trained[0])
        hi = self.max_depth if self.max_depth > 0 else float(trained[1])
        if not 0 < lo < hi:
            raise ParamError(f"min_depth ({lo}) must be smaller than max_depth ({hi})"
                             + ("" if self.min_depth > 0 and self.max_depth > 0 else
                                f" (0 takes the checkpoint's {trained[0]}-{trained[1]} m)"))
        return lo, hi

    def adapt_config(self) -> Any:
        """The riav_core.adapt.AdaptConfig these parameters describe: ``adapt`` is ``enabled``, and every
        ``adapt_<field>`` parameter is the AdaptConfig field of that name (the rest keep AdaptConfig's defaults)."""
        from riav_core.adapt import AdaptConfig  # torch: imported only where adaptation is used

        values = {f.name: getattr(self, f"adapt_{f.name}") for f in dataclasses.fields(AdaptConfig)
                  if f.name != "enabled" and hasattr(self, f"adapt_{f.name}")}
        try:
            return AdaptConfig(enabled=self.adapt, **values)
        except ValueError as err:
            raise ParamError(str(err)) from None

    @property
    def provider_list(self) -> tuple[str, ...]:
        """onnx_providers split into names."""
        return tuple(name.strip() for name in self.onnx_providers.split(",") if name.strip())

    # -- validation --------------------------------------------------------------------------------

    def with_changes(self, changes: dict[str, Any], *, allow_read_only: bool = False) -> "NodeParams":
        """A validated copy with ``changes`` applied; raises ParamError with the reason otherwise.

        Read-only parameters are refused unless ``allow_read_only`` (start-up). Integers are accepted for
        floating-point parameters; everything else must have the declared type.
        """
        coerced: dict[str, Any] = {}
        for name, value in changes.items():
            spec = self.spec(name)
            if not spec.runtime and not allow_read_only and value != getattr(self, name):
                raise ParamError(f"{name} is read-only after start-up")
            coerced[name] = _coerce(spec, value)
        return dataclasses.replace(self, **coerced)  # validated by __post_init__

    def validate(self) -> None:
        """Check ranges, choices and the rules that span several parameters."""
        for spec in self.specs():
            value = getattr(self, spec.name)
            if spec.min is not None and not (spec.min <= value <= spec.max):
                raise ParamError(f"{spec.name}={value} is outside [{spec.min}, {spec.max}]")
            if spec.step and isinstance(value, int) and (value - spec.min) % spec.step:
                raise ParamError(f"{spec.name}={value} must be a multiple of {int(spec.step)}")
            if spec.choices and value not in spec.choices:
                raise ParamError(f"{spec.name}={clip_repr(value)} must be one of {', '.join(spec.choices)}")
        if not _DEVICE.match(self.device):
            raise ParamError(f"device={clip_repr(self.device)} must be cpu, cuda, cuda:N or mps")
        if not self.provider_list or not all(_PROVIDER.match(p) for p in self.provider_list):
            raise ParamError(f"onnx_providers={clip_repr(self.onnx_providers)} must be a comma-separated list of "
                             f"onnxruntime provider names such as CUDAExecutionProvider")
        if self.backend == "onnxruntime" and self.device == "mps":
            raise ParamError("backend onnxruntime runs on cpu or cuda, not mps")
        reason = backend_precision_reason(self.precision, self.backend, self.device.split(":")[0])
        if reason is not None:
            raise ParamError(reason)
        if self.pose_alignment and self.backend != "torch":
            raise ParamError(f"pose_alignment needs backend torch (an exported graph runs the authors' inference "
                             f"only), not {clip_repr(self.backend)}")
        if self.adapt and self.backend != "torch":
            raise ParamError(f"adapt needs backend torch (the learner trains the torch model), not "
                             f"{clip_repr(self.backend)}")
        if self.min_depth > 0 and self.max_depth > 0:
            self.depth_range((self.min_depth, self.max_depth))
        if self.points_min_depth >= self.points_max_depth:
            raise ParamError(f"points_min_depth ({self.points_min_depth}) must be smaller than "
                             f"points_max_depth ({self.points_max_depth})")
        if self.pose_source == "tf" and not self.world_frame.lstrip("/"):
            raise ParamError("world_frame must name a frame when pose_source is tf")
        if self.pose_source == "tf" and self.camera_frame.lstrip("/") == self.world_frame.lstrip("/"):
            raise ParamError(f"camera_frame and world_frame are both {clip_repr(self.world_frame)}")
        self._validate_cameras()
        values = self.camera_from_pose_frame
        if len(values) != 7 or not all(math.isfinite(v) for v in values):
            raise ParamError("camera_from_pose_frame must be 7 finite numbers [x y z qx qy qz qw]")
        norm = math.sqrt(sum(v * v for v in values[3:]))
        if abs(norm - 1.0) > 1e-2:
            raise ParamError(f"camera_from_pose_frame quaternion has norm {norm:.4f}; it must be a unit quaternion")


    def _validate_cameras(self) -> None:
        if len(self.cameras) > MAX_CAMERAS:
            raise ParamError(f"cameras names {len(self.cameras)} cameras; at most {MAX_CAMERAS} are served")
        for name in self.cameras:
            if not _CAMERA_NAME.match(name):
                raise ParamError(f"cameras: {clip_repr(name)} is not a relative ROS name (letters, digits, _ "
                                 f"and /, starting with a letter)")
        if len(set(self.cameras)) != len(self.cameras):
            raise ParamError("cameras names a camera twice")


def _coerce(spec: ParamSpec, value: Any) -> Any:
    """Value converted to the type of the spec's default, or ParamError naming both types."""
    default = spec.default
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif spec.element is str:
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
        value = tuple(value) if ok else value
    else:  # float array
        try:
            value = tuple(float(v) for v in value)
            ok = True
        except (TypeError, ValueError):
            ok = False
    if not ok:
        raise ParamError(f"{spec.name} expects {type(default).__name__}, got {type(value).__name__} {clip_repr(value)}")
    return value
