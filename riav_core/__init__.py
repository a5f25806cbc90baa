"""riav_core: RIAV-MVS multi-view depth in pure PyTorch/NumPy (no ROS imports anywhere in this package)."""
from riav_core.model.checkpoint import CheckpointError, build_model, load_model, save_checkpoint
from riav_core.model.config import ModelConfig, variant_config
from riav_core.model.riavmvs import RIAVMVS

__all__ = ["RIAVMVS", "ModelConfig", "variant_config", "load_model", "build_model", "save_checkpoint",
           "CheckpointError"]
