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
  envs;
* [`write_archive`][mspp_torchrl.reporting.write_archive],
  [`read_archive`][mspp_torchrl.reporting.read_archive],
  [`read_curves`][mspp_torchrl.reporting.read_curves] and
  [`restore_run`][mspp_torchrl.reporting.restore_run] keep a study's runs in small files
  (``runs.json``, ``curves.csv``, ``topk_shares.csv``) and bring a run whose directory is gone
  back as one the functions above read;
* [`write_study_report`][mspp_torchrl.reporting.write_study_report] writes a study's
  ``table.md``, plots and archive from its runs (with
  [`first_agent`][mspp_torchrl.reporting.first_agent],
  [`record_command`][mspp_torchrl.reporting.record_command] and
  [`command_lines`][mspp_torchrl.reporting.command_lines]).

Every file is written atomically (a temporary file in the same folder, then ``os.replace``), so
a reader polling the path never sees half a PNG or mp4. Figures are drawn with matplotlib's Agg
canvas directly; ``pyplot`` and the global backend are not touched.

The package is split by idea: ``reporting.scalars`` (reading runs, means over seeds),
``reporting.figures`` (plots), ``reporting.video`` (frames and mp4), ``reporting.archive`` (a
study's ``runs.json``, ``curves.csv`` and ``topk_shares.csv``), ``reporting.study`` (a study's
report) and ``reporting.files`` (atomic writes); every name above is importable from
``mspp_torchrl.reporting``.
"""

from mspp_torchrl.reporting.archive import ARCHIVE as ARCHIVE  # file names callers read
from mspp_torchrl.reporting.archive import CURVES as CURVES
from mspp_torchrl.reporting.archive import CURVES_HEADER as CURVES_HEADER
from mspp_torchrl.reporting.archive import TOPK as TOPK
from mspp_torchrl.reporting.archive import TOPK_HEADER as TOPK_HEADER
from mspp_torchrl.reporting.archive import (
    archive_lock,
    curve_row,
    curve_rows,
    read_archive,
    read_curves,
    read_topk,
    restore_run,
    topk_rows,
    write_archive,
)
from mspp_torchrl.reporting.figures import plot_learning_curve, plot_runs, plot_topk_shares
from mspp_torchrl.reporting.scalars import EVAL_MEAN as EVAL_MEAN  # scalar names callers read
from mspp_torchrl.reporting.scalars import EVAL_STD as EVAL_STD
from mspp_torchrl.reporting.scalars import TOPK_PREFIX as TOPK_PREFIX
from mspp_torchrl.reporting.scalars import TRAIN_RETURN as TRAIN_RETURN
from mspp_torchrl.reporting.scalars import PathLike as PathLike
from mspp_torchrl.reporting.scalars import aggregate_runs, find_scalars_dir, read_scalars, run_info
from mspp_torchrl.reporting.study import (
    command_lines,
    first_agent,
    record_command,
    write_study_report,
)
from mspp_torchrl.reporting.video import render_frame, write_video

__all__ = [
    "aggregate_runs",
    "archive_lock",
    "command_lines",
    "curve_row",
    "curve_rows",
    "find_scalars_dir",
    "first_agent",
    "plot_learning_curve",
    "plot_runs",
    "plot_topk_shares",
    "read_archive",
    "read_curves",
    "read_scalars",
    "read_topk",
    "record_command",
    "render_frame",
    "restore_run",
    "run_info",
    "topk_rows",
    "write_archive",
    "write_study_report",
    "write_video",
]
