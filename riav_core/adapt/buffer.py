"""The replay buffer of online adaptation: the views of recent keyframe predictions, bounded in count and bytes.

Why bounded both ways: a node runs for days, and the bytes of a sample grow with the inference size and the
number of measurement frames, so a count alone does not bound memory. Every `holdout_every`-th prediction goes
to a separate, also bounded, held-out set that is only ever scored, never trained on (its reference image can
still be a measurement frame of a later training sample: the keyframe buffer reuses frames, and dropping every
such sample would discard most of the data). Images are stored as uint8, a quarter of float32.
"""
from __future__ import annotations

import itertools
import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

__all__ = ["AdaptSample", "AdaptationBuffer", "make_sample"]


@dataclass(frozen=True)
class AdaptSample:
    """One keyframe prediction's inputs, reference first: what the self-supervised objective needs."""

    images: np.ndarray        #: [V,H,W,3] uint8 RGB at the inference size
    intrinsics: np.ndarray    #: [V,3,3] float32 pixels, of those images
    cam_to_world: np.ndarray  #: [V,4,4] float32 metres, OpenCV optical axes
    serial: int = -1          #: the buffer's running number of the prediction (identifies it in caches)

    @property
    def nbytes(self) -> int:
        return int(self.images.nbytes + self.intrinsics.nbytes + self.cam_to_world.nbytes)

    def batch(self, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """The model's and the objective's inputs with a batch of one: images [1,V,3,H,W] float in [0,1]."""
        images = torch.from_numpy(self.images).to(device).permute(0, 3, 1, 2).float().div_(255.0)[None]
        return {"images": images.contiguous(), "intrinsics": torch.from_numpy(self.intrinsics).to(device)[None],
                "cam_to_world": torch.from_numpy(self.cam_to_world).to(device)[None]}


def _shape(value: Any) -> str:
    shape = getattr(value, "shape", None)
    return str(tuple(shape)) if shape is not None else type(value).__name__


def make_sample(images: Any, intrinsics: Any, cam_to_world: Any) -> AdaptSample:
    """Check and copy one prediction's views (the caller's arrays may be reused after this returns).

    images: [V,H,W,3] uint8, or float in [0,1]; intrinsics [V,3,3]; cam_to_world [V,4,4]; V >= 2 (the
    objective needs a measurement frame). ValueError names what is wrong, never echoing the data.
    """
    images = np.asarray(images.cpu() if torch.is_tensor(images) else images)
    intrinsics = np.asarray(intrinsics.cpu() if torch.is_tensor(intrinsics) else intrinsics)
    cam_to_world = np.asarray(cam_to_world.cpu() if torch.is_tensor(cam_to_world) else cam_to_world)
    if images.ndim != 4 or images.shape[-1] != 3 or images.shape[0] < 2 or min(images.shape[1:3]) < 1:
        raise ValueError(f"adaptation images must be [V,H,W,3] with V >= 2 views, got shape {_shape(images)}")
    views = images.shape[0]
    if intrinsics.shape != (views, 3, 3) or cam_to_world.shape != (views, 4, 4):
        raise ValueError(f"adaptation sample of {views} views needs intrinsics [{views},3,3] and cam_to_world "
                         f"[{views},4,4], got {_shape(intrinsics)} and {_shape(cam_to_world)}")
    if images.dtype != np.uint8:
        if not np.issubdtype(images.dtype, np.floating) or not np.isfinite(images).all():
            raise ValueError(f"adaptation images must be uint8 or finite floats in [0, 1], got {images.dtype}")
        images = (np.clip(images, 0.0, 1.0) * 255.0).round().astype(np.uint8)
    for name, array in (("intrinsics", intrinsics), ("cam_to_world", cam_to_world)):
        if not np.issubdtype(array.dtype, np.number) or not np.isfinite(array).all():
            raise ValueError(f"adaptation {name} must be finite numbers")
    return AdaptSample(np.array(images, dtype=np.uint8, order="C", copy=True),
                       np.array(intrinsics, dtype=np.float32, order="C", copy=True),
                       np.array(cam_to_world, dtype=np.float32, order="C", copy=True))


class AdaptationBuffer:
    """Thread-safe: the inference worker adds, the learner thread draws and scores.

    Training samples: at most `count`, oldest out. Held-out samples: every `holdout_every`-th added
    prediction (the k-th, 2k-th, ...), at most `holdout_count`, oldest out. Both together: at most `max_bytes`
    of arrays; over it the oldest sample of either kind goes (so the byte cap keeps the held-out share).
    """

    def __init__(self, count: int, max_bytes: int, holdout_every: int, holdout_count: int) -> None:
        if min(count, max_bytes, holdout_count) < 1 or holdout_every < 2:
            raise ValueError("buffer count, bytes and holdout_count must be >= 1 and holdout_every >= 2")
        self.count, self.max_bytes = int(count), int(max_bytes)
        self.holdout_every, self.holdout_count = int(holdout_every), int(holdout_count)
        self._training: deque[AdaptSample] = deque()
        self._holdout: deque[AdaptSample] = deque()
        self._bytes = 0
        self._serials = itertools.count()
        self._lock = threading.Lock()
        self.added = 0        #: predictions ever added
        self.evicted = 0      #: samples dropped to stay within the caps

    @classmethod
    def from_config(cls, config: Any) -> "AdaptationBuffer":
        """From an AdaptConfig (buffer_count, buffer_bytes, holdout_every, holdout_count)."""
        return cls(config.buffer_count, config.buffer_bytes, config.holdout_every, config.holdout_count)

    def add(self, sample: AdaptSample) -> bool:
        """Keep one prediction (a make_sample result); True when it went to the held-out set.

        ValueError for a sample larger than the whole byte cap (it could never be kept)."""
        if sample.nbytes > self.max_bytes:
            raise ValueError(f"an adaptation sample of {sample.nbytes} bytes exceeds the buffer's cap of "
                             f"{self.max_bytes} bytes (lower the inference size or raise adapt_buffer_bytes)")
        with self._lock:
            serial = next(self._serials)
            sample = AdaptSample(sample.images, sample.intrinsics, sample.cam_to_world, serial)
            held_out = (serial + 1) % self.holdout_every == 0
            target, cap = (self._holdout, self.holdout_count) if held_out else (self._training, self.count)
            target.append(sample)
            self._bytes += sample.nbytes
            self.added += 1
            while len(target) > cap:
                self._drop(target)
            while self._bytes > self.max_bytes:  # the oldest of all goes, so the held-out share stays
                oldest_training = self._training[0].serial if self._training else math.inf
                oldest_holdout = self._holdout[0].serial if self._holdout else math.inf
                self._drop(self._training if oldest_training < oldest_holdout else self._holdout)
            return held_out

    def _drop(self, queue: deque[AdaptSample]) -> None:
        self._bytes -= queue.popleft().nbytes
        self.evicted += 1

    def training(self) -> list[AdaptSample]:
        with self._lock:
            return list(self._training)

    def holdout(self) -> list[AdaptSample]:
        with self._lock:
            return list(self._holdout)

    def pick(self, rng: np.random.Generator) -> AdaptSample | None:
        """A training sample drawn uniformly with `rng` (None when there is none)."""
        with self._lock:
            if not self._training:
                return None
            return self._training[int(rng.integers(len(self._training)))]

    def sizes(self) -> dict[str, int]:
        """Training and held-out counts, bytes held, predictions added and samples evicted."""
        with self._lock:
            return {"buffer": len(self._training), "holdout": len(self._holdout), "bytes": self._bytes,
                    "added": self.added, "evicted": self.evicted}
