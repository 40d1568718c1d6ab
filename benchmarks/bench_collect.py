"""Environment steps per second of collection with the CEM planner: sync vs multi vs ray.

The acting policy of ``train`` (encoder -> posterior -> fused CEM planner -> prior) with the
sizes of a preset (``--preset``, default ``cpu``: ``algo=mspp``, 4 pruning agents, J = 100,
U = 4, horizon 8; ``debug`` for a tiny run), untrained weights, on ``dmc:cartpole-balance``
states (500 agent steps per episode at the ``cpu`` preset's frame skip 2), collected by each
engine of [`mspp_torchrl.collect`][mspp_torchrl.collect] exactly as ``train`` does:

* ``sync``: one episode at a time in this process, a fresh TorchRL ``Collector`` per episode;
* ``multi``: a persistent ``MultiSyncCollector`` with ``--workers`` processes;
* ``ray``: a persistent ``RayCollector`` with ``--workers`` actors on a local Ray cluster of
  ``--workers`` CPUs (skipped when ``ray`` is not installed).

The policy computes in the run's ``--precision`` (default ``auto``, as ``mspp-train``),
optionally with a compiled planner step (``--compile``), on ``--device`` (default ``cpu``).

All engines are started first (the start-up: spawning workers or actors, building their envs,
the first weight push; Ray: also starting the cluster; reported separately), then timed
round-robin: in each of ``--rounds`` rounds every engine collects one episode per env
(``sync``: one episode; ``multi``/``ray``: a weight push and one synchronous phase of
``workers * envs_per_worker`` episodes), so that a change in the machine's load hits all of
them alike. The rate is frames / seconds of the collection only (total and median over the
rounds). With ``psutil`` the CPU seconds of the acting processes (this one for ``sync``; the
workers and this one for ``multi``/``ray``) are reported too: steps per CPU second is the
engines' work per step, independent of how much of the machine other processes take. The load
average before and after is printed.

Usage::

    python benchmarks/bench_collect.py                     # sync, multi(2), ray(2)
    python benchmarks/bench_collect.py --workers 4 --json out.json
    python benchmarks/bench_collect.py --preset debug --rounds 1 --engines sync   # seconds
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import statistics
import time

import torch

from mspp_torchrl.collect import ParallelCollector, collect_sync_episode, make_env_factories
from mspp_torchrl.config import PRESETS, make_config
from mspp_torchrl.precision import cpu_features, cpu_line, resolve_precision
from mspp_torchrl.runs import build_run


class SyncEngine:
    """``train``'s ``collector=sync``: one episode per call, a fresh ``Collector`` each."""

    name = "sync"

    def __init__(self, cfg):
        t0 = time.perf_counter()
        self.run = build_run(cfg)  # untrained, with its training env, as train builds it
        self.env, self.policy, self.limit = self.run.env, self.run.policy, self.run.episode_limit
        self.startup_s = time.perf_counter() - t0

    def collect(self) -> int:
        return collect_sync_episode(self.env, self.policy, self.limit).numel()

    def pids(self) -> list[int]:
        return [os.getpid()]

    def close(self) -> None:
        self.run.close()


class ParallelEngine:
    """``collector=multi|ray``: a weight push, then one phase of one episode per env."""

    def __init__(self, cfg, engine: str, workers: int, envs_per_worker: int):
        self.name = f"{engine}({workers}x{envs_per_worker})"
        run = build_run(cfg, envs=False)
        self.policy, limit = run.policy, run.episode_limit
        factories = make_env_factories(
            cfg.env, num_workers=workers, envs_per_worker=envs_per_worker, seed=cfg.seed,
            primer=self.policy.make_tensordict_primer(), frame_skip=cfg.frame_skip,
        )
        self.pc = ParallelCollector(engine, factories, self.policy, frames_per_env=limit)
        self.startup_s = self.pc.startup_s
        self._pids = None

    def collect(self) -> int:
        self.pc.push_weights(self.policy)  # as train does before every phase
        return self.pc.next().numel()

    def pids(self) -> list[int]:
        if self._pids is None:
            collector = self.pc.collector
            if self.pc.engine == "multi":
                self._pids = [proc.pid for proc in collector.procs]
            else:
                import ray

                self._pids = ray.get([a.__ray_call__.remote(lambda _self: os.getpid())
                                      for a in collector.remote_collectors])
            self._pids.append(os.getpid())
        return self._pids

    def close(self) -> None:
        self.pc.shutdown()


def cpu_seconds(pids: list[int]) -> float | None:
    """User + system CPU seconds of these processes so far (``None`` without psutil)."""
    try:
        import psutil
    except ImportError:
        return None
    total = 0.0
    for pid in pids:
        with contextlib.suppress(psutil.Error):
            times = psutil.Process(pid).cpu_times()
            total += times.user + times.system
    return total


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="dmc:cartpole-balance")
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS),
                   help="planner, model and frame-skip sizes of this preset "
                        "(default: %(default)s)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--envs-per-worker", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3,
                   help="timed rounds; each collects one episode per env with every engine")
    p.add_argument("--engines", default="sync,multi,ray")
    p.add_argument("--threads", type=int, default=1, help="torch threads of this process")
    p.add_argument("--device", default="cpu", help="torch device of the policy (cpu, cuda)")
    p.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"],
                   help="the run's precision (default, as mspp-train: %(default)s)")
    p.add_argument("--compile", action="store_true", help="compile the planner's step")
    p.add_argument("--json", type=str, default=None, help="write every figure to this file")
    args = p.parse_args(argv)
    for name in ("workers", "envs_per_worker", "rounds", "threads"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 1")
    names = [e for e in args.engines.split(",") if e]
    unknown = sorted(set(names) - {"sync", "multi", "ray"})
    if unknown or not names:
        p.error(f"--engines={args.engines!r}: expected a comma-separated subset of "
                "sync,multi,ray")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = make_config(args.preset, algo="mspp", env=args.env, device=args.device,
                      precision=args.precision, compile=args.compile)
    if "ray" in names and importlib.util.find_spec("ray") is None:
        print("ray is not installed (pip install mspp_torchrl[ray]): skipping ray")
        names.remove("ray")

    result: dict = {
        "cpu": cpu_features(),
        "config": vars(args) | {"cpu_count": os.cpu_count(), "torch_threads": args.threads,
                                "planner": {k: getattr(cfg, k) for k in (
                                    "num_candidates", "top_k", "optim_steps",
                                    "planning_horizon", "repeats", "hidden_dim",
                                    "belief_dim", "state_dim", "frame_skip")}
                                | {"precision": resolve_precision(cfg.precision, args.device)}},
        "load_average_before": os.getloadavg(),
        "engines": {},
    }
    engines = []
    try:
        for name in names:
            engine = SyncEngine(cfg) if name == "sync" else ParallelEngine(
                cfg, name, args.workers, args.envs_per_worker)
            engines.append(engine)
            result["engines"][engine.name] = {"startup_s": engine.startup_s, "rounds": []}
        for r in range(args.rounds):
            for engine in engines:
                load = os.getloadavg()[0]
                cpu0, t0 = cpu_seconds(engine.pids()), time.perf_counter()
                frames = engine.collect()
                seconds, cpu1 = time.perf_counter() - t0, cpu_seconds(engine.pids())
                cpu = None if cpu0 is None else cpu1 - cpu0
                result["engines"][engine.name]["rounds"].append(
                    {"frames": frames, "seconds": seconds, "cpu_s": cpu, "load_1min": load})
                print(f"round {r}: {engine.name:10s} {frames:5d} steps in {seconds:6.1f} s = "
                      f"{frames / seconds:6.1f} steps/s (load {load:.2f})", flush=True)
    finally:
        for engine in engines:
            engine.close()
    result["load_average_after"] = os.getloadavg()
    for out in result["engines"].values():
        rounds = out["rounds"]
        out["frames"] = sum(x["frames"] for x in rounds)
        out["collect_s"] = sum(x["seconds"] for x in rounds)
        out["steps_per_s"] = out["frames"] / out["collect_s"]
        out["steps_per_s_median"] = statistics.median(x["frames"] / x["seconds"]
                                                      for x in rounds)
        cpus = [x["cpu_s"] for x in rounds]
        out["cpu_s"] = None if None in cpus else sum(cpus)
        out["steps_per_cpu_s"] = None if not out["cpu_s"] else out["frames"] / out["cpu_s"]
    base = result["engines"].get("sync")
    if base is not None:
        result["speedup_vs_sync"] = {
            name: out["steps_per_s"] / base["steps_per_s"]
            for name, out in result["engines"].items() if name != "sync"
        }
    _report(result)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


def _report(r: dict) -> None:
    print(cpu_line(r["cpu"]))
    c = r["config"]
    print(f"{c['env']}, {c['preset']} preset planner (J {c['planner']['num_candidates']}, "
          f"U {c['planner']['optim_steps']}, horizon {c['planner']['planning_horizon']}, "
          f"agents {c['planner']['repeats']}), {c['rounds']} round(s) of one episode per "
          f"env, {c['cpu_count']} CPUs")
    print(f"load average before/after: {r['load_average_before'][0]:.2f} / "
          f"{r['load_average_after'][0]:.2f}")
    print(f"{'engine':12s} {'steps':>6s} {'collect s':>10s} {'steps/s':>8s} {'median':>7s} "
          f"{'CPU s':>7s} {'steps/CPU s':>12s} {'start-up s':>11s}")
    for name, out in r["engines"].items():
        cpu = "-" if out["cpu_s"] is None else f"{out['cpu_s']:.1f}"
        per_cpu = "-" if out["steps_per_cpu_s"] is None else f"{out['steps_per_cpu_s']:.1f}"
        print(f"{name:12s} {out['frames']:6d} {out['collect_s']:10.1f} "
              f"{out['steps_per_s']:8.1f} {out['steps_per_s_median']:7.1f} {cpu:>7s} "
              f"{per_cpu:>12s} {out['startup_s']:11.1f}")
    base = r["engines"].get("sync")
    for name, ratio in r.get("speedup_vs_sync", {}).items():
        out = r["engines"][name]
        print(f"  {name} / sync = {out['steps_per_s']:.1f} / {base['steps_per_s']:.1f} "
              f"steps/s = {ratio:.2f}x")


if __name__ == "__main__":
    main()
