"""Depth from exact correspondences and the given poses: what pose error alone costs any multi-view method.

Why: a matcher that trusts the given poses, however good, triangulates each pixel's correspondences with
those poses. With exact correspondences (from the true depth and true poses of a synthetic benchmark) the
only error left is the one the given poses put in: an error along the baseline scales depth by the same
fraction, and no photometric evidence of the two views tells it apart from a change of scene scale. This
is the floor for methods that do not correct the poses; a method below it has corrected them.

Each reference pixel u with true depth z projects to exact source pixels u_s (true poses). The depth d
along u's ray from the *given* reference pose is the linear least-squares triangulation of the rays to
every u_s from the *given* source poses: each source adds the two rows of ``u_s × (P_s X) = 0`` with
``X = c + d·r`` (c the reference centre, r = R K⁻¹ u, so d is the depth along the reference's z axis).
"""
from __future__ import annotations

from typing import Iterable

import torch
from torch import Tensor

from riav_core.evaluation.benchmark import EvalSample
from riav_core.evaluation.metrics import MetricsAccumulator, MetricsConfig
from riav_core.geometry import affine_inverse, pixel_grid

__all__ = ["triangulate_exact_matches", "evaluate_exact_matching"]


def triangulate_exact_matches(depth: Tensor, K: Tensor, true_cam_to_world: Tensor,
                              given_cam_to_world: Tensor) -> Tensor:
    """Depth [H,W] triangulated with the given poses from the exact matches of the true ones.

    ``depth`` [H,W] the reference's true depth (0 = invalid, stays 0); ``K`` [3,3] shared by the views;
    ``true_cam_to_world`` and ``given_cam_to_world`` [N,4,4], reference first. Computed in float64.
    """
    height, width = depth.shape
    z = depth.double().reshape(-1)
    K64 = K.double()
    rays = torch.linalg.inv(K64) @ pixel_grid(height, width).double()  # [3,P], z = 1
    true, given = true_cam_to_world.double(), given_cam_to_world.double()

    world = true[0, :3, :3] @ (rays * z) + true[0, :3, 3:4]  # the true 3D points [3,P]
    centre, direction = given[0, :3, 3], given[0, :3, :3] @ rays  # X(d) = centre + d * direction
    numerator = torch.zeros_like(z)
    denominator = torch.zeros_like(z)
    for true_src, given_src in zip(true[1:], given[1:]):
        in_src = affine_inverse(true_src)[:3] @ torch.cat([world, torch.ones_like(z)[None]])
        uv = (K64 @ in_src)[:2] / in_src[2:3].clamp_min(1e-12)  # exact matches [2,P]
        P = K64 @ affine_inverse(given_src)[:3]  # the given projection [3,4]
        for row in (uv[0:1].T * P[2] - P[0], uv[1:2].T * P[2] - P[1]):  # [P,4] rows of u_s × (P X) = 0
            a = (row[:, :3] * direction.T).sum(1)
            b = (row[:, :3] * centre).sum(1) + row[:, 3]
            numerator -= a * b
            denominator += a * a
    estimate = numerator / denominator.clamp_min(1e-30)
    return torch.where(z > 0, estimate, torch.zeros_like(estimate)).reshape(height, width).float()


def evaluate_exact_matching(samples: Iterable[EvalSample], metrics_config: MetricsConfig) -> dict:
    """Overall metrics (per-frame means, as evaluate_method) of the exact-match depth on samples with true poses."""
    accumulator = MetricsAccumulator(metrics_config)
    for sample in samples:
        if sample.true_cam_to_world is None:
            raise ValueError("exact matching needs the true poses (the synthetic benchmark has them)")
        estimate = triangulate_exact_matches(sample.depth[0, 0], sample.intrinsics[0, 0],
                                             sample.true_cam_to_world[0], sample.cam_to_world[0])
        accumulator.update(estimate[None], sample.depth[0])
    return dict(accumulator.mean(), predictions=len(accumulator), skipped=accumulator.skipped)
