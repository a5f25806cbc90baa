"""sensor_msgs/CompressedImage -> NumPy with OpenCV: image_transport's ``compressed`` and ``compressedDepth`` payloads.

Why a module of its own: recorded bags and bandwidth-limited robots carry ``.../image_raw/compressed``
(JPEG or PNG) far more often than raw images, and the depth model only needs the pixels back. Every
function is pure and raises the ConversionError subclasses of riav_ros.messages.conversions, so drops are counted
under the same reasons as raw images (plus ``decode_error``; ``image_too_large`` for both).

``format`` strings, as image_transport writes them:

* ``compressed``: ``"rgb8; jpeg compressed bgr8"``, ``"bgr8; png compressed bgr8"``, ``"mono8; jpeg
  compressed mono8"``, or just ``"jpeg"`` / ``"png"`` from older drivers. The payload is a standard JPEG or
  PNG file whatever the string says, so it is decoded by content; OpenCV returns colour as BGR(A), which is
  turned into the RGB the model consumes. 16-bit PNGs keep their top 8 bits (as mono16 raw images do).
* ``compressedDepth`` (depth only): ``"16UC1; compressedDepth png"`` (millimetres) or ``"32FC1;
  compressedDepth png"`` (metres, stored as quantised inverse depth). The PNG follows a 12-byte header
  (int32 format, float32 depthParam[2]); ROS 1 bags have an 8-byte header without the format field. RVL
  payloads are refused. ``depth_to_compressed_depth`` writes the same payload (12-byte header, format 0 =
  INV_DEPTH for PNG), so image_transport's ``compressedDepth`` subscribers, and this module, decode it.

Why the payload is checked before OpenCV sees it: ``cv2.imdecode`` picks a decoder by content (TIFF, WebP,
JPEG 2000, AVIF, HDR, ... would all decode from a topic that promises JPEG) and allocates whatever size the
header declares. So only the JPEG and PNG signatures reach it (anything else is ``unknown_encoding``), the
width and height are read from the PNG IHDR chunk or the JPEG frame header (SOF) first and an image above
the pixel limit is ``image_too_large`` before one pixel is decoded, and every OpenCV error is ``decode_error``.
"""
from __future__ import annotations

import array
import math
import struct
from typing import Any

import cv2
import numpy as np
from sensor_msgs.msg import CompressedImage
from std_msgs.msg import Header

from riav_core.text import clip_repr
from riav_ros.messages.conversions import (DEFAULT_MAX_IMAGE_PIXELS, DEPTH_ENCODINGS, ImageError, check_image_pixels,
                                           copy_header, depth_to_millimetres, image_to_rgb8)

__all__ = ["COMPRESSED_IMAGE_TYPE", "is_compressed", "compressed_dimensions", "compressed_to_rgb8",
           "any_image_to_rgb8", "is_compressed_depth", "compressed_depth_to_metres", "depth_to_compressed_depth",
           "inverse_depth_quantisation", "COMPRESSED_DEPTH_QUANTIZATION"]

COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8"
# JPEG frame headers SOF0..SOF15; C4 (DHT), C8 (JPG) and CC (DAC) share the range but are not frames.
_JPEG_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM and the restart markers RST0..RST7.
_JPEG_STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD8)})
_FORMAT_SHOWN = 60  # characters of a format string quoted in an error (it is sender-controlled text)
_OPENCV_REASON_SHOWN = 160  # characters of an OpenCV error quoted in a decode_error
_PNG_MAX_SIDE = 2**31 - 1  # the PNG specification's limit on width and height
# compressed_depth_image_transport: ConfigHeader {int32 format; float32 depthParam[2]}, little-endian, and
# format INV_DEPTH (0) for PNG payloads; its default depth_quantization for 32FC1.
_CONFIG_HEADER = struct.Struct("<iff")
_FORMAT_INV_DEPTH = 0
COMPRESSED_DEPTH_QUANTIZATION = 100.0


def is_compressed(msg: Any) -> bool:
    """True for a CompressedImage (it has ``format`` where a raw Image has ``encoding``)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def is_compressed_depth(msg: Any) -> bool:
    """True for a CompressedImage from the ``compressedDepth`` transport."""
    return is_compressed(msg) and "compresseddepth" in str(msg.format).lower()


def _format_of(msg: Any) -> str:
    return repr(str(msg.format)[:_FORMAT_SHOWN])


def _png_dimensions(data: bytes) -> tuple[int, int]:
    """(width, height) from the IHDR chunk, which the PNG specification puts first, right after the signature."""
    if len(data) < 24:
        raise ImageError("decode_error", f"PNG of {len(data)} bytes is cut off before its IHDR chunk")
    length, chunk = struct.unpack_from(">I4s", data, 8)
    if chunk != b"IHDR" or length != 13:
        raise ImageError("decode_error", f"PNG does not start with a 13-byte IHDR chunk (found {clip_repr(chunk)})")
    width, height = struct.unpack_from(">II", data, 16)
    if not (0 < width <= _PNG_MAX_SIDE and 0 < height <= _PNG_MAX_SIDE):
        raise ImageError("decode_error", f"PNG IHDR declares {width}x{height} pixels")
    return width, height


def _jpeg_dimensions(data: bytes) -> tuple[int, int]:
    """(width, height) from the first frame header (SOF), walking the marker segments after SOI."""
    pos, size = len(_JPEG_SOI), len(data)
    while True:
        if pos + 4 > size:
            raise ImageError("decode_error", f"JPEG of {size} bytes is cut off before its frame header (SOF)")
        if data[pos] != 0xFF:
            raise ImageError("decode_error", f"JPEG has no marker at byte {pos} (found 0x{data[pos]:02x})")
        marker = data[pos + 1]
        if marker == 0xFF:  # a fill byte before the marker
            pos += 1
            continue
        if marker in _JPEG_STANDALONE_MARKERS:
            pos += 2
            continue
        if marker in (0xD8, 0xD9, 0xDA):  # SOI again, EOI or the start of scan: no frame header came first
            raise ImageError("decode_error", f"JPEG reaches marker 0x{marker:02x} before a frame header (SOF)")
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if length < 2:
            raise ImageError("decode_error", f"JPEG segment 0x{marker:02x} at byte {pos} has length {length}")
        if marker in _JPEG_SOF_MARKERS:
            if length < 8 or pos + 9 > size:
                raise ImageError("decode_error", f"JPEG frame header at byte {pos} is cut off")
            height, width = struct.unpack_from(">HH", data, pos + 5)
            if not width or not height:  # height 0 defers it to a DNL marker, which no decoder here reads
                raise ImageError("decode_error", f"JPEG frame header declares {width}x{height} pixels")
            return width, height
        pos += 2 + length


def compressed_dimensions(data: bytes) -> tuple[str, int, int]:
    """(``"png"`` or ``"jpeg"``, width, height) read from the file header, without decoding anything.

    Anything but a PNG or JPEG signature is ``unknown_encoding``; a cut-off or malformed header is
    ``decode_error``.
    """
    if data.startswith(_PNG_SIGNATURE):
        return ("png", *_png_dimensions(data))
    if data.startswith(_JPEG_SOI):
        return ("jpeg", *_jpeg_dimensions(data))
    raise ImageError("unknown_encoding", f"payload is neither JPEG nor PNG (it starts with {clip_repr(data[:8])})")


def _decode(data: Any, what: str, max_pixels: int, kinds: tuple[str, ...] = ("jpeg", "png")) -> np.ndarray:
    """Header checks (signature, size limit), then cv2.imdecode, whose errors become ``decode_error``."""
    payload = bytes(data)
    if not payload:
        raise ImageError("bad_size", f"{what} has no data")
    kind, width, height = compressed_dimensions(payload)
    if kind not in kinds:
        raise ImageError("unknown_encoding", f"{what} is a {kind.upper()}, expected {' or '.join(kinds).upper()}")
    check_image_pixels(width, height, max_pixels, what)
    try:
        pixels = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        reason = str(err).strip().split("error: ", 1)[-1]  # past OpenCV's version and source path
        raise ImageError("decode_error", f"{what} ({len(payload)} bytes) refused by OpenCV: "
                         f"{reason[:_OPENCV_REASON_SHOWN]}") from None
    if pixels is None:
        raise ImageError("decode_error", f"{what} ({len(payload)} bytes) is not a {kind.upper()} OpenCV can decode")
    if pixels.shape[:2] not in ((height, width), (width, height)):
        raise ImageError("decode_error", f"{what} decodes to {pixels.shape[1]}x{pixels.shape[0]} but its header "
                         f"declares {width}x{height}")
    return pixels


def compressed_to_rgb8(msg: Any, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """CompressedImage (JPEG/PNG colour or mono) -> contiguous (H, W, 3) uint8 RGB; at most ``max_pixels``."""
    if is_compressed_depth(msg):
        raise ImageError("unknown_encoding", f"format {_format_of(msg)} is a depth image, not a colour image")
    pixels = _decode(msg.data, f"compressed image with format {_format_of(msg)}", max_pixels)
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


def any_image_to_rgb8(msg: Any, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """Image or CompressedImage -> (H, W, 3) uint8 RGB: the one entry point the pipeline's inputs use.

    An image of more than ``max_pixels`` (riav_ros.messages.conversions.image_pixel_limit) is ``image_too_large``.
    """
    return compressed_to_rgb8(msg, max_pixels) if is_compressed(msg) else image_to_rgb8(msg, max_pixels)


def compressed_depth_to_metres(msg: Any, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """``compressedDepth`` PNG -> float32 metres, invalid pixels NaN (16UC1 mm and 32FC1 inverse depth).

    A PNG of more than ``max_pixels`` is ``image_too_large`` before it is decoded.
    """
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
    pixels = _decode(png, "compressedDepth PNG", max_pixels, kinds=("png",))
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


def inverse_depth_quantisation(depth_max: float,
                               quantization: float = COMPRESSED_DEPTH_QUANTIZATION) -> tuple[float, float]:
    """(depthQuantA, depthQuantB) of a 32FC1 ``compressedDepth`` PNG whose farthest depth is ``depth_max`` metres.

    compressed_depth_image_transport's quantisation: a pixel stores ``A / depth + B`` as uint16 with
    ``A = q * (q + 1)`` and ``B = 1 - A / depth_max``, so depth_max maps to 1 and 0 stays "invalid"; the
    decoder inverts it as ``A / (value - B)``. Depth resolution is ``depth**2 / A`` per step (2.5 mm at 5 m).
    """
    if not (math.isfinite(depth_max) and depth_max > 0 and math.isfinite(quantization) and quantization > 0):
        raise ValueError(f"compressedDepth needs depth_max > 0 and quantization > 0, got {depth_max}, {quantization}")
    quant_a = quantization * (quantization + 1.0)
    return quant_a, 1.0 - quant_a / depth_max


def _fitted_quantisation(depth: np.ndarray) -> tuple[float, float]:
    """(A, B) with depth_max = the farthest valid depth and A lowered, if need be, until the nearest one fits.

    Why: with the default A a depth nearer than about 0.15 m does not fit in 16 bits, and a prediction can lie
    outside the planes it was made with; ``A / near + 1 - A / far <= 65535`` keeps every valid pixel.
    """
    valid = depth[np.isfinite(depth) & (depth > 0)].astype(np.float64)
    if valid.size == 0:
        return inverse_depth_quantisation(1.0)
    near, far = float(valid.min()), float(valid.max())
    quant_a, _ = inverse_depth_quantisation(far)
    span = 1.0 / near - 1.0 / far
    if span > 0:
        quant_a = min(quant_a, 65534.0 / span)
    return quant_a, 1.0 - quant_a / far


def depth_to_compressed_depth(metres: np.ndarray, header: Header, encoding: str,
                              depth_max: float | None = None) -> CompressedImage:
    """Float metres -> ``compressedDepth`` CompressedImage (``"<encoding>; compressedDepth png"``).

    16UC1: the PNG holds millimetres (depth_to_millimetres: 0 for invalid or beyond 65.535 m). 32FC1: the PNG
    holds quantised inverse depth. With ``depth_max`` the quantisation is the transport's own
    (inverse_depth_quantisation): NaN, non-positive depth, depth beyond depth_max and depth nearer than the
    16 bits reach (about 0.15 m) are 0, invalid. Without it, depth_max is the farthest valid depth and A is
    lowered when the nearest valid depth would not fit, so only NaN and non-positive depth are 0. Decoders
    read A and B from the header either way.
    """
    depth = np.asarray(metres, dtype=np.float32)
    if depth.ndim != 2:
        raise ImageError("bad_size", f"compressedDepth needs an (H, W) depth array, got shape {depth.shape}")
    if encoding == "16UC1":
        pixels, params = depth_to_millimetres(depth), (0.0, 0.0)
    elif encoding == "32FC1":
        quant_a, quant_b = inverse_depth_quantisation(depth_max) if depth_max is not None else \
            _fitted_quantisation(depth)
        quant_a, quant_b = float(np.float32(quant_a)), float(np.float32(quant_b))  # as the header stores them
        with np.errstate(divide="ignore", invalid="ignore"):
            values = np.float64(quant_a) / depth.astype(np.float64) + quant_b
        valid = np.isfinite(depth) & (depth > 0) & np.isfinite(values) & (values >= 0.5) & (values < 65535.5)
        pixels = np.where(valid, np.rint(np.where(valid, values, 0.0)), 0.0).astype(np.uint16)
        params = (quant_a, quant_b)
    else:
        raise ImageError("unknown_encoding", f"compressedDepth encoding {clip_repr(encoding)} is not one of "
                         f"{', '.join(DEPTH_ENCODINGS)}")
    ok, png = cv2.imencode(".png", pixels)
    if not ok:
        raise ImageError("encode_error", f"OpenCV could not encode a {pixels.shape[1]}x{pixels.shape[0]} depth PNG")
    msg = CompressedImage(format=f"{encoding}; compressedDepth png")
    msg.header = copy_header(header)
    msg.data = array.array("B", _CONFIG_HEADER.pack(_FORMAT_INV_DEPTH, *params) + png.tobytes())
    return msg
