"""RIAV-MVS: the whole model behind a robot-friendly call.

    out = model(images, intrinsics, cam_to_world, iters=12, depth_range=(0.25, 20.0))

images [B,N,3,H,W] in [0,1] (view 0 is the reference), intrinsics [B,N,3,3] pixels at the input resolution,
cam_to_world [B,N,4,4] in OpenCV optical axes. Returns a ModelOutput (riav_core.model.output): `depth`
[B,1,H,W] metres and, per variant and flag, `confidence`, the corrected relative poses and the iterations.

Inference order (pose variants), as the authors run it: depth pass 1 with the given poses; warp each source
image into the reference with that depth; the pose net predicts ΔT_j; depth pass 2 with T_j' = ΔT_j · T_j.
Pass 2 reuses the pose-independent encoding of pass 1 (the authors recompute it; the numbers are identical).
"""
from __future__ import annotations

import dataclasses
from typing import cast

import torch
from torch import nn

from riav_core.model.config import ModelConfig, variant_config
from riav_core.model.cost_volume import plane_sweep_correlation
from riav_core.model.depth_net import DepthNet, DepthPass, UPSAMPLE
from riav_core.model.output import ModelOutput
from riav_core.geometry import inverse_depth_bins, pyramid_intrinsics, relative_poses, warp_with_depth
from riav_core.model.pose_net import PoseDecoder, PoseEncoder, residual_pose
from riav_core.pose_alignment import PoseAlignmentConfig, align_poses
from riav_core.model.precision import autocast_dtype

SIZE_MULTIPLE = 32


class RIAVMVS(nn.Module):
    """The three released variants (`base`, `pose`, `full`) with the official state-dict layout."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config or variant_config("full")
        if self.config.use_pose_net:
            self.pose_encoder = PoseEncoder()
            self.pose = PoseDecoder()
        self.depth = DepthNet(self.config)
        self._bins_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    @property
    def variant(self) -> str:
        return self.config.variant

    @property
    def has_confidence(self) -> bool:
        """Only the full variant returns a confidence map (the authors' choice)."""
        return self.config.variant == "full"

    # ----------------------------------------------------------------------------------------------------------
    def bins(self, depth_range: tuple[float, float], device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """Coarse and fine inverse-depth planes for a depth range, cached per (range, device)."""
        key = (float(depth_range[0]), float(depth_range[1]), str(device))
        if key not in self._bins_cache:
            lo, hi = key[:2]
            self._bins_cache[key] = (inverse_depth_bins(lo, hi, self.config.num_bins, device),
                                     inverse_depth_bins(lo, hi, self.config.num_fine_bins, device))
        return self._bins_cache[key]

    def matching_volume(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                        depth_range: tuple[float, float] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The plane-sweep correlation volume [B,D,H/4,W/4] for the given poses, and its planes [D] (metres).

        Only F-Net, fusion and reference attention run: this is what matching pre-training supervises, and what
        one inspects to see whether the features match at all (the full pass starts its index field from it).
        """
        bins, _ = self._validated_planes(images, intrinsics, cam_to_world, depth_range)
        ref, src = self.depth.view_features(images)
        K_quarter = pyramid_intrinsics(intrinsics, 1.0 / UPSAMPLE, 1.0 / UPSAMPLE)
        volume = plane_sweep_correlation(ref, src, relative_poses(cam_to_world), K_quarter, bins,
                                         self.config.correlation_scale)
        return volume, bins

    def _validated_planes(self, images, intrinsics, cam_to_world, depth_range):
        """Validate the inputs and return the (coarse, fine) planes of the depth range (default: the checkpoint's)."""
        depth_range = self.config.trained_depth_range if depth_range is None else depth_range
        validate_inputs(images, intrinsics, cam_to_world, depth_range)
        return self.bins(depth_range, images.device)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                iters: int | None = None, depth_range: tuple[float, float] | None = None,
                return_iterations: bool = False, pose_input_depth: torch.Tensor | None = None,
                keep_debug: bool = False, precision: str = "fp32",
                pose_alignment: PoseAlignmentConfig | None = None) -> ModelOutput:
        """Depth of view 0 from N ≥ 2 posed views.

        iters: GRU iterations per depth pass (default: the config's). depth_range: (min, max) metres of the
        planes (default: the range the checkpoint was trained with). return_iterations: also return
        `depth_iters`, the initial depth plus the depth after every iteration of the returned pass (this is
        also what training uses). pose_input_depth: warp the pose-net input with this depth [B,1,H,W]
        instead of the pass-1 prediction (the authors' training does so with ground truth 40% of the time).
        precision: "fp32" (default; what parity is defined for), or "bf16"/"fp16" autocast where the device runs
        them natively (riav_core.model.precision; elsewhere a ValueError, never a silently emulated slow path).
        pose_alignment: align each given pose photometrically to pass 1's depth before the pose net
        (riav_core.pose_alignment; pose variants only; None, the default, is the authors' inference).
        """
        if pose_alignment is not None and not self.config.use_pose_net:
            raise ValueError(f"pose_alignment needs the first depth pass of a pose variant; {self.variant} has one pass")
        dtype = autocast_dtype(precision, images.device)
        iters = self.config.default_iters if iters is None else int(iters)
        validate_iters(iters)
        planes = self._validated_planes(images, intrinsics, cam_to_world, depth_range)
        with torch.autocast(images.device.type, dtype=dtype, enabled=dtype is not None):
            out = self.predict(images, intrinsics, cam_to_world, iters, planes, return_iterations,
                               pose_input_depth, keep_debug, pose_alignment)
        if dtype is not None:
            out = cast(ModelOutput, {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v)
                                     for k, v in out.items()})
        return out

    def correct_poses(self, images: torch.Tensor, intrinsics: torch.Tensor, T: torch.Tensor,
                      warp_depth: torch.Tensor) -> dict[str, torch.Tensor]:
        """The residual pose net on every source (paper §3.6): warp it into the reference with `warp_depth`
        [B,1,H,W], predict ΔT_j and correct T_j [B,V,4,4] (reference-to-source) to ΔT_j · T_j."""
        residuals, warped = [], []
        for j in range(T.shape[1]):
            src_warped = warp_with_depth(images[:, j + 1], warp_depth, T[:, j], intrinsics[:, j + 1], intrinsics[:, 0])
            residuals.append(residual_pose(self.pose_encoder, self.pose, images[:, 0], src_warped))
            warped.append(src_warped)
        delta_T = torch.stack([r[0] for r in residuals], 1)                      # [B,V,4,4]
        return {"residual_pose": delta_T, "relative_pose_corrected": delta_T @ T,
                "residual_axis_angle": torch.stack([r[1] for r in residuals], 1),
                "residual_translation": torch.stack([r[2] for r in residuals], 1),
                "warped_sources": torch.stack(warped, 1)}

    def pose_pass(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor, iters: int,
                  depth_range: tuple[float, float] | None = None,
                  pose_input_depth: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Depth pass 1 (no gradient) and the pose net on its depth, without pass 2: what training the pose net
        on its own needs (`relative_pose` as given, `relative_pose_corrected` and the rest of correct_poses)."""
        if not self.config.use_pose_net:
            raise ValueError(f"the {self.variant} variant has no pose net")
        bins, fine_bins = self._validated_planes(images, intrinsics, cam_to_world, depth_range)
        T = relative_poses(cam_to_world)
        with torch.no_grad():
            encoding = self.depth.encode(images)
            K_quarter = pyramid_intrinsics(intrinsics, 1.0 / UPSAMPLE, 1.0 / UPSAMPLE)
            first = self.depth.refine(encoding, T, K_quarter, bins, fine_bins, iters, False)
        warp_depth = first.depth if pose_input_depth is None else pose_input_depth
        return {"relative_pose": T, "depth_pass1": first.depth, **self.correct_poses(images, intrinsics, T, warp_depth)}

    def _aligned_poses(self, encoding, images, intrinsics, T, depth, K_quarter, planes, iters,
                       config: PoseAlignmentConfig, pose_input_depth) -> tuple[torch.Tensor, torch.Tensor]:
        """Photometric alignment rounds (riav_core.pose_alignment): align T to `depth`; once that is adopted,
        run pass 1 again with the aligned poses and align to its depth, up to config.rounds alignments (the later
        ones without the adoption threshold). Returns the poses and the depth that warps the pose-net input (the
        last pass's, or pose_input_depth when given)."""
        with torch.no_grad():
            T, adopted = align_poses(images, intrinsics, T, depth, config)
            for _ in range(config.rounds - 1 if adopted else 0):  # the given poses were wrong: keep refining
                depth = self.depth.refine(encoding, T, K_quarter, planes[0], planes[1], iters, False).depth
                T, _ = align_poses(images, intrinsics, T, depth, dataclasses.replace(config, accept_below=1.0))
        return T, depth if pose_input_depth is None else pose_input_depth

    def predict(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor, iters: int,
                planes: tuple[torch.Tensor, torch.Tensor], return_iterations: bool = False,
                pose_input_depth: torch.Tensor | None = None,
                keep_debug: bool = False, pose_alignment: PoseAlignmentConfig | None = None) -> ModelOutput:
        """The forward pass proper, for already validated inputs and given (coarse, fine) planes [D], [D_fine].

        No Python branch here depends on a tensor's value, so a tracer (the ONNX export) records it as one graph.
        """
        bins, fine_bins = planes
        K_quarter = pyramid_intrinsics(intrinsics, 1.0 / UPSAMPLE, 1.0 / UPSAMPLE)
        T = relative_poses(cam_to_world)
        all_iters = return_iterations or self.training
        encoding = self.depth.encode(images, keep_debug)
        out = cast(ModelOutput, {"relative_pose": T})  # `depth` is set below, whatever the variant

        if self.config.use_pose_net:
            # Pass 1 only provides the (detached) depth that warps the pose-net input, so it needs no graph even
            # in training: the gradients are exactly those of the authors' version, at a fraction of the memory.
            with torch.no_grad():
                first = self.depth.refine(encoding, T, K_quarter, bins, fine_bins, iters, return_iterations)
            warp_depth = first.depth.detach() if pose_input_depth is None else pose_input_depth
            if pose_alignment is not None:  # a Python choice, not a tensor's value: traced exports pass None
                T, warp_depth = self._aligned_poses(encoding, images, intrinsics, T, first.depth, K_quarter, planes,
                                                    iters, pose_alignment, pose_input_depth)
                out["relative_pose_aligned"] = T
            correction = self.correct_poses(images, intrinsics, T, warp_depth)
            final = self.depth.refine(encoding, correction["relative_pose_corrected"], K_quarter, bins, fine_bins,
                                      iters, all_iters, with_confidence=self.has_confidence)
            out.update(correction, depth_pass1=first.depth)
            if return_iterations:
                out["depth_iters_pass1"] = first.depth_iters
            if keep_debug:
                out.update(_pass_debug(first, "pass1"))
        else:
            final = self.depth.refine(encoding, T, K_quarter, bins, fine_bins, iters, all_iters)

        out["depth"] = final.depth
        out["softargmin_depth"] = final.softargmin_depth
        if final.confidence_raw is not None:
            out["confidence"] = torch.sigmoid(final.confidence_raw)
            out["confidence_raw"] = final.confidence_raw
        if all_iters:
            out["depth_iters"] = final.depth_iters
        if self.training:
            out["cost_volume"] = final.cost_volume  # for the optional matching term of the training loss
        if keep_debug:
            out.update(encoding.debug)
            out.update(_pass_debug(final, "pass2" if self.config.use_pose_net else "pass1"))
            out["hidden_init"] = encoding.hidden
            out["index_up_iters"] = final.index_up_iters
        return out


def _pass_debug(result: DepthPass, name: str) -> dict[str, torch.Tensor | list[torch.Tensor]]:
    return {f"cost_volume_{name}": result.cost_volume, f"index_iters_{name}": result.index_iters}


def validate_iters(iters: int) -> None:
    """GRU iterations per depth pass: at least one (zero would return the soft-argmin start as if refined)."""
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")


def validate_inputs(images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                    depth_range: tuple[float, float]) -> None:
    """Clear errors instead of silent garbage: shapes, sizes, finiteness, ranges.

    The value checks are one fused reduction read back once: on a GPU every separate `.all()` would stall the
    host until the device catches up.
    """
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be [B,N,3,H,W], got {tuple(images.shape)}")
    b, n, _, h, w = images.shape
    if n < 2:
        raise ValueError(f"need a reference and at least one source view (N >= 2), got N={n}")
    if h % SIZE_MULTIPLE or w % SIZE_MULTIPLE:
        raise ValueError(f"image height and width must be multiples of {SIZE_MULTIPLE}, got {h}x{w}")
    if tuple(intrinsics.shape) != (b, n, 3, 3):
        raise ValueError(f"intrinsics must be [B,N,3,3] = {(b, n, 3, 3)}, got {tuple(intrinsics.shape)}")
    if tuple(cam_to_world.shape) != (b, n, 4, 4):
        raise ValueError(f"cam_to_world must be [B,N,4,4] = {(b, n, 4, 4)}, got {tuple(cam_to_world.shape)}")
    lo, hi = depth_range
    if not (0 < lo < hi) or not all(map(lambda v: v == v and v != float("inf"), (lo, hi))):
        raise ValueError(f"depth_range must satisfy 0 < min < max < inf, got {depth_range}")
    failed = torch.stack([
        ~torch.isfinite(intrinsics).all(),
        ~torch.isfinite(cam_to_world).all(),
        (intrinsics[..., 0, 0] <= 0).any() | (intrinsics[..., 1, 1] <= 0).any(),
        ~torch.isfinite(images).all(),
        (cam_to_world[..., 3, :3].abs() > 1e-6).any() | ((cam_to_world[..., 3, 3] - 1).abs() > 1e-6).any(),
    ]).tolist()
    for bad, message in zip(failed, _VALUE_ERRORS):
        if bad:
            raise ValueError(message)


_VALUE_ERRORS = ("intrinsics contain NaN or inf", "cam_to_world contains NaN or inf", "focal lengths must be positive",
                 "images contain NaN or inf", "cam_to_world must be rigid transforms (last row [0, 0, 0, 1])")
