"""Cross-entropy fusion of the pruning agents (paper Sec. 3.4, Algorithm 1) as a TorchRL planner.

[`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner] is a `MPCPlannerBase`: given the latent
``state`` s_t and ``belief`` h_t of the current step it runs the cross-entropy method over
action sequences in the learned world model and writes the first action of the refined plan.
Iteration 0 draws its candidates from the pruning agents (``mode="mspp"``) or from N(0, I)
(``mode="planet"``); ``mode="dreamer"`` skips the search and acts with agent i = 1 alone.

The search runs in the *squashed* action space [-1, 1] the world model was trained on: agent
candidates are ``tanh(loc + scale * eps)`` and every Gaussian sample is clipped to the action
bounds, so no candidate outside the training range enters the world model.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from contextlib import contextmanager
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded, Composite
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules.planners.common import MPCPlannerBase

from mspp_torchrl.precision import autocast, check_precision, compute_dtype, maybe_compile

__all__ = [
    "MODES",
    "PROPOSALS",
    "FusedRSSM",
    "MSPPPlanner",
    "agents_value_fn",
    "eval_mode",
    "split_candidates",
]

#: The planner's modes: MSPP and the two baselines of the paper's Fig. 4.
MODES = ("mspp", "planet", "dreamer")
#: How iteration 0 draws from the agents (``mspp`` mode): Algorithm 1's distribution at the
#: current state broadcast over the horizon, or each agent's policy rolled out in the model.
PROPOSALS = ("broadcast", "rollout")

ValueFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def split_candidates(total: int, parts: int) -> list[int]:
    """Splits ``total`` candidates across ``parts`` agents as evenly as possible.

    The first ``total % parts`` agents get one candidate more (Algorithm 1, lines 3-5: J
    candidates shared by the agents of I).

    Args:
        total: number of candidates J.
        parts: number of agents |I|.

    Returns:
        The per-agent counts, summing to ``total``.

    Examples:
        >>> split_candidates(1200, 4)
        [300, 300, 300, 300]
        >>> split_candidates(10, 4)
        [3, 3, 2, 2]
    """
    base, extra = divmod(total, parts)
    return [base + (k < extra) for k in range(parts)]


def agents_value_fn(values: nn.Module, reduce: str = "mean") -> ValueFn:
    """A planner ``value_fn`` from the agents' stacked value networks (a terminal value).

    ``value_fn(state, belief)`` evaluates every agent's ``v_psi_i(s, h)`` and reduces them over
    the agents: ``"mean"`` (the ensemble), ``"max"`` (the most optimistic agent) or ``"min"``.
    With it, ``MSPPPlanner`` scores a candidate by ``sum_t d^t r_t + d^H v(s_H, h_H)`` (a
    bootstrapped H-step return, as TD-MPC does); Algorithm 1 has no terminal value.

    Args:
        values: a [`PruningValues`][mspp_torchrl.objectives.PruningValues] (or a
            ``PruningActorsLoss``, whose ``.values`` is used).
        reduce: ``"mean"``, ``"max"`` or ``"min"`` over the agents.

    Returns:
        The ``value_fn``, mapping ``[*batch, dim]`` latents to ``[*batch, 1]`` values.

    Examples:
        >>> from mspp_torchrl.objectives import PruningValues
        >>> values = PruningValues(3, state_dim=2, belief_dim=4, hidden=8)
        >>> fn = agents_value_fn(values)
        >>> s, h = torch.randn(5, 2), torch.randn(5, 4)
        >>> torch.allclose(fn(s, h), values(s, h).mean(0))
        True
    """
    values = getattr(values, "values", values)
    if not isinstance(values, nn.Module) or not hasattr(values, "n"):
        raise ValueError(
            "values must be a PruningValues (or an object whose .values is one), got "
            f"{type(values).__name__}"
        )
    ops = {"mean": lambda v: v.mean(0), "max": lambda v: v.amax(0), "min": lambda v: v.amin(0)}
    if reduce not in ops:
        raise ValueError(f"reduce must be one of {tuple(ops)}, got {reduce!r}")
    op = ops[reduce]

    def value_fn(state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return op(values(state, belief))

    return value_fn


@contextmanager
def eval_mode(*modules: nn.Module | None):
    """Puts modules in eval mode for the duration of a block and restores their modes.

    Args:
        *modules: modules to switch (``None`` entries are skipped).

    Examples:
        >>> net = nn.Linear(2, 2)
        >>> with eval_mode(net):
        ...     net.training
        False
        >>> net.training
        True
    """
    mods = [m for m in modules if isinstance(m, nn.Module)]
    modes = [m.training for m in mods]
    try:
        for m in mods:
            m.train(False)
        yield
    finally:
        for m, mode in zip(mods, modes):
            m.train(mode)


def _full(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32 when autocast made it a half type; float32/float64 kept as they are."""
    return x.float() if x.dtype in (torch.bfloat16, torch.float16) else x


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return value


def _check_real(name: str, value) -> None:
    """A number (not a bool, not text), so that the range checks below can compare it."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")


def _resolve_actors(agents) -> nn.Module | None:
    """A ``PruningActors`` (or look-alike), or the ``.actors`` of a loss that holds one."""
    if agents is None:
        return None
    actors = getattr(agents, "actors", None)
    if isinstance(actors, nn.Module) and hasattr(actors, "n"):
        return actors
    if callable(agents) and hasattr(agents, "n"):
        return agents
    raise ValueError(
        "agents must be a PruningActors (stacked actors with .n), an object whose .actors is "
        f"one, or None; got {type(agents).__name__}"
    )


def _fast_elu(x: torch.Tensor) -> torch.Tensor:
    """``elu(x) = max(x, exp(min(x, 0)) - 1)`` in place (``e^x - 1 >= x``).

    ``F.elu`` evaluates ``expm1``, which torch's CPU kernels compute several times slower than
    ``exp`` (measured in docs/guides/planner.md); the two differ by at most one float32 ulp of
    1 (6e-8) for x < 0.
    """
    y = torch.clamp(x, max=0.0).exp_().sub_(1.0)
    return torch.maximum(x, y, out=x)


def _linears(seq: nn.Sequential) -> list[nn.Linear] | None:
    """The Linear layers of an ``[Linear, ELU(1), ..., Linear]`` stack, or ``None``."""
    mods = list(seq)
    if len(mods) % 2 != 1:
        return None
    for i, m in enumerate(mods):
        ok = isinstance(m, nn.Linear) if i % 2 == 0 else (
            type(m) is nn.ELU and m.alpha == 1.0
        )
        if not ok:
            return None
    return mods[0::2]


class FusedRSSM:
    """``RSSMWorldModel.prior_step`` + ``reward`` over a horizon with fewer tensor ops.

    The same weights (read from the model at every call, never copied) and the same maths as
    TorchRL's `RSSMPrior` (Linear-ELU projector, ``GRUCell``,
    Linear-ELU-Linear head, ``softplus`` scale clamped below) followed by the reward MLP, but:
    the GRU gates are updated in place (one ``sigmoid`` over both r and z, ``lerp`` for the
    new belief), the prior std is computed only when the prior is sampled (and on a contiguous
    block, which makes ``softplus`` 10x faster), ELU uses ``exp`` instead of the slower
    ``expm1``, and the state noise is drawn in the same order as ``RSSMPrior`` draws it, so a
    sampled rollout matches ``prior_step`` under the same seed. Built only for a world model
    whose ``prior_step``/``reward`` are ``RSSMWorldModel``'s own and whose layers have the
    expected layout ([`from_world_model`][mspp_torchrl.planners.mspp.FusedRSSM.from_world_model]
    returns ``None`` otherwise).

    With ``precision="bf16"`` the matrix products take bfloat16 copies of the weights (made
    once per rollout) and bfloat16 inputs, and their outputs are cast back: the gate maths,
    the latents between steps and the scores stay float32 (at 1000 candidates a bf16 product
    with its casts took half the time of the float32 one on the development CPU; at 100
    candidates the casts cost what the product saves, see ``docs/guides/performance.md``).
    With ``compile=True`` each step runs through ``torch.compile``; the noise is drawn
    outside it, so a compiled rollout draws what an eager one draws.

    Args:
        world_model: the [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel].
        precision: ``"fp32"`` or ``"bf16"``, the dtype of the matrix products.
        compile: compile the step function.

    Examples:
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
        ...                     hidden_dim=8, embedding_dim=8)
        >>> fused = FusedRSSM.from_world_model(wm)
        >>> s0, h0, a = torch.zeros(1, 2), torch.zeros(1, 4), torch.rand(3, 1, 5, 1)
        >>> total, _, _ = fused.rollout(s0, h0, a, sample=False)
        >>> state, belief, ref = s0.expand(5, 2), h0.expand(5, 4), 0
        >>> for t in range(3):
        ...     _, _, state, belief = wm.prior_step(state, belief, a[t, 0], torch.zeros(5, 2))
        ...     ref = ref + wm.reward(state, belief)[:, 0]
        >>> torch.allclose(total, ref.detach(), atol=1e-5)
        True
        >>> half, _, _ = FusedRSSM(wm, precision="bf16").rollout(s0, h0, a, sample=False)
        >>> half.dtype, bool((half - total).abs().max() < 0.05)
        (torch.float32, True)
    """

    def __init__(self, world_model: nn.Module, *, precision: str = "fp32",
                 compile: bool = False):
        self.world_model = world_model
        self.precision = check_precision(precision)
        self.compile_steps = bool(compile)
        self._step = maybe_compile(_fused_step, self.compile_steps)

    def __getstate__(self) -> dict[str, Any]:
        # A compiled function does not pickle (collector workers receive the policy by
        # pickling): it is rebuilt on the other side.
        state = dict(self.__dict__)
        state.pop("_step")
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._step = maybe_compile(_fused_step, self.compile_steps)

    @classmethod
    def from_world_model(cls, world_model: nn.Module, *, precision: str = "fp32",
                         compile: bool = False) -> FusedRSSM | None:
        """A ``FusedRSSM`` when the model has the expected layout, else ``None``."""
        from torchrl.modules import RSSMPrior

        from mspp_torchrl.world_model.rssm import RSSMWorldModel

        wm = world_model
        if not isinstance(wm, RSSMWorldModel):
            return None
        if type(wm).prior_step is not RSSMWorldModel.prior_step or (
            type(wm).reward is not RSSMWorldModel.reward
        ):
            return None
        prior = getattr(wm, "prior", None)
        if type(prior) is not RSSMPrior or type(prior.rnn) is not nn.GRUCell:
            return None
        head = list(prior.rnn_to_prior_projector)
        if len(head) != 4 or _linears(nn.Sequential(*head[:3])) is None:
            return None
        extractor = head[3]
        if getattr(extractor, "scale_mapping", None) is not F.softplus:
            return None
        proj = list(prior.action_state_projector)
        if len(proj) != 2 or _linears(nn.Sequential(proj[0])) is None or not (
            type(proj[1]) is nn.ELU and proj[1].alpha == 1.0
        ):
            return None
        net = getattr(getattr(wm, "reward_head", None), "net", None)
        if not isinstance(net, nn.Sequential) or _linears(net) is None:
            return None
        return cls(wm, precision=precision, compile=compile)

    def weights(self, sdim: int) -> tuple[torch.Tensor, ...]:
        """The model's weights in the layout of one fused step, in the compute dtype.

        Transposed views of the float32 parameters (read at every call, never copied) or,
        with ``precision="bf16"``, bfloat16 copies of them made once per rollout.
        """
        prior = self.world_model.prior
        proj = prior.action_state_projector[0]
        gru = prior.rnn
        lin_h, lin_out = prior.rnn_to_prior_projector[0], prior.rnn_to_prior_projector[2]
        reward_layers = _linears(self.world_model.reward_head.net)
        out = [
            proj.bias, proj.weight.t(), gru.bias_ih, gru.weight_ih.t(), gru.bias_hh,
            gru.weight_hh.t(), lin_h.bias, lin_h.weight.t(), lin_out.bias[:sdim],
            lin_out.weight[:sdim].t(), lin_out.bias[sdim:], lin_out.weight[sdim:].t(),
        ]
        for layer in reward_layers:
            out += [layer.bias, layer.weight.t()]
        dtype = compute_dtype(self.precision)
        return tuple(w.to(dtype) for w in out)

    @torch.no_grad()
    def rollout(
        self,
        s0: torch.Tensor,
        h0: torch.Tensor,
        actions: torch.Tensor,
        *,
        sample: bool,
        discount: float = 1.0,
        keep_last: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Discounted sum of mean rewards of ``[H, N, C, A]`` actions (no gradients).

        Args:
            s0: start states ``[N, state_dim]``.
            h0: start beliefs ``[N, belief_dim]``.
            actions: candidate action sequences ``[H, N, C, A]``.
            sample: sample the prior transitions (else follow the prior mean).
            discount: weight ``discount^t`` of the reward after step t.
            keep_last: also return the last state and belief ``[N * C, dim]``.

        Returns:
            ``(total [N * C], last_state, last_belief)`` (the last two ``None`` unless
            ``keep_last``), float32 in every precision.
        """
        scale_lb = self.world_model.prior.rnn_to_prior_projector[3].scale_lb
        sdim, bdim = s0.shape[-1], h0.shape[-1]
        horizon, n, cands, adim = actions.shape
        rows = n * cands
        weights = self.weights(sdim)
        state = s0.unsqueeze(1).expand(n, cands, sdim).reshape(rows, sdim)
        belief = h0.unsqueeze(1).expand(n, cands, bdim).reshape(rows, bdim)
        flat = actions.reshape(horizon, rows, adim)
        total = s0.new_zeros(rows)
        weight = 1.0
        for t in range(horizon):
            # Drawn outside the step (the draws of RSSMPrior's randn_like, in the same order)
            # so that a compiled step uses torch's generator too.
            noise = torch.randn(rows, sdim, dtype=state.dtype, device=state.device) if (
                sample) else None
            state, belief, reward = self._step(state, belief, flat[t], noise, weights,
                                               scale_lb)
            total.add_(reward, alpha=weight)
            weight *= discount
        if keep_last:
            return total, state, belief
        return total, None, None


def _fused_step(state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor,
                noise: torch.Tensor | None, weights: tuple[torch.Tensor, ...],
                scale_lb: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of [`FusedRSSM.rollout`][mspp_torchrl.planners.mspp.FusedRSSM.rollout]:
    ``(next_state, next_belief, mean_reward [rows])``, float32.

    The matrix products run in the dtype of ``weights`` (their inputs are cast to it, their
    outputs back to float32: no-ops when it is float32); everything else is float32.
    ``noise=None`` follows the prior mean.
    """
    (b_proj, w_proj, b_ih, w_ih, b_hh, w_hh, b_h, w_h, b_mean, w_mean, b_std, w_std,
     *reward) = weights
    dtype = w_proj.dtype

    def mm(bias: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return torch.addmm(bias, x.to(dtype), w).float()

    bdim = belief.shape[-1]
    # RSSMPrior: x = ELU(W [s, a] + b); h' = GRU(x, h); (mu, sigma) = head(h').
    x = _fast_elu(mm(b_proj, torch.cat([state, action], -1), w_proj))
    gi = mm(b_ih, x, w_ih)
    gh = mm(b_hh, belief, w_hh)
    rz = gi[:, : 2 * bdim].add_(gh[:, : 2 * bdim]).sigmoid_()
    new = gi[:, 2 * bdim :].addcmul_(rz[:, :bdim], gh[:, 2 * bdim :]).tanh_()
    belief = torch.lerp(new, belief, rz[:, bdim:])  # (1 - z) n + z h
    y = _fast_elu(mm(b_h, belief, w_h))
    mean = mm(b_mean, y, w_mean)
    if noise is not None:
        std = F.softplus(mm(b_std, y, w_std)).clamp_min_(scale_lb)
        state = torch.addcmul(mean, noise, std)
    else:
        state = mean
    # Reward head: mean of p(r | s, h).
    z = torch.cat([state, belief], -1)
    for i in range(0, len(reward) - 2, 2):
        z = _fast_elu(mm(reward[i], z, reward[i + 1]))
    return state, belief, mm(reward[-2], z, reward[-1]).view(-1)


class MSPPPlanner(MPCPlannerBase):
    """Cross-entropy method via pruning agents (paper Sec. 3.4, Algorithm 1).

    From the current latent (s_0, h_0) = (s_t, h_t) (Alg. 1 line 1), for U iterations:

    * iteration 0 (lines 3-9), ``mode="mspp"``: the J candidates are split as evenly as
      possible across the agents; a candidate of agent k is ``a_tau = tanh(loc_k + scale_k *
      eps_tau)`` for every step tau of the horizon, where ``(loc_k, scale_k)`` is agent k's
      pre-tanh Gaussian at the *current* latent and ``eps_tau`` is fresh noise per step
      (the agent's action distribution broadcast over the horizon, no policy rollout);
      with ``proposals="rollout"`` agent k's candidates instead follow its policy through
      the world model, sampling ``tanh(loc + scale * eps)`` at the latent reached every
      ``repeats[k]`` steps and repeating it in between (its pruning schedule, Eq. 19).
      ``mode="planet"``: N(0, I) clipped to the bounds (PlaNet's initial belief);
    * iterations u >= 1 (lines 11-13): N(mu, sigma^2) clipped to the bounds;
    * every candidate is rolled through the prior ``world_model.prior_step`` and scored by
      ``R = sum_{tau=1..H} discount^(tau-1) r(s_tau, h_tau)`` with the reward head's *mean*
      (lines 7, 13; ``discount=1`` is the paper's plain sum), plus
      ``discount^H value_fn(s_H, h_H)`` when a ``value_fn`` is given;
    * the top K (line 16) refit the diagonal Gaussian: mu their mean (line 17), sigma their
      standard deviation with the 1/(K-1) normalisation (lines 18-19), clamped to
      ``[min_std, max_std]``; with ``smoothing`` alpha < 1 (Eq. 29) the refit is blended with
      the previous sampling distribution, ``mu <- alpha mu_elite + (1 - alpha) mu_prev`` and
      likewise sigma, where the "previous" distribution of iteration 0 is summarised by the
      mean and std of its J candidates (the agents' mixture in ``mspp`` mode).

    The output is the first mean mu_0 (line 21). While exploring
    (``exploration_type() is ExplorationType.RANDOM``, the collectors' default) it is
    ``mu_0 + exploration_noise * N(0, I)`` (Algorithm 2 line 21), clipped to the bounds.

    Transitions: with ``sample_prior=True`` (default) each candidate samples
    s_{tau+1} ~ p(s | h_{tau+1}) as Algorithm 1 lines 6 and 12 (and PlaNet) do; with
    ``False`` it follows the prior mean. The reward head is never sampled.

    ``mode="dreamer"`` runs no search: the action is agent i = 1's ``tanh(loc)``
    (deterministic) or, while exploring, a sample ``tanh(loc + scale * eps)`` plus
    ``exploration_noise * N(0, I)``, clipped (Dreamer-v1's additive Gaussian exploration, as
    in the paper's reference code).

    Diagnostics (``mspp`` and ``planet``), written under ``metrics_key`` and kept in
    `last_metrics`:

    * ``return`` ``[*batch, 1]``: predicted return of the chosen plan mu_{0:H}, rolled
      through the prior *mean* (one extra deterministic rollout per call);
    * ``elite_return`` ``[*batch, 1]``: mean score of the final top K;
    * ``iter0_top_k_share`` ``[*batch, n_agents]`` (``mspp``): fraction of iteration 0's top K
      drawn from each agent;
    * ``top_k_share`` ``[*batch, n_agents]`` (``mspp``): ancestry share of the final top K.
      An iteration-0 candidate descends from its agent (one-hot label); a candidate sampled
      from the Gaussian refit to an elite inherits that elite's mean label; with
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
            ``.actors`` is one (e.g. ``PruningActorsLoss``), or ``None`` (``planet``).
        mode: ``"mspp"``, ``"planet"`` or ``"dreamer"``.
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
        proposals: iteration 0 in ``mspp`` mode: ``"broadcast"`` (Algorithm 1: agent k's
            distribution at the current latent, fresh noise at every step of the horizon) or
            ``"rollout"`` (agent k's policy rolled through the world model, sampling a new
            action every ``repeats[k]`` steps and repeating it in between, Eq. 19: a
            time-varying plan; a deviation, see ``docs/deviations.md``).
        value_fn: optional ``value_fn(state, belief) -> [..., 1]`` added at the horizon,
            e.g. ``lambda s, h: values(s, h).mean(0)`` for stacked ``PruningValues``.
        discount: per-step discount of the score (1: Algorithm 1's plain sum).
        state_key: input key of s_t.
        belief_key: input key of h_t.
        action_key: output key of the action.
        metrics_key: key under which the diagnostics are written (``None``: not written).
        fused: roll the prior with [`FusedRSSM`][mspp_torchrl.planners.mspp.FusedRSSM], a
            fused equivalent of ``RSSMWorldModel.prior_step``/``reward`` (same weights,
            same maths, fewer tensor ops). ``None`` (default) uses it when the world model
            is a plain [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel]; ``False`` always
            calls ``prior_step``/``reward``.
        precision: ``"fp32"`` or ``"bf16"``: with ``"bf16"`` the candidates' rollouts run
            their matrix products in bfloat16 (the fused rollout casts their inputs; the
            generic one runs under autocast); the latents between steps, the scores, the
            top-k, the elite mean and std and the returned action stay float32 (see
            [`mspp_torchrl.precision`][mspp_torchrl.precision]).
        compile: run the fused rollout's step through ``torch.compile`` (compiled on the
            first call of each candidate count; the same draws as the eager step).

    Raises:
        ValueError: for an unknown mode, bad sizes (K > J, K < 2, U < 1, H < 1, J < number
            of agents), missing agents in ``mspp``/``dreamer`` mode, or an action spec that is
            not a continuous ``Bounded`` vector; the message names the argument.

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
        mode: str = "mspp",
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
        proposals: str = "broadcast",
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
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if env is None:
            if world_model is None:
                raise ValueError("env must be given (or world_model to build one), got None")
            from mspp_torchrl.world_model.env import RSSMWorldModelEnv

            env = RSSMWorldModelEnv(world_model)
        spec = env.action_spec
        if not isinstance(spec, Bounded) or spec.domain != "continuous" or spec.ndim != 1:
            raise ValueError(
                "env.action_spec must be a continuous Bounded vector spec of shape (A,), got "
                f"{type(spec).__name__} {getattr(spec, 'domain', '?')} {tuple(spec.shape)}"
            )
        self._validate(
            planning_horizon, optim_steps, num_candidates, top_k, min_std, max_std,
            exploration_noise, discount, value_fn,
        )
        _check_real("smoothing", smoothing)
        if not 0 < smoothing <= 1:
            raise ValueError(f"smoothing must lie in (0, 1], got {smoothing!r}")
        if proposals not in PROPOSALS:
            raise ValueError(f"proposals must be one of {PROPOSALS}, got {proposals!r}")
        precision = check_precision(precision)
        if not isinstance(compile, bool):
            raise ValueError(f"compile must be True or False, got {compile!r}")
        actors = _resolve_actors(agents)
        if mode in ("mspp", "dreamer") and actors is None:
            raise ValueError(f"agents must be given in mode {mode!r}, got None")
        n_agents = int(actors.n) if actors is not None else 0
        if mode == "mspp" and num_candidates < n_agents:
            raise ValueError(
                f"num_candidates must be >= the number of agents ({n_agents}), "
                f"got {num_candidates}"
            )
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
        self.actors = actors if mode != "planet" else None
        self.mode = mode
        self.n_agents = n_agents if mode == "mspp" else 0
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
        self.proposals = proposals
        self.value_fn = value_fn
        self.discount = float(discount)
        self.precision = precision
        self.compile_steps = compile
        self.state_key = unravel_key(state_key)
        self.belief_key = unravel_key(belief_key)
        self.action_key = unravel_key(action_key)
        self.metrics_key = None if metrics_key is None else unravel_key(metrics_key)
        self.dreamer_agent = self._dreamer_index(actors) if mode == "dreamer" else None
        self.register_buffer("low", spec.space.low.detach().clone().float(), persistent=False)
        self.register_buffer("high", spec.space.high.detach().clone().float(), persistent=False)
        if self.mode == "mspp":
            counts = torch.tensor(split_candidates(num_candidates, n_agents))
            agent_of = torch.repeat_interleave(torch.arange(n_agents), counts)
            self.register_buffer("agent_of_candidate", agent_of, persistent=False)
        self.fused = self._make_fused(fused)
        self.last_metrics: dict[str, torch.Tensor] = {}
        self.in_keys = [self.state_key, self.belief_key]
        self.out_keys = [self.action_key] + self.metric_keys
        self.register_spec(safe=False, spec=Composite({self.action_key: spec.clone()}))

    # ----------------------------------------------------------------------------------------
    # Construction helpers
    @staticmethod
    def _validate(horizon, steps, candidates, top_k, min_std, max_std, noise, discount, value_fn):
        _check_int("planning_horizon", horizon, 1)
        _check_int("optim_steps", steps, 1)
        _check_int("num_candidates", candidates, 1)
        _check_int("top_k", top_k, 2)
        if top_k > candidates:
            raise ValueError(f"top_k must be <= num_candidates ({candidates}), got {top_k}")
        for name, value in (("min_std", min_std), ("exploration_noise", noise),
                            ("discount", discount)):
            _check_real(name, value)
        if max_std is not None:
            _check_real("max_std", max_std)
        if not min_std >= 0:
            raise ValueError(f"min_std must be >= 0, got {min_std!r}")
        if max_std is not None and not max_std > min_std:
            raise ValueError(f"max_std must be None or > min_std ({min_std}), got {max_std!r}")
        if not noise >= 0:
            raise ValueError(f"exploration_noise must be >= 0, got {noise!r}")
        if not 0 < discount <= 1:
            raise ValueError(f"discount must be in (0, 1], got {discount!r}")
        if value_fn is not None and not callable(value_fn):
            raise ValueError(f"value_fn must be None or callable, got {value_fn!r}")

    @staticmethod
    def check_arguments(**kwargs: Any) -> None:
        """Checks planner settings without building a planner (the config's checks call it).

        Temporary: wraps ``_validate`` until the planner rewrite brings its own.

        Args:
            **kwargs: any of ``planning_horizon``, ``optim_steps``, ``num_candidates``,
                ``top_k``, ``min_std``, ``max_std``, ``exploration_noise``, ``discount``,
                ``smoothing``, ``proposal`` and ``sample_prior``; the others take the
                constructor's defaults.

        Raises:
            ValueError: ``<argument>=<value!r>: <why>`` for the first bad one.

        Examples:
            >>> MSPPPlanner.check_arguments(num_candidates=32, top_k=64)
            Traceback (most recent call last):
            ...
            ValueError: top_k=64: must be <= num_candidates (32)
        """
        import math
        import re

        names = ("planning_horizon", "optim_steps", "num_candidates", "top_k", "min_std",
                 "max_std", "exploration_noise", "discount", "smoothing", "proposal",
                 "sample_prior")
        unknown = sorted(set(kwargs) - set(names))
        if unknown:
            raise TypeError(f"MSPPPlanner.check_arguments: unexpected argument(s) {unknown}")
        args = dict(planning_horizon=8, optim_steps=10, num_candidates=1200, top_k=100,
                    min_std=0.0, max_std=None, exploration_noise=0.3, discount=1.0,
                    smoothing=1.0, proposal="broadcast")
        args.update(kwargs)
        try:
            MSPPPlanner._validate(
                args["planning_horizon"], args["optim_steps"], args["num_candidates"],
                args["top_k"], args["min_std"], args["max_std"], args["exploration_noise"],
                args["discount"], None,
            )
            _check_real("smoothing", args["smoothing"])
            if not 0 < args["smoothing"] <= 1:
                raise ValueError(f"smoothing must lie in (0, 1], got {args['smoothing']!r}")
        except ValueError as err:
            name, why = re.fullmatch(r"(\w+) (must .*), got .*", str(err)).groups()
            raise ValueError(f"{name}={args[name]!r}: {why}") from None
        for name in ("min_std", "exploration_noise"):
            if not math.isfinite(args[name]):
                raise ValueError(f"{name}={args[name]!r}: must be a finite number >= 0")
        if args["proposal"] not in PROPOSALS:
            raise ValueError(f"proposal={args['proposal']!r}: choose one of "
                             f"{', '.join(PROPOSALS)}")

    @staticmethod
    def _dreamer_index(actors) -> int:
        repeats = tuple(getattr(actors, "repeats", (1,) * int(actors.n)))
        if 1 not in repeats:
            raise ValueError(
                f"agents must hold an agent with repeat 1 in mode 'dreamer', got {repeats}"
            )
        return repeats.index(1)

    def _make_fused(self, fused: bool | None) -> FusedRSSM | None:
        if fused is False or self.mode == "dreamer":
            return None
        model = FusedRSSM.from_world_model(self.world_model, precision=self.precision,
                                           compile=self.compile_steps)
        if fused and model is None:
            raise ValueError(
                "fused must be False or None for a world model that is not a plain "
                f"RSSMWorldModel, got {fused!r} with {type(self.world_model).__name__}"
            )
        return model

    @property
    def metric_keys(self) -> list[NestedKey]:
        """The diagnostics keys this planner writes (empty in ``dreamer`` mode)."""
        if self.metrics_key is None or self.mode == "dreamer":
            return []
        names = ["return", "elite_return"]
        if self.mode == "mspp":
            names += ["top_k_share", "iter0_top_k_share"]
        return [unravel_key((self.metrics_key, name)) for name in names]

    # ----------------------------------------------------------------------------------------
    # TorchRL module API
    def planning(self, td: TensorDictBase) -> torch.Tensor:
        """The action for the latents in ``td`` (MPCPlannerBase's abstract method)."""
        action, _ = self.plan(td.get(self.state_key), td.get(self.belief_key))
        return action

    def forward(
        self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs
    ) -> TensorDictBase:
        """Writes the action (and the diagnostics) for the latents in ``tensordict``."""
        action, metrics = self.plan(
            tensordict.get(self.state_key), tensordict.get(self.belief_key)
        )
        out = tensordict if tensordict_out is None else tensordict_out
        out.set(self.action_key, action)
        if self.metrics_key is not None:
            for name, value in metrics.items():
                out.set(unravel_key((self.metrics_key, name)), value)
        return out

    # ----------------------------------------------------------------------------------------
    # Planning on tensors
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
            >>> planner = MSPPPlanner(world_model=wm, mode="planet", planning_horizon=3,
            ...                       optim_steps=2, num_candidates=16, top_k=4)
            >>> action, metrics = planner.plan(torch.zeros(2, 5, 2), torch.zeros(2, 5, 4))
            >>> action.shape, metrics["return"].shape
            (torch.Size([2, 5, 1]), torch.Size([2, 5, 1]))
        """
        batch = state.shape[:-1]
        s0 = state.reshape(-1, state.shape[-1])
        h0 = belief.reshape(-1, belief.shape[-1])
        exploring = exploration_type() is ExplorationType.RANDOM
        with torch.no_grad(), eval_mode(self.world_model, self.actors):
            if self.mode == "dreamer":
                action = self._dreamer_action(s0, h0, exploring)
                metrics: dict[str, torch.Tensor] = {}
            else:
                action, metrics = self._cem(s0, h0, exploring)
        self.last_metrics = {k: v.reshape(*batch, -1) for k, v in metrics.items()}
        return action.reshape(*batch, -1), self.last_metrics

    def _actor_params(self, s0: torch.Tensor, h0: torch.Tensor):
        loc, scale = self.actors(s0, h0)  # pre-tanh, [n_agents, N, A]
        expected = (int(self.actors.n), s0.shape[0], self.low.shape[0])
        if tuple(loc.shape) != expected or tuple(scale.shape) != expected:
            raise ValueError(
                f"agents must return (loc, scale) of shape {expected}, got "
                f"{tuple(loc.shape)} and {tuple(scale.shape)}"
            )
        return loc, scale

    def _dreamer_action(self, s0, h0, exploring: bool) -> torch.Tensor:
        loc, scale = self._actor_params(s0, h0)
        loc, scale = loc[self.dreamer_agent], scale[self.dreamer_agent]
        if not exploring:
            return torch.tanh(loc)
        action = torch.tanh(loc + scale * torch.randn_like(loc))
        if self.exploration_noise > 0:
            action = self._clip(action + self.exploration_noise * torch.randn_like(action))
        return action

    def _clip(self, x: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(x, self.high), self.low)

    def _initial_candidates(self, s0, h0):
        """Iteration 0 (Alg. 1 lines 4-9): actions ``[H, N, J, A]`` and labels ``[N, J, n]``."""
        n, horizon, cands, adim = s0.shape[0], self.planning_horizon, self.num_candidates, (
            self.low.shape[0]
        )
        eps = torch.randn(horizon, n, cands, adim, device=s0.device)
        if self.mode == "planet":
            return self._clip(eps), None
        loc, scale = self._actor_params(s0, h0)
        agent = self.agent_of_candidate
        loc = loc.transpose(0, 1)[:, agent]  # [N, J, A]: candidate j uses agent agent[j]
        scale = scale.transpose(0, 1)[:, agent]
        # Line 6: agent k's distribution at s_0, fresh noise at every step of the horizon.
        actions = self._clip(torch.tanh(eps.mul_(scale).add_(loc)))
        labels = F.one_hot(agent, self.n_agents).to(s0.dtype).expand(n, cands, self.n_agents)
        return actions, labels

    def _score(self, s0, h0, actions: torch.Tensor, sample: bool) -> torch.Tensor:
        """Scores ``[H, N, C, A]`` action sequences from ``(s0, h0)``: returns ``[N, C]``."""
        horizon, n, cands, adim = actions.shape
        if self.fused is not None:
            total, state, belief = self.fused.rollout(
                s0, h0, actions, sample=sample, discount=self.discount,
                keep_last=self.value_fn is not None,
            )
        else:
            wm = self.world_model
            state = s0.unsqueeze(1).expand(n, cands, s0.shape[-1]).reshape(n * cands, -1)
            belief = h0.unsqueeze(1).expand(n, cands, h0.shape[-1]).reshape(n * cands, -1)
            flat = actions.reshape(horizon, n * cands, adim)
            noise = None if sample else torch.zeros_like(state)
            total = state.new_zeros(n * cands)
            weight = 1.0
            with autocast(self.precision, state.device):
                for t in range(horizon):
                    # Lines 6 / 12: s_{t+1} ~ p(s | s_t, a_t); lines 7 / 13: mean reward.
                    # Latents and scores keep their full precision (float32; float64 for
                    # the true simulator of mspp_torchrl.diagnostics).
                    _, _, state, belief = wm.prior_step(state, belief, flat[t], noise)
                    state, belief = _full(state), _full(belief)
                    total.add_(_full(wm.reward(state, belief)).reshape(-1), alpha=weight)
                    weight *= self.discount
        if self.value_fn is not None:
            value = self.value_fn(state, belief).reshape(-1)
            total = total + self.discount**horizon * value
        return total.view(n, cands)

    def _rollout_candidates(self, s0, h0):
        """Iteration 0 from policy rollouts (``proposals="rollout"``): agent k's candidates
        follow its policy through the model, re-deciding every ``repeats[k]`` steps and
        repeating its action in between (Eq. 19); they are scored on the way.

        Returns actions ``[H, N, J, A]``, labels ``[N, J, n]`` and returns ``[N, J]``.
        """
        wm, n, cands = self.world_model, s0.shape[0], self.num_candidates
        horizon, adim, rows = self.planning_horizon, self.low.shape[0], s0.shape[0] * cands
        agent = self.agent_of_candidate.repeat(n)  # [rows]: row i * J + j uses agent[j]
        repeats = torch.as_tensor(self.actors.repeats, device=s0.device)[agent]
        state = s0.unsqueeze(1).expand(n, cands, s0.shape[-1]).reshape(rows, -1)
        belief = h0.unsqueeze(1).expand(n, cands, h0.shape[-1]).reshape(rows, -1)
        action = s0.new_zeros(rows, adim)
        total, weight, actions = s0.new_zeros(rows), 1.0, []
        pick = agent.view(1, rows, 1).expand(1, rows, adim)
        for t in range(horizon):
            decide = (t % repeats == 0).unsqueeze(-1)
            with autocast(self.precision, state.device):
                loc, scale = self.actors(state, belief)  # every agent, every row: [n, rows, A]
            loc, scale = _full(loc).gather(0, pick)[0], _full(scale).gather(0, pick)[0]
            new = torch.tanh(loc + scale * torch.randn_like(loc))
            action = self._clip(torch.where(decide, new, action))
            actions.append(action)
            noise = None if self.sample_prior else torch.zeros_like(state)
            with autocast(self.precision, state.device):
                _, _, state, belief = wm.prior_step(state, belief, action, noise)
                state, belief = _full(state), _full(belief)
                total.add_(_full(wm.reward(state, belief)).reshape(-1), alpha=weight)
            weight *= self.discount
        if self.value_fn is not None:
            total = total + self.discount**horizon * self.value_fn(state, belief).reshape(-1)
        labels = F.one_hot(self.agent_of_candidate, self.n_agents).to(s0.dtype).expand(
            n, cands, self.n_agents)
        return torch.stack(actions).view(horizon, n, cands, adim), labels, total.view(n, cands)

    def _cem(self, s0, h0, exploring: bool):
        n, k, horizon = s0.shape[0], self.top_k, self.planning_horizon
        adim = self.low.shape[0]
        rollout = self.mode == "mspp" and self.proposals == "rollout"
        if rollout:
            actions, labels, first_returns = self._rollout_candidates(s0, h0)
        else:
            actions, labels = self._initial_candidates(s0, h0)
        share = share0 = None
        mean = std = elite = elite_returns = elite_labels = None
        for u in range(self.optim_steps):
            if u > 0:
                # Line 11: a ~ N(mu, sigma^2), clipped to the action bounds.
                eps = torch.randn(horizon, n, self.num_candidates, adim, device=s0.device)
                actions = self._clip(eps.mul_(std).add_(mean))
                if share is not None:
                    labels = share.unsqueeze(1).expand(n, self.num_candidates, self.n_agents)
            if u == 0 and rollout:
                returns = first_returns  # scored while they were rolled out
            else:
                returns = self._score(s0, h0, actions, self.sample_prior)  # lines 6-7, 12-13
            if self.keep_elites and elite is not None:
                actions = torch.cat([elite, actions], dim=2)
                returns = torch.cat([elite_returns, returns], dim=1)
                if labels is not None:
                    labels = torch.cat([elite_labels, labels], dim=1)
            elite_returns, idx = returns.topk(k, dim=1)  # line 16
            elite = actions.gather(2, idx.view(1, n, k, 1).expand(horizon, n, k, adim))
            if self.smoothing < 1:
                if mean is None:  # iteration 0: the moments of its J candidates
                    mean = actions.mean(dim=2, keepdim=True)
                    std = actions.std(dim=2, keepdim=True)
                prev_mean, prev_std = mean, std
            mean = elite.mean(dim=2, keepdim=True)  # line 17
            std = elite.std(dim=2, keepdim=True)  # line 18 (1 / (K - 1) normalisation)
            if self.smoothing < 1:  # Eq. 29: blend the refit with the previous distribution
                mean = torch.lerp(prev_mean, mean, self.smoothing)
                std = torch.lerp(prev_std, std, self.smoothing)
            if self.min_std > 0 or self.max_std is not None:
                std = std.clamp(min=self.min_std, max=self.max_std)
            if labels is not None:
                elite_labels = labels.gather(1, idx.unsqueeze(-1).expand(n, k, self.n_agents))
                share = elite_labels.mean(dim=1)
                share0 = share if share0 is None else share0
        plan = mean  # [H, N, 1, A]
        action = plan[0, :, 0]  # line 21: a_t = mu_t
        metrics = {
            "return": self._score(s0, h0, plan, sample=False),
            "elite_return": elite_returns.mean(dim=1, keepdim=True),
        }
        if share is not None:
            metrics["top_k_share"] = share
            metrics["iter0_top_k_share"] = share0
        if exploring and self.exploration_noise > 0:
            action = self._clip(action + self.exploration_noise * torch.randn_like(action))
        return action, metrics
