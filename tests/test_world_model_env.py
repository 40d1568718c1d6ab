"""Tests of ``RSSMWorldModelEnv``: the RSSM prior as a batch-unlocked TorchRL env."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from mspp_torchrl.world_model import RSSMWorldModel, RSSMWorldModelEnv

STATE, BELIEF, ACT = 4, 8, 2
HORIZON = 6


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny models: one intra-op thread, robust to a busy shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def wm() -> RSSMWorldModel:
    return RSSMWorldModel(
        obs_shape=(5,),
        action_dim=ACT,
        state_dim=STATE,
        belief_dim=BELIEF,
        hidden_dim=16,
        embedding_dim=16,
    )


def _start(batch: tuple[int, ...], **extra) -> TensorDict:
    """Posterior-like start latents of any batch shape."""
    g = torch.Generator().manual_seed(7)
    return TensorDict(
        {
            "state": torch.randn(*batch, STATE, generator=g),
            "belief": torch.randn(*batch, BELIEF, generator=g),
            **extra,
        },
        batch_size=batch,
    )


class _Replay:
    """A policy that plays a fixed action sequence (and noise) along the last batch dim."""

    def __init__(self, actions: torch.Tensor, noise: torch.Tensor | None = None):
        self.actions, self.noise, self.t = actions, noise, 0

    def __call__(self, td):
        td.set("action", self.actions[..., self.t, :])
        if self.noise is not None:
            td.set("noise", self.noise[..., self.t, :])
        self.t += 1
        return td


def _actions(batch: tuple[int, ...], seed: int = 11) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(*batch, HORIZON, ACT, generator=g) * 2 - 1


def _rollout(env, start, policy, steps=HORIZON, **kwargs):
    return env.rollout(
        steps, policy, auto_reset=False, tensordict=env.reset(start.clone()), **kwargs
    )


# ------------------------------------------------------------------------------------------
def test_check_env_specs(wm):
    check_env_specs(RSSMWorldModelEnv(wm))
    check_env_specs(RSSMWorldModelEnv(wm, sample_prior=False))


def test_specs(wm):
    env = RSSMWorldModelEnv(wm)
    assert set(env.observation_spec.keys()) == {"state", "belief"}
    assert env.observation_spec["state"].shape == (STATE,)
    assert env.observation_spec["belief"].shape == (BELIEF,)
    assert env.action_spec.shape == (ACT,)
    assert float(env.action_spec.space.low.min()) == -1.0
    assert float(env.action_spec.space.high.max()) == 1.0
    assert env.reward_spec.shape == (1,)
    assert not env.batch_locked


def test_reset_without_tensordict_is_zero_latent(wm):
    td = RSSMWorldModelEnv(wm).reset()
    assert td.batch_size == torch.Size([])
    assert torch.equal(td["state"], torch.zeros(STATE))
    assert torch.equal(td["belief"], torch.zeros(BELIEF))


@pytest.mark.parametrize("batch", [(7,), (3, 5)], ids=["B", "BxL"])
def test_rollout_shapes_and_start_latents(wm, batch):
    env = RSSMWorldModelEnv(wm)
    start = _start(batch)
    reset = env.reset(start.clone())
    assert reset.batch_size == torch.Size(batch)
    torch.testing.assert_close(reset["state"], start["state"])
    torch.testing.assert_close(reset["belief"], start["belief"])
    traj = _rollout(env, start, _Replay(_actions(batch)))
    assert traj.batch_size == torch.Size([*batch, HORIZON])
    assert traj["next", "state"].shape == (*batch, HORIZON, STATE)
    assert traj["next", "belief"].shape == (*batch, HORIZON, BELIEF)
    assert traj["next", "reward"].shape == (*batch, HORIZON, 1)
    assert traj["action"].shape == (*batch, HORIZON, ACT)
    # Step 0 starts from the given latents; step t+1 from step t's next latents.
    torch.testing.assert_close(traj["state"][..., 0, :], start["state"])
    torch.testing.assert_close(traj["belief"][..., 0, :], start["belief"])
    torch.testing.assert_close(traj["state"][..., 1:, :], traj["next", "state"][..., :-1, :])
    torch.testing.assert_close(traj["belief"][..., 1:, :], traj["next", "belief"][..., :-1, :])


@pytest.mark.parametrize("batch", [(7,), (3, 5)], ids=["B", "BxL"])
def test_rewards_equal_reward_head_of_next_latents(wm, batch):
    """Recompute the trajectory by hand from ``prior_step`` with the same noise (noise_key)."""
    env = RSSMWorldModelEnv(wm, noise_key="noise")
    start = _start(batch)
    actions = _actions(batch)
    noise = torch.randn(*batch, HORIZON, STATE, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        traj = _rollout(env, start, _Replay(actions, noise))
        state, belief = start["state"], start["belief"]
        for t in range(HORIZON):
            mean, std, state, belief = wm.prior_step(
                state, belief, actions[..., t, :], noise[..., t, :]
            )
            torch.testing.assert_close(state, mean + std * noise[..., t, :])
            torch.testing.assert_close(traj["next", "state"][..., t, :], state)
            torch.testing.assert_close(traj["next", "belief"][..., t, :], belief)
            torch.testing.assert_close(traj["next", "reward"][..., t, :], wm.reward(state, belief))
    # And directly: every reward is the reward head's mean at that step's next latents.
    with torch.no_grad():
        torch.testing.assert_close(
            traj["next", "reward"], wm.reward(traj["next", "state"], traj["next", "belief"])
        )


def test_noise_key_absent_draws_fresh_noise(wm):
    """With ``noise_key`` set but no entry in the input, the env samples (not the mean)."""
    env = RSSMWorldModelEnv(wm, noise_key="noise")
    start, actions = _start((4,)), _actions((4,))
    torch.manual_seed(0)
    a = _rollout(env, start, _Replay(actions))
    torch.manual_seed(1)
    b = _rollout(env, start, _Replay(actions))
    assert not torch.allclose(a["next", "state"], b["next", "state"])


def test_deterministic_given_the_noise(wm):
    env = RSSMWorldModelEnv(wm)
    start, actions = _start((4,)), _actions((4,))
    with torch.no_grad():
        torch.manual_seed(123)
        a = _rollout(env, start, _Replay(actions))
        torch.manual_seed(123)
        b = _rollout(env, start, _Replay(actions))
        torch.manual_seed(124)
        c = _rollout(env, start, _Replay(actions))
    assert torch.equal(a["next", "state"], b["next", "state"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    assert not torch.allclose(a["next", "state"], c["next", "state"])
    assert not torch.allclose(a["next", "reward"], c["next", "reward"])
    # The first belief depends only on (s_0, h_0, a_0): equal across seeds; later ones differ.
    torch.testing.assert_close(a["next", "belief"][:, 0], c["next", "belief"][:, 0])


def test_prior_mean_without_sampling(wm):
    env = RSSMWorldModelEnv(wm, sample_prior=False, noise_key="noise")
    start, actions = _start((4,)), _actions((4,))
    noise = torch.randn(4, HORIZON, STATE)  # ignored when sample_prior=False
    with torch.no_grad():
        torch.manual_seed(0)
        a = _rollout(env, start, _Replay(actions, noise))
        torch.manual_seed(1)
        b = _rollout(env, start, _Replay(actions))
        state, belief = start["state"], start["belief"]
        for t in range(HORIZON):
            mean, _, state, belief = wm.prior_step(
                state, belief, actions[:, t], torch.zeros(4, STATE)
            )
            torch.testing.assert_close(state, mean)
            torch.testing.assert_close(a["next", "state"][:, t], mean)
    assert torch.equal(a["next", "state"], b["next", "state"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])


def test_never_done(wm):
    env = RSSMWorldModelEnv(wm)
    start = _start((5,))
    traj = _rollout(env, start, None, steps=25, break_when_any_done=True)
    assert traj.shape == torch.Size([5, 25])  # did not stop early
    for key in ("done", "terminated"):
        assert not traj[key].any()
        assert not traj["next", key].any()
    assert env.any_done(traj[:, -1]) is False


def test_input_of_reset_is_unchanged_when_selected(wm):
    """The usage pattern for imagination: ``env.reset(batch["next"].select("state", "belief"))``.

    The replay batch (with its real done flags and other entries) is untouched by the reset
    and by the rollout, and no posterior tensor is modified in place.
    """
    batch_next = _start(
        (3, 4),
        done=torch.ones(3, 4, 1, dtype=torch.bool),
        reward=torch.randn(3, 4, 1),
        observation=torch.randn(3, 4, 5),
    )
    before = batch_next.clone()
    env = RSSMWorldModelEnv(wm)
    td = env.reset(batch_next.select("state", "belief"))
    env.rollout(HORIZON, auto_reset=False, tensordict=td)
    assert set(batch_next.keys(True, True)) == set(before.keys(True, True))
    assert (batch_next == before).all()


def test_reset_updates_its_input_in_place(wm):
    """TorchRL's contract (``EnvBase.reset``: "modified in place"), pinned here because it
    bites: the input gains ``done``/``terminated`` (an existing ``done=True`` is overwritten
    with False) and the rollout then writes ``action`` and ``next`` into it. Latent values are
    not modified. Pass ``td.select("state", "belief")`` to keep the input intact."""
    env = RSSMWorldModelEnv(wm)
    start = _start((3,), done=torch.ones(3, 1, dtype=torch.bool))
    state = start["state"].clone()
    out = env.reset(start)
    assert out is start
    assert not start["done"].any()  # the real flag is gone
    env.rollout(2, auto_reset=False, tensordict=out)
    assert {"action", "next", "terminated"} <= set(start.keys())
    assert torch.equal(start["state"], state)


def test_rollout_gradients_flow_to_start_latents_and_model(wm):
    """Imagination is differentiable: reward gradients reach the start latents and the prior."""
    env = RSSMWorldModelEnv(wm)
    start = _start((4,))
    start["state"].requires_grad_(True)
    traj = _rollout(env, start, _Replay(_actions((4,))))
    traj["next", "reward"].sum().backward()
    assert start["state"].grad is not None and start["state"].grad.abs().sum() > 0
    assert wm.prior.rnn.weight_ih.grad.abs().sum() > 0


# ------------------------------------------------------------------------------------------
# Issue 23: a start that is not the latents is an error, not the zero latent
def test_reset_with_a_wrong_shaped_latent_names_the_key_and_both_shapes(wm):
    env = RSSMWorldModelEnv(wm)
    bad = TensorDict({"state": torch.randn(7, STATE + 1), "belief": torch.randn(7, BELIEF)}, [7])
    with pytest.raises(ValueError) as err:
        env.reset(bad)
    assert str(err.value) == ("reset(td): td['state'] has shape (7, 5), expected (7, 4) (the "
                              "world model's state_dim is 4)")
    bad = TensorDict({"state": torch.randn(7, STATE), "belief": torch.randn(7, 3)}, [7])
    with pytest.raises(ValueError) as err:
        env.reset(bad)
    assert str(err.value) == ("reset(td): td['belief'] has shape (7, 3), expected (7, 8) (the "
                              "world model's belief_dim is 8)")


def test_reset_with_one_latent_or_other_keys_names_the_expected_keys(wm):
    env = RSSMWorldModelEnv(wm)
    with pytest.raises(KeyError) as err:
        env.reset(TensorDict({"state": torch.randn(3, STATE)}, [3]))
    assert err.value.args[0] == ("reset(td): td has no 'belief' (it has ['state']): "
                                 "RSSMWorldModelEnv starts from both td['state'] and "
                                 "td['belief']")
    with pytest.raises(KeyError) as err:
        env.reset(TensorDict({"observation": torch.randn(3, 5)}, [3]))
    assert err.value.args[0] == ("reset(td): td has ['observation'] but neither 'state' nor "
                                 "'belief': RSSMWorldModelEnv starts from td['state'] and "
                                 "td['belief'] (reset() without a td starts from the zero "
                                 "latent)")


def test_reset_with_no_or_an_empty_td_is_the_zero_latent(wm):
    env = RSSMWorldModelEnv(wm)
    for td in (None, TensorDict({}, [3]), TensorDict({"done": torch.zeros(3, 1, dtype=bool)},
                                                     [3])):
        out = env.reset(td)
        assert (out["state"] == 0).all() and (out["belief"] == 0).all()
    assert env.reset(TensorDict({}, [3]))["state"].shape == (3, STATE)
    # A reset output starts the rollout it is given to, as before.
    start = _start((7,))
    traj = env.rollout(3, auto_reset=False, tensordict=env.reset(start.clone()))
    torch.testing.assert_close(traj["state"][:, 0], start["state"])
    check_env_specs(env)
