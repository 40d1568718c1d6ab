"""mspp_torchrl.reporting.archive: a study's runs.json and curves.csv keep every run, also when
two reports write them at once."""

import json
import subprocess
import sys
import threading

import pytest

from mspp_torchrl.reporting import (
    archive_lock,
    curve_row,
    read_archive,
    read_curves,
    write_archive,
)

# Another process: holds the folder's lock, adds its own run to runs.json, waits for a line on
# stdin, then exits (which releases the lock).
HOLDER = """
import fcntl, json, os, sys
out = sys.argv[1]
fd = os.open(out, os.O_RDONLY)
fcntl.flock(fd, fcntl.LOCK_EX)
path = os.path.join(out, "runs.json")
runs = json.load(open(path))["runs"]
runs["other_seed0"] = {"by": "the other report"}
json.dump({"runs": runs}, open(path, "w"))
print("locked", flush=True)
sys.stdin.readline()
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


def test_the_lock_is_not_reentrant_and_says_so(tmp_path):
    with archive_lock(tmp_path), pytest.raises(RuntimeError, match="not reentrant"):
        write_archive(tmp_path, {}, [])
    write_archive(tmp_path, {"a_seed0": {}}, [])  # released: writes
    assert read_archive(tmp_path) == {"a_seed0": {}}
