"""The inference contract: shapes, per-call knobs, input validation, the official layout and sizes."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from riav_core import build_model
from riav_core.geometry import pose_from_axis_angle

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference"
# Paper table rows, as the authors' code counts them
PAPER_BLOCKS = {
    "F-Net": ("depth.feature_extractor depth.feature_shrinker depth.spf depth.feature_fusion", 2_954_472),
    "C-Net": ("depth.cnet", 4_321_184),
    "Transformer": ("depth.f1_att depth.f1_aggregator", 343_809),
    "Pose net": ("pose_encoder pose", 13_011_950),
    "GRUs": ("depth.update_block depth.context_zqr_convs depth.prob_net", 6_950_096),
}


def small_inputs(b=1, n=3, h=64, w=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(b, n, 3, h, w, generator=g)
    K = torch.tensor([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]]).expand(b, n, 3, 3).clone()
    c2w = pose_from_axis_angle(torch.randn(b, n, 3, generator=g) * 0.02, torch.randn(b, n, 3, generator=g) * 0.1)
    return images, K, c2w


@pytest.fixture(scope="module")
def base_model():
    torch.manual_seed(0)
    return build_model("base")


def test_parameter_counts_match_paper_blocks():
    counts = {name: p.numel() for name, p in build_model("full").named_parameters()}
    for row, (prefixes, expected) in PAPER_BLOCKS.items():
        total = sum(n for name, n in counts.items() if any(name.startswith(p + ".") for p in prefixes.split()))
        assert total == expected, row
    assert sum(counts.values()) == 27_581_511
    assert sum(p.numel() for p in build_model("base").parameters()) == 14_061_656
    assert sum(p.numel() for p in build_model("pose").parameters()) == 27_073_606


@pytest.mark.parametrize("variant", ["full", "base"])
def test_state_dict_layout_is_official(variant):
    path = REFERENCE / f"keys_{variant}.tsv"
    if not path.exists():
        pytest.skip("reference key list not available")
    rows = [line.split("\t") for line in path.read_text().splitlines() if not line.startswith("TOTAL")]
    expected = {name: tuple(int(s) for s in shape.strip("()").split(",") if s.strip()) for name, shape, _ in rows}
    ours = {k: tuple(v.shape) for k, v in build_model(variant).state_dict().items()}
    assert ours == expected
    assert list(ours) == [r[0] for r in rows]            # same order too


def test_outputs_shapes_and_iterations(base_model):
    images, K, c2w = small_inputs(b=2)
    with torch.no_grad():
        out = base_model(images, K, c2w, iters=3, return_iterations=True)
    assert out["depth"].shape == (2, 1, 64, 96)
    assert len(out["depth_iters"]) == 4 and all(d.shape == (2, 1, 64, 96) for d in out["depth_iters"])
    assert torch.equal(out["depth_iters"][-1], out["depth"])
    assert bool(torch.isfinite(out["depth"]).all()) and out["depth"].min() >= 0.001
    assert "confidence" not in out


def test_iters_and_depth_range_are_per_call(base_model):
    images, K, c2w = small_inputs()
    with torch.no_grad():
        a = base_model(images, K, c2w, iters=1)["depth"]
        b = base_model(images, K, c2w, iters=4)["depth"]
        c = base_model(images, K, c2w, iters=4, depth_range=(0.5, 5.0))["depth"]
        b2 = base_model(images, K, c2w, iters=4)["depth"]
    assert not torch.allclose(a, b) and not torch.allclose(b, c)
    assert torch.equal(b, b2)                               # deterministic, no state carried between calls


def test_full_variant_returns_confidence_and_corrected_poses():
    torch.manual_seed(0)
    model = build_model("full")
    images, K, c2w = small_inputs(n=2)
    with torch.no_grad():
        out = model(images, K, c2w, iters=2)
    assert out["confidence"].shape == (1, 1, 64, 96)
    assert bool(((out["confidence"] >= 0.5) & (out["confidence"] <= 0.7311)).all())
    T, T2 = out["relative_pose"], out["relative_pose_corrected"]
    assert T2.shape == (1, 1, 4, 4)
    assert torch.allclose(T2, out["residual_pose"] @ T, atol=1e-6)
    R = T2[0, 0, :3, :3]
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-5)


@pytest.mark.parametrize("case, message", [
    ("size", "multiples of 32"), ("views", "N >= 2"), ("nan_pose", "cam_to_world"),
    ("inf_K", "intrinsics"), ("shape_K", "intrinsics must be"), ("iters", "iters"), ("range", "depth_range"),
    ("zero_focal", "focal lengths"), ("nan_image", "images contain"), ("projective_pose", "rigid transforms"),
])
def test_bad_inputs_raise_value_error(base_model, case, message):
    images, K, c2w = small_inputs()
    kwargs = {}
    if case == "size":
        images = images[..., :60, :]
    elif case == "views":
        images, K, c2w = images[:, :1], K[:, :1], c2w[:, :1]
    elif case == "nan_pose":
        c2w = c2w.clone()
        c2w[0, 1, 0, 3] = float("nan")
    elif case == "inf_K":
        K = K.clone()
        K[0, 0, 0, 0] = float("inf")
    elif case == "shape_K":
        K = K[:, :, :2]
    elif case == "iters":
        kwargs["iters"] = 0
    elif case == "range":
        kwargs["depth_range"] = (5.0, 1.0)
    elif case == "zero_focal":
        K = K.clone()
        K[0, 1, 1, 1] = 0.0
    elif case == "nan_image":
        images = images.clone()
        images[0, 0, 1, 5, 7] = float("nan")
    elif case == "projective_pose":
        c2w = c2w.clone()
        c2w[0, 1, 3, 0] = 0.01
    with pytest.raises(ValueError, match=message):
        base_model(images, K, c2w, **kwargs)
