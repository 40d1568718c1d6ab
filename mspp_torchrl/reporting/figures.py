"""Figures of runs (learning curves, the paper's Fig. 4, top-K shares), drawn on
matplotlib's Agg canvas without ``pyplot``."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mspp_torchrl.reporting.files import _atomic_path
from mspp_torchrl.reporting.scalars import (
    EVAL_MEAN,
    EVAL_STD,
    TOPK_PREFIX,
    TRAIN_RETURN,
    PathLike,
    _clean_curve,
    aggregate_runs,
    read_scalars,
    run_info,
)

__all__ = ["plot_learning_curve", "plot_runs", "plot_topk_shares"]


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


#: Reference policies' names in plot legends (the keys of ``references.json``).
_REFERENCE_LABELS = {"zero": "zero action", "random": "random actions",
                    "scripted": "scripted controller"}


def _steps_label(frame_skip: int | None) -> str:
    """The x-axis label: agent steps (decisions), and how they convert to simulator steps.

    Examples:
        >>> _steps_label(8)
        'agent steps (x frame skip 8 = simulator steps)'
        >>> _steps_label(None)
        'agent steps (frame skip unknown)'
    """
    if frame_skip is None:
        return "agent steps (frame skip unknown)"
    return f"agent steps (x frame skip {frame_skip} = simulator steps)"


def _run_json(run_dir: PathLike, name: str) -> dict[str, Any] | None:
    try:
        data = json.loads((Path(run_dir) / name).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _frame_skip(run_dir: PathLike) -> int | None:
    value = (_run_json(run_dir, "config.json") or {}).get("frame_skip")
    return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None


def _run_references(run_dir: PathLike) -> dict[str, float]:
    """The mean returns of the reference policies a run saved (``references.json``).

    Args:
        run_dir: a run directory.

    Returns:
        ``{label: mean return}`` (labels of ``_REFERENCE_LABELS``), empty when the run has no
        readable ``references.json``.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp())
        >>> _run_references(run)
        {}
        >>> _ = (run / "references.json").write_text(json.dumps(
        ...     {"policies": {"zero": {"mean": 772.1}, "random": {"mean": 258.3}}}))
        >>> _run_references(run)
        {'zero action': 772.1, 'random actions': 258.3}
    """
    policies = (_run_json(run_dir, "references.json") or {}).get("policies")
    if not isinstance(policies, dict):
        return {}
    return {_REFERENCE_LABELS.get(name, name): float(ref["mean"])
            for name, ref in policies.items() if isinstance(ref, dict) and "mean" in ref}


def _draw_references(ax: Any, references: dict[str, float]) -> None:
    for k, (ref, value) in enumerate(references.items()):
        ax.axhline(value, color="0.35", linewidth=1.0, linestyle=("--", ":", "-.")[k % 3],
                   label=f"{ref}: {value:.0f}")


def _style_axes(ax: Any, ylabel: str, frame_skip: int | None = None, *,
                simulator_axis: bool = False) -> None:
    ax.set_xlabel(_steps_label(frame_skip))
    if simulator_axis and frame_skip is not None:
        top = ax.secondary_xaxis("top", functions=(lambda x, f=frame_skip: x * f,
                                                   lambda x, f=frame_skip: x / f))
        top.set_xlabel("simulator steps")
        top.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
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
    running mean over 10 episodes. Either may be missing. The reference policies the run
    saved in ``references.json`` (zero action, random actions, the scripted controller where
    one exists) are dashed horizontal lines. x = agent steps (the CSVs' ``step``), with
    simulator steps (x ``frame_skip`` of ``config.json``) on the top axis.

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
    _draw_references(ax, _run_references(run_dir))
    _style_axes(ax, "episode return", _frame_skip(run_dir), simulator_axis=True)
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
    number of runs. x = agent steps (the label gives the runs' frame skip when they share one).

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
    _draw_references(ax, references or {})
    skips = {_frame_skip(d) for d in run_dirs}
    _style_axes(ax, name, skips.pop() if len(skips) == 1 else None)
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
        skips = {_frame_skip(d) for d in with_topk}
        _style_axes(ax, "top-K share", skips.pop() if len(skips) == 1 else None)
        ax.set_ylim(-0.02, 1.02)
        if len(with_topk) == 1:
            ax.set_title(f"top-K share per agent: {_run_title(with_topk[0])}")
        else:
            ax.set_title(f"top-K share per agent: {key} (mean ± std over runs)")
        ax.legend(loc="best", fontsize="small")
    return _save_figure(fig, path)
