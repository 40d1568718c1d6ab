"""The MSPP training loop (paper Algorithm 2) and the ``mspp-train`` console script.

[`train`][mspp_torchrl.pipeline.train] reads top to bottom in labelled blocks: *build*, *collect*
(TorchRL
collectors: one episode per phase in this process with ``collector=sync``, or
``num_workers * envs_per_worker`` episodes' worth per phase from TorchRL's
``MultiSyncCollector`` / ``RayCollector`` with ``collector=multi|ray``; see
[`mspp_torchrl.collect`][mspp_torchrl.collect]), *world model*, *imagine* + *actor-critic*, *plan*
(the acting
policy: encoder -> posterior -> planner -> prior), *evaluate*, *log* and *checkpoint*. The
three algorithms share it:

* ``algo=mspp``: pruning agents ``repeats`` (I) trained in imagination, the fused CEM planner
  (Algorithm 1) acts;
* ``algo=dreamer``: one agent, i = 1, acts with its actor (the planner's ``dreamer`` mode);
* ``algo=planet``: no agents, CEM from N(0, I) acts.

Same world model, replay, update schedule and evaluation everywhere, so comparisons are fair.

Exit codes of ``mspp-train``: 0 finished, stopped (``stop_after_episodes``) or interrupted
by SIGINT/SIGTERM after writing a checkpoint; 2 invalid configuration (one line naming the
field, no traceback); 3 a non-finite loss or gradient (the message names it and the update
step; the last checkpoint is left as it was); 130 a second SIGINT/SIGTERM before the
checkpoint of the first was written.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mspp_torchrl.config import (
    ConfigError,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    default_run_name,
    episode_limit,
    help_text,
    parse_overrides,
    validate_config,
)

__all__ = ["NonFiniteError", "main", "train"]

#: Exit status of ``mspp-train`` for a non-finite loss or gradient.
EXIT_NON_FINITE = 3
#: Exit status of ``mspp-train`` for an invalid configuration.
EXIT_CONFIG = 2

CHECKPOINT_NAME = "checkpoint.pt"
_CHECKPOINT_VERSION = 1
_REPLAY_KEYS = ("action", "is_init")
_NEXT_KEYS = ("reward", "done", "terminated", "truncated")


class NonFiniteError(RuntimeError):
    """A loss or gradient norm became NaN or infinite; training stopped before the update."""


class _Signals:
    """SIGINT/SIGTERM: the first sets a flag (checked at safe points), a second one raises."""

    def __init__(self) -> None:
        self.received: str | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signal.Signals(signum).name

    def __enter__(self) -> _Signals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class _Loggers:
    """TorchRL loggers: CSV always (the plot and resume read it), plus TensorBoard or W&B."""

    def __init__(self, cfg: TrainConfig, run_dir: Path) -> None:
        from torchrl.record.loggers import CSVLogger

        self.loggers = [CSVLogger(exp_name="metrics", log_dir=str(run_dir))]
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


def _device(cfg: TrainConfig) -> torch.device:
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(cfg.device)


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

    import mspp_torchrl

    return {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "mspp_torchrl": mspp_torchrl.__version__,
    }


def _video_fps(env) -> float:
    inner = env.base_env._env
    dt = None
    with contextlib.suppress(Exception):
        dt = float(inner.control_timestep())  # dm_control
    if dt is None:
        dt = getattr(getattr(inner, "unwrapped", inner), "dt", None)
    if not dt:
        return 30.0
    return float(min(max(1.0 / (dt * env.base_env.frame_skip), 5.0), 60.0))


def _run_dir(cfg: TrainConfig) -> Path:
    """The new run directory (created here); an existing one is refused (exit 2)."""
    name = cfg.name or default_run_name(cfg, datetime.now().strftime("%Y%m%d-%H%M%S"))
    run_dir = Path(cfg.runs_root) / name  # an absolute name replaces runs_root
    try:
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        run_dir.mkdir()
    except FileExistsError:
        field = "name" if cfg.name else "runs_root"
        raise ConfigError(
            f"{field}={(cfg.name or cfg.runs_root)!r}: run directory {str(run_dir)!r} already "
            f"exists; choose another name or continue it with resume={run_dir}"
        ) from None
    except OSError as err:
        raise ConfigError(f"name={name!r}: cannot create {str(run_dir)!r}: {err}") from None
    return run_dir


def _check_finite(values: dict[str, torch.Tensor], what: str, step: int, episodes: int) -> None:
    bad = {k: float(v) for k, v in values.items() if not bool(torch.isfinite(v).all())}
    if bad:
        name, value = next(iter(bad.items()))
        raise NonFiniteError(
            f"non-finite {what} {name}={value} at update step {step} (after {episodes} "
            "episodes); stopped before applying it, the last checkpoint is unchanged"
        )


def _atomic_json(obj: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def train(cfg: TrainConfig | dict[str, Any]) -> dict[str, Any]:
    """Trains one agent with Algorithm 2 and writes every output into a fresh run directory.

    Outputs (see ``docs/guides/outputs.md``): ``config.json``, CSV scalars under
    ``metrics/scalars/`` (``train/*``, ``plan/*``, ``eval/return_mean``,
    ``eval/return_std``; step = environment steps), ``learning_curve.png`` (updated at every
    evaluation), ``videos/eval_<episodes>.mp4`` (one evaluation episode per evaluation),
    ``checkpoint.pt`` (every ``checkpoint_every`` episodes and at the end), pixel runs'
    memory-mapped replay under ``replay/``, and ``summary.json`` at the end.

    SIGINT/SIGTERM: the current update step or episode is finished, a checkpoint written and
    the function returns with ``status="interrupted"``; ``cfg.resume = run_dir`` continues.

    Args:
        cfg: a [`TrainConfig`][mspp_torchrl.config.TrainConfig] (or its dict form); validated first.

    Returns:
        The summary (also written to ``summary.json`` when the budget is reached), with
        ``status`` ``"finished"``, ``"stopped"`` (``stop_after_episodes``) or
        ``"interrupted"``, and ``run_dir``.

    Raises:
        ConfigError: invalid configuration (before any work).
        NonFiniteError: a non-finite loss or gradient norm.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from tqdm.auto import tqdm

    from mspp_torchrl import checkpoint as ckpt
    from mspp_torchrl import collect as engines
    from mspp_torchrl import reporting
    from mspp_torchrl.envs import make_env
    from mspp_torchrl.objectives import PruningActorsLoss
    from mspp_torchrl.planners import MSPPPlanner
    from mspp_torchrl.policy import make_real_world_policy
    from mspp_torchrl.replay import make_sequence_replay, sample_sequences
    from mspp_torchrl.world_model import RSSMWorldModel, WorldModelLoss

    if not isinstance(cfg, TrainConfig):
        cfg = config_from_dict(cfg)
    session_start = time.time()

    # ========================================================================================
    # Build: validate, run directory, seeds, envs, world model, agents, planner, policy,
    # optimisers, replay, loggers.
    # ========================================================================================
    validate_config(cfg)
    resuming = cfg.resume is not None
    if resuming:
        run_dir = Path(cfg.resume)
        if not (run_dir / CHECKPOINT_NAME).is_file():
            raise ConfigError(f"resume={cfg.resume!r}: no {CHECKPOINT_NAME} in that directory")
    else:
        run_dir = _run_dir(cfg)
        _atomic_json(config_to_dict(cfg), run_dir / "config.json")
    checkpoint_path = run_dir / CHECKPOINT_NAME
    metrics_dir = run_dir / "metrics"

    device = _device(cfg)
    torch.set_num_threads(cfg.num_threads or os.cpu_count() or 1)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=device.type != "cpu")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)

    env = make_env(cfg.env, from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip,
                   seed=cfg.seed, image_size=cfg.image_size, device=device)
    eval_env = make_env(cfg.env, from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip,
                        seed=(cfg.seed + 1_000_003) % 2**32, image_size=cfg.image_size,
                        device=device)
    obs_key = env.base_env.obs_key
    limit = episode_limit(env)
    obs_shape = tuple(env.observation_spec[obs_key].shape)
    action_dim = int(env.action_spec.shape[-1])

    world_model = RSSMWorldModel(
        obs_shape=obs_shape, action_dim=action_dim, state_dim=cfg.state_dim,
        belief_dim=cfg.belief_dim, hidden_dim=cfg.hidden_dim, embedding_dim=cfg.embedding_dim,
    ).to(device)
    model_loss = WorldModelLoss(world_model, free_nats=cfg.free_nats)
    agents = None
    if cfg.algo != "planet":
        agents = PruningActorsLoss(
            world_model, repeats=tuple(cfg.repeats) if cfg.algo == "mspp" else (1,),
            horizon=cfg.imagination_horizon, gamma=cfg.gamma, lmbda=cfg.lmbda,
            actor_hidden=cfg.actor_hidden, value_hidden=cfg.actor_hidden,
        ).to(device)
    planner = MSPPPlanner(
        world_model=world_model, agents=agents, mode=cfg.algo,
        planning_horizon=cfg.planning_horizon, optim_steps=cfg.optim_steps,
        num_candidates=cfg.num_candidates, top_k=cfg.top_k,
        exploration_noise=cfg.exploration_noise,
    ).to(device)
    policy = make_real_world_policy(world_model, planner, observation_key=obs_key)
    env.append_transform(policy.make_tensordict_primer())
    eval_env.append_transform(policy.make_tensordict_primer())
    repeats = list(agents.repeats) if agents is not None else []
    # Envs per collection phase (1 for sync) and update steps between two phases: C update
    # steps per `limit` frames collected (per episode for fixed-length tasks, Algorithm 2).
    n_envs = cfg.num_workers * cfg.envs_per_worker
    updates_per_phase = cfg.collect_interval * n_envs
    # multi/ray: whole random phases until S episodes' worth (S rounded up to n_envs).
    seed_frames = -(-cfg.seed_episodes // n_envs) * n_envs * limit

    adam = dict(eps=cfg.adam_eps)
    optimizers = {"model": torch.optim.Adam(world_model.parameters(), lr=cfg.model_lr, **adam)}
    if agents is not None:
        optimizers["actor"] = torch.optim.Adam(agents.actor_parameters(), lr=cfg.actor_lr, **adam)
        optimizers["value"] = torch.optim.Adam(agents.value_parameters(), lr=cfg.value_lr, **adam)

    replay = make_sequence_replay(
        cfg.replay_capacity, slice_len=cfg.seq_len, batch_size=cfg.batch_size,
        pixel_obs=cfg.from_pixels, scratch_dir=run_dir / "replay", device=device,
    )

    # Loop counters; everything here goes into the checkpoint.
    state: dict[str, Any] = {
        "env_steps": 0,          # agent steps of training episodes (seed episodes included)
        "episodes": 0,           # training episodes collected (seed episodes included)
        "random_episodes": 0,    # of which collected with random actions (seed episodes)
        "phases": 0,             # collection phases (sync: episodes)
        "next_traj_id": 0,       # first unused replay trajectory id
        "updates": 0,            # update steps done (world model + G actor-critic updates)
        "phase_updates": 0,      # update steps done in the current collect interval
        "phase_sums": {},        # running sums of the logged losses of the current interval
        "last_eval_episode": -1,
        "last_eval": None,       # {"mean", "std", "step", "episodes", "video"}
        "wall_time": 0.0,        # seconds of training over all sessions
        "plot": None,
        "video": None,
    }

    envs = {"train": env, "eval": eval_env}
    if resuming:
        saved = ckpt.load_checkpoint(checkpoint_path)
        world_model.load_state_dict(saved["world_model"])
        if agents is not None:
            agents.load_state_dict(saved["agents"])
        for name, opt in optimizers.items():
            opt.load_state_dict(saved["optimizers"][name])
        ckpt.load_replay_state(replay, saved["replay"], root=run_dir)
        ckpt.truncate_logs(metrics_dir, saved["logs"])
        episodes = saved["state"]["episodes"]  # defaults for checkpoints without the keys
        state.update(random_episodes=min(episodes, cfg.seed_episodes), phases=episodes,
                     next_traj_id=episodes)
        state.update(saved["state"])
        ckpt.set_rng_state(saved["rng"], envs)
    loggers = _Loggers(cfg, run_dir)

    def save_checkpoint() -> None:
        """Atomic checkpoint of everything the loop needs to continue exactly."""
        ckpt.atomic_save(
            {
                "version": _CHECKPOINT_VERSION,
                "config": config_to_dict(cfg),
                "state": dict(state, wall_time=state["wall_time"] + time.time() - t_session),
                "world_model": world_model.state_dict(),
                "agents": None if agents is None else agents.state_dict(),
                "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
                "replay": ckpt.replay_state(replay, root=run_dir),
                "rng": ckpt.rng_state(envs),
                "logs": ckpt.log_positions(metrics_dir),
            },
            checkpoint_path,
        )

    # ========================================================================================
    # Collect. sync: one whole episode with a fresh TorchRL Collector (the random policy for
    # the seed episodes, the real-world policy with exploration noise afterwards); a fresh
    # collector per episode makes an interrupted-and-resumed run consume exactly the RNG of
    # an uninterrupted one (construction resets the env). multi/ray: one synchronous batch of
    # `limit` steps from each of the n_envs envs of the persistent collector.
    # ========================================================================================
    keep = [obs_key, *_REPLAY_KEYS, *[("next", k) for k in (obs_key, *_NEXT_KEYS)]]
    collection = None  # the persistent multi/ray collector, built in the loop's try block
    replay_writer = engines.ReplayWriter(keep)  # its held-back tails are not checkpointed

    def planner_metrics(batch) -> dict[str, float]:
        metrics = {}
        if ("planner", "top_k_share") in batch.keys(True):
            share = batch.get(("planner", "top_k_share")).float()
            share = share.reshape(-1, share.shape[-1]).mean(0)
            for k, r in enumerate(repeats):
                metrics[f"plan/topk_share_{r}"] = float(share[k])
        if ("planner", "return") in batch.keys(True):
            metrics["plan/predicted_return"] = float(batch.get(("planner", "return")).mean())
        return metrics

    def collect_episode(random_actions: bool):
        batch = engines.collect_sync_episode(env, None if random_actions else policy, limit)
        data = batch.select(*keep)
        # Episode ids unique across collectors (each new collector restarts at 0).
        data.set(engines.TRAJ_KEY,
                 torch.full((data.shape[0],), state["next_traj_id"], dtype=torch.int64,
                            device=data.device))
        state["next_traj_id"] += 1
        replay.extend(data)
        ret, length = float(batch.get(("next", "reward")).sum()), int(batch.shape[0])
        return [(ret, length)], length, planner_metrics(batch), random_actions

    def collect_phase(random_actions: bool):
        batch = collection.next()
        # Whole episodes only: an unfinished one is held back by the writer until it ends
        # (the env-step counter below counts every collected frame, held back or not).
        data, state["next_traj_id"] = replay_writer.write(batch, state["next_traj_id"])
        if data.numel():
            replay.extend(data)
        metrics = {} if random_actions else planner_metrics(batch)
        return engines.completed_episodes(batch), int(batch.numel()), metrics, random_actions

    def start_collection():
        factories = engines.make_env_factories(
            cfg.env, num_workers=cfg.num_workers, envs_per_worker=cfg.envs_per_worker,
            seed=cfg.seed, primer=policy.make_tensordict_primer(), phase=state["phases"],
            from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip,
            image_size=cfg.image_size, deterministic=cfg.deterministic,
        )
        return engines.ParallelCollector(
            cfg.collector, factories, policy, frames_per_env=limit,
            init_random_frames=max(seed_frames - state["env_steps"], 0),
            ray_address=cfg.ray_address, num_threads=torch.get_num_threads(),
        )

    # ========================================================================================
    # Evaluate: deterministic policy, several episodes, undiscounted return mean and std;
    # the first episode is recorded as an mp4.
    # ========================================================================================
    def evaluate() -> dict[str, Any]:
        returns, frames = [], []
        pixels = cfg.from_pixels
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            for k in range(cfg.eval_episodes):
                record = cfg.video and k == 0
                td = eval_env.reset()
                if record and not pixels:
                    frames.append(reporting.render_frame(eval_env))

                def on_step(*_args, _record=record):
                    if _record and not pixels:
                        frames.append(reporting.render_frame(eval_env))

                traj = eval_env.rollout(
                    limit, policy, tensordict=td, auto_reset=False,
                    break_when_any_done=True, callback=on_step,
                )
                returns.append(float(traj.get(("next", "reward")).sum()))
                if record and pixels:
                    frames.extend(traj.get("pixels").cpu().unbind(0))
                    frames.append(traj.get(("next", "pixels"))[-1].cpu())
        values = torch.tensor(returns, dtype=torch.float64)
        result = {
            "mean": float(values.mean()),
            "std": float(values.std(unbiased=False)),
            "returns": returns,
            "step": state["env_steps"],
            "episodes": state["episodes"],
            "video": None,
        }
        if frames:
            path = run_dir / "videos" / f"eval_{state['episodes']:05d}.mp4"
            reporting.write_video(torch.stack(frames), path, fps=_video_fps(eval_env),
                                  overwrite=True)
            result["video"] = str(path)
        return result

    # ========================================================================================
    # World model + imagine + actor-critic: one update step on one batch of B sequences.
    # ========================================================================================
    def update_step() -> dict[str, float]:
        batch = sample_sequences(replay)
        # World model: negative ELBO, Adam, gradient clip.
        losses = model_loss(batch)
        total = losses["loss_model_reco"] + losses["loss_model_reward"] + losses["loss_model_kl"]
        _check_finite({k: v for k, v in losses.items() if k.startswith("loss_")}, "loss",
                      state["updates"] + 1, state["episodes"])
        opt = optimizers["model"]
        opt.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(world_model.parameters(), cfg.grad_clip)
        _check_finite({"world_model": grad_norm}, "gradient norm", state["updates"] + 1,
                      state["episodes"])
        opt.step()
        out = {k: float(v.detach()) for k, v in losses.items()}
        out["grad_norm_model"] = float(grad_norm)
        if agents is None:
            return out
        # Imagine + actor-critic: G updates of every agent from the batch's posterior states
        # (written by the world-model loss, detached), world model frozen.
        start = batch.get("next").select("state", "belief")
        sums: dict[str, float] = defaultdict(float)
        for _ in range(cfg.training_repeats):
            ac = agents(start)
            actor_loss = sum(ac[f"loss_actor_{r}"] for r in repeats)
            value_loss = sum(ac[f"loss_value_{r}"] for r in repeats)
            _check_finite({k: v for k, v in ac.items() if k.startswith("loss_")}, "loss",
                          state["updates"] + 1, state["episodes"])
            optimizers["actor"].zero_grad(set_to_none=True)
            optimizers["value"].zero_grad(set_to_none=True)
            (actor_loss + value_loss).backward()
            norms = agents.clip_grad_norm_(cfg.grad_clip)
            _check_finite({f"agents ({'actor' if j == 0 else 'value'}, i={r})": norms[j, k]
                           for j in range(2) for k, r in enumerate(repeats)},
                          "gradient norm", state["updates"] + 1, state["episodes"])
            optimizers["actor"].step()
            optimizers["value"].step()
            for k, v in ac.items():
                sums[k] += float(v.detach())
        out.update({k: v / cfg.training_repeats for k, v in sums.items()})
        return out

    # ========================================================================================
    # The loop (Algorithm 2).
    # ========================================================================================
    t_session = time.time()
    steps_at_start = state["env_steps"]
    status = "finished"
    bar = tqdm(total=cfg.total_env_steps, initial=min(state["env_steps"], cfg.total_env_steps),
               unit="step", disable=not cfg.progress, dynamic_ncols=True, file=sys.stderr,
               desc=f"{cfg.algo} {cfg.env}")
    postfix: dict[str, str] = {}

    def after_phase(episodes: list[tuple[float, int]], frames: int,
                    metrics: dict[str, float], random_actions: bool) -> None:
        """Log the phase's episodes (and the update phase before), evaluate, checkpoint."""
        trained_before = state["episodes"] - state["random_episodes"]
        start = state["env_steps"]
        state["episodes"] += len(episodes)
        if random_actions:
            state["random_episodes"] += len(episodes)
        state["phases"] += 1
        state["env_steps"] += frames
        step = state["env_steps"]
        # -- log ------------------------------------------------------------------------------
        # Every finished episode, at the step it would end at had the phase's episodes been
        # collected one after another (sync: the phase's only episode, at `step`).
        at = start
        for ret, length in episodes:
            at = min(at + length, step)
            loggers.log("train/episode_return", ret, at)
            loggers.log("train/episode_length", length, at)
        n = state["phase_updates"]
        for name, total in sorted(state["phase_sums"].items()):
            loggers.log(f"train/{name}", total / max(n, 1), step)
        for name, value in sorted(metrics.items()):
            loggers.log(name, value, step)
        state["phase_updates"] = 0
        state["phase_sums"] = {}
        # -- evaluate -------------------------------------------------------------------------
        # Every eval_every / checkpoint_every trained episodes: when the count crosses a
        # multiple (sync: trained % every == 0).
        trained = state["episodes"] - state["random_episodes"]
        final = state["env_steps"] >= cfg.total_env_steps

        def due(every: int) -> bool:
            return trained > 0 and (trained // every > trained_before // every or final)

        if due(cfg.eval_every):
            result = evaluate()
            loggers.log("eval/return_mean", result["mean"], step)
            loggers.log("eval/return_std", result["std"], step)
            state["last_eval"] = result
            state["last_eval_episode"] = state["episodes"]
            state["video"] = result["video"] or state["video"]
            state["plot"] = str(reporting.plot_learning_curve(run_dir))
            postfix["eval"] = f"{result['mean']:.1f}"
        # -- checkpoint -----------------------------------------------------------------------
        if due(cfg.checkpoint_every):
            save_checkpoint()
        elapsed = time.time() - t_session
        if episodes:
            postfix["ret"] = f"{sum(r for r, _ in episodes) / len(episodes):.1f}"
        postfix["fps"] = f"{(state['env_steps'] - steps_at_start) / max(elapsed, 1e-9):.1f}"
        bar.set_postfix(postfix, refresh=False)
        bar.update(min(step, cfg.total_env_steps) - bar.n)

    def stop_requested() -> bool:
        return signals.received is not None or (
            cfg.stop_after_episodes is not None
            and state["episodes"] >= cfg.stop_after_episodes
        )

    with _Signals() as signals:
        try:
            sync = cfg.collector == "sync"
            if not sync and state["env_steps"] < cfg.total_env_steps:
                collection = start_collection()
            # Collect: S random seed episodes (multi/ray: whole phases, S rounded up to n_envs).
            if sync:
                while state["episodes"] < cfg.seed_episodes and not stop_requested():
                    after_phase(*collect_episode(random_actions=True))
            else:
                while state["env_steps"] < seed_frames and not stop_requested():
                    after_phase(*collect_phase(random_actions=True))
            while state["env_steps"] < cfg.total_env_steps and not stop_requested():
                # World model + imagine + actor-critic: C update steps per episode to collect.
                while state["phase_updates"] < updates_per_phase and not stop_requested():
                    values = update_step()
                    state["updates"] += 1
                    state["phase_updates"] += 1
                    sums = state["phase_sums"]
                    for name, value in values.items():
                        sums[name] = sums.get(name, 0.0) + value
                    postfix["wm"] = f"{values['loss_model_reco'] + values['loss_model_reward']:.3g}"
                    if repeats:
                        postfix["actor"] = f"{values[f'loss_actor_{repeats[0]}']:.3g}"
                if stop_requested():
                    break
                # Plan + collect: the real-world policy with exploration noise (multi/ray: the
                # new weights pushed to the workers first).
                if sync:
                    after_phase(*collect_episode(random_actions=False))
                else:
                    collection.push_weights(policy)
                    after_phase(*collect_phase(random_actions=False))
            if state["env_steps"] >= cfg.total_env_steps and not stop_requested():
                if state["last_eval_episode"] != state["episodes"]:
                    result = evaluate()  # a budget reached inside the seed episodes
                    loggers.log("eval/return_mean", result["mean"], state["env_steps"])
                    loggers.log("eval/return_std", result["std"], state["env_steps"])
                    state.update(last_eval=result, last_eval_episode=state["episodes"])
                    state["video"] = result["video"] or state["video"]
                    state["plot"] = str(reporting.plot_learning_curve(run_dir))
                    save_checkpoint()
                elif not checkpoint_path.exists():
                    save_checkpoint()
            else:
                status = "interrupted" if signals.received else "stopped"
                save_checkpoint()
        finally:
            if collection is not None:
                collection.shutdown()
            bar.close()
            loggers.close()
            env.close()
            eval_env.close()

    state["wall_time"] += time.time() - t_session
    last = state["last_eval"] or {}
    summary = {
        "status": status,
        "run_dir": str(run_dir),
        "config": config_to_dict(cfg),
        "versions": _versions(),
        "git_commit": _git_commit(),
        "device": str(device) if device.type == "cpu" else
        f"{device} ({torch.cuda.get_device_name(device)})",
        "num_threads": torch.get_num_threads(),
        "wall_time_s": state["wall_time"],
        "session_wall_time_s": time.time() - session_start,
        "env_steps": state["env_steps"],
        "episodes": state["episodes"],
        "updates": state["updates"],
        "collection": {
            "collector": cfg.collector, "num_workers": cfg.num_workers,
            "envs_per_worker": cfg.envs_per_worker,
            "startup_s": None if collection is None else collection.startup_s,
        },
        "final_eval": {"return_mean": last.get("mean"), "return_std": last.get("std"),
                       "returns": last.get("returns"), "env_steps": last.get("step")},
        "paths": {
            "plot": state["plot"],
            "video": state["video"],
            "checkpoint": str(checkpoint_path),
            "metrics": str(metrics_dir / "scalars"),
        },
    }
    if status == "finished":
        _atomic_json(summary, run_dir / "summary.json")
    else:
        summary["signal"] = signals.received
    return summary


def main(argv: list[str] | None = None) -> int:
    """The ``mspp-train`` console script: Hydra overrides in, exit status out.

    ``--print-config`` (or Hydra's ``--cfg job``) prints the resolved config (preset and
    overrides applied, validated without building the env) as YAML and exits 0; nothing is
    trained and no run directory is created.

    Args:
        argv: the overrides (default ``sys.argv[1:]``); ``-h``/``--help`` prints every field,
            ``--print-config`` the resolved config.

    Returns:
        The exit status (0, 2, 3 or 130; see the module docstring).
    """
    from mspp_torchrl.console import plain_logs_unless_tty

    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help") for a in argv):
        print(help_text())
        return 0
    print_config = "--print-config" in argv
    argv = [a for a in argv if a != "--print-config"]
    for flag in ("--cfg", "-c"):  # Hydra's spelling; only its "job" part exists here
        while flag in argv:
            at = argv.index(flag)
            what = argv[at + 1] if at + 1 < len(argv) else None
            if what != "job":
                print(f"mspp-train: {flag} {what or ''}: only '{flag} job' is supported (the "
                      "resolved training config; also --print-config)", file=sys.stderr)
                return EXIT_CONFIG
            print_config = True
            del argv[at:at + 2]
    plain_logs_unless_tty()
    try:
        cfg = parse_overrides(argv)
        if print_config:
            from omegaconf import OmegaConf

            validate_config(cfg, check_env=False)
            print(OmegaConf.to_yaml(config_to_dict(cfg)), end="")
            return 0
        summary = train(cfg)
    except ConfigError as err:
        print(f"mspp-train: invalid configuration: {err}", file=sys.stderr)
        return EXIT_CONFIG
    except NonFiniteError as err:
        print(f"mspp-train: {err}", file=sys.stderr)
        return EXIT_NON_FINITE
    except KeyboardInterrupt:
        print("mspp-train: interrupted twice; stopped without a new checkpoint (the previous "
              "one, if any, is intact)", file=sys.stderr)
        return 130
    run_dir = summary["run_dir"]
    if summary["status"] == "finished":
        final = summary["final_eval"]
        print(f"mspp-train: done: {summary['env_steps']} env steps, eval return "
              f"{final['return_mean']:.2f} +- {final['return_std']:.2f}; run directory {run_dir}")
    else:
        why = (f"received {summary['signal']}" if summary["status"] == "interrupted"
               else f"stop_after_episodes={cfg.stop_after_episodes}")
        print(f"mspp-train: {why}: checkpoint written after {summary['episodes']} episodes "
              f"({summary['env_steps']} env steps); continue with: mspp-train resume={run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

