"""Planners: cross-entropy fusion of the pruning agents (paper Sec. 3.4, Algorithm 1)."""

from mspp_torchrl.planners.mspp import MODES, MSPPPlanner, split_candidates

__all__ = ["MODES", "MSPPPlanner", "split_candidates"]
