"""The MSPP training loop (paper Algorithm 2) and the ``mspp-train`` console script.

[`train`][mspp_torchrl.pipeline.train] tells Algorithm 2 top to bottom: *build* the run
([`build_run`][mspp_torchrl.runs.build_run]), *collect* S random seed episodes, then repeat
*update* (C update steps: world model, then imagination + actor-critic of every agent) and
*collect* (one episode with the real-world policy: encoder -> posterior -> planner -> prior),
with *log*, *evaluate* and *checkpoint* after every collection phase. The steps are
module-level functions that can be called on their own:
[`update_step`][mspp_torchrl.pipeline.update_step] (one update on one batch),
[`evaluate`][mspp_torchrl.pipeline.evaluate] (deterministic episodes on the run's fixed
evaluation episodes), [`collect_episode`][mspp_torchrl.pipeline.collect_episode] (``sync``) and
[`collect_phase`][mspp_torchrl.pipeline.collect_phase] (``multi``/``ray``: TorchRL's
``MultiSyncCollector`` / ``RayCollector``, see [`mspp_torchrl.collect`][mspp_torchrl.collect]);
the loop counters are a [`LoopState`][mspp_torchrl.session.LoopState]. The three algorithms
share the loop:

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

import sys
import time
from collections import defaultdict
from typing import Any

import torch
from tensordict import TensorDictBase

from mspp_torchrl.config import (
    ConfigError,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    help_text,
    parse_overrides,
    validate_config,
)
from mspp_torchrl.runs import CHECKPOINT_NAME, Run, build_run, resolve_device
from mspp_torchrl.session import (
    Loggers,
    LoopState,
    Phase,
    Session,
    Signals,
    atomic_json,
    open_run_dir,
    restore,
    seed_everything,
)

__all__ = [
    "LoopState",
    "NonFiniteError",
    "collect_episode",
    "collect_phase",
    "evaluate",
    "main",
    "make_optimizers",
    "train",
    "update_step",
]

#: Exit status of ``mspp-train`` for a non-finite loss or gradient.
EXIT_NON_FINITE = 3
#: Exit status of ``mspp-train`` for an invalid configuration.
EXIT_CONFIG = 2

#: What the replay keeps of a collected step (besides the observation).
_REPLAY_KEYS = ("action", "is_init")
_NEXT_KEYS = ("reward", "done", "terminated", "truncated")


class NonFiniteError(RuntimeError):
    """A loss or gradient norm became NaN or infinite; training stopped before the update."""


# ---------------------------------------------------------------------------------------------
# The steps of the loop
def make_optimizers(run: Run) -> dict[str, torch.optim.Optimizer]:
    """Adam for the world model, and for the actors and the values when the run has agents.

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> run = build_run(make_config("debug"), envs=False)
        >>> sorted(make_optimizers(run))
        ['actor', 'model', 'value']
    """
    cfg = run.cfg
    adam = dict(eps=cfg.adam_eps)
    optimizers = {"model": torch.optim.Adam(run.world_model.parameters(), lr=cfg.model_lr,
                                            **adam)}
    if run.agents is not None:
        optimizers["actor"] = torch.optim.Adam(run.agents.actor_parameters(), lr=cfg.actor_lr,
                                               **adam)
        optimizers["value"] = torch.optim.Adam(run.agents.value_parameters(), lr=cfg.value_lr,
                                               **adam)
    return optimizers


def _check_finite(values: dict[str, torch.Tensor], what: str, step: int, episodes: int) -> None:
    bad = {k: float(v) for k, v in values.items() if not bool(torch.isfinite(v).all())}
    if bad:
        name, value = next(iter(bad.items()))
        raise NonFiniteError(
            f"non-finite {what} {name}={value} at update step {step} (after {episodes} "
            "episodes); stopped before applying it, the last checkpoint is unchanged"
        )


def update_step(
    run: Run,
    optimizers: dict[str, torch.optim.Optimizer],
    batch: TensorDictBase,
    *,
    step: int = 1,
    episodes: int = 0,
) -> dict[str, float]:
    """One update step on a ``[B, L]`` batch: the world model, then G actor-critic updates.

    World model: the negative ELBO (Eq. 1), Adam, gradient-norm clip. Agents (if any): G =
    ``training_repeats`` updates of every agent from the batch's posterior latents (written by
    the world-model loss, detached; ``imagination_starts`` of them at random when set), world
    model frozen; each agent's gradient is clipped on its own. Nothing is applied when a loss
    or gradient norm is not finite.

    Args:
        run: the run (its ``cfg`` gives the clip and G).
        optimizers: from [`make_optimizers`][mspp_torchrl.pipeline.make_optimizers].
        batch: ``[B, L]`` replay slices (from ``sample_sequences``).
        step: the update's number, named in a non-finite error.
        episodes: episodes collected so far, named in a non-finite error.

    Returns:
        The losses and metrics as floats (agent entries averaged over the G updates), plus
        ``grad_norm_model``.

    Raises:
        NonFiniteError: a loss or gradient norm is NaN or infinite.
    """
    cfg = run.cfg
    world_model, agents = run.world_model, run.agents
    # World model: negative ELBO, Adam, gradient clip.
    losses = run.world_model_loss(batch)
    total = losses["loss_model_reco"] + losses["loss_model_reward"] + losses["loss_model_kl"]
    _check_finite({k: v for k, v in losses.items() if k.startswith("loss_")}, "loss", step,
                  episodes)
    opt = optimizers["model"]
    opt.zero_grad(set_to_none=True)
    total.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(world_model.parameters(), cfg.grad_clip)
    _check_finite({"world_model": grad_norm}, "gradient norm", step, episodes)
    opt.step()
    out = {k: float(v.detach()) for k, v in losses.items()}
    out["grad_norm_model"] = float(grad_norm)
    if agents is None:
        return out
    # Imagine + actor-critic: G updates of every agent from the posterior latents.
    start = batch.get("next").select("state", "belief").reshape(-1)
    if cfg.imagination_starts is not None and cfg.imagination_starts < start.numel():
        # A random subset of the start states (the cost of imagination is linear in them).
        start = start[torch.randperm(start.numel(), device=start.device)[
            : cfg.imagination_starts]]
    repeats = agents.repeats
    sums: dict[str, float] = defaultdict(float)
    for _ in range(cfg.training_repeats):
        ac = agents(start)
        actor_loss = sum(ac[f"loss_actor_{r}"] for r in repeats)
        value_loss = sum(ac[f"loss_value_{r}"] for r in repeats)
        _check_finite({k: v for k, v in ac.items() if k.startswith("loss_")}, "loss", step,
                      episodes)
        optimizers["actor"].zero_grad(set_to_none=True)
        optimizers["value"].zero_grad(set_to_none=True)
        (actor_loss + value_loss).backward()
        norms = agents.clip_grad_norm_(cfg.grad_clip)
        _check_finite({f"agents ({'actor' if j == 0 else 'value'}, i={r})": norms[j, k]
                       for j in range(2) for k, r in enumerate(repeats)},
                      "gradient norm", step, episodes)
        optimizers["actor"].step()
        optimizers["value"].step()
        for k, v in ac.items():
            sums[k] += float(v.detach())
    out.update({k: v / cfg.training_repeats for k, v in sums.items()})
    return out


def evaluate(run: Run, *, episodes: int | None = None, record: bool = False) -> dict[str, Any]:
    """Deterministic episodes of the run's acting policy on its fixed evaluation episodes.

    Every evaluation replays the same initial states (the eval env re-seeded with the run's
    evaluation seed; see [`evaluate_policy`][mspp_torchrl.evaluate.evaluate_policy]), so the
    learning curve compares like with like and the reference policies of ``mspp-eval`` and
    ``benchmarks/`` meet the same episodes. Torch's RNG is forked: evaluating does not change
    what training draws next.

    Args:
        run: the run (its ``eval_env`` and ``policy``).
        episodes: number of episodes (default ``cfg.eval_episodes``).
        record: also return the first episode's frames.

    Returns:
        ``{"mean", "std", "returns", "frames"}``.
    """
    from mspp_torchrl.evaluate import evaluate_policy

    episodes = run.cfg.eval_episodes if episodes is None else episodes
    return evaluate_policy(run.eval_env, run.policy, episodes, seed=run.eval_seed,
                           limit=run.episode_limit, record=record)


def _planner_metrics(batch, repeats: tuple[int, ...]) -> dict[str, float]:
    metrics = {}
    if ("planner", "top_k_share") in batch.keys(True):
        share = batch.get(("planner", "top_k_share")).float()
        share = share.reshape(-1, share.shape[-1]).mean(0)
        for k, r in enumerate(repeats):
            metrics[f"plan/topk_share_{r}"] = float(share[k])
    if ("planner", "return") in batch.keys(True):
        metrics["plan/predicted_return"] = float(batch.get(("planner", "return")).mean())
    return metrics


def _replay_keys(obs_key: str) -> list:
    return [obs_key, *_REPLAY_KEYS, *[("next", k) for k in (obs_key, *_NEXT_KEYS)]]


def collect_episode(run: Run, replay, state: LoopState, *, random_actions: bool,
                    stream_id: int | None = None) -> Phase:
    """``sync`` collection: one whole episode in this process, written to the replay.

    Random actions for the seed episodes, else the run's policy with exploration noise (a
    fresh TorchRL ``Collector`` per episode; see
    [`collect_sync_episode`][mspp_torchrl.collect.collect_sync_episode]). The episode gets the
    next trajectory id of ``state`` (and ``stream_id``, for a ``cross_episodes`` replay).
    """
    from mspp_torchrl.collect import collect_sync_episode, episode_to_replay

    batch = collect_sync_episode(run.env, None if random_actions else run.policy,
                                 run.episode_limit)
    # Episode ids unique across collectors (each new collector restarts at 0).
    data = episode_to_replay(batch, state.next_traj_id, keys=_replay_keys(run.obs_key),
                             stream_id=stream_id)
    state.next_traj_id += 1
    replay.extend(data)
    ret, length = float(batch.get(("next", "reward")).sum()), int(batch.shape[0])
    repeats = run.agents.repeats if run.cfg.algo == "mspp" else ()
    return Phase([(ret, length)], length, _planner_metrics(batch, repeats), random_actions)


def collect_phase(run: Run, collection, writer, replay, state: LoopState, *,
                  random_actions: bool) -> Phase:
    """``multi``/``ray`` collection: one synchronous batch of every env, whole episodes kept.

    An unfinished episode is held back by the ``writer`` (a
    [`ReplayWriter`][mspp_torchrl.collect.ReplayWriter]) until it ends; the frame count covers
    every collected frame, held back or not.
    """
    from mspp_torchrl.collect import completed_episodes

    batch = collection.next()
    data, state.next_traj_id = writer.write(batch, state.next_traj_id)
    if data.numel():
        replay.extend(data)
    repeats = run.agents.repeats if run.cfg.algo == "mspp" else ()
    metrics = {} if random_actions else _planner_metrics(batch, repeats)
    return Phase(completed_episodes(batch), int(batch.numel()), metrics, random_actions)


def _start_collection(run: Run, state: LoopState, seed_frames: int):
    from mspp_torchrl import collect as engines

    cfg = run.cfg
    factories = engines.make_env_factories(
        cfg.env, num_workers=cfg.num_workers, envs_per_worker=cfg.envs_per_worker,
        seed=cfg.seed, primer=run.policy.make_tensordict_primer(), phase=state.phases,
        from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip, image_size=cfg.image_size,
        deterministic=cfg.deterministic,
    )
    return engines.ParallelCollector(
        cfg.collector, factories, run.policy, frames_per_env=run.episode_limit,
        init_random_frames=max(seed_frames - state.env_steps, 0),
        ray_address=cfg.ray_address, num_threads=torch.get_num_threads(),
    )


# ---------------------------------------------------------------------------------------------
# Algorithm 2
def train(cfg: TrainConfig | dict[str, Any]) -> dict[str, Any]:
    """Trains one agent with Algorithm 2 and writes every output into its run directory.

    Outputs (see ``docs/guides/outputs.md``): ``config.json``, CSV scalars under
    ``metrics/scalars/`` (``train/*``, ``plan/*``, ``eval/return_mean``,
    ``eval/return_std``, and the wall-clock seconds of each phase under ``time/``; step =
    environment steps), ``learning_curve.png`` (updated at every evaluation),
    ``videos/eval_<episodes>.mp4`` (one evaluation episode per evaluation),
    ``checkpoint.pt`` (every ``checkpoint_every`` episodes and at the end), pixel runs'
    memory-mapped replay under ``replay/``, and ``summary.json`` at the end.

    SIGINT/SIGTERM: the current update step or episode is finished, a checkpoint written and
    the function returns with ``status="interrupted"``; ``cfg.resume = run_dir`` continues.

    Args:
        cfg: a [`TrainConfig`][mspp_torchrl.config.TrainConfig] (or its dict form); validated
            first.

    Returns:
        The summary (also written to ``summary.json`` when the budget is reached), with
        ``status`` ``"finished"``, ``"stopped"`` (``stop_after_episodes``) or
        ``"interrupted"``, and ``run_dir``.

    Raises:
        ConfigError: invalid configuration (before any work).
        NonFiniteError: a non-finite loss or gradient norm.
    """
    from mspp_torchrl import checkpoint as ckpt
    from mspp_torchrl.collect import ReplayWriter
    from mspp_torchrl.replay import make_sequence_replay, sample_sequences

    # -- build: config, run directory, seeds, run (envs, models, planner, policy), optimisers,
    # replay, loggers; or all of it restored from the checkpoint of resume=RUN_DIR.
    cfg = cfg if isinstance(cfg, TrainConfig) else config_from_dict(cfg)
    validate_config(cfg)
    run_dir, resuming = open_run_dir(cfg)
    print(f"mspp-train: run directory {run_dir}", file=sys.stderr, flush=True)
    seed_everything(cfg, resolve_device(cfg.device))
    run = build_run(cfg)  # after seeding: the initial weights depend on cfg.seed only
    optimizers = make_optimizers(run)
    cross = cfg.cross_episodes if cfg.cross_episodes is not None else cfg.env.startswith("gym:")
    replay = make_sequence_replay(
        cfg.replay_capacity, slice_len=cfg.seq_len, batch_size=cfg.batch_size,
        pixel_obs=cfg.from_pixels, scratch_dir=run_dir / "replay", device=run.device,
        cross_episodes=cross,
    )
    if resuming:
        state = restore(run, ckpt.load_checkpoint(run_dir / CHECKPOINT_NAME), optimizers,
                         replay, run_dir)
    else:
        state = LoopState()
        ckpt.truncate_logs(run_dir / "metrics", {})  # a restart in place drops partial logs
    session = Session(cfg, run, run_dir, state, optimizers, replay, Loggers(cfg, run_dir),
                      evaluate)
    # Collection phases: sync, one episode each; multi/ray, one batch of limit frames from
    # each of the n_envs envs, with C * n_envs update steps before it (Algorithm 2's ratio).
    sync = cfg.collector == "sync"
    n_envs = cfg.num_workers * cfg.envs_per_worker
    seed_frames = -(-cfg.seed_episodes // n_envs) * n_envs * run.episode_limit
    # Stream ids (cross_episodes): sync's one env is one stream over sessions (its episodes
    # follow each other in the replay); multi/ray envs get a new range every session.
    stream = None
    if cross and not sync:
        stream, state.next_stream_id = state.next_stream_id, state.next_stream_id + n_envs
    elif cross:
        stream = 0
    collection = None
    writer = ReplayWriter(_replay_keys(run.obs_key), first_stream_id=None if sync else stream)

    def collect(random_actions: bool) -> Phase:
        if sync:
            return collect_episode(run, replay, state, random_actions=random_actions,
                                   stream_id=stream)
        if not random_actions:
            collection.push_weights(run.policy)  # the new weights to the workers first
        return collect_phase(run, collection, writer, replay, state,
                             random_actions=random_actions)

    def seeding() -> bool:
        if cross and not replay.can_sample():  # tasks that end early: until seq_len steps
            return True
        return state.episodes < cfg.seed_episodes if sync else state.env_steps < seed_frames

    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.total_env_steps, initial=min(state.env_steps, cfg.total_env_steps),
               unit="step", disable=not cfg.progress, dynamic_ncols=True, file=sys.stderr,
               desc=f"{cfg.algo} {cfg.env}")
    status = "finished"
    with Signals() as signals:

        def stop() -> bool:
            return signals.received is not None or (
                cfg.stop_after_episodes is not None and state.episodes >= cfg.stop_after_episodes
            )

        def tick() -> None:
            elapsed = time.time() - session.t_start
            fps = (state.env_steps - session.steps_at_start) / max(elapsed, 1e-9)
            bar.set_postfix(dict(session.postfix, fps=f"{fps:.1f}"), refresh=False)
            bar.update(min(state.env_steps, cfg.total_env_steps) - bar.n)

        try:
            if not sync and state.env_steps < cfg.total_env_steps:
                collection = _start_collection(run, state, seed_frames)
            # -- collect: S random seed episodes.
            while seeding() and not stop():
                t0 = time.perf_counter()
                phase = collect(random_actions=True)
                session.after_phase(phase, {"collect": time.perf_counter() - t0})
                tick()
            while state.env_steps < cfg.total_env_steps and not stop():
                # -- update: C steps of world model + imagination + actor-critic per episode
                # to collect (plus pretrain_updates before the first trained episode).
                target = cfg.collect_interval * n_envs
                if state.trained_episodes == 0:
                    target += cfg.pretrain_updates
                t0 = time.perf_counter()
                while state.phase_updates < target and not stop():
                    batch = sample_sequences(replay)
                    session.record_update(update_step(
                        run, optimizers, batch, step=state.updates + 1,
                        episodes=state.episodes))
                if stop():
                    break
                t1 = time.perf_counter()
                # -- plan + collect: the real-world policy with exploration noise.
                phase = collect(random_actions=False)
                t2 = time.perf_counter()
                session.after_phase(phase, {"update": t1 - t0, "collect": t2 - t1})
                tick()
            if state.env_steps >= cfg.total_env_steps and not stop():
                if state.last_eval_episode != state.episodes:
                    session.evaluate_and_log()  # the budget was reached in the seed episodes
                    session.save_checkpoint()
                elif not (run_dir / CHECKPOINT_NAME).exists():
                    session.save_checkpoint()
            else:
                status = "interrupted" if signals.received else "stopped"
                session.save_checkpoint()
        finally:
            if collection is not None:
                collection.shutdown()
            bar.close()
            session.loggers.close()
            run.close()

    summary = session.summary(status, run.device, collection)
    if status == "finished":
        atomic_json(summary, run_dir / "summary.json")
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
