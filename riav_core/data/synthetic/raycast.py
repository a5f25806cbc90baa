"""Analytic ray casting of a room: nearest room / box / sphere hit per ray, then texture and light.

Why analytic: the depth of a pixel is the exact z-depth of its hit point, which a rasteriser or a learned
renderer would only approximate. Everything here runs on the scene's device.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from riav_core.data.synthetic.linalg import dot
from riav_core.data.synthetic.scene import Scene
from riav_core.data.synthetic.shading import diffuse_light, specular_light
from riav_core.data.synthetic.texture import albedo

_NO_HIT = float("inf")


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


def _pixel_footprint(t: Tensor, direction: Tensor, normal: Tensor, pixel_size: Tensor) -> Tensor:
    """Approximate metres one pixel covers on the surface [R]: z-depth x pixel_size (1/focal length) over the
    cosine of incidence, which stretches it on surfaces seen at a grazing angle (capped at 5x)."""
    incidence = dot(normal, direction).abs() / direction.norm(dim=-1).clamp_min(1e-12)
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
    rgb = albedo(scene, texture_point, surface, footprint) * diffuse_light(scene, point, normal)[:, None]
    if scene.materials.glossy:  # a white highlight: dielectric gloss reflects the light's colour
        rgb = rgb + specular_light(scene, point, normal, direction, surface)[:, None]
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
