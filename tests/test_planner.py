"""MSPPPlanner: values on an analytic latent model, agent shares, bounds, modes, bad input."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mspp_torchrl.objectives.networks import PruningActors
from mspp_torchrl.planners import MSPPPlanner, split_candidates
from mspp_torchrl.world_model import RSSMWorldModel, RSSMWorldModelEnv
from mspp_torchrl.world_model.rollout import FusedRSSM

# Analytic problem: s_{t+1} = W a_t, h_{t+1} = h_t, r = -||s_{t+1} - g||^2 with the goal g read
# from the belief. The optimal plan is a_t = W^{-1} g at every step, score 0.
W = torch.tensor([[1.0, 0.5], [0.0, 1.0]])
A_STAR = torch.tensor([0.4, -0.6])
GOAL = W @ A_STAR  # (0.1, -0.6)


class LinearQuadraticModel(nn.Module):
    """An ``RSSMWorldModel``-compatible latent model with a known optimal action."""

    from_pixels = False

    def __init__(self, noise_std: float = 0.0):
        super().__init__()
        self.state_dim, self.belief_dim, self.action_dim = 2, 2, 2
        self.noise_std = noise_std
        self.register_buffer("W", W.clone())
        self.max_abs_action = 0.0

    def initial(self, batch_shape, device=None):
        return torch.zeros(*batch_shape, 2), torch.zeros(*batch_shape, 2)

    def prior_step(self, state, belief, action, noise=None):
        self.max_abs_action = max(self.max_abs_action, float(action.abs().max()))
        mean = action @ self.W.T
        std = torch.full_like(mean, self.noise_std)
        if noise is None:
            noise = torch.randn_like(mean)
        return mean, std, mean + noise * std, belief

    def reward(self, state, belief):
        return -((state - belief) ** 2).sum(-1, keepdim=True)


class FixedActors(nn.Module):
    """A ``PruningActors`` look-alike: fixed pre-tanh (loc, scale) per agent."""

    def __init__(self, actions, scale: float, repeats=None):
        super().__init__()
        self.register_buffer("loc", torch.atanh(torch.as_tensor(actions, dtype=torch.float32)))
        self.n = self.loc.shape[0]
        self.repeats = tuple(repeats) if repeats is not None else tuple(range(1, self.n + 1))
        self.scale = scale

    def forward(self, state, belief):
        shape = (self.n, *state.shape[:-1], self.loc.shape[-1])
        loc = self.loc.view(self.n, *([1] * (state.ndim - 1)), -1).expand(shape)
        return loc, torch.full(shape, self.scale)


def _latents(batch=(), goal=GOAL):
    return TensorDict(
        {"state": torch.zeros(*batch, 2), "belief": goal.expand(*batch, 2).clone()}, list(batch)
    )


def _planner(model=None, **kwargs):
    model = model if model is not None else LinearQuadraticModel()
    return MSPPPlanner(RSSMWorldModelEnv(model), **kwargs)


GOOD_AND_BAD = [A_STAR.tolist(), [-0.8, 0.8], [0.9, 0.9]]


def test_split_candidates_is_even():
    assert split_candidates(1200, 4) == [300] * 4
    assert split_candidates(7, 3) == [3, 2, 2]
    assert sum(split_candidates(1001, 4)) == 1001


@pytest.mark.parametrize("proposal", ["gaussian", "broadcast", "rollout"])
def test_finds_the_analytic_optimum(proposal):
    agents = FixedActors([[0.0, 0.0]] * 4, scale=1.0) if proposal != "gaussian" else None
    # paper defaults: H 8, U 10, J 1200, K 100
    planner = _planner(proposal=proposal, agents=agents)
    action = planner(_latents())["action"]
    assert (action - A_STAR).abs().max() < 0.03
    ret = planner.last_metrics["return"]
    assert -0.01 < float(ret) <= 0  # the plan's predicted return is close to the optimum 0


def test_good_agent_dominates_the_top_k_and_converges_faster():
    agents = FixedActors(GOOD_AND_BAD, scale=0.1)

    def error(proposal, steps):
        planner = _planner(
            proposal=proposal, agents=agents if proposal == "broadcast" else None,
            optim_steps=steps,
        )
        action = planner(_latents())["action"]
        return float((action - A_STAR).abs().max()), planner.last_metrics

    err_mspp, metrics = error("broadcast", 1)
    assert metrics["iter0_top_k_share"].tolist() == [1.0, 0.0, 0.0]
    assert metrics["top_k_share"].tolist() == [1.0, 0.0, 0.0]
    err_planet = [error("gaussian", u)[0] for u in (1, 2, 3)]
    assert err_mspp < 0.02
    assert err_planet[0] > 5 * err_mspp  # one iteration: seeded by the agent vs N(0, I)
    assert err_planet[0] > 0.02 and err_planet[1] > err_mspp  # planet needs more iterations


def test_shares_are_proportions_of_the_top_k():
    # Agents 0 and 1 sit on the optimum, agent 2 far off: the iteration-0 top K is shared by
    # the two good agents only.
    agents = FixedActors([A_STAR.tolist(), A_STAR.tolist(), [0.9, 0.9]], scale=0.3)
    planner = _planner(agents=agents, optim_steps=3, keep_elites=True)
    planner(_latents((4,)))
    share0 = planner.last_metrics["iter0_top_k_share"]
    share = planner.last_metrics["top_k_share"]
    assert share0.shape == (4, 3)
    torch.testing.assert_close(share0.sum(-1), torch.ones(4))
    torch.testing.assert_close(share.sum(-1), torch.ones(4))
    assert (share0[:, 2] == 0).all() and (share0[:, :2] > 0.2).all()
    assert (share[:, 2] == 0).all()
    # Without elitism the refit Gaussian is the only parent: the final share is iteration 0's.
    plain = _planner(agents=agents, optim_steps=3)
    plain(_latents((2,)))
    torch.testing.assert_close(
        plain.last_metrics["top_k_share"], plain.last_metrics["iter0_top_k_share"]
    )


def test_keep_elites_still_finds_the_optimum():
    agents = FixedActors(GOOD_AND_BAD, scale=0.3)
    planner = _planner(agents=agents, keep_elites=True)
    action = planner(_latents())["action"]
    assert (action - A_STAR).abs().max() < 0.03


def test_batched_problems_are_solved_independently():
    goals = torch.tensor([[[0.1, -0.6], [0.5, 0.5]], [[-0.7, 0.2], [0.0, 0.0]]])  # [2, 2, 2]
    td = TensorDict({"state": torch.zeros(2, 2, 2), "belief": goals}, [2, 2])
    planner = _planner(proposal="gaussian", num_candidates=600, top_k=60)
    out = planner(td)
    optimum = torch.linalg.solve(W, goals.unsqueeze(-1)).squeeze(-1)
    assert out["action"].shape == (2, 2, 2)
    assert (out["action"] - optimum).abs().max() < 0.05
    assert out["planner", "return"].shape == (2, 2, 1)


def test_value_fn_and_discount_shift_the_optimum():
    # H = 1: score = -||W a - g||^2 + d * v(s_1) with v(s) = -4 ||s - g2||^2, so the optimal
    # s_1 is (g + 4 d g2) / (1 + 4 d).
    goal2 = torch.tensor([-0.5, 0.3])

    def value_fn(state, belief):
        return -4 * ((state - goal2) ** 2).sum(-1, keepdim=True)

    for discount in (1.0, 0.5):
        planner = _planner(
            proposal="gaussian", planning_horizon=1, value_fn=value_fn, discount=discount
        )
        action = planner(_latents())["action"]
        s_star = (GOAL + 4 * discount * goal2) / (1 + 4 * discount)
        assert (action - torch.linalg.solve(W, s_star)).abs().max() < 0.02


def test_candidates_and_actions_stay_in_bounds():
    # Far-off agents with wide pre-tanh distributions: unsquashed samples would be ~ +-10.
    model = LinearQuadraticModel(noise_std=0.1)
    agents = FixedActors([[0.99, -0.99], [-0.99, 0.99]], scale=5.0)
    planner = _planner(model, agents=agents)
    td = _latents((8,), goal=torch.tensor([3.0, -3.0]))  # unconstrained optimum (4.5, -3)
    det = planner(td.clone())["action"]
    with set_exploration_type(ExplorationType.RANDOM):
        explore = planner(td.clone())["action"]
    assert model.max_abs_action <= 1.0
    assert explore.abs().max() <= 1.0 and det.abs().max() <= 1.0
    assert (det.abs() > 0.8).all()  # the constrained optimum is the corner (1, -1)


def test_input_tensordict_is_unchanged_and_seed_reproducible():
    agents = FixedActors(GOOD_AND_BAD, scale=0.3)
    planner = _planner(agents=agents, num_candidates=120, top_k=10, optim_steps=3)
    td = _latents((3,))
    before = td.clone()
    torch.manual_seed(7)
    first = planner(td)["action"].clone()
    assert (td["state"] == before["state"]).all() and (td["belief"] == before["belief"]).all()
    assert set(td.keys(True, True)) == set(before.keys(True, True)) | set(planner.out_keys)
    torch.manual_seed(7)
    again = planner(_latents((3,)))["action"]
    torch.manual_seed(8)
    other = planner(_latents((3,)))["action"]
    assert torch.equal(first, again)
    assert not torch.equal(first, other)


def test_exploration_noise_only_while_exploring():
    planner = _planner(
        proposal="gaussian", planning_horizon=2, num_candidates=100, top_k=10, optim_steps=3
    )
    td = _latents((1000,), goal=torch.zeros(2))  # optimum a = 0, away from the bounds
    torch.manual_seed(0)
    det = planner(td.clone())["action"]
    torch.manual_seed(0)  # same search; the exploration noise is drawn last
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(planner(td.clone())["action"], det)
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        explore = planner(td.clone())["action"]
    noise = explore - det
    assert det.abs().max() < 0.6  # so that clipping at +-1 barely matters
    assert noise.mean(0).abs().max() < 0.03
    assert 0.28 < float(noise.std(0).min()) and float(noise.std(0).max()) < 0.32


def test_actor_policy_acts_with_agent_one():
    """Dreamer's acting: agent i = 1's tanh(mean), or a sample plus clipped Gaussian noise."""
    from mspp_torchrl.policy import ActorPolicy

    agents = FixedActors([[0.9, 0.9], [0.3, -0.2], [-0.5, 0.1]], scale=0.5, repeats=(2, 1, 3))
    planner = ActorPolicy(agents, repeat=1)
    assert planner.out_keys == ["action"] and planner.metric_keys == []
    td = planner(_latents((500,)))
    torch.testing.assert_close(td["action"], torch.tensor([0.3, -0.2]).expand(500, 2))
    assert "planner" not in td.keys()
    quiet = ActorPolicy(agents, repeat=1, exploration_noise=0.0)
    with set_exploration_type(ExplorationType.RANDOM):
        sample = quiet(_latents((500,)))["action"]
        noisy = planner(_latents((4000,)))["action"]
    expected = torch.tanh(agents.loc[1] + 0.5 * torch.randn(100_000, 2))
    assert (sample.mean(0) - expected.mean(0)).abs().max() < 0.05
    assert sample.std(0).min() > 0.2
    # Exploring adds N(0, 0.3^2) to the sample and clips (Dreamer-v1's additive exploration).
    reference = (expected + 0.3 * torch.randn_like(expected)).clamp(-1, 1)
    assert (noisy.std(0) - reference.std(0)).abs().max() < 0.03
    assert (noisy.mean(0) - reference.mean(0)).abs().max() < 0.04
    assert noisy.abs().max() <= 1
    # Unbatched latents give the batched action of one row.
    one = planner.plan(torch.zeros(2), GOAL)[0]
    assert one.shape == (2,) and torch.equal(one, td["action"][0])
    with pytest.raises(ValueError, match="repeat=4: the agents' repeats are"):
        ActorPolicy(agents, repeat=4)
    with pytest.raises(ValueError, match="agents=None"):
        ActorPolicy(None)


def test_accepts_an_object_holding_actors():
    actors = PruningActors((1, 2), state_dim=2, belief_dim=2, action_dim=2, hidden=8)
    loss_like = SimpleNamespace(actors=actors, repeats=(1, 2))
    planner = _planner(agents=loss_like, num_candidates=30, top_k=5, optim_steps=2)
    assert planner.actors is actors and planner.n_agents == 2
    out = planner(_latents((2,)))
    assert out["planner", "top_k_share"].shape == (2, 2)


def test_with_rssm_world_model_and_pruning_actors():
    wm = RSSMWorldModel(obs_shape=(5,), action_dim=2, state_dim=4, belief_dim=8,
                        hidden_dim=16, embedding_dim=16)
    actors = PruningActors((1, 2, 3, 4), state_dim=4, belief_dim=8, action_dim=2, hidden=16)
    planner = MSPPPlanner(RSSMWorldModelEnv(wm), agents=actors, num_candidates=101, top_k=10,
                          optim_steps=3, planning_horizon=5)
    assert planner.fused is not None
    assert planner.agent_of_candidate.bincount().tolist() == [26, 25, 25, 25]
    wm.train()
    out = planner(TensorDict({"state": torch.randn(3, 4), "belief": torch.randn(3, 8)}, [3]))
    assert wm.training  # restored after planning in eval mode
    assert out["action"].shape == (3, 2) and not out["action"].requires_grad
    assert torch.isfinite(out["planner", "return"]).all()
    assert (out["planner", "elite_return"] >= out["planner", "return"] - 10).all()
    # Imagination: the planner is a policy of the latent env.
    env = RSSMWorldModelEnv(wm)
    start = TensorDict({"state": torch.randn(2, 4), "belief": torch.randn(2, 8)}, [2])
    traj = env.rollout(3, planner, auto_reset=False, tensordict=env.reset(start))
    assert traj["action"].shape == (2, 3, 2)


@pytest.mark.parametrize("sample", [False, True])
def test_fused_rollout_matches_prior_step(sample):
    wm = RSSMWorldModel(obs_shape=(5,), action_dim=3, state_dim=6, belief_dim=12,
                        hidden_dim=10, embedding_dim=16)
    generic = MSPPPlanner(world_model=wm, proposal="gaussian", fused=False)
    fused = MSPPPlanner(world_model=wm, proposal="gaussian", fused=True)
    assert generic.fused is None and isinstance(fused.fused, FusedRSSM)
    s0, h0 = torch.randn(2, 6), torch.randn(2, 12)
    actions = torch.rand(7, 2, 50, 3) * 2 - 1
    with torch.no_grad():
        torch.manual_seed(3)
        ref = generic.score(s0, h0, actions, sample)
        torch.manual_seed(3)
        got = fused.score(s0, h0, actions, sample)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)


def test_fused_is_not_used_for_overridden_models():
    class Custom(RSSMWorldModel):
        def prior_step(self, state, belief, action, noise=None):
            return super().prior_step(state, belief, action, noise)

    wm = Custom(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4, hidden_dim=8,
                embedding_dim=8)
    assert MSPPPlanner(world_model=wm, proposal="gaussian").fused is None


def _bad_spec_env(spec):
    env = RSSMWorldModelEnv(LinearQuadraticModel())
    env.action_spec = spec
    return env


BAD_INPUTS = [
    (dict(top_k=1300), "top_k"),
    (dict(top_k=1), "top_k"),
    (dict(optim_steps=0), "optim_steps"),
    (dict(planning_horizon=0), "planning_horizon"),
    (dict(num_candidates=2, top_k=2), "num_candidates"),
    (dict(agents=None), "agents"),
    (dict(proposal="cem"), "proposal='cem': choose one of gaussian, broadcast, rollout"),
    (dict(proposal="rollout", agents=None), "agents=None: proposal 'rollout' draws from"),
    (dict(agents=object()), "agents"),
    (dict(exploration_noise=-0.1), "exploration_noise"),
    (dict(min_std=-1.0), "min_std"),
    (dict(min_std=0.5, max_std=0.5), "max_std"),
    (dict(discount=0.0), "discount"),
    # Text (e.g. from a command line) is refused by name, not with a TypeError.
    (dict(min_std="abc"), "min_std='abc': must be a finite number >= 0"),
    (dict(min_std=float("inf")), "min_std=inf: must be a finite number >= 0"),
    (dict(min_std=0.1, max_std="1"), "max_std='1': must be None or be a finite number > "
                                     "min_std=0.1"),
    (dict(exploration_noise="x"), "exploration_noise='x': must be a finite number >= 0"),
    (dict(discount="y"), r"discount='y': must lie in \(0, 1\]"),
    (dict(smoothing="y"), r"smoothing='y': must lie in \(0, 1\]"),
    (dict(value_fn=3), "value_fn"),
    (dict(fused=True), "fused"),
    (dict(env=_bad_spec_env(Unbounded(shape=(2,)))), "action_spec"),
    (dict(env=_bad_spec_env(Categorical(3, shape=(2,)))), "action_spec"),
]


@pytest.mark.parametrize("kwargs, name", BAD_INPUTS, ids=[n for _, n in BAD_INPUTS])
def test_bad_input_names_the_argument(kwargs, name):
    kwargs = dict(kwargs)
    env = kwargs.pop("env", None) or RSSMWorldModelEnv(LinearQuadraticModel())
    kwargs.setdefault("agents", FixedActors(GOOD_AND_BAD, scale=0.1))
    with pytest.raises(ValueError, match=name):
        MSPPPlanner(env, **kwargs)


def test_env_or_world_model_is_required():
    with pytest.raises(ValueError, match="env"):
        MSPPPlanner(proposal="gaussian")
    with pytest.raises(ValueError, match="world_model"):
        MSPPPlanner(RSSMWorldModelEnv(LinearQuadraticModel()), world_model=nn.Linear(2, 2),
                    proposal="gaussian")


def test_fast_elu_matches_elu():
    from mspp_torchrl.world_model.rollout import _fast_elu

    x = torch.cat([torch.randn(10_000) * 5, torch.tensor([0.0, -1e-8, 1e-8, -80.0, 80.0])])
    torch.testing.assert_close(_fast_elu(x.clone()), torch.nn.functional.elu(x),
                               atol=1e-7, rtol=1e-6)


def test_smoothing_blends_the_refit_with_the_previous_distribution():
    """Eq. 29: mu_u = alpha mu_elite + (1 - alpha) mu_{u-1}, from iteration 0's candidates."""
    from mspp_torchrl.planners import GaussianProposal

    torch.manual_seed(0)
    plain = _planner(proposal="gaussian", planning_horizon=2, optim_steps=1, num_candidates=64,
                     top_k=8, smoothing=1.0)
    smooth = _planner(proposal="gaussian", planning_horizon=2, optim_steps=1, num_candidates=64,
                      top_k=8, smoothing=0.25)
    s0, h0 = torch.zeros(1, 2), GOAL.view(1, 2)
    torch.manual_seed(3)
    a_plain, _ = plain.plan(s0, h0)
    torch.manual_seed(3)
    candidates = GaussianProposal()(smooth, s0, h0).actions  # the same first draw
    torch.manual_seed(3)
    a_smooth, _ = smooth.plan(s0, h0)
    # One iteration: the output is the blend of the elite mean (the plain planner's output)
    # and the mean of all 64 candidates, at weight 0.25.
    expected = 0.25 * a_plain + 0.75 * candidates[0, :, :].mean(1)
    assert torch.allclose(a_smooth, expected, atol=1e-6)
    # Still converges to the optimum with more iterations.
    slow = _planner(proposal="gaussian", optim_steps=15, smoothing=0.5)
    assert (slow(_latents())["action"] - A_STAR).abs().max() < 0.05
    with pytest.raises(ValueError, match="smoothing=0.0: must lie in"):
        _planner(proposal="gaussian", smoothing=0.0)


def test_agents_value_fn_reduces_over_agents():
    from mspp_torchrl.objectives import PruningValues
    from mspp_torchrl.planners import agents_value_fn

    torch.manual_seed(0)
    values = PruningValues(3, state_dim=2, belief_dim=2, hidden=8)
    s, h = torch.randn(4, 2), torch.randn(4, 2)
    all_v = values(s, h)  # [3, 4, 1]
    assert torch.allclose(agents_value_fn(values)(s, h), all_v.mean(0))
    assert torch.allclose(agents_value_fn(values, "max")(s, h), all_v.amax(0))
    assert torch.allclose(agents_value_fn(values, "min")(s, h), all_v.amin(0))
    with pytest.raises(ValueError, match="reduce must be one of"):
        agents_value_fn(values, "median")
    with pytest.raises(ValueError, match="PruningValues"):
        agents_value_fn(nn.Linear(2, 2))


def test_rollout_proposals_follow_each_agents_repeat_schedule():
    """proposal="rollout": agent k re-samples every repeats[k] steps; scores match score."""
    torch.manual_seed(0)
    actors = FixedActors([[0.2, -0.3], [-0.5, 0.1]], scale=0.5, repeats=(1, 3))
    planner = _planner(agents=actors, planning_horizon=7, optim_steps=2,
                       num_candidates=8, top_k=2, proposal="rollout", sample_prior=False)
    s0, h0 = torch.zeros(1, 2), GOAL.view(1, 2)
    actions, labels, returns = planner.proposal(planner, s0, h0)  # [H, 1, 8, 2]
    agent = planner.agent_of_candidate
    for j in range(8):
        seq = actions[:, 0, j]
        changes = [t for t in range(1, 7) if not torch.equal(seq[t], seq[t - 1])]
        if int(agent[j]) == 0:
            assert changes == list(range(1, 7))  # repeat 1: a new sample every step
        else:
            assert changes == [3, 6]  # repeat 3: decisions at steps 0, 3, 6 only
    assert torch.equal(labels[0].argmax(-1), agent)
    # The returns computed on the way equal the planner's own scoring of those sequences.
    assert torch.allclose(returns, planner.score(s0, h0, actions, sample=False), atol=1e-5)
    # And a full plan still finds the analytic optimum from these proposals.
    planner = _planner(agents=actors, optim_steps=10, proposal="rollout")
    assert (planner(_latents())["action"] - A_STAR).abs().max() < 0.05
    with pytest.raises(ValueError, match="proposal='sequence': choose one of"):
        _planner(agents=actors, proposal="sequence")


def test_planner_on_a_real_env_names_the_missing_latent_and_the_wrapper():
    from mspp_torchrl.envs import make_env

    wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=4, belief_dim=8,
                        hidden_dim=16, embedding_dim=16)
    planner = MSPPPlanner(world_model=wm, proposal="gaussian", planning_horizon=3,
                          optim_steps=2, num_candidates=16, top_k=4)
    env = make_env("dmc:cartpole-balance", seed=0)
    keys = sorted(str(k) for k in env.reset().keys())
    expected = (f"MSPPPlanner: 'state' is missing from the tensordict (keys: {keys}): it plans "
                "from the latents state/belief; on a real env wrap it with "
                "make_real_world_policy(world_model, planner), which filters them from the "
                "observations")
    with pytest.raises(KeyError) as err:
        env.rollout(3, planner)
    assert err.value.args[0] == expected
    with pytest.raises(KeyError) as err:
        planner.planning(env.reset())
    assert err.value.args[0] == expected
    # Only the belief missing: it is the one named.
    td = TensorDict({"state": torch.zeros(2, 4)}, [2])
    with pytest.raises(KeyError, match=r"^\"?MSPPPlanner: 'belief' is missing"):
        planner(td)
    env.close()
