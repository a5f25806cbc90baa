"""Estimate a colour camera's intrinsics and its offset from the depth camera by photometric reprojection.

Why: in Kinect v1 recordings (7-Scenes) the depth maps, their intrinsics and the tracked poses belong to the
depth camera; the colour camera beside it has its own focal length and sits a few centimetres away, and the
datasets do not ship that calibration. Scoring or training against unregistered depth then mixes geometry
error into depth error. The data itself pins both down: a depth pixel of frame i, carried through the depth
poses into frame j, must show the same surface in colour image i and colour image j. Only the right colour K
and the right ``color_from_depth`` make that true for many pairs at once.

For a pair (i, j) a depth point p (depth camera i, back-projected with depth_K) goes to
``color_from_depth @ p`` in colour camera i and to ``color_from_depth @ inv(T_j) @ T_i @ p`` in colour camera
j (T = depth camera-to-world); both are projected with the colour K and the two grayscale images are sampled
there (``grid_sample``, differentiable). Exposure changes between frames (KinectFusion recordings have
auto-exposure) are removed by comparing locally normalised intensity (local mean subtracted, divided by the
local contrast); the difference is scored with a Charbonnier penalty. Points hidden in frame j (depth j at
their projection is nearer) or outside an image do not count. Adam minimises the loss coarse to fine
(blurred images first, which widens the basin for a focal length off by 10 %).

Everything here is torch/NumPy; ``python -m riav_core.data.registration_fit FOLDER -o registration.json`` (or
``riav-fit-registration``) runs the fit on a frame-NNNNNN folder and writes the JSON that
``rgbd_folder.read_registration`` loads.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from riav_core.atomic_file import write_bytes_atomically
from riav_core.data import rgbd_folder
from riav_core.text import clip_repr

__all__ = ["FitConfig", "PairConfig", "FitResult", "RegistrationFrames", "choose_pairs", "fit_registration",
           "pair_loss", "load_frames", "fit_folder", "write_fit", "main"]


@dataclass(frozen=True)
class PairConfig:
    """How frame pairs are chosen: frame j is the first after i that moved enough, within ``max_gap`` frames."""

    min_translation_m: float = 0.25
    min_rotation_deg: float = 15.0
    max_gap: int = 45


@dataclass(frozen=True)
class FitConfig:
    """Optimisation settings; the defaults suit 640x480 Kinect frames fitted at half resolution."""

    scale: int = 2  # images are compared at 1/scale of their size (depth points stay at full-resolution pixels)
    points_per_pair: int = 6000
    #: (blur sigma in fit pixels, Adam iterations) per stage, coarse to fine
    stages: tuple[tuple[float, int], ...] = ((4.0, 120), (2.0, 120), (1.0, 120))
    learning_rate: float = 0.05
    refine_iterations: int = 60  # L-BFGS iterations at the finest stage after Adam (0 = none)
    fit_principal_point: bool = False
    same_focal: bool = False  # fit one focal length for x and y
    occlusion_tolerance: float = 0.05  # relative depth difference in frame j above which a point counts as hidden
    contrast_floor: float = 0.02  # local intensity std (0..1 scale) below which contrast is not amplified
    charbonnier_eps: float = 0.1
    max_depth_m: float = 10.0
    seed: int = 0


# Parameter units: one unit of the optimiser moves about a pixel or two, so one learning rate suits all.
_FOCAL_UNIT_PX = 10.0
_CENTRE_UNIT_PX = 2.0
_ROTATION_UNIT_RAD = 0.005
_TRANSLATION_UNIT_M = 0.005


@dataclass
class RegistrationFrames:
    """What the fit needs of a recording: grayscale images [N,H,W] in 0..1, depth [N,H,W] metres (0 =
    invalid), depth camera-to-world [N,4,4] and the depth intrinsics. Colour and depth share one size."""

    gray: np.ndarray
    depth: np.ndarray
    cam_to_world: np.ndarray
    depth_K: np.ndarray
    frame_numbers: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.gray.shape != self.depth.shape or self.gray.ndim != 3:
            raise ValueError(f"gray {self.gray.shape} and depth {self.depth.shape} must both be [N,H,W]")
        if self.cam_to_world.shape != (self.gray.shape[0], 4, 4):
            raise ValueError(f"cam_to_world must be [{self.gray.shape[0]},4,4], got {self.cam_to_world.shape}")
        if not self.frame_numbers:
            self.frame_numbers = tuple(range(self.gray.shape[0]))


@dataclass
class FitResult:
    """The fitted registration, the loss with the initial and the fitted values, and the pairs used."""

    registration: rgbd_folder.CameraRegistration
    loss_before: float
    loss_after: float
    pairs: list[tuple[int, int]]
    history: list[float] = field(default_factory=list)


# --------------------------------------------------------------------------------------------------------
# Pairs
# --------------------------------------------------------------------------------------------------------


def _rotation_angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def choose_pairs(cam_to_world: np.ndarray, count: int, config: PairConfig = PairConfig()) -> list[tuple[int, int]]:
    """Up to ``count`` pairs (i, j) of indices, i spread evenly over the sequence, j the first later frame that
    moved at least ``min_translation_m`` or turned ``min_rotation_deg`` (frames without such a partner within
    ``max_gap`` are passed over). Why enough baseline: a focal length or an offset shows only through parallax
    and rotation between the two views."""
    n = cam_to_world.shape[0]
    pairs: list[tuple[int, int]] = []
    if count <= 0 or n < 2:
        return pairs
    for i in np.linspace(0, n - 2, num=min(count, n - 1)).round().astype(int):
        for j in range(i + 1, min(n, i + 1 + config.max_gap)):
            relative = np.linalg.inv(cam_to_world[i]) @ cam_to_world[j]
            moved = float(np.linalg.norm(relative[:3, 3])) >= config.min_translation_m
            if moved or _rotation_angle_deg(relative[:3, :3]) >= config.min_rotation_deg:
                pairs.append((int(i), int(j)))
                break
    return pairs


# --------------------------------------------------------------------------------------------------------
# Geometry of the parameters
# --------------------------------------------------------------------------------------------------------


def _rotation_matrix(rotvec: Tensor) -> Tensor:
    """Rodrigues' formula, differentiable at zero (the first-order terms carry the gradient there)."""
    theta2 = (rotvec * rotvec).sum()
    theta = torch.sqrt(theta2 + 1e-24)
    zero = rotvec.new_zeros(())
    wx = torch.stack([torch.stack([zero, -rotvec[2], rotvec[1]]),
                      torch.stack([rotvec[2], zero, -rotvec[0]]),
                      torch.stack([-rotvec[1], rotvec[0], zero])])
    small = theta2 < 1e-12
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta2 + 1e-24))
    return torch.eye(3, dtype=rotvec.dtype) + a * wx + b * (wx @ wx)


def _rotvec_of(R: np.ndarray) -> np.ndarray:
    """Axis-angle of a rotation matrix (the inverse of _rotation_matrix) via OpenCV's Rodrigues."""
    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].reshape(3)


class _Parameters(torch.nn.Module):
    """Colour fx, fy, cx, cy and color_from_depth as offsets from their initial values, in optimiser units."""

    def __init__(self, color_K: np.ndarray, color_from_depth: np.ndarray, config: FitConfig) -> None:
        super().__init__()
        self.K0 = torch.as_tensor(color_K, dtype=torch.float64)
        self.rotvec0 = torch.as_tensor(_rotvec_of(color_from_depth[:3, :3]), dtype=torch.float64)
        self.t0 = torch.as_tensor(color_from_depth[:3, 3], dtype=torch.float64)
        self.config = config
        self.focal = torch.nn.Parameter(torch.zeros(1 if config.same_focal else 2, dtype=torch.float64))
        self.centre = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64), requires_grad=config.fit_principal_point)
        self.rotation = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
        self.translation = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))

    def intrinsics(self) -> Tensor:
        focal = self.focal.expand(2) * _FOCAL_UNIT_PX
        centre = self.centre * _CENTRE_UNIT_PX
        fx, fy = self.K0[0, 0] + focal[0], self.K0[1, 1] + focal[1]
        cx, cy = self.K0[0, 2] + centre[0], self.K0[1, 2] + centre[1]
        zero, one = fx.new_zeros(()), fx.new_ones(())
        return torch.stack([torch.stack([fx, zero, cx]), torch.stack([zero, fy, cy]), torch.stack([zero, zero, one])])

    def color_from_depth(self) -> Tensor:
        R = _rotation_matrix(self.rotvec0 + self.rotation * _ROTATION_UNIT_RAD)
        t = self.t0 + self.translation * _TRANSLATION_UNIT_M
        bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
        return torch.cat([torch.cat([R, t[:, None]], dim=1), bottom])


# --------------------------------------------------------------------------------------------------------
# Prepared pairs and the loss
# --------------------------------------------------------------------------------------------------------


@dataclass
class _PreparedPairs:
    """Per pair: depth points in depth camera i [P,M,3], the transform depth i -> depth j [P,4,4], a validity
    weight [P,M] (visible in depth j) and the frame indices of both images."""

    points: Tensor
    j_from_i: Tensor
    weight: Tensor
    first: Tensor
    second: Tensor
    full_size: tuple[int, int]  # (width, height) of the pixel grid K refers to


def _backproject(depth: np.ndarray, rows: np.ndarray, cols: np.ndarray, K: np.ndarray) -> np.ndarray:
    z = depth[rows, cols].astype(np.float64)
    return np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=-1)


def _prepare(frames: RegistrationFrames, pairs: Sequence[tuple[int, int]], config: FitConfig) -> _PreparedPairs:
    """Sample depth points of each first frame that the second frame's depth camera sees too (depth cameras
    only: this does not depend on the parameters, so it is done once)."""
    rng = np.random.default_rng(config.seed)
    height, width = frames.depth.shape[1:]
    Kd = frames.depth_K
    points, transforms, weights = [], [], []
    for i, j in pairs:
        depth_i, depth_j = frames.depth[i], frames.depth[j]
        rows, cols = np.nonzero(np.isfinite(depth_i) & (depth_i > 0) & (depth_i < config.max_depth_m))
        chosen = rng.choice(rows.size, size=min(config.points_per_pair, rows.size), replace=False) \
            if rows.size else np.zeros(0, dtype=np.int64)
        p = _backproject(depth_i, rows[chosen], cols[chosen], Kd)
        j_from_i = np.linalg.inv(frames.cam_to_world[j]) @ frames.cam_to_world[i]
        q = p @ j_from_i[:3, :3].T + j_from_i[:3, 3]
        visible = q[:, 2] > 1e-3
        safe_z = np.where(visible, q[:, 2], 1.0)
        u = np.rint(Kd[0, 0] * q[:, 0] / safe_z + Kd[0, 2]).astype(np.int64)
        v = np.rint(Kd[1, 1] * q[:, 1] / safe_z + Kd[1, 2]).astype(np.int64)
        visible &= (u >= 0) & (u < width) & (v >= 0) & (v < height)
        seen = np.zeros_like(safe_z)
        seen[visible] = depth_j[v[visible], u[visible]]
        # Hidden: depth j sees something clearly nearer; a hole in depth j (0) gives no evidence, kept.
        visible &= (seen <= 0) | (seen > safe_z * (1.0 - config.occlusion_tolerance))
        padded = np.zeros((config.points_per_pair, 3))
        padded[: p.shape[0]] = p
        padded[p.shape[0]:, 2] = 1.0  # placeholders, weight 0
        weight = np.zeros(config.points_per_pair)
        weight[: p.shape[0]] = visible
        points.append(padded)
        transforms.append(j_from_i)
        weights.append(weight)
    first = torch.as_tensor([i for i, _ in pairs], dtype=torch.long)
    second = torch.as_tensor([j for _, j in pairs], dtype=torch.long)
    return _PreparedPairs(torch.as_tensor(np.stack(points)), torch.as_tensor(np.stack(transforms)),
                          torch.as_tensor(np.stack(weights)), first, second, (width, height))


def _colour_visibility(frames: RegistrationFrames, prepared: _PreparedPairs, K: np.ndarray, M: np.ndarray,
                       config: FitConfig) -> Tensor:
    """[P,M] 1 where a point is the nearest surface in both colour cameras under the current estimate.

    Why: the colour camera sits a few centimetres beside the depth camera, so along depth edges it sees
    surfaces the depth camera does not (and the other way round); such points compare different surfaces
    and, always lying on the same side of edges, would pull the offset. Each frame's depth is registered
    into its colour camera (z-buffered) and a point counts only where that registered depth is not clearly
    nearer than the point itself. Not differentiable: refreshed at the start of each stage.
    """
    width, height = prepared.full_size
    registration = rgbd_folder.CameraRegistration(color_K=K, depth_K=frames.depth_K, color_from_depth=M,
                                                  color_size=(width, height))
    needed = sorted(set(prepared.first.tolist()) | set(prepared.second.tolist()))
    registered = {f: rgbd_folder.register_depth(frames.depth[f], registration) for f in needed}
    points = prepared.points.numpy()
    j_from_i = prepared.j_from_i.numpy()
    out = np.zeros(points.shape[:2])
    for pair in range(points.shape[0]):
        ok = np.ones(points.shape[1], dtype=bool)
        in_depth_j = points[pair] @ j_from_i[pair, :3, :3].T + j_from_i[pair, :3, 3]
        for frame, camera_points in ((int(prepared.first[pair]), points[pair]), (int(prepared.second[pair]), in_depth_j)):
            q = camera_points @ M[:3, :3].T + M[:3, 3]
            z = np.where(q[:, 2] > 1e-3, q[:, 2], np.inf)
            u = np.rint(K[0, 0] * q[:, 0] / z + K[0, 2])
            v = np.rint(K[1, 1] * q[:, 1] / z + K[1, 2])
            inside = np.isfinite(z) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
            seen = np.zeros_like(z)
            seen[inside] = registered[frame][v[inside].astype(np.int64), u[inside].astype(np.int64)]
            ok &= inside & ((seen <= 0) | (seen > z * (1.0 - config.occlusion_tolerance)))
        out[pair] = ok
    return torch.as_tensor(out)


def _normalised_images(gray: np.ndarray, sigma: float, config: FitConfig) -> Tensor:
    """Blurred, locally normalised images at fit resolution [N,1,h,w]: (I - local mean) / local contrast."""
    out = []
    for image in gray:
        small = image.astype(np.float32)
        if config.scale > 1:
            small = cv2.resize(small, (image.shape[1] // config.scale, image.shape[0] // config.scale),
                               interpolation=cv2.INTER_AREA)
        blurred = cv2.GaussianBlur(small, (0, 0), sigma) if sigma > 0 else small
        window = 3.0 * max(sigma, 1.0) + 2.0
        mean = cv2.GaussianBlur(blurred, (0, 0), window)
        var = np.maximum(cv2.GaussianBlur(blurred * blurred, (0, 0), window) - mean * mean, 0.0)
        out.append((blurred - mean) / np.sqrt(var + config.contrast_floor ** 2))
    return torch.as_tensor(np.stack(out))[:, None].to(torch.float32)


def _sample(images: Tensor, index: Tensor, points: Tensor, K: Tensor, full_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Intensity of images[index] at the projection of camera points [P,M,3]; returns (values, inside) [P,M]."""
    width, height = full_size
    z = points[..., 2]
    in_front = z > 1e-3
    z = torch.where(in_front, z, torch.ones_like(z))
    u = K[0, 0] * points[..., 0] / z + K[0, 2]
    v = K[1, 1] * points[..., 1] / z + K[1, 2]
    # Pixel centres at integer coordinates of the full-resolution grid; align_corners=False matches that
    # for any downsampled copy of the image.
    grid = torch.stack([(u + 0.5) / width * 2.0 - 1.0, (v + 0.5) / height * 2.0 - 1.0], dim=-1)
    inside = in_front & (grid.abs() < 1.0).all(dim=-1)
    values = F.grid_sample(images[index], grid[:, :, None].to(images.dtype), mode="bilinear",
                           padding_mode="border", align_corners=False)[:, 0, :, 0]
    return values.to(points.dtype), inside


def _loss(images: Tensor, prepared: _PreparedPairs, K: Tensor, color_from_depth: Tensor, eps: float,
          visible: Tensor | None = None) -> Tensor:
    R, t = color_from_depth[:3, :3], color_from_depth[:3, 3]
    in_color_i = prepared.points @ R.T + t
    in_depth_j = prepared.points @ prepared.j_from_i[:, :3, :3].transpose(1, 2) + prepared.j_from_i[:, None, :3, 3]
    in_color_j = in_depth_j @ R.T + t
    a, inside_a = _sample(images, prepared.first, in_color_i, K, prepared.full_size)
    b, inside_b = _sample(images, prepared.second, in_color_j, K, prepared.full_size)
    weight = prepared.weight * (inside_a & inside_b) * (1.0 if visible is None else visible)
    penalty = torch.sqrt((a - b) ** 2 + eps * eps) - eps
    return (penalty * weight).sum() / weight.sum().clamp_min(1.0)


def pair_loss(frames: RegistrationFrames, pairs: Sequence[tuple[int, int]],
              registration: rgbd_folder.CameraRegistration, config: FitConfig = FitConfig(),
              sigma: float | None = None) -> float:
    """Photometric reprojection loss of ``registration`` over ``pairs`` at blur ``sigma`` (default: the
    finest stage's), e.g. to compare fx=585 with a fitted value on pairs the fit did not use."""
    if not pairs:
        raise ValueError("no frame pairs to score")
    prepared = _prepare(frames, pairs, config)
    images = _normalised_images(frames.gray, config.stages[-1][0] if sigma is None else sigma, config)
    visible = _colour_visibility(frames, prepared, registration.color_K, registration.color_from_depth, config)
    with torch.no_grad():
        return float(_loss(images, prepared, torch.as_tensor(registration.color_K, dtype=torch.float64),
                           torch.as_tensor(registration.color_from_depth, dtype=torch.float64), config.charbonnier_eps,
                           visible))


def fit_registration(frames: RegistrationFrames, pairs: Sequence[tuple[int, int]], initial_color_K: np.ndarray,
                     initial_color_from_depth: np.ndarray | None = None, config: FitConfig = FitConfig(),
                     log=None) -> FitResult:
    """Fit colour K (fx, fy; cx, cy with ``fit_principal_point``) and ``color_from_depth`` to ``pairs``.

    ``loss_before``/``loss_after`` are the finest stage's loss at the initial and the fitted values.
    """
    pairs = [(int(i), int(j)) for i, j in pairs]
    if not pairs:
        raise ValueError("no frame pairs to fit (the recording needs frames that moved; see PairConfig)")
    M0 = np.eye(4) if initial_color_from_depth is None else np.asarray(initial_color_from_depth, dtype=np.float64)
    params = _Parameters(np.asarray(initial_color_K, dtype=np.float64), M0, config)
    prepared = _prepare(frames, pairs, config)
    if float(prepared.weight.sum()) == 0.0:
        raise ValueError("no depth point of the first frames is seen by the second frames' depth cameras")
    trainable = [p for p in params.parameters() if p.requires_grad]
    history: list[float] = []
    finest = _normalised_images(frames.gray, config.stages[-1][0], config)
    def log_state(what: str) -> None:
        K = params.intrinsics().detach().numpy()
        t = params.color_from_depth().detach().numpy()[:3, 3]
        log(f"{what}: loss {history[-1]:.5f}, fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f}, "
            f"t {np.round(t * 1000, 1).tolist()} mm")

    def current() -> tuple[Tensor, Tensor, Tensor]:
        K, M = params.intrinsics(), params.color_from_depth()
        return K, M, _colour_visibility(frames, prepared, K.detach().numpy(), M.detach().numpy(), config)

    with torch.no_grad():
        loss_before = float(_loss(finest, prepared, *current()[:2], config.charbonnier_eps, current()[2]))
    for stage, (sigma, iterations) in enumerate(config.stages):
        images = finest if stage == len(config.stages) - 1 else _normalised_images(frames.gray, sigma, config)
        with torch.no_grad():
            visible = current()[2]
        optimiser = torch.optim.Adam(trainable, lr=config.learning_rate)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=max(iterations, 1), eta_min=0.05 * config.learning_rate)
        for _ in range(iterations):
            optimiser.zero_grad()
            loss = _loss(images, prepared, params.intrinsics(), params.color_from_depth(), config.charbonnier_eps,
                         visible)
            loss.backward()
            optimiser.step()
            schedule.step()
            history.append(float(loss.detach()))
        if log is not None:
            log_state(f"stage sigma={sigma:g}")
    if config.refine_iterations > 0:  # the valley along focal length and depth offset is long and flat:
        with torch.no_grad():          # a quasi-Newton polish reaches its floor where Adam dithers
            visible = current()[2]
        refine = torch.optim.LBFGS(trainable, lr=1.0, max_iter=config.refine_iterations, history_size=20,
                                   tolerance_grad=1e-9, tolerance_change=1e-12, line_search_fn="strong_wolfe")

        def closure() -> Tensor:
            refine.zero_grad()
            value = _loss(finest, prepared, params.intrinsics(), params.color_from_depth(), config.charbonnier_eps,
                          visible)
            value.backward()
            return value

        history.append(float(refine.step(closure).detach()))
        if log is not None:
            log_state("refinement")
    with torch.no_grad():
        K, M, visible = current()
        loss_after = float(_loss(finest, prepared, K, M, config.charbonnier_eps, visible))
    M_np = M.numpy().copy()
    M_np[:3, :3] = _orthonormal(M_np[:3, :3])
    height, width = frames.gray.shape[1:]
    registration = rgbd_folder.CameraRegistration(color_K=K.numpy().copy(), depth_K=frames.depth_K,
                                                  color_from_depth=M_np, color_size=(width, height))
    return FitResult(registration, loss_before, loss_after, pairs, history)


def _orthonormal(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


# --------------------------------------------------------------------------------------------------------
# Folders, JSON and the command
# --------------------------------------------------------------------------------------------------------


def _gray(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise rgbd_folder.RgbdFolderError(f"{path}: not a readable colour image")
    return image.astype(np.float32) / 255.0


def load_frames(folder: rgbd_folder.RgbdFolder, indices: Sequence[int]) -> tuple[RegistrationFrames, dict[int, int]]:
    """Grayscale, unregistered depth and depth poses of the kept frames ``indices`` of an (unregistered)
    folder; also the map from folder index to position in the returned frames."""
    if folder.depth_paths is None:
        raise rgbd_folder.RgbdFolderError(f"{folder.root} has no depth files; the fit needs depth")
    if folder.registration is not None:
        raise ValueError("load_frames needs the folder as recorded (read it without a registration)")
    order = sorted(set(int(i) for i in indices))
    gray = np.stack([_gray(folder.color_paths[i]) for i in order])
    depth = np.stack([rgbd_folder.load_depth_mm(folder.depth_paths[i]).astype(np.float32) / 1000.0 for i in order])
    if gray.shape != depth.shape:
        raise rgbd_folder.RgbdFolderError(f"{folder.root}: colour {gray.shape[1:]} and depth {depth.shape[1:]} "
                                          "differ in size; the fit needs one size")
    frames = RegistrationFrames(gray, depth, folder.cam_to_world[order], folder.K,
                                tuple(folder.frame_numbers[i] for i in order))
    return frames, {index: k for k, index in enumerate(order)}


def fit_folder(root: str | Path, pairs: int = 40, held_out: int = 10, initial_focal: float | None = None,
               config: FitConfig = FitConfig(), pair_config: PairConfig = PairConfig(),
               frames: rgbd_folder.FrameRange | None = None, log=None) -> dict:
    """Fit a folder's registration on ``pairs`` pairs and score it on ``held_out`` other pairs (interleaved
    with the fitted ones over the whole sequence). ``initial_focal``: the colour focal length the fit starts
    from (default the folder's depth fx). Returns the JSON-ready record (see ``write_fit``)."""
    folder = rgbd_folder.read_rgbd_folder(root, frames)
    depth_K = folder.K
    all_pairs = choose_pairs(folder.cam_to_world, pairs + held_out, pair_config)
    if len(all_pairs) < 2:
        raise ValueError(f"{root}: only {len(all_pairs)} frame pairs with enough motion")
    every = max(2, round(len(all_pairs) / max(held_out, 1))) if held_out else 0
    test_pairs = [p for k, p in enumerate(all_pairs) if every and k % every == every // 2][:held_out]
    fit_pairs = [p for p in all_pairs if p not in test_pairs]
    data, position = load_frames(folder, [k for p in all_pairs for k in p])
    local = lambda ps: [(position[i], position[j]) for i, j in ps]  # noqa: E731
    K0 = depth_K.copy()
    if initial_focal is not None:
        K0[0, 0] = K0[1, 1] = float(initial_focal)
    result = fit_registration(data, local(fit_pairs), K0, np.eye(4), config, log=log)
    unregistered = rgbd_folder.CameraRegistration(color_K=depth_K, depth_K=depth_K, color_from_depth=np.eye(4),
                                                  color_size=result.registration.color_size)
    held = {}
    if test_pairs:
        held = {"held_out_loss_depth_K_identity": pair_loss(data, local(test_pairs), unregistered, config),
                "held_out_loss_fitted": pair_loss(data, local(test_pairs), result.registration, config)}
    number = lambda ps: [[folder.frame_numbers[i], folder.frame_numbers[j]] for i, j in ps]  # noqa: E731
    return {
        **rgbd_folder.registration_to_dict(result.registration),
        "fit": {"loss_before": result.loss_before, "loss_after": result.loss_after, **held,
                "pairs": number(fit_pairs), "held_out_pairs": number(test_pairs),
                "initial_focal": float(K0[0, 0]), "config": asdict(config)},
    }


def write_fit(path: str | Path, record: dict) -> Path:
    """Write a fit record as JSON (atomically: a finished file or the old one, never half of one)."""
    return write_bytes_atomically(path, (json.dumps(record, indent=2) + "\n").encode())


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="riav-fit-registration", description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=Path, help="frame-NNNNNN folder (depth poses, depth intrinsics)")
    p.add_argument("-o", "--output", type=Path, required=True, help="registration JSON to write")
    p.add_argument("--pairs", type=int, default=40, help="frame pairs to fit on (default 40)")
    p.add_argument("--held-out", type=int, default=10, help="further pairs to score on only (default 10)")
    p.add_argument("--points", type=int, default=FitConfig.points_per_pair, help="depth points per pair")
    p.add_argument("--iterations", type=int, default=120, help="Adam iterations per coarse-to-fine stage")
    p.add_argument("--refine-iterations", type=int, default=0,
                   help="L-BFGS polish after Adam (default 0: on RedKitchen it drifts along the flat valley of "
                        "focal length against depth offset without lowering the loss)")
    p.add_argument("--initial-focal", type=float, help="colour focal length to start from (default: depth fx)")
    p.add_argument("--fit-principal-point", action="store_true", help="fit cx, cy too (default: fixed)")
    p.add_argument("--frame-range", metavar="START:END", help="only frames START..END-1 (frame numbers)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUTPUT")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.output.exists() and not args.overwrite:
        raise SystemExit(f"riav-fit-registration: {clip_repr(str(args.output))} exists (--overwrite replaces it)")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    config = FitConfig(points_per_pair=args.points, fit_principal_point=args.fit_principal_point,
                       refine_iterations=args.refine_iterations,
                       stages=tuple((sigma, args.iterations) for sigma, _ in FitConfig.stages))
    try:
        record = fit_folder(args.folder, args.pairs, args.held_out, args.initial_focal, config,
                            frames=rgbd_folder.parse_frame_range(args.frame_range),
                            log=lambda m: print(f"riav-fit-registration: {m}", file=sys.stderr, flush=True))
    except (OSError, ValueError) as err:
        raise SystemExit(f"riav-fit-registration: {args.folder}: {err}") from None
    write_fit(args.output, record)
    fit = record["fit"]
    print(json.dumps({k: record[k] for k in ("color_K", "color_from_depth")}
                     | {k: v for k, v in fit.items() if k.startswith(("loss", "held_out_loss"))}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
