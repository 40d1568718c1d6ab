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

The package is split by idea: ``collect.seeds`` (env and worker seeds, the workers' env
factories), ``collect.writers`` (batches -> replay rows) and ``collect.engines`` (the in-process
episode and the persistent parallel collector); every public name is importable from
``mspp_torchrl.collect``. The training loop drives them through one
[`Collection`][mspp_torchrl.collection.Collection] per session (``mspp_torchrl.collection``).
"""

from mspp_torchrl.collect.engines import ParallelCollector, collect_sync_episode, init_ray
from mspp_torchrl.collect.seeds import EnvFactory, env_seeds, make_env_factories, worker_seed
from mspp_torchrl.collect.writers import (
    STREAM_KEY,
    TRAJ_KEY,
    ReplayWriter,
    batch_to_replay,
    completed_episodes,
    episode_to_replay,
)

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
