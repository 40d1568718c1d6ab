"""Deterministic evaluation of an acting policy, and the ``mspp-eval RUN_DIR`` command.

[`evaluate_policy`][mspp_torchrl.episodes.evaluate_policy] (defined in
[`mspp_torchrl.episodes`][mspp_torchrl.episodes] and re-exported here, as is
``summarize_returns``) runs deterministic episodes of a policy from the fixed initial states of a
seed. Training evaluations, ``mspp-eval`` and the reference policies of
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

# The episode loop lives below the diagnostics that use it (mspp_torchrl.episodes); this module
# (the mspp-eval command) sits above them and re-exports it under its documented name.
from mspp_torchrl.episodes import evaluate_policy, summarize_returns

__all__ = ["evaluate_policy", "evaluate_run", "main", "summarize_returns"]


def evaluate_run(run: Any, *, episodes: int | None = None, record: bool = False,
                 frame_size: int | None = None) -> dict[str, Any]:
    """Deterministic episodes of a run's acting policy on its fixed evaluation episodes.

    Every evaluation replays the same initial states (the eval env re-seeded with the run's
    evaluation seed; see [`evaluate_policy`][mspp_torchrl.episodes.evaluate_policy]), so the
    learning curve compares like with like and the reference policies of ``mspp-eval`` and
    ``benchmarks/`` meet the same episodes. Torch's RNG is forked: evaluating does not change
    what training draws next. The training loop evaluates with it
    ([`Session`][mspp_torchrl.session.Session]).

    Args:
        run: a [`Run`][mspp_torchrl.runs.Run] (its ``eval_env``, ``policy``, ``eval_seed``,
            ``episode_limit`` and ``cfg.eval_episodes``).
        episodes: number of episodes (default ``cfg.eval_episodes``).
        record: also return the first episode's frames.
        frame_size: their height and width (default: the observation's; see
            [`evaluate_policy`][mspp_torchrl.episodes.evaluate_policy]).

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
                           limit=run.episode_limit, record=record, frame_size=frame_size)


# ---------------------------------------------------------------------------------------------
# mspp-eval
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mspp-eval",
        description="Evaluate a saved mspp-train run (deterministic episodes on its evaluation "
        "seed) beside reference policies on the same episodes.",
        formatter_class=_HelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a run directory written by mspp-train")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--act", choices=("planner", "actor"), default="planner",
                        help="act with the run's planner, or with one agent's actor alone (i = 1; "
                             "the run's agent for algo=dreamer), re-deciding every i steps")
    parser.add_argument("--seed", type=int, default=None,
                        help="initial-state seed (default: the run's evaluation seed)")
    parser.add_argument("--video", type=Path, default=None,
                        help="write the first episode as an mp4 here (an existing file is kept)")
    parser.add_argument("--json", type=Path, default=None,
                        help="write the results as JSON here (an existing file is kept)")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the reference policies")
    parser.add_argument("--device", default="cpu",
                        help="torch device to evaluate on: auto, cpu, cuda or cuda:<n>")
    return parser


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds ``(default: ...)`` to an option's help, unless the help says it already, the
    default is ``None`` (the help says what happens without the option) or it is a flag."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        flag = action.nargs == 0 and action.default is False
        if flag or action.default is None or "(default:" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def _fail(message: str) -> int:
    print(f"mspp-eval: {' '.join(message.split())}", file=sys.stderr)
    return 2


def _evaluate_loaded(run, args: argparse.Namespace) -> int:
    """``main`` after the run is loaded: act, print, write; the exit status."""
    from mspp_torchrl.diagnostics import reference_policies
    from mspp_torchrl.envs import video_fps
    from mspp_torchrl.reporting import write_video

    cfg = run.cfg
    if args.act == "actor" and run.agents is None:
        return _fail(f"--act=actor: the run {str(args.run_dir)!r} (algo=planet) has no actor; "
                     "act with --act planner")
    torch.set_num_threads(max(cfg.num_threads, 1) if cfg.num_threads else torch.get_num_threads())
    seed = run.eval_seed if args.seed is None else args.seed
    if args.act == "planner":
        policy = run.policy
    else:
        try:
            actor = run.make_actor_policy()
        except ValueError as err:  # an MSPP run without agent i = 1
            return _fail(f"--act=actor: the run {str(args.run_dir)!r} has no agent i = 1 "
                         f"({err}); act with --act planner")
        policy = run.make_policy(actor, decide_every=actor.repeat)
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
    return 0


def main(argv: list[str] | None = None) -> int:
    """The ``mspp-eval`` console script (see the module docstring); returns the exit status.

    A bad ``--device``, a directory that is not a run, a damaged or foreign ``checkpoint.pt``,
    a ``config.json`` that does not fit the checkpoint, or ``--act actor`` on a run without
    agent i = 1 (``algo=planet``, or MSPP ``repeats`` without 1) is one ``mspp-eval: ...``
    line on stderr and exit status 2 (usage errors are argparse's, also status 2).

    Examples:
        >>> import contextlib, io, tempfile
        >>> with contextlib.redirect_stderr(io.StringIO()) as err:
        ...     status = main([tempfile.mkdtemp(), "--device", "gpu0"])
        >>> status, err.getvalue()
        (2, "mspp-eval: --device='gpu0': expected 'auto', 'cpu', 'cuda' or 'cuda:<n>'\\n")
    """
    from mspp_torchrl.checkpoint import CheckpointError
    from mspp_torchrl.config import ConfigError
    from mspp_torchrl.config.validation import _check_device

    parser = _parser()
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes={args.episodes}: must be >= 1")
    if args.seed is not None and not 0 <= args.seed < 2**32:
        parser.error(f"--seed={args.seed}: must lie in [0, 2**32)")
    for flag, path in (("--video", args.video), ("--json", args.json)):
        if path is not None and path.exists():
            parser.error(f"{flag}={str(path)!r}: already exists (not overwritten)")
    try:
        _check_device(args.device)  # before loading: "--device=<value>: <why>"
    except ConfigError as err:
        return _fail(f"--{err}")

    from mspp_torchrl.runs import load_run

    try:
        run = load_run(args.run_dir, device=args.device)
    except (ConfigError, CheckpointError) as err:
        return _fail(str(err))
    try:
        return _evaluate_loaded(run, args)
    finally:
        run.close()


if __name__ == "__main__":
    sys.exit(main())
