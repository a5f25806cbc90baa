"""Random draws for scenes and trajectories, all from a CPU ``torch.Generator`` in float64.

Why the CPU generator for everything, numpy arrays included: a seed then gives the same scene and trajectory
on any device.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


def uniform(g: torch.Generator, low: float, high: float, *shape: int) -> Tensor:
    """Uniform numbers in [low, high) of ``shape`` (one number when no shape is given)."""
    return low + (high - low) * torch.rand(shape or (1,), generator=g, dtype=torch.float64)


def scalar(g: torch.Generator, low: float, high: float) -> float:
    return float(uniform(g, low, high)[0])


def count(g: torch.Generator, bounds: tuple[int, int]) -> int:
    """An integer in [low, high], both ends included (as the configured counts are)."""
    return int(torch.randint(bounds[0], bounds[1] + 1, (1,), generator=g)[0])


def unit_vector(g: torch.Generator) -> Tensor:
    v = torch.randn(3, generator=g, dtype=torch.float64)
    return v / v.norm().clamp_min(1e-9)


def log_uniform(g: torch.Generator, low: float, high: float) -> float:
    """A number whose logarithm is uniform: as many draws per decade of a range spanning several."""
    return math.exp(scalar(g, math.log(low), math.log(high)))


def rand(g: torch.Generator, *shape: int) -> np.ndarray:
    """Uniform [0, 1) numbers from the torch generator (the single source of randomness) as numpy."""
    return torch.rand(shape, generator=g, dtype=torch.float64).numpy()


def randn(g: torch.Generator, *shape: int) -> np.ndarray:
    return torch.randn(shape, generator=g, dtype=torch.float64).numpy()
