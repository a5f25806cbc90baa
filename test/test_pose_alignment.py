"""Photometric pose alignment: a known pose error is recovered with the true depth, an exact pose is kept bit
for bit, and the model with alignment is the model without it wherever the given poses are right."""
from __future__ import annotations

import math

import pytest
import torch

import riav_core
from riav_core.data import synthetic
from riav_core.model.checkpoint import build_model
from riav_core.geometry import affine_inverse, pose_from_axis_angle, relative_poses
from riav_core.pose_alignment import PoseAlignmentConfig, align_poses, align_relative_pose

pytestmark = pytest.mark.usefixtures("single_torch_thread")

SEED = 10**6 + 6100  # held out: never a training seed


@pytest.fixture(scope="module")
def views():
    """Reference frame 0 and frame 12 (about 13 cm apart) of a held-out synthetic room, with exact depth."""
    seq = synthetic.make_sequence(SEED, 13, 96, 128, fps=30.0, frame_indices=[0, 12])
    images, depth, K, c2w = seq.images, seq.depths, seq.K, seq.cam_to_world
    T = (affine_inverse(c2w[1:2]) @ c2w[0:1])[0]                 # reference -> source, exact
    return images, depth, K, T


def _errors(T: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    """Rotation angle (degrees) and translation distance (cm) between two rigid transforms."""
    D = T @ affine_inverse(truth)
    cos = (float(D[0, 0] + D[1, 1] + D[2, 2]) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, cos)))), 100 * float(D[:3, 3].norm())


def test_a_degree_and_two_centimetres_of_error_are_recovered_with_the_true_depth(views):
    images, depth, K, T = views
    assert 8.0 < 100 * float(T[:3, 3].norm()) < 20.0
    error = pose_from_axis_angle(torch.tensor([0.0, math.radians(1.0), 0.0]), torch.tensor([0.02, 0.0, 0.0]))
    given = error @ T
    assert _errors(given, T)[0] == pytest.approx(1.0, abs=1e-3) and _errors(given, T)[1] > 1.9
    aligned, ratio = align_relative_pose(images[0], images[1], depth[0], K, K, given)
    rotation, translation = _errors(aligned, T)
    assert rotation < 0.1 and translation < 0.5, (rotation, translation)
    assert ratio < 0.3      # most of the photometric error was the pose's


def test_an_exact_pose_is_kept_bit_for_bit(views):
    images, depth, K, T = views
    kept, ratio = align_relative_pose(images[0], images[1], depth[0], K, K, T)
    assert ratio > PoseAlignmentConfig().accept_below
    assert torch.equal(kept, T)
    # A source that cannot see the reference at all: nothing to align, the given pose stays.
    behind = pose_from_axis_angle(torch.tensor([0.0, math.pi, 0.0]), torch.zeros(3)) @ T
    assert torch.equal(align_relative_pose(images[0], images[1], depth[0], K, K, behind)[0], behind)


def test_align_poses_runs_every_source_and_reports_whether_any_was_adopted(views):
    images, depth, K, T = views
    error = pose_from_axis_angle(torch.tensor([math.radians(0.8), 0.0, 0.0]), torch.tensor([0.0, 0.015, 0.0]))
    batch_T = torch.stack([T, error @ T])[None]                    # [1, 2, 4, 4]: one exact, one wrong
    batch_images = torch.stack([images[0], images[1], images[1]])[None]
    batch_K = K.expand(1, 3, 3, 3)
    out, adopted = align_poses(batch_images, batch_K, batch_T, depth[0:1], PoseAlignmentConfig())
    assert adopted and torch.equal(out[0, 0], T)
    assert _errors(out[0, 1], T)[0] < 0.1
    assert not align_poses(batch_images, batch_K, batch_T[:, :1], depth[0:1])[1]


@pytest.mark.parametrize("field, value", [("iterations", 0), ("scales", ()), ("accept_below", 0.0),
                                          ("accept_below", 1.5), ("rounds", 0)])
def test_config_refuses_what_cannot_work(field, value):
    with pytest.raises(ValueError):
        PoseAlignmentConfig(**{field: value})


@pytest.mark.slow
def test_the_model_with_alignment_is_the_model_without_it_on_exact_poses_and_better_on_wrong_ones():
    model = riav_core.load_model().eval()
    seq = synthetic.make_sequence(SEED, 13, 128, 160, fps=30.0, frame_indices=[0, 6, 12])
    images, K, c2w = seq.images[None], seq.K.expand(1, 3, 3, 3), seq.cam_to_world[None]
    gt = seq.depths[0:1]
    with torch.inference_mode():
        plain = model(images, K, c2w, iters=4)["depth"]
        aligned = model(images, K, c2w, iters=4, pose_alignment=PoseAlignmentConfig())["depth"]
    assert torch.equal(plain, aligned)
    # 1 degree and 2 cm on the second source's given pose: the depth degrades, alignment takes most of it back.
    wrong = c2w.clone()
    error = pose_from_axis_angle(torch.tensor([0.0, math.radians(1.0), 0.0]), torch.tensor([0.02, 0.0, 0.0]))
    wrong[0, 2] = c2w[0, 2] @ affine_inverse(error)
    assert _errors(relative_poses(wrong)[0, 1], relative_poses(c2w)[0, 1])[0] == pytest.approx(1.0, abs=1e-3)

    def abs_rel(depth):
        valid = (gt > 0.25) & (gt < 20)
        return float(((depth - gt).abs() / gt)[valid].mean())

    with torch.inference_mode():
        noisy = abs_rel(model(images, K, wrong, iters=4)["depth"])
        out = model(images, K, wrong, iters=4, pose_alignment=PoseAlignmentConfig())
    corrected = abs_rel(out["depth"])
    assert corrected < 0.8 * noisy, (abs_rel(plain), noisy, corrected)
    assert _errors(out["relative_pose_aligned"][0, 1], relative_poses(c2w)[0, 1])[0] < 0.5
    with pytest.raises(ValueError, match="pose variant"):   # the base variant has no first pass to align to
        build_model("base")(images, K, c2w, iters=1, pose_alignment=PoseAlignmentConfig())
