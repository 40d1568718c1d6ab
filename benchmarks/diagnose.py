"""Take learning apart: reference policies, the planner with the true simulator, a trained run.

Three subcommands, each printing a table and optionally writing JSON (``--json PATH``; an
existing file is kept; its ``arguments`` are every flag the command ran with (task, frame skip,
seed, search settings); a value that is not a finite number, e.g. a foresight window no episode
reached, is written as ``null``, so any JSON reader takes the file):

``references``: the reference policies (zero action, uniform random, the scripted controller
where one exists) on a task's evaluation episodes::

    python benchmarks/diagnose.py references --env dmc:cartpole-balance --episodes 10

``--hold 2 3 4`` adds each reference policy holding its action for 2, 3 and 4 agent steps
(``ActionRepeat``): the ceiling of the control rate of a single pruning agent i acting alone
(``algo=dreamer dreamer_repeat=i``), e.g. whether the scripted controller still balances when it
re-decides only every i agent steps.

``oracle``: ``MSPPPlanner`` planning with the true simulator
(``mspp_torchrl.diagnostics.OracleModel`` for DMC tasks, ``GymOracleModel`` for Gymnasium
MuJoCo tasks, whose every candidate runs through the task's own ``step``: slower) for one or
more planner settings, so a setting is judged with learning taken out. ``--value
zero-rollout`` adds a crude terminal value (the discounted return of 100 steps of the zero
action from the plan's last state)::

    python benchmarks/diagnose.py oracle --env dmc:cartpole-balance --episodes 2 \\
        --candidates 100 --top-k 10 --optim-steps 4 --horizon 8 --value none zero-rollout

``run RUN_DIR``: a trained run's world model and agents acted with several policies on the
run's evaluation episodes (its planner as trained, the planner with and without the agents'
terminal value, agent i = 1's actor alone (a single-agent run's agent i, every i steps and
every step), optionally a longer horizon, a wider search or
other planner arguments), the reference policies on the same episodes, the action-contrast
check of the world model and, for a model with a continuation head (``continue_head=true``),
its termination foresight (``mspp_torchrl.diagnostics.termination_foresight``: the predicted
survival of the last k steps before each real end of an episode); ``--terminal-obs INDEX``
reads one observation entry at the replay's terminated steps beside all stored steps
(``mspp_torchrl.diagnostics.terminal_observations``)::

    python benchmarks/diagnose.py run runs/<run> --episodes 5 \\
        --planner proposal=gaussian --planner proposal=broadcast --planner min_std=0.5

The default seed is the evaluation seed of a run with seed 0 (``mspp_torchrl.runs.eval_seed``),
so ``references`` and ``oracle`` meet the evaluation episodes of ``mspp-train seed=0``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from mspp_torchrl.envs import backend  # noqa: E402


def _positive(name: str):
    def check(text: str) -> int:
        value = int(text)
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name} must be >= 1, got {value}")
        return value

    return check


#: ``MSPPPlanner`` arguments that ``run --planner`` may change (the models and keys stay the
#: run's).
PLANNER_FIELDS = ("proposal", "planning_horizon", "optim_steps", "num_candidates", "top_k",
                  "min_std", "max_std", "sample_prior", "keep_elites", "smoothing",
                  "discount")


def _planner_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``run --planner`` as ``(key, value)``: an int, a float, a bool or text.

    Examples:
        >>> _planner_override("min_std=0.5"), _planner_override("proposal=gaussian")
        (('min_std', 0.5), ('proposal', 'gaussian'))
        >>> _planner_override("top_k=20"), _planner_override("sample_prior=false")
        (('top_k', 20), ('sample_prior', False))
    """
    key, sep, raw = text.partition("=")
    if not sep or key not in PLANNER_FIELDS:
        raise argparse.ArgumentTypeError(
            f"--planner {text!r}: expected KEY=VALUE with KEY one of {', '.join(PLANNER_FIELDS)}")
    if raw.lower() in ("true", "false"):
        return key, raw.lower() == "true"
    for kind in (int, float):
        try:
            return key, kind(raw)
        except ValueError:
            pass
    return key, raw


def build_parser() -> argparse.ArgumentParser:
    from mspp_torchrl.runs import eval_seed

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--episodes", type=_positive("--episodes"), default=2,
                        help="deterministic episodes per policy")
    common.add_argument("--json", type=Path, default=None, help="write the results here")
    common.add_argument("--threads", type=_positive("--threads"), default=1,
                        help="torch threads")
    task = argparse.ArgumentParser(add_help=False)
    task.add_argument("--env", default="dmc:cartpole-balance", help="the task")
    task.add_argument("--frame-skip", type=_positive("--frame-skip"), default=2,
                      help="simulator steps per agent step")
    task.add_argument("--seed", type=int, default=eval_seed(0),
                      help="initial-state seed (default: a seed-0 run's evaluation seed)")
    fmt = argparse.ArgumentDefaultsHelpFormatter
    refs = sub.add_parser("references", parents=[common, task], formatter_class=fmt,
                          help="reference policies on a task's evaluation episodes")
    refs.add_argument("--hold", type=_positive("--hold"), nargs="+", default=[],
                      help="also each policy holding its action for these many agent steps "
                           "(1: the policies as they are, not repeated)")
    oracle = sub.add_parser("oracle", parents=[common, task], formatter_class=fmt,
                            help="the planner with the true simulator as its model")
    oracle.add_argument("--candidates", type=_positive("--candidates"), default=100, help="J")
    oracle.add_argument("--top-k", type=_positive("--top-k"), default=10, help="K")
    oracle.add_argument("--optim-steps", type=_positive("--optim-steps"), default=4, help="U")
    oracle.add_argument("--horizon", type=_positive("--horizon"), nargs="+", default=[8],
                        help="planning horizons to try")
    oracle.add_argument("--value", nargs="+", choices=("none", "zero-rollout"),
                        default=["none"], help="terminal values to try")
    oracle.add_argument("--value-steps", type=_positive("--value-steps"), default=100,
                        help="steps of the zero-rollout value")
    oracle.add_argument("--discount", type=float, default=0.99,
                        help="per-step discount of the score (with a value; 1 without)")
    oracle.add_argument("--smoothing", type=float, default=1.0, help="Eq. 29's alpha")
    oracle.add_argument("--min-std", type=float, default=0.0, help="lower bound of the CEM std")
    oracle.add_argument("--limit", type=_positive("--limit"), default=None,
                        help="steps per episode (default: the whole episode)")
    run = sub.add_parser("run", parents=[common], formatter_class=fmt,
                         help="a trained run: acting ablation, references, action contrast")
    run.add_argument("run_dir", type=Path, help="a run directory of mspp-train")
    run.add_argument("--long-horizon", type=int, default=0,
                     help="also act with this planning horizon (0: skip)")
    run.add_argument("--wide-search", type=int, nargs=2, default=None, metavar=("J", "K"),
                     help="also act with J candidates and the top K of them")
    run.add_argument("--planner", nargs="+", action="append", default=[], metavar="KEY=VALUE",
                     type=_planner_override,
                     help="also act with the run's planner with these MSPPPlanner arguments "
                          "changed, e.g. --planner proposal=gaussian --planner min_std=0.5 "
                          "(repeatable; one variant each)")
    run.add_argument("--contrast-episodes", type=int, default=2,
                     help="held-out episodes of the action-contrast check (0: skip)")
    run.add_argument("--contrast-horizon", type=int, default=None,
                     help="steps per sequence of the check (default: the planning horizon)")
    run.add_argument("--foresight-episodes", type=int, default=2,
                     help="held-out episodes of the termination-foresight check of a model "
                          "with a continuation head (0: skip)")
    run.add_argument("--terminal-obs", type=int, default=None, metavar="INDEX",
                     help="observation entry to read at the replay's terminated steps "
                          "(e.g. 0: Ant-v5's torso height), beside all stored steps")
    run.add_argument("--above", type=float, default=None,
                     help="with --terminal-obs: also count the steps whose entry exceeds this")
    return parser


def _row(name: str, result: dict[str, Any], seconds: float, note: str = "") -> str:
    returns = ", ".join(f"{r:.1f}" for r in result["returns"])
    return (f"  {name:<34} {result['mean']:8.1f} +- {result['std']:6.1f}  ({returns}; "
            f"{seconds:.0f} s){note}")


def references(env, episodes: int, seed: int, holds: list[int] | None = None
               ) -> dict[str, Any]:
    """Every reference policy of ``env`` on the episodes of ``seed``; for each ``hold`` i > 1
    also each policy re-deciding every i agent steps (``"<name>, held i"``)."""
    from mspp_torchrl.diagnostics import reference_policies
    from mspp_torchrl.evaluate import evaluate_policy
    from mspp_torchrl.transforms import ActionRepeat

    policies = {}
    for name, policy in reference_policies(env).items():
        policies[name] = policy
        for hold in holds or []:
            if hold > 1:
                policies[f"{name}, held {hold}"] = ActionRepeat(policy, repeat=hold)
    out = {}
    for name, policy in policies.items():
        t0 = time.time()
        result = evaluate_policy(env, policy, episodes, seed=seed)
        result.pop("frames")
        out[name] = dict(result, seconds=time.time() - t0)
        print(_row(name, result, out[name]["seconds"], "  (reference)"), flush=True)
    return out


def oracle_settings(args) -> dict[str, Any]:
    """The oracle planner for every (horizon, value) pair of the arguments."""
    from mspp_torchrl.diagnostics import OraclePolicy, oracle_model, rollout_value_fn
    from mspp_torchrl.envs import make_env
    from mspp_torchrl.evaluate import evaluate_policy
    from mspp_torchrl.planners import MSPPPlanner
    from mspp_torchrl.world_model import RSSMWorldModelEnv

    env = make_env(args.env, frame_skip=args.frame_skip, seed=args.seed)
    try:
        oracle = oracle_model(env)
    except ValueError as err:  # a Gymnasium task without MuJoCo physics (Pendulum, ...)
        env.close()
        print(f"diagnose.py: error: --env {args.env}: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    out = {}
    for horizon in args.horizon:
        for value in args.value:
            value_fn = None
            if value == "zero-rollout":
                value_fn = rollout_value_fn(oracle, steps=args.value_steps,
                                            discount=args.discount)
            planner = MSPPPlanner(
                RSSMWorldModelEnv(oracle), proposal="gaussian", planning_horizon=horizon,
                optim_steps=args.optim_steps, num_candidates=args.candidates,
                top_k=args.top_k, smoothing=args.smoothing, min_std=args.min_std,
                value_fn=value_fn,
                discount=args.discount if value_fn is not None else 1.0,
            )
            name = (f"J{args.candidates}/K{args.top_k}/U{args.optim_steps}/H{horizon}"
                    f" value={value}" + (f" min_std={args.min_std}" if args.min_std else ""))
            t0 = time.time()
            result = evaluate_policy(env, OraclePolicy(env, planner), args.episodes,
                                     seed=args.seed, limit=args.limit)
            result.pop("frames")
            out[name] = dict(result, seconds=time.time() - t0, horizon=horizon, value=value)
            print(_row(name, result, out[name]["seconds"]), flush=True)
    env.close()
    oracle.close()
    return out


def run_ablation(args) -> dict[str, Any]:
    """Acting ablation, references and action contrast of a trained run."""
    from mspp_torchrl.diagnostics import (
        NoSimulatorError,
        action_contrast,
        terminal_observations,
        termination_foresight,
    )
    from mspp_torchrl.evaluate import evaluate_policy
    from mspp_torchrl.planners import agents_value_fn
    from mspp_torchrl.runs import load_run

    run = load_run(args.run_dir)
    cfg = run.cfg
    seed = run.eval_seed
    ends = None
    if args.terminal_obs is not None:  # first: a wrong index fails before the long parts
        try:
            ends = terminal_observations(run, args.terminal_obs, above=args.above)
        except ValueError as err:
            run.close()
            print(f"diagnose.py: error: --terminal-obs {args.terminal_obs}: {err}",
                  file=sys.stderr)
            raise SystemExit(2) from None
    print(f"{args.run_dir} (algo={cfg.algo}, {run.checkpoint['state']['env_steps']} env steps),"
          f" {args.episodes} deterministic episodes each, evaluation seed {seed}")
    variants: dict[str, Any] = {"as trained": run.policy}
    if run.agents is not None:
        value = agents_value_fn(run.agents.values, reduce="mean")
        variants["planner, agents' terminal value"] = run.make_policy(run.make_planner(
            value_fn=value, discount=cfg.gamma))
        variants["planner, no terminal value"] = run.make_policy(run.make_planner(
            value_fn=None, discount=1.0))
        actor = run.make_actor_policy()  # i = 1, or a single-agent run's one agent
        variants[f"actor i={actor.repeat} alone"] = run.make_policy(
            actor, decide_every=actor.repeat)
        if actor.repeat > 1:  # the same actor asked at every step instead of every i
            variants[f"actor i={actor.repeat}, every step"] = run.make_policy(actor)
    if args.long_horizon:
        variants[f"planner, horizon {args.long_horizon}"] = run.make_policy(
            run.make_planner(planning_horizon=args.long_horizon))
    if args.wide_search:
        wide_j, wide_k = args.wide_search
        variants[f"planner, J{wide_j}/K{wide_k}"] = run.make_policy(
            run.make_planner(num_candidates=wide_j, top_k=wide_k))
    for overrides in args.planner:
        name = "planner, " + " ".join(f"{key}={value}" for key, value in overrides)
        variants[name] = run.make_policy(run.make_planner(**dict(overrides)))
    out: dict[str, Any] = {"run_dir": str(args.run_dir), "seed": seed, "acting": {}}
    for name, policy in variants.items():
        t0 = time.time()
        result = evaluate_policy(run.eval_env, policy, args.episodes, seed=seed)
        result.pop("frames")
        out["acting"][name] = dict(result, seconds=time.time() - t0)
        print(_row(name, result, out["acting"][name]["seconds"]), flush=True)
    out["references"] = references(run.eval_env, args.episodes, seed)
    check = None
    if args.contrast_episodes > 0 and backend(cfg.env).kind in ("dmc", "gym"):
        t0 = time.time()
        try:
            check = action_contrast(run, episodes=args.contrast_episodes,
                                    horizon=args.contrast_horizon)
        except NoSimulatorError as err:  # a Gymnasium task without MuJoCo physics
            out["contrast"] = {"skipped": str(err)}
            print(f"  action contrast: not measured ({err})")
    if check is not None:
        out["contrast"] = check
        print(f"  action contrast, {check['horizon']} steps, {check['starts']} starts x "
              f"{check['sequences']} sequences: rank correlation "
              f"{check['rank_correlation']:.3f}, spread ratio (predicted / true) "
              f"{check['spread_ratio']:.3f}, mean |error| {check['mean_abs_error']:.3f} "
              f"({time.time() - t0:.0f} s)")
        for name, pred, true in zip(check["sequence_names"], check["predicted"], check["true"]):
            print(f"    {name:<14} predicted {pred:7.3f}  true {true:7.3f}")
    if args.foresight_episodes > 0 and not cfg.continue_head:
        print("  termination foresight: not measured (continue_head=false: no continuation "
              "head)")
    if args.foresight_episodes > 0 and cfg.continue_head:
        t0 = time.time()
        sight = termination_foresight(run, episodes=args.foresight_episodes)
        out["foresight"] = sight
        print(f"  termination foresight, {sight['episodes']} episodes ({sight['ended']} ended; "
              f"lengths {sight['lengths']}; {time.time() - t0:.0f} s): predicted survival of "
              "the k steps")
        print("    k            " + " ".join(f"{k:>6d}" for k in range(1, sight["horizon"] + 1)))
        for name in ("before_end", "no_end"):
            print(f"    {name:<12} " + " ".join(f"{v:6.3f}" for v in sight[name]))
    if ends is not None:
        out["terminal_observations"] = ends
        print(f"  observation[{args.terminal_obs}] in the replay: {ends['ended']} of "
              f"{ends['rows']} steps terminated; quantiles {ends['quantiles']} at those ends "
              + " ".join(f"{v:.3f}" for v in ends["terminal"]) + ", at the stored steps' starts "
              + " ".join(f"{v:.3f}" for v in ends["all"]))
        if args.above is not None:
            print(f"    above {args.above}: {ends['terminal_above']} of the ends, "
                  f"{ends['all_above']} of the steps' starts")
    run.close()
    return out


def strict_json(value: Any) -> Any:
    """``value`` with every float that is not finite (NaN, +-inf) replaced by ``None``.

    ``json.dumps`` writes those as the bare words ``NaN``/``Infinity``, which only Python's
    reader accepts.

    Examples:
        >>> strict_json({"a": [1.0, float("nan")], "b": (float("inf"), 2)})
        {'a': [1.0, None], 'b': [None, 2]}
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    return value


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.json is not None and args.json.exists():
        parser.error(f"--json {args.json}: already exists (not overwritten)")
    if args.command == "run":
        for flag in ("long_horizon", "contrast_episodes", "foresight_episodes"):
            if getattr(args, flag) < 0:
                parser.error(f"--{flag.replace('_', '-')} {getattr(args, flag)}: must be >= 0")
        if args.wide_search and not 2 <= args.wide_search[1] <= args.wide_search[0]:
            parser.error(f"--wide-search {args.wide_search[0]} {args.wide_search[1]}: "
                         "need 2 <= K <= J")
        if args.above is not None and args.terminal_obs is None:
            parser.error(f"--above {args.above}: needs --terminal-obs INDEX")
        if not (args.run_dir / "checkpoint.pt").is_file():
            parser.error(f"run_dir {args.run_dir}: no checkpoint.pt there")
    else:
        if not 0 <= args.seed < 2**32:
            parser.error(f"--seed {args.seed}: must lie in [0, 2**32)")
        if args.command == "oracle":
            if args.top_k < 2 or args.top_k > args.candidates:
                parser.error(f"--top-k {args.top_k}: must lie in [2, --candidates "
                             f"({args.candidates})]")
            try:
                kind = backend(args.env).kind
            except ValueError as err:
                parser.error(f"--env {args.env}: {err}")
            if kind not in ("dmc", "gym"):
                parser.error(f"--env {args.env}: the oracle supports DMC and Gymnasium MuJoCo "
                             "tasks only")
    torch.set_num_threads(args.threads)
    if args.command == "references":
        from mspp_torchrl.envs import make_env

        env = make_env(args.env, frame_skip=args.frame_skip, seed=args.seed)
        print(f"{args.env}, frame skip {args.frame_skip}, {args.episodes} episodes, "
              f"seed {args.seed}")
        result: dict[str, Any] = {"references": references(env, args.episodes, args.seed,
                                                           args.hold)}
        env.close()
    elif args.command == "oracle":
        print(f"{args.env}, frame skip {args.frame_skip}, oracle planner, {args.episodes} "
              f"episodes, seed {args.seed}")
        result = {"oracle": oracle_settings(args)}
    else:
        result = run_ablation(args)
    if args.json is not None:
        # Every flag beside the results (the task, frame skip and seed among them), so the file
        # says what produced it; the output path itself is left out.
        arguments = {k: v for k, v in vars(args).items() if k not in ("command", "json")}
        payload = strict_json({"command": args.command, "arguments": arguments, **result})
        args.json.write_text(json.dumps(payload, indent=2, default=str, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
