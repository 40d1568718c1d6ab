"""PruningActorsLoss: isolation, frozen world model, Theorem 2, fast == reference, learning."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs import StepCounter, TransformedEnv

from mspp_torchrl.functional import lambda_return
from mspp_torchrl.objectives import PruningActorsLoss
from mspp_torchrl.transforms import ActionRepeat
from mspp_torchrl.world_model import RSSMWorldModel, RSSMWorldModelEnv

REPEATS = (1, 2, 3, 4)
H = 7


@pytest.fixture()
def world_model():
    torch.manual_seed(0)
    return RSSMWorldModel(obs_shape=(4,), action_dim=2, state_dim=3, belief_dim=6,
                          hidden_dim=16, embedding_dim=8)


@pytest.fixture()
def loss_fn(world_model):
    torch.manual_seed(1)
    return PruningActorsLoss(world_model, repeats=REPEATS, horizon=H, actor_hidden=16,
                             value_hidden=16, init_std=1.0)


def start_td(n=5):
    return TensorDict({"state": torch.randn(n, 3), "belief": torch.randn(n, 6)}, [n])


def _agent_grad_norms(module, n):
    """[n] gradient norm of each agent's slice of a stacked module."""
    sq = torch.zeros(n)
    for p in module.parameters():
        if p.grad is not None:
            sq += p.grad.reshape(n, -1).pow(2).sum(-1)
    return sq.sqrt()


def test_output_keys_and_metrics_are_detached(loss_fn):
    out = loss_fn(start_td())
    for r in REPEATS:
        for name in ("loss_actor", "loss_value"):
            assert out[f"{name}_{r}"].requires_grad
        for name in ("imagined_return", "entropy"):
            assert not out[f"{name}_{r}"].requires_grad
    assert out.batch_size == torch.Size([])


@pytest.mark.parametrize("k", range(len(REPEATS)))
def test_gradient_of_agent_k_reaches_only_agent_k(loss_fn, k):
    out = loss_fn(start_td())
    r = REPEATS[k]
    out[f"loss_actor_{r}"].backward(retain_graph=True)
    actor_norms = _agent_grad_norms(loss_fn.actors, len(REPEATS))
    assert actor_norms[k] > 0
    assert torch.count_nonzero(actor_norms) == 1
    assert all(p.grad is None or not p.grad.any() for p in loss_fn.values.parameters())
    loss_fn.zero_grad()
    out[f"loss_value_{r}"].backward()
    value_norms = _agent_grad_norms(loss_fn.values, len(REPEATS))
    assert value_norms[k] > 0 and torch.count_nonzero(value_norms) == 1
    assert all(p.grad is None or not p.grad.any() for p in loss_fn.actors.parameters())


def test_world_model_gets_no_gradient_and_is_not_changed(loss_fn, world_model):
    before = {k: v.clone() for k, v in world_model.state_dict().items()}
    optim = torch.optim.Adam(loss_fn.parameters(), lr=1e-2)
    for _ in range(3):
        out = loss_fn(start_td())
        optim.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        optim.step()
    assert all(p.grad is None for p in world_model.parameters())
    for k, v in world_model.state_dict().items():
        assert torch.equal(v, before[k]), k
    # The world model is not part of the loss's parameters: optimisers never see it.
    wm_ids = {id(p) for p in world_model.parameters()}
    assert not wm_ids & {id(p) for p in loss_fn.parameters()}


def test_leapfrog_gradient_only_at_decision_steps(loss_fn):
    """Theorem 2: the actor's sample enters only at decision steps; a repeated action is the
    decision-step action, so the noise of non-decision steps gets exactly zero gradient while
    every decision step gets a gradient (including the contributions of its repeats)."""
    n, num = len(REPEATS), 5
    td = start_td(num)
    action_noise = torch.randn(n, num, H, 2, requires_grad=True)
    imag = loss_fn.imagine(td["state"], td["belief"], action_noise=action_noise)
    out = loss_fn.losses(imag)
    sum(out[f"loss_actor_{r}"] for r in REPEATS).backward()
    grad_per_step = action_noise.grad.abs().sum(dim=(1, 3))  # [n, H]
    for k, r in enumerate(REPEATS):
        for tau in range(H):
            if tau % r == 0:
                assert grad_per_step[k, tau] > 0, (r, tau)
            else:
                assert grad_per_step[k, tau] == 0, (r, tau)
        # Actions are constant within each block of r steps (Eq. 19).
        for tau in range(H):
            if tau % r:
                assert torch.equal(imag.action[k, :, tau], imag.action[k, :, tau - 1])


def test_decision_mask_matches_schedule(loss_fn):
    expected = torch.tensor([[tau % r == 0 for tau in range(H)] for r in REPEATS])
    assert torch.equal(loss_fn.decision, expected)


class _AgentActor(TensorDictModuleBase):
    """Agent k's actor as a TensorDict policy, reading the step's noise by step_count."""

    def __init__(self, loss_fn, k, action_noise):
        super().__init__()
        self.loss_fn, self.k, self.noise = loss_fn, k, action_noise
        self.in_keys, self.out_keys = ["state", "belief", "step_count"], ["action"]

    def forward(self, td):
        tau = int(td["step_count"][0])
        loc, scale = self.loss_fn.actors(td["state"], td["belief"])
        td.set("action", torch.tanh(loc[self.k] + scale[self.k] * self.noise[self.k, :, tau]))
        return td


class _PriorNoise(TensorDictModuleBase):
    def __init__(self, k, prior_noise):
        super().__init__()
        self.k, self.noise = k, prior_noise
        self.in_keys, self.out_keys = ["step_count"], ["prior_noise"]

    def forward(self, td):
        td.set("prior_noise", self.noise[self.k, :, int(td["step_count"][0])])
        return td


def test_fast_path_equals_reference_env_rollout(loss_fn, world_model):
    """One batched imagination == per-agent RSSMWorldModelEnv.rollout with ActionRepeat."""
    n, num = len(REPEATS), 6
    td = start_td(num)
    action_noise = torch.randn(n, num, H, 2)
    prior_noise = torch.randn(n, num, H, 3)
    fast = loss_fn.losses(
        loss_fn.imagine(td["state"], td["belief"], action_noise=action_noise,
                        prior_noise=prior_noise)
    )
    env = TransformedEnv(RSSMWorldModelEnv(world_model, noise_key="prior_noise"), StepCounter())
    for k, r in enumerate(REPEATS):
        policy = TensorDictSequential(
            ActionRepeat(_AgentActor(loss_fn, k, action_noise), r), _PriorNoise(k, prior_noise)
        )
        traj = env.rollout(H, policy, auto_reset=False, tensordict=env.reset(td.clone()))
        reward = traj["next", "reward"]
        next_value = loss_fn.values(traj["next", "state"], traj["next", "belief"])[k]
        target = lambda_return(reward, next_value, gamma=loss_fn.gamma, lmbda=loss_fn.lmbda)
        value = loss_fn.values(traj["state"], traj["belief"])[k]
        torch.testing.assert_close(fast[f"loss_actor_{r}"], -target.mean())
        torch.testing.assert_close(
            fast[f"loss_value_{r}"], (0.5 * (value - target.detach()).pow(2)).mean()
        )
        torch.testing.assert_close(fast[f"imagined_return_{r}"], target[:, 0].mean())


def test_per_agent_gradient_clipping(loss_fn):
    out = loss_fn(start_td())
    (100.0 * sum(v for k, v in out.items() if k.startswith("loss_"))).backward()
    before = _agent_grad_norms(loss_fn.actors, len(REPEATS))
    norms = loss_fn.clip_grad_norm_(max_norm=0.5)
    torch.testing.assert_close(norms[0], before)
    after = _agent_grad_norms(loss_fn.actors, len(REPEATS))
    expected = torch.minimum(before, torch.full_like(before, 0.5))
    torch.testing.assert_close(after, expected, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(repeats=(1, 1)), r"^repeats=\(1, 1\): .*duplicates"),
        (dict(repeats=(0, 2)), r"^repeats=\(0, 2\): "),
        (dict(repeats=()), r"^repeats=\(\): "),
        (dict(horizon=0), r"^horizon=0: must be an integer >= 1$"),
        (dict(gamma=1.2), r"^gamma=1\.2: must lie in \[0, 1\]$"),
        (dict(lmbda=-0.5), r"^lmbda=-0\.5: must lie in \[0, 1\]$"),
        (dict(init_std=1.0, min_std=2.0), r"^min_std=2\.0: must lie in \[0, init_std=1\.0\)$"),
        (dict(actor_hidden=0), r"^actor_hidden=0: must be an integer >= 1$"),
        (dict(mean_scale=float("nan")), r"^mean_scale=nan: must be a finite number > 0$"),
        (dict(entropy_coef=-1.0), r"^entropy_coef=-1\.0: must be a finite number >= 0$"),
    ],
)
def test_bad_arguments_are_named(world_model, kwargs, match):
    with pytest.raises(ValueError, match=match):
        PruningActorsLoss(world_model, **kwargs)


def test_set_keys_reads_renamed_latents(loss_fn):
    td = start_td()
    torch.manual_seed(5)
    default = loss_fn(td.clone())
    renamed = td.clone()
    renamed.rename_key_("state", "post_state")
    renamed.rename_key_("belief", ("next", "belief"))  # a nested key too
    # Decoys under the default names: the renamed loss must not read them.
    renamed.set("state", torch.full_like(td["state"], 9.0))
    loss_fn.set_keys(state="post_state", belief=("next", "belief"))
    assert loss_fn.tensor_keys.state == "post_state"
    assert loss_fn.tensor_keys.belief == ("next", "belief")
    torch.manual_seed(5)
    out = loss_fn(renamed)
    assert set(out.keys()) == set(default.keys())
    for key in default.keys():  # same latents, same noise: identical values
        assert torch.equal(out[key], default[key]), key


class ToyLatentModel(nn.Module):
    """Known optimum: the state integrates the action (s' = s + 0.3 a, clipped) and the reward
    is -(s - 0.8)^2 per dim, so the best action drives the state to 0.8 and holds it there."""

    state_dim, belief_dim, action_dim = 2, 1, 2

    def __init__(self):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(()))

    def prior_step(self, state, belief, action, noise=None):
        nxt = (state + 0.3 * action).clamp(-2, 2)
        return nxt, torch.ones_like(nxt), nxt, belief

    def reward(self, state, belief):
        return -(state - 0.8).pow(2).sum(-1, keepdim=True)


@pytest.mark.slow
def test_every_agent_learns_on_a_toy_latent_problem():
    torch.manual_seed(0)
    model = ToyLatentModel()
    loss_fn = PruningActorsLoss(model, repeats=REPEATS, horizon=10, actor_hidden=32,
                                value_hidden=32, actor_layers=2, value_layers=2, init_std=1.0)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=5e-3)
    start = TensorDict({"state": torch.zeros(64, 2) - 0.5, "belief": torch.zeros(64, 1)}, [64])
    returns = []
    for _ in range(150):
        out = loss_fn(start)
        optim.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        loss_fn.clip_grad_norm_(100.0)
        optim.step()
        returns.append(torch.stack([out[f"imagined_return_{r}"] for r in REPEATS]))
    returns = torch.stack(returns)
    first, last = returns[:10].mean(0), returns[-10:].mean(0)
    # Every agent's imagined return rises by at least 40% of its initial regret.
    assert (last - first > 0.4 * first.abs()).all(), (first, last)


def test_actor_subset_equals_the_full_stacked_call():
    # PruningActors(agents=idx) runs only the selected agents' networks (used by the examples
    # and the benchmark's gather variant): it must equal the full call restricted to idx.
    from mspp_torchrl.objectives import PruningActors

    actors = PruningActors(REPEATS, state_dim=3, belief_dim=6, action_dim=2, hidden=8)
    s, h = torch.randn(len(REPEATS), 5, 3), torch.randn(len(REPEATS), 5, 6)
    idx = torch.tensor([0, 2])
    loc_all, scale_all = actors(s, h, agent_dim=True)
    loc, scale = actors(s[idx], h[idx], agent_dim=True, agents=idx)
    torch.testing.assert_close(loc, loc_all[idx])
    torch.testing.assert_close(scale, scale_all[idx])


def test_in_keys_follow_set_keys_and_missing_or_wrong_inputs_are_named(loss_fn):
    assert loss_fn.in_keys == ["state", "belief"]
    assert "loss_actor_1" in loss_fn.out_keys and "action_saturated_3" in loss_fn.out_keys
    loss_fn.set_keys(state=("post", "s"))
    assert loss_fn.in_keys == [("post", "s"), "belief"]
    td = TensorDict({"belief": torch.zeros(4, 6)}, [4])
    with pytest.raises(KeyError, match=r"no state entry \('post', 's'\).*set_keys\(state="):
        loss_fn(td)
    td.set(("post", "s"), torch.zeros(4, 5))  # state_dim is 3
    with pytest.raises(ValueError, match=r"state \('post', 's'\) must end in .*state_dim=3"):
        loss_fn(td)
    mismatched = TensorDict({}, [])
    mismatched.set(("post", "s"), torch.zeros(2, 3))
    mismatched.set("belief", torch.zeros(5, 6))
    with pytest.raises(ValueError, match="share their batch shape"):
        loss_fn(mismatched)


def test_value_estimator_is_td_lambda_and_says_so(loss_fn):
    from torchrl.objectives.utils import ValueEstimators

    assert loss_fn.make_value_estimator(ValueEstimators.TDLambda, gamma=0.9, lmbda=0.5) is loss_fn
    assert (loss_fn.gamma, loss_fn.lmbda) == (0.9, 0.5)
    with pytest.raises(ValueError, match="always TD\\(lambda\\)"):
        loss_fn.make_value_estimator(ValueEstimators.TD0)
    with pytest.raises(ValueError, match="value_network=None: only gamma and lmbda"):
        loss_fn.make_value_estimator(value_network=None)


def test_squashed_entropy_matches_a_monte_carlo_estimate():
    from mspp_torchrl.objectives import squashed_entropy

    torch.manual_seed(0)
    loc, scale = torch.tensor([0.3, -1.0]), torch.tensor([0.5, 1.5])
    eps = torch.randn(200_000, 2)
    u = loc + scale * eps
    a = torch.tanh(u)
    # log q(a) = log N(u) - log(1 - tanh(u)^2); the entropy is -E[log q(a)].
    normal = torch.distributions.Normal(loc, scale)
    log_q = normal.log_prob(u) - torch.log1p(-a.pow(2) + 1e-12)
    expected = -log_q.sum(-1).mean()
    got = squashed_entropy(loc.expand_as(u), scale.expand_as(u), u).mean()
    assert float(got) == pytest.approx(float(expected), abs=2e-2)


def test_entropy_bonus_and_health_metrics(world_model):
    torch.manual_seed(0)
    plain = PruningActorsLoss(world_model, repeats=(1, 2), horizon=4, actor_hidden=16,
                              value_hidden=16, init_std=1.0)
    bonus = PruningActorsLoss(world_model, repeats=(1, 2), horizon=4, actor_hidden=16,
                              value_hidden=16, init_std=1.0, entropy_coef=0.5)
    bonus.load_state_dict(plain.state_dict())
    td = start_td(6)
    noise = dict(action_noise=torch.randn(2, 6, 4, 2), prior_noise=torch.randn(2, 6, 4, 3))
    im_plain = plain.imagine(td["state"], td["belief"], **noise)
    im_bonus = bonus.imagine(td["state"], td["belief"], **noise)
    a, b = plain.losses(im_plain), bonus.losses(im_bonus)
    for r in (1, 2):
        # The bonus subtracts entropy_coef * entropy from the actor loss, nothing else.
        assert float(b[f"loss_actor_{r}"]) == pytest.approx(
            float(a[f"loss_actor_{r}"]) - 0.5 * float(a[f"entropy_{r}"]), abs=1e-5)
        assert float(b[f"loss_value_{r}"]) == pytest.approx(float(a[f"loss_value_{r}"]))
    # The entropy's gradient reaches the actors only with the bonus.
    assert im_bonus.entropy.requires_grad and not im_plain.entropy.requires_grad
    # Health: at decision steps, pre-tanh loc/std means, |a| and the saturated share.
    loc, scale = plain.actors(td["state"], td["belief"])
    u = loc + scale * noise["action_noise"][:, :, 0]
    assert float(a["actor_std_1"]) > 0 and 0 <= float(a["action_saturated_2"]) <= 1
    first = im_plain.health[:, 0]  # agent i = 1 decides at every step; step 0 is from td
    assert first.shape == (4,)
    # Agent i = 2 decides at steps 0 and 2 only: its |a| mean is over those two steps.
    steps = [0, 2]
    expected = torch.stack([im_plain.action[1, :, t].abs().mean() for t in steps]).mean()
    assert float(a["action_abs_2"]) == pytest.approx(float(expected), rel=1e-5)
    assert float(torch.tanh(u[0]).abs().mean()) == pytest.approx(
        float(im_plain.action[0, :, 0].abs().mean()), rel=1e-5)


def test_return_normalisation_divides_by_the_percentile_range(world_model):
    torch.manual_seed(0)
    loss = PruningActorsLoss(world_model, repeats=(1,), horizon=3, actor_hidden=8,
                             value_hidden=8, return_norm=True, return_decay=0.5)
    td = start_td(5)
    im = loss.imagine(td["state"], td["belief"])
    target = lambda_return(im.reward, im.next_value, gamma=loss.gamma, lmbda=loss.lmbda)
    flat = target.detach().reshape(-1)
    spread = float(flat.quantile(0.95) - flat.quantile(0.05))
    out = loss.losses(im)
    # First call: S is the spread itself; the objective is divided by max(1, S).
    assert float(loss.return_scale[0]) == pytest.approx(spread, rel=1e-5)
    assert float(out["loss_actor_1"]) == pytest.approx(
        -float(target.mean()) / max(1.0, spread), rel=1e-5)
    # Second call: S <- 0.5 S + 0.5 spread (an EMA); in eval mode S is not updated.
    loss.losses(im)
    assert float(loss.return_scale[0]) == pytest.approx(spread, rel=1e-5)
    loss.eval()
    loss.return_scale.fill_(2.0)
    loss.losses(im)
    assert float(loss.return_scale[0]) == 2.0
    assert "return_scale" in loss.state_dict()  # resumed runs continue with it


class _AllActorsLoss(PruningActorsLoss):
    """``imagine`` as it was before only the deciding actors ran: every actor at every step,
    the outputs of the agents that repeat discarded with ``torch.where``."""

    def imagine(self, state, belief, *, action_noise=None, prior_noise=None):
        from torchrl.objectives.utils import hold_out_net

        from mspp_torchrl.objectives import Imagination, squashed_entropy
        from mspp_torchrl.objectives.pruning import SATURATION

        wm, n, horizon = self.world_model, self.n_agents, self.horizon
        s = state.detach().reshape(1, -1, wm.state_dim).expand(n, -1, -1).contiguous()
        h = belief.detach().reshape(1, -1, wm.belief_dim).expand(n, -1, -1).contiguous()
        states, beliefs, actions, rewards, next_values, values = [s], [h], [], [], [], []
        entropy, health = torch.zeros(n), torch.zeros(4, n)
        action = s.new_zeros(n, s.shape[1], wm.action_dim)
        with hold_out_net(wm):
            for tau in range(horizon):
                loc, scale = self.actors(s, h, agent_dim=True)
                u = loc + scale * action_noise[:, :, tau]
                new = torch.tanh(u)
                decide = self.decision[:, tau]
                action = torch.where(decide.view(n, 1, 1), new, action)
                with torch.set_grad_enabled(torch.is_grad_enabled() and self.entropy_coef > 0):
                    ent = squashed_entropy(loc, scale, u).mean(-1)
                entropy = entropy + torch.where(decide, ent, torch.zeros_like(ent))
                with torch.no_grad():
                    step = torch.stack([
                        loc.mean((1, 2)), scale.mean((1, 2)), new.abs().mean((1, 2)),
                        (new.abs() > SATURATION).float().mean((1, 2)),
                    ])
                    health += torch.where(decide, step, torch.zeros_like(step))
                values.append(self.values(s.detach(), h.detach(), agent_dim=True))
                _, _, s, h = wm.prior_step(s, h, action, prior_noise[:, :, tau])
                rewards.append(wm.reward(s, h))
                with hold_out_net(self.values):
                    next_values.append(self.values(s, h, agent_dim=True))
                states.append(s)
                beliefs.append(h)
                actions.append(action)
        count = self.decision.sum(-1).to(entropy.dtype)
        stack = lambda xs: torch.stack(xs, dim=-2)  # noqa: E731
        return Imagination(stack(states), stack(beliefs), stack(actions), stack(rewards),
                           stack(next_values), stack(values), self.decision, entropy / count,
                           health / count)


@pytest.mark.parametrize("repeats,num,hidden,exact", [
    # Per-agent blocks that fill whole AVX-512 registers (N * hidden, N * action_dim
    # multiples of 32): bit for bit the all-actors path (the cpu preset on cartpole: N 512,
    # hidden 100, action 1, is such a size).
    ((1, 2, 3, 4), 64, 16, True),
    ((2, 3), 64, 16, True),  # steps where no agent decides (tau = 1, 5, 7, ...)
    # Other sizes: equal to float32 rounding. torch's vectorised elementwise kernels (ELU's
    # expm1, tanh) compute a tensor's last partial register with scalar code, and which
    # entries fall there depends on how many agents share the call.
    ((1, 2, 3, 4), 11, 16, False),
    ((1, 3, 4), 7, 9, False),
])
@pytest.mark.parametrize("entropy_coef", [0.0, 0.1])
def test_only_deciding_actors_run_and_everything_equals_the_all_actors_path(
        repeats, num, hidden, exact, entropy_coef):
    torch.manual_seed(0)
    wm = RSSMWorldModel(obs_shape=(4,), action_dim=2, state_dim=5, belief_dim=12,
                        hidden_dim=16, embedding_dim=8)
    sizes = dict(repeats=repeats, horizon=9, actor_hidden=hidden, value_hidden=hidden,
                 init_std=1.0, entropy_coef=entropy_coef)
    new, old = PruningActorsLoss(wm, **sizes), _AllActorsLoss(wm, **sizes)
    old.load_state_dict(new.state_dict())
    n = len(repeats)
    state, belief = torch.randn(num, 5), torch.randn(num, 12)
    noise = dict(action_noise=torch.randn(n, num, 9, 2), prior_noise=torch.randn(n, num, 9, 5))
    imag = {k: loss.imagine(state, belief, **noise) for k, loss in (("new", new), ("old", old))}
    out = {k: loss.losses(imag[k]) for k, loss in (("new", new), ("old", old))}
    for k in out:
        sum(v for name, v in out[k].items() if name.startswith("loss_")).backward()
    check = torch.equal if exact else (
        lambda a, b: torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6) is None)
    assert set(out["new"].keys()) == set(out["old"].keys())
    for key in out["old"].keys():  # losses, returns, entropy and actor-health metrics
        assert check(out["new"][key], out["old"][key]), key
    for field in imag["old"]._fields:
        if getattr(imag["old"], field) is None:  # continuation: no head in either model
            assert getattr(imag["new"], field) is None, field
            continue
        assert check(getattr(imag["new"], field), getattr(imag["old"], field)), field
    for (name, p_new), p_old in zip(new.named_parameters(), old.parameters()):
        assert check(p_new.grad, p_old.grad), name


def test_the_schedule_runs_each_actor_at_its_decision_steps_only(loss_fn, monkeypatch):
    """32 of the 60 actor evaluations of repeats 1-4 over H = 15 (here H = 7: 7 + 4 + 3 + 2
    = 16 of 28), counted at the stacked network."""
    calls = []
    original = type(loss_fn.actors.net).forward

    def counting(self, x, agents=None, **kwargs):
        out = original(self, x, agents, **kwargs)
        calls.append(out.shape[0])
        return out

    monkeypatch.setattr(type(loss_fn.actors.net), "forward", counting)
    loss_fn.imagine(torch.randn(5, 3), torch.randn(5, 6))
    actor_rows = calls[0::3]  # per step: the actors, then the two value calls
    assert actor_rows == [int(loss_fn.decision[:, tau].sum()) for tau in range(H)]
    assert sum(actor_rows) == sum(-(-H // r) for r in REPEATS) == 16
