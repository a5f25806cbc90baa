"""sensor_msgs/CompressedImage -> NumPy with OpenCV: image_transport's ``compressed`` and ``compressedDepth`` payloads.

Why a module of its own: recorded bags and bandwidth-limited robots carry ``.../image_raw/compressed``
(JPEG or PNG) far more often than raw images, and the depth model only needs the pixels back. Every
function is pure and raises the ConversionError subclasses of riav_ros.conversions, so drops are counted
under the same reasons as raw images (plus ``decode_error``).

``format`` strings, as image_transport writes them:

* ``compressed``: ``"rgb8; jpeg compressed bgr8"``, ``"bgr8; png compressed bgr8"``, ``"mono8; jpeg
  compressed mono8"``, or just ``"jpeg"`` / ``"png"`` from older drivers. The payload is a standard JPEG or
  PNG file whatever the string says, so it is decoded by content; OpenCV returns colour as BGR(A), which is
  turned into the RGB the model consumes. 16-bit PNGs keep their top 8 bits (as mono16 raw images do).
* ``compressedDepth`` (depth only): ``"16UC1; compressedDepth png"`` (millimetres) or ``"32FC1;
  compressedDepth png"`` (metres, stored as quantised inverse depth). The PNG follows a 12-byte header
  (int32 format, float32 depthParam[2]); ROS 1 bags have an 8-byte header without the format field. RVL
  payloads are refused.
"""
from __future__ import annotations

import struct
from typing import Any

import cv2
import numpy as np

from riav_ros.conversions import ImageError, image_to_rgb8

__all__ = ["COMPRESSED_IMAGE_TYPE", "is_compressed", "compressed_to_rgb8", "any_image_to_rgb8",
           "is_compressed_depth", "compressed_depth_to_metres"]

COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FORMAT_SHOWN = 60  # characters of a format string quoted in an error (it is sender-controlled text)


def is_compressed(msg: Any) -> bool:
    """True for a CompressedImage (it has ``format`` where a raw Image has ``encoding``)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def is_compressed_depth(msg: Any) -> bool:
    """True for a CompressedImage from the ``compressedDepth`` transport."""
    return is_compressed(msg) and "compresseddepth" in str(msg.format).lower()


def _format_of(msg: Any) -> str:
    return repr(str(msg.format)[:_FORMAT_SHOWN])


def _decode(data: Any, what: str) -> np.ndarray:
    buffer = np.frombuffer(bytes(data), dtype=np.uint8)
    if buffer.size == 0:
        raise ImageError("bad_size", f"{what} has no data")
    pixels = cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise ImageError("decode_error", f"{what} ({buffer.size} bytes) is not a JPEG or PNG OpenCV can decode")
    return pixels


def compressed_to_rgb8(msg: Any) -> np.ndarray:
    """CompressedImage (JPEG/PNG colour or mono) -> contiguous (H, W, 3) uint8 RGB."""
    if is_compressed_depth(msg):
        raise ImageError("unknown_encoding", f"format {_format_of(msg)} is a depth image, not a colour image")
    pixels = _decode(msg.data, f"compressed image with format {_format_of(msg)}")
    if pixels.dtype == np.uint16:
        pixels = (pixels >> 8).astype(np.uint8)
    if pixels.dtype != np.uint8:
        raise ImageError("unknown_encoding", f"compressed image decodes to {pixels.dtype}, not 8/16-bit")
    if pixels.ndim == 2:
        return np.repeat(pixels[..., None], 3, axis=2)
    if pixels.shape[2] == 3:
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    if pixels.shape[2] == 4:
        return cv2.cvtColor(pixels, cv2.COLOR_BGRA2RGB)
    raise ImageError("unknown_encoding", f"compressed image has {pixels.shape[2]} channels")


def any_image_to_rgb8(msg: Any) -> np.ndarray:
    """Image or CompressedImage -> (H, W, 3) uint8 RGB: the one entry point the pipeline's inputs use."""
    return compressed_to_rgb8(msg) if is_compressed(msg) else image_to_rgb8(msg)


def compressed_depth_to_metres(msg: Any) -> np.ndarray:
    """``compressedDepth`` PNG -> float32 metres, invalid pixels NaN (16UC1 mm and 32FC1 inverse depth)."""
    if not is_compressed_depth(msg):
        raise ImageError("unknown_encoding", f"format {_format_of(msg)} is not compressedDepth")
    data = bytes(msg.data)
    if data[12:20] == _PNG_SIGNATURE:
        params, png = data[4:12], data[12:]
    elif data[8:16] == _PNG_SIGNATURE:
        params, png = data[0:8], data[8:]
    else:
        raise ImageError("unknown_encoding", f"compressedDepth payload with format {_format_of(msg)} is not "
                         "PNG (RVL is not supported)")
    encoding = str(msg.format).split(";")[0].strip()
    pixels = _decode(png, "compressedDepth PNG")
    if pixels.dtype != np.uint16 or pixels.ndim != 2:
        raise ImageError("decode_error", f"compressedDepth PNG is {pixels.dtype} with shape {pixels.shape}, "
                         "expected one 16-bit channel")
    if encoding == "16UC1":
        depth = pixels.astype(np.float32) * np.float32(0.001)
    elif encoding == "32FC1":
        quant_a, quant_b = struct.unpack("<ff", params)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = (np.float32(quant_a) / (pixels.astype(np.float32) - np.float32(quant_b))).astype(np.float32)
        depth[pixels == 0] = np.nan
    else:
        raise ImageError("unknown_encoding", f"compressedDepth of {encoding[:_FORMAT_SHOWN]!r}, expected 16UC1 "
                         "or 32FC1")
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(np.nan))
