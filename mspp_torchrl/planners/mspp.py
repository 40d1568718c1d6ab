"""Cross-entropy fusion of the pruning agents (paper Sec. 3.4, Algorithm 1) as a TorchRL planner.

[`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner] is a `MPCPlannerBase`: given the latent
``state`` s_t and ``belief`` h_t of the current step it runs the cross-entropy method over
action sequences in the learned world model and writes the first action of the refined plan.
Iteration 0's candidates come from a [`Proposal`][mspp_torchrl.planners.proposals.Proposal]
(the pruning agents for MSPP, N(0, I) for PlaNet); the rollouts are the world model's
([`mspp_torchrl.world_model.rollout`][mspp_torchrl.world_model.rollout]). Acting with one
agent's actor alone (Dreamer) is a policy, not a planner:
[`ActorPolicy`][mspp_torchrl.policy.ActorPolicy].

The search runs in the *squashed* action space [-1, 1] the world model was trained on: agent
candidates are ``tanh(loc + scale * eps)`` and every Gaussian sample is clipped to the action
bounds, so no candidate outside the training range enters the world model.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules.planners.common import MPCPlannerBase

from mspp_torchrl.arguments import argument_error as _fail
from mspp_torchrl.arguments import check_int, check_number, with_defaults
from mspp_torchrl.planners.common import ValueFn, eval_mode, resolve_actors, split_candidates
from mspp_torchrl.planners.proposals import PROPOSALS, Proposal
from mspp_torchrl.precision import check_precision
from mspp_torchrl.world_model.rollout import FusedRSSM, PriorStep, repeat_rows, rollout

__all__ = ["MSPPPlanner"]


class MSPPPlanner(MPCPlannerBase):
    """Cross-entropy method via pruning agents (paper Sec. 3.4, Algorithm 1).

    From the current latent (s_0, h_0) = (s_t, h_t) (Alg. 1 line 1), for U iterations:

    * iteration 0 (lines 3-9): the ``proposal``'s J candidates. ``"broadcast"`` (Algorithm 1)
      splits them as evenly as possible across the agents; a candidate of agent k is
      ``a_tau = tanh(loc_k + scale_k * eps_tau)`` for every step tau, ``(loc_k, scale_k)``
      agent k's pre-tanh Gaussian at the *current* latent and ``eps_tau`` fresh noise per
      step. ``"rollout"``: agent k's candidates follow its policy through the world model,
      sampling a new action every ``repeats[k]`` steps and repeating it in between (Eq. 19).
      ``"gaussian"``: N(0, I) clipped to the bounds (PlaNet's initial belief). See
      [`mspp_torchrl.planners.proposals`][mspp_torchrl.planners.proposals];
    * iterations u >= 1 (lines 11-13): N(mu, sigma^2) clipped to the bounds;
    * every candidate is rolled through the prior and scored by
      ``R = sum_{tau=1..H} discount^(tau-1) r(s_tau, h_tau)`` with the reward head's *mean*
      (lines 7, 13; ``discount=1`` is the paper's plain sum), plus
      ``discount^H value_fn(s_H, h_H)`` when a ``value_fn`` is given; for a world model with a
      continuation head (not in the paper) each reward and the terminal value are weighed by
      the probability that the imagined episode has not ended before them
      ([`rollout`][mspp_torchrl.world_model.rollout.rollout]);
    * the top K (line 16) refit the diagonal Gaussian: mu their mean (line 17), sigma their
      standard deviation with the 1/(K-1) normalisation (lines 18-19), clamped to
      ``[min_std, max_std]``; with ``smoothing`` alpha < 1 (Eq. 29) the refit is blended with
      the previous sampling distribution, ``mu <- alpha mu_elite + (1 - alpha) mu_prev`` and
      likewise sigma, where the "previous" distribution of iteration 0 is summarised by the
      mean and std of its J candidates (the agents' mixture for the agent proposals).

    The output is the first mean mu_0 (line 21). While exploring
    (``exploration_type() is ExplorationType.RANDOM``, the collectors' default) it is
    ``mu_0 + exploration_noise * N(0, I)`` (Algorithm 2 line 21), clipped to the bounds.

    Transitions: with ``sample_prior=True`` (default) each candidate samples
    s_{tau+1} ~ p(s | h_{tau+1}) as Algorithm 1 lines 6 and 12 (and PlaNet) do; with
    ``False`` it follows the prior mean. The reward head is never sampled.

    Diagnostics, written under ``metrics_key`` and kept in `last_metrics`:

    * ``return`` ``[*batch, 1]``: predicted return of the chosen plan mu_{0:H}, rolled
      through the prior *mean* (one extra deterministic rollout per call);
    * ``elite_return`` ``[*batch, 1]``: mean score of the final top K;
    * ``iter0_top_k_share`` ``[*batch, n_agents]`` (agent proposals): fraction of iteration
      0's top K drawn from each agent;
    * ``top_k_share`` ``[*batch, n_agents]`` (agent proposals): ancestry share of the final
      top K. An iteration-0 candidate descends from its agent (one-hot label); a candidate
      sampled from the Gaussian refit to an elite inherits that elite's mean label; with
      ``keep_elites=True`` the previous top K stay in the pool with their labels. Without
      elitism the refit Gaussian is the only parent, so ``top_k_share`` equals
      ``iter0_top_k_share`` by construction; with elitism it tracks how much of the final
      top K each agent's candidates (or their descendants) hold.

    Args:
        env: the latent environment (a batch-unlocked
            [`RSSMWorldModelEnv`][mspp_torchrl.world_model.RSSMWorldModelEnv]): gives the action
            spec and, unless ``world_model`` is given, the world model. Built from ``world_model``
            when omitted.
        world_model: the model whose ``prior_step(state, belief, action, noise)`` and
            ``reward(state, belief)`` are rolled out (default ``env.world_model``).
        agents: a [`PruningActors`][mspp_torchrl.objectives.PruningActors], an object whose
            ``.actors`` is one (e.g. ``PruningActorsLoss``), or ``None`` (``"gaussian"``).
        proposal: iteration 0: a name of
            [`PROPOSALS`][mspp_torchrl.planners.proposals.PROPOSALS] (``"broadcast"``,
            ``"rollout"``, ``"gaussian"``) or a
            [`Proposal`][mspp_torchrl.planners.proposals.Proposal] instance.
        planning_horizon: H, steps per candidate (8).
        optim_steps: U, CEM iterations (10).
        num_candidates: J, candidates per iteration (1200).
        top_k: K, elites refit per iteration (100).
        min_std: lower bound of the refit std (0: none, as in Algorithm 1).
        max_std: upper bound of the refit std (``None``: none).
        exploration_noise: std of the Gaussian noise added to the output while exploring.
        sample_prior: sample the prior transitions (``True``) or follow their means.
        keep_elites: keep the previous top K in the candidate pool (a CEM variant; off in
            Algorithm 1).
        smoothing: alpha of Eq. 29 in (0, 1]: weight of the elite refit against the previous
            sampling distribution (1: a plain refit, Algorithm 1).
        value_fn: optional ``value_fn(state, belief) -> [..., 1]`` added at the horizon,
            e.g. [`agents_value_fn`][mspp_torchrl.planners.agents_value_fn].
        discount: per-step discount of the score (1: Algorithm 1's plain sum).
        state_key: input key of s_t.
        belief_key: input key of h_t.
        action_key: output key of the action.
        metrics_key: key under which the diagnostics are written (``None``: not written).
        fused: score with [`FusedRSSM`][mspp_torchrl.world_model.rollout.FusedRSSM], a fused
            equivalent of ``RSSMWorldModel.prior_step``/``reward`` (same weights, same maths,
            fewer tensor ops). ``None`` (default) uses it when the world model is a plain
            [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel]; ``False`` always
            calls ``prior_step``/``reward``.
        precision: ``"fp32"`` or ``"bf16"``: with ``"bf16"`` the candidates' rollouts run
            their matrix products in bfloat16; the latents between steps, the scores, the
            top-k, the elite mean and std and the returned action stay float32 (see
            [`mspp_torchrl.precision`][mspp_torchrl.precision]).
        compile: run the fused rollout's step through ``torch.compile`` (compiled on the
            first call of each candidate count; the same draws as the eager step).

    Raises:
        ValueError: for an unknown proposal, bad sizes (K > J, K < 2, U < 1, H < 1, J < number
            of agents), missing agents for an agent proposal, or an action spec that is not a
            continuous ``Bounded`` vector; the message starts with ``<argument>=<value>``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from mspp_torchrl.objectives.networks import PruningActors
        >>> from mspp_torchrl.world_model import RSSMWorldModel, RSSMWorldModelEnv
        >>> _ = torch.manual_seed(0)
        >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=2, state_dim=4, belief_dim=8,
        ...                     hidden_dim=16, embedding_dim=16)
        >>> actors = PruningActors((1, 2, 3, 4), state_dim=4, belief_dim=8, action_dim=2,
        ...                        hidden=16)
        >>> planner = MSPPPlanner(RSSMWorldModelEnv(wm), agents=actors, planning_horizon=4,
        ...                       optim_steps=3, num_candidates=40, top_k=8)
        >>> td = TensorDict({"state": torch.zeros(3, 4), "belief": torch.zeros(3, 8)}, [3])
        >>> td = planner(td)
        >>> td["action"].shape, bool(td["action"].abs().max() <= 1)
        (torch.Size([3, 2]), True)
        >>> td["planner", "top_k_share"].shape, td["planner", "top_k_share"].sum(-1)
        (torch.Size([3, 4]), tensor([1., 1., 1.]))
    """

    def __init__(
        self,
        env: EnvBase | None = None,
        *,
        world_model: nn.Module | None = None,
        agents: nn.Module | Any | None = None,
        proposal: str | Proposal = "broadcast",
        planning_horizon: int = 8,
        optim_steps: int = 10,
        num_candidates: int = 1200,
        top_k: int = 100,
        min_std: float = 0.0,
        max_std: float | None = None,
        exploration_noise: float = 0.3,
        sample_prior: bool = True,
        keep_elites: bool = False,
        smoothing: float = 1.0,
        value_fn: ValueFn | None = None,
        discount: float = 1.0,
        state_key: NestedKey = "state",
        belief_key: NestedKey = "belief",
        action_key: NestedKey = "action",
        metrics_key: NestedKey | None = "planner",
        fused: bool | None = None,
        precision: str = "fp32",
        compile: bool = False,
    ):
        self.check_arguments(
            proposal=proposal, planning_horizon=planning_horizon, optim_steps=optim_steps,
            num_candidates=num_candidates, top_k=top_k, min_std=min_std, max_std=max_std,
            exploration_noise=exploration_noise, discount=discount, smoothing=smoothing,
        )
        proposal = PROPOSALS[proposal]() if isinstance(proposal, str) else proposal
        if value_fn is not None and not callable(value_fn):
            raise _fail("value_fn", value_fn, "must be None or callable")
        if not isinstance(compile, bool):
            raise _fail("compile", compile, "must be True or False")
        if env is None:
            if world_model is None:
                raise ValueError("env=None: give env (or world_model to build one)")
            from mspp_torchrl.world_model.env import RSSMWorldModelEnv

            env = RSSMWorldModelEnv(world_model)
        spec = env.action_spec
        if not isinstance(spec, Bounded) or spec.domain != "continuous" or spec.ndim != 1:
            raise ValueError(
                "env.action_spec must be a continuous Bounded vector spec of shape (A,), got "
                f"{type(spec).__name__} {getattr(spec, 'domain', '?')} {tuple(spec.shape)}"
            )
        actors = resolve_actors(agents) if proposal.needs_agents else None
        if proposal.needs_agents and actors is None:
            raise _fail("agents", agents, f"proposal {proposal.name!r} draws from the agents")
        n_agents = int(actors.n) if actors is not None else 0
        if num_candidates < n_agents:
            raise _fail("num_candidates", num_candidates,
                        f"must be >= the number of agents ({n_agents})")
        world_model = world_model if world_model is not None else getattr(env, "world_model", None)
        if not (callable(getattr(world_model, "prior_step", None)) and callable(
            getattr(world_model, "reward", None)
        )):
            raise ValueError(
                "world_model must have prior_step(state, belief, action, noise) and "
                f"reward(state, belief) (default: env.world_model), got {world_model!r}"
            )
        super().__init__(env=env, action_key=action_key)
        self.world_model = world_model
        self.actors = actors
        self.proposal = proposal
        self.n_agents = n_agents
        self.planning_horizon = planning_horizon
        self.optim_steps = optim_steps
        self.num_candidates = num_candidates
        self.top_k = top_k
        self.min_std = float(min_std)
        self.max_std = None if max_std is None else float(max_std)
        self.exploration_noise = float(exploration_noise)
        self.sample_prior = bool(sample_prior)
        self.keep_elites = bool(keep_elites)
        self.smoothing = float(smoothing)
        self.value_fn = value_fn
        self.discount = float(discount)
        self.precision = check_precision(precision)
        self.compile_steps = compile
        self.state_key = unravel_key(state_key)
        self.belief_key = unravel_key(belief_key)
        self.action_key = unravel_key(action_key)
        self.metrics_key = None if metrics_key is None else unravel_key(metrics_key)
        self.action_dim = int(spec.shape[-1])
        self.register_buffer("low", spec.space.low.detach().clone().float(), persistent=False)
        self.register_buffer("high", spec.space.high.detach().clone().float(), persistent=False)
        if n_agents:
            counts = torch.tensor(split_candidates(num_candidates, n_agents))
            agent_of = torch.repeat_interleave(torch.arange(n_agents), counts)
            self.register_buffer("agent_of_candidate", agent_of, persistent=False)
        self.fused = None if fused is False else FusedRSSM.from_world_model(
            world_model, precision=self.precision, compile=compile)
        if fused and self.fused is None:
            raise _fail("fused", fused, "needs a plain RSSMWorldModel, got "
                        f"{type(world_model).__name__}; use fused=None or False")
        self.last_metrics: dict[str, torch.Tensor] = {}
        self.in_keys = [self.state_key, self.belief_key]
        self.out_keys = [self.action_key] + self.metric_keys
        self.register_spec(safe=False, spec=Composite({self.action_key: spec.clone()}))

    @classmethod
    def check_arguments(cls, **kwargs: Any) -> None:
        """Checks the planner's settings without building one (the constructor calls it).

        Takes any of the constructor's keyword arguments; the others take its defaults.

        Raises:
            ValueError: ``"<argument>=<value>: <why>"`` for the first bad one.

        Examples:
            >>> MSPPPlanner.check_arguments(num_candidates=32, top_k=64)
            Traceback (most recent call last):
            ...
            ValueError: top_k=64: must be <= num_candidates (32)
        """
        a = with_defaults(cls.__init__, kwargs)
        proposal, top_k, num_candidates = a["proposal"], a["top_k"], a["num_candidates"]
        min_std = a["min_std"]
        if not isinstance(proposal, Proposal) and proposal not in PROPOSALS:
            raise _fail("proposal", proposal, f"choose one of {', '.join(PROPOSALS)}")
        check_int("planning_horizon", a["planning_horizon"], 1)
        check_int("optim_steps", a["optim_steps"], 1)
        check_int("num_candidates", num_candidates, 1)
        check_int("top_k", top_k, 2)
        if top_k > num_candidates:
            raise _fail("top_k", top_k, f"must be <= num_candidates ({num_candidates})")
        check_number("min_std", min_std, at_least=0)
        check_number("max_std", a["max_std"], above=("min_std", min_std), optional=True)
        check_number("exploration_noise", a["exploration_noise"], at_least=0)
        check_number("discount", a["discount"], above=0, at_most=1)  # Algorithm 1: 1
        check_number("smoothing", a["smoothing"], above=0, at_most=1)  # Eq. 29's alpha

    @property
    def metric_keys(self) -> list[NestedKey]:
        """The diagnostics keys this planner writes (see the class docstring)."""
        if self.metrics_key is None:
            return []
        names = ["return", "elite_return"]
        if self.proposal.needs_agents:
            names += ["top_k_share", "iter0_top_k_share"]
        return [unravel_key((self.metrics_key, name)) for name in names]

    # ----------------------------------------------------------------------------------------
    # TorchRL module API
    def _latents(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(state, belief)`` of ``td``, or a one-line ``KeyError`` naming the missing key (a
        real env's tensordict holds observations, not latents)."""
        state, belief = td.get(self.state_key, None), td.get(self.belief_key, None)
        for key, value in ((self.state_key, state), (self.belief_key, belief)):
            if value is None:
                keys = sorted(str(k) for k in td.keys())
                raise KeyError(
                    f"MSPPPlanner: {key!r} is missing from the tensordict (keys: {keys}): it "
                    "plans from the latents state/belief; on a real env wrap it with "
                    "make_real_world_policy(world_model, planner), which filters them from the "
                    "observations"
                )
        return state, belief

    def planning(self, td: TensorDictBase) -> torch.Tensor:
        """The action for the latents in ``td`` (MPCPlannerBase's abstract method)."""
        action, _ = self.plan(*self._latents(td))
        return action

    def forward(
        self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs
    ) -> TensorDictBase:
        """Writes the action (and the diagnostics) for the latents in ``tensordict``.

        Raises:
            KeyError: ``state`` or ``belief`` is missing (e.g. a real env's tensordict: wrap
                the planner with ``make_real_world_policy(world_model, planner)``).
        """
        action, metrics = self.plan(*self._latents(tensordict))
        out = tensordict if tensordict_out is None else tensordict_out
        out.set(self.action_key, action)
        if self.metrics_key is not None:
            for name, value in metrics.items():
                out.set(unravel_key((self.metrics_key, name)), value)
        return out

    # ----------------------------------------------------------------------------------------
    # The pieces the proposals and the CEM loop use
    def clip(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` clipped to the action bounds."""
        return torch.maximum(torch.minimum(x, self.high), self.low)

    def agent_params(self, s0: torch.Tensor, h0: torch.Tensor):
        """Every agent's pre-tanh ``(loc, scale)`` at ``[N, dim]`` latents: ``[n_agents, N, A]``."""
        loc, scale = self.actors(s0, h0)
        expected = (self.n_agents, s0.shape[0], self.action_dim)
        if tuple(loc.shape) != expected or tuple(scale.shape) != expected:
            raise ValueError(
                f"agents must return (loc, scale) of shape {expected}, got "
                f"{tuple(loc.shape)} and {tuple(scale.shape)}"
            )
        return loc, scale

    def score(self, s0: torch.Tensor, h0: torch.Tensor, actions: torch.Tensor,
              sample: bool) -> torch.Tensor:
        """Scores ``[H, N, C, A]`` action sequences from ``[N, dim]`` latents: ``[N, C]``."""
        horizon, n, cands, adim = actions.shape
        model = self.fused if self.fused is not None else PriorStep(
            self.world_model, precision=self.precision)
        total, _, _ = rollout(
            model.step_fn(sample=sample), repeat_rows(s0, cands), repeat_rows(h0, cands),
            horizon, actions.reshape(horizon, n * cands, adim), discount=self.discount,
            value_fn=self.value_fn)
        return total.view(n, cands)

    # ----------------------------------------------------------------------------------------
    # Algorithm 1
    def plan(
        self, state: torch.Tensor, belief: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Plans from latents of any batch shape; one CEM problem per batch entry.

        Args:
            state: s_t, ``[*batch, state_dim]``.
            belief: h_t, ``[*batch, belief_dim]``.

        Returns:
            The action ``[*batch, action_dim]`` and the diagnostics (see the class docstring).

        Examples:
            >>> from mspp_torchrl.world_model import RSSMWorldModel
            >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
            ...                     hidden_dim=8, embedding_dim=8)
            >>> planner = MSPPPlanner(world_model=wm, proposal="gaussian", planning_horizon=3,
            ...                       optim_steps=2, num_candidates=16, top_k=4)
            >>> action, metrics = planner.plan(torch.zeros(2, 5, 2), torch.zeros(2, 5, 4))
            >>> action.shape, metrics["return"].shape
            (torch.Size([2, 5, 1]), torch.Size([2, 5, 1]))
        """
        batch = state.shape[:-1]
        # Line 1: s_0 <- s_t (one CEM problem per row).
        s0 = state.reshape(-1, state.shape[-1])
        h0 = belief.reshape(-1, belief.shape[-1])
        exploring = exploration_type() is ExplorationType.RANDOM
        with torch.no_grad(), eval_mode(self.world_model, self.actors):
            action, metrics = self._cem(s0, h0, exploring)
        self.last_metrics = {k: v.reshape(*batch, -1) for k, v in metrics.items()}
        return action.reshape(*batch, -1), self.last_metrics

    def _cem(self, s0: torch.Tensor, h0: torch.Tensor, exploring: bool):
        n, k, horizon = s0.shape[0], self.top_k, self.planning_horizon
        cands, adim = self.num_candidates, self.action_dim
        # Lines 3-9 (u = 0): the proposal's J candidates (the agents' for MSPP).
        first = self.proposal(self, s0, h0)
        actions, labels = first.actions, first.labels
        share = share0 = None
        mean = std = elite = elite_returns = elite_labels = None
        for u in range(self.optim_steps):  # line 2
            if u > 0:
                # Line 11: a ~ N(mu, sigma^2), clipped to the action bounds; a candidate
                # inherits the agent shares of the elites its Gaussian was fit to.
                eps = torch.randn(horizon, n, cands, adim, device=s0.device)
                actions = self.clip(eps.mul_(std).add_(mean))
                if share is not None:
                    labels = share.unsqueeze(1).expand(n, cands, self.n_agents)
            # Lines 6-7 / 12-13: roll every candidate through the prior, R = sum of rewards
            # (a proposal that rolled its candidates out scored them on the way).
            if u == 0 and first.returns is not None:
                returns = first.returns
            else:
                returns = self.score(s0, h0, actions, self.sample_prior)
            if self.keep_elites and elite is not None:
                actions = torch.cat([elite, actions], dim=2)
                returns = torch.cat([elite_returns, returns], dim=1)
                if labels is not None:
                    labels = torch.cat([elite_labels, labels], dim=1)
            # Line 16: the top K.
            elite_returns, idx = returns.topk(k, dim=1)
            elite = actions.gather(2, idx.view(1, n, k, 1).expand(horizon, n, k, adim))
            if self.smoothing < 1:
                if mean is None:  # iteration 0: the moments of its J candidates
                    mean = actions.mean(dim=2, keepdim=True)
                    std = actions.std(dim=2, keepdim=True)
                prev_mean, prev_std = mean, std
            # Lines 17-19: refit mu and sigma (1 / (K - 1) normalisation) to the top K.
            mean = elite.mean(dim=2, keepdim=True)
            std = elite.std(dim=2, keepdim=True)
            if self.smoothing < 1:  # Eq. 29: blend the refit with the previous distribution
                mean = torch.lerp(prev_mean, mean, self.smoothing)
                std = torch.lerp(prev_std, std, self.smoothing)
            if self.min_std > 0 or self.max_std is not None:
                std = std.clamp(min=self.min_std, max=self.max_std)
            if labels is not None:
                elite_labels = labels.gather(1, idx.unsqueeze(-1).expand(n, k, self.n_agents))
                share = elite_labels.mean(dim=1)
                share0 = share if share0 is None else share0
        # Line 21: a_t = mu_t, the first step of the refined plan mu_{0:H}.
        plan = mean  # [H, N, 1, A]
        action = plan[0, :, 0]
        metrics = {
            "return": self.score(s0, h0, plan, sample=False),
            "elite_return": elite_returns.mean(dim=1, keepdim=True),
        }
        if share is not None:
            metrics["top_k_share"] = share
            metrics["iter0_top_k_share"] = share0
        # Algorithm 2 line 21: exploration noise while collecting.
        if exploring and self.exploration_noise > 0:
            action = self.clip(action + self.exploration_noise * torch.randn_like(action))
        return action, metrics
