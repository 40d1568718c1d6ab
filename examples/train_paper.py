"""The paper's pixel experiment (Fig. 4): MSPP on 64x64 pixels with the paper's settings.

A thin wrapper around the training pipeline ([`mspp_torchrl.pipeline`][mspp_torchrl.pipeline], the
``mspp-train`` command): ``preset=paper`` (pixels, B = L = 50, 1200 CEM candidates, 500k env steps,
the paper's hyperparameters) plus the task, algorithm and seed.

**This is for a GPU.** The paper's budget is about 100k world-model updates on 50 x 50 pixel
batches, seconds each on a CPU (measured in docs/results.md), so without CUDA the script
refuses to start unless ``--allow-cpu`` is given. ``--dry-run`` prints the resolved
configuration and the equivalent command and exits (no env, no training)::

    python examples/train_paper.py --dry-run
    python examples/train_paper.py --env dmc:cartpole-balance --algo mspp --seed 0
    python examples/train_paper.py --algo dreamer --seed 1 -- eval_every=20   # extra overrides
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from mspp_torchrl.config import ConfigError, config_to_dict, parse_overrides, validate_config


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--env", default="dmc:cartpole-balance",
                   help="task (paper: cartpole-balance, hopper-hop, gym:Ant-v5, ...)")
    p.add_argument("--algo", choices=("mspp", "dreamer", "planet"), default="mspp",
                   help="MSPP, or a baseline on the same code path")
    p.add_argument("--seed", type=int, default=0, help="seed of the run")
    p.add_argument("--device", default="auto", help="'auto', 'cuda', 'cuda:<n>' or 'cpu'")
    p.add_argument("--dry-run", action="store_true",
                   help="print the resolved config and the command, then exit")
    p.add_argument("--allow-cpu", action="store_true",
                   help="run even without CUDA (days to weeks; for smoke tests with overrides)")
    p.add_argument("overrides", nargs="*", default=[],
                   help="more mspp-train overrides (key=value), e.g. total_env_steps=100000")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


#: The config fields this script's flags set: their errors name the flag.
FLAGS = {"env": "--env", "algo": "--algo", "seed": "--seed", "device": "--device"}


def command_line(overrides: list[str]) -> str:
    """The shell command that runs the same training (``mspp-train`` is the same module)."""
    return " ".join(["python -m mspp_torchrl.pipeline", *map(shlex.quote, overrides)])


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    overrides = ["preset=paper", f"env={args.env}", f"algo={args.algo}", f"seed={args.seed}",
                 f"device={args.device}", *args.overrides]
    try:
        cfg = parse_overrides(overrides)  # the paper preset, then the overrides
        validate_config(cfg, check_env=not args.dry_run)
    except ConfigError as err:
        field = str(err).split("=", 1)[0]
        if field in FLAGS and not any(o.startswith(f"{field}=") for o in args.overrides):
            value = getattr(args, field)
            why = str(err).removeprefix(f"{field}={value!r}: ")  # "<field>=<value>: <why>"
            parser.error(f"{FLAGS[field]} {value}: {why}")
        print(f"train_paper: invalid configuration: {err}", file=sys.stderr)
        return 2
    episode_steps = 1000 // cfg.frame_skip  # DMC tasks: 1000 simulator steps
    episodes = -(-cfg.total_env_steps // episode_steps)
    updates = max(episodes - cfg.seed_episodes, 0) * cfg.collect_interval
    print(json.dumps(config_to_dict(cfg), indent=2))
    print(f"# about {episodes} episodes, {updates} update steps of {cfg.batch_size}x{cfg.seq_len} "
          f"{'pixel' if cfg.from_pixels else 'state'} sequences, {cfg.training_repeats} "
          f"actor-critic updates each (DMC episode length)")
    print("command: " + command_line(overrides))
    print("(the same as: mspp-train " + " ".join(map(shlex.quote, overrides)) + ")")
    if args.dry_run:
        return 0

    import torch

    if cfg.device in ("auto", "cpu") and not torch.cuda.is_available() and not args.allow_cpu:
        print("train_paper: no CUDA device: the paper setting is for a GPU (about 100k "
              "pixel world-model updates, seconds each on a CPU; see docs/results.md). Use "
              "--dry-run, --allow-cpu, or `mspp-train preset=cpu` for a CPU-sized run.",
              file=sys.stderr)
        return 2
    from mspp_torchrl.pipeline import main as pipeline_main

    return pipeline_main(overrides)


if __name__ == "__main__":
    sys.exit(main())
