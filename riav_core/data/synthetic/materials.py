"""Surface materials: per-surface texture, gloss and multi-scale parameters, drawn per room."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from riav_core.data.synthetic.config import SceneConfig
from riav_core.data.synthetic.sampling import log_uniform, scalar, uniform, unit_vector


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


def _random_material(g: torch.Generator, config: SceneConfig) -> tuple[dict[str, Tensor], bool]:
    """One surface's texture: a dominant pattern mixed with some value noise, or a near-uniform surface
    (then the flag is True)."""
    low_texture = scalar(g, 0.0, 1.0) < config.low_texture_prob

    def color() -> Tensor:  # a grey level plus a tint of random saturation (indoor colours are muted)
        grey = scalar(g, 0.1, 0.9)
        tint = uniform(g, 0.0, 1.0, 3) - 0.5
        return (grey + scalar(g, 0.1, 0.9) * tint).clamp(0.03, 0.97)

    color_a = color()
    if low_texture:
        color_b = (color_a + 0.02 * torch.randn(3, generator=g, dtype=torch.float64)).clamp(0.0, 1.0)
        weights = torch.tensor([1.0, 0.0, 0.0, 1.0], dtype=torch.float64)
        detail = scalar(g, 0.0, 0.01)
    else:
        color_b = color()
        # Keep a visible luminance difference so textured surfaces really carry texture.
        if (color_b.mean() - color_a.mean()).abs() < 0.3:
            shift = 0.4 if float(color_a.mean()) < 0.5 else -0.4
            color_b = (color_a + shift).clamp(0.03, 0.97)
        dominant = int(torch.multinomial(torch.tensor([0.5, 0.18, 0.17, 0.15]), 1, generator=g)[0])
        weights = torch.full((4,), 0.0, dtype=torch.float64)
        weights[dominant] = 1.0
        weights[0] += scalar(g, 0.15, 0.6)  # multi-scale noise on top of everything
        detail = scalar(g, 0.1, 0.35)
    return dict(
        color_a=color_a,
        color_b=color_b,
        pattern_weights=weights,
        noise_frequency=uniform(g, *config.noise_frequency_cpm, 1)[0],
        offset=uniform(g, -50.0, 50.0, 3),
        stripe_direction=unit_vector(g),
        stripe_frequency=uniform(g, 1.5, 8.0, 1)[0],
        checker_size=uniform(g, 0.05, 0.4, 1)[0],
        gradient_direction=unit_vector(g),
        gradient_frequency=uniform(g, 0.08, 0.35, 1)[0],
        phase=uniform(g, 0.0, 2.0 * math.pi, 1)[0],
        detail_amplitude=torch.tensor(detail, dtype=torch.float64),
        detail_frequency=uniform(g, 12.0, 30.0, 1)[0],
    ), low_texture


def _surface_finish(g: torch.Generator, config: SceneConfig, material: dict[str, Tensor], low_texture: bool) -> None:
    """Add gloss and multi-scale texture to one surface's material in place, as `config` asks.

    Every surface makes the same draws whatever the options, so turning one option on leaves the other's surfaces
    as they are, and the scene as it is without both (the draws come from their own generator).
    """
    glossy = scalar(g, 0.0, 1.0) < config.glossy_prob
    specular = scalar(g, *config.specular_strength)
    shininess = log_uniform(g, *config.shininess)
    multiscale = scalar(g, 0.0, 1.0) < config.multiscale_texture_prob and not low_texture
    scale = log_uniform(g, *config.texture_scale_factor)
    grain_wavelength = log_uniform(g, *config.grain_wavelength_m)
    grain_amplitude = scalar(g, *config.grain_amplitude)
    material["specular"] = torch.tensor(specular if glossy else 0.0, dtype=torch.float64)
    material["shininess"] = torch.tensor(shininess, dtype=torch.float64)
    material["grain_amplitude"] = torch.tensor(grain_amplitude if multiscale else 0.0, dtype=torch.float64)
    material["grain_frequency"] = torch.tensor(1.0 / grain_wavelength, dtype=torch.float64)
    material["antialiased"] = torch.tensor(1.0 if multiscale else 0.0, dtype=torch.float64)
    if multiscale:  # the whole pattern finer or coarser by one factor (the slow gradient ramp stays)
        for name in ("noise_frequency", "stripe_frequency", "detail_frequency"):
            material[name] = material[name] * scale
        material["checker_size"] = material["checker_size"] / scale


def draw_materials(g: torch.Generator, seed: int, config: SceneConfig, num_surfaces: int) -> Materials:
    """Materials of a room's ``num_surfaces`` surfaces: textures from the room's generator ``g``, gloss and
    multi-scale texture from a generator of ``seed``'s own, so those options leave the rest of the room as it is."""
    drawn = [_random_material(g, config) for _ in range(num_surfaces)]
    finish = torch.Generator().manual_seed((int(seed) * 7_919 + 104_729) % (2**63 - 1))
    for material, low_texture in drawn:
        _surface_finish(finish, config, material, low_texture)
    per_surface = [material for material, _ in drawn]
    return Materials(**{k: torch.stack([m[k] for m in per_surface]).float() for k in per_surface[0]})
