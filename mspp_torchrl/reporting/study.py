"""A study's report: ``table.md``, its plots and its archive, from run directories.

A study is several runs (variants x seeds) of the training pipeline on one task;
`write_study_report` writes, in the study's folder:

* ``table.md``: per variant the final evaluation return (mean +- population std over the
  finished seeds), the mean over all evaluations of each finished seed (sample efficiency
  beside the last point), the return at given steps (linear interpolation between two
  evaluations, [`aggregate_runs`][mspp_torchrl.reporting.aggregate_runs]), the wall time; the
  reference policies on the same evaluation episodes (a ``references`` callable); per seed the last
  and best evaluation; diagnostics (world-model losses, imagined and planned returns, the
  first agent's actor std and saturation, top-K shares); machine, versions, commits; and the
  study's commands (`command_lines` of its ``command.txt``, which `record_command` appends to);
* ``sample_efficiency.png`` (the paper's Fig. 4 style) and ``topk_shares.png`` (each MSPP
  agent's share of the planner's top-K candidates);
* the archive (``runs.json``, ``curves.csv``, ``topk_shares.csv``;
  ``mspp_torchrl.reporting.archive``): a run whose directory is gone is read back from it, so a
  study can gain seeds on another machine.

A run is anything with the attributes of `StudyRun` (``benchmarks/sample_efficiency.py``
passes its own run records).

Examples:
    >>> first_agent({"train/imagined_return_3": None, "train/kl": None})
    3
    >>> command_lines("python a.py")
    ['Command: `python a.py`', '']
"""

from __future__ import annotations

import json
import platform
import sys
import tempfile
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Protocol

import numpy as np

from mspp_torchrl.precision import cpu_features, cpu_line
from mspp_torchrl.reporting import archive
from mspp_torchrl.reporting.figures import plot_runs, plot_topk_shares
from mspp_torchrl.reporting.scalars import EVAL_MEAN, TOPK_PREFIX, aggregate_runs, read_scalars

#: ``references(config, seeds)``: each reference policy's mean return per seed.
References = Callable[[dict, list[int]], dict[str, dict[int, float]]]


class StudyRun(Protocol):
    """What the report reads of one (variant, seed) run of a study."""

    @property
    def label(self) -> str:
        """``<variant>_seed<seed>``: the run's key in the archive."""

    @property
    def variant(self) -> str:
        """The table's row: an algo and its overrides (e.g. ``mspp2``)."""

    @property
    def seed(self) -> int:
        """The run's seed."""

    @property
    def algo(self) -> str:
        """The run's ``algo`` (``mspp``, ``dreamer`` or ``planet``)."""

    @property
    def run_dir(self) -> Path:
        """The run's directory (it may be gone: the archive is read instead)."""


def record_command(path: Path, command: str) -> None:
    """Appends ``command`` to the study's ``command.txt`` (creating it), unless it is the file's
    last line already (the same command run again to resume). Never rewrites the file: its
    earlier lines say how the earlier seeds were run, with any notes written beside them.

    Args:
        path: the study's ``command.txt``.
        command: the command line.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "command.txt"
        >>> for cmd in ("python a.py --seeds 0", "python a.py --seeds 0", "python a.py --seeds 1"):
        ...     record_command(path, cmd)
        >>> print(path.read_text(), end="")
        python a.py --seeds 0
        python a.py --seeds 1
    """
    text = path.read_text() if path.is_file() else ""
    if text.strip() and text.strip().splitlines()[-1] == command:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(("" if not text or text.endswith("\n") else "\n") + command + "\n")


def command_lines(recorded: str) -> list[str]:
    r"""The table's lines naming the study's commands: ``Command: `...` `` for one, a list in
    order for several (``#`` lines of ``command.txt`` as plain notes, an empty ``#`` skipped).

    Args:
        recorded: the text of ``command.txt`` (or one command line).

    Examples:
        >>> command_lines("python a.py")
        ['Command: `python a.py`', '']
        >>> for line in command_lines("python a.py --seeds 0\n# then, elsewhere:\n#\npython a.py"):
        ...     print(line)
        Commands, in order (`command.txt`):
        <BLANKLINE>
        - `python a.py --seeds 0`
        - then, elsewhere:
        - `python a.py`
        <BLANKLINE>
        >>> command_lines("")
        ['Command: (none recorded)', '']
    """
    lines = [line.strip() for line in recorded.strip().splitlines()
             if line.strip() and line.strip().lstrip("#").strip()]
    if not lines:
        return ["Command: (none recorded)", ""]
    if len(lines) == 1:
        return [f"Command: `{lines[0]}`", ""]
    items = [f"- {line.lstrip('#').strip()}" if line.startswith("#") else f"- `{line}`"
             for line in lines]
    return ["Commands, in order (`command.txt`):", "", *items, ""]


def _shown(path: Path) -> str:
    """``path`` as a message names it: relative to the working directory when it lies under
    it (a study runs from the repository root: ``results/<study>/runs/...``), else as given."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _summary(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _tail_mean(scalars: dict, name: str, k: int = 5) -> float | None:
    frame = scalars.get(name)
    if frame is None or frame.empty:
        return None
    return float(frame["value"].to_numpy(dtype=np.float64)[-k:].mean())


def first_agent(scalars: dict) -> int:
    """The repeat i of a run's first agent: the smallest i that logs ``train/imagined_return_<i>``
    (1 for MSPP and Dreamer, ``dreamer_repeat`` for a single agent; 1 when none logs it).

    Args:
        scalars: the run's scalars (`read_scalars`; only the names are read).

    Examples:
        >>> first_agent({"train/imagined_return_3": None, "train/kl": None})
        3
        >>> first_agent({"train/kl": None})
        1
    """
    prefix = "train/imagined_return_"
    found = [int(k[len(prefix):]) for k in scalars
             if k.startswith(prefix) and k[len(prefix):].isdigit()]
    return min(found, default=1)


def _fmt(mean: float | None, std: float | None = None, digits: int = 1) -> str:
    if mean is None or not np.isfinite(mean):
        return "–"
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _machine(summary: dict) -> str:
    """The CPU of the runs (their ``summary.json``; this machine's for older runs)."""
    info = summary.get("cpu") or cpu_features()
    return f"{cpu_line(info).removeprefix('CPU: ')}; {platform.system()} {platform.release()}"


# -- archive (mspp_torchrl.reporting.archive): what the report reads of a run -----------------
#: Config fields an archive entry keeps: what the table's header, the references and the plot
#: read.
_ARCHIVED_CONFIG = ("algo", "env", "preset", "frame_skip", "eval_episodes", "total_env_steps",
                    "from_pixels")


def _diagnostics_cells(scalars: dict) -> list[str]:
    """One run's diagnostics cells as the table prints them: reco, reward and KL losses, the
    first agent's imagined return, the planned return, the training return, the first agent's
    actor std and saturation (mean of the last 5 logged values), top-K shares (last 10)."""
    agent_i = first_agent(scalars)
    shares = " / ".join(_fmt(_tail_mean(scalars, f"plan/topk_share_{i}", 10), None, 2)
                        for i in (1, 2, 3, 4) if f"plan/topk_share_{i}" in scalars)
    return [_fmt(_tail_mean(scalars, "train/loss_model_reco"), None, 3),
            _fmt(_tail_mean(scalars, "train/loss_model_reward"), None, 4),
            _fmt(_tail_mean(scalars, "train/kl"), None, 2),
            _fmt(_tail_mean(scalars, f"train/imagined_return_{agent_i}"), None, 1),
            _fmt(_tail_mean(scalars, "plan/predicted_return"), None, 1),
            _fmt(_tail_mean(scalars, "train/episode_return"), None, 1),
            _fmt(_tail_mean(scalars, f"train/actor_std_{agent_i}"), None, 3),
            _fmt(_tail_mean(scalars, f"train/action_saturated_{agent_i}"), None, 3),
            shares or "–"]


def _run_entry(run: StudyRun, summary: dict, scalars: dict) -> dict:
    """The archive entry of a run read from its directory."""
    config = summary.get("config") or {}
    final = (summary.get("final_eval") or {}).get("return_mean")
    evals = scalars.get(EVAL_MEAN)
    return {"variant": run.variant, "seed": run.seed,
            "status": summary.get("status", "running or interrupted"),
            "final_return": final if summary.get("status") == "finished" else None,
            # The per-seed row's last and best evaluation, unrounded (curves.csv rounds).
            "last_return": None if evals is None else float(evals["value"].iloc[-1]),
            "best_return": None if evals is None else float(evals["value"].max()),
            "wall_time_s": summary.get("wall_time_s"), "git_commit": summary.get("git_commit"),
            "machine": _machine(summary) if summary else None,
            "device": summary.get("device"), "versions": summary.get("versions") or {},
            "config": {k: config[k] for k in _ARCHIVED_CONFIG if k in config},
            "diagnostics": _diagnostics_cells(scalars)}


def write_study_report(out_dir: Path, runs: Sequence[StudyRun], *, name: str, env: str,
                       preset: str, total_env_steps: int, report_steps: Sequence[int],
                       command: str, references: References | None = None) -> Path:
    """Writes ``table.md``, the plots and the archive (``curves.csv``, ``topk_shares.csv``,
    ``runs.json``) from the runs' directories and, for a run whose directory is gone, from the
    archive.

    A directory whose run is not finished never replaces a finished archived run (the table
    shows the archived one and a warning on stderr names the directory). Entries and curve rows
    of runs this report does not show are kept. The study folder's
    [`archive_lock`][mspp_torchrl.reporting.archive_lock] is held throughout: a report of the
    same study by another process waits for this one.

    Args:
        out_dir: the study's folder (``results/<study>``).
        runs: the runs to show, in the table's order of variants.
        name: the study's name (the table's title).
        env: the task, as the runs' ``env``.
        preset: the runs' preset.
        total_env_steps: the budget, in agent steps (a run's own config takes precedence).
        report_steps: the agent steps of the table's "return at" columns.
        command: the study's commands (the text of its ``command.txt``, or one line).
        references: ``references(config, seeds)`` -> ``{policy: {seed: mean return}}``, the
            reference policies on each seed's evaluation episodes (``config``: the runs'
            ``env``, ``frame_skip``, ``eval_episodes``, ``from_pixels``); their rows and the
            plot's dashed lines. None: no reference rows.

    Returns:
        The path of ``table.md``.

    Raises:
        ValueError: ``runs.json`` is not an archive (the message names it).

    Examples:
        >>> import json, tempfile
        >>> from types import SimpleNamespace
        >>> from torchrl.record.loggers import CSVLogger
        >>> out = Path(tempfile.mkdtemp())
        >>> run = SimpleNamespace(label="mspp_seed0", variant="mspp", seed=0, algo="mspp",
        ...                       run_dir=out / "runs" / "mspp_seed0")
        >>> logger = CSVLogger(exp_name="metrics", log_dir=str(run.run_dir))
        >>> for step, value in ((500, 120.0), (1000, 480.0)):
        ...     logger.log_scalar("eval/return_mean", value, step=step)
        >>> _ = (run.run_dir / "summary.json").write_text(json.dumps(
        ...     {"status": "finished", "final_eval": {"return_mean": 480.0}, "wall_time_s": 60}))
        >>> table = write_study_report(out, [run], name="demo", env="dmc:cartpole-balance",
        ...                            preset="cpu", total_env_steps=1000, report_steps=[1000],
        ...                            command="python my_study.py")
        >>> print(next(line for line in table.read_text().splitlines()
        ...            if line.startswith("| mspp")))
        | mspp | 1/1 | 480.0 ± 0.0 | 300.0 ± 0.0 | 480.0 ± 0.0 | 1.0 |
        >>> sorted(archive.read_archive(out)), (out / "sample_efficiency.png").is_file()
        (['mspp_seed0'], True)
    """
    with archive.archive_lock(out_dir):
        return _report_from_sources(out_dir, runs, dict(
            name=name, env=env, preset=preset, total_env_steps=total_env_steps,
            report_steps=list(report_steps), references=references), command)


def _report_from_sources(out_dir: Path, runs: Sequence[StudyRun], spec: dict,
                         command: str) -> Path:
    archived, archived_curves = archive.read_archive(out_dir), archive.read_curves(out_dir)
    archived_topk = archive.read_topk(out_dir)
    with tempfile.TemporaryDirectory(prefix="archived-runs-") as tmp:
        # Where each run's scalars are read (its directory, or its archive entry restored),
        # and its entry: what the table reads beside the scalars.
        source: dict[str, Path] = {}
        entry_of: dict[str, dict] = {}
        scalars_of: dict[str, dict] = {}
        restored: set[str] = set()
        for r in runs:
            old = archived.get(r.label)
            can_restore = old is not None and r.label in archived_curves
            if (r.run_dir / "metrics").is_dir():
                scalars = read_scalars(r.run_dir)
                entry = _run_entry(r, _summary(r.run_dir), scalars)
                if not (can_restore and old.get("status") == "finished"
                        and entry["status"] != "finished"):
                    source[r.label], scalars_of[r.label], entry_of[r.label] = (
                        r.run_dir, scalars, entry)
                    continue
                print(f"{_shown(r.run_dir)}: not finished ({entry['status']}); the "
                      f"report keeps the finished run of {archive.ARCHIVE} for {r.label}",
                      file=sys.stderr, flush=True)
            if can_restore:
                source[r.label] = archive.restore_run(old, archived_curves[r.label],
                                                      Path(tmp) / r.label,
                                                      archived_topk.get(r.label))
                scalars_of[r.label] = read_scalars(source[r.label])
                entry_of[r.label] = old
                restored.add(r.label)
        return _write_report(out_dir, runs, spec, command, source, entry_of, scalars_of,
                             restored)


def _write_report(out_dir: Path, runs: Sequence[StudyRun], spec: dict, command: str,
                  source: dict[str, Path], entry_of: dict[str, dict],
                  scalars_of: dict[str, dict], restored: set[str]) -> Path:
    present = [r for r in runs if r.label in source]
    with_eval = [r for r in present if EVAL_MEAN in scalars_of[r.label]]
    steps = spec["report_steps"]
    config = next((entry_of[r.label]["config"] for r in present
                   if entry_of[r.label].get("config")), None) or {}
    budget = config.get("total_env_steps", spec["total_env_steps"])
    lines = [f"# Sample-efficiency study `{spec['name']}`", "",
             f"Task `{spec['env']}`, preset `{spec['preset']}`, budget "
             f"{budget:,} environment (agent) steps, frame skip "
             f"{config.get('frame_skip', 'of the preset')}. Evaluation: deterministic policy, "
             f"{config.get('eval_episodes', 'the preset')} episode(s) per evaluation; "
             "values between two evaluations are linearly interpolated; ± is the population "
             "std over seeds.", "",
             *command_lines(command)]
    if restored:
        lines += [f"Read from `{archive.ARCHIVE}` and `{archive.CURVES}` (no finished run "
                  "directory of theirs "
                  f"where this report was written): {', '.join(sorted(restored))}.", ""]
    header = ["algo", "seeds finished", "final eval return", "mean over evaluations",
              *[f"return at {s:,} steps" for s in steps], "wall time per run (min)"]
    lines += ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    per_seed_lines = []
    diagnostics = []
    curves = aggregate_runs([source[r.label] for r in with_eval], grid=steps,
                            labels=[r.variant for r in with_eval]) if with_eval else {}
    for algo in dict.fromkeys(r.variant for r in runs):
        mine = [r for r in with_eval if r.variant == algo]
        entries = {r.seed: entry_of[r.label] for r in mine}
        finished = [r for r in mine if entries[r.seed].get("status") == "finished"]
        finals = [entries[r.seed]["final_return"] for r in finished]
        # Sample efficiency beside the last point: each finished seed's plain mean return over
        # its evaluations (one value per evaluation step: a resumed run's re-logged one once).
        means = [float(scalars_of[r.label][EVAL_MEAN]
                       .drop_duplicates("step", keep="last")["value"].mean())
                 for r in finished]
        walls = [entries[r.seed]["wall_time_s"] / 60 for r in finished
                 if entries[r.seed].get("wall_time_s") is not None]
        curve = curves.get(algo)
        at = []
        for s in steps:
            row = None if curve is None else curve[curve["step"] == float(s)]
            if row is None or row.empty:
                at.append("–")
            else:
                n = int(row["n"].iloc[0])
                at.append(_fmt(float(row["mean"].iloc[0]), float(row["std"].iloc[0]))
                          + ("" if n == len(mine) else f" (n={n})"))
        final = _fmt(float(np.mean(finals)), float(np.std(finals))) if finals else "–"
        mean_evals = _fmt(float(np.mean(means)), float(np.std(means))) if means else "–"
        wall = (_fmt(float(np.mean(walls)))
                + ("" if len(walls) == len(finished) else f" (n={len(walls)})")) if walls else "–"
        total = len([r for r in runs if r.variant == algo])
        lines.append(f"| {algo} | {len(finished)}/{total} | {final} | {mean_evals} | "
                     + " | ".join(at) + f" | {wall} |")
        for r in mine:
            entry, evals = entries[r.seed], scalars_of[r.label][EVAL_MEAN]
            last = entry.get("last_return", float(evals["value"].iloc[-1]))
            best = entry.get("best_return", float(evals["value"].max()))
            state = entry.get("status", "running or interrupted")
            state += " (archived)" if r.label in restored else ""
            per_seed_lines.append(
                f"| {algo} | {r.seed} | {state} | {int(evals['step'].iloc[-1]):,} | "
                f"{last:.1f} | {best:.1f} |")
            diagnostics.append(f"| {algo} | {r.seed} | " + " | ".join(entry["diagnostics"])
                               + " |")
    # Reference policies on the same evaluation episodes as the runs (every seed's own).
    refs = (spec["references"](config, sorted({r.seed for r in runs}))
            if config and spec["references"] is not None else {})
    for ref, per_seed in refs.items():
        values = list(per_seed.values())
        value = _fmt(float(np.mean(values)), float(np.std(values)))
        lines.append(f"| {ref} (reference) | – | {value} | –" + " | –" * len(steps) + " | – |")
    if refs:
        best = max(refs, key=lambda k: np.mean(list(refs[k].values())))
        lines += ["", "Reference policies: evaluated on each seed's evaluation episodes (the "
                      "same initial states as the runs' evaluations, "
                      f"{config.get('eval_episodes')} per seed). Best: **{best}** "
                      f"({np.mean(list(refs[best].values())):.1f}); a learned policy is "
                      "judged against it."]
    lines += ["", "## Per seed", "",
              "| algo | seed | status | last eval step | last eval return | best eval return |",
              "| --- | --- | --- | --- | --- | --- |", *per_seed_lines]
    lines += ["", "## Diagnostics (mean of the last 5 logged values; top-K shares: last 10)", "",
              "`reco`/`reward`: world-model reconstruction and reward losses per step, `kl`: "
              "unclipped posterior-prior KL, `imagined return (first agent)`: the mean "
              "lambda-return in imagination of the first agent (i = 1, or a single-agent run's one "
              "agent), `planned return`: the planner's predicted return of "
              "the chosen plan, `train return`: return of the training episodes (with "
              "exploration noise), `actor std`: the first agent's pre-tanh std, "
              "`saturated`: its share of actions with |a| > 0.99 (both at decision steps "
              "in imagination), top-K shares of agents i = 1/2/3/4.", "",
              "| algo | seed | reco | reward | kl | imagined return (first agent) | "
              "planned return | train return | actor std | saturated | top-K share i=1/2/3/4 |",
              "|" + " --- |" * 11, *diagnostics]
    # Machine, versions, commit: from the runs themselves (what produced the numbers); a run
    # without a summary yet says nothing here.
    shown = [entry_of[r.label] for r in present]
    machines = list(dict.fromkeys(e["machine"] for e in shown if e.get("machine")))
    versions = list(dict.fromkeys(json.dumps(e["versions"]) for e in shown if e.get("versions")))
    commits = sorted({e["git_commit"] for e in shown if e.get("git_commit")})
    devices = list(dict.fromkeys(e["device"] for e in shown if e.get("device"))) or ["cpu"]
    lines += ["", "## Provenance", "",
              f"- machine: {' / '.join(machines) or _machine({})}; one torch thread per run, "
              f"{' / '.join(devices)}",
              f"- versions: {' / '.join(versions) or '{}'}",
              f"- commit(s) of the runs: {', '.join(commits) or 'unknown'}",
              f"- report written {datetime.now():%Y-%m-%d %H:%M:%S}"]
    out_dir.mkdir(parents=True, exist_ok=True)
    table = out_dir / "table.md"
    table.write_text("\n".join(lines) + "\n")
    # curves.csv, then runs.json: every shown run's rows and entry, and those of every other
    # run they hold (kept, never dropped; read again under a lock, so a report of the same study
    # written meanwhile by another study command keeps its runs).
    archive.write_archive(
        out_dir, entry_of,
        [row for r in with_eval
         for row in archive.curve_rows(r.variant, r.seed, scalars_of[r.label])],
        [row for r in present
         for row in archive.topk_rows(r.variant, r.seed, scalars_of[r.label])])
    if with_eval:
        plot_runs([source[r.label] for r in with_eval], out_dir / "sample_efficiency.png",
                  title=f"{spec['env']} ({spec['preset']} preset)",
                  labels=[r.variant for r in with_eval],
                  references={k: float(np.mean(list(v.values()))) for k, v in refs.items()})
        # The first MSPP variant's runs with top-K series (archived runs made before
        # topk_shares.csv existed have none; an older plot stays when no run has them).
        here = [r for r in with_eval if r.algo == "mspp" and any(
            name.startswith(TOPK_PREFIX) for name in scalars_of[r.label])]
        mspp = [source[r.label] for r in here if r.variant == here[0].variant] if here else []
        if mspp:
            try:
                plot_topk_shares(mspp, out_dir / "topk_shares.png")
            except ValueError as err:  # no top-K series logged yet
                print(f"no top-K plot: {err}", flush=True)
    return table

