"""Synthetic posed RGB-D sequences: procedural rooms rendered by analytic ray casting.

Why: training and testing multi-view depth needs images whose depth and poses are known *exactly*. A room
(floor, ceiling, four walls) filled with boxes, slanted boards, poles, wall panels and spheres is ray cast
in torch (ray-plane / ray-box / ray-sphere, nearest hit), so the depth is the exact z-depth of the hit point.
Textures are 3-D procedural functions of the hit point (world or object coordinates) and shading is
Lambertian (view independent), so every view of a surface point has the same colour: the sequences are
photometrically multi-view consistent, which is what plane sweeps and cost volumes assume. Two options, off by
default, make them less ideal on purpose (``SceneConfig``): glossy surfaces, whose highlight moves with the
viewpoint, and multi-scale textures, from millimetre grain to patterns metres across.

Conventions: world frame z up, floor at z = 0, room spanning [room_min, room_max] (metres). Poses are
camera-to-world 4x4, camera axes OpenCV (x right, y down, z forward). Pixel (x, y) is the integer
column/row index (pixel centres at integers). Depth is z-depth in metres, 0 where nothing was hit.

Everything random is drawn from a ``torch.Generator`` on the CPU, so a seed gives the same scene and
trajectory on any device; only rendering runs on ``device``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from riav_core.text import clip_repr

_NO_HIT = float("inf")


# --------------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneConfig:
    """How procedural rooms are drawn. Ranges are (low, high), sampled uniformly; counts are inclusive."""

    room_size_min_m: tuple[float, float, float] = (3.5, 3.5, 2.4)  # smallest room extent along x, y, z
    room_size_max_m: tuple[float, float, float] = (8.0, 7.0, 3.2)  # largest room extent along x, y, z
    num_boxes: tuple[int, int] = (3, 7)  # furniture-like boxes standing on the floor
    stacked_box_prob: float = 0.3  # chance that a floor box carries a smaller box on top
    box_size_m: tuple[float, float] = (0.3, 1.4)  # box edge lengths
    num_slanted_planes: tuple[int, int] = (1, 3)  # thin boards tilted 20-70 degrees from vertical
    num_poles: tuple[int, int] = (1, 4)  # thin vertical or horizontal bars (thin structures)
    pole_width_m: tuple[float, float] = (0.03, 0.10)
    num_wall_panels: tuple[int, int] = (1, 4)  # posters / pictures a few cm in front of a wall
    num_spheres: tuple[int, int] = (1, 3)
    sphere_radius_m: tuple[float, float] = (0.12, 0.5)
    wall_object_bias: float = 0.6  # chance that a floor object is placed within 1 m of a wall
    low_texture_prob: float = 0.15  # chance that a surface is nearly uniform (hard for matching)
    noise_frequency_cpm: tuple[float, float] = (0.8, 6.0)  # base value-noise frequency, cycles per metre
    #: Glossy surfaces (0 = none, today's Lambertian rooms): this share of surfaces adds a Blinn-Phong highlight
    #: of the sun and the lamp that moves with the viewpoint, so their points change colour between views as
    #: polished floors and tables do. Drawn from a stream of their own: the rest of the scene stays the same.
    glossy_prob: float = 0.0
    specular_strength: tuple[float, float] = (0.3, 1.2)  # highlight peak per unit of light, as a diffuse white
    shininess: tuple[float, float] = (10.0, 200.0)  # Blinn-Phong exponent, log-uniform (broad sheen .. sharp)
    #: Multi-scale textures (0 = none): this share of the textured surfaces multiplies every pattern frequency
    #: by a log-uniform factor from `texture_scale_factor` and adds a fine grain whose wavelength is log-uniform
    #: in `grain_wavelength_m`; their patterns fade out where a period spans fewer than 4 pixels (gone at 2), as
    #: a camera averages them out. Drawn from the same separate stream as the gloss.
    multiscale_texture_prob: float = 0.0
    texture_scale_factor: tuple[float, float] = (0.3, 3.0)  # base noise wavelengths ~5 cm .. ~4 m
    grain_wavelength_m: tuple[float, float] = (0.003, 0.03)  # wood grain, fabric, carpet
    grain_amplitude: tuple[float, float] = (0.1, 0.3)  # relative albedo modulation by the grain
    ambient: tuple[float, float] = (0.2, 0.45)  # ambient light level
    sun_intensity: tuple[float, float] = (0.25, 0.6)  # directional light
    lamp_intensity: tuple[float, float] = (0.0, 0.6)  # point light under the ceiling
    exposure: tuple[float, float] = (0.85, 1.15)  # global gain after normalising the light sum

    def __post_init__(self) -> None:
        for name in ("low_texture_prob", "glossy_prob", "multiscale_texture_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} is a probability (0-1), got {clip_repr(getattr(self, name))}")
        for name, smallest in (("specular_strength", 0.0), ("grain_amplitude", 0.0), ("shininess", 1.0),
                               ("texture_scale_factor", 1e-3), ("grain_wavelength_m", 1e-4)):
            low, high = getattr(self, name)
            if not smallest <= low <= high:
                raise ValueError(f"{name} must be a range {smallest:g} <= low <= high, "
                                 f"got {clip_repr(getattr(self, name))}")


@dataclass(frozen=True)
class TrajectoryConfig:
    """How camera paths move. Defaults describe a handheld scan; ``TrajectoryConfig.robot()`` a wheeled robot."""

    speed_mps: tuple[float, float] = (0.15, 0.45)  # mean walking speed along the path
    speed_variation: float = 0.35  # relative amplitude of low-frequency speed changes
    height_m: tuple[float, float] = (1.0, 1.8)  # camera height above the floor
    vertical_step_m: float = 0.15  # std of height change between waypoints (0 keeps the height fixed)
    waypoint_step_m: tuple[float, float] = (0.5, 1.6)  # distance between successive waypoints
    turn_std_deg: float = 60.0  # heading change between waypoints
    wall_margin_m: float = 0.45  # minimum distance of the camera centre from walls, floor and ceiling
    object_margin_m: float = 0.5  # minimum distance of the camera centre from any object
    pause_rate_hz: float = 0.08  # expected number of pauses per second
    pause_duration_s: tuple[float, float] = (0.5, 1.5)
    gaze_hold_s: tuple[float, float] = (1.0, 3.5)  # how long one target is looked at
    gaze_transition_s: tuple[float, float] = (0.6, 1.5)  # ordinary gaze change
    fast_turn_prob: float = 0.2  # chance that a gaze change is a fast turn
    fast_turn_s: tuple[float, float] = (0.25, 0.5)  # duration of a fast turn (a few hundred deg/s)
    min_target_distance_m: float = 1.5  # targets closer than this (horizontally) are not chosen
    preferred_target_distance_m: float = 3.0  # nearer targets are chosen proportionally less often
    max_pitch_deg: float = 45.0  # the optical axis stays within this elevation from horizontal
    jitter_deg: float = 1.2  # amplitude of hand tremor / body sway in yaw and pitch
    roll_deg: float = 3.0  # amplitude of slow roll
    shake_m: float = 0.004  # amplitude of positional tremor
    max_attempts: int = 30  # path retries before accepting the clearest path found

    @staticmethod
    def robot() -> "TrajectoryConfig":
        """A camera on a wheeled base: fixed low height, little pitch, no roll, almost no tremor."""
        return TrajectoryConfig(
            speed_mps=(0.2, 0.5),
            fast_turn_prob=0.1,
            fast_turn_s=(0.5, 1.0),
            speed_variation=0.2,
            height_m=(0.3, 0.9),
            vertical_step_m=0.0,
            turn_std_deg=45.0,
            max_pitch_deg=20.0,
            jitter_deg=0.2,
            roll_deg=0.0,
            shake_m=0.0005,
        )


@dataclass(frozen=True)
class NoiseConfig:
    """Corruptions of what a consumer is *given*; ground truth is always kept separately."""

    pose_rotation_deg: float = 0.0  # std of a random rotation applied to each given pose (world frame)
    pose_translation_m: float = 0.0  # std per axis of a random offset of each given camera centre
    image_std: float = 0.0  # std of additive Gaussian pixel noise (images in [0, 1])


# --------------------------------------------------------------------------------------------------------
# Scene representation
# --------------------------------------------------------------------------------------------------------


@dataclass
class Materials:
    """Per-surface texture parameters, [M, ...] tensors. Surfaces: 6 room faces, then boxes, then spheres."""

    color_a: Tensor  # [M,3] albedo at pattern value 0
    color_b: Tensor  # [M,3] albedo at pattern value 1
    pattern_weights: Tensor  # [M,4] mix of (value noise, stripes, checkers, gradient)
    noise_frequency: Tensor  # [M] cycles per metre of the coarsest noise octave
    offset: Tensor  # [M,3] metres, decorrelates surfaces that share the noise table
    stripe_direction: Tensor  # [M,3] unit
    stripe_frequency: Tensor  # [M] cycles per metre
    checker_size: Tensor  # [M] metres per cell
    gradient_direction: Tensor  # [M,3] unit
    gradient_frequency: Tensor  # [M] cycles per metre (low: a slow ramp)
    phase: Tensor  # [M] radians
    detail_amplitude: Tensor  # [M] relative albedo modulation by fine noise
    detail_frequency: Tensor  # [M] cycles per metre
    specular: Tensor  # [M] Blinn-Phong highlight strength (0 = Lambertian)
    shininess: Tensor  # [M] Blinn-Phong exponent
    grain_amplitude: Tensor  # [M] relative albedo modulation by the fine grain (0 = none)
    grain_frequency: Tensor  # [M] cycles per metre
    antialiased: Tensor  # [M] 1 = patterns fade out below the pixel footprint (multi-scale surfaces), 0 = point sampled

    @property
    def glossy(self) -> bool:
        """Whether any surface has a highlight (else shading skips the view-dependent term)."""
        return bool((self.specular > 0).any())

    @property
    def multiscale(self) -> bool:
        """Whether any surface is antialiased (else texturing needs no pixel footprint)."""
        return bool((self.antialiased > 0).any())


@dataclass
class Lighting:
    """Ambient + directional sun + point lamp with inverse-square-like falloff (all view independent)."""

    ambient: float
    sun_direction: Tensor  # [3] unit, from surfaces towards the light
    sun_intensity: float
    lamp_position: Tensor  # [3] metres
    lamp_intensity: float
    lamp_falloff_m: float
    exposure: float  # gain applied after dividing by the summed light levels


@dataclass
class Scene:
    """A room with primitives, materials, light and a noise table; ``to(device)`` moves every tensor."""

    room_min: Tensor  # [3] metres
    room_max: Tensor  # [3] metres
    box_center: Tensor  # [B,3] metres
    box_rotation: Tensor  # [B,3,3] world_from_box
    box_half_size: Tensor  # [B,3] metres
    sphere_center: Tensor  # [S,3] metres
    sphere_radius: Tensor  # [S] metres
    materials: Materials
    lighting: Lighting
    permutation: Tensor  # [512] int64, doubled permutation of 0..255 for lattice hashing
    lattice_values: Tensor  # [256] lattice values in [0, 1]
    gaze_targets: Tensor  # [T,3] points on scene content the camera likes to look at
    gaze_weights: Tensor  # [T] relative preference of each target

    @property
    def device(self) -> torch.device:
        return self.room_min.device

    @property
    def num_boxes(self) -> int:
        return int(self.box_center.shape[0])

    def to(self, device: torch.device | str) -> "Scene":
        """A copy with every tensor on ``device`` (the original is left untouched)."""

        def moved(obj):
            return type(obj)(**{k: v.to(device) if isinstance(v, Tensor) else v for k, v in vars(obj).items()})

        copy = moved(self)
        copy.materials = moved(self.materials)
        copy.lighting = moved(self.lighting)
        return copy


@dataclass
class SyntheticSequence:
    """A rendered sequence. ``cam_to_world`` is the truth; ``cam_to_world_noisy`` is what a consumer gets."""

    images: Tensor  # [N,3,H,W] RGB in [0, 1]
    depths: Tensor  # [N,1,H,W] z-depth, metres, 0 = invalid
    cam_to_world: Tensor  # [N,4,4]
    cam_to_world_noisy: Tensor  # [N,4,4]
    K: Tensor  # [3,3] pixels
    fps: float
    scene: Scene = field(repr=False)


# --------------------------------------------------------------------------------------------------------
# Random helpers (CPU generator, float64)
# --------------------------------------------------------------------------------------------------------


def _uniform(g: torch.Generator, low: float, high: float, *shape: int) -> Tensor:
    return low + (high - low) * torch.rand(shape or (1,), generator=g, dtype=torch.float64)


def _scalar(g: torch.Generator, low: float, high: float) -> float:
    return float(_uniform(g, low, high)[0])


def _count(g: torch.Generator, bounds: tuple[int, int]) -> int:
    return int(torch.randint(bounds[0], bounds[1] + 1, (1,), generator=g)[0])


def _unit_vector(g: torch.Generator) -> Tensor:
    v = torch.randn(3, generator=g, dtype=torch.float64)
    return v / v.norm().clamp_min(1e-9)


def _rotation_z(yaw: float) -> Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _rotation_x(angle: float) -> Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=torch.float64)


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Rodrigues' formula, [...,3] radians -> [...,3,3]; used for pose noise and camera jitter."""
    angle = axis_angle.norm(dim=-1, keepdim=True)
    axis = axis_angle / angle.clamp_min(1e-12)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(axis.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(skew)
    s = torch.sin(angle)[..., None]
    c = torch.cos(angle)[..., None]
    return eye + s * skew + (1.0 - c) * (skew @ skew)


# --------------------------------------------------------------------------------------------------------
# Scene generation
# --------------------------------------------------------------------------------------------------------


def _random_material(g: torch.Generator, config: SceneConfig) -> tuple[dict[str, Tensor], bool]:
    """One surface's texture: a dominant pattern mixed with some value noise, or a near-uniform surface
    (then the flag is True)."""
    low_texture = _scalar(g, 0.0, 1.0) < config.low_texture_prob

    def color() -> Tensor:  # a grey level plus a tint of random saturation (indoor colours are muted)
        grey = _scalar(g, 0.1, 0.9)
        tint = _uniform(g, 0.0, 1.0, 3) - 0.5
        return (grey + _scalar(g, 0.1, 0.9) * tint).clamp(0.03, 0.97)

    color_a = color()
    if low_texture:
        color_b = (color_a + 0.02 * torch.randn(3, generator=g, dtype=torch.float64)).clamp(0.0, 1.0)
        weights = torch.tensor([1.0, 0.0, 0.0, 1.0], dtype=torch.float64)
        detail = _scalar(g, 0.0, 0.01)
    else:
        color_b = color()
        # Keep a visible luminance difference so textured surfaces really carry texture.
        if (color_b.mean() - color_a.mean()).abs() < 0.3:
            shift = 0.4 if float(color_a.mean()) < 0.5 else -0.4
            color_b = (color_a + shift).clamp(0.03, 0.97)
        dominant = int(torch.multinomial(torch.tensor([0.5, 0.18, 0.17, 0.15]), 1, generator=g)[0])
        weights = torch.full((4,), 0.0, dtype=torch.float64)
        weights[dominant] = 1.0
        weights[0] += _scalar(g, 0.15, 0.6)  # multi-scale noise on top of everything
        detail = _scalar(g, 0.1, 0.35)
    return dict(
        color_a=color_a,
        color_b=color_b,
        pattern_weights=weights,
        noise_frequency=_uniform(g, *config.noise_frequency_cpm, 1)[0],
        offset=_uniform(g, -50.0, 50.0, 3),
        stripe_direction=_unit_vector(g),
        stripe_frequency=_uniform(g, 1.5, 8.0, 1)[0],
        checker_size=_uniform(g, 0.05, 0.4, 1)[0],
        gradient_direction=_unit_vector(g),
        gradient_frequency=_uniform(g, 0.08, 0.35, 1)[0],
        phase=_uniform(g, 0.0, 2.0 * math.pi, 1)[0],
        detail_amplitude=torch.tensor(detail, dtype=torch.float64),
        detail_frequency=_uniform(g, 12.0, 30.0, 1)[0],
    ), low_texture


def _log_uniform(g: torch.Generator, low: float, high: float) -> float:
    return math.exp(_scalar(g, math.log(low), math.log(high)))


def _surface_finish(g: torch.Generator, config: SceneConfig, material: dict[str, Tensor], low_texture: bool) -> None:
    """Add gloss and multi-scale texture to one surface's material in place, as `config` asks.

    Every surface makes the same draws whatever the options, so turning one option on leaves the other's surfaces
    as they are, and the scene as it is without both (the draws come from their own generator).
    """
    glossy = _scalar(g, 0.0, 1.0) < config.glossy_prob
    specular = _scalar(g, *config.specular_strength)
    shininess = _log_uniform(g, *config.shininess)
    multiscale = _scalar(g, 0.0, 1.0) < config.multiscale_texture_prob and not low_texture
    scale = _log_uniform(g, *config.texture_scale_factor)
    grain_wavelength = _log_uniform(g, *config.grain_wavelength_m)
    grain_amplitude = _scalar(g, *config.grain_amplitude)
    material["specular"] = torch.tensor(specular if glossy else 0.0, dtype=torch.float64)
    material["shininess"] = torch.tensor(shininess, dtype=torch.float64)
    material["grain_amplitude"] = torch.tensor(grain_amplitude if multiscale else 0.0, dtype=torch.float64)
    material["grain_frequency"] = torch.tensor(1.0 / grain_wavelength, dtype=torch.float64)
    material["antialiased"] = torch.tensor(1.0 if multiscale else 0.0, dtype=torch.float64)
    if multiscale:  # the whole pattern finer or coarser by one factor (the slow gradient ramp stays)
        for name in ("noise_frequency", "stripe_frequency", "detail_frequency"):
            material[name] = material[name] * scale
        material["checker_size"] = material["checker_size"] / scale


def _floor_position(g: torch.Generator, size: Tensor, radius: float, wall_bias: float) -> tuple[float, float]:
    """x, y of a floor object: near a wall with probability ``wall_bias`` (keeps the middle free to walk)."""
    lo_x, hi_x = radius, float(size[0]) - radius
    lo_y, hi_y = radius, float(size[1]) - radius
    if hi_x <= lo_x or hi_y <= lo_y:
        return float(size[0]) / 2, float(size[1]) / 2
    x, y = _scalar(g, lo_x, hi_x), _scalar(g, lo_y, hi_y)
    if _scalar(g, 0.0, 1.0) < wall_bias:
        band = 1.0
        side = int(torch.randint(0, 4, (1,), generator=g)[0])
        if side == 0:
            x = _scalar(g, lo_x, min(hi_x, lo_x + band))
        elif side == 1:
            x = _scalar(g, max(lo_x, hi_x - band), hi_x)
        elif side == 2:
            y = _scalar(g, lo_y, min(hi_y, lo_y + band))
        else:
            y = _scalar(g, max(lo_y, hi_y - band), hi_y)
    return x, y


def make_scene(seed: int, config: SceneConfig = SceneConfig(), device: torch.device | str = "cpu") -> Scene:
    """Draw a random room with content, materials and lighting, deterministic per ``seed``."""
    g = torch.Generator().manual_seed(int(seed))
    size = torch.stack([_uniform(g, lo, hi, 1)[0] for lo, hi in zip(config.room_size_min_m, config.room_size_max_m)])
    centers, rotations, halves = [], [], []
    targets, target_weights = [], []

    def add_box(center: Tensor, rotation: Tensor, half: Tensor, gaze_weight: float) -> None:
        centers.append(center)
        rotations.append(rotation)
        halves.append(half)
        targets.append(center)
        target_weights.append(gaze_weight)

    # Furniture-like boxes on the floor, some with a smaller box on top.
    for _ in range(_count(g, config.num_boxes)):
        half = _uniform(g, *config.box_size_m, 3) / 2
        yaw = _scalar(g, 0.0, math.pi)
        x, y = _floor_position(g, size, float(half[:2].norm()), config.wall_object_bias)
        add_box(torch.tensor([x, y, float(half[2])], dtype=torch.float64), _rotation_z(yaw), half, 1.0)
        if _scalar(g, 0.0, 1.0) < config.stacked_box_prob:
            top_half = half * _uniform(g, 0.3, 0.7, 3)
            top_center = torch.tensor([x, y, float(2 * half[2] + top_half[2])], dtype=torch.float64)
            add_box(top_center, _rotation_z(yaw + _scalar(g, -0.5, 0.5)), top_half, 1.0)

    # Slanted boards: thin boxes with yaw and a tilt about their own horizontal axis.
    for _ in range(_count(g, config.num_slanted_planes)):
        half = torch.tensor([_scalar(g, 0.3, 1.0), _scalar(g, 0.01, 0.02), _scalar(g, 0.25, 0.75)], dtype=torch.float64)
        rotation = _rotation_z(_scalar(g, 0.0, 2 * math.pi)) @ _rotation_x(math.radians(_scalar(g, 20.0, 70.0)))
        x, y = _floor_position(g, size, float(half[0]), config.wall_object_bias)
        z = _scalar(g, 0.4, max(0.5, float(size[2]) - 1.2))
        add_box(torch.tensor([x, y, z], dtype=torch.float64), rotation, half, 1.0)

    # Thin structures: floor-to-ceiling poles, short posts and horizontal bars.
    for _ in range(_count(g, config.num_poles)):
        width = _scalar(g, *config.pole_width_m) / 2
        kind = _scalar(g, 0.0, 1.0)
        x, y = _floor_position(g, size, 0.6, 0.3)
        if kind < 0.45:
            half = torch.tensor([width, width, float(size[2]) / 2], dtype=torch.float64)
            center = torch.tensor([x, y, float(size[2]) / 2], dtype=torch.float64)
        elif kind < 0.75:
            height = _scalar(g, 0.8, 2.0)
            half = torch.tensor([width, width, height / 2], dtype=torch.float64)
            center = torch.tensor([x, y, height / 2], dtype=torch.float64)
        else:
            half = torch.tensor([_scalar(g, 0.5, 1.25), width, width], dtype=torch.float64)
            center = torch.tensor([x, y, _scalar(g, 0.5, float(size[2]) - 0.3)], dtype=torch.float64)
        add_box(center, _rotation_z(_scalar(g, 0.0, math.pi)), half, 0.5)

    # Wall panels (posters, pictures): thin boxes just in front of a wall.
    for _ in range(_count(g, config.num_wall_panels)):
        side = int(torch.randint(0, 4, (1,), generator=g)[0])
        half_w, half_h = _scalar(g, 0.2, 0.75), _scalar(g, 0.2, 0.6)
        z = _scalar(g, half_h + 0.3, max(half_h + 0.35, float(size[2]) - half_h - 0.2))
        gap = _scalar(g, 0.01, 0.06)
        along_x = side < 2
        extent = float(size[0] if along_x else size[1])
        u = _scalar(g, min(half_w + 0.1, extent / 2), max(extent / 2, extent - half_w - 0.1))
        if along_x:  # panel on the wall y = 0 or y = size_y
            y = gap + 0.01 if side == 0 else float(size[1]) - gap - 0.01
            center = torch.tensor([u, y, z], dtype=torch.float64)
            half = torch.tensor([half_w, 0.01, half_h], dtype=torch.float64)
        else:  # panel on the wall x = 0 or x = size_x
            x = gap + 0.01 if side == 2 else float(size[0]) - gap - 0.01
            center = torch.tensor([x, u, z], dtype=torch.float64)
            half = torch.tensor([0.01, half_w, half_h], dtype=torch.float64)
        add_box(center, torch.eye(3, dtype=torch.float64), half, 1.5)

    # Spheres on the floor, on a box, or floating.
    sphere_centers, sphere_radii = [], []
    for _ in range(_count(g, config.num_spheres)):
        radius = _scalar(g, *config.sphere_radius_m)
        x, y = _floor_position(g, size, radius, config.wall_object_bias)
        mode = _scalar(g, 0.0, 1.0)
        if mode < 0.5:
            z = radius
        elif mode < 0.75 and centers:
            k = int(torch.randint(0, len(centers), (1,), generator=g)[0])
            x, y = float(centers[k][0]), float(centers[k][1])
            z = float(centers[k][2] + halves[k][2]) + radius
        else:
            z = _scalar(g, radius + 0.4, max(radius + 0.5, float(size[2]) - radius - 0.3))
        z = min(z, float(size[2]) - radius - 0.05)
        sphere_centers.append(torch.tensor([x, y, z], dtype=torch.float64))
        sphere_radii.append(radius)
        targets.append(sphere_centers[-1])
        target_weights.append(1.0)

    # Gaze targets on the walls at eye-ish height, so the camera also looks at empty walls.
    for _ in range(4):
        side = int(torch.randint(0, 4, (1,), generator=g)[0])
        p = torch.stack([_uniform(g, 0.0, float(size[i]), 1)[0] for i in range(2)] + [_uniform(g, 0.3, 2.0, 1)[0]])
        wall_axis = side // 2  # 0: a wall x = const, 1: a wall y = const
        p[wall_axis] = 0.0 if side % 2 == 0 else size[wall_axis]
        targets.append(p)
        target_weights.append(0.5)

    num_surfaces = 6 + len(centers) + len(sphere_centers)
    drawn = [_random_material(g, config) for _ in range(num_surfaces)]
    finish = torch.Generator().manual_seed((int(seed) * 7_919 + 104_729) % (2**63 - 1))
    for material, low_texture in drawn:
        _surface_finish(finish, config, material, low_texture)
    per_surface = [material for material, _ in drawn]
    materials = Materials(**{k: torch.stack([m[k] for m in per_surface]).float() for k in per_surface[0]})

    sun = torch.tensor([_scalar(g, -1.0, 1.0), _scalar(g, -1.0, 1.0), _scalar(g, 0.4, 1.5)], dtype=torch.float64)
    lamp = torch.stack([_uniform(g, 0.2, 0.8, 1)[0] * size[0], _uniform(g, 0.2, 0.8, 1)[0] * size[1], size[2] - 0.2])
    lighting = Lighting(
        ambient=_scalar(g, *config.ambient),
        sun_direction=(sun / sun.norm()).float(),
        sun_intensity=_scalar(g, *config.sun_intensity),
        lamp_position=lamp.float(),
        lamp_intensity=_scalar(g, *config.lamp_intensity),
        lamp_falloff_m=_scalar(g, 1.5, 4.0),
        exposure=_scalar(g, *config.exposure),
    )
    permutation = torch.randperm(256, generator=g)
    empty3 = torch.zeros(0, 3, dtype=torch.float64)
    scene = Scene(
        room_min=torch.zeros(3),
        room_max=size.float(),
        box_center=(torch.stack(centers) if centers else empty3).float(),
        box_rotation=(torch.stack(rotations) if rotations else torch.zeros(0, 3, 3)).float(),
        box_half_size=(torch.stack(halves) if halves else empty3).float(),
        sphere_center=(torch.stack(sphere_centers) if sphere_centers else empty3).float(),
        sphere_radius=torch.tensor(sphere_radii, dtype=torch.float32),
        materials=materials,
        lighting=lighting,
        permutation=torch.cat([permutation, permutation]),
        lattice_values=torch.rand(256, generator=g),
        gaze_targets=torch.stack(targets).float(),
        gaze_weights=torch.tensor(target_weights, dtype=torch.float32),
    )
    return scene.to(device)


# --------------------------------------------------------------------------------------------------------
# Ray casting
# --------------------------------------------------------------------------------------------------------


def _intersect_room(origin: Tensor, direction: Tensor, room_min: Tensor, room_max: Tensor):
    """Exit point of rays starting inside the room box. Returns t [R], inward normal [R,3], face id [R]."""
    safe = torch.where(direction.abs() < 1e-12, torch.full_like(direction, 1e-12), direction)
    bound = torch.where(direction > 0, room_max, room_min)
    t_axis = (bound - origin) / safe
    t_axis = torch.where(t_axis > 0, t_axis, torch.full_like(t_axis, _NO_HIT))
    t, axis = t_axis.min(dim=-1)
    positive = torch.gather(direction, 1, axis[:, None])[:, 0] > 0
    normal = torch.zeros_like(direction)
    normal.scatter_(1, axis[:, None], torch.where(positive, -1.0, 1.0)[:, None].to(direction.dtype))
    face = 2 * axis + positive.long()  # 0/1: x = min/max, 2/3: y = min/max, 4: floor, 5: ceiling
    return t, normal, face


def _slab(local_origin: Tensor, local_direction: Tensor, half: Tensor) -> Tensor:
    """Entry distance t [...] of rays into axis-aligned boxes [-half, half] (inf where missed).

    A zero direction component gives +-inf, which the slab test handles; NaN (origin exactly on a slab plane)
    compares false and reads as a miss.
    """
    inverse = 1.0 / local_direction
    t1 = (-half - local_origin) * inverse
    t2 = (half - local_origin) * inverse
    t_near = torch.minimum(t1, t2).amax(dim=-1)
    t_far = torch.maximum(t1, t2).amin(dim=-1)
    hit = (t_near <= t_far) & (t_near > 1e-6)
    return torch.where(hit, t_near, torch.full_like(t_near, _NO_HIT))


def _sphere_entry(offset: Tensor, direction: Tensor, radius: Tensor) -> Tensor:
    """Entry distance t [...] into spheres from ray origins at ``offset`` = origin − centre (inf where missed)."""
    a = (direction * direction).sum(-1)
    b = 2.0 * (offset * direction).sum(-1)
    c = (offset * offset).sum(-1) - radius**2
    discriminant = b * b - 4.0 * a * c
    root = (-b - discriminant.clamp_min(0.0).sqrt()) / (2.0 * a)
    hit = (discriminant >= 0) & (root > 1e-6)
    return torch.where(hit, root, torch.full_like(root, _NO_HIT))


def _nearest_boxes(origin: Tensor, direction: Tensor, scene: Scene) -> tuple[Tensor, Tensor]:
    """Nearest box hit of arbitrary rays [R,3]: (t [R], box id [R]); all rays against all boxes at once."""
    num_rays, num_boxes = origin.shape[0], scene.num_boxes
    if num_boxes == 0:
        return torch.full((num_rays,), _NO_HIT, device=origin.device), torch.zeros(num_rays, dtype=torch.long, device=origin.device)
    rotation = scene.box_rotation
    # Row vectors: x_local = (x - c) @ R with R = world_from_box; one GEMM for all boxes at once.
    flat_rotation = rotation.permute(1, 0, 2).reshape(3, num_boxes * 3)  # [3, P*3]
    center_local = (scene.box_center[:, None, :] @ rotation)[:, 0].reshape(-1)  # [P*3]
    local_origin = (origin @ flat_rotation - center_local).view(num_rays, num_boxes, 3)
    local_direction = (direction @ flat_rotation).view(num_rays, num_boxes, 3)
    return _slab(local_origin, local_direction, scene.box_half_size).min(dim=-1)


def _nearest_spheres(origin: Tensor, direction: Tensor, scene: Scene) -> tuple[Tensor, Tensor]:
    """Nearest sphere hit of arbitrary rays [R,3]: (t [R], sphere id [R])."""
    num_rays = origin.shape[0]
    if scene.sphere_center.shape[0] == 0:
        return torch.full((num_rays,), _NO_HIT, device=origin.device), torch.zeros(num_rays, dtype=torch.long, device=origin.device)
    offset = origin[:, None, :] - scene.sphere_center[None]  # [R,S,3]
    return _sphere_entry(offset, direction[:, None, :], scene.sphere_radius[None]).min(dim=-1)


def _screen_rectangles(corners: Tensor, cam_to_world: Tensor, K: Tensor, height: int, width: int) -> list[tuple[int, int, int, int] | None]:
    """Pixel rectangles (y0, y1, x0, x1) that contain the projections of each primitive's bounding corners
    [P,8,3]; None for primitives entirely behind the camera. Rays outside a rectangle cannot hit it."""
    camera = (corners - cam_to_world[:3, 3]) @ cam_to_world[:3, :3]  # [P,8,3] camera frame
    z = camera[..., 2]
    in_front = z > 1e-6
    pixels = (camera / z.clamp_min(1e-6)[..., None]) @ K.T
    big = float(max(height, width)) * 1e3
    u = pixels[..., 0].clamp(-big, big)
    v = pixels[..., 1].clamp(-big, big)
    bounds = torch.stack(
        [v.amin(-1).floor() - 1, v.amax(-1).ceil() + 2, u.amin(-1).floor() - 1, u.amax(-1).ceil() + 2], dim=-1
    )
    status = torch.stack([in_front.all(-1), in_front.any(-1)], dim=-1)
    rectangles = []
    for (y0, y1, x0, x1), (all_front, any_front) in zip(bounds.tolist(), status.tolist()):
        if not any_front:
            rectangles.append(None)  # every hit point would have z <= 0, i.e. lie behind the camera
        elif not all_front:
            rectangles.append((0, height, 0, width))  # straddles the camera plane: test every pixel
        else:
            y0, y1 = max(0, int(y0)), min(height, int(y1))
            x0, x1 = max(0, int(x0)), min(width, int(x1))
            rectangles.append((y0, y1, x0, x1) if y0 < y1 and x0 < x1 else None)
    return rectangles


_CUBE_SIGNS = torch.tensor([[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (-1.0, 1.0)])


def _nearest_culled(
    corners: Tensor, hit_distance: Callable[[int, Tensor], Tensor], cam_to_world: Tensor, K: Tensor, directions: Tensor
) -> tuple[Tensor, Tensor]:
    """Nearest hit (t [H*W], index [H*W]) of one view's pixel rays [H,W,3] over primitives with bounding
    corners [P,8,3], calling ``hit_distance(p, rays)`` only for the rays inside primitive p's screen rectangle."""
    height, width = directions.shape[:2]
    t_best = torch.full((height, width), _NO_HIT, device=directions.device)
    index_best = torch.zeros((height, width), dtype=torch.long, device=directions.device)
    if corners.shape[0]:
        for p, rectangle in enumerate(_screen_rectangles(corners, cam_to_world, K, height, width)):
            if rectangle is None:
                continue
            y0, y1, x0, x1 = rectangle
            t = hit_distance(p, directions[y0:y1, x0:x1])
            region = t_best[y0:y1, x0:x1]
            closer = t < region  # strict: on ties the lower index wins, as with min() over all primitives
            t_best[y0:y1, x0:x1] = torch.where(closer, t, region)
            index_best[y0:y1, x0:x1] = torch.where(closer, p, index_best[y0:y1, x0:x1])
    return t_best.reshape(-1), index_best.reshape(-1)


def _nearest_in_view(scene: Scene, cam_to_world: Tensor, K: Tensor, directions: Tensor) -> tuple[Tensor, ...]:
    """Nearest box and sphere hits of one view's pixel rays [H,W,3] with a rasterisation-style cull (thin poles
    and far objects cover few pixels). Returns (t_box, box, t_sphere, sphere), each [H*W], as the all-pairs test."""
    origin = cam_to_world[:3, 3]
    signs = _CUBE_SIGNS.to(directions.device)
    box_corners = scene.box_center[:, None, :] + (signs * scene.box_half_size[:, None, :]) @ scene.box_rotation.transpose(1, 2)
    sphere_corners = scene.sphere_center[:, None, :] + signs * scene.sphere_radius[:, None, None]  # bounding cubes

    def box_hit(p: int, rays: Tensor) -> Tensor:
        rotation = scene.box_rotation[p]
        return _slab((origin - scene.box_center[p]) @ rotation, rays @ rotation, scene.box_half_size[p])

    def sphere_hit(p: int, rays: Tensor) -> Tensor:
        return _sphere_entry(origin - scene.sphere_center[p], rays, scene.sphere_radius[p])

    t_box, box = _nearest_culled(box_corners, box_hit, cam_to_world, K, directions)
    t_sphere, sphere = _nearest_culled(sphere_corners, sphere_hit, cam_to_world, K, directions)
    return t_box, box, t_sphere, sphere


def _box_surface(origin: Tensor, direction: Tensor, t: Tensor, box: Tensor, scene: Scene) -> tuple[Tensor, Tensor]:
    """Outward normal [R,3] and box-frame hit point [R,3] of rays that hit box ``box`` at ``t``.

    The entry face is the axis of the largest per-axis entry distance.
    """
    if scene.num_boxes == 0:
        return torch.zeros_like(origin), origin
    rotation = scene.box_rotation.index_select(0, box)  # [R,3,3]
    local_origin = ((origin - scene.box_center.index_select(0, box))[:, None, :] @ rotation)[:, 0]
    local_direction = (direction[:, None, :] @ rotation)[:, 0]
    half = scene.box_half_size.index_select(0, box)
    inverse = 1.0 / local_direction
    entry = torch.minimum((-half - local_origin) * inverse, (half - local_origin) * inverse)
    axis = torch.nan_to_num(entry, nan=-_NO_HIT).argmax(dim=-1)
    d_axis = local_direction.gather(1, axis[:, None])[:, 0]
    sign = torch.where(d_axis > 0, -1.0, 1.0).to(origin.dtype)
    normal = rotation.gather(2, axis[:, None, None].expand(-1, 3, 1))[..., 0] * sign[:, None]
    return normal, local_origin + t[:, None].clamp(max=1e6) * local_direction


def _value_noise(point: Tensor, permutation: Tensor, values: Tensor) -> Tensor:
    """Smooth 3-D value noise in [0, 1] with a period of 256 lattice cells. point [R,3] -> [R]."""
    base = torch.floor(point)
    frac = point - base
    weight = frac * frac * (3.0 - 2.0 * frac)  # smoothstep: C1-continuous across cells
    cell = base.long() & 255
    ix, iy, iz = cell.unbind(-1)
    wx, wy, wz = weight.unbind(-1)
    corner = {}
    lookup = torch.index_select  # much faster than advanced indexing for 1-D tables on the CPU
    for dx in (0, 1):
        a = lookup(permutation, 0, (ix + dx) & 255)
        for dy in (0, 1):
            b = lookup(permutation, 0, a + ((iy + dy) & 255))
            for dz in (0, 1):
                corner[dx, dy, dz] = lookup(values, 0, lookup(permutation, 0, b + ((iz + dz) & 255)))

    def lerp(p: Tensor, q: Tensor, w: Tensor) -> Tensor:
        return p + (q - p) * w

    x00 = lerp(corner[0, 0, 0], corner[1, 0, 0], wx)
    x10 = lerp(corner[0, 1, 0], corner[1, 1, 0], wx)
    x01 = lerp(corner[0, 0, 1], corner[1, 0, 1], wx)
    x11 = lerp(corner[0, 1, 1], corner[1, 1, 1], wx)
    return lerp(lerp(x00, x10, wy), lerp(x01, x11, wy), wz)


def _antialiased(pattern: Tensor, cycles_per_pixel: Tensor | None) -> Tensor:
    """A pattern [R] in [0, 1] faded to its mean 0.5 where a pixel covers more than 1/4 of its period (gone at 1/2).

    Why: point sampled beyond the Nyquist limit, fine texture aliases into noise that differs between views,
    where a camera averages it to a flat tone. None (no footprint known) leaves the pattern as it is.
    """
    if cycles_per_pixel is None:
        return pattern
    keep = ((1.0 / cycles_per_pixel.clamp_min(1e-12) - 2.0) / 2.0).clamp(0.0, 1.0)
    return torch.where(keep < 1.0, 0.5 + (pattern - 0.5) * keep, pattern)


def _fbm(point: Tensor, permutation: Tensor, values: Tensor, octaves: int,
         cycles_per_pixel: Tensor | None = None) -> Tensor:
    """Fractal sum of value noise (frequency x2, amplitude x0.5 per octave), stretched to roughly [0, 1].

    ``cycles_per_pixel`` [R] of the first octave (None: no antialiasing) fades each octave as `_antialiased`.
    """
    total = torch.zeros(point.shape[0], device=point.device, dtype=point.dtype)
    norm = 0.0
    for k in range(octaves):
        amplitude = 0.5**k
        octave = _value_noise(point * (2.0**k) + 17.31 * k, permutation, values)
        if cycles_per_pixel is not None:
            octave = _antialiased(octave, cycles_per_pixel * (2.0**k))
        total = total + amplitude * octave
        norm += amplitude
    return (0.5 + 3.0 * (total / norm - 0.5)).clamp(0.0, 1.0)


_MATERIAL_LAYOUT: tuple[tuple[str, int], ...] = (
    ("color_a", 3), ("color_b", 3), ("pattern_weights", 4), ("noise_frequency", 1), ("offset", 3),
    ("stripe_direction", 3), ("stripe_frequency", 1), ("checker_size", 1), ("gradient_direction", 3),
    ("gradient_frequency", 1), ("phase", 1), ("detail_amplitude", 1), ("detail_frequency", 1), ("specular", 1),
    ("shininess", 1), ("grain_amplitude", 1), ("grain_frequency", 1), ("antialiased", 1),
)


def _material_rows(materials: Materials, surface: Tensor) -> dict[str, Tensor]:
    """Every material parameter of each ray's surface, gathered with one row lookup of a packed table."""
    count = materials.color_a.shape[0]
    table = torch.cat([getattr(materials, name).reshape(count, -1) for name, _ in _MATERIAL_LAYOUT], dim=1)
    rows = table.index_select(0, surface)
    out, column = {}, 0
    for name, width in _MATERIAL_LAYOUT:
        out[name] = rows[:, column : column + width] if width > 1 else rows[:, column]
        column += width
    return out


def _dot(a: Tensor, b: Tensor) -> Tensor:
    """Row-wise dot product of [R,3] tensors (explicit: reductions over a length-3 axis are slow on CPU)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _albedo(scene: Scene, texture_point: Tensor, surface: Tensor, footprint: Tensor | None = None) -> Tensor:
    """Procedural albedo [R,3] of hit points; a pure function of the texture point, hence view independent.

    ``footprint`` [R] (metres a pixel covers on the surface), given for scenes with multi-scale surfaces, fades
    their patterns as `_antialiased` and adds their grain; on the other surfaces it is ignored.
    """
    m = _material_rows(scene.materials, surface)
    p = texture_point + m["offset"]
    two_pi = 2.0 * math.pi
    if footprint is not None:
        footprint = footprint * m["antialiased"]  # 0 = point sampled as without the option

    def cycles(frequency: Tensor) -> Tensor | None:
        return None if footprint is None else frequency * footprint

    noise = _fbm(p * m["noise_frequency"][:, None], scene.permutation, scene.lattice_values, 3,
                 cycles(m["noise_frequency"]))
    stripe_arg = two_pi * m["stripe_frequency"] * _dot(p, m["stripe_direction"]) + m["phase"]
    stripes = _antialiased(0.5 + 0.5 * torch.tanh(3.0 * torch.sin(stripe_arg)), cycles(m["stripe_frequency"]))
    # Offset coordinates: room faces lie exactly on z = 0 etc., where a cell boundary would flicker.
    cells = torch.floor(p / m["checker_size"][:, None]).long()
    checkers = ((cells[:, 0] + cells[:, 1] + cells[:, 2]) & 1).to(p.dtype)
    gradient = 0.5 + 0.5 * torch.sin(two_pi * m["gradient_frequency"] * _dot(p, m["gradient_direction"]) + m["phase"])
    w = m["pattern_weights"]
    mix = (w[:, 0] * noise + w[:, 1] * stripes + w[:, 2] * checkers + w[:, 3] * gradient) / (
        w[:, 0] + w[:, 1] + w[:, 2] + w[:, 3]
    ).clamp_min(1e-6)
    color = m["color_a"] + (m["color_b"] - m["color_a"]) * mix[:, None]
    detail = _value_noise(p * m["detail_frequency"][:, None], scene.permutation, scene.lattice_values)
    detail = _antialiased(detail, cycles(m["detail_frequency"]))
    color = color * (1.0 + m["detail_amplitude"][:, None] * (2.0 * detail[:, None] - 1.0))
    if footprint is not None:  # the fine grain of multi-scale surfaces (amplitude 0 elsewhere)
        grain = _value_noise(p * m["grain_frequency"][:, None] + 71.3, scene.permutation, scene.lattice_values)
        grain = _antialiased(grain, cycles(m["grain_frequency"]))
        color = color * (1.0 + m["grain_amplitude"][:, None] * (2.0 * grain[:, None] - 1.0))
    return color


def _shading(scene: Scene, point: Tensor, normal: Tensor) -> Tensor:
    """Lambertian light level [R] from ambient + sun + lamp, normalised so a fully lit surface is ~exposure."""
    light = scene.lighting
    sun = (normal @ light.sun_direction).clamp_min(0.0)
    to_lamp = light.lamp_position - point
    distance = to_lamp.norm(dim=-1).clamp_min(1e-3)
    lamp = (_dot(normal, to_lamp) / distance).clamp_min(0.0) / (1.0 + (distance / light.lamp_falloff_m) ** 2)
    level = light.ambient + light.sun_intensity * sun + light.lamp_intensity * lamp
    return level * _light_normaliser(light)


def _light_normaliser(light: Lighting) -> float:
    """Gain that makes a fully lit white surface ~exposure: exposure over the summed light levels."""
    return light.exposure / (light.ambient + light.sun_intensity + 0.5 * light.lamp_intensity)


def _specular(scene: Scene, point: Tensor, normal: Tensor, direction: Tensor, surface: Tensor) -> Tensor:
    """Blinn-Phong highlight [R] of the sun and the lamp, ks·(n·h)^shininess per light, h the half vector of
    the light and view directions: the only view-dependent light, 0 on Lambertian surfaces."""
    light = scene.lighting
    strength = scene.materials.specular.index_select(0, surface)
    exponent = scene.materials.shininess.index_select(0, surface)
    view = -direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    faces_camera = _dot(normal, view) > 0

    def highlight(to_light: Tensor) -> Tensor:  # to_light [R,3] or [3], unit
        half = to_light + view
        half = half / half.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        lit = (_dot(normal, to_light.expand_as(normal)) > 0) & faces_camera
        return torch.where(lit, _dot(normal, half).clamp_min(0.0) ** exponent, torch.zeros_like(exponent))

    to_lamp = light.lamp_position - point
    distance = to_lamp.norm(dim=-1).clamp_min(1e-3)
    lamp = highlight(to_lamp / distance[:, None]) / (1.0 + (distance / light.lamp_falloff_m) ** 2)
    level = light.sun_intensity * highlight(light.sun_direction) + light.lamp_intensity * lamp
    return strength * level * _light_normaliser(light)


def _pixel_footprint(t: Tensor, direction: Tensor, normal: Tensor, pixel_size: Tensor) -> Tensor:
    """Approximate metres one pixel covers on the surface [R]: z-depth x pixel_size (1/focal length) over the
    cosine of incidence, which stretches it on surfaces seen at a grazing angle (capped at 5x)."""
    incidence = _dot(normal, direction).abs() / direction.norm(dim=-1).clamp_min(1e-12)
    stretch = (direction.norm(dim=-1) * incidence).clamp_min(0.2)  # = 1 on a fronto-parallel plane
    return t.clamp(max=1e6) * pixel_size / stretch


def _colour_hits(
    scene: Scene, origin: Tensor, direction: Tensor, t_box: Tensor, box: Tensor, t_sphere: Tensor, sphere: Tensor,
    pixel_size: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Combine room, box and sphere hits of rays [R,3] into (t [R], rgb [R,3]): nearest wins, then texture + light.

    ``pixel_size`` [R] (1/focal length of each ray's camera) lets multi-scale surfaces antialias their texture;
    without it they are point sampled.
    """
    t_room, n_room, face = _intersect_room(origin, direction, scene.room_min, scene.room_max)
    t, kind = torch.stack([t_room, t_box, t_sphere], dim=-1).min(dim=-1)
    point = origin + t.clamp(max=1e6)[:, None] * direction
    n_box, local = _box_surface(origin, direction, t_box, box, scene)
    if scene.sphere_center.shape[0]:
        n_sphere = (point - scene.sphere_center.index_select(0, sphere)) / scene.sphere_radius.index_select(0, sphere)[:, None]
    else:
        n_sphere = torch.zeros_like(point)
    kind = kind[:, None]
    normal = torch.where(kind == 0, n_room, torch.where(kind == 1, n_box, n_sphere))
    surface = torch.where(kind[:, 0] == 0, face, torch.where(kind[:, 0] == 1, 6 + box, 6 + scene.num_boxes + sphere))
    texture_point = torch.where(kind == 1, local, point)  # boxes are textured in their own frame
    footprint = None
    if pixel_size is not None and scene.materials.multiscale:
        footprint = _pixel_footprint(t, direction, normal, pixel_size)
    rgb = _albedo(scene, texture_point, surface, footprint) * _shading(scene, point, normal)[:, None]
    if scene.materials.glossy:  # a white highlight: dielectric gloss reflects the light's colour
        rgb = rgb + _specular(scene, point, normal, direction, surface)[:, None]
    rgb = rgb.clamp(0.0, 1.0)
    rgb = torch.where(torch.isfinite(t)[:, None], rgb, torch.zeros_like(rgb))
    return t, rgb


def cast_rays(scene: Scene, origin: Tensor, direction: Tensor, chunk: int = 1 << 16,
              pixel_size: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Nearest hit along arbitrary rays o + t·d [R,3]. Returns (t [R], rgb [R,3]); t = inf where nothing is hit.

    With d = R_wc K⁻¹ (x, y, 1) the camera-frame z of d is 1, so t is the z-depth of the hit. Rays go in chunks
    so the [rays, primitives, 3] temporaries stay at tens of MB. ``pixel_size`` [R]: see `_colour_hits`.
    """
    ts, rgbs = [], []
    for start in range(0, origin.shape[0], chunk):
        o, d = origin[start : start + chunk], direction[start : start + chunk]
        size = None if pixel_size is None else pixel_size[start : start + chunk]
        t, rgb = _colour_hits(scene, o, d, *_nearest_boxes(o, d, scene), *_nearest_spheres(o, d, scene), size)
        ts.append(t)
        rgbs.append(rgb)
    return torch.cat(ts), torch.cat(rgbs)


def pixel_rays(cam_to_world: Tensor, K: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Per-pixel rays for [N,4,4] poses and [3,3] or [N,3,3] K: origins [N,H*W,3], directions [N,H*W,3] (z_cam = 1)."""
    n = cam_to_world.shape[0]
    device, dtype = cam_to_world.device, cam_to_world.dtype
    K = K.to(device=device, dtype=dtype).expand(n, 3, 3)
    ys, xs = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype), torch.arange(width, device=device, dtype=dtype), indexing="ij"
    )
    pixels = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1).reshape(1, -1, 3)  # [1,HW,3]
    camera_dirs = pixels @ torch.linalg.inv(K).transpose(1, 2)  # [N,HW,3], z = 1
    directions = camera_dirs @ cam_to_world[:, :3, :3].transpose(1, 2)
    origins = cam_to_world[:, None, :3, 3].expand_as(directions)
    return origins, directions


def render(
    scene: Scene, cam_to_world: Tensor, K: Tensor, height: int, width: int, culled: bool | None = None
) -> dict[str, Tensor]:
    """Render views: cam_to_world [N,4,4] (or [4,4]), K [3,3] or [N,3,3] pixels.

    Returns dict(image=[N,3,H,W] in [0,1], depth=[N,1,H,W] z-depth metres, 0 where nothing was hit).
    ``culled`` (default: on CPU) intersects each primitive only with the rays inside its screen rectangle, one
    view at a time; otherwise all rays of all views meet all primitives in large chunks, which suits GPUs.
    Both give the same image.
    """
    if cam_to_world.dim() == 2:
        cam_to_world = cam_to_world[None]
    cam_to_world = cam_to_world.to(device=scene.device, dtype=torch.float32)
    n = cam_to_world.shape[0]
    K = K.to(device=scene.device, dtype=torch.float32).expand(n, 3, 3)
    origins, directions = pixel_rays(cam_to_world, K, height, width)
    # Radians per pixel of each view (the geometric mean of the two focal lengths), per ray.
    pixel_size = (K[:, 0, 0] * K[:, 1, 1]).rsqrt()[:, None].expand(n, height * width)
    if culled is None:
        culled = scene.device.type == "cpu"
    if culled:
        ts, rgbs = [], []
        for view in range(n):
            hits = _nearest_in_view(scene, cam_to_world[view], K[view], directions[view].view(height, width, 3))
            t, rgb = _colour_hits(scene, origins[view], directions[view], *hits, pixel_size[view])
            ts.append(t)
            rgbs.append(rgb)
        t, rgb = torch.stack(ts), torch.stack(rgbs)
    else:
        t, rgb = cast_rays(scene, origins.reshape(-1, 3), directions.reshape(-1, 3), pixel_size=pixel_size.reshape(-1))
    depth = torch.where(torch.isfinite(t), t, torch.zeros_like(t)).reshape(n, 1, height, width)
    image = rgb.reshape(n, height, width, 3).permute(0, 3, 1, 2).contiguous()
    return dict(image=image, depth=depth)


# --------------------------------------------------------------------------------------------------------
# Camera trajectories (planned in float64 numpy: many tiny array ops, where torch's thread pool only costs)
# --------------------------------------------------------------------------------------------------------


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


def _rand(g: torch.Generator, *shape: int) -> np.ndarray:
    """Uniform [0, 1) numbers from the torch generator (the single source of randomness) as numpy."""
    return torch.rand(shape, generator=g, dtype=torch.float64).numpy()


def _randn(g: torch.Generator, *shape: int) -> np.ndarray:
    return torch.randn(shape, generator=g, dtype=torch.float64).numpy()


def _sample_free_point(g: torch.Generator, obstacles: _Obstacles, config: TrajectoryConfig, tries: int = 200) -> np.ndarray:
    """A random camera centre in free space (the most clearance found if none satisfies the margins)."""
    size = obstacles.room_max
    z_low, z_high = _height_range(obstacles, config)
    m = config.wall_margin_m
    low = np.array([m, m, z_low])
    high = np.array([size[0] - m, size[1] - m, z_high])
    candidates = low + (high - low) * _rand(g, tries, 3)
    margin = _free_margin(obstacles, candidates, config)
    free = np.flatnonzero(margin >= 0)
    return candidates[free[0]] if free.size else candidates[margin.argmax()]


def _waypoints(g: torch.Generator, obstacles: _Obstacles, config: TrajectoryConfig, path_length_m: float) -> np.ndarray:
    """A random walk of waypoints in free space whose straight segments are collision free."""
    z_low, z_high = _height_range(obstacles, config)
    points = [_sample_free_point(g, obstacles, config)]
    heading = 2 * math.pi * float(_rand(g, 1)[0])
    length = 0.0
    steps = np.linspace(0.0, 1.0, 16)[:, None]
    turn_std = math.radians(config.turn_std_deg)
    while length < path_length_m and len(points) < 200:
        current = points[-1]
        # Draw all tries at once; take the first whose segment is free.
        tries = 40
        headings = heading + turn_std * _randn(g, tries)
        lengths = config.waypoint_step_m[0] + (config.waypoint_step_m[1] - config.waypoint_step_m[0]) * _rand(g, tries)
        dz = config.vertical_step_m * _randn(g, tries)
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
    freqs = freq_hz[0] + (freq_hz[1] - freq_hz[0]) * _rand(g, terms)
    phases = 2 * math.pi * _rand(g, terms)
    signal = np.sin(2 * math.pi * freqs[None] * times[:, None] + phases[None]).sum(axis=-1)
    return amplitude * signal / math.sqrt(terms)


def _speed_profile(g: torch.Generator, times: np.ndarray, config: TrajectoryConfig) -> np.ndarray:
    """Walking speed (m/s) over time: a random mean, low-frequency modulation, and smooth pauses."""
    mean = _scalar(g, *config.speed_mps)
    speed = mean * np.maximum(1.0 + _sinusoids(g, times, config.speed_variation, (0.05, 0.4), 2), 0.05)
    duration = float(times[-1]) if times.size else 0.0
    num_pauses = int(torch.poisson(torch.tensor([config.pause_rate_hz * duration], dtype=torch.float64), generator=g)[0])
    ramp = 0.3  # seconds to stop or start moving
    for _ in range(num_pauses):
        start = _scalar(g, 0.0, max(duration, 1e-6))
        length = _scalar(g, *config.pause_duration_s)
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
        hold = _scalar(g, *config.gaze_hold_s)
        fast = _scalar(g, 0.0, 1.0) < config.fast_turn_prob
        turn = _scalar(g, *(config.fast_turn_s if fast else config.gaze_transition_s))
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


# --------------------------------------------------------------------------------------------------------
# Sequences
# --------------------------------------------------------------------------------------------------------


def default_intrinsics(height: int, width: int, fov_x_deg: float = 58.0) -> Tensor:
    """Square-pixel pinhole K [3,3] with the principal point at the image centre ((W-1)/2, (H-1)/2).

    58 degrees horizontally gives fx ~ 289 px at 320 wide, close to ScanNet's colour camera at that size.
    """
    focal = (width / 2.0) / math.tan(math.radians(fov_x_deg) / 2.0)
    return torch.tensor(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float32
    )


def perturb_poses(cam_to_world: Tensor, rotation_deg: float, translation_m: float, seed: int) -> Tensor:
    """Independent per-frame pose errors: R' = exp(w) R, c' = c + e, w ~ N(0, σ_R²), e ~ N(0, σ_t²) per axis."""
    g = torch.Generator().manual_seed(int(seed))
    n = cam_to_world.shape[0]
    rotvec = torch.randn(n, 3, generator=g, dtype=torch.float64) * math.radians(rotation_deg)
    offset = torch.randn(n, 3, generator=g, dtype=torch.float64) * translation_m
    noisy = cam_to_world.detach().cpu().double().clone()
    noisy[:, :3, :3] = axis_angle_to_matrix(rotvec) @ noisy[:, :3, :3]
    noisy[:, :3, 3] += offset
    return noisy.to(device=cam_to_world.device, dtype=cam_to_world.dtype)


def _derived_seed(seed: int, stream: int) -> int:
    """Independent, reproducible seeds for the scene, trajectory and noise streams of one sequence seed."""
    return (int(seed) * 1_000_003 + stream * 7_919) % (2**63 - 1)


def sequence_poses(
    seed: int,
    num_frames: int,
    fps: float = 30.0,
    scene_config: SceneConfig = SceneConfig(),
    trajectory_config: TrajectoryConfig = TrajectoryConfig(),
    device: torch.device | str = "cpu",
) -> tuple[Scene, Tensor]:
    """The scene and true camera-to-world poses [N,4,4] of sequence ``seed``, without rendering anything.

    Lets a training sampler choose frames from the trajectory first and render only those.
    """
    scene = make_scene(_derived_seed(seed, 1), scene_config, device)
    return scene, make_trajectory(scene, num_frames, _derived_seed(seed, 2), fps, trajectory_config)


def make_sequence(
    seed: int,
    num_frames: int,
    height: int = 256,
    width: int = 320,
    fps: float = 30.0,
    K: Tensor | None = None,
    scene_config: SceneConfig = SceneConfig(),
    trajectory_config: TrajectoryConfig = TrajectoryConfig(),
    noise: NoiseConfig = NoiseConfig(),
    device: torch.device | str = "cpu",
    views_per_batch: int = 8,
    frame_indices: Sequence[int] | None = None,
) -> SyntheticSequence:
    """Scene + trajectory + rendering in one call, deterministic per ``seed``.

    ``frame_indices`` renders only those frames of the ``num_frames``-long trajectory (and returns only their
    poses). Pose and pixel noise are drawn per frame index, so a frame looks the same whichever subset it
    is rendered in.
    """
    scene, cam_to_world = sequence_poses(seed, num_frames, fps, scene_config, trajectory_config, device)
    noisy = cam_to_world
    if noise.pose_rotation_deg > 0 or noise.pose_translation_m > 0:
        noisy = perturb_poses(cam_to_world, noise.pose_rotation_deg, noise.pose_translation_m, _derived_seed(seed, 4))
    indices = list(range(num_frames)) if frame_indices is None else [int(i) for i in frame_indices]
    index_tensor = torch.as_tensor(indices, dtype=torch.long, device=cam_to_world.device)
    cam_to_world, noisy = cam_to_world[index_tensor], noisy[index_tensor]
    K = default_intrinsics(height, width) if K is None else K.to(torch.float32)
    K = K.to(scene.device)
    images, depths = [], []
    for start in range(0, cam_to_world.shape[0], views_per_batch):
        frames = render(scene, cam_to_world[start : start + views_per_batch], K, height, width)
        images.append(frames["image"])
        depths.append(frames["depth"])
    images_t = torch.cat(images)
    if noise.image_std > 0:
        pixel_noise = torch.stack(
            [
                torch.randn(images_t.shape[1:], generator=torch.Generator().manual_seed(_derived_seed(seed, 1000 + i)))
                for i in indices
            ]
        )
        images_t = (images_t + noise.image_std * pixel_noise.to(images_t.device)).clamp(0.0, 1.0)
    return SyntheticSequence(
        images=images_t,
        depths=torch.cat(depths),
        cam_to_world=cam_to_world,
        cam_to_world_noisy=noisy.clone(),
        K=K,
        fps=fps,
        scene=scene,
    )
