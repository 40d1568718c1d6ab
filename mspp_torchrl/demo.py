"""``make demo``: a short MSPP run on state cartpole-swingup, judged against reference policies.

Runs the ``cpu`` preset of ``algo=mspp`` on ``dmc:cartpole-swingup`` (frame skip 8, 125 agent
steps an episode) for `DEMO_ENV_STEPS` agent steps (5 random seed episodes + 10 trained
episodes), evaluates at the end, and prints its return beside the reference policies' (zero
action, uniform random, a scripted controller) on the *same* evaluation episodes (those the
run saved in its ``references.json``), whether it beat the best reference that knows nothing
of the task (zero or random; the scripted controller is written for cartpole), and the paths
of the learning-curve PNG, the evaluation video and the checkpoint. Swing-up, not balance:
on balance the zero action already scores about 740-750 of 1000 (an upright pole stays up for
a while), which a 10-minute run did not beat on every seed; on swing-up it scores about 0 and
random actions about 110-150, so a short run shows what was learned. The run is far shorter
than the study's 12,500 steps; its measured running time and returns for seeds 0-4 are in
``docs/guides/presets.md``. Extra Hydra overrides on the command line are passed on, e.g.
``python -m mspp_torchrl.demo seed=1`` or ``env=dmc:cartpole-balance``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from mspp_torchrl.config import ConfigError, TrainConfig, parse_overrides
from mspp_torchrl.pipeline import EXIT_CONFIG, train

__all__ = ["DEMO_ENV_STEPS", "DEMO_OVERRIDES", "UNINFORMED_REFERENCES", "best_reference", "main",
           "run_references"]

#: Agent steps of the demo (5 seed + 10 trained episodes of 125 steps at frame skip 8).
DEMO_ENV_STEPS = 1875
#: The demo's overrides, before any given on the command line.
DEMO_OVERRIDES = (
    "preset=cpu",
    "algo=mspp",
    "env=dmc:cartpole-swingup",
    f"total_env_steps={DEMO_ENV_STEPS}",
    "eval_every=1000",  # evaluate (and checkpoint) once, at the end
    "checkpoint_every=1000",
)


#: The reference policies that know nothing of the task; the demo is judged against the best.
UNINFORMED_REFERENCES = ("zero", "random")


def best_reference(refs: dict[str, dict[str, Any]]) -> str:
    """The name of the best-scoring reference among `UNINFORMED_REFERENCES`.

    A hand-written controller (``scripted``) is printed beside them but is not the bar: it
    encodes the solution.

    Args:
        refs: ``{policy: {"mean", ...}}``, as `run_references` returns.

    Returns:
        ``"zero"`` or ``"random"``, whichever has the higher mean return.

    Examples:
        >>> best_reference({"zero": {"mean": 0.0}, "random": {"mean": 141.9},
        ...                 "scripted": {"mean": 626.0}})
        'random'
    """
    missing = [name for name in UNINFORMED_REFERENCES if name not in refs]
    if missing:
        raise ValueError(f"refs: no {missing[0]!r} entry (has {sorted(refs)})")
    return max(UNINFORMED_REFERENCES, key=lambda name: refs[name]["mean"])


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
    bar = best_reference(refs)
    verdict = "above" if final["return_mean"] > refs[bar]["mean"] else "not above"
    print(f"demo: {cfg.algo} is {verdict} the best reference that knows nothing of the task, "
          f"{bar} ({final['return_mean']:.1f} vs {refs[bar]['mean']:.1f})")
    print(f"demo: learning curve  {paths['plot']}")
    print(f"demo: eval video      {paths['video']}")
    print(f"demo: checkpoint      {paths['checkpoint']}")
    print(f"demo: references      {summary['run_dir']}/references.json")
    print(f"demo: summary         {summary['run_dir']}/summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
