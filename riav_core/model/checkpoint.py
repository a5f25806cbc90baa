"""Loading the authors' released checkpoints and the project's own, and saving the project's format.

Official files (`riavmvs_{base,pose,full}_*.pth.tar`): `{'state_dict' | 'model': {'module.<name>': tensor}}`,
floats possibly stored as float16, every key of the official model (including aliased BatchNorm entries and
parameters the forward never uses). The variant is inferred from the keys.

Project files: `{'format': FORMAT, 'config': ModelConfig fields, 'state_dict': {...}, 'metadata': {...}}`;
they record the variant, depth range, bin counts and training resolution, so nothing has to be guessed.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import torch

from riav_core.atomic_file import torch_save_atomically
from riav_core.model.config import ModelConfig, variant_config
from riav_core.model.riavmvs import RIAVMVS
from riav_core.text import clip_repr

FORMAT = "riav_ros.checkpoint/1"
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "riav_default.pt"
log = logging.getLogger(__name__)

# Renames seen in older official checkpoints (commented-out code in the authors' test.py).
_LEGACY_RENAMES = (
    (re.compile(r"^depth\.f1_aggregator\.to_v\.weight$"), "depth.f1_aggregator.value_conv.weight"),
    (re.compile(r"^depth\.f1_aggregator\.gamma$"), "depth.f1_aggregator.scale_factor"),
    (re.compile(r"^depth\.f1_aggregator\.project\.weight$"), "depth.f1_aggregator.projection_layer.weight"),
    # torchvision < 0.13 FPN names (no `.0` inside inner/layer blocks)
    (re.compile(r"^(depth\.feature_shrinker\.fpn\.(?:inner|layer)_blocks\.\d+)\.(weight|bias)$"), r"\1.0.\2"),
)
# Entries a checkpoint may lack without changing any output (recomputed, or never used by the forward).
_OPTIONAL = re.compile(r"(num_batches_tracked$|^depth\.f1_att\.pos_emb\.rel_ind$|^pose_encoder\.encoder\.fc\.|"
                       r"^depth\.feature_fusion\.)")
# Entries some official files carry that belong to no released variant's forward.
_IGNORED = re.compile(r"^depth_tracker\.")


class CheckpointError(ValueError):
    """A checkpoint that does not fit the model; the message names the offending keys."""


def infer_variant(keys: set[str] | list[str]) -> str:
    """full = attention present; pose = pose net without attention; base = neither."""
    keys = set(keys)
    if any(k.startswith("depth.f1_att.") for k in keys):
        return "full"
    if any(k.startswith("pose.") or k.startswith("pose_encoder.") for k in keys):
        return "pose"
    return "base"


def normalize_state_dict(raw: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Strip `module.` prefixes, apply legacy renames, drop ignorable extras, cast floats to float32."""
    out: dict[str, torch.Tensor] = {}
    for key, value in raw.items():
        while key.startswith("module."):
            key = key[len("module."):]
        for pattern, replacement in _LEGACY_RENAMES:
            key = pattern.sub(replacement, key)
        if _IGNORED.search(key):
            log.info("ignoring checkpoint entry %s (not part of any released variant)", key)
            continue
        if torch.is_tensor(value) and value.is_floating_point():
            value = value.float()
        out[key] = value
    return out


def _fill_aliases(state: dict[str, torch.Tensor]) -> None:
    """RAFT-Stereo registers each downsample BN as `norm3` and `downsample.1`; accept a file with either name."""
    for key in list(state):
        for a, b in ((".norm3.", ".downsample.1."), (".downsample.1.", ".norm3.")):
            if key.startswith("depth.cnet.") and a in key:
                state.setdefault(key.replace(a, b), state[key])


def load_state_dict_strict(model: RIAVMVS, state: dict[str, torch.Tensor]) -> None:
    """Strict loading with one error that lists every missing, unexpected and mis-shaped key."""
    _fill_aliases(state)
    expected = model.state_dict()
    missing = [k for k in expected if k not in state and not _OPTIONAL.search(k)]
    unexpected = [k for k in state if k not in expected]
    misshaped = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
                 for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape)]
    if missing or unexpected or misshaped:
        parts = []
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                shown = ", ".join(items[:20]) + (f", … ({len(items)} in all)" if len(items) > 20 else "")
                parts.append(f"{len(items)} {title}: {shown}")
        raise CheckpointError(f"checkpoint does not fit the {model.variant} model: " + "; ".join(parts))
    model.load_state_dict(state, strict=False)


def _read(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {clip_repr(str(path))}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt or truncated file, pickle with foreign objects
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: expected a dict, got {type(ckpt).__name__}")
    return ckpt


def load_model(path: str | Path | None = None, device: str | torch.device = "cpu",
               variant: str | None = None) -> RIAVMVS:
    """Build the model described by a checkpoint and load it, in eval mode on `device`.

    path=None loads the project's packaged default weights. `variant` is checked against (or, for files that do
    not record it, overrides) the variant inferred from the keys.
    """
    if path is None:
        path = DEFAULT_WEIGHTS
        if not path.exists():
            raise FileNotFoundError(f"no default weights packaged at {path}; pass a checkpoint path")
    ckpt = _read(path)
    if ckpt.get("format") == FORMAT:
        config = ModelConfig.from_dict(ckpt["config"])
        state = normalize_state_dict(ckpt["state_dict"])
        if variant is not None and variant != config.variant:
            raise CheckpointError(f"{path} holds a {config.variant} model, not {variant}")
    else:
        raw = ckpt.get("state_dict", ckpt.get("model"))
        if not isinstance(raw, dict):
            raise CheckpointError(f"{path}: no 'state_dict' or 'model' entry (keys: {sorted(ckpt)[:10]})")
        state = normalize_state_dict(raw)
        inferred = infer_variant(state)
        if variant is not None and variant != inferred:
            raise CheckpointError(f"{path} looks like a {inferred} model (from its keys), not {variant}")
        overrides = {}
        if "height" in ckpt and "width" in ckpt:
            overrides = dict(train_height=int(ckpt["height"]), train_width=int(ckpt["width"]))
        config = variant_config(inferred, **overrides)
    model = RIAVMVS(config)
    load_state_dict_strict(model, state)
    return model.to(device).eval()


def build_model(variant: str = "full", device: str | torch.device = "cpu", **overrides: Any) -> RIAVMVS:
    """A freshly initialised model (eval mode), e.g. for tests or as the start of training."""
    return RIAVMVS(variant_config(variant, **overrides)).to(device).eval()


def save_checkpoint(model: RIAVMVS, path: str | Path, half: bool = True,
                    metadata: dict[str, Any] | None = None) -> Path:
    """Write the project format; floats as float16 by default (the released files do the same).

    Written atomically (atomic_file): a reader, or a node loading it, never sees half a checkpoint, and a
    symlink at ``path`` is replaced rather than written through."""
    path = Path(path)
    state = {}
    for key, value in model.state_dict().items():
        value = value.detach().cpu()
        state[key] = value.half() if half and value.is_floating_point() else value.clone()
    torch_save_atomically({"format": FORMAT, "config": model.config.to_dict(), "state_dict": state,
                           "metadata": dict(metadata or {})}, path)
    return path
