"""Procedural 3-D textures: value noise, stripes, checkers and gradients evaluated at hit points.

Why 3-D functions of the point: every view of a surface point gets the same albedo, so the sequences stay
photometrically multi-view consistent (what plane sweeps and cost volumes assume).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from riav_core.data.synthetic.linalg import dot
from riav_core.data.synthetic.materials import Materials
from riav_core.data.synthetic.scene import Scene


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


def albedo(scene: Scene, texture_point: Tensor, surface: Tensor, footprint: Tensor | None = None) -> Tensor:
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
    stripe_arg = two_pi * m["stripe_frequency"] * dot(p, m["stripe_direction"]) + m["phase"]
    stripes = _antialiased(0.5 + 0.5 * torch.tanh(3.0 * torch.sin(stripe_arg)), cycles(m["stripe_frequency"]))
    # Offset coordinates: room faces lie exactly on z = 0 etc., where a cell boundary would flicker.
    cells = torch.floor(p / m["checker_size"][:, None]).long()
    checkers = ((cells[:, 0] + cells[:, 1] + cells[:, 2]) & 1).to(p.dtype)
    gradient = 0.5 + 0.5 * torch.sin(two_pi * m["gradient_frequency"] * dot(p, m["gradient_direction"]) + m["phase"])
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
