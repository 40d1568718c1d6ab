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
    "ADDED_FIELDS",
    "EVAL_MEAN",
    "EVAL_STD",
    "NOT_GROUPED",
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

#: Config fields that never split runs into groups: bookkeeping (where and how a run was run, and
#: how often it was evaluated or saved), not what was trained. Every other field of a run's
#: config (``summary.json``'s, else ``config.json``) does, but for the fields its algo does not
#: read (``repeats`` of a dreamer run, ``dreamer_repeat`` of an mspp run, both for planet); a
#: field the run's config lacks (made before it existed) counts as ``ADDED_FIELDS`` says.
NOT_GROUPED = frozenset({
    "seed", "name", "runs_root", "resume", "stop_after_episodes", "progress", "num_threads",
    "device", "logger", "video", "video_size", "checkpoint_every", "eval_every",
    "eval_episodes", "compile", "deterministic", "collector", "num_workers", "envs_per_worker",
    "ray_address",
})
# Shown first in a group's label, in this order, when they tell groups apart.
_FIRST_FIELDS = ("preset", "frame_skip", "total_env_steps", "from_pixels")
# What a group's description always states (the rest of the config is what the preset sets).
_DESCRIBED = ("preset", "frame_skip", "total_env_steps")
_MISSING = "?"
#: Config fields added after runs were committed, with the value every run made before them ran
#: with (their config has no entry); a run's own entry wins. Each is the field's default in every
#: preset (``tests/test_reporting.py`` checks it against the config).
ADDED_FIELDS = {"overlap_collection": False, "dreamer_repeat": 1}
# Fields an algorithm does not read: they never split its runs or name its groups.
_NOT_READ_BY = {"mspp": {"dreamer_repeat"}, "dreamer": {"repeats"},
                "planet": {"repeats", "dreamer_repeat"}}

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


def _run_config(run_dir: Path) -> dict[str, Any]:
    """A run's config: ``summary.json``'s (the last session's), else ``config.json``."""
    for name in ("summary.json", "config.json"):
        data = _read_json(run_dir / name)
        if isinstance(data, Mapping):
            config = data.get("config") if isinstance(data.get("config"), Mapping) else data
            if name == "config.json" or config is not data:
                return dict(config)
    return {}


def _show(value: Any) -> str:
    """A config value as on the ``mspp-train`` command line (``true``, ``[1,2]``, ``debug``)."""
    if isinstance(value, str):
        return value
    return json.dumps(value, separators=(",", ":"))


def _frozen(value: Any) -> Any:
    return json.dumps(value, sort_keys=True) if isinstance(value, list | dict) else value


def _group_runs(run_dirs: Sequence[PathLike]) -> list[dict[str, Any]]:
    """Runs grouped by algo, env and every config field outside `NOT_GROUPED`, with labels.

    Returns one ``{"label", "algo", "env", "runs", "seeds", "index", "fields", "settings"}`` per
    group, in first-seen order (``index``: the positions of its runs in ``run_dirs``;
    ``fields``: the config fields that tell it from the other groups, its label;
    ``settings``: its ``preset``, ``frame_skip`` and ``total_env_steps``, ``"?"`` where a run
    has no config).
    """
    entries = []
    for run_dir in run_dirs:
        info = run_info(run_dir)
        config = _run_config(Path(run_dir))
        if config:  # a field added after the run was made: the value it ran with
            config = {**config, **{k: v for k, v in ADDED_FIELDS.items() if k not in config}}
        config = {k: v for k, v in config.items()
                  if k not in NOT_GROUPED and k not in ("algo", "env")
                  and k not in _NOT_READ_BY.get(info["algo"], ())}
        entries.append((Path(run_dir), info, config))
    order: list[str] = []  # field names, first-seen order, the usual ones first
    for _, _, config in entries:
        order += [k for k in config if k not in order]
    order = [k for k in _FIRST_FIELDS if k in order] + [k for k in order if k not in _FIRST_FIELDS]
    groups: dict[tuple, dict[str, Any]] = {}
    for i, (run_dir, info, config) in enumerate(entries):
        values = tuple(_frozen(config.get(k, _MISSING)) for k in order)
        group = groups.setdefault((info["algo"], info["env"], values), {
            "algo": info["algo"], "env": info["env"], "runs": [], "seeds": [], "index": [],
            "values": dict(zip(order, (config.get(k, _MISSING) for k in order))),
        })
        group["runs"].append(run_dir)
        group["seeds"].append(info["seed"])
        group["index"].append(i)
    found = list(groups.values())
    # The fields that tell groups apart; those that only follow the preset (one value per
    # preset among these groups) are said by the preset alone.
    def reads(g: dict[str, Any], key: str) -> bool:
        return key not in _NOT_READ_BY.get(g["algo"], ())

    differ = [k for k in order
              if len({_frozen(g["values"][k]) for g in found if reads(g, k)}) > 1]
    if "preset" in differ:
        def follows_preset(key: str) -> bool:
            per_preset: dict[Any, set] = {}
            for g in found:
                if reads(g, key):
                    per_preset.setdefault(_frozen(g["values"]["preset"]), set()).add(
                        _frozen(g["values"][key]))
            return all(len(v) == 1 for v in per_preset.values())

        differ = ["preset", *(k for k in differ if k != "preset" and not follows_preset(k))]
    single_env = len({g["env"] for g in found}) <= 1
    for g in found:
        g["fields"] = {k: g["values"][k] for k in differ if reads(g, k)}
        g["settings"] = {k: g["values"].get(k, _MISSING) for k in _DESCRIBED}
        label = _group_key(g["algo"], g["env"], single_env)
        g["label"] = ", ".join([label, *(f"{k}={_show(v)}" for k, v in g["fields"].items())])
        del g["values"]
    seen: dict[str, int] = {}
    for g in found:  # labels stay unique (e.g. a field some runs lack, shown as "?")
        seen[g["label"]] = seen.get(g["label"], 0) + 1
        if seen[g["label"]] > 1:
            g["label"] += f" #{seen[g['label']]}"
    return found


def _describe(label: str, curve: pd.DataFrame) -> str:
    runs, seeds = curve.attrs["runs"], curve.attrs["seeds"]
    seen = ", ".join("?" if s is None else str(s) for s in seeds)
    settings = ", ".join(f"{k}={_show(v)}" for k, v in curve.attrs["settings"].items())
    return (f"{label}: {len(runs)} run{'s' if len(runs) != 1 else ''} "
            f"(seed{'s' if len(seeds) != 1 else ''} {seen}); {settings}")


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
    """Mean and standard deviation of one scalar across seeds, per group of comparable runs.

    Runs are grouped by everything that makes them comparable: ``algo`` and ``env`` (from
    [`run_info`][mspp_torchrl.reporting.run_info]) and every field of their config
    (``summary.json``'s, else ``config.json``) but the bookkeeping ones of
    ``mspp_torchrl.reporting.scalars.NOT_GROUPED`` (seed, name, device, ...) and those the
    run's algo does not read (``repeats`` of a dreamer run, ``dreamer_repeat`` of an mspp
    run; a field older runs lack counts as its ``ADDED_FIELDS`` value): runs
    that differ only in their seed form one group, a ``preset=debug`` run never joins a
    ``preset=cpu`` one, nor a run with another ``frame_skip`` or ``total_env_steps``. A
    group's key is its algo (``"<algo> [<env>]"`` when the runs cover several envs), then the
    fields that tell it from the other groups, e.g. ``"mspp, preset=debug"`` (fields that only
    follow the preset are not repeated). Runs without a config group by algo and env alone.
    In each group every run's curve is linearly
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
            of the grouping above; runs with the same label are aggregated together.

    Returns:
        ``{key: DataFrame(step, mean, std, n)}`` in sorted key order, where ``key`` is the
        group's label (above) or the given label; ``step`` is float64, ``n`` int64. Each
        frame's ``attrs`` say what was grouped: ``runs`` (the run directories with rows for
        ``name``), ``seeds``, ``fields`` (the config fields in the label), ``settings`` (the
        group's ``preset``, ``frame_skip`` and ``total_env_steps``; ``"?"`` without a config)
        and ``description``, one line such as ``"mspp, preset=debug: 2 runs (seeds 0, 1);
        preset=debug, frame_skip=8, total_env_steps=250"``. Empty if no run has the scalar.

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
        >>> for run, preset in zip(runs, ["debug", "cpu"]):  # two presets: never one curve
        ...     _ = (run / "config.json").write_text(json.dumps(
        ...         {"algo": "mspp", "preset": preset, "seed": 0, "frame_skip": 8}))
        >>> curves = aggregate_runs(runs)
        >>> sorted(curves)
        ['mspp, preset=cpu', 'mspp, preset=debug']
        >>> curves["mspp, preset=debug"].attrs["description"]
        'mspp, preset=debug: 1 run (seed 0); preset=debug, frame_skip=8, total_env_steps=?'
    """
    run_dirs = list(run_dirs)
    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"labels must have one entry per run directory ({len(run_dirs)}), "
                         f"got {len(labels)}")
    # The runs with rows for the scalar, then their groups (the grouping is of what is plotted).
    kept_dirs, kept_curves, kept_labels = [], [], []
    for k, run_dir in enumerate(run_dirs):
        series = read_scalars(run_dir).get(name)
        if series is None:
            continue
        steps, values = _clean_curve(series)
        if steps.size == 0:
            continue
        kept_dirs.append(Path(run_dir))
        kept_curves.append((steps, values))
        kept_labels.append(None if labels is None else labels[k])
    if labels is None:
        found = _group_runs(kept_dirs)
    else:  # one group per label, in first-seen order
        by_label: dict[str, dict[str, Any]] = {}
        for i, (label, run_dir) in enumerate(zip(kept_labels, kept_dirs)):
            group = by_label.setdefault(label, {"label": label, "runs": [], "seeds": [],
                                                "index": [], "fields": {}, "settings": {}})
            group["runs"].append(run_dir)
            group["seeds"].append(run_info(run_dir)["seed"])
            group["index"].append(i)
        found = list(by_label.values())
    groups = {group["label"]: [kept_curves[i] for i in group["index"]] for group in found}
    members = {group["label"]: group for group in found}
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
        kept = members[key]
        out[key].attrs = {"runs": kept["runs"], "seeds": kept["seeds"],
                          "fields": kept["fields"], "settings": kept["settings"]}
        out[key].attrs["description"] = _describe(key, out[key])
    return out
