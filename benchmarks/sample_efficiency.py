"""Sample-efficiency study: MSPP vs Dreamer vs PlaNet on one task, several seeds.

Every run is an ordinary ``mspp-train`` run directory under ``results/<study>/runs/``, run as
its own process with one torch thread; ``--workers`` of them run at once. Running the command
again resumes: finished runs are kept, interrupted ones continue from their last checkpoint
(``resume=RUN_DIR``), a run directory without a checkpoint is renamed aside (never deleted)
and started again. Ctrl-C is forwarded to the runs, which checkpoint before they exit; the
report is then written from whatever exists.

The report (``mspp_torchrl.reporting.study``; written after the runs, or alone with
``--report-only``):

* ``results/<study>/table.md``: final evaluation return (mean +- std over seeds) per algo,
  the plain mean over all evaluations of each finished seed (sample efficiency, not only the
  last point; the evaluations' steps are those of the run's schedule), the return at 10k/25k/50k
  environment steps (or the study's own checkpoints), wall time,
  per-seed values, diagnostics (world-model losses, imagined returns, top-K shares),
  machine, versions, commit and the exact commands (``results/<study>/command.txt``: each run
  of the study appends its command line, so a study run in stages keeps every stage's; the
  file is never rewritten, and notes may be added to it by hand);
* ``results/<study>/sample_efficiency.png``: mean +- std over seeds vs environment steps
  (the paper's Fig. 4 style), ``results/<study>/topk_shares.png``: each MSPP agent's share of
  the planner's top-K candidates over training;
* ``results/<study>/curves.csv``: every run's evaluation curve (the data behind the plot);
* ``results/<study>/runs.json``: what the table reads of each run beside its curve (status,
  final, last and best return, wall time, commit, machine, versions, the diagnostics row), and
  ``results/<study>/topk_shares.csv``: the MSPP runs' top-K series
  (``mspp_torchrl.reporting.archive``). Run directories are not committed; a run whose
  directory is gone is reported from these files (its status gains ``(archived)``), so a study
  can gain seeds on another machine (``--seeds 3 4``); such a finished run is not run again,
  and a directory whose run is not finished does not replace it. A report keeps the entries
  and rows of the runs it does not show.

Usage::

    python benchmarks/sample_efficiency.py                       # default study, 3 seeds
    python benchmarks/sample_efficiency.py --study hopper-hop --workers 4
    python benchmarks/sample_efficiency.py --study paper-pixels --workers 1   # a GPU
    python benchmarks/sample_efficiency.py --report-only
    python benchmarks/sample_efficiency.py --dry-run -- total_env_steps=5000  # extra overrides

Evaluation return at a step between two evaluations is the linear interpolation of the two
(``mspp_torchrl.reporting.aggregate_runs``); std is the population std over seeds (ddof=0).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from mspp_torchrl.config import (
    RESUMABLE_OVERRIDES,
    ConfigError,
    config_to_dict,
    parse_overrides,
)
from mspp_torchrl.reporting import archive
from mspp_torchrl.reporting.study import record_command, write_study_report

#: The repository root: paths under it are written relative to it (the report, the command and
#: the console output are committed, and must not name one machine's folders).
REPO_ROOT = Path(__file__).resolve().parents[1]


def _merge(overrides: list[str]) -> list[str]:
    """``key=value`` overrides, a later one replacing an earlier one with the same key."""
    merged: dict[str, str] = {}
    for item in overrides:
        key, sep, _ = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"override {item!r}: expected KEY=VALUE")
        merged.pop(key, None)
        merged[key] = item
    return list(merged.values())


def _cpu_budget(env: str, overrides: list[str] = ()) -> dict:
    """The cpu preset's budget on ``env`` with ``overrides`` (without any, 100k simulator
    steps: 12,500 agent steps at frame skip 8, 25,000 at the frame skip 4 of the preset's task
    table on HalfCheetah and Ant), the return reported at a fifth, half and all of it."""
    total = parse_overrides(_merge([f"env={env}", "preset=cpu", *overrides])).total_env_steps
    return {"total_env_steps": total, "report_steps": [total // 5, total // 2, total]}


def _cpu_study(env: str, **extra) -> dict:
    """A study at the cpu preset's budget on ``env`` (`_cpu_budget`)."""
    return {"env": env, "preset": "cpu", **_cpu_budget(env), "overrides": [], **extra}


#: The prepared studies. Each is data: the env, the preset, the budget, the steps at which the
#: table reports the return, and extra overrides. The default runs on a 2-core CPU in hours;
#: ``paper-pixels`` is the paper's setting (Sec. 4.1-4.2) and needs a GPU.
STUDIES: dict[str, dict] = {
    "cartpole-balance": _cpu_study("dmc:cartpole-balance"),
    "cartpole-swingup": _cpu_study(
        "dmc:cartpole-swingup", variants={"mspp": ["algo=mspp"], "dreamer": ["algo=dreamer"]}),
    # The paper's Fig. 4 (agent sets {1,2}, {1,2,3}, {1,2,3,4}) and Fig. 3 (one pruning agent i
    # acting alone; i = 1 is Dreamer, the cartpole-balance study's dreamer row) at the cpu preset.
    "cartpole-balance-agents": _cpu_study("dmc:cartpole-balance", variants={
        "mspp2": ["algo=mspp", "repeats=[1,2]"],
        "mspp3": ["algo=mspp", "repeats=[1,2,3]"],
        "mspp4": ["algo=mspp", "repeats=[1,2,3,4]"],
        **{f"single{i}": ["algo=dreamer", f"dreamer_repeat={i}"] for i in (2, 3, 4)},
    }),
    # The paper's other tasks (Fig. 4) at the same budget; Gymnasium v5 stands in for Gym's v2.
    "hopper-hop": _cpu_study("dmc:hopper-hop"),
    "halfcheetah": _cpu_study("gym:HalfCheetah-v5"),
    "ant": _cpu_study("gym:Ant-v5"),
    "paper-pixels": {
        "env": "dmc:cartpole-balance", "preset": "paper", "total_env_steps": 500_000,
        "report_steps": [100_000, 250_000, 500_000],
        "overrides": ["from_pixels=true", "device=auto", "num_threads=0"],
    },
}
DEFAULT_STUDY = "cartpole-balance"
ALGOS = ("mspp", "dreamer", "planet")
#: A study's variants (each a label and its overrides) when it names none: the three algos.
DEFAULT_VARIANTS = {algo: [f"algo={algo}"] for algo in ALGOS}
#: Overrides of every study run: no per-evaluation video (rendering costs about 17 s per
#: 500-step episode on a CPU) and no progress bar (the logs are files).
COMMON_OVERRIDES = ["video=false", "progress=false"]


def study_variants(spec: dict) -> dict[str, list[str]]:
    """The study's variants, ``{label: overrides}`` (default: one per algo).

    Examples:
        >>> list(study_variants(STUDIES["cartpole-balance"]))
        ['mspp', 'dreamer', 'planet']
    """
    return dict(spec.get("variants", DEFAULT_VARIANTS))


@dataclass
class Run:
    """One (variant, seed) run of a study (a variant is an algo and its overrides)."""

    variant: str
    seed: int
    run_dir: Path
    log: Path
    overrides: list[str]
    process: subprocess.Popen | None = None
    returncode: int | None = None
    started: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def label(self) -> str:
        return f"{self.variant}_seed{self.seed}"

    @property
    def algo(self) -> str:
        """The run's ``algo`` (the last ``algo=`` override; ``mspp`` by default)."""
        algos = [o.split("=", 1)[1] for o in self.overrides if o.startswith("algo=")]
        return algos[-1] if algos else "mspp"


def display_path(path: Path | str) -> str:
    """``path`` relative to the repository root when it lies under it, else as given.

    Examples:
        >>> display_path(REPO_ROOT / "results" / "cartpole-balance")
        'results/cartpole-balance'
        >>> display_path("results/x.log"), display_path("/elsewhere/x.log")
        ('results/x.log', '/elsewhere/x.log')
    """
    path = Path(path)
    if not path.is_absolute():
        return str(path)
    try:
        return str(path.resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def display_command(argv: list[str]) -> str:
    """The study's command line, with absolute paths under the repository made relative.

    A value is rewritten whether it stands alone (``--results-dir /repo/results``) or after
    ``=`` (``--results-dir=/repo/results``, ``KEY=/repo/...``).

    Examples:
        >>> display_command(["--results-dir", str(REPO_ROOT / "results"), "--workers", "2"])
        'python benchmarks/sample_efficiency.py --results-dir results --workers 2'
        >>> display_command([f"--results-dir={REPO_ROOT}/results", "--", "seed=1"])
        'python benchmarks/sample_efficiency.py --results-dir=results -- seed=1'
    """

    def relative(token: str) -> str:
        key, sep, value = token.partition("=")
        if sep and value.startswith("/"):
            return f"{key}={display_path(value)}"
        return display_path(token) if token.startswith("/") else token

    return shlex.join(["python", "benchmarks/sample_efficiency.py",
                       *(relative(t) for t in argv)])


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", default=DEFAULT_STUDY, choices=sorted(STUDIES),
                        help="prepared study (default: %(default)s)")
    parser.add_argument("--variants", "--algos", nargs="+", default=None, dest="variants",
                        help="the study's variants to run (default: all; the default studies' "
                             "variants are the algos mspp, dreamer, planet)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=2,
                        help="runs at once, one process and one torch thread each "
                             "(default: %(default)s)")
    parser.add_argument("--results-dir", default="results", type=Path,
                        help="parent of results/<study>/ (default: %(default)s)")
    parser.add_argument("--env", default=None, help="another task for the study's settings")
    parser.add_argument("--name", default=None,
                        help="study folder name (default: the study, or <study>_<env>)")
    parser.add_argument("--report-only", action="store_true", help="only write the report")
    parser.add_argument("--dry-run", action="store_true",
                        help="print the command of every run and exit")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="extra mspp-train overrides for every run (after --)")
    return parser


def _order(runs: list[Run]) -> list[Run]:
    """Longest first (MSPP plans with several agents, PlaNet plans, Dreamer only acts),
    seeds interleaved, so that the pool finishes together and every algo gets seeds early."""
    cost = {"mspp": 0, "planet": 1, "dreamer": 2}
    return sorted(runs, key=lambda r: (r.seed // 2, cost.get(r.algo, 0), r.seed))


def _status(run: Run) -> str:
    """'finished', 'resume', 'fresh', or 'stale' (a directory without a checkpoint)."""
    summary = run.run_dir / "summary.json"
    if summary.is_file():
        try:
            if json.loads(summary.read_text()).get("status") == "finished":
                return "finished"
        except (OSError, json.JSONDecodeError):
            pass
    if (run.run_dir / "checkpoint.pt").is_file():
        return "resume"
    return "stale" if run.run_dir.exists() else "fresh"


#: Fields in which a run's saved config may differ from the study's command: where the run
#: lives, and what a resume may change.
_NOT_COMPARED = {"name", "runs_root", "resume", *RESUMABLE_OVERRIDES}


def settings_mismatch(run: Run) -> str | None:
    """Where an existing run directory's ``config.json`` differs from what the study runs
    (made before the study's settings changed, e.g. a task table entry), or None. Only a
    run with a checkpoint or finished is compared (one without is moved aside anyway); such a
    run stops the study before anything starts, and ``--report-only`` warns about it."""
    path = run.run_dir / "config.json"
    if _status(run) not in ("finished", "resume") or not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        return f"unreadable config.json ({err})"
    wanted = config_to_dict(parse_overrides(run.overrides))
    for key, value in wanted.items():
        if key not in _NOT_COMPARED and key in saved and saved[key] != value:
            return f"{key}={saved[key]!r} where the study runs {key}={value!r}"
    return None


def _command(run: Run, status: str) -> list[str]:
    base = [sys.executable, "-m", "mspp_torchrl.pipeline"]
    if status == "resume":
        # Only resumable fields may be repeated; the run's identity comes from its config.
        keep = [o for o in run.overrides if o.split("=", 1)[0] in RESUMABLE_OVERRIDES]
        return [*base, f"resume={run.run_dir}", *keep]
    return [*base, *run.overrides]


def prepare(run: Run) -> tuple[str, list[str]]:
    """The run's status and the command that continues it. A directory without a checkpoint
    (a run killed before its first one) is renamed ``<name>.incomplete-<stamp>``, never
    deleted, and the run starts afresh."""
    status = _status(run)
    if status == "stale":
        aside = run.run_dir.with_name(
            f"{run.run_dir.name}.incomplete-{datetime.now():%Y%m%d-%H%M%S-%f}")
        run.run_dir.rename(aside)
        run.notes.append(f"moved an incomplete directory without checkpoint to {aside.name}")
        status = "fresh"
    return status, _command(run, status)


def _start(run: Run) -> None:
    status, cmd = prepare(run)
    run.log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.setdefault("MUJOCO_GL", "egl")
    with run.log.open("a") as log:  # appended: the log of an earlier session is kept
        log.write(f"\n# {datetime.now():%Y-%m-%d %H:%M:%S} {shlex.join(cmd)}\n")
    run.started = time.time()
    run.process = subprocess.Popen(cmd, stdout=run.log.open("a"), stderr=subprocess.STDOUT,
                                   env=env, start_new_session=True)
    print(f"[{datetime.now():%H:%M:%S}] start {run.label} ({status})", flush=True)


def run_pool(runs: list[Run], workers: int) -> list[Run]:
    """Runs ``runs`` with at most ``workers`` at once; returns those that failed."""
    todo = [r for r in _order(runs) if _status(r) != "finished"]
    for run in runs:
        if run not in todo:
            print(f"finished already: {run.label}", flush=True)
    active: list[Run] = []
    failed: list[Run] = []
    stopping = False

    def forward(signum, _frame):
        nonlocal stopping
        stopping = True
        for r in active:
            if r.process is not None and r.process.poll() is None:
                r.process.send_signal(signal.SIGINT)  # each run checkpoints, then exits 0
        print(f"received {signal.Signals(signum).name}: waiting for the runs to checkpoint",
              flush=True)

    previous = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        while todo or active:
            while todo and len(active) < workers and not stopping:
                run = todo.pop(0)
                _start(run)
                active.append(run)
            time.sleep(2.0)
            for run in list(active):
                code = run.process.poll()
                if code is None:
                    continue
                active.remove(run)
                run.returncode = code
                minutes = (time.time() - run.started) / 60
                print(f"[{datetime.now():%H:%M:%S}] {run.label} exited {code} after "
                      f"{minutes:.1f} min (log: {display_path(run.log)})", flush=True)
                if code != 0 or (_status(run) != "finished" and not stopping):
                    failed.append(run)
            if stopping:
                todo.clear()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return failed


# -- report -------------------------------------------------------------------------------------
def study_references(out_dir: Path, config: dict, seeds: list[int]) -> dict[str, dict]:
    """Mean return of every reference policy on each seed's evaluation episodes.

    The episodes are those the runs evaluate on (the env seeded with the run's evaluation
    seed, ``eval_episodes`` of them), so the numbers compare like with like. Cached in
    ``<out_dir>/references.json`` (recomputed when the task, frame skip, episodes or seeds
    differ).

    Args:
        out_dir: the study's folder (the cache's).
        config: the runs' ``env``, ``frame_skip``, ``eval_episodes`` (and ``from_pixels``).
        seeds: the runs' seeds.

    Returns:
        ``{policy: {seed: mean return}}``.

    Examples:
        >>> import json, tempfile
        >>> out = Path(tempfile.mkdtemp())
        >>> config = {"env": "dmc:cartpole-balance", "frame_skip": 8, "eval_episodes": 5}
        >>> key = {**config, "seeds": [0]}  # a cache of this task and seed: no simulator run
        >>> _ = (out / "references.json").write_text(json.dumps(
        ...     {"key": key, "returns": {"zero": {"0": 746.2}}}))
        >>> study_references(out, config, [0])
        {'zero': {0: 746.2}}
    """
    from mspp_torchrl.diagnostics import reference_returns
    from mspp_torchrl.runs import eval_seed

    key = {"env": config["env"], "frame_skip": config["frame_skip"],
           "eval_episodes": config["eval_episodes"], "seeds": seeds}
    cache = out_dir / "references.json"
    if cache.is_file():
        saved = json.loads(cache.read_text())
        if saved.get("key") == key:
            return {k: {int(s): v for s, v in d.items()} for k, d in saved["returns"].items()}
    out: dict[str, dict] = {}
    for seed in seeds:
        refs = reference_returns(config["env"], frame_skip=config["frame_skip"],
                                 episodes=config["eval_episodes"], seed=eval_seed(seed),
                                 from_pixels=config.get("from_pixels", False))
        for name, result in refs.items():
            out.setdefault(name, {})[seed] = result["mean"]
    out_dir.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps({"key": key, "returns": out}, indent=2) + "\n")
    return out


def read_archive(out_dir: Path) -> dict[str, dict]:
    """``reporting.archive.read_archive``; a broken ``runs.json`` stops the study naming it."""
    try:
        return archive.read_archive(out_dir)
    except ValueError as err:
        raise SystemExit(str(err)) from None


def archived_finished(out_dir: Path, runs: list[Run]) -> set[str]:
    """The runs that ``runs.json`` records as finished and whose directory is not here: a
    study does not run them again (their numbers are kept, not replaced by a new run)."""
    archived = read_archive(out_dir)
    return {r.label for r in runs if not r.run_dir.exists()
            and archived.get(r.label, {}).get("status") == "finished"}


def write_report(study: str, spec: dict, runs: list[Run], out_dir: Path, command: str) -> Path:
    """The study's report (``reporting.study.write_study_report`` with the study's task,
    preset, budget and report steps); a broken ``runs.json`` stops the study naming it, before
    anything is written."""
    read_archive(out_dir)
    return write_study_report(out_dir, runs, name=study, env=spec["env"], preset=spec["preset"],
                              total_env_steps=spec["total_env_steps"],
                              report_steps=spec["report_steps"], command=command,
                              references=lambda config, seeds: study_references(
                                  out_dir, config, seeds))



def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.workers < 1:
        print(f"--workers={args.workers}: must be >= 1", file=sys.stderr)
        return 2
    spec = dict(STUDIES[args.study])
    if args.env:
        spec["env"] = args.env
    if spec["preset"] == "cpu":  # the budget at the env's frame skip (its task table, --)
        try:
            spec.update(_cpu_budget(spec["env"], [*spec["overrides"], *args.overrides]))
        except ConfigError as err:
            print(f"{err} (in the study's settings or the overrides after --)",
                  file=sys.stderr)
            return 2
    name = args.name or (args.study if not args.env else
                         f"{args.study}_{args.env.replace(':', '-')}")
    out_dir = args.results_dir / name
    variants = study_variants(spec)
    chosen = args.variants or list(variants)
    unknown = [v for v in chosen if v not in variants]
    if unknown:
        print(f"--variants {unknown[0]}: not a variant of study {args.study!r} (choose from "
              f"{', '.join(variants)})", file=sys.stderr)
        return 2
    runs = [
        Run(variant, seed, out_dir / "runs" / f"{variant}_seed{seed}",
            out_dir / "logs" / f"{variant}_seed{seed}.log",
            _merge([f"env={spec['env']}", f"seed={seed}", f"preset={spec['preset']}",
                    f"total_env_steps={spec['total_env_steps']}",
                    *([] if spec["preset"] == "paper" else ["num_threads=1"]),
                    *COMMON_OVERRIDES, *spec["overrides"], *variants[variant],
                    *args.overrides, f"runs_root={(out_dir / 'runs').resolve()}",
                    f"name={variant}_seed{seed}"]))
        for variant in chosen for seed in args.seeds
    ]
    command = display_command(list(argv if argv is not None else sys.argv[1:]))
    mismatched = [(run, why) for run in runs if (why := settings_mismatch(run))]
    for run, why in mismatched:
        print(f"{display_path(run.run_dir)}: made with other settings than this study's: "
              f"{why}; move it aside (or pass --name for a new study directory)",
              file=sys.stderr)
    if mismatched and not args.report_only:
        return 2
    # Finished runs recorded in runs.json whose directories are not here are not run again.
    archived = archived_finished(out_dir, runs)
    if args.dry_run:
        for run in _order(runs):
            if run.label in archived:
                print(f"{run.label} [finished, archived in {archive.ARCHIVE}]: not run")
            else:
                print(f"{run.label} [{_status(run)}]: {shlex.join(_command(run, _status(run)))}")
        return 0
    failed: list[Run] = []
    # The table names the commands that ran the study (command.txt, appended to by each run of
    # the study); --report-only adds none.
    recorded = out_dir / "command.txt"
    if not args.report_only:
        record_command(recorded, command)
    if recorded.is_file():
        command = recorded.read_text().strip()
    if not args.report_only:
        t0 = time.time()
        for label in sorted(archived):
            print(f"finished already (archived in "
                  f"{display_path(out_dir / archive.ARCHIVE)}): {label}", flush=True)
        failed = run_pool([r for r in runs if r.label not in archived], args.workers)
        print(f"pool done in {(time.time() - t0) / 60:.1f} min", flush=True)
    table = write_report(name, spec, runs, out_dir, command)
    print(table.read_text())
    for run in failed:
        print(f"FAILED or unfinished: {run.label} (exit {run.returncode}); "
              f"see {display_path(run.log)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
