"""CompressedImage decoding (riav_ros.messages.image_codec): JPEG/PNG colour as image_transport writes it, and
compressedDepth ground truth, against pixels encoded here with OpenCV and the codec's documented formulas."""
from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from sensor_msgs.msg import CompressedImage

from riav_ros.messages import image_codec as ic
from riav_ros.messages.conversions import ConversionError, numpy_to_image
from riav_ros.tools.evaluate import ground_truth_metres
from riav_ros.inputs.sync import FrameSynchronizer


def _scene(h: int = 48, w: int = 64) -> np.ndarray:
    """A smooth colour gradient with a sharp square: enough structure for JPEG to be near, not equal."""
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([x * 255 // (w - 1), y * 255 // (h - 1), (x + y) * 255 // (w + h - 2)], -1).astype(np.uint8)
    rgb[10:20, 30:40] = (250, 20, 30)
    return rgb


def _msg(fmt: str, payload: bytes) -> CompressedImage:
    msg = CompressedImage(format=fmt)
    msg.header.stamp.sec = 5
    msg.data = payload
    return msg


def _encode(ext: str, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(ext, image)
    assert ok
    return buf.tobytes()


def test_png_colour_decodes_exactly_to_rgb():
    rgb = _scene()
    msg = _msg("rgb8; png compressed bgr8", _encode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)))
    out = ic.any_image_to_rgb8(msg)
    assert out.dtype == np.uint8 and out.shape == rgb.shape
    np.testing.assert_array_equal(out, rgb)
    # a 4-channel PNG (bgra8 source) keeps the colour and drops alpha
    bgra = np.dstack([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), np.full(rgb.shape[:2], 7, np.uint8)])
    out = ic.compressed_to_rgb8(_msg("bgra8; png compressed bgra8", _encode(".png", bgra)))
    np.testing.assert_array_equal(out, rgb)


def test_jpeg_colour_is_close_and_in_rgb_order():
    rgb = _scene()
    msg = _msg("rgb8; jpeg compressed bgr8", _encode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)))
    out = ic.compressed_to_rgb8(msg).astype(int)
    assert np.abs(out - rgb).mean() < 4.0
    # channel order: the red square stays red (a BGR mix-up would make it blue)
    assert out[15, 35, 0] > 200 and out[15, 35, 2] < 80


def test_mono_and_16_bit_pngs_become_grey_rgb():
    grey = _scene()[..., 0]
    out = ic.compressed_to_rgb8(_msg("mono8; jpeg compressed mono8", _encode(".png", grey)))
    np.testing.assert_array_equal(out, np.repeat(grey[..., None], 3, 2))
    grey16 = grey.astype(np.uint16) * 257  # full-scale 16-bit: the top byte is the 8-bit value
    out16 = ic.compressed_to_rgb8(_msg("mono16; png compressed mono16", _encode(".png", grey16)))
    np.testing.assert_array_equal(out16[..., 1], grey)


def test_the_pipeline_synchroniser_takes_compressed_images():
    drops = []
    sync = FrameSynchronizer(on_drop=lambda reason, detail: drops.append(reason))
    rgb = _scene()
    msg = _msg("rgb8; png compressed bgr8", _encode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)))
    sync.add_image(msg)
    assert not drops and sync.pending_count == 1  # decoded, waiting for its pose
    sync.add_image(_msg("rgb8; jpeg compressed bgr8", b"\xff\xd8 not a jpeg"))
    assert drops == ["decode_error"]


@pytest.mark.parametrize("payload, reason", [(b"", "bad_size"), (b"garbage" * 10, "unknown_encoding"),
                                             (b"\xff\xd8\xff" + b"garbage" * 10, "decode_error")])
def test_broken_payloads_are_conversion_errors(payload, reason):
    with pytest.raises(ConversionError) as err:
        ic.compressed_to_rgb8(_msg("rgb8; jpeg compressed bgr8", payload))
    assert err.value.reason == reason


def test_a_long_format_string_is_not_echoed_whole():
    with pytest.raises(ConversionError) as err:
        ic.compressed_to_rgb8(_msg("x" * 10000 + "; compressedDepth", b"1"))
    assert len(str(err.value)) < 200



def test_compressed_depth_16uc1_is_millimetres():
    mm = np.array([[0, 1000, 2500], [65535, 1, 400]], np.uint16)
    msg = _msg("16UC1; compressedDepth png", struct.pack("<iff", 0, 0.0, 0.0) + _encode(".png", mm))
    depth = ground_truth_metres(msg)
    expected = np.array([[np.nan, 1.0, 2.5], [65.535, 0.001, 0.4]], np.float32)
    np.testing.assert_allclose(depth, expected, rtol=1e-6, equal_nan=True)
    # the ROS 1 layout: an 8-byte header (no format field) before the PNG
    old = _msg("16UC1; compressedDepth", struct.pack("<ff", 0.0, 0.0) + _encode(".png", mm))
    np.testing.assert_allclose(ic.compressed_depth_to_metres(old), expected, rtol=1e-6, equal_nan=True)


def test_compressed_depth_32fc1_inverts_the_quantised_inverse_depth():
    # compressed_depth_image_transport: A = q (q + 1), B = 1 - A / depth_max, stored = A / depth + B (0: invalid)
    quantization, depth_max = 100.0, 10.0
    A = quantization * (quantization + 1.0)
    B = 1.0 - A / depth_max
    depth = np.array([[0.5, 1.0, 2.0], [4.0, 9.5, np.nan]], np.float32)
    stored = np.where(np.isfinite(depth), np.round(A / np.nan_to_num(depth, nan=1.0) + B), 0).astype(np.uint16)
    msg = _msg("32FC1; compressedDepth png", struct.pack("<iff", 0, A, B) + _encode(".png", stored))
    out = ic.compressed_depth_to_metres(msg)
    assert np.isnan(out[1, 2])
    # one quantisation step of inverse depth: |d(depth)| <= depth^2 / A
    np.testing.assert_allclose(out[np.isfinite(depth)], depth[np.isfinite(depth)],
                               atol=float(np.nanmax(depth) ** 2 / A))


def test_rvl_and_colour_payloads_are_refused_as_ground_truth():
    rvl = _msg("16UC1; compressedDepth rvl", struct.pack("<iff", 1, 0.0, 0.0) + b"\x01\x02\x03\x04" * 8)
    with pytest.raises(ConversionError, match="RVL"):
        ground_truth_metres(rvl)
    colour = _msg("rgb8; png compressed bgr8", _encode(".png", _scene()))
    with pytest.raises(ConversionError, match="not compressedDepth"):
        ground_truth_metres(colour)
    with pytest.raises(ConversionError, match="depth image"):
        ic.compressed_to_rgb8(rvl)
    # raw images still go through the raw path
    assert ground_truth_metres(numpy_to_image(np.full((2, 2), 1.5, np.float32), "32FC1"))[0, 0] == 1.5
