"""Planners: cross-entropy fusion of the pruning agents (paper Sec. 3.4, Algorithm 1).

[`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner] is the CEM loop; its iteration 0 is a
[`Proposal`][mspp_torchrl.planners.proposals.Proposal] from
[`PROPOSALS`][mspp_torchrl.planners.proposals.PROPOSALS].
"""

from mspp_torchrl.planners.common import agents_value_fn, eval_mode, split_candidates
from mspp_torchrl.planners.mspp import MSPPPlanner
from mspp_torchrl.planners.proposals import (
    PROPOSALS,
    AgentDistributionProposal,
    AgentRolloutProposal,
    Candidates,
    GaussianProposal,
    Proposal,
)

__all__ = [
    "PROPOSALS",
    "AgentDistributionProposal",
    "AgentRolloutProposal",
    "Candidates",
    "GaussianProposal",
    "MSPPPlanner",
    "Proposal",
    "agents_value_fn",
    "eval_mode",
    "split_candidates",
]
