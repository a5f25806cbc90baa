"""riav-replay: a bag through the live node's own DepthPipeline, offline, in bag order, deterministically.

    riav-replay INPUT -o OUTPUT [--image T] [--camera-info T] [--pose T | --pose-frames WORLD CAMERA] [--gt-depth T]
                [--params-file config/riav_node.yaml] [-p name:=value ...] [--start S] [--duration S]
                [--max-frames N] [--copy-inputs] [--namespace NS] [--extra-output NAME ...] [--threads N]
                [--adapt [--adapt-steps-per-keyframe N] [--seed N]] [--overwrite] [--quiet]

Why not ``riav-bag-play`` + the node: live playback has no backpressure, so frames drop whenever the model is
slower than the bag, and DDS timing makes runs differ. Here every input message goes, in log-time order, to
the same DepthPipeline object the node uses (sync, keyframes, model, output conversion) with
``run_inline`` set, so each keyframe is predicted in the call that completed it and nothing is dropped for
speed; there is no DDS, no clock and no thread, so two runs give identical bags.

* Outputs go to OUTPUT (a '.mcap' path: one bare file; otherwise a bag directory) under the node's topic
  names (``<namespace>/depth/image``, ``depth/camera_info``, ``points``, ``confidence/image``), stamped with the
  reference image's header and logged at the log time of the input message that completed them.
  ``--extra-output compressedDepth`` adds ``depth/image/compressedDepth`` and ``--extra-output image_rect``
  adds ``rgb/image_rect`` + ``rgb/camera_info`` (the node publishes these only to subscribers).
* Inputs (riav_ros.tools.replay_inputs): MCAP or sqlite3 bags; images as ``sensor_msgs/Image`` or
  ``CompressedImage`` (JPEG/PNG); the image topic must carry colour, and a missing default name falls back
  only to a single colour candidate (several: exit 1 listing them). ``--pose-frames WORLD CAMERA`` takes
  the poses from ``/tf`` + ``/tf_static`` (riav_ros.inputs.tf_poses) instead of a pose topic.
* Parameters are the node's: ``--params-file`` (node YAML, keys ``/**`` or the node name) then ``-p`` in
  order, all validated through NodeParams. ``pose_msg_type`` follows the bag's pose topic type.
* ``--adapt`` turns on the node's online adaptation (``-p adapt:=true``, the same DepthPipeline and learner):
  after each keyframe prediction ``--adapt-steps-per-keyframe`` learner steps run in the replay's own thread
  (seeded with ``--seed``), so two replays of one bag with one seed write identical bags. The adopted weights
  go to ``adapt_checkpoint`` when it is set.
* ``--gt-depth T`` scores every prediction (riav_ros.tools.evaluate): ``<stem>_metrics.json/.csv`` and
  ``<stem>_previews/`` next to OUTPUT.
* A damaged INPUT replays whatever BagReader salvages; the summary lists what was skipped; an INPUT of
  which nothing could be read is an error. A chunk (or compressed message) that would decompress to more
  than ``--max-decompressed-mib`` (default 512) is skipped and counted, as is a message whose schema could
  decode into more than a million objects (riav_ros.bag.limits). Ctrl-C (or SIGTERM) stops the replay but still finishes OUTPUT
  and the metrics (exit 130); any other error finishes OUTPUT too. A failed write of OUTPUT (disk full, file
  size limit) ends the replay with exit 1: OUTPUT is closed after the last chunk written whole, so every
  message before the failure stays readable, and the metrics of the predictions made are written.
* Nothing is lost: OUTPUT and the metrics are never replaced without ``--overwrite``, which replaces only
  the files this run writes; an OUTPUT that is, contains or lies inside INPUT is refused (output_safety).
  Each prediction is flushed to OUTPUT in a complete chunk as soon as it is made, so a replay killed by
  SIGKILL or a power cut leaves every earlier prediction readable (BagReader, mcap's StreamReader).

Exit status: 0 done, 1 input/topic/model problem, 2 usage or parameter error, 130 interrupted.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence, TextIO

import torch
import yaml
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from riav_core.model.checkpoint import CheckpointError
from riav_core.stop_signal import INTERRUPTED_EXIT_CODE, StopRequest
from riav_core.evaluation.metrics import METRIC_NAMES, MetricsConfig
from riav_core.keyframes import KeyframeDecision
from riav_core.text import clip_repr
from riav_ros.bag import BagError, BagLimits, BagReaderBase, BagWriteError, BagWriter, RawMessage, open_bag
from riav_ros.bag.limits import MIB
from riav_ros.bag.output_safety import (UnsafeOutputError, bag_files, check_bag_output, check_output_dir,
                                        refuse_existing, refuse_overlap)
from riav_ros.tools.evaluate import GT_TOLERANCE_S, DepthEvaluator, EvaluationResult, evaluation_paths, write_results
from riav_ros.pipeline.params import OUTPUT_KEYS, OUTPUT_TOPICS, NodeParams, ParamError
from riav_ros.pipeline.depth_pipeline import DepthPipeline, median_p95
from riav_ros.tools.replay_inputs import POSE_TYPES, ReplayError, ReplayTopics, resolve_topics
from riav_ros.tools.topic_args import add_topic_arguments, topics_from_args
from riav_ros.inputs.tf_poses import TfPoses, TransformLookupError, load_transform_tree

__all__ = ["ReplayTopics", "ReplaySummary", "ReplayError", "replay", "resolve_topics", "load_params_file",
           "parse_overrides", "make_params", "resolve_inputs", "main", "NODE_NAME", "POSE_TYPES"]

log = logging.getLogger(__name__)

NODE_NAME = "riav_depth_node"  # riav_ros.node.cameras.NODE_NAME; params-file keys are matched against it


# ------------------------------------------------------------------------------------------ parameters

def load_params_file(path: str | Path, node_name: str = NODE_NAME) -> dict[str, Any]:
    """The ``ros__parameters`` a node named ``node_name`` would take from a ROS 2 params YAML (later keys win)."""
    data = yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}
    if not isinstance(data, dict):
        raise ParamError(f"{path}: not a ROS 2 parameters file (top level must be a mapping)")
    keys = {"/**", node_name, "/" + node_name, "/**/" + node_name}
    values: dict[str, Any] = {}
    for key, body in data.items():
        if str(key) in keys and isinstance(body, dict):
            values.update(body.get("ros__parameters") or {})
    return values


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["gru_iters:=4", ...]`` -> ``{"gru_iters": 4}``; values are YAML, as ``--ros-args -p`` reads them."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition(":=")
        if not sep or not name:
            raise ParamError(f"-p expects name:=value, got {clip_repr(item)}")
        out[name.strip()] = yaml.safe_load(text) if text.strip() else ""
    return out


def make_params(params_file: str | Path | None = None, overrides: dict[str, Any] | None = None,
                base: dict[str, Any] | None = None) -> NodeParams:
    """NodeParams from ``base``, then the params file, then ``overrides`` (as ``--params-file f -p ...``).

    Names the node does not have are ignored in a file (ROS does the same, e.g. ``use_sim_time``) but refused
    in ``overrides`` and ``base``, where they are typos.
    """
    values = dict(base or {})
    if params_file is not None:
        known = set(NodeParams.names())
        from_file = load_params_file(params_file)
        ignored = sorted(set(from_file) - known - {"use_sim_time"})
        if ignored:
            log.warning("%s: ignoring parameters the node does not have: %s", params_file, ", ".join(ignored))
        values.update({k: v for k, v in from_file.items() if k in known})
    values.update(overrides or {})
    return NodeParams.from_dict(values)


# ------------------------------------------------------------------------------------------- summary

@dataclass
class ReplaySummary:
    """What a replay did; ``format()`` is the text riav-replay prints at the end."""

    input: str
    output: str
    frames: int = 0  # images handed to the pipeline
    synced: int = 0
    keyframes: int = 0  # frames stored in the keyframe buffer
    predictions: int = 0
    outputs: dict[str, int] = field(default_factory=dict)
    drops: dict[str, int] = field(default_factory=dict)
    input_skipped: dict[str, int] = field(default_factory=dict)  # bag damage, BagReader.skipped
    latency_ms: list[float] = field(default_factory=list)  # per prediction: sync + model + outputs + writing
    model_ms: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    bag_s: float = 0.0  # bag time covered by the replayed messages
    interrupted: bool = False
    adaptation: dict[str, Any] | None = None  # the learner's final snapshot (--adapt)
    evaluation: EvaluationResult | None = None
    files: list[Path] = field(default_factory=list)

    @property
    def predictions_per_s(self) -> float:
        return self.predictions / self.wall_s if self.wall_s > 0 else math.nan

    @property
    def bag_s_per_wall_s(self) -> float:
        return self.bag_s / self.wall_s if self.wall_s > 0 else math.nan

    @property
    def latency_median_p95_ms(self) -> tuple[float, float]:
        return median_p95(self.latency_ms)

    @property
    def model_median_p95_ms(self) -> tuple[float, float]:
        return median_p95(self.model_ms)

    def format(self) -> str:
        lat, mod = self.latency_median_p95_ms, self.model_median_p95_ms
        drops = ", ".join(f"{k} {v}" for k, v in sorted(self.drops.items())) or "none"
        lines = [
            f"replay {'INTERRUPTED' if self.interrupted else 'done'}: {self.input} -> {self.output}",
            f"  frames {self.frames} | synced {self.synced} | keyframes {self.keyframes} | "
            f"predictions {self.predictions}",
            f"  drops: {drops}",
            f"  latency per prediction: median {lat[0]:.1f} ms, p95 {lat[1]:.1f} ms "
            f"(model {mod[0]:.1f} / {mod[1]:.1f} ms)",
            f"  throughput: {self.predictions_per_s:.2f} predictions/s, {self.bag_s_per_wall_s:.3f} bag-s per "
            f"wall-s ({self.bag_s:.1f} s of bag in {self.wall_s:.1f} s)",
            "  outputs: " + (", ".join(f"{k} {v}" for k, v in self.outputs.items()) or "none"),
        ]
        if self.input_skipped:
            lines.append("  input damage, skipped: " + ", ".join(f"{k} {v}" for k, v in self.input_skipped.items()))
            if {"truncated_chunk", "truncated_record"} & self.input_skipped.keys():
                file = self.input if self.input.endswith(".mcap") else "FILE"  # a bag directory: its .mcap
                lines.append(f"  INPUT was cut short: run riav-bag-repair {file} to make it readable by strict readers")
        if self.adaptation is not None:
            a = self.adaptation
            lines.append(f"  adaptation: {a['steps']} steps, {a['validations']} validations, {a['swaps']} swaps, "
                         f"{a['errors']} errors; photometric start {a['validation_start']:.4f}, "
                         f"now {a['validation_now']:.4f}")
        if self.evaluation is not None:
            ev = self.evaluation
            lines.append(f"  evaluation: {ev.scored} of {len(ev.frames)} predictions scored "
                         f"({ev.count('no_ground_truth')} without ground truth, "
                         f"{ev.count('few_valid_pixels')} with too few valid pixels)")
            lines.append("  overall: " + " | ".join(f"{k} {ev.overall[k]:.4f}" for k in METRIC_NAMES))
        for path in self.files:
            lines.append(f"  wrote {path}")
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------ progress

class Progress:
    """One status line on a stream: redrawn in place on a TTY (5 Hz), a plain line every 5 s otherwise."""

    def __init__(self, stream: TextIO | None, span_s: float) -> None:
        self.stream = stream
        self.span_s = span_s
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self.period = 0.2 if self.tty else 5.0
        self.started = time.monotonic()
        self._last = -math.inf
        self._width = 0

    def update(self, bag_s: float, frames: int, predictions: int, force: bool = False) -> None:
        if self.stream is None:
            return
        now = time.monotonic()
        if not force and now - self._last < self.period:
            return
        self._last = now
        wall = now - self.started
        rate = bag_s / wall if wall > 0 else 0.0
        left = max(self.span_s - bag_s, 0.0)
        eta = f"{left / rate:.0f} s" if rate > 0 else "?"
        pct = 100.0 * bag_s / self.span_s if self.span_s > 0 else 100.0
        text = (f"replay {pct:5.1f}% | bag {bag_s:.1f}/{self.span_s:.1f} s | frames {frames} | "
                f"predictions {predictions} ({predictions / wall if wall > 0 else 0:.2f}/s) | "
                f"{rate:.2f} bag-s/s | ETA {eta}")
        if self.tty:
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None and self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()


# -------------------------------------------------------------------------------------------- replay

#: --extra-output names -> the ON_REQUEST_OUTPUTS keys each adds to the replay's outputs
EXTRA_OUTPUTS = {"compressedDepth": ("depth/compressedDepth",), "image_rect": ("image_rect", "image_rect/camera_info")}


def _output_topics(namespace: str) -> dict[str, str]:
    prefix = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return {key: f"{prefix}/{OUTPUT_TOPICS[key]}" for key in OUTPUT_KEYS}


def _check_paths(reader: BagReaderBase, output: Path, evaluate: bool, overwrite: bool) -> None:
    """Refuse, before anything is written, an OUTPUT (or metrics file) that would lose what the run did not write."""
    bare = output.suffix == ".mcap"
    planned = bag_files(output, bare)
    if evaluate:
        paths = evaluation_paths(output)
        planned += [paths.metrics_json, paths.metrics_csv, paths.previews]
    try:
        refuse_overlap([reader.path, *reader.files], [output, *planned])
    except UnsafeOutputError as err:
        raise ReplayError(str(err)) from None
    check_bag_output(output, bare, overwrite)
    if evaluate:
        refuse_existing([paths.metrics_json, paths.metrics_csv], overwrite)
        check_output_dir(paths.previews, overwrite)


def _refuse_unreadable(reader: BagReaderBase) -> None:
    """A bag of which nothing could be read is an error, not an empty replay."""
    if not reader.topics and reader.problems:
        raise ReplayError(f"nothing in {reader.path} could be read: " + "; ".join(reader.problems[:3]))


def replay(input: str | Path, output: str | Path, *, topics: ReplayTopics = ReplayTopics(),
           params: NodeParams | None = None, model: Any | None = None, start: float | None = None,
           duration: float | None = None, max_frames: int | None = None, copy_inputs: bool = False,
           overwrite: bool = False, namespace: str = "", progress: TextIO | None = None,
           gt_tolerance_s: float = GT_TOLERANCE_S, on_output: Callable[[str, Any], None] | None = None,
           bag_limits: BagLimits | None = None, extra_outputs: Sequence[str] = (),
           stop: threading.Event | None = None) -> ReplaySummary:
    """Replay ``input`` into ``output``; see the module docstring. Returns the summary, also when interrupted.

    ``start``/``duration`` are seconds relative to the bag's first message; ``max_frames`` stops before the
    image after the N-th; ``model`` injects a built model (else ``params.checkpoint`` is loaded);
    ``on_output(key, msg)`` is called after each output message is written (tests, custom sinks);
    ``bag_limits`` bounds what reading INPUT may decompress and decode (riav_ros.bag.limits);
    ``extra_outputs`` names EXTRA_OUTPUTS to write beside the default outputs.
    KeyboardInterrupt, or ``stop`` (a StopRequest's event, riav_core.stop_signal) found set before a message,
    ends the replay early with ``summary.interrupted``; other errors propagate, after
    OUTPUT and the metrics have been finished.
    """
    input, output = Path(input), Path(output)
    params = params or NodeParams()
    unknown = sorted(set(extra_outputs) - set(EXTRA_OUTPUTS))
    if unknown:
        raise ReplayError(f"unknown extra output {clip_repr(unknown[0])}; one of {', '.join(EXTRA_OUTPUTS)}")
    reader = open_bag(input, limits=bag_limits)
    try:
        _check_paths(reader, output, topics.gt_depth is not None, overwrite)
        _refuse_unreadable(reader)
        topics, params, tf_poses = resolve_inputs(reader, topics, params)
        run = _Replay(reader, output, topics, params, model, namespace, copy_inputs, overwrite, progress,
                      gt_tolerance_s, on_output, tf_poses)
        run.pipeline.wanted_outputs |= {key for name in extra_outputs for key in EXTRA_OUTPUTS[name]}
        return run.run(start, duration, max_frames, stop)
    finally:
        reader.close()


def resolve_inputs(reader: BagReaderBase, topics: ReplayTopics,
                   params: NodeParams) -> tuple[ReplayTopics, NodeParams, TfPoses | None]:
    """The bag's input topics, the parameters with the pose type the bag holds, and the TF poses of
    ``--pose-frames`` (None with a pose topic); ReplayError when the topics or the frames do not resolve."""
    topics, tf_topics = resolve_topics(reader, topics)
    tf_poses = None
    if topics.pose_frames is not None:
        try:
            tf_poses = TfPoses(load_transform_tree(reader, tf_topics)[0], *topics.pose_frames, topics=tuple(tf_topics))
        except TransformLookupError as err:
            raise ReplayError(f"--pose-frames {' '.join(topics.pose_frames)}: {err.detail}") from None
        pose_type = "PoseStamped"
    else:
        pose_type = POSE_TYPES[reader.topics[topics.pose].type]
    if pose_type != params.pose_msg_type:
        params = params.with_changes({"pose_msg_type": pose_type}, allow_read_only=True)
    return topics, params, tf_poses


class _Replay:
    """One replay run: the read loop, the pipeline sink and the bookkeeping of the summary."""

    def __init__(self, reader: BagReaderBase, output: Path, topics: ReplayTopics, params: NodeParams, model: Any,
                 namespace: str, copy_inputs: bool, overwrite: bool, progress: TextIO | None,
                 gt_tolerance_s: float, on_output: Callable[[str, Any], None] | None,
                 tf_poses: TfPoses | None = None) -> None:
        self.reader, self.output, self.topics, self.params = reader, output, topics, params
        self.tf_poses = tf_poses
        self._tf_warned = 0
        self.copy_inputs, self.overwrite, self.progress_stream = copy_inputs, overwrite, progress
        self.on_output = on_output
        self.summary = ReplaySummary(str(reader.path), str(output))
        self.pipeline = DepthPipeline(params, self._sink, model=model, logger=log)
        self.pipeline.run_inline = True
        self.out_topics = _output_topics(namespace)
        self.out_qos = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                                  depth=params.output_queue_depth, durability=DurabilityPolicy.VOLATILE)
        self.gt_tolerance_s = gt_tolerance_s
        self.evaluator: DepthEvaluator | None = None
        self.writer: BagWriter | None = None
        self.log_time_ns = 0
        self.input_skipped: Counter[str] = Counter()  # what the reader skipped, over every pass of the run

    def _sink(self, key: str, msg: Any) -> None:
        topic = self.out_topics[key]
        if self.summary.outputs.get(key) is None:
            self.writer.add_topic(topic, type(msg), qos=self.out_qos)
        self.writer.write(topic, msg, self.log_time_ns)
        self.summary.outputs[key] = self.summary.outputs.get(key, 0) + 1
        if key == "depth" and self.evaluator is not None:
            self.evaluator.add_prediction(msg)
        if self.on_output is not None:
            self.on_output(key, msg)

    def _time_window(self, start: float | None, duration: float | None) -> tuple[int | None, int | None, float]:
        first_last = self.reader.time_range_ns
        if first_last is None:
            return None, None, 0.0
        t0, t1 = first_last
        lo = t0 + int(round(start * 1e9)) if start else None
        hi = (lo or t0) + int(round(duration * 1e9)) if duration is not None else None
        span = (min(t1, hi if hi is not None else t1) - max(t0, lo or t0)) / 1e9
        return lo, hi, max(span, 0.0)

    def run(self, start: float | None, duration: float | None, max_frames: int | None,
            stop: threading.Event | None = None) -> ReplaySummary:
        lo, hi, span = self._time_window(start, duration)
        t = self.topics
        if t.gt_depth is not None:
            middle = None if self.reader.time_range_ns is None else (
                (lo or self.reader.time_range_ns[0]) + int(span * 0.5e9))
            self.evaluator = DepthEvaluator(
                MetricsConfig(min_depth=self.pipeline.depth_range[0], max_depth=self.pipeline.depth_range[1]),
                tolerance_s=self.gt_tolerance_s, middle_stamp_ns=middle,
                preview_dir=evaluation_paths(self.output).previews, overwrite=self.overwrite)
        pose = t.pose if self.tf_poses is None else None
        wanted = [x for x in (t.image, t.camera_info, pose, t.gt_depth) if x is not None]
        # With --pose-frames the poses come from every /tf and /tf_static message of the bag (the tree was
        # loaded whole), so a copy of the inputs carries all of them: those before the window, those in it (in
        # log-time order with the rest) and those after it.
        copy_tf = list(self.tf_poses.topics) if self.copy_inputs and self.tf_poses is not None else []
        progress = Progress(self.progress_stream, span)
        summary, pipeline = self.summary, self.pipeline
        first_ns: int | None = None
        started = time.monotonic()
        failed: BagWriteError | None = None
        try:
            with BagWriter(self.output, overwrite=self.overwrite) as self.writer:
                if self.copy_inputs:
                    for name in wanted + copy_tf:
                        info = self.reader.topics[name]
                        self.writer.add_topic(name, info.type, qos=info.qos or None,
                                              schema=self.reader.schema_text(info.type),
                                              topic_type_hash=info.type_hash or None)
                    if copy_tf and lo is not None:
                        self._copy_all(self.reader.raw_messages(topics=copy_tf, end_ns=lo))
                stopped_at: int | None = None  # log time of the image max_frames stopped before
                copied_tf_at_end: Counter[tuple[str, int, bytes]] = Counter()  # TF copied at the loop's last stamp
                messages = self._counted(self.reader.raw_messages(topics=wanted + copy_tf, start_ns=lo, end_ns=hi))
                try:
                    for raw in messages:
                        if stop is not None and stop.is_set():
                            raise KeyboardInterrupt  # a signal whose own KeyboardInterrupt was lost
                        topic, log_time_ns = raw.topic, raw.log_time_ns
                        if topic == t.image and max_frames is not None and summary.frames >= max_frames:
                            stopped_at = log_time_ns
                            break
                        if self.copy_inputs:
                            self.writer.write(topic, raw.data, log_time_ns, raw.publish_time_ns)
                        if topic in copy_tf:  # the transform tree holds it already
                            if copied_tf_at_end and next(iter(copied_tf_at_end))[1] != log_time_ns:
                                copied_tf_at_end.clear()
                            copied_tf_at_end[(topic, log_time_ns, raw.data)] += 1
                            continue
                        message = self.reader.decode(raw)
                        if message is None:  # counted in reader.skipped
                            continue
                        first_ns = log_time_ns if first_ns is None else first_ns
                        self.log_time_ns = log_time_ns
                        self._dispatch(topic, message.msg)
                        if self.writer.error is not None:  # failed in the pipeline's sink, which counts it
                            raise self.writer.error
                        summary.bag_s = (log_time_ns - first_ns) / 1e9
                        progress.update(summary.bag_s, summary.frames, summary.predictions)
                    messages.close()
                    rest = stopped_at if stopped_at is not None else hi
                    if copy_tf and rest is not None:
                        self._copy_all(self.reader.raw_messages(topics=copy_tf, start_ns=rest), copied_tf_at_end)
                except KeyboardInterrupt:
                    summary.interrupted = True
                finally:
                    messages.close()
        except BagWriteError as err:  # raised again by close(), which ended OUTPUT after its last whole chunk
            failed = err
        finally:
            summary.wall_s = time.monotonic() - started
            progress.update(summary.bag_s, summary.frames, summary.predictions, force=True)
            progress.close()
            self._finish()
        if failed is not None:
            kept = self.writer.topic_counts.get(self.out_topics["depth"], 0)
            raise ReplayError(f"{failed}; replay stopped after {summary.predictions} predictions; OUTPUT closed "
                              f"holding the first {kept} of them ({failed.kept_messages} messages)")
        if first_ns is None and self.input_skipped and not summary.interrupted:
            damage = ", ".join(f"{k} {v}" for k, v in self.input_skipped.items())
            raise ReplayError(f"nothing in {self.reader.path} could be read (skipped: {damage}); "
                              f"{self.output} holds no predictions")
        return summary

    def _counted(self, messages: Iterator[RawMessage]) -> Iterator[RawMessage]:
        """``messages``, adding what the reader skipped in this pass to the summary's input damage."""
        try:
            yield from messages
        finally:
            messages.close()
            self.input_skipped.update(getattr(self.reader, "skipped", None) or {})

    def _copy_all(self, messages: Iterator[RawMessage], already: Counter[tuple[str, int, bytes]] | None = None) -> None:
        """Copy recorded messages to OUTPUT as they are, less those in ``already`` (copied by the read loop)."""
        already = Counter(already or {})
        for raw in self._counted(messages):
            key = (raw.topic, raw.log_time_ns, raw.data)
            if already[key] > 0:
                already[key] -= 1
                continue
            self.writer.write(raw.topic, raw.data, raw.log_time_ns, raw.publish_time_ns)

    def _dispatch(self, topic: str, msg: Any) -> None:
        """Hand one message to the pipeline (or the evaluator) and time the predictions it completes."""
        t, pipeline = self.topics, self.pipeline
        if topic == t.gt_depth:
            self.evaluator.add_ground_truth(msg)
            return
        if topic == t.camera_info:
            pipeline.on_camera_info(msg)
            return
        before = pipeline.stats.snapshot().predictions
        called = time.monotonic()
        if topic == t.image:
            self.summary.frames += 1
            if self.evaluator is not None:
                self.evaluator.add_image(msg)
            if self.tf_poses is None or self._pose_from_tf(msg):
                pipeline.on_image(msg, receipt_time=called)
        else:
            pipeline.on_pose(msg)
        pipeline.process_pending()  # a no-op with run_inline; kept so a slot job can never be left behind
        snap = pipeline.stats.snapshot()
        ran = snap.predictions - before
        if ran:
            self.writer.flush()  # the prediction is on disk, in a complete chunk, before the next input
            elapsed_ms = (time.monotonic() - called) * 1e3
            self.summary.latency_ms.extend([elapsed_ms / ran] * ran)
            self.summary.model_ms.append(float(snap.last_prediction.get("model_ms", math.nan)))
        self.summary.predictions = snap.predictions

    def _pose_from_tf(self, image: Any) -> bool:
        """--pose-frames: give the pipeline the camera pose at the image stamp; False (a counted drop) if TF cannot."""
        try:
            pose = self.tf_poses.pose_at(image, self.pipeline.params.max_pose_gap)
        except TransformLookupError as err:
            self.pipeline.stats.drop(err.reason)
            if self._tf_warned < 5:
                self._tf_warned += 1
                log.warning("no camera pose from TF, image dropped (%s): %s", err.reason, err.detail)
            return False
        self.pipeline.on_pose(pose)
        return True

    def _finish(self) -> None:
        """Fill the summary from the pipeline and the reader; write the metrics files (also after an error)."""
        self.pipeline.close_adaptation()  # saves the adopted weights (adapt_checkpoint)
        snap = self.pipeline.stats.snapshot()
        s = self.summary
        s.adaptation = self.pipeline.adaptation_status()
        s.synced, s.predictions, s.drops = snap.synced_frames, snap.predictions, dict(snap.drops)
        s.keyframes = sum(n for name, n in snap.decisions.items() if KeyframeDecision[name].stored)
        s.input_skipped = dict(self.input_skipped)
        if self.writer is not None and self.writer.closed:
            s.files.append(self.output)
        if self.evaluator is not None:
            s.evaluation = self.evaluator.finish()
            s.files.extend(write_results(s.evaluation, self.output, overwrite=self.overwrite))
            s.files.extend(s.evaluation.previews)


# ----------------------------------------------------------------------------------------------- CLI

def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="riav-replay", description="Replay a bag through the RIAV depth pipeline "
                                 "offline (no DDS, nothing dropped) and record depth/points into a new bag.")
    ap.add_argument("input", help="input bag: directory or .mcap file")
    ap.add_argument("-o", "--output", required=True, help="output bag: a '.mcap' path (bare file) or a directory")
    add_topic_arguments(ap, gt_depth_use="score the predictions")
    ap.add_argument("--params-file", help="node parameters YAML (e.g. config/riav_node.yaml)")
    ap.add_argument("-p", dest="overrides", action="append", default=[], metavar="NAME:=VALUE",
                    help="node parameter (after --params-file; repeatable)")
    ap.add_argument("--start", type=float, default=None, help="skip the first START seconds of the bag")
    ap.add_argument("--duration", type=float, default=None, help="replay only DURATION seconds")
    ap.add_argument("--max-frames", type=int, default=None, help="stop after this many images")
    ap.add_argument("--copy-inputs", action="store_true", help="also copy the input topics into OUTPUT")
    ap.add_argument("--namespace", default="", help="namespace of the output topics (default: none, /depth/image ...)")
    ap.add_argument("--extra-output", action="append", default=[], choices=sorted(EXTRA_OUTPUTS),
                    help="also write depth/image/compressedDepth (compressedDepth) or rgb/image_rect + "
                         "rgb/camera_info (image_rect); repeatable")
    ap.add_argument("--gt-tolerance", type=float, default=GT_TOLERANCE_S,
                    help="largest stamp difference between a prediction and its ground truth, s (default %(default)s)")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace OUTPUT and its metrics if they exist (only the files this run writes)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (default: torch's choice; 1 is faster on an oversubscribed machine)")
    ap.add_argument("--max-decompressed-mib", type=int, default=BagLimits().max_decompressed_bytes // MIB,
                    help="largest INPUT chunk or compressed message to decompress, in MiB; bigger ones are "
                         "skipped and counted (default %(default)s)")
    ap.add_argument("--adapt", action="store_true",
                    help="online adaptation (-p adapt:=true): learner steps between keyframes, deterministic")
    ap.add_argument("--adapt-steps-per-keyframe", type=int, default=None, metavar="N",
                    help="with --adapt: learner steps after each keyframe prediction (-p adapt_steps_per_keyframe)")
    ap.add_argument("--seed", type=int, default=None, help="with --adapt: the learner's seed (-p adapt_seed)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    args = ap.parse_args(argv)
    if not args.adapt and (args.adapt_steps_per_keyframe is not None or args.seed is not None):
        ap.error("--adapt-steps-per-keyframe and --seed need --adapt")
    if (args.start is not None and args.start < 0) or (args.duration is not None and args.duration <= 0):
        ap.error("--start must be >= 0 and --duration > 0")
    if args.max_frames is not None and args.max_frames < 1:
        ap.error("--max-frames must be >= 1")
    if args.threads is not None and args.threads < 1:
        ap.error("--threads must be >= 1")
    if args.max_decompressed_mib < 1:
        ap.error("--max-decompressed-mib must be >= 1")
    return args


def _adapt_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """--adapt, --adapt-steps-per-keyframe and --seed as the node parameters they stand for."""
    if not args.adapt:
        return {}
    named = {"adapt_steps_per_keyframe": args.adapt_steps_per_keyframe, "adapt_seed": args.seed}
    return {"adapt": True, **{name: value for name, value in named.items() if value is not None}}


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry point; see the module docstring for options and exit status."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = _parse_args(argv)
    try:
        params = make_params(args.params_file, {**parse_overrides(args.overrides), **_adapt_overrides(args)})
    except (ParamError, OSError, yaml.YAMLError) as err:
        print(f"riav-replay: parameter error: {err}", file=sys.stderr)
        return 2
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    stop = StopRequest()  # SIGINT and SIGTERM end a replay the same way: OUTPUT and the metrics still finished
    restore_handlers = stop.install()
    try:
        summary = replay(args.input, args.output, params=params, start=args.start, duration=args.duration,
                         topics=topics_from_args(args),
                         max_frames=args.max_frames, copy_inputs=args.copy_inputs, overwrite=args.overwrite,
                         namespace=args.namespace, gt_tolerance_s=args.gt_tolerance,
                         progress=None if args.quiet else sys.stderr,
                         bag_limits=BagLimits(max_decompressed_bytes=args.max_decompressed_mib * MIB),
                         extra_outputs=args.extra_output, stop=stop.event)
    except KeyboardInterrupt:  # before the read loop (model loading): nothing written yet
        print("riav-replay: interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    except (ReplayError, BagError, ParamError, CheckpointError, OSError) as err:
        print(f"riav-replay: {err}", file=sys.stderr)
        return 1
    finally:
        restore_handlers()
    print(summary.format())
    return INTERRUPTED_EXIT_CODE if summary.interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
