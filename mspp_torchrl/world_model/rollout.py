"""Rolling the RSSM prior forward from start latents: the one rollout loop of the package.

[`rollout`][mspp_torchrl.world_model.rollout.rollout] rolls H steps of the prior
``s_{t+1} ~ p(s | h_{t+1})``, ``h_{t+1} = GRU(h_t, s_t, a_t)`` from start latents and sums the
reward head's mean rewards with a per-step discount (each weighed by the probability that the
imagined episode has not ended before it, for a model with a continuation head), plus an
optional terminal value. Where the actions come from is the
caller's: a fixed ``[H, rows, A]`` sequence (the planner's candidates) or a function of the
step and the latent reached (a policy rolled out, e.g. the pruning agents of the planner's
iteration 0). A step is one of two implementations with the same maths:

* [`PriorStep`][mspp_torchrl.world_model.rollout.PriorStep]: the model's own ``prior_step`` and
  ``reward`` (any world model with those two methods, e.g. the true simulator of
  ``mspp_torchrl.diagnostics``), under autocast for ``precision="bf16"``;
* [`FusedRSSM`][mspp_torchrl.world_model.rollout.FusedRSSM]: the same weights and maths for a
  plain [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel] in fewer, fused tensor ops.

[`make_step`][mspp_torchrl.world_model.rollout.make_step] picks the fused one where the model
allows it. No gradients flow through a rollout (planning, not learning: the imagination of
``PruningActorsLoss`` is differentiable and has its own loop).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from mspp_torchrl.precision import autocast, check_precision, compute_dtype, maybe_compile

__all__ = ["FusedRSSM", "PriorStep", "StepFn", "make_step", "repeat_rows", "rollout"]

#: One transition of a rollout: ``(state, belief, action) -> (state, belief, reward [rows])``,
#: or ``(state, belief, reward, continuation [rows])`` for a model with a continuation head
#: (the probability that the episode goes on after the new latent).
StepFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, ...]]


def repeat_rows(x: torch.Tensor, count: int) -> torch.Tensor:
    """``[N, dim]`` -> ``[N * count, dim]``, each row repeated ``count`` times in place order.

    Row ``i * count + j`` is row ``i``: the layout of ``count`` candidates per start latent.

    Examples:
        >>> repeat_rows(torch.tensor([[1.0], [2.0]]), 3).flatten().tolist()
        [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]
    """
    n, dim = x.shape
    return x.unsqueeze(1).expand(n, count, dim).reshape(n * count, dim)


@torch.no_grad()
def rollout(
    step: StepFn,
    state: torch.Tensor,
    belief: torch.Tensor,
    horizon: int,
    act: torch.Tensor | Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor],
    *,
    discount: float = 1.0,
    value_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``sum_{t<H} discount^t r(s_{t+1}, h_{t+1})`` of one rollout per row (no gradients).

    With a step that returns continuations ``c_{t+1}`` (a model with a continuation head) the
    reward after step t is weighed by ``alive_t = c_1 ... c_t`` (the probability that the
    episode has not ended before it: the reward of the transition into a terminal latent is
    still earned), and a terminal value ``discount^H alive_H value_fn(s_H, h_H)`` is added
    when ``value_fn`` is given (``alive_H = 1`` without continuations).

    Args:
        step: the transition (from [`make_step`][mspp_torchrl.world_model.rollout.make_step]).
        state: start states ``[rows, state_dim]``.
        belief: start beliefs ``[rows, belief_dim]``.
        horizon: H, the number of steps.
        act: the actions, ``[H, rows, A]``, or ``act(t, state, belief) -> [rows, A]`` called
            at every step with the latent reached.
        discount: weight ``discount^t`` of the reward after step t.
        value_fn: optional terminal value ``value_fn(state, belief) -> [rows, 1]`` at the
            last latent.

    Returns:
        ``(total [rows], last_state, last_belief)``.

    Examples:
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
        ...                     hidden_dim=8, embedding_dim=8)
        >>> s0, h0, a = torch.zeros(5, 2), torch.zeros(5, 4), torch.rand(3, 5, 1)
        >>> total, s, h = rollout(make_step(wm, sample=False), s0, h0, 3, a)
        >>> ref, state, belief = 0, s0, h0
        >>> for t in range(3):
        ...     _, _, state, belief = wm.prior_step(state, belief, a[t], torch.zeros(5, 2))
        ...     ref = ref + wm.reward(state, belief)[:, 0]
        >>> torch.allclose(total, ref.detach(), atol=1e-5), s.shape
        (True, torch.Size([5, 2]))
    """
    total = state.new_zeros(state.shape[0])
    weight = 1.0
    alive = None  # c_1 ... c_t: stays None for a model without continuations
    for t in range(horizon):
        action = act[t] if isinstance(act, torch.Tensor) else act(t, state, belief)
        state, belief, reward, *cont = step(state, belief, action)
        if alive is None:
            total.add_(reward, alpha=weight)
        else:
            total.addcmul_(alive, reward, value=weight)
        if cont:
            alive = cont[0].clone() if alive is None else alive.mul_(cont[0])
        weight *= discount
    if value_fn is not None:
        value = value_fn(state, belief).reshape(-1).to(total.dtype)
        total = total + discount**horizon * (value if alive is None else alive * value)
    return total, state, belief


def make_step(world_model: nn.Module, *, sample: bool, fused: bool | None = None,
              precision: str = "fp32", compile: bool = False) -> StepFn:
    """The rollout step of ``world_model``: fused where possible (``fused=None``).

    Steps are for planning: call them under ``torch.no_grad()`` (as
    [`rollout`][mspp_torchrl.world_model.rollout.rollout] does; the fused step works in place).

    Args:
        world_model: a model with ``prior_step(state, belief, action, noise)`` and
            ``reward(state, belief)``.
        sample: sample the prior transitions (else follow the prior mean).
        fused: ``None``: [`FusedRSSM`][mspp_torchrl.world_model.rollout.FusedRSSM] when the
            model is a plain ``RSSMWorldModel``, else
            [`PriorStep`][mspp_torchrl.world_model.rollout.PriorStep]; ``False``: always
            ``PriorStep``; ``True``: ``FusedRSSM`` or a ``ValueError``.
        precision: ``"fp32"`` or ``"bf16"``.
        compile: compile the fused step.

    Examples:
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
        ...                     hidden_dim=8, embedding_dim=8)
        >>> step = make_step(wm, sample=True)  # fused: runs under torch.no_grad()
        >>> with torch.no_grad():
        ...     s, h, r = step(torch.zeros(5, 2), torch.zeros(5, 4), torch.zeros(5, 1))
        >>> s.shape, h.shape, r.shape
        (torch.Size([5, 2]), torch.Size([5, 4]), torch.Size([5]))
    """
    model = None if fused is False else FusedRSSM.from_world_model(
        world_model, precision=precision, compile=compile)
    if fused and model is None:
        raise ValueError(
            f"fused={fused!r}: needs a plain RSSMWorldModel, got {type(world_model).__name__}")
    if model is not None:
        return model.step_fn(sample=sample)
    return PriorStep(world_model, precision=precision).step_fn(sample=sample)


class PriorStep:
    """One rollout step through the model's own ``prior_step`` and ``reward``.

    Under autocast for ``precision="bf16"``; the latents and rewards it returns are float32
    (float64 stays float64: the true simulator of ``mspp_torchrl.diagnostics``). A model with a
    continuation head (``continuation(state, belief)`` not ``None``) also returns the
    continuation of each new latent.

    Args:
        world_model: a model with ``prior_step(state, belief, action, noise)`` and
            ``reward(state, belief)``, optionally ``continuation(state, belief)``.
        precision: ``"fp32"`` or ``"bf16"``.

    Examples:
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
        ...                     hidden_dim=8, embedding_dim=8)
        >>> step = PriorStep(wm).step_fn(sample=False)
        >>> s, h, r = step(torch.zeros(2, 2), torch.zeros(2, 4), torch.ones(2, 1))
        >>> bool(torch.allclose(r, wm.reward(s, h).detach()[:, 0]))
        True
    """

    def __init__(self, world_model: nn.Module, *, precision: str = "fp32"):
        self.world_model = world_model
        self.precision = check_precision(precision)

    def step_fn(self, *, sample: bool) -> StepFn:
        """The step; ``sample=False`` follows the prior mean (zero state noise)."""
        wm, precision = self.world_model, self.precision
        continues = getattr(wm, "continue_head", None) is not None

        def step(state, belief, action):
            # s_{t+1} ~ p(s | s_t, a_t) (prior_step draws the noise when it is None); then the
            # reward head's mean. Latents and rewards keep their full precision.
            noise = None if sample else torch.zeros_like(state)
            with autocast(precision, state.device):
                _, _, state, belief = wm.prior_step(state, belief, action, noise)
                state, belief = _full(state), _full(belief)
                reward = _full(wm.reward(state, belief)).reshape(-1)
                if not continues:
                    return state, belief, reward
                return state, belief, reward, _full(wm.continuation(state, belief)).reshape(-1)

        return step


def _full(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32 when autocast made it a half type; float32/float64 kept as they are."""
    return x.float() if x.dtype in (torch.bfloat16, torch.float16) else x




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
    expected layout
    ([`from_world_model`][mspp_torchrl.world_model.rollout.FusedRSSM.from_world_model]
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
        if wm.continue_head is not None and (
            not isinstance(getattr(wm.continue_head, "net", None), nn.Sequential)
            or _linears(wm.continue_head.net) is None
        ):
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

    def continue_weights(self) -> tuple[torch.Tensor, ...] | None:
        """The continuation head's ``(bias, weight^T)`` pairs in the compute dtype, ``None``
        for a model without one."""
        head = self.world_model.continue_head
        if head is None:
            return None
        dtype = compute_dtype(self.precision)
        return tuple(w.to(dtype) for layer in _linears(head.net)
                     for w in (layer.bias, layer.weight.t()))

    def step_fn(self, *, sample: bool) -> StepFn:
        """The fused step, with the model's weights read (or cast, for bf16) once, now.

        The state noise is drawn outside the (possibly compiled) step, as ``RSSMPrior``'s
        ``randn_like`` draws it, so a sampled fused rollout draws what ``prior_step`` draws
        under the same seed.
        """
        scale_lb = self.world_model.prior.rnn_to_prior_projector[3].scale_lb
        sdim = self.world_model.state_dim
        weights = self.weights(sdim)
        cont = self.continue_weights()

        def step(state, belief, action):
            noise = torch.randn(state.shape[0], sdim, dtype=state.dtype,
                                device=state.device) if sample else None
            out = self._step(state, belief, action, noise, weights, scale_lb)
            if cont is None:
                return out
            state, belief, reward = out
            logit = _mlp(torch.cat([state, belief], -1), cont)
            return state, belief, reward, logit.sigmoid_().view(-1)

        return step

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
        horizon, n, cands, adim = actions.shape
        total, state, belief = rollout(
            self.step_fn(sample=sample), repeat_rows(s0, cands), repeat_rows(h0, cands),
            horizon, actions.reshape(horizon, n * cands, adim), discount=discount)
        return (total, state, belief) if keep_last else (total, None, None)


def _fused_step(state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor,
                noise: torch.Tensor | None, weights: tuple[torch.Tensor, ...],
                scale_lb: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of [`FusedRSSM.rollout`][mspp_torchrl.world_model.rollout.FusedRSSM.rollout]:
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
    return state, belief, _mlp(torch.cat([state, belief], -1), reward).view(-1)


def _mlp(z: torch.Tensor, layers: tuple[torch.Tensor, ...] | list[torch.Tensor]) -> torch.Tensor:
    """A Linear-ELU-...-Linear head on ``z`` from its ``(bias, weight^T)`` pairs (products in
    the weights' dtype, the output float32)."""
    dtype = layers[1].dtype
    for i in range(0, len(layers) - 2, 2):
        z = _fast_elu(torch.addmm(layers[i], z.to(dtype), layers[i + 1]).float())
    return torch.addmm(layers[-2], z.to(dtype), layers[-1]).float()


