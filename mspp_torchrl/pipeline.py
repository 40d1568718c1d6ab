"""The MSPP training loop (paper Algorithm 2) and the ``mspp-train`` console script.

[`train`][mspp_torchrl.pipeline.train] tells Algorithm 2 top to bottom: *build* the run
([`build_run`][mspp_torchrl.runs.build_run]), *collect* S random seed episodes, then repeat
*update* (C update steps: world model, then imagination + actor-critic of every agent) and
*collect* (one episode with the real-world policy: encoder -> posterior -> planner -> prior),
with *log*, *evaluate* and *checkpoint* after every collection phase. Each step is one call to
the part that does it: [`update_step`][mspp_torchrl.pipeline.update_step] (one update on one
batch, every loss term the losses return), a
[`Collection`][mspp_torchrl.collection.Collection] (``collection.collect(random_actions)``, the
same call for ``sync``, ``multi`` and ``ray``; see
[`mspp_torchrl.collection`][mspp_torchrl.collection]) and a
[`Session`][mspp_torchrl.session.Session] (logs, evaluations with
[`evaluate_run`][mspp_torchrl.evaluate.evaluate_run], checkpoints); the loop counters are a
[`LoopState`][mspp_torchrl.session.LoopState]. This module imports those parts; none of them
imports it. The three algorithms share the loop:

* ``algo=mspp``: pruning agents ``repeats`` (I) trained in imagination, the fused CEM planner
  (Algorithm 1) acts;
* ``algo=dreamer``: one agent (i = ``dreamer_repeat``, 1 by default: Dreamer) acts with its
  actor alone, re-deciding every i agent steps;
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
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from mspp_torchrl import checkpoint as ckpt
from mspp_torchrl.collection import make_collection
from mspp_torchrl.config import (
    ConfigError,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    help_text,
    parse_overrides,
    task_settings_note,
    validate_config,
)
from mspp_torchrl.envs import episodes_end_early
from mspp_torchrl.replay import make_sequence_replay, sample_sequences
from mspp_torchrl.runs import CHECKPOINT_NAME, Run, build_run, resolve_device
from mspp_torchrl.schedule import updates_due
from mspp_torchrl.session import (
    Loggers,
    LoopState,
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
    "main",
    "make_optimizers",
    "train",
    "update_step",
]

#: Exit status of ``mspp-train`` for a non-finite loss or gradient.
EXIT_NON_FINITE = 3
#: Exit status of ``mspp-train`` for an invalid configuration.
EXIT_CONFIG = 2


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


def _loss_terms(losses: TensorDictBase) -> dict[str, torch.Tensor]:
    """The ``loss_*`` entries of a loss module's output, in its order."""
    return {k: v for k, v in losses.items() if k.startswith("loss_")}


def update_step(
    run: Run,
    optimizers: dict[str, torch.optim.Optimizer],
    batch: TensorDictBase,
    *,
    step: int = 1,
    episodes: int = 0,
) -> dict[str, float]:
    """One update step on a ``[B, L]`` batch: the world model, then G actor-critic updates.

    World model: the negative ELBO (Eq. 1), i.e. the sum of every ``loss_*`` entry the
    world-model loss returns (a new term is optimised, not only logged), Adam, gradient-norm
    clip. Agents (if any): G = ``training_repeats`` updates of every agent from the batch's
    posterior latents (written by the world-model loss, detached; ``imagination_starts`` of
    them at random when set), world model frozen, on the sum of every ``loss_*`` entry of the
    agents' loss; each agent's gradient is clipped on its own. Nothing is applied when a loss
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
    terms = _loss_terms(losses)
    _check_finite(terms, "loss", step, episodes)
    total = sum(terms.values())  # every term the loss returns is optimised (as DreamerV3)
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
        terms = _loss_terms(ac)
        _check_finite(terms, "loss", step, episodes)
        optimizers["actor"].zero_grad(set_to_none=True)
        optimizers["value"].zero_grad(set_to_none=True)
        # Every actor and value loss of every agent: each optimiser steps only its own
        # parameters, and the gradient of a sum does not depend on the order of its terms.
        sum(terms.values()).backward()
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
    # -- build: config, run directory, seeds, run (envs, models, planner, policy), optimisers,
    # replay, loggers; or all of it restored from the checkpoint of resume=RUN_DIR.
    cfg = cfg if isinstance(cfg, TrainConfig) else config_from_dict(cfg)
    validate_config(cfg)
    run_dir, resuming, lock = open_run_dir(cfg)  # locked until this function returns
    try:
        return _train(cfg, run_dir, resuming)
    finally:
        lock.release()


def _train(cfg: TrainConfig, run_dir: Path, resuming: bool) -> dict[str, Any]:
    """[`train`][mspp_torchrl.pipeline.train] in a locked run directory."""
    print(f"mspp-train: run directory {run_dir}", file=sys.stderr, flush=True)
    note = task_settings_note(cfg)
    if note:  # a per-task value of the preset (docs/guides/presets.md, "Per-task settings")
        print(f"mspp-train: {note}", file=sys.stderr, flush=True)
    seed_everything(cfg, resolve_device(cfg.device))
    run = build_run(cfg)  # after seeding: the initial weights depend on cfg.seed only
    optimizers = make_optimizers(run)
    # Windows across episode ends where the task's episodes can end early (the env's trait).
    cross = (cfg.cross_episodes if cfg.cross_episodes is not None
             else episodes_end_early(cfg.env))
    replay = make_sequence_replay(
        cfg.replay_capacity, slice_len=cfg.seq_len, batch_size=cfg.batch_size,
        pixel_obs=cfg.from_pixels, scratch_dir=run_dir / "replay", device=run.device,
        cross_episodes=cross,
    )
    saved = ckpt.load_checkpoint(run_dir / CHECKPOINT_NAME) if resuming else None
    if saved is not None:
        state = restore(run, saved, optimizers, replay, run_dir)
    else:
        state = LoopState()
        ckpt.truncate_logs(run_dir / "metrics", {})  # a restart in place drops partial logs
    # Collection phases: sync, one episode each; multi/ray, one batch of limit frames from
    # each of the num_envs envs, with C * num_envs update steps before it (Algorithm 2's
    # ratio). The collection keeps the replay's trajectory and stream ids (and, overlapped,
    # the acting process's random state and the weights of an episode in flight).
    collection = make_collection(run, replay, state, cross_episodes=cross)
    if saved is not None:
        collection.load_state(saved.get("collection"))
    session = Session(cfg, run, run_dir, state, optimizers, replay, Loggers(cfg, run_dir),
                      collection=collection)

    bar = tqdm(total=cfg.total_env_steps, initial=min(state.env_steps, cfg.total_env_steps),
               unit=" agent steps", disable=not cfg.progress, dynamic_ncols=True, file=sys.stderr,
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
            if state.env_steps < cfg.total_env_steps:
                collection.start()  # multi/ray: spawn the workers (not timed as collection)
            # -- collect: S random seed episodes.
            while collection.seeding() and not stop():
                t0 = time.perf_counter()
                phase = collection.collect(random_actions=True)
                session.after_phase(phase, {"collect": time.perf_counter() - t0})
                tick()
            while state.env_steps < cfg.total_env_steps and not stop():
                # -- update: C steps of world model + imagination + actor-critic per
                # episode_limit agent steps collected (per episode for full-length episodes,
                # Algorithm 2), plus pretrain_updates before the first trained episode.
                due = updates_due(cfg.collect_interval, state.trained_steps, run.episode_limit,
                                  num_envs=collection.num_envs,
                                  pretrain_updates=cfg.pretrain_updates)
                # overlap_collection: the phase's episode is acted meanwhile, in the acting
                # process, with the weights from before these updates.
                collection.begin_phase()
                t0 = time.perf_counter()
                while state.updates < due and not stop():
                    batch = sample_sequences(replay)
                    session.record_update(update_step(
                        run, optimizers, batch, step=state.updates + 1,
                        episodes=state.episodes))
                if stop():
                    break
                t1 = time.perf_counter()
                # -- plan + collect: the real-world policy with exploration noise (overlapped:
                # the wait for the acting process's episode).
                phase = collection.collect(random_actions=False)
                t2 = time.perf_counter()
                session.after_phase(phase, {"update": t1 - t0, "collect": t2 - t1,
                                            **phase.seconds})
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
            collection.shutdown()
            bar.close()
            session.loggers.close()
            run.close()

    summary = session.summary(status, run.device, collection.startup_s)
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
    from mspp_torchrl.console import plain_logs_unless_tty, quiet_storage_logs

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
    quiet_storage_logs()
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
    except ckpt.CheckpointError as err:  # resume=RUN_DIR: a damaged or foreign checkpoint.pt
        print(f"mspp-train: {err}", file=sys.stderr)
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
        print(f"mspp-train: done: {summary['env_steps']} agent steps "
              f"({summary['simulator_steps']} simulator steps), eval return "
              f"{final['return_mean']:.2f} +- {final['return_std']:.2f}; run directory {run_dir}")
    else:
        why = (f"received {summary['signal']}" if summary["status"] == "interrupted"
               else f"stop_after_episodes={cfg.stop_after_episodes}")
        print(f"mspp-train: {why}: checkpoint written after {summary['episodes']} episodes "
              f"({summary['env_steps']} agent steps); continue with: mspp-train resume={run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
