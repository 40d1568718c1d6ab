"""``PruningActorsLoss``: all pruning agents' actor-critic losses from one batched imagination.

Paper Sec. 3.3.4, Eq. 15-22 and Theorem 2. Agent i imagines H steps from every start state
through the frozen world-model prior, re-deciding its action only at decision steps
``tau % i == 0`` and repeating it otherwise (Eq. 19); its actor maximises the mean TD(lambda)
target (Eq. 17, 18, 20) with gradients through the learned dynamics, and its value regresses
on that target (Eq. 21).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.utils import hold_out_net

from mspp_torchrl.arguments import argument_error, check_int, check_number, with_defaults
from mspp_torchrl.functional import lambda_return
from mspp_torchrl.objectives.networks import PruningActors, PruningValues, squashed_entropy
from mspp_torchrl.precision import autocast, check_precision, maybe_compile
from mspp_torchrl.transforms import decision_table, validate_repeats
from mspp_torchrl.world_model.rssm import RSSMWorldModel

__all__ = [
    "HEALTH_METRICS",
    "PruningActorsLoss",
    "Imagination",
    "squashed_entropy",
    "validate_repeats",
]

#: |a| above which an action counts as saturated in the actor-health metrics.
SATURATION = 0.99
#: Names of the actor-health metrics (``<name>_<i>`` in the loss output), in
#: ``Imagination.health`` order.
HEALTH_METRICS = ("actor_loc", "actor_std", "action_abs", "action_saturated")


class Imagination(NamedTuple):
    """One batched imagination, every tensor ``[n_agents, N, ...]`` (N flattened start states).

    ``state``/``belief`` hold ``s_0 .. s_H`` (H + 1 steps), ``action`` and ``reward`` hold
    ``a_0 .. a_{H-1}`` and ``r_0 .. r_{H-1}`` (``r_tau`` is the mean predicted reward of
    ``s_{tau+1}``), ``next_value`` holds ``v(s_1) .. v(s_H)`` with the value parameters held
    out (gradients reach the states only), ``value`` holds ``v(s_0) .. v(s_{H-1})`` on detached
    states (the regression of Eq. 21), ``decision`` is the ``[n_agents, H]`` schedule,
    ``entropy`` the mean action entropy of each agent over its decision steps (differentiable
    when the loss has an entropy bonus) and ``health`` the ``[4, n_agents]`` actor-health
    means over decision steps: pre-tanh mean, pre-tanh std, ``|a|`` and the share of
    saturated actions (``|a| > 0.99``). ``continuation`` (a world model with a continuation
    head, else ``None``) holds ``c(s_0) .. c(s_H)`` (H + 1 steps, as ``state``), the
    probability that the episode goes on after each latent: a start latent can be a terminal
    one (a replay batch's last row of an episode that ended).
    """

    state: torch.Tensor
    belief: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_value: torch.Tensor
    value: torch.Tensor
    decision: torch.Tensor
    entropy: torch.Tensor
    health: torch.Tensor | None = None
    continuation: torch.Tensor | None = None


class PruningActorsLoss(LossModule):
    """Actor and value losses of every pruning agent (Eq. 17-21), in one batched computation.

    Holds one tanh-Gaussian actor and one value network per repeat (stacked weights, see
    [`PruningActors`][mspp_torchrl.objectives.PruningActors]). The input is a batch of posterior
    latents (any batch shape, e.g. ``batch["next"]`` of shape ``[B, L]`` after
    [`WorldModelLoss`][mspp_torchrl.world_model.WorldModelLoss]); they are detached and used as
    start states. All agents imagine together: the loop runs over the H imagined steps, never over
    agents.

    - Targets: ``V_lambda`` (Eq. 17-18), from the mean predicted rewards and the agent's own
      value of the next states, bootstrapped with its value at the horizon
      ([`lambda_return`][mspp_torchrl.functional.lambda_return]).
    - ``loss_actor_<i>`` (Eq. 20): ``-mean(V_lambda)`` over start states and imagined steps,
      gradients through the frozen dynamics (world-model and value parameters get none).
      A repeated action *is* the decision-step action, so its gradient flows back to that
      decision (Theorem 2, "leapfrog"); actor outputs at other steps receive zero gradient.
    - ``loss_value_<i>`` (Eq. 21): ``mean(0.5 * (v(s_tau) - sg(V_lambda(s_tau)))^2)`` for
      ``tau = 0 .. H-1`` on detached states.
    - For a world model with a continuation head (``RSSMWorldModel(continue_head=True)``, not
      in the paper; DreamerV2's discount weighting): the targets discount step tau by
      ``gamma * c(s_{tau+1})`` and both losses weigh step tau by ``c(s_0) c(s_1) ... c(s_tau)``
      (detached), the probability that the imagined episode still runs there (``c(s_0)``:
      nothing is learnt from a terminal start latent). The entropy bonus and the ``return_norm``
      scale are not weighted.
    - Detached metrics: ``imagined_return_<i>`` (mean ``V_lambda(s_0)``), with a continuation
      head ``imagined_alive_<i>`` (mean ``c(s_0) ... c(s_H)``), ``entropy_<i>``
      (mean entropy of the squashed action distribution at decision steps, one-sample
      estimate, [`squashed_entropy`][mspp_torchrl.objectives.squashed_entropy]) and the
      actor health at decision steps: ``actor_loc_<i>`` / ``actor_std_<i>`` (mean pre-tanh
      mean and std), ``action_abs_<i>`` (mean ``|a|``) and ``action_saturated_<i>`` (share of
      ``|a| > 0.99``). The entropy alone cannot tell a fresh actor (std 5, nearly bang-bang)
      from a collapsed one; the std and the saturated share can.
    - Optional entropy bonus (``entropy_coef > 0``, not in the paper):
      ``loss_actor_<i> = -mean(V_lambda) - entropy_coef * entropy_<i>``. A tanh-Gaussian's
      squashed entropy is highest near a uniform action, so the bonus resists both a
      collapsing std and saturation.

    Agent i's losses depend on agent i's parameters only, so summing all entries and calling
    ``backward`` once trains every agent independently; use
    [`clip_grad_norm_`][mspp_torchrl.objectives.PruningActorsLoss.clip_grad_norm_] to clip each
    agent's gradient on its own.

    Args:
        world_model: the (shared) [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel]; it is
            not registered as a submodule, so ``loss.parameters()`` are the agents' only.
        repeats: the repeat i of each agent (paper: ``(1, 2, 3, 4)``).
        horizon: imagination horizon H (15).
        gamma: discount (0.99).
        lmbda: TD(lambda) parameter (0.95).
        actor_hidden: actor hidden width (200, paper Sec. 4.2).
        actor_layers: actor hidden layers.
        value_hidden: value hidden width.
        value_layers: value hidden layers.
        init_std: initial pre-tanh action std (Dreamer: 5).
        min_std: minimum action std.
        mean_scale: bound of the pre-tanh mean (Dreamer: 5).
        entropy_coef: weight of the action-entropy bonus in the actor loss
            (``-mean(V_lambda) - entropy_coef * entropy``; 0, the paper's Eq. 20, disables it).
        return_norm: divide ``-mean(V_lambda)`` by ``max(1, S)``, S an exponential moving
            average of the 5-95 percentile range of each agent's targets (DreamerV3), so that
            ``entropy_coef`` is relative to the return scale.
        return_decay: decay of that moving average.
        precision: ``"fp32"`` or ``"bf16"``: with ``"bf16"`` the networks of imagination
            (actors, values, prior, reward head) run under bfloat16 autocast; their outputs,
            the latents carried from step to step, the lambda-returns, the losses and the
            metrics stay float32 (see [`mspp_torchrl.precision`][mspp_torchrl.precision]).
        compile: run the two per-step functions of ``imagine`` (the deciding actors; values,
            prior step and reward head) through ``torch.compile``. The first calls compile
            (one graph per set of deciding agents), the results equal the eager ones to
            float rounding.

    Raises:
        ValueError: a bad argument, named with its value (see `check_arguments`).

    Examples:
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=4, belief_dim=8,
        ...                     hidden_dim=16, embedding_dim=16)
        >>> loss_fn = PruningActorsLoss(wm, repeats=(1, 2), horizon=5, actor_hidden=16,
        ...                             value_hidden=16)
        >>> start = TensorDict({"state": torch.randn(3, 4, 4), "belief": torch.randn(3, 4, 8)},
        ...                    batch_size=[3, 4])
        >>> losses = loss_fn(start)
        >>> sorted(k for k in losses.keys() if k.startswith("loss_"))
        ['loss_actor_1', 'loss_actor_2', 'loss_value_1', 'loss_value_2']
        >>> sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
        >>> all(p.grad is None for p in wm.parameters())   # the world model stays frozen
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (set with `set_keys`).

        Attributes:
            state: the posterior state read as start state. Defaults to ``"state"``.
            belief: the posterior belief read as start belief. Defaults to ``"belief"``.
        """

        state: NestedKey = "state"
        belief: NestedKey = "belief"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    @classmethod
    def check_arguments(cls, **kwargs: Any) -> None:
        """Checks the constructor's arguments without building the agents (``__init__`` calls it).

        Args:
            **kwargs: any of the constructor's keyword arguments: ``repeats``
                (see [`validate_repeats`][mspp_torchrl.objectives.validate_repeats]),
                ``horizon``, ``actor_hidden``, ``actor_layers``, ``value_hidden``,
                ``value_layers`` (integers >= 1), ``gamma``, ``lmbda`` (in [0, 1]),
                ``init_std``, ``mean_scale`` (> 0), ``min_std`` (in [0, init_std)),
                ``entropy_coef`` (>= 0), ``return_decay`` (in [0, 1)), ``precision`` (see
                [`check_precision`][mspp_torchrl.precision.check_precision]) and ``compile``
                (a boolean); the others take the constructor's defaults.

        Raises:
            ValueError: ``<argument>=<value!r>: <why>`` for the first bad one.
            TypeError: a name that is not one of the constructor's keyword arguments.

        Examples:
            >>> PruningActorsLoss.check_arguments(repeats=(1, 2), init_std=1.0, min_std=0.1)
            >>> PruningActorsLoss.check_arguments(init_std=1.0, min_std=2.0)
            Traceback (most recent call last):
            ...
            ValueError: min_std=2.0: must lie in [0, init_std=1.0)
        """
        args = with_defaults(cls.__init__, kwargs)
        try:
            validate_repeats(args["repeats"])
        except ValueError as err:
            raise argument_error("repeats", args["repeats"], str(err)) from None
        for name in ("horizon", "actor_hidden", "actor_layers", "value_hidden", "value_layers"):
            check_int(name, args[name], 1)
        for name in ("gamma", "lmbda"):
            check_number(name, args[name], at_least=0, at_most=1)
        for name in ("init_std", "mean_scale"):
            check_number(name, args[name], above=0)
        check_number("min_std", args["min_std"], at_least=0,
                     below=("init_std", args["init_std"]))
        check_number("entropy_coef", args["entropy_coef"], at_least=0)
        check_number("return_decay", args["return_decay"], at_least=0, below=1)
        check_precision(args["precision"])
        if not isinstance(args["compile"], bool):
            raise argument_error("compile", args["compile"], "must be True or False")

    def __init__(
        self,
        world_model: RSSMWorldModel,
        *,
        repeats: Sequence[int] = (1, 2, 3, 4),
        horizon: int = 15,
        gamma: float = 0.99,
        lmbda: float = 0.95,
        actor_hidden: int = 200,
        actor_layers: int = 3,
        value_hidden: int = 200,
        value_layers: int = 3,
        init_std: float = 5.0,
        min_std: float = 1e-4,
        mean_scale: float = 5.0,
        entropy_coef: float = 0.0,
        return_norm: bool = False,
        return_decay: float = 0.99,
        precision: str = "fp32",
        compile: bool = False,
    ):
        super().__init__()
        self.check_arguments(
            repeats=repeats, horizon=horizon, gamma=gamma, lmbda=lmbda,
            actor_hidden=actor_hidden, actor_layers=actor_layers, value_hidden=value_hidden,
            value_layers=value_layers, init_std=init_std, min_std=min_std,
            mean_scale=mean_scale, entropy_coef=entropy_coef, return_norm=return_norm,
            return_decay=return_decay, precision=precision, compile=compile,
        )
        self.repeats = validate_repeats(repeats)
        self.precision = precision
        self.compile_steps = compile
        self._compiled = None
        self._schedules: dict[str, list] = {}
        self.entropy_coef = float(entropy_coef)
        self.return_norm = bool(return_norm)
        self.return_decay = float(return_decay)
        # S of the return normalisation, one per agent (kept in the state dict: it is part of
        # what a resumed run continues with).
        self.register_buffer("return_scale", torch.ones(len(self.repeats)))
        self.register_buffer("return_scale_init", torch.zeros((), dtype=torch.bool))
        # The world model is shared with its own loss and the planner: keep it out of this
        # module's parameters (and state_dict) so optimisers over loss.parameters() never
        # touch it.
        self.__dict__["world_model"] = world_model
        self.horizon = horizon
        self.gamma = float(gamma)
        self.lmbda = float(lmbda)
        dims = dict(state_dim=world_model.state_dim, belief_dim=world_model.belief_dim)
        self.actors = PruningActors(
            self.repeats, action_dim=world_model.action_dim, hidden=actor_hidden,
            layers=actor_layers, init_std=init_std, min_std=min_std, mean_scale=mean_scale,
            **dims,
        )
        self.values = PruningValues(
            len(self.repeats), hidden=value_hidden, layers=value_layers, **dims
        )
        # decision[k, tau]: agent k re-decides at imagined step tau (Eq. 19), the schedule of
        # ActionRepeat(actor_k, repeat=repeats[k]).
        decision = decision_table(self.repeats, horizon)
        self.register_buffer("decision", decision, persistent=False)

    def __getstate__(self) -> dict:
        # Compiled functions do not pickle; they are rebuilt at the next call.
        state = dict(super().__getstate__())
        state["_compiled"] = None
        return state

    @property
    def n_agents(self) -> int:
        return len(self.repeats)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        self._in_keys = [self.tensor_keys.state, self.tensor_keys.belief]

    @property
    def in_keys(self) -> list[NestedKey]:
        """The entries read: the start ``state`` and ``belief`` (see ``set_keys``)."""
        return [self.tensor_keys.state, self.tensor_keys.belief]

    @property
    def out_keys(self) -> list[str]:
        """The entries of the output tensordict (losses first, then the metrics)."""
        names = ["loss_actor", "loss_value", "imagined_return", "entropy", *HEALTH_METRICS]
        if getattr(self.world_model, "continue_head", None) is not None:
            names.insert(3, "imagined_alive")
        return [f"{name}_{r}" for name in names for r in self.repeats]

    def make_value_estimator(self, value_type=None, **hyperparams):
        """The value estimator is fixed: TD(lambda) over the imagined horizon (Eq. 17-18).

        The targets are computed by [`lambda_return`][mspp_torchrl.functional.lambda_return]
        on the whole ``[n_agents, N, H]`` imagination at once, with the mean rewards and the
        agents' own values; TorchRL's estimators (e.g. ``DreamerActorLoss``'s, which takes the
        feature dim for time) are not used. ``gamma`` and ``lmbda`` may be changed here; any
        other estimator type or hyperparameter is refused.

        Raises:
            ValueError: a ``value_type`` other than ``None`` / ``ValueEstimators.TDLambda``,
                or a hyperparameter other than ``gamma`` / ``lmbda``.

        Examples:
            >>> from mspp_torchrl.world_model import RSSMWorldModel
            >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
            ...                     hidden_dim=8, embedding_dim=8)
            >>> loss = PruningActorsLoss(wm, repeats=(1,), horizon=3, actor_hidden=8,
            ...                          value_hidden=8)
            >>> loss.make_value_estimator(gamma=0.9).gamma
            0.9
        """
        from torchrl.objectives.utils import ValueEstimators

        if value_type not in (None, ValueEstimators.TDLambda):
            raise ValueError(
                f"value_type={value_type!r}: PruningActorsLoss's targets are always TD(lambda) "
                "over the imagined horizon (Eq. 17-18, computed by lambda_return on the "
                "batched imagination); only gamma and lmbda can be changed"
            )
        unknown = sorted(set(hyperparams) - {"gamma", "lmbda"})
        if unknown:
            raise ValueError(f"{unknown[0]}={hyperparams[unknown[0]]!r}: only gamma and lmbda "
                             "can be changed (TD(lambda) targets)")
        for name, value in hyperparams.items():
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value!r}")
            setattr(self, name, float(value))
        return self

    # ----------------------------------------------------------------------------------------
    def imagine(
        self,
        state: torch.Tensor,
        belief: torch.Tensor,
        *,
        action_noise: torch.Tensor | None = None,
        prior_noise: torch.Tensor | None = None,
    ) -> Imagination:
        """Rolls every agent H steps from the start latents through the frozen prior.

        Args:
            state: start states ``[*batch, state_dim]`` (shared by all agents).
            belief: start beliefs ``[*batch, belief_dim]``.
            action_noise: standard-normal actor noise ``[n_agents, N, H, action_dim]``
                (N = prod(batch)); entries at non-decision steps are unused. Fresh if None.
            prior_noise: standard-normal prior noise ``[n_agents, N, H, state_dim]``.

        Returns:
            An [`Imagination`][mspp_torchrl.objectives.Imagination].
        """
        wm = self.world_model
        n, horizon = self.n_agents, self.horizon
        s = state.detach().reshape(1, -1, wm.state_dim).expand(n, -1, -1).contiguous()
        h = belief.detach().reshape(1, -1, wm.belief_dim).expand(n, -1, -1).contiguous()
        num = s.shape[1]
        if action_noise is None:
            action_noise = torch.randn(n, num, horizon, wm.action_dim, device=s.device)
        if prior_noise is None:
            prior_noise = torch.randn(n, num, horizon, wm.state_dim, device=s.device)
        schedule = self._schedule(s.device)
        decide_fn, heads_fn = self._step_functions()

        states, beliefs, actions, rewards, next_values, values = [s], [h], [], [], [], []
        continuations: list[torch.Tensor | None] = []
        entropy = torch.zeros(n, device=s.device)
        # Actor health at decision steps (detached sums; divided by the decision count below).
        health = torch.zeros(4, n, device=s.device)
        action = s.new_zeros(n, num, wm.action_dim)
        with hold_out_net(wm), autocast(self.precision, s.device):
            if hasattr(wm, "continuation"):  # c(s_0): a start latent may be a terminal one
                with torch.no_grad():
                    continuations.append(wm.continuation(s, h))
            for tau in range(horizon):
                # Decide (Eq. 19): only the agents whose schedule says so run their actor and
                # take its new action; the others keep theirs (their actors would get no
                # gradient anyway: 32 of the 60 actor evaluations of repeats 1-4, H = 15).
                rows, index = schedule[tau]
                if self.compile_steps and rows is not None:
                    # Index tensors, not slices: a compiled graph specialises on a slice's
                    # bounds but only on an index's length (fewer graphs to compile).
                    rows = index
                if index is None or index.numel():  # (no agent decides: nothing to run)
                    loc, scale, u, new = decide_fn(s, h, action_noise[:, :, tau], rows)
                    action = new if rows is None else action.index_copy(0, index, new)
                    # Entropy of tanh(u) at decision steps (one-sample estimate);
                    # differentiable only when it enters the actor loss (entropy_coef > 0).
                    with torch.set_grad_enabled(torch.is_grad_enabled() and self.entropy_coef > 0):
                        ent = squashed_entropy(loc, scale, u).mean(-1)
                    entropy = entropy + ent if rows is None else entropy.index_add(0, index, ent)
                    with torch.no_grad():
                        step = torch.stack([
                            loc.mean((1, 2)), scale.mean((1, 2)), new.abs().mean((1, 2)),
                            (new.abs() > SATURATION).float().mean((1, 2)),
                        ])
                        health = (health + step if rows is None
                                  else health.index_add(1, index, step))
                # v(s_tau) on the detached state (regression input of Eq. 21), one step of the
                # frozen prior, the mean reward and v(s_{tau+1}) of the new latent.
                value, s, h, reward, next_value, cont = heads_fn(s, h, action,
                                                                 prior_noise[:, :, tau])
                continuations.append(cont)
                values.append(value)
                rewards.append(reward)
                next_values.append(next_value)
                states.append(s)
                beliefs.append(h)
                actions.append(action)
        count = self.decision.sum(-1).to(entropy.dtype)
        entropy = entropy / count
        return Imagination(
            torch.stack(states, dim=-2),  # [n, N, H + 1, S]
            torch.stack(beliefs, dim=-2),
            torch.stack(actions, dim=-2),
            torch.stack(rewards, dim=-2),  # [n, N, H, 1]
            torch.stack(next_values, dim=-2),
            torch.stack(values, dim=-2),
            self.decision,
            entropy,
            health / count,
            # c(s_0) .. c(s_H) [n, N, H + 1, 1]; None without a continuation head
            None if not continuations or continuations[0] is None
            else torch.stack(continuations, dim=-2),
        )

    def _schedule(self, device: torch.device) -> list[tuple[slice | torch.Tensor | None,
                                                             torch.Tensor | None]]:
        """Per imagined step, the deciding agents: ``(rows, index)``.

        ``rows`` selects them for the actor call: ``None`` (all agents), a ``slice`` (a
        contiguous range: views of the inputs and weights, no copies) or an index tensor;
        ``index`` is the same set as an index tensor (``None`` for all), for placing their
        outputs. Built once per device.
        """
        key = str(device)
        cached = self._schedules.get(key)
        if cached is not None:
            return cached
        out = []
        for tau in range(self.horizon):
            agents = torch.nonzero(self.decision[:, tau].cpu()).flatten().tolist()
            if len(agents) == self.n_agents:
                out.append((None, None))
                continue
            index = torch.tensor(agents, dtype=torch.long, device=device)
            contiguous = bool(agents) and agents == list(range(agents[0], agents[-1] + 1))
            out.append((slice(agents[0], agents[-1] + 1) if contiguous else index, index))
        self._schedules[key] = out
        return out

    def _step_functions(self):
        """The per-step functions of ``imagine``: eager, or compiled once (``compile=True``)."""
        if not self.compile_steps:
            return self._decide, self._heads
        if self._compiled is None:
            self._compiled = (maybe_compile(self._decide, True), maybe_compile(self._heads, True))
        return self._compiled

    def _decide(self, s: torch.Tensor, h: torch.Tensor, noise: torch.Tensor,
                rows: slice | torch.Tensor | None):
        """The deciding agents' pre-tanh ``(loc, scale)``, sample ``u`` and action ``tanh(u)``
        (``[m, N, A]``, float32) at the latents ``s``/``h`` and actor noise ``[n, N, A]``."""
        if rows is not None:
            take = (lambda x: x[rows]) if isinstance(rows, slice) else (
                lambda x: x.index_select(0, rows))
            s, h, noise = take(s), take(h), take(noise)
        loc, scale = self.actors(s, h, agent_dim=True, agents=rows)
        loc, scale = loc.float(), scale.float()  # no-ops in fp32
        u = loc + scale * noise
        return loc, scale, u, torch.tanh(u)

    def _heads(self, s: torch.Tensor, h: torch.Tensor, action: torch.Tensor,
               noise: torch.Tensor):
        """``v(sg(s_tau))``, the next latent ``s_{tau+1}, h_{tau+1}`` of the frozen prior, its
        mean reward, its value with the value parameters held out and its continuation
        (``None`` without a continuation head; all float32)."""
        wm = self.world_model
        value = self.values(s.detach(), h.detach(), agent_dim=True).float()
        _, _, s, h = wm.prior_step(s, h, action, noise)
        s, h = s.float(), h.float()
        # The heads run step by step: one pass over [n, N] rows per step is faster on CPU than
        # one pass over the stacked [n, N, H] sequence (smaller buffers).
        reward = wm.reward(s, h).float()
        next_value = self.values(s, h, agent_dim=True, frozen=True).float()
        # A model without a continuation head (or without the method: a look-alike with
        # prior_step and reward only) imagines episodes that never end.
        cont = wm.continuation(s, h) if hasattr(wm, "continuation") else None
        return value, s, h, reward, next_value, None if cont is None else cont.float()

    def losses(self, imagination: Imagination) -> TensorDict:
        """``forward``'s output for an [`Imagination`][mspp_torchrl.objectives.Imagination]."""
        # Targets from the mean rewards and v(s_1..s_H): gradients reach the states (Dreamer's
        # actor gradient through the dynamics) but not the value parameters.
        cont = imagination.continuation  # c(s_0) .. c(s_H), or None
        target = lambda_return(
            imagination.reward, imagination.next_value, gamma=self.gamma, lmbda=self.lmbda,
            continuation=None if cont is None else cont[:, :, 1:],
        )
        if cont is None:
            actor_loss = -target.mean(dim=(1, 2, 3))  # Eq. 20, one entry per agent
        else:
            # With a continuation head (DreamerV2): step tau counts with the probability that
            # the imagined episode is still running at s_tau, c(s_0) ... c(s_tau) (detached).
            alive = cont[:, :, :-1].detach().cumprod(dim=2)
            actor_loss = -(alive * target).mean(dim=(1, 2, 3))
        if self.return_norm:
            # Deviation (DreamerV3): divide the objective by max(1, S), S an EMA of the 5-95
            # percentile range of the targets, so the entropy weight does not depend on the
            # task's reward scale. Adam makes the rescaling itself invisible.
            with torch.no_grad():
                flat = target.detach().reshape(self.n_agents, -1).float()
                spread = flat.quantile(0.95, dim=1) - flat.quantile(0.05, dim=1)
                if self.training:
                    if bool(self.return_scale_init):
                        self.return_scale.lerp_(spread, 1.0 - self.return_decay)
                    else:
                        self.return_scale.copy_(spread)
                        self.return_scale_init.fill_(True)
            actor_loss = actor_loss / self.return_scale.clamp_min(1.0)
        if self.entropy_coef > 0:  # deviation: entropy bonus (docs/deviations.md)
            actor_loss = actor_loss - self.entropy_coef * imagination.entropy
        value = imagination.value
        value_loss = 0.5 * (value - target.detach()).pow(2)  # Eq. 21
        if cont is not None:
            value_loss = alive * value_loss
        value_loss = value_loss.mean(dim=(1, 2, 3))
        imagined_return = target[:, :, 0].detach().mean(dim=(1, 2))
        out = {}
        for k, r in enumerate(self.repeats):
            out[f"loss_actor_{r}"] = actor_loss[k]
            out[f"loss_value_{r}"] = value_loss[k]
            out[f"imagined_return_{r}"] = imagined_return[k]
            out[f"entropy_{r}"] = imagination.entropy[k].detach()
            if cont is not None:  # the chance an imagined episode runs to the horizon
                out[f"imagined_alive_{r}"] = cont[k].detach().prod(dim=-2).mean()
            if imagination.health is not None:
                for name, row in zip(HEALTH_METRICS, imagination.health):
                    out[f"{name}_{r}"] = row[k]
        return TensorDict(out, batch_size=[])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The losses of every agent, from the start latents of ``tensordict``.

        Raises:
            KeyError: the ``state`` or ``belief`` entry is missing (the message names the key
                and how to rename it).
            ValueError: their last dims are not the world model's ``state_dim`` /
                ``belief_dim``, or their batch shapes differ.
        """
        wm = self.world_model
        latents = {}
        for name, size in (("state", wm.state_dim), ("belief", wm.belief_dim)):
            key = getattr(self.tensor_keys, name)
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(
                    f"PruningActorsLoss: no {name} entry {key!r} in the input (keys: "
                    f"{sorted(map(str, tensordict.keys(True, True)))}); rename it with "
                    f"set_keys({name}=...)"
                )
            if value.shape[-1:] != (size,):
                raise ValueError(
                    f"{name} {key!r} must end in the world model's {name}_dim={size}, got "
                    f"shape {tuple(value.shape)}"
                )
            latents[name] = value
        if latents["state"].shape[:-1] != latents["belief"].shape[:-1]:
            raise ValueError(
                f"state and belief must share their batch shape, got "
                f"{tuple(latents['state'].shape)} and {tuple(latents['belief'].shape)}"
            )
        return self.losses(self.imagine(latents["state"], latents["belief"]))

    # ----------------------------------------------------------------------------------------
    def actor_parameters(self):
        """Parameters of all actors (one stacked tensor per layer)."""
        return self.actors.parameters()

    def value_parameters(self):
        """Parameters of all value networks."""
        return self.values.parameters()

    @torch.no_grad()
    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        """Clips each agent's actor and value gradients to ``max_norm`` separately.

        ``torch.nn.utils.clip_grad_norm_`` over the stacked tensors would couple the agents
        through one shared scale; here agent k's actor (and value) gradient norm is computed
        over its own slices only.

        Returns:
            ``[2, n_agents]`` gradient norms before clipping (actors, values).
        """
        norms = []
        for module in (self.actors, self.values):
            grads = [p.grad for p in module.parameters() if p.grad is not None]
            if not grads:
                norms.append(torch.zeros(self.n_agents))
                continue
            sq = sum(g.reshape(self.n_agents, -1).pow(2).sum(-1) for g in grads)
            norm = sq.sqrt()
            scale = (max_norm / (norm + 1e-6)).clamp(max=1.0)
            for g in grads:
                g.mul_(scale.reshape(-1, *([1] * (g.ndim - 1))))
            norms.append(norm)
        return torch.stack(norms)
