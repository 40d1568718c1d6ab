"""Collection engines: the in-process loop, TorchRL's ``MultiSyncCollector`` and ``RayCollector``.

``train(cfg)`` acts with the real-world policy (encoder -> posterior -> CEM planner -> prior)
through one of three engines, chosen by ``collector=`` in the config:

* ``sync`` (default): one env in the training process; every collection phase is one whole
  episode from a fresh TorchRL ``Collector``
  ([`collect_sync_episode`][mspp_torchrl.collect.collect_sync_episode]).
* ``multi``: TorchRL's `MultiSyncCollector`, ``num_workers``
  spawned processes, each running a ``Collector`` over ``envs_per_worker`` envs (a
  ``SerialEnv`` when more than one, so the planner plans for all of them in one batched call).
* ``ray``: TorchRL's `RayCollector` with
  ``num_workers`` Ray actors laid out the same way, on a local Ray cluster or on the one at
  ``ray_address``.

[`ParallelCollector`][mspp_torchrl.collect.ParallelCollector] keeps the ``multi``/``ray`` collector
alive across collection phases (spawning workers takes seconds), pushes the trained weights to the
workers with the collector's own ``update_policy_weights_`` and shuts everything down at the end.
Each worker builds its envs with a picklable [`EnvFactory`][mspp_torchrl.collect.EnvFactory] (own
env seeds, the RSSM-belief primer appended, so every env carries its own RSSM state), and acts on a
*copy* of the policy: the workers see new weights only when they are pushed, never half-way through
a phase.

[`ReplayWriter`][mspp_torchrl.collect.ReplayWriter] turns the collected ``[..., T]`` batches of one
run into replay rows whose ``("collector", "traj_ids")`` are unique across workers, envs and
batches, one id per *whole* episode: every env's stream is split at episode starts, the unfinished
episode at the end of a stream is held back and written, with its continuation in the next batch,
once it ends; so the replay's ``SliceSampler`` never draws a slice across workers, envs or episodes,
and an episode that runs past the end of a batch is one contiguous trajectory.
[`batch_to_replay`][mspp_torchrl.collect.batch_to_replay] is its stateless counterpart for a single
batch (it also cuts at the batch's ends), and
[`episode_to_replay`][mspp_torchrl.collect.episode_to_replay] the ``sync`` engine's (one whole
episode from [`collect_sync_episode`][mspp_torchrl.collect.collect_sync_episode]).

Env streams: given a first stream id, all three also write ``("collector", "stream_ids")``
(`STREAM_KEY`), one id per env stream, the same for all its episodes (``sync``: the single
env is one stream; ``multi``/``ray``: stream ``first_stream_id + k`` is env ``k`` of the
worker-major ``[num_workers * envs_per_worker]`` layout, so ids are unique across workers and
envs). A replay made with ``make_sequence_replay(..., cross_episodes=True)`` samples slices
along these streams, over episode ends (see [`mspp_torchrl.replay`][mspp_torchrl.replay]).
Use a fresh range of stream ids for every new collector (for instance per training session),
so that a stream never continues across two collectors' envs.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import numbers
import random
import signal
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

if TYPE_CHECKING:
    from torch import nn
    from torchrl.envs import EnvBase
    from torchrl.envs.transforms import TensorDictPrimer

__all__ = [
    "STREAM_KEY",
    "TRAJ_KEY",
    "EnvFactory",
    "ParallelCollector",
    "ReplayWriter",
    "batch_to_replay",
    "collect_sync_episode",
    "completed_episodes",
    "env_seeds",
    "episode_to_replay",
    "init_ray",
    "make_env_factories",
    "worker_seed",
]

#: The replay's trajectory key (what ``SliceSampler`` splits episodes on).
TRAJ_KEY = ("collector", "traj_ids")
#: The replay's env-stream key (what a ``cross_episodes=True`` replay splits streams on).
STREAM_KEY = ("collector", "stream_ids")
#: ``total_frames`` of a never-ending ``RayCollector`` (it stops at ``collected >= total``).
_ENDLESS = 2**62


def env_seeds(seed: int, num_envs: int, phase: int = 0) -> list[int]:
    """Seeds of the ``num_envs`` envs of a collector started after ``phase`` phases.

    Env ``k`` (worker ``k // envs_per_worker``, env ``k % envs_per_worker``) gets a seed in
    ``[0, 2**32)`` derived with `numpy.random.SeedSequence` from ``(seed, k, phase)``
    (with a spawn key of its own, so it is not the entropy of
    [`worker_seed`][mspp_torchrl.collect.worker_seed] either): distinct envs, distinct runs of a
    multi-seed study (``seed + k`` would give the seed-0 run's env 1 the seed-1 run's env 0), and a
    collector restarted on resume does not replay the initial states of the first episodes. Distinct
    ``(seed, k, phase)`` give distinct seeds up to the (about ``n**2 / 2**33``) chance of a 32-bit
    hash collision.

    Examples:
        >>> env_seeds(0, 4) == env_seeds(0, 4)
        True
        >>> len(set(env_seeds(0, 2) + env_seeds(1, 2) + env_seeds(0, 2, phase=1)))
        6
        >>> all(0 <= s < 2**32 for s in env_seeds(7, 3, phase=5))
        True
    """
    return [
        int(np.random.SeedSequence([seed, k, phase], spawn_key=(1,)).generate_state(1)[0])
        & 0xFFFFFFFF
        for k in range(num_envs)
    ]


def worker_seed(seed: int, worker: int, phase: int = 0) -> int:
    """Seed of worker ``worker``'s torch/numpy/``random`` RNGs (exploration and CEM noise).

    Derived with `numpy.random.SeedSequence` from ``(seed, worker, phase)``, so workers
    draw independent noise streams (an unseeded process would start from torch's fixed
    default seed: every worker would draw the same noise).

    Examples:
        >>> worker_seed(0, 0) == worker_seed(0, 0) != worker_seed(0, 1)
        True
    """
    return int(np.random.SeedSequence([seed, worker, phase]).generate_state(1)[0])


@dataclasses.dataclass(frozen=True)
class EnvFactory:
    """Picklable env constructor for collector workers (the ``create_env_fn`` of one worker).

    Calling it builds ``len(seeds)`` envs with [`make_env`][mspp_torchrl.envs.make_env] (one per
    seed), appends a clone of ``primer`` (the policy's
    [`make_tensordict_primer`][mspp_torchrl.policy.RealWorldPolicy.make_tensordict_primer]) to each,
    and returns the env, or a ``SerialEnv`` over them when there are several (batch
    ``[len(seeds)]``). Called in the worker process, it also prepares that process: ``num_threads``
    torch threads, torch/numpy/``random`` seeded with ``process_seed``, deterministic algorithms,
    and SIGINT ignored (``ignore_sigint``: Ctrl-C reaches the whole process group; the
    training process handles it and shuts the workers down).

    Args:
        env: task name, e.g. ``"dmc:cartpole-balance"``.
        seeds: one seed per env (see [`env_seeds`][mspp_torchrl.collect.env_seeds]).
        from_pixels: pixel observations.
        frame_skip: simulator steps per agent step.
        image_size: frame size for pixel envs.
        primer: the ``TensorDictPrimer`` carrying the RSSM belief (``None``: none appended).
        process_seed: seed of the worker process's RNGs (``None``: left alone).
        num_threads: torch threads of the worker (``None``: left alone).
        deterministic: call ``torch.use_deterministic_algorithms(True)`` in the worker.
        ignore_sigint: ignore SIGINT in the worker.

    Examples:
        >>> import pickle
        >>> factory = EnvFactory("dmc:cartpole-balance", seeds=(0, 1), frame_skip=8)
        >>> env = pickle.loads(pickle.dumps(factory)).make(0)  # builds env 0 only
        >>> env.reset()["observation"].shape
        torch.Size([5])
        >>> env.close()
    """

    env: str
    seeds: tuple[int, ...] = (0,)
    from_pixels: bool = False
    frame_skip: int = 2
    image_size: int = 64
    primer: Any = None
    process_seed: int | None = None
    num_threads: int | None = None
    deterministic: bool = False
    ignore_sigint: bool = False

    def make(self, index: int):
        """Builds env ``index`` (seed ``seeds[index]``) with the primer appended."""
        from mspp_torchrl.envs import make_env

        env = make_env(self.env, from_pixels=self.from_pixels, frame_skip=self.frame_skip,
                       seed=int(self.seeds[index]), image_size=self.image_size, device="cpu")
        if self.primer is not None:
            env.append_transform(self.primer.clone())
        return env

    def __call__(self):
        if self.num_threads:
            torch.set_num_threads(self.num_threads)
        if self.process_seed is not None:
            torch.manual_seed(self.process_seed)
            np.random.seed(self.process_seed % 2**32)
            random.seed(self.process_seed)
        if self.deterministic:
            torch.use_deterministic_algorithms(True)
        if self.ignore_sigint and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        if len(self.seeds) == 1:
            return self.make(0)
        from torchrl.envs import SerialEnv

        return SerialEnv(len(self.seeds),
                         [functools.partial(self.make, i) for i in range(len(self.seeds))])


def make_env_factories(
    env: str,
    *,
    num_workers: int,
    envs_per_worker: int,
    seed: int,
    primer: TensorDictPrimer | None,
    phase: int = 0,
    from_pixels: bool = False,
    frame_skip: int = 2,
    image_size: int = 64,
    deterministic: bool = False,
) -> list[EnvFactory]:
    """One [`EnvFactory`][mspp_torchrl.collect.EnvFactory] per worker, with the seeds of
    [`env_seeds`][mspp_torchrl.collect.env_seeds] and
    [`worker_seed`][mspp_torchrl.collect.worker_seed] (one torch thread per worker, SIGINT ignored
    there).

    Args:
        env: task name.
        num_workers: workers (processes or Ray actors).
        envs_per_worker: envs stepped together by each worker.
        seed: the run's seed.
        primer: the policy's belief primer.
        phase: collection phases done before this collector starts (0 for a new run).
        from_pixels: pixel observations.
        frame_skip: simulator steps per agent step.
        image_size: frame size for pixel envs.
        deterministic: deterministic torch algorithms in the workers.

    Examples:
        >>> fs = make_env_factories("dmc:cartpole-balance", num_workers=2, envs_per_worker=2,
        ...                         seed=10, primer=None)
        >>> [len(f.seeds) for f in fs], fs[0].seeds + fs[1].seeds == tuple(env_seeds(10, 4))
        ([2, 2], True)
    """
    seeds = env_seeds(seed, num_workers * envs_per_worker, phase)
    return [
        EnvFactory(
            env, seeds=tuple(seeds[w * envs_per_worker:(w + 1) * envs_per_worker]),
            from_pixels=from_pixels, frame_skip=frame_skip, image_size=image_size,
            primer=primer, process_seed=worker_seed(seed, w, phase), num_threads=1,
            deterministic=deterministic, ignore_sigint=True,
        )
        for w in range(num_workers)
    ]


# ---------------------------------------------------------------------------------------------
# Batches -> replay rows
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


def collect_sync_episode(env: EnvBase, policy: nn.Module | None, limit: int) -> TensorDictBase:
    """One whole episode on the in-process ``env`` with a fresh TorchRL ``Collector``.

    The ``sync`` engine: ``frames_per_batch=limit, trajs_per_batch=1, traj_format="cat"``,
    exploration ``RANDOM``; ``policy=None`` acts uniformly at random. A fresh collector per
    episode makes an interrupted-and-resumed run consume exactly the RNG of an uninterrupted
    one (construction resets the env).

    Args:
        env: the env (with the policy's primer appended).
        policy: the acting policy, or ``None`` for random actions.
        limit: the episode's step limit.

    Returns:
        The episode, ``[length]``.

    Examples:
        >>> from mspp_torchrl.collect import collect_sync_episode
        >>> from mspp_torchrl.envs import make_env
        >>> env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
        >>> episode = collect_sync_episode(env, None, limit=125)  # random actions
        >>> episode.shape, bool(episode["next", "done"][-1]), int(episode["is_init"].sum())
        (torch.Size([125]), True, 1)
    """
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    collector = Collector(
        env, policy, frames_per_batch=limit, total_frames=-1, trajs_per_batch=1,
        traj_format="cat", exploration_type=ExplorationType.RANDOM,
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown(close_env=False)
    return batch.reshape(-1)


# ---------------------------------------------------------------------------------------------
# Ray
def init_ray(address: str | None, num_cpus: int) -> bool:
    """Makes sure a Ray runtime is up; returns whether this call started (or connected) it.

    Already initialised: nothing is done (``False``). ``address`` (``"host:6379"``,
    ``"ray://host:10001"`` or ``"auto"``): ``ray.init(address=address)`` connects to that
    cluster. ``None``: a local cluster with ``num_cpus`` CPUs is started. Workers' output is
    not forwarded to this process (``log_to_driver=False``; Ray keeps it in its session logs,
    ``/tmp/ray/session_latest/logs``).

    Args:
        address: the cluster to join, or ``None`` for a new local one.
        num_cpus: CPUs of a new local cluster (one per worker).
    """
    import ray

    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = dict(log_to_driver=False, logging_level="warning")
    if address:
        ray.init(address=address, **kwargs)
    else:
        ray.init(num_cpus=int(num_cpus), include_dashboard=False, **kwargs)
    return True


# ---------------------------------------------------------------------------------------------
# The persistent collector
class ParallelCollector:
    """A ``MultiSyncCollector`` or ``RayCollector`` kept alive across collection phases.

    Every worker runs a TorchRL ``Collector`` over its
    [`EnvFactory`][mspp_torchrl.collect.EnvFactory] env with a copy of ``policy`` (on the CPU,
    exploration ``RANDOM``); a call to [`next`][mspp_torchrl.collect.ParallelCollector.next] returns
    one synchronous batch of ``frames_per_env`` steps from every env of every worker, as
    ``[num_workers * envs_per_worker, frames_per_env]`` (worker-major). Envs are reset only when an
    episode ends (``reset_when_done``), so an episode may continue into the next batch. The first
    ``init_random_frames`` frames (rounded up to whole batches) are collected with uniformly random
    actions (the collectors' ``init_random_frames``).

    Weights: [`push_weights`][mspp_torchrl.collect.ParallelCollector.push_weights] sends
        ``policy``'s current parameters and buffers through
    the collector's ``update_policy_weights_`` (``SharedMemWeightSyncScheme`` for ``multi``,
    ``RayWeightSyncScheme`` for ``ray``). The workers act on a copy, not on the training
    modules, so they never see weights that were not pushed.

    Args:
        engine: ``"multi"`` or ``"ray"``.
        env_factories: one env constructor per worker
            ([`make_env_factories`][mspp_torchrl.collect.make_env_factories]), all with the same
            number of envs.
        policy: the acting policy (copied; the copy is what the workers run).
        frames_per_env: steps per env per batch (the episode limit in ``train``).
        init_random_frames: random-action frames at the start.
        ray_address: the Ray cluster (``ray`` only; ``None``: a local one with one CPU per
            worker, unless Ray is already initialised).
        num_threads: torch threads of this process while the collector lives
            (``MultiSyncCollector`` would otherwise lower them; default: unchanged).

    Examples:
        ``ParallelCollector("multi", make_env_factories(...), policy, frames_per_env=125)``
        spawns the workers; ``batch = pc.next()``, ``pc.push_weights(policy)``,
        ``pc.shutdown()`` (or use it as a context manager). Examples that start workers are
        not doctests; see ``tests/test_collect.py``.
    """

    def __init__(
        self,
        engine: str,
        env_factories: Sequence[EnvFactory],
        policy: nn.Module,
        *,
        frames_per_env: int,
        init_random_frames: int = 0,
        ray_address: str | None = None,
        num_threads: int | None = None,
    ):
        from torchrl.envs.utils import ExplorationType

        if engine not in ("multi", "ray"):
            raise ValueError(f"engine must be 'multi' or 'ray', got {engine!r}")
        counts = {len(f.seeds) for f in env_factories}
        if not env_factories or len(counts) != 1:
            raise ValueError("env_factories must be non-empty, with the same number of envs")
        t0 = time.perf_counter()
        self.engine = engine
        self.num_workers = len(env_factories)
        self.envs_per_worker = counts.pop()
        self.frames_per_env = int(frames_per_env)
        self.frames_per_batch = self.num_workers * self.envs_per_worker * self.frames_per_env
        batches = -(-max(int(init_random_frames), 0) // self.frames_per_batch)
        random_frames = batches * self.frames_per_batch
        self.owns_ray = False
        self.collector = None
        self._iter = None
        self._acting = copy.deepcopy(policy).to("cpu")
        common = dict(
            frames_per_batch=self.frames_per_batch,
            exploration_type=ExplorationType.RANDOM,
            init_random_frames=random_frames,
        )
        try:
            if engine == "multi":
                from torchrl.collectors import MultiSyncCollector
                from torchrl.weight_update import SharedMemWeightSyncScheme

                self.collector = MultiSyncCollector(
                    list(env_factories), self._acting, total_frames=-1, cat_results="stack",
                    device="cpu", storing_device="cpu",
                    num_threads=num_threads or torch.get_num_threads(), num_sub_threads=1,
                    weight_sync_schemes={"policy": SharedMemWeightSyncScheme()},
                    auto_register_policy_transforms=False, **common,
                )
            else:
                from torchrl.collectors import Collector
                from torchrl.collectors.distributed import RayCollector

                self.owns_ray = init_ray(ray_address, self.num_workers)
                self.collector = RayCollector(
                    list(env_factories), self._acting, total_frames=_ENDLESS, sync=True,
                    collector_class=Collector, num_collectors=self.num_workers,
                    remote_configs={"num_cpus": 1},
                    collector_kwargs={"auto_register_policy_transforms": False},
                    device="cpu", storing_device="cpu", **common,
                )
            self.push_weights(policy)  # Ray: also sets up the weight sync before iterating
            self._iter = iter(self.collector)
        except BaseException:
            self.shutdown()
            raise
        self.startup_s = time.perf_counter() - t0

    def next(self) -> TensorDictBase:
        """One batch from every env: ``[num_workers * envs_per_worker, frames_per_env]``."""
        batch = next(self._iter)
        return batch.reshape(-1, batch.shape[-1])

    def push_weights(self, policy: nn.Module) -> None:
        """Sends ``policy``'s parameters and buffers to every worker (blocking)."""
        weights = TensorDict.from_module(policy).data.to("cpu")
        self.collector.update_policy_weights_(weights)

    def shutdown(self) -> None:
        """Stops the workers; shuts Ray down if this collector started (or joined) it."""
        collector, self.collector, self._iter = self.collector, None, None
        try:
            if collector is not None:
                with contextlib.suppress(Exception):
                    if self.engine == "multi":
                        collector.shutdown(raise_on_error=False)
                    else:
                        collector.shutdown(shutdown_ray=False)
        finally:
            if self.owns_ray:
                import ray

                self.owns_ray = False
                ray.shutdown()

    def __enter__(self) -> ParallelCollector:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()
