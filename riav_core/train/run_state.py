"""Whether an out_dir's last.pt is this run: the comparison riav-train and riav-finetune both resume by.

Why: a run resumed under another configuration (another learning rate, other data, another size) trains on
silently with optimiser state and a schedule that belong to the first one, and its checkpoints then describe
neither. So a resume compares what last.pt recorded with what is asked now and refuses, naming the fields,
when they differ.
"""
from __future__ import annotations

import json
from typing import Any, Mapping

from riav_core.text import clip_repr

#: How identity entries that are not config fields read in an error.
LABELS = {"checkpoint_sha256": "start checkpoint (sha256)",
          "data_sha256": "training data (sha256 of the frames, poses, ground truth and samples)"}
SHOWN_DIFFERENCES = 4


class RunStateError(ValueError):
    """out_dir holds something this run will not resume: a foreign or unsafe last.pt, or another run's state."""


def plain(value: Any) -> Any:
    """JSON-shaped data (tuples become lists): what last.pt stores and what a comparison sees."""
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def _shown(key: str, value: Any) -> str:
    return value[:12] + "…" if key in LABELS and isinstance(value, str) else clip_repr(value, 60)


def identity_differences(recorded: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """'field: value there, value now' for every entry of `current` that `recorded` does not share."""
    out = []
    for key, value in current.items():
        label = LABELS.get(key, key)
        if key not in recorded:
            out.append(f"{label}: not recorded there")
        elif plain(recorded[key]) != plain(value):
            out.append(f"{label}: {_shown(key, recorded[key])} there, {_shown(key, value)} now")
    return out


def summarise(differences: list[str]) -> str:
    """The first SHOWN_DIFFERENCES differences and how many more: an error message of bounded length."""
    more = len(differences) - SHOWN_DIFFERENCES
    return "; ".join(differences[:SHOWN_DIFFERENCES]) + (f"; and {more} more" if more > 0 else "")
