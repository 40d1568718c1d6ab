"""Sequence replay: fixed-length slices for world-model training.

[`make_sequence_replay`][mspp_torchrl.replay.make_sequence_replay] builds a TorchRL
``TensorDictReplayBuffer`` with a ``SliceSampler(slice_len=L, strict_length=True)``;
[`sample_sequences`][mspp_torchrl.replay.sample_sequences] draws ``B`` slices and returns them
as a ``[B, L]`` TensorDict. Two layouts:

* per episode (default): every slice is ``L`` consecutive transitions of one episode.
  Episodes shorter than ``L`` are never sampled, and no slice crosses an episode boundary or
  the ring buffer's write cursor.
* across episode ends (``cross_episodes=True``, as DreamerV3 samples): every slice is ``L``
  consecutive transitions of one *env stream*, the consecutive episodes of one env in the
  order they were collected. A slice may run over episode ends; the stored ``is_init`` marks
  where a new episode starts inside it, and the world model restarts its latent there (see
  [`WorldModelLoss`][mspp_torchrl.world_model.WorldModelLoss]). So tasks whose episodes end
  early (Gymnasium's Hopper, Walker2d, Ant) can be trained with any ``L``. No slice crosses the
  write cursor or joins two streams.

How episodes (or streams) are identified (checked at sampling time, by TorchRL's
``SliceSampler``):

1. per episode, by the trajectory id under ``traj_key`` when the stored data has it. TorchRL
   collectors write ``("collector", "traj_ids")`` (the default), unique per episode and per
   env. A new episode starts wherever the id changes between two consecutive storage rows.
2. per episode, otherwise by the end flags under ``end_key`` (default ``("next", "done")``):
   an episode ends at a row whose flag is ``True``. This needs the data written in time order
   from a single env stream (``env.rollout`` output, or one chunk after another of the same
   env): two chunks from different envs written back to back would be taken for one episode.
   Use trajectory ids for multi-env collectors.
3. across episodes, by the stream id under ``stream_key`` (default
   ``("collector", "stream_ids")``), which the data must have: one id per env (and per
   collector run), the same for all its episodes. A new stream starts wherever the id
   changes between two consecutive storage rows. [`mspp_torchrl.collect`][mspp_torchrl.collect]
   writes it (``episode_to_replay(..., stream_id=k)``, ``ReplayWriter(first_stream_id=k)``).

Data must be written as 1-D batches in time order, e.g. ``rb.extend(batch.reshape(-1))`` for a
``[n_envs, T]`` collector batch (each env's ``T`` steps then stay contiguous).

The write cursor: once the ring buffer is full, the newest row (the last one written) is
followed in storage by the oldest one. TorchRL's ``SliceSampler`` makes the newest row the end
of its episode / stream, so no slice joins them; a slice may run across the end of the storage
array (row ``capacity - 1`` to row ``0``), which rows written in one go do. The cursor is
kept in the storage object only (not in ``rb.state_dict()``);
[`sample_sequences`][mspp_torchrl.replay.sample_sequences] restores it from the writer when a
full buffer was loaded from a checkpoint.

Pixel replays (``pixel_obs=True``) live in a ``LazyMemmapStorage`` on disk, so a 1e6-step
64 x 64 replay (about 12 GB per stored pixel entry) does not need that much RAM; state replays
use an in-memory ``LazyTensorStorage``.
"""

from __future__ import annotations

import functools
import numbers
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    SliceSampler,
    TensorDictReplayBuffer,
)

__all__ = ["make_sequence_replay", "replay_keys", "sample_sequences"]

#: What the replay keeps of a collected step besides the observation: the action taken and
#: the episode-start flag (the world model restarts its latent there).
STEP_KEYS = ("action", "is_init")
#: What it keeps of the step's ``"next"`` entry besides the next observation.
NEXT_KEYS = ("reward", "done", "terminated", "truncated")

_SCRATCH_PREFIX = "mspp_replay_"


def replay_keys(obs_key: str = "observation") -> list[NestedKey]:
    """The entries of a collected step that the training replay stores.

    The observation under ``obs_key`` and the next one, the action, the episode-start flag,
    the reward and the end flags: what [`WorldModelLoss`][mspp_torchrl.world_model.WorldModelLoss]
    reads. Everything else a collector writes (the policy's belief, the planner's metrics,
    TorchRL's counters) is left out; the collection writers add the trajectory and stream ids.

    Args:
        obs_key: the observation's key, ``"observation"`` or ``"pixels"``.

    Returns:
        The keys, in the order they are selected.

    Raises:
        ValueError: ``obs_key`` is not a non-empty string.

    Examples:
        >>> replay_keys("pixels")  # doctest: +NORMALIZE_WHITESPACE
        ['pixels', 'action', 'is_init', ('next', 'pixels'), ('next', 'reward'),
         ('next', 'done'), ('next', 'terminated'), ('next', 'truncated')]
    """
    if not isinstance(obs_key, str) or not obs_key:
        raise ValueError(f"obs_key must be a non-empty string, got {obs_key!r}")
    return [obs_key, *STEP_KEYS, *[("next", k) for k in (obs_key, *NEXT_KEYS)]]


def _check_positive_int(name: str, value: Any) -> int:
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _to_device(data: TensorDictBase, *, device: torch.device) -> TensorDictBase:
    return data.to(device)


class _StreamSliceSampler(SliceSampler):
    """``SliceSampler`` over env streams (``traj_key`` = the stream key) that refuses data it
    would mis-slice instead of falling back.

    Without the stream key in the storage, TorchRL's ``SliceSampler`` falls back to its
    ``end_key`` for good (also when only asked ``rb.can_sample()``), so later samples would
    cut the data where it should not, or never sample again, even once stream ids are
    written. Without a stored ``is_init`` a slice that runs over an episode end could not be
    told apart from one that does not, and a model would learn the jump from one episode's
    last observation to the next one's first as a transition. Both raise a ``KeyError``
    naming the missing entry instead (``rb.can_sample()`` is ``False`` without stream ids).
    """

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self._has_stream_key = False

    def _get_stop_and_length(self, storage, fallback=True):
        # Never the end-key fall-back: a missing stream key stays a KeyError.
        return super()._get_stop_and_length(storage, fallback=False)

    def sample(self, storage, batch_size: int):
        if not self._has_stream_key and len(storage):
            # Entries are never removed from a storage: once seen, the key stays.
            if unravel_key(self.traj_key) not in storage[:].keys(include_nested=True):
                raise KeyError(
                    f"cross_episodes=True samples along env streams, but the stored data has "
                    f"no stream id {self.traj_key!r}: write one id per env stream with the "
                    f"data (mspp_torchrl.collect.episode_to_replay(..., stream_id=k) or "
                    f"ReplayWriter(first_stream_id=k))"
                )
            self._has_stream_key = True
        index, info = super().sample(storage, batch_size)
        if self.init_key not in info:  # only set when the storage has the flag
            raise KeyError(
                f"cross_episodes=True needs the episode-start flag {self.init_key!r} stored "
                f"with the data (TorchRL's InitTracker; make_env adds it): without it a "
                f"slice that runs over an episode end cannot be reset there"
            )
        return index, info

    def __getstate__(self):
        state = super().__getstate__()
        state["_has_stream_key"] = False  # re-checked against whatever storage it meets
        return state


def make_sequence_replay(
    capacity: int,
    *,
    slice_len: int,
    batch_size: int,
    pixel_obs: bool = False,
    scratch_dir: str | os.PathLike | None = None,
    traj_key: NestedKey | None = ("collector", "traj_ids"),
    end_key: NestedKey = ("next", "done"),
    cross_episodes: bool = False,
    stream_key: NestedKey = ("collector", "stream_ids"),
    device: torch.device | str = "cpu",
) -> TensorDictReplayBuffer:
    """Builds a replay buffer that samples ``batch_size`` slices of ``slice_len`` steps.

    The buffer's own ``batch_size`` is ``batch_size * slice_len``: ``rb.sample()`` returns the
    ``B`` slices concatenated along one dim (TorchRL's convention), and
    ``sample_sequences(rb)`` returns them as ``[B, L]``. The sampler is
    ``SliceSampler(slice_len=slice_len, traj_key=traj_key, end_key=end_key,
    strict_length=True, cache_values=True, truncated_key=None)``:

    * ``strict_length=True``: only windows of exactly ``slice_len`` steps inside one stored
      episode are drawn (uniformly over the stored windows of each episode, episodes drawn
      uniformly); shorter episodes are skipped.
    * ``truncated_key=None``: the sampled ``done`` / ``terminated`` / ``truncated`` entries are
      the stored environment flags; slice ends are not re-labelled as truncated.
    * ``cache_values=True``: episode boundaries are computed once per storage write, not on
      every sample.
    * when the stored data has ``is_init`` (``InitTracker``), the sampler sets it ``True`` at
      the first step of every slice (TorchRL's ``init_key`` default, OR-ed with the stored
      flag), so a recurrent model restarts its state at each slice start.

    With ``cross_episodes=True`` the sampler splits the storage by ``stream_key`` instead of
    by episode (``traj_key`` and ``end_key`` are not used): a slice is ``slice_len``
    consecutive transitions of one env stream and may run over episode ends, so episodes
    shorter than ``slice_len`` are sampled too (DreamerV3's replay does the same). Streams
    are drawn uniformly, then a start uniformly among the stream's windows; a slice may start
    on any row, an episode's first one included. The sampled ``is_init`` is the stored flag
    (``True`` at every episode start inside the slice) plus ``True`` at the slice's first step,
    which the world-model loss reads to restart its latent. The stored data must have
    ``stream_key`` and ``is_init``; sampling raises a ``KeyError`` naming the one missing.

    Storage: ``LazyTensorStorage(capacity, device=device)`` for states; for
    ``pixel_obs=True`` a ``LazyMemmapStorage`` (CPU, on disk) in a fresh directory
    (``rb.storage.scratch_dir``) whose files are created on the first ``extend``; sampled
    batches are then moved to ``device`` by a sample-time transform. With
    ``scratch_dir=None`` that directory is a new temporary one, deleted when the storage is
    garbage-collected or the process exits; with a ``scratch_dir`` it is a new
    ``mspp_replay_*`` sub-directory, created there and kept (nothing already in
    ``scratch_dir`` is read, overwritten or deleted). ``scratch_dir`` is ignored for state
    replays. Every stored entry of a pixel replay is memory-mapped, ``("next", "pixels")``
    included (two frames per transition on disk).

    Args:
        capacity: maximum number of transitions kept (oldest overwritten first).
        slice_len: ``L``, the length of every sampled slice; at most ``capacity``.
        batch_size: ``B``, the number of slices per sample.
        pixel_obs: store on disk with ``LazyMemmapStorage`` (use for pixel observations).
        scratch_dir: parent directory of the memmap files (pixel replays only); created if
            missing. ``None``: a temporary directory, cleaned up automatically.
        traj_key: key of per-episode ids, used when the stored data has it; ``None`` to
            always use ``end_key``.
        end_key: key of the end-of-episode flags, used when ``traj_key`` is ``None`` or
            missing from the data.
        cross_episodes: sample slices of env streams that may run over episode ends
            (``False``: slices inside one episode).
        stream_key: key of the per-stream ids (``cross_episodes=True`` only).
        device: device of the sampled batches.

    Returns:
        A ``TensorDictReplayBuffer``. Sample it with ``sample_sequences(rb)`` for ``[B, L]``
        batches (or ``rb.sample()`` for the flat ``[B * L]`` layout).

    Raises:
        ValueError: ``capacity``, ``slice_len`` or ``batch_size`` not a positive integer,
            ``slice_len > capacity``, ``pixel_obs`` or ``cross_episodes`` not a bool, or
            ``scratch_dir`` an existing file.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from mspp_torchrl.replay import make_sequence_replay, sample_sequences
        >>> rb = make_sequence_replay(1000, slice_len=4, batch_size=3)
        >>> ep = lambda i, n: TensorDict({
        ...     "step_count": torch.arange(n),
        ...     ("collector", "traj_ids"): torch.full((n,), i),
        ...     ("next", "done"): torch.arange(n) == n - 1,
        ... }, batch_size=[n])
        >>> _ = rb.extend(ep(0, 10)); _ = rb.extend(ep(1, 2)); _ = rb.extend(ep(2, 6))
        >>> batch = sample_sequences(rb)
        >>> batch.batch_size
        torch.Size([3, 4])
        >>> bool((batch["step_count"].diff(dim=1) == 1).all())  # consecutive steps
        True
        >>> bool((batch["collector", "traj_ids"] != 1).all())  # episode 1 is too short
        True

        Across episode ends: episodes of 2 and 3 steps, one env stream, slices of 4.

        >>> rb = make_sequence_replay(1000, slice_len=4, batch_size=2, cross_episodes=True)
        >>> for i, n in enumerate([2, 3, 2, 3]):
        ...     _ = rb.extend(ep(i, n).update({
        ...         "is_init": torch.arange(n) == 0,
        ...         ("collector", "stream_ids"): torch.zeros(n, dtype=torch.long)}))
        >>> batch = sample_sequences(rb)
        >>> batch.batch_size
        torch.Size([2, 4])
        >>> ids = batch["collector", "traj_ids"]
        >>> starts = torch.cat([torch.ones(2, 1, dtype=torch.bool), ids[:, 1:] != ids[:, :-1]], 1)
        >>> torch.equal(batch["is_init"], starts)  # True at the slice start and episode starts
        True
    """
    capacity = _check_positive_int("capacity", capacity)
    slice_len = _check_positive_int("slice_len", slice_len)
    batch_size = _check_positive_int("batch_size", batch_size)
    if slice_len > capacity:
        raise ValueError(
            f"slice_len must be <= capacity, got slice_len={slice_len} and capacity={capacity}"
        )
    if not isinstance(pixel_obs, bool):
        raise ValueError(f"pixel_obs must be a bool, got {pixel_obs!r}")
    if not isinstance(cross_episodes, bool):
        raise ValueError(f"cross_episodes must be a bool, got {cross_episodes!r}")
    device = torch.device(device)
    common = dict(slice_len=slice_len, strict_length=True, cache_values=True, truncated_key=None)
    if cross_episodes:
        # The stream key serves as both split signals: with the key missing the sampler
        # never falls back to cutting at episode ends (_StreamSliceSampler raises first).
        sampler = _StreamSliceSampler(traj_key=stream_key, end_key=stream_key, **common)
    else:
        sampler = SliceSampler(traj_key=traj_key, end_key=end_key, **common)
    if pixel_obs:
        if scratch_dir is None:
            path = tempfile.mkdtemp(prefix=_SCRATCH_PREFIX)
            auto_cleanup = True
        else:
            parent = Path(scratch_dir)
            if parent.exists() and not parent.is_dir():
                raise ValueError(f"scratch_dir must be a directory, got file {str(parent)!r}")
            parent.mkdir(parents=True, exist_ok=True)
            path = tempfile.mkdtemp(prefix=_SCRATCH_PREFIX, dir=parent)
            auto_cleanup = False
        storage = LazyMemmapStorage(
            capacity, scratch_dir=path, device="cpu", existsok=False, auto_cleanup=auto_cleanup
        )
    else:
        storage = LazyTensorStorage(capacity, device=device)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size * slice_len)
    if pixel_obs and device.type != "cpu":
        rb.append_transform(functools.partial(_to_device, device=device))
    return rb


def _restore_write_cursor(rb: TensorDictReplayBuffer) -> None:
    """Gives a full storage loaded from a checkpoint its last-written row back.

    ``SliceSampler`` ends a trajectory at the storage's last-written row, so that no slice
    runs from the newest rows into the oldest ones. The storage keeps that row outside its
    ``state_dict``: after ``rb.load_state_dict`` (or re-pointing a memmap storage) it is
    unknown until the next write, and a full buffer would look like one ring. The writer's
    cursor (saved) is the row after it.
    """
    storage = rb.storage
    if not getattr(storage, "_is_full", False) or storage._last_cursor_index is not None:
        return
    cursor = getattr(rb._writer, "_cursor", None)
    if isinstance(cursor, numbers.Integral) or (
        isinstance(cursor, torch.Tensor) and cursor.numel() == 1
    ):
        storage._set_last_cursor((int(cursor) - 1) % storage.max_size)


def sample_sequences(rb: TensorDictReplayBuffer) -> TensorDictBase:
    """Samples ``B`` slices of ``L`` steps as a ``[B, L]`` TensorDict.

    ``L`` is the sampler's ``slice_len`` and ``B = rb.batch_size // L``. Along dim 1 the steps
    are consecutive transitions of one episode (of one env stream for a
    ``cross_episodes=True`` replay); every stored entry keeps its trailing shape (e.g.
    ``pixels`` ``[B, L, 3, 64, 64]`` uint8, ``("next", "reward")`` ``[B, L, 1]``) and TorchRL
    adds ``index`` ``[B, L, 1]`` (storage rows). With stored ``is_init``,
    ``batch["is_init"][:, 0]`` is ``True``, and so is every step where an episode starts.

    A full buffer restored from a checkpoint first gets its last-written row back from the
    writer's cursor (the storage does not save it), so that no slice joins the newest rows
    to the oldest ones.

    Args:
        rb: a buffer from ``make_sequence_replay`` (any ``TensorDictReplayBuffer`` whose
            sampler is a ``SliceSampler`` with ``slice_len`` set works).

    Returns:
        The ``[B, L]`` batch.

    Raises:
        ValueError: the buffer's sampler is not a ``SliceSampler`` with ``slice_len``.
        RuntimeError: the buffer is empty, or no stored episode (env stream) has ``L``
            steps yet.
        KeyError: ``cross_episodes=True`` and the stored data has no stream id or no
            ``is_init``.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> from mspp_torchrl.replay import make_sequence_replay, sample_sequences
        >>> env = make_env("dmc:cartpole-balance", seed=0)
        >>> rb = make_sequence_replay(100, slice_len=5, batch_size=2)
        >>> _ = rb.extend(env.rollout(20))  # no traj ids: episodes end at ("next", "done")
        >>> batch = sample_sequences(rb)
        >>> batch["observation"].shape, batch["next", "reward"].shape
        (torch.Size([2, 5, 5]), torch.Size([2, 5, 1]))
        >>> bool((batch["next", "observation"][:, :-1] == batch["observation"][:, 1:]).all())
        True
        >>> env.close()
    """
    sampler = getattr(rb, "sampler", None)
    slice_len = getattr(sampler, "slice_len", None)
    if not isinstance(sampler, SliceSampler) or slice_len is None:
        raise ValueError(
            f"rb must use a SliceSampler with slice_len set (see make_sequence_replay), "
            f"got sampler {sampler!r}"
        )
    if len(rb) == 0:
        raise RuntimeError(
            f"cannot sample sequences of slice_len={slice_len}: the replay buffer is empty"
        )
    _restore_write_cursor(rb)
    try:
        flat = rb.sample()
    except RuntimeError as err:
        if "sufficient length" not in str(err):
            raise
        what = (
            "env stream" if isinstance(sampler, _StreamSliceSampler) else "episode"
        )
        raise RuntimeError(
            f"cannot sample sequences of slice_len={slice_len}: no stored {what} has "
            f"{slice_len} steps yet ({len(rb)} transitions stored); collect more data first"
        ) from err
    return flat.reshape(-1, slice_len)
