"""overlap_collection: the acting process, the one-phase lag, and exact resume."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
import torch
from helpers import read_scalars

from mspp_torchrl import pipeline
from mspp_torchrl.acting import ActingProcess, acting_weights, episode_request, first_acting_rng
from mspp_torchrl.checkpoint import load_checkpoint
from mspp_torchrl.collection import OverlapCollection, make_collection
from mspp_torchrl.config import (
    RESUMABLE_OVERRIDES,
    ConfigError,
    make_config,
    parse_overrides,
    validate_config,
)
from mspp_torchrl.replay import make_sequence_replay
from mspp_torchrl.runs import build_run
from mspp_torchrl.session import LoopState

UPDATE_STEP = pipeline.update_step  # the loop's, before any test wraps it


@pytest.fixture
def one_thread():
    """Acting here at one torch thread, as the acting process does (bit for bit)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def perturb(run, scale: float = 0.05) -> None:
    """Stands for an update phase: every weight of the world model and the agents moves."""
    with torch.no_grad():
        for module in (run.world_model, run.agents):
            for p in module.parameters():
                p.add_(torch.randn_like(p) * scale)


def test_acting_process_acts_exactly_as_this_process(one_thread):
    torch.manual_seed(0)
    run = build_run(make_config("debug"))
    perturb(run)
    weights, rng = acting_weights(run), first_acting_rng(run)
    acting = ActingProcess(run.cfg)
    try:
        acting.start_episode(weights, rng, frames_per_batch=run.episode_limit)
        with pytest.raises(RuntimeError, match="still in flight"):
            acting.start_episode(weights, rng, frames_per_batch=run.episode_limit)
        theirs, their_rng, seconds = acting.finish_episode()
    finally:
        acting.close()
    acting.close()  # twice is fine
    assert seconds > 0
    perturb(run)  # the weights here are not the ones sent: the request's are loaded
    ours, our_rng = episode_request(run, weights, rng, frames_per_batch=run.episode_limit)
    assert theirs.shape == ours.shape == (run.episode_limit,)
    assert set(theirs.keys(True, True)) == set(ours.keys(True, True))
    for key in ours.keys(True, True):
        assert torch.equal(theirs.get(key), ours.get(key)), key
    assert torch.equal(their_rng["torch"], our_rng["torch"])
    assert their_rng["env"] == our_rng["env"]
    # The random state moved on: a second episode from it meets another initial state.
    assert not torch.equal(our_rng["torch"], rng["torch"])
    run.close()


def test_acting_process_reports_its_failure():
    run = build_run(make_config("debug"), envs=False)
    acting = ActingProcess(run.cfg)
    try:
        acting.start_episode({"world_model": {}, "agents": None}, {"torch": None, "env": None},
                             frames_per_batch=1)
        with pytest.raises(RuntimeError, match=r"(?s)acting process failed:.*Missing key"):
            acting.finish_episode()
    finally:
        acting.close()


def test_overlapped_episode_acts_with_the_weights_from_before_the_updates(one_thread):
    torch.manual_seed(0)
    cfg = make_config("debug", overlap_collection=True)
    run = build_run(cfg)
    replay = make_sequence_replay(10_000, slice_len=cfg.seq_len, batch_size=cfg.batch_size)
    state = LoopState(episodes=3, random_episodes=2, env_steps=375, random_steps=250,
                      next_traj_id=3)
    collection = make_collection(run, replay, state, cross_episodes=False)
    assert isinstance(collection, OverlapCollection)
    before, rng = acting_weights(run), first_acting_rng(run)
    threads = torch.get_num_threads()
    collection.start()
    try:
        collection.begin_phase()
        assert collection.checkpoint_state()["weights"] is collection.in_flight
        assert torch.get_num_threads() == max(threads - 1, 1)
        perturb(run)  # the phase's update steps
        after = acting_weights(run)
        phase = collection.collect(random_actions=False)
        assert torch.get_num_threads() == threads and collection.in_flight is None
        assert collection.checkpoint_state()["weights"] is None
        # A resumed session that saved the episode in flight acts it with the saved weights,
        # whatever the weights are now.
        resumed = make_collection(run, make_sequence_replay(
            10_000, slice_len=cfg.seq_len, batch_size=cfg.batch_size), LoopState(
            episodes=3, random_episodes=2, next_traj_id=3), cross_episodes=False)
        resumed.load_state({"rng": rng, "weights": before})
        resumed.start()
        try:
            resumed.begin_phase()
            again = resumed.collect(random_actions=False)
        finally:
            resumed.shutdown()
    finally:
        collection.shutdown()
    expected, expected_rng = episode_request(run, before, rng, frames_per_batch=run.episode_limit)
    ret = float(expected.get(("next", "reward")).sum())
    assert phase.episodes == again.episodes == [(ret, run.episode_limit)]
    assert torch.equal(collection.rng["torch"], expected_rng["torch"])
    assert torch.equal(replay[:]["action"], expected["action"])
    assert state.next_traj_id == 4 and len(replay) == run.episode_limit
    # With the weights after the updates the episode would have been another one.
    other, _ = episode_request(run, after, rng, frames_per_batch=run.episode_limit)
    assert not torch.equal(other["action"], expected["action"])
    run.close()


def test_first_trained_episode_is_collected_after_its_updates():
    cfg = make_config("debug", overlap_collection=True)
    run = build_run(cfg, envs=False)
    state = LoopState(episodes=2, random_episodes=2)
    collection = make_collection(run, None, state, cross_episodes=False)
    collection.begin_phase()  # no acting process needed: nothing is started
    assert collection.in_flight is None and collection.checkpoint_state() == {
        "rng": None, "weights": None}


def test_overlap_config_errors_name_the_field():
    cfg = make_config("debug", overlap_collection=True, collector="multi", num_workers=2)
    with pytest.raises(ConfigError, match="overlap_collection=True: needs collector='sync'"):
        validate_config(cfg, check_env=False)
    with pytest.raises(ConfigError, match="overlap_collection='maybe': expected true or false"):
        parse_overrides(["preset=debug", "overlap_collection=maybe"])
    cfg = make_config("debug")
    cfg.overlap_collection = "yes"  # set after construction: the config's own check
    with pytest.raises(ConfigError, match="overlap_collection='yes': expected true or false"):
        validate_config(cfg, check_env=False)
    assert "overlap_collection" not in RESUMABLE_OVERRIDES  # it changes what is learned


# ---------------------------------------------------------------------------------------------
# Whole runs (in this process: the interrupt is a SIGINT sent at a chosen update step)

def train_debug(monkeypatch, *extra: str, interrupt_at: int | None = None) -> int:
    def update_step(*args, **kwargs):
        out = UPDATE_STEP(*args, **kwargs)
        if kwargs.get("step") == interrupt_at:
            os.kill(os.getpid(), signal.SIGINT)  # handled by the loop: stop after this step
        return out

    monkeypatch.setattr(pipeline, "update_step", update_step)
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    try:
        # 2 seed + 2 trained episodes: phase 2 runs while episode 4 is acted.
        return pipeline.main(["preset=debug", "progress=false", "video=false",
                              "total_env_steps=500", *extra])
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("overlap_runs")


@pytest.mark.slow
def test_overlapped_run_interrupted_mid_phase_resumes_exactly(runs, monkeypatch):
    whole, cut, plain = runs / "whole", runs / "cut", runs / "plain"
    assert train_debug(monkeypatch, f"name={whole}", "overlap_collection=true") == 0
    # Debug preset: 2 seed episodes, C = 5; phase 1 (updates 1-5) is followed by episode 3
    # here, phase 2 (updates 6-10) runs while episode 4 is acted: stop at update 7.
    assert train_debug(monkeypatch, f"name={cut}", "overlap_collection=true",
                       interrupt_at=7) == 0
    saved = load_checkpoint(cut / "checkpoint.pt")
    assert saved["state"]["updates"] == 7 and saved["state"]["episodes"] == 3
    assert saved["collection"]["weights"] is not None  # episode 4's, acted again on resume
    # A session that stops before its first phase begins keeps them for the next one.
    assert train_debug(monkeypatch, f"resume={cut}", "stop_after_episodes=3") == 0
    again = load_checkpoint(cut / "checkpoint.pt")["collection"]["weights"]
    assert all(torch.equal(again["world_model"][k], v)
               for k, v in saved["collection"]["weights"]["world_model"].items())
    assert train_debug(monkeypatch, f"resume={cut}") == 0
    expected, got = read_scalars(whole), read_scalars(cut)
    assert sorted(expected) == sorted(got)
    # time/acting_s: one row per episode acted beside the updates (episode 4, at step 500).
    assert [row.split(",")[0] for row in expected["time/acting_s.csv"].split()] == ["500"]
    different = [name for name in expected
                 if expected[name] != got[name] and not name.startswith("time/")]
    assert not different, different
    # Up to the first trained episode the run is the sequential one; episode 4 differs (it
    # acts with the weights from before phase 2, and from the acting process's RNG).
    assert train_debug(monkeypatch, f"name={plain}") == 0
    overlapped = expected["train/episode_return.csv"].split()
    sequential = read_scalars(plain)["train/episode_return.csv"].split()
    assert len(overlapped) == len(sequential) == 4
    assert overlapped[:3] == sequential[:3] and overlapped[3] != sequential[3]
