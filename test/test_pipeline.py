"""DepthPipeline offline (no DDS): sync -> keyframes -> the real (tiny, random-weight) model -> output messages."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticStatus

from riav_ros.messages import conversions as cv
from riav_ros.node.diagnostics import DiagnosticsBuilder, values_of
from riav_ros.pipeline.params import NodeParams, ParamError
from riav_ros.pipeline.depth_pipeline import DepthPipeline, load_model_for


class RecordingModel:
    """The real model, with every call's keyword arguments recorded; optionally failing on chosen calls."""

    def __init__(self, model, fail_on_calls: tuple[int, ...] = ()) -> None:
        self.model = model
        self.calls: list[dict] = []
        self.fail_on_calls = fail_on_calls
        self.variant, self.has_confidence, self.config = model.variant, model.has_confidence, model.config

    def __call__(self, images, intrinsics, cam_to_world, **kwargs):
        self.calls.append(dict(kwargs, n_views=images.shape[1], size=tuple(images.shape[-2:])))
        if len(self.calls) in self.fail_on_calls:
            raise RuntimeError("injected model failure")
        return self.model(images, intrinsics, cam_to_world, **kwargs)


def _params(tiny_checkpoint, **overrides) -> NodeParams:
    base = dict(checkpoint=str(tiny_checkpoint), inference_width=96, inference_height=64, gru_iters=2,
                n_measurement_frames=1)
    return NodeParams.from_dict({**base, **overrides})


class Harness:
    def __init__(self, params: NodeParams, model, stream) -> None:
        self.outputs: list[tuple[str, object]] = []
        self.model = RecordingModel(model) if not isinstance(model, RecordingModel) else model
        self.pipeline = DepthPipeline(params, lambda key, msg: self.outputs.append((key, msg)), model=self.model)
        self.stream = stream

    def feed(self, indices, process: bool = True, **image_kwargs) -> None:
        p, s = self.pipeline, self.stream
        for i in indices:
            p.on_camera_info(s.camera_info(i))
            p.on_pose(s.pose(i))
            p.on_image(s.image(i, **image_kwargs))
            if process:
                p.process_pending()

    def of(self, key: str) -> list:
        return [msg for k, msg in self.outputs if k == key]


@pytest.fixture
def harness(tiny_checkpoint, tiny_model, synthetic_stream):
    def make(**overrides) -> Harness:
        return Harness(_params(tiny_checkpoint, **overrides), tiny_model, synthetic_stream())
    return make


def test_keyframes_are_predicted_with_outputs_stamped_like_the_reference(harness):
    h = harness()
    h.feed(range(3))
    snap = h.pipeline.stats.snapshot()
    assert snap.decisions == {"FIRST": 1, "KEYFRAME": 2}
    assert snap.predictions == 2 and snap.drops == {}
    assert [c["iters"] for c in h.model.calls] == [2, 2]
    assert all(c["n_views"] == 2 and c["size"] == (64, 96) for c in h.model.calls)
    assert h.model.calls[0]["depth_range"] == (0.25, 20.0)
    depth_msgs, infos, clouds = h.of("depth"), h.of("depth/camera_info"), h.of("points")
    assert len(depth_msgs) == len(infos) == len(clouds) == 2 and h.of("confidence") == []  # base: no confidence
    for i, (depth, info, cloud) in enumerate(zip(depth_msgs, infos, clouds), start=1):
        image = h.stream.image(i)
        for msg in (depth, info, cloud):
            assert msg.header.stamp == image.header.stamp and msg.header.frame_id == "cam_optical"
        assert (depth.encoding, depth.width, depth.height, depth.step) == ("32FC1", 96, 64, 96 * 4)
        values = cv.image_to_numpy(depth)
        finite = values[np.isfinite(values)]
        assert finite.size > 0 and finite.min() > 0.0  # random weights: values need not respect the range
        assert (info.width, info.height) == (96, 64)
        # 160x128 -> 96x64: fx = 120 * 0.6, cx = (79.5 + 0.5) * 0.6 - 0.5; fy = 120 * 0.5, cy = (63.5 + 0.5) * 0.5 - 0.5
        np.testing.assert_allclose(info.k.reshape(3, 3), [[72.0, 0.0, 47.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]])
        assert (cloud.height, cloud.width) == (64, 96)
        pts = cv.pointcloud_to_numpy(cloud)
        keep = np.isfinite(values) & (values <= 10.0)
        np.testing.assert_allclose(pts["z"][keep], values[keep])
        assert np.isnan(pts["z"][~keep]).all()


def test_predictions_are_deterministic_for_replay(harness):
    runs = []
    for _ in range(2):
        h = harness()
        h.feed(range(2))
        runs.append([bytes(m.data) for m in h.of("depth")])
    assert runs[0] == runs[1] and len(runs[0]) == 1


def test_gru_iters_and_depth_range_changes_apply_to_the_next_prediction(harness):
    h = harness()
    h.feed(range(2))
    h.pipeline.update_params(h.pipeline.params.with_changes({"gru_iters": 3, "max_depth": 8.0}))
    h.feed(range(2, 3))
    assert [c["iters"] for c in h.model.calls] == [2, 3]
    assert h.model.calls[0]["depth_range"] == (0.25, 20.0)  # min/max_depth 0: the checkpoint's trained range
    assert h.model.calls[-1]["depth_range"] == (0.25, 8.0)
    last = h.pipeline.stats.snapshot().last_prediction
    assert last["gru_iters"] == 3 and last["n_measurement_frames"] == 1
    stamp = h.stream.image(2).header.stamp
    assert last["stamp"] == f"{stamp.sec}.{stamp.nanosec:09d}"


def test_n_measurement_frames_grows_with_the_buffer(harness):
    h = harness(n_measurement_frames=2)
    h.feed(range(4))
    assert [c["n_views"] for c in h.model.calls] == [2, 3, 3]


def test_latest_wins_slot_runs_only_the_newest_keyframe_and_counts_drops(harness):
    h = harness()
    h.feed(range(5), process=False)
    assert h.pipeline.process_pending() == 1 and h.pipeline.process_pending() == 0
    snap = h.pipeline.stats.snapshot()
    assert snap.predictions == 1 and snap.drops == {"inference_busy": 3}
    assert [m.header.stamp for m in h.of("depth")] == [h.stream.image(4).header.stamp]


def test_outputs_without_subscribers_are_not_computed(harness):
    h = harness()
    h.pipeline.wanted_outputs = frozenset({"depth"})
    h.feed(range(2))
    assert [k for k, _ in h.outputs] == ["depth"]
    h.pipeline.wanted_outputs = frozenset({"depth/camera_info"})  # camera_info alone does not justify a run
    h.feed(range(2, 3))
    h.pipeline.wanted_outputs = frozenset()
    h.feed(range(3, 4))
    assert len(h.model.calls) == 1 and h.pipeline.stats.snapshot().skipped_no_subscribers == 2
    h.pipeline.wanted_outputs = frozenset({"points"})
    h.pipeline.update_params(h.pipeline.params.with_changes({"publish_points": False}))
    h.feed(range(4, 5))
    assert len(h.model.calls) == 1


def test_camera_resolution_output_and_strided_points(harness):
    h = harness(output_resolution="camera", points_stride=4)
    h.feed(range(2))
    (depth,), (info,), (cloud,) = h.of("depth"), h.of("depth/camera_info"), h.of("points")
    assert (depth.width, depth.height) == (160, 128) and (info.width, info.height) == (160, 128)
    np.testing.assert_allclose(info.k.reshape(3, 3), h.stream.K)
    assert (cloud.height, cloud.width) == (32, 40)
    pts = cv.pointcloud_to_numpy(cloud)
    colours = cv.unpack_rgb(pts["rgb"])
    np.testing.assert_array_equal(colours, cv.image_to_rgb8(h.stream.image(1))[::4, ::4])


def test_model_error_on_one_frame_is_counted_and_the_stream_continues(tiny_checkpoint, tiny_model, synthetic_stream):
    h = Harness(_params(tiny_checkpoint), RecordingModel(tiny_model, fail_on_calls=(1,)), synthetic_stream())
    h.feed(range(3))
    snap = h.pipeline.stats.snapshot()
    assert snap.drops == {"model_error": 1} and snap.predictions == 1
    assert [m.header.stamp for m in h.of("depth")] == [h.stream.image(2).header.stamp]


def test_bad_inputs_are_counted_and_good_frames_still_predicted(harness):
    h = harness()
    p, s = h.pipeline, h.stream
    p.on_pose(s.pose(0))
    p.on_image(s.image(0))  # no camera_info yet
    bad = s.image(0)
    bad.step += 1  # step/size mismatch
    p.on_image(bad)
    unknown = s.image(0)
    unknown.encoding = "yuv422"
    p.on_image(unknown)
    p.on_camera_info(s.camera_info(0, width=200))  # intrinsics for another image size
    p.on_image(s.image(0))
    nan_pose = s.pose(0.5)
    nan_pose.pose.position.x = math.nan
    p.on_pose(nan_pose)
    non_rigid = s.pose(0.5)
    non_rigid.pose.orientation.w = 3.0
    p.on_pose(non_rigid)
    broken_info = s.camera_info(0)
    broken_info.k[0] = 0.0
    p.on_camera_info(broken_info)
    assert p.stats.snapshot().drops == {
        "no_camera_info": 1, "bad_size": 1, "unknown_encoding": 1, "intrinsics_mismatch": 1,
        "pose_not_finite": 1, "pose_not_rigid": 1, "camera_info_invalid": 1}
    h.feed(range(1, 3))
    assert p.stats.snapshot().predictions == 1  # frame 1 is FIRST after the dropped frame 0


def test_time_jump_resets_buffers_and_predictions_resume(harness, synthetic_stream):
    h = harness()
    h.pipeline.wanted_outputs = frozenset()  # only the decisions matter here: skip the model
    h.feed(range(3))
    h.stream = synthetic_stream(t0=10.0)  # bag restart: stamps go back from ~1000 s to 10 s
    h.feed(range(3))
    snap = h.pipeline.stats.snapshot()
    assert snap.resets == 1 and snap.skipped_no_subscribers == 4  # 4 prediction jobs, 2 before and 2 after
    assert snap.decisions == {"FIRST": 2, "KEYFRAME": 4}


def test_pose_silence_restarts_the_keyframe_buffer(harness):
    h = harness(max_pose_gap=5.0)
    h.pipeline.wanted_outputs = frozenset()
    h.feed(range(2))
    h.feed(range(20, 22))  # 1.8 s later: over tracking_lost_timeout (1 s), under max_time_jump
    assert h.pipeline.stats.snapshot().decisions == {"FIRST": 1, "KEYFRAME": 2, "RESTARTED": 1}


def test_keyframe_threshold_change_applies_immediately(harness):
    h = harness()
    h.pipeline.wanted_outputs = frozenset()
    h.feed(range(2))
    h.pipeline.update_params(h.pipeline.params.with_changes({"keyframe_pose_distance": 1.0}))
    h.feed(range(2, 4))
    assert h.pipeline.stats.snapshot().decisions == {"FIRST": 1, "KEYFRAME": 1, "SKIPPED": 2}
    assert len(h.pipeline.keyframes) == 1  # the rebuilt buffer re-applied the new threshold to its history


def test_distortion_is_removed_or_refused(harness, synthetic_stream):
    h = harness()
    s = h.stream
    for i in range(2):
        h.pipeline.on_camera_info(s.camera_info(i, d=(-0.2, 0.05, 0.001, 0.0, 0.0)))
        h.pipeline.on_pose(s.pose(i))
        h.pipeline.on_image(s.image(i))
        h.pipeline.process_pending()
    assert h.pipeline.stats.snapshot().predictions == 1
    h2 = harness()
    for i in range(3):
        h2.pipeline.on_camera_info(s.camera_info(i, d=(0.3, 0.1), model="kannala_brandt_unknown"))
        h2.pipeline.on_pose(s.pose(i))
        h2.pipeline.on_image(s.image(i))
    snap = h2.pipeline.stats.snapshot()
    assert snap.drops == {"unsupported_distortion": 3} and snap.predictions == 0


def test_bgr_and_mono_cameras_work(harness):
    for encoding in ("bgr8", "mono8"):
        h = harness()
        h.feed(range(2), encoding=encoding)
        assert h.pipeline.stats.snapshot().predictions == 1, encoding


def test_worker_thread_predicts_off_the_calling_thread(harness):
    h = harness()
    h.pipeline.start_worker()
    try:
        h.feed(range(3), process=False)
        deadline = time.monotonic() + 120
        while h.pipeline.stats.snapshot().predictions + h.pipeline.stats.snapshot().drops.get(
                "inference_busy", 0) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        h.pipeline.stop_worker()
    snap = h.pipeline.stats.snapshot()
    assert snap.predictions >= 1 and snap.predictions + snap.drops.get("inference_busy", 0) == 2
    assert math.isfinite(snap.end_to_end_ms[0]) and snap.end_to_end_ms[0] >= snap.model_ms[0]


def test_load_model_for_reads_the_checkpoint_parameter(tiny_checkpoint):
    model = load_model_for(_params(tiny_checkpoint))
    assert model.variant == "base" and not model.has_confidence


def test_diagnostics_report_counts_latency_drops_and_stale_inputs(harness):
    h = harness()
    h.feed(range(3))
    bad = h.stream.image(3)
    bad.encoding = "yuv422"
    h.pipeline.on_image(bad)
    builder = DiagnosticsBuilder("/riav_depth_node")
    array = builder.build(h.pipeline.stats.snapshot(), stamp=cv.seconds_to_stamp(5.0),
                          model_info=h.pipeline.model_info, stale_timeout=60.0, uptime_s=1.0)
    inputs, inference, _outputs = array.status
    assert inputs.name == "/riav_depth_node: inputs" and inputs.level == DiagnosticStatus.OK
    values = values_of(inference)
    assert inference.level == DiagnosticStatus.WARN and "unknown_encoding=1" in inference.message
    assert values["predictions"] == "2" and values["keyframes"] == "3" and values["drops unknown_encoding"] == "1"
    assert values["model_variant"] == "base" and values["device"] == "cpu" and values["last prediction gru_iters"] == "2"
    assert float(values["end-to-end latency median (ms)"]) >= float(values["model latency median (ms)"]) > 0
    assert values_of(inputs)["image received"] == "4"
    again = builder.build(h.pipeline.stats.snapshot(), stamp=cv.seconds_to_stamp(6.0),
                          model_info=h.pipeline.model_info, stale_timeout=0.0001, uptime_s=2.0)
    assert again.status[1].level == DiagnosticStatus.OK  # no new drops since the previous report
    assert again.status[0].level == DiagnosticStatus.WARN and "stale input" in again.status[0].message


def test_full_variant_publishes_confidence_like_depth(tiny_checkpoint, synthetic_stream):
    import riav_core

    h = Harness(_params(tiny_checkpoint), riav_core.build_model("full"), synthetic_stream())
    h.feed(range(2))
    (depth,), (confidence,) = h.of("depth"), h.of("confidence")
    assert confidence.header == depth.header and confidence.encoding == "32FC1"
    assert (confidence.width, confidence.height) == (96, 64)
    values = cv.image_to_numpy(confidence)
    assert np.isfinite(values).all() and values.min() >= 0.0 and values.max() <= 1.0
    h.pipeline.update_params(h.pipeline.params.with_changes({"publish_confidence": False}))
    h.feed(range(2, 3))
    assert len(h.of("confidence")) == 1 and len(h.of("depth")) == 2


def test_undistorter_is_identity_without_distortion_and_remaps_with_it(synthetic_stream):
    from riav_ros.pipeline.depth_pipeline import Undistorter

    s = synthetic_stream()
    rgb = cv.image_to_rgb8(s.image(0))
    undistort = Undistorter()
    assert undistort(rgb, cv.camera_info_to_camera(s.camera_info())) is rgb
    for model, d in (("plumb_bob", (-0.3, 0.1, 0.0, 0.0, 0.0)), ("equidistant", (0.1, 0.01, 0.0, 0.0))):
        out = undistort(rgb, cv.camera_info_to_camera(s.camera_info(d=d, model=model)))
        assert out.shape == rgb.shape and not np.array_equal(out, rgb), model
        np.testing.assert_array_equal(out[64, 80], rgb[64, 80])  # the principal point does not move


def test_depth_range_follows_the_checkpoint_unless_set_and_crossed_ranges_are_refused(tiny_checkpoint,
                                                                                       synthetic_stream):
    import riav_core

    model = riav_core.build_model("base", min_depth=0.5, max_depth=8.0)  # a checkpoint trained on its own range
    h = Harness(_params(tiny_checkpoint), model, synthetic_stream())
    assert h.pipeline.depth_range == (0.5, 8.0)
    h.feed(range(2))
    assert h.model.calls[-1]["depth_range"] == (0.5, 8.0)
    h.pipeline.update_params(h.pipeline.params.with_changes({"max_depth": 6.0}))
    h.feed(range(2, 3))
    assert h.model.calls[-1]["depth_range"] == (0.5, 6.0)
    with pytest.raises(ParamError, match=r"min_depth \(9.0\) must be smaller than max_depth \(6.0\)"):
        h.pipeline.update_params(h.pipeline.params.with_changes({"min_depth": 9.0}))
    with pytest.raises(ParamError, match="0 takes the checkpoint's 0.5-8.0 m"):
        h.pipeline.update_params(h.pipeline.params.with_changes({"max_depth": 0.0, "min_depth": 9.0}))
    assert h.pipeline.depth_range == (0.5, 6.0)  # a refused change leaves the running range alone


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_a_cuda_device_torch_cannot_use_is_refused_not_replaced_by_the_cpu(tiny_checkpoint, tiny_model):
    for backend in ("torch", "onnxruntime"):
        with pytest.raises(ParamError, match="device='cuda', but"):
            DepthPipeline(_params(tiny_checkpoint, device="cuda", backend=backend), lambda key, msg: None,
                          model=tiny_model)


def test_auto_depth_range_follows_the_previous_prediction_and_resets_on_a_time_jump(harness, synthetic_stream):
    h = harness(depth_range_mode="auto")
    h.feed(range(3))
    first, second = (c["depth_range"] for c in h.model.calls)
    assert first == (0.25, 20.0)                        # no previous prediction yet: the checkpoint's range
    previous = cv.image_to_numpy(h.of("depth")[0])
    low, high = np.percentile(previous[np.isfinite(previous)], [2, 98])
    assert second != first and 0.25 <= second[0] <= max(low, 0.25) and min(high, 20.0) <= second[1] <= 20.0
    assert h.pipeline.stats.snapshot().last_prediction["planes_m"] == f"{second[0]:.2f}-{second[1]:.2f}"
    h.stream = synthetic_stream(t0=500.0)               # stamps jump backwards: buffers and the range reset
    h.feed(range(2))
    assert h.model.calls[-1]["depth_range"] == (0.25, 20.0)
