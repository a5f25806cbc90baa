"""riav_core: RIAV-MVS multi-view depth in pure PyTorch/NumPy (no ROS imports anywhere in this package).

The public names load on first use (PEP 562), so a light submodule such as ``riav_core.stop_signal`` or
``riav_core.text`` imports without torch: riav-depth-node installs its signal handling before the seconds
that importing torch takes.
"""
from __future__ import annotations

import importlib
from typing import Any

_PUBLIC = {
    "RIAVMVS": "riav_core.model.riavmvs",
    "ModelConfig": "riav_core.model.config",
    "variant_config": "riav_core.model.config",
    "load_model": "riav_core.model.checkpoint",
    "build_model": "riav_core.model.checkpoint",
    "save_checkpoint": "riav_core.model.checkpoint",
    "CheckpointError": "riav_core.model.checkpoint",
}

__all__ = list(_PUBLIC)


def __getattr__(name: str) -> Any:
    if name not in _PUBLIC:
        raise AttributeError(f"module 'riav_core' has no attribute {name!r}")
    value = getattr(importlib.import_module(_PUBLIC[name]), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_PUBLIC])
