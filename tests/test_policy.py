"""The real-world acting policy: filter values, belief carry and resets, TorchRL collectors."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import StepCounter
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mspp_torchrl.envs import make_env
from mspp_torchrl.objectives.networks import PruningActors
from mspp_torchrl.planners import MSPPPlanner
from mspp_torchrl.policy import ActorPolicy, RealWorldPolicy, make_real_world_policy
from mspp_torchrl.world_model import RSSMWorldModel

OBS, ACT, STATE, BELIEF = 5, 1, 4, 8  # cartpole-balance: 5 observations, 1 action
MAX_STEPS = 4  # short episodes: boundaries inside a small batch


def _world_model(obs_shape=(OBS,)):
    return RSSMWorldModel(obs_shape=obs_shape, action_dim=ACT, state_dim=STATE,
                          belief_dim=BELIEF, hidden_dim=16, embedding_dim=16)


def _policy(proposal="broadcast", wm=None):
    """The real-world policy around a CEM planner, or around agent i = 1 (``"actor"``)."""
    wm = wm if wm is not None else _world_model()
    agents = PruningActors((1, 2, 3, 4), state_dim=STATE, belief_dim=BELIEF, action_dim=ACT,
                           hidden=16)
    if proposal == "actor":
        planner = ActorPolicy(agents, repeat=1)
    else:
        planner = MSPPPlanner(world_model=wm, agents=agents if proposal != "gaussian" else None,
                              proposal=proposal, planning_horizon=3, optim_steps=2,
                              num_candidates=24, top_k=4)
    return make_real_world_policy(wm, planner)


def _short_env(primer=None, seed=0):
    env = make_env("dmc:cartpole-balance", from_pixels=False, seed=seed)
    env.append_transform(StepCounter(max_steps=MAX_STEPS, step_count_key="short_count"))
    if primer is not None:
        env.append_transform(primer)
    return env


def test_one_step_values_and_keys():
    policy = _policy()
    wm = policy.world_model
    belief = torch.randn(3, BELIEF)
    td = TensorDict(
        {"observation": torch.randn(3, OBS), "belief": belief.clone(),
         "is_init": torch.tensor([[True], [False], [False]]), "other": torch.ones(3)},
        [3],
    )
    before = set(td.keys(True, True))
    torch.manual_seed(0)
    out = policy(td)
    assert set(out.keys(True, True)) == before | set(policy.out_keys)
    expected_belief = belief.clone()
    expected_belief[0] = 0  # the episode start uses the zero belief
    torch.testing.assert_close(out["belief"], expected_belief)
    with torch.no_grad():
        mean, _, _ = wm.posterior_step(expected_belief, wm.encode(td["observation"]))
        _, _, _, nxt = wm.prior_step(mean, expected_belief, out["action"])
    torch.testing.assert_close(out["state"], mean)  # deterministic: the posterior mean
    torch.testing.assert_close(out["next", "belief"], nxt)
    assert out["action"].shape == (3, ACT) and out["action"].abs().max() <= 1
    assert out["planner", "top_k_share"].shape == (3, 4)
    assert not out["action"].requires_grad and not out["next", "belief"].requires_grad


def test_exploring_samples_the_posterior_and_restores_modes():
    policy = _policy()
    wm = policy.world_model
    wm.train()
    td = TensorDict({"observation": torch.randn(64, OBS), "belief": torch.randn(64, BELIEF),
                     "is_init": torch.ones(64, 1, dtype=torch.bool)}, [64])
    with set_exploration_type(ExplorationType.RANDOM):
        out = policy(td.clone())
    with torch.no_grad():
        mean, std, _ = wm.posterior_step(torch.zeros(64, BELIEF), wm.encode(td["observation"]))
    z = (out["state"] - mean) / std
    assert 0.8 < float(z.std()) < 1.2  # a posterior sample, not the mean
    assert wm.training and policy.planner.world_model.training


def test_missing_belief_in_an_env_step_is_an_error():
    policy = _policy(proposal="gaussian")
    for flags in ([[True], [False]], [[True], [True]]):  # also at an episode start
        td = TensorDict({"observation": torch.randn(2, OBS),
                         "is_init": torch.tensor(flags)}, [2])
        with pytest.raises(KeyError, match="make_tensordict_primer"):
            policy(td)


def test_rollout_and_collector_without_the_primer_raise():
    """Without the primer TorchRL would keep the first (zero) belief at every step."""
    from torchrl.collectors import Collector

    policy = _policy(proposal="gaussian")
    env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
    with pytest.raises(KeyError, match="make_tensordict_primer"):
        env.rollout(3, policy)
    collector = None
    with pytest.raises(KeyError, match="make_tensordict_primer"):
        collector = Collector(env, policy, frames_per_batch=4, total_frames=4)
        next(iter(collector))
    if collector is not None:
        collector.shutdown()
    env.close()


def test_pixel_observations():
    wm = RSSMWorldModel(obs_shape=(3, 64, 64), action_dim=ACT, state_dim=STATE,
                        belief_dim=BELIEF, hidden_dim=16)
    planner = _policy("actor", wm=wm).planner
    policy = make_real_world_policy(wm, planner, observation_key="pixels")
    assert policy.in_keys == ["pixels", "is_init", "belief"]
    pixels = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    # Episode start (no belief yet): h_0 = 0 and s_0 = the posterior mean of e(o_0), the frame
    # encoded without dequantisation noise (the centre of each 5-bit bin).
    out = policy(TensorDict({"pixels": pixels.clone()}, [2]))
    zero = torch.zeros(2, BELIEF)
    with torch.no_grad():
        mean, _, _ = wm.posterior_step(zero, wm.encode(pixels, dequantize=False))
        noisy_mean, _, _ = wm.posterior_step(zero, wm.encode(pixels))  # dequantised: differs
        action, _ = planner.plan(mean, zero)  # the actor: tanh(mean) of agent i = 1
        _, _, _, nxt = wm.prior_step(mean, zero, out["action"], torch.zeros_like(mean))
    torch.testing.assert_close(out["belief"], zero)
    torch.testing.assert_close(out["state"], mean)
    assert (out["state"] - noisy_mean).abs().max() > 1e-6
    torch.testing.assert_close(out["action"], action)
    torch.testing.assert_close(out["next", "belief"], nxt)
    assert out["pixels"].dtype == torch.uint8 and torch.equal(out["pixels"], pixels)
    # The next step filters from the carried belief: the same frame now gives another state.
    step = TensorDict({"pixels": pixels.clone(), "belief": nxt.clone(),
                       "is_init": torch.zeros(2, 1, dtype=torch.bool)}, [2])
    later = policy(step)
    with torch.no_grad():
        later_mean, _, _ = wm.posterior_step(nxt, wm.encode(pixels, dequantize=False))
    torch.testing.assert_close(later["state"], later_mean)
    assert (later["state"] - out["state"]).abs().max() > 1e-6


def test_rollout_carries_the_belief():
    policy = _policy()
    env = _short_env(policy.make_tensordict_primer())
    traj = env.rollout(MAX_STEPS, policy)
    assert traj["belief"].shape == (MAX_STEPS, BELIEF)
    assert (traj["belief"][0] == 0).all()
    torch.testing.assert_close(traj["belief"][1:], traj["next", "belief"][:-1])
    assert traj["next", "done"][-1].all()


def _check_batch(batch, n_agents=4):
    flat = batch.reshape(-1)
    assert flat["action"].shape == (flat.numel(), ACT)
    assert flat["state"].shape == (flat.numel(), STATE)
    assert flat["belief"].shape == (flat.numel(), BELIEF)
    assert flat["planner", "top_k_share"].shape == (flat.numel(), n_agents)
    assert flat["action"].abs().max() <= 1
    init = flat["is_init"].squeeze(-1)
    assert init.any() and (~init).any()
    assert (flat["belief"][init] == 0).all()  # reset at every episode start
    # Inside an episode, the belief is the previous step's ("next", "belief").
    nxt = batch["next", "belief"]
    cur, later = batch["belief"], batch["is_init"].squeeze(-1)
    same_episode = ~later[..., 1:]
    torch.testing.assert_close(cur[..., 1:, :][same_episode], nxt[..., :-1, :][same_episode])
    assert (flat["belief"][~init].abs().sum(-1) > 0).all()


def test_collector_batches_have_beliefs_reset_at_boundaries():
    policy = _policy()
    collector = Collector(
        functools.partial(_short_env, policy.make_tensordict_primer()), policy,
        frames_per_batch=10, total_frames=20,
    )
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch.batch_size == (10,)
        _check_batch(batch)


def test_collector_registers_the_primer_itself():
    policy = _policy(proposal="gaussian")
    collector = Collector(functools.partial(_short_env), policy, frames_per_batch=8,
                          total_frames=8, auto_register_policy_transforms=True)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    init = batch["is_init"].squeeze(-1)
    assert (batch["belief"][init] == 0).all() and (batch["belief"][~init] != 0).any()


@pytest.mark.slow
def test_multisync_collector_with_two_workers():
    policy = _policy()
    make = functools.partial(_short_env, policy.make_tensordict_primer())
    collector = MultiSyncCollector(
        [make, functools.partial(_short_env, policy.make_tensordict_primer(), seed=1)],
        policy, frames_per_batch=16, total_frames=32, cat_results="stack",
    )
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch.batch_size == (2, 8)
        _check_batch(batch)


def test_make_real_world_policy_returns_the_module():
    policy = _policy("actor")
    assert isinstance(policy, RealWorldPolicy)
    assert policy.in_keys == ["observation", "is_init", "belief"]
    assert policy.out_keys == ["state", "belief", "action", ("next", "belief")]
    with pytest.raises(ValueError, match="planner"):
        make_real_world_policy(policy.world_model, torch.nn.Linear(2, 2))


def test_collector_adds_the_primer_itself_when_asked():
    """TorchRL's own contract: a policy with make_tensordict_primer() gets its primer (and
    InitTracker) appended by the collector with auto_register_policy_transforms=True."""
    policy = _policy(proposal="gaussian")
    env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
    collector = Collector(env, policy, frames_per_batch=6, total_frames=6,
                          auto_register_policy_transforms=True)
    batch = next(iter(collector))
    collector.shutdown()
    belief = batch["belief"].reshape(-1, BELIEF)
    assert (belief[0] == 0).all() and (belief[1:].abs().sum(-1) > 0).all()
    torch.testing.assert_close(belief[1:], batch["next", "belief"].reshape(-1, BELIEF)[:-1])


# ------------------------------------------------------------------------------------------
# Issue 23: an env the policy was not built for is an error naming both values
def _fs8_policy(wm=None):
    """A policy that knows it was trained at frame skip 8."""
    wm = wm if wm is not None else _world_model()
    planner = MSPPPlanner(world_model=wm, proposal="gaussian", planning_horizon=3,
                          optim_steps=2, num_candidates=16, top_k=4)
    return make_real_world_policy(wm, planner, frame_skip=8)


FRAME_SKIP_ERROR = ("frame_skip: the policy was trained at 8, the env steps 2 "
                    "(build the env with make_env(..., frame_skip=8))")


def test_primer_refuses_an_env_of_another_frame_skip():
    from torchrl.envs import TransformedEnv

    policy = _fs8_policy()
    assert policy.frame_skip == 8
    env = make_env("dmc:cartpole-balance", seed=0)  # the default frame_skip=2
    with pytest.raises(ValueError) as err:
        env.append_transform(policy.make_tensordict_primer())
    assert str(err.value) == FRAME_SKIP_ERROR
    # The refused primer is not left in the env: it works as before the call.
    assert "belief" not in env.reset().keys() and env.rollout(2).shape == (2,)
    with pytest.raises(ValueError) as err:
        TransformedEnv(make_env("dmc:cartpole-balance", seed=0), policy.make_tensordict_primer())
    assert str(err.value) == FRAME_SKIP_ERROR
    # A collector that registers the primer itself checks too.
    with pytest.raises(ValueError) as err:
        Collector(make_env("dmc:cartpole-balance", seed=0), policy, frames_per_batch=4,
                  total_frames=4, auto_register_policy_transforms=True)
    assert str(err.value) == FRAME_SKIP_ERROR
    # The env it was trained on is accepted, and acts as before.
    good = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
    good.append_transform(policy.make_tensordict_primer())
    assert good.rollout(3, policy)["action"].shape == (3, ACT)
    # evaluate_policy checks it too (no primer needed for the check).
    from mspp_torchrl.episodes import evaluate_policy

    with pytest.raises(ValueError) as err:
        evaluate_policy(make_env("dmc:cartpole-balance", seed=0), policy, 1, seed=0, limit=2)
    assert str(err.value) == FRAME_SKIP_ERROR
    # Unknown frame skip (the default): not checked, as before.
    _short_env(_policy().make_tensordict_primer()).close()


def test_primer_and_forward_refuse_another_observation_size():
    policy = _fs8_policy(wm=_world_model(obs_shape=(4,)))
    env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)  # 5 observations
    message = "observation 'observation': the policy's world model takes (4,), the env gives (5,)"
    with pytest.raises(ValueError) as err:
        env.append_transform(policy.make_tensordict_primer())
    assert str(err.value) == message
    # Without the primer: the first forward says the same.
    td = TensorDict({"observation": torch.randn(2, 5), "belief": torch.zeros(2, BELIEF),
                     "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
    with pytest.raises(ValueError) as err:
        policy(td)
    assert str(err.value) == message


def test_primer_refuses_another_action_size():
    wm = RSSMWorldModel(obs_shape=(OBS,), action_dim=2, state_dim=STATE, belief_dim=BELIEF,
                        hidden_dim=16, embedding_dim=16)
    policy = _fs8_policy(wm=wm)
    env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)  # 1 action
    with pytest.raises(ValueError) as err:
        env.append_transform(policy.make_tensordict_primer())
    assert str(err.value) == ("action: the policy's world model acts with 2 dims, the env's "
                              "action spec has shape (1,)")


def test_a_run_policy_knows_its_frame_skip():
    from mspp_torchrl.config import make_config
    from mspp_torchrl.runs import build_run

    run = build_run(make_config("debug", algo="planet", frame_skip=4), envs=False)
    assert run.policy.frame_skip == 4
    assert run.make_policy(run.planner).frame_skip == 4
    env = make_env(run.cfg.env, frame_skip=2, seed=0)
    with pytest.raises(ValueError, match=r"^frame_skip: the policy was trained at 4, the env "
                                         r"steps 2 "):
        env.append_transform(run.policy.make_tensordict_primer())


def test_pixel_world_model_reads_pixels_by_default_and_a_missing_key_is_named():
    wm = RSSMWorldModel(obs_shape=(3, 64, 64), action_dim=ACT, state_dim=STATE,
                        belief_dim=BELIEF, hidden_dim=16)
    planner = _policy("actor", wm=wm).planner
    policy = make_real_world_policy(wm, planner)
    assert policy.observation_key == "pixels"
    assert policy.in_keys == ["pixels", "is_init", "belief"]
    # Its pixels give the same values as with the key given explicitly.
    pixels = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    explicit = make_real_world_policy(wm, planner, observation_key="pixels")
    torch.testing.assert_close(policy(TensorDict({"pixels": pixels}, [2]))["state"],
                               explicit(TensorDict({"pixels": pixels}, [2]))["state"])
    # A state model still reads "observation"; a missing key is named.
    state_policy = _policy("actor")
    assert state_policy.observation_key == "observation"
    with pytest.raises(KeyError) as err:
        state_policy(TensorDict({"pixels": pixels}, [2]))
    assert err.value.args[0] == (
        "observation_key='observation' is missing from the tensordict (keys: ['pixels']): "
        "pass the env's observation entry as make_real_world_policy(..., observation_key=...)")


def test_actor_policy_on_a_real_env_names_the_missing_latent():
    actor = _policy("actor").planner
    env = make_env("dmc:cartpole-balance", seed=0)
    with pytest.raises(KeyError) as err:
        env.rollout(3, actor)
    message = err.value.args[0]
    assert message.startswith("ActorPolicy: 'state' is missing from the tensordict (keys: [")
    assert message.endswith("on a real env wrap it with make_real_world_policy(world_model, "
                            "planner), which filters them from the observations")
    assert "\n" not in message
    env.close()
