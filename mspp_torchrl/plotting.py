"""``mspp-plot``: overlay several training runs, mean +- std per algorithm (the paper's Fig. 4).

Usage::

    mspp-plot RUN_DIR [RUN_DIR ...] [-o OUT.png] [--metric NAME] [--title T] [--grid K]

Each ``RUN_DIR`` is a run directory (with ``metrics/scalars/*.csv``) or a folder whose
immediate sub-folders are run directories (e.g. ``runs/``). Runs are grouped by everything that
makes them comparable: algo, env and every config field but the bookkeeping ones (seed, name,
device, ...) and those the algo does not read (see
[`aggregate_runs`][mspp_torchrl.reporting.aggregate_runs]), so a debug-preset
run and a cpu-preset run never share a curve. The grouping is printed, one line per curve (its
label, as in the legend, its runs and seeds, and its preset, frame skip and budget), then the
output path. Exit status: 0 on success, 2 on bad input (a missing directory, a directory
without scalars, a metric no run has), reported as one ``mspp-plot: error: ...`` line on
stderr.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from mspp_torchrl.reporting import EVAL_MEAN, aggregate_runs, find_scalars_dir, plot_runs

__all__ = ["main"]

PROG = "mspp-plot"


class _InputError(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Overlay training runs as mean +- std (population std across seeds) per group of "
            "comparable runs, x = environment steps. Runs are grouped by algo, env and every "
            "config field but bookkeeping ones such as seed (from summary.json / config.json; "
            "algo, env and seed also from <env>_<algo>_seed<seed>_<stamp>); the grouping is "
            "printed."
        ),
    )
    parser.add_argument(
        "run_dirs", nargs="+", metavar="RUN_DIR",
        help="run directory, or a folder whose sub-folders are run directories",
    )
    parser.add_argument(
        "-o", "--output", default="runs.png", metavar="OUT.png",
        help="PNG file to write (default: %(default)s)",
    )
    parser.add_argument(
        "--metric", default=EVAL_MEAN, metavar="NAME",
        help="scalar to plot (default: %(default)s)",
    )
    parser.add_argument("--title", default=None, metavar="T", help="figure title")
    parser.add_argument(
        "--grid", type=int, default=None, metavar="K",
        help="interpolate onto K evenly spaced steps (default: the union of logged steps)",
    )
    return parser


def _expand(run_dirs: Sequence[str]) -> list[Path]:
    runs: list[Path] = []
    for arg in run_dirs:
        path = Path(arg)
        if not path.exists():
            raise _InputError(f"RUN_DIR {arg!r} does not exist")
        if not path.is_dir():
            raise _InputError(f"RUN_DIR {arg!r} is not a directory")
        if find_scalars_dir(path) is not None:
            runs.append(path)
            continue
        children = sorted(
            child for child in path.iterdir()
            if child.is_dir() and find_scalars_dir(child) is not None
        )
        if not children:
            raise _InputError(
                f"RUN_DIR {arg!r} has no scalars (expected metrics/scalars/*.csv in it or in "
                "its sub-folders)"
            )
        runs.extend(children)
    return runs


def main(argv: Sequence[str] | None = None) -> int:
    """Runs ``mspp-plot``.

    Args:
        argv: the arguments (without the program name); default ``sys.argv[1:]``.

    Returns:
        The exit status: 0 on success (the output path is printed), 2 on bad input (one error
        line on stderr, no traceback). ``--help`` prints the usage and returns 0.

    Examples:
        >>> import contextlib, io, tempfile
        >>> from pathlib import Path
        >>> from torchrl.record.loggers import CSVLogger
        >>> from mspp_torchrl.plotting import main
        >>> root = Path(tempfile.mkdtemp())
        >>> for seed in range(2):
        ...     logger = CSVLogger(exp_name="metrics", log_dir=str(root / f"c_mspp_seed{seed}_t"))
        ...     for step in (0, 1000):
        ...         logger.log_scalar("eval/return_mean", step + seed, step=step)
        >>> with contextlib.redirect_stdout(io.StringIO()) as printed:
        ...     status = main([str(root), "-o", str(root / "fig.png")])
        >>> lines = printed.getvalue().splitlines()
        >>> status, lines[-1] == str(root / "fig.png")
        (0, True)
        >>> print("\\n".join(lines[:-1]))
        mspp-plot: 2 runs in 1 curve of eval/return_mean (grouped by algo, env and config):
          mspp: 2 runs (seeds 0, 1); preset=?, frame_skip=?, total_env_steps=?
        >>> with contextlib.redirect_stderr(io.StringIO()) as errors:
        ...     status = main([str(root / "missing")])
        >>> status, errors.getvalue().count("\\n")
        (2, 1)
    """
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help (0) or a usage error (2)
        return exit_.code if isinstance(exit_.code, int) else 2
    try:
        if args.grid is not None and args.grid < 2:
            raise _InputError(f"--grid must be >= 2, got {args.grid}")
        runs = _expand(args.run_dirs)
        out = plot_runs(runs, args.output, name=args.metric, title=args.title, grid=args.grid)
    except (_InputError, ValueError, FileNotFoundError, OSError) as err:
        message = " ".join(str(err).split())
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return 2
    print(_grouping(runs, args.metric, args.grid))
    print(out)
    return 0


def _grouping(runs: Sequence[Path], metric: str, grid: int | None) -> str:
    """What was grouped: a header, then one line per curve (its label, runs, settings)."""
    curves = aggregate_runs(runs, name=metric, grid=grid)
    used = sum(len(curve.attrs["runs"]) for curve in curves.values())
    left = len(runs) - used
    header = (f"{PROG}: {used} run{'s' if used != 1 else ''} in {len(curves)} "
              f"curve{'s' if len(curves) != 1 else ''} of {metric} (grouped by algo, env and "
              "config)" + (f"; {left} without {metric} left out" if left else "") + ":")
    return "\n".join([header, *(f"  {curve.attrs['description']}" for curve in curves.values())])


if __name__ == "__main__":
    raise SystemExit(main())
