"""Reduced precision and compiled steps: bf16 stays within 2% of fp32, what must stay float32
does, compiled steps equal eager ones, and the CUDA paths where a GPU exists.

Every comparison uses one fixed batch, the same weights and the same seed on both sides, so
the two precisions see the same random draws (the world model and the fused rollout draw
their noise in float32 in both).
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from mspp_torchrl import precision as prec
from mspp_torchrl.objectives import PruningActorsLoss
from mspp_torchrl.objectives.networks import PruningActors
from mspp_torchrl.planners import MSPPPlanner
from mspp_torchrl.world_model import RSSMWorldModel, RSSMWorldModelEnv, WorldModelLoss
from mspp_torchrl.world_model.rollout import FusedRSSM

TOLERANCE = 0.02  # the target: every reduced-precision loss or score within 2%
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
# The cpu preset's sizes (state 20, belief 100, hidden 100) unless a test says otherwise.
SIZES = dict(state_dim=20, belief_dim=100, hidden_dim=100, embedding_dim=100)


def _rel(got: torch.Tensor, ref: torch.Tensor) -> float:
    return float((got - ref).norm() / ref.norm())


# ------------------------------------------------------------------------------------------
# mspp_torchrl.precision
def test_precision_helpers():
    assert prec.PRECISIONS == ("fp32", "bf16")
    with pytest.raises(ValueError, match=r"^precision='half': choose one of 'fp32', 'bf16'$"):
        prec.check_precision("half")
    x = torch.ones(3, 3)
    with prec.autocast("fp32", "cpu"):
        assert (x @ x).dtype == torch.float32
    with prec.autocast("bf16", torch.device("cpu")):
        assert (x @ x).dtype == torch.bfloat16
        assert (x + x).dtype == torch.float32  # elementwise ops keep their inputs' dtype
    auto = prec.resolve_precision("auto", "cpu")
    assert auto == ("bf16" if prec.native_bf16("cpu") else "fp32")
    assert prec.resolve_precision("bf16", "cpu") == "bf16"
    with pytest.raises(ValueError, match="precision='auto16'"):
        prec.resolve_precision("auto16", "cpu")


@pytest.mark.parametrize("make", [
    lambda wm: WorldModelLoss(wm, precision="fp16"),
    lambda wm: PruningActorsLoss(wm, repeats=(1,), horizon=2, precision="fp16"),
    lambda wm: MSPPPlanner(world_model=wm, proposal="gaussian", precision="fp16"),
])
def test_an_unknown_precision_is_refused_by_every_component(make):
    wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
                        hidden_dim=8, embedding_dim=8)
    with pytest.raises(ValueError, match=r"precision='fp16': choose one of 'fp32', 'bf16'"):
        make(wm)


# ------------------------------------------------------------------------------------------
# World-model update
def _wm_batch(pixels: bool, restart: bool = False):
    torch.manual_seed(0)
    shape = (3, 64, 64) if pixels else (5,)
    sizes = dict(SIZES, embedding_dim=1024) if pixels else SIZES
    wm = RSSMWorldModel(obs_shape=shape, action_dim=2, **sizes)
    g = torch.Generator().manual_seed(1)
    b, seq = (2, 6) if pixels else (8, 16)
    key = "pixels" if pixels else "observation"
    if pixels:
        obs = torch.randint(0, 256, (b, seq + 1, *shape), dtype=torch.uint8, generator=g)
    else:
        obs = torch.randn(b, seq + 1, *shape, generator=g)
    td = TensorDict({key: obs[:, :-1], "action": torch.rand(b, seq, 2, generator=g) * 2 - 1,
                     "next": {key: obs[:, 1:], "reward": torch.randn(b, seq, 1, generator=g)}},
                    [b, seq])
    if restart:  # an episode start inside a sequence: the restart path runs too
        is_init = torch.zeros(b, seq, 1, dtype=torch.bool)
        is_init[:, 0] = True
        is_init[1, seq // 2] = True
        td["is_init"] = is_init
    return wm, td


@pytest.mark.parametrize("pixels,restart", [(False, False), (False, True), (True, False)])
def test_world_model_loss_in_bf16_is_within_2_percent_of_fp32(pixels, restart):
    wm, td = _wm_batch(pixels, restart)
    out, grads = {}, {}
    for precision in ("fp32", "bf16"):
        # free_nats=0: the KL term is the KL itself (a clip at 3 nats would hide its error).
        loss_fn = WorldModelLoss(wm, free_nats=0.0, precision=precision)
        batch = td.clone()
        torch.manual_seed(5)
        losses = loss_fn(batch)
        wm.zero_grad()
        (losses["loss_model_reco"] + losses["loss_model_reward"]
         + losses["loss_model_kl"]).backward()
        out[precision] = (losses, batch)
        grads[precision] = torch.cat([p.grad.flatten() for p in wm.parameters()])
    (ref, ref_batch), (got, got_batch) = out["fp32"], out["bf16"]
    for key in ("loss_model_reco", "loss_model_reward", "loss_model_kl", "kl"):
        assert got[key].dtype == torch.float32, key
        assert abs(float(got[key] - ref[key])) <= TOLERANCE * abs(float(ref[key])), key
    # The start states of imagination are float32 and close to fp32's (same draws).
    for key in ("state", "belief"):
        assert got_batch["next", key].dtype == torch.float32
        assert _rel(got_batch["next", key], ref_batch["next", key]) < TOLERANCE
    assert _rel(grads["bf16"], grads["fp32"]) < 0.1  # the update direction is preserved
    assert all(p.dtype == torch.float32 for p in wm.parameters())


def test_world_model_kl_runs_on_float32_inputs(monkeypatch):
    """KL(q || p) gets float32 means and stds under bf16 (bf16 network outputs are cast)."""
    from mspp_torchrl.world_model import loss as loss_module

    seen = []
    original = loss_module.gaussian_kl

    def recording(*args):
        seen.append(tuple(a.dtype for a in args))
        return original(*args)

    monkeypatch.setattr(loss_module, "gaussian_kl", recording)
    wm, td = _wm_batch(pixels=False)
    WorldModelLoss(wm, kl_balance=0.8, precision="bf16")(td)
    assert len(seen) == 3 and all(d == (torch.float32,) * 4 for d in seen)


def test_fp32_is_what_the_world_model_loss_always_computed():
    """precision="fp32" (the components' default) runs no autocast region: bit-identical to
    the loss computed by hand from the model's own methods with the same draws."""
    wm, td = _wm_batch(pixels=False)
    torch.manual_seed(5)
    losses = WorldModelLoss(wm, free_nats=0.0)(td.clone())
    torch.manual_seed(5)
    post = wm.observe(wm.embed(wm.preprocess(torch.cat(
        [td["observation"][:, :1], td["next", "observation"]], dim=1))), td["action"])
    reco = 0.5 * (wm.decode(post.state, post.belief) - td["next", "observation"]).pow(2)
    assert torch.equal(losses["loss_model_reco"], reco.sum(-1).mean())


# ------------------------------------------------------------------------------------------
# Imagination and the actor-critic losses
def _actor_setup(n: int = 64, horizon: int = 15):
    torch.manual_seed(0)
    wm = RSSMWorldModel(obs_shape=(5,), action_dim=2, **SIZES)
    # Rewards near 1 per step (as cartpole's): the mean imagined return is not a near-zero
    # cancellation, so a relative error means something.
    with torch.no_grad():
        wm.reward_head.net[-1].bias.fill_(1.0)
    g = torch.Generator().manual_seed(1)
    state, belief = torch.randn(n, 20, generator=g), torch.randn(n, 100, generator=g)
    noise = dict(action_noise=torch.randn(4, n, horizon, 2, generator=g),
                 prior_noise=torch.randn(4, n, horizon, 20, generator=g))
    return wm, state, belief, noise


def _agents(wm, precision, *, compile=False, horizon=15):
    torch.manual_seed(2)  # the same initial agents for every precision
    return PruningActorsLoss(wm, horizon=horizon, actor_hidden=100, value_hidden=100,
                             precision=precision, compile=compile, entropy_coef=0.01)


def test_actor_critic_losses_in_bf16_are_within_2_percent_of_fp32(monkeypatch):
    from mspp_torchrl.objectives import pruning

    wm, state, belief, noise = _actor_setup()
    seen = []
    original = pruning.lambda_return

    def recording(reward, value, **kwargs):
        seen.append((reward.dtype, value.dtype))
        return original(reward, value, **kwargs)

    monkeypatch.setattr(pruning, "lambda_return", recording)
    out, imag = {}, {}
    for precision in ("fp32", "bf16"):
        loss_fn = _agents(wm, precision)
        imag[precision] = loss_fn.imagine(state, belief, **noise)
        out[precision] = loss_fn.losses(imag[precision])
    ref, got = out["fp32"], out["bf16"]
    assert set(got.keys()) == set(ref.keys())
    for key in ref.keys():
        assert got[key].dtype == torch.float32, key
        if key.startswith(("loss_", "imagined_return_", "entropy_", "actor_std_")):
            assert abs(float(got[key] - ref[key])) <= TOLERANCE * abs(float(ref[key])), key
    # The lambda-returns are computed from float32 rewards and values (outside autocast).
    assert seen == [(torch.float32, torch.float32)] * 2
    for field in ("state", "belief", "action", "reward", "next_value", "value", "entropy",
                  "health"):
        assert getattr(imag["bf16"], field).dtype == torch.float32, field


def test_optimiser_state_and_parameters_stay_float32_under_bf16():
    wm, state, belief, noise = _actor_setup(n=16)
    loss_fn = _agents(wm, "bf16")
    optim = torch.optim.Adam(loss_fn.parameters(), lr=1e-3)
    out = loss_fn.losses(loss_fn.imagine(state, belief, **noise))
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    optim.step()
    for p in loss_fn.parameters():
        assert p.dtype == p.grad.dtype == torch.float32
        assert optim.state[p]["exp_avg"].dtype == optim.state[p]["exp_avg_sq"].dtype == (
            torch.float32)
    assert all(p.grad is None for p in wm.parameters())  # the world model stays frozen


# ------------------------------------------------------------------------------------------
# Planning
def _planner_setup(reward_bias: float | None = 1.0):
    torch.manual_seed(0)
    wm = RSSMWorldModel(obs_shape=(5,), action_dim=2, **SIZES)
    if reward_bias is not None:  # rewards near 1 per step, scores near H (as cartpole's)
        with torch.no_grad():
            wm.reward_head.net[-1].bias.fill_(reward_bias)
    actors = PruningActors((1, 2, 3, 4), state_dim=20, belief_dim=100, action_dim=2,
                           hidden=100)
    start = TensorDict({"state": torch.randn(2, 20), "belief": torch.randn(2, 100)}, [2])
    return wm, actors, start


@pytest.mark.parametrize("fused", [None, False])
def test_planner_scores_in_bf16_are_within_2_percent_of_fp32(fused):
    wm, actors, start = _planner_setup()
    s0, h0 = start["state"], start["belief"]
    actions = torch.rand(8, 2, 100, 2) * 2 - 1
    scores, metrics = {}, {}
    for precision in ("fp32", "bf16"):
        planner = MSPPPlanner(world_model=wm, agents=actors, planning_horizon=8,
                              optim_steps=4, num_candidates=100, top_k=10, fused=fused,
                              precision=precision)
        assert (planner.fused is None) == (fused is False)
        with torch.no_grad():
            torch.manual_seed(3)
            scores[precision] = planner.score(s0, h0, actions, sample=False)
        torch.manual_seed(4)
        metrics[precision] = planner(start.clone())
    assert scores["bf16"].dtype == torch.float32
    assert _rel(scores["bf16"], scores["fp32"]) < TOLERANCE
    ref, got = metrics["fp32"], metrics["bf16"]
    for key in (("planner", "return"), ("planner", "elite_return")):
        assert got[key].dtype == torch.float32
        assert _rel(got[key], ref[key]) < TOLERANCE, key
    assert got["action"].dtype == torch.float32


def test_planner_elites_in_bf16_are_fp32_elites():
    """At the untrained initialisation the scores are small sums of near-zero rewards (a
    relative error means little there); what the CEM needs, the ranking, is kept: the same
    top 10 of 100 candidates."""
    wm, _, start = _planner_setup(reward_bias=None)
    actions = torch.rand(8, 2, 100, 2) * 2 - 1
    elites = {}
    for precision in ("fp32", "bf16"):
        planner = MSPPPlanner(world_model=wm, proposal="gaussian", planning_horizon=8,
                              num_candidates=100, top_k=10, precision=precision)
        with torch.no_grad():
            scores = planner.score(start["state"], start["belief"], actions, sample=False)
        elites[precision] = scores.topk(10, dim=1).indices
    for fp32, bf16 in zip(elites["fp32"].tolist(), elites["bf16"].tolist()):
        assert len(set(fp32) & set(bf16)) >= 9


def test_cem_statistics_stay_float32_under_bf16(monkeypatch):
    """The scores that top-k ranks and the actions the elite mean and std are taken over are
    float32 (only the rollouts' matrix products are bfloat16)."""
    wm, actors, start = _planner_setup()
    planner = MSPPPlanner(world_model=wm, agents=actors, planning_horizon=4, optim_steps=3,
                          num_candidates=40, top_k=8, precision="bf16")
    seen = []
    original = planner.score

    def recording(s0, h0, actions, sample):
        returns = original(s0, h0, actions, sample)
        seen.append((actions.dtype, returns.dtype))
        return returns

    monkeypatch.setattr(planner, "score", recording)
    out = planner(start.clone())
    assert len(seen) == 3 + 1  # three CEM iterations, then the chosen plan's return
    assert all(d == (torch.float32, torch.float32) for d in seen)
    assert out["action"].dtype == out["planner", "top_k_share"].dtype == torch.float32
    weights = planner.fused.weights(20)
    assert all(w.dtype == torch.bfloat16 for w in weights)
    assert all(p.dtype == torch.float32 for p in wm.parameters())  # copies, not casts


# ------------------------------------------------------------------------------------------
# Compiled steps (compiling takes tens of seconds on a CPU)
@pytest.mark.slow
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_compiled_fused_rollout_equals_eager(precision):
    wm, _, start = _planner_setup()
    s0, h0 = start["state"], start["belief"]
    actions = torch.rand(6, 2, 50, 2) * 2 - 1
    out = {}
    for compiled in (False, True):
        fused = FusedRSSM(wm, precision=precision, compile=compiled)
        torch.manual_seed(3)  # the same prior draws: compiled steps take them as inputs
        out[compiled] = fused.rollout(s0, h0, actions, sample=True, keep_last=True)
    for got, ref in zip(out[True], out[False]):
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_compiled_imagination_equals_eager():
    wm, state, belief, noise = _actor_setup(n=16, horizon=5)
    out, grads = {}, {}
    for compiled in (False, True):
        loss_fn = _agents(wm, "fp32", compile=compiled, horizon=5)
        noise5 = {k: v[:, :, :5] for k, v in noise.items()}
        for _ in range(2):  # the second call reuses the compiled graphs
            loss_fn.zero_grad()
            out[compiled] = loss_fn.losses(loss_fn.imagine(state, belief, **noise5))
            sum(v for k, v in out[compiled].items() if k.startswith("loss_")).backward()
        grads[compiled] = [p.grad.clone() for p in loss_fn.parameters()]
    for key in out[False].keys():
        torch.testing.assert_close(out[True][key], out[False][key], rtol=1e-4, atol=1e-5)
    for got, ref in zip(grads[True], grads[False]):
        torch.testing.assert_close(got, ref, rtol=1e-3, atol=1e-5)


# ------------------------------------------------------------------------------------------
# CUDA (skipped without a GPU)
@needs_cuda
def test_cuda_imagination_matches_cpu():
    wm, state, belief, noise = _actor_setup(n=32)
    ref = _agents(wm, "fp32").losses(_agents(wm, "fp32").imagine(state, belief, **noise))
    dev = torch.device("cuda")
    loss_fn = _agents(wm.to(dev), "fp32").to(dev)
    got = loss_fn.losses(loss_fn.imagine(state.to(dev), belief.to(dev),
                                         **{k: v.to(dev) for k, v in noise.items()}))
    for key in ref.keys():
        torch.testing.assert_close(got[key].cpu(), ref[key], rtol=1e-3, atol=1e-4)


@needs_cuda
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_planner_and_world_model_run_in_each_precision(precision):
    dev = torch.device("cuda")
    wm, td = _wm_batch(pixels=False)
    wm = wm.to(dev)
    losses = WorldModelLoss(wm, precision=precision)(td.to(dev))
    assert all(v.dtype == torch.float32 and v.device.type == "cuda" for v in losses.values())
    actors = PruningActors((1, 2, 3, 4), state_dim=20, belief_dim=100, action_dim=2).to(dev)
    planner = MSPPPlanner(RSSMWorldModelEnv(wm), agents=actors, planning_horizon=4,
                          optim_steps=2, num_candidates=64, top_k=8,
                          precision=precision).to(dev)
    out = planner(TensorDict({"state": torch.zeros(3, 20), "belief": torch.zeros(3, 100)},
                             [3], device=dev))
    assert out["action"].shape == (3, 2) and out["action"].dtype == torch.float32
