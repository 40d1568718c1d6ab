"""Every GPU figure in one call: all timing benchmarks on one device plus a short pixel run.

Meant for a machine with a GPU, when one is lent: ``benchmarks/gpu_check.sh`` (or ``make
gpu-check``) runs this script with ``--device cuda`` and writes one JSON holding

* ``machine``: torch / CUDA versions, the GPU's name, memory and compute capability, bf16
  support, CPU count;
* ``benchmarks``: the full report of every timing script, each run in this process with
  ``--device``: ``bench_actors`` (four-agent update vs TorchRL's one-actor update, N = 800
  and 2500, with the all-actors path and bf16), ``bench_planner`` (mspp mode, H 12, U 10, J
  1000, K 100 vs TorchRL's ``CEMPlanner``, with bf16), ``bench_world_model`` (states 50 x 50
  and pixels 16 x 50 vs TorchRL's ``DreamerModelLoss``, with bf16), ``bench_phases`` (update
  and acting step at the ``paper`` preset, fp32 and bf16) and ``bench_collect`` (acting
  steps per second, ``sync``); ``--compile`` adds the compiled variants (minutes of
  compiling);
* ``train``: a short ``paper``-preset pixel run of ``mspp-train`` (``preset=paper
  total_env_steps=... video=false``, with fewer seed and evaluation episodes so that it
  takes a few minutes): its wall time, the seconds of each phase (``summary.json``'s
  ``seconds``), update steps, the whole run's rates (``acting_steps_per_s``: agent steps per
  second of collection; ``updates_per_s``: update steps per second of updating) and the
  final evaluation;
* ``errors``: the traceback's last line of every part that failed (the others still run);
* ``wall_s``: the seconds of the whole check.

``--tiny`` shrinks every part to seconds (tiny sizes, one round; a tiny pixel run), so the
script itself can be checked on a CPU: ``python benchmarks/gpu_check.py --device cpu --tiny
--json out.json``.

Usage::

    python benchmarks/gpu_check.py --device cuda --json gpu_check.json
    python benchmarks/gpu_check.py --device cuda --json gpu_check.json --compile
    python benchmarks/gpu_check.py --device cpu --tiny --json out.json --skip train
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch

from mspp_torchrl.precision import cpu_features

BENCHMARKS = Path(__file__).resolve().parent
ROOT = BENCHMARKS.parent
PARTS = ("bench_actors", "bench_planner", "bench_world_model", "bench_phases", "bench_collect",
         "train")

# Per part: the arguments of a full GPU run and of a tiny (CPU dry) run; --device is added.
FULL = {
    "bench_actors": ["--sizes", "800", "2500", "--repeats", "5", "--budget", "90",
                     "--variants", "ours4_all", "ours4_bf16", "ours1_bf16", "torchrl1_bf16"],
    "bench_planner": ["--repeats", "5", "--variants", "mspp_mspp_bf16"],
    "bench_world_model": ["--repeats-states", "7", "--repeats-pixels", "5", "--no-prototype",
                          "--bf16"],
    "bench_phases": ["--preset", "paper", "--threads", "1", "--repeats", "3",
                     "--act-steps", "20"],
    "bench_collect": ["--engines", "sync", "--rounds", "1"],
}
TINY = {
    "bench_actors": ["--sizes", "16", "--repeats", "1", "--warmup", "0", "--threads", "1",
                     "--variants", "ours4_all", "ours4_bf16"],
    "bench_planner": ["--horizon", "3", "--iterations", "2", "--candidates", "16",
                      "--top-k", "4", "--state-dim", "4", "--belief-dim", "8",
                      "--hidden-dim", "8", "--warmup", "0", "--repeats", "1", "--threads", "1",
                      "--matmul-size", "32", "--matmul-repeats", "1",
                      "--variants", "mspp_mspp_bf16"],
    "bench_world_model": ["--repeats-states", "1", "--repeats-pixels", "1", "--warmup", "0",
                          "--states-batch", "2", "3", "--pixels-batch", "1", "2",
                          "--threads", "1", "--no-prototype", "--bf16"],
    "bench_phases": ["--preset", "debug", "--threads", "1", "--repeats", "1", "--warmup", "1",
                     "--act-steps", "2"],
    "bench_collect": ["--preset", "debug", "--engines", "sync", "--rounds", "1"],
}
COMPILED = {
    "bench_actors": ["ours4_compile", "ours4_bf16_compile"],
    "bench_planner": ["mspp_mspp_compile", "mspp_mspp_bf16_compile"],
}


def train_overrides(tiny: bool, steps: int | None) -> list[str]:
    """The ``mspp-train`` overrides of the pixel run (the paper preset's learning setting).

    Full: 2 seed episodes, then trained episodes of the paper's 100 update steps each until
    ``steps`` (default 1500: one trained episode), one evaluation episode. Tiny: the same
    code path with tiny networks, batches and planner, frame skip 8 (125-step episodes).

    Examples:
        >>> "preset=paper" in train_overrides(False, None)
        True
        >>> "total_env_steps=1500" in train_overrides(False, None)
        True
    """
    common = ["preset=paper", "video=false", "progress=false", "seed_episodes=2",
              "eval_episodes=1"]
    if not tiny:
        return [*common, f"total_env_steps={steps or 1500}"]
    return [*common, f"total_env_steps={steps or 375}", "frame_skip=8", "batch_size=2",
            "seq_len=8", "state_dim=4", "belief_dim=8", "hidden_dim=8", "embedding_dim=8",
            "actor_hidden=8", "imagination_horizon=3", "training_repeats=1",
            "collect_interval=2", "planning_horizon=2", "optim_steps=1", "num_candidates=8",
            "top_k=2", "replay_capacity=1000", "num_threads=1"]


def machine(device: torch.device) -> dict:
    info = {
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "cpu": cpu_features(),
        "device": str(device),
        "load_average": list(os.getloadavg()),
    }
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info.update(gpu=props.name, gpu_memory_gib=round(props.total_memory / 2**30, 1),
                    capability=f"{props.major}.{props.minor}",
                    bf16_supported=torch.cuda.is_bf16_supported())
    return info


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_gpu_check_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def run_benchmark(name: str, argv: list[str], log) -> dict:
    """``benchmarks/<name>.py``'s ``main(argv)`` in this process; its printout goes to ``log``.

    Its own ``--json`` report is written to a temporary file and returned (the JSON form:
    what its ``--json`` would hold).
    """
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"{name}.json"
        try:
            with contextlib.redirect_stdout(log):
                _load(name).main([*argv, "--json", str(out)])
        finally:
            torch.set_num_threads(threads)
        return json.loads(out.read_text())


def run_training(device: str, tiny: bool, steps: int | None, precision: str,
                 log) -> dict:
    """The short pixel run in a subprocess; its summary and phase seconds."""
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "paper_pixels"
        overrides = [*train_overrides(tiny, steps), f"device={device}",
                     f"precision={precision}", f"name={run_dir}"]
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
                   PYTHONPATH=os.pathsep.join(
                       p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p))
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "mspp_torchrl.pipeline", *overrides],
                              capture_output=True, text=True, env=env, cwd=ROOT)
        wall = time.perf_counter() - t0
        log.write(proc.stdout + proc.stderr)
        if proc.returncode != 0:
            tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise RuntimeError(f"mspp-train exited {proc.returncode}: {tail}")
        summary = json.loads((run_dir / "summary.json").read_text())
        return {
            "command": "mspp-train " + " ".join(o for o in overrides if not o.startswith("name=")),
            "wall_s": wall,
            "seconds": summary["seconds"],
            "updates": summary["updates"],
            "env_steps": summary["env_steps"],
            "episodes": summary["episodes"],
            "precision": summary.get("precision"),
            "device": summary["device"],
            "final_eval": summary["final_eval"],
            "seconds_per_update": summary["seconds"]["update"] / max(summary["updates"], 1),
            # The whole run's rates (issue 21): agent steps per second of collection
            # (acting, seed episodes included) and update steps per second of updating.
            "acting_steps_per_s": summary["env_steps"] / max(summary["seconds"]["collect"],
                                                             1e-9),
            "updates_per_s": summary["updates"] / max(summary["seconds"]["update"], 1e-9),
        }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda", help="torch device (default: %(default)s)")
    p.add_argument("--tiny", action="store_true",
                   help="tiny sizes everywhere (seconds): checks the script itself on a CPU")
    p.add_argument("--compile", action="store_true", help="also time the compiled variants")
    p.add_argument("--skip", nargs="*", default=[], choices=PARTS, help="parts to leave out")
    p.add_argument("--train-steps", type=int, default=None,
                   help="total_env_steps of the pixel run (default 1500; tiny: 375)")
    p.add_argument("--train-precision", default="auto", choices=["auto", "fp32", "bf16"],
                   help="precision of the pixel run (default: %(default)s)")
    p.add_argument("--log", type=Path, default=None,
                   help="also write every part's printout to this file")
    p.add_argument("--json", type=Path, required=True, help="the JSON to write")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error(f"--device={args.device}: CUDA is not available on this machine")
    t_start = time.perf_counter()
    result: dict = {
        "command": " ".join(["python", "benchmarks/gpu_check.py",
                             *(argv if argv is not None else sys.argv[1:])]),
        "machine": machine(device), "tiny": args.tiny, "benchmarks": {}, "errors": {},
    }
    log = io.StringIO()
    sizes = TINY if args.tiny else FULL
    for name in PARTS:
        if name in args.skip:
            continue
        t0 = time.perf_counter()
        print(f"gpu_check: {name} ...", file=sys.stderr, flush=True)
        try:
            if name == "train":
                result["train"] = run_training(args.device, args.tiny, args.train_steps,
                                               args.train_precision, log)
            else:
                argv_part = [*sizes[name], "--device", args.device]
                if args.compile and name in COMPILED:
                    at = argv_part.index("--variants") + 1
                    argv_part[at:at] = COMPILED[name]
                result["benchmarks"][name] = run_benchmark(name, argv_part, log)
        except Exception as err:  # one failing part must not lose the others' figures
            result["errors"][name] = f"{type(err).__name__}: {err}".splitlines()[0]
            log.write(traceback.format_exc())
        print(f"gpu_check: {name} done in {time.perf_counter() - t0:.0f} s", file=sys.stderr,
              flush=True)
    result["wall_s"] = time.perf_counter() - t_start
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2, default=str) + "\n")
    if args.log is not None:
        args.log.write_text(log.getvalue())
    print(f"gpu_check: wrote {args.json} ({len(result['errors'])} failed part(s)) in "
          f"{result['wall_s']:.0f} s", file=sys.stderr)
    return result


if __name__ == "__main__":
    main()
