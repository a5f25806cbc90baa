"""Synthetic posed RGB-D sequences: procedural rooms rendered by analytic ray casting (``scene``)."""
from __future__ import annotations

from riav_core.data.synthetic.scene import (Lighting, Materials, NoiseConfig, Scene, SceneConfig, SyntheticSequence,
                                            TrajectoryConfig, axis_angle_to_matrix, cast_rays, clearance,
                                            default_intrinsics, make_scene, make_sequence, make_trajectory,
                                            perturb_poses, pixel_rays, render, sequence_poses)

__all__ = ["Lighting", "Materials", "NoiseConfig", "Scene", "SceneConfig", "SyntheticSequence", "TrajectoryConfig",
           "axis_angle_to_matrix", "cast_rays", "clearance", "default_intrinsics", "make_scene", "make_sequence",
           "make_trajectory", "perturb_poses", "pixel_rays", "render", "sequence_poses"]
