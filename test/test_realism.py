"""Camera realism effects on known inputs: noise statistics, gains per frame index, vignetting, JPEG, blur, lens."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from riav_core.data.realism import (RealismConfig, apply_realism, distort_undistort, drift, jpeg_round_trip,
                                    motion_blur, render_realistic, sensor_noise, vignette)

K = torch.tensor([[40.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])


def test_sensor_noise_has_read_and_shot_components():
    grey = torch.full((3, 64, 64), 0.25)
    g = torch.Generator().manual_seed(0)
    assert (sensor_noise(grey, 0.02, 0.0, g) - grey).std().item() == pytest.approx(0.02, rel=0.05)
    # shot noise std = 0.04 · √0.25 = 0.02, independent per channel (colour noise)
    noisy = sensor_noise(grey, 0.0, 0.04, g) - grey
    assert noisy.std().item() == pytest.approx(0.02, rel=0.05)
    assert abs(np.corrcoef(noisy[0].flatten(), noisy[1].flatten())[0, 1]) < 0.05


def test_drift_depends_on_the_frame_index_only_and_has_unit_variance():
    frames = np.arange(0, 3000)
    signal = drift(7, 1, frames, 60.0, 3)
    assert signal.shape == (3000, 3) and signal.std() == pytest.approx(1.0, rel=0.15)
    assert np.array_equal(drift(7, 1, frames[[5, 900]], 60.0, 3), signal[[5, 900]])   # any subset, same values
    assert np.abs(np.diff(signal, axis=0)).max() < 0.3                                  # smooth between frames


def test_vignetting_darkens_the_corners_by_its_strength():
    out = vignette(torch.ones(3, 5, 7), 0.3)
    assert out[:, 2, 3].tolist() == pytest.approx([1.0] * 3) and out[:, 0, 0].tolist() == pytest.approx([0.7] * 3)


def test_jpeg_round_trip_changes_texture_more_at_low_quality():
    image = torch.rand(3, 48, 64, generator=torch.Generator().manual_seed(1))
    low = (jpeg_round_trip(image, 20) - image).abs().mean().item()
    high = (jpeg_round_trip(image, 95) - image).abs().mean().item()
    assert high < low and low > 0.05


def test_motion_blur_spreads_a_line_along_the_camera_motion():
    image = torch.zeros(3, 48, 64)
    image[:, :, 32] = 1.0                                            # a bright vertical line
    depth = torch.full((48, 64), 2.0)
    pose, moved = torch.eye(4), torch.eye(4)
    moved[0, 3] = 0.4                                                # next frame 0.4 m right: 8 px flow to the left
    assert torch.equal(motion_blur(image, depth, K, pose, pose, 0.5), image)          # no motion, no blur
    blurred = motion_blur(image, depth, K, pose, moved, 0.5, samples=9)               # 4 px of the 8 px flow
    row = blurred[0, 24]
    assert row.sum().item() == pytest.approx(1.0, rel=1e-4)          # the light is spread, not lost
    assert row.max().item() < 0.3 and (row > 0).sum().item() >= 4     # over about 4 pixels
    assert torch.equal(blurred[:, 0], blurred[:, 47])                 # horizontal motion: rows alike


def test_lens_distortion_round_trip_keeps_the_centre_and_loses_the_border():
    ys, xs = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
    image = (0.5 + 0.4 * torch.sin(xs / 5) * torch.cos(ys / 7)).expand(3, 48, 64).contiguous()  # smooth texture
    assert torch.allclose(distort_undistort(image, K.double().numpy(), 0.0, 0.0), image, atol=1e-6)
    # Pincushion (k1 > 0): the lens sees less than the pinhole would, so the restored corner has no content.
    restored = distort_undistort(image, K.double().numpy(), 0.3, 0.0)
    assert (restored[:, 20:28, 28:36] - image[:, 20:28, 28:36]).abs().max().item() < 0.02
    assert (restored[:, 0, 0] == 0).all() and (restored[:, 24, 32] > 0).all()


def test_disabled_realism_returns_the_rendered_frames_and_ground_truth_is_unchanged():
    clean = render_realistic(10**6 + 5000, 20, 32, 48, 30.0, RealismConfig(), frame_indices=[3, 9])
    images = clean.images.clone()
    assert apply_realism(images, clean.depths, clean.K, clean.cam_to_world, clean.cam_to_world, [3, 9], 1,
                         RealismConfig()) is images
    real = render_realistic(10**6 + 5000, 20, 32, 48, 30.0, RealismConfig(read_noise_std=0.02, exposure_std=0.2),
                            frame_indices=[3, 9])
    assert torch.equal(real.depths, clean.depths) and torch.equal(real.cam_to_world, clean.cam_to_world)
    assert not torch.equal(real.images, clean.images)
    alone = render_realistic(10**6 + 5000, 20, 32, 48, 30.0, RealismConfig(read_noise_std=0.02, exposure_std=0.2),
                             frame_indices=[9])
    assert torch.equal(alone.images[0], real.images[1])               # a frame looks the same in any subset


def test_training_config_applies_realism_to_the_synthetic_samples():
    from riav_core.train.trainer import TrainConfig, build_dataset

    plain = build_dataset(TrainConfig(steps=1, height=32, width=64, synthetic_frames=40))[0]
    real = build_dataset(TrainConfig(steps=1, height=32, width=64, synthetic_frames=40,
                                     realism={"vignetting": 0.5, "distortion": [0.1, 0.0]}))[0]
    assert torch.equal(plain["depth"], real["depth"]) and torch.equal(plain["cam_to_world"], real["cam_to_world"])
    corner, centre = (slice(None), slice(None), slice(0, 4), slice(0, 4)), (slice(None), slice(None), 16, 32)
    assert real["images"][corner].mean() < 0.6 * plain["images"][corner].mean()   # vignetted, lens-cropped
    assert real["images"][centre].sub(plain["images"][centre]).abs().max() < 0.1
