"""Preview images for training logs and evaluations: reference | ground truth | prediction | |error|,
with a colour bar in metres. Written with OpenCV only (no plotting library)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch


def _to_numpy(x: torch.Tensor | np.ndarray) -> np.ndarray:
    return x.detach().float().cpu().numpy() if torch.is_tensor(x) else np.asarray(x, dtype=np.float32)


def colorize(values: np.ndarray, lo: float, hi: float, colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """Map values in [lo, hi] to BGR uint8; NaN / non-positive shown black."""
    scaled = np.clip((values - lo) / max(hi - lo, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), colormap)
    bgr[~np.isfinite(values) | (values <= 0)] = 0
    return bgr


def colour_bar(height: int, lo: float, hi: float, label: str, width: int = 60) -> np.ndarray:
    ramp = np.linspace(hi, lo, height, dtype=np.float32)[:, None].repeat(14, 1)
    bar = np.full((height, width, 3), 255, np.uint8)
    bar[:, 4:18] = colorize(ramp, lo, hi)
    for frac in (0.0, 0.5, 1.0):
        y = int(np.clip(frac * (height - 1), 8, height - 3))
        cv2.putText(bar, f"{hi - frac * (hi - lo):.2g}", (20, y), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1)
    cv2.putText(bar, label, (20, height // 2 + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1)
    return bar


def render_preview(image: torch.Tensor | np.ndarray, gt_depth, pred_depth,
                   colour_range: tuple[float, float] | None = None) -> np.ndarray:
    """The preview as a BGR uint8 array. image [3,H,W] RGB in [0,1]; depths [H,W] metres (0/NaN = invalid);
    the prediction is resized to the gt size. colour_range: the depths (metres) the colour scale may span, e.g.
    the scored range, narrowed to the ground truth's own; None = the ground truth's 2nd-98th percentiles."""
    img = _to_numpy(image)
    gt, pred = _to_numpy(gt_depth), _to_numpy(pred_depth)
    h, w = gt.shape
    if pred.shape != gt.shape:
        pred = cv2.resize(pred, (w, h), interpolation=cv2.INTER_NEAREST)
    rgb = (np.clip(img.transpose(1, 2, 0), 0, 1) * 255).astype(np.uint8)
    rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)[:, :, ::-1]
    valid = np.isfinite(gt) & (gt > 0)
    if colour_range is None:
        lo, hi = (float(np.percentile(gt[valid], 2)), float(np.percentile(gt[valid], 98))) if valid.any() else (0, 1)
    else:
        lo, hi = colour_range
        if valid.any():
            lo, hi = max(lo, float(gt[valid].min())), min(hi, float(gt[valid].max()))
    err = np.where(valid, np.abs(pred - gt), np.nan)
    err_hi = float(np.nanpercentile(err, 98)) if valid.any() else 1.0
    panels = [rgb, colorize(gt, lo, hi), colorize(pred, lo, hi), colour_bar(h, lo, hi, "m"),
              colorize(np.nan_to_num(err, nan=-1), 0, max(err_hi, 1e-3)), colour_bar(h, 0, max(err_hi, 1e-3), "|err| m")]
    return np.concatenate(panels, 1)


def save_preview(path: str | Path, image: torch.Tensor | np.ndarray, gt_depth, pred_depth,
                 colour_range: tuple[float, float] | None = None) -> Path:
    """render_preview written to ``path`` (any format OpenCV writes, by its extension)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), render_preview(image, gt_depth, pred_depth, colour_range))
    return path
