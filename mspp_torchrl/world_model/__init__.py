"""RSSM world model (paper Sec. 3.2), its loss and its environment view."""

from mspp_torchrl.world_model.env import RSSMWorldModelEnv
from mspp_torchrl.world_model.loss import WorldModelLoss, gaussian_kl
from mspp_torchrl.world_model.networks import (
    ContinueHead,
    RewardHead,
    StateDecoder,
    StateEncoder,
)
from mspp_torchrl.world_model.rssm import Posterior, RSSMWorldModel, preprocess_pixels

__all__ = [
    "RSSMWorldModel",
    "RSSMWorldModelEnv",
    "WorldModelLoss",
    "Posterior",
    "ContinueHead",
    "RewardHead",
    "StateDecoder",
    "StateEncoder",
    "gaussian_kl",
    "preprocess_pixels",
]
