"""Output-for-output parity with the authors' implementation on the golden fixture (both released layouts).

Tolerances (fixture README): |Δdepth| ≤ 1e-4 m at every pixel except where the fixture's fine index θ↑ lies
within 1e-3 of an integer (the floor() in the depth regression may flip there; those pixels are counted and
reported apart); intermediates within 1e-4 of their peak magnitude.
"""
from __future__ import annotations

import pytest
import torch
from depth_parity import DEPTH_TOL_M, near_integer, off_boundary_error

from riav_core import load_model

REL_TOL = 1e-4


@pytest.fixture(scope="module", params=["base", "full"])
def run(request, golden_dir):
    variant = request.param
    model = load_model(golden_dir / f"riavmvs_{variant}_dev.pth.tar")
    fixture = torch.load(golden_dir / f"parity_{variant}_dev.pt", map_location="cpu", weights_only=True)
    with torch.no_grad():
        out = model(fixture["images"], fixture["intrinsics"], fixture["cam_to_world"], iters=fixture["iters"],
                    depth_range=(fixture["depth_min"], fixture["depth_max"]), return_iterations=True,
                    keep_debug=True)
    return variant, model, fixture, out


def assert_close_rel(name: str, ours: torch.Tensor, theirs: torch.Tensor, tol: float = REL_TOL) -> None:
    err = (ours.float() - theirs.float()).abs().max().item()
    peak = theirs.float().abs().max().item()
    assert err <= tol * max(peak, 1e-12), f"{name}: max |Δ| {err:.3e} > {tol} × peak {peak:.3e}"


def test_variant_inferred_from_keys(run):
    variant, model, fixture, _ = run
    assert model.variant == variant == fixture["meta"]["variant"]


def test_final_depth_matches(run):
    variant, _, fixture, out = run
    skip = fixture["intermediates"]["index_up_near_integer"]
    err = (out["depth"] - fixture["depth"]).abs()
    off_boundary = off_boundary_error(out["depth"], fixture["depth"], skip)
    assert off_boundary <= DEPTH_TOL_M, f"{variant}: {off_boundary:.3e} m"
    # Bin-boundary pixels, reported apart: few, and still bounded by one fine-plane step.
    print(f"{variant}: {int(skip.sum())} bin-boundary pixels, max |Δ| there {err[skip].max().item():.3e} m")
    assert skip.sum().item() < 0.01 * skip.numel()


def test_every_iteration_matches(run):
    variant, _, fixture, out = run
    ours, theirs = torch.stack(out["depth_iters"]), fixture["depth_iters"]
    assert ours.shape == theirs.shape == (fixture["iters"] + 1, 1, 1, *fixture["depth"].shape[-2:])
    assert (ours[0] - theirs[0]).abs().max().item() <= DEPTH_TOL_M  # initial depth: no floor() involved
    index_up = fixture["intermediates"]["index_up_iters"]
    for t in range(1, fixture["iters"] + 1):
        err = off_boundary_error(ours[t], theirs[t], near_integer(index_up[t - 1]))
        assert err <= DEPTH_TOL_M, f"{variant} iteration {t}: {err:.3e} m"


def test_stage_tensors_match(run):
    variant, _, fixture, out = run
    it = fixture["intermediates"]
    assert_close_rel("fused_ref", out["fused_ref"], it["fused_ref"])
    for level, name in enumerate(("08", "16", "32")):
        assert_close_rel(f"hidden {name}", out["hidden_init"][level], it[f"cnet_hidden_init_{name}"])
    assert_close_rel("cost volume pass 1", out["cost_volume_pass1"], it["cost_volume_pass1"])
    assert_close_rel("index field pass 1", torch.stack(out["index_iters_pass1"]), it["index_iters_pass1"])
    assert_close_rel("soft-argmin depth", out["softargmin_depth"], it["softargmin_depth_quarter"])
    assert_close_rel("fine index", torch.stack(out["index_up_iters"]), it["index_up_iters"])
    assert_close_rel("relative pose", out["relative_pose"], it["relative_pose_gt"])
    if variant == "full":
        assert_close_rel("attention feature", out["ref_feat_attn"], it["ref_feat_attn"])
        assert_close_rel("depth pass 1", out["depth_pass1"], it["depth_pass1"])
        assert_close_rel("pose-net input", out["warped_sources"], it["warped_src_for_posenet"])
        assert_close_rel("axis-angle", out["residual_axis_angle"], it["residual_axisangle"])
        assert_close_rel("translation", out["residual_translation"], it["residual_translation"])
        assert_close_rel("residual pose", out["residual_pose"], it["residual_pose"])
        assert_close_rel("corrected pose", out["relative_pose_corrected"], it["relative_pose_corrected"])
        assert_close_rel("cost volume pass 2", out["cost_volume_pass2"], it["cost_volume_pass2"])
        assert_close_rel("index field pass 2", torch.stack(out["index_iters_pass2"]), it["index_iters_pass2"])


def test_confidence_matches(run):
    variant, model, fixture, out = run
    if variant != "full":
        assert "confidence" not in out and not model.has_confidence
        return
    skip = fixture["intermediates"]["index_up_near_integer"]
    err = (out["confidence"] - fixture["confidence"]).abs()[~skip].max().item()
    assert err <= 1e-5, err
    assert 0.5 <= out["confidence"].min().item() and out["confidence"].max().item() <= 0.7311
