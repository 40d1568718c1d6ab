"""Deterministic evaluation of an acting policy, and the ``mspp-eval RUN_DIR`` command.

[`evaluate_policy`][mspp_torchrl.evaluate.evaluate_policy] runs whole episodes of a TorchRL
policy on an env under ``ExplorationType.DETERMINISTIC``, from fixed initial states: the env is
re-seeded with ``seed`` before the first episode and torch's RNG is forked and seeded with it
(the CEM planner samples candidates even when it acts deterministically), so the same call
gives the same returns, and every policy evaluated with the same ``seed`` meets the same
initial states. Training evaluations, ``mspp-eval`` and the reference policies of
[`mspp_torchrl.diagnostics`][mspp_torchrl.diagnostics] all use it, on the run's evaluation
seed: their numbers are on the same episodes.

``mspp-eval RUN_DIR [--episodes N] [--act planner|actor] [--seed S] [--video PATH]
[--json PATH] [--no-reference]`` loads a finished or interrupted run
([`load_run`][mspp_torchrl.runs.load_run]), evaluates it and prints the mean and std of the
returns, beside the reference policies (zero action, uniform random, and a scripted controller
where the task has one) on the same episodes. Exit status 0, or 2 with one line for a bad
argument or a directory that is not a run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import torch

__all__ = ["evaluate_policy", "evaluate_run", "main", "summarize_returns"]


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
        record: also return the first episode's frames (``[T + 1, 3, 64, 64]`` uint8: the
            observed pixels, or renders of a state env).

    Returns:
        ``{"mean", "std", "returns", "frames"}`` (``frames`` is ``None`` unless ``record``).

    Raises:
        ValueError: ``episodes`` is not an integer >= 1.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> from mspp_torchrl.diagnostics import ZeroPolicy
        >>> env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
        >>> a = evaluate_policy(env, ZeroPolicy(env.action_spec), 2, seed=5)
        >>> b = evaluate_policy(env, ZeroPolicy(env.action_spec), 2, seed=5)
        >>> a["returns"] == b["returns"], len(a["returns"])
        (True, 2)
        >>> env.close()
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from mspp_torchrl.envs import episode_limit
    from mspp_torchrl.reporting import render_frame

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    limit = episode_limit(env) if limit is None else limit
    pixels = getattr(env.base_env, "from_pixels", False)
    obs_key = getattr(env.base_env, "obs_key", "observation")
    returns, frames = [], []
    devices = [torch.cuda.current_device()] if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=devices), set_exploration_type(
        ExplorationType.DETERMINISTIC
    ), torch.no_grad():
        torch.manual_seed(seed)
        env.set_seed(seed)
        for k in range(episodes):
            keep = record and k == 0
            td = env.reset()
            if keep and not pixels:
                frames.append(render_frame(env))

            def on_step(*_args, _keep=keep):
                if _keep and not pixels:
                    frames.append(render_frame(env))

            traj = env.rollout(limit, policy, tensordict=td, auto_reset=False,
                               break_when_any_done=True, callback=on_step)
            returns.append(float(traj.get(("next", "reward")).sum()))
            if keep and pixels:
                frames.extend(traj.get(obs_key).cpu().unbind(0))
                frames.append(traj.get(("next", obs_key))[-1].cpu())
    out = summarize_returns(returns)
    out["frames"] = torch.stack(frames) if frames else None
    return out


def evaluate_run(run: Any, *, episodes: int | None = None, record: bool = False) -> dict[str, Any]:
    """Deterministic episodes of a run's acting policy on its fixed evaluation episodes.

    Every evaluation replays the same initial states (the eval env re-seeded with the run's
    evaluation seed; see [`evaluate_policy`][mspp_torchrl.evaluate.evaluate_policy]), so the
    learning curve compares like with like and the reference policies of ``mspp-eval`` and
    ``benchmarks/`` meet the same episodes. Torch's RNG is forked: evaluating does not change
    what training draws next. The training loop evaluates with it
    ([`Session`][mspp_torchrl.session.Session]).

    Args:
        run: a [`Run`][mspp_torchrl.runs.Run] (its ``eval_env``, ``policy``, ``eval_seed``,
            ``episode_limit`` and ``cfg.eval_episodes``).
        episodes: number of episodes (default ``cfg.eval_episodes``).
        record: also return the first episode's frames.

    Returns:
        ``{"mean", "std", "returns", "frames"}``.

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> from mspp_torchrl.runs import build_run
        >>> run = build_run(make_config("debug", algo="dreamer"))
        >>> result = evaluate_run(run, episodes=1)
        >>> len(result["returns"]), result["frames"] is None
        (1, True)
        >>> evaluate_run(run, episodes=1)["returns"] == result["returns"]  # same episodes
        True
        >>> run.close()
    """
    episodes = run.cfg.eval_episodes if episodes is None else episodes
    return evaluate_policy(run.eval_env, run.policy, episodes, seed=run.eval_seed,
                           limit=run.episode_limit, record=record)


# ---------------------------------------------------------------------------------------------
# mspp-eval
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mspp-eval",
        description="Evaluate a saved mspp-train run (deterministic episodes on its evaluation "
        "seed) beside reference policies on the same episodes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a run directory written by mspp-train")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--act", choices=("planner", "actor"), default="planner",
                        help="act with the run's planner, or with agent i = 1's actor alone")
    parser.add_argument("--seed", type=int, default=None,
                        help="initial-state seed (default: the run's evaluation seed)")
    parser.add_argument("--video", type=Path, default=None,
                        help="write the first episode as an mp4 here (an existing file is kept)")
    parser.add_argument("--json", type=Path, default=None,
                        help="write the results as JSON here (an existing file is kept)")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the reference policies")
    parser.add_argument("--device", default="cpu", help="torch device to evaluate on")
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``mspp-eval`` console script (see the module docstring); returns the exit status."""
    from mspp_torchrl.config import ConfigError

    parser = _parser()
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes={args.episodes}: must be >= 1")
    if args.seed is not None and not 0 <= args.seed < 2**32:
        parser.error(f"--seed={args.seed}: must lie in [0, 2**32)")
    for flag, path in (("--video", args.video), ("--json", args.json)):
        if path is not None and path.exists():
            parser.error(f"{flag}={str(path)!r}: already exists (not overwritten)")

    from mspp_torchrl.diagnostics import reference_policies
    from mspp_torchrl.envs import video_fps
    from mspp_torchrl.reporting import write_video
    from mspp_torchrl.runs import load_run

    try:
        run = load_run(args.run_dir, device=args.device)
    except ConfigError as err:
        print(f"mspp-eval: {err}", file=sys.stderr)
        return 2
    cfg = run.cfg
    if args.act == "actor" and run.agents is None:
        parser.error(f"--act=actor: the run {str(args.run_dir)!r} (algo=planet) has no actor")
    torch.set_num_threads(max(cfg.num_threads, 1) if cfg.num_threads else torch.get_num_threads())
    seed = run.eval_seed if args.seed is None else args.seed
    policy = run.policy if args.act == "planner" else run.make_policy(
        run.make_planner(mode="dreamer"))
    steps = run.checkpoint["state"].get("env_steps")
    print(f"mspp-eval: {args.run_dir} (algo={cfg.algo}, env={cfg.env}, {steps} env steps), "
          f"{args.episodes} deterministic episodes, seed {seed}")
    result = evaluate_policy(run.eval_env, policy, args.episodes, seed=seed,
                             record=args.video is not None)
    frames = result.pop("frames")
    print(f"  {args.act:<10} return {result['mean']:8.1f} +- {result['std']:.1f}")
    results: dict[str, Any] = {args.act: result}
    if not args.no_reference:
        for name, ref in reference_policies(run.eval_env).items():
            res = evaluate_policy(run.eval_env, ref, args.episodes, seed=seed)
            res.pop("frames")
            results[name] = res
            print(f"  {name:<10} return {res['mean']:8.1f} +- {res['std']:.1f}  (reference)")
    if args.video is not None and frames is not None:
        write_video(frames, args.video, fps=video_fps(run.eval_env), overwrite=False)
        print(f"  video: {args.video}")
    if args.json is not None:
        payload = {"run_dir": str(args.run_dir), "algo": cfg.algo, "env": cfg.env,
                   "env_steps": steps, "seed": seed, "episodes": args.episodes,
                   "act": args.act, "results": results}
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
        print(f"  json: {args.json}")
    run.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
