"""Checkpoints: atomic writes survive SIGKILL, RNG and replay states round-trip."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mspp_torchrl import checkpoint as ckpt
from mspp_torchrl.envs import make_env
from mspp_torchrl.replay import make_sequence_replay, sample_sequences

WRITER = textwrap.dedent(
    """
    import importlib.util, sys, torch
    # Load checkpoint.py alone (the package import pulls in torchrl: seconds per start).
    spec = importlib.util.spec_from_file_location("ckpt", sys.argv[2])
    ckpt = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ckpt)
    path = sys.argv[1]
    i = 0
    while True:
        i += 1
        # ~16 MB per write, so that kills land inside torch.save / fsync as well.
        ckpt.atomic_save({"i": i, "data": torch.full((4_000_000,), float(i))}, path)
        print(i, flush=True)
    """
)


def test_sigkill_at_random_times_leaves_a_loadable_checkpoint(tmp_path):
    path = tmp_path / "checkpoint.pt"
    rng = random.Random(0)
    last = 0
    for _ in range(4):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), ckpt.__file__],
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline()  # at least one complete write
            time.sleep(rng.uniform(0.0, 0.3))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        state = ckpt.load_checkpoint(path)
        assert state["i"] >= 1
        assert bool((state["data"] == float(state["i"])).all())
        last = state["i"]
    assert last >= 1


def test_a_writer_dying_mid_write_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    ckpt.atomic_save({"i": 1}, path)

    def broken_save(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        ckpt.atomic_save({"i": 2}, path)
    monkeypatch.undo()
    assert ckpt.load_checkpoint(path)["i"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]


def test_rng_state_round_trip_includes_the_dmc_task_rng():
    env = make_env("dmc:cartpole-balance", seed=3)
    env.reset()
    state = ckpt.rng_state({"train": env})
    a = (torch.rand(3), np.random.rand(2), random.random(), env.reset()["observation"])
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    env.reset()
    ckpt.set_rng_state(state, {"train": env})
    b = (torch.rand(3), np.random.rand(2), random.random(), env.reset()["observation"])
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    assert torch.equal(a[3], b[3])
    env.close()


def test_gym_env_rng_round_trip():
    pytest.importorskip("gymnasium")
    env = make_env("gym:HalfCheetah-v5", seed=5)
    env.reset()
    state = ckpt.env_rng_state(env)
    first = env.reset()["observation"]
    env.reset()
    ckpt.set_env_rng_state(env, state)
    assert torch.equal(env.reset()["observation"], first)
    env.close()


def _episode(i: int, n: int) -> TensorDict:
    return TensorDict(
        {
            "pixels": torch.randint(0, 255, (n, 3, 8, 8), dtype=torch.uint8),
            ("collector", "traj_ids"): torch.full((n,), i),
            ("next", "done"): torch.arange(n) == n - 1,
        },
        batch_size=[n],
    )


def test_memmap_replay_checkpoint_saves_metadata_only(tmp_path):
    rb = make_sequence_replay(1000, slice_len=4, batch_size=2, pixel_obs=True,
                              scratch_dir=tmp_path / "replay")
    for i in range(3):
        rb.extend(_episode(i, 20))
    state = ckpt.replay_state(rb, root=tmp_path)
    assert state["kind"] == "memmap" and state["len"] == 60
    assert not Path(state["directory"]).is_absolute()  # relative to the run directory
    ckpt.atomic_save({"replay": state}, tmp_path / "ckpt.pt")
    assert (tmp_path / "ckpt.pt").stat().st_size < 10_000  # no pixel data inside
    stored = rb[:]["pixels"].clone()
    rb.extend(_episode(3, 20))  # written after the checkpoint: dropped on resume

    fresh = make_sequence_replay(1000, slice_len=4, batch_size=2, pixel_obs=True,
                                 scratch_dir=tmp_path / "replay")
    ckpt.load_replay_state(fresh, ckpt.load_checkpoint(tmp_path / "ckpt.pt")["replay"],
                           root=tmp_path)
    assert len(fresh) == 60
    assert torch.equal(fresh[:]["pixels"], stored)
    torch.manual_seed(0)
    batch = sample_sequences(fresh)
    assert batch.batch_size == torch.Size([2, 4])
    assert bool((batch["collector", "traj_ids"] < 3).all())
    fresh.extend(_episode(4, 20))  # appends where the checkpoint's cursor was
    assert len(fresh) == 80 and int(fresh[60:61]["collector", "traj_ids"]) == 4
    assert len(list((tmp_path / "replay").iterdir())) == 1  # no second storage directory


def test_state_replay_round_trip_samples_identically():
    rb = make_sequence_replay(100, slice_len=4, batch_size=3)
    for i in range(4):
        rb.extend(TensorDict({"x": torch.randn(30, 2), ("collector", "traj_ids"):
                              torch.full((30,), i)}, [30]))
    state = ckpt.replay_state(rb)
    fresh = make_sequence_replay(100, slice_len=4, batch_size=3)
    ckpt.load_replay_state(fresh, state)
    torch.manual_seed(1)
    a = sample_sequences(rb)
    torch.manual_seed(1)
    b = sample_sequences(fresh)
    assert torch.equal(a["x"], b["x"])


def test_truncate_logs_drops_rows_and_files_written_after_the_checkpoint(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "a.csv").write_text("10,1.0\n")
    positions = ckpt.log_positions(tmp_path)
    with open(tmp_path / "train" / "a.csv", "a") as f:
        f.write("20,2.0\n")
    (tmp_path / "eval.csv").write_text("20,3.0\n")
    ckpt.truncate_logs(tmp_path, positions)
    assert (tmp_path / "train" / "a.csv").read_text() == "10,1.0\n"
    assert not (tmp_path / "eval.csv").exists()
    assert os.path.getsize(tmp_path / "train" / "a.csv") == positions["train/a.csv"]
