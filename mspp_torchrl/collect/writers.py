"""Collected batches -> replay rows, with episode and env-stream ids.

[`ReplayWriter`][mspp_torchrl.collect.ReplayWriter] (``multi``/``ray``: whole episodes over batch
ends), [`batch_to_replay`][mspp_torchrl.collect.batch_to_replay] (its stateless counterpart),
[`episode_to_replay`][mspp_torchrl.collect.episode_to_replay] (``sync``: one whole episode) and
[`completed_episodes`][mspp_torchrl.collect.completed_episodes] (the returns and lengths of the
episodes that end in a batch). Importable from [`mspp_torchrl.collect`][mspp_torchrl.collect].
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = [
    "STREAM_KEY",
    "TRAJ_KEY",
    "ReplayWriter",
    "batch_to_replay",
    "completed_episodes",
    "episode_to_replay",
]

#: The replay's trajectory key (what ``SliceSampler`` splits episodes on).
TRAJ_KEY = ("collector", "traj_ids")
#: The replay's env-stream key (what a ``cross_episodes=True`` replay splits streams on).
STREAM_KEY = ("collector", "stream_ids")


def _rows(batch: TensorDictBase) -> TensorDictBase:
    """``[..., T]`` -> ``[R, T]``: one row per env stream (worker-major order)."""
    if batch.ndim == 1:
        return batch.unsqueeze(0)
    return batch.reshape(-1, batch.shape[-1])


def _flag(rows: TensorDictBase, key: NestedKey) -> torch.Tensor:
    return rows.get(key).reshape(rows.shape).bool()


def _check_id(name: str, value: Any) -> int:
    if not isinstance(value, (numbers.Integral, np.integer)) or isinstance(value, bool) or (
        value < 0
    ):
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)


def _set_ids(rows: TensorDictBase, key: NestedKey, ids: torch.Tensor) -> None:
    rows.set(key, ids.to(device=rows.device, dtype=torch.int64))


def episode_to_replay(
    episode: TensorDictBase,
    traj_id: int,
    *,
    keys: Sequence[NestedKey] | None = None,
    stream_id: int | None = None,
) -> TensorDictBase:
    """The replay rows of one whole episode of the ``sync`` engine.

    Keeps ``keys`` (``None``: all) of ``episode`` (``[T]``, in time order, e.g. from
    [`collect_sync_episode`][mspp_torchrl.collect.collect_sync_episode]) and sets
    ``("collector", "traj_ids")`` to ``traj_id`` on every row (the collector's own ids restart
    at 0 with every fresh collector, so they are replaced). With ``stream_id`` it also sets
    ``("collector", "stream_ids")``: give every episode of the same env the same id, and write
    them in the order they were collected, so that a ``cross_episodes=True`` replay samples
    slices across their ends.

    Args:
        episode: the episode, ``[T]`` with ``T >= 1``.
        traj_id: its id, unique over the replay.
        keys: entries to keep (``None``: all); the ids are added.
        stream_id: the env stream's id (``None``: no stream id written).

    Returns:
        The ``[T]`` rows (a new tensordict; ``episode`` is not modified).

    Raises:
        ValueError: ``episode`` not 1-D or empty, or an id not an integer >= 0.

    Examples:
        >>> from tensordict import TensorDict
        >>> ep = TensorDict({"t": torch.arange(3), "is_init": torch.tensor([True, False, False])},
        ...                 [3])
        >>> rows = episode_to_replay(ep, 7, keys=["t"], stream_id=0)
        >>> rows["collector", "traj_ids"].tolist(), rows["collector", "stream_ids"].tolist()
        ([7, 7, 7], [0, 0, 0])
        >>> sorted(rows.keys())
        ['collector', 't']
    """
    if episode.ndim != 1 or episode.shape[0] < 1:
        raise ValueError(
            f"episode must be a non-empty 1-D tensordict [T], got batch_size "
            f"{tuple(episode.batch_size)}"
        )
    traj_id = _check_id("traj_id", traj_id)
    rows = episode.select(*keys) if keys is not None else episode.copy()
    n = episode.shape[0]
    _set_ids(rows, TRAJ_KEY, torch.full((n,), traj_id))
    if stream_id is not None:
        _set_ids(rows, STREAM_KEY, torch.full((n,), _check_id("stream_id", stream_id)))
    return rows


def batch_to_replay(
    batch: TensorDictBase,
    first_id: int,
    keys: Sequence[NestedKey] | None = None,
    *,
    first_stream_id: int | None = None,
) -> tuple[TensorDictBase, int]:
    """Flattens one collected batch into 1-D replay rows with unique episode-piece ids.

    Stateless: an episode that runs past the end of the batch is cut there (its continuation
    in the next batch gets a new id). ``train`` writes with
    [`ReplayWriter`][mspp_torchrl.collect.ReplayWriter], which holds such tails back and writes
    every episode whole.

    ``batch`` is ``[T]`` (one env) or ``[..., T]`` (e.g. ``[workers, envs, T]`` or
    ``[workers * envs, T]``); each leading index is one env's time-ordered stream. Every
    stream is cut where an episode starts (``is_init``, or ``("next", "done")`` at the step
    before) and at its first step; piece ``j`` (counted over streams in order, then time) gets
    id ``first_id + j`` under ``("collector", "traj_ids")``. A partial episode at the end of
    a batch is thus never glued to the next stream or to its own continuation in the next
    batch (which gets a new id): ``SliceSampler`` slices stay inside one worker, env,
    episode and batch. Rows are written stream after stream, each in time order. With
    ``first_stream_id``, stream ``k``'s rows also get ``("collector", "stream_ids")``
    ``first_stream_id + k``.

    Args:
        batch: the collector's output, with ``is_init`` and ``("next", "done")``.
        first_id: the first id to use (ids must be unique over the whole replay).
        keys: entries to keep (``None``: all); the id is added.
        first_stream_id: the first env-stream id (``None``: no stream ids written).

    Returns:
        ``(rows, next_id)``: the ``[R * T]`` rows and the first unused id.

    Examples:
        >>> from tensordict import TensorDict
        >>> T = 6
        >>> done = torch.zeros(2, T, 1, dtype=torch.bool)
        >>> done[0, 3] = True  # worker 0's episode ends at t = 3, the next one starts at 4
        >>> init = torch.zeros(2, T, 1, dtype=torch.bool)
        >>> init[0, 4] = True
        >>> batch = TensorDict({"is_init": init, ("next", "done"): done,
        ...                     "t": torch.arange(T).expand(2, T)}, [2, T])
        >>> rows, next_id = batch_to_replay(batch, first_id=10, keys=["t"], first_stream_id=4)
        >>> rows["collector", "traj_ids"].tolist(), next_id
        ([10, 10, 10, 10, 11, 11, 12, 12, 12, 12, 12, 12], 13)
        >>> rows["collector", "stream_ids"].tolist()
        [4, 4, 4, 4, 4, 4, 5, 5, 5, 5, 5, 5]
    """
    if first_stream_id is not None:
        first_stream_id = _check_id("first_stream_id", first_stream_id)
    rows = _rows(batch)
    n_rows, steps = rows.shape
    start = _flag(rows, "is_init").clone()
    start[:, 1:] |= _flag(rows, ("next", "done"))[:, :-1]
    start[:, 0] = True
    piece = start.reshape(-1).cumsum(0) - 1
    out = rows.reshape(-1)
    if keys is not None:
        out = out.select(*keys)
    out.set(TRAJ_KEY, (piece + int(first_id)).to(torch.int64))
    if first_stream_id is not None:
        stream = torch.arange(n_rows, device=start.device).repeat_interleave(steps)
        _set_ids(out, STREAM_KEY, stream + first_stream_id)
    return out, int(first_id) + int(start.sum())


class ReplayWriter:
    """Writes the batches of one collector to the replay, one id per whole episode.

    Stateful counterpart of [`batch_to_replay`][mspp_torchrl.collect.batch_to_replay], kept for the
    run (``train`` builds one per ``train`` call, next to the persistent collector). ``batch`` is
    ``[T]`` or ``[..., T]``; each leading index is one env's time-ordered stream, the same env in
    every batch. Every stream is cut where an episode starts (``is_init``, or ``("next", "done")``
    at the step before). The steps after the stream's last episode start are held back
    unless its last step is ``done`` (the episode goes on in the next batch) and are put in
    front of the same stream in the next call, so an episode that crosses a batch end is
    written once, whole, when it ends: one id, contiguous in the rows. Pieces get ids
    ``first_id, first_id + 1, ...`` when they are written (streams in order, then time), so
    ids are unique over workers, envs and batches, never shared by two episodes, and the
    replay's ``SliceSampler`` draws no slice across workers, envs or episodes.

    Not written: held-back tails
        ([`pending_frames`][mspp_torchrl.collect.ReplayWriter.pending_frames]) until their episode
        ends; they are
    not checkpointed (a resumed run restarts the workers, whose envs begin new episodes, and
    gets a new writer). A stream whose first step is not an episode start and that has no
    held-back tail (a writer attached to a running collector) starts with a piece of its
    own; a held-back tail whose stream continues with a new episode (``is_init``) without
    the old one ending is written as a piece of its own.

    Env streams: with ``first_stream_id``, stream ``k``'s rows also get
    ``("collector", "stream_ids")`` ``first_stream_id + k`` (`STREAM_KEY`), in every batch;
    the episodes of one stream are written in the order they end, so a ``cross_episodes=True``
    replay samples slices over their ends. Use a new range for a new collector.

    Args:
        keys: entries to keep (``None``: all); the id is added under ``TRAJ_KEY``.
        first_stream_id: the first env-stream id (``None``: no stream ids written).

    Examples:
        >>> from tensordict import TensorDict
        >>> def batch(done_at, init_at, t0):  # one env, 4 steps
        ...     done = torch.zeros(1, 4, 1, dtype=torch.bool)
        ...     init = torch.zeros(1, 4, 1, dtype=torch.bool)
        ...     done[0, done_at], init[0, init_at] = True, True
        ...     return TensorDict({"is_init": init, ("next", "done"): done,
        ...                        "t": torch.arange(t0, t0 + 4).unsqueeze(0)}, [1, 4])
        >>> writer = ReplayWriter(keys=["t"])
        >>> rows, next_id = writer.write(batch([1], [0, 2], 0), first_id=0)  # ends at t = 1
        >>> rows["t"].tolist(), rows["collector", "traj_ids"].tolist(), writer.pending_frames
        ([0, 1], [0, 0], 2)
        >>> rows, next_id = writer.write(batch([2], [3], 4), first_id=next_id)  # t = 2..6
        >>> rows["t"].tolist(), rows["collector", "traj_ids"].tolist(), next_id
        ([2, 3, 4, 5, 6], [1, 1, 1, 1, 1], 2)
        >>> writer = ReplayWriter(keys=["t"], first_stream_id=3)
        >>> rows, _ = writer.write(batch([1], [0, 2], 0), first_id=0)
        >>> rows["collector", "stream_ids"].tolist()
        [3, 3]
    """

    def __init__(
        self, keys: Sequence[NestedKey] | None = None, *, first_stream_id: int | None = None
    ):
        self.keys = None if keys is None else list(keys)
        self.first_stream_id = (
            None if first_stream_id is None else _check_id("first_stream_id", first_stream_id)
        )
        self._tails: list[TensorDictBase | None] | None = None

    @property
    def pending_frames(self) -> int:
        """Frames collected but held back (unfinished episodes at the ends of the streams)."""
        return sum(int(t.numel()) for t in self._tails or () if t is not None)

    def reset(self) -> None:
        """Drops the held-back tails (e.g. when the collector is restarted)."""
        self._tails = None

    def write(self, batch: TensorDictBase, first_id: int) -> tuple[TensorDictBase, int]:
        """The rows to add to the replay for ``batch``, and the first unused id.

        Args:
            batch: the collector's output, with ``is_init`` and ``("next", "done")``.
            first_id: the first id to use (ids must be unique over the whole replay).

        Returns:
            ``(rows, next_id)``: the 1-D rows of every episode piece that is complete now
            (possibly none: a ``[0]`` tensordict), streams in order, each in time order.
        """
        rows = _rows(batch)
        n_rows = rows.shape[0]
        if self._tails is None:
            self._tails = [None] * n_rows
        elif len(self._tails) != n_rows:
            raise ValueError(f"batch has {n_rows} env streams, the writer's earlier batches "
                             f"had {len(self._tails)}")
        init = _flag(rows, "is_init")
        done = _flag(rows, ("next", "done"))
        data = rows if self.keys is None else rows.select(*self.keys)
        next_id = int(first_id)
        out = []
        for r in range(n_rows):
            tail = self._tails[r]
            start = init[r].clone()
            start[1:] |= done[r, :-1]
            if tail is None:
                start[0] = True
                stream = data[r]
            else:  # the tail is one piece: its first step starts it, its last is not done
                head = torch.zeros(tail.shape[0], dtype=torch.bool, device=start.device)
                head[0] = True
                start = torch.cat([head, start])
                stream = torch.cat([tail, data[r]])
            if bool(done[r, -1]):
                cut = stream.shape[0]
            else:
                cut = int(start.nonzero()[-1, 0])
            self._tails[r] = stream[cut:].clone() if cut < stream.shape[0] else None
            if cut == 0:
                continue
            piece = start[:cut].cumsum(0) - 1 + next_id
            written = stream[:cut]
            written.set(TRAJ_KEY, piece.to(torch.int64).to(written.device))
            if self.first_stream_id is not None:
                _set_ids(written, STREAM_KEY, torch.full((cut,), self.first_stream_id + r))
            out.append(written)
            next_id += int(start[:cut].sum())
        if not out:
            empty = data.reshape(-1)[:0].clone()
            empty.set(TRAJ_KEY, torch.zeros(0, dtype=torch.int64, device=empty.device))
            if self.first_stream_id is not None:
                _set_ids(empty, STREAM_KEY, torch.zeros(0, dtype=torch.int64))
            return empty, next_id
        return torch.cat(out), next_id


def completed_episodes(batch: TensorDictBase) -> list[tuple[float, int]]:
    """``(return, length)`` of every episode that ends in ``batch``, streams in order.

    Read at the episode's last step from ``("next", "episode_reward")`` (TorchRL's
    ``RewardSum``) and ``("next", "step_count")`` (``StepCounter``), so an episode that
    started in an earlier batch reports its whole return and length.

    Examples:
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False, True, False], [False, False, True]]).unsqueeze(-1)
        >>> batch = TensorDict({("next", "done"): done,
        ...                     ("next", "episode_reward"): torch.ones(2, 3, 1) * 2,
        ...                     ("next", "step_count"): torch.full((2, 3, 1), 7)}, [2, 3])
        >>> completed_episodes(batch)
        [(2.0, 7), (2.0, 7)]
    """
    rows = _rows(batch)
    done = _flag(rows, ("next", "done"))
    returns = rows.get(("next", "episode_reward")).reshape(rows.shape)
    lengths = rows.get(("next", "step_count")).reshape(rows.shape)
    idx = done.nonzero()
    return [(float(returns[r, t]), int(lengths[r, t])) for r, t in idx.tolist()]
