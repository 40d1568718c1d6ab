"""One pruning agent i acting alone (paper Fig. 3): ``dreamer_repeat`` and
``RealWorldPolicy(decide_every=i)``."""

from __future__ import annotations

import json

import pytest
import torch
from helpers import read_scalars
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import StepCounter
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mspp_torchrl.config import ConfigError, make_config, validate_config
from mspp_torchrl.envs import make_env
from mspp_torchrl.planners import MSPPPlanner
from mspp_torchrl.policy import make_real_world_policy
from mspp_torchrl.world_model import RSSMWorldModel

OBS, ACT, STATE, BELIEF = 5, 1, 4, 8  # cartpole-balance: 5 observations, 1 action


@pytest.fixture(autouse=True)
def _torch_settings():
    """Training sets torch's threads and deterministic mode: give the next tests theirs back."""
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    yield
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(deterministic)


class CountingPlanner(nn.Module):
    """Plans the number of its earlier calls as the action, for every latent of a call."""

    def __init__(self):
        super().__init__()
        self.calls = 0
        self.metric_keys = []

    def plan(self, state, belief):
        action = torch.full((*state.shape[:-1], ACT), float(self.calls))
        self.calls += 1
        return action, {}


def _world_model():
    return RSSMWorldModel(obs_shape=(OBS,), action_dim=ACT, state_dim=STATE,
                          belief_dim=BELIEF, hidden_dim=16, embedding_dim=16)


def test_decides_every_i_steps_restarts_at_resets_and_filters_every_step():
    wm = _world_model()
    policy = make_real_world_policy(wm, CountingPlanner(), decide_every=3)
    env = make_env("dmc:cartpole-balance", seed=0)
    env.append_transform(StepCounter(max_steps=4, step_count_key="short_count"))
    env.append_transform(policy.make_tensordict_primer())
    collector = Collector(env, policy, frames_per_batch=12, total_frames=12)
    policy.planner.calls = 0  # the collector's construction calls the policy once
    batch = next(iter(collector))
    collector.shutdown()
    # Episodes of 4 steps: decisions at steps 0 and 3 of each (Eq. 19), the schedule restarting
    # at every reset; the planner is called only at decision steps.
    assert batch["action"].flatten().tolist() == [0, 0, 0, 1, 2, 2, 2, 3, 4, 4, 4, 5]
    assert batch["action_repeat", "phase"].flatten().tolist() == [0, 1, 2, 0] * 3
    assert policy.planner.calls == 6
    # The world model filters every step with the action actually taken.
    with torch.no_grad():
        _, _, _, nxt = wm.prior_step(batch["state"], batch["belief"], batch["action"])
    torch.testing.assert_close(batch["next", "belief"], nxt)
    starts = batch["is_init"].flatten()
    assert starts.tolist() == [True, False, False, False] * 3
    assert bool((batch["belief"][starts] == 0).all())
    assert bool((batch["belief"][1:4] != 0).any())


def test_mixed_batch_decides_per_entry():
    policy = make_real_world_policy(_world_model(), CountingPlanner(), decide_every=2)
    policy.planner.calls = 7
    td = TensorDict({
        "observation": torch.randn(3, OBS), "belief": torch.randn(3, BELIEF),
        "is_init": torch.tensor([[False], [False], [True]]),
        ("action_repeat", "phase"): torch.tensor([[0], [1], [1]]),
        ("action_repeat", "action"): torch.tensor([[-0.5], [-0.25], [0.5]]),
    }, [3])
    out = policy(td)
    # Steps 1, 2 and 0 (an episode start): the first entry repeats, the others plan.
    assert out["action"].flatten().tolist() == [-0.5, 7.0, 7.0]
    assert out["action_repeat", "phase"].flatten().tolist() == [1, 0, 0]
    assert out["action_repeat", "action"].flatten().tolist() == [-0.5, 7.0, 7.0]
    # No entry decides: the planner is not called.
    td = td.set("is_init", torch.zeros(3, 1, dtype=torch.bool)).set(
        ("action_repeat", "phase"), torch.zeros(3, 1, dtype=torch.long))
    out = policy(td)
    assert policy.planner.calls == 8
    assert out["action"].flatten().tolist() == [-0.5, 7.0, 7.0]


def test_decide_every_one_keeps_the_policy_as_it_was():
    policy = make_real_world_policy(_world_model(), CountingPlanner())
    assert policy.decide_every == 1
    assert policy.in_keys == ["observation", "is_init", "belief"]
    env = make_env("dmc:cartpole-balance", seed=0)
    env.append_transform(policy.make_tensordict_primer())
    traj = env.rollout(3, policy)
    assert "action_repeat" not in traj.keys()
    assert traj["action"].flatten().tolist() == [0, 1, 2]


def test_bad_decide_every_is_named():
    wm = _world_model()
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match=rf"^decide_every must be an integer >= 1, got "
                                              rf"{bad!r}$"):
            make_real_world_policy(wm, CountingPlanner(), decide_every=bad)
    # Without episode starts the schedule would run across resets.
    td = TensorDict({"observation": torch.randn(2, OBS), "belief": torch.zeros(2, BELIEF)}, [2])
    with pytest.raises(KeyError, match=r"decide_every=2: the tensordict has no "
                                       r"is_init_key='is_init'"):
        make_real_world_policy(wm, CountingPlanner(), decide_every=2)(td)
    planner = MSPPPlanner(world_model=wm, proposal="gaussian", num_candidates=8, top_k=2)
    with pytest.raises(ValueError, match=r"^decide_every=2: MSPPPlanner writes metrics"):
        make_real_world_policy(wm, planner, decide_every=2)


def test_config_builds_one_agent_of_that_repeat():
    from mspp_torchrl.runs import build_run

    run = build_run(make_config("debug", algo="dreamer", dreamer_repeat=3), envs=False)
    assert run.agents.repeats == (3,)
    assert run.planner.repeat == 3 and run.policy.decide_every == 3
    assert run.make_actor_policy().repeat == 3
    assert run.make_policy(run.planner).decide_every == 1  # asked every step, as asked
    # Dreamer (i = 1) and MSPP's runs are what they were.
    assert build_run(make_config("debug", algo="dreamer"), envs=False).policy.decide_every == 1
    mspp = build_run(make_config("debug"), envs=False)
    assert mspp.policy.decide_every == 1 and mspp.make_actor_policy().repeat == 1
    with pytest.raises(ConfigError, match=r"^dreamer_repeat=2: only algo='dreamer' has one "
                                          r"agent acting alone \(algo='mspp'"):
        validate_config(make_config("debug", dreamer_repeat=2), check_env=False)
    with pytest.raises(ConfigError, match=r"^dreamer_repeat=0: "):
        validate_config(make_config("debug", algo="dreamer", dreamer_repeat=0), check_env=False)


def test_a_single_agent_run_collects_repeated_actions_and_trains_its_agent():
    from mspp_torchrl.collect import collect_sync_episode
    from mspp_torchrl.runs import build_run

    run = build_run(make_config("debug", algo="dreamer", dreamer_repeat=2))
    try:
        torch.manual_seed(0)
        batch = collect_sync_episode(run.env, run.policy, run.episode_limit)
        actions = batch["action"].flatten()
        assert actions.numel() == run.episode_limit  # 125 steps: the last one decides alone
        assert torch.equal(actions[0:-1:2], actions[1::2])  # exploring: each decision held
        assert not torch.equal(actions[1:-1:2], actions[2::2])  # and re-drawn every 2 steps
        # Its deterministic acting holds decisions too.
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            traj = run.eval_env.rollout(6, run.policy)
        held = traj["action"].flatten()
        assert torch.equal(held[0::2], held[1::2])
        # Its loss imagines with agent i = 2's schedule (Eq. 19): repeat 2.
        assert run.agents.decision[0].tolist()[:4] == [True, False, True, False]
    finally:
        run.close()


@pytest.mark.slow
def test_a_single_agent_run_resumes_exactly_and_mspp_eval_acts_as_it_does(tmp_path, capsys):
    from mspp_torchrl import pipeline
    from mspp_torchrl.evaluate import main as eval_main
    from mspp_torchrl.pipeline import train

    def cfg(name, **kw):
        return make_config("debug", algo="dreamer", dreamer_repeat=2, eval_episodes=2,
                           video=False, progress=False, runs_root=str(tmp_path), name=name, **kw)

    def scalars(run_dir):
        return read_scalars(run_dir, timing=False)

    whole = train(cfg("whole"))
    assert whole["status"] == "finished"
    assert train(cfg("cut", stop_after_episodes=4))["status"] == "stopped"
    assert pipeline.main([f"resume={tmp_path / 'cut'}"]) == 0
    # The agent is agent i = 2 (its metrics are named by its repeat), and stopping and resuming
    # changes no number.
    assert "train/imagined_return_2.csv" in scalars(tmp_path / "whole")
    assert scalars(tmp_path / "cut") == scalars(tmp_path / "whole")
    # mspp-eval --act actor acts as the run does (its one agent, every 2 steps): its episodes.
    out = tmp_path / "eval.json"
    assert eval_main([str(tmp_path / "whole"), "--episodes", "2", "--act", "actor",
                      "--no-reference", "--json", str(out)]) == 0
    result = json.loads(out.read_text())["results"]["actor"]
    assert result["returns"] == whole["final_eval"]["returns"]
    capsys.readouterr()
