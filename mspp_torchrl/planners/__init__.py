"""Planners: cross-entropy fusion of the pruning agents (paper Sec. 3.4, Algorithm 1)."""

from mspp_torchrl.planners.mspp import MODES, MSPPPlanner, agents_value_fn, split_candidates

__all__ = ["MODES", "MSPPPlanner", "agents_value_fn", "split_candidates"]
