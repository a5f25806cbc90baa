"""Training on two sources at once: synthetic rooms and real recordings, with SLAM-level noise on given poses.

Why: synthetic rooms give exact depth and any amount of data but no real camera; a real posed video gives real
images, real exposure and real sensor depth, but one room. Mixing them at a fixed share keeps what the
synthetic data taught while the real images teach the rest, and noise on the *given* poses of both teaches
the pose net to correct the errors a SLAM or odometry pose has (the ground truth the loss uses stays exact).
"""
from __future__ import annotations

import math

from torch import Tensor
from torch.utils.data import Dataset

from riav_core.data.synthetic.sequence import perturb_poses

__all__ = ["MixedDataset", "SAMPLE_KEYS", "with_given_pose_noise"]

#: What every training sample holds, whichever source it came from (a batch needs one key set).
SAMPLE_KEYS = ("images", "depth", "intrinsics", "cam_to_world", "cam_to_world_noisy", "frame_indices")


def with_given_pose_noise(sample: dict[str, Tensor], rotation_deg: float, translation_m: float,
                          seed: int) -> dict[str, Tensor]:
    """The sample with ``cam_to_world_noisy``: its poses with independent per-view errors (std `rotation_deg`
    about a random axis, `translation_m` per axis; riav_core.data.synthetic.perturb_poses), seeded by `seed`.
    Without noise the given poses are the true ones."""
    if rotation_deg > 0 or translation_m > 0:
        given = perturb_poses(sample["cam_to_world"], rotation_deg, translation_m, seed)
    else:
        given = sample.get("cam_to_world_noisy", sample["cam_to_world"])
    return {key: given if key == "cam_to_world_noisy" else sample[key] for key in SAMPLE_KEYS}


class MixedDataset(Dataset):
    """`primary` followed by samples of `secondary`, so that `share` of all samples are secondary's.

    A shuffling loader then draws the sources in that proportion. Secondary's samples repeat in order when it
    has fewer than its share asks for. Its given poses get `pose_noise` (degrees, metres) with a seed per
    index, so a sample is the same every time it is drawn; primary's samples keep their own given poses.
    """

    def __init__(self, primary: Dataset, secondary: Dataset, share: float,
                 pose_noise: tuple[float, float] = (0.0, 0.0), seed: int = 0) -> None:
        if not 0.0 < share < 1.0:
            raise ValueError(f"the share of the second source must be in (0, 1), got {share}")
        if len(secondary) == 0:
            raise ValueError("the second source holds no samples")
        self.primary, self.secondary, self.share = primary, secondary, float(share)
        self.pose_noise, self.seed = pose_noise, int(seed)
        self.primary_count = len(primary)
        self.secondary_count = max(1, math.floor(self.primary_count * share / (1.0 - share) + 0.5))

    def __len__(self) -> int:
        return self.primary_count + self.secondary_count

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(index)
        if index < self.primary_count:
            return with_given_pose_noise(self.primary[index], 0.0, 0.0, 0)
        position = index - self.primary_count
        sample = self.secondary[position % len(self.secondary)]
        rotation_deg, translation_m = self.pose_noise
        return with_given_pose_noise(sample, rotation_deg, translation_m, self.seed * 1_000_003 + position)

    def describe(self) -> str:
        """One line for the training log."""
        return (f"{self.primary_count} samples of the first source + {self.secondary_count} of the second "
                f"({len(self.secondary)} distinct, share {self.share:g})")
