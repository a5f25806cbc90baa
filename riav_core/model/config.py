"""The one typed place for model configuration.

Every number a trained checkpoint depends on lives here with the value the authors' released models use.
The three released variants differ only in three switches (feature width + attention, pose net, start index),
so a variant is a `ModelConfig` preset rather than a branch deep inside the modules.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from riav_core.text import clip_repr

VARIANTS = ("base", "pose", "full")
#: GRU iterations per depth pass where none is asked for: the model's, the node's gru_iters and the evaluation's
#: default (the paper uses 24; robots usually run fewer).
DEFAULT_ITERS = 12


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of one RIAV-MVS variant, with the constants of the authors' released configurations."""

    variant: str = "full"
    #: Asymmetric self-attention on the reference feature, 128-channel fusion ("asyatt_f1_att"); else 32 channels.
    use_attention: bool = True
    #: Residual pose net and the two-pass depth scheme.
    use_pose_net: bool = True
    #: Start the index field at the soft-argmin of the cost volume (full) instead of index 0 (base, +pose).
    softargmin_init: bool = True
    #: Coarse inverse-depth planes of the cost volume (1/4 resolution).
    num_bins: int = 64
    #: Fine planes read by the depth regression: min(4 * num_bins, 256) in the official code.
    num_fine_bins: int = 256
    #: Depth range the bins were trained for, metres.
    min_depth: float = 0.25
    max_depth: float = 20.0
    #: Matching pyramid: levels pooled along depth, lookup radius in bins.
    corr_levels: int = 4
    corr_radius: int = 4
    #: Half-width of the 9-tap depth-regression window in fine bins.
    prob_radius: int = 4
    #: GRU hidden width at 1/4, 1/8, 1/16.
    hidden_dim: int = 128
    attention_heads: int = 4
    attention_max_pos: int = 160
    #: Resolution the checkpoint was trained at (metadata only; the network is fully convolutional).
    train_height: int = 256
    train_width: int = 256
    #: GRU iterations at test time when the call names none.
    default_iters: int = DEFAULT_ITERS

    @property
    def trained_depth_range(self) -> tuple[float, float]:
        """(min_depth, max_depth) metres: the planes the weights learned on, used wherever a call names none."""
        return float(self.min_depth), float(self.max_depth)

    @property
    def feature_dim(self) -> int:
        """Channels of the fused matching feature: 128 with attention, 32 without."""
        return 128 if self.use_attention else 32

    @property
    def correlation_scale(self) -> float:
        """Dot-product scale of the cost volume: 1/sqrt(C) with attention (transformer scaling), 1/C otherwise."""
        return self.feature_dim ** -0.5 if self.use_attention else 1.0 / self.feature_dim

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "ModelConfig":
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in values.items() if k in known})

    def with_(self, **changes: Any) -> "ModelConfig":
        return replace(self, **changes)


def variant_config(variant: str, **overrides: Any) -> ModelConfig:
    """The released configurations: base = `raft_mvs`, pose = base + pose net, full = `raft_mvs_asyatt_f1_att` + pose."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {clip_repr(variant)}; expected one of {VARIANTS}")
    switches = {
        "base": dict(use_attention=False, use_pose_net=False, softargmin_init=False),
        "pose": dict(use_attention=False, use_pose_net=True, softargmin_init=False),
        "full": dict(use_attention=True, use_pose_net=True, softargmin_init=True),
    }[variant]
    return ModelConfig(variant=variant, **{**switches, **overrides})

