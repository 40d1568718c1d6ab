"""The collection engines: one in-process episode, and the persistent parallel collector.

[`collect_sync_episode`][mspp_torchrl.collect.collect_sync_episode] (``sync``: one whole episode
from a fresh TorchRL ``Collector``), [`ParallelCollector`][mspp_torchrl.collect.ParallelCollector]
(``multi``/``ray``: TorchRL's ``MultiSyncCollector`` / ``RayCollector`` kept alive across
collection phases) and [`init_ray`][mspp_torchrl.collect.init_ray]. Importable from
[`mspp_torchrl.collect`][mspp_torchrl.collect].
"""

from __future__ import annotations

import contextlib
import copy
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase

from mspp_torchrl.arguments import check_int

if TYPE_CHECKING:
    from torch import nn
    from torchrl.envs import EnvBase

    from mspp_torchrl.collect.seeds import EnvFactory

__all__ = ["ParallelCollector", "collect_sync_episode", "init_ray"]

#: ``total_frames`` of a never-ending ``RayCollector`` (it stops at ``collected >= total``).
_ENDLESS = 2**62


def collect_sync_episode(env: EnvBase, policy: nn.Module | None, limit: int, *,
                         frames_per_batch: int | None = None) -> TensorDictBase:
    """One whole episode on the in-process ``env`` with a fresh TorchRL ``Collector``.

    The ``sync`` engine: ``trajs_per_batch=1, traj_format="cat"``, exploration ``RANDOM``;
    ``policy=None`` acts uniformly at random. A fresh collector per episode makes an
    interrupted-and-resumed run consume exactly the RNG of an uninterrupted one (construction
    resets the env).

    The collector steps in batches of ``frames_per_batch`` frames and returns the first
    episode that ends; the steps of a batch after that episode's end are thrown away. The
    default, ``limit``, wastes nothing when every episode runs to its limit (the DMC suite);
    where episodes can end after a few steps (Hopper, Ant) ``frames_per_batch=1`` stops at
    the episode's end instead of running ``limit`` steps for one short episode.

    Args:
        env: the env (with the policy's primer appended).
        policy: the acting policy, or ``None`` for random actions.
        limit: the episode's step limit.
        frames_per_batch: the collector's batch (default ``limit``); an integer >= 1.

    Returns:
        The episode, ``[length]``.

    Raises:
        ValueError: ``frames_per_batch`` is not an integer >= 1 (named in the message).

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

    if frames_per_batch is not None:
        check_int("frames_per_batch", frames_per_batch, 1)
    collector = Collector(
        env, policy, frames_per_batch=limit if frames_per_batch is None else frames_per_batch,
        total_frames=-1, trajs_per_batch=1,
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
