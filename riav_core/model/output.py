"""What a RIAV-MVS forward returns: one typed dict naming every key, its shape and when it is present.

Why a TypedDict: the forward's keys depend on the variant and on its flags, and readers (the pipeline, the
losses, the ONNX export, the tools) index it by name; this is the one list of those names. It stays a plain
dict at run time (``out["depth"]``, ``out.get("confidence")``).

Shapes: B batch, N views (V = N - 1 sources, view 0 the reference), H x W the input size, h x w = H/4 x W/4
(the cost volume and GRU resolution), D = ``config.num_bins`` planes, T = ``iters``. Depths are metres.
"""
from __future__ import annotations

from typing import List, TypedDict

from torch import Tensor


class _Always(TypedDict):
    depth: Tensor  #: [B,1,H,W] after the last GRU iteration; every forward, torch or ONNX


class ModelOutput(_Always, total=False):
    """``RIAVMVS.forward`` (and ``OnnxRuntimeModel.__call__``, which returns ``depth`` and ``confidence`` only)."""

    # -- every torch forward ----------------------------------------------------------------------------------
    relative_pose: Tensor  #: [B,V,4,4] reference -> source, from the given cam_to_world
    softargmin_depth: Tensor  #: [B,1,h,w] soft-argmin of the final pass's cost volume

    # -- the full variant (``has_confidence``) --------------------------------------------------------------------
    confidence: Tensor  #: [B,1,H,W] in (0, 1): sigmoid of confidence_raw
    confidence_raw: Tensor  #: [B,1,H,W] probability mass of the four planes around the regressed index

    # -- variants with the pose net (pose, full) --------------------------------------------------------------
    residual_pose: Tensor  #: [B,V,4,4] ΔT the pose net predicts
    relative_pose_corrected: Tensor  #: [B,V,4,4] ΔT · relative_pose, the poses of the returned pass
    residual_axis_angle: Tensor  #: [B,V,3] radians
    residual_translation: Tensor  #: [B,V,3] metres
    depth_pass1: Tensor  #: [B,1,H,W] the first pass's depth (with the given poses)
    warped_sources: Tensor  #: [B,V,3,H,W] the sources warped into the reference with that depth
    relative_pose_aligned: Tensor  #: [B,V,4,4] the poses after photometric alignment; with pose_alignment only

    # -- return_iterations (or training) ----------------------------------------------------------------------
    depth_iters: List[Tensor]  #: T + 1 of [B,1,H,W]: the start, then after every iteration
    depth_iters_pass1: List[Tensor]  #: the same for the first pass; pose-net variants with return_iterations

    # -- training (``model.train()``) -----------------------------------------------------------------------------
    cost_volume: Tensor  #: [B,D,h,w] the final pass's cost volume (the matching term of the loss)

    # -- keep_debug ---------------------------------------------------------------------------------------------
    fused_ref: Tensor  #: [B,C,h,w] the reference's fused matching feature
    ref_feat_attn: Tensor  #: [B,C,h,w] the same after self-attention; variants with attention (full)
    cost_volume_pass1: Tensor  #: [B,D,h,w] the first (for base: only) pass's cost volume
    index_iters_pass1: List[Tensor]  #: T + 1 of [B,1,h,w]: the index field θ₀ … θ_T of that pass
    cost_volume_pass2: Tensor  #: [B,D,h,w] the second pass's; pose-net variants
    index_iters_pass2: List[Tensor]  #: T + 1 of [B,1,h,w]; pose-net variants
    hidden_init: List[Tensor]  #: the initial GRU states at 1/4, 1/8, 1/16, [B,128,·,·]
    index_up_iters: List[Tensor]  #: [B,1,H,W] upsampled index field per computed iteration (1, or T with iterations)


__all__ = ["ModelOutput"]
