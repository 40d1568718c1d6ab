"""A study archive: each run's evaluation curve, top-K shares and what a report reads of it.

Run directories (checkpoints, replay, every scalar) are too large to commit; a study keeps three
small files beside its report instead:

* ``curves.csv``: every evaluation of every run, rows ``variant,seed,step,mean,std`` (returns
  to 3 decimals; the header is ``CURVES_HEADER``);
* ``runs.json``: ``{"runs": {label: entry}}``, one entry per run with whatever the report reads
  beside the curve (status, final return, wall time, commit, machine, ...). The entries are
  the caller's: this module only keeps them;
* ``topk_shares.csv``: MSPP runs' ``plan/topk_share_<i>`` series (each pruning agent's share
  of the planner's top-K candidates), rows ``variant,seed,agent,step,share`` (``TOPK_HEADER``).

A run whose directory is gone comes back as a directory that ``read_scalars``,
``aggregate_runs`` and ``plot_topk_shares`` read (`restore_run`: its curve and top-K series as
CSVLogger scalars and the entry's ``config``), so a report mixes runs on this machine with runs
made elsewhere. `write_archive` adds or replaces the given runs and keeps every other run the
files hold; they are read again under `archive_lock` just before they are written, and each is
written atomically (curves, then top-K shares, then ``runs.json``). A report that reads the
archive, computes and writes holds `archive_lock` around all of it (the lock is reentrant).

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> out = Path(tempfile.mkdtemp())
    >>> write_archive(out, {"mspp_seed0": {"status": "finished"}},
    ...               [curve_row("mspp", 0, 1000, 512.25, 3.5)])
    >>> print((out / CURVES).read_text(), end="")
    variant,seed,step,eval_return_mean,eval_return_std
    mspp,0,1000,512.250,3.500
    >>> write_archive(out, {"mspp_seed1": {"status": "finished"}},
    ...               [curve_row("mspp", 1, 1000, 600.0, 1.0)])
    >>> sorted(read_archive(out)), list(read_curves(out))
    (['mspp_seed0', 'mspp_seed1'], ['mspp_seed1', 'mspp_seed0'])
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pandas as pd
from torchrl.record.loggers import CSVLogger

from mspp_torchrl.reporting.figures import _topk_names
from mspp_torchrl.reporting.files import _atomic_path
from mspp_torchrl.reporting.scalars import EVAL_MEAN, EVAL_STD, TOPK_PREFIX, PathLike

ARCHIVE = "runs.json"
CURVES = "curves.csv"
CURVES_HEADER = "variant,seed,step,eval_return_mean,eval_return_std"
TOPK = "topk_shares.csv"
TOPK_HEADER = "variant,seed,agent,step,share"
#: Per thread: ``{folder: depth}`` of the `archive_lock` s it holds (the lock is reentrant).
_HELD = threading.local()


@contextlib.contextmanager
def archive_lock(out_dir: PathLike) -> Iterator[None]:
    """Holds an exclusive lock on the folder ``out_dir`` (``flock`` on the directory itself, so
    no lock file is left): two reports of one study, written by two commands (or threads) at
    once, take turns instead of each writing the archive without the other's runs.

    Reentrant in one thread (`write_archive` takes it inside a caller's ``with``), released on
    exit and on an exception. It serialises processes on one machine; on a network file
    system shared by several machines ``flock`` may lock only locally.

    Args:
        out_dir: the study's folder (created if missing).

    Examples:
        >>> import tempfile
        >>> out = tempfile.mkdtemp()
        >>> with archive_lock(out):  # a read-modify-write of one's own, then the archive's
        ...     runs = read_archive(out)
        ...     runs["mspp_seed0"] = {"status": "finished"}
        ...     write_archive(out, runs, [])
        >>> read_archive(out)
        {'mspp_seed0': {'status': 'finished'}}
    """
    import fcntl  # here, not at import: the package imports on systems without it

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    key = str(out_dir.resolve())
    held = _HELD.__dict__.setdefault("depth", {})
    if held.get(key):  # this thread holds it already: a second flock would wait for itself
        held[key] += 1
        try:
            yield
        finally:
            held[key] -= 1
        return
    fd = os.open(out_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        held[key] = 1
        try:
            yield
        finally:
            del held[key]
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def read_archive(out_dir: PathLike) -> dict[str, dict]:
    """``{label: entry}`` from ``<out_dir>/runs.json`` (empty when there is none).

    Args:
        out_dir: the study's folder.

    Examples:
        >>> import tempfile
        >>> out = tempfile.mkdtemp()
        >>> read_archive(out)
        {}
        >>> write_archive(out, {"dreamer_seed1": {"status": "finished"}}, [])
        >>> read_archive(out)
        {'dreamer_seed1': {'status': 'finished'}}

    Raises:
        ValueError: the file is not an archive (not JSON, or without a ``runs`` mapping); the
            message names it.
    """
    path = Path(out_dir) / ARCHIVE
    if not path.is_file():
        return {}
    try:
        return dict(json.loads(path.read_text())["runs"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a study archive ({err!r}); restore it (e.g. from git) "
                         "or move it aside") from None


def _read_rows(path: Path, float_columns: tuple[str, ...]) -> dict[str, pd.DataFrame]:
    """``{"<variant>_seed<seed>": rows}`` of an archive CSV, in file order."""
    if not path.is_file() or not path.read_text().strip():
        return {}
    frame = pd.read_csv(path, dtype={"variant": str}, keep_default_na=False,
                        na_values={c: ["nan"] for c in float_columns},
                        float_precision="round_trip")  # a share written with repr reads back
    return {f"{variant}_seed{seed}": rows.reset_index(drop=True)
            for (variant, seed), rows in frame.groupby(["variant", "seed"], sort=False)}


def read_curves(out_dir: PathLike) -> dict[str, pd.DataFrame]:
    """``{"<variant>_seed<seed>": rows}`` of ``<out_dir>/curves.csv``, in file order (its five
    columns; a variant such as ``None`` stays a string; empty when there is no file).

    Args:
        out_dir: the study's folder.

    Examples:
        >>> import tempfile
        >>> out = tempfile.mkdtemp()
        >>> write_archive(out, {}, [curve_row("None", 3, 500, 1.0, float("nan"))])
        >>> rows = read_curves(out)["None_seed3"]
        >>> rows["variant"][0], int(rows["step"][0]), float(rows["eval_return_std"][0])
        ('None', 500, nan)
    """
    return _read_rows(Path(out_dir) / CURVES, ("eval_return_mean", "eval_return_std"))


def read_topk(out_dir: PathLike) -> dict[str, pd.DataFrame]:
    """``{"<variant>_seed<seed>": rows}`` of ``<out_dir>/topk_shares.csv`` (columns ``variant,
    seed, agent, step, share``; empty when there is no file).

    Args:
        out_dir: the study's folder.

    Examples:
        >>> import pandas as pd, tempfile
        >>> out = tempfile.mkdtemp()
        >>> scalars = {"plan/topk_share_2": pd.DataFrame({"step": [10], "value": [0.25]})}
        >>> write_archive(out, {}, [], topk_rows("mspp", 0, scalars))
        >>> read_topk(out)["mspp_seed0"][["agent", "step", "share"]].values.tolist()
        [[2.0, 10.0, 0.25]]
    """
    return _read_rows(Path(out_dir) / TOPK, ("share",))


def curve_row(variant: str, seed: int, step: float, mean: float, std: float) -> str:
    """One ``curves.csv`` row (returns to 3 decimals).

    Args:
        variant: the run's variant (e.g. ``mspp``).
        seed: its seed.
        step: the evaluation's environment step.
        mean: the evaluation's mean return.
        std: its std over the evaluation episodes.

    Examples:
        >>> curve_row("dreamer", 2, 1875.0, 742.56789, float("nan"))
        'dreamer,2,1875,742.568,nan'
    """
    return f"{variant},{seed},{int(step)},{mean:.3f},{std:.3f}"


def curve_rows(variant: str, seed: int, scalars: dict) -> list[str]:
    """A run's ``curves.csv`` rows from its ``read_scalars`` (every logged evaluation, one that
    a resumed run logged again included; std ``nan`` where none was logged).

    Args:
        variant: the run's variant.
        seed: its seed.
        scalars: ``read_scalars(run_dir)`` of the run (it must hold ``eval/return_mean``).

    Examples:
        >>> import pandas as pd
        >>> scalars = {EVAL_MEAN: pd.DataFrame({"step": [100, 200], "value": [1.0, 2.5]}),
        ...            EVAL_STD: pd.DataFrame({"step": [200], "value": [0.5]})}
        >>> curve_rows("planet", 0, scalars)
        ['planet,0,100,1.000,nan', 'planet,0,200,2.500,0.500']
    """
    mean, std = scalars[EVAL_MEAN], scalars.get(EVAL_STD)
    stds = dict(zip(std["step"], std["value"])) if std is not None else {}
    return [curve_row(variant, seed, s, v, stds.get(s, float("nan")))
            for s, v in zip(mean["step"], mean["value"])]


def topk_rows(variant: str, seed: int, scalars: dict) -> list[str]:
    """A run's ``topk_shares.csv`` rows from its ``read_scalars``: every logged
    ``plan/topk_share_<i>`` value, agents in numeric order (none for a run without them).

    Args:
        variant: the run's variant.
        seed: its seed.
        scalars: ``read_scalars(run_dir)`` of the run.

    Examples:
        >>> import pandas as pd
        >>> share = lambda v: pd.DataFrame({"step": [100], "value": [v]})
        >>> topk_rows("mspp", 1, {"plan/topk_share_10": share(0.1), "plan/topk_share_2":
        ...                       share(0.9), "train/kl": share(3.0)})
        ['mspp,1,2,100,0.9', 'mspp,1,10,100,0.1']
    """
    return [_topk_row(variant, seed, int(name[len(TOPK_PREFIX):]), step, value)
            for name in _topk_names(scalars)  # the series plot_topk_shares reads, in its order
            for step, value in zip(scalars[name]["step"], scalars[name]["value"])]


def _topk_row(variant: str, seed: int, agent: int, step: float, share: float) -> str:
    """One ``topk_shares.csv`` row (the share as logged: ``repr`` of the float)."""
    return f"{variant},{seed},{int(agent)},{int(step)},{float(share)!r}"


def restore_run(entry: dict, curve: pd.DataFrame, run_dir: PathLike,
                topk: pd.DataFrame | None = None) -> Path:
    """An archived run as a new directory ``run_dir`` that ``read_scalars``, ``run_info`` and
    ``aggregate_runs`` read: its curve as CSVLogger scalars (``eval/return_mean``,
    ``eval/return_std``), its top-K series if given (``plan/topk_share_<i>``, which
    ``plot_topk_shares`` reads) and ``config.json`` (the entry's ``config`` and ``seed``).

    Args:
        entry: the run's ``runs.json`` entry (its ``config`` and ``seed`` are read).
        curve: its rows of ``read_curves``.
        run_dir: the directory to create (it must not exist).
        topk: its rows of ``read_topk``, if any.

    Returns:
        ``run_dir``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from mspp_torchrl.reporting import read_scalars, run_info
        >>> out = Path(tempfile.mkdtemp())
        >>> write_archive(out, {"mspp_seed2": {"seed": 2, "config": {"algo": "mspp"}}},
        ...               [curve_row("mspp", 2, 1000, 512.25, 3.5)])
        >>> run = restore_run(read_archive(out)["mspp_seed2"], read_curves(out)["mspp_seed2"],
        ...                   out / "restored")
        >>> read_scalars(run)[EVAL_MEAN]["value"].tolist(), run_info(run)["seed"]
        ([512.25], 2)
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True)
    logger = CSVLogger(exp_name="metrics", log_dir=str(run_dir))
    for row in curve.itertuples(index=False):
        logger.log_scalar(EVAL_MEAN, float(row.eval_return_mean), step=int(row.step))
        logger.log_scalar(EVAL_STD, float(row.eval_return_std), step=int(row.step))
    for row in (topk.itertuples(index=False) if topk is not None else ()):
        logger.log_scalar(f"{TOPK_PREFIX}{int(row.agent)}", float(row.share), step=int(row.step))
    config = {**entry.get("config", {}), "seed": entry.get("seed")}
    (run_dir / "config.json").write_text(json.dumps(config))
    return run_dir


def _write_atomic(path: Path, text: str) -> None:
    with _atomic_path(path) as tmp:
        tmp.write_text(text)


def _kept(old: dict[str, pd.DataFrame], entries: dict[str, dict], header: str,
          row: Callable[..., str]) -> list[str]:
    """The rows of ``old`` whose run has no entry in ``entries``, formatted by ``row``."""
    return [row(*values) for label, frame in old.items() if label not in entries
            for values in frame[header.split(",")].itertuples(index=False)]


def write_archive(out_dir: PathLike, entries: dict[str, dict], rows: Sequence[str],
                  topk: Sequence[str] = ()) -> None:
    """Writes ``curves.csv`` (``rows``, then the rows of every run without an entry in
    ``entries``), ``topk_shares.csv`` (``topk``, then every other run's) and ``runs.json``
    (``entries``, then every other run's entry), each atomically and read again just before,
    under `archive_lock`: nothing another run left there is dropped. A CSV is not created
    when there is no row to write to it (``runs.json`` always is).

    Args:
        out_dir: the study's folder (created if missing).
        entries: ``{label: entry}`` of the runs this report shows; a label's old entry and
            old rows are replaced.
        rows: the ``curves.csv`` rows of those runs (`curve_row`, `curve_rows`).
        topk: their ``topk_shares.csv`` rows (`topk_rows`).

    Examples:
        >>> import tempfile
        >>> out = tempfile.mkdtemp()
        >>> write_archive(out, {"a_seed0": {"x": 1}}, [curve_row("a", 0, 10, 1.0, 0.0)])
        >>> write_archive(out, {"a_seed0": {"x": 2}}, [curve_row("a", 0, 20, 2.0, 0.0)])
        >>> read_archive(out), read_curves(out)["a_seed0"]["step"].tolist()
        ({'a_seed0': {'x': 2}}, [20])
    """
    out_dir = Path(out_dir)
    with archive_lock(out_dir):
        # All read before any is written: a broken runs.json leaves the CSVs as they were.
        old_curves, old_topk = read_curves(out_dir), read_topk(out_dir)
        old_entries = read_archive(out_dir)
        for name, header, row, new, old in (
                (CURVES, CURVES_HEADER, curve_row, rows, old_curves),
                (TOPK, TOPK_HEADER, _topk_row, topk, old_topk)):
            lines = [*new, *_kept(old, entries, header, row)]
            if new or old:
                _write_atomic(out_dir / name, "\n".join([header, *lines]) + "\n")
        kept = {k: v for k, v in old_entries.items() if k not in entries}
        _write_atomic(out_dir / ARCHIVE, json.dumps({"runs": {**entries, **kept}}, indent=1)
                      + "\n")
