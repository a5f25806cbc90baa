"""Relative-pose correction from image features: SLAM-level rotation and direction error taken out before depth.

Why: a SLAM or VIO pose errs by about a degree and a few centimetres per frame, and depth from a plane sweep is
only as good as the relative pose it is given (riav_core.evaluation.exact_matching: even exact matches
triangulated with such poses score abs-rel 0.43). Two images fix their relative rotation and the direction of
their baseline, though not its length. So each source's pose relative to the reference is re-estimated from
SIFT matches, while the given poses keep what images cannot see: the baseline's length and the reference pose.

Per view pair: SIFT matches (ratio test) -> an essential matrix (OpenCV's USAC_ACCURATE, a seeded RANSAC with
local optimisation) -> two Gauss-Newton refinements of the 5-DoF relative pose (rotation, unit translation),
one started from the given pose and one from the essential matrix, each minimising the Cauchy-robust Sampson
error of every match plus a Gaussian prior towards the given pose. The prior only decides along directions the
matches cannot resolve (a planar scene's rotation-translation ambiguity), where an essential matrix alone goes
wrong. The lower-cost refinement wins; its baseline length is the given baseline projected on the new direction.
The given pose stays, bit for bit, where too few matches are found, where the matches agree with it nearly as
well as with the correction (`min_gain_per_match`: exact poses are kept), or where the correction would exceed
`max_rotation_change_deg`.

Not part of the authors' model: a classical step in front of it, for the torch and onnxruntime backends alike.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from riav_core.geometry import affine_inverse, relative_poses

Features = tuple[np.ndarray, np.ndarray | None]  # keypoint pixel coordinates [M,2], SIFT descriptors [M,128]

__all__ = ["PoseCorrectionConfig", "PairCorrection", "correct_relative_pose", "correct_poses_from_matches",
           "refine_relative_pose"]


@dataclass(frozen=True)
class PoseCorrectionConfig:
    """What to match, and how far to trust the given poses."""

    features: int = 4000                 #: SIFT keypoints per image at most
    contrast_threshold: float = 0.01     #: SIFT's; lower than its 0.04 default finds enough in indoor images
    ratio: float = 0.8                   #: Lowe's ratio test on the two nearest descriptors
    ransac_threshold_px: float = 0.75    #: inlier distance of the essential-matrix RANSAC
    min_matches: int = 15                #: fewer matches (or RANSAC inliers) keep the given pose
    rotation_prior_deg: float = 3.0      #: std of the given relative rotation's error, per axis
    centre_prior_m: float = 0.06         #: std of the given source centre's error relative to the reference
    robust_scale_px: float = 1.0         #: Cauchy scale of the Sampson error
    iterations: int = 15                 #: Gauss-Newton steps per refinement at most
    #: A correction larger than this is a failed match, not a pose error: keep the given pose.
    max_rotation_change_deg: float = 6.0
    #: Adopt the correction only where it lowers the matches' robust Sampson cost by at least this much per
    #: match: the images must contradict the given pose. On the synthetic benchmark's 96 view pairs the lowering
    #: is 0.005 per match (median; 0.026 at the 90th percentile) with exact poses, and 0.75 (0.16 at the 10th
    #: percentile) with 0.25 degree + 0.5 cm of error per frame.
    min_gain_per_match: float = 0.05

    def __post_init__(self) -> None:
        if self.features < 8 or self.min_matches < 8 or self.iterations < 1:
            raise ValueError(f"need features >= 8, min_matches >= 8 and iterations >= 1, got {self.features}, "
                             f"{self.min_matches}, {self.iterations}")
        if not 0.0 < self.ratio < 1.0:
            raise ValueError(f"ratio must be in (0, 1), got {self.ratio}")
        positive = (self.contrast_threshold, self.ransac_threshold_px, self.rotation_prior_deg,
                    self.centre_prior_m, self.robust_scale_px, self.max_rotation_change_deg)
        if min(positive) <= 0:
            raise ValueError(f"thresholds, priors and scales must be > 0, got {positive}")
        if self.min_gain_per_match < 0:
            raise ValueError(f"min_gain_per_match must be >= 0, got {self.min_gain_per_match}")


@dataclass(frozen=True)
class PairCorrection:
    """One view pair's outcome: the reference-to-source pose to use and why."""

    pose: np.ndarray              #: [4,4] reference-to-source, float64
    corrected: bool               #: False: the given pose, unchanged
    matches: int                  #: ratio-test matches found
    rotation_change_deg: float    #: how far the rotation moved (0 where not corrected)


# -------------------------------------------------------------------------------------------------------
# Geometry of the 5-DoF relative pose: x_src ~ R x_ref + t, |t| = 1
# -------------------------------------------------------------------------------------------------------


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis_angle, dtype=np.float64).reshape(3, 1))[0]


def _axis_angle(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(_axis_angle(R))))


def _tangent_basis(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(t, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(t, e1)


def _sampson(R: np.ndarray, t: np.ndarray, x_ref: np.ndarray, x_src: np.ndarray) -> np.ndarray:
    """First-order geometric distance of each match [M] to the epipolar constraint of E = [t]x R (normalised
    image coordinates, rows of x_* homogeneous [M,3])."""
    E = _skew(t) @ R
    line_src = x_ref @ E.T        # epipolar lines in the source
    line_ref = x_src @ E          # and in the reference
    algebraic = np.sum(x_src * line_src, axis=1)
    norm = line_src[:, 0] ** 2 + line_src[:, 1] ** 2 + line_ref[:, 0] ** 2 + line_ref[:, 1] ** 2
    return algebraic / np.sqrt(np.maximum(norm, 1e-30))


def _robust_cost(R: np.ndarray, t: np.ndarray, x_ref: np.ndarray, x_src: np.ndarray, residual_scale: float) -> float:
    """Sum over matches of log(1 + (Sampson distance · residual_scale)^2): the data term of the refinement."""
    return float(np.sum(np.log1p((_sampson(R, t, x_ref, x_src) * residual_scale) ** 2)))


def refine_relative_pose(x_ref: np.ndarray, x_src: np.ndarray, R0: np.ndarray, t0: np.ndarray,
                         R_prior: np.ndarray, t_prior: np.ndarray, focal_px: float,
                         config: PoseCorrectionConfig = PoseCorrectionConfig(),
                         prior_direction_std: float = 1.0) -> tuple[np.ndarray, np.ndarray, float]:
    """Gauss-Newton (IRLS) from (R0, unit t0): the rotation and unit translation minimising
    sum log(1 + (sampson·focal/scale)^2) + |log(R R_prior^T)/σ_r|^2 + |(t − t_prior)/σ_t|^2.
    x_* [M,3] homogeneous normalised coordinates; σ_t (`prior_direction_std`) is in units of the unit vector.
    Returns (R, t, cost)."""
    e1, e2 = _tangent_basis(t0)
    sigma_r = np.radians(config.rotation_prior_deg)
    residual_scale = focal_px / config.robust_scale_px

    def pose(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = t0 + p[3] * e1 + p[4] * e2
        return _rotation(p[:3]) @ R0, t / np.linalg.norm(t)

    def prior(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.concatenate([_axis_angle(R @ R_prior.T) / sigma_r, (t - t_prior) / prior_direction_std])

    def residuals(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R, t = pose(p)
        return _sampson(R, t, x_ref, x_src) * residual_scale, prior(R, t)

    def cost(p: np.ndarray) -> float:
        R, t = pose(p)
        return _robust_cost(R, t, x_ref, x_src, residual_scale) + float(np.sum(prior(R, t) ** 2))

    p = np.zeros(5)
    current = cost(p)
    step_size = 1e-7
    for _ in range(config.iterations):
        data, prior_rows = residuals(p)
        r = np.concatenate([data, prior_rows])
        weights = np.concatenate([1.0 / (1.0 + data ** 2), np.ones_like(prior_rows)])  # Cauchy IRLS, prior as is
        J = np.empty((r.size, 5))
        for k in range(5):
            moved = p.copy()
            moved[k] += step_size
            J[:, k] = (np.concatenate(residuals(moved)) - r) / step_size
        H = J.T @ (weights[:, None] * J)
        g = J.T @ (weights * r)
        damping = 1e-3
        for _ in range(8):  # Levenberg: grow the damping until the step lowers the cost
            step = -np.linalg.solve(H + damping * np.diag(np.diag(H)) + 1e-12 * np.eye(5), g)
            trial = cost(p + step)
            if trial < current:
                p, current = p + step, trial
                break
            damping *= 10.0
        else:
            break
        if np.abs(step).max() < 1e-10:
            break
    R, t = pose(p)
    return R, t, current


# -------------------------------------------------------------------------------------------------------
# Matching and one view pair
# -------------------------------------------------------------------------------------------------------


def _grey_u8(image: torch.Tensor) -> np.ndarray:
    """[3,H,W] in [0,1] -> uint8 grey [H,W] for SIFT."""
    rgb = (image.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def _features(grey: np.ndarray, config: PoseCorrectionConfig) -> Features:
    sift = cv2.SIFT_create(nfeatures=config.features, contrastThreshold=config.contrast_threshold)
    keypoints, descriptors = sift.detectAndCompute(grey, None)
    points = np.array([k.pt for k in keypoints], dtype=np.float64).reshape(-1, 2)
    return points, descriptors


def _matches(reference: Features, source: Features, config: PoseCorrectionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [M,2] of the ratio-test matches, reference and source."""
    (p_ref, d_ref), (p_src, d_src) = reference, source
    if d_ref is None or d_src is None or len(p_ref) < 2 or len(p_src) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d_ref, d_src, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < config.ratio * m[1].distance]
    return (p_ref[[m.queryIdx for m in good]].reshape(-1, 2), p_src[[m.trainIdx for m in good]].reshape(-1, 2))


def _normalised(pixels: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[M,2] pixel coordinates (OpenCV's: pixel centres at integers) -> [M,3] rays with z = 1."""
    homogeneous = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1)
    return homogeneous @ np.linalg.inv(K).T


def _essential_candidate(x_ref: np.ndarray, x_src: np.ndarray, focal_px: float,
                         config: PoseCorrectionConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, unit t) of the essential matrix the matches support best, or None."""
    try:
        E, inliers = cv2.findEssentialMat(x_ref[:, :2], x_src[:, :2], np.eye(3), method=cv2.USAC_ACCURATE,
                                          prob=0.9999, threshold=config.ransac_threshold_px / focal_px)
    except cv2.error:  # degenerate samples (e.g. all matches on a line)
        return None
    if E is None or E.shape != (3, 3) or inliers is None or int(inliers.sum()) < config.min_matches:
        return None
    _, R, t, _ = cv2.recoverPose(E, x_ref[:, :2], x_src[:, :2], np.eye(3), mask=inliers)
    return R, t.ravel() / np.linalg.norm(t)


def correct_relative_pose(reference: torch.Tensor, source: torch.Tensor, K_ref: np.ndarray, K_src: np.ndarray,
                          T: np.ndarray, config: PoseCorrectionConfig = PoseCorrectionConfig()) -> PairCorrection:
    """One view pair: images [3,H,W] in [0,1], intrinsics [3,3] in pixels, the given reference-to-source pose
    T [4,4]. Returns the pose to use (see the module docstring)."""
    return _correct_pair(_features(_grey_u8(reference), config), _features(_grey_u8(source), config), K_ref,
                         K_src, T, config)


def _correct_pair(reference: Features, source: Features, K_ref: np.ndarray, K_src: np.ndarray, T: np.ndarray,
                  config: PoseCorrectionConfig) -> PairCorrection:
    T = np.asarray(T, dtype=np.float64)
    K_ref, K_src = np.asarray(K_ref, dtype=np.float64), np.asarray(K_src, dtype=np.float64)
    pixels_ref, pixels_src = _matches(reference, source, config)
    unchanged = PairCorrection(T, False, len(pixels_ref), 0.0)
    baseline = float(np.linalg.norm(T[:3, 3]))
    if len(pixels_ref) < config.min_matches or baseline < 1e-9:
        return unchanged
    x_ref, x_src = _normalised(pixels_ref, K_ref), _normalised(pixels_src, K_src)
    focal = float(np.sqrt(K_ref[0, 0] * K_ref[1, 1]))
    R_given, t_given = T[:3, :3], T[:3, 3] / baseline
    direction_std = config.centre_prior_m / baseline  # a centre error of σ turns the unit vector by ~σ/|t|
    starts = [(R_given, t_given)]
    essential = _essential_candidate(x_ref, x_src, focal, config)
    if essential is not None:
        R_e, t_e = essential
        starts.append((R_e, t_e if t_e @ t_given >= 0 else -t_e))  # E fixes t up to sign: the given one decides
    refined = [refine_relative_pose(x_ref, x_src, R0, t0, R_given, t_given, focal, config, direction_std)
               for R0, t0 in starts]
    R, t, _ = min(refined, key=lambda candidate: candidate[2])
    if not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
        return unchanged
    change = _angle_deg(R @ R_given.T)
    residual_scale = focal / config.robust_scale_px
    gain = (_robust_cost(R_given, t_given, x_ref, x_src, residual_scale)
            - _robust_cost(R, t, x_ref, x_src, residual_scale)) / len(x_ref)
    if change > config.max_rotation_change_deg or gain < config.min_gain_per_match:
        return unchanged
    # The source centre in the reference frame is -R^T t·length; its length is the given one's projection on the
    # new direction (unbiased where the direction is right, unlike |c|, which an error across it lengthens).
    centre_given = -R_given.T @ T[:3, 3]
    direction = -R.T @ t
    length = max(float(direction @ centre_given), 0.25 * baseline)
    pose = np.eye(4)
    pose[:3, :3] = R
    pose[:3, 3] = -R @ (direction * length)
    return PairCorrection(pose, True, len(pixels_ref), change)


def correct_poses_from_matches(images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                               config: PoseCorrectionConfig = PoseCorrectionConfig()) -> tuple[torch.Tensor, int]:
    """Every source of a batch: images [B,N,3,H,W] in [0,1], intrinsics [B,N,3,3], cam_to_world [B,N,4,4]
    (reference first) -> (cam_to_world with each source's pose corrected relative to the reference, how many
    were corrected). The reference poses are kept; the result has cam_to_world's dtype and device."""
    out = cam_to_world.detach().clone()
    poses = cam_to_world.detach().double().cpu()
    K = intrinsics.detach().double().cpu().numpy()
    if not (torch.isfinite(poses).all() and np.isfinite(K).all()):
        return out, 0  # the model's input checks say what is wrong; nothing here to correct
    given = relative_poses(poses).numpy()  # reference-to-source [B,N-1,4,4], as the model forms them
    corrected = 0
    for b in range(images.shape[0]):
        reference = _features(_grey_u8(images[b, 0]), config)
        for j in range(1, images.shape[1]):
            source = _features(_grey_u8(images[b, j]), config)
            result = _correct_pair(reference, source, K[b, 0], K[b, j], given[b, j - 1], config)
            if result.corrected:
                out[b, j] = (poses[b, 0] @ affine_inverse(torch.from_numpy(result.pose))).to(out)
                corrected += 1
    return out, corrected
