"""Scale-out collection: replay conversion, config, weight push, multi/ray training runs."""

from __future__ import annotations

import copy
import importlib.util
import json

import pytest
import torch
from tensordict import TensorDict

from mspp_torchrl.collect import (
    STREAM_KEY,
    TRAJ_KEY,
    ParallelCollector,
    ReplayWriter,
    batch_to_replay,
    completed_episodes,
    env_seeds,
    episode_to_replay,
    make_env_factories,
    worker_seed,
)
from mspp_torchrl.config import (
    RESUMABLE_OVERRIDES,
    ConfigError,
    make_config,
    parse_overrides,
    validate_config,
)
from mspp_torchrl.replay import make_sequence_replay, sample_sequences

HAS_RAY = importlib.util.find_spec("ray") is not None


# ---------------------------------------------------------------------------------------------
# Batches -> replay rows (pure tensors)
def fake_batch(batch_index: int, ends: dict[tuple[int, int], list[int]], workers=2, envs=2,
               steps=12, first_episode=None, carried=None):
    """A ``[workers, envs, steps]`` collector batch with provenance entries.

    ``ends[(w, e)]`` lists the steps at which that env's episodes end (the next step is a
    reset, ``is_init``); ``first_episode[(w, e)]`` is the stream's first episode counter and
    ``carried[(w, e)]`` the steps that episode already had in the previous batch (it
    continues: no ``is_init`` at step 0).
    """
    shape = (workers, envs, steps)
    done = torch.zeros(*shape, 1, dtype=torch.bool)
    init = torch.zeros(*shape, 1, dtype=torch.bool)
    episode = torch.zeros(shape, dtype=torch.int64)
    step_count = torch.zeros(*shape, 1, dtype=torch.int64)
    for w in range(workers):
        for e in range(envs):
            ep = (first_episode or {}).get((w, e), 0)
            count = (carried or {}).get((w, e), 0)
            init[w, e, 0] = (w, e) not in (carried or {})
            for t in range(steps):
                episode[w, e, t] = ep
                count += 1
                step_count[w, e, t] = count
                if t in ends.get((w, e), []):
                    done[w, e, t] = True
                    if t + 1 < steps:
                        init[w, e, t + 1] = True
                    ep += 1
                    count = 0
    return TensorDict({
        "is_init": init,
        ("next", "done"): done,
        ("next", "episode_reward"): step_count.float() * 0.5,
        ("next", "step_count"): step_count,
        "worker": torch.arange(workers).view(workers, 1, 1).expand(shape).clone(),
        "env": torch.arange(envs).view(1, envs, 1).expand(shape).clone(),
        "episode": episode,
        "batch": torch.full(shape, batch_index),
        "t": torch.arange(steps).expand(shape).clone(),
    }, list(shape))


KEYS = ["worker", "env", "episode", "batch", "t", "is_init", ("next", "done")]


def test_batch_to_replay_gives_unique_ids_and_homogeneous_slices():
    # Batch 0: episodes end at different steps in different envs; (0, 1) and (1, 1) end with
    # a partial episode that continues in batch 1.
    b0 = fake_batch(0, {(0, 0): [5, 11], (0, 1): [3], (1, 0): [11], (1, 1): [7]})
    b1 = fake_batch(1, {(0, 0): [11], (0, 1): [4, 11], (1, 0): [11], (1, 1): [2, 11]},
                    first_episode={(0, 0): 2, (0, 1): 1, (1, 0): 1, (1, 1): 1},
                    carried={(0, 1): 8, (1, 1): 4})
    rows0, next_id = batch_to_replay(b0, first_id=0, keys=KEYS)
    rows1, end_id = batch_to_replay(b1, first_id=next_id, keys=KEYS)
    # Pieces per stream (worker 0 env 0, 0/1, 1/0, 1/1): batch 0 has 2 + 2 + 1 + 2, batch 1
    # (whose streams start with the continued episodes) 1 + 2 + 1 + 2.
    assert next_id == 7 and end_id == 7 + 6
    rows = torch.cat([rows0, rows1])
    ids = rows[TRAJ_KEY]
    # Rows are stream after stream in time order, ids are non-decreasing and every id is
    # one (worker, env, episode, batch) and nothing else.
    assert bool((ids.diff() >= 0).all())
    prov = torch.stack([rows["worker"], rows["env"], rows["episode"], rows["batch"]], -1)
    for i in ids.unique():
        sel = prov[ids == i]
        assert bool((sel == sel[0]).all()), f"id {int(i)} mixes {sel.unique(dim=0).tolist()}"
        assert bool((rows["t"][ids == i].diff() == 1).all())
    assert len(prov.unique(dim=0)) == len(ids.unique())
    # Finished episodes: whole return and length, also for one that began in batch 0.
    assert completed_episodes(b0) == [(3.0, 6), (3.0, 6), (2.0, 4), (6.0, 12), (4.0, 8)]
    assert completed_episodes(b1)[:3] == [(6.0, 12), (6.5, 13), (3.5, 7)]  # 13: 8 + 5

    # The replay's SliceSampler never crosses workers, envs, episodes or batches.
    rb = make_sequence_replay(10_000, slice_len=3, batch_size=64)
    rb.extend(rows0)
    rb.extend(rows1)
    for _ in range(20):
        batch = sample_sequences(rb)
        for key in ("worker", "env", "episode", "batch"):
            assert bool((batch[key] == batch[key][:, :1]).all()), key
        assert bool((batch["t"].diff(dim=1) == 1).all())


def test_replay_writer_writes_episodes_that_cross_batches_whole():
    # Same batches as above, through the stateful writer: the episodes of (0, 1) and (1, 1)
    # that run from batch 0 into batch 1 are one trajectory each, not two pieces.
    b0 = fake_batch(0, {(0, 0): [5, 11], (0, 1): [3], (1, 0): [11], (1, 1): [7]})
    b1 = fake_batch(1, {(0, 0): [11], (0, 1): [4, 11], (1, 0): [11], (1, 1): [2, 11]},
                    first_episode={(0, 0): 2, (0, 1): 1, (1, 0): 1, (1, 1): 1},
                    carried={(0, 1): 8, (1, 1): 4})
    keys = [*KEYS, ("next", "step_count")]
    writer = ReplayWriter(keys)
    rows0, next_id = writer.write(b0, first_id=0)
    assert next_id == 5 and writer.pending_frames == 8 + 4  # the two unfinished episodes
    assert len(rows0) == 48 - 12
    rows1, end_id = writer.write(b1, first_id=next_id)
    assert end_id == 5 + 6 and writer.pending_frames == 0
    rows = torch.cat([rows0, rows1])
    assert len(rows) == 2 * 48  # every collected frame, once
    ids = rows[TRAJ_KEY]
    # One id per (worker, env, episode), contiguous, its steps 1, 2, ..., length in order.
    unique, counts = ids.unique_consecutive(return_counts=True)
    assert len(unique) == len(ids.unique()) == 11
    prov = torch.stack([rows["worker"], rows["env"], rows["episode"]], -1)
    assert len(prov.unique(dim=0)) == 11
    count = rows["next", "step_count"].squeeze(-1)
    for i in unique:
        sel = prov[ids == i]
        assert bool((sel == sel[0]).all()), f"id {int(i)} mixes {sel.unique(dim=0).tolist()}"
        assert count[ids == i].tolist() == list(range(1, int((ids == i).sum()) + 1))
    assert sorted(counts.tolist()) == sorted([6, 6, 4, 12, 8, 12, 13, 7, 12, 7, 9])
    # The replay's SliceSampler samples windows across the old batch cut, never across
    # workers, envs or episodes.
    rb = make_sequence_replay(10_000, slice_len=3, batch_size=64)
    rb.extend(rows0)
    rb.extend(rows1)
    crossed = False
    for _ in range(20):
        batch = sample_sequences(rb)
        for key in ("worker", "env", "episode"):
            assert bool((batch[key] == batch[key][:, :1]).all()), key
        assert bool((batch["next", "step_count"].squeeze(-1).diff(dim=1) == 1).all())
        crossed |= bool((batch["batch"] != batch["batch"][:, :1]).any())
    assert crossed, "no sampled slice spans the end of batch 0"


def episode_stream(lengths, unfinished, steps, env):
    """One env's continuous stream, episodes of ``lengths`` then ``unfinished`` more steps of
    an episode that does not end; cut into batches of ``steps`` by the caller."""
    episode, count, init, done = [], [], [], []
    for i, n in enumerate(lengths):
        episode += [i] * n
        count += list(range(1, n + 1))
        init += [True] + [False] * (n - 1)
        done += [False] * (n - 1) + [True]
    episode += [len(lengths)] * unfinished
    count += list(range(1, unfinished + 1))
    init += [True] + [False] * (unfinished - 1) if unfinished else []
    done += [False] * unfinished
    assert len(episode) == steps
    return TensorDict({
        "is_init": torch.tensor(init).unsqueeze(-1),
        ("next", "done"): torch.tensor(done).unsqueeze(-1),
        ("next", "step_count"): torch.tensor(count).unsqueeze(-1),
        "episode": torch.tensor(episode),
        "env": torch.full((steps,), env),
        "t": torch.arange(steps),
    }, [steps])


def test_replay_writer_holds_back_unfinished_episodes_until_they_end():
    # 2 envs, 3 batches of T = 10; episode lengths do not divide T. Env 0's last episode
    # ends at the last step; env 1's last episode (5 steps so far) never ends.
    T, lengths = 10, {0: [7, 4, 13, 6], 1: [13, 5, 7]}
    unfinished = {0: 0, 1: 5}
    streams = torch.stack([episode_stream(lengths[e], unfinished[e], 3 * T, e) for e in (0, 1)])
    ends = {(e, i): sum(lengths[e][:i + 1]) - 1 for e in (0, 1) for i in range(len(lengths[e]))}
    writer = ReplayWriter(["episode", "env", "t", ("next", "step_count")])
    written, next_id, all_ids = [], 0, []
    for b in range(3):
        batch = streams[:, b * T:(b + 1) * T]  # [2 envs, T], as ParallelCollector.next()
        rows, next_id = writer.write(batch, next_id)
        # Exactly the episodes that ended in this batch, each whole, one id, in time order.
        got = {(int(e), int(i)) for e, i in zip(rows["env"], rows["episode"], strict=True)}
        assert got == {k for k, end in ends.items() if b * T <= end < (b + 1) * T}, b
        for e, i in got:
            sel = (rows["env"] == e) & (rows["episode"] == i)
            assert len(rows[TRAJ_KEY][sel].unique()) == 1
            idx = sel.nonzero().squeeze(-1)
            assert bool((idx.diff() == 1).all()), "contiguous in the rows"
            assert rows["t"][sel].tolist() == list(range(ends[e, i] - lengths[e][i] + 1,
                                                         ends[e, i] + 1))
            assert rows["next", "step_count"][sel].squeeze(-1).tolist() == list(
                range(1, lengths[e][i] + 1))
        assert not bool(((rows["env"] == 1) & (rows["episode"] == 3)).any())
        # Every collected frame is written or held back.
        total_written = sum(len(r) for r in written) + len(rows)
        assert total_written + writer.pending_frames == 2 * (b + 1) * T
        written.append(rows)
        all_ids += rows[TRAJ_KEY].unique().tolist()
    assert writer.pending_frames == unfinished[1] == 5
    assert len(all_ids) == len(set(all_ids)) == 7 == next_id
    rows = torch.cat(written)
    # Control: the stateless conversion cuts env 0's 13-step episode (t = 11..23) in two.
    old = torch.cat([batch_to_replay(streams[:, b * T:(b + 1) * T], 100 * b, ["episode"])[0]
                     for b in range(3)])
    assert len(old[TRAJ_KEY][(old["episode"] == 2)].unique()) > 2
    assert len(rows[TRAJ_KEY][(rows["env"] == 0) & (rows["episode"] == 2)].unique()) == 1


def test_replay_writer_batch_starting_with_an_episode():
    # One env, T = 10: the first episode ends at the batch's last step, so batch 1 starts
    # with a reset and nothing is glued; a 25-step episode then writes nothing until it ends.
    stream = episode_stream([10, 10, 25], 5, 50, 0)
    writer = ReplayWriter(["t", "episode"])
    rows0, next_id = writer.write(stream[:10], 0)  # a [T] batch (one env)
    assert rows0["t"].tolist() == list(range(10)) and writer.pending_frames == 0
    rows1, next_id = writer.write(stream[10:20], next_id)
    assert rows1["t"].tolist() == list(range(10, 20))
    assert rows0[TRAJ_KEY].unique().tolist() == [0] and rows1[TRAJ_KEY].unique().tolist() == [1]
    for b in (2, 3):
        empty, next_id = writer.write(stream[b * 10:(b + 1) * 10], next_id)
        assert empty.shape == (0,) and empty[TRAJ_KEY].dtype == torch.int64 and next_id == 2
    assert writer.pending_frames == 20
    rows4, next_id = writer.write(stream[40:50], next_id)
    assert rows4["t"].tolist() == list(range(20, 45)) and rows4[TRAJ_KEY].unique().tolist() == [2]
    assert writer.pending_frames == 5 and next_id == 3
    # A held-back tail whose env restarts (is_init, no done) is written as its own piece.
    restart = episode_stream([4], 6, 10, 0)
    rows5, next_id = writer.write(restart, next_id)
    assert rows5[TRAJ_KEY].tolist() == [3] * 5 + [4] * 4 and writer.pending_frames == 6
    with pytest.raises(ValueError, match="env streams"):
        writer.write(torch.stack([restart, restart]), next_id)
    writer.reset()
    assert writer.pending_frames == 0


def test_stream_ids_name_each_env_in_every_batch():
    # Same two batches as above. Stream k = worker-major env index + first_stream_id, in both
    # batches and for both writers; no first_stream_id: no stream ids (today's rows).
    b0 = fake_batch(0, {(0, 0): [5, 11], (0, 1): [3], (1, 0): [11], (1, 1): [7]})
    b1 = fake_batch(1, {(0, 0): [11], (0, 1): [4, 11], (1, 0): [11], (1, 1): [2, 11]},
                    first_episode={(0, 0): 2, (0, 1): 1, (1, 0): 1, (1, 1): 1},
                    carried={(0, 1): 8, (1, 1): 4})
    writer = ReplayWriter(KEYS, first_stream_id=10)
    stateless = []
    for b in (b0, b1):
        rows, _ = writer.write(b, first_id=0)
        expected = 10 + rows["worker"] * 2 + rows["env"]
        assert torch.equal(rows[STREAM_KEY], expected) and rows[STREAM_KEY].dtype == torch.int64
        flat, _ = batch_to_replay(b, 0, KEYS, first_stream_id=3)
        assert torch.equal(flat[STREAM_KEY], 3 + flat["worker"] * 2 + flat["env"])
        stateless.append(flat)
    assert STREAM_KEY not in ReplayWriter(KEYS).write(b0, 0)[0].keys(True)
    assert STREAM_KEY not in batch_to_replay(b0, 0, KEYS)[0].keys(True)
    # Nothing complete in a batch: the empty rows carry the (empty) stream ids too.
    quiet = ReplayWriter(KEYS, first_stream_id=0)
    empty, _ = quiet.write(fake_batch(0, {}, workers=1, envs=1, steps=4), 0)
    assert empty.shape == (0,) and empty[STREAM_KEY].dtype == torch.int64
    with pytest.raises(ValueError, match="first_stream_id"):
        ReplayWriter(KEYS, first_stream_id=-1)
    with pytest.raises(ValueError, match="first_stream_id"):
        batch_to_replay(b0, 0, KEYS, first_stream_id=1.5)


def test_cross_episode_replay_of_writer_rows_spans_episodes_never_envs():
    # 4 envs (2 workers x 2), short episodes (2-4 steps), 3 batches of 12 steps, through the
    # writer; windows of 6 steps run over episode ends, inside one env and in time order.
    rng = torch.Generator().manual_seed(0)
    batches, first_episode, carried = [], {}, {}
    for b in range(3):
        ends, nxt_first, nxt_carried = {}, {}, {}
        for w in range(2):
            for e in range(2):
                t = -carried.get((w, e), 0) - 1
                ends[w, e] = []
                while True:
                    t += int(torch.randint(2, 5, (1,), generator=rng))
                    if t >= 12:
                        break
                    if t >= 0:
                        ends[w, e].append(t)
                last = ends[w, e][-1] if ends[w, e] else -1 - carried.get((w, e), 0)
                nxt_first[w, e] = first_episode.get((w, e), 0) + len(ends[w, e])
                if last < 11:
                    nxt_carried[w, e] = 11 - last
        batches.append(fake_batch(b, ends, first_episode=dict(first_episode),
                                  carried=dict(carried)))
        first_episode, carried = nxt_first, nxt_carried
    writer = ReplayWriter(KEYS, first_stream_id=0)
    rb = make_sequence_replay(10_000, slice_len=6, batch_size=64, cross_episodes=True)
    next_id = 0
    for batch in batches:
        rows, next_id = writer.write(batch, next_id)
        rb.extend(rows)
    spanned = 0
    for _ in range(20):
        sample = sample_sequences(rb)
        for key in ("worker", "env"):
            assert bool((sample[key] == sample[key][:, :1]).all()), key
        clock = sample["batch"] * 12 + sample["t"]  # the env's own time
        assert bool((clock.diff(dim=1) == 1).all())
        new_episode = sample["episode"].diff(dim=1) != 0
        init = sample["is_init"].squeeze(-1)
        assert torch.equal(init[:, 1:], new_episode) and bool(init[:, 0].all())
        assert torch.equal(sample["next", "done"].squeeze(-1)[:, :-1], new_episode)
        spanned += int(new_episode.any(-1).sum())
    assert spanned > 0


def test_episode_to_replay_sets_ids_and_keeps_keys():
    ep = TensorDict({"t": torch.arange(4), "is_init": torch.tensor([1, 0, 0, 0]).bool(),
                     ("next", "done"): torch.tensor([0, 0, 0, 1]).bool(),
                     ("collector", "traj_ids"): torch.zeros(4, dtype=torch.int64)}, [4])
    rows = episode_to_replay(ep, 12, keys=["t", "is_init", ("next", "done")], stream_id=3)
    assert rows[TRAJ_KEY].tolist() == [12] * 4 and rows[STREAM_KEY].tolist() == [3] * 4
    assert set(rows.keys(True, True)) == {"t", "is_init", ("next", "done"), TRAJ_KEY,
                                          STREAM_KEY}
    assert ep[TRAJ_KEY].tolist() == [0] * 4 and STREAM_KEY not in ep.keys(True)  # untouched
    assert STREAM_KEY not in episode_to_replay(ep, 0).keys(True)
    assert episode_to_replay(ep, 0)["t"].tolist() == [0, 1, 2, 3]  # keys=None: all kept
    for kwargs, name in [(dict(traj_id=-1), "traj_id"), (dict(traj_id=True), "traj_id"),
                         (dict(traj_id=0, stream_id=2.0), "stream_id")]:
        with pytest.raises(ValueError, match=name):
            episode_to_replay(ep, **kwargs)
    with pytest.raises(ValueError, match="episode"):
        episode_to_replay(ep[:0], 0)
    with pytest.raises(ValueError, match="episode"):
        episode_to_replay(ep.unsqueeze(0), 0)


def test_env_seeds_are_distinct_across_runs_envs_and_phases():
    seeds = [s for run in range(10) for phase in range(4) for s in env_seeds(run, 4, phase)]
    assert len(seeds) == len(set(seeds)) == 160
    assert all(isinstance(s, int) and 0 <= s < 2**32 for s in seeds)
    assert env_seeds(3, 4, 2) == env_seeds(3, 4, 2)
    assert env_seeds(0, 2)[1] != env_seeds(1, 2)[0]  # was seed + k: both 1
    # Not the entropy of the workers' RNG seeds either (SeedSequence pads to 4 words with
    # zeros: [seed, 1, k, 0] would be worker_seed(seed, 1, k)).
    workers = {worker_seed(run, w, phase) for run in range(10) for w in range(4)
               for phase in range(4)}
    assert not workers & set(seeds)
    factories = make_env_factories("dmc:cartpole-balance", num_workers=2, envs_per_worker=2,
                                   seed=5, primer=None, phase=1)
    assert [f.seeds for f in factories] == [tuple(env_seeds(5, 4, 1)[:2]),
                                           tuple(env_seeds(5, 4, 1)[2:])]


def test_without_unique_ids_slices_would_cross_workers():
    # Control: the collectors' own ids restart per worker (Ray: every worker starts at 0),
    # so storing them as they are lets slices run from one worker's stream into the next.
    b0 = fake_batch(0, {}, workers=2, envs=1, steps=12)
    rows = b0.reshape(-1).select(*KEYS)
    rows.set(TRAJ_KEY, torch.zeros(24, dtype=torch.int64))
    rb = make_sequence_replay(1000, slice_len=6, batch_size=200)
    rb.extend(rows)
    batch = sample_sequences(rb)
    assert not bool((batch["worker"] == batch["worker"][:, :1]).all())


# ---------------------------------------------------------------------------------------------
# Config
@pytest.mark.parametrize(
    ("overrides", "field", "text"),
    [
        ({"collector": "mpi"}, "collector", "unknown collector"),
        ({"num_workers": 2}, "num_workers", "collector=multi"),
        ({"envs_per_worker": 3}, "envs_per_worker", "collector=multi"),
        ({"collector": "multi", "num_workers": 0}, "num_workers", ">= 1"),
        ({"collector": "multi", "envs_per_worker": 0}, "envs_per_worker", ">= 1"),
        ({"collector": "multi", "num_workers": 2, "ray_address": "head:6379"}, "ray_address",
         "only used with collector='ray'"),
        ({"collector": "ray", "ray_address": " "}, "ray_address", "expected"),
    ],
)
def test_collector_config_errors_name_the_field(overrides, field, text):
    if overrides.get("collector") == "ray" and not HAS_RAY:
        pytest.skip("ray is not installed")
    with pytest.raises(ConfigError) as info:
        validate_config(make_config("debug", **overrides), check_env=False)
    message = str(info.value)
    assert message.startswith(f"{field}=") and text in message, message


def test_ray_collector_without_ray_says_how_to_install(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(ConfigError, match=r"^collector='ray': .*pip install mspp_torchrl\[ray\]"):
        validate_config(make_config("debug", collector="ray", num_workers=2), check_env=False)


def test_collector_fields_parse_and_may_change_on_resume():
    cfg = parse_overrides(["preset=debug", "collector=ray", "num_workers=4",
                           "envs_per_worker=2", "ray_address=10.0.0.1:6379"])
    assert (cfg.collector, cfg.num_workers, cfg.envs_per_worker, cfg.ray_address) == (
        "ray", 4, 2, "10.0.0.1:6379")
    defaults = make_config("paper")
    assert (defaults.collector, defaults.num_workers, defaults.envs_per_worker) == ("sync", 1, 1)
    assert {"collector", "num_workers", "envs_per_worker", "ray_address"} <= set(
        RESUMABLE_OVERRIDES)
    validate_config(make_config("debug", collector="multi", num_workers=3, envs_per_worker=2),
                    check_env=False)


# ---------------------------------------------------------------------------------------------
# Weight push
def small_policy(exploration_noise=0.0):
    from mspp_torchrl.objectives import PruningActorsLoss
    from mspp_torchrl.planners import MSPPPlanner
    from mspp_torchrl.policy import make_real_world_policy
    from mspp_torchrl.world_model import RSSMWorldModel

    wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=8, belief_dim=32,
                        hidden_dim=32, embedding_dim=32)
    agents = PruningActorsLoss(wm, repeats=(1, 2), horizon=5, actor_hidden=32,
                               value_hidden=32)
    planner = MSPPPlanner(world_model=wm, agents=agents, proposal="broadcast", planning_horizon=4,
                          optim_steps=2, num_candidates=32, top_k=4,
                          exploration_noise=exploration_noise)
    return wm, agents, make_real_world_policy(wm, planner)


def belief_error(batch, world_model) -> float:
    """How far the workers' belief updates are from ``world_model``'s (0: same weights)."""
    with torch.no_grad():
        _, _, _, belief = world_model.prior_step(batch["state"], batch["belief"],
                                                 batch["action"],
                                                 torch.zeros_like(batch["state"]))
    return float((belief - batch["next", "belief"]).abs().max())


ENGINES = ["multi", pytest.param("ray", marks=pytest.mark.skipif(not HAS_RAY,
                                                                 reason="ray not installed"))]


@pytest.mark.slow
@pytest.mark.parametrize("engine", ENGINES)
def test_workers_act_with_pushed_weights_only(engine):
    torch.manual_seed(0)
    wm, agents, policy = small_policy()
    # 2 workers x 2 envs (a SerialEnv in each worker, one batched planner call).
    factories = make_env_factories("dmc:cartpole-balance", num_workers=2, envs_per_worker=2,
                                   seed=0, primer=policy.make_tensordict_primer(), frame_skip=8)
    with ParallelCollector(engine, factories, policy, frames_per_env=20) as pc:
        first = pc.next()
        assert first.batch_size == (4, 20)
        assert belief_error(first, wm) < 1e-5
        # Every env carries its own RSSM belief from step to step (zero at its start).
        assert torch.equal(first["belief"][:, 1:], first["next", "belief"][:, :-1])
        assert bool((first["belief"][:, 0] == 0).all())
        assert len({tuple(b.tolist()) for b in first["belief"][:, 5]}) == 4
        assert len({float(o) for o in first["observation"][:, 0, 0]}) == 4  # own env seeds
        actions_before = first["action"]
        assert float(actions_before.min()) < 0.9  # untrained agents: spread-out actions
        old_wm = copy.deepcopy(wm)
        # New weights: a perturbed world model, and agents whose every candidate is
        # tanh(5) = 0.9999 (loc = 5, scale = min_std), so the planned action is ~1.
        with torch.no_grad():
            for p in wm.parameters():
                p.add_(0.2 * torch.randn_like(p))
            last_w, last_b = agents.actors.net.weights[-1], agents.actors.net.biases[-1]
            last_w.zero_()
            last_b[..., :1] = 1000.0
            last_b[..., 1:] = -1000.0
        stale = pc.next()  # not pushed yet: the workers still act with the old weights
        assert belief_error(stale, old_wm) < 1e-5 < 1e-2 < belief_error(stale, wm)
        assert float(stale["action"].min()) < 0.9
        pc.push_weights(policy)
        fresh = pc.next()
        assert belief_error(fresh, wm) < 1e-5 < 1e-2 < belief_error(fresh, old_wm)
        assert float(fresh["action"].min()) > 0.999, fresh["action"].flatten()[:8]


# ---------------------------------------------------------------------------------------------
# The training loop's collection object
def test_planner_metrics_summarise_what_the_planner_declares():
    from mspp_torchrl.collection import planner_metrics
    from mspp_torchrl.runs import build_run

    run = build_run(make_config("debug", algo="mspp"), envs=False)
    declared = run.planner.metric_keys
    assert ("planner", "top_k_share") in declared and ("planner", "return") in declared
    n = len(run.agents.repeats)
    share = torch.arange(1.0, n + 1).expand(4, 3, n) / n
    batch = TensorDict({("planner", "top_k_share"): share,
                        ("planner", "return"): torch.full((4, 3), 2.5),
                        ("planner", "elite_return"): torch.zeros(4, 3)}, [4, 3])
    metrics = planner_metrics(batch, declared, run.agents.repeats)
    assert metrics == {"plan/predicted_return": 2.5, **{
        f"plan/topk_share_{r}": (k + 1) / n for k, r in enumerate(run.agents.repeats)}}
    # Keys come from the declaration, not from fixed names: another metrics key works, and a
    # key the planner does not declare is not summarised.
    moved = TensorDict({("diag", "return"): torch.ones(3)}, [3])
    assert planner_metrics(moved, [("diag", "return")]) == {"plan/predicted_return": 1.0}
    assert planner_metrics(batch, [("planner", "return")]) == {"plan/predicted_return": 2.5}
    assert planner_metrics(batch, []) == {}
    with pytest.raises(ValueError, match="repeats"):
        planner_metrics(batch, declared, repeats=(1,) * (n + 1))
    dreamer = build_run(make_config("debug", algo="dreamer"), envs=False)
    assert planner_metrics(batch, dreamer.planner.metric_keys, (1,)) == {}


def test_collections_keep_the_stream_ids_and_the_seed_budget():
    from mspp_torchrl.collection import ParallelCollection, SyncCollection, make_collection
    from mspp_torchrl.runs import build_run
    from mspp_torchrl.session import LoopState

    run = build_run(make_config("debug", collector="multi", num_workers=2, envs_per_worker=2,
                                seed_episodes=5), envs=False)
    state = LoopState(next_stream_id=4)
    collection = make_collection(run, None, state, cross_episodes=True)
    assert isinstance(collection, ParallelCollection) and collection.num_envs == 4
    # A fresh range of 4 stream ids per session: 4..7 now, 8.. for the next session.
    assert collection.writer.first_stream_id == 4 and state.next_stream_id == 8
    assert make_collection(run, None, state, cross_episodes=False).writer.first_stream_id is None
    assert state.next_stream_id == 8
    # 5 seed episodes from 4 envs: 2 phases of 4 x episode_limit frames.
    assert collection.seed_frames == 8 * run.episode_limit
    state.env_steps = 8 * run.episode_limit - 1
    assert collection._seeding()
    state.env_steps += 1
    assert not collection._seeding()
    with pytest.raises(RuntimeError, match="start"):
        collection.collect(random_actions=True)
    collection.shutdown()  # nothing started: nothing to stop

    sync_run = build_run(make_config("debug", seed_episodes=3), envs=False)
    state = LoopState(next_stream_id=4, episodes=2)
    sync = make_collection(sync_run, None, state, cross_episodes=True)
    assert isinstance(sync, SyncCollection) and sync.num_envs == 1
    assert sync.stream_id == 0 and state.next_stream_id == 4  # one env: one stream, always 0
    assert sync._seeding() and sync.startup_s is None
    state.episodes = 3
    assert not sync._seeding()
    with pytest.raises(ValueError, match="collector"):
        make_collection(build_run(make_config("debug", collector="dask"), envs=False), None,
                        state, cross_episodes=False)


# ---------------------------------------------------------------------------------------------
# train(...) with multi and ray
def run(tmp_path, name, **overrides):
    from mspp_torchrl.checkpoint import load_checkpoint
    from mspp_torchrl.pipeline import train

    threads, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    try:
        summary = train(make_config("debug", name=str(tmp_path / name), progress=False,
                                    video=False, **overrides))
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(det)
    run_dir = tmp_path / name
    scalars = run_dir / "metrics" / "scalars" / "train"
    returns = [(int(step), float(value)) for step, value in
               (line.split(",") for line in (scalars / "episode_return.csv").read_text().split())]
    lengths = [int(float(line.split(",")[1]))
               for line in (scalars / "episode_length.csv").read_text().split()]
    summary["episode_lengths"] = lengths
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    from mspp_torchrl.replay import make_sequence_replay as make_rb

    rb = make_rb(10_000, slice_len=10, batch_size=8)
    rb.load_state_dict(ckpt["replay"]["state_dict"])
    return summary, returns, rb[:len(rb)], ckpt


def check_multi_worker_run(summary, returns, rows, ckpt, n_envs=2):
    # Debug preset: S = 2 seed episodes (one random phase of 2), then C = 5 update steps per
    # episode to collect: 2 phases x 10 updates; 6 episodes of 125 steps from 2 workers.
    assert summary["status"] == "finished"
    assert summary["env_steps"] == 750 == len(rows) == sum(summary["episode_lengths"])
    assert summary["episodes"] == 6 and summary["updates"] == 20
    assert [step for step, _ in returns] == [125, 250, 375, 500, 625, 750]
    state = ckpt["state"]
    assert state["phases"] == 3 and state["random_episodes"] == 2
    ids = rows[TRAJ_KEY]
    unique, counts = ids.unique_consecutive(return_counts=True)
    assert len(unique) == len(ids.unique()) == 6, "ids unique and each one contiguous"
    assert counts.tolist() == [125] * 6
    starts = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)[:-1]])
    assert bool(rows["is_init"][starts].all()) and int(rows["is_init"].sum()) == 6
    assert bool(rows["next", "done"][starts + 124].all()) and int(rows["next", "done"].sum()) == 6
    # The two episodes of each phase come from different workers (their own env seeds).
    first_obs = rows["observation"][starts]
    for phase in range(3):
        assert not torch.equal(first_obs[2 * phase], first_obs[2 * phase + 1])
    assert summary["collection"]["collector"] in ("multi", "ray")


@pytest.fixture(scope="module")
def multi_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("multi")
    return [run(tmp, f"multi{i}", collector="multi", num_workers=2) for i in range(2)]


@pytest.mark.slow
def test_multi_two_workers_trains_and_fills_one_replay(multi_runs):
    summary, returns, rows, ckpt = multi_runs[0]
    check_multi_worker_run(summary, returns, rows, ckpt)
    assert json.loads(json.dumps(summary["collection"]))["num_workers"] == 2


@pytest.mark.slow
def test_multi_is_reproducible_for_a_fixed_seed(multi_runs):
    (s0, r0, rows0, c0), (s1, r1, rows1, c1) = multi_runs
    assert r0 == r1
    assert (rows0 == rows1).all(), "two runs with the same seed collected different data"
    assert s0["final_eval"] == s1["final_eval"]
    assert all(torch.equal(c0["world_model"][k], c1["world_model"][k]) for k in
               c0["world_model"])


@pytest.mark.slow
@pytest.mark.skipif(not HAS_RAY, reason="ray not installed")
def test_ray_two_workers_trains_and_matches_multi(tmp_path, multi_runs):
    import ray

    assert not ray.is_initialized()
    summary, returns, rows, ckpt = run(tmp_path, "ray", collector="ray", num_workers=2)
    assert not ray.is_initialized(), "the local cluster it started is shut down"
    check_multi_worker_run(summary, returns, rows, ckpt)
    # Same seeds, same synchronous engine semantics: on one machine Ray collects exactly
    # what the multiprocessing collector does.
    _, multi_returns, multi_rows, _ = multi_runs[0]
    assert returns == multi_returns
    assert (rows == multi_rows).all()


@pytest.mark.slow
def test_ctrl_c_checkpoints_and_stops_every_worker(tmp_path):
    """SIGINT to the whole process group (what Ctrl-C does): the workers ignore it, the
    training process checkpoints, shuts them down and exits 0; no process is left."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from mspp_torchrl.checkpoint import load_checkpoint

    run_dir = tmp_path / "ctrlc"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mspp_torchrl.pipeline", "preset=debug", "progress=false",
         "video=false", "collector=multi", "num_workers=2", f"name={run_dir}",
         "total_env_steps=100000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    returns = run_dir / "metrics" / "scalars" / "train" / "episode_return.csv"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if returns.exists() and len(returns.read_text().split()) >= 4:  # 2 phases
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-3000:]
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    assert "SIGINT" in out and f"resume={run_dir}" in out
    state = load_checkpoint(run_dir / "checkpoint.pt")["state"]
    assert state["episodes"] >= 4 and state["episodes"] % 2 == 0
    assert state["env_steps"] == 125 * state["episodes"]
    # Nothing is left in the process group (the workers, and multiprocessing's resource
    # tracker, which exits once the training process is gone).
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.5)
    else:
        pytest.fail(f"processes are left in the process group {proc.pid} a minute after exit")
