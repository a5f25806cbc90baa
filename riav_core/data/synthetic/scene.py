"""Procedural rooms: floor, ceiling and four walls holding boxes, slanted boards, poles, wall panels and spheres.

Why one function per part: each part of a room is drawn on its own, in a fixed order from one generator, so a
seed gives the same room on any device (random numbers come from the CPU; ``to(device)`` moves the result).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from riav_core.data.synthetic.config import SceneConfig
from riav_core.data.synthetic.linalg import rotation_x, rotation_z
from riav_core.data.synthetic.materials import Materials, draw_materials
from riav_core.data.synthetic.sampling import count, scalar, uniform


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
class _Layout:
    """The room's primitives and gaze targets while they are drawn: float64 rows in drawing order."""

    size: Tensor  # [3] room extent along x, y, z (metres)
    box_centers: list[Tensor] = field(default_factory=list)
    box_rotations: list[Tensor] = field(default_factory=list)
    box_halves: list[Tensor] = field(default_factory=list)
    sphere_centers: list[Tensor] = field(default_factory=list)
    sphere_radii: list[float] = field(default_factory=list)
    targets: list[Tensor] = field(default_factory=list)
    target_weights: list[float] = field(default_factory=list)

    def add_box(self, center: Tensor, rotation: Tensor, half: Tensor, gaze_weight: float) -> None:
        """A box, whose centre the camera also likes to look at with relative preference ``gaze_weight``."""
        self.box_centers.append(center)
        self.box_rotations.append(rotation)
        self.box_halves.append(half)
        self.add_target(center, gaze_weight)

    def add_sphere(self, center: Tensor, radius: float) -> None:
        self.sphere_centers.append(center)
        self.sphere_radii.append(radius)
        self.add_target(center, 1.0)

    def add_target(self, point: Tensor, gaze_weight: float) -> None:
        self.targets.append(point)
        self.target_weights.append(gaze_weight)

    @property
    def num_surfaces(self) -> int:
        """Surfaces that get a material: the 6 room faces, then the boxes, then the spheres."""
        return 6 + len(self.box_centers) + len(self.sphere_centers)


def _floor_position(g: torch.Generator, size: Tensor, radius: float, wall_bias: float) -> tuple[float, float]:
    """x, y of a floor object: near a wall with probability ``wall_bias`` (keeps the middle free to walk)."""
    lo_x, hi_x = radius, float(size[0]) - radius
    lo_y, hi_y = radius, float(size[1]) - radius
    if hi_x <= lo_x or hi_y <= lo_y:
        return float(size[0]) / 2, float(size[1]) / 2
    x, y = scalar(g, lo_x, hi_x), scalar(g, lo_y, hi_y)
    if scalar(g, 0.0, 1.0) < wall_bias:
        band = 1.0
        side = int(torch.randint(0, 4, (1,), generator=g)[0])
        if side == 0:
            x = scalar(g, lo_x, min(hi_x, lo_x + band))
        elif side == 1:
            x = scalar(g, max(lo_x, hi_x - band), hi_x)
        elif side == 2:
            y = scalar(g, lo_y, min(hi_y, lo_y + band))
        else:
            y = scalar(g, max(lo_y, hi_y - band), hi_y)
    return x, y


def _room_size(g: torch.Generator, config: SceneConfig) -> Tensor:
    """Room extent [3] along x, y, z, each uniform between the configured smallest and largest room."""
    return torch.stack([uniform(g, lo, hi, 1)[0] for lo, hi in zip(config.room_size_min_m, config.room_size_max_m)])


def _add_floor_boxes(g: torch.Generator, config: SceneConfig, layout: _Layout) -> None:
    """Furniture-like boxes on the floor, some with a smaller box on top."""
    size = layout.size
    for _ in range(count(g, config.num_boxes)):
        half = uniform(g, *config.box_size_m, 3) / 2
        yaw = scalar(g, 0.0, math.pi)
        x, y = _floor_position(g, size, float(half[:2].norm()), config.wall_object_bias)
        layout.add_box(torch.tensor([x, y, float(half[2])], dtype=torch.float64), rotation_z(yaw), half, 1.0)
        if scalar(g, 0.0, 1.0) < config.stacked_box_prob:
            top_half = half * uniform(g, 0.3, 0.7, 3)
            top_center = torch.tensor([x, y, float(2 * half[2] + top_half[2])], dtype=torch.float64)
            layout.add_box(top_center, rotation_z(yaw + scalar(g, -0.5, 0.5)), top_half, 1.0)


def _add_slanted_boards(g: torch.Generator, config: SceneConfig, layout: _Layout) -> None:
    """Slanted boards: thin boxes with yaw and a tilt about their own horizontal axis."""
    size = layout.size
    for _ in range(count(g, config.num_slanted_planes)):
        half = torch.tensor([scalar(g, 0.3, 1.0), scalar(g, 0.01, 0.02), scalar(g, 0.25, 0.75)], dtype=torch.float64)
        rotation = rotation_z(scalar(g, 0.0, 2 * math.pi)) @ rotation_x(math.radians(scalar(g, 20.0, 70.0)))
        x, y = _floor_position(g, size, float(half[0]), config.wall_object_bias)
        z = scalar(g, 0.4, max(0.5, float(size[2]) - 1.2))
        layout.add_box(torch.tensor([x, y, z], dtype=torch.float64), rotation, half, 1.0)


def _add_poles(g: torch.Generator, config: SceneConfig, layout: _Layout) -> None:
    """Thin structures: floor-to-ceiling poles, short posts and horizontal bars."""
    size = layout.size
    for _ in range(count(g, config.num_poles)):
        width = scalar(g, *config.pole_width_m) / 2
        kind = scalar(g, 0.0, 1.0)
        x, y = _floor_position(g, size, 0.6, 0.3)
        if kind < 0.45:
            half = torch.tensor([width, width, float(size[2]) / 2], dtype=torch.float64)
            center = torch.tensor([x, y, float(size[2]) / 2], dtype=torch.float64)
        elif kind < 0.75:
            height = scalar(g, 0.8, 2.0)
            half = torch.tensor([width, width, height / 2], dtype=torch.float64)
            center = torch.tensor([x, y, height / 2], dtype=torch.float64)
        else:
            half = torch.tensor([scalar(g, 0.5, 1.25), width, width], dtype=torch.float64)
            center = torch.tensor([x, y, scalar(g, 0.5, float(size[2]) - 0.3)], dtype=torch.float64)
        layout.add_box(center, rotation_z(scalar(g, 0.0, math.pi)), half, 0.5)


def _add_wall_panels(g: torch.Generator, config: SceneConfig, layout: _Layout) -> None:
    """Wall panels (posters, pictures): thin boxes just in front of a wall."""
    size = layout.size
    for _ in range(count(g, config.num_wall_panels)):
        side = int(torch.randint(0, 4, (1,), generator=g)[0])
        half_w, half_h = scalar(g, 0.2, 0.75), scalar(g, 0.2, 0.6)
        z = scalar(g, half_h + 0.3, max(half_h + 0.35, float(size[2]) - half_h - 0.2))
        gap = scalar(g, 0.01, 0.06)
        along_x = side < 2
        extent = float(size[0] if along_x else size[1])
        u = scalar(g, min(half_w + 0.1, extent / 2), max(extent / 2, extent - half_w - 0.1))
        if along_x:  # panel on the wall y = 0 or y = size_y
            y = gap + 0.01 if side == 0 else float(size[1]) - gap - 0.01
            center = torch.tensor([u, y, z], dtype=torch.float64)
            half = torch.tensor([half_w, 0.01, half_h], dtype=torch.float64)
        else:  # panel on the wall x = 0 or x = size_x
            x = gap + 0.01 if side == 2 else float(size[0]) - gap - 0.01
            center = torch.tensor([x, u, z], dtype=torch.float64)
            half = torch.tensor([0.01, half_w, half_h], dtype=torch.float64)
        layout.add_box(center, torch.eye(3, dtype=torch.float64), half, 1.5)


def _add_spheres(g: torch.Generator, config: SceneConfig, layout: _Layout) -> None:
    """Spheres on the floor, on a box drawn before them, or floating."""
    size = layout.size
    for _ in range(count(g, config.num_spheres)):
        radius = scalar(g, *config.sphere_radius_m)
        x, y = _floor_position(g, size, radius, config.wall_object_bias)
        mode = scalar(g, 0.0, 1.0)
        if mode < 0.5:
            z = radius
        elif mode < 0.75 and layout.box_centers:
            k = int(torch.randint(0, len(layout.box_centers), (1,), generator=g)[0])
            x, y = float(layout.box_centers[k][0]), float(layout.box_centers[k][1])
            z = float(layout.box_centers[k][2] + layout.box_halves[k][2]) + radius
        else:
            z = scalar(g, radius + 0.4, max(radius + 0.5, float(size[2]) - radius - 0.3))
        z = min(z, float(size[2]) - radius - 0.05)
        layout.add_sphere(torch.tensor([x, y, z], dtype=torch.float64), radius)


def _add_wall_targets(g: torch.Generator, layout: _Layout) -> None:
    """Gaze targets on the walls at eye-ish height, so the camera also looks at empty walls."""
    size = layout.size
    for _ in range(4):
        side = int(torch.randint(0, 4, (1,), generator=g)[0])
        p = torch.stack([uniform(g, 0.0, float(size[i]), 1)[0] for i in range(2)] + [uniform(g, 0.3, 2.0, 1)[0]])
        wall_axis = side // 2  # 0: a wall x = const, 1: a wall y = const
        p[wall_axis] = 0.0 if side % 2 == 0 else size[wall_axis]
        layout.add_target(p, 0.5)


def _draw_lighting(g: torch.Generator, config: SceneConfig, size: Tensor) -> Lighting:
    """A sun from above at a random azimuth and a lamp just under the ceiling, with random levels."""
    sun = torch.tensor([scalar(g, -1.0, 1.0), scalar(g, -1.0, 1.0), scalar(g, 0.4, 1.5)], dtype=torch.float64)
    lamp = torch.stack([uniform(g, 0.2, 0.8, 1)[0] * size[0], uniform(g, 0.2, 0.8, 1)[0] * size[1], size[2] - 0.2])
    return Lighting(
        ambient=scalar(g, *config.ambient),
        sun_direction=(sun / sun.norm()).float(),
        sun_intensity=scalar(g, *config.sun_intensity),
        lamp_position=lamp.float(),
        lamp_intensity=scalar(g, *config.lamp_intensity),
        lamp_falloff_m=scalar(g, 1.5, 4.0),
        exposure=scalar(g, *config.exposure),
    )


def _noise_table(g: torch.Generator) -> tuple[Tensor, Tensor]:
    """The value-noise lattice: a doubled permutation of 0..255 [512] and lattice values in [0, 1] [256]."""
    permutation = torch.randperm(256, generator=g)
    return torch.cat([permutation, permutation]), torch.rand(256, generator=g)


def _assemble(layout: _Layout, materials: Materials, lighting: Lighting, permutation: Tensor,
              lattice_values: Tensor) -> Scene:
    """The drawn room as a float32 ``Scene`` on the CPU (empty primitive lists become [0, ...] tensors)."""
    empty3 = torch.zeros(0, 3, dtype=torch.float64)
    return Scene(
        room_min=torch.zeros(3),
        room_max=layout.size.float(),
        box_center=(torch.stack(layout.box_centers) if layout.box_centers else empty3).float(),
        box_rotation=(torch.stack(layout.box_rotations) if layout.box_rotations else torch.zeros(0, 3, 3)).float(),
        box_half_size=(torch.stack(layout.box_halves) if layout.box_halves else empty3).float(),
        sphere_center=(torch.stack(layout.sphere_centers) if layout.sphere_centers else empty3).float(),
        sphere_radius=torch.tensor(layout.sphere_radii, dtype=torch.float32),
        materials=materials,
        lighting=lighting,
        permutation=permutation,
        lattice_values=lattice_values,
        gaze_targets=torch.stack(layout.targets).float(),
        gaze_weights=torch.tensor(layout.target_weights, dtype=torch.float32),
    )


def make_scene(seed: int, config: SceneConfig = SceneConfig(), device: torch.device | str = "cpu") -> Scene:
    """Draw a random room with content, materials and lighting, deterministic per ``seed``.

    The parts are drawn in this order from one generator: reordering them would change every later draw.
    """
    g = torch.Generator().manual_seed(int(seed))
    layout = _Layout(_room_size(g, config))
    for add_part in (_add_floor_boxes, _add_slanted_boards, _add_poles, _add_wall_panels, _add_spheres):
        add_part(g, config, layout)
    _add_wall_targets(g, layout)
    materials = draw_materials(g, seed, config, layout.num_surfaces)
    lighting = _draw_lighting(g, config, layout.size)
    permutation, lattice_values = _noise_table(g)
    return _assemble(layout, materials, lighting, permutation, lattice_values).to(device)
