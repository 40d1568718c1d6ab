"""Per-action latency of MSPPPlanner vs TorchRL's CEMPlanner over the same RSSM world model.

Latents only: both planners get ``{state, belief}`` of one env (batch ``[]``) and roll the
same [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel] prior (sampled transitions, as
``RSSMWorldModelEnv`` does by default) with J candidates, H steps, U iterations, top K.
CEMPlanner goes through ``RSSMWorldModelEnv.rollout``; MSPPPlanner runs its own batched loop
(``planet`` mode is the like-for-like comparison: iteration 0 from N(0, I); ``mspp`` mode
adds four ``PruningActors``).

The achieved GFLOP/s counts only the matmul FLOPs of the prior + reward head, analytically
from the layer sizes (2 * in * out per Linear row, the two GRU matmuls), per planning call;
the machine's fp32 matmul rate is measured in the same run on a 2048 x 2048 product
(``--matmul-size``, ``--matmul-repeats``).

The configurations are timed round-robin (one call each per round) so that a change in the
machine's load hits all of them alike; the median over the rounds is reported.

``--variants`` adds the planner's reduced-precision and compiled rollouts in ``mspp`` mode:
``mspp_mspp_bf16`` (``precision="bf16"``), ``mspp_mspp_compile`` (``compile=True``) and
``mspp_mspp_bf16_compile``; their first call (the compile, for the compiled ones) is timed
on its own (``first_call_s``). ``--device cuda`` runs everything on a GPU (each call is
synchronised; the matmul peak is then the GPU's fp32 rate).

Usage::

    python benchmarks/bench_planner.py                 # paper sizes, H 12, U 10, J 1000, K 100
    python benchmarks/bench_planner.py --json out.json
    python benchmarks/bench_planner.py --threads 1 --variants mspp_mspp_bf16 mspp_mspp_compile
    python benchmarks/bench_planner.py --horizon 2 --iterations 1 --candidates 8 --top-k 2 \\
        --state-dim 4 --belief-dim 8 --hidden-dim 8 --matmul-size 64   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import CEMPlanner

from mspp_torchrl.objectives.networks import PruningActors
from mspp_torchrl.planners import MSPPPlanner
from mspp_torchrl.precision import cpu_features, cpu_line
from mspp_torchrl.world_model import RSSMWorldModel, RSSMWorldModelEnv

#: Extra mspp-mode planners: name -> MSPPPlanner keyword arguments.
VARIANTS = {
    "mspp_mspp_bf16": dict(precision="bf16"),
    "mspp_mspp_compile": dict(compile=True),
    "mspp_mspp_bf16_compile": dict(precision="bf16", compile=True),
}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def step_flops(wm: RSSMWorldModel) -> int:
    """Matmul FLOPs of one imagined step (prior + reward head) for one candidate."""
    flops = 0
    for module in (wm.prior, wm.reward_head):
        for layer in module.modules():
            if isinstance(layer, nn.Linear):
                flops += 2 * layer.in_features * layer.out_features
            elif isinstance(layer, nn.GRUCell):
                flops += 2 * 3 * layer.hidden_size * (layer.input_size + layer.hidden_size)
    return flops


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def matmul_gflops(n: int = 2048, repeats: int = 10, clock: str = "wall",
                  device: str | torch.device = "cpu") -> float:
    """Median fp32 GFLOP/s of an ``n x n`` matmul on this machine (or ``device``)."""
    now = CLOCKS[clock]
    device = torch.device(device)
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    a @ b
    _sync(device)
    times = []
    for _ in range(repeats):
        t0 = now()
        a @ b
        _sync(device)
        times.append(now() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9


def round_robin(
    calls: dict[str, Callable[[], object]], warmup: int, repeats: int, clock: str = "wall"
):
    """Median seconds per call of each entry, timed one call per entry per round."""
    now = CLOCKS[clock]
    for _ in range(warmup):
        for fn in calls.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(repeats):
        for name, fn in calls.items():
            t0 = now()
            fn()
            times[name].append(now() - t0)
    return {name: statistics.median(ts) for name, ts in times.items()}, times


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--horizon", type=int, default=12)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--candidates", type=int, default=1000)
    p.add_argument("--top-k", type=int, default=100)
    p.add_argument("--state-dim", type=int, default=30)
    p.add_argument("--belief-dim", type=int, default=200)
    p.add_argument("--hidden-dim", type=int, default=200)
    p.add_argument("--action-dim", type=int, default=1)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--matmul-size", type=int, default=2048,
                   help="n of the n x n fp32 matmul that measures the peak rate")
    p.add_argument("--matmul-repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    p.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                   help="wall time (default) or this process's CPU time, which with "
                   "--threads 1 discounts the time other processes hold the cores")
    p.add_argument("--variants", nargs="*", default=[], choices=sorted(VARIANTS),
                   help="also time these mspp-mode planners (bf16, compiled)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:<n>)")
    p.add_argument("--profile", nargs="*", default=[], metavar="NAME",
                   help="print a torch.profiler table (self CPU) of one call of each of these "
                        "configurations (e.g. cem_no_grad mspp_mspp_bf16)")
    p.add_argument("--rows", type=int, default=20, help="rows of the profiler tables")
    p.add_argument("--json", type=str, default=None, help="write every figure to this file")
    args = p.parse_args(argv)
    for name in ("horizon", "iterations", "candidates", "top_k", "state_dim", "belief_dim",
                 "hidden_dim", "action_dim", "repeats", "matmul_size", "matmul_repeats"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 1")
    if args.top_k > args.candidates:
        p.error(f"--top-k={args.top_k}: must be <= --candidates={args.candidates}")
    if args.warmup < 0:
        p.error(f"--warmup={args.warmup}: must be >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    load_before = os.getloadavg()

    device = torch.device(args.device)
    wm = RSSMWorldModel(obs_shape=(5,), action_dim=args.action_dim, state_dim=args.state_dim,
                        belief_dim=args.belief_dim, hidden_dim=args.hidden_dim).eval().to(device)
    env = RSSMWorldModelEnv(wm, device=device)
    td = TensorDict({"state": torch.randn(args.state_dim),
                     "belief": torch.randn(args.belief_dim)}, [], device=device)
    sizes = dict(planning_horizon=args.horizon, optim_steps=args.iterations,
                 num_candidates=args.candidates, top_k=args.top_k)
    cem = CEMPlanner(env, args.horizon, args.iterations, args.candidates, args.top_k)
    planet = MSPPPlanner(env, proposal="gaussian", **sizes)
    planet_generic = MSPPPlanner(env, proposal="gaussian", fused=False, **sizes)
    actors = PruningActors((1, 2, 3, 4), state_dim=args.state_dim,
                           belief_dim=args.belief_dim, action_dim=args.action_dim).to(device)
    mspp = MSPPPlanner(env, agents=actors, **sizes)
    extra = {name: MSPPPlanner(env, agents=actors, **sizes, **VARIANTS[name])
             for name in args.variants}

    def call(fn, grad=True):
        def run():
            with torch.set_grad_enabled(grad):
                out = fn(td.clone())
            _sync(device)
            return out
        return run

    calls = {
        "cem_no_grad": call(cem, grad=False),
        "cem_grad": call(cem),
        "mspp_planet_fused": call(planet),
        "mspp_planet_generic": call(planet_generic),
        "mspp_mspp_fused": call(mspp),
    }
    calls.update({name: call(planner) for name, planner in extra.items()})
    first_call = {}
    for name in args.variants:  # the compile happens here, outside the timed rounds
        t0 = CLOCKS[args.clock]()
        calls[name]()
        first_call[name] = CLOCKS[args.clock]() - t0
    peak_of = dict(n=args.matmul_size, repeats=args.matmul_repeats, clock=args.clock,
                   device=device)
    peak_before = matmul_gflops(**peak_of)
    medians, samples = round_robin(calls, args.warmup, args.repeats, args.clock)
    peak_after = matmul_gflops(**peak_of)
    peak = max(peak_before, peak_after)
    profiles = {}
    for name in args.profile:
        if name not in calls:
            p.error(f"--profile {name}: not a timed configuration ({', '.join(calls)})")
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            calls[name]()
        profiles[name] = prof.key_averages().table(sort_by="self_cpu_time_total",
                                                   row_limit=args.rows)
        print(f"Profile of one {name} call (self CPU):\n{profiles[name]}")

    per_step = step_flops(wm)
    cand_steps = args.candidates * args.horizon * args.iterations
    flops = {
        "cem": per_step * cand_steps,
        # + one deterministic rollout of the chosen plan (the ``return`` diagnostic)
        "mspp": per_step * (cand_steps + args.horizon),
    }
    gflops = {
        name: flops["cem" if name.startswith("cem") else "mspp"] / t / 1e9
        for name, t in medians.items()
    }
    result = {
        "config": vars(args) | {"torch_threads": torch.get_num_threads()},
        "cpu": cpu_features(),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "matmul_gflops": {"n": args.matmul_size, "before": peak_before, "after": peak_after,
                          "peak": peak},
        "step_matmul_flops_per_candidate": per_step,
        "planning_call_gflop": {k: v / 1e9 for k, v in flops.items()},
        "first_call_s": first_call,
        "profiles": profiles,
        "seconds_per_action_median": medians,
        "seconds_per_action_min": {k: min(v) for k, v in samples.items()},
        "seconds_per_action_samples": samples,
        "achieved_gflops": gflops,
        "fraction_of_peak": {k: v / peak for k, v in gflops.items()},
        "ratio_vs_cem_no_grad": {
            k: v / medians["cem_no_grad"] for k, v in medians.items() if k.startswith("mspp")
        },
        "ratio_vs_cem_grad": {
            k: v / medians["cem_grad"] for k, v in medians.items() if k.startswith("mspp")
        },
        "ratio_vs_mspp_fused": {
            k: medians[k] / medians["mspp_mspp_fused"] for k in args.variants
        },
    }
    _report(result)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


def _report(r: dict) -> None:
    print(cpu_line(r["cpu"]))
    c = r["config"]
    print(f"H {c['horizon']}, U {c['iterations']}, J {c['candidates']}, K {c['top_k']}, "
          f"state {c['state_dim']}, belief {c['belief_dim']}, hidden {c['hidden_dim']}, "
          f"action {c['action_dim']}, torch threads {c['torch_threads']}, "
          f"{c['repeats']} rounds after {c['warmup']} warm-up, {c['clock']} clock")
    print(f"load average before/after: {r['load_average_before'][0]:.2f} / "
          f"{r['load_average_after'][0]:.2f}")
    peak = r["matmul_gflops"]
    print(f"fp32 matmul {peak['n']}x{peak['n']}: {peak['before']:.1f} / "
          f"{peak['after']:.1f} GFLOP/s (before / after), peak {peak['peak']:.1f}")
    print(f"matmul FLOPs per planning call: CEMPlanner {r['planning_call_gflop']['cem']:.2f} "
          f"GFLOP, MSPPPlanner {r['planning_call_gflop']['mspp']:.2f} GFLOP")
    med, gf, frac = r["seconds_per_action_median"], r["achieved_gflops"], r["fraction_of_peak"]
    best = r["seconds_per_action_min"]
    for name in med:
        print(f"  {name:22s} {med[name] * 1e3:8.1f} ms/action (min {best[name] * 1e3:.1f})  "
              f"{gf[name]:7.1f} GFLOP/s  ({100 * frac[name]:.0f}% of peak)")
    for name, first in r["first_call_s"].items():
        print(f"  {name:22s} first call (compile, if any) {first:.1f} s; / mspp_mspp_fused = "
              f"{r['ratio_vs_mspp_fused'][name]:.2f}x")
    for name in r["ratio_vs_cem_no_grad"]:
        print(f"  {name:22s} / cem_no_grad = {med[name] * 1e3:.1f} / "
              f"{med['cem_no_grad'] * 1e3:.1f} ms = {r['ratio_vs_cem_no_grad'][name]:.2f}x;"
              f"  / cem_grad = {med[name] * 1e3:.1f} / {med['cem_grad'] * 1e3:.1f} ms = "
              f"{r['ratio_vs_cem_grad'][name]:.2f}x")


if __name__ == "__main__":
    main()
