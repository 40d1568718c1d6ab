"""One process per run folder: the lock ``mspp-train`` holds while it trains in a folder.

A second process on a folder in use is refused (exit 2, one line naming the holder's PID)
before it writes anything; the kernel releases the lock when its holder dies, so a resume
right after a SIGKILL goes ahead.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mspp_torchrl.config import ConfigError
from mspp_torchrl.session import LOCK_NAME, RunLock

SCALARS = Path("metrics") / "scalars"
ENV = {**os.environ, "OMP_NUM_THREADS": "1",
       "PYTHONPATH": os.pathsep.join(
           p for p in (str(Path(__file__).resolve().parents[1]),
                       os.environ.get("PYTHONPATH")) if p)}


def train_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "mspp_torchrl.pipeline", "preset=debug", "progress=false",
            "num_threads=1", *args]


def wait_for(predicate, proc: subprocess.Popen, timeout: float = 180) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if predicate():
            return
        time.sleep(0.1)
    out, err = proc.communicate(timeout=30) if proc.poll() is not None else ("", "")
    raise AssertionError(f"timed out or exited ({proc.returncode}): {err[-3000:]}")


def locked_by(run_dir: Path, pid: int) -> bool:
    lock = run_dir / LOCK_NAME
    return lock.is_file() and lock.read_text().strip() == str(pid)


def snapshot(run_dir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run_dir)): p.read_bytes()
            for p in sorted(run_dir.rglob("*")) if p.is_file() and p.name != LOCK_NAME}


# -- the lock itself (fast) ---------------------------------------------------------------------
def test_a_second_lock_is_refused_until_the_first_is_released(tmp_path):
    lock = RunLock(tmp_path, "resume")
    assert (tmp_path / LOCK_NAME).read_text() == f"{os.getpid()}\n"
    with pytest.raises(ConfigError, match=rf"resume='{tmp_path}': run directory is in use "
                                          rf"by process {os.getpid()} "):
        RunLock(tmp_path, "resume")
    assert (tmp_path / LOCK_NAME).read_text() == f"{os.getpid()}\n"  # the refusal wrote nothing
    lock.release()
    lock.release()  # idempotent
    RunLock(tmp_path).release()


def _started_then_sleep(started) -> None:
    started.set()  # the at-fork hooks have run by now
    time.sleep(60)


def test_a_forked_child_does_not_keep_the_lock(tmp_path):
    import multiprocessing

    lock = RunLock(tmp_path)
    context = multiprocessing.get_context("fork")
    started = context.Event()
    child = context.Process(target=_started_then_sleep, args=(started,))
    child.start()
    try:
        assert started.wait(timeout=30)
        lock.release()
        RunLock(tmp_path).release()  # the child's inherited copy was closed at the fork
    finally:
        child.kill()
        child.join(timeout=30)


HOLDER = """
import sys, time
from mspp_torchrl.session import RunLock
lock = RunLock(sys.argv[1])
print("locked", flush=True)
time.sleep(600)
"""


def test_the_kernel_releases_the_lock_of_a_killed_process(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path)], env=ENV,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(ConfigError, match=f"in use by process {holder.pid} "):
            RunLock(tmp_path)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    RunLock(tmp_path).release()  # no stale lock


# -- mspp-train, real processes -----------------------------------------------------------------
def start_long_run(run_dir: Path) -> subprocess.Popen:
    """A debug-preset ``mspp-train`` into ``run_dir`` with a budget it will not reach."""
    return subprocess.Popen(train_cmd(f"name={run_dir}", "total_env_steps=100000", "video=false"),
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_resume_of_a_run_in_progress_is_refused_and_leaves_its_logs_alone(tmp_path):
    run_dir = tmp_path / "busy"
    first = start_long_run(run_dir)
    returns = run_dir / SCALARS / "train" / "episode_return.csv"
    try:
        wait_for(lambda: locked_by(run_dir, first.pid) and returns.is_file()
                 and len(returns.read_text().split()) >= 2, first)
        before = snapshot(run_dir)
        second = subprocess.run(train_cmd(f"resume={run_dir}"), env=ENV, capture_output=True,
                                text=True, timeout=120)
        after = snapshot(run_dir)
        assert first.poll() is None  # still training
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
    assert second.returncode == 2, second.stderr[-3000:]
    lines = [line for line in second.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"mspp-train: invalid configuration: resume={str(run_dir)!r}: "
                               f"run directory is in use by process {first.pid} ")
    assert second.stdout == ""
    # Nothing of the first run was cut back or rewritten: every file it had then is a prefix
    # of what it has now (it kept appending), config.json is byte-identical.
    assert set(before) <= set(after)
    assert after["config.json"] == before["config.json"]
    for name, content in before.items():
        if name.endswith(".csv"):
            assert after[name].startswith(content), name
    steps = [int(line.split(",")[0]) for line in after[str(SCALARS / "train" /
                                                           "episode_return.csv")].decode().split()]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)


@pytest.mark.slow
def test_resume_right_after_the_holder_was_killed_goes_ahead(tmp_path):
    run_dir = tmp_path / "killed"
    first = start_long_run(run_dir)
    try:
        wait_for(lambda: locked_by(run_dir, first.pid), first)
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
    assert first.returncode == -signal.SIGKILL
    assert locked_by(run_dir, first.pid)  # the file stays; the lock went with the process
    second = subprocess.run(train_cmd(f"resume={run_dir}", "stop_after_episodes=1"), env=ENV,
                            capture_output=True, text=True, timeout=180)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "in use" not in second.stderr
    assert "stop_after_episodes=1: checkpoint written" in second.stdout
    assert (run_dir / "checkpoint.pt").is_file()
