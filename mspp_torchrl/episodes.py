"""Deterministic evaluation episodes of a policy on an env, from fixed initial states.

[`evaluate_policy`][mspp_torchrl.episodes.evaluate_policy] runs whole episodes of a TorchRL
policy on an env under ``ExplorationType.DETERMINISTIC``, from fixed initial states: the env is
re-seeded with ``seed`` before the first episode and torch's RNG is forked and seeded with it
(the CEM planner samples candidates even when it acts deterministically), so the same call
gives the same returns, and every policy evaluated with the same ``seed`` meets the same
initial states. Training evaluations, ``mspp-eval``
([`mspp_torchrl.evaluate`][mspp_torchrl.evaluate], which re-exports both functions) and the
reference policies of
[`mspp_torchrl.diagnostics`][mspp_torchrl.diagnostics] all use it, on the run's evaluation
seed: their numbers are on the same episodes.

It needs only an env and a policy (no run, no config), so the diagnostics and the ``mspp-eval``
command above them both build on it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch

__all__ = ["deterministic_episodes", "evaluate_policy", "summarize_returns"]


@contextlib.contextmanager
def deterministic_episodes(seed: int) -> Iterator[None]:
    """Acting as the evaluations do: ``ExplorationType.DETERMINISTIC``, no gradients, and
    torch's RNG seeded with ``seed`` inside a fork (the caller's CPU and CUDA streams are as
    they were afterwards).

    Examples:
        >>> state = torch.get_rng_state()
        >>> with deterministic_episodes(5):
        ...     first = torch.rand(1)
        >>> with deterministic_episodes(5):
        ...     again = torch.rand(1)
        >>> torch.equal(first, again), torch.equal(torch.get_rng_state(), state)
        (True, True)
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    devices = [torch.cuda.current_device()] if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=devices), set_exploration_type(
        ExplorationType.DETERMINISTIC
    ), torch.no_grad():
        torch.manual_seed(seed)
        yield


def summarize_returns(returns: list[float]) -> dict[str, Any]:
    """Mean and (population) std of a list of episode returns.

    Examples:
        >>> summarize_returns([1.0, 3.0])
        {'mean': 2.0, 'std': 1.0, 'returns': [1.0, 3.0]}
    """
    values = torch.tensor(returns, dtype=torch.float64)
    return {"mean": float(values.mean()), "std": float(values.std(unbiased=False)),
            "returns": [float(r) for r in returns]}


def evaluate_policy(
    env: Any,
    policy: Any,
    episodes: int,
    *,
    seed: int,
    limit: int | None = None,
    record: bool = False,
    frame_size: int | None = None,
) -> dict[str, Any]:
    """Deterministic episodes of ``policy`` on ``env`` from the initial states of ``seed``.

    Args:
        env: an env of [`make_env`][mspp_torchrl.envs.make_env] (with the policy's primer
            appended when the policy carries a belief).
        policy: a TensorDict module writing ``"action"`` (e.g. the run's real-world policy, or
            a reference policy).
        episodes: number of episodes (>= 1).
        seed: re-seeds the env before the first episode and seeds torch's RNG (forked: the
            caller's RNG stream is left as it was).
        limit: step limit per episode (default: the task's episode length).
        record: also return the first episode's frames (``[T + 1, 3, S, S]`` uint8: the
            observed pixels, or renders of a state env).
        frame_size: ``S``, the height and width of the recorded frames (an integer >= 16);
            default: 64 for a state env, the observation itself for a pixel env. A pixel env
            is rendered at another size beside its observation (which is not changed).
            Rendering never steps the simulation: the returns do not depend on it.

    Returns:
        ``{"mean", "std", "returns", "frames"}`` (``frames`` is ``None`` unless ``record``).

    Raises:
        ValueError: ``episodes`` is not an integer >= 1; or a policy with a ``check_env`` (the
            [`RealWorldPolicy`][mspp_torchrl.policy.RealWorldPolicy]) refuses ``env`` (another
            frame skip, observation shape or action size; the message names both values).

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> from mspp_torchrl.diagnostics import ZeroPolicy
        >>> env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
        >>> a = evaluate_policy(env, ZeroPolicy(env.action_spec), 2, seed=5)
        >>> b = evaluate_policy(env, ZeroPolicy(env.action_spec), 2, seed=5)
        >>> a["returns"] == b["returns"], len(a["returns"])
        (True, 2)
        >>> c = evaluate_policy(env, ZeroPolicy(env.action_spec), 1, seed=5, record=True,
        ...                     frame_size=96)
        >>> tuple(c["frames"].shape), c["returns"] == a["returns"][:1]
        ((126, 3, 96, 96), True)
        >>> env.close()
    """
    from mspp_torchrl.envs import base_env
    from mspp_torchrl.reporting import render_frame

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    check_env = getattr(policy, "check_env", None)
    if callable(check_env):
        check_env(env)  # e.g. a policy trained at another frame skip: an error, not a score
    limit = base_env(env).episode_limit() if limit is None else limit
    pixels = getattr(env.base_env, "from_pixels", False)
    if frame_size is not None and pixels and frame_size == getattr(env.base_env, "image_size",
                                                                    None):
        frame_size = None  # the observed frames are that size
    render = not pixels or frame_size is not None  # else: record the observations
    size = {} if frame_size is None else {"size": frame_size}
    obs_key = getattr(env.base_env, "obs_key", "observation")
    returns, frames = [], []
    with deterministic_episodes(seed):
        env.set_seed(seed)
        for k in range(episodes):
            keep = record and k == 0
            td = env.reset()
            if keep and render:
                frames.append(render_frame(env, **size))

            def on_step(*_args, _keep=keep):
                if _keep and render:
                    frames.append(render_frame(env, **size))

            traj = env.rollout(limit, policy, tensordict=td, auto_reset=False,
                               break_when_any_done=True, callback=on_step)
            returns.append(float(traj.get(("next", "reward")).sum()))
            if keep and render and len(frames) == traj.numel():
                frames.append(render_frame(env, **size))  # the state the last step reached
            if keep and not render:
                frames.extend(traj.get(obs_key).cpu().unbind(0))
                frames.append(traj.get(("next", obs_key))[-1].cpu())
    out = summarize_returns(returns)
    out["frames"] = torch.stack(frames) if frames else None
    return out
