"""One training session's bookkeeping: loop counters, run directory, logs, checkpoints.

[`train`][mspp_torchrl.pipeline.train] tells Algorithm 2; this module keeps what it writes
and restores: the loop counters ([`LoopState`][mspp_torchrl.session.LoopState], all of it in
every checkpoint), the run directory (a new one, or the one of ``resume=``), TorchRL's
loggers, the evaluations logged and plotted, the atomic checkpoints, the summary, and the
SIGINT/SIGTERM handling that makes an interrupted run resumable.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mspp_torchrl import checkpoint as ckpt
from mspp_torchrl.config import ConfigError, TrainConfig, config_to_dict, default_run_name
from mspp_torchrl.envs import video_fps
from mspp_torchrl.evaluate import evaluate_run
from mspp_torchrl.precision import cpu_features
from mspp_torchrl.runs import CHECKPOINT_NAME, Run, load_weights
from mspp_torchrl.schedule import crossed

__all__ = ["LoopState", "Phase", "RunLock", "Session", "loop_state_from_checkpoint",
           "open_run_dir", "restore", "seed_everything"]

#: The lock file a training process holds in its run directory (it contains the process's PID).
LOCK_NAME = ".lock"
#: The reference policies' returns on the run's evaluation episodes (written once per run).
REFERENCES_NAME = "references.json"

#: Version of the checkpoint layout written by `Session.save_checkpoint`.
CHECKPOINT_VERSION = 2


@dataclass
class LoopState:
    """The training loop's counters; all of it goes into every checkpoint.

    Attributes:
        env_steps: agent steps of training episodes (seed episodes included).
        episodes: training episodes collected (seed episodes included).
        random_episodes: of which collected with random actions (the seed episodes).
        random_steps: agent steps of those random episodes (the schedule counts the rest,
            [`schedule`][mspp_torchrl.schedule]).
        phases: collection phases (``sync``: episodes).
        next_traj_id: first unused replay trajectory id.
        next_stream_id: first unused replay env-stream id (``cross_episodes``; ``multi`` and
            ``ray`` take a new range per session, ``sync``'s one env is stream 0).
        updates: update steps done (world model + G actor-critic updates each).
        phase_updates: update steps done in the current collect interval.
        phase_sums: running sums of the logged losses of the current interval.
        last_eval_episode: ``episodes`` at the last evaluation (-1: none yet).
        last_eval: the last evaluation (``mean``, ``std``, ``returns``, ``step``, ...).
        wall_time: seconds of training over all sessions.
        seconds: seconds spent updating, collecting and evaluating, over all sessions.
        plot: path of the learning-curve PNG.
        video: path of the last evaluation video.

    Examples:
        >>> state = LoopState(episodes=7, random_episodes=5)
        >>> state.trained_episodes
        2
        >>> LoopState.from_dict(dataclasses.asdict(state)) == state
        True
    """

    env_steps: int = 0
    episodes: int = 0
    random_episodes: int = 0
    random_steps: int = 0
    phases: int = 0
    next_traj_id: int = 0
    next_stream_id: int = 0
    updates: int = 0
    phase_updates: int = 0
    phase_sums: dict[str, float] = field(default_factory=dict)
    last_eval_episode: int = -1
    last_eval: dict[str, Any] | None = None
    wall_time: float = 0.0
    seconds: dict[str, float] = field(
        default_factory=lambda: {"update": 0.0, "collect": 0.0, "evaluate": 0.0})
    plot: str | None = None
    video: str | None = None

    @property
    def trained_episodes(self) -> int:
        """Episodes collected with the learned policy."""
        return self.episodes - self.random_episodes

    @property
    def trained_steps(self) -> int:
        """Agent steps of the episodes collected with the learned policy."""
        return self.env_steps - self.random_steps

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> LoopState:
        """The state saved in a checkpoint (unknown keys are refused, missing ones default)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown loop-state entries in the checkpoint: {unknown}")
        return cls(**values)


@dataclass
class Phase:
    """What one collection phase brought: finished episodes ``(return, length)``, frames
    collected, planner metrics, whether the actions were random, and seconds spent outside
    the loop's own timing (``{"acting": s}``: an overlapped episode's acting time in the
    acting process, logged as ``time/acting_s``)."""

    episodes: list[tuple[float, int]]
    frames: int
    metrics: dict[str, float]
    random_actions: bool
    seconds: dict[str, float] = field(default_factory=dict)


class Signals:
    """SIGINT/SIGTERM: the first sets a flag (checked at safe points), a second one raises.

    Examples:
        >>> with Signals() as signals:
        ...     signals.received is None
        True
    """

    def __init__(self) -> None:
        self.received: str | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signal.Signals(signum).name

    def __enter__(self) -> Signals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class Loggers:
    """TorchRL loggers: CSV always (the plot and resume read it), plus TensorBoard or W&B.

    Args:
        cfg: the run's config (its ``logger``).
        run_dir: the run directory (the CSV files go to ``metrics/scalars/``).
    """

    def __init__(self, cfg: TrainConfig, run_dir: Path) -> None:
        from torchrl.record.loggers import CSVLogger

        self.loggers = [CSVLogger(exp_name="metrics", log_dir=str(run_dir))]
        for unused in ("videos", "texts"):  # CSVLogger makes them; videos go to run_dir/videos
            with contextlib.suppress(OSError):  # not empty (or gone): left as it is
                (run_dir / "metrics" / unused).rmdir()
        if cfg.logger == "tensorboard":
            from torchrl.record.loggers import TensorboardLogger

            self.loggers.append(
                TensorboardLogger(exp_name="metrics", log_dir=str(run_dir / "tensorboard"))
            )
        elif cfg.logger == "wandb":
            from torchrl.record.loggers import WandbLogger

            offline = os.environ.get("WANDB_MODE", "offline") != "online"
            self.loggers.append(
                WandbLogger(exp_name=run_dir.name, save_dir=str(run_dir), offline=offline,
                            project=os.environ.get("WANDB_PROJECT", "mspp_torchrl"))
            )

    def log(self, name: str, value: float, step: int) -> None:
        for logger in self.loggers:
            logger.log_scalar(name, float(value), step=step)

    def close(self) -> None:
        for logger in self.loggers:
            experiment = getattr(logger, "experiment", None)
            for f in getattr(experiment, "files", {}).values():
                with contextlib.suppress(Exception):
                    f.close()
            finish = getattr(experiment, "finish", None) or getattr(experiment, "close", None)
            if callable(finish) and not hasattr(experiment, "files"):
                with contextlib.suppress(Exception):
                    finish()


def _clock(seconds: float) -> str:
    """``H:MM:SS`` (``?`` when unknown).

    Examples:
        >>> _clock(3725.4), _clock(59.6), _clock(float("nan"))
        ('1:02:05', '0:01:00', '?')
    """
    if not seconds == seconds or seconds == float("inf"):
        return "?"
    minutes, secs = divmod(round(seconds), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}"


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
            capture_output=True, text=True, timeout=5, check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _versions() -> dict[str, str]:
    import tensordict
    import torchrl

    from mspp_torchrl.version import __version__

    return {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "mspp_torchrl": __version__,
    }


class RunLock:
    """An exclusive OS lock on a run directory, held as long as one process trains in it.

    ``fcntl.flock`` on ``run_dir/.lock`` (which holds the holder's PID): the kernel releases
    it when the process exits, however it dies (a SIGKILL or a crash never leaves a stale
    lock). Taking it writes nothing when another process holds it, so a refused process
    leaves the folder as it was. Processes forked from the holder (``collector=multi``
    workers) close their copy at once: only the holder keeps the folder locked. POSIX only
    (Linux, macOS); Windows is not supported.

    Args:
        run_dir: an existing run directory.
        argument: the config argument that named it (``resume`` or ``name``), for the error.

    Raises:
        ConfigError: another process holds the lock (the message names its PID), or the
            lock file cannot be opened.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> run_dir = Path(tempfile.mkdtemp())
        >>> lock = RunLock(run_dir)
        >>> (run_dir / ".lock").read_text().strip() == str(os.getpid())
        True
        >>> try:  # a second holder, even in this process, is refused
        ...     RunLock(run_dir)
        ... except ConfigError as err:
        ...     print(f"in use by process {os.getpid()} " in str(err))
        True
        >>> lock.release()
        >>> RunLock(run_dir).release()  # free again
    """

    def __init__(self, run_dir: Path, argument: str = "resume") -> None:
        self.path = Path(run_dir) / LOCK_NAME
        try:
            # "a+": created if missing, never truncated before the lock is ours.
            self._file = open(self.path, "a+")  # noqa: SIM115  (held until release)
        except OSError as err:
            raise ConfigError(f"{argument}={str(run_dir)!r}: cannot open the run lock "
                              f"{str(self.path)!r}: {err}") from None
        try:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._file.seek(0)
            holder = self._file.read().strip() or "unknown"
            self._file.close()
            raise ConfigError(
                f"{argument}={str(run_dir)!r}: run directory is in use by process {holder} "
                f"(it holds {str(self.path)!r}); wait for it to end or stop it, then resume"
            ) from None
        self._file.seek(0)
        self._file.truncate()
        self._file.write(f"{os.getpid()}\n")
        self._file.flush()
        _HELD.add(self)

    def release(self) -> None:
        """Releases the lock (the file stays; closing is what unlocks). Idempotent."""
        _HELD.discard(self)
        if not self._file.closed:
            self._file.close()


#: The locks this process holds; a forked child closes its copies (it does not train here).
_HELD: set[RunLock] = set()


def _close_inherited_locks() -> None:
    for lock in list(_HELD):
        with contextlib.suppress(OSError):
            lock._file.close()  # the child's descriptor only (no LOCK_UN): the parent keeps it
        _HELD.discard(lock)


os.register_at_fork(after_in_child=_close_inherited_locks)


def open_run_dir(cfg: TrainConfig) -> tuple[Path, bool, RunLock]:
    """The run directory, whether a checkpoint is resumed, and the lock held on it.

    A new run gets a fresh directory (an existing one is refused, exit 2). ``resume=RUN_DIR``
    continues its checkpoint; a run directory whose process died before its first checkpoint
    (``config.json`` but no ``checkpoint.pt``) starts over in place, its partial logs cut
    back to empty as any resume cuts the rows written after its checkpoint. Either way the
    directory is locked ([`RunLock`][mspp_torchrl.session.RunLock]) before anything is
    written in it: a second process on a directory in use is refused (exit 2), naming the
    PID that holds it. The caller releases the lock when the session ends.
    """
    if cfg.resume is not None:
        run_dir = Path(cfg.resume)
        lock = RunLock(run_dir, "resume")
        return run_dir, (run_dir / CHECKPOINT_NAME).is_file(), lock
    name = cfg.name or default_run_name(cfg, datetime.now().strftime("%Y%m%d-%H%M%S"))
    run_dir = Path(cfg.runs_root) / name  # an absolute name replaces runs_root
    where = "name" if cfg.name else "runs_root"
    try:
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        run_dir.mkdir()
    except FileExistsError:
        raise ConfigError(
            f"{where}={(cfg.name or cfg.runs_root)!r}: run directory {str(run_dir)!r} already "
            f"exists; choose another name or continue it with resume={run_dir}"
        ) from None
    except OSError as err:
        raise ConfigError(f"name={name!r}: cannot create {str(run_dir)!r}: {err}") from None
    lock = RunLock(run_dir, where)
    atomic_json(config_to_dict(cfg), run_dir / "config.json")
    return run_dir, False, lock


def atomic_json(obj: Any, path: Path) -> None:
    """Writes ``obj`` as JSON to ``path`` through a temporary file (never half-written)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def seed_everything(cfg: TrainConfig, device: torch.device) -> None:
    """Threads, deterministic algorithms, and the torch / numpy / ``random`` seeds of a run."""
    torch.set_num_threads(cfg.num_threads or os.cpu_count() or 1)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=device.type != "cpu")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)


class Session:
    """One training session's outputs: logs, evaluations, checkpoints of a run directory.

    Args:
        cfg: the run's config.
        run: the run's pieces ([`build_run`][mspp_torchrl.runs.build_run]).
        run_dir: its directory.
        state: the loop counters (updated here as phases end).
        optimizers: the optimisers (checkpointed).
        replay: the replay buffer (checkpointed).
        loggers: the TorchRL loggers.
        collection: the session's [`Collection`][mspp_torchrl.collection.Collection]; its
            ``checkpoint_state()`` goes into every checkpoint (``"collection"``).

    Evaluations are [`evaluate_run`][mspp_torchrl.evaluate.evaluate_run]'s deterministic
    episodes on the run's fixed evaluation episodes.
    """

    def __init__(self, cfg: TrainConfig, run: Run, run_dir: Path, state: LoopState,
                 optimizers: dict, replay: Any, loggers: Loggers, *, collection: Any = None):
        self.cfg, self.run, self.run_dir, self.state = cfg, run, run_dir, state
        self.optimizers, self.replay, self.loggers = optimizers, replay, loggers
        self.collection = collection
        self.t_start = time.time()
        self.steps_at_start = state.env_steps
        self.postfix: dict[str, str] = {}

    def record_update(self, values: dict[str, float]) -> None:
        state = self.state
        state.updates += 1
        state.phase_updates += 1
        for name, value in values.items():
            state.phase_sums[name] = state.phase_sums.get(name, 0.0) + value
        # The progress bar's world-model loss: what its optimiser minimises, every term.
        model_loss = sum(v for k, v in values.items() if k.startswith("loss_model_"))
        self.postfix["wm"] = f"{model_loss:.3g}"

    def save_checkpoint(self) -> None:
        """Atomic checkpoint of everything the loop needs to continue exactly."""
        run, state = self.run, self.state
        saved_state = dataclasses.asdict(state)
        saved_state["wall_time"] = state.wall_time + time.time() - self.t_start
        ckpt.atomic_save(
            {
                "version": CHECKPOINT_VERSION,
                "config": config_to_dict(self.cfg),
                "state": saved_state,
                "world_model": run.world_model.state_dict(),
                "agents": None if run.agents is None else run.agents.state_dict(),
                "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
                "replay": ckpt.replay_state(self.replay, root=self.run_dir),
                "rng": ckpt.rng_state({"train": run.env, "eval": run.eval_env}),
                "collection": (None if self.collection is None
                               else self.collection.checkpoint_state()),
                "logs": ckpt.log_positions(self.run_dir / "metrics"),
            },
            self.run_dir / CHECKPOINT_NAME,
        )

    def save_references(self) -> None:
        """Writes ``references.json`` once per run: every reference policy's returns on the
        run's evaluation episodes (see
        [`reference_returns`][mspp_torchrl.diagnostics.reference_returns]).

        Played on an env of their own, with torch's, numpy's and ``random``'s RNG states
        restored afterwards: training and its logs are the same with or without them. A
        failure is reported on one stderr line and the run goes on without the file.
        """
        path = self.run_dir / REFERENCES_NAME
        if path.is_file():  # a resumed run keeps its references
            return
        from mspp_torchrl.diagnostics import reference_returns

        cfg, t0 = self.cfg, time.perf_counter()
        np_state, py_state = np.random.get_state(), random.getstate()
        devices = [torch.cuda.current_device()] if torch.cuda.is_available() else []
        try:
            with torch.random.fork_rng(devices=devices):
                policies = reference_returns(
                    cfg.env, frame_skip=cfg.frame_skip, episodes=cfg.eval_episodes,
                    seed=self.run.eval_seed, from_pixels=cfg.from_pixels)
        except Exception as err:  # noqa: BLE001  (a diagnostic must not stop training)
            first = (str(err).splitlines() or [""])[0]
            print(f"mspp-train: warning: reference policies not computed "
                  f"({type(err).__name__}: {first}); no {REFERENCES_NAME}", file=sys.stderr)
            return
        finally:
            np.random.set_state(np_state)
            random.setstate(py_state)
        atomic_json({
            "env": cfg.env, "frame_skip": cfg.frame_skip, "from_pixels": cfg.from_pixels,
            "episodes": cfg.eval_episodes, "seed": self.run.eval_seed,
            "seconds": time.perf_counter() - t0, "policies": policies,
        }, path)

    def evaluate_and_log(self) -> None:
        from mspp_torchrl import reporting  # pandas and the plotting: on first evaluation

        self.save_references()  # not timed as evaluation
        state, t0 = self.state, time.perf_counter()
        # The run's fixed evaluation episodes, the first one rendered at a watchable size.
        result = evaluate_run(self.run, record=self.cfg.video, frame_size=self.cfg.video_size)
        frames = result.pop("frames")
        result.update(step=state.env_steps, episodes=state.episodes, video=None)
        if frames is not None:
            path = self.run_dir / "videos" / f"eval_{state.episodes:05d}.mp4"
            reporting.write_video(frames, path, fps=video_fps(self.run.eval_env), overwrite=True)
            result["video"] = str(path)
        self.loggers.log("eval/return_mean", result["mean"], state.env_steps)
        self.loggers.log("eval/return_std", result["std"], state.env_steps)
        state.last_eval, state.last_eval_episode = result, state.episodes
        state.video = result["video"] or state.video
        state.plot = str(reporting.plot_learning_curve(self.run_dir))
        seconds = time.perf_counter() - t0
        state.seconds["evaluate"] += seconds
        self.loggers.log("time/evaluate_s", seconds, state.env_steps)  # wall-clock
        self.postfix["eval"] = f"{result['mean']:.1f}"
        if not self.cfg.progress:
            print(self.eval_line(), file=sys.stderr, flush=True)

    def eval_line(self) -> str:
        """The line ``progress=false`` prints after an evaluation: step, return, elapsed, ETA.

        The ETA extrapolates this session's agent steps per second to the rest of the budget.
        """
        state, cfg = self.state, self.cfg
        last = state.last_eval or {}
        now = time.time()
        elapsed = state.wall_time + now - self.t_start
        done = state.env_steps - self.steps_at_start
        left = max(cfg.total_env_steps - state.env_steps, 0)
        eta = left * (now - self.t_start) / done if done > 0 else float("nan")
        return (f"mspp-train: eval at {state.env_steps}/{cfg.total_env_steps} agent steps "
                f"({state.env_steps * cfg.frame_skip} simulator steps, {state.episodes} "
                f"episodes): return {last.get('mean', float('nan')):.1f} +- "
                f"{last.get('std', float('nan')):.1f}; elapsed {_clock(elapsed)}, "
                f"ETA {_clock(eta)}")

    def after_phase(self, phase: Phase, seconds: dict[str, float]) -> None:
        """Log the phase's episodes, the update phase before it and its timing; evaluate and
        checkpoint when due."""
        cfg, state = self.cfg, self.state
        trained_before, start = state.trained_steps, state.env_steps
        state.episodes += len(phase.episodes)
        if phase.random_actions:
            state.random_episodes += len(phase.episodes)
            state.random_steps += phase.frames
        state.phases += 1
        state.env_steps += phase.frames
        step = state.env_steps
        # -- log: every finished episode, at the step it would end at had the phase's episodes
        # been collected one after another (sync: the phase's only episode, at `step`).
        at = start
        for ret, length in phase.episodes:
            at = min(at + length, step)
            self.loggers.log("train/episode_return", ret, at)
            self.loggers.log("train/episode_length", length, at)
        n = state.phase_updates
        for name, total in sorted(state.phase_sums.items()):
            self.loggers.log(f"train/{name}", total / max(n, 1), step)
        for name, value in sorted(phase.metrics.items()):
            self.loggers.log(name, value, step)
        for name, value in sorted(seconds.items()):  # wall-clock: not reproducible
            state.seconds[name] = state.seconds.get(name, 0.0) + value
            self.loggers.log(f"time/{name}_s", value, step)
        state.phase_updates, state.phase_sums = 0, {}
        # -- evaluate / checkpoint every eval_every / checkpoint_every full-length episodes'
        # worth of trained steps (when the count crosses a multiple; on full-length episodes
        # every N trained episodes, as Algorithm 2) and at the end of the budget.
        final = state.env_steps >= cfg.total_env_steps

        def due(every: int) -> bool:
            after = state.trained_steps
            return after > 0 and (
                crossed(every, trained_before, after, self.run.episode_limit) or final)

        if due(cfg.eval_every):
            self.evaluate_and_log()
        if due(cfg.checkpoint_every):
            self.save_checkpoint()
        if phase.episodes:
            self.postfix["ret"] = f"{sum(r for r, _ in phase.episodes) / len(phase.episodes):.1f}"

    def summary(self, status: str, device: torch.device,
                startup_s: float | None = None) -> dict[str, Any]:
        """The run's summary (``summary.json``); ``startup_s``: the collection engine's start."""
        state = self.state
        state.wall_time += time.time() - self.t_start
        last = state.last_eval or {}
        return {
            "status": status,
            "run_dir": str(self.run_dir),
            "config": config_to_dict(self.cfg),
            "versions": _versions(),
            "git_commit": _git_commit(),
            "device": str(device) if device.type == "cpu" else
            f"{device} ({torch.cuda.get_device_name(device)})",
            "cpu": cpu_features(),
            "num_threads": torch.get_num_threads(),
            "precision": self.run.precision,
            "compile": self.cfg.compile,
            "wall_time_s": state.wall_time,
            "session_wall_time_s": time.time() - self.t_start,
            "seconds": dict(state.seconds),
            "env_steps": state.env_steps,
            "simulator_steps": state.env_steps * self.cfg.frame_skip,
            "episodes": state.episodes,
            "updates": state.updates,
            "collection": {
                "collector": self.cfg.collector, "num_workers": self.cfg.num_workers,
                "envs_per_worker": self.cfg.envs_per_worker,
                "startup_s": startup_s,
            },
            "final_eval": {"return_mean": last.get("mean"), "return_std": last.get("std"),
                           "returns": last.get("returns"), "env_steps": last.get("step")},
            "paths": {
                "plot": state.plot,
                "video": state.video,
                "references": (str(self.run_dir / REFERENCES_NAME)
                               if (self.run_dir / REFERENCES_NAME).is_file() else None),
                "checkpoint": str(self.run_dir / CHECKPOINT_NAME),
                "metrics": str(self.run_dir / "metrics" / "scalars"),
            },
        }


def restore(run: Run, saved: dict[str, Any], optimizers, replay, run_dir: Path) -> LoopState:
    """Loads a checkpoint into the run, the optimisers, the replay, the logs and the RNGs.

    Rows the CSV logs gained after the checkpoint are cut back; returns the loop counters.
    """
    load_weights(run, saved, run_dir)  # a config.json that does not fit: one line, exit 2
    for name, opt in optimizers.items():
        opt.load_state_dict(saved["optimizers"][name])
    ckpt.load_replay_state(replay, saved["replay"], root=run_dir)
    ckpt.truncate_logs(run_dir / "metrics", saved["logs"])
    ckpt.set_rng_state(saved["rng"], {"train": run.env, "eval": run.eval_env})
    return loop_state_from_checkpoint(saved["state"], run.episode_limit)


def loop_state_from_checkpoint(values: dict[str, Any], episode_limit: int) -> LoopState:
    """The checkpoint's loop counters; one written before ``random_steps`` existed gets
    ``random_episodes * episode_limit`` (at most ``env_steps``): its seed episodes ran to the
    limit (the step-counted schedule came with the fix for tasks whose episodes end early).

    Examples:
        >>> old = {"env_steps": 500, "episodes": 4, "random_episodes": 2}
        >>> loop_state_from_checkpoint(old, episode_limit=125).trained_steps
        250
    """
    values = dict(values)
    if "random_steps" not in values:
        values["random_steps"] = min(values.get("env_steps", 0),
                                     values.get("random_episodes", 0) * episode_limit)
    return LoopState.from_dict(values)
