"""Light at hit points: Lambertian ambient + sun + lamp, and the Blinn-Phong highlight of glossy surfaces."""
from __future__ import annotations

import torch
from torch import Tensor

from riav_core.data.synthetic.linalg import dot
from riav_core.data.synthetic.scene import Lighting, Scene


def diffuse_light(scene: Scene, point: Tensor, normal: Tensor) -> Tensor:
    """Lambertian light level [R] from ambient + sun + lamp, normalised so a fully lit surface is ~exposure."""
    light = scene.lighting
    sun = (normal @ light.sun_direction).clamp_min(0.0)
    to_lamp = light.lamp_position - point
    distance = to_lamp.norm(dim=-1).clamp_min(1e-3)
    lamp = (dot(normal, to_lamp) / distance).clamp_min(0.0) / (1.0 + (distance / light.lamp_falloff_m) ** 2)
    level = light.ambient + light.sun_intensity * sun + light.lamp_intensity * lamp
    return level * _light_normaliser(light)


def _light_normaliser(light: Lighting) -> float:
    """Gain that makes a fully lit white surface ~exposure: exposure over the summed light levels."""
    return light.exposure / (light.ambient + light.sun_intensity + 0.5 * light.lamp_intensity)


def specular_light(scene: Scene, point: Tensor, normal: Tensor, direction: Tensor, surface: Tensor) -> Tensor:
    """Blinn-Phong highlight [R] of the sun and the lamp, ks·(n·h)^shininess per light, h the half vector of
    the light and view directions: the only view-dependent light, 0 on Lambertian surfaces."""
    light = scene.lighting
    strength = scene.materials.specular.index_select(0, surface)
    exponent = scene.materials.shininess.index_select(0, surface)
    view = -direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    faces_camera = dot(normal, view) > 0

    def highlight(to_light: Tensor) -> Tensor:  # to_light [R,3] or [3], unit
        half = to_light + view
        half = half / half.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        lit = (dot(normal, to_light.expand_as(normal)) > 0) & faces_camera
        return torch.where(lit, dot(normal, half).clamp_min(0.0) ** exponent, torch.zeros_like(exponent))

    to_lamp = light.lamp_position - point
    distance = to_lamp.norm(dim=-1).clamp_min(1e-3)
    lamp = highlight(to_lamp / distance[:, None]) / (1.0 + (distance / light.lamp_falloff_m) ** 2)
    level = light.sun_intensity * highlight(light.sun_direction) + light.lamp_intensity * lamp
    return strength * level * _light_normaliser(light)
