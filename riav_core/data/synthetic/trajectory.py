"""Camera trajectories inside a room: collision-free B-spline paths, varying speed, gaze and hand tremor.

Planned in float64 numpy (many tiny array ops, where torch's thread pool only costs), with every random
number drawn from the torch generator of the seed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from riav_core.data.synthetic.config import TrajectoryConfig
from riav_core.data.synthetic.linalg import axis_angle_to_matrix
from riav_core.data.synthetic.sampling import rand, randn, scalar
from riav_core.data.synthetic.scene import Scene


@dataclass(frozen=True)
class _Obstacles:
    """CPU float64 copy of the scene geometry that path planning queries thousands of times."""

    room_min: np.ndarray  # [3]
    room_max: np.ndarray  # [3]
    box_center: np.ndarray  # [B,3]
    box_rotation: np.ndarray  # [B,3,3] world_from_box
    box_half_size: np.ndarray  # [B,3]
    sphere_center: np.ndarray  # [S,3]
    sphere_radius: np.ndarray  # [S]
    gaze_targets: np.ndarray  # [T,3]
    gaze_weights: np.ndarray  # [T]

    @staticmethod
    def of(scene: Scene) -> "_Obstacles":
        def np64(t: Tensor) -> np.ndarray:
            return t.detach().cpu().double().numpy()

        return _Obstacles(
            np64(scene.room_min), np64(scene.room_max), np64(scene.box_center), np64(scene.box_rotation),
            np64(scene.box_half_size), np64(scene.sphere_center), np64(scene.sphere_radius),
            np64(scene.gaze_targets), np64(scene.gaze_weights),
        )


def _clearance(obstacles: _Obstacles, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    to_wall = np.minimum(points - obstacles.room_min, obstacles.room_max - points).min(axis=-1)
    to_object = np.full(points.shape[0], np.inf)
    if obstacles.box_center.shape[0]:
        local = np.einsum("pbj,bji->pbi", points[:, None, :] - obstacles.box_center[None], obstacles.box_rotation)
        q = np.abs(local) - obstacles.box_half_size[None]
        box_distance = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
        to_object = np.minimum(to_object, box_distance.min(axis=-1))
    if obstacles.sphere_center.shape[0]:
        sphere_distance = np.linalg.norm(points[:, None, :] - obstacles.sphere_center[None], axis=-1)
        to_object = np.minimum(to_object, (sphere_distance - obstacles.sphere_radius[None]).min(axis=-1))
    return to_wall, to_object


def clearance(scene: Scene, points: Tensor) -> tuple[Tensor, Tensor]:
    """Distances (metres) of points [P,3] to the room boundary and to the nearest object (negative inside)."""
    to_wall, to_object = _clearance(_Obstacles.of(scene), np.asarray(torch.as_tensor(points).detach().cpu().double()))
    return torch.from_numpy(to_wall), torch.from_numpy(to_object)


def _free_margin(obstacles: _Obstacles, points: np.ndarray, config: TrajectoryConfig, slack: float = 1.0) -> np.ndarray:
    """How far (metres) points stay inside the allowed camera region; >= 0 means allowed."""
    to_wall, to_object = _clearance(obstacles, points)
    return np.minimum(to_wall - slack * config.wall_margin_m, to_object - slack * config.object_margin_m)


def _height_range(obstacles: _Obstacles, config: TrajectoryConfig) -> tuple[float, float]:
    top = float(obstacles.room_max[2]) - config.wall_margin_m
    low = max(config.height_m[0], config.wall_margin_m)
    high = min(config.height_m[1], top)
    return (low, max(low, high))




def _sample_free_point(g: torch.Generator, obstacles: _Obstacles, config: TrajectoryConfig, tries: int = 200) -> np.ndarray:
    """A random camera centre in free space (the most clearance found if none satisfies the margins)."""
    size = obstacles.room_max
    z_low, z_high = _height_range(obstacles, config)
    m = config.wall_margin_m
    low = np.array([m, m, z_low])
    high = np.array([size[0] - m, size[1] - m, z_high])
    candidates = low + (high - low) * rand(g, tries, 3)
    margin = _free_margin(obstacles, candidates, config)
    free = np.flatnonzero(margin >= 0)
    return candidates[free[0]] if free.size else candidates[margin.argmax()]


def _waypoints(g: torch.Generator, obstacles: _Obstacles, config: TrajectoryConfig, path_length_m: float) -> np.ndarray:
    """A random walk of waypoints in free space whose straight segments are collision free."""
    z_low, z_high = _height_range(obstacles, config)
    points = [_sample_free_point(g, obstacles, config)]
    heading = 2 * math.pi * float(rand(g, 1)[0])
    length = 0.0
    steps = np.linspace(0.0, 1.0, 16)[:, None]
    turn_std = math.radians(config.turn_std_deg)
    while length < path_length_m and len(points) < 200:
        current = points[-1]
        # Draw all tries at once; take the first whose segment is free.
        tries = 40
        headings = heading + turn_std * randn(g, tries)
        lengths = config.waypoint_step_m[0] + (config.waypoint_step_m[1] - config.waypoint_step_m[0]) * rand(g, tries)
        dz = config.vertical_step_m * randn(g, tries)
        candidates = current + np.stack([lengths * np.cos(headings), lengths * np.sin(headings), dz], axis=-1)
        candidates[:, 2] = np.clip(candidates[:, 2], z_low, z_high)
        segments = current[None, None] + steps[None] * (candidates - current)[:, None]  # [tries,16,3]
        free = (_free_margin(obstacles, segments.reshape(-1, 3), config) >= 0).reshape(tries, -1).all(axis=-1)
        if free.any():
            k = int(np.flatnonzero(free)[0])
            candidate, heading = candidates[k], float(headings[k])
        else:  # boxed in: walk back where we came from (always free), facing the other way
            candidate = points[-2] if len(points) > 1 else _sample_free_point(g, obstacles, config)
            heading += math.pi
        length += float(np.linalg.norm(candidate - current))
        points.append(candidate)
    return np.stack(points)


def _bspline_path(control: np.ndarray, samples_per_segment: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Dense samples [S,3] of a uniform cubic B-spline through clamped control points, and their arc length [S]."""
    control = np.concatenate([control[:1], control[:1], control, control[-1:], control[-1:]])
    u = np.linspace(0.0, 1.0, samples_per_segment + 1)[:-1]
    basis = np.stack([(1 - u) ** 3, 3 * u**3 - 6 * u**2 + 4, -3 * u**3 + 3 * u**2 + 3 * u + 1, u**3], axis=-1) / 6.0
    windows = np.stack([control[k : k + 4] for k in range(control.shape[0] - 3)])  # [segments,4,3]
    dense = np.einsum("uk,skc->suc", basis, windows).reshape(-1, 3)
    dense = np.concatenate([dense, control[-1:]])  # u = 1 of the last segment is the clamped end point
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=-1))])
    return dense, arc


def _interpolate_path(dense: np.ndarray, arc: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Points at arc-length positions ``distance`` [N] along a densely sampled path."""
    return np.stack([np.interp(distance, arc, dense[:, k]) for k in range(3)], axis=-1)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _sinusoids(g: torch.Generator, times: np.ndarray, amplitude: float, freq_hz: tuple[float, float], terms: int) -> np.ndarray:
    """A smooth random signal: sum of ``terms`` sinusoids with random frequencies and phases, peak ~ amplitude."""
    freqs = freq_hz[0] + (freq_hz[1] - freq_hz[0]) * rand(g, terms)
    phases = 2 * math.pi * rand(g, terms)
    signal = np.sin(2 * math.pi * freqs[None] * times[:, None] + phases[None]).sum(axis=-1)
    return amplitude * signal / math.sqrt(terms)


def _speed_profile(g: torch.Generator, times: np.ndarray, config: TrajectoryConfig) -> np.ndarray:
    """Walking speed (m/s) over time: a random mean, low-frequency modulation, and smooth pauses."""
    mean = scalar(g, *config.speed_mps)
    speed = mean * np.maximum(1.0 + _sinusoids(g, times, config.speed_variation, (0.05, 0.4), 2), 0.05)
    duration = float(times[-1]) if times.size else 0.0
    num_pauses = int(torch.poisson(torch.tensor([config.pause_rate_hz * duration], dtype=torch.float64), generator=g)[0])
    ramp = 0.3  # seconds to stop or start moving
    for _ in range(num_pauses):
        start = scalar(g, 0.0, max(duration, 1e-6))
        length = scalar(g, *config.pause_duration_s)
        # 1 inside [start, start + length], easing to 0 over `ramp` seconds on both sides.
        stop_factor = _smoothstep((times - start) / ramp + 1.0) * _smoothstep((start + length - times) / ramp + 1.0)
        speed = speed * (1.0 - stop_factor)
    return speed


def _gaze_directions(
    g: torch.Generator, obstacles: _Obstacles, positions: np.ndarray, times: np.ndarray, config: TrajectoryConfig
) -> np.ndarray:
    """Unit viewing directions [N,3]: hold a target, then turn (sometimes fast) to the next one."""
    targets, weights = obstacles.gaze_targets, obstacles.gaze_weights
    duration = float(times[-1]) + 1.0
    # Horizontal distance of every target from every camera centre [T,N]: a target passed closely (or
    # right below the camera) would whip the view around, so targets must stay far for their whole use.
    horizontal = np.linalg.norm(targets[:, None, :2] - positions[None, :, :2], axis=-1)
    chosen, switch_times, turn_lengths = [], [], []
    clock = 0.0
    while True:
        hold = scalar(g, *config.gaze_hold_s)
        fast = scalar(g, 0.0, 1.0) < config.fast_turn_prob
        turn = scalar(g, *(config.fast_turn_s if fast else config.gaze_transition_s))
        # Frames during which this target is (partly) looked at: its own turn-in, the hold, the turn-out.
        previous_turn = turn_lengths[-1] if turn_lengths else 0.0
        window = (times >= clock - previous_turn) & (times <= clock + hold + turn)
        closest = horizontal[:, window].min(axis=-1) if window.any() else horizontal[:, 0]
        preference = np.minimum(closest / config.preferred_target_distance_m, 1.0)
        allowed = weights * preference * (closest >= config.min_target_distance_m)
        if chosen:
            allowed[chosen[-1]] = 0.0
        if allowed.sum() <= 0:  # nothing far enough: take the farthest targets
            allowed = weights * (closest >= closest.max() * 0.8)
        chosen.append(int(torch.multinomial(torch.from_numpy(allowed), 1, generator=g)[0]))
        clock += hold
        if clock > duration:
            break
        switch_times.append(clock)
        turn_lengths.append(turn)
        clock += turn

    def towards(target_index: int) -> np.ndarray:
        d = targets[target_index][None] - positions
        return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)

    direction = towards(chosen[0])
    for k, (start, turn) in enumerate(zip(switch_times, turn_lengths)):
        w = _smoothstep((times - start) / turn)[:, None]
        nxt = towards(chosen[k + 1])
        # Spherical interpolation keeps the turn rate even across the turn.
        angle = np.arccos(np.clip((direction * nxt).sum(-1, keepdims=True), -1.0, 1.0))
        sin = np.sin(angle)
        with np.errstate(invalid="ignore", divide="ignore"):
            slerp = (np.sin((1 - w) * angle) * direction + np.sin(w * angle) * nxt) / sin
        direction = np.where(sin > 1e-4, slerp, (1 - w) * direction + w * nxt)
        direction = direction / np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1e-9)
    # Limit elevation so the camera mostly looks at content, not straight at floor or ceiling.
    max_z = math.sin(math.radians(config.max_pitch_deg))
    horizontal_dir = direction[:, :2]
    norm = np.linalg.norm(horizontal_dir, axis=-1, keepdims=True)
    horizontal_dir = np.where(norm > 1e-6, horizontal_dir / np.maximum(norm, 1e-12), np.array([1.0, 0.0]))
    z = np.clip(direction[:, 2:], -max_z, max_z)
    return np.concatenate([horizontal_dir * np.sqrt(1 - z * z), z], axis=-1)


def _look_rotation(forward: np.ndarray) -> np.ndarray:
    """World_from_camera rotations [N,3,3] with optical axis ``forward`` and image rows pointing down (z up)."""
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right = right / np.maximum(np.linalg.norm(right, axis=-1, keepdims=True), 1e-9)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=-1)


def make_trajectory(
    scene: Scene,
    num_frames: int,
    seed: int,
    fps: float = 30.0,
    config: TrajectoryConfig = TrajectoryConfig(),
) -> Tensor:
    """Camera-to-world poses [N,4,4] (float32, on the scene's device) of a smooth path inside the room.

    The centre follows a cubic B-spline through random collision-free waypoints, at a speed that varies slowly
    and sometimes stops; the optical axis tracks gaze targets on scene content with smooth (sometimes fast)
    turns; hand tremor adds small rotations and translations. Deterministic per ``seed``.
    """
    g = torch.Generator().manual_seed(int(seed))
    obstacles = _Obstacles.of(scene)
    times = np.arange(num_frames, dtype=np.float64) / fps
    # Integrate the speed on a grid 4x finer than the frames so pauses and ramps are resolved.
    fine_times = np.arange(max(num_frames, 1) * 4, dtype=np.float64) / (fps * 4)
    speed = _speed_profile(g, fine_times, config)
    travelled_fine = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) / (fps * 4))])
    travelled = travelled_fine[::4][:num_frames]
    needed = float(travelled[-1]) if num_frames else 0.0

    best, best_margin = None, -math.inf
    for _ in range(config.max_attempts):
        control = _waypoints(g, obstacles, config, 1.5 * needed + 1.0)
        dense, arc = _bspline_path(control)
        if float(arc[-1]) < needed:
            continue
        positions = _interpolate_path(dense, arc, travelled)
        margin = float(_free_margin(obstacles, positions, config, slack=0.7).min())
        if margin > best_margin:
            best, best_margin = positions, margin
        if margin >= 0:
            break
    if best is None:  # path too short every time (tiny room): stand still and look around
        best = np.repeat(_sample_free_point(g, obstacles, config)[None], num_frames, axis=0)
    positions = best

    forward = _gaze_directions(g, obstacles, positions, times, config)
    rotation = _look_rotation(forward)
    jitter = np.stack(
        [
            _sinusoids(g, times, math.radians(config.jitter_deg), (0.3, 2.0), 3),  # pitch (about camera x)
            _sinusoids(g, times, math.radians(config.jitter_deg), (0.3, 2.0), 3),  # yaw (about camera y)
            _sinusoids(g, times, math.radians(config.roll_deg), (0.05, 0.5), 2),  # roll (about optical axis)
        ],
        axis=-1,
    )
    rotation = rotation @ axis_angle_to_matrix(torch.from_numpy(jitter)).numpy()
    shake = np.stack([_sinusoids(g, times, config.shake_m, (0.8, 3.0), 2) for _ in range(3)], axis=-1)
    pose = np.tile(np.eye(4), (num_frames, 1, 1))
    pose[:, :3, :3] = rotation
    pose[:, :3, 3] = positions + shake
    return torch.from_numpy(pose).to(device=scene.device, dtype=torch.float32)
