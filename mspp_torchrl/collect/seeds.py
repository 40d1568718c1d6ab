"""Seeds and env constructors of the ``multi``/``ray`` collector workers.

Every env of a parallel collector gets its own seed ([`env_seeds`][mspp_torchrl.collect.env_seeds]),
every worker process its own RNG seed ([`worker_seed`][mspp_torchrl.collect.worker_seed]), and each
worker builds its envs with a picklable [`EnvFactory`][mspp_torchrl.collect.EnvFactory]
([`make_env_factories`][mspp_torchrl.collect.make_env_factories]: one per worker). Importable from
[`mspp_torchrl.collect`][mspp_torchrl.collect].
"""

from __future__ import annotations

import dataclasses
import functools
import random
import signal
import threading
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from torchrl.envs.transforms import TensorDictPrimer

__all__ = ["EnvFactory", "env_seeds", "make_env_factories", "worker_seed"]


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
