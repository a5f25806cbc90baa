"""BatchNorm statistics for a network trained from scratch.

MnasNet keeps TensorFlow's BatchNorm momentum, 0.0003: with ImageNet weights the running statistics are already
right and barely need to move. From a random start they stay near their initial (0, 1) for tens of thousands of
steps — after 1,400 steps the running variance had moved a third of the way — so in eval mode F-Net
normalised with the wrong statistics, its activations came out ~10× too small and the cost volume was flat
(mean peak probability 0.017 in eval mode against 0.22 in train mode on the same held-out frames). Two remedies,
used together: a faster momentum while training (`set_batchnorm_momentum`), and, before a checkpoint is
published, the population statistics measured exactly over many training samples (`recalibrate_batchnorm`).
"""
from __future__ import annotations

from typing import Callable, Iterable

import torch
from torch import nn


def batchnorm_layers(module: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    return [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def set_batchnorm_momentum(module: nn.Module, momentum: float) -> int:
    """Set the running-statistics momentum of every BatchNorm under `module`; returns how many were set.

    Momentum is not part of the state dict, so this changes training only, never a saved checkpoint's numbers.
    """
    layers = batchnorm_layers(module)
    for layer in layers:
        layer.momentum = momentum
    return len(layers)


@torch.no_grad()
def recalibrate_batchnorm(model: nn.Module, batches: Iterable, forward: Callable[[nn.Module, object], object]) -> int:
    """Replace every BatchNorm's running mean/variance by their plain average over `batches`.

    `forward(model, batch)` runs the model the way training does (same views per call, so each layer sees
    the batch statistics it was trained with). Weights are untouched; the model is left in eval mode.
    Returns the number of batches used.
    """
    layers = batchnorm_layers(model)
    saved = [layer.momentum for layer in layers]
    for layer in layers:
        layer.reset_running_stats()
        layer.momentum = None                       # cumulative average instead of an exponential one
    model.train()
    count = 0
    try:
        for batch in batches:
            forward(model, batch)
            count += 1
    finally:
        for layer, momentum in zip(layers, saved):
            layer.momentum = momentum
        model.eval()
    if count == 0:
        raise ValueError("recalibrate_batchnorm needs at least one batch")
    return count
