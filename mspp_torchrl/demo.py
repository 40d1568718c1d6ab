"""``make demo``: a short MSPP run on state cartpole-balance, judged against reference policies.

Runs the ``cpu`` preset of ``algo=mspp`` with KL balancing (``kl_balance=0.8``, DreamerV2's
alpha) on ``dmc:cartpole-balance`` (frame skip 8, 125 agent steps an episode) for
`DEMO_ENV_STEPS` agent steps (5 random seed episodes + 10 trained episodes), evaluates at the
end, and prints its return beside the reference policies' (zero action, uniform random,
a scripted controller) on the *same* evaluation episodes (those the run saved in its
``references.json``), with the paths of the learning-curve PNG, the evaluation video and the
checkpoint. The run is
far shorter than the study's 12,500 steps; its measured running time and return are in
``docs/guides/presets.md``. Extra Hydra overrides on the command line are passed on, e.g.
``python -m mspp_torchrl.demo seed=1``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from mspp_torchrl.config import ConfigError, TrainConfig, parse_overrides
from mspp_torchrl.pipeline import EXIT_CONFIG, train

__all__ = ["DEMO_ENV_STEPS", "DEMO_OVERRIDES", "main", "run_references"]

#: Agent steps of the demo (5 seed + 10 trained episodes of 125 steps at frame skip 8).
DEMO_ENV_STEPS = 1875
#: The demo's overrides, before any given on the command line.
DEMO_OVERRIDES = (
    "preset=cpu",
    "algo=mspp",
    "env=dmc:cartpole-balance",
    f"total_env_steps={DEMO_ENV_STEPS}",
    # KL balancing trains the prior, which the planner rolls out, faster than plain Eq. 1's
    # KL (measured per seed and CPU in docs/guides/presets.md, `make demo`).
    "kl_balance=0.8",
    "eval_every=1000",  # evaluate (and checkpoint) once, at the end
    "checkpoint_every=1000",
)


def run_references(cfg: TrainConfig, run_dir: str | Path) -> dict[str, dict[str, Any]]:
    """The reference policies' returns a run saved (``references.json``), else computed.

    Computed (as the run would) when the file is missing or was written for other
    evaluation episodes.

    Args:
        cfg: the run's config.
        run_dir: its directory.

    Returns:
        ``{policy: {"mean", "std", "returns"}}``.
    """
    from mspp_torchrl.diagnostics import reference_returns
    from mspp_torchrl.runs import eval_seed
    from mspp_torchrl.session import REFERENCES_NAME

    seed = eval_seed(cfg.seed)
    path = Path(run_dir) / REFERENCES_NAME
    if path.is_file():
        saved = json.loads(path.read_text())
        if (saved.get("env"), saved.get("frame_skip"), saved.get("episodes"),
                saved.get("seed"), saved.get("from_pixels")) == (
                cfg.env, cfg.frame_skip, cfg.eval_episodes, seed, cfg.from_pixels):
            return saved["policies"]
    return reference_returns(cfg.env, frame_skip=cfg.frame_skip, episodes=cfg.eval_episodes,
                             seed=seed, from_pixels=cfg.from_pixels)


def main(argv: list[str] | None = None) -> int:
    """Runs the demo; returns the exit status (0, or 2 for an invalid extra override).

    Args:
        argv: extra Hydra overrides (default ``sys.argv[1:]``).
    """
    from mspp_torchrl.console import plain_logs_unless_tty, quiet_storage_logs

    argv = sys.argv[1:] if argv is None else list(argv)
    plain_logs_unless_tty()
    quiet_storage_logs()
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
    print(f"demo: {summary['env_steps']} agent steps ({summary['simulator_steps']} simulator "
          f"steps at frame skip {cfg.frame_skip}) in {summary['wall_time_s'] / 60:.1f} min; "
          f"returns on the same {cfg.eval_episodes} evaluation episodes:")
    print(f"demo:   {cfg.algo:<9} {final['return_mean']:7.1f} +- {final['return_std']:.1f}")
    refs = run_references(cfg, summary["run_dir"])
    for name, ref in refs.items():
        print(f"demo:   {name:<9} {ref['mean']:7.1f} +- {ref['std']:.1f}  (reference)")
    zero = refs["zero"]["mean"]
    verdict = "above" if final["return_mean"] > zero else "not above"
    print(f"demo: {cfg.algo} is {verdict} the zero-action policy "
          f"({final['return_mean']:.1f} vs {zero:.1f})")
    print(f"demo: learning curve  {paths['plot']}")
    print(f"demo: eval video      {paths['video']}")
    print(f"demo: checkpoint      {paths['checkpoint']}")
    print(f"demo: references      {summary['run_dir']}/references.json")
    print(f"demo: summary         {summary['run_dir']}/summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
