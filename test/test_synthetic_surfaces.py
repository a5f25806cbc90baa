"""Surface options of the renderer: glossy highlights, multi-scale textures, low texture; defaults unchanged."""
from __future__ import annotations

import math

import pytest
import torch

from riav_core.data import realism
from riav_core.data.synthetic import (SceneConfig, cast_rays, default_intrinsics, make_scene, make_sequence,
                                      make_trajectory, render)
from riav_core.data.synthetic.texture import _antialiased
from riav_core.evaluation import benchmark as bm

pytestmark = pytest.mark.usefixtures("single_torch_thread")

EMPTY = dict(num_boxes=(0, 0), num_slanted_planes=(0, 0), num_poles=(0, 0), num_wall_panels=(0, 0),
             num_spheres=(0, 0))
FLOOR = 4  # surface index of the floor (room faces: x min/max, y min/max, floor, ceiling)


def test_default_render_is_the_render_with_both_options_explicitly_off():
    """Probability 0 means off whatever the other option fields say: the same pixels, bit for bit."""
    off = SceneConfig(glossy_prob=0.0, specular_strength=(1.0, 1.0), shininess=(5.0, 5.0), multiscale_texture_prob=0.0,
                      texture_scale_factor=(0.01, 0.02), grain_wavelength_m=(0.5, 0.6), grain_amplitude=(0.9, 0.9))
    default = make_sequence(1_000_100, 40, 48, 64, frame_indices=[0, 39])
    explicit = make_sequence(1_000_100, 40, 48, 64, frame_indices=[0, 39], scene_config=off)
    assert torch.equal(default.images, explicit.images) and torch.equal(default.depths, explicit.depths)
    scene = make_scene(3)
    assert not scene.materials.glossy and not scene.materials.multiscale
    assert (scene.materials.specular == 0).all() and (scene.materials.grain_amplitude == 0).all()


def test_options_leave_geometry_lighting_and_the_other_materials_alone():
    plain, glossy = make_scene(7), make_scene(7, SceneConfig(glossy_prob=1.0))
    for name in ("room_max", "box_center", "box_half_size", "sphere_center", "lattice_values", "gaze_targets"):
        assert torch.equal(getattr(plain, name), getattr(glossy, name))
    assert plain.lighting.sun_direction.tolist() == glossy.lighting.sun_direction.tolist()
    for name in ("color_a", "color_b", "pattern_weights", "noise_frequency", "detail_frequency", "grain_amplitude"):
        assert torch.equal(getattr(plain.materials, name), getattr(glossy.materials, name))
    assert (glossy.materials.specular >= 0.3).all() and (glossy.materials.specular <= 1.2).all()


def _floor_colour(scene, camera: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """RGB [3] that a ray from `camera` through the floor point `point` sees (it must hit the floor there)."""
    t, rgb = cast_rays(scene, camera[None].float(), (point - camera)[None].float())
    assert t.item() == pytest.approx(1.0, abs=1e-4)  # the direction reaches the point at t = 1: nothing in between
    return rgb[0].double()


def test_glossy_floor_adds_the_blinn_phong_highlight_of_the_sun_and_lambertian_is_view_independent():
    """No lamp, empty room. Seen along the sun's mirror direction the half vector is the normal, (n·h)^s = 1;
    from elsewhere (n·h)^s is the Blinn-Phong value computed here from the light. Colour difference between
    the glossy and the Lambertian floor = ks · sun · exposure / (ambient + sun) · (n·h)^s."""
    config = dict(EMPTY, lamp_intensity=(0.0, 0.0), low_texture_prob=0.0, specular_strength=(0.4, 0.4),
                  shininess=(50.0, 50.0))
    matte, glossy = make_scene(2, SceneConfig(**config)), make_scene(2, SceneConfig(**config, glossy_prob=1.0))
    light = glossy.lighting
    sun = light.sun_direction.double()
    size = glossy.room_max.double()
    point = torch.tensor([size[0] / 2, size[1] / 2, 0.0], dtype=torch.float64)
    mirror = torch.tensor([-sun[0], -sun[1], sun[2]])              # reflection of the sun direction in the floor
    mirror_camera = point + 1.0 * mirror / mirror.norm()
    side = torch.tensor([sun[1], -sun[0], 0.8])                    # off the mirror direction, still above the floor
    side_camera = point + 1.0 * side / side.norm()
    gain = light.sun_intensity * light.exposure / (light.ambient + light.sun_intensity)

    def expected_highlight(camera: torch.Tensor) -> float:
        view = (camera - point) / (camera - point).norm()
        half = (view + sun) / (view + sun).norm()
        return 0.4 * gain * float(half[2]) ** 50

    assert expected_highlight(mirror_camera) == pytest.approx(0.4 * gain)
    for camera in (mirror_camera, side_camera):
        lambertian, shiny = _floor_colour(matte, camera, point), _floor_colour(glossy, camera, point)
        assert float(shiny.max()) < 1.0  # not clipped, so the highlight adds exactly
        assert (shiny - lambertian).tolist() == pytest.approx([expected_highlight(camera)] * 3, abs=2e-4)
    # Lambertian: the same floor point has the same colour from both viewpoints; glossy: it differs measurably.
    matte_change = _floor_colour(matte, mirror_camera, point) - _floor_colour(matte, side_camera, point)
    glossy_change = _floor_colour(glossy, mirror_camera, point) - _floor_colour(glossy, side_camera, point)
    assert matte_change.abs().max() < 2e-4
    assert glossy_change.min() > 0.5 * 0.4 * gain > 0.04


def test_antialiasing_fades_a_pattern_to_its_mean_between_four_and_two_pixels_per_period():
    pattern = torch.tensor([0.9, 0.9, 0.9, 0.9, 0.1])
    cycles_per_pixel = torch.tensor([0.1, 0.25, 1 / 3, 0.5, 1 / 3])   # 10, 4, 3, 2, 3 pixels per period
    out = _antialiased(pattern, cycles_per_pixel)
    assert out.tolist() == pytest.approx([0.9, 0.9, 0.7, 0.5, 0.3])
    assert _antialiased(pattern, None) is pattern


def test_multiscale_scales_every_pattern_of_a_surface_by_one_factor_in_the_configured_range():
    plain = make_scene(4, SceneConfig(low_texture_prob=0.0)).materials
    multi = make_scene(4, SceneConfig(low_texture_prob=0.0, multiscale_texture_prob=1.0)).materials
    factor = multi.noise_frequency / plain.noise_frequency
    torch.testing.assert_close(multi.stripe_frequency / plain.stripe_frequency, factor)
    torch.testing.assert_close(multi.detail_frequency / plain.detail_frequency, factor)
    torch.testing.assert_close(plain.checker_size / multi.checker_size, factor)
    assert torch.equal(multi.gradient_frequency, plain.gradient_frequency)   # the slow ramp keeps its scale
    assert ((factor > 0.3 - 1e-6) & (factor < 3.0 + 1e-6)).all() and factor.max() / factor.min() > 2
    grain_wavelength = 1.0 / multi.grain_frequency
    assert ((grain_wavelength > 0.003 - 1e-6) & (grain_wavelength < 0.03 + 1e-6)).all()
    assert ((multi.grain_amplitude >= 0.1) & (multi.grain_amplitude <= 0.3)).all() and (multi.antialiased == 1).all()
    # Low-texture surfaces stay low texture.
    both = make_scene(4, SceneConfig(low_texture_prob=1.0, multiscale_texture_prob=1.0)).materials
    assert (both.grain_amplitude == 0).all() and (both.antialiased == 0).all()


def _floor_busyness(config: SceneConfig, seed: int) -> float:
    """Mean absolute 1-pixel difference of a 64x64 view straight down at the floor from 1 m (0.73 m across)."""
    scene = make_scene(seed, config)
    size = scene.room_max
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # optical axis down
    pose[:3, 3] = torch.tensor([float(size[0]) / 2, float(size[1]) / 2, 1.0])
    image = render(scene, pose, default_intrinsics(64, 64, fov_x_deg=40.0), 64, 64)["image"][0].mean(0)
    return float((image[:, 1:] - image[:, :-1]).abs().mean() + (image[1:] - image[:-1]).abs().mean()) / 2


def test_multiscale_textures_span_a_wider_range_of_image_gradients():
    """Over 12 rooms the floors' gradient statistics range over a wider (log) span with multi-scale textures:
    some floors get metre-scale patterns (smooth in a 0.7 m view), others centimetre detail and grain."""
    plain = SceneConfig(**EMPTY, low_texture_prob=0.0)
    multi = SceneConfig(**EMPTY, low_texture_prob=0.0, multiscale_texture_prob=1.0)
    spans = []
    for config in (plain, multi):
        busy = torch.tensor([_floor_busyness(config, seed) for seed in range(12)])
        spans.append(float(busy.max() / busy.min()))
    assert spans[1] > 1.5 * spans[0], spans


def test_both_render_paths_agree_with_gloss_and_multiscale_textures():
    scene = make_scene(12, SceneConfig(glossy_prob=1.0, multiscale_texture_prob=1.0))
    pose = make_trajectory(scene, 1, seed=3)
    K = default_intrinsics(48, 64)
    culled, unculled = render(scene, pose, K, 48, 64), render(scene, pose, K, 48, 64, culled=False)
    torch.testing.assert_close(unculled["image"], culled["image"], rtol=1e-4, atol=1e-4)


def test_low_texture_probability_is_a_tunable_option():
    """1: every surface is near uniform (the two colours within a few %); 0: every one keeps a visible contrast."""
    flat = make_scene(5, SceneConfig(low_texture_prob=1.0)).materials
    textured = make_scene(5, SceneConfig(low_texture_prob=0.0)).materials
    assert ((flat.color_b - flat.color_a).abs().max(dim=1).values < 0.1).all()
    assert ((textured.color_b.mean(1) - textured.color_a.mean(1)).abs() > 0.2).all()


@pytest.mark.parametrize("field, value", [("glossy_prob", 1.5), ("multiscale_texture_prob", -0.1),
                                          ("low_texture_prob", 2.0), ("shininess", (0.0, 10.0)),
                                          ("grain_wavelength_m", (0.03, 0.003))])
def test_out_of_range_surface_options_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        SceneConfig(**{field: value})


def test_training_config_passes_scene_options_to_the_synthetic_data():
    from riav_core.train.trainer import TrainConfig, build_dataset

    dataset = build_dataset(TrainConfig(steps=1, height=32, width=64, synthetic_frames=40,
                                        scene={"glossy_prob": 0.3, "texture_scale_factor": [0.5, 2.0]}))
    assert dataset.config.scene == SceneConfig(glossy_prob=0.3, texture_scale_factor=(0.5, 2.0))
    with pytest.raises(ValueError, match="unknown scene options"):
        build_dataset(TrainConfig(steps=1, scene={"glosy_prob": 0.3}))


def test_benchmark_renders_the_same_predictions_with_camera_effects_or_other_surfaces():
    config = bm.BenchmarkConfig(num_sequences=1, num_frames=40, height=32, width=64, max_predictions=2)
    selection = bm.benchmark_selections(config)[0]
    ideal = bm.render_sequence(config, config.seeds[0], selection)
    built = bm.build_benchmark(config).sequences[0]
    assert torch.equal(ideal.images, built.images)             # the default is the benchmark's own frames
    for camera, scene in ((realism.RealismConfig(vignetting=0.5), SceneConfig()),
                          (realism.RealismConfig(), SceneConfig(glossy_prob=1.0))):
        other = bm.render_sequence(config, config.seeds[0], selection, camera, scene)
        assert other.frame_indices == ideal.frame_indices and other.predictions == ideal.predictions
        assert torch.equal(other.depths, ideal.depths) and torch.equal(other.cam_to_world, ideal.cam_to_world)
        assert (other.images.float() - ideal.images.float()).abs().mean() > 1.0   # 8-bit levels
    assert math.isfinite(float(ideal.depths.max()))
