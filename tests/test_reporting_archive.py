"""mspp_torchrl.reporting.archive: a study's runs.json, curves.csv and topk_shares.csv keep every
run, also when two reports write them at once."""

import json
import math
import subprocess
import sys
import threading
from math import nan

import pandas as pd
import pytest

from mspp_torchrl.reporting import (
    CURVES_HEADER,
    archive_lock,
    curve_row,
    read_archive,
    read_curves,
    read_scalars,
    read_topk,
    restore_run,
    topk_rows,
    write_archive,
)

# Another process: takes the folder's lock, reads runs.json, waits for a line on stdin, then adds
# its own run to what it read and exits (which releases the lock). A writer that did not wait
# for the lock would write in between and lose its run to this stale read.
HOLDER = """
import fcntl, json, os, sys
out = sys.argv[1]
fd = os.open(out, os.O_RDONLY)
fcntl.flock(fd, fcntl.LOCK_EX)
path = os.path.join(out, "runs.json")
runs = json.load(open(path))["runs"]
print("locked", flush=True)
sys.stdin.readline()
runs["other_seed0"] = {"by": "the other report"}
json.dump({"runs": runs}, open(path, "w"))
"""


def test_a_report_waits_for_another_holding_the_lock_and_keeps_its_run(tmp_path):
    write_archive(tmp_path, {"mine_seed0": {"by": "first"}}, [curve_row("mine", 0, 1, 1.0, 0)])
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        writer = threading.Thread(target=write_archive, args=(
            tmp_path, {"mine_seed1": {"by": "second"}}, [curve_row("mine", 1, 1, 2.0, 0)]))
        writer.start()
        writer.join(timeout=0.5)
        assert writer.is_alive()  # waiting for the lock, not writing beside the other
        holder.stdin.write("\n")
        holder.stdin.flush()
        assert holder.wait(timeout=30) == 0
        writer.join(timeout=30)
        assert not writer.is_alive()
    finally:
        holder.kill()
    assert read_archive(tmp_path) == {"mine_seed1": {"by": "second"},
                                      "mine_seed0": {"by": "first"},
                                      "other_seed0": {"by": "the other report"}}
    assert list(read_curves(tmp_path)) == ["mine_seed1", "mine_seed0"]


def test_a_replaced_run_loses_its_old_rows_and_other_runs_keep_theirs(tmp_path):
    write_archive(tmp_path, {"a_seed0": {"v": 1}, "b_seed0": {"v": 1}},
                  [curve_row("a", 0, 10, 1.0, 0.5), curve_row("a", 0, 20, 2.0, 0.5),
                   curve_row("b", 0, 10, 7.0, 0.5)])
    write_archive(tmp_path, {"a_seed0": {"v": 2}}, [curve_row("a", 0, 30, 3.0, 0.5)])
    assert read_archive(tmp_path) == {"a_seed0": {"v": 2}, "b_seed0": {"v": 1}}
    assert (tmp_path / "curves.csv").read_text().splitlines() == [
        "variant,seed,step,eval_return_mean,eval_return_std",
        "a,0,30,3.000,0.500", "b,0,10,7.000,0.500"]


def test_a_broken_archive_is_named_and_left_as_it_was(tmp_path):
    write_archive(tmp_path, {"a_seed0": {}}, [curve_row("a", 0, 10, 1.0, 0.5)])
    curves = (tmp_path / "curves.csv").read_text()
    (tmp_path / "runs.json").write_text(json.dumps({"no runs": 1}))
    with pytest.raises(ValueError, match=r"runs.json: not a study archive .*move it aside"):
        write_archive(tmp_path, {"b_seed0": {}}, [curve_row("b", 0, 10, 2.0, 0.5)])
    assert json.loads((tmp_path / "runs.json").read_text()) == {"no runs": 1}
    assert (tmp_path / "curves.csv").read_text() == curves  # neither file written


def test_the_lock_is_reentrant_in_a_thread_and_another_thread_waits(tmp_path):
    order = []

    def other():
        write_archive(tmp_path, {"other_seed0": {}}, [])
        order.append("other wrote")

    with archive_lock(tmp_path):
        runs = read_archive(tmp_path)
        thread = threading.Thread(target=other)
        thread.start()
        thread.join(timeout=0.5)
        assert thread.is_alive()  # another thread takes turns, as another process does
        write_archive(tmp_path, {**runs, "mine_seed0": {}}, [])  # reentrant here
        order.append("mine wrote")
    thread.join(timeout=30)
    assert order == ["mine wrote", "other wrote"]
    assert set(read_archive(tmp_path)) == {"mine_seed0", "other_seed0"}


def test_top_k_rows_of_a_run_reported_again_are_replaced_and_others_kept(tmp_path):
    shares = {"plan/topk_share_1": pd.DataFrame({"step": [5, 10], "value": [0.1 + 0.2, nan]})}
    write_archive(tmp_path, {"mspp_seed0": {}, "None_seed1": {}}, [],
                  [*topk_rows("mspp", 0, shares), *topk_rows("None", 1, shares)])
    assert (tmp_path / "topk_shares.csv").read_text().splitlines() == [
        "variant,seed,agent,step,share", "mspp,0,1,5,0.30000000000000004", "mspp,0,1,10,nan",
        "None,1,1,5,0.30000000000000004", "None,1,1,10,nan"]
    write_archive(tmp_path, {"mspp_seed0": {}}, [],
                  topk_rows("mspp", 0, {"plan/topk_share_2": shares["plan/topk_share_1"]}))
    rows = (tmp_path / "topk_shares.csv").read_text().splitlines()
    assert rows[1:] == ["mspp,0,2,5,0.30000000000000004", "mspp,0,2,10,nan",
                        "None,1,1,5,0.30000000000000004", "None,1,1,10,nan"]
    # Restored, the series reads back as logged (the repr round-trips).
    topk = read_topk(tmp_path)
    run = restore_run({"seed": 1, "config": {"algo": "mspp"}},
                      pd.DataFrame(columns=CURVES_HEADER.split(",")), tmp_path / "restored",
                      topk["None_seed1"])
    values = read_scalars(run)["plan/topk_share_1"]["value"].tolist()
    assert values[0] == 0.1 + 0.2 and math.isnan(values[1])
