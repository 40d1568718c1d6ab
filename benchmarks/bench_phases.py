"""Seconds per update step and per acting step of a training run: precision, compile, threads.

The two phases of ``train`` at a preset's sizes (``--preset``, default ``cpu``;
``algo=mspp`` on ``dmc:cartpole-balance`` states), built with
[`build_run`][mspp_torchrl.runs.build_run] exactly as ``mspp-train`` builds them, for every
combination of ``--precisions`` (``fp32``, ``bf16``), ``--compile`` (``off``, ``on``) and
``--threads`` (torch intra-op threads, set before every timed call):

* ``update``: one [`update_step`][mspp_torchrl.pipeline.update_step] (world model, then G
  actor-critic updates of every agent) on a fixed ``[B, L]`` batch of random observations,
  actions and rewards (the time does not depend on the values);
* ``act``: ``--act-steps`` steps of the run's acting policy (encoder -> posterior -> fused
  CEM planner -> prior) on the run's training env, with exploration, as collection runs it.

``--starts N [N ...]`` adds a dimension: every variant once per ``imagination_starts`` value
(the agents' imagination runs from N start states; named ``<precision>@starts<N>``), each
ratio also given against the first value (``ratio_vs_first_starts``).

``--flops`` adds how much of the CPU's matrix throughput each phase uses: the matmul
GFLOP of one call of each phase (``torch.utils.flop_counter``: ``mm``, ``addmm``, ``bmm``,
``baddbmm`` and convolutions, forward and backward; counted once on an eager variant, since
they depend on the shapes only), the device's fp32 matmul rate at each thread count (a square
``[--peak-size]`` product, median of 5), and for every timed pair the achieved GFLOP/s and
its share of that rate (a bf16 variant's share is of the fp32 rate: above 1 where bf16
products are faster). A share well below 1 says the phase is bound by something other
than its products (call overhead, elementwise maths, memory); the products alone would take
``GFLOP / rate`` seconds.

Every variant starts from the same weights (same seed). Before timing, each variant is
called ``--warmup`` times; the first call of a compiled variant compiles, and its seconds
(minus the variant's median) are reported as the compile warm-up. Then ``--repeats`` rounds
time one call of every (variant, threads) pair in turn, the order rotated every round, so a
change in the machine's load hits all of them alike; medians are reported with the load
average, and every ratio against ``fp32``/eager at the same thread count and against one
thread for the same variant.

Usage::

    python benchmarks/bench_phases.py                          # cpu preset, 1 and 2 threads
    python benchmarks/bench_phases.py --compile off on --json out.json
    python benchmarks/bench_phases.py --preset debug --repeats 1 --threads 1   # a smoke run
    python benchmarks/bench_phases.py --precisions fp32 --phases update --starts 128 32
    python benchmarks/bench_phases.py --precisions fp32 --flops      # share of the matmul rate
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict

from mspp_torchrl.config import PRESETS, make_config
from mspp_torchrl.pipeline import make_optimizers, update_step
from mspp_torchrl.precision import PRECISIONS, cpu_features, cpu_line
from mspp_torchrl.runs import build_run


def make_batch(run, seed: int) -> TensorDict:
    """A ``[B, L]`` batch in the replay's layout (random values, the run's shapes)."""
    cfg, wm = run.cfg, run.world_model
    g = torch.Generator().manual_seed(seed)
    b, seq = cfg.batch_size, cfg.seq_len
    if wm.from_pixels:
        obs = torch.randint(0, 256, (b, seq + 1, *wm.obs_shape), dtype=torch.uint8, generator=g)
    else:
        obs = torch.randn(b, seq + 1, *wm.obs_shape, generator=g)
    batch = TensorDict({
        run.obs_key: obs[:, :-1],
        "action": torch.rand(b, seq, wm.action_dim, generator=g) * 2 - 1,
        "next": {run.obs_key: obs[:, 1:], "reward": torch.rand(b, seq, 1, generator=g)},
    }, batch_size=[b, seq])
    return batch.to(run.device)


class Variant:
    """One (precision, compile) configuration: its run, optimisers and the two phases."""

    def __init__(self, args, precision: str, compiled: bool, starts: int | None = None):
        self.name = f"{precision}{'+compile' if compiled else ''}"
        self.compiled, self.starts = compiled, starts
        extra = {}
        if starts is not None:
            self.name += f"@starts{starts}"
            extra["imagination_starts"] = starts
        cfg = make_config(args.preset, algo="mspp", env=args.env, precision=precision,
                          compile=compiled, device=args.device, seed=args.seed, **extra)
        torch.manual_seed(args.seed)  # the same initial weights in every variant
        self.run = build_run(cfg)
        self.optimizers = make_optimizers(self.run)
        self.batch = make_batch(self.run, args.seed + 1)
        self.act_steps = args.act_steps
        self.device = self.run.device

    def update(self) -> None:
        update_step(self.run, self.optimizers, self.batch.clone())
        _sync(self.device)

    def act(self) -> None:
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            self.run.env.rollout(self.act_steps, self.run.policy, break_when_any_done=False)
        _sync(self.device)

    def close(self) -> None:
        self.run.close()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], None]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def matmul_gflop(fn: Callable[[], None]) -> float:
    """Matmul GFLOP of one call of ``fn`` (forward and backward products and convolutions)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def phase_gflop(variants: list, phases: list[str],
                count: Callable[[Callable[[], None]], float]) -> dict[str, float]:
    """``{"<phase>/<variant>": GFLOP}``: ``count`` of one call of every eager variant's phase,
    reused for the variants of the same ``starts`` (the products depend on the shapes only:
    bf16 and compiled variants do the same ones); the eager ones are counted first, whatever
    the order of the list."""
    out = {f"{phase}/{v.name}": count(getattr(v, phase))
           for v in variants if not v.compiled for phase in phases}
    for v in variants:
        eager = next(e for e in variants if not e.compiled and e.starts == v.starts)
        for phase in phases:
            out[f"{phase}/{v.name}"] = out[f"{phase}/{eager.name}"]
    return out


def matmul_rate(size: int, threads: int, device: torch.device, repeats: int = 5) -> float:
    """The fp32 GFLOP/s of a square ``[size, size] @ [size, size]`` product at ``threads``
    torch threads: the machine's matrix throughput that the phases are compared with."""
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=g).to(device)
    b = torch.randn(size, size, generator=g).to(device)
    for _ in range(2):
        a @ b
    _sync(device)
    seconds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        seconds.append(time.perf_counter() - t0)
    return 2 * size**3 / statistics.median(seconds) / 1e9


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    p.add_argument("--env", default="dmc:cartpole-balance")
    p.add_argument("--precisions", nargs="+", default=list(PRECISIONS), choices=PRECISIONS)
    p.add_argument("--compile", nargs="+", default=["off"], choices=["off", "on"],
                   help="time eager (off) and/or compiled (on) variants")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                   help="torch intra-op thread counts to time")
    p.add_argument("--phases", nargs="+", default=["update", "act"], choices=["update", "act"])
    p.add_argument("--act-steps", type=int, default=50, help="env steps per timed act call")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls per variant and phase")
    p.add_argument("--repeats", type=int, default=7, help="timed rounds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:<n>)")
    p.add_argument("--starts", type=int, nargs="+", default=None,
                   help="imagination_starts values to time (default: the preset's)")
    p.add_argument("--flops", action="store_true",
                   help="count each phase's matmul GFLOP and compare with the device's fp32 "
                        "matmul rate")
    p.add_argument("--peak-size", type=int, default=2048,
                   help="side of the square product that measures the matmul rate (--flops)")
    p.add_argument("--json", type=str, default=None, help="write every figure to this file")
    args = p.parse_args(argv)
    for name in ("act_steps", "repeats"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 1")
    if args.warmup < 0:
        p.error(f"--warmup={args.warmup}: must be >= 0")
    if any(t < 1 for t in args.threads):
        p.error(f"--threads={args.threads}: every count must be >= 1")
    if args.starts is not None and any(n < 1 for n in args.starts):
        p.error(f"--starts={args.starts}: every count must be >= 1")
    if args.peak_size < 1:
        p.error(f"--peak-size={args.peak_size}: must be >= 1")
    if args.flops and "off" not in args.compile:
        p.error(f"--flops with --compile {' '.join(args.compile)}: the products are counted on "
                "the eager variants; add --compile off")
    threads_before = torch.get_num_threads()

    result: dict = {
        "command": " ".join(["python", "benchmarks/bench_phases.py",
                             *(argv if argv is not None else [])]),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "cpu": cpu_features(),
        "device": args.device,
        "preset": args.preset,
        "env": args.env,
        "act_steps": args.act_steps,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "load_average_before": list(os.getloadavg()),
        "warmup_s": {},
        "median_s": {},
        "min_s": {},
        "times_s": {},
        "ratio_vs_fp32_eager": {},
        "ratio_vs_one_thread": {},
    }
    starts = args.starts or [None]
    variants = [Variant(args, prec, comp == "on", n)
                for n in starts for comp in args.compile for prec in args.precisions]
    if args.starts is not None:
        result["ratio_vs_first_starts"] = {}
    result["config"] = {k: getattr(variants[0].run.cfg, k) for k in (
        "batch_size", "seq_len", "state_dim", "belief_dim", "hidden_dim", "actor_hidden",
        "imagination_horizon", "imagination_starts", "training_repeats", "repeats",
        "planning_horizon",
        "optim_steps", "num_candidates", "top_k", "from_pixels")}
    try:
        # Warm-up at the first thread count (a compiled variant compiles on its first call).
        torch.set_num_threads(args.threads[0])
        for v in variants:
            for phase in args.phases:
                calls = [timed(getattr(v, phase)) for _ in range(args.warmup)]
                result["warmup_s"][f"{phase}/{v.name}"] = calls
        if args.flops:
            result["gflop"] = phase_gflop(variants, args.phases, matmul_gflop)
            result["matmul_rate_gflops"] = {}
            for t in args.threads:
                result["matmul_rate_gflops"][str(t)] = matmul_rate(
                    args.peak_size, t, variants[0].device)
        pairs = [(phase, v, t) for phase in args.phases for v in variants for t in args.threads]
        times: dict[str, list[float]] = {f"{ph}/{v.name}/{t}": [] for ph, v, t in pairs}
        for r in range(args.repeats):
            order = pairs[r % len(pairs):] + pairs[: r % len(pairs)]
            for phase, v, t in order:
                torch.set_num_threads(t)
                times[f"{phase}/{v.name}/{t}"].append(timed(getattr(v, phase)))
    finally:
        torch.set_num_threads(threads_before)
        for v in variants:
            v.close()
    result["load_average_after"] = list(os.getloadavg())
    med = {k: statistics.median(ts) for k, ts in times.items()}
    result["median_s"], result["times_s"] = med, times
    result["min_s"] = {k: min(ts) for k, ts in times.items()}
    for key, value in med.items():
        phase, name, t = key.split("/")
        variant, at, n = name.partition("@")
        base = f"{phase}/fp32{at}{n}/{t}"
        if base in med and key != base:
            result["ratio_vs_fp32_eager"][key] = value / med[base]
        first = f"{phase}/{variant}@starts{starts[0]}/{t}"
        if at and first in med and key != first:
            result["ratio_vs_first_starts"][key] = value / med[first]
        one = f"{phase}/{name}/{args.threads[0]}"
        if key != one:
            result["ratio_vs_one_thread"][key] = value / med[one]
    if args.flops:
        result["achieved_gflops"], result["share_of_matmul_rate"] = {}, {}
        for key, value in med.items():
            phase, name, t = key.split("/")
            gflop = result["gflop"].get(f"{phase}/{name}")
            if gflop is not None:
                result["achieved_gflops"][key] = gflop / value
                result["share_of_matmul_rate"][key] = (
                    gflop / value / result["matmul_rate_gflops"][t])
    for key, calls in result["warmup_s"].items():
        steady = med.get(f"{key}/{args.threads[0]}")
        if "+compile" in key and calls and steady is not None:
            result.setdefault("compile_warmup_s", {})[key] = calls[0] - steady
    _report(result)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


def _report(r: dict) -> None:
    print(cpu_line(r["cpu"]))
    c = r["config"]
    print(f"{r['preset']} preset ({r['env']}, B x L {c['batch_size']} x {c['seq_len']}, "
          f"repeats {c['repeats']}, H {c['imagination_horizon']}, G {c['training_repeats']}; "
          f"planner J {c['num_candidates']} U {c['optim_steps']} H {c['planning_horizon']}), "
          f"device {r['device']}, {r['repeats']} rounds, act = {r['act_steps']} env steps")
    print(f"load average before/after: {r['load_average_before'][0]:.2f} / "
          f"{r['load_average_after'][0]:.2f}")
    for key, value in r["median_s"].items():
        extra = []
        if key in r["ratio_vs_fp32_eager"]:
            extra.append(f"{r['ratio_vs_fp32_eager'][key]:.2f}x fp32 eager")
        if key in r["ratio_vs_one_thread"]:
            extra.append(f"{r['ratio_vs_one_thread'][key]:.2f}x one thread")
        if key in r.get("ratio_vs_first_starts", {}):
            extra.append(f"{r['ratio_vs_first_starts'][key]:.2f}x the first --starts")
        if key in r.get("achieved_gflops", {}):
            extra.append(f"{r['gflop']['/'.join(key.split('/')[:2])]:.2f} GFLOP, "
                         f"{r['achieved_gflops'][key]:.1f} GFLOP/s = "
                         f"{r['share_of_matmul_rate'][key]:.2f} of the fp32 matmul rate")
        print(f"  {key:28s} {value:8.3f} s (min {r['min_s'][key]:.3f})  {', '.join(extra)}")
    for key, value in r.get("compile_warmup_s", {}).items():
        print(f"  compile warm-up {key}: {value:.1f} s")
    for t, rate in r.get("matmul_rate_gflops", {}).items():
        print(f"  fp32 matmul rate, {t} thread(s): {rate:.1f} GFLOP/s")


if __name__ == "__main__":
    main()
