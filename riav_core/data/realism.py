"""Camera realism for synthetic frames: what a real sensor and lens do to the ideal rendered image.

Why: the renderer's images are noise-free, evenly exposed and pinhole-perfect, and a model trained only on them
meets real video as a new domain. Each effect below is off by default and drawn deterministically from the
sequence seed and the *frame index*, so a frame looks the same in whichever subset of the trajectory it is
rendered (training renders only a sample's views):

- sensor noise: read noise (additive Gaussian) plus colour shot noise (per channel, std ∝ √intensity);
- motion blur from the trajectory: each pixel averaged along its own image motion towards the next frame's
  pose (at its true depth) over the shutter time;
- exposure and white-balance drift between frames: smooth per-frame gains (global and per channel);
- vignetting: intensity × (1 − v·r²), r the distance from the centre over the half diagonal;
- lens distortion with its undistortion: the image is distorted (plumb_bob k1, k2) as a lens would, then
  undistorted as the node does, so what survives is the resampling blur and the lost border;
- JPEG artefacts: an OpenCV JPEG round trip at a given quality.

Order: optics (blur, distortion, vignetting), exposure, sensor noise, compression, as light reaches the file.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from riav_core.geometry import pixel_grid
from riav_core.data import synthetic


@dataclass(frozen=True)
class RealismConfig:
    read_noise_std: float = 0.0        #: additive Gaussian noise std (images in [0, 1])
    shot_noise: float = 0.0            #: per-channel noise std = shot_noise · √intensity
    motion_blur_shutter: float = 0.0   #: shutter time as a fraction of the frame interval (0 = no blur)
    motion_blur_samples: int = 7       #: samples along each pixel's motion
    exposure_std: float = 0.0          #: std of the per-frame log gain
    white_balance_std: float = 0.0     #: std of the per-frame, per-channel log gain
    drift_period_frames: float = 60.0  #: exposure / white balance change over about this many frames
    vignetting: float = 0.0            #: relative darkening at the image corners
    distortion: tuple[float, float] = (0.0, 0.0)  #: plumb_bob (k1, k2) distorted, then undistorted
    jpeg_quality: int = 0              #: 0 = off, else JPEG round trip at this quality (1-100)

    def __post_init__(self) -> None:
        if min(self.read_noise_std, self.shot_noise, self.motion_blur_shutter, self.exposure_std,
               self.white_balance_std) < 0 or not 0 <= self.vignetting < 1:
            raise ValueError("noise, shutter and drift strengths must be >= 0 and vignetting in [0, 1)")
        if not 0 <= self.jpeg_quality <= 100 or self.motion_blur_samples < 2:
            raise ValueError("jpeg_quality must be in 0-100 and motion_blur_samples >= 2")

    @property
    def enabled(self) -> bool:
        return self != RealismConfig(motion_blur_samples=self.motion_blur_samples,
                                     drift_period_frames=self.drift_period_frames)


def _generator(seed: int, stream: int, frame: int) -> torch.Generator:
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + stream * 7_919 + int(frame) * 104_729) % (2**63 - 1))


def drift(seed: int, stream: int, frames: np.ndarray, period: float, channels: int = 1) -> np.ndarray:
    """A smooth zero-mean unit-variance signal of the frame index [len(frames), channels]: three sinusoids with
    seeded periods around `period` and random phases (the same value for a frame in any subset)."""
    g = torch.Generator().manual_seed((int(seed) * 31 + stream) % (2**63 - 1))
    periods = period * (0.5 + torch.rand(3, channels, generator=g, dtype=torch.float64).numpy())
    phases = 2 * math.pi * torch.rand(3, channels, generator=g, dtype=torch.float64).numpy()
    t = np.asarray(frames, dtype=np.float64)[:, None, None]
    return np.sqrt(2.0 / 3.0) * np.sin(2 * math.pi * t / periods + phases).sum(1)


def sensor_noise(image: Tensor, read_std: float, shot: float, generator: torch.Generator) -> Tensor:
    """[3,H,W] in [0,1] plus read noise and per-channel shot noise (std shot·√intensity), clipped to [0, 1]."""
    noise = torch.randn(image.shape, generator=generator, dtype=image.dtype)
    std = read_std + shot * image.clamp(min=0).sqrt()
    return (image + std * noise).clamp(0, 1)


def vignette(image: Tensor, strength: float) -> Tensor:
    """[...,H,W] × (1 − strength·r²), r = distance from the image centre / half diagonal (1 at the corners)."""
    h, w = image.shape[-2:]
    ys = torch.linspace(-1, 1, h, dtype=image.dtype)[:, None] * (h - 1) / 2
    xs = torch.linspace(-1, 1, w, dtype=image.dtype)[None, :] * (w - 1) / 2
    r2 = (xs ** 2 + ys ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    return image * (1 - strength * r2)


def jpeg_round_trip(image: Tensor, quality: int) -> Tensor:
    """[3,H,W] in [0,1] through an 8-bit JPEG encode/decode at `quality`."""
    rgb = (image.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    decoded = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return torch.from_numpy(decoded).permute(2, 0, 1).to(image.dtype) / 255.0


def distort_undistort(image: Tensor, K: np.ndarray, k1: float, k2: float) -> Tensor:
    """What is left of [3,H,W] after a plumb_bob lens (k1, k2) and OpenCV undistortion with the same K."""
    h, w = image.shape[-2:]
    D = np.array([k1, k2, 0.0, 0.0, 0.0])
    rgb = image.permute(1, 2, 0).numpy().astype(np.float32)
    # The distorted image at pixel p shows the ideal image at undistort(p): sample the ideal one there.
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 1, 2).astype(np.float64)
    ideal = cv2.undistortPoints(grid, K, D, P=K).reshape(h, w, 2).astype(np.float32)
    distorted = cv2.remap(rgb, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    maps = cv2.initUndistortRectifyMap(K, D, None, K, (w, h), cv2.CV_32FC1)
    restored = cv2.remap(distorted, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return torch.from_numpy(restored).permute(2, 0, 1).to(image.dtype)


def motion_blur(image: Tensor, depth: Tensor, K: Tensor, cam_to_world: Tensor, next_cam_to_world: Tensor,
                shutter: float, samples: int = 7) -> Tensor:
    """[3,H,W] averaged along each pixel's motion towards the next frame's pose over `shutter` of the interval.

    A pixel at depth d moves to K·T·(d K⁻¹ p) in the next frame; the shutter, centred on the frame time, sees
    the scene along ±shutter/2 of that flow. Pixels without depth (0) do not move.
    """
    h, w = image.shape[-2:]
    T = torch.linalg.inv(next_cam_to_world.double()) @ cam_to_world.double()
    pix = pixel_grid(h, w).double()
    points = torch.linalg.inv(K.double()) @ pix * depth.double().reshape(1, -1)
    moved = K.double() @ (T[:3, :3] @ points + T[:3, 3:])
    z = moved[2].clamp(min=1e-6)
    flow = torch.where(depth.reshape(1, -1) > 0, moved[:2] / z - pix[:2], torch.zeros_like(pix[:2]))
    offsets = torch.linspace(-0.5, 0.5, samples, dtype=torch.float64) * shutter
    total = torch.zeros_like(image)
    for offset in offsets:
        at = pix[:2] + offset * flow
        grid = torch.stack([at[0] / (w - 1) * 2 - 1, at[1] / (h - 1) * 2 - 1], -1).reshape(1, h, w, 2)
        total += F.grid_sample(image[None], grid.to(image.dtype), mode="bilinear", padding_mode="border",
                               align_corners=True)[0]
    return total / samples


def apply_realism(images: Tensor, depths: Tensor, K: Tensor, cam_to_world: Tensor, next_cam_to_world: Tensor,
                  frame_indices: list[int], seed: int, config: RealismConfig) -> Tensor:
    """The corrupted copy of rendered frames [N,3,H,W] in [0,1] (depths [N,1,H,W], poses [N,4,4] and the poses
    one frame later, for the blur). Ground truth (depth, poses) is never changed."""
    if not config.enabled:
        return images
    frames = np.asarray(frame_indices)
    gain = np.exp(config.exposure_std * drift(seed, 1, frames, config.drift_period_frames)
                  + config.white_balance_std * drift(seed, 2, frames, config.drift_period_frames, 3))
    K_np = K.double().cpu().numpy()
    out = []
    for i, frame in enumerate(frame_indices):
        image = images[i].detach().cpu().float()
        if config.motion_blur_shutter > 0:
            image = motion_blur(image, depths[i, 0].cpu(), K.cpu(), cam_to_world[i].cpu(), next_cam_to_world[i].cpu(),
                                config.motion_blur_shutter, config.motion_blur_samples)
        if any(config.distortion):
            image = distort_undistort(image, K_np, *config.distortion)
        if config.vignetting:
            image = vignette(image, config.vignetting)
        image = (image * torch.from_numpy(gain[i]).float()[:, None, None]).clamp(0, 1)
        if config.read_noise_std or config.shot_noise:
            image = sensor_noise(image, config.read_noise_std, config.shot_noise, _generator(seed, 3, frame))
        if config.jpeg_quality:
            image = jpeg_round_trip(image, config.jpeg_quality)
        out.append(image)
    return torch.stack(out).to(images.device)


def render_realistic(seed: int, num_frames: int, height: int, width: int, fps: float, config: RealismConfig,
                     frame_indices: list[int] | None = None, **options) -> synthetic.SyntheticSequence:
    """synthetic.make_sequence (same arguments in `options`) with `config` applied to its images."""
    sequence = synthetic.make_sequence(seed, num_frames, height, width, fps, frame_indices=frame_indices, **options)
    if not config.enabled:
        return sequence
    frames = list(range(num_frames)) if frame_indices is None else [int(i) for i in frame_indices]
    _, trajectory = synthetic.sequence_poses(seed, num_frames, fps,
                                             options.get("scene_config", synthetic.SceneConfig()),
                                             options.get("trajectory_config", synthetic.TrajectoryConfig()))
    following = trajectory[[min(f + 1, num_frames - 1) for f in frames]]
    sequence.images = apply_realism(sequence.images, sequence.depths, sequence.K, sequence.cam_to_world, following,
                                    frames, seed, config)
    return sequence
