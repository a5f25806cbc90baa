"""Fault injection on the live path: the inference worker and the executor survive every failure, and the
console-script node exits 0 on SIGINT/SIGTERM from any state.

The pipeline tests log through a real rclpy logger (what the node hands the pipeline): rclpy refuses a
second severity from one call site, so a drop logged at WARN and then at ERROR through a shared site
raised inside the worker or the executor.
"""
from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy.logging

from riav_ros.params import NodeParams
from riav_ros.pipeline import DepthPipeline

REPO = Path(__file__).resolve().parents[1]
CONSOLE_SCRIPT = Path(sys.executable).parent / "riav-depth-node"
_logger_names = (f"riav_faults_{n}" for n in itertools.count())  # a fresh rclpy logger (call-site table) per test


class RaisesOnce:
    """The real tiny model, except that its first call raises (a CUDA OOM or a model bug on odd input)."""

    def __init__(self, model) -> None:
        self.model = model
        self.calls = 0
        self.variant, self.has_confidence, self.config = model.variant, model.has_confidence, model.config

    def __call__(self, *args, **kwargs):
        self.calls += 1
        if self.calls == 1:
            raise RuntimeError("injected failure in the first prediction")
        return self.model(*args, **kwargs)


def _pipeline(tiny_checkpoint, model, outputs: list) -> DepthPipeline:
    params = NodeParams.from_dict(dict(checkpoint=str(tiny_checkpoint), inference_width=96, inference_height=64,
                                       gru_iters=2, n_measurement_frames=1))
    return DepthPipeline(params, lambda key, msg: outputs.append((key, msg)), model=model,
                         logger=rclpy.logging.get_logger(next(_logger_names)))


def _wait(predicate, timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.02)
    return bool(predicate())


def test_worker_survives_a_model_error_after_a_warning_and_predicts_the_next_keyframe(
        tiny_checkpoint, tiny_model, synthetic_stream, single_torch_thread, capfd):
    outputs: list = []
    model = RaisesOnce(tiny_model)
    pipeline = _pipeline(tiny_checkpoint, model, outputs)
    stream = synthetic_stream()
    pipeline.start_worker()
    try:
        pipeline.on_pose(stream.pose(0))
        pipeline.on_image(stream.image(0))  # no camera_info yet: a WARN drop before the ERROR one
        for i in range(3):  # frame 0 starts the buffer, 1 and 2 are keyframes: predicted one after the other
            pipeline.on_camera_info(stream.camera_info(i))
            pipeline.on_pose(stream.pose(i))
            pipeline.on_image(stream.image(i))
            assert _wait(lambda: model.calls >= i), f"frame {i} never ran"  # taken from the slot: no drop
        assert _wait(lambda: pipeline.stats.snapshot().predictions == 1)
    finally:
        pipeline.stop_worker()
    snap = pipeline.stats.snapshot()
    assert snap.drops == {"no_camera_info": 1, "model_error": 1} and snap.predictions == 1
    assert [msg.header.stamp for key, msg in outputs if key == "depth"] == [stream.image(2).header.stamp]
    err = capfd.readouterr().err
    assert "no_camera_info" in err and "injected failure in the first prediction" in err


def test_executor_survives_a_warning_then_a_camera_info_with_too_few_coefficients(
        tiny_checkpoint, tiny_model, synthetic_stream, single_torch_thread, capfd):
    """A yuv422 image (WARN), then posed frames whose plumb_bob camera_info has 3 D coefficients."""
    outputs: list = []
    pipeline = _pipeline(tiny_checkpoint, tiny_model, outputs)
    stream = synthetic_stream()
    unknown = stream.image(0)
    unknown.encoding = "yuv422"
    pipeline.on_image(unknown)
    for i in range(3):
        pipeline.on_camera_info(stream.camera_info(i, d=(-0.2, 0.05, 0.001)))
        pipeline.on_pose(stream.pose(i))
        pipeline.on_image(stream.image(i))
        pipeline.process_pending()
    assert pipeline.stats.snapshot().drops == {"unknown_encoding": 1, "camera_info_invalid": 3,
                                               "no_camera_info": 3}
    for i in range(3, 5):  # a good camera_info again: the stream is predicted
        pipeline.on_camera_info(stream.camera_info(i, d=(-0.2, 0.05, 0.001, 0.0, 0.0)))
        pipeline.on_pose(stream.pose(i))
        pipeline.on_image(stream.image(i))
        pipeline.process_pending()
    assert pipeline.stats.snapshot().predictions == 1
    assert "plumb_bob" in capfd.readouterr().err
