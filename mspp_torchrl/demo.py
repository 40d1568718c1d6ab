"""``make demo``: a short MSPP run on state cartpole-balance, then where its outputs are.

Runs the ``cpu`` preset of ``algo=mspp`` on ``dmc:cartpole-balance`` for
`DEMO_ENV_STEPS` environment steps (5 random seed episodes + 5 trained episodes of 500
steps), evaluates at the end, and prints the final evaluation return and the paths of the
learning-curve PNG, the evaluation video and the checkpoint. It demonstrates the pipeline end
to end; it is far too short to learn the task. Its measured running time (minutes on a CPU)
and what a run that learns needs are in ``docs/guides/presets.md``. Extra Hydra overrides on
the command line are passed on, e.g. ``python -m mspp_torchrl.demo seed=1``.
"""

from __future__ import annotations

import sys

from mspp_torchrl.config import ConfigError, parse_overrides
from mspp_torchrl.pipeline import EXIT_CONFIG, train

__all__ = ["DEMO_ENV_STEPS", "DEMO_OVERRIDES", "main"]

#: Environment steps of the demo (5 seed + 5 trained episodes of 500 steps).
DEMO_ENV_STEPS = 5000
#: The demo's overrides, before any given on the command line.
DEMO_OVERRIDES = (
    "preset=cpu",
    "algo=mspp",
    "env=dmc:cartpole-balance",
    f"total_env_steps={DEMO_ENV_STEPS}",
    "eval_every=1000",  # evaluate (and checkpoint) once, at the end
    "checkpoint_every=1000",
)


def main(argv: list[str] | None = None) -> int:
    """Runs the demo; returns the exit status (0, or 2 for an invalid extra override).

    Args:
        argv: extra Hydra overrides (default ``sys.argv[1:]``).
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        cfg = parse_overrides([*DEMO_OVERRIDES, *argv])
        summary = train(cfg)
    except ConfigError as err:
        print(f"demo: invalid configuration: {err}", file=sys.stderr)
        return EXIT_CONFIG
    if summary["status"] != "finished":
        print(f"demo: {summary['status']}; continue with: "
              f"mspp-train resume={summary['run_dir']}")
        return 0
    final, paths = summary["final_eval"], summary["paths"]
    print(f"demo: final eval return {final['return_mean']:.1f} +- {final['return_std']:.1f} "
          f"after {summary['env_steps']} env steps ({summary['wall_time_s'] / 60:.1f} min)")
    print(f"demo: learning curve  {paths['plot']}")
    print(f"demo: eval video      {paths['video']}")
    print(f"demo: checkpoint      {paths['checkpoint']}")
    print(f"demo: summary         {summary['run_dir']}/summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
