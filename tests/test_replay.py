"""Tests for mspp_torchrl.replay: single-episode [B, L] slices, memmap pixel storage."""

from __future__ import annotations

import gc
import os
import tempfile
from pathlib import Path

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    RandomSampler,
    TensorDictReplayBuffer,
)

from mspp_torchrl.replay import make_sequence_replay, sample_sequences

TRAJ = ("collector", "traj_ids")


def _episode(
    ep: int,
    length: int,
    *,
    ids: bool = True,
    start: int = 0,
    end: int | None = None,
    pixels: bool = False,
) -> TensorDict:
    """Steps ``start..end-1`` of episode ``ep`` (``length`` steps in all), in time order.

    ``ep_check`` and ``step_count`` identify each row for the assertions; the sampler only
    sees ``("collector", "traj_ids")`` (when ``ids``) and ``("next", "done")``.
    """
    end = length if end is None else end
    steps = torch.arange(start, end)
    n = len(steps)
    data = {
        "ep_check": torch.full((n,), ep),
        "step_count": steps.unsqueeze(-1),
        "observation": (ep * 1000 + steps).float().unsqueeze(-1),
        ("next", "observation"): (ep * 1000 + steps + 1).float().unsqueeze(-1),
        ("next", "done"): (steps == length - 1).unsqueeze(-1),
        ("next", "reward"): torch.ones(n, 1),
    }
    if ids:
        data[TRAJ] = torch.full((n,), ep)
    if pixels:
        frame = ((ep * 37 + steps) % 256).to(torch.uint8).view(n, 1, 1, 1)
        data["pixels"] = frame.expand(n, 3, 64, 64).clone()
    return TensorDict(data, batch_size=[n])


def _check_batch(batch: TensorDict, batch_size: int, slice_len: int, lengths: dict[int, int]):
    assert batch.batch_size == (batch_size, slice_len)
    ep = batch["ep_check"]
    step = batch["step_count"].squeeze(-1)
    # one episode per slice, consecutive steps, inside the episode
    assert (ep == ep[:, :1]).all(), ep
    assert (step.diff(dim=1) == 1).all(), step
    for row_ep, row_step in zip(ep[:, 0].tolist(), step.tolist()):
        assert lengths[row_ep] >= slice_len
        assert 0 <= row_step[0] and row_step[-1] < lengths[row_ep]
    # stored values come back unchanged (nothing re-labelled at slice ends)
    torch.testing.assert_close(batch["observation"].squeeze(-1), (ep * 1000 + step).float())
    lengths_t = torch.tensor([lengths[e] for e in ep[:, 0].tolist()]).unsqueeze(1)
    assert torch.equal(batch["next", "done"].squeeze(-1), step == lengths_t - 1)


@pytest.mark.parametrize("ids", [True, False], ids=["traj_ids", "end_key"])
def test_slices_are_contiguous_and_single_episode(ids):
    lengths = {0: 7, 1: 30, 2: 12, 3: 3, 4: 50, 5: 5, 6: 4}
    rb = make_sequence_replay(1000, slice_len=5, batch_size=8)
    for ep, n in lengths.items():
        rb.extend(_episode(ep, n, ids=ids))
    seen_eps, seen_starts = set(), set()
    for _ in range(300):
        batch = sample_sequences(rb)
        _check_batch(batch, 8, 5, lengths)
        seen_eps.update(batch["ep_check"][:, 0].tolist())
        seen_starts.update(
            s
            for e, s in zip(batch["ep_check"][:, 0].tolist(), batch["step_count"][:, 0, 0].tolist())
            if e == 4
        )
    # every long-enough episode is drawn; too-short ones (3 and 4 steps) never are
    assert seen_eps == {0, 1, 2, 4, 5}
    # every window of the 50-step episode can be drawn (starts 0..45)
    assert seen_starts == set(range(46))


@pytest.mark.parametrize("ids", [True, False], ids=["traj_ids", "end_key"])
def test_ring_buffer_wrap_never_mixes_episodes(ids):
    """Episodes written in chunks (mid-episode writes) into a small, repeatedly-wrapped ring."""
    capacity, slice_len = 64, 6
    rb = make_sequence_replay(capacity, slice_len=slice_len, batch_size=16)
    lengths = {}
    ep = 0
    for round_ in range(12):
        n = 9 + (round_ * 7) % 23
        lengths[ep] = n
        for start in range(0, n, 5):
            rb.extend(_episode(ep, n, ids=ids, start=start, end=min(start + 5, n)))
            for _ in range(3):
                # The boundaries at the write cursor (overwritten tails) must hold too.
                try:
                    batch = sample_sequences(rb)
                except RuntimeError:
                    continue  # nothing long enough stored yet
                _check_batch(batch, 16, slice_len, lengths)
        ep += 1
    assert len(rb) == capacity


def test_interleaved_envs_are_separated_by_traj_ids():
    # A [n_envs=2, T=10] collector batch flattened env-major; no step ends an episode.
    envs = torch.stack([_episode(0, 100, end=10), _episode(1, 100, end=10)])
    rb = make_sequence_replay(100, slice_len=4, batch_size=32)
    rb.extend(envs.reshape(-1))
    for _ in range(20):
        batch = sample_sequences(rb)
        assert (batch["ep_check"] == batch["ep_check"][:, :1]).all()
        assert (batch["step_count"].squeeze(-1).diff(dim=1) == 1).all()


def test_real_collector_rollout():
    from torchrl.collectors import Collector

    from mspp_torchrl.envs import make_env

    env = make_env("gym:Pendulum-v1", frame_skip=4, seed=0)  # 50 agent steps per episode
    collector = Collector(env, None, frames_per_batch=30, total_frames=240)
    rb = make_sequence_replay(1000, slice_len=8, batch_size=16)
    for data in collector:
        rb.extend(data.reshape(-1))
    collector.shutdown()
    env.close()
    assert len(rb) == 240
    for _ in range(20):
        batch = sample_sequences(rb)
        ids = batch["collector", "traj_ids"]
        assert (ids == ids[:, :1]).all()
        assert (batch["step_count"].squeeze(-1).diff(dim=1) == 1).all()
        # the next observation of step t is the observation of step t + 1
        assert torch.equal(batch["next", "observation"][:, :-1], batch["observation"][:, 1:])
        # is_init marks the first step of each slice only (no slice crosses a reset)
        is_init = batch["is_init"].squeeze(-1)
        assert is_init[:, 0].all() and not is_init[:, 1:].any()
        assert batch["index"].shape[:2] == (16, 8)


def test_not_enough_data_errors_clearly():
    rb = make_sequence_replay(100, slice_len=5, batch_size=4)
    with pytest.raises(RuntimeError, match="empty"):
        sample_sequences(rb)
    for ep in range(3):
        rb.extend(_episode(ep, 3))
    with pytest.raises(RuntimeError, match=r"slice_len=5.*no stored episode has 5 steps"):
        sample_sequences(rb)
    rb.extend(_episode(3, 5))
    batch = sample_sequences(rb)
    assert (batch["ep_check"] == 3).all()


def test_state_replay_uses_ram_storage():
    rb = make_sequence_replay(10, slice_len=2, batch_size=3)
    assert isinstance(rb, TensorDictReplayBuffer)
    assert type(rb.storage) is LazyTensorStorage
    assert rb.batch_size == 6
    assert rb.sampler.slice_len == 2 and rb.sampler.strict_length


def test_pixel_replay_memmap_in_user_dir(tmp_path: Path):
    # Files a user already has in the directory must survive untouched.
    (tmp_path / "pixels.memmap").write_bytes(b"user data")
    (tmp_path / "meta.json").write_text("{}")
    (tmp_path / "next").mkdir()
    (tmp_path / "next" / "pixels.memmap").write_bytes(b"more user data")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))

    capacity = 200
    rb = make_sequence_replay(
        capacity, slice_len=4, batch_size=5, pixel_obs=True, scratch_dir=tmp_path
    )
    assert type(rb.storage) is LazyMemmapStorage
    scratch = Path(rb.storage.scratch_dir)
    assert scratch.parent == tmp_path and scratch.name.startswith("mspp_replay_")
    lengths = {0: 20, 1: 9, 2: 3}
    for ep, n in lengths.items():
        rb.extend(_episode(ep, n, pixels=True))
    pix_file = scratch / "pixels.memmap"
    assert pix_file.is_file() and pix_file.stat().st_size == capacity * 3 * 64 * 64
    stored = rb.storage[:]
    assert stored.is_memmap() and isinstance(stored["pixels"], MemoryMappedTensor)
    del stored
    batch = sample_sequences(rb)
    _check_batch(batch, 5, 4, lengths)
    assert batch["pixels"].shape == (5, 4, 3, 64, 64) and batch["pixels"].dtype == torch.uint8
    expected = ((batch["ep_check"] * 37 + batch["step_count"].squeeze(-1)) % 256).to(torch.uint8)
    assert torch.equal(batch["pixels"][:, :, 0, 0, 0], expected)
    assert (batch["pixels"] == batch["pixels"][..., :1, :1, :1]).all()

    del rb, batch
    gc.collect()
    assert (tmp_path / "pixels.memmap").read_bytes() == b"user data"
    assert (tmp_path / "meta.json").read_text() == "{}"
    assert (tmp_path / "next" / "pixels.memmap").read_bytes() == b"more user data"
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert set(before) <= set(after)
    assert pix_file.is_file()  # a user-chosen location is kept


def test_pixel_replay_default_tempdir_is_cleaned_up():
    rb = make_sequence_replay(50, slice_len=2, batch_size=2, pixel_obs=True)
    scratch = rb.storage.scratch_dir.rstrip("/")
    assert Path(scratch).parent == Path(tempfile.gettempdir())
    rb.extend(_episode(0, 10, pixels=True))
    assert os.path.isfile(os.path.join(scratch, "pixels.memmap"))
    assert sample_sequences(rb)["pixels"].shape == (2, 2, 3, 64, 64)
    del rb
    gc.collect()
    assert not os.path.exists(scratch)


def test_scratch_dir_must_be_a_directory(tmp_path: Path):
    path = tmp_path / "a_file"
    path.write_text("x")
    with pytest.raises(ValueError, match="scratch_dir"):
        make_sequence_replay(10, slice_len=2, batch_size=2, pixel_obs=True, scratch_dir=path)
    assert path.read_text() == "x"


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"capacity": 0}, "capacity"),
        ({"capacity": -5}, "capacity"),
        ({"capacity": 10.0}, "capacity"),
        ({"capacity": True}, "capacity"),
        ({"slice_len": 0}, "slice_len"),
        ({"slice_len": 2.5}, "slice_len"),
        ({"slice_len": 101}, "slice_len"),
        ({"batch_size": 0}, "batch_size"),
        ({"batch_size": "4"}, "batch_size"),
        ({"pixel_obs": 1}, "pixel_obs"),
    ],
)
def test_invalid_arguments_rejected(kwargs, name):
    args = {"capacity": 100, "slice_len": 5, "batch_size": 4, **kwargs}
    capacity = args.pop("capacity")
    with pytest.raises(ValueError, match=name):
        make_sequence_replay(capacity, **args)


def test_sample_sequences_needs_a_slice_sampler():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(10), sampler=RandomSampler(), batch_size=4
    )
    with pytest.raises(ValueError, match="SliceSampler"):
        sample_sequences(rb)
