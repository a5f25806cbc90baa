"""The outputs downstream nodes expect: 16UC1 depth, compressedDepth, min_confidence, image_rect, output rate.

Encoders are checked against values written here and against the compressed_depth_image_transport layout
(a little-endian ConfigHeader {int32 format, float32 depthParam[2]} and then a PNG), decoded with OpenCV
directly as well as with the project's decoder. Pipeline checks run the real tiny random-weight models at
96x64 on the synthetic stream of conftest.py (160x128, fx = fy = 120, no distortion).
"""
from __future__ import annotations

import math
import struct

import cv2
import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticStatus
from std_msgs.msg import Header

import riav_core
from riav_ros.messages import conversions as cv
from riav_ros.node.diagnostics import DiagnosticsBuilder, values_of
from riav_ros.messages.image_codec import compressed_depth_to_metres, depth_to_compressed_depth
from riav_ros.pipeline.params import NodeParams, ParamError
from riav_ros.pipeline.depth_pipeline import DepthPipeline, mask_low_confidence
from riav_ros.tools.replay import replay
from riav_ros.tools.demo import DEMO_TOPICS, make_demo_bag
from riav_ros.bag import BagReader

pytestmark = pytest.mark.usefixtures("single_torch_thread")

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# 160x128 -> 96x64: fx 120 * 0.6, fy 120 * 0.5, cx (79.5 + 0.5) * 0.6 - 0.5, cy (63.5 + 0.5) * 0.5 - 0.5
K_SMALL = [[72.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]]


def _params(tiny_checkpoint, **overrides) -> NodeParams:
    base = dict(checkpoint=str(tiny_checkpoint), inference_width=96, inference_height=64, gru_iters=2,
                n_measurement_frames=1)
    return NodeParams.from_dict({**base, **overrides})


class Run:
    """A pipeline over the synthetic stream, recording (key, msg) in order; ``clock`` drives its stats."""

    def __init__(self, params: NodeParams, model, stream, wanted: set[str] | None = None) -> None:
        self.now = 0.0
        self.outputs: list[tuple[str, object]] = []
        self.pipeline = DepthPipeline(params, lambda key, msg: self.outputs.append((key, msg)), model=model,
                                      clock=lambda: self.now)
        if wanted is not None:
            self.pipeline.wanted_outputs = frozenset(wanted)
        self.stream = stream

    def feed(self, indices, at: list[float] | None = None) -> None:
        for n, i in enumerate(indices):
            if at is not None:
                self.now = at[n]
            self.pipeline.on_camera_info(self.stream.camera_info(i))
            self.pipeline.on_pose(self.stream.pose(i))
            self.pipeline.on_image(self.stream.image(i))
            self.pipeline.process_pending()

    def of(self, key: str) -> list:
        return [msg for k, msg in self.outputs if k == key]


def _u16(msg) -> np.ndarray:
    return np.frombuffer(bytes(msg.data), dtype="<u2").reshape(msg.height, msg.width)


# ------------------------------------------------------------------------------------------ encoders

def test_16uc1_depth_is_rounded_millimetres_with_0_for_invalid_and_beyond_65_535_m():
    metres = np.array([[0.0006, 1.2344, 1.2346, 2.0],
                       [math.nan, -1.0, 0.0, math.inf],
                       [65.535, 65.5356, 70.0, 0.0004]], dtype=np.float32)
    msg = cv.depth_to_image(metres, Header(frame_id="cam"), "16UC1")
    assert (msg.encoding, msg.width, msg.height, msg.step, msg.is_bigendian) == ("16UC1", 4, 3, 8, 0)
    assert msg.header.frame_id == "cam"
    np.testing.assert_array_equal(_u16(msg), [[1, 1234, 1235, 2000], [0, 0, 0, 0], [65535, 0, 0, 0]])
    assert cv.depth_to_image(metres, Header(), "32FC1").encoding == "32FC1"
    with pytest.raises(cv.ImageError, match="not one of 32FC1, 16UC1"):
        cv.depth_to_image(metres, Header(), "16SC1")


def test_compressed_depth_16uc1_has_the_documented_header_and_decodes_back():
    metres = np.array([[0.5, 1.0, math.nan], [2.3456, 70.0, 10.0]], dtype=np.float32)
    msg = depth_to_compressed_depth(metres, Header(frame_id="cam"), "16UC1", depth_max=10.0)
    data = bytes(msg.data)
    assert msg.format == "16UC1; compressedDepth png" and msg.header.frame_id == "cam"
    assert data[:12] == struct.pack("<iff", 0, 0.0, 0.0) and data[12:20] == PNG_SIGNATURE
    png = cv2.imdecode(np.frombuffer(data[12:], np.uint8), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    np.testing.assert_array_equal(png, [[500, 1000, 0], [2346, 0, 10000]])
    decoded = compressed_depth_to_metres(msg)
    np.testing.assert_allclose(decoded, [[0.5, 1.0, np.nan], [2.346, np.nan, 10.0]], atol=1e-6)


def test_compressed_depth_32fc1_is_quantised_inverse_depth_within_one_step():
    depth_max, q = 10.0, 100.0
    quant_a = q * (q + 1.0)  # 10100
    quant_b = 1.0 - quant_a / depth_max  # -1009
    metres = np.array([[0.2, 0.5, 1.0, 2.5], [5.0, 9.99, 10.0, math.nan], [0.1, 12.0, 0.0, -3.0]], np.float32)
    msg = depth_to_compressed_depth(metres, Header(), "32FC1", depth_max=depth_max)
    data = bytes(msg.data)
    assert msg.format == "32FC1; compressedDepth png"
    assert data[:12] == struct.pack("<iff", 0, 10100.0, -1009.0) and data[12:20] == PNG_SIGNATURE
    png = cv2.imdecode(np.frombuffer(data[12:], np.uint8), cv2.IMREAD_UNCHANGED)
    # 10100 / d - 1009 rounded: 0.2 m -> 49491, 0.5 -> 19191, 1 -> 9091, 2.5 -> 3031, 5 -> 1011, 9.99 -> 2,
    # 10 -> 1; NaN, nearer than 10100 / 66544 = 0.152 m, beyond depth_max, 0 and negative -> 0 (invalid)
    np.testing.assert_array_equal(png, [[49491, 19191, 9091, 3031], [1011, 2, 1, 0], [0, 0, 0, 0]])
    decoded = compressed_depth_to_metres(msg)
    valid = np.isfinite(metres[:2]) & (metres[:2] > 0)
    assert np.array_equal(np.isfinite(decoded), np.vstack([valid, np.zeros((1, 4), bool)]))
    step = metres[:2][valid].astype(np.float64) ** 2 / quant_a  # depth per quantisation step
    assert (np.abs(decoded[:2][valid] - metres[:2][valid]) <= 0.5 * step * 1.01 + 1e-6).all()


def test_compressed_depth_32fc1_without_depth_max_fits_every_valid_pixel():
    metres = np.array([[0.1, 2.0], [30.0, math.nan]], np.float32)
    msg = depth_to_compressed_depth(metres, Header(), "32FC1")
    # far = 30 m; 10100 / 0.1 + 1 - 10100 / 30 exceeds 16 bits, so A = 65534 / (1 / 0.1 - 1 / 30) = 6575.32
    quant_a = 65534.0 / (1 / 0.1 - 1 / 30.0)
    _, header_a, header_b = struct.unpack("<iff", bytes(msg.data)[:12])
    assert header_a == pytest.approx(quant_a, rel=1e-6) and header_b == pytest.approx(1 - quant_a / 30.0, rel=1e-6)
    png = cv2.imdecode(np.frombuffer(bytes(msg.data)[12:], np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(png, [[65535, 3069], [1, 0]])  # 2 m: 3287.66 + 1 - 219.18 = 3069.48
    decoded = compressed_depth_to_metres(msg)
    np.testing.assert_allclose(decoded[:, 0], [0.1, 30.0], rtol=1e-4)
    assert abs(decoded[0, 1] - 2.0) <= 0.5 * 2.0 ** 2 / quant_a * 1.01 and np.isnan(decoded[1, 1])


def test_mask_low_confidence_invalidates_pixels_below_the_threshold():
    depth = np.array([[1.0, 2.0, 3.0], [4.0, math.nan, 6.0]], np.float32)
    confidence = np.array([[0.2, 0.5, 0.49], [math.nan, 0.9, 1.0]], np.float32)
    np.testing.assert_array_equal(mask_low_confidence(depth, confidence, 0.5),
                                  [[np.nan, 2.0, np.nan], [np.nan, np.nan, 6.0]])


# ------------------------------------------------------------------------------------------ pipeline

def test_min_confidence_masks_depth_and_points_and_16uc1_writes_0(tiny_checkpoint, synthetic_stream):
    model = riav_core.build_model("full")
    plain = Run(_params(tiny_checkpoint), model, synthetic_stream())
    plain.feed(range(2))
    (depth,), (confidence,) = plain.of("depth"), plain.of("confidence")
    d0, c0 = cv.image_to_numpy(depth).astype(np.float64), cv.image_to_numpy(confidence)
    threshold = float(np.median(c0))
    keep = c0 >= np.float32(threshold)
    assert 0 < keep.sum() < keep.size

    masked = Run(_params(tiny_checkpoint, min_confidence=threshold, depth_encoding="16UC1"), model,
                 synthetic_stream())
    masked.feed(range(2))
    (depth_mm,), (cloud,) = masked.of("depth"), masked.of("points")
    assert depth_mm.encoding == "16UC1"
    np.testing.assert_array_equal(_u16(depth_mm), np.where(keep, np.rint(d0 * 1000.0), 0))
    z = cv.pointcloud_to_numpy(cloud)["z"].reshape(64, 96)
    z0 = cv.pointcloud_to_numpy(plain.of("points")[0])["z"].reshape(64, 96)
    assert np.isnan(z[~keep]).all()
    np.testing.assert_array_equal(z[keep], z0[keep])
    np.testing.assert_array_equal(cv.image_to_numpy(masked.of("confidence")[0]), c0)  # confidence unmasked


def test_min_confidence_is_refused_for_a_model_without_confidence(tiny_checkpoint, tiny_model, synthetic_stream):
    with pytest.raises(ParamError, match="min_confidence=0.3 needs a model with a confidence head"):
        DepthPipeline(_params(tiny_checkpoint, min_confidence=0.3), lambda key, msg: None, model=tiny_model)
    run = Run(_params(tiny_checkpoint), tiny_model, synthetic_stream())
    with pytest.raises(ParamError, match="base variant has none"):
        run.pipeline.update_params(run.pipeline.params.with_changes({"min_confidence": 0.3}))
    assert run.pipeline.params.min_confidence == 0.0
    with pytest.raises(ParamError, match="outside"):
        NodeParams().with_changes({"min_confidence": 1.5})


def test_image_rect_is_the_resized_undistorted_input_with_its_camera_info(tiny_checkpoint, tiny_model,
                                                                          synthetic_stream):
    wanted = {"depth", "depth/camera_info", "image_rect", "image_rect/camera_info"}
    run = Run(_params(tiny_checkpoint), tiny_model, synthetic_stream(), wanted)
    run.feed(range(2))
    (depth,), (rect,), (info,) = run.of("depth"), run.of("image_rect"), run.of("image_rect/camera_info")
    source = cv.image_to_rgb8(run.stream.image(1))
    assert (rect.encoding, rect.width, rect.height) == ("rgb8", 96, 64) and rect.header == depth.header
    np.testing.assert_array_equal(cv.image_to_numpy(rect), cv2.resize(source, (96, 64), interpolation=cv2.INTER_AREA))
    assert info.header == depth.header and (info.width, info.height) == (96, 64)
    np.testing.assert_allclose(info.k.reshape(3, 3), K_SMALL)
    np.testing.assert_allclose(run.of("depth/camera_info")[0].k, info.k)

    camera = Run(_params(tiny_checkpoint, output_resolution="camera"), tiny_model, synthetic_stream(), wanted)
    camera.feed(range(2))
    np.testing.assert_array_equal(cv.image_to_numpy(camera.of("image_rect")[0]), source)
    np.testing.assert_allclose(camera.of("image_rect/camera_info")[0].k.reshape(3, 3), camera.stream.K)
    only_rect = Run(_params(tiny_checkpoint), tiny_model, synthetic_stream(), {"image_rect"})
    only_rect.feed(range(2))  # image_rect goes out with a prediction; alone it does not make the model run
    assert only_rect.outputs == [] and only_rect.pipeline.stats.snapshot().skipped_no_subscribers == 1


def test_compressed_depth_from_the_pipeline_decodes_to_the_raw_depth(tiny_checkpoint, tiny_model,
                                                                     synthetic_stream):
    for encoding in ("32FC1", "16UC1"):
        run = Run(_params(tiny_checkpoint, depth_encoding=encoding), tiny_model, synthetic_stream(),
                  {"depth/compressedDepth"})
        run.feed(range(2))
        (compressed,) = run.of("depth/compressedDepth")
        assert [k for k, _ in run.outputs] == ["depth/compressedDepth"]
        assert compressed.format == f"{encoding}; compressedDepth png"
        assert compressed.header.stamp == run.stream.image(1).header.stamp
        reference = Run(_params(tiny_checkpoint), tiny_model, synthetic_stream(), {"depth"})
        reference.feed(range(2))
        metres = cv.image_to_numpy(reference.of("depth")[0]).astype(np.float64)
        decoded = compressed_depth_to_metres(compressed).astype(np.float64)
        assert np.isfinite(decoded).all()
        if encoding == "32FC1":  # fitted to the map: far = its largest depth, A lowered to keep the nearest
            near, far = metres.min(), metres.max()
            quant_a = min(100.0 * 101.0, 65534.0 / (1 / near - 1 / far))
            _, header_a, header_b = struct.unpack("<iff", bytes(compressed.data)[:12])
            assert header_a == pytest.approx(quant_a, rel=1e-6)
            assert header_b == pytest.approx(1.0 - quant_a / far, rel=1e-6)
            tolerance = 0.5 * metres ** 2 / quant_a * 1.01 + 1e-6
        else:
            tolerance = np.full_like(metres, 0.0005 + 1e-6)
        assert (np.abs(decoded - metres) <= tolerance).all()


def test_default_outputs_leave_out_the_on_request_ones(tiny_checkpoint, tiny_model, synthetic_stream):
    run = Run(_params(tiny_checkpoint), tiny_model, synthetic_stream())
    run.feed(range(2))
    assert [k for k, _ in run.outputs] == ["depth", "depth/camera_info", "points"]


def test_outputs_diagnostic_reports_depth_rate_age_and_warns_when_depth_stops(tiny_checkpoint, tiny_model,
                                                                              synthetic_stream):
    run = Run(_params(tiny_checkpoint), tiny_model, synthetic_stream(), {"depth"})
    run.feed(range(4), at=[0.0, 0.0, 0.5, 1.0])  # frame 0 starts the buffer; 1, 2, 3 are predicted
    run.now = 1.25
    builder = DiagnosticsBuilder("/riav_depth_node")

    def outputs(stale_timeout: float = 1.0, depth_wanted: bool = True) -> DiagnosticStatus:
        array = builder.build(run.pipeline.stats.snapshot(), stamp=cv.seconds_to_stamp(run.now),
                              model_info=run.pipeline.model_info, stale_timeout=stale_timeout, uptime_s=run.now,
                              depth_wanted=depth_wanted)
        (status,) = [s for s in array.status if s.name == "/riav_depth_node: outputs"]
        return status

    status = outputs()
    values = values_of(status)
    assert status.level == DiagnosticStatus.OK and status.message == "depth at 2.00 Hz, last 0.25 s ago"
    assert (values["depth rate (Hz)"], values["depth age (s)"], values["depth published"]) == ("2.000", "0.250", "3")
    assert values["depth wanted"] == "true"
    run.now = 3.0
    run.pipeline.on_image(run.stream.image(9))  # an image arrives (its pose never does): no depth follows
    late = outputs()
    assert late.level == DiagnosticStatus.WARN and "no depth for more than 1 s while images arrive" in late.message
    assert values_of(late)["depth age (s)"] == "2.000"
    assert outputs(depth_wanted=False).level == DiagnosticStatus.OK
    run.now = 10.0  # images stopped as well: the inputs status reports that, not this one
    assert outputs().level == DiagnosticStatus.OK
    fresh = Run(_params(tiny_checkpoint), tiny_model, synthetic_stream())
    fresh.now = 5.0
    never = values_of(builder.build(fresh.pipeline.stats.snapshot(), stamp=cv.seconds_to_stamp(5.0),
                                    model_info={}, stale_timeout=1.0, uptime_s=5.0).status[2])
    assert never["depth age (s)"] == "never" and never["depth rate (Hz)"] == "0.000"


# ------------------------------------------------------------------------------------------ replay

def test_replay_writes_the_on_request_outputs_only_when_asked(tmp_path, tiny_checkpoint, tiny_model):
    bag = make_demo_bag(tmp_path / "in.mcap", frames=3, width=96, height=64, fps=3.0).path
    params = _params(tiny_checkpoint)
    replay(bag, tmp_path / "plain.mcap", topics=DEMO_TOPICS, params=params, model=tiny_model)
    replay(bag, tmp_path / "extra.mcap", topics=DEMO_TOPICS, params=params, model=tiny_model,
           extra_outputs=("compressedDepth", "image_rect"))

    def topics(path) -> dict[str, int]:
        with BagReader(path) as reader:
            counts: dict[str, int] = {}
            for m in reader.messages():
                counts[m.topic] = counts.get(m.topic, 0) + 1
            return counts

    plain, extra = topics(tmp_path / "plain.mcap"), topics(tmp_path / "extra.mcap")
    assert set(plain) == {"/depth/image", "/depth/camera_info", "/points"}
    n = plain["/depth/image"]
    assert n >= 1 and extra == {**plain, "/depth/image/compressedDepth": n, "/rgb/image_rect": n,
                                "/rgb/camera_info": n}


def test_evaluation_reads_a_16uc1_prediction_as_millimetres():
    from riav_core.evaluation.metrics import MetricsConfig
    from riav_ros.tools.evaluate import DepthEvaluator

    header = Header(frame_id="cam")
    header.stamp.sec = 5
    evaluator = DepthEvaluator(MetricsConfig(min_depth=0.25, max_depth=20.0))
    evaluator.add_ground_truth(cv.numpy_to_image(np.full((32, 32), 2.0, np.float32), "32FC1", header))
    evaluator.add_prediction(cv.depth_to_image(np.full((32, 32), 2.2, np.float32), header, "16UC1"))  # 2200 mm
    (frame,) = evaluator.finish().frames
    assert frame.status == "scored" and frame.metrics["abs_rel"] == pytest.approx(0.1, abs=1e-6)


def test_pose_correction_gives_the_model_corrected_source_poses_and_the_given_reference(tiny_checkpoint, tiny_model,
                                                                                         synthetic_stream):
    from riav_core.pose_correction import correct_poses_from_matches

    stream = synthetic_stream()
    wrong = stream.cam_to_world(0)
    wrong[1, 3] += 0.05  # frame 0's centre 5 cm off vertically: the images show motion along x only
    calls: list[tuple[torch.Tensor, ...]] = []

    def recorded(images, intrinsics, cam_to_world, **kwargs):
        calls.append((images.clone(), intrinsics.clone(), cam_to_world.clone()))
        return tiny_model(images, intrinsics, cam_to_world, **kwargs)

    recorded.variant, recorded.has_confidence, recorded.config = (tiny_model.variant, tiny_model.has_confidence,
                                                                  tiny_model.config)
    run = Run(_params(tiny_checkpoint, pose_correction=True, inference_width=160, inference_height=128),
              recorded, stream)
    run.pipeline.on_camera_info(stream.camera_info(0))
    run.pipeline.on_pose(stream.pose(0, wrong))
    run.pipeline.on_image(stream.image(0))
    run.feed([1])
    assert len(calls) == 1 and len(run.of("depth")) == 1
    images, intrinsics, used = calls[0]
    given = torch.from_numpy(np.stack([stream.cam_to_world(1), wrong])).float()[None]
    assert torch.equal(used[0, 0], given[0, 0])                       # the reference pose as given
    assert torch.equal(used, correct_poses_from_matches(images, intrinsics, given)[0])
    offset = lambda c2w: c2w[0, 1, :3, 3] - c2w[0, 0, :3, 3]          # source centre - reference centre
    assert abs(float(offset(given)[1])) == pytest.approx(0.05, abs=1e-6)
    assert abs(float(offset(used)[1])) < 0.02  # most of it taken out (a flat wall leaves the prior a say)
    run.pipeline.update_params(run.pipeline.params.with_changes({"pose_correction": False}))  # runtime
    run.feed(range(2, 4))
    assert len(calls) >= 2 and torch.equal(calls[-1][2][0], torch.from_numpy(np.stack(
        [stream.cam_to_world(3), stream.cam_to_world(2)])).float())   # off: the given poses, bit for bit
    _params(tiny_checkpoint, pose_correction=True, backend="onnxruntime").validate()  # any backend


def test_pose_alignment_reaches_the_model_and_is_refused_where_it_cannot_run(tiny_checkpoint, tiny_model,
                                                                              synthetic_stream):
    from riav_core.pose_alignment import PoseAlignmentConfig

    model = riav_core.build_model("full")
    calls: list[dict] = []

    def recorded(images, intrinsics, cam_to_world, **kwargs):
        calls.append(kwargs)
        return model(images, intrinsics, cam_to_world, **kwargs)

    recorded.variant, recorded.has_confidence, recorded.config = model.variant, model.has_confidence, model.config
    run = Run(_params(tiny_checkpoint, pose_alignment=True), recorded, synthetic_stream())
    run.feed(range(2))
    assert len(run.of("depth")) == 1 and calls[-1]["pose_alignment"] == PoseAlignmentConfig()
    run.pipeline.update_params(run.pipeline.params.with_changes({"pose_alignment": False}))   # runtime
    run.feed(range(2, 12))
    assert len(calls) >= 2 and calls[-1].get("pose_alignment") is None  # off: the authors' inference
    with pytest.raises(ParamError, match="pose_alignment needs a variant with a pose net"):
        DepthPipeline(_params(tiny_checkpoint, pose_alignment=True), lambda key, msg: None, model=tiny_model)
    with pytest.raises(ParamError, match="pose_alignment needs backend torch"):
        _params(tiny_checkpoint, pose_alignment=True, backend="onnxruntime").validate()
