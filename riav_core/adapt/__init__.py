"""Online self-supervised adaptation: the model keeps learning from the keyframes it predicts, safely.

`AdaptConfig` holds every setting; `OnlineLearner` owns the bounded replay buffer (`AdaptationBuffer`), a
training copy of the weights and the `WeightsSlot` the predictor reads between predictions; see learner.py
for how it trains, validates, adopts, yields to inference and saves. No ROS here: the node and riav-replay
drive it.
"""
from riav_core.adapt.buffer import AdaptationBuffer, AdaptSample, make_sample
from riav_core.adapt.config import AdaptConfig
from riav_core.adapt.learner import OnlineLearner, adopts, photometric_scorer
from riav_core.adapt.persist import is_adaptation_checkpoint, load_adaptation_checkpoint, save_adaptation_checkpoint
from riav_core.adapt.slot import WeightsSlot

__all__ = ["AdaptConfig", "AdaptSample", "AdaptationBuffer", "OnlineLearner", "WeightsSlot", "adopts",
           "is_adaptation_checkpoint", "load_adaptation_checkpoint", "make_sample", "photometric_scorer",
           "save_adaptation_checkpoint"]
