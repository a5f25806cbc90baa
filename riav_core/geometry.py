"""Camera geometry shared by the cost volume, the pose-net warp and the losses.

Conventions (everywhere in riav_core): OpenCV optical axes (x right, y down, z forward); `cam_to_world` 4x4;
intrinsics K 3x3 in pixels where pixel (x, y) is the integer column/row index (no half-pixel shift); depth is
z-depth in metres. The relative pose of a source view j is `T_j = world_to_cam_j @ cam_to_world_ref`, which maps
reference-camera points into source-camera coordinates: P_src = T_j P_ref.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def inverse_depth_bins(min_depth: float | torch.Tensor, max_depth: float | torch.Tensor, num_bins: int,
                       device: torch.device | str = "cpu") -> torch.Tensor:
    """Planes uniform in inverse depth, ordered near to far: bin_0 = min_depth, bin_{N-1} = max_depth.

    bin_i = 1 / (1/d_max + (1 - i/(N-1)) (1/d_min - 1/d_max)), evaluated in float32 in this order. The range may
    be Python floats or 0-d tensors (the ONNX graph takes it as an input).
    """
    i = torch.arange(num_bins, dtype=torch.float32, device=device)
    inv_min, inv_max = 1.0 / min_depth, 1.0 / max_depth
    return 1.0 / (inv_max + (1.0 - i / (num_bins - 1)) * (inv_min - inv_max))


def homogeneous_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] pinhole matrix -> [..., 4, 4] homogeneous matrix [[K, 0], [0, 1]]."""
    out = torch.zeros(*K.shape[:-2], 4, 4, dtype=K.dtype, device=K.device)
    out[..., :3, :3] = K
    out[..., 3, 3] = 1.0
    return out


def pyramid_intrinsics(K: torch.Tensor, scale_x: float, scale_y: float) -> torch.Tensor:
    """K of a 1/2^s feature map: pure scaling of rows 0 and 1, the authors' convention (no half-pixel shift).

    The checkpoints learned with this convention, so the model keeps it; images resized by the caller use
    `resize_intrinsics` instead.
    """
    K = K.clone()
    K[..., 0, :] = K[..., 0, :] * scale_x
    K[..., 1, :] = K[..., 1, :] * scale_y
    return K


def resize_intrinsics(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int], *,
                      pixel_centres: bool = True) -> np.ndarray:
    """Pixel intrinsics [3,3] of an image resized from ``src_size`` to ``dst_size``, both (width, height).

    Pixel (x, y) is the integer index (pixel centres at integers). cv2.resize and torch's align_corners=False
    map a centre u to (u + 0.5)·s − 0.5, hence fx' = s·fx and cx' = (cx + 0.5)·s − 0.5 (``pixel_centres``,
    exact). ``pixel_centres=False`` gives DVMVS/RIAV's data loaders' cx' = s·cx, off by 0.5·(1 − s) px.
    """
    sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    shift = 0.5 if pixel_centres else 0.0
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + shift) * sx - shift
    out[1, 2] = (out[1, 2] + shift) * sy - shift
    return out


def affine_inverse(M: torch.Tensor) -> torch.Tensor:
    """Inverse of [..., 4, 4] affine transforms [[A, t], [0, 1]]: [[A⁻¹, −A⁻¹t], [0, 1]], A⁻¹ from the adjugate.

    Closed form instead of torch.linalg.inv: ONNX has no matrix-inverse operator, and on CUDA linalg.inv
    synchronises with the host to check for singular matrices. The last row of M is taken as [0, 0, 0, 1]
    (validate_inputs checks it for poses).
    """
    A, t = M[..., :3, :3], M[..., :3, 3:]
    r0, r1, r2 = A[..., 0, :], A[..., 1, :], A[..., 2, :]
    adjugate = torch.stack([_cross(r1, r2), _cross(r2, r0), _cross(r0, r1)], -1)   # columns of det·A⁻¹
    det = (r0 * adjugate[..., :, 0]).sum(-1)[..., None, None]
    A_inv = adjugate / det
    return torch.cat([torch.cat([A_inv, -(A_inv @ t)], -1), M[..., 3:, :]], -2)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a × b over the last dimension (written out: every exporter and backend has these elementwise ops)."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def relative_poses(cam_to_world: torch.Tensor) -> torch.Tensor:
    """[B,N,4,4] camera-to-world -> [B,N-1,4,4] reference-to-source transforms T_j = inv(c2w_j) @ c2w_0."""
    return affine_inverse(cam_to_world[:, 1:]) @ cam_to_world[:, :1]


def pixel_grid(height: int, width: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """[3, H*W] homogeneous integer pixel coordinates (x, y, 1), row-major."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float32, device=device),
                            torch.arange(width, dtype=torch.float32, device=device), indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones_like(xs).reshape(-1)], 0)


def projection_matrices(K_src: torch.Tensor, T: torch.Tensor, K_ref: torch.Tensor) -> torch.Tensor:
    """P = K_src · T · K_ref⁻¹ as 4x4 homogeneous matrices, mapping (x·d, y·d, d, 1) in the reference to the source."""
    inv_K_ref = affine_inverse(homogeneous_intrinsics(K_ref))
    return homogeneous_intrinsics(K_src) @ T @ inv_K_ref


def project_to_grid(P: torch.Tensor, depth: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Project reference pixels at given depths into a source view, as a grid for `grid_sample`.

    P: [B,4,4]; depth: [B,D,H*W] or [B,1,H*W] z-depths. Returns [B, D, H*W, 2] normalised coordinates using the
    authors' convention (x − W/2)/(W/2) (meant for `align_corners=True`; a trained checkpoint learned the resulting
    sub-pixel shift), with everything outside [−1, 1] moved to 2 so it reads as zero padding.
    """
    pix = pixel_grid(height, width, depth.device)                       # [3, HW]
    rays = P[:, :3, :3] @ pix                                           # [B,3,HW]
    pts = rays.unsqueeze(1) * depth.unsqueeze(2) + P[:, None, :3, 3:4]   # [B,D,3,HW]
    z = pts[:, :, 2] + 1e-8
    u = (pts[:, :, 0] / z - width / 2) / (width / 2)
    v = (pts[:, :, 1] / z - height / 2) / (height / 2)
    grid = torch.stack([u, v], -1)                                      # [B,D,HW,2]
    outside = (grid.abs() > 1).any(-1, keepdim=True)
    return torch.where(outside, torch.full_like(grid, 2.0), grid)


def warp_with_depth(src: torch.Tensor, depth: torch.Tensor, T: torch.Tensor, K_src: torch.Tensor,
                    K_ref: torch.Tensor) -> torch.Tensor:
    """Warp a source image/feature [B,C,H,W] into the reference view using reference depth [B,1,H,W].

    Bilinear, zero padding, the same (x − W/2)/(W/2) + align_corners=True convention as the cost volume.
    """
    b, _, h, w = src.shape
    grid = project_to_grid(projection_matrices(K_src, T, K_ref), depth.reshape(b, 1, h * w), h, w)
    return F.grid_sample(src, grid.reshape(b, h, w, 2), mode="bilinear", padding_mode="zeros", align_corners=True)


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, [..., 3] -> [..., 3, 3], with the axis normalised as v / (|v| + 1e-8).

    The +1e-8 is the authors' (checkpoint parity needs it); it makes small rotations very slightly
    non-orthonormal, which is why the synthetic renderer keeps its own exact version for ground-truth poses.
    """
    angle = axis_angle.norm(dim=-1, keepdim=True)
    axis = axis_angle / (angle + 1e-8)
    x, y, z = axis.unbind(-1)
    c, s = torch.cos(angle[..., 0]), torch.sin(angle[..., 0])
    C = 1 - c
    rot = torch.stack([
        x * x * C + c, x * y * C - z * s, z * x * C + y * s,
        x * y * C + z * s, y * y * C + c, y * z * C - x * s,
        z * x * C - y * s, y * z * C + x * s, z * z * C + c,
    ], -1)
    return rot.reshape(*axis_angle.shape[:-1], 3, 3)


def pose_from_axis_angle(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """[..., 3] rotation vector + [..., 3] translation -> [..., 4, 4] transform [R | t] (rotate, then translate)."""
    out = torch.zeros(*axis_angle.shape[:-1], 4, 4, dtype=axis_angle.dtype, device=axis_angle.device)
    out[..., :3, :3] = axis_angle_to_matrix(axis_angle)
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out
