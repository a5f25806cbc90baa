"""The plane-sweep cost volume against a per-pixel, per-plane reference written out in float64 NumPy.

The reference follows the authors' definition directly: project pixel (x, y) at plane depth d into the source
(P = K_src · T · K_ref⁻¹), normalise with their (u − W/2)/(W/2) convention, treat anything outside [−1, 1] as
zero, read the source feature bilinearly at ((u + 1)/2)·(W − 1) (align_corners=True, zero padding), dot it with
the reference feature, scale, and average over the sources.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from riav_core.model import cost_volume
from riav_core.model.cost_volume import plane_sweep_correlation


def bilinear_zero_padded(feature: np.ndarray, x: float, y: float) -> np.ndarray:
    """feature [C,H,W] read at pixel coordinates (x, y); corners outside the image count as zero."""
    _, height, width = feature.shape
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    out = np.zeros(feature.shape[0])
    for xi, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
        for yi, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
            if 0 <= xi < width and 0 <= yi < height:
                out += wx * wy * feature[:, yi, xi]
    return out


def reference_volume(ref, src, T, K, bins, scale):
    """ref [C,H,W], src [V,C,H,W], T [V,4,4] ref→src, K [V+1,3,3], bins [D] -> [D,H,W] (float64)."""
    views, _, height, width = src.shape
    volume = np.zeros((len(bins), height, width))
    for j in range(views):
        for k, depth in enumerate(bins):
            for y in range(height):
                for x in range(width):
                    point = np.linalg.inv(K[0]) @ np.array([x, y, 1.0]) * depth
                    camera = T[j, :3, :3] @ point + T[j, :3, 3]
                    pixel = K[j + 1] @ camera
                    u = (pixel[0] / pixel[2] - width / 2) / (width / 2)
                    v = (pixel[1] / pixel[2] - height / 2) / (height / 2)
                    if abs(u) > 1 or abs(v) > 1:
                        continue
                    read = bilinear_zero_padded(src[j], (u + 1) / 2 * (width - 1), (v + 1) / 2 * (height - 1))
                    volume[k, y, x] += float(read @ ref[:, y, x]) * scale / views
    return volume


def rigid(rotation_deg: tuple[float, float, float], translation: tuple[float, float, float]) -> np.ndarray:
    rx, ry, rz = np.radians(rotation_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
    Ry = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    Rz = np.array([[np.cos(rz), -np.sin(rz), 0], [np.sin(rz), np.cos(rz), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = translation
    return T


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    channels, height, width = 5, 6, 8
    ref = rng.standard_normal((channels, height, width))
    src = rng.standard_normal((2, channels, height, width))
    # A sideways baseline (many reads land between pixels, some outside) and a rotated second view.
    T = np.stack([rigid((0, 0, 0), (0.3, 0.0, 0.0)), rigid((2.0, -3.0, 1.0), (-0.1, 0.05, 0.02))])
    K = np.array([[[6.0, 0, 4.0], [0, 6.0, 3.0], [0, 0, 1]],
                  [[6.5, 0, 3.8], [0, 6.2, 3.1], [0, 0, 1]],
                  [[5.8, 0, 4.1], [0, 5.9, 2.9], [0, 0, 1]]])
    bins = np.array([0.5, 1.0, 2.0, 8.0])
    expected = reference_volume(ref, src, T, K, bins, scale=0.25)
    as_torch = [torch.tensor(a, dtype=torch.float32)[None] for a in (ref, src, T, K)]
    return as_torch, torch.tensor(bins, dtype=torch.float32), expected


@pytest.mark.parametrize("form", ["dot_products", "sampling"])
def test_volume_matches_the_per_pixel_definition(scene, form):
    (ref, src, T, K), bins, expected = scene
    volume = plane_sweep_correlation(ref, src, T, K, bins, 0.25, form=form)[0].double().numpy()
    assert volume.shape == expected.shape == (4, 6, 8)
    assert np.abs(volume - expected).max() < 1e-5
    # The scene exercises every case: reads outside the image (exact zeros), inside, and both views.
    assert (expected == 0).sum() >= 5 and (expected != 0).sum() > 100


@pytest.mark.parametrize("block_floats", [1, 48, 100])
def test_blocks_of_reference_pixels_give_the_same_volume(scene, block_floats):
    (ref, src, T, K), bins, expected = scene
    volume = plane_sweep_correlation(ref, src, T, K, bins, 0.25, form="dot_products",
                                     block_floats=block_floats)[0].double().numpy()
    assert np.abs(volume - expected).max() < 1e-5


@pytest.mark.parametrize("form", ["dot_products", "sampling"])
def test_gradients_reach_both_features(scene, form):
    (ref, src, T, K), bins, _ = scene
    ref, src = ref.clone().requires_grad_(True), src.clone().requires_grad_(True)
    plane_sweep_correlation(ref, src, T, K, bins, 0.25, form=form).sum().backward()
    # d(sum)/d(ref) at a pixel = scale/V · Σ over planes of the bilinear source reads there: checked at one pixel.
    volume_of_ones = plane_sweep_correlation(torch.ones_like(ref), src.detach(), T, K, bins, 0.25, form=form)
    assert ref.grad is not None and src.grad is not None
    per_pixel = ref.grad[0].sum(0)           # Σ_c ∂/∂ref_c = Σ_planes Σ_c read_c · scale / V
    assert torch.allclose(per_pixel, volume_of_ones[0].sum(0), atol=1e-5)
    assert src.grad.abs().sum() > 0


def test_auto_picks_the_dot_products_for_wide_features_on_small_images(monkeypatch):
    """The full variant's 128 channels at 320x256 (80x64 at 1/4) take the dot-product form, the base variant's 32
    channels and anything above 128x96 feature pixels the sampling form."""
    used = []
    monkeypatch.setattr(cost_volume, "_read_dot_products", lambda *a: used.append("dot_products") or _zeros(a[2]))
    monkeypatch.setattr(cost_volume, "_sample_and_dot", lambda *a: used.append("sampling") or _zeros(a[2]))
    bins = torch.tensor([1.0, 2.0])
    T = torch.eye(4).expand(1, 1, 4, 4)
    for channels, (h, w) in [(128, (64, 80)), (32, (64, 80)), (128, (96, 128)), (128, (120, 160)), (64, (8, 8))]:
        K = torch.tensor([[w / 2, 0, w / 2], [0, w / 2, h / 2], [0, 0, 1.0]]).expand(1, 2, 3, 3)
        plane_sweep_correlation(torch.zeros(1, channels, h, w), torch.zeros(1, 1, channels, h, w), T, K, bins, 1.0)
    assert used == ["dot_products", "sampling", "dot_products", "sampling", "dot_products"]
    used.clear()  # an exported graph: onnxruntime's GridSample is slow at any width, so only the size decides
    for channels, (h, w) in [(32, (64, 80)), (128, (120, 160))]:
        K = torch.tensor([[w / 2, 0, w / 2], [0, w / 2, h / 2], [0, 0, 1.0]]).expand(1, 2, 3, 3)
        plane_sweep_correlation(torch.zeros(1, channels, h, w), torch.zeros(1, 1, channels, h, w), T, K, bins, 1.0,
                                form="onnxruntime")
    assert used == ["dot_products", "sampling"]
    with pytest.raises(ValueError, match="form"):
        plane_sweep_correlation(torch.zeros(1, 4, 2, 2), torch.zeros(1, 1, 4, 2, 2), T, K, bins, 1.0, form="fast")


def _zeros(grid: torch.Tensor) -> torch.Tensor:
    return torch.zeros(grid.shape[0], grid.shape[1], grid.shape[2])
