"""Tests for mspp_torchrl.replay: [B, L] slices of one episode or of one env stream (over
episode ends), the write cursor, memmap pixel storage."""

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
    SliceSampler,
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
        ({"cross_episodes": 1}, "cross_episodes"),
        ({"cross_episodes": None}, "cross_episodes"),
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


# ------------------------------------------------------------------------------------------
# cross_episodes=True: slices of env streams that run over episode ends
STREAM = ("collector", "stream_ids")


def _stream(stream: int, lengths: list[int], *, t0: int = 0, first_ep: int = 0) -> TensorDict:
    """Consecutive episodes of ``lengths`` steps of one env stream, in time order.

    ``t`` is the stream's global step (consecutive over episode ends), ``ep_check`` the
    episode, ``step_count`` the step inside it; ``is_init`` marks each episode's first step.
    """
    parts = []
    for i, n in enumerate(lengths):
        ep = _episode(first_ep + i, n)
        ep["is_init"] = (torch.arange(n) == 0).unsqueeze(-1)
        parts.append(ep)
    data = torch.cat(parts)
    total = data.shape[0]
    data["t"] = torch.arange(t0, t0 + total)
    data[STREAM] = torch.full((total,), stream)
    data["stream_check"] = torch.full((total,), stream)
    return data


def _check_stream_batch(batch: TensorDict, slice_len: int) -> None:
    """One stream per slice, consecutive stream steps, ``is_init`` = stored flag | slice start."""
    assert batch.batch_size[1] == slice_len
    stream = batch["stream_check"]
    assert (stream == stream[:, :1]).all(), stream
    assert (batch["t"].diff(dim=1) == 1).all(), batch["t"]
    step = batch["step_count"].squeeze(-1)
    stored_init = step == 0
    expected = stored_init.clone()
    expected[:, 0] = True
    assert torch.equal(batch["is_init"].squeeze(-1), expected)
    # A new episode starts exactly where the previous row's episode ended.
    ep = batch["ep_check"]
    assert torch.equal(ep.diff(dim=1) != 0, stored_init[:, 1:])
    assert torch.equal(batch["next", "done"].squeeze(-1)[:, :-1], stored_init[:, 1:])


def test_cross_episode_slices_follow_one_stream_over_episode_ends():
    # Two env streams, written in chunks of whole episodes, alternating; most episodes are
    # shorter than L = 6 (they could never be sampled per episode).
    slice_len = 6
    rb = make_sequence_replay(1000, slice_len=slice_len, batch_size=32, cross_episodes=True)
    chunks = [(0, [2, 3, 1, 4]), (1, [5, 2]), (0, [3, 3]), (1, [1, 2, 2, 9])]
    t = {0: 0, 1: 0}
    ep = 0
    for stream, lengths in chunks:
        rb.extend(_stream(stream, lengths, t0=t[stream], first_ep=ep))
        t[stream] += sum(lengths)
        ep += len(lengths)
    # Runs of one stream in storage: 10, 7, 6, 14 rows -> 5, 2, 1, 9 windows of 6 steps.
    starts, crossing, short_eps = set(), 0, set()
    for _ in range(200):
        batch = sample_sequences(rb)
        assert batch.batch_size == (32, slice_len)
        _check_stream_batch(batch, slice_len)
        starts.update(zip(batch["stream_check"][:, 0].tolist(), batch["t"][:, 0].tolist()))
        crossing += int(batch["is_init"][:, 1:].any(-1).sum())
        short_eps.update(batch["ep_check"].flatten().tolist())
    # Every window of every run is drawn: runs start at t = 0 / 10 (stream 0) and 0 / 7
    # (stream 1); the runs of a stream are not joined (the other stream lies between them).
    expected = {(0, s) for s in range(0, 5)} | {(0, s) for s in range(10, 11)}
    expected |= {(1, s) for s in range(0, 2)} | {(1, s) for s in range(7, 16)}
    assert starts == expected
    assert crossing > 0
    assert short_eps == set(range(12))  # every episode, the 1-step ones included


def test_cross_episode_slices_may_start_on_an_episode_start():
    rb = make_sequence_replay(100, slice_len=3, batch_size=64, cross_episodes=True)
    rb.extend(_stream(0, [2, 2, 2]))
    first_steps = set()
    for _ in range(20):
        batch = sample_sequences(rb)
        _check_stream_batch(batch, 3)
        first_steps.update(batch["step_count"][:, 0, 0].tolist())
    assert first_steps == {0, 1}  # windows start on an is_init row and in the middle


@pytest.mark.parametrize("chunk", [1, 5, 13])
def test_cross_episode_ring_wrap_never_joins_newest_to_oldest(chunk):
    """One stream (the worst case: the same stream id on every row) in a small, repeatedly
    wrapped ring. No slice may run from the newest row (the write cursor) into the oldest one,
    but slices that cross the end of the storage array (row capacity - 1 -> 0) must come."""
    capacity, slice_len = 40, 6
    rb = make_sequence_replay(capacity, slice_len=slice_len, batch_size=64, cross_episodes=True)
    data = _stream(0, [3, 1, 7, 2, 5, 4, 9, 2, 3, 6] * 4)
    across_array_end = 0
    for start in range(0, data.shape[0], chunk):
        rb.extend(data[start:start + chunk])
        if len(rb) < slice_len:
            continue
        newest = int(data["t"][min(start + chunk, data.shape[0]) - 1])
        batch = sample_sequences(rb)
        _check_stream_batch(batch, slice_len)  # consecutive t: never newest -> oldest
        assert (batch["t"] <= newest).all() and (batch["t"] > newest - capacity).all()
        rows = batch["index"].squeeze(-1)
        across_array_end += int((rows.diff(dim=1) < 0).any(-1).sum())
    assert len(rb) == capacity
    assert across_array_end > 0


def test_cross_episode_restored_full_replay_keeps_the_cursor_boundary():
    """A full buffer loaded from rb.state_dict(): the storage forgets its last-written row
    (TorchRL keeps it outside the state dict); sample_sequences restores it from the writer."""
    capacity, slice_len = 50, 6
    rb = make_sequence_replay(capacity, slice_len=slice_len, batch_size=64, cross_episodes=True)
    data = _stream(0, [4, 9, 3, 7, 5, 6] * 3)  # 102 steps: wrapped twice, cursor mid-array
    for start in range(0, data.shape[0], 17):
        rb.extend(data[start:start + 17])
    assert rb.storage._is_full and rb.storage._last_cursor_index == (102 - 1) % capacity

    def joins(sample) -> int:
        flat = sample().reshape(-1, slice_len)
        return int((flat["t"].diff(dim=1) != 1).any(-1).sum())

    raw = make_sequence_replay(capacity, slice_len=slice_len, batch_size=64, cross_episodes=True)
    raw.load_state_dict(rb.state_dict())
    assert raw.storage._last_cursor_index is None
    # Control: TorchRL's own sampling of the restored buffer joins newest and oldest rows.
    assert sum(joins(raw.sample) for _ in range(10)) > 0

    restored = make_sequence_replay(
        capacity, slice_len=slice_len, batch_size=64, cross_episodes=True
    )
    restored.load_state_dict(rb.state_dict())
    for _ in range(20):
        _check_stream_batch(sample_sequences(restored), slice_len)
    assert restored.storage._last_cursor_index == rb.storage._last_cursor_index


def test_cross_episode_replay_needs_stream_ids_and_is_init():
    rb = make_sequence_replay(100, slice_len=3, batch_size=8, cross_episodes=True)
    rb.extend(_stream(0, [4, 4]).exclude(STREAM))
    assert not rb.can_sample()
    with pytest.raises(KeyError, match=r"stream id \('collector', 'stream_ids'\)"):
        sample_sequences(rb)
    with pytest.raises(KeyError, match="stream id"):
        rb.sample()  # TorchRL's entry point too
    # No fall-back to other boundaries was kept: once the data has stream ids, it samples
    # them (TorchRL's own fall-back would now cut at the stream ids' values as end flags).
    rb.empty()
    rb.extend(_stream(0, [1, 2, 1]))
    rb.extend(_stream(1, [3, 2]))
    assert rb.can_sample()
    for _ in range(10):
        _check_stream_batch(sample_sequences(rb), 3)

    rb = make_sequence_replay(100, slice_len=3, batch_size=2, cross_episodes=True)
    rb.extend(_stream(0, [4, 4]).exclude("is_init"))
    with pytest.raises(KeyError, match="'is_init'"):
        sample_sequences(rb)

    # A custom stream key is read instead.
    rb = make_sequence_replay(
        100, slice_len=3, batch_size=8, cross_episodes=True, stream_key="env_stream"
    )
    data = _stream(0, [2, 2]).exclude(STREAM)
    data["env_stream"] = torch.zeros(4, dtype=torch.long)
    rb.extend(data)
    _check_stream_batch(sample_sequences(rb), 3)


def test_cross_episode_not_enough_data_names_streams():
    rb = make_sequence_replay(100, slice_len=5, batch_size=4, cross_episodes=True)
    rb.extend(_stream(0, [1, 2]))
    rb.extend(_stream(1, [3]))
    with pytest.raises(RuntimeError, match=r"slice_len=5.*no stored env stream has 5 steps"):
        sample_sequences(rb)
    rb.extend(_stream(1, [1, 1], t0=3, first_ep=1))  # stream 1's run is now 5 steps long
    batch = sample_sequences(rb)
    assert (batch["stream_check"] == 1).all() and (batch["t"][:, 0] == 0).all()


def test_default_replay_still_samples_per_episode():
    rb = make_sequence_replay(100, slice_len=3, batch_size=4)
    assert type(rb.sampler) is SliceSampler
    assert rb.sampler.traj_key == TRAJ and rb.sampler.end_key == ("next", "done")
    rb.extend(_stream(0, [2, 2, 4]))  # stream ids are stored, but per-episode sampling
    for _ in range(10):
        batch = sample_sequences(rb)
        assert (batch["ep_check"] == 2).all()
        assert torch.equal(batch["is_init"].squeeze(-1), torch.tensor([[True, False, False]] * 4))
    assert rb.sampler.init_key == "is_init"  # the slice-start marker


def test_replay_keys_declare_what_the_world_model_reads():
    from mspp_torchrl.replay import replay_keys

    keys = replay_keys("pixels")
    assert keys[:3] == ["pixels", "action", "is_init"]
    assert {("next", "pixels"), ("next", "reward"), ("next", "done")} <= set(keys)
    assert replay_keys() == replay_keys("observation")
    with pytest.raises(ValueError, match="obs_key"):
        replay_keys("")
