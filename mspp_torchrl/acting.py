"""A second process that acts in the real env while the training process updates.

``overlap_collection=true`` ([`OverlapCollection`][mspp_torchrl.collection.OverlapCollection])
collects a training episode in an [`ActingProcess`][mspp_torchrl.acting.ActingProcess] while
the update phase before it runs in the training process. The acting process is *stateless*
between episodes: every request carries the weights to act with and the random state to start
from (torch's RNG, which draws the planner's and the exploration noise, and the env's own
initial-state sampler), and every answer carries the episode and the random state after it.
So the training process holds everything that decides the next episode, checkpoints it, and a
resumed run acts exactly as an uninterrupted one
([`episode_request`][mspp_torchrl.acting.episode_request] is the in-process counterpart that
the tests compare it with).

The process is spawned (not forked: the training process runs OpenMP threads), builds the run
from the config with one torch thread, ignores SIGINT and SIGTERM (the training process
decides when to stop and ends it; they are blocked from the spawn on, so a Ctrl-C while it
starts does not kill it either), and exits when its pipe closes. The tensors cross the pipe
as ``torch.save`` bytes read back with ``weights_only=True`` (inside a small pickled
envelope between the two processes of one run).
"""

from __future__ import annotations

import io
import multiprocessing
import signal
import time
import traceback
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from mspp_torchrl.collect import collect_sync_episode, worker_seed
from mspp_torchrl.config import TrainConfig, config_from_dict, config_to_dict
from mspp_torchrl.envs import env_rng_state, set_env_rng_state
from mspp_torchrl.runs import Run

__all__ = ["ActingProcess", "acting_weights", "episode_request", "first_acting_rng"]


def acting_weights(run: Run) -> dict[str, Any]:
    """A copy of the weights the policy acts with: the world model's and the agents' state
    dicts (``agents`` is ``None`` for ``algo=planet``), detached CPU clones (later updates do
    not change them).

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> from mspp_torchrl.runs import build_run
        >>> run = build_run(make_config("debug", algo="planet"), envs=False)
        >>> weights = acting_weights(run)
        >>> weights["agents"] is None, sorted(weights)
        (True, ['agents', 'world_model'])
    """

    def copy(module: torch.nn.Module | None) -> dict[str, torch.Tensor] | None:
        if module is None:
            return None
        return {k: v.detach().to("cpu", copy=True) for k, v in module.state_dict().items()}

    return {"world_model": copy(run.world_model), "agents": copy(run.agents)}


def first_acting_rng(run: Run) -> dict[str, Any]:
    """The random state of the first overlapped episode: torch's RNG seeded from the run's
    seed (its own stream, [`worker_seed`][mspp_torchrl.collect.worker_seed] of worker 0, not
    the training process's), and the training env's sampler where it stands (the overlapped
    episodes continue the env's stream of initial states).

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> from mspp_torchrl.runs import build_run
        >>> run = build_run(make_config("debug", seed=3))
        >>> rng = first_acting_rng(run)
        >>> torch.equal(rng["torch"], first_acting_rng(run)["torch"])  # a function of the seed
        True
        >>> torch.equal(rng["torch"], torch.get_rng_state())  # not this process's stream
        False
        >>> run.close()
    """
    generator = torch.Generator().manual_seed(worker_seed(run.cfg.seed, 0))
    return {"torch": generator.get_state(), "env": env_rng_state(run.env)}


def episode_request(run: Run, weights: dict[str, Any], rng: dict[str, Any], *,
                    frames_per_batch: int) -> tuple[TensorDictBase, dict[str, Any]]:
    """One episode of ``run.env`` with ``weights`` from the random state ``rng``, in this
    process: what the acting process does for one request.

    Loads the weights into the run's world model and agents, sets torch's RNG (on CUDA the
    device's generator is seeded from it) and the env's sampler, collects one episode with
    exploration
    ([`collect_sync_episode`][mspp_torchrl.collect.collect_sync_episode]) and returns it with
    the random state after it.

    Args:
        run: the run (its env and policy act).
        weights: from [`acting_weights`][mspp_torchrl.acting.acting_weights].
        rng: ``{"torch": ByteTensor, "env": env sampler state}``.
        frames_per_batch: the collector's batch (``SyncCollection``'s choice).

    Returns:
        ``(episode [length], rng after it)``.

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> from mspp_torchrl.runs import build_run
        >>> run = build_run(make_config("debug"))
        >>> weights, rng = acting_weights(run), first_acting_rng(run)
        >>> episode, after = episode_request(run, weights, rng, frames_per_batch=125)
        >>> again, _ = episode_request(run, weights, rng, frames_per_batch=125)
        >>> episode.shape, torch.equal(episode["action"], again["action"])  # same request
        (torch.Size([125]), True)
        >>> other, _ = episode_request(run, weights, after, frames_per_batch=125)
        >>> torch.equal(other["action"], episode["action"])  # the state moved on
        False
        >>> run.close()
    """
    with torch.no_grad():
        run.world_model.load_state_dict(weights["world_model"])
        if run.agents is not None:
            run.agents.load_state_dict(weights["agents"])
    torch.set_rng_state(rng["torch"])
    if run.device.type == "cuda":  # the noise is drawn there: seeded from the CPU stream
        torch.cuda.manual_seed_all(int(torch.randint(2**62, (1,))))
    set_env_rng_state(run.env, rng["env"])
    episode = collect_sync_episode(run.env, run.policy, run.episode_limit,
                                   frames_per_batch=frames_per_batch)
    return episode, {"torch": torch.get_rng_state(), "env": env_rng_state(run.env)}


#: Blocked around the spawn, ignored by the acting process.
_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _dumps(obj: Any) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def _loads(data: bytes) -> Any:
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _acting_main(conn: Any, cfg_dict: dict[str, Any]) -> None:
    """The acting process: build the run, then answer episode requests until the pipe closes."""
    # The training process stops it: ignore the signals (blocked since the spawn; a pending
    # one is dropped when they are unblocked).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    from mspp_torchrl.runs import build_run, resolve_device

    try:
        torch.set_num_threads(1)
        cfg = config_from_dict(cfg_dict)
        if cfg.deterministic:  # as the training process (session.seed_everything)
            torch.use_deterministic_algorithms(
                True, warn_only=resolve_device(cfg.device).type != "cpu")
        run = build_run(cfg)
        conn.send(("ready", None))
    except Exception:  # noqa: BLE001  (reported to the training process, which raises)
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            break  # the training process is gone
        if message is None:
            break
        try:
            weights, rng, frames_per_batch = _loads(message)
            t0 = time.perf_counter()
            episode, after = episode_request(run, weights, rng,
                                             frames_per_batch=frames_per_batch)
            seconds = time.perf_counter() - t0
            conn.send(("episode", _dumps((episode.to_dict(), int(episode.shape[0]), after,
                                          seconds))))
        except Exception:  # noqa: BLE001
            conn.send(("error", traceback.format_exc()))
    run.close()


class ActingProcess:
    """The spawned acting process of an overlapped collection (see the module docstring).

    Args:
        cfg: the run's config (the process builds its own run from it).

    Raises:
        RuntimeError: the process failed to start (its traceback in the message).

    Examples:
        It spawns a process, so this is not a doctest (see ``tests/test_overlap.py``):
        ``acting = ActingProcess(run.cfg)``, ``acting.start_episode(acting_weights(run),
        first_acting_rng(run), frames_per_batch=125)``, then ``episode, rng, seconds =
        acting.finish_episode()``, and ``acting.close()``.
    """

    def __init__(self, cfg: TrainConfig) -> None:
        context = multiprocessing.get_context("spawn")
        self._conn, child = context.Pipe()
        self._process = context.Process(target=_acting_main, args=(child, config_to_dict(cfg)),
                                        daemon=True, name="mspp-acting")
        self.busy = False
        # The child inherits the blocked mask through the spawn (fork + exec), so a Ctrl-C
        # during its imports does not kill it; it ignores and unblocks them itself.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            self._process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        child.close()
        try:
            self._answer("ready")
        except BaseException:
            self.close()
            raise

    def start_episode(self, weights: dict[str, Any], rng: dict[str, Any], *,
                      frames_per_batch: int) -> None:
        """Sends one episode request (returns at once; the episode is acted meanwhile)."""
        if self.busy:
            raise RuntimeError("ActingProcess.start_episode: an episode is still in flight "
                               "(call finish_episode first)")
        message = _dumps((weights, rng, frames_per_batch))
        self.busy = True  # from here on close() kills the process rather than ask it to end
        try:
            self._conn.send(message)
        except OSError as err:
            raise RuntimeError(f"overlap_collection: the acting process is gone "
                               f"({type(err).__name__}: {err})") from None

    def finish_episode(self) -> tuple[TensorDictBase, dict[str, Any], float]:
        """Waits for the episode in flight: ``(episode [length], rng after it, seconds the
        acting process spent on it)``."""
        if not self.busy:
            raise RuntimeError("ActingProcess.finish_episode: no episode in flight")
        answer = self._answer("episode")
        self.busy = False
        data, length, after, seconds = _loads(answer)
        return TensorDict(data, batch_size=[length]), after, seconds

    def _answer(self, expected: str) -> Any:
        try:
            kind, payload = self._conn.recv()
        except (EOFError, OSError):
            self._process.join(timeout=5)  # reaped, so that its exit code is known
            code = self._process.exitcode
            raise RuntimeError(f"overlap_collection: the acting process ended (exit code "
                               f"{code}) without answering") from None
        if kind == "error":
            raise RuntimeError(f"overlap_collection: the acting process failed:\n{payload}")
        if kind != expected:
            raise RuntimeError(f"overlap_collection: expected {expected!r} from the acting "
                               f"process, got {kind!r}")
        return payload

    def close(self) -> None:
        """Ends the process (an episode in flight is dropped). Safe to call twice."""
        if self._process.pid is None or not self._process.is_alive():
            self._conn.close()
            return
        if not self.busy:
            try:
                self._conn.send(None)
            except OSError:
                pass
            self._process.join(timeout=10)
        if self._process.is_alive():
            self._process.kill()  # it ignores SIGTERM (see _acting_main)
            self._process.join(timeout=10)
        self.busy = False
        self._conn.close()
