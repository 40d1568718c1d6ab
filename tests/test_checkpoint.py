"""Checkpoints: atomic writes survive SIGKILL, RNG and replay states round-trip, and loading
runs no code from the file (weights-only)."""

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
from mspp_torchrl.envs import env_rng_state, make_env, set_env_rng_state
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
    state = env_rng_state(env)
    first = env.reset()["observation"]
    env.reset()
    set_env_rng_state(env, state)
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


# ---------------------------------------------------------------------------------------------
# Safe loading: a checkpoint is tensors and plain python values only.
def _mark(path: str) -> None:
    Path(path).write_text("ran")


class _Payload:
    """Unpickling it calls ``_mark``: what a malicious checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (_mark, (self.marker,))


def test_a_checkpoint_with_a_foreign_object_is_refused_and_nothing_runs(tmp_path):
    # Control: the payload is live, an unsafe load does run it.
    control = tmp_path / "control.marker"
    ckpt.atomic_save({"step": 1, "x": _Payload(control)}, tmp_path / "control.pt")
    torch.load(tmp_path / "control.pt", weights_only=False)
    assert control.read_text() == "ran"

    marker = tmp_path / "evil.marker"
    path = ckpt.atomic_save({"step": 1, "x": _Payload(marker)}, tmp_path / "evil.pt")
    with pytest.raises(ckpt.CheckpointError) as info:
        ckpt.load_checkpoint(path)
    assert not marker.exists()
    message = str(info.value)
    assert str(path) in message
    assert f"{_mark.__module__}._mark" in message  # the refused global
    assert "not loaded" in message and "nothing in it was executed" in message
    assert isinstance(info.value, ValueError) and "CheckpointError" in ckpt.__all__


def test_a_checkpoint_with_numpy_arrays_inside_is_refused(tmp_path):
    # What the previous format stored: np.random.get_state() with its ndarray key.
    path = ckpt.atomic_save({"rng": {"numpy": np.random.get_state()}}, tmp_path / "old.pt")
    with pytest.raises(ckpt.CheckpointError, match=r"old\.pt.*numpy\S*_reconstruct"):
        ckpt.load_checkpoint(path)


def _good_checkpoint_bytes(tmp_path) -> bytes:
    state = {"step": 1, "w": torch.arange(20_000.0), "rng": ckpt.rng_state()}
    return ckpt.atomic_save(state, tmp_path / "good.pt").read_bytes()


# Damaged files: each is one line naming the file, "damaged or not a checkpoint", its size and
# torch's reason; never the security refusal (which is for well-formed foreign objects).
@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (lambda b: b[: len(b) // 2], "torch.load: "),
        (lambda b: b[:-30], "RuntimeError: PytorchStreamReader failed reading zip archive: "
                            "failed finding central directory"),
        (lambda b: b[:10], "not a ZIP archive"),
        (lambda b: b"", "0 bytes; torch.load: EOFError"),
        (lambda b: np.random.default_rng(0).bytes(len(b)), "torch.load: "),
        (lambda b: b"PK\x03\x04" + np.random.default_rng(1).bytes(4000), "torch.load: "),
        (lambda b: b"not a checkpoint\n" * 40, "torch.load: "),
    ],
    ids=["truncated-half", "truncated-end", "truncated-10-bytes", "empty", "random-bytes",
         "random-zip-magic", "text"],
)
def test_a_damaged_checkpoint_is_named_as_damaged_in_one_line(tmp_path, damage, reason):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(damage(_good_checkpoint_bytes(tmp_path)))
    with pytest.raises(ckpt.CheckpointError) as info:
        ckpt.load_checkpoint(path)
    message = str(info.value)
    assert message.startswith(f"{path}: damaged or not a checkpoint ({path.stat().st_size:,} "
                              "bytes; torch.load: "), message
    assert reason in message and message.endswith("); nothing was loaded")
    assert "\n" not in message and "refused" not in message


def test_every_cut_of_a_checkpoint_is_reported_as_damaged(tmp_path):
    # The cuts that gave "OSError: [Errno 22] Invalid argument" (inside a zip record) too.
    data = _good_checkpoint_bytes(tmp_path)
    path = tmp_path / "checkpoint.pt"
    reasons = set()
    for cut in [*range(0, 4000, 97), *range(4000, len(data), 3001), len(data) - 1]:
        path.write_bytes(data[:cut])
        with pytest.raises(ckpt.CheckpointError, match="damaged or not a checkpoint") as info:
            ckpt.load_checkpoint(path)
        reasons.add(str(info.value).split("torch.load: ")[1].split(":")[0])
    assert {"RuntimeError", "OSError"} <= reasons, reasons
    path.write_bytes(data)
    assert ckpt.load_checkpoint(path)["step"] == 1  # the whole file still loads


def test_a_missing_checkpoint_is_still_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        ckpt.load_checkpoint(tmp_path / "nope.pt")


def _draws(envs):
    return (torch.rand(4), np.random.rand(3), np.random.standard_normal(), random.random(),
            *(env.reset()["observation"] for env in envs.values()))


def _assert_same(a, b):
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert a[2] == b[2] and a[3] == b[3]
    for x, y in zip(a[4:], b[4:], strict=True):
        assert torch.equal(x, y)


def test_rng_state_round_trips_exactly_through_a_checkpoint_file(tmp_path):
    pytest.importorskip("gymnasium")
    envs = {"dmc": make_env("dmc:cartpole-balance", seed=3),
            "gym": make_env("gym:Pendulum-v1", seed=4)}
    for env in envs.values():
        env.reset()
    # Leave numpy's global state with a cached gaussian (has_gauss=1): the float is saved too.
    np.random.standard_normal(3)
    path = ckpt.atomic_save({"rng": ckpt.rng_state(envs)}, tmp_path / "ckpt.pt")
    assert torch.load(path, weights_only=True)["rng"]["envs"]["gym"]["kind"] == "gym"
    expected = _draws(envs)

    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    for env in envs.values():
        env.set_seed(99)
        env.reset()
    other = _draws(envs)  # the RNGs really moved: without the restore the draws differ
    assert not torch.equal(other[0], expected[0]) and other[3] != expected[3]
    assert not torch.equal(other[4], expected[4]) and not torch.equal(other[5], expected[5])

    ckpt.set_rng_state(ckpt.load_checkpoint(path)["rng"], envs)
    _assert_same(_draws(envs), expected)
    for env in envs.values():
        env.close()


@pytest.mark.parametrize("pixel_obs", [False, True], ids=["memory", "memmap"])
def test_replay_state_survives_a_checkpoint_file_and_samples_identically(tmp_path, pixel_obs):
    def make():
        return make_sequence_replay(1000, slice_len=4, batch_size=3, pixel_obs=pixel_obs,
                                    scratch_dir=tmp_path / "replay")

    rb = make()
    torch.manual_seed(0)
    for i in range(4):
        episode = _episode(i, 20 + 5 * i)
        episode["x"] = torch.randn(episode.shape[0], 2)
        rb.extend(episode)
    path = ckpt.atomic_save({"replay": ckpt.replay_state(rb, root=tmp_path)},
                            tmp_path / "ckpt.pt")
    assert ckpt.load_checkpoint(path)["replay"]["kind"] == ("memmap" if pixel_obs else "memory")

    fresh = make()
    ckpt.load_replay_state(fresh, ckpt.load_checkpoint(path)["replay"], root=tmp_path)
    assert len(fresh) == len(rb) == 110
    torch.manual_seed(1)
    a = sample_sequences(rb)
    torch.manual_seed(1)
    b = sample_sequences(fresh)
    for key in ("pixels", "x", ("collector", "traj_ids"), ("next", "done")):
        assert torch.equal(a[key], b[key]), key
    # Every slice lies inside one stored episode.
    ids = b["collector", "traj_ids"]
    assert bool((ids == ids[:, :1]).all())


def _holds_numpy(obj) -> bool:
    if isinstance(obj, (np.ndarray, np.generic)):
        return True
    if isinstance(obj, dict):
        return any(_holds_numpy(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return any(_holds_numpy(v) for v in obj)
    return False


def test_one_env_rng_state_api_in_the_checkpoint_format(tmp_path):
    from mspp_torchrl import envs

    # One API (the envs functions, the env's own methods): checkpoint has no second one.
    assert not hasattr(ckpt, "env_rng_state") and not hasattr(ckpt, "set_env_rng_state")
    env = make_env("dmc:cartpole-balance", seed=4)
    env.reset()
    state = envs.env_rng_state(env)
    assert state == envs.base_env(env).get_rng_state()
    assert ckpt.rng_state({"train": env})["envs"]["train"] == state
    # Plain python values only: the weights-only loader reads it back, exactly.
    assert state["kind"] == "dmc" and not _holds_numpy(state)
    ckpt.atomic_save({"env": state}, tmp_path / "c.pt")
    loaded = ckpt.load_checkpoint(tmp_path / "c.pt")["env"]
    assert loaded == state
    first = env.reset()["observation"]
    envs.set_env_rng_state(env, loaded)
    assert torch.equal(env.reset()["observation"], first)
    # The numpy form (RandomState.get_state() itself) is accepted as well.
    raw = {"kind": "dmc", "state": envs.dm_control_env(env).task._random.get_state()}
    second = env.reset()["observation"]
    envs.set_env_rng_state(env, raw)
    assert torch.equal(env.reset()["observation"], second)
    env.close()


def test_a_state_of_another_backend_is_refused():
    env = make_env("dmc:cartpole-balance", seed=0)
    with pytest.raises(ValueError, match="state is of a 'gym' env, env is a 'dmc' env"):
        set_env_rng_state(env, {"kind": "gym", "pending_seed": 0, "state": None})
    env.close()
