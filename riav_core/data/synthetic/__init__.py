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

Modules, one job each: ``config`` (how rooms, paths and corruptions are drawn), ``scene`` and ``materials``
(drawing rooms), ``texture``, ``shading`` and ``raycast`` (rendering them), ``trajectory`` (camera paths),
``sequence`` (all of it as posed RGB-D frames); ``sampling`` and ``linalg`` hold the helpers they share.
"""
from __future__ import annotations

from riav_core.data.synthetic.config import NoiseConfig, SceneConfig, TrajectoryConfig
from riav_core.data.synthetic.linalg import axis_angle_to_matrix
from riav_core.data.synthetic.materials import Materials
from riav_core.data.synthetic.raycast import cast_rays, pixel_rays, render
from riav_core.data.synthetic.scene import Lighting, Scene, make_scene
from riav_core.data.synthetic.sequence import (SyntheticSequence, default_intrinsics, make_sequence,
                                               perturb_poses, sequence_poses)
from riav_core.data.synthetic.trajectory import clearance, make_trajectory

__all__ = ["Lighting", "Materials", "NoiseConfig", "Scene", "SceneConfig", "SyntheticSequence", "TrajectoryConfig",
           "axis_angle_to_matrix", "cast_rays", "clearance", "default_intrinsics", "make_scene", "make_sequence",
           "make_trajectory", "perturb_poses", "pixel_rays", "render", "sequence_poses"]
