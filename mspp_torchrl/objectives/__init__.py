"""Losses of the pruning agents and their stacked networks."""

from mspp_torchrl.objectives.networks import PruningActors, PruningValues, StackedMLP
from mspp_torchrl.objectives.pruning import Imagination, PruningActorsLoss, validate_repeats

__all__ = [
    "Imagination",
    "PruningActors",
    "PruningActorsLoss",
    "PruningValues",
    "StackedMLP",
    "validate_repeats",
]
