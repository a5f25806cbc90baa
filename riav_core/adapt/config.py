"""Every setting of online adaptation in one frozen dataclass (the node's adapt_* parameters map onto it).

The training recipe (learning rate, which parameters learn, GRU iterations) defaults to riav-finetune's
measured one (FinetuneConfig), so an online run and an offline run of the same recording train alike.
"""
from __future__ import annotations

from dataclasses import dataclass

from riav_core.text import clip_repr
from riav_core.train.finetune import TRAINABLE, FinetuneConfig

#: Default cap on the bytes of image data the buffer holds (training and held-out samples together).
DEFAULT_BUFFER_BYTES = 128 * 2**20


@dataclass(frozen=True)
class AdaptConfig:
    """Online self-supervised adaptation: the replay buffer, the learner, the swap rule, the checkpoint."""

    enabled: bool = False              #: learn at all; False pauses learning and keeps the adopted weights
    buffer_count: int = 48             #: training samples kept (oldest out)
    buffer_bytes: int = DEFAULT_BUFFER_BYTES  #: image bytes kept, training + held-out (oldest training out first)
    holdout_every: int = 5             #: every k-th keyframe prediction is held out for validation, never trained
    holdout_count: int = 8             #: held-out samples kept (oldest out)
    validate_every: int = 25           #: learner steps between validations (and possible swaps)
    steps_per_keyframe: int = 1        #: synchronous mode (step_now, riav-replay --adapt): steps per keyframe
    lr: float = FinetuneConfig.lr
    trainable: str = FinetuneConfig.trainable  #: "no_features" = F-Net frozen, the measured recipe
    iters: int = FinetuneConfig.iters  #: GRU iterations while training and validating
    #: CPU threads of the learner thread (0 = the process's count). torch with the OpenMP backend (the pip
    #: wheels) keeps this count per thread, so inference keeps its own.
    threads: int = 0
    seed: int = 0                      #: sample order and colour augmentation (synchronous mode repeats exactly)
    checkpoint: str = ""               #: where the adopted weights are saved ("" = nowhere)
    resume: bool = True                #: start from `checkpoint` when it exists

    def __post_init__(self) -> None:
        minimum = {"buffer_count": 1, "buffer_bytes": 1, "holdout_count": 1, "validate_every": 1,
                   "steps_per_keyframe": 1, "iters": 1, "threads": 0,
                   "holdout_every": 2}  # every k-th keyframe validates: without any, nothing is ever adopted
        for name, least in minimum.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < least:
                raise ValueError(f"adapt {name} must be an integer >= {least}, got {clip_repr(value)}")
        if isinstance(self.lr, bool) or not (isinstance(self.lr, (int, float)) and 0 < float(self.lr) < float("inf")):
            raise ValueError(f"adapt lr must be a positive number, got {clip_repr(self.lr)}")
        if self.trainable not in TRAINABLE:
            raise ValueError(f"adapt trainable must be one of {TRAINABLE}, got {clip_repr(self.trainable)}")
        if not isinstance(self.checkpoint, str):
            raise ValueError(f"adapt checkpoint must be a path string, got {clip_repr(self.checkpoint)}")
