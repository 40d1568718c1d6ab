"""Reading runs: their scalar CSVs, their algo / env / seed, and means over seeds."""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

__all__ = [
    "EVAL_MEAN",
    "EVAL_STD",
    "TOPK_PREFIX",
    "TRAIN_RETURN",
    "PathLike",
    "aggregate_runs",
    "find_scalars_dir",
    "read_scalars",
    "run_info",
]


PathLike = str | os.PathLike

TRAIN_RETURN = "train/episode_return"
EVAL_MEAN = "eval/return_mean"
EVAL_STD = "eval/return_std"
TOPK_PREFIX = "plan/topk_share_"

_RUN_NAME = re.compile(r"^(?P<env>.+)_(?P<algo>[^_]+)_seed(?P<seed>\d+)(?:_(?P<stamp>.*))?$")


# -- reading ------------------------------------------------------------------------------------
def find_scalars_dir(run_dir: PathLike) -> Path | None:
    """Where a run's scalar CSV files live, or ``None`` if it has none yet.

    Looks for ``run_dir/metrics/scalars`` (the pipeline's layout), then ``run_dir/scalars``
    (``run_dir`` is the logger's experiment folder), then ``run_dir`` itself if it holds
    ``.csv`` files.

    Args:
        run_dir: a run directory.

    Returns:
        The folder, or ``None`` when none of these holds a ``.csv`` file.

    Raises:
        FileNotFoundError: ``run_dir`` is not a directory.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from mspp_torchrl.reporting import find_scalars_dir
        >>> run = Path(tempfile.mkdtemp())
        >>> find_scalars_dir(run) is None
        True
        >>> (run / "metrics" / "scalars" / "eval").mkdir(parents=True)
        >>> _ = (run / "metrics" / "scalars" / "eval" / "return_mean.csv").write_text("0,1.0\\n")
        >>> find_scalars_dir(run).relative_to(run).as_posix()
        'metrics/scalars'
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run_dir {str(run_dir)!r} is not a directory")
    for candidate in (run_dir / "metrics" / "scalars", run_dir / "scalars"):
        if candidate.is_dir() and any(candidate.rglob("*.csv")):
            return candidate
    if any(run_dir.glob("*.csv")):
        return run_dir
    return None


def _parse_number(text: str) -> float:
    text = text.strip()
    if text.startswith("tensor(") and text.endswith(")"):  # str() of a 0-d torch tensor
        text = text[len("tensor(") : -1].split(",")[0]
    return float(text)


def _read_scalar_file(path: Path) -> pd.DataFrame:
    text = path.read_bytes().decode("utf-8", errors="replace")
    lines = text.split("\n")
    # CSVLogger ends every row with "\n": a last segment without one is being written (or was
    # cut off) and may hold a truncated number ("1000,3." for "1000,3.25"), so it is dropped.
    lines = lines[:-1]
    steps: list[float] = []
    values: list[float] = []
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        fields = line.split(",")
        try:
            if len(fields) != 2:
                raise ValueError(f"expected 2 fields, got {len(fields)}")
            step, value = _parse_number(fields[0]), _parse_number(fields[1])
            if not math.isfinite(step):
                raise ValueError(f"non-finite step {step}")
        except ValueError as err:
            warnings.warn(f"{path}:{lineno}: skipping malformed row {line!r} ({err})", stacklevel=3)
            continue
        steps.append(step)
        values.append(value)
    step_arr = np.asarray(steps, dtype=np.float64)
    if np.all(step_arr == np.round(step_arr)):
        step_arr = step_arr.astype(np.int64)
    frame = pd.DataFrame({"step": step_arr, "value": np.asarray(values, dtype=np.float64)})
    return frame.sort_values("step", kind="stable").reset_index(drop=True)


def read_scalars(run_dir: PathLike) -> dict[str, pd.DataFrame]:
    """Reads every scalar series of a run.

    Rows are ``step,value`` without a header, as TorchRL's ``CSVLogger`` writes them. A last
    line without its newline (a row being written right now, or cut off by a crash) is
    ignored, as are empty lines; other malformed rows are skipped with a warning. Rows are
    sorted by step (stable, so rows logged twice at one step, e.g. after a resume, keep their
    order); nothing is deduplicated.

    Args:
        run_dir: a run directory (see [`find_scalars_dir`][mspp_torchrl.reporting.find_scalars_dir]
            for the layouts accepted).

    Returns:
        ``{name: DataFrame}`` sorted by name, where ``name`` is the logged name (e.g.
        ``"eval/return_mean"``) and each frame has columns ``step`` (int64, or float64 if a
        step is not integral) and ``value`` (float64). Empty if the run has no scalars yet.

    Raises:
        FileNotFoundError: ``run_dir`` is not a directory.

    Examples:
        >>> import tempfile
        >>> from torchrl.record.loggers import CSVLogger
        >>> from mspp_torchrl.reporting import read_scalars
        >>> run = tempfile.mkdtemp()
        >>> logger = CSVLogger(exp_name="metrics", log_dir=run)
        >>> for step, value in [(2000, 5.0), (1000, 3.5)]:
        ...     logger.log_scalar("eval/return_mean", value, step=step)
        >>> scalars = read_scalars(run)
        >>> list(scalars)
        ['eval/return_mean']
        >>> scalars["eval/return_mean"].values.tolist()
        [[1000.0, 3.5], [2000.0, 5.0]]
    """
    root = find_scalars_dir(run_dir)
    if root is None:
        return {}
    out = {}
    for path in sorted(root.rglob("*.csv")):
        name = path.relative_to(root).with_suffix("").as_posix()
        out[name] = _read_scalar_file(path)
    return dict(sorted(out.items()))


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):  # absent, unreadable or partially written
        return None


def _as_name(value: Any) -> str | None:
    if isinstance(value, Mapping):
        for key in ("name", "id"):
            if isinstance(value.get(key), str):
                return value[key]
        return None
    if isinstance(value, str) and value:
        return value
    return None


def _as_seed(value: Any) -> int | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, str) and value.strip().isdigit():
        return int(value)
    return None


def run_info(run_dir: PathLike) -> dict[str, Any]:
    """``algo``, ``env`` and ``seed`` of a run.

    Each field comes from the first source that has it: ``summary.json``'s ``config`` (or its
    top level), then ``config.json`` (top level, or its ``config``), then the directory name
    ``<env>_<algo>_seed<seed>[_<stamp>]`` (``algo`` holds no ``_``; a leading ``dmc-`` or
    ``gym-`` in ``env`` becomes ``dmc:`` / ``gym:``, undoing the pipeline's default run name,
    so runs with and without JSON files group together). A value that is a mapping
    (e.g. ``env: {name: ...}``) gives its ``name``. Unknown fields are ``"unknown"`` (algo, env)
    or ``None`` (seed). Partially written JSON files are ignored.

    Args:
        run_dir: a run directory.

    Returns:
        ``{"algo": str, "env": str, "seed": int | None, "run_dir": Path}``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from mspp_torchrl.reporting import run_info
        >>> run = Path(tempfile.mkdtemp()) / "dmc-cartpole-balance_mspp_seed3_20261213-021500"
        >>> run.mkdir()
        >>> info = run_info(run)
        >>> info["algo"], info["env"], info["seed"]
        ('mspp', 'dmc:cartpole-balance', 3)
        >>> config = '{"algo": "dreamer", "env": "dmc:cartpole-balance"}'
        >>> _ = (run / "config.json").write_text(config)
        >>> info = run_info(run)
        >>> info["algo"], info["env"], info["seed"]
        ('dreamer', 'dmc:cartpole-balance', 3)
    """
    run_dir = Path(run_dir)
    sources: list[Mapping[str, Any]] = []
    summary = _read_json(run_dir / "summary.json")
    if isinstance(summary, Mapping):
        if isinstance(summary.get("config"), Mapping):
            sources.append(summary["config"])
        sources.append(summary)
    config = _read_json(run_dir / "config.json")
    if isinstance(config, Mapping):
        sources.append(config)
        if isinstance(config.get("config"), Mapping):
            sources.append(config["config"])
    match = _RUN_NAME.match(run_dir.resolve().name)
    if match:
        parsed = match.groupdict()
        # The pipeline writes the env's ":" as "-" in the name: undo it for the known suites.
        parsed["env"] = re.sub(r"^(dmc|gym)-", r"\1:", parsed["env"])
        sources.append(parsed)
    info: dict[str, Any] = {"algo": None, "env": None, "seed": None}
    for source in sources:
        if info["algo"] is None:
            info["algo"] = _as_name(source.get("algo"))
        if info["env"] is None:
            info["env"] = _as_name(source.get("env"))
        if info["seed"] is None:
            info["seed"] = _as_seed(source.get("seed"))
    info["algo"] = info["algo"] or "unknown"
    info["env"] = info["env"] or "unknown"
    info["run_dir"] = run_dir
    return info


# -- aggregation --------------------------------------------------------------------------------
def _clean_curve(frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Finite rows, one per step (rows logged twice at a step are averaged), sorted."""
    frame = frame[np.isfinite(frame["value"].to_numpy(dtype=np.float64))]
    grouped = frame.groupby("step", sort=True)["value"].mean()
    return grouped.index.to_numpy(dtype=np.float64), grouped.to_numpy(dtype=np.float64)


def _group_key(algo: str, env: str, single_env: bool) -> str:
    return algo if single_env else f"{algo} [{env}]"


def _resolve_grid(grid: int | Sequence[float] | np.ndarray | None, steps: list[np.ndarray]):
    if grid is None:
        return np.unique(np.concatenate(steps))
    if isinstance(grid, int | np.integer) and not isinstance(grid, bool):
        if grid < 2:
            raise ValueError(f"grid must be >= 2 points when an int, got {grid}")
        low = min(float(s[0]) for s in steps)
        high = max(float(s[-1]) for s in steps)
        return np.linspace(low, high, int(grid))
    points = np.asarray(grid, dtype=np.float64).reshape(-1)
    if points.size == 0 or not np.all(np.isfinite(points)):
        raise ValueError("grid must be None, an int, or a non-empty sequence of finite steps")
    return np.unique(points)


def aggregate_runs(
    run_dirs: Iterable[PathLike],
    *,
    name: str = EVAL_MEAN,
    grid: int | Sequence[float] | np.ndarray | None = None,
    labels: Sequence[str] | None = None,
) -> dict[str, pd.DataFrame]:
    """Mean and standard deviation of one scalar across seeds, per algorithm (and env).

    Runs are grouped by ``algo`` (from [`run_info`][mspp_torchrl.reporting.run_info]); when the
    runs cover more than one env, by algo and env. In each group every run's curve is linearly
    interpolated (``numpy.interp``) onto a common step grid, **only within that run's own step
    range** (no extrapolation: a run that stopped early does not count past its last step),
    then ``mean``, ``std`` and ``n`` are taken over the runs covering each grid point.

    ``std`` is the **population** standard deviation (``ddof=0``): two seeds at 1 and 3 give
    mean 2, std 1; a single run gives std 0. Rows logged twice at one step are averaged first
    and non-finite values are dropped. Runs without the scalar are left out.

    Args:
        run_dirs: run directories.
        name: the scalar to aggregate.
        grid: ``None`` (default): the union of the group's logged steps; an ``int`` ``k``:
            ``k`` evenly spaced steps from the group's first to its last logged step; or the
            steps themselves (sorted and deduplicated). Grid points that no run covers are
            dropped.
        labels: one group label per run directory (e.g. an ablation's variant names) instead
            of the algo; runs with the same label are aggregated together.

    Returns:
        ``{key: DataFrame(step, mean, std, n)}`` in sorted key order, where ``key`` is the algo
        (one env) or ``"<algo> [<env>]"`` (several envs), or the given label; ``step`` is
        float64, ``n`` int64. Empty if no run has the scalar.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl.record.loggers import CSVLogger
        >>> from mspp_torchrl.reporting import aggregate_runs
        >>> root = Path(tempfile.mkdtemp())
        >>> runs = []
        >>> for seed, values in [(0, [0.0, 2.0]), (1, [2.0, 4.0])]:
        ...     run = root / f"cartpole_mspp_seed{seed}_x"
        ...     logger = CSVLogger(exp_name="metrics", log_dir=str(run))
        ...     for step, value in zip([0, 100], values):
        ...         logger.log_scalar("eval/return_mean", value, step=step)
        ...     runs.append(run)
        >>> curve = aggregate_runs(runs, grid=[0, 50, 100])["mspp"]
        >>> curve.values.tolist()
        [[0.0, 1.0, 1.0, 2.0], [50.0, 2.0, 1.0, 2.0], [100.0, 3.0, 1.0, 2.0]]
    """
    run_dirs = list(run_dirs)
    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"labels must have one entry per run directory ({len(run_dirs)}), "
                         f"got {len(labels)}")
    runs = []
    for k, run_dir in enumerate(run_dirs):
        series = read_scalars(run_dir).get(name)
        if series is None:
            continue
        steps, values = _clean_curve(series)
        if steps.size == 0:
            continue
        info = run_info(run_dir)
        algo = info["algo"] if labels is None else labels[k]
        env = info["env"] if labels is None else ""
        runs.append((algo, env, steps, values))
    single_env = len({env for _, env, _, _ in runs}) <= 1
    groups: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for algo, env, steps, values in runs:
        groups.setdefault(_group_key(algo, env, single_env), []).append((steps, values))
    out = {}
    for key in sorted(groups):
        curves = groups[key]
        points = _resolve_grid(grid, [steps for steps, _ in curves])
        table = np.full((len(curves), points.size), np.nan)
        for row, (steps, values) in enumerate(curves):
            inside = (points >= steps[0]) & (points <= steps[-1])
            table[row, inside] = np.interp(points[inside], steps, values)
        n = np.sum(np.isfinite(table), axis=0)
        keep = n > 0
        table, points, n = table[:, keep], points[keep], n[keep]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(table, axis=0)
            std = np.nanstd(table, axis=0)  # population std (ddof=0)
        out[key] = pd.DataFrame(
            {"step": points, "mean": mean, "std": std, "n": n.astype(np.int64)}
        )
    return out
