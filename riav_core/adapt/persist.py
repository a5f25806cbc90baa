"""The adaptation checkpoint on disk: written whole or not at all, and only over a file adaptation wrote.

It is an ordinary project checkpoint (riav_core.load_model reads it; the node can also take it as its
`checkpoint`), float32 so that a resumed learner continues from exactly the adopted weights, with an
``adaptation`` entry in its metadata. That entry is how a later run recognises the file as its own: a path
that holds anything else (a user's model, a foreign file, a symlink to one) is neither resumed from nor
replaced. The write goes through save_checkpoint (atomic_file: temporary file beside it + os.replace), so a
kill -9 at any moment leaves the previous checkpoint loadable and a symlink at the path is replaced, never
written through.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import torch

from riav_core.model.checkpoint import FORMAT, load_model, save_checkpoint
from riav_core.model.config import ModelConfig
from riav_core.model.riavmvs import RIAVMVS
from riav_core.text import clip_repr

__all__ = ["ADAPTATION_KEY", "is_adaptation_checkpoint", "load_adaptation_checkpoint", "save_adaptation_checkpoint"]

#: The metadata entry that marks a checkpoint as written by online adaptation.
ADAPTATION_KEY = "adaptation"


class _Weights:
    """What save_checkpoint reads of a model (its state dict and config), without building one."""

    def __init__(self, state: Mapping[str, torch.Tensor], config: ModelConfig) -> None:
        self._state, self.config = state, config

    def state_dict(self) -> Mapping[str, torch.Tensor]:
        return self._state


def is_adaptation_checkpoint(path: str | os.PathLike) -> bool:
    """Whether `path` holds a project checkpoint that online adaptation wrote (read as tensors and plain data
    only; an unreadable, foreign or missing file is not one)."""
    try:
        ckpt = torch.load(Path(path), map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # missing, truncated, not a torch file, or holding objects other than tensors and data
        return False
    metadata = ckpt.get("metadata") if isinstance(ckpt, dict) else None
    return ckpt.get("format") == FORMAT and isinstance(metadata, dict) and isinstance(metadata.get(ADAPTATION_KEY),
                                                                                       dict)


def save_adaptation_checkpoint(state: Mapping[str, torch.Tensor], config: ModelConfig, path: str | os.PathLike,
                               details: Mapping[str, Any]) -> Path:
    """Write the adopted weights (float32) with `details` (plain data) as the metadata's adaptation entry."""
    return save_checkpoint(_Weights(state, config), path, half=False,  # type: ignore[arg-type]
                           metadata={ADAPTATION_KEY: dict(details)})


def load_adaptation_checkpoint(path: str | os.PathLike, like: RIAVMVS) -> dict[str, torch.Tensor]:
    """The weights of an adaptation checkpoint, checked to fit `like` (same variant, same entries and shapes).

    ValueError when the file is no adaptation checkpoint or holds another model."""
    shown = clip_repr(str(path))
    if not is_adaptation_checkpoint(path):
        raise ValueError(f"{shown} is not an adaptation checkpoint (no '{ADAPTATION_KEY}' entry in its metadata)")
    model = load_model(path)
    if model.variant != like.variant:
        raise ValueError(f"{shown} holds a {model.variant} model; the node runs a {like.variant} model")
    state = model.state_dict()
    expected = like.state_dict()
    misfit = [k for k in expected if k not in state or tuple(state[k].shape) != tuple(expected[k].shape)]
    if misfit or len(state) != len(expected):
        raise ValueError(f"{shown} does not fit the running model ({len(misfit)} entries differ, e.g. "
                         f"{misfit[0] if misfit else 'extra entries'})")
    return state
