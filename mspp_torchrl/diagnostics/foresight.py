"""Termination foresight: does a world model with a continuation head see a real episode end coming?

On a task that ends early (Ant, Hopper: the episode ends when the body leaves its healthy range:
a fall, or on Ant-v5 also a torso higher than 1.0), a model with a
continuation head (``continue_head=true``) can learn *which latents end an episode* from replay
and still not predict, a few steps ahead, that an action sequence leads there. The planner and
the actors only see episode ends through those open-loop predictions. The check: along held-out
episodes of the run's own policy, roll the world model open loop (prior mean) from the policy's
posterior latent at every step ``t`` with the actions really taken next, and read the predicted
probability of surviving the next ``k`` steps,

    S(t, k) = c(s_{t+1}) * ... * c(s_{t+k}),    k = 1 ... H,

(the weight the planner's score and the actor-critic's returns give to what follows step
``k``: the reward of step ``k + 1``, or a terminal value at horizon ``k``) beside what happened:

* ``before_end[k - 1]``: the mean of ``S(T - k, k)`` over the episodes that terminated after
  ``T`` steps: the predicted survival of the last ``k`` steps before a real end (0: the model
  saw the end coming ``k`` steps ahead; 1: it did not);
* ``no_end[k - 1]``: the mean of ``S(t, k)`` over the windows in which the episode did not end
  (1: no false alarms).

[`termination_foresight`][mspp_torchrl.diagnostics.termination_foresight] runs it for a trained
[`Run`][mspp_torchrl.runs.Run]; [`survival_table`][mspp_torchrl.diagnostics.survival_table]
computes ``S`` for one episode's latents and actions and
[`foresight_curves`][mspp_torchrl.diagnostics.foresight_curves] the two curves of several.

What the head had to learn from:
[`terminal_observations`][mspp_torchrl.diagnostics.terminal_observations] reads a run's replay
and compares one observation entry (e.g. Ant's torso height) in the observations that ended an
episode with its values in the observations the stored steps started from: which way the body
left the healthy range, and how rare that is.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import torch

from mspp_torchrl.arguments import check_int, check_number
from mspp_torchrl.episodes import deterministic_episodes

__all__ = ["foresight_curves", "replay_rows", "survival_table", "terminal_observations",
           "termination_foresight"]


@torch.no_grad()
def survival_table(model: Any, state: torch.Tensor, belief: torch.Tensor,
                   actions: torch.Tensor, horizon: int) -> torch.Tensor:
    """Predicted survival ``S(t, k)`` ``[T, horizon]`` of one episode (NaN where ``t + k > T``).

    Args:
        model: a world model with ``prior_step`` and ``continuation`` (an
            [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel] built with
            ``continue_head=True``).
        state: ``[T, state_dim]`` posterior latents before each real action.
        belief: ``[T, belief_dim]``.
        actions: ``[T, action_dim]`` the actions really taken.
        horizon: the largest ``k``.

    Examples:
        A model whose latent is a height that each action adds to, and whose continuation is
        0.5 once the height is below 0:

        >>> class Height:
        ...     def prior_step(self, s, b, a, noise):
        ...         return s + a, None, s + a, b
        ...     def continuation(self, s, b):
        ...         return torch.where(s < 0, 0.5, 1.0)
        >>> s = torch.tensor([[1.0], [0.0], [-1.0]])
        >>> a = torch.tensor([[-1.0], [-1.0], [-1.0]])
        >>> survival_table(Height(), s, torch.zeros(3, 1), a, 2)
        tensor([[1.0000, 0.5000],
                [0.5000, 0.2500],
                [0.5000,    nan]], dtype=torch.float64)
    """
    check_int("horizon", horizon, 1)
    steps = state.shape[0]
    st, be = state.reshape(steps, -1), belief.reshape(steps, -1)
    # Every start rolls at once; past the episode's end the action is 0 and the entry NaN.
    padded = torch.cat([actions, actions.new_zeros(horizon, actions.shape[-1])])
    alive = torch.ones(steps, dtype=torch.float64)
    out = torch.full((steps, horizon), math.nan, dtype=torch.float64)
    starts = torch.arange(steps)
    for k in range(1, horizon + 1):
        a = padded[starts + k - 1].to(st.dtype)
        _, _, st, be = model.prior_step(st, be, a, torch.zeros_like(st))
        alive = alive * model.continuation(st, be).reshape(-1).double().cpu()
        valid = starts + k <= steps
        out[valid, k - 1] = alive[valid]
    return out


def termination_foresight(run: Any, *, episodes: int = 5, horizon: int | None = None,
                          seed: int | None = None) -> dict[str, Any]:
    """The termination-foresight check of a trained run with a continuation head.

    Plays ``episodes`` deterministic episodes with the run's own acting policy on a fresh env
    seeded with ``seed`` (default: the run's evaluation seed), as its evaluations do, and
    compares the world model's open-loop survival predictions along them
    ([`survival_table`][mspp_torchrl.diagnostics.survival_table]) with the real ends.

    Args:
        run: a [`Run`][mspp_torchrl.runs.Run] whose world model has a continuation head.
        episodes: held-out episodes.
        horizon: the largest ``k`` (default: the run's ``planning_horizon``, also for a
            Dreamer run, whose actor-critic returns reach ``imagination_horizon`` steps: pass
            that to read the horizon its actor trains on).
        seed: env seed of the episodes.

    Returns:
        ``{"horizon", "episodes", "ended", "lengths", "returns", "before_end", "no_end",
        "no_end_windows"}``: ``ended`` counts the episodes that terminated (not truncated),
        ``before_end`` and ``no_end`` are the two curves of the module docstring (``k`` = 1 ...
        ``horizon``; ``before_end`` is NaN at ``k`` when no episode ended after ``k`` steps or
        more, ``no_end`` at ``k`` when no window of ``k`` steps went on: no unended episode
        of ``k`` steps or more and no ended one of more than ``k``) and ``no_end_windows``
        the number of windows behind each ``no_end`` entry.

    Raises:
        ValueError: the run's world model has no continuation head, or ``episodes`` or
            ``horizon`` is not an integer >= 1 (the message names it).
    """
    check_int("episodes", episodes, 1)
    if horizon is not None:
        check_int("horizon", horizon, 1)
    model = run.world_model
    if model.continuation(*model.initial((1,))) is None:
        raise ValueError(
            f"termination_foresight needs a continuation head: this run has "
            f"continue_head={run.cfg.continue_head} (train with continue_head=true)")
    horizon = run.cfg.planning_horizon if horizon is None else horizon
    seed = run.eval_seed if seed is None else seed
    tables, terminated, returns = [], [], []
    was_training = model.training
    model.eval()
    with contextlib.ExitStack() as closing:
        closing.callback(model.train, was_training)
        env = run.make_env(seed)
        closing.callback(env.close)
        with deterministic_episodes(seed):
            for _ in range(episodes):
                traj = env.rollout(run.episode_limit, run.policy, tensordict=env.reset(),
                                   auto_reset=False, break_when_any_done=True)
                tables.append(survival_table(model, traj.get("state"), traj.get("belief"),
                                             traj.get("action"), horizon))
                terminated.append(bool(traj.get(("next", "terminated"))[-1].any()))
                returns.append(float(traj.get(("next", "reward")).sum()))
    return {"horizon": horizon, "episodes": episodes, "ended": sum(terminated),
            "lengths": [t.shape[0] for t in tables], "returns": returns,
            **foresight_curves(tables, terminated)}


def foresight_curves(tables: list[torch.Tensor], terminated: list[bool]) -> dict[str, list]:
    """``before_end``, ``no_end`` and ``no_end_windows`` of several episodes' survival tables.

    Args:
        tables: one [`survival_table`][mspp_torchrl.diagnostics.survival_table] per episode.
        terminated: whether each episode terminated after its last step (``False``: it was
            truncated or still running, so none of its windows ends).

    Examples:
        Two episodes, the first (3 steps) terminated, the second (2 steps) not:

        >>> nan = float("nan")
        >>> first = torch.tensor([[0.9, 0.8], [0.7, 0.4], [0.2, nan]], dtype=torch.float64)
        >>> second = torch.tensor([[1.0, 0.6], [0.8, nan]], dtype=torch.float64)
        >>> curves = foresight_curves([first, second], [True, False])
        >>> curves["before_end"]  # S(2, 1) = 0.2 and S(1, 2) = 0.4 of the first
        [0.2, 0.4]
        >>> [round(v, 4) for v in curves["no_end"]], curves["no_end_windows"]
        ([0.85, 0.7], [4, 2])
    """
    if len(tables) < 1 or len(tables) != len(terminated):
        raise ValueError(f"foresight_curves needs one terminated flag per table and at least "
                         f"one table; got {len(tables)} tables, {len(terminated)} flags")
    horizon = tables[0].shape[1]
    before, before_n = torch.zeros(horizon, dtype=torch.float64), torch.zeros(horizon)
    no_end, no_end_n = torch.zeros(horizon, dtype=torch.float64), torch.zeros(horizon)
    for table, ended in zip(tables, terminated):
        steps = table.shape[0]
        # Defined where t + k <= T (not where the entry is a number: a NaN of the model counts).
        valid = (torch.arange(steps)[:, None] + torch.arange(1, horizon + 1)) <= steps
        if ended:
            k = torch.arange(1, min(horizon, steps) + 1)
            before[k - 1] += table[steps - k, k - 1]
            before_n[k - 1] += 1
            valid[steps - k, k - 1] = False  # the windows that end with the episode
        no_end += torch.where(valid, table, 0.0).sum(0)
        no_end_n += valid.sum(0)
    nan = torch.full((horizon,), math.nan, dtype=torch.float64)
    return {
        "before_end": torch.where(before_n > 0, before / before_n.clamp_min(1), nan).tolist(),
        "no_end": torch.where(no_end_n > 0, no_end / no_end_n.clamp_min(1), nan).tolist(),
        "no_end_windows": no_end_n.long().tolist(),
    }


def terminal_observations(rows: Any, index: int, *, above: float | None = None,
                          quantiles: tuple[float, ...] = (0.01, 0.5, 0.99)) -> dict[str, Any]:
    """Observation entry ``index`` at the steps that terminated an episode, beside all steps.

    Args:
        rows: replay rows (a TensorDict with ``"observation"`` and ``("next", "observation")``
            ``[N, obs_dim]`` and ``("next", "terminated")``), or a
            [`Run`][mspp_torchrl.runs.Run] from
            [`load_run`][mspp_torchrl.runs.load_run], whose checkpoint's replay is read.
        index: the observation entry (e.g. 0: the torso height of Gymnasium's ``Ant-v5``).
        above: also count the rows whose entry exceeds this value.
        quantiles: the quantiles reported.

    Returns:
        ``{"rows", "ended", "quantiles", "terminal", "all"}`` and, with ``above``,
        ``{"above", "terminal_above", "all_above"}``: ``terminal`` holds the quantiles of the
        entry in the observation each terminating step reached, ``all`` those in the
        observations every stored step started from (which never hold a terminal one);
        ``*_above`` are counts.

    Raises:
        ValueError: ``index`` outside the observation, ``above`` not a finite number, a
            quantile outside [0, 1], empty rows, a pixel run or replay (no state entries), or
            a run without a checkpoint (built, not loaded); the message names the argument.

    Examples:
        Five steps; the two that ended reached a height above 1:

        >>> from tensordict import TensorDict
        >>> h = torch.tensor([0.3, 0.5, 0.9, 0.4, 0.6], dtype=torch.float64)
        >>> nxt = torch.tensor([0.5, 1.1, 0.4, 0.6, 1.2], dtype=torch.float64)
        >>> rows = TensorDict({"observation": h[:, None], "next": {
        ...     "observation": nxt[:, None],
        ...     "terminated": torch.tensor([[False], [True], [False], [False], [True]])}}, [5])
        >>> out = terminal_observations(rows, 0, above=1.0, quantiles=(0.0, 1.0))
        >>> out["rows"], out["ended"], out["terminal"], out["terminal_above"], out["all_above"]
        (5, 2, [1.1, 1.2], 2, 0)
    """
    check_number("above", above, optional=True)
    if isinstance(quantiles, str) or not isinstance(quantiles, tuple | list) or not quantiles:
        raise ValueError(f"quantiles={quantiles!r}: must be a non-empty sequence of numbers "
                         f"in [0, 1]")
    for i, level in enumerate(quantiles):
        check_number(f"quantiles[{i}]", level, at_least=0, at_most=1)
    if hasattr(rows, "checkpoint") and hasattr(rows, "cfg"):  # a Run
        rows = replay_rows(rows)
    if "observation" not in rows.keys():
        raise ValueError(f"terminal_observations reads state observations; the rows hold "
                         f"{sorted(map(str, rows.keys()))} (a pixel replay has none)")
    obs, reached = rows.get("observation"), rows.get(("next", "observation"))
    if obs.ndim != 2:
        raise ValueError(f"terminal_observations reads state observations [N, obs_dim]; got "
                         f"shape {tuple(obs.shape)} (a pixel replay has no state entries)")
    if isinstance(index, bool) or not isinstance(index, int) or not (
            -obs.shape[-1] <= index < obs.shape[-1]):
        raise ValueError(f"index={index!r}: the observation has {obs.shape[-1]} entries")
    if obs.shape[0] == 0:
        raise ValueError("terminal_observations: the rows are empty (a replay with no steps "
                         "stored)")
    ended = rows.get(("next", "terminated")).reshape(-1).bool()
    value, at_end = obs[:, index].double(), reached[ended, index].double()
    q = torch.tensor(quantiles, dtype=torch.float64)
    out: dict[str, Any] = {
        "rows": int(obs.shape[0]), "ended": int(ended.sum()), "quantiles": list(quantiles),
        "terminal": (torch.quantile(at_end, q).tolist() if at_end.numel()
                     else [math.nan] * len(quantiles)),
        "all": torch.quantile(value, q).tolist(),
    }
    if above is not None:
        out.update(above=above, terminal_above=int((at_end > above).sum()),
                   all_above=int((value > above).sum()))
    return out


def replay_rows(run: Any) -> Any:
    """The stored rows of a loaded run's replay (its checkpoint's, as training left them), a
    ``TensorDict`` ``[N]`` of transitions (``observation``, ``action``, ``("next", "reward")``,
    ``("next", "terminated")``, ...), e.g. to count how often a sparse task paid a reward.

    Args:
        run: a [`Run`][mspp_torchrl.runs.Run] from [`load_run`][mspp_torchrl.runs.load_run]
            (``envs=False`` is enough) of a state-observation run.

    Raises:
        ValueError: a pixel run, or a run without a checkpoint (built, not loaded).
    """
    if run.cfg.from_pixels:
        raise ValueError("replay_rows reads state replays: this run has from_pixels=True")
    if run.checkpoint is None:
        raise ValueError("replay_rows reads a run's replay from its checkpoint: this run has "
                         "none (load it with mspp_torchrl.runs.load_run)")
    from mspp_torchrl.checkpoint import load_replay_state
    from mspp_torchrl.replay import make_sequence_replay

    cfg = run.cfg
    replay = make_sequence_replay(cfg.replay_capacity, slice_len=cfg.seq_len,
                                  batch_size=cfg.batch_size, pixel_obs=False)
    load_replay_state(replay, run.checkpoint["replay"], root=run.run_dir)
    return replay[:]
