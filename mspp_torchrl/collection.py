"""The training loop's collection: one object per session, one ``collect`` per phase.

[`train`][mspp_torchrl.pipeline.train] collects through a
[`Collection`][mspp_torchrl.collection.Collection] built by
[`make_collection`][mspp_torchrl.collection.make_collection] from the run, the replay and the
loop counters, so the loop has one call per collection phase whatever the engine:

* [`SyncCollection`][mspp_torchrl.collection.SyncCollection] (``collector=sync``): a phase is one
  whole episode of the run's env in this process
  ([`collect_sync_episode`][mspp_torchrl.collect.collect_sync_episode]);
* [`OverlapCollection`][mspp_torchrl.collection.OverlapCollection] (``collector=sync`` with
  ``overlap_collection=true``): the same episodes, acted from the second trained one on in a
  second process while the update phase before them runs (with the weights from before it);
* [`ParallelCollection`][mspp_torchrl.collection.ParallelCollection] (``collector=multi|ray``): a
  phase is one synchronous batch of ``episode_limit`` steps from each of the ``num_workers *
  envs_per_worker`` envs of a [`ParallelCollector`][mspp_torchrl.collect.ParallelCollector]
  started once per session; unfinished episodes are held back by a
  [`ReplayWriter`][mspp_torchrl.collect.ReplayWriter] until they end.

Each collection writes what the replay declares it stores
([`replay_keys`][mspp_torchrl.replay.replay_keys]), keeps the replay's trajectory and env-stream
ids in the [`LoopState`][mspp_torchrl.session.LoopState], and summarises the planner's metrics
that the planner declares (its ``metric_keys``) with
[`planner_metrics`][mspp_torchrl.collection.planner_metrics].
"""

from __future__ import annotations

import abc
import time
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from mspp_torchrl.acting import ActingProcess, acting_weights, first_acting_rng
from mspp_torchrl.collect import (
    ParallelCollector,
    ReplayWriter,
    collect_sync_episode,
    completed_episodes,
    episode_to_replay,
    make_env_factories,
)
from mspp_torchrl.envs import episodes_end_early
from mspp_torchrl.replay import replay_keys
from mspp_torchrl.runs import Run
from mspp_torchrl.session import LoopState, Phase

__all__ = [
    "PLANNER_METRICS",
    "Collection",
    "OverlapCollection",
    "ParallelCollection",
    "SyncCollection",
    "make_collection",
    "planner_metrics",
]

#: The CSV name of each planner metric logged after a phase, by the last part of the
#: planner's metric key (``"{repeat}"``: one column per agent, the metric's last dim). The
#: other metrics a planner declares (e.g. ``elite_return``) are written by the policy but not
#: logged.
PLANNER_METRICS = {"top_k_share": "plan/topk_share_{repeat}", "return": "plan/predicted_return"}


def planner_metrics(
    batch: TensorDictBase, metric_keys: Sequence[NestedKey], repeats: Sequence[int] = ()
) -> dict[str, float]:
    """The phase averages of the planner metrics in ``batch``, under their CSV names.

    Of the keys the planner declares (``metric_keys``, e.g. ``("planner", "return")``) those
    named in ``PLANNER_METRICS`` that ``batch`` holds
    are averaged over every collected step; a per-agent metric (``top_k_share``, last dim one
    entry per agent) gets one column per agent, named by its repeat.

    Args:
        batch: the collected steps (any batch shape).
        metric_keys: the planner's ``metric_keys``.
        repeats: the agents' repeats, in the order of a per-agent metric's last dim.

    Returns:
        ``{csv_name: value}``; empty when ``batch`` holds none of them (random actions).

    Raises:
        ValueError: a per-agent metric's last dim is not ``len(repeats)`` long.

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({("planner", "top_k_share"): torch.tensor([[0.25, 0.75]] * 3),
        ...                     ("planner", "return"): torch.tensor([1.0, 2.0, 3.0])}, [3])
        >>> keys = [("planner", "return"), ("planner", "top_k_share")]
        >>> planner_metrics(batch, keys, repeats=(1, 4))
        {'plan/predicted_return': 2.0, 'plan/topk_share_1': 0.25, 'plan/topk_share_4': 0.75}
        >>> planner_metrics(batch.exclude("planner"), keys, repeats=(1, 4))
        {}
    """
    present = set(batch.keys(True))
    metrics: dict[str, float] = {}
    for key in metric_keys:
        leaf = key[-1] if isinstance(key, tuple) else key
        if leaf not in PLANNER_METRICS or key not in present:
            continue
        value = batch.get(key)
        if "{repeat}" not in PLANNER_METRICS[leaf]:
            metrics[PLANNER_METRICS[leaf]] = float(value.mean())
            continue
        share = value.float()
        share = share.reshape(-1, share.shape[-1]).mean(0)
        if share.numel() != len(repeats):
            raise ValueError(f"repeats: the planner metric {key!r} has {share.numel()} entries "
                             f"per step, one per agent, but repeats={tuple(repeats)!r}")
        for k, r in enumerate(repeats):
            metrics[PLANNER_METRICS[leaf].format(repeat=r)] = float(share[k])
    return metrics


class Collection(abc.ABC):
    """One training session's collection (see the module docstring).

    The loop calls [`start`][mspp_torchrl.collection.Collection.start] once (when there is
    budget left), [`collect`][mspp_torchrl.collection.Collection.collect] once per phase,
    [`seeding`][mspp_torchrl.collection.Collection.seeding] to know whether the random seed
    phases are done, and [`shutdown`][mspp_torchrl.collection.Collection.shutdown] at the end.
    Every collected step is written to ``replay`` (the keys of
    [`replay_keys`][mspp_torchrl.replay.replay_keys]), with replay trajectory ids taken from
    ``state.next_traj_id``.

    Args:
        run: the run (its env or env settings, policy, planner and agents).
        replay: the training replay.
        state: the loop counters (``next_traj_id`` and ``next_stream_id`` are advanced here).
        cross_episodes: the replay samples across episode ends (stream ids are written).

    Attributes:
        num_envs: envs collected from in one phase (episodes per phase when they last their
            full length; the loop does ``collect_interval * num_envs`` updates per phase).
        startup_s: seconds the engine took to start (``None``: nothing to start).
    """

    num_envs: int = 1

    def __init__(self, run: Run, replay: Any, state: LoopState, *, cross_episodes: bool) -> None:
        self.run, self.replay, self.state = run, replay, state
        self.cross_episodes = cross_episodes
        self.keys = replay_keys(run.obs_key)
        self.metric_keys = list(run.planner.metric_keys)
        self.repeats = () if run.agents is None else tuple(run.agents.repeats)
        self.startup_s: float | None = None

    def start(self) -> None:  # noqa: B027 (a no-op unless the engine has workers)
        """Starts the engine's workers, if it has any (called once, before ``collect``)."""

    def seeding(self) -> bool:
        """Whether the next phase is still one of the random-action seed phases.

        Also while a ``cross_episodes`` replay cannot sample yet (tasks whose episodes end
        early may need more than the seed episodes for one slice of ``seq_len`` steps).
        """
        if self.cross_episodes and not self.replay.can_sample():
            return True
        return self._seeding()

    @abc.abstractmethod
    def _seeding(self) -> bool:
        """The engine's own seed budget is not used up yet."""

    @abc.abstractmethod
    def collect(self, random_actions: bool) -> Phase:
        """One collection phase, written to the replay.

        Args:
            random_actions: act uniformly at random (the seed phases), else with the run's
                policy (exploration noise on).

        Returns:
            What the phase brought (finished episodes, frames, planner metrics).
        """

    def begin_phase(self) -> None:  # noqa: B027 (a no-op unless the collection overlaps)
        """Called before each trained phase's update steps: an overlapped collection starts
        acting the phase's episode here (with the weights before the updates)."""

    def checkpoint_state(self) -> dict[str, Any] | None:
        """What a checkpoint must hold for this collection to continue exactly (``None``:
        nothing beyond the run's own state)."""
        return None

    def load_state(self, saved: dict[str, Any] | None) -> None:  # noqa: B027 (no state to restore)
        """Restores [`checkpoint_state`][mspp_torchrl.collection.Collection.checkpoint_state]
        output of the session that wrote the checkpoint being resumed."""

    def shutdown(self) -> None:  # noqa: B027 (a no-op unless the engine has workers)
        """Stops the engine's workers, if any (safe to call twice, or without ``start``)."""

    def _metrics(self, batch: TensorDictBase, random_actions: bool) -> dict[str, float]:
        return {} if random_actions else planner_metrics(batch, self.metric_keys, self.repeats)


class SyncCollection(Collection):
    """``collector=sync``: every phase is one whole episode of ``run.env``, in this process.

    A fresh TorchRL ``Collector`` per episode
    ([`collect_sync_episode`][mspp_torchrl.collect.collect_sync_episode]); the episode gets
    the next trajectory id. The single env is one env stream (id 0) over all sessions: its
    episodes follow each other in the replay. Seeding lasts ``seed_episodes`` episodes.

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> from mspp_torchrl.replay import make_sequence_replay
        >>> from mspp_torchrl.runs import build_run
        >>> run = build_run(make_config("debug", collector="sync"))
        >>> replay = make_sequence_replay(10_000, slice_len=10, batch_size=40)
        >>> state = LoopState()
        >>> collection = make_collection(run, replay, state, cross_episodes=False)
        >>> collection.seeding(), collection.num_envs
        (True, 1)
        >>> phase = collection.collect(random_actions=True)
        >>> phase.frames == run.episode_limit == len(replay), state.next_traj_id
        (True, 1)
        >>> run.close()
    """

    def __init__(self, run: Run, replay: Any, state: LoopState, *, cross_episodes: bool) -> None:
        super().__init__(run, replay, state, cross_episodes=cross_episodes)
        self.stream_id = 0 if cross_episodes else None
        # Where episodes can end early, step one frame at a time: a batch of episode_limit
        # frames would simulate (and throw away) the steps after a short episode's end.
        self.frames_per_batch = 1 if episodes_end_early(run.cfg.env) else run.episode_limit

    def _seeding(self) -> bool:
        return self.state.episodes < self.run.cfg.seed_episodes

    def collect(self, random_actions: bool) -> Phase:
        run = self.run
        batch = collect_sync_episode(run.env, None if random_actions else run.policy,
                                     run.episode_limit, frames_per_batch=self.frames_per_batch)
        return self._write_episode(batch, random_actions)

    def _write_episode(self, batch: TensorDictBase, random_actions: bool) -> Phase:
        """Writes one collected episode to the replay (the next trajectory id)."""
        state = self.state
        # Episode ids unique across collectors (each new collector restarts at 0).
        data = episode_to_replay(batch, state.next_traj_id, keys=self.keys,
                                 stream_id=self.stream_id)
        state.next_traj_id += 1
        self.replay.extend(data)
        ret, length = float(batch.get(("next", "reward")).sum()), int(batch.shape[0])
        return Phase([(ret, length)], length, self._metrics(batch, random_actions),
                     random_actions)


class OverlapCollection(SyncCollection):
    """``overlap_collection=true``: episode k >= 2 of the trained phases is acted in a second
    process while the updates before it run here, with the weights from before them.

    The sequential loop does update phase k, then collects episode k with the weights it
    reached (``W_k``). Here episode k (k >= 2) is acted by an
    [`ActingProcess`][mspp_torchrl.acting.ActingProcess] with ``W_{k-1}``, started by
    [`begin_phase`][mspp_torchrl.collection.Collection.begin_phase] before phase k's updates
    and received by ``collect`` after them: one update phase of lag, and update phase k still
    never sees episode k. The seed episodes and the first trained episode are collected here,
    as ``SyncCollection`` collects them (the first trained episode would otherwise act with
    the untrained weights). While an episode is acted the training process runs one torch
    thread fewer (at least one); the acting process runs one.

    Random state: the acting process draws from its own torch stream
    ([`first_acting_rng`][mspp_torchrl.acting.first_acting_rng]) and continues the training
    env's stream of initial states; both are held here between episodes and checkpointed
    ([`checkpoint_state`][mspp_torchrl.collection.Collection.checkpoint_state]) with the
    weights of an episode in flight, so a run interrupted during an update phase acts that
    episode again, identically, when resumed.

    Examples:
        Starting it spawns a process, so this is not a doctest (see
        ``tests/test_overlap.py``): ``make_collection(run, replay, state, cross_episodes=False)``
        for a run with ``overlap_collection=True``, then ``start()``, ``begin_phase()`` and
        ``collect(random_actions=False)`` per phase, ``shutdown()``.
    """

    def __init__(self, run: Run, replay: Any, state: LoopState, *, cross_episodes: bool) -> None:
        super().__init__(run, replay, state, cross_episodes=cross_episodes)
        self.acting: ActingProcess | None = None
        self.rng: dict[str, Any] | None = None  # the acting RNGs before the next episode
        # Weights of the episode being acted (or, restored from a checkpoint, to be acted
        # again when the interrupted phase begins once more).
        self.in_flight: dict[str, Any] | None = None
        self._threads: int | None = None

    def start(self) -> None:
        t0 = time.perf_counter()
        self.acting = ActingProcess(self.run.cfg)
        self.startup_s = time.perf_counter() - t0

    def begin_phase(self) -> None:
        if self.state.trained_episodes < 1:
            return  # the first trained episode is collected after its updates, here
        if self.acting is None:
            raise RuntimeError("OverlapCollection.begin_phase: call start() first")
        if self.in_flight is None:
            self.in_flight = acting_weights(self.run)
        if self.rng is None:
            self.rng = first_acting_rng(self.run)
        self.acting.start_episode(self.in_flight, self.rng,
                                  frames_per_batch=self.frames_per_batch)
        self._threads = torch.get_num_threads()
        torch.set_num_threads(max(self._threads - 1, 1))

    def collect(self, random_actions: bool) -> Phase:
        if self.acting is None or not self.acting.busy:
            return super().collect(random_actions)
        if random_actions:
            raise RuntimeError("OverlapCollection.collect: an episode is in flight, but a "
                               "random-action phase was asked for")
        batch, self.rng, seconds = self.acting.finish_episode()
        self.in_flight = None
        self._restore_threads()
        phase = self._write_episode(batch, random_actions)
        phase.seconds["acting"] = seconds
        return phase

    def checkpoint_state(self) -> dict[str, Any] | None:
        # Restored but not acted yet (a resumed session that stops before its first phase
        # begins) is kept as well.
        return {"rng": self.rng, "weights": self.in_flight}

    def load_state(self, saved: dict[str, Any] | None) -> None:
        if saved is not None:
            self.rng, self.in_flight = saved["rng"], saved["weights"]

    def shutdown(self) -> None:
        acting, self.acting = self.acting, None
        self._restore_threads()
        if acting is not None:
            acting.close()

    def _restore_threads(self) -> None:
        if self._threads is not None:
            torch.set_num_threads(self._threads)
            self._threads = None


class ParallelCollection(Collection):
    """``collector=multi|ray``: every phase is one batch of every env of a parallel collector.

    [`start`][mspp_torchrl.collection.Collection.start] spawns a
    [`ParallelCollector`][mspp_torchrl.collect.ParallelCollector] over the
    ``num_workers * envs_per_worker`` envs (env seeds of
    [`make_env_factories`][mspp_torchrl.collect.make_env_factories] for the phases done so far,
    so a resumed session meets new initial states); a phase is one synchronous batch of
    ``episode_limit`` steps from every env, the trained weights pushed to the workers first.
    Unfinished episodes are held back by a [`ReplayWriter`][mspp_torchrl.collect.ReplayWriter]
    until they end; the phase's frames count every collected step. Seeding: the first
    ``seed_episodes`` episodes, rounded up to whole phases, are collected with random actions
    (the collector's ``init_random_frames``). With ``cross_episodes``, every session takes a
    fresh range of ``num_envs`` stream ids (``state.next_stream_id``), so no stream continues
    across two collectors' envs.

    Examples:
        Starting it spawns workers, so this is not a doctest (see ``tests/test_collect.py``):
        ``collection = make_collection(run, replay, state, cross_episodes=False)`` for a run
        with ``collector=multi``, then ``collection.start()``,
        ``collection.collect(random_actions=True)``, ``collection.shutdown()``.
    """

    def __init__(self, run: Run, replay: Any, state: LoopState, *, cross_episodes: bool) -> None:
        super().__init__(run, replay, state, cross_episodes=cross_episodes)
        cfg = run.cfg
        self.num_envs = cfg.num_workers * cfg.envs_per_worker
        self.seed_frames = -(-cfg.seed_episodes // self.num_envs) * self.num_envs * (
            run.episode_limit)
        stream = None
        if cross_episodes:
            stream, state.next_stream_id = state.next_stream_id, (
                state.next_stream_id + self.num_envs)
        self.writer = ReplayWriter(self.keys, first_stream_id=stream)
        self.collector: ParallelCollector | None = None

    def start(self) -> None:
        run, state = self.run, self.state
        cfg = run.cfg
        factories = make_env_factories(
            cfg.env, num_workers=cfg.num_workers, envs_per_worker=cfg.envs_per_worker,
            seed=cfg.seed, primer=run.policy.make_tensordict_primer(), phase=state.phases,
            from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip, image_size=cfg.image_size,
            deterministic=cfg.deterministic,
        )
        self.collector = ParallelCollector(
            cfg.collector, factories, run.policy, frames_per_env=run.episode_limit,
            init_random_frames=max(self.seed_frames - state.env_steps, 0),
            ray_address=cfg.ray_address, num_threads=torch.get_num_threads(),
        )
        self.startup_s = self.collector.startup_s

    def _seeding(self) -> bool:
        return self.state.env_steps < self.seed_frames

    def collect(self, random_actions: bool) -> Phase:
        if self.collector is None:
            raise RuntimeError("ParallelCollection.collect: call start() first (no workers)")
        if not random_actions:
            self.collector.push_weights(self.run.policy)  # the new weights to the workers first
        batch = self.collector.next()
        data, self.state.next_traj_id = self.writer.write(batch, self.state.next_traj_id)
        if data.numel():
            self.replay.extend(data)
        return Phase(completed_episodes(batch), int(batch.numel()),
                     self._metrics(batch, random_actions), random_actions)

    def shutdown(self) -> None:
        collector, self.collector = self.collector, None
        if collector is not None:
            collector.shutdown()


def make_collection(run: Run, replay: Any, state: LoopState, *, cross_episodes: bool) -> Collection:
    """The collection of ``run.cfg.collector`` for one training session.

    Args:
        run: the run ([`build_run`][mspp_torchrl.runs.build_run]).
        replay: the training replay
            ([`make_sequence_replay`][mspp_torchrl.replay.make_sequence_replay]).
        state: the loop counters (fresh, or restored from a checkpoint).
        cross_episodes: whether ``replay`` samples across episode ends.

    Returns:
        A [`SyncCollection`][mspp_torchrl.collection.SyncCollection], an
        [`OverlapCollection`][mspp_torchrl.collection.OverlapCollection]
        (``overlap_collection``) or a
        [`ParallelCollection`][mspp_torchrl.collection.ParallelCollection] (not started).

    Raises:
        ValueError: ``run.cfg.collector`` is not ``"sync"``, ``"multi"`` or ``"ray"``, or
            ``overlap_collection`` with another collector than ``"sync"``.

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> from mspp_torchrl.runs import build_run
        >>> run = build_run(make_config("debug", collector="multi", num_workers=2),
        ...                 envs=False)
        >>> collection = make_collection(run, None, LoopState(), cross_episodes=True)
        >>> type(collection).__name__, collection.num_envs, collection.writer.first_stream_id
        ('ParallelCollection', 2, 0)
    """
    engines = {"sync": SyncCollection, "multi": ParallelCollection, "ray": ParallelCollection}
    if run.cfg.collector not in engines:
        raise ValueError(f"collector must be one of {sorted(engines)}, got "
                         f"{run.cfg.collector!r}")
    if run.cfg.overlap_collection:
        if run.cfg.collector != "sync":
            raise ValueError(f"overlap_collection=True: needs collector='sync', got "
                             f"collector={run.cfg.collector!r}")
        return OverlapCollection(run, replay, state, cross_episodes=cross_episodes)
    return engines[run.cfg.collector](run, replay, state, cross_episodes=cross_episodes)
