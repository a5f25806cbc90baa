"""Handing adopted weights from the learner to the predicting model, whole and only between predictions.

The learner publishes a complete state dict under a new version number; the inference side calls
``slot.apply_if_newer(model)`` before each prediction, on its own thread. So a prediction always runs on one
set of weights (a swap never happens mid-prediction), and the copy into the model is one locked step (the
model never holds half of one version and half of another).
"""
from __future__ import annotations

import threading
import weakref
from typing import Mapping

import torch
from torch import nn

__all__ = ["WeightsSlot"]


class WeightsSlot:
    """The newest adopted weights and their version; version 0 = the weights the predicting model started with."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state: dict[str, torch.Tensor] | None = None
        self._version = 0
        self._applied: weakref.WeakKeyDictionary[nn.Module, int] = weakref.WeakKeyDictionary()

    @property
    def version(self) -> int:
        return self._version

    def publish(self, state: Mapping[str, torch.Tensor]) -> int:
        """Offer `state` (taken over: the caller must not change its tensors afterwards); returns its version."""
        state = dict(state)
        with self._lock:
            self._state = state
            self._version += 1
            return self._version

    def current(self) -> tuple[int, dict[str, torch.Tensor] | None]:
        """(version, state dict) of the newest published weights; (0, None) before any."""
        with self._lock:
            return self._version, self._state

    def apply_if_newer(self, model: nn.Module) -> bool:
        """Copy the newest weights into `model` if it does not hold them yet; True when it copied.

        Call it on the thread that predicts, between predictions. The tensors are copied into the model's own
        (same device and dtype as before), so nothing the learner does later reaches the model.
        """
        with self._lock:
            if self._state is None or self._applied.get(model, 0) >= self._version:
                return False
            with torch.no_grad():
                model.load_state_dict(self._state)
            self._applied[model] = self._version
            return True

    def applied_version(self, model: nn.Module) -> int:
        """The version `model` holds (0: it was never given one)."""
        with self._lock:
            return self._applied.get(model, 0)
