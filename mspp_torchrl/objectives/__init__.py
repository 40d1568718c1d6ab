"""Losses of the pruning agents and their stacked networks."""

from mspp_torchrl.objectives.networks import PruningActors, PruningValues, StackedMLP
from mspp_torchrl.objectives.pruning import (
    HEALTH_METRICS,
    Imagination,
    PruningActorsLoss,
    squashed_entropy,
    validate_repeats,
)

__all__ = [
    "HEALTH_METRICS",
    "Imagination",
    "PruningActors",
    "PruningActorsLoss",
    "PruningValues",
    "StackedMLP",
    "squashed_entropy",
    "validate_repeats",
]
