"""ModelOutput names exactly the keys the forward returns, per variant and flag (expected sets written here)."""
from __future__ import annotations

import pytest
import torch

import riav_core
from riav_core.model.output import ModelOutput

ITERS = 2
ALWAYS = {"depth", "relative_pose", "softargmin_depth"}
CONFIDENCE = {"confidence", "confidence_raw"}
POSE_NET = {"residual_pose", "relative_pose_corrected", "residual_axis_angle", "residual_translation",
            "depth_pass1", "warped_sources"}
NAMED = ModelOutput.__required_keys__ | ModelOutput.__optional_keys__


def _inputs(views: int = 3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    images = torch.rand(1, views, 3, 64, 96, generator=generator)
    K = torch.tensor([[80.0, 0, 48], [0, 80.0, 32], [0, 0, 1]]).expand(1, views, 3, 3).clone()
    poses = torch.eye(4).expand(1, views, 4, 4).clone()
    poses[0, 1:, 0, 3] = torch.arange(1, views) * 0.1
    return images, K, poses


@pytest.fixture(scope="module")
def models() -> dict[str, riav_core.RIAVMVS]:
    torch.manual_seed(0)
    return {variant: riav_core.build_model(variant) for variant in ("base", "full")}


@pytest.mark.parametrize("return_iterations", [False, True])
@pytest.mark.parametrize("variant", ["base", "full"])
def test_the_keys_returned_are_those_the_typed_dict_says_are_present(models, variant, return_iterations):
    expected = set(ALWAYS)
    if variant == "full":
        expected |= CONFIDENCE | POSE_NET
    if return_iterations:
        expected |= {"depth_iters"} | ({"depth_iters_pass1"} if variant == "full" else set())
    with torch.no_grad():
        out = models[variant](*_inputs(), iters=ITERS, return_iterations=return_iterations)
    assert set(out) == expected
    assert expected <= NAMED and ModelOutput.__required_keys__ == {"depth"}
    assert out["depth"].shape == (1, 1, 64, 96) and out["relative_pose"].shape == (1, 2, 4, 4)
    assert out["softargmin_depth"].shape == (1, 1, 16, 24)
    if return_iterations:
        assert len(out["depth_iters"]) == ITERS + 1
    if variant == "full":
        assert out["warped_sources"].shape == (1, 2, 3, 64, 96) and out["residual_translation"].shape == (1, 2, 3)


def test_debug_and_training_keys_are_named_too(models):
    full, base = models["full"], models["base"]
    with torch.no_grad():
        debug = full(*_inputs(), iters=1, keep_debug=True)
    assert set(debug) - ALWAYS - CONFIDENCE - POSE_NET == {
        "fused_ref", "ref_feat_attn", "cost_volume_pass1", "index_iters_pass1", "cost_volume_pass2",
        "index_iters_pass2", "hidden_init", "index_up_iters"}
    base.train()
    try:
        training = base(*_inputs(2), iters=1)
    finally:
        base.eval()
    assert set(training) == ALWAYS | {"depth_iters", "cost_volume"}
    assert set(debug) | set(training) <= NAMED


def test_the_onnx_graph_returns_the_same_typed_keys(models):
    from riav_core.export.graph import output_names

    for variant, names in (("base", {"depth"}), ("full", {"depth", "confidence"})):
        assert set(output_names(models[variant])) == names
        assert names <= NAMED
