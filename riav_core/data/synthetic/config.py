"""How synthetic sequences are drawn: rooms, camera paths and the corruptions a consumer is given."""
from __future__ import annotations

from dataclasses import dataclass

from riav_core.text import clip_repr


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
