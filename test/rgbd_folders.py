"""Tiny frame-NNNNNN RGB-D folders written by the tests themselves (the real sequences are not in CI)."""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

FX, CX, CY = 40.0, 23.5, 17.5  # pixels, for 48x36 images
K = np.array([[FX, 0.0, CX], [0.0, FX, CY], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 48, 36


def pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    """Camera-to-world: a camera at (x, 0, 0) turned by ``yaw_deg`` about its y axis."""
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]]
    T[0, 3] = x
    return T


def depth_mm(index: int) -> np.ndarray:
    """A distinct uint16 depth map per frame (1.2-2.4 m), with a block of invalid zeros."""
    rng = np.random.default_rng(100 + index)
    depth = rng.integers(1200, 2400, size=(HEIGHT, WIDTH), dtype=np.uint16)
    depth[:5, :7] = 0
    return depth


def colour(index: int) -> np.ndarray:
    return np.random.default_rng(index).integers(0, 256, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)


def write_folder(root: Path, count: int = 6, step_m: float = 0.04, repeat_of: dict[int, int] | None = None,
                 suffix: str = ".png") -> Path:
    """Frames 0..count-1 moving ``step_m`` along x; ``repeat_of[i] = j`` copies frame j's colour and depth
    files byte for byte into frame i (a repeated frame) while frame i keeps its own pose."""
    root.mkdir(parents=True, exist_ok=True)
    np.savetxt(root / "camera-intrinsics.txt", K)
    repeat_of = repeat_of or {}
    for i in reversed(range(count)):  # written out of order: the reader must sort
        stem = root / f"frame-{i:06d}"
        np.savetxt(f"{stem}.pose.txt", pose(i * step_m, 0.3 * i))
        if i in repeat_of:
            continue
        cv2.imwrite(f"{stem}.color{suffix}", colour(i))
        cv2.imwrite(f"{stem}.depth.png", depth_mm(i))
    for i, j in repeat_of.items():
        shutil.copyfile(root / f"frame-{j:06d}.color{suffix}", root / f"frame-{i:06d}.color{suffix}")
        shutil.copyfile(root / f"frame-{j:06d}.depth.png", root / f"frame-{i:06d}.depth.png")
    return root
