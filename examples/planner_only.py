"""``MSPPPlanner`` alone: MSPP's cross-entropy fusion vs PlaNet's CEM on the same state.

Takes a world model with its pruning agents (``--checkpoint`` of ``mspp-train``, or a fresh
model trained briefly on random data, as in ``imagine.py``), filters a few real steps into
the latent (s_t, h_t), and plans from that one latent with ``proposal="broadcast"`` (iteration 0
drawn from the agents, Algorithm 1) and ``proposal="gaussian"`` (iteration 0 from N(0, I)), with
the same seeds. For each trial it prints the chosen action, the predicted return of the
plan, the elites' mean return and, for ``mspp``, each agent's share of the top K. Then it
uses each mode as an MPC controller for a few real steps (``--mpc-steps``) and prints the
real return::

    python examples/planner_only.py
    python examples/planner_only.py --checkpoint runs/<run> --mpc-steps 200
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from imagine import (  # noqa: E402  (this script's folder is on sys.path)
    MINIMUM,
    check_args,
    fresh_model,
    load_checkpoint,
    start_latent,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from mspp_torchrl.console import plain_logs_unless_tty  # noqa: E402
from mspp_torchrl.envs import make_env  # noqa: E402
from mspp_torchrl.planners import MSPPPlanner  # noqa: E402
from mspp_torchrl.policy import make_real_world_policy  # noqa: E402
from mspp_torchrl.runs import read_run_config  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", default=None,
                   help="mspp-train run directory or its checkpoint.pt (None: a fresh model)")
    p.add_argument("--env", default="dmc:cartpole-balance", help="task of a fresh model")
    p.add_argument("--pixels", action="store_true", help="fresh model: pixel observations")
    p.add_argument("--repeats", type=int, nargs="+", default=[1, 2, 3, 4],
                   help="fresh model: the agents' repeats I")
    p.add_argument("--state-dim", type=int, default=16,
                   help="fresh model: size of the RSSM state s_t")
    p.add_argument("--belief-dim", type=int, default=64,
                   help="fresh model: size of the RSSM belief h_t")
    p.add_argument("--hidden", type=int, default=64, help="fresh model: network widths")
    p.add_argument("--collect-steps", type=int, default=200,
                   help="fresh model: random-action env steps to train on")
    p.add_argument("--train-updates", type=int, default=None,
                   help="fresh model: updates (None: 50 for states, 10 for pixels)")
    p.add_argument("--context", type=int, default=5, help="real steps before planning")
    # Algorithm 1's sizes (paper / reference-code defaults).
    p.add_argument("--planning-horizon", type=int, default=8, help="H: planning horizon")
    p.add_argument("--optim-steps", type=int, default=10, help="U: CEM iterations")
    p.add_argument("--candidates", type=int, default=1200, help="J: CEM candidates")
    p.add_argument("--top-k", type=int, default=100,
                   help="K: candidates kept to refit the CEM Gaussian (2 <= K <= J)")
    p.add_argument("--trials", type=int, default=3, help="plans per mode from the same state")
    p.add_argument("--mpc-steps", type=int, default=30,
                   help="real steps of closed-loop MPC per mode (0: skip)")
    p.add_argument("--seed", type=int, default=0, help="seed of torch and the env")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    """The arguments, checked: a bad value exits with status 2 and one line naming the flag."""
    p = build_parser()
    minimum = {**{k: v for k, v in MINIMUM.items() if k != "--steps"},  # imagine.py's only
               "--planning-horizon": 1, "--optim-steps": 1, "--candidates": 1, "--top-k": 2,
               "--trials": 1, "--mpc-steps": 0}
    args = check_args(p, p.parse_args(argv), minimum)
    if args.top_k > args.candidates:
        p.error(f"--top-k {args.top_k}: must be <= --candidates ({args.candidates})")
    # A checkpoint's agents are known only once it is loaded; MSPPPlanner checks them then.
    if args.checkpoint is None and args.candidates < len(args.repeats):
        p.error(f"--candidates {args.candidates}: must be >= the number of agents "
                f"({len(args.repeats)}, --repeats)")
    return args


def fmt_share(repeats, share) -> str:
    return " ".join(f"i={r}:{float(s):.3f}" for r, s in zip(repeats, share))


def main(argv=None) -> dict:
    args = parse_args(argv)
    plain_logs_unless_tty()  # no colour codes in TorchRL's log lines in a file
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    wm, agents, env = load_checkpoint(args.checkpoint) if args.checkpoint else fresh_model(args)
    wm.eval()
    obs_key = env.base_env.obs_key
    state, belief, _ = start_latent(wm, env, args.context)  # the same (s_t, h_t) for all
    env.close()
    repeats = list(agents.repeats)
    if args.candidates < len(repeats):  # the checkpoint's agents (a fresh model's: parse_args)
        build_parser().error(f"--candidates {args.candidates}: must be >= the number of the "
                             f"checkpoint's agents ({len(repeats)})")

    sizes = dict(planning_horizon=args.planning_horizon, optim_steps=args.optim_steps,
                 num_candidates=args.candidates, top_k=args.top_k)
    planners = {
        "mspp": MSPPPlanner(world_model=wm, agents=agents, proposal="broadcast", **sizes),
        "planet": MSPPPlanner(world_model=wm, proposal="gaussian", **sizes),
    }
    results: dict[str, list] = {mode: [] for mode in planners}
    # ---- the same state, several trials (the same seed per trial for both modes) --------------
    for trial in range(args.trials):
        for mode, planner in planners.items():
            torch.manual_seed(args.seed + trial)
            t = time.time()
            action, metrics = planner.plan(state, belief)  # deterministic: no exploration noise
            ms = 1000 * (time.time() - t)
            line = (f"trial {trial} {mode:6s}: action {float(action[0, 0]):+.3f} | predicted "
                    f"return {float(metrics['return'][0, 0]):8.3f} | elite return "
                    f"{float(metrics['elite_return'][0, 0]):8.3f} | {ms:6.0f} ms")
            if mode == "mspp":
                line += f"\n  top_k_share        {fmt_share(repeats, metrics['top_k_share'][0])}"
                line += (f"\n  iter0_top_k_share  "
                         f"{fmt_share(repeats, metrics['iter0_top_k_share'][0])}")
            print(line)
            results[mode].append({k: v[0].clone() for k, v in metrics.items()})
    for mode, runs in results.items():
        ret = torch.stack([r["return"][0] for r in runs])
        std = float(ret.std()) if len(runs) > 1 else 0.0
        print(f"{mode:6s}: predicted return {float(ret.mean()):.3f} +- {std:.3f} "
              f"over {len(runs)} trials")

    # ---- closed-loop MPC in the real env -----------------------------------------------------
    mpc = {}
    if args.mpc_steps > 0:
        if args.checkpoint:
            path = Path(args.checkpoint)
            cfg = read_run_config(path if path.is_dir() else path.parent)
            name, env_kwargs = cfg.env, dict(from_pixels=cfg.from_pixels,
                                             frame_skip=cfg.frame_skip)
        else:
            name, env_kwargs = args.env, dict(from_pixels=args.pixels)
        for mode, planner in planners.items():
            torch.manual_seed(args.seed)
            policy = make_real_world_policy(wm, planner, observation_key=obs_key)
            real = make_env(name, seed=args.seed, **env_kwargs)
            real.append_transform(policy.make_tensordict_primer())  # carries the belief
            t = time.time()
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                traj = real.rollout(args.mpc_steps, policy, break_when_any_done=True)
            real.close()
            ret = float(traj["next", "reward"].sum())
            line = (f"MPC {mode:6s}: real return {ret:7.2f} over {traj.shape[0]} steps "
                    f"({1000 * (time.time() - t) / traj.shape[0]:.0f} ms/step)")
            if mode == "mspp":
                line += " | mean top_k_share " + fmt_share(
                    repeats, traj["planner", "top_k_share"].mean(0))
            print(line)
            mpc[mode] = ret
    print(f"done in {time.time() - t0:.1f}s")
    return {"results": results, "mpc": mpc}


if __name__ == "__main__":
    main()
