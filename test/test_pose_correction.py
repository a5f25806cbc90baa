"""Relative-pose correction from image features (riav_core.pose_correction): known poses recovered from exact
correspondences and from a rendered room, the given pose kept where images cannot say, reference poses kept."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from riav_core.data import synthetic
from riav_core.geometry import affine_inverse, pose_from_axis_angle
from riav_core.pose_correction import (PoseCorrectionConfig, correct_poses_from_matches, correct_relative_pose,
                                       refine_relative_pose)

pytestmark = pytest.mark.usefixtures("single_torch_thread")

SEED = 10**6 + 6200  # held out: never a training seed


def _rotation_about(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    """Rodrigues' formula, written out (not the module's cv2.Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    a = math.radians(degrees)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1) / 2))))


def _direction_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def test_refinement_recovers_a_known_pose_from_exact_correspondences():
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-1.5, 1.5, 300), rng.uniform(-1.0, 1.0, 300), rng.uniform(2.0, 5.0, 300)]
    R_true = _rotation_about((0.2, 1.0, 0.1), 4.0)
    t_true = np.array([-0.12, 0.01, 0.03])  # x_src = R x_ref + t
    x_ref = points / points[:, 2:]
    in_src = points @ R_true.T + t_true
    x_src = in_src / in_src[:, 2:]
    unit = t_true / np.linalg.norm(t_true)
    # Start 2 degrees and about 17 degrees of direction away, with the prior at the start.
    R0 = _rotation_about((1.0, 0.0, 0.3), 2.0) @ R_true
    t0 = unit + np.array([0.0, 0.3, 0.0])
    t0 /= np.linalg.norm(t0)
    weak = PoseCorrectionConfig(rotation_prior_deg=1e3)
    R, t, _ = refine_relative_pose(x_ref, x_src, R0, t0, R0, t0, 300.0, weak, prior_direction_std=1e3)
    assert _angle_deg(R @ R_true.T) < 1e-4
    assert _direction_error_deg(t, unit) < 1e-3
    # A prior far stronger than the matches holds the pose where it is.
    strong = PoseCorrectionConfig(rotation_prior_deg=1e-6)
    R, t, _ = refine_relative_pose(x_ref, x_src, R0, t0, R0, t0, 300.0, strong, prior_direction_std=1e-8)
    assert _angle_deg(R @ R0.T) < 1e-3 and _direction_error_deg(t, t0) < 1e-3


@pytest.fixture(scope="module")
def room():
    """Frames 0 and 12 (about 13 cm apart) of a held-out synthetic room at 320x256, exact poses."""
    seq = synthetic.make_sequence(SEED, 13, 256, 320, fps=30.0, frame_indices=[0, 12])
    return seq.images, seq.K, seq.cam_to_world


def _given(c2w: torch.Tensor) -> torch.Tensor:
    """The source pose with a SLAM-sized error: 2 degrees about a tilted axis, and its centre 3 cm off across
    the baseline (the error a direction can show)."""
    error = pose_from_axis_angle(torch.tensor([0.3, 1.0, 0.2]) / math.sqrt(1.13) * math.radians(2.0),
                                 torch.tensor([0.0, 0.0, 0.0]))
    wrong = c2w.clone()
    wrong[1] = c2w[1] @ error
    baseline = c2w[1, :3, 3] - c2w[0, :3, 3]
    across = torch.linalg.cross(baseline, torch.tensor([0.0, 1.0, 0.0]))
    wrong[1, :3, 3] += 0.03 * across / across.norm()
    return wrong


def _relative(c2w: torch.Tensor) -> np.ndarray:
    return (affine_inverse(c2w[1:2]) @ c2w[0:1])[0].double().numpy()  # reference -> source


def test_a_rendered_rooms_rotation_and_direction_are_corrected(room):
    images, K, c2w = room
    truth, given = _relative(c2w), _relative(_given(c2w))
    assert _angle_deg(given[:3, :3] @ truth[:3, :3].T) == pytest.approx(2.0, abs=1e-3)
    result = correct_relative_pose(images[0], images[1], K.numpy(), K.numpy(), given)
    assert result.corrected and result.matches > 100
    rotation_error = _angle_deg(result.pose[:3, :3] @ truth[:3, :3].T)
    centre_true, centre = -truth[:3, :3].T @ truth[:3, 3], -result.pose[:3, :3].T @ result.pose[:3, 3]
    centre_given = -given[:3, :3].T @ given[:3, 3]
    assert rotation_error < 0.3, rotation_error
    assert _direction_error_deg(centre_given, centre_true) > 15.0  # 3 cm across a 9 cm baseline
    assert _direction_error_deg(centre, centre_true) < 6.0
    # The length is the given centre's projection on the new direction.
    assert np.linalg.norm(centre) == pytest.approx(centre_given @ centre / np.linalg.norm(centre), rel=1e-9)
    assert result.rotation_change_deg == pytest.approx(_angle_deg(result.pose[:3, :3] @ given[:3, :3].T), abs=1e-3)


def test_correct_poses_from_matches_keeps_the_reference_and_is_deterministic(room):
    images, K, c2w = room
    given = _given(c2w)[None]
    first, corrected = correct_poses_from_matches(images[None], K.expand(1, 2, 3, 3), given)
    second, _ = correct_poses_from_matches(images[None], K.expand(1, 2, 3, 3), given)
    assert corrected == 1 and torch.equal(first, second)
    assert first.dtype == given.dtype and torch.equal(first[0, 0], given[0, 0])
    R_out = (affine_inverse(first[0, 1:2]) @ first[0, 0:1])[0, :3, :3].double().numpy()
    assert _angle_deg(R_out @ _relative(c2w)[:3, :3].T) < 0.3


def test_an_exact_pose_is_kept_bit_for_bit(room):
    images, K, c2w = room
    truth = _relative(c2w)
    result = correct_relative_pose(images[0], images[1], K.numpy(), K.numpy(), truth)
    assert not result.corrected and result.matches > 100 and np.array_equal(result.pose, truth)
    # Without the gate the same matches would move it, a little: the gate is what keeps it.
    moved = correct_relative_pose(images[0], images[1], K.numpy(), K.numpy(), truth,
                                  PoseCorrectionConfig(min_gain_per_match=0.0))
    assert moved.corrected and 0.0 < moved.rotation_change_deg < 0.3


def test_images_without_features_keep_the_given_pose_bit_for_bit(room):
    _, K, c2w = room
    flat = torch.full((1, 2, 3, 256, 320), 0.5)
    given = _given(c2w)[None]
    out, corrected = correct_poses_from_matches(flat, K.expand(1, 2, 3, 3), given)
    assert corrected == 0 and torch.equal(out, given)
    result = correct_relative_pose(flat[0, 0], flat[0, 1], K.numpy(), K.numpy(), _relative(given[0]))
    assert not result.corrected and result.matches == 0 and np.array_equal(result.pose, _relative(given[0]))
    # Non-finite poses are passed on as they are, for the model's input checks to refuse.
    images = room[0][None]
    broken = given.clone()
    broken[0, 1, 0, 3] = float("nan")
    out, corrected = correct_poses_from_matches(images, K.expand(1, 2, 3, 3), broken)
    assert corrected == 0 and torch.equal(out[:, :, :3, :3], broken[:, :, :3, :3]) and out[0, 1, 0, 3].isnan()


def test_a_correction_beyond_the_limit_keeps_the_given_pose(room):
    images, K, c2w = room
    given = _relative(_given(c2w))
    strict = PoseCorrectionConfig(max_rotation_change_deg=0.5)  # the needed correction is about 2 degrees
    result = correct_relative_pose(images[0], images[1], K.numpy(), K.numpy(), given, strict)
    assert not result.corrected and result.matches > 100 and np.array_equal(result.pose, given)


@pytest.mark.parametrize("change", [{"ratio": 1.0}, {"features": 4}, {"rotation_prior_deg": 0.0},
                                    {"max_rotation_change_deg": -1.0}, {"iterations": 0},
                                    {"min_gain_per_match": -0.1}])
def test_the_config_refuses_what_cannot_work(change):
    with pytest.raises(ValueError):
        PoseCorrectionConfig(**change)
