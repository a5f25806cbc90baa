"""Hostile compressed images: a header that declares billions of pixels, a decompression bomb within OpenCV's
own limit, and file formats nobody sent under a "jpeg" label. Each is a counted drop with a short message;
the node keeps running and riav-replay finishes with exit 0.

The hostile payloads are built here byte by byte (PNG chunks with their CRCs, a JPEG whose frame header is
patched) or encoded with OpenCV; expected sizes are the numbers written into them.
"""
from __future__ import annotations

import re
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from rosbags.rosbag2 import StoragePlugin, Writer
from sensor_msgs.msg import CompressedImage

from riav_core.data.synthetic import make_sequence
from riav_ros.messages import image_codec as ic
from riav_ros.bag import BagReader
from riav_ros.messages.conversions import ConversionError, image_to_rgb8, matrix_to_quaternion, numpy_to_image
from riav_ros.tools.demo import DEMO_SEED, START_NS
from riav_ros.tools.evaluate import ground_truth_metres
from riav_ros.pipeline.params import NodeParams
from riav_ros.pipeline.depth_pipeline import DepthPipeline
from riav_ros.tools.replay import main as replay_main
from riav_ros.inputs.sync import FrameSynchronizer

from conftest import SyntheticStream, unique_namespace
from robot_bags import STORE, T, camera_info as bag_camera_info
from test_node_dds import dds_node, make_tester, stream  # noqa: F401 - fixtures

OPENCV_CEILING = 2**30  # CV_IO_MAX_IMAGE_PIXELS: above it cv2.imdecode raises cv2.error


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png_claiming(width: int, height: int, bit_depth: int = 8) -> bytes:
    """A well-formed PNG (greyscale) whose IHDR declares width x height; one empty IDAT, then IEND."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"")) + _chunk(b"IEND", b"")


def _jpeg_claiming(width: int, height: int) -> bytes:
    """An 8x8 JPEG from OpenCV with its baseline frame header (SOF0) patched to declare width x height."""
    data = bytearray(cv2.imencode(".jpg", np.full((8, 8, 3), 90, np.uint8))[1].tobytes())
    sof = data.index(b"\xff\xc0")
    assert struct.unpack_from(">HH", data, sof + 5) == (8, 8)  # height, width as OpenCV wrote them
    struct.pack_into(">HH", data, sof + 5, height, width)
    return bytes(data)


def _encode(ext: str, image: np.ndarray, *params: int) -> bytes:
    ok, buf = cv2.imencode(ext, image, list(params))
    assert ok, ext
    return buf.tobytes()


def _msg(fmt: str, payload: bytes) -> CompressedImage:
    msg = CompressedImage(format=fmt)
    msg.header.stamp.sec = 7
    msg.data = payload
    return msg


def _compressed(image) -> CompressedImage:
    msg = CompressedImage(format="rgb8; png compressed bgr8")
    msg.header = image.header
    msg.data = _encode(".png", cv2.cvtColor(image_to_rgb8(image), cv2.COLOR_RGB2BGR))
    return msg


def _camera_info(width: int, height: int):
    info = SyntheticStream().camera_info(0)
    info.width, info.height = width, height
    return info


def _scene(height: int = 480, width: int = 640) -> np.ndarray:
    rng = np.random.default_rng(3)
    return np.repeat(np.repeat(rng.integers(0, 256, (height // 8, width // 8, 3), dtype=np.uint8), 8, 0), 8, 1)


class _Drops:
    def __init__(self) -> None:
        self.reasons: list[str] = []
        self.details: list[str] = []

    def __call__(self, reason: str, detail: str) -> None:
        self.reasons.append(reason)
        self.details.append(detail)


@pytest.fixture
def no_opencv_decoding(monkeypatch):
    """cv2.imdecode fails the test: what is refused from its header must never reach a decoder."""
    def refuse(*args, **kwargs):
        raise AssertionError("cv2.imdecode was called")
    monkeypatch.setattr(cv2, "imdecode", refuse)


# ------------------------------------------------------------------------------------------ headers

def test_the_header_reader_finds_the_size_of_real_and_hostile_files():
    grey = _scene()[..., 0]
    assert ic.compressed_dimensions(_encode(".png", grey)) == ("png", 640, 480)
    assert ic.compressed_dimensions(_encode(".jpg", _scene())) == ("jpeg", 640, 480)
    progressive = _encode(".jpg", _scene(), cv2.IMWRITE_JPEG_PROGRESSIVE, 1)
    assert b"\xff\xc2" in progressive  # SOF2, the progressive frame header
    assert ic.compressed_dimensions(progressive) == ("jpeg", 640, 480)
    # a comment segment and fill bytes before the rest: the walk steps over both
    jpeg = _encode(".jpg", _scene())
    with_comment = jpeg[:2] + b"\xff\xfe" + struct.pack(">H", 2 + 5) + b"hello" + b"\xff\xff" + jpeg[2:]
    assert ic.compressed_dimensions(with_comment) == ("jpeg", 640, 480)
    assert ic.compressed_dimensions(_png_claiming(60000, 60000)) == ("png", 60000, 60000)
    assert ic.compressed_dimensions(_jpeg_claiming(65000, 64000)) == ("jpeg", 65000, 64000)


_JPEG = _jpeg_claiming(8, 8)
_SOF = _JPEG.index(b"\xff\xc0")


@pytest.mark.parametrize("payload", [
    b"\x89PNG\r\n\x1a\n" + b"\x00\x00\x00\x0dIH",                       # cut off inside IHDR
    b"\x89PNG\r\n\x1a\n" + _chunk(b"tEXt", b"k\x00v" * 5)[:25],          # first chunk is not IHDR
    _png_claiming(0, 480),                                              # zero width
    b"\xff\xd8",                                                        # SOI only
    _JPEG[: _SOF + 7],                                                  # cut off inside the frame header
    b"\xff\xd8\xff\xda\x00\x08" + b"\x00" * 8,                          # start of scan before any frame header
    b"\xff\xd8\xff\xe0\x00\x01" + b"\x00" * 8,                          # a segment length below 2
    b"\xff\xd8\x00\x10" + b"\x00" * 8,                                  # no marker where one must be
    _JPEG[: _SOF + 5] + b"\x00\x00" + _JPEG[_SOF + 7:],                 # height 0 (DNL)
], ids=["png_cut", "png_no_ihdr", "png_zero_width", "jpeg_soi_only", "jpeg_sof_cut", "jpeg_sos_first",
        "jpeg_bad_length", "jpeg_no_marker", "jpeg_height_0"])
def test_cut_off_or_malformed_headers_are_decode_errors(payload):
    with pytest.raises(ConversionError) as err:
        ic.compressed_dimensions(payload)
    assert err.value.reason == "decode_error"


# ------------------------------------------------------------------------------------ size limits

@pytest.mark.parametrize("kind", ["png", "jpeg"])
def test_a_header_claiming_billions_of_pixels_is_a_drop_not_an_opencv_error(kind):
    payload = _png_claiming(60000, 60000) if kind == "png" else _jpeg_claiming(65000, 65000)
    if kind == "png":
        assert len(payload) < 70
    msg = _msg(f"rgb8; {kind} compressed bgr8", payload)
    with pytest.raises(ConversionError) as err:
        ic.compressed_to_rgb8(msg)
    assert err.value.reason == "image_too_large" and len(str(err.value)) < 200
    assert ("60000x60000" if kind == "png" else "65000x65000") in err.value.detail
    # with a limit above OpenCV's own, OpenCV's refusal is a decode_error (it raised cv2.error before)
    with pytest.raises(ConversionError) as err:
        ic.compressed_to_rgb8(msg, max_pixels=2**40)
    assert err.value.reason == "decode_error" and "CV_IO_MAX_IMAGE_PIXELS" in err.value.detail
    assert len(str(err.value)) < 300
    # the node's synchroniser counts it and goes on
    drops = _Drops()
    sync = FrameSynchronizer(on_drop=drops)
    assert sync.add_image(msg) == [] and drops.reasons == ["image_too_large"] and sync.pending_count == 0


def test_an_8192_square_png_is_refused_from_its_header_before_decoding(no_opencv_decoding):
    ok, buf = cv2.imencode(".png", np.zeros((8192, 8192), np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert ok
    bomb = _msg("mono8; png compressed mono8", buf.tobytes())
    assert len(bomb.data) < 100_000  # 80 KB that would become 192 MiB of RGB
    drops = _Drops()
    sync = FrameSynchronizer(on_drop=drops)
    sync.add_image(bomb)  # before any camera_info: the 33,000,000-pixel limit (8192 x 8192 = 67,108,864)
    sync.add_camera_info(_camera_info(640, 480))
    sync.add_image(bomb)  # 4 x 640 x 480 = 1,228,800 pixels
    assert drops.reasons == ["image_too_large"] * 2 and sync.pending_count == 0
    assert "8192x8192" in drops.details[0] and "33000000" in drops.details[0] and "1228800" in drops.details[1]


def test_normal_images_decode_bit_exactly_up_to_the_limit_and_not_one_pixel_beyond():
    rgb = _scene()
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    png = _msg("rgb8; png compressed bgr8", _encode(".png", bgr))
    jpeg = _msg("rgb8; jpeg compressed bgr8", _encode(".jpg", bgr))
    limit = 640 * 480
    np.testing.assert_array_equal(ic.compressed_to_rgb8(png, max_pixels=limit), rgb)
    jpeg_rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(ic.compressed_to_rgb8(jpeg, max_pixels=limit), jpeg_rgb)
    for msg in (png, jpeg):
        with pytest.raises(ConversionError, match="image_too_large"):
            ic.compressed_to_rgb8(msg, max_pixels=limit - 1)
    # the synchroniser's automatic limit: 4 x the largest camera_info, 320 x 240 -> exactly 640 x 480
    for info_height, accepted in ((240, True), (239, False)):
        drops = _Drops()
        sync = FrameSynchronizer(on_drop=drops)
        sync.add_camera_info(_camera_info(320, info_height))
        sync.add_image(png)
        sync.add_image(jpeg)
        assert (sync.pending_count, drops.reasons) == ((2, []) if accepted else (0, ["image_too_large"] * 2))
    # an explicit max_image_pixels wins over the automatic rule
    drops = _Drops()
    sync = FrameSynchronizer(max_image_pixels=limit - 1, on_drop=drops)
    sync.add_camera_info(_camera_info(640, 480))
    sync.add_image(png)
    assert drops.reasons == ["image_too_large"]


def test_a_raw_image_larger_than_the_limit_is_refused_before_its_rgb_copy():
    drops = _Drops()
    sync = FrameSynchronizer(on_drop=drops)
    sync.add_camera_info(_camera_info(640, 480))  # limit 1,228,800 pixels
    sync.add_image(numpy_to_image(np.zeros((1024, 1200), np.uint8), "mono8"))  # 1,228,800: accepted
    sync.add_image(numpy_to_image(np.zeros((1025, 1200), np.uint8), "mono8"))  # 1,230,000: refused
    claims = numpy_to_image(np.zeros((1, 1, 3), np.uint8), "rgb8")
    claims.width = claims.height = 60000  # the header alone decides, whatever data came along
    sync.add_image(claims)
    assert sync.pending_count == 1 and drops.reasons == ["image_too_large"] * 2


@pytest.mark.parametrize("format_string", ["16UC1; compressedDepth png", "32FC1; compressedDepth png"])
def test_compressed_depth_with_a_bomb_inside_is_refused(format_string, no_opencv_decoding):
    header = struct.pack("<iff", 0, 0.5, -1.0)
    msg = _msg(format_string, header + _png_claiming(60000, 60000, bit_depth=16))
    with pytest.raises(ConversionError) as err:
        ground_truth_metres(msg)
    assert err.value.reason == "image_too_large"
    jpeg_inside = _msg(format_string, header + _jpeg_claiming(8, 8))
    with pytest.raises(ConversionError, match="unknown_encoding"):  # only a PNG may follow the header
        ground_truth_metres(jpeg_inside)


def test_compressed_depth_beyond_opencv_limit_is_a_decode_error():
    msg = _msg("16UC1; compressedDepth png", struct.pack("<iff", 0, 0.0, 0.0) + _png_claiming(60000, 60000, 16))
    with pytest.raises(ConversionError) as err:
        ic.compressed_depth_to_metres(msg, max_pixels=2**40)
    assert err.value.reason == "decode_error"


def test_max_image_pixels_reaches_the_pipeline_and_changes_at_runtime(tiny_checkpoint, tiny_model):
    stream = SyntheticStream()  # 160 x 128 = 20,480 pixels
    params = NodeParams.from_dict({"checkpoint": str(tiny_checkpoint), "inference_width": 96,
                                   "inference_height": 64, "max_image_pixels": 160 * 128 - 1})
    pipeline = DepthPipeline(params, lambda key, msg: None, model=tiny_model)
    pipeline.on_camera_info(stream.camera_info(0))
    pipeline.on_image(_compressed(stream.image(0)))
    assert pipeline.stats.snapshot().drops == {"image_too_large": 1}
    pipeline.update_params(params.with_changes({"max_image_pixels": 160 * 128}))
    pipeline.on_image(_compressed(stream.image(0)))
    pipeline.on_image(stream.image(0))  # the raw image, same limit
    assert pipeline.stats.snapshot().drops == {"image_too_large": 1}
    pipeline.update_params(params.with_changes({"max_image_pixels": 0}))  # automatic: 4 x 160 x 128
    big = numpy_to_image(np.zeros((256, 321), np.uint8), "mono8")  # 82,176 > 81,920 pixels
    big.header = stream.image(1).header
    pipeline.on_image(big)
    assert pipeline.stats.snapshot().drops == {"image_too_large": 2}


# ---------------------------------------------------------------------------------------- formats

_OTHER_FORMATS = {".tiff": "II*\x00", ".webp": "RIFF", ".bmp": "BM", ".ppm": "P6", ".pgm": "P5", ".gif": "GIF8",
                  ".jp2": "\x00\x00\x00\x0cjP", ".avif": "ftypavif", ".hdr": "#?RADIANCE", ".sr": "\x59\xa6\x6a\x95"}


@pytest.mark.parametrize("ext", sorted(_OTHER_FORMATS))
def test_formats_other_than_jpeg_and_png_are_refused_before_opencv(ext, monkeypatch):
    image = _scene(64, 64)
    source = image.astype(np.float32) / 255 if ext == ".hdr" else image[..., 0] if ext == ".pgm" else image
    payload = _encode(ext, source)
    assert _OTHER_FORMATS[ext].encode("latin-1") in payload[:12]  # it is the format named
    assert cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_UNCHANGED) is not None  # OpenCV reads it
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("a non-JPEG/PNG payload reached cv2.imdecode"))
    for fmt in ("jpeg", "rgb8; jpeg compressed bgr8", "bgr8; png compressed bgr8"):
        with pytest.raises(ConversionError) as err:
            ic.compressed_to_rgb8(_msg(fmt, payload))
        assert err.value.reason == "unknown_encoding" and len(str(err.value)) < 200


# ------------------------------------------------------------------------------------ the live node

@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_the_node_counts_a_60000_square_png_keeps_running_and_predicts_after_it(tiny_checkpoint, make_tester,  # noqa: F811
                                                                                 stream):  # noqa: F811
    namespace = unique_namespace("riav_hostile")
    proc = dds_node(tiny_checkpoint, "-p", "image_transport:=compressed", "-p", "torch_threads:=1",
                    namespace=namespace)
    tester = make_tester(namespace)
    try:
        tester.pub_image = tester.node.create_publisher(CompressedImage, f"{namespace}/camera/image_raw/compressed",
                                                        10)
        tester.wait_connected(proc)
        bomb = _compressed(stream.image(0))
        bomb.data = _png_claiming(60000, 60000)
        deadline = time.monotonic() + 60.0  # best-effort input: resend until the node reports the drop
        while time.monotonic() < deadline and int(tester.value("inference", "drops image_too_large", "0")) < 1:
            tester.pub_image.publish(bomb)
            tester.spin_until(lambda: int(tester.value("inference", "drops image_too_large", "0")) >= 1, 1.0)
        assert int(tester.value("inference", "drops image_too_large", "0")) >= 1, proc.output
        assert proc.proc.poll() is None, proc.output
        predicted = None
        for i in range(8):  # frame 0 starts the keyframe buffer; a later one is predicted
            stamp = stream.image(i).header.stamp
            tester.send_frame(stream, i, image=_compressed(stream.image(i)))
            if i and tester.spin_until(lambda: stamp in tester.depth_stamps(), 20.0):
                predicted = stamp
                break
        assert predicted is not None, proc.output
        assert proc.proc.poll() is None and "image_too_large" in proc.output
    finally:
        code = proc.stop()
    assert code == 0, proc.output


# ---------------------------------------------------------------------------------------- replay

def _hostile_bag(path: Path, frames: int = 5, width: int = 96, height: int = 64, fps: float = 3.0) -> Path:
    """The demo scene as PNG CompressedImages with PoseStamped poses, plus one 60000x60000 PNG between frames."""
    seq = make_sequence(DEMO_SEED, frames, height=height, width=width, fps=fps)
    K = seq.K.double().numpy()
    rgb = (seq.images * 255.0).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    poses = seq.cam_to_world_noisy.double().numpy()
    stamps = [START_NS + int(round(i * 1e9 / fps)) for i in range(frames)]

    def header(t_ns: int):
        sec, nanosec = divmod(t_ns, 1_000_000_000)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                        frame_id="camera_optical")

    def image(t_ns: int, payload: bytes):
        return T["sensor_msgs/msg/CompressedImage"](header=header(t_ns), format="rgb8; png compressed bgr8",
                                                    data=np.frombuffer(payload, np.uint8))

    def pose(t_ns: int, M: np.ndarray):
        q = matrix_to_quaternion(M[:3, :3])
        return T["geometry_msgs/msg/PoseStamped"](header=header(t_ns), pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(M[0, 3]), y=float(M[1, 3]), z=float(M[2, 3])),
            orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                          w=float(q[3]))))

    image_type, pose_type, info_type = ("sensor_msgs/msg/CompressedImage", "geometry_msgs/msg/PoseStamped",
                                        "sensor_msgs/msg/CameraInfo")
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        info_c = w.add_connection("/camera/camera_info", info_type, typestore=STORE)
        pose_c = w.add_connection("/camera/pose", pose_type, typestore=STORE)
        image_c = w.add_connection("/camera/image_raw/compressed", image_type, typestore=STORE)
        for i, t_ns in enumerate(stamps):
            w.write(info_c, t_ns, STORE.serialize_cdr(bag_camera_info(t_ns, K, width, height), info_type))
            w.write(pose_c, t_ns, STORE.serialize_cdr(pose(t_ns, poses[i]), pose_type))
            png = _encode(".png", cv2.cvtColor(rgb[i], cv2.COLOR_RGB2BGR))
            w.write(image_c, t_ns, STORE.serialize_cdr(image(t_ns, png), image_type))
            if i == 2:  # the hostile frame, half-way to the next one
                mid = (t_ns + stamps[i + 1]) // 2
                w.write(image_c, mid, STORE.serialize_cdr(image(mid, _png_claiming(60000, 60000)), image_type))
    return path


@pytest.mark.usefixtures("single_torch_thread")
def test_replay_drops_and_counts_a_hostile_frame_and_exits_0(tmp_path, tiny_checkpoint, capsys):
    bag = _hostile_bag(tmp_path / "hostile")
    out = tmp_path / "depth.mcap"
    code = replay_main([str(bag), "-o", str(out), "-q", "--threads", "1", "-p", f"checkpoint:={tiny_checkpoint}",
                        "-p", "inference_width:=96", "-p", "inference_height:=64", "-p", "gru_iters:=2"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "drops: image_too_large 1\n" in printed.out, printed.out
    frames, synced, _, predictions = map(int, re.search(
        r"frames (\d+) \| synced (\d+) \| keyframes (\d+) \| predictions (\d+)", printed.out).groups())
    assert (frames, synced) == (6, 5) and predictions >= 1
    with BagReader(out) as reader:
        depth = [m for topic, _, _, m in reader.messages() if topic.endswith("depth/image")]
    assert len(depth) == predictions
