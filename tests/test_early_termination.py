"""Tasks whose episodes end early (issue 14): Gymnasium's Hopper, Walker2d and Ant.

Random Hopper episodes at the debug preset's frame skip 8 last 1-7 agent steps, fewer than its
``seq_len`` of 10: a per-episode replay has nothing to sample. A ``cross_episodes=True`` replay
samples [B, L] windows of one env stream over episode ends, and the world-model loss restarts
its latent at every episode start inside a window. These tests build training as ``train()``
does from its pieces (collection, replay rows, replay, loss, Adam); the last one runs
``train()`` itself and waits for the pipeline to be wired.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch

from mspp_torchrl.checkpoint import load_checkpoint
from mspp_torchrl.collect import (
    STREAM_KEY,
    TRAJ_KEY,
    ReplayWriter,
    collect_sync_episode,
    episode_to_replay,
)
from mspp_torchrl.config import make_config
from mspp_torchrl.envs import base_env, episode_limit, make_env
from mspp_torchrl.replay import make_sequence_replay, replay_keys, sample_sequences
from mspp_torchrl.world_model import RSSMWorldModel, WorldModelLoss

#: The entries train() keeps in the replay (its observation key is "observation" here).
KEEP = replay_keys("observation")


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _check_windows(batch, batch_size: int, seq_len: int) -> None:
    """Invariants of a [B, L] batch of one env stream, read from the data alone."""
    assert batch.batch_size == (batch_size, seq_len)
    init = batch["is_init"].squeeze(-1)
    ids = batch[TRAJ_KEY]
    assert bool(init[:, 0].all())
    # Consecutive episodes of the stream: the episode id steps by one where is_init is set.
    assert torch.equal(ids.diff(dim=1), init[:, 1:].long())
    # The row before every episode start is its episode's last one, ended by the env.
    assert torch.equal(batch["next", "done"].squeeze(-1)[:, :-1], init[:, 1:])
    # Inside an episode o_{t+1} is the next row's o_t; across an episode end it is not (the
    # terminal observation, then the new episode's first one).
    same = (batch["next", "observation"][:, :-1] == batch["observation"][:, 1:]).all(-1)
    assert torch.equal(same, ~init[:, 1:])


def test_hopper_debug_preset_world_model_trains_over_episode_ends():
    cfg = make_config("debug", env="gym:Hopper-v5")
    env = make_env(cfg.env, frame_skip=cfg.frame_skip, seed=cfg.seed)
    try:
        limit = episode_limit(env)
        episodes = []
        while sum(ep.shape[0] for ep in episodes) < 6 * cfg.seq_len:
            episodes.append(collect_sync_episode(env, None, limit))  # random actions
    finally:
        env.close()
    lengths = [ep.shape[0] for ep in episodes]
    assert max(lengths) < cfg.seq_len, lengths  # the issue: no episode is long enough
    assert all(bool(ep["next", "terminated"][-1]) for ep in episodes)  # Hopper fell over

    # Today's per-episode replay: the error.
    per_episode = make_sequence_replay(
        cfg.replay_capacity, slice_len=cfg.seq_len, batch_size=cfg.batch_size
    )
    for i, ep in enumerate(episodes):
        per_episode.extend(episode_to_replay(ep, i, keys=KEEP))
    with pytest.raises(RuntimeError, match="no stored episode has 10 steps"):
        sample_sequences(per_episode)

    # Written as train() writes sync episodes, plus the stream id (one env: one stream).
    replay = make_sequence_replay(
        cfg.replay_capacity, slice_len=cfg.seq_len, batch_size=cfg.batch_size,
        cross_episodes=True,
    )
    for i, ep in enumerate(episodes):
        replay.extend(episode_to_replay(ep, i, keys=KEEP, stream_id=0))
    assert len(replay) == sum(lengths)

    torch.manual_seed(0)
    obs_dim = episodes[0]["observation"].shape[-1]
    action_dim = episodes[0]["action"].shape[-1]
    world_model = RSSMWorldModel(
        obs_shape=(obs_dim,), action_dim=action_dim, state_dim=cfg.state_dim,
        belief_dim=cfg.belief_dim, hidden_dim=cfg.hidden_dim, embedding_dim=cfg.embedding_dim,
    )
    loss_fn = WorldModelLoss(world_model, free_nats=cfg.free_nats)
    opt = torch.optim.Adam(world_model.parameters(), lr=cfg.model_lr, eps=cfg.adam_eps)
    held_out = sample_sequences(replay)
    _check_windows(held_out, cfg.batch_size, cfg.seq_len)
    assert bool(held_out["is_init"][:, 1:].any())  # windows that cross episode ends

    def fit() -> float:
        """Reconstruction + reward loss on the held-out batch, fixed noise (the KL term is
        clipped at free nats and stays flat)."""
        torch.manual_seed(123)
        with torch.no_grad():
            out = loss_fn(held_out.clone())
        return float(out["loss_model_reco"] + out["loss_model_reward"])

    before = fit()
    restarts = 0
    for _ in range(150):
        batch = sample_sequences(replay)
        _check_windows(batch, cfg.batch_size, cfg.seq_len)
        restarts += int(batch["is_init"][:, 1:].sum())
        out = loss_fn(batch)
        loss = out["loss_model_reco"] + out["loss_model_reward"] + out["loss_model_kl"]
        assert math.isfinite(float(loss))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(world_model.parameters(), cfg.grad_clip)
        opt.step()
        # The imagination start states: one posterior latent per row's next step.
        assert batch["next", "state"].shape == (cfg.batch_size, cfg.seq_len, cfg.state_dim)
        assert batch["next", "belief"].shape == (cfg.batch_size, cfg.seq_len, cfg.belief_dim)
    after = fit()
    # Seeded run: 3.5 episode starts inside each window on average; the held-out loss
    # (reconstruction of Hopper's 11-dim state + reward) 66.2 -> 11.1.
    assert restarts > 150 * cfg.batch_size
    assert after < 0.5 * before, (before, after)


@pytest.mark.parametrize("task", ["gym:Hopper-v5", "gym:Walker2d-v5", "gym:Ant-v5"])
def test_collector_batches_of_early_ending_tasks_sample_over_episode_ends(task):
    """A TorchRL Collector's batches (as each multi/ray worker produces them: auto-reset,
    episodes across batch ends) through the ReplayWriter with a stream id, then the loss."""
    from torchrl.collectors import Collector

    cfg = make_config("debug", env=task)
    env = make_env(task, frame_skip=cfg.frame_skip, seed=1)
    collector = Collector(env, None, frames_per_batch=40, total_frames=160)
    writer = ReplayWriter(KEEP, first_stream_id=7)
    replay = make_sequence_replay(
        1000, slice_len=cfg.seq_len, batch_size=cfg.batch_size, cross_episodes=True
    )
    next_id = 0
    try:
        for batch in collector:
            rows, next_id = writer.write(batch, next_id)
            if rows.numel():
                replay.extend(rows)
    finally:
        collector.shutdown()
        env.close()
    assert len(replay) + writer.pending_frames == 160
    assert bool((replay[:][STREAM_KEY] == 7).all())
    batch = sample_sequences(replay)
    _check_windows(batch, cfg.batch_size, cfg.seq_len)
    obs_dim = batch["observation"].shape[-1]
    world_model = RSSMWorldModel(
        obs_shape=(obs_dim,), action_dim=batch["action"].shape[-1], state_dim=cfg.state_dim,
        belief_dim=cfg.belief_dim, hidden_dim=cfg.hidden_dim, embedding_dim=cfg.embedding_dim,
    )
    out = WorldModelLoss(world_model)(batch)
    assert all(math.isfinite(float(out[k])) for k in out.keys())
    assert batch["next", "state"].shape == (cfg.batch_size, cfg.seq_len, cfg.state_dim)


@pytest.mark.slow
def test_train_debug_preset_on_hopper(tmp_path):
    """``mspp-train preset=debug env=gym:Hopper-v5``, shortened (it used to stop with
    "cannot sample sequences of slice_len=10: no stored episode has 10 steps yet")."""
    from mspp_torchrl.pipeline import train

    cfg = make_config("debug", env="gym:Hopper-v5", runs_root=str(tmp_path),
                      total_env_steps=120, video=False, progress=False)
    summary = train(cfg)
    assert summary["status"] == "finished"
    assert summary["env_steps"] >= 120
    assert summary["updates"] > 0
    assert summary["episodes"] > cfg.seed_episodes
    assert math.isfinite(summary["final_eval"]["return_mean"])
    # The schedule counts agent steps (mspp_torchrl.schedule), not episodes: C = 5 update
    # steps per 125 trained agent steps (one full-length episode), plus C before the first
    # trained episode; one evaluation, at the end (eval_every=2 means 250 trained steps).
    # Counted per episode, ~40 short episodes gave ~200 update steps and ~20 evaluations.
    run_dir = Path(summary["run_dir"])
    state = load_checkpoint(run_dir / "checkpoint.pt")["state"]
    lengths = _csv_values(run_dir, "train/episode_length")
    trained_before_last = state["env_steps"] - state["random_steps"] - int(lengths[-1])
    assert state["random_steps"] + sum(lengths[state["random_episodes"]:]) == state["env_steps"]
    assert summary["updates"] == 5 + (5 * trained_before_last) // 125
    assert len(_csv_values(run_dir, "eval/return_mean")) == 1
    # Seeding went on past S = 2 episodes until one window of seq_len steps existed.
    assert summary["config"]["cross_episodes"] is None
    # The run resumes: stop_after_episodes then resume= reach the same final evaluation.
    stopped = train(make_config("debug", env="gym:Hopper-v5", runs_root=str(tmp_path),
                                name="again", total_env_steps=120, video=False,
                                progress=False, stop_after_episodes=summary["episodes"] - 2))
    assert stopped["status"] == "stopped"
    from mspp_torchrl.config import parse_overrides

    resumed = train(parse_overrides([f"resume={stopped['run_dir']}"]))
    assert resumed["final_eval"] == summary["final_eval"]


def _csv_values(run_dir: Path, name: str) -> list[float]:
    """The values of one CSV scalar of a run, in step order."""
    with open(run_dir / "metrics" / "scalars" / f"{name}.csv") as f:
        return [float(row[1]) for row in csv.reader(f)]


def test_sync_episode_of_an_early_ending_task_simulates_no_step_past_its_end(monkeypatch):
    """``frames_per_batch=1`` (what ``collector=sync`` uses where episodes end early) gives
    the same episode as a batch of ``limit`` frames, without simulating the rest of the
    batch (which the default does, and throws away)."""
    episodes, simulated = [], []
    for frames_per_batch in (None, 1):
        env = make_env("gym:Hopper-v5", frame_skip=8, seed=3)
        base = base_env(env)
        steps = []
        step = base._step
        monkeypatch.setattr(base, "_step", lambda td, step=step, steps=steps: (
            steps.append(1), step(td))[1])
        torch.manual_seed(0)
        episodes.append(collect_sync_episode(env, None, episode_limit(env),
                                             frames_per_batch=frames_per_batch))
        simulated.append(len(steps))
        env.close()
    whole, short = episodes
    assert whole.shape[0] < 10 and simulated[0] == episode_limit(env) == 125
    assert simulated[1] == short.shape[0] == whole.shape[0]
    assert torch.equal(short["next", "observation"], whole["next", "observation"])
    assert torch.equal(short["action"], whole["action"])


@pytest.mark.parametrize("bad", [0, -3, 1.5, True])
def test_sync_episode_refuses_a_bad_frames_per_batch(bad):
    env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
    try:
        with pytest.raises(ValueError, match=f"frames_per_batch={bad!r}: must be an integer >= 1"):
            collect_sync_episode(env, None, 125, frames_per_batch=bad)
    finally:
        env.close()
