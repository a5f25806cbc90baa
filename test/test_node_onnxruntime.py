"""riav-depth-node with backend onnxruntime over real DDS: export on first use, a gru_iters change exports and
uses the new iteration count. A module of its own so that no other node with the same name runs meanwhile
(test_node_dds.py's module-wide node would answer the same diagnostics name)."""
from __future__ import annotations

import itertools
import os

import numpy as np
import pytest
import rclpy
from rclpy.context import Context

from riav_ros.messages import conversions as cv
from conftest import unique_namespace
from test_node_dds import Tester, dds_node

pytest.importorskip("onnxruntime")
pytestmark = pytest.mark.ros
_stream_bases = itertools.count(5000.0, 100.0)
NAMESPACE = unique_namespace("riav_onnx")  # its own node: never the DDS module's shared one


@pytest.fixture
def tester():
    ctx = Context()
    rclpy.init(context=ctx)
    t = Tester(ctx, NAMESPACE)
    try:
        yield t
    finally:
        t.close()
        rclpy.try_shutdown(context=ctx)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_onnxruntime_backend_exports_on_first_use_and_follows_gru_iters(tiny_checkpoint, tester, synthetic_stream,
                                                                         tmp_path):
    stream = synthetic_stream(t0=next(_stream_bases))
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path)}
    proc = dds_node(tiny_checkpoint, "-p", "backend:=onnxruntime", "-p", "onnx_providers:=CPUExecutionProvider",
                    namespace=NAMESPACE, env=env)
    cache = tmp_path / "riav_ros" / "onnx"
    try:
        tester.wait_connected(proc)
        assert tester.value("inference", "backend") == "onnxruntime"
        i = tester.start_sequence(stream)
        assert [p.name.split("-")[2:5] for p in cache.glob("*.onnx")] == [["T2", "96x64", "N2"]]
        depth = cv.image_to_numpy(tester.received["depth"][-1])
        assert np.isfinite(depth).any() and (depth[np.isfinite(depth)] > 0).all()
        (result,) = tester.set_parameters(gru_iters=3)
        assert result.successful, result.reason
        # The T=3 graph exports off the inference path: meanwhile the ready T=2 graph keeps predicting and the
        # diagnostics say the new setting is pending; once exported, predictions run T=3.
        ran = []
        for frame in range(i, i + 200):
            depth = tester.send_and_wait_for_depth(stream, frame, timeout=120.0)
            stamp = f"{depth.header.stamp.sec}.{depth.header.stamp.nanosec:09d}"
            assert tester.spin_until(lambda: tester.value("inference", "last prediction stamp") == stamp, 10.0)
            ran.append((tester.value("inference", "last prediction gru_iters"),
                        tester.value("inference", "last prediction onnx_pending", "")))
            if ran[-1][0] == "3":
                break
        assert ran[-1] == ("3", ""), ran
        assert all(iters == "2" and pending.startswith("gru_iters 3, 1 measurement frames (exporting")
                   for iters, pending in ran[:-1]), ran
        assert sorted(p.name.split("-")[2] for p in cache.glob("*.onnx")) == ["T2", "T3"]
    finally:
        assert proc.stop(timeout=60.0) == 0, proc.output
