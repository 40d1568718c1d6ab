"""Iteration 0 of the planner's CEM: where the first J candidates come from.

A proposal is called once per planning call, ``proposal(planner, s0, h0)``, and returns the
iteration-0 [`Candidates`][mspp_torchrl.planners.proposals.Candidates]: ``[H, N, J, A]``
action sequences in the squashed action space (clipped to the bounds), optionally the
one-hot agent each candidate came from (for the planner's top-K shares) and optionally the
returns when the proposal scored its candidates while making them. Three are registered in
[`PROPOSALS`][mspp_torchrl.planners.proposals.PROPOSALS]:

* ``"gaussian"``: N(0, I) clipped to the bounds (PlaNet's initial belief; no agents);
* ``"broadcast"``: Algorithm 1 lines 3-9: J/|I| candidates per agent, each agent's action
  distribution at the *current* latent broadcast over the horizon, fresh noise per step;
* ``"rollout"``: each agent's policy rolled out in the world model with its pruning schedule
  (re-deciding every i steps, [`decides`][mspp_torchrl.transforms.decides], Eq. 19), scored on
  the way (a deviation, ``docs/deviations.md``).

A new proposal is one subclass of [`Proposal`][mspp_torchrl.planners.proposals.Proposal] and
one entry in ``PROPOSALS`` (see CONTRIBUTING.md).
"""

from __future__ import annotations

import abc
from typing import ClassVar, NamedTuple

import torch
from torch.nn import functional as F
from torchrl.modules.planners.common import MPCPlannerBase

from mspp_torchrl.precision import autocast
from mspp_torchrl.transforms import decides
from mspp_torchrl.world_model.rollout import PriorStep, _full, repeat_rows, rollout

__all__ = [
    "PROPOSALS",
    "AgentDistributionProposal",
    "AgentRolloutProposal",
    "Candidates",
    "GaussianProposal",
    "Proposal",
]


class Candidates(NamedTuple):
    """Iteration 0's candidates.

    Attributes:
        actions: ``[H, N, J, A]`` action sequences, within the action bounds.
        labels: ``[N, J, n_agents]`` one-hot agent of each candidate, or ``None``.
        returns: ``[N, J]`` scores when the proposal computed them, else ``None`` (the
            planner scores the candidates).
    """

    actions: torch.Tensor
    labels: torch.Tensor | None = None
    returns: torch.Tensor | None = None


class Proposal(abc.ABC):
    """Base class: ``proposal(planner, s0, h0) -> Candidates`` for ``[N, dim]`` latents.

    ``planner`` is the [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner] that calls it (typed
    as its TorchRL base: the planner module imports this one). A proposal reads what it needs
    from the planner: its sizes (``planning_horizon``,
    ``num_candidates``, ``action_dim``), ``clip``, the agents (``actors``, ``agent_params``,
    ``agent_of_candidate``, ``n_agents``) and, to score while rolling out, ``world_model``,
    ``sample_prior``, ``discount``, ``precision`` and ``value_fn``.

    Attributes:
        name: the key in ``PROPOSALS``.
        needs_agents: the planner must be given ``agents`` (their candidates carry labels).
    """

    name: ClassVar[str]
    needs_agents: ClassVar[bool] = False

    @abc.abstractmethod
    def __call__(self, planner: MPCPlannerBase, s0: torch.Tensor, h0: torch.Tensor) -> Candidates:
        """Iteration 0's candidates for ``[N, state_dim]`` / ``[N, belief_dim]`` latents."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    @staticmethod
    def agent_labels(planner: MPCPlannerBase, n: int, dtype: torch.dtype) -> torch.Tensor:
        """``[N, J, n_agents]``: candidate j descends from agent ``agent_of_candidate[j]``."""
        agent = planner.agent_of_candidate
        return F.one_hot(agent, planner.n_agents).to(dtype).expand(n, agent.numel(),
                                                                   planner.n_agents)


class GaussianProposal(Proposal):
    """N(0, I) clipped to the action bounds (PlaNet; no agents).

    Examples:
        >>> from mspp_torchrl.planners import MSPPPlanner
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
        ...                     hidden_dim=8, embedding_dim=8)
        >>> planner = MSPPPlanner(world_model=wm, proposal="gaussian", planning_horizon=3,
        ...                       num_candidates=6, top_k=2)
        >>> first = GaussianProposal()(planner, torch.zeros(2, 2), torch.zeros(2, 4))
        >>> first.actions.shape, first.labels, bool(first.actions.abs().max() <= 1)
        (torch.Size([3, 2, 6, 1]), None, True)
    """

    name = "gaussian"

    def __call__(self, planner, s0, h0):
        eps = torch.randn(planner.planning_horizon, s0.shape[0], planner.num_candidates,
                          planner.action_dim, device=s0.device)
        return Candidates(planner.clip(eps))


class AgentDistributionProposal(Proposal):
    """Algorithm 1 lines 3-9: each agent's action distribution at s_0, over the horizon.

    Candidate j of agent k is ``a_tau = tanh(loc_k + scale_k * eps_tau)`` for every step tau,
    with ``(loc_k, scale_k)`` agent k's pre-tanh Gaussian at the current latent and fresh
    noise ``eps_tau`` at each step.

    Examples:
        >>> from mspp_torchrl.objectives import PruningActors
        >>> from mspp_torchrl.planners import MSPPPlanner
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
        ...                     hidden_dim=8, embedding_dim=8)
        >>> actors = PruningActors((1, 2), state_dim=2, belief_dim=4, action_dim=1, hidden=8)
        >>> planner = MSPPPlanner(world_model=wm, agents=actors, proposal="broadcast",
        ...                       planning_horizon=3, num_candidates=6, top_k=2)
        >>> first = AgentDistributionProposal()(planner, torch.zeros(1, 2), torch.zeros(1, 4))
        >>> first.labels[0].argmax(-1).tolist()  # J = 6 split over the two agents
        [0, 0, 0, 1, 1, 1]
    """

    name = "broadcast"
    needs_agents = True

    def __call__(self, planner, s0, h0):
        n = s0.shape[0]
        eps = torch.randn(planner.planning_horizon, n, planner.num_candidates,
                          planner.action_dim, device=s0.device)
        loc, scale = planner.agent_params(s0, h0)  # pre-tanh, [n_agents, N, A]
        agent = planner.agent_of_candidate
        loc = loc.transpose(0, 1)[:, agent]  # [N, J, A]: candidate j uses agent agent[j]
        scale = scale.transpose(0, 1)[:, agent]
        # Line 6: agent k's distribution at s_0, fresh noise at every step of the horizon.
        actions = planner.clip(torch.tanh(eps.mul_(scale).add_(loc)))
        return Candidates(actions, self.agent_labels(planner, n, s0.dtype))


class AgentRolloutProposal(Proposal):
    """Each agent's policy rolled out in the world model with its pruning schedule (Eq. 19).

    Agent k's candidates sample ``tanh(loc + scale * eps)`` at the latent they reached every
    ``repeats[k]`` steps ([`decides`][mspp_torchrl.transforms.decides]) and repeat it in
    between, which is what ``ActionRepeat(actor_k, repeat=repeats[k])`` does in an env; the
    candidates are scored on the way (with the planner's ``sample_prior``, ``discount`` and
    terminal value). The rollout uses the model's own ``prior_step`` (the
    [`PriorStep`][mspp_torchrl.world_model.rollout.PriorStep]).

    Examples:
        >>> from mspp_torchrl.objectives import PruningActors
        >>> from mspp_torchrl.planners import MSPPPlanner
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
        ...                     hidden_dim=8, embedding_dim=8)
        >>> actors = PruningActors((1, 3), state_dim=2, belief_dim=4, action_dim=1, hidden=8)
        >>> planner = MSPPPlanner(world_model=wm, agents=actors, proposal="rollout",
        ...                       planning_horizon=4, num_candidates=2, top_k=2)
        >>> first = AgentRolloutProposal()(planner, torch.zeros(1, 2), torch.zeros(1, 4))
        >>> a = first.actions[:, 0, 1, 0]  # the repeat-3 agent's candidate: steps 0-2 equal
        >>> bool(a[0] == a[1] == a[2]), first.returns.shape
        (True, torch.Size([1, 2]))
    """

    name = "rollout"
    needs_agents = True

    def __call__(self, planner, s0, h0):
        n, cands, adim = s0.shape[0], planner.num_candidates, planner.action_dim
        rows = n * cands
        agent = planner.agent_of_candidate.repeat(n)  # [rows]: row i * J + j uses agent[j]
        repeats = torch.as_tensor(planner.actors.repeats, device=s0.device)[agent]
        pick = agent.view(1, rows, 1).expand(1, rows, adim)
        actions: list[torch.Tensor] = []

        def act(t: int, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
            with autocast(planner.precision, state.device):
                loc, scale = planner.actors(state, belief)  # every agent, every row
            loc, scale = _full(loc).gather(0, pick)[0], _full(scale).gather(0, pick)[0]
            new = torch.tanh(loc + scale * torch.randn_like(loc))
            # Eq. 19: a new action at the agent's decision steps, the last one in between.
            last = actions[-1] if actions else s0.new_zeros(rows, adim)
            actions.append(planner.clip(torch.where(decides(t, repeats).unsqueeze(-1), new,
                                                    last)))
            return actions[-1]

        step = PriorStep(planner.world_model, precision=planner.precision).step_fn(
            sample=planner.sample_prior)
        total, _, _ = rollout(step, repeat_rows(s0, cands), repeat_rows(h0, cands),
                              planner.planning_horizon, act, discount=planner.discount,
                              value_fn=planner.value_fn)
        returns = total.view(n, cands)
        return Candidates(torch.stack(actions).view(planner.planning_horizon, n, cands, adim),
                          self.agent_labels(planner, n, s0.dtype), returns)


PROPOSALS: dict[str, type[Proposal]] = {
    cls.name: cls for cls in (GaussianProposal, AgentDistributionProposal, AgentRolloutProposal)
}
"""The registered iteration-0 proposals: name -> class (``MSPPPlanner(proposal=name)``, the
config's ``planner_proposals``)."""
