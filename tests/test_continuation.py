"""The continuation head (``continue_head=True``, DreamerV2's discount predictor): its loss, the
weighting of planned and imagined returns by it, the fast paths against the plain ones, and a
model without it unchanged."""

import pytest
import torch
from tensordict import TensorDict

from mspp_torchrl.config import make_config
from mspp_torchrl.functional import lambda_return
from mspp_torchrl.objectives import PruningActorsLoss
from mspp_torchrl.planners import MSPPPlanner
from mspp_torchrl.runs import build_run
from mspp_torchrl.world_model import RSSMWorldModel, WorldModelLoss
from mspp_torchrl.world_model.rollout import FusedRSSM, PriorStep, repeat_rows, rollout


def _model(continue_head: bool = True, seed: int = 0) -> RSSMWorldModel:
    torch.manual_seed(seed)
    return RSSMWorldModel(obs_shape=(4,), action_dim=2, state_dim=3, belief_dim=6,
                          hidden_dim=16, embedding_dim=8, continue_head=continue_head)


def _force_continuation(wm: RSSMWorldModel, logit: float) -> None:
    """Makes the head output ``sigmoid(logit)`` everywhere (exactly 1 or 0 at +-1e4)."""
    last = wm.continue_head.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(logit)


def test_a_model_without_the_head_is_the_papers_and_the_head_changes_no_other_parameter():
    plain, with_head = _model(False), _model(True)
    assert plain.continue_head is None and plain.continuation(torch.zeros(2, 3),
                                                               torch.zeros(2, 6)) is None
    extra = set(with_head.state_dict()) - set(plain.state_dict())
    assert extra and all(k.startswith("continue_head.") for k in extra)
    for key, value in plain.state_dict().items():  # built last: the same draws for the rest
        assert torch.equal(value, with_head.state_dict()[key]), key
    with pytest.raises(ValueError, match="continue_head must be a bool, got 'yes'"):
        RSSMWorldModel(obs_shape=(4,), action_dim=2, continue_head="yes")


def _batch(terminated: torch.Tensor) -> TensorDict:
    b, seq = terminated.shape
    return TensorDict({
        "observation": torch.randn(b, seq, 4), "action": torch.rand(b, seq, 2) * 2 - 1,
        "next": {"observation": torch.randn(b, seq, 4), "reward": torch.randn(b, seq, 1),
                 "terminated": terminated.unsqueeze(-1),
                 "truncated": torch.ones(b, seq, 1, dtype=torch.bool)},
    }, [b, seq])


def test_continue_loss_is_the_bernoulli_nll_of_one_minus_terminated():
    wm = _model()
    terminated = torch.zeros(3, 5, dtype=torch.bool)
    terminated[1, 4] = True
    batch = _batch(terminated)
    losses = WorldModelLoss(wm, continue_scale=2.0)(batch)
    # By hand from the posterior latents the loss wrote: -log p(c) with c = 1 - terminated
    # (truncated, a time-limit end, is not read).
    p = wm.continuation(batch["next", "state"], batch["next", "belief"]).detach()[..., 0]
    c = (~terminated).float()
    nll = -(c * p.log() + (1 - c) * (1 - p).log()).mean()
    assert torch.allclose(losses["loss_model_continue"].detach(), 2.0 * nll, atol=1e-6)
    # The paper's model has no such term and reads no terminated flag.
    plain = WorldModelLoss(_model(False))(_batch(terminated).exclude(("next", "terminated")))
    assert "loss_model_continue" not in plain.keys()
    with pytest.raises(KeyError, match="terminated"):
        WorldModelLoss(wm)(batch.exclude(("next", "terminated")))
    with pytest.raises(ValueError, match="continue_scale=0.0"):
        WorldModelLoss(wm, continue_scale=0.0)


def test_the_head_learns_which_latents_end_the_episode():
    # A tiny problem: the episode ends exactly when the next observation's first entry is
    # positive. 300 Adam steps on the world-model loss must predict it on fresh data.
    wm = _model()
    loss_fn = WorldModelLoss(wm)
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)

    def batch():
        td = _batch(torch.zeros(16, 8, dtype=torch.bool))
        td["next", "terminated"] = td["next", "observation"][..., :1] > 0
        return td

    for _ in range(300):
        losses = loss_fn(batch())
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()
    test = batch()
    loss_fn(test)
    with torch.no_grad():
        p = wm.continuation(test["next", "state"], test["next", "belief"])
    accuracy = ((p < 0.5) == test["next", "terminated"]).float().mean()
    assert accuracy > 0.9, float(accuracy)


def _hand_step(rewards, conts):
    """A step that ignores the latents and returns the given rewards and continuations."""
    calls = iter(range(len(rewards)))

    def step(state, belief, action):
        t = next(calls)
        return state, belief, rewards[t], conts[t]

    return step


def test_rollout_weighs_each_reward_by_the_chance_the_episode_still_runs():
    rows = 2
    rewards = [torch.tensor([1.0, 1.0]), torch.tensor([2.0, 2.0]), torch.tensor([3.0, 3.0])]
    conts = [torch.tensor([0.5, 1.0]), torch.tensor([0.5, 0.0]), torch.tensor([1.0, 1.0])]
    s, h, a = torch.zeros(rows, 1), torch.zeros(rows, 1), torch.zeros(3, rows, 1)
    total, _, _ = rollout(_hand_step(rewards, conts), s, h, 3, a, discount=0.5,
                          value_fn=lambda s, h: torch.full((rows, 1), 8.0))
    # Row 0: 1 + 0.5 * 0.5 * 2 + 0.25 * 0.25 * 3 + 0.125 * 0.25 * 8 = 1.6875 + 0.25;
    # row 1: 1 + 0.5 * 2 (the episode ends at s_2: its reward counts, nothing after it).
    assert torch.allclose(total, torch.tensor([1.9375, 2.0]))
    # Continuations of 1 give the plain discounted sum.
    ones = [torch.ones(rows)] * 3
    total, _, _ = rollout(_hand_step(rewards, ones), s, h, 3, a, discount=0.5)
    assert torch.allclose(total, torch.tensor([2.75, 2.75]))


def test_in_bf16_the_fused_and_plain_rollouts_agree_with_a_continuation_head():
    # The continuation stays float32 under autocast (bf16 resolves 0.9975 only to 0.9961).
    wm = _model()
    with torch.no_grad():
        wm.continue_head.net[-1].bias.fill_(6.0)  # c near 0.9975: bf16's coarsest region
    s0, h0, actions = torch.randn(4, 3), torch.randn(4, 6), torch.rand(15, 4, 2) * 2 - 1
    value_fn = lambda s, h: torch.full((s.shape[0], 1), 100.0)  # noqa: E731
    fast = rollout(FusedRSSM(wm, precision="bf16").step_fn(sample=False), s0, h0, 15,
                   actions, value_fn=value_fn)[0]
    plain = rollout(PriorStep(wm, precision="bf16").step_fn(sample=False), s0, h0, 15,
                    actions, value_fn=value_fn)[0]
    full = rollout(PriorStep(wm).step_fn(sample=False), s0, h0, 15, actions,
                   value_fn=value_fn)[0]
    assert (fast - plain).abs().max() < 0.3 and (fast - full).abs().max() < 0.3


@pytest.mark.parametrize("sample", [False, True])
def test_the_fused_rollout_equals_the_models_own_steps_with_a_continuation_head(sample):
    wm = _model()
    s0, h0 = torch.randn(4, 3), torch.randn(4, 6)
    actions = torch.rand(5, 4, 2) * 2 - 1
    value_fn = lambda s, h: (s.sum(-1, keepdim=True) + h.mean(-1, keepdim=True))  # noqa: E731
    fused = FusedRSSM.from_world_model(wm)
    assert fused is not None
    torch.manual_seed(3)
    fast, sf, hf = rollout(fused.step_fn(sample=sample), s0, h0, 5, actions, discount=0.9,
                           value_fn=value_fn)
    torch.manual_seed(3)
    ref, sr, hr = rollout(PriorStep(wm).step_fn(sample=sample), s0, h0, 5, actions,
                          discount=0.9, value_fn=value_fn)
    assert torch.allclose(fast, ref, atol=1e-5) and torch.allclose(sf, sr, atol=1e-5)
    # And both equal the plain loop over prior_step, reward and continuation.
    torch.manual_seed(3)
    state, belief, alive, total = s0, h0, torch.ones(4), torch.zeros(4)
    for t in range(5):
        noise = None if sample else torch.zeros_like(state)
        with torch.no_grad():
            _, _, state, belief = wm.prior_step(state, belief, actions[t], noise)
            total += 0.9**t * alive * wm.reward(state, belief)[:, 0]
            alive = alive * wm.continuation(state, belief)[:, 0]
    total += 0.9**5 * alive * value_fn(state, belief)[:, 0].detach()
    assert torch.allclose(ref, total, atol=1e-5)


@pytest.mark.parametrize("fused", [True, False])
def test_planner_scores_weigh_rewards_and_terminal_value_by_the_continuations(fused):
    wm = _model()
    _force_continuation(wm, 0.0)  # c = 1/2 after every latent
    value_fn = lambda s, h: 10.0 + s[..., :1]  # noqa: E731
    planner = MSPPPlanner(world_model=wm, proposal="gaussian", planning_horizon=3,
                          optim_steps=1, num_candidates=4, top_k=2, sample_prior=False,
                          discount=0.9, value_fn=value_fn, fused=fused)
    s0, h0 = torch.randn(2, 3), torch.randn(2, 6)
    actions = torch.rand(3, 2, 4, 2) * 2 - 1
    state, belief = repeat_rows(s0, 4), repeat_rows(h0, 4)
    want = torch.zeros(8)
    with torch.no_grad():
        for t in range(3):
            _, _, state, belief = wm.prior_step(state, belief, actions[t].reshape(8, 2),
                                                torch.zeros(8, 3))
            want += 0.9**t * 0.5**t * wm.reward(state, belief)[:, 0]
        want += 0.9**3 * 0.5**3 * value_fn(state, belief)[:, 0]
    got = planner.score(s0, h0, actions, sample=False).reshape(-1)
    assert torch.allclose(got, want, atol=1e-5)


def test_planner_scores_stop_at_a_predicted_end():
    wm = _model()
    planner = MSPPPlanner(world_model=wm, proposal="gaussian", planning_horizon=4,
                          optim_steps=1, num_candidates=6, top_k=2, sample_prior=False)
    s0, h0 = torch.randn(2, 3), torch.randn(2, 6)
    actions = torch.rand(4, 2, 6, 2) * 2 - 1
    _force_continuation(wm, -1e4)  # every latent ends the episode: only r_1 counts
    first, _, _ = rollout(PriorStep(wm).step_fn(sample=False), repeat_rows(s0, 6),
                          repeat_rows(h0, 6), 1, actions.reshape(4, 12, 2))
    assert torch.allclose(planner.score(s0, h0, actions, sample=False).reshape(-1), first)
    _force_continuation(wm, 1e4)  # c = 1: the paper's plain sum
    plain = rollout(PriorStep(wm).step_fn(sample=False), repeat_rows(s0, 6),
                    repeat_rows(h0, 6), 4, actions.reshape(4, 12, 2))[0]
    assert torch.allclose(planner.score(s0, h0, actions, sample=False).reshape(-1), plain)


def test_imagined_losses_weigh_steps_by_the_chance_the_episode_still_runs():
    wm = _model()
    torch.manual_seed(1)
    loss_fn = PruningActorsLoss(wm, repeats=(1, 2), horizon=4, actor_hidden=16,
                                value_hidden=16, init_std=1.0)
    assert "imagined_alive_2" in loss_fn.out_keys
    start = TensorDict({"state": torch.randn(5, 3), "belief": torch.randn(5, 6)}, [5])
    noise = dict(action_noise=torch.randn(2, 5, 4, 2), prior_noise=torch.randn(2, 5, 4, 3))

    def imagine():
        return loss_fn.imagine(start["state"], start["belief"], **noise)

    # c = 1 everywhere: the losses of the paper's model (no head) with the same draws.
    _force_continuation(wm, 1e4)
    with_ones = loss_fn.losses(imagine())
    head, wm.continue_head = wm.continue_head, None
    plain = loss_fn.losses(imagine())
    wm.continue_head = head
    assert set(with_ones.keys()) - set(plain.keys()) == {"imagined_alive_1", "imagined_alive_2"}
    assert float(with_ones["imagined_alive_1"]) == 1.0
    for key in plain.keys():
        assert torch.allclose(with_ones[key], plain[key], rtol=1e-5, atol=1e-6), key
    # c = 1/2 everywhere (logit 0): step tau weighs c(s_0) ... c(s_tau) = 2^-(tau + 1), a
    # cumulative product (not the step's own c), and the targets discount by gamma / 2.
    _force_continuation(wm, 0.0)
    imagination = imagine()
    assert imagination.continuation.shape == (2, 5, 5, 1)  # c(s_0) .. c(s_4)
    out = loss_fn.losses(imagination)
    assert set(out.keys()) == set(loss_fn.out_keys)
    target = lambda_return(imagination.reward, imagination.next_value,
                           gamma=loss_fn.gamma / 2, lmbda=loss_fn.lmbda)
    alive = torch.tensor([0.5, 0.25, 0.125, 0.0625]).view(1, 1, 4, 1)
    for k, i in enumerate((1, 2)):
        assert torch.allclose(out[f"imagined_return_{i}"], target[k, :, 0].mean(), atol=1e-5)
        assert torch.allclose(out[f"loss_actor_{i}"], -(alive[0] * target[k]).mean(),
                              atol=1e-5)
        value_loss = 0.5 * (imagination.value[k] - target[k]).pow(2)
        assert torch.allclose(out[f"loss_value_{i}"], (alive[0] * value_loss).mean(), atol=1e-5)
        assert torch.allclose(out[f"imagined_alive_{i}"], torch.tensor(0.5**5))
    # c = 0 everywhere: a start latent that is terminal teaches nothing; V_lambda(s_0) = r_0.
    _force_continuation(wm, -1e4)
    imagination = imagine()
    out = loss_fn.losses(imagination)
    for k, i in enumerate((1, 2)):
        assert torch.allclose(out[f"imagined_return_{i}"], imagination.reward[k, :, 0].mean(),
                              atol=1e-6)
        assert float(out[f"loss_actor_{i}"]) == 0.0 and float(out[f"loss_value_{i}"]) == 0.0
        assert float(out[f"imagined_alive_{i}"]) == 0.0


def test_lambda_return_with_continuations_is_eq_17_with_a_per_step_discount():
    # Eq. 17 written out: V_t = (1 - l) sum_{n<T-t} l^(n-1) G^n_t + l^(T-t-1) G^(T-t)_t, with
    # the n-step return G^n_t = sum_{k<n} D_{t,k} r_{t+k} + D_{t,n} v(s_{t+n}) and the
    # discount D_{t,k} = prod_{j<k} gamma c(s_{t+j+1}) (c(s_{t+j+1}) = continuation[t + j]).
    torch.manual_seed(0)
    horizon, gamma, lmbda = 5, 0.9, 0.7
    r, v = torch.randn(horizon, 1, dtype=torch.float64), torch.randn(horizon, 1,
                                                                   dtype=torch.float64)
    c = torch.rand(horizon, 1, dtype=torch.float64)
    got = lambda_return(r, v, gamma=gamma, lmbda=lmbda, continuation=c)

    def discount(t, k):
        return torch.prod(gamma * c[t:t + k]) if k else torch.tensor(1.0, dtype=torch.float64)

    def g(t, n):
        rewards = sum(discount(t, k) * r[t + k, 0] for k in range(n))
        return rewards + discount(t, n) * v[t + n - 1, 0]  # v[i] is v(s_{i+1})

    for t in range(horizon):
        steps = horizon - t
        want = (1 - lmbda) * sum(lmbda ** (n - 1) * g(t, n) for n in range(1, steps))
        want = want + lmbda ** (steps - 1) * g(t, steps)
        assert torch.allclose(got[t, 0], want), t


def test_lambda_return_with_continuations_of_one_is_the_plain_one_and_checks_shapes():
    r, v = torch.randn(3, 6, 1), torch.randn(3, 6, 1)
    plain = lambda_return(r, v, gamma=0.9, lmbda=0.7)
    ones = lambda_return(r, v, gamma=0.9, lmbda=0.7, continuation=torch.ones(3, 6, 1))
    assert torch.allclose(plain, ones, atol=1e-6)
    with pytest.raises(ValueError, match=r"continuation must have the shape of reward"):
        lambda_return(r, v, gamma=0.9, lmbda=0.7, continuation=torch.ones(3, 5, 1))


def test_the_config_field_builds_the_head_into_every_algorithms_world_model():
    for algo in ("mspp", "dreamer", "planet"):
        run = build_run(make_config("debug", env="gym:Hopper-v5", algo=algo,
                                    continue_head=True), envs=False, device="cpu")
        assert run.world_model.continue_head is not None, algo
        if algo != "dreamer":  # the planners keep the fused rollout
            assert run.planner.fused is not None, algo
    run = build_run(make_config("debug"), envs=False, device="cpu")
    assert run.world_model.continue_head is None
