"""Benchmark: MSPP's four-agent actor-critic update against TorchRL's one-actor Dreamer update.

One run, the same world-model weights and the same start states for every variant, H = 15,
paper sizes (state 30, belief 200, hidden 200; actor and value MLPs 3 x 200, ELU):

- ``ours4``: [`PruningActorsLoss`][mspp_torchrl.objectives.PruningActorsLoss] with repeats (1, 2, 3,
  4): forward, one backward of the summed losses, per-agent grad clip (100), Adam steps
  (lr 8e-5, eps 1e-7) for the stacked actors and the stacked values. Only the deciding
  actors run at each imagined step (15 + 8 + 5 + 4 = 32 actor evaluations, not 60).
- ``ours1``: the same with ``repeats=(1,)``.
- ``torchrl1``: TorchRL's ``DreamerActorLoss`` + ``DreamerValueLoss`` for ONE actor, built as
  TorchRL's Dreamer example builds them (``DreamerEnv`` over a ``WorldModelWrapper`` of the
  ``RSSMPrior`` and a reward MLP, ``DreamerActor`` in a ``ProbabilisticTensorDictSequential``
  with ``TanhNormal``, value MLP, ``make_value_estimator(gamma=0.99, lmbda=0.95)``) and updated
  as the example's training loop does (actor forward/backward/clip/Adam, then value
  forward/backward/clip/Adam). The env's prior *is* our world model's ``RSSMPrior`` and its
  reward module *is* our ``reward_head``, so both sides do the same dynamics work.

Ratios (targets): (a) ``ours4 / torchrl1`` (<= 2.0x: each agent at half TorchRL's cost),
(b) ``ours4 / ours1`` (<= 1.6x). Next to each, the ratio of GEMM work (multiply-accumulates of
forward + backward, counted from the modules' weights, see `work_model`): four agents imagine
four times as much, so at equal efficiency both ratios sit at that work ratio (3.59x with only
the deciding actors; 4.0x when every actor runs at every step, ``ours4_all``).

The variants are interleaved (ABCABC..., order rotated every round) so a change of load on a
shared machine hits all of them alike; each figure is the median over the timed rounds
(``--repeats`` at most, fewer -- but >= 3 -- once ``--budget`` is used up) after ``--warmup``
untimed calls per variant. Options:

- ``--floor``: times ours1/ours4 on 8 start states (batch-independent overhead) and reports
  the ratio (b) that scaling the batch-proportional part by the work ratio implies, and what
  fixed-cost share 1.6x would need.
- ``--profile``: ``torch.profiler`` tables of ours4 at the largest size (self CPU, by op and by
  op + input shape) and the phase split (imagine / losses / backward / clip + Adam).
- ``--variants``: more variants: ``ours4_all`` (every actor at every step: the library before
  only the deciding actors ran), ``ours4_stepwise`` (a prototype, defined here: only the
  losses' inputs kept, no ``Imagination``, no metrics), the library's ``precision="bf16"``
  (``ours4_bf16``, ``ours1_bf16``) and ``compile=True`` (``ours4_compile``,
  ``ours4_bf16_compile``), and TorchRL's update under the same CPU bf16 autocast
  (``torchrl1_bf16``, so the ratios can also be read like for like).
- ``--malloc-no-mmap``: glibc ``mallopt`` so big tensors reuse heap pages (both sides).
- ``--device``: the torch device (default ``cpu``; CUDA timings synchronise after each call).

Usage::

    python benchmarks/bench_actors.py                      # 800 and 2500 start states
    python benchmarks/bench_actors.py --sizes 2500 --repeats 9 --json out.json
    python benchmarks/bench_actors.py --threads 1 --floor --profile \\
        --variants ours4_all ours4_bf16 torchrl1_bf16
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import tensordict
import torch
import torchrl
from tensordict import TensorDict
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from torch.nn.utils import clip_grad_norm_
from torch.profiler import ProfilerActivity, profile, record_function
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import DreamerEnv
from torchrl.modules import MLP, DreamerActor, TanhNormal, WorldModelWrapper
from torchrl.objectives import DreamerActorLoss, DreamerValueLoss
from torchrl.objectives.utils import hold_out_net

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mspp_torchrl.functional import lambda_return  # noqa: E402
from mspp_torchrl.objectives.pruning import (  # noqa: E402
    SATURATION,
    Imagination,
    PruningActorsLoss,
    squashed_entropy,
)
from mspp_torchrl.precision import cpu_features, cpu_line  # noqa: E402
from mspp_torchrl.world_model.rssm import RSSMWorldModel  # noqa: E402

HORIZON = 15
GAMMA, LMBDA = 0.99, 0.95
LR, EPS, CLIP = 8e-5, 1e-7, 100.0
SEQ_LEN = 50  # L of a training batch; B = N / L


# ----------------------------------------------------------------------------------------------
# Shared inputs
def make_world_model(action_dim: int, seed: int, device: str = "cpu") -> RSSMWorldModel:
    """Paper-size RSSM (state 30, belief 200, hidden 200); only prior + reward head are used."""
    torch.manual_seed(seed)
    return RSSMWorldModel(obs_shape=(5,), action_dim=action_dim).to(device)


@torch.no_grad()
def make_start_states(wm: RSSMWorldModel, n: int, seed: int) -> TensorDict:
    """Posterior latents of a random [B, L] batch (flattened, first n) as imagination starts."""
    gen = torch.Generator().manual_seed(seed)
    batch = math.ceil(n / SEQ_LEN)
    device = next(wm.parameters()).device
    obs = torch.randn(batch, SEQ_LEN + 1, *wm.obs_shape, generator=gen).to(device)
    action = (torch.rand(batch, SEQ_LEN, wm.action_dim, generator=gen) * 2 - 1).to(device)
    post = wm.observe(wm.encode(obs), action)
    state = post.state.reshape(-1, wm.state_dim)[:n].contiguous()
    belief = post.belief.reshape(-1, wm.belief_dim)[:n].contiguous()
    return TensorDict({"state": state, "belief": belief}, batch_size=[n], device=device)


def _autocast(bf16: bool, device: torch.device | str = "cpu"):
    """bf16 autocast (CPU: AMX/AVX-512 bf16 GEMMs) when asked, else a no-op context."""
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16)


def _sync(device: torch.device) -> None:
    """Waits for the device's queued work (CUDA) so a timing covers it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# ----------------------------------------------------------------------------------------------
# Our side
class OursUpdate:
    """One actor-critic update of all agents of a `PruningActorsLoss`."""

    def __init__(self, loss: PruningActorsLoss, *, bf16: bool = False):
        self.loss = loss
        self.bf16 = bf16
        self.device = next(loss.parameters()).device
        self.actor_opt = torch.optim.Adam(loss.actor_parameters(), lr=LR, eps=EPS)
        self.value_opt = torch.optim.Adam(loss.value_parameters(), lr=LR, eps=EPS)

    def forward_losses(self, start: TensorDict) -> TensorDict:
        with _autocast(self.bf16, self.device):
            return self._forward_losses(start)

    def _forward_losses(self, start: TensorDict) -> TensorDict:
        fused = getattr(self.loss, "fused", None)
        if fused is not None:  # prototypes that imagine and score in one pass
            with record_function("ours/imagine+losses"):
                return fused(start["state"], start["belief"])
        with record_function("ours/imagine"):
            imag = self.loss.imagine(start["state"], start["belief"])
        with record_function("ours/losses"):
            return self.loss.losses(imag)

    def __call__(self, start: TensorDict) -> None:
        self.actor_opt.zero_grad(set_to_none=True)
        self.value_opt.zero_grad(set_to_none=True)
        out = self.forward_losses(start)
        total = sum(v.float() for k, v in out.items() if k.startswith("loss_"))
        with record_function("ours/backward"):
            total.backward()
        with record_function("ours/clip+adam"):
            self.loss.clip_grad_norm_(CLIP)
            self.actor_opt.step()
            self.value_opt.step()
        _sync(self.device)


class AllActorsLoss(PruningActorsLoss):
    """``PruningActorsLoss.imagine`` as it was before only the deciding actors ran.

    Every actor runs at every imagined step (60 actor evaluations for repeats 1-4, H = 15, of
    which 32 are used) and the outputs of the agents that repeat are discarded with
    ``torch.where`` (their backward still runs, on zero gradients). Same maths, same noise
    layout: with the same noise its losses, metrics and gradients equal the library's (to
    float rounding). Timed as ``ours4_all``: the "before" of the deciding-actors change.
    """

    def imagine(self, state, belief, *, action_noise=None, prior_noise=None) -> Imagination:
        wm = self.world_model
        n, horizon = self.n_agents, self.horizon
        s = state.detach().reshape(1, -1, wm.state_dim).expand(n, -1, -1).contiguous()
        h = belief.detach().reshape(1, -1, wm.belief_dim).expand(n, -1, -1).contiguous()
        num, dev = s.shape[1], s.device
        if action_noise is None:
            action_noise = torch.randn(n, num, horizon, wm.action_dim, device=dev)
        if prior_noise is None:
            prior_noise = torch.randn(n, num, horizon, wm.state_dim, device=dev)
        decision = self.decision.to(dev)
        states, beliefs, actions, rewards, next_values, values = [s], [h], [], [], [], []
        entropy, health = torch.zeros(n, device=dev), torch.zeros(4, n, device=dev)
        action = s.new_zeros(n, num, wm.action_dim)
        with hold_out_net(wm):
            for tau in range(horizon):
                loc, scale = self.actors(s, h, agent_dim=True)
                u = loc + scale * action_noise[:, :, tau]
                new = torch.tanh(u)
                decide = decision[:, tau]
                action = torch.where(decide.view(n, 1, 1), new, action)
                with torch.set_grad_enabled(torch.is_grad_enabled() and self.entropy_coef > 0):
                    ent = squashed_entropy(loc, scale, u).mean(-1)
                entropy = entropy + torch.where(decide, ent, torch.zeros_like(ent))
                with torch.no_grad():
                    step = torch.stack([
                        loc.mean((1, 2)), scale.mean((1, 2)), new.abs().mean((1, 2)),
                        (new.abs() > SATURATION).float().mean((1, 2)),
                    ])
                    health += torch.where(decide, step, torch.zeros_like(step))
                values.append(self.values(s.detach(), h.detach(), agent_dim=True))
                _, _, s, h = wm.prior_step(s, h, action, prior_noise[:, :, tau])
                rewards.append(wm.reward(s, h))
                with hold_out_net(self.values):
                    next_values.append(self.values(s, h, agent_dim=True))
                states.append(s)
                beliefs.append(h)
                actions.append(action)
        count = self.decision.sum(-1).to(entropy.dtype)
        return Imagination(
            torch.stack(states, dim=-2),
            torch.stack(beliefs, dim=-2),
            torch.stack(actions, dim=-2),
            torch.stack(rewards, dim=-2),
            torch.stack(next_values, dim=-2),
            torch.stack(values, dim=-2),
            self.decision,
            entropy / count,
            health / count,
        )


class StepwiseHeadsLoss(PruningActorsLoss):
    """Prototype: only the deciding actors *and* only what the losses need (no ``Imagination``).

    ``PruningActorsLoss`` keeps s_0..s_H, the beliefs and the
    actions of every step, stacks them into the ``Imagination`` and computes the entropy and
    ``imagined_return`` metrics. Here only what the losses need is kept: per step the reward,
    the held-out value of the next latent and the value of the detached current latent, each
    ``[n, N, .]``, stacked once for the TD(lambda) targets. The maths of the losses is
    unchanged (same targets, same losses; with the same noise they equal the library's), the
    metrics are not computed.
    """

    def fused(self, state, belief, *, action_noise=None, prior_noise=None) -> TensorDict:
        wm = self.world_model
        n, horizon = self.n_agents, self.horizon
        s = state.detach().reshape(1, -1, wm.state_dim).expand(n, -1, -1).contiguous()
        h = belief.detach().reshape(1, -1, wm.belief_dim).expand(n, -1, -1).contiguous()
        num = s.shape[1]
        if action_noise is None:
            action_noise = torch.randn(n, num, horizon, wm.action_dim, device=s.device)
        if prior_noise is None:
            prior_noise = torch.randn(n, num, horizon, wm.state_dim, device=s.device)
        deciders = [torch.nonzero(self.decision[:, t]).flatten().to(s.device)
                    for t in range(horizon)]
        action = s.new_zeros(n, num, wm.action_dim)
        rewards, next_values, values = [], [], []
        with hold_out_net(wm):
            for tau in range(horizon):
                # Value regression input: s_tau detached (weights trained).
                values.append(self.values(s.detach(), h.detach(), agent_dim=True))
                idx = deciders[tau]
                full = idx.numel() == n
                loc, scale = self.actors(
                    s if full else s.index_select(0, idx),
                    h if full else h.index_select(0, idx),
                    agent_dim=True,
                    agents=None if full else idx,
                )
                noise = action_noise[:, :, tau] if full else action_noise[idx, :, tau]
                new = torch.tanh(loc + scale * noise)
                action = new if full else action.index_copy(0, idx, new)
                _, _, s, h = wm.prior_step(s, h, action, prior_noise[:, :, tau])
                rewards.append(wm.reward(s, h))
                with hold_out_net(self.values):
                    next_values.append(self.values(s, h, agent_dim=True))
        reward = torch.stack(rewards, dim=-2)
        next_value = torch.stack(next_values, dim=-2)
        value = torch.stack(values, dim=-2)
        target = lambda_return(reward, next_value, gamma=self.gamma, lmbda=self.lmbda)
        actor_loss = -target.mean(dim=(1, 2, 3))
        value_loss = (0.5 * (value - target.detach()).pow(2)).mean(dim=(1, 2, 3))
        out = {}
        for k, r in enumerate(self.repeats):
            out[f"loss_actor_{r}"] = actor_loss[k]
            out[f"loss_value_{r}"] = value_loss[k]
        return TensorDict(out, batch_size=[])


# ----------------------------------------------------------------------------------------------
# TorchRL's side
class TorchRLUpdate:
    """One actor + value update with TorchRL's Dreamer losses (one actor), example-style."""

    def __init__(self, wm: RSSMWorldModel, seed: int, *, bf16: bool = False):
        self.bf16 = bf16
        self.device = device = next(wm.parameters()).device
        a_dim = wm.action_dim
        transition = TensorDictSequential(
            TensorDictModule(
                wm.prior,
                in_keys=["state", "belief", "action"],
                out_keys=["prior_mean", "prior_std", "state", "belief"],
            )
        )
        # Our reward head is the mean of the unit-variance reward model; the example wraps the
        # MLP in an IndependentNormal that *samples* under ExplorationType.RANDOM (pitfall 2).
        # Reading the mean costs the same MLP; the sample would add one randn per step.
        reward = TensorDictModule(wm.reward_head, in_keys=["state", "belief"], out_keys=["reward"])
        env = DreamerEnv(
            world_model=WorldModelWrapper(transition, reward),
            prior_shape=torch.Size([wm.state_dim]),
            belief_shape=torch.Size([wm.belief_dim]),
            device=device,
        )
        env.action_spec = Bounded(-1.0, 1.0, shape=(a_dim,), device=device)
        env.observation_spec = Composite(
            state=Unbounded(shape=(wm.state_dim,), device=device),
            belief=Unbounded(shape=(wm.belief_dim,), device=device), device=device,
        )
        env.state_spec = Composite(
            state=Unbounded(shape=(wm.state_dim,), device=device),
            belief=Unbounded(shape=(wm.belief_dim,), device=device), device=device,
        )
        env.reward_spec = Unbounded(shape=(1,), device=device)
        self.env = env

        torch.manual_seed(seed)
        self.actor = ProbabilisticTensorDictSequential(
            TensorDictModule(
                DreamerActor(out_features=a_dim, depth=3, num_cells=wm.hidden_dim),
                in_keys=["state", "belief"],
                out_keys=["loc", "scale"],
            ),
            ProbabilisticTensorDictModule(
                in_keys=["loc", "scale"],
                out_keys=["action"],
                default_interaction_type=InteractionType.RANDOM,
                distribution_class=TanhNormal,
                distribution_kwargs={"tanh_loc": True},
            ),
        ).to(device)
        # Value: the example's 3 x hidden ELU MLP; its mean (see the reward comment).
        self.value = TensorDictModule(
            MLP(out_features=1, depth=3, num_cells=wm.hidden_dim, activation_class=torch.nn.ELU),
            in_keys=["state", "belief"],
            out_keys=["state_value"],
        ).to(device)
        with torch.no_grad():  # materialise lazy layers
            probe = TensorDict(
                {"state": torch.zeros(2, wm.state_dim), "belief": torch.zeros(2, wm.belief_dim)},
                [2], device=device,
            )
            self.actor(probe.clone())
            self.value(probe.clone())
        self.actor_loss = DreamerActorLoss(
            self.actor, self.value, env, imagination_horizon=HORIZON, discount_loss=True
        )
        self.actor_loss.make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
        self.value_loss = DreamerValueLoss(self.value, discount_loss=True, gamma=GAMMA)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=LR, eps=EPS)
        self.value_opt = torch.optim.Adam(self.value.parameters(), lr=LR, eps=EPS)

    def __call__(self, start: TensorDict) -> None:
        with record_function("torchrl/actor"):
            with _autocast(self.bf16, self.device):
                actor_td, fake_data = self.actor_loss(start)
            self.actor_opt.zero_grad(set_to_none=True)
            actor_td["loss_actor"].backward()
            clip_grad_norm_(self.actor.parameters(), CLIP)
            self.actor_opt.step()
        with record_function("torchrl/value"):
            with _autocast(self.bf16, self.device):
                value_td, _ = self.value_loss(fake_data)
            self.value_opt.zero_grad(set_to_none=True)
            value_td["loss_value"].backward()
            clip_grad_norm_(self.value.parameters(), CLIP)
            self.value_opt.step()
        _sync(self.device)


def _ours(cls, repeats, bf16=False, **library):
    """A builder of our update: ``cls`` with ``repeats``; ``library`` are its own keyword
    arguments (``precision``, ``compile``); ``bf16`` wraps a prototype in CPU autocast."""
    return lambda wm, seed: OursUpdate(
        cls(wm, repeats=repeats, horizon=HORIZON, **library).to(next(wm.parameters()).device),
        bf16=bf16)


_ALL4 = (1, 2, 3, 4)
_DECISIONS4 = sum(math.ceil(HORIZON / r) for r in _ALL4)  # 15 + 8 + 5 + 4 = 32
# name -> (builder(world_model, seed), number of agents, actor evaluations per start state)
VARIANTS: dict[str, tuple[Callable, int, int]] = {
    "ours4": (_ours(PruningActorsLoss, _ALL4), 4, _DECISIONS4),
    "ours1": (_ours(PruningActorsLoss, (1,)), 1, HORIZON),
    "torchrl1": (lambda wm, seed: TorchRLUpdate(wm, seed), 1, HORIZON),
}
PROTOTYPES: dict[str, tuple[Callable, int, int]] = {
    "ours4_all": (_ours(AllActorsLoss, _ALL4), 4, 4 * HORIZON),
    "ours4_stepwise": (_ours(StepwiseHeadsLoss, _ALL4), 4, _DECISIONS4),
    "ours4_bf16": (_ours(PruningActorsLoss, _ALL4, precision="bf16"), 4, _DECISIONS4),
    "ours4_compile": (_ours(PruningActorsLoss, _ALL4, compile=True), 4, _DECISIONS4),
    "ours4_bf16_compile": (_ours(PruningActorsLoss, _ALL4, precision="bf16", compile=True), 4,
                           _DECISIONS4),
    "ours4_stepwise_bf16": (_ours(StepwiseHeadsLoss, _ALL4, bf16=True), 4, _DECISIONS4),
    "ours1_bf16": (_ours(PruningActorsLoss, (1,), precision="bf16"), 1, HORIZON),
    "torchrl1_bf16": (lambda wm, seed: TorchRLUpdate(wm, seed, bf16=True), 1, HORIZON),
}
# Which variant each prototype is compared with besides torchrl1 / ours1.
_BASELINE = {"ours4_bf16": "ours4", "ours4_stepwise_bf16": "ours4_stepwise",
             "ours1_bf16": "ours1", "torchrl1_bf16": "torchrl1", "ours4_compile": "ours4",
             "ours4_bf16_compile": "ours4_bf16", "ours4_all": "ours4"}


# ----------------------------------------------------------------------------------------------
# Work model
def _linear_macs(module: torch.nn.Module) -> int:
    """Multiply-accumulates per input row of all Linear / GRUCell weights in ``module``."""
    macs = 0
    for m in module.modules():
        if isinstance(m, torch.nn.Linear):
            macs += m.in_features * m.out_features
        elif isinstance(m, torch.nn.GRUCell):
            macs += 3 * m.hidden_size * (m.input_size + m.hidden_size)
    return macs


def work_model(wm: RSSMWorldModel, loss: PruningActorsLoss) -> dict[str, int]:
    """GEMM multiply-accumulates per start state and imagined step, per agent.

    Forward: actor A, prior P, reward R, value V twice (targets on s_1..s_H, regression on
    s_0..s_{H-1}). Backward: input grads through the frozen value (V), reward (R) and prior
    (P); actor weight + input grads (2A); regression weight grads + input grads above the
    first layer (2V - V_1). The actor term is per *evaluation*; see ``actor_evals``.
    """
    actor = sum(w[0].numel() for w in loss.actors.net.weights)
    value = sum(w[0].numel() for w in loss.values.net.weights)
    value_first = loss.values.net.weights[0][0].numel()
    prior = _linear_macs(wm.prior)
    reward = _linear_macs(wm.reward_head)
    return {
        "actor_fwd_bwd": 3 * actor,
        "prior_fwd_bwd": 2 * prior,
        "reward_fwd_bwd": 2 * reward,
        "value_fwd_bwd": 2 * value + value + 2 * value - value_first,
    }


def macs_per_update(model: dict[str, int], n_agents: int, actor_evals: int, n: int) -> int:
    """Total GEMM MACs of one update of ``n_agents`` agents on ``n`` start states."""
    rest = model["prior_fwd_bwd"] + model["reward_fwd_bwd"] + model["value_fwd_bwd"]
    return n * (n_agents * HORIZON * rest + actor_evals * model["actor_fwd_bwd"])


# ----------------------------------------------------------------------------------------------
# Timing
def interleaved(
    variants: dict[str, Callable[[], None]], warmup: int, repeats: int, budget_s: float,
    min_repeats: int = 3,
) -> dict[str, list[float]]:
    """Warm up each variant, then time rounds of all variants, rotating the order each round.

    Stops after ``repeats`` rounds, or earlier (but not before ``min_repeats``) once the rounds
    have used ``budget_s`` seconds.
    """
    names = list(variants)
    for name in names:
        for _ in range(warmup):
            variants[name]()
    times: dict[str, list[float]] = {name: [] for name in names}
    t0 = time.perf_counter()
    for r in range(repeats):
        if r >= min_repeats and time.perf_counter() - t0 > budget_s:
            break
        order = names[r % len(names):] + names[: r % len(names)]
        for name in order:
            t = time.perf_counter()
            variants[name]()
            times[name].append(time.perf_counter() - t)
    return times


def summarise(ts: list[float]) -> dict:
    return {
        "median_s": statistics.median(ts),
        "min_s": min(ts),
        "max_s": max(ts),
        "n": len(ts),
        "times_s": ts,
    }


def profile_table(fn: Callable[[], None], rows: int) -> tuple[str, str]:
    """Self-CPU ``key_averages`` tables of one call: by op, and by op and input shape."""
    fn()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        fn()
    by_op = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)
    by_shape = prof.key_averages(group_by_input_shape=True).table(
        sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=28,
        max_shapes_column_width=80,
    )
    return by_op, by_shape


def phase_split(fn: Callable[[], None], repeats: int) -> dict[str, float]:
    """Median CPU time of each labelled phase of ``OursUpdate`` (profiled calls)."""
    out: dict[str, list[float]] = {}
    for _ in range(repeats):
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            fn()
        for e in prof.key_averages():
            if e.key.startswith("ours/"):
                out.setdefault(e.key, []).append(e.cpu_time_total / 1e6)
    return {k: statistics.median(v) for k, v in out.items()}


def malloc_no_mmap() -> bool:
    """Keeps glibc from serving (and returning) big blocks with mmap: ``mallopt`` at runtime.

    glibc serves blocks above its mmap threshold (dynamic, at most 32 MB) with a fresh
    ``mmap`` and unmaps them on free, so every such tensor page-faults all its pages in again.
    ``M_MMAP_MAX = 0`` puts every block on the heap and a huge ``M_TRIM_THRESHOLD`` keeps
    freed heap memory mapped for reuse. Same effect as ``MALLOC_MMAP_MAX_=0
    MALLOC_TRIM_THRESHOLD_=<big>`` in the environment.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_max = -1, -4
    return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 1 << 36))


def loadavg() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def fmt_ratio(num: float, den: float) -> str:
    return f"{num:.3f} s / {den:.3f} s = {num / den:.2f}x"


# ----------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[800, 2500],
                   help="numbers of start states B*L (default: 800 2500)")
    p.add_argument("--repeats", type=int, default=7, help="timed rounds per size (at most)")
    p.add_argument("--warmup", type=int, default=1, help="untimed calls per variant and size")
    p.add_argument("--budget", type=float, default=120.0,
                   help="seconds of timed rounds over all sizes; rounds stop early (>= 3) past "
                        "each size's share, weighted by size")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    p.add_argument("--action-dim", type=int, default=6, help="action size (6: cheetah/walker)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", nargs="*", default=[], choices=sorted(PROTOTYPES),
                   help="also time these variants (the all-actors path, a prototype, bf16, "
                        "compile)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:<n>)")
    p.add_argument("--floor", action="store_true",
                   help="also time ours1/ours4 on 8 start states (batch-independent overhead) "
                        "and report the ratio (b) that 4x the batch work implies")
    p.add_argument("--profile", action="store_true",
                   help="print torch.profiler tables (self CPU) of ours4 at the largest size "
                        "and the phase split of ours1 / ours4")
    p.add_argument("--malloc-no-mmap", action="store_true",
                   help="mallopt(M_MMAP_MAX=0, M_TRIM_THRESHOLD=64 GiB) before timing: big "
                        "tensors reuse heap pages instead of fresh page-faulting mmaps")
    p.add_argument("--profile-variants", nargs="+", default=["ours4"], metavar="NAME",
                   help="the variants whose profiler tables --profile prints (default ours4)")
    p.add_argument("--rows", type=int, default=25, help="rows of the profiler tables")
    p.add_argument("--json", type=Path, default=None, help="write every figure to this file")
    args = p.parse_args(argv)
    cli_args = list(argv) if argv is not None else sys.argv[1:]

    torch.set_num_threads(args.threads)
    malloc_tuned = malloc_no_mmap() if args.malloc_no_mmap else False
    t_start = time.perf_counter()
    result: dict = {
        "command": " ".join(["python", "benchmarks/bench_actors.py", *cli_args]),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "python": platform.python_version(),
        "threads": torch.get_num_threads(),
        "device": args.device,
        "interop_threads": torch.get_num_interop_threads(),
        "cpu_count": os.cpu_count(),
        "cpu": cpu_features(),
        "malloc_no_mmap": malloc_tuned,
        "malloc_env": {k: v for k, v in os.environ.items() if k.startswith("MALLOC_")
                       or k == "GLIBC_TUNABLES"},
        "horizon": HORIZON,
        "sizes": {"state": 30, "belief": 200, "hidden": 200, "actor": "3x200",
                  "value": "3x200", "action": args.action_dim},
        "optim": {"lr": LR, "eps": EPS, "grad_clip": CLIP},
        "warmup": args.warmup,
        "repeats": args.repeats,
        "budget_s": args.budget,
        "loadavg_start": loadavg(),
        "runs": {},
    }
    print(f"torch {torch.__version__}, torchrl {torchrl.__version__}, tensordict "
          f"{tensordict.__version__}, threads {torch.get_num_threads()}, H = {HORIZON}, "
          f"malloc_no_mmap {malloc_tuned}, load {result['loadavg_start']}")
    print(cpu_line(result["cpu"]))

    wm = make_world_model(args.action_dim, args.seed, args.device)
    specs = dict(VARIANTS)
    specs.update({name: PROTOTYPES[name] for name in args.variants})
    updates = {}
    for name, (build, _, _) in specs.items():
        torch.manual_seed(args.seed + 1)  # same initial actor/value weights for our variants
        updates[name] = build(wm, args.seed + 2)
    model = work_model(wm, updates["ours1"].loss)
    result["work_model_macs_per_state_step"] = model

    total_size = sum(args.sizes)
    for n in args.sizes:
        start = make_start_states(wm, n, args.seed + 3)
        calls = {name: (lambda u=u, s=start: u(s)) for name, u in updates.items()}
        times = interleaved(calls, args.warmup, args.repeats, args.budget * n / total_size)
        run: dict = {name: summarise(ts) for name, ts in times.items()}
        med = {name: run[name]["median_s"] for name in updates}
        gmacs = {name: macs_per_update(model, k, evals, n) / 1e9
                 for name, (_, k, evals) in specs.items()}
        ratios = {
            "a_ours4_over_torchrl1": med["ours4"] / med["torchrl1"],
            "b_ours4_over_ours1": med["ours4"] / med["ours1"],
            "torchrl1_over_ours1": med["torchrl1"] / med["ours1"],
            "work_a_ours4_over_torchrl1": gmacs["ours4"] / gmacs["torchrl1"],
            "work_b_ours4_over_ours1": gmacs["ours4"] / gmacs["ours1"],
        }
        for name in args.variants:
            if name.startswith("ours4"):
                ratios[f"a_{name}_over_torchrl1"] = med[name] / med["torchrl1"]
                ratios[f"b_{name}_over_ours1"] = med[name] / med["ours1"]
                ratios[f"work_{name}_over_ours1"] = gmacs[name] / gmacs["ours1"]
            if name in _BASELINE and _BASELINE[name] in med:
                ratios[f"{name}_over_{_BASELINE[name]}"] = med[name] / med[_BASELINE[name]]
        if "ours4_bf16" in med and "torchrl1_bf16" in med and "ours1_bf16" in med:
            ratios["a_bf16_ours4_over_torchrl1"] = med["ours4_bf16"] / med["torchrl1_bf16"]
            ratios["b_bf16_ours4_over_ours1"] = med["ours4_bf16"] / med["ours1_bf16"]
        for name in updates:
            run[name]["gemm_gmacs"] = gmacs[name]
            run[name]["gflops_per_s"] = 2 * gmacs[name] / med[name]
        run["ratios"] = ratios
        run["loadavg_after"] = loadavg()
        result["runs"][str(n)] = run

        rounds = min(r["n"] for r in run.values() if isinstance(r, dict) and "n" in r)
        print(f"\nN = {n} start states (median of {rounds} interleaved rounds, "
              f"load after {run['loadavg_after']})")
        for name in updates:
            r = run[name]
            print(f"  {name:20s} {r['median_s']:7.3f} s  (min {r['min_s']:.3f}, max "
                  f"{r['max_s']:.3f})  {r['gemm_gmacs']:6.1f} GMAC  "
                  f"{r['gflops_per_s']:5.1f} GFLOP/s")
        print(f"  (a) ours4 / torchrl1  {fmt_ratio(med['ours4'], med['torchrl1'])}"
              f"   target <= 2.0x   (GEMM work ratio {ratios['work_a_ours4_over_torchrl1']:.2f}x)")
        print(f"  (b) ours4 / ours1     {fmt_ratio(med['ours4'], med['ours1'])}"
              f"   target <= 1.6x   (GEMM work ratio {ratios['work_b_ours4_over_ours1']:.2f}x)")
        print(f"      torchrl1 / ours1  {fmt_ratio(med['torchrl1'], med['ours1'])}")
        for name in args.variants:
            if name.startswith("ours4"):
                print(f"  {name}: (a) {fmt_ratio(med[name], med['torchrl1'])}, "
                      f"(b) {fmt_ratio(med[name], med['ours1'])} "
                      f"(work {ratios[f'work_{name}_over_ours1']:.2f}x)")
            if name in _BASELINE and _BASELINE[name] in med:
                print(f"  {name} / {_BASELINE[name]}: "
                      f"{fmt_ratio(med[name], med[_BASELINE[name]])}")
        if "a_bf16_ours4_over_torchrl1" in ratios:
            print(f"  all bf16: (a) {fmt_ratio(med['ours4_bf16'], med['torchrl1_bf16'])}, "
                  f"(b) {fmt_ratio(med['ours4_bf16'], med['ours1_bf16'])}")

    if args.floor:
        tiny = 8
        start = make_start_states(wm, tiny, args.seed + 3)
        calls = {k: (lambda u=updates[k], s=start: u(s)) for k in ("ours1", "ours4")}
        times = interleaved(calls, 2, 9, 30.0, min_repeats=5)
        fixed = {k: statistics.median(v) for k, v in times.items()}
        floor: dict = {"tiny_n": tiny, "fixed_s": fixed, "implied": {}}
        print(f"\nBatch-independent overhead (N = {tiny}): ours1 {fixed['ours1']:.4f} s, "
              f"ours4 {fixed['ours4']:.4f} s")
        for n, run in result["runs"].items():
            t1 = run["ours1"]["median_s"]
            work1 = max(t1 - fixed["ours1"], 0.0)
            work_ratio = run["ratios"]["work_b_ours4_over_ours1"]
            implied = (fixed["ours4"] + work_ratio * work1) / t1
            floor["implied"][n] = {
                "ours1_batch_s": work1,
                "ours1_fixed_fraction": fixed["ours1"] / t1,
                "implied_ratio_b": implied,
                "measured_ratio_b": run["ratios"]["b_ours4_over_ours1"],
                "fixed_fraction_needed_for_1.6x": (work_ratio - 1.6) / (work_ratio - 1.0),
            }
            print(f"  N = {n}: ours1 = {fixed['ours1']:.3f} s fixed + {work1:.3f} s batch-"
                  f"proportional ({fixed['ours1'] / t1:.0%} fixed); scaling the batch part by "
                  f"the work ratio {work_ratio:.2f} implies (b) = {implied:.2f}x (measured "
                  f"{run['ratios']['b_ours4_over_ours1']:.2f}x); 1.6x would need "
                  f"{(work_ratio - 1.6) / (work_ratio - 1.0):.0%} of ours1 to be fixed cost")
        result["floor"] = floor

    if args.profile:
        n = max(args.sizes)
        start = make_start_states(wm, n, args.seed + 3)
        prof: dict = {"n": n}
        for name in args.profile_variants:
            if name not in updates:
                p.error(f"--profile-variants {name}: not a timed variant ({', '.join(updates)})")
            by_op, by_shape = profile_table(lambda u=updates[name]: u(start), args.rows)
            print(f"\nProfile of {name}, N = {n}, sorted by self CPU:\n{by_op}\n{by_shape}")
            prof[name] = {"by_op": by_op, "by_shape": by_shape}
        for name in ["ours1", "ours4"] + [v for v in args.variants if v.startswith("ours4")]:
            split = phase_split(lambda u=updates[name]: u(start), 3)
            prof.setdefault(name, {})["phase_split_s"] = split
            total = sum(split.values())
            parts = ", ".join(f"{k.split('/', 1)[1]} {v:.3f} s ({v / total:.0%})"
                              for k, v in split.items())
            print(f"Phases of {name} (profiled CPU time, median of 3): {parts}")
        s1, s4 = prof["ours1"]["phase_split_s"], prof["ours4"]["phase_split_s"]
        print("Per-phase ratio ours4 / ours1: " + ", ".join(
            f"{k.split('/', 1)[1]} {s4[k] / s1[k]:.2f}x" for k in s1 if k in s4))
        result["profile"] = prof

    result["loadavg_end"] = loadavg()
    result["wall_s"] = time.perf_counter() - t_start
    print(f"\nTotal wall time {result['wall_s']:.1f} s, load {result['loadavg_end']}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
        print(f"Wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
