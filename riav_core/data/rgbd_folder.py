"""Posed RGB-D folders in the ``frame-NNNNNN`` layout (7-Scenes, 3DMatch / SUN3D, the tsdf-fusion samples).

Why: this is how most public posed RGB-D sequences sit on users' disks, so the model can be scored, trained
and replayed on them without an export step. Layout::

    <folder>/camera-intrinsics.txt        3x3 intrinsics in pixels (whitespace separated)
    <folder>/frame-000000.color.jpg|png   8-bit colour
    <folder>/frame-000000.depth.png       uint16 depth in millimetres, 0 = invalid
    <folder>/frame-000000.pose.txt        4x4 camera-to-world in metres

Frames are ordered by their number. Depth follows the project's convention (float32 metres, 0 = invalid;
``datasets.load_depth_png``). A frame whose colour image or depth file repeats the previous kept frame is
skipped, and the skipped frame numbers are reported. Measured on 7-Scenes RedKitchen (1,000 frames): 90
colour images are byte-identical to the one before and 91 depth files are (66 frames repeat both); no colour
image differs from its predecessor by less than 3.7 of 255 levels unless it is identical, and no pose
repeats. Compared with the previous *kept* frame, 91 frames are skipped.

Colour and depth of a Kinect v1 are separate cameras. ``CameraRegistration`` and ``register_depth`` move a
depth map into the colour camera (forward warp with z-buffering) for data whose registration is known or
estimated; without one, depth is taken as registered to colour, which is what the tsdf-fusion samples assume.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from riav_core.text import clip_repr

__all__ = ["INTRINSICS_NAME", "RgbdFolderError", "FrameRange", "RepeatConfig", "CameraRegistration", "RgbdFolder", "is_rgbd_folder",
           "parse_frame_range", "read_rgbd_folder", "read_intrinsics", "read_pose", "check_rigid",
           "register_depth", "load_depth_mm", "registration_to_dict", "registration_from_dict",
           "read_registration", "color_poses"]

INTRINSICS_NAME = "camera-intrinsics.txt"
COLOR_SUFFIXES = (".jpg", ".jpeg", ".png")
_POSE_FILE = re.compile(r"^frame-(\d+)\.pose\.txt$")
RIGID_TOLERANCE = 1e-3  # |R^T R - I| and |last row - [0 0 0 1]|; RedKitchen's poses are within 4e-4


class RgbdFolderError(ValueError):
    """A file of the folder is missing or unusable; the message names it."""


# --------------------------------------------------------------------------------------------------------
# Frame ranges and repeats
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameRange:
    """Half-open range of frame numbers ``[start, end)``; None = open end. Why numbers, not positions: the
    same range then names the same frames whether or not repeats were skipped (train 0:800, score 800:)."""

    start: int | None = None
    end: int | None = None

    def __post_init__(self) -> None:
        if (self.start is not None and self.start < 0) or (self.end is not None and self.end < 0):
            raise ValueError(f"frame range bounds must be >= 0, got {self.start}:{self.end}")
        if self.start is not None and self.end is not None and self.end <= self.start:
            raise ValueError(f"frame range {self.start}:{self.end} is empty")

    def __contains__(self, number: int) -> bool:
        return (self.start is None or number >= self.start) and (self.end is None or number < self.end)

    def __str__(self) -> str:
        return f"{'' if self.start is None else self.start}:{'' if self.end is None else self.end}"


def parse_frame_range(text: str | None) -> FrameRange | None:
    """'START:END', 'START:' or ':END' (frame numbers, END excluded) -> FrameRange; '' or None -> None."""
    if text is None or not str(text).strip():
        return None
    start_text, sep, end_text = str(text).strip().partition(":")
    try:
        if not sep:
            raise ValueError
        start = int(start_text) if start_text.strip() else None
        end = int(end_text) if end_text.strip() else None
    except ValueError:
        raise ValueError(f"frame range must be START:END (frame numbers), got {clip_repr(text)}") from None
    return FrameRange(start, end)


@dataclass(frozen=True)
class RepeatConfig:
    """When a frame counts as a repeat of the previous kept frame (and is skipped)."""

    #: Mean absolute colour difference (8-bit levels, on the quarter-size decode) at or below which two
    #: colour images count as the same picture; byte-identical files are repeats without decoding. None = bytes only.
    color_tolerance: float | None = 1.0
    #: A depth file byte-identical to the previous kept one is a repeat too (a stale depth map).
    depth: bool = True


# --------------------------------------------------------------------------------------------------------
# Small files
# --------------------------------------------------------------------------------------------------------


def _read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=1).reshape(-1)
    except (OSError, ValueError) as err:
        raise RgbdFolderError(f"{path}: cannot read the {what}: {clip_repr(str(err))}") from None
    if values.size != shape[0] * shape[1]:
        raise RgbdFolderError(f"{path}: the {what} needs {shape[0] * shape[1]} numbers, the file has {values.size}")
    matrix = values.reshape(shape)
    if not np.all(np.isfinite(matrix)):
        raise RgbdFolderError(f"{path}: the {what} contains NaN or inf")
    return matrix


def read_intrinsics(path: str | Path) -> np.ndarray:
    """3x3 pinhole K (fx, fy > 0, last row 0 0 1) from a text file."""
    path = Path(path)
    K = _read_matrix(path, (3, 3), "intrinsics")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], (0.0, 0.0, 1.0))):
        raise RgbdFolderError(f"{path}: not a pinhole intrinsics matrix (fx, fy > 0, last row 0 0 1)")
    return K


def check_rigid(T: np.ndarray, tolerance: float = RIGID_TOLERANCE) -> str | None:
    """Why ``T`` is not a finite rigid 4x4 transform (R orthonormal, det +1, last row 0 0 0 1), or None."""
    if not np.all(np.isfinite(T)):
        return "contains NaN or inf"
    if np.max(np.abs(T[3] - (0.0, 0.0, 0.0, 1.0))) > tolerance:
        return "last row is not 0 0 0 1"
    R = T[:3, :3]
    if np.max(np.abs(R.T @ R - np.eye(3))) > tolerance or np.linalg.det(R) <= 0.0:
        return "rotation block is not orthonormal with determinant +1"
    return None


def read_pose(path: str | Path) -> np.ndarray:
    """4x4 camera-to-world (metres) from a text file; a non-finite or non-rigid one is an error naming the file."""
    path = Path(path)
    T = _read_matrix(path, (4, 4), "pose")
    problem = check_rigid(T)
    if problem is not None:
        raise RgbdFolderError(f"{path}: the pose is not a rigid camera-to-world transform: {problem}")
    return T


# --------------------------------------------------------------------------------------------------------
# Registration of depth into the colour camera
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraRegistration:
    """How the depth camera sees the scene relative to the colour camera.

    ``color_from_depth`` maps a point in depth-camera coordinates (metres, OpenCV optical axes) to colour-camera
    coordinates; ``color_size`` is the colour image (width, height), default: the depth map's size.
    """

    color_K: np.ndarray = field(repr=False)
    depth_K: np.ndarray = field(repr=False)
    color_from_depth: np.ndarray = field(repr=False)
    color_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        for name, shape in (("color_K", (3, 3)), ("depth_K", (3, 3)), ("color_from_depth", (4, 4))):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"CameraRegistration.{name} must be {shape[0]}x{shape[1]}, got {value.shape}")
            object.__setattr__(self, name, value)
        problem = check_rigid(self.color_from_depth)
        if problem is not None:
            raise ValueError(f"CameraRegistration.color_from_depth is not rigid: {problem}")


def register_depth(depth: np.ndarray, registration: CameraRegistration) -> np.ndarray:
    """Depth map of the depth camera (metres, 0 or non-finite = invalid) as seen by the colour camera.

    Every valid depth pixel is back-projected with ``depth_K``, moved by ``color_from_depth``, projected with
    ``color_K`` and written to the nearest colour pixel; where several land on one pixel the nearest (smallest
    colour-camera z) wins. Colour pixels nothing lands on stay 0 (invalid), as do points behind the camera.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D map, got shape {depth.shape}")
    width, height = registration.color_size or (depth.shape[1], depth.shape[0])
    out = np.zeros((height, width), dtype=np.float32)
    rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0))
    if rows.size == 0:
        return out
    z = depth[rows, cols].astype(np.float64)
    Kd = registration.depth_K
    points = np.stack([(cols - Kd[0, 2]) / Kd[0, 0] * z, (rows - Kd[1, 2]) / Kd[1, 1] * z, z])
    M = registration.color_from_depth
    points = M[:3, :3] @ points + M[:3, 3:4]
    in_front = points[2] > 1e-6
    points = points[:, in_front]
    Kc = registration.color_K
    u = np.rint(Kc[0, 0] * points[0] / points[2] + Kc[0, 2])
    v = np.rint(Kc[1, 1] * points[1] / points[2] + Kc[1, 2])
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    target = (v[inside] * width + u[inside]).astype(np.int64)
    z_color = points[2, inside]
    order = np.lexsort((z_color, target))  # by pixel, nearest first
    target, z_color = target[order], z_color[order]
    first = np.ones(target.size, dtype=bool)
    first[1:] = target[1:] != target[:-1]
    out.reshape(-1)[target[first]] = z_color[first]
    return out


REGISTRATION_KEYS = ("color_K", "depth_K", "color_from_depth", "color_size")


def registration_to_dict(registration: CameraRegistration) -> dict:
    """The JSON-ready form of a registration (matrices as nested lists, color_size [width, height] or None)."""
    return {"color_K": registration.color_K.tolist(), "depth_K": registration.depth_K.tolist(),
            "color_from_depth": registration.color_from_depth.tolist(),
            "color_size": None if registration.color_size is None else list(registration.color_size)}


def registration_from_dict(record: dict) -> CameraRegistration:
    """A registration from ``registration_to_dict``'s form; other keys (a fit's report) are ignored."""
    if not isinstance(record, dict):
        raise ValueError(f"a registration must be a JSON object, got {type(record).__name__}")
    missing = [key for key in REGISTRATION_KEYS[:3] if key not in record]
    if missing:
        raise ValueError(f"the registration lacks {', '.join(missing)}")
    try:
        matrices = {key: np.asarray(record[key], dtype=np.float64) for key in REGISTRATION_KEYS[:3]}
    except (TypeError, ValueError):
        raise ValueError("the registration's color_K, depth_K and color_from_depth must be numeric matrices") from None
    for key, value in matrices.items():
        if not np.all(np.isfinite(value)):
            raise ValueError(f"the registration's {key} contains NaN or inf")
    size = record.get("color_size")
    if size is not None:
        if (not isinstance(size, (list, tuple)) or len(size) != 2
                or not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in size)):
            raise ValueError(f"the registration's color_size must be [width, height], got {clip_repr(size)}")
        size = (int(size[0]), int(size[1]))
    return CameraRegistration(color_size=size, **matrices)


def read_registration(path: str | Path) -> CameraRegistration:
    """A registration JSON file (as written by ``riav-fit-registration``); an unusable one names the file."""
    path = Path(path)
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RgbdFolderError(f"{path}: cannot read the registration: {clip_repr(str(err))}") from None
    try:
        return registration_from_dict(record)
    except ValueError as err:
        raise RgbdFolderError(f"{path}: {err}") from None  # messages of bounded size (input clipped)


def color_poses(depth_cam_to_world: np.ndarray, registration: CameraRegistration) -> np.ndarray:
    """Colour camera-to-world [N,4,4] of depth camera-to-world poses: pose_depth @ inv(color_from_depth)."""
    return depth_cam_to_world @ np.linalg.inv(registration.color_from_depth)


# --------------------------------------------------------------------------------------------------------
# The folder
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RgbdFolder:
    """File index of one folder after range selection and repeat skipping; pixels are read lazily."""

    name: str
    root: Path
    frame_numbers: tuple[int, ...]
    color_paths: tuple[Path, ...]
    depth_paths: tuple[Path, ...] | None  # None when the folder has no depth files
    cam_to_world: np.ndarray = field(repr=False)  # [N,4,4] metres; the colour camera's when registered
    K: np.ndarray = field(repr=False)  # [3,3] of the colour images as stored
    skipped_repeats: tuple[int, ...] = ()  # frame numbers dropped as repeats
    registration: CameraRegistration | None = None  # applied to depth by load_depth

    def __len__(self) -> int:
        return len(self.frame_numbers)

    def load_depth(self, index: int) -> np.ndarray:
        """Depth of kept frame ``index`` in float32 metres (0 = invalid), in the colour camera if registered."""
        if self.depth_paths is None:
            raise FileNotFoundError(f"{self.root} has no depth files")
        depth = load_depth_mm(self.depth_paths[index]).astype(np.float32) / 1000.0
        return depth if self.registration is None else register_depth(depth, self.registration)


def load_depth_mm(path: str | Path) -> np.ndarray:
    """The uint16 millimetre values of a depth PNG, unchanged (0 = invalid)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise RgbdFolderError(f"{path}: not a readable image")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise RgbdFolderError(f"{path}: depth must be a 16-bit single-channel PNG, got {raw.dtype} x{raw.shape[2:] or 1}")
    return raw


def is_rgbd_folder(path: str | Path) -> bool:
    """True when ``path`` holds camera-intrinsics.txt and at least one frame-NNNNNN.pose.txt."""
    path = Path(path)
    return (path / INTRINSICS_NAME).is_file() and any(_POSE_FILE.match(p.name) for p in path.glob("frame-*.pose.txt"))


def _color_path(root: Path, stem: str) -> Path | None:
    for suffix in COLOR_SUFFIXES:
        candidate = root / f"{stem}.color{suffix}"
        if candidate.is_file():
            return candidate
    return None


def _small_colour(data: bytes, path: Path) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_REDUCED_COLOR_4)
    if image is None:
        raise RgbdFolderError(f"{path}: not a readable colour image")
    return image.astype(np.int16)


def _digest(path: Path) -> bytes:
    return hashlib.blake2b(path.read_bytes(), digest_size=16).digest()


def _skip_repeats(colors: Sequence[Path], depths: Sequence[Path] | None, config: RepeatConfig) -> list[bool]:
    """Keep flags: False for a frame whose colour (or depth) repeats the previous kept frame's."""
    keep: list[bool] = []
    kept_color: tuple[bytes, np.ndarray | None] | None = None
    kept_depth: bytes | None = None
    for index, color_path in enumerate(colors):
        data = color_path.read_bytes()
        digest = hashlib.blake2b(data, digest_size=16).digest()
        small = _small_colour(data, color_path) if config.color_tolerance is not None else None
        depth_digest = _digest(depths[index]) if depths is not None and config.depth else None
        repeat = False
        if kept_color is not None:
            repeat = digest == kept_color[0]
            if not repeat and small is not None and kept_color[1] is not None and small.shape == kept_color[1].shape:
                repeat = float(np.mean(np.abs(small - kept_color[1]))) <= config.color_tolerance
            repeat = repeat or (depth_digest is not None and depth_digest == kept_depth)
        keep.append(not repeat)
        if not repeat:
            kept_color, kept_depth = (digest, small), depth_digest
    return keep


def read_rgbd_folder(root: str | Path, frames: FrameRange | None = None,
                     repeats: RepeatConfig | None = RepeatConfig(), color_intrinsics: np.ndarray | None = None,
                     registration: CameraRegistration | None = None) -> RgbdFolder:
    """Index a ``frame-NNNNNN`` folder: frames in ``frames``, repeats skipped (``repeats=None`` keeps all).

    K is ``registration.color_K`` when a registration is given, else ``color_intrinsics``, else the folder's
    camera-intrinsics.txt. With a registration the pose files are taken as depth-camera poses (KinectFusion
    tracks the depth camera) and ``cam_to_world`` holds the colour camera's, ``pose @ inv(color_from_depth)``,
    so K, poses and (registered) depth all describe the colour images. Raises RgbdFolderError naming the first
    missing or unusable file.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder")
    numbered = sorted((int(m.group(1)), p) for p in root.glob("frame-*.pose.txt") if (m := _POSE_FILE.match(p.name)))
    numbered = [(n, p) for n, p in numbered if frames is None or n in frames]
    if not numbered:
        raise RgbdFolderError(f"{root}: no frame-NNNNNN.pose.txt files" + (f" in frames {frames}" if frames else ""))
    stems = [p.name[: -len(".pose.txt")] for _, p in numbered]
    colors = []
    for stem in stems:
        color = _color_path(root, stem)
        if color is None:
            raise RgbdFolderError(f"{root / stem}.color.jpg: missing (no .color.jpg/.jpeg/.png for this pose)")
        colors.append(color)
    depth_files = [root / f"{stem}.depth.png" for stem in stems]
    present = [p.is_file() for p in depth_files]
    if any(present) and not all(present):
        raise RgbdFolderError(f"{depth_files[present.index(False)]}: missing ({present.count(False)} frames without depth)")
    depths = depth_files if all(present) else None
    poses = np.stack([read_pose(p) for _, p in numbered])
    if registration is not None:
        K = registration.color_K
        poses = color_poses(poses, registration)  # the pose files track the depth camera
    elif color_intrinsics is not None:
        K = np.asarray(color_intrinsics, dtype=np.float64).reshape(3, 3)
    else:
        K = read_intrinsics(root / INTRINSICS_NAME)
    keep = _skip_repeats(colors, depths, repeats) if repeats is not None else [True] * len(colors)
    numbers = [n for n, _ in numbered]
    return RgbdFolder(
        name=root.name, root=root,
        frame_numbers=tuple(n for n, k in zip(numbers, keep) if k),
        color_paths=tuple(p for p, k in zip(colors, keep) if k),
        depth_paths=None if depths is None else tuple(p for p, k in zip(depths, keep) if k),
        cam_to_world=poses[np.asarray(keep, dtype=bool)], K=K,
        skipped_repeats=tuple(n for n, k in zip(numbers, keep) if not k), registration=registration,
    )
