"""A study archive: each run's evaluation curve and what a report reads of it, in two files.

Run directories (checkpoints, replay, every scalar) are too large to commit; a study keeps two
small files beside its report instead:

* ``curves.csv``: every evaluation of every run, rows ``variant,seed,step,mean,std`` (returns
  to 3 decimals; the header is ``CURVES_HEADER``);
* ``runs.json``: ``{"runs": {label: entry}}``, one entry per run with whatever the report reads
  beside the curve (status, final return, wall time, commit, machine, ...). The entries are
  the caller's: this module only keeps them.

A run whose directory is gone comes back as a directory that ``read_scalars`` and
``aggregate_runs`` read (`restore_run`: its curve as CSVLogger scalars and the entry's
``config``), so a report mixes runs on this machine with runs made elsewhere.
`write_archive` adds or replaces the given runs and keeps every other run either file holds;
both files are read again under `archive_lock` just before they are written, and each is
written atomically (curves first).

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
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
from torchrl.record.loggers import CSVLogger

from mspp_torchrl.reporting.files import _atomic_path
from mspp_torchrl.reporting.scalars import EVAL_MEAN, EVAL_STD, PathLike

ARCHIVE = "runs.json"
CURVES = "curves.csv"
CURVES_HEADER = "variant,seed,step,eval_return_mean,eval_return_std"
_COLUMNS = CURVES_HEADER.split(",")
#: The folders this process holds `archive_lock` on.
_HELD: set[str] = set()


@contextlib.contextmanager
def archive_lock(out_dir: PathLike) -> Iterator[None]:
    """Holds an exclusive lock on the folder ``out_dir`` (``flock`` on the directory itself, so
    no lock file is left): two reports of one study, written by two commands at once, take
    turns instead of each writing the archive without the other's runs.

    Args:
        out_dir: the study's folder (created if missing).

    Examples:
        >>> import tempfile
        >>> out = tempfile.mkdtemp()
        >>> with archive_lock(out):  # e.g. around a read-modify-write of one's own
        ...     runs = read_archive(out)
        >>> runs
        {}

    Not reentrant: `write_archive` inside it raises ``RuntimeError`` (a second ``flock`` of one
    process on another descriptor would wait forever).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    key = str(out_dir.resolve())
    if key in _HELD:  # a second flock of this process on another descriptor would wait forever
        raise RuntimeError(f"{out_dir} is locked by this process already (archive_lock is not "
                           "reentrant)")
    fd = os.open(out_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        _HELD.add(key)
        try:
            yield
        finally:
            _HELD.discard(key)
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
    path = Path(out_dir) / CURVES
    if not path.is_file() or not path.read_text().strip():
        return {}
    frame = pd.read_csv(path, dtype={"variant": str}, keep_default_na=False,
                        na_values={"eval_return_mean": ["nan"], "eval_return_std": ["nan"]})
    return {f"{variant}_seed{seed}": rows.reset_index(drop=True)
            for (variant, seed), rows in frame.groupby(["variant", "seed"], sort=False)}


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


def restore_run(entry: dict, curve: pd.DataFrame, run_dir: PathLike) -> Path:
    """An archived run as a new directory ``run_dir`` that ``read_scalars``, ``run_info`` and
    ``aggregate_runs`` read: its curve as CSVLogger scalars (``eval/return_mean``,
    ``eval/return_std``) and ``config.json`` (the entry's ``config`` and ``seed``).

    Args:
        entry: the run's ``runs.json`` entry (its ``config`` and ``seed`` are read).
        curve: its rows of ``read_curves``.
        run_dir: the directory to create (it must not exist).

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
    config = {**entry.get("config", {}), "seed": entry.get("seed")}
    (run_dir / "config.json").write_text(json.dumps(config))
    return run_dir


def _write_atomic(path: Path, text: str) -> None:
    with _atomic_path(path) as tmp:
        tmp.write_text(text)


def write_archive(out_dir: PathLike, entries: dict[str, dict], rows: list[str]) -> None:
    """Writes ``curves.csv`` (``rows``, then the rows of every run without an entry in
    ``entries``) and ``runs.json`` (``entries``, then every other run's entry), each atomically
    and read again just before, under `archive_lock`: nothing another run left there is
    dropped. No ``curves.csv`` is created when there are no rows to write.

    Args:
        out_dir: the study's folder (created if missing).
        entries: ``{label: entry}`` of the runs this report shows; a label's old entry and
            old curve rows are replaced.
        rows: the ``curves.csv`` rows of those runs (`curve_row`, `curve_rows`).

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
        # Both read before either is written: a broken runs.json leaves curves.csv as it was.
        old_curves, old_entries = read_curves(out_dir), read_archive(out_dir)
        for label, old in old_curves.items():
            if label not in entries:
                rows = [*rows, *(curve_row(*row) for row in
                                 old[_COLUMNS].itertuples(index=False))]
        if rows or old_curves:
            _write_atomic(out_dir / CURVES, "\n".join([CURVES_HEADER, *rows]) + "\n")
        kept = {k: v for k, v in old_entries.items() if k not in entries}
        _write_atomic(out_dir / ARCHIVE, json.dumps({"runs": {**entries, **kept}}, indent=1)
                      + "\n")
