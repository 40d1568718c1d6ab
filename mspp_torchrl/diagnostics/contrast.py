"""Action contrast: does a world model tell apart the actions the planner chooses between?

A world model can predict the return of the actions it was trained on (the policy's own) and
still rank *other* action sequences wrongly; the planner and the actors then follow the model's
error. The check: from real states of held-out episodes, roll a fixed set of alternative action
sequences (constants, uniform noise, the policy's own next actions) through the world model
(prior mean, mean rewards) and through the true simulator
([`oracle_model`][mspp_torchrl.diagnostics.oracle_model]: DMC or Gymnasium MuJoCo), and compare,
per start state:

* ``rank_correlation``: Spearman correlation between predicted and true returns over the
  sequences (1: the model ranks them like the simulator; 0 when the model gives every
  sequence the same return);
* ``spread_ratio``: mean over starts of the predicted std over sequences, divided by the mean
  true std (1: the model sees the right contrast; below 1: it underestimates how much the
  choice of action matters);
* ``mean_abs_error``: mean ``|predicted - true|`` return per sequence.

[`action_contrast`][mspp_torchrl.diagnostics.action_contrast] runs it for a trained
[`Run`][mspp_torchrl.runs.Run] (DMC and Gymnasium MuJoCo tasks, states or pixels);
[`contrast_scores`][mspp_torchrl.diagnostics.contrast_scores] computes the scores of given
predicted and true returns.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch

from mspp_torchrl.episodes import deterministic_episodes

__all__ = [
    "action_contrast",
    "action_sequences",
    "contrast_scores",
    "model_returns",
]


def action_sequences(horizon: int, action_dim: int, *, constants=(-1.0, -0.5, 0.0, 0.5, 1.0),
                     noise: int = 3, seed: int = 0) -> torch.Tensor:
    """The fixed alternative sequences ``[S, horizon, action_dim]``: constants, then noise.

    ``noise`` sequences of i.i.d. uniform actions in [-1, 1] come from a generator seeded with
    ``seed``, so every model is checked on the same sequences.

    Examples:
        >>> seqs = action_sequences(4, 1)
        >>> seqs.shape, seqs[2].flatten().tolist()
        (torch.Size([8, 4, 1]), [0.0, 0.0, 0.0, 0.0])
    """
    gen = torch.Generator().manual_seed(seed)
    const = torch.tensor(constants, dtype=torch.float32).view(-1, 1, 1).expand(
        -1, horizon, action_dim)
    rand = torch.rand(noise, horizon, action_dim, generator=gen) * 2 - 1
    return torch.cat([const, rand])


@torch.no_grad()
def model_returns(model: Any, state: torch.Tensor, belief: torch.Tensor,
                  actions: torch.Tensor) -> torch.Tensor:
    """Sum of mean predicted rewards of ``actions`` ``[N, S, H, A]`` from ``[N, dim]`` latents.

    Rolls ``model.prior_step`` with zero noise (the prior mean) and sums ``model.reward``; any
    model with the world-model interface works (an
    [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel] or an
    [`OracleModel`][mspp_torchrl.diagnostics.OracleModel]).

    Returns:
        ``[N, S]`` returns.
    """
    n, s, horizon, adim = actions.shape
    st = state.unsqueeze(1).expand(n, s, state.shape[-1]).reshape(n * s, -1)
    be = belief.unsqueeze(1).expand(n, s, belief.shape[-1]).reshape(n * s, -1)
    flat = actions.reshape(n * s, horizon, adim)
    total = torch.zeros(n * s, dtype=torch.float64)
    for t in range(horizon):
        _, _, st, be = model.prior_step(st, be, flat[:, t].to(st.dtype), torch.zeros_like(st))
        total += model.reward(st, be).reshape(-1).double().cpu()
    return total.view(n, s)


def _ranks(x: torch.Tensor) -> torch.Tensor:
    """Average ranks along the last dim (ties share their mean rank)."""
    order = x.argsort(dim=-1)
    ranks = torch.empty_like(x)
    ranks.scatter_(-1, order, torch.arange(x.shape[-1], dtype=x.dtype).expand_as(x).contiguous())
    # Ties: replace each rank by the mean rank of its group.
    out = ranks.clone()
    for i in range(x.shape[0]):
        values = x[i]
        for v in values.unique():
            mask = values == v
            if int(mask.sum()) > 1:
                out[i, mask] = ranks[i, mask].mean()
    return out


def contrast_scores(predicted: torch.Tensor, true: torch.Tensor) -> dict[str, float]:
    """Rank correlation, spread ratio and error of ``[N, S]`` predicted vs true returns.

    Args:
        predicted: the model's returns, one row per start state, one column per sequence.
        true: the simulator's returns, same layout.

    Returns:
        ``{"rank_correlation", "spread_ratio", "mean_abs_error", "starts", "sequences"}``:
        the Spearman correlation averaged over start states (a row whose predictions are all
        equal counts as 0), the mean predicted std over the mean true std, and the mean
        absolute error.

    Examples:
        >>> true = torch.tensor([[1.0, 2.0, 3.0], [3.0, 1.0, 2.0]])
        >>> round(contrast_scores(true * 0.5 + 7, true)["rank_correlation"], 6)  # same order
        1.0
        >>> contrast_scores(true * 0.5 + 7, true)["spread_ratio"]
        0.5
        >>> contrast_scores(torch.zeros(2, 3), true)["rank_correlation"]  # no contrast at all
        0.0
    """
    if predicted.shape != true.shape or predicted.ndim != 2 or predicted.shape[1] < 2:
        raise ValueError(
            "predicted and true must both be [N, S] with S >= 2, got "
            f"{tuple(predicted.shape)} and {tuple(true.shape)}"
        )
    p, t = predicted.double(), true.double()
    rp, rt = _ranks(p), _ranks(t)
    rp, rt = rp - rp.mean(-1, keepdim=True), rt - rt.mean(-1, keepdim=True)
    denom = (rp.norm(dim=-1) * rt.norm(dim=-1))
    corr = torch.where(denom > 0, (rp * rt).sum(-1) / denom.clamp_min(1e-12),
                       torch.zeros_like(denom))
    spread_true = t.std(-1, unbiased=False).mean()
    spread_pred = p.std(-1, unbiased=False).mean()
    return {
        "rank_correlation": float(corr.mean()),
        "spread_ratio": float(spread_pred / spread_true) if spread_true > 0 else float("nan"),
        "mean_abs_error": float((p - t).abs().mean()),
        "starts": int(p.shape[0]),
        "sequences": int(p.shape[1]),
    }


def action_contrast(run: Any, *, episodes: int = 2, horizon: int | None = None,
                    every: int = 25, seed: int | None = None, noise: int = 3) -> dict[str, Any]:
    """The action-contrast check of a trained run's world model on held-out episodes.

    Plays ``episodes`` deterministic episodes with the run's own acting policy on a fresh env
    seeded with ``seed`` (default: the run's evaluation seed), keeps the policy's posterior
    latent and the true physics state every ``every`` steps, and from each such start compares
    the model's and the simulator's returns of
    [`action_sequences`][mspp_torchrl.diagnostics.action_sequences] plus the policy's own next
    ``horizon`` actions.

    Args:
        run: a [`Run`][mspp_torchrl.runs.Run] (e.g. from
            [`load_run`][mspp_torchrl.runs.load_run]) of a DMC or Gymnasium MuJoCo task.
        episodes: held-out episodes to take start states from.
        horizon: steps per sequence (default: the run's planning horizon).
        every: steps between two start states.
        seed: env seed of the episodes.
        noise: number of uniform-noise sequences.

    Returns:
        [`contrast_scores`][mspp_torchrl.diagnostics.contrast_scores]' dict plus
        ``"horizon"``, ``"predicted"`` and ``"true"`` (the mean return of each sequence over
        the starts, the policy's own last), ``"sequence_names"`` and ``"replay_error"``
        (the largest gap between the simulator's return of the policy's own window and the
        rewards really collected in it: about 0 unless the env is not deterministic).
    """
    from mspp_torchrl.diagnostics.oracle import oracle_model

    horizon = run.cfg.planning_horizon if horizon is None else horizon
    seed = run.eval_seed if seed is None else seed
    with contextlib.ExitStack() as closing:  # the env and the oracle's own env, on every exit
        env = run.make_env(seed)
        closing.callback(env.close)
        oracle = oracle_model(env)
        closing.callback(oracle.close)
        fixed = action_sequences(horizon, oracle.action_dim, noise=noise, seed=seed)
        latents, physics, sequences, real = [], [], [], []
        with deterministic_episodes(seed):
            for _ in range(episodes):
                td = env.reset()
                states = [oracle.physics_state(env)]  # before action t, t = 0..T

                def record(*_args, _states=states) -> None:
                    _states.append(oracle.physics_state(env))

                traj = env.rollout(run.episode_limit, run.policy, tensordict=td,
                                   auto_reset=False, break_when_any_done=True, callback=record)
                actions = traj.get("action").cpu()
                rewards = traj.get(("next", "reward")).reshape(-1).double().cpu()
                for t in range(0, actions.shape[0] - horizon + 1, every):
                    latents.append((traj.get("state")[t], traj.get("belief")[t]))
                    physics.append(states[t])
                    sequences.append(torch.cat([fixed, actions[t:t + horizon].unsqueeze(0)]))
                    real.append(float(rewards[t:t + horizon].sum()))
        if not latents:
            raise ValueError(f"horizon={horizon}: longer than every held-out episode")
        s = torch.stack([x[0] for x in latents])
        h = torch.stack([x[1] for x in latents])
        seqs = torch.stack(sequences)  # [N, S, H, A]
        was_training = run.world_model.training
        run.world_model.eval()
        try:
            predicted = model_returns(run.world_model, s, h, seqs.to(s.device))
        finally:
            run.world_model.train(was_training)
        true = model_returns(oracle, torch.stack(physics),
                             torch.zeros(len(physics), 1, dtype=torch.float64), seqs)
    out: dict[str, Any] = contrast_scores(predicted, true)
    names = [f"constant {c:+.1f}" for c in (-1.0, -0.5, 0.0, 0.5, 1.0)]
    names += [f"noise {k}" for k in range(noise)] + ["policy"]
    # Self-check: the simulator replays the policy's own windows exactly (the physics states
    # and actions line up with the real rewards).
    replay_error = float((true[:, -1] - torch.tensor(real, dtype=torch.float64)).abs().max())
    out.update(horizon=horizon, sequence_names=names, predicted=predicted.mean(0).tolist(),
               true=true.mean(0).tolist(), replay_error=replay_error)
    return out
