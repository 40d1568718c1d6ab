"""Reading, aggregating and plotting training runs; evaluation videos.

A run directory, as written by the training pipeline, looks like::

    <run_dir>/                       e.g. runs/cartpole-balance_mspp_seed0_20261213-021500
        config.json | config.yaml    written at start
        summary.json                 {"config": {"algo": ..., "env": ..., "seed": ...}, ...}
        metrics/scalars/<name>.csv   TorchRL CSVLogger(exp_name="metrics", log_dir=run_dir):
                                     rows "step,value", no header; "eval/return_mean" lives in
                                     metrics/scalars/eval/return_mean.csv

Scalars used here: ``train/episode_return``, ``eval/return_mean``, ``eval/return_std`` and, for
MSPP, ``plan/topk_share_<i>`` (the share of the planner's top-K candidates proposed by agent
``i``). Steps are environment steps.

* [`read_scalars`][mspp_torchrl.reporting.read_scalars] and
  [`run_info`][mspp_torchrl.reporting.run_info] read one run;
* [`plot_learning_curve`][mspp_torchrl.reporting.plot_learning_curve] plots one run;
* [`aggregate_runs`][mspp_torchrl.reporting.aggregate_runs] and
  [`plot_runs`][mspp_torchrl.reporting.plot_runs] give the paper's Fig. 4: mean +- std over
  seeds, one line per algorithm;
* [`plot_topk_shares`][mspp_torchrl.reporting.plot_topk_shares] plots the per-agent top-K
  shares of MSPP runs;
* [`render_frame`][mspp_torchrl.reporting.render_frame] and
  [`write_video`][mspp_torchrl.reporting.write_video] make evaluation videos, also of state
  envs.

Every file is written atomically (a temporary file in the same folder, then ``os.replace``), so
a reader polling the path never sees half a PNG or mp4. Figures are drawn with matplotlib's Agg
canvas directly; ``pyplot`` and the global backend are not touched.
"""

from __future__ import annotations

import contextlib
import json
import math
import numbers
import os
import re
import uuid
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

__all__ = [
    "aggregate_runs",
    "find_scalars_dir",
    "plot_learning_curve",
    "plot_runs",
    "plot_topk_shares",
    "read_scalars",
    "render_frame",
    "run_info",
    "write_video",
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


# -- files --------------------------------------------------------------------------------------
@contextlib.contextmanager
def _atomic_path(path: Path, *, overwrite: bool = True) -> Iterator[Path]:
    """Yields a temporary path next to ``path`` (same suffix); moves it to ``path`` on success.

    With ``overwrite=False`` the final move fails with ``FileExistsError`` if ``path`` exists by
    then (``os.link`` where the file system supports it, so no race with another writer).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    # Not tempfile.mkstemp: its 0600 mode would stay on the final file. The writer creates
    # this (unique) name with the usual umask-based permissions.
    tmp = path.parent / f".{path.stem}.{os.getpid()}-{uuid.uuid4().hex[:12]}.tmp{path.suffix}"
    try:
        yield tmp
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise FileExistsError(
                    f"path {str(path)!r} already exists; pass overwrite=True to replace it"
                ) from None
            except OSError:  # no hard links here: check, then replace
                if path.exists():
                    raise FileExistsError(
                        f"path {str(path)!r} already exists; pass overwrite=True to replace it"
                    ) from None
                os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _new_figure(nrows: int = 1, *, width: float = 7.0, height: float = 4.5):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, 1, squeeze=False)[:, 0]
    return fig, list(axes)


def _save_figure(fig: Any, path: PathLike) -> Path:
    path = Path(path)
    with _atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path


def _style_axes(ax: Any, ylabel: str) -> None:
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))


def _run_title(run_dir: PathLike) -> str:
    info = run_info(run_dir)
    seed = "" if info["seed"] is None else f", seed {info['seed']}"
    return f"{info['algo']} on {info['env']}{seed}"


# -- plots --------------------------------------------------------------------------------------
def plot_learning_curve(run_dir: PathLike, path: PathLike | None = None) -> Path:
    """Plots one run: evaluation return mean +- std and training episode returns.

    Evaluation (``eval/return_mean``, with a +- ``eval/return_std`` band when logged) is a line
    with markers; training episode returns (``train/episode_return``) are faint dots with a
    running mean over 10 episodes. Either may be missing. x = environment steps.

    Args:
        run_dir: a run directory.
        path: where to write the PNG; default ``run_dir/learning_curve.png``. Written
            atomically; an existing file is replaced.

    Returns:
        ``path``.

    Raises:
        FileNotFoundError: ``run_dir`` is not a directory.
        ValueError: the run has neither ``eval/return_mean`` nor ``train/episode_return``
            rows.

    Examples:
        >>> import tempfile
        >>> from torchrl.record.loggers import CSVLogger
        >>> from mspp_torchrl.reporting import plot_learning_curve
        >>> run = tempfile.mkdtemp()
        >>> logger = CSVLogger(exp_name="metrics", log_dir=run)
        >>> for step in range(0, 5000, 1000):
        ...     logger.log_scalar("train/episode_return", step / 100, step=step)
        >>> plot_learning_curve(run).name
        'learning_curve.png'
    """
    scalars = read_scalars(run_dir)
    train = scalars.get(TRAIN_RETURN)
    evals = scalars.get(EVAL_MEAN)
    train = train if train is not None and len(train) else None
    evals = evals if evals is not None and len(evals) else None
    if train is None and evals is None:
        raise ValueError(
            f"run_dir {str(run_dir)!r} has no {TRAIN_RETURN!r} or {EVAL_MEAN!r} rows to plot"
            f" (scalars: {sorted(scalars) or 'none'})"
        )
    path = Path(run_dir) / "learning_curve.png" if path is None else Path(path)
    fig, (ax,) = _new_figure()
    if train is not None:
        steps, values = train["step"].to_numpy(), train["value"].to_numpy()
        ax.plot(steps, values, ".", color="tab:gray", alpha=0.35, markersize=4,
                label="train episode return")
        if len(values) >= 3:
            smooth = pd.Series(values).rolling(10, min_periods=1).mean().to_numpy()
            ax.plot(steps, smooth, "-", color="tab:gray", linewidth=1.2,
                    label="train (running mean, 10 episodes)")
    if evals is not None:
        steps, mean = _clean_curve(evals)
        ax.plot(steps, mean, "o-", color="tab:blue", markersize=3, label="eval return (mean)")
        std_frame = scalars.get(EVAL_STD)
        if std_frame is not None and len(std_frame):
            std_steps, std = _clean_curve(std_frame)
            common, i_mean, i_std = np.intersect1d(steps, std_steps, return_indices=True)
            if common.size:
                ax.fill_between(common, mean[i_mean] - std[i_std], mean[i_mean] + std[i_std],
                                color="tab:blue", alpha=0.2, label="eval ± std")
    _style_axes(ax, "episode return")
    ax.set_title(_run_title(run_dir))
    ax.legend(loc="best", fontsize="small")
    return _save_figure(fig, path)


def _aggregate_or_raise(run_dirs: Sequence[PathLike], name: str, grid: Any,
                        labels: Sequence[str] | None = None) -> dict:
    curves = aggregate_runs(run_dirs, name=name, grid=grid, labels=labels)
    if not curves:
        available = sorted({k for d in run_dirs for k in read_scalars(d)})
        raise ValueError(
            f"none of the {len(run_dirs)} run(s) has rows for scalar {name!r}"
            f" (scalars found: {', '.join(available) or 'none'})"
        )
    return curves


def plot_runs(
    run_dirs: Iterable[PathLike],
    path: PathLike,
    *,
    name: str = EVAL_MEAN,
    title: str | None = None,
    grid: int | Sequence[float] | np.ndarray | None = None,
    labels: Sequence[str] | None = None,
    references: dict[str, float] | None = None,
) -> Path:
    """Plots several runs as in the paper's Fig. 4: one line per algorithm, mean +- std band.

    Curves come from [`aggregate_runs`][mspp_torchrl.reporting.aggregate_runs] (population
    std across seeds; see there for grouping and the grid). The legend gives each line's
    number of runs. x = environment steps.

    Args:
        run_dirs: run directories.
        path: where to write the PNG (atomically; an existing file is replaced).
        name: the scalar to plot.
        title: the figure title; default: the env name when all runs share one env, else
            ``name``.
        grid: passed to ``aggregate_runs``.
        labels: passed to ``aggregate_runs`` (one line per label instead of per algo).
        references: reference policies' returns on the same evaluation episodes (e.g.
            ``{"zero action": 750.0}``), drawn as dashed horizontal lines.

    Returns:
        ``path``.

    Raises:
        FileNotFoundError: a run directory does not exist.
        ValueError: no run directories, or none has rows for ``name``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl.record.loggers import CSVLogger
        >>> from mspp_torchrl.reporting import plot_runs
        >>> root = Path(tempfile.mkdtemp())
        >>> for algo in ["mspp", "dreamer"]:
        ...     for seed in range(2):
        ...         run = root / f"cartpole_{algo}_seed{seed}_x"
        ...         logger = CSVLogger(exp_name="metrics", log_dir=str(run))
        ...         for step in range(0, 3000, 1000):
        ...             logger.log_scalar("eval/return_mean", step / 10 + seed, step=step)
        >>> plot_runs(sorted(root.iterdir()), root / "fig4.png").name
        'fig4.png'
    """
    run_dirs = list(run_dirs)
    if not run_dirs:
        raise ValueError("run_dirs is empty")
    curves = _aggregate_or_raise(run_dirs, name, grid, labels)
    envs = sorted({run_info(d)["env"] for d in run_dirs if name in read_scalars(d)})
    fig, (ax,) = _new_figure()
    for key, curve in curves.items():
        steps, mean, std = (curve[c].to_numpy() for c in ("step", "mean", "std"))
        (line,) = ax.plot(steps, mean, "-", linewidth=1.6,
                          label=f"{key} (n={int(curve['n'].max())})")
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2,
                        linewidth=0)
    for k, (ref, value) in enumerate((references or {}).items()):
        ax.axhline(value, color="0.35", linewidth=1.0, linestyle=("--", ":", "-.")[k % 3],
                   label=f"{ref}: {value:.0f}")
    _style_axes(ax, name)
    ax.set_title(title if title is not None else (envs[0] if len(envs) == 1 else name))
    ax.legend(loc="best", fontsize="small")
    return _save_figure(fig, path)


def _topk_names(names: Iterable[str]) -> list[str]:
    found = [n for n in names if n.startswith(TOPK_PREFIX) and n[len(TOPK_PREFIX):].isdigit()]
    return sorted(found, key=lambda n: int(n[len(TOPK_PREFIX):]))


def plot_topk_shares(run_dirs: PathLike | Iterable[PathLike], path: PathLike) -> Path:
    """Plots each pruning agent's share of the planner's top-K candidates over training.

    Reads the ``plan/topk_share_<i>`` series of MSPP runs, ``<i>`` being the agent's integer
    id (the pipeline uses its repeat ``i``); agents in numeric order. One run:
    one line per agent. Several runs: mean +- std across runs per agent, as in
    [`aggregate_runs`][mspp_torchrl.reporting.aggregate_runs], one panel per algo/env group
    that has such series. Runs without them (e.g. baselines) are ignored.

    Args:
        run_dirs: a run directory or several.
        path: where to write the PNG (atomically; an existing file is replaced).

    Returns:
        ``path``.

    Raises:
        FileNotFoundError: a run directory does not exist.
        ValueError: no run has a ``plan/topk_share_<i>`` series.

    Examples:
        >>> import tempfile
        >>> from torchrl.record.loggers import CSVLogger
        >>> from mspp_torchrl.reporting import plot_topk_shares
        >>> run = tempfile.mkdtemp()
        >>> logger = CSVLogger(exp_name="metrics", log_dir=run)
        >>> for step in range(0, 5000, 1000):
        ...     logger.log_scalar("plan/topk_share_0", 0.5 + step / 20000, step=step)
        ...     logger.log_scalar("plan/topk_share_1", 0.5 - step / 20000, step=step)
        >>> plot_topk_shares(run, f"{run}/topk.png").name
        'topk.png'
    """
    if isinstance(run_dirs, str | os.PathLike):
        run_dirs = [run_dirs]
    run_dirs = [Path(d) for d in run_dirs]
    with_topk = [d for d in run_dirs if _topk_names(read_scalars(d))]
    if not with_topk:
        raise ValueError(
            f"none of the {len(run_dirs)} run(s) has {TOPK_PREFIX}<i> series (MSPP runs only)"
        )
    agents = _topk_names({n for d in with_topk for n in read_scalars(d)})
    per_agent = {a: aggregate_runs(with_topk, name=a) for a in agents}
    keys = sorted({k for curves in per_agent.values() for k in curves})
    fig, axes = _new_figure(len(keys), height=3.8)
    for ax, key in zip(axes, keys):
        for agent in agents:
            curve = per_agent[agent].get(key)
            if curve is None:
                continue
            steps, mean, std = (curve[c].to_numpy() for c in ("step", "mean", "std"))
            (line,) = ax.plot(steps, mean, "-", linewidth=1.4,
                              label=f"agent i={agent[len(TOPK_PREFIX):]}")
            if len(with_topk) > 1:
                ax.fill_between(steps, mean - std, mean + std, color=line.get_color(),
                                alpha=0.2, linewidth=0)
        _style_axes(ax, "top-K share")
        ax.set_ylim(-0.02, 1.02)
        if len(with_topk) == 1:
            ax.set_title(f"top-K share per agent: {_run_title(with_topk[0])}")
        else:
            ax.set_title(f"top-K share per agent: {key} (mean ± std over runs)")
        ax.legend(loc="best", fontsize="small")
    return _save_figure(fig, path)


# -- video --------------------------------------------------------------------------------------
def write_video(
    frames: torch.Tensor | np.ndarray,
    path: PathLike,
    fps: float = 30,
    *,
    overwrite: bool = False,
) -> Path:
    """Writes uint8 RGB frames to an mp4 file (H.264 through imageio-ffmpeg).

    Frames are ``[T, 3, H, W]`` (TorchRL's ``pixels`` layout) or ``[T, H, W, 3]``; a shape
    that fits both (``[T, 3, H, 3]``) is read as ``[T, 3, H, W]``. Frames are encoded at their
    own size (``macro_block_size=1``, so 64 x 64 stays 64 x 64); an odd height or width is
    padded by repeating the last row or column, as the yuv420p pixel format needs even sizes.
    The file is written to a temporary name next to ``path`` and moved there when complete.

    Args:
        frames: a ``torch.Tensor`` or ``numpy.ndarray`` of dtype uint8, ``T >= 1`` frames.
        path: the mp4 file to write; its folder is created if needed.
        fps: frames per second, > 0.
        overwrite: replace ``path`` if it exists. If ``False`` (default) an existing file is
            never touched.

    Returns:
        ``path``.

    Raises:
        ValueError: ``frames`` is not a uint8 tensor/array of one of the shapes above, or
            ``fps`` is not a positive number.
        FileExistsError: ``path`` exists and ``overwrite`` is ``False``.

    Examples:
        >>> import tempfile, torch, imageio.v2 as imageio
        >>> from mspp_torchrl.reporting import write_video
        >>> frames = torch.zeros(4, 3, 64, 64, dtype=torch.uint8)
        >>> frames[:, 0] = torch.arange(4, dtype=torch.uint8).mul(60)[:, None, None]
        >>> path = write_video(frames, tempfile.mkdtemp() + "/episode.mp4", fps=10)
        >>> len(imageio.mimread(path)), imageio.mimread(path)[0].shape
        (4, (64, 64, 3))
    """
    if isinstance(frames, torch.Tensor):
        if frames.dtype != torch.uint8:
            raise ValueError(f"frames must have dtype uint8, got torch tensor of {frames.dtype}")
        array = frames.detach().cpu().numpy()
    elif isinstance(frames, np.ndarray):
        if frames.dtype != np.uint8:
            raise ValueError(f"frames must have dtype uint8, got numpy array of {frames.dtype}")
        array = frames
    else:
        raise ValueError(
            f"frames must be a torch.Tensor or numpy.ndarray, got {type(frames).__name__}"
        )
    shape = tuple(array.shape)
    if array.ndim != 4 or 3 not in (shape[1], shape[3]) or 0 in shape:
        raise ValueError(
            f"frames must have shape [T, 3, H, W] or [T, H, W, 3] with T, H, W >= 1, got {shape}"
        )
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not fps > 0:
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    if shape[1] == 3:
        array = array.transpose(0, 2, 3, 1)
    pad_h, pad_w = array.shape[1] % 2, array.shape[2] % 2
    if pad_h or pad_w:
        array = np.pad(array, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    array = np.ascontiguousarray(array)
    path = Path(path)
    if not overwrite and path.exists():
        raise FileExistsError(
            f"path {str(path)!r} already exists; pass overwrite=True to replace it"
        )
    import imageio.v2 as imageio

    with _atomic_path(path, overwrite=overwrite) as tmp:
        writer = imageio.get_writer(
            tmp, format="FFMPEG", mode="I", fps=float(fps), codec="libx264",
            pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error",
        )
        try:
            for frame in array:
                writer.append_data(frame)
        finally:
            writer.close()
    return path


def render_frame(env: Any, *, size: int = 64) -> torch.Tensor:
    """Renders the current state of an env made by ``make_env``, for evaluation videos.

    Works for state and pixel envs (a pixel env's observed frames are not affected): DMC
    tasks render through physics camera 0, Gymnasium MuJoCo tasks through the env's default
    camera with their own MuJoCo renderer, i.e. the views pixel observations use. Renderers
    are created on first use and freed when the env is closed. The simulation is not stepped.

    Args:
        env: an env from [`make_env`][mspp_torchrl.envs.make_env] (a ``TransformedEnv``, also
            nested, or its base env).
        size: height and width in pixels (an integer >= 16).

    Returns:
        uint8 tensor ``[3, size, size]`` (channels first, like ``pixels``).

    Raises:
        TypeError: ``env`` was not made by ``make_env``.
        ValueError: invalid ``size``.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> from mspp_torchrl.reporting import render_frame
        >>> env = make_env("dmc:cartpole-balance", seed=0)
        >>> _ = env.reset()
        >>> frame = render_frame(env)
        >>> frame.dtype, tuple(frame.shape)
        (torch.uint8, (3, 64, 64))
        >>> env.close()
    """
    base = env
    for _ in range(32):  # unwrap TransformedEnv(TransformedEnv(...)) chains
        inner = getattr(base, "base_env", None)
        if inner is None or inner is base:
            break
        base = inner
    render = getattr(base, "render_rgb", None)
    if not callable(render):
        raise TypeError(
            f"env must be made by mspp_torchrl.envs.make_env, got {type(env).__name__}"
            f" (base env {type(base).__name__} has no render_rgb)"
        )
    frame = np.asarray(render(size))
    if frame.shape != (size, size, 3) or frame.dtype != np.uint8:
        raise RuntimeError(f"render_rgb returned {frame.dtype} {frame.shape}, expected uint8 "
                           f"({size}, {size}, 3)")
    return torch.from_numpy(np.ascontiguousarray(frame.transpose(2, 0, 1)))
