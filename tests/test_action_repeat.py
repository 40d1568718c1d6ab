"""ActionRepeat (Eq. 19): block-constant actions, re-decisions at block starts, resets."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import StepCounter

from mspp_torchrl.envs import make_env
from mspp_torchrl.transforms import ActionRepeat
from mspp_torchrl.world_model import RSSMWorldModel, RSSMWorldModelEnv


class CountingRandomPolicy(TensorDictModuleBase):
    """Uniform random actions in [-1, 1]; counts its calls."""

    def __init__(self, action_dim: int, key: str = "state"):
        super().__init__()
        self.in_keys, self.out_keys = [key], ["action"]
        self.action_dim, self.calls = action_dim, 0

    def forward(self, td):
        self.calls += 1
        td.set("action", torch.rand(*td.batch_size, self.action_dim) * 2 - 1)
        return td


def _blocks_ok(actions: torch.Tensor, starts: torch.Tensor, repeat: int) -> None:
    """actions [T, A], starts [T] bool (episode starts): constant within blocks of `repeat`
    steps counted from each start, different at every block start."""
    phase = 0
    for t in range(actions.shape[0]):
        phase = 0 if (t == 0 or starts[t]) else (phase + 1) % repeat
        if phase == 0:
            if t > 0:
                assert not torch.equal(actions[t], actions[t - 1]), f"no re-decision at {t}"
        else:
            assert torch.equal(actions[t], actions[t - 1]), f"action changed inside block at {t}"


@pytest.fixture(scope="module")
def world_model():
    torch.manual_seed(0)
    return RSSMWorldModel(obs_shape=(4,), action_dim=2, state_dim=3, belief_dim=5,
                          hidden_dim=8, embedding_dim=8)


@pytest.mark.parametrize("repeat", [1, 2, 3, 4])
def test_world_model_env_rollout_blocks(world_model, repeat):
    env = RSSMWorldModelEnv(world_model)
    start = TensorDict({"state": torch.randn(6, 3), "belief": torch.randn(6, 5)}, [6])
    policy = CountingRandomPolicy(2)
    traj = env.rollout(13, ActionRepeat(policy, repeat), auto_reset=False,
                       tensordict=env.reset(start))
    assert traj.shape == (6, 13)
    no_starts = torch.zeros(13, dtype=torch.bool)
    for b in range(6):
        _blocks_ok(traj["action"][b], no_starts, repeat)
    # The schedule is in the data: phase 0 exactly at the decision steps (Eq. 19).
    expected_phase = (torch.arange(13) % repeat).expand(6, 13)
    assert torch.equal(traj["action_repeat", "phase"].squeeze(-1), expected_phase)
    # The wrapped policy runs only at decision steps.
    assert policy.calls == len(range(0, 13, repeat))


@pytest.mark.parametrize("repeat", [2, 3])
def test_real_env_rollout_restarts_after_reset(repeat):
    env = make_env("dmc:cartpole-balance", from_pixels=False, seed=0)
    env.append_transform(StepCounter(max_steps=5))  # short episodes -> resets inside the rollout
    policy = ActionRepeat(CountingRandomPolicy(1, "observation"), repeat)
    traj = env.rollout(17, policy, break_when_any_done=False)
    starts = traj["is_init"].squeeze(-1)
    assert starts.sum() >= 3
    _blocks_ok(traj["action"], starts, repeat)
    assert (traj["action_repeat", "phase"].squeeze(-1)[starts] == 0).all()


def test_collector_restarts_schedule_at_episode_boundaries():
    env = make_env("dmc:cartpole-balance", from_pixels=False, seed=1)
    env.append_transform(StepCounter(max_steps=7))
    policy = ActionRepeat(CountingRandomPolicy(1, "observation"), 3)
    collector = Collector(env, policy, frames_per_batch=20, total_frames=20)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    starts = batch["is_init"].squeeze(-1)
    assert starts.sum() >= 2
    _blocks_ok(batch["action"], starts, 3)
    phase = batch["action_repeat", "phase"].squeeze(-1)
    assert (phase[starts] == 0).all()


def test_repeat_one_is_the_wrapped_policy():
    policy = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["state"], out_keys=["action"])
    td = TensorDict({"state": torch.randn(4, 3)}, [4])
    wrapped = ActionRepeat(policy, 1)
    out = td.clone()
    for _ in range(3):
        out = wrapped(out)
        torch.testing.assert_close(out["action"], policy(td.clone())["action"])
        assert (out["action_repeat", "phase"] == 0).all()


def test_other_policy_outputs_are_repeated_too():
    # A repeated step repeats everything the decision step wrote (e.g. the distribution
    # parameters), so stored data stays consistent with the action.
    class LocPolicy(TensorDictModuleBase):
        in_keys, out_keys = ["state"], ["action", "loc"]

        def forward(self, td):
            loc = torch.randn(*td.batch_size, 1)
            td.set("loc", loc)
            td.set("action", loc.tanh())
            return td

    wrapped = ActionRepeat(LocPolicy(), 2)
    td = TensorDict({"state": torch.zeros(3, 1)}, [3])
    first = wrapped(td.clone())
    second = wrapped(first.clone())
    torch.testing.assert_close(second["loc"], first["loc"])
    torch.testing.assert_close(second["action"], first["loc"].tanh())


def test_mixed_batch_decides_per_entry():
    # Entry 0 is reset (is_init) mid-block and re-decides; entry 1 keeps repeating.
    policy = CountingRandomPolicy(1)
    wrapped = ActionRepeat(policy, 3)
    td = TensorDict({"state": torch.zeros(2, 1), "is_init": torch.ones(2, 1, dtype=torch.bool)},
                    [2])
    td = wrapped(td)
    first = td["action"].clone()
    td.set("is_init", torch.tensor([[True], [False]]))
    td = wrapped(td)
    assert td["action"][1] == first[1]
    assert td["action"][0] != first[0]
    assert td["action_repeat", "phase"].flatten().tolist() == [0, 1]


@pytest.mark.parametrize("repeat", [0, -1, 1.5, True, "2"])
def test_bad_repeat_is_rejected(repeat):
    policy = CountingRandomPolicy(1)
    with pytest.raises(ValueError, match="repeat"):
        ActionRepeat(policy, repeat)


def test_policy_without_action_key_is_rejected():
    policy = TensorDictModule(torch.nn.Identity(), in_keys=["state"], out_keys=["other"])
    with pytest.raises(ValueError, match="action_key"):
        ActionRepeat(policy, 2)


def test_plain_module_is_rejected_by_name():
    # A plain nn.Module would only fail at its first call ("Multiple dispatch failed ...").
    with pytest.raises(ValueError, match="policy=Linear: must be a TensorDict module"):
        ActionRepeat(torch.nn.Linear(5, 1), 2)


class _MeanActors(torch.nn.Module):
    """PruningActors with zero std: each agent acts tanh(loc(s, h)), deterministic."""

    def __init__(self, actors):
        super().__init__()
        self.inner, self.n, self.repeats = actors, actors.n, actors.repeats

    def forward(self, state, belief):
        loc, _ = self.inner(state, belief)
        return loc, torch.zeros_like(loc)


def test_one_schedule_for_wrapping_imagination_and_planning(world_model):
    """ActionRepeat(pi_k, repeat=i), the loss's imagination table and the planner's agent
    rollouts follow the same Eq. 19 schedule, and give the same actions."""
    from mspp_torchrl.objectives import PruningActors, PruningActorsLoss
    from mspp_torchrl.planners import MSPPPlanner
    from mspp_torchrl.transforms import decision_table

    repeats, horizon = (1, 2, 3, 4), 7
    loss = PruningActorsLoss(world_model, repeats=repeats, horizon=horizon, actor_hidden=8,
                             value_hidden=8)
    assert torch.equal(loss.decision, decision_table(repeats, horizon))
    actors = _MeanActors(PruningActors(repeats, state_dim=3, belief_dim=5, action_dim=2,
                                       hidden=8))
    planner = MSPPPlanner(world_model=world_model, agents=actors, proposal="rollout",
                          planning_horizon=horizon, num_candidates=4, top_k=2,
                          sample_prior=False)
    s0, h0 = torch.randn(1, 3), torch.randn(1, 5)
    with torch.no_grad():
        planned = planner.proposal(planner, s0, h0).actions[:, 0]  # [H, J = one per agent, A]
    env = RSSMWorldModelEnv(world_model, sample_prior=False)
    for k, repeat in enumerate(repeats):

        def act(state, belief, k=k):
            return torch.tanh(actors(state.unsqueeze(0), belief.unsqueeze(0))[0][k, 0])

        policy = ActionRepeat(TensorDictModule(act, in_keys=["state", "belief"],
                                               out_keys=["action"]), repeat=repeat)
        start = TensorDict({"state": s0[0], "belief": h0[0]}, [])
        with torch.no_grad():
            traj = env.rollout(horizon, policy, auto_reset=False, tensordict=env.reset(start))
        decided = traj["action_repeat", "phase"].squeeze(-1) == 0
        assert torch.equal(decided, loss.decision[k])
        torch.testing.assert_close(traj["action"], planned[:, k], atol=1e-6, rtol=1e-5)


def test_real_env_without_init_tracker_is_an_error():
    """Issue 23: without InitTracker the schedule would run straight across resets."""
    from mspp_torchrl.envs import base_env

    env = base_env(make_env("dmc:cartpole-balance", from_pixels=False, seed=0))  # no InitTracker
    policy = ActionRepeat(CountingRandomPolicy(1, "observation"), 3)
    with pytest.raises(ValueError) as err:
        env.rollout(5, policy)
    assert str(err.value) == (
        "ActionRepeat(repeat=3): the env's tensordict has 'truncated' but no "
        "init_key='is_init', so the schedule would run across resets: append TorchRL's "
        "InitTracker to the env (env.append_transform(InitTracker()))")
    # repeat=1 has no schedule: the wrapped policy acts at every step, as before.
    assert env.rollout(3, ActionRepeat(CountingRandomPolicy(1, "observation"), 1)).shape == (3,)
    env.close()
