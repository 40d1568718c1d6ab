"""Tests of the RSSM world model and its loss (paper Sec. 3.2, Eq. 1).

Values are checked, not only shapes: the free-nats clamp against hand-made KLs, the loss
terms against hand computations, batch-size invariance with identical per-sample noise,
gradients reaching every parameter, 5-bit pixel preprocessing, and learning on real
cartpole transitions.
"""

from __future__ import annotations

import contextlib
import itertools
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch.distributions import Normal, kl_divergence
from torchrl.modules import RSSMRollout, WorldModelWrapper
from torchrl.objectives import DreamerModelLoss

from mspp_torchrl.world_model import (
    Posterior,
    RSSMWorldModel,
    WorldModelLoss,
    gaussian_kl,
    preprocess_pixels,
)

OBS_DIM, ACT_DIM = 5, 1
SIZES = dict(state_dim=4, belief_dim=8, hidden_dim=16, embedding_dim=16)
PIXELS = (3, 64, 64)


@pytest.fixture(autouse=True)
def _one_thread():
    """These models are tiny: one intra-op thread is as fast, and on a shared 2-core machine
    two spinning OpenMP threads per process slow a busy run down 5-10x (measured: the learning
    test took 8 s with one thread and 67 s with two while another process used both cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ------------------------------------------------------------------------------------------
# Helpers
def _state_model(**kwargs) -> RSSMWorldModel:
    return RSSMWorldModel(obs_shape=(OBS_DIM,), action_dim=ACT_DIM, **{**SIZES, **kwargs})


def _pixel_model(**kwargs) -> RSSMWorldModel:
    sizes = dict(state_dim=4, belief_dim=8, hidden_dim=16, embedding_dim=32)
    return RSSMWorldModel(obs_shape=PIXELS, action_dim=ACT_DIM, **{**sizes, **kwargs})


def _batch(batch: int, seq_len: int, *, pixels: bool = False, obs_key=None) -> TensorDict:
    """A ``[batch, seq_len]`` batch of consecutive transitions (o_t, a_t, o_{t+1}, r_{t+1})."""
    if pixels:
        obs = torch.randint(0, 256, (batch, seq_len + 1, *PIXELS), dtype=torch.uint8)
        obs_key = obs_key or "pixels"
    else:
        obs = torch.randn(batch, seq_len + 1, OBS_DIM)
        obs_key = obs_key or "observation"
    return TensorDict(
        {
            obs_key: obs[:, :-1],
            "action": torch.rand(batch, seq_len, ACT_DIM) * 2 - 1,
            "next": {obs_key: obs[:, 1:], "reward": torch.randn(batch, seq_len, 1)},
        },
        batch_size=[batch, seq_len],
    )


@contextlib.contextmanager
def _zero_noise():
    """Posterior/prior sampling noise and pixel dequantisation noise set to zero.

    TorchRL's ``RSSMPrior``/``RSSMPosterior`` draw with ``torch.randn_like`` and
    `preprocess_pixels` with ``torch.rand_like``; both are looked up on ``torch`` at call
    time, so patching them makes the whole loss deterministic (states = means).
    """
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch, "randn_like", lambda x, *a, **k: torch.zeros_like(x))
        mp.setattr(torch, "rand_like", lambda x, *a, **k: torch.zeros_like(x))
        yield


@contextlib.contextmanager
def _tiled_noise(period: int):
    """Real (non-zero) noise that is identical for samples ``j`` and ``j + period``.

    The n-th ``randn_like``/``rand_like`` call inside the block draws from a generator seeded
    with n a tensor of leading size ``period`` and tiles it along dim 0. Every noise draw of
    the loss has the batch as its leading dim (the RSSM loop works on ``[B, dim]`` slices, the
    pixel dequantisation on ``[B, L + 1, C, H, W]``), so a batch made of ``k`` copies of the
    same ``period`` sequences gets, copy for copy, the same noise as the original batch: the
    two losses must agree up to float summation order. Fresh blocks restart the count.
    """
    counter = itertools.count()

    def tiled(draw):
        def noise_like(x, *args, **kwargs):
            assert x.shape[0] % period == 0, (x.shape, period)
            g = torch.Generator().manual_seed(next(counter))
            base = draw((period, *x.shape[1:]), generator=g, dtype=x.dtype)
            return base.repeat(x.shape[0] // period, *([1] * (x.ndim - 1)))

        return noise_like

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch, "randn_like", tiled(torch.randn))
        mp.setattr(torch, "rand_like", tiled(torch.rand))
        yield


def _values(losses: TensorDict) -> dict[str, float]:
    keys = ("loss_model_reco", "loss_model_reward", "loss_model_kl", "kl")
    return {k: losses[k].item() for k in keys}


def _fake_posterior(wm: RSSMWorldModel, kl_per_step: torch.Tensor) -> Posterior:
    """Prior N(0, 2^2) and posterior N(m, 2^2) with m chosen so KL(q || p) is ``kl_per_step``.

    With equal stds, KL = 0.5 * ((m_q - m_p) / std)^2 per dim; putting all of it in dim 0 gives
    m = std * sqrt(2 * KL).
    """
    batch, seq_len = kl_per_step.shape
    s = wm.state_dim
    prior_mean = torch.zeros(batch, seq_len, s)
    std = torch.full((batch, seq_len, s), 2.0)
    post_mean = torch.zeros(batch, seq_len, s)
    post_mean[..., 0] = 2.0 * torch.sqrt(2.0 * kl_per_step)
    post_mean.requires_grad_(True)
    return Posterior(
        state=torch.zeros(batch, seq_len, s),
        belief=torch.zeros(batch, seq_len, wm.belief_dim),
        prior_mean=prior_mean,
        prior_std=std,
        posterior_mean=post_mean,
        posterior_std=std.clone(),
    )


# ------------------------------------------------------------------------------------------
# (a) free nats
KL_STEPS = torch.tensor([[0.0, 1.0, 2.5, 3.2, 4.0], [3.5, 6.0, 2.0, 10.0, 0.5]])
# max(kl, 3): row 0 -> 3, 3, 3, 3.2, 4 (16.2); row 1 -> 3.5, 6, 3, 10, 3 (25.5)
KL_CLAMPED_MEAN = (16.2 + 25.5) / 10  # 4.17
KL_MEAN = float(KL_STEPS.sum()) / 10  # 3.27


@pytest.mark.parametrize(
    "free_nats, kl_scale, expected",
    [(3.0, 1.0, KL_CLAMPED_MEAN), (3.0, 2.0, 2 * KL_CLAMPED_MEAN), (0.0, 1.0, KL_MEAN)],
)
def test_free_nats_clamp_per_step(monkeypatch, free_nats, kl_scale, expected):
    wm = _state_model()
    post = _fake_posterior(wm, KL_STEPS)
    monkeypatch.setattr(wm, "observe", lambda embedding, action: post)
    loss_fn = WorldModelLoss(wm, free_nats=free_nats, kl_scale=kl_scale)
    out = loss_fn(_batch(*KL_STEPS.shape))
    assert out["loss_model_kl"].item() == pytest.approx(expected, abs=1e-5)
    # The metric is the unclipped, unscaled mean, and it is detached.
    assert out["kl"].item() == pytest.approx(KL_MEAN, abs=1e-5)
    assert not out["kl"].requires_grad
    # Clamped steps get no gradient; the others get d(mean)/d(kl_t) = kl_scale / (B * L).
    out["loss_model_kl"].backward()
    grad = post.posterior_mean.grad[..., 0]
    clamped = KL_STEPS < free_nats
    assert torch.all(grad[clamped] == 0)
    assert torch.all(grad[~clamped & (KL_STEPS > 0)] > 0)


def test_kl_matches_torch_distributions(monkeypatch):
    """Random prior/posterior stats: the clamp mean equals torch.distributions' KL, clamped."""
    wm = _state_model()
    batch, seq_len, s = 3, 7, wm.state_dim
    g = torch.Generator().manual_seed(1)
    stats = [torch.randn(batch, seq_len, s, generator=g) for _ in range(2)]
    stds = [0.1 + torch.rand(batch, seq_len, s, generator=g) * 2 for _ in range(2)]
    (p_mean, q_mean), (p_std, q_std) = stats, stds
    post = Posterior(
        torch.zeros(batch, seq_len, s),
        torch.zeros(batch, seq_len, wm.belief_dim),
        p_mean,
        p_std,
        q_mean,
        q_std,
    )
    monkeypatch.setattr(wm, "observe", lambda embedding, action: post)
    kl_ref = kl_divergence(Normal(q_mean, q_std), Normal(p_mean, p_std)).sum(-1)
    assert (kl_ref < 3).any() and (kl_ref > 3).any()  # both sides of the clamp are exercised
    torch.testing.assert_close(gaussian_kl(q_mean, q_std, p_mean, p_std), kl_ref)
    out = WorldModelLoss(wm, free_nats=3.0)(_batch(batch, seq_len))
    torch.testing.assert_close(out["loss_model_kl"], kl_ref.clamp_min(3.0).mean())
    torch.testing.assert_close(out["kl"], kl_ref.mean())


@pytest.mark.parametrize("alpha", [0.5, 0.8])
def test_kl_balance_splits_the_gradient_between_prior_and_posterior(monkeypatch, alpha):
    """DreamerV2's balancing with our scale, ``2 (a KL(sg(q) || p) + (1 - a) KL(q || sg(p)))``:
    the value is twice the clipped KL; the prior gets 2a and the posterior 2(1 - a) times the
    plain KL's gradient (a = 0.5: exactly the plain KL's), step by step, clamp included."""
    wm = _state_model()

    def grads(kl_balance):
        post = _fake_posterior(wm, KL_STEPS)
        post.prior_mean.requires_grad_(True)
        monkeypatch.setattr(wm, "observe", lambda embedding, action: post)
        out = WorldModelLoss(wm, free_nats=3.0, kl_balance=kl_balance)(_batch(*KL_STEPS.shape))
        out["loss_model_kl"].backward()
        return out, post.prior_mean.grad[..., 0], post.posterior_mean.grad[..., 0]

    _, prior_grad, post_grad = grads(None)
    out, balanced_prior_grad, balanced_post_grad = grads(alpha)
    assert out["loss_model_kl"].item() == pytest.approx(2 * KL_CLAMPED_MEAN, abs=1e-5)
    assert out["kl"].item() == pytest.approx(KL_MEAN, abs=1e-5)  # the metric is unchanged
    # The plain KL's gradients: d/dm_q = (m_q - m_p) / (std^2 B L) on unclamped steps.
    clamped = KL_STEPS < 3.0
    expected = 2.0 * torch.sqrt(2.0 * KL_STEPS) / (4.0 * KL_STEPS.numel())
    torch.testing.assert_close(post_grad, torch.where(clamped, 0.0, expected))
    torch.testing.assert_close(prior_grad, -post_grad)
    torch.testing.assert_close(balanced_prior_grad, 2 * alpha * prior_grad)
    torch.testing.assert_close(balanced_post_grad, 2 * (1 - alpha) * post_grad)


def test_negative_free_nats_rejected():
    with pytest.raises(ValueError, match=r"^free_nats=-1\.0: must be a finite number >= 0$"):
        WorldModelLoss(_state_model(), free_nats=-1.0)
    with pytest.raises(ValueError, match=r"^kl_balance=1\.0: must be None or lie in \(0, 1\)$"):
        WorldModelLoss(_state_model(), kl_balance=1.0)
    with pytest.raises(ValueError, match=r"^reco_scale=0\.0: must be a finite number > 0$"):
        WorldModelLoss.check_arguments(reco_scale=0.0)


# ------------------------------------------------------------------------------------------
# (b) loss values: hand computation, batch-size invariance, TorchRL's scaling
def test_loss_terms_match_hand_computation():
    """Zero noise: the posterior is its mean, so each term can be recomputed from the nets."""
    wm = _state_model()
    batch_size, seq_len = 3, 6
    batch = _batch(batch_size, seq_len)
    with _zero_noise():
        out = WorldModelLoss(wm, free_nats=0.0)(batch)
        obs = torch.cat([batch["observation"][:, :1], batch["next", "observation"]], dim=1)
        emb = wm.encoder.net(obs)
        # o_0 filtered from the zero belief, then L prior/posterior steps.
        belief = torch.zeros(batch_size, wm.belief_dim)
        state = wm.posterior(belief, emb[:, 0])[0]
        states, beliefs, kls = [], [], []
        for t in range(seq_len):
            p_mean, p_std, _, belief = wm.prior(state, belief, batch["action"][:, t])
            q_mean, q_std, state = wm.posterior(belief, emb[:, t + 1])
            kls.append(kl_divergence(Normal(q_mean, q_std), Normal(p_mean, p_std)).sum(-1))
            states.append(state)
            beliefs.append(belief)
        latent = torch.cat([torch.stack(states, 1), torch.stack(beliefs, 1)], dim=-1)
        reco_err = wm.decoder.net(latent) - batch["next", "observation"]
        reward_err = wm.reward_head.net(latent) - batch["next", "reward"]
    # 0.5 * sum over the observation's dims, mean over batch and time.
    expected_reco = sum(
        0.5 * sum(reco_err[b, t, d].item() ** 2 for d in range(OBS_DIM))
        for b in range(batch_size)
        for t in range(seq_len)
    ) / (batch_size * seq_len)
    assert out["loss_model_reco"].item() == pytest.approx(expected_reco, rel=1e-5)
    assert out["loss_model_reward"].item() == pytest.approx(
        0.5 * reward_err.pow(2).mean().item(), rel=1e-5
    )
    assert out["loss_model_kl"].item() == pytest.approx(torch.stack(kls).mean().item(), rel=1e-5)


def test_loss_scales_weight_their_terms():
    wm = _state_model()
    batch = _batch(2, 4)
    with _zero_noise():
        base = _values(WorldModelLoss(wm)(batch))
        scaled = _values(WorldModelLoss(wm, reco_scale=2.0, reward_scale=3.0, kl_scale=0.5)(batch))
    assert scaled["loss_model_reco"] == pytest.approx(2.0 * base["loss_model_reco"], rel=1e-6)
    assert scaled["loss_model_reward"] == pytest.approx(3.0 * base["loss_model_reward"], rel=1e-6)
    assert scaled["loss_model_kl"] == pytest.approx(0.5 * base["loss_model_kl"], rel=1e-6)
    assert scaled["kl"] == pytest.approx(base["kl"], rel=1e-6)


@pytest.mark.parametrize("pixels", [False, True], ids=["states", "pixels"])
@pytest.mark.parametrize("copies", [2, 3])
def test_loss_invariant_to_batch_size(pixels, copies):
    """The same B sequences repeated k times give the same four figures as the B sequences.

    Sampling and dequantisation noise are real but tiled (see ``_tiled_noise``), so copy j of
    a sequence sees exactly the noise the original saw: any difference would come from the
    reduction over the batch, which must be a mean.
    """
    wm = _pixel_model() if pixels else _state_model()
    base_batch = 2
    batch = _batch(base_batch, 3 if pixels else 5, pixels=pixels)
    loss_fn = WorldModelLoss(wm)
    with _tiled_noise(base_batch):
        small = _values(loss_fn(batch))
    with _tiled_noise(base_batch):
        big = _values(loss_fn(torch.cat([batch] * copies, dim=0)))
    for key in small:
        assert big[key] == pytest.approx(small[key], rel=1e-5, abs=1e-6), key
    # The noise is not degenerate: two fresh draws of the same batch give different losses.
    assert _values(loss_fn(batch))["loss_model_reco"] != pytest.approx(
        _values(loss_fn(batch))["loss_model_reco"], rel=1e-6
    )


def _torchrl_view(wm: RSSMWorldModel) -> WorldModelWrapper:
    """Our networks wired the way TorchRL's Dreamer example wires its world model."""
    prior = TensorDictModule(
        wm.prior,
        in_keys=["state", "belief", "action"],
        out_keys=[("next", "prior_mean"), ("next", "prior_std"), "_", ("next", "belief")],
    )
    posterior = TensorDictModule(
        wm.posterior,
        in_keys=[("next", "belief"), ("next", "encoded_latents")],
        out_keys=[("next", "posterior_mean"), ("next", "posterior_std"), ("next", "state")],
    )
    transition = TensorDictSequential(
        TensorDictModule(
            wm.encoder, in_keys=[("next", "observation")], out_keys=[("next", "encoded_latents")]
        ),
        RSSMRollout(prior, posterior),
        TensorDictModule(
            wm.decoder,
            in_keys=[("next", "state"), ("next", "belief")],
            out_keys=[("next", "reco_observation")],
        ),
    )
    reward = TensorDictModule(
        wm.reward_head,
        in_keys=[("next", "state"), ("next", "belief")],
        out_keys=[("next", "reward")],
    )
    return WorldModelWrapper(transition, reward)


def test_torchrl_dreamer_loss_sums_vector_obs_over_batch_and_time():
    """Documents the defect we fix (pitfalls item 3) on identical latents.

    TorchRL's ``DreamerModelLoss`` sums ``(o - o_hat)^2`` over dims (-3, -2, -1): for ``[B, L, D]``
    state observations that is batch, time and obs dims, with no 1/2. Ours is
    ``0.5 * sum_D``, averaged over batch and time, so theirs = 2 * B * L * ours; its reward
    term (no 1/2) is 2x ours and the clamped KL is the same.
    """
    wm = _state_model()
    batch_size, seq_len = 3, 4
    batch = _batch(batch_size, seq_len)
    theirs_loss = DreamerModelLoss(_torchrl_view(wm), free_nats=3)
    theirs_loss.set_keys(pixels="observation", reco_pixels="reco_observation")
    with _zero_noise():
        ours = _values(WorldModelLoss(wm, free_nats=3.0)(batch.clone()))
        # TorchRL's rollout starts from the given (state, belief) of step 0; give it the state
        # we filter from o_0 (zero belief), so both filters see the same latents.
        belief0 = torch.zeros(batch_size, wm.belief_dim)
        state0 = wm.posterior(belief0, wm.encode(batch["observation"][:, 0]))[2]
        td = batch.clone()
        td["state"] = state0.unsqueeze(1).expand(batch_size, seq_len, -1).clone()
        td["belief"] = torch.zeros(batch_size, seq_len, wm.belief_dim)
        theirs, _ = theirs_loss(td)
    factor = 2 * batch_size * seq_len
    assert theirs["loss_model_reco"].item() == pytest.approx(
        factor * ours["loss_model_reco"], rel=1e-5
    )
    assert theirs["loss_model_reward"].item() == pytest.approx(
        2 * ours["loss_model_reward"], rel=1e-5
    )
    assert theirs["loss_model_kl"].item() == pytest.approx(ours["loss_model_kl"], rel=1e-5)


# ------------------------------------------------------------------------------------------
# (c) gradients
@pytest.mark.parametrize(
    "make, pixels",
    [
        (_state_model, False),
        (_pixel_model, True),  # embedding 32: conv encoder + a Linear to 32
        (lambda: _pixel_model(embedding_dim=1024), True),  # the conv encoder's own 1024
    ],
    ids=["states", "pixels-emb32", "pixels-emb1024"],
)
def test_gradients_reach_every_parameter(make, pixels):
    wm = make()
    loss_fn = WorldModelLoss(wm, free_nats=0.0)  # no clamp: the KL reaches prior and posterior
    out = loss_fn(_batch(2, 3, pixels=pixels))
    total = out["loss_model_reco"] + out["loss_model_reward"] + out["loss_model_kl"]
    total.backward()
    names = [n for n, _ in wm.named_parameters()]
    assert any(n.startswith("prior.rnn") for n in names) and any("encoder" in n for n in names)
    for name, param in wm.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name
    # The loss module exposes the same parameters (TorchRL optimisers read loss.parameters()).
    assert {id(p) for p in loss_fn.parameters()} == {id(p) for p in wm.parameters()}


# ------------------------------------------------------------------------------------------
# (d) pixel preprocessing
def test_preprocess_pixels_five_bit_levels():
    values = torch.arange(256, dtype=torch.uint8)
    centres = preprocess_pixels(values, dequantize=False)
    assert centres.dtype == torch.float32
    levels = torch.unique(centres)
    assert levels.numel() == 32
    # Level k = floor(v / 8) sits at the centre of its bin: (k + 0.5) / 32 - 0.5.
    k = torch.arange(256) // 8
    torch.testing.assert_close(centres, (k + 0.5) / 32 - 0.5, rtol=0, atol=1e-7)
    assert centres.min().item() == pytest.approx(-0.5 + 1 / 64)
    assert centres.max().item() == pytest.approx(0.5 - 1 / 64)
    # Integer-valued floats are read like uint8.
    torch.testing.assert_close(preprocess_pixels(values.float(), dequantize=False), centres)
    # Other bit depths: 8 bits keeps every value.
    assert torch.unique(preprocess_pixels(values, bit_depth=8, dequantize=False)).numel() == 256


def test_dequantisation_noise_stays_in_its_bin():
    pixels = torch.arange(256, dtype=torch.uint8).repeat(200)
    noisy = preprocess_pixels(pixels)
    low = (pixels.long() // 8) / 32 - 0.5
    offset = noisy - low
    assert offset.min() >= 0 and offset.max() < 1 / 32
    # Uniform over the bin: mean at the bin centre, std (1/32) / sqrt(12).
    assert offset.mean().item() == pytest.approx(1 / 64, rel=0.02)
    assert offset.std().item() == pytest.approx(1 / 32 / math.sqrt(12), rel=0.02)
    assert noisy.min() >= -0.5 and noisy.max() < 0.5


def test_pixel_model_reads_uint8_and_replay_keeps_uint8():
    wm = _pixel_model()
    batch = _batch(2, 3, pixels=True)
    before = batch["pixels"].clone(), batch["next", "pixels"].clone()
    WorldModelLoss(wm)(batch)
    assert batch["pixels"].dtype == torch.uint8 and batch["next", "pixels"].dtype == torch.uint8
    assert torch.equal(batch["pixels"], before[0])
    assert torch.equal(batch["next", "pixels"], before[1])
    # The model preprocesses inside: uint8 in = its 5-bit float view in.
    obs = batch["pixels"][:, 0]
    torch.testing.assert_close(
        wm.preprocess(obs, dequantize=False), preprocess_pixels(obs, dequantize=False)
    )
    with torch.no_grad():
        torch.testing.assert_close(
            wm.encode(obs, dequantize=False),
            wm.encoder(preprocess_pixels(obs, dequantize=False)),
        )


# ------------------------------------------------------------------------------------------
# (e) learning on real cartpole transitions
def _cartpole_dataset(episodes: int, seed: int = 0) -> TensorDict:
    """``[episodes, 500]`` random-action transitions of dmc:cartpole-balance at frame skip 2."""
    from mspp_torchrl.envs import make_env

    env = make_env("dmc:cartpole-balance", from_pixels=False, frame_skip=2, seed=seed)
    torch.manual_seed(seed)  # the random policy samples the action spec with torch
    try:
        data = torch.stack([env.rollout(500, break_when_any_done=False) for _ in range(episodes)])
    finally:
        env.close()
    return data.select("observation", "action", ("next", "observation"), ("next", "reward"))


def test_world_model_learns_cartpole():
    """150 Adam steps (lr 1e-3, batch 16 x 20) on 3000 real transitions: the loss falls.

    Margins (seeded run: total 15.2 -> 4.5, reconstruction 11.9 -> 1.5): the mean total loss
    of the last 10 steps is at most 50% of the first 10 steps' mean, and the reconstruction
    term at most 25%. The total cannot go below 3 (free nats), so it is the harder figure.
    """
    data = _cartpole_dataset(episodes=6)
    assert data.shape == torch.Size([6, 500])
    assert data["observation"].shape[-1] == OBS_DIM
    torch.manual_seed(0)
    wm = RSSMWorldModel(
        obs_shape=(OBS_DIM,),
        action_dim=ACT_DIM,
        state_dim=8,
        belief_dim=32,
        hidden_dim=64,
        embedding_dim=32,
    )
    loss_fn = WorldModelLoss(wm, free_nats=3.0)
    opt = torch.optim.Adam(loss_fn.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    batch_size, seq_len, steps = 16, 20, 150
    total, reco = [], []
    for _ in range(steps):
        episode = torch.randint(0, data.shape[0], (batch_size, 1), generator=g)
        start = torch.randint(0, data.shape[1] - seq_len + 1, (batch_size, 1), generator=g)
        batch = data[episode, start + torch.arange(seq_len)]  # windows within one episode
        out = loss_fn(batch)
        loss = out["loss_model_reco"] + out["loss_model_reward"] + out["loss_model_kl"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), 100.0)
        opt.step()
        total.append(loss.item())
        reco.append(out["loss_model_reco"].item())
    first, last = sum(total[:10]) / 10, sum(total[-10:]) / 10
    assert last <= 0.5 * first, (first, last)
    assert sum(reco[-10:]) <= 0.25 * sum(reco[:10]), (reco[:10], reco[-10:])


# ------------------------------------------------------------------------------------------
# (f) input checks
def test_batch_without_time_dim_raises():
    wm = _state_model()
    single = _batch(1, 1)[0, 0]  # batch_size [] : one transition, no time dim
    assert single.batch_size == torch.Size([])
    with pytest.raises(ValueError, match="time dim"):
        WorldModelLoss(wm)(single)


def test_unbatched_sequence_is_accepted():
    """``[L]`` (one sequence, no batch dim) is a valid input: the time dim is the last one."""
    wm = _state_model()
    batch = _batch(1, 5)
    with _zero_noise():
        one = _values(WorldModelLoss(wm)(batch[0]))
        batched = _values(WorldModelLoss(wm)(batch))
    for key in one:
        assert one[key] == pytest.approx(batched[key], rel=1e-5, abs=1e-6), key


# ------------------------------------------------------------------------------------------
# (g) configurable keys
def test_default_keys():
    keys = WorldModelLoss(_state_model()).tensor_keys
    assert (keys.observation, keys.action, keys.reward) == ("observation", "action", "reward")
    assert (keys.state, keys.belief) == ("state", "belief")
    assert WorldModelLoss(_pixel_model()).tensor_keys.observation == "pixels"


@pytest.mark.parametrize("obs_key", ["obs_vec", ("agents", "obs")], ids=["flat", "nested"])
def test_set_keys_renamed(obs_key):
    wm = _state_model()
    batch = _batch(2, 4)
    renamed = _batch(2, 4, obs_key=obs_key)
    renamed.set(obs_key, batch["observation"])
    renamed.set(("next", obs_key), batch["next", "observation"])
    renamed.rename_key_("action", "act")
    renamed.rename_key_(("next", "reward"), ("next", "rew"))
    renamed.set(("next", "rew"), batch["next", "reward"])
    renamed.set("act", batch["action"])

    loss_fn = WorldModelLoss(wm)
    loss_fn.set_keys(observation=obs_key, reward="rew", action="act", state="s", belief="h")
    assert loss_fn.tensor_keys.observation == obs_key
    assert loss_fn.tensor_keys.reward == "rew"
    torch.manual_seed(3)
    ours = _values(loss_fn(renamed))
    torch.manual_seed(3)
    ref = _values(WorldModelLoss(wm)(batch))
    assert ours == ref
    assert ("next", "s") in renamed.keys(True) and ("next", "h") in renamed.keys(True)
    assert ("next", "state") not in renamed.keys(True)
    torch.testing.assert_close(renamed["next", "s"], batch["next", "state"])


def test_observation_key_argument_and_bad_key():
    wm = _state_model()
    loss_fn = WorldModelLoss(wm, observation_key="obs_vec")
    assert loss_fn.tensor_keys.observation == "obs_vec"
    with pytest.raises(ValueError):
        loss_fn.set_keys(not_a_key="x")


@pytest.mark.parametrize("missing", ["observation", ("next", "reward")], ids=str)
def test_missing_entry_names_the_key(missing):
    batch = _batch(2, 3)
    del batch[missing]
    with pytest.raises(KeyError, match="observation|reward"):
        WorldModelLoss(_state_model())(batch)


# ------------------------------------------------------------------------------------------
# (h) posterior written to the input
def test_posterior_written_detached():
    wm = _state_model()
    batch_size, seq_len = 3, 5
    batch = _batch(batch_size, seq_len)
    with _zero_noise():
        out = WorldModelLoss(wm)(batch)
        obs = torch.cat([batch["observation"][:, :1], batch["next", "observation"]], dim=1)
        ref = wm.observe(wm.encode(obs), batch["action"])
    state, belief = batch["next", "state"], batch["next", "belief"]
    assert state.shape == (batch_size, seq_len, wm.state_dim)
    assert belief.shape == (batch_size, seq_len, wm.belief_dim)
    assert not state.requires_grad and not belief.requires_grad
    assert state.grad_fn is None and belief.grad_fn is None
    torch.testing.assert_close(state, ref.state.detach())
    torch.testing.assert_close(belief, ref.belief.detach())
    assert out["loss_model_reco"].requires_grad  # the loss itself still carries gradients
    # Nothing else is written at the root.
    assert "state" not in batch.keys() and "belief" not in batch.keys()


# ------------------------------------------------------------------------------------------
# model construction
def test_model_rejects_bad_shapes_and_sizes():
    with pytest.raises(ValueError, match="obs_shape"):
        RSSMWorldModel(obs_shape=(3, 32, 32), action_dim=1)
    with pytest.raises(ValueError, match="state_dim"):
        RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=0)
    with pytest.raises(ValueError, match="min_std"):
        RSSMWorldModel(obs_shape=(5,), action_dim=1, min_std=0.0)


def test_observe_with_start_latent_and_min_std():
    wm = _state_model(min_std=0.3)
    e0 = torch.randn(2, 1, wm.embedding_dim)
    emb = torch.randn(2, 4, wm.embedding_dim)
    action = torch.rand(2, 4, ACT_DIM) * 2 - 1
    state, belief = torch.randn(2, wm.state_dim), torch.randn(2, wm.belief_dim)
    torch.manual_seed(7)
    post = wm.observe(emb, action, state=state, belief=belief)
    assert post.state.shape == (2, 4, wm.state_dim)
    assert post.prior_std.min() >= 0.3 and post.posterior_std.min() >= 0.3

    # A manual filter from the given latent, drawing the same noise in the same order:
    # h_{t+1}, p(s_{t+1}) = prior(s_t, h_t, a_t), s_{t+1} ~ q(h_{t+1}, e(o_{t+1})).
    torch.manual_seed(7)
    s, h, rows = state, belief, []
    for t in range(4):
        p_mean, p_std, _, h = wm.prior_step(s, h, action[:, t])
        q_mean, q_std, s = wm.posterior_step(h, emb[:, t])
        rows.append((s, h, p_mean, p_std, q_mean, q_std))
    manual = Posterior(*(torch.stack(x, dim=-2) for x in zip(*rows)))
    for field in Posterior._fields:
        torch.testing.assert_close(getattr(post, field), getattr(manual, field),
                                   atol=1e-6, rtol=1e-5, msg=field)
    # The first belief is the GRU of the given latent (no noise involved): another start
    # latent gives another belief, and so another filter.
    with torch.no_grad():
        first_belief = wm.prior_step(state, belief, action[:, 0], torch.zeros_like(state))[3]
    torch.testing.assert_close(post.belief[:, 0], first_belief)
    torch.manual_seed(7)
    other = wm.observe(emb, action, state=torch.zeros_like(state), belief=torch.zeros_like(belief))
    assert (other.belief[:, 0] - post.belief[:, 0]).abs().min() > 1e-4
    assert (other.prior_mean[:, 0] - post.prior_mean[:, 0]).abs().max() > 1e-3

    # Starting from s_0 ~ q(0, e(o_0)) and the zero belief is the filter without a start latent.
    torch.manual_seed(3)
    full = wm.observe(torch.cat([e0, emb], dim=1), action)
    torch.manual_seed(3)
    zero = torch.zeros_like(belief)
    s0 = wm.posterior_step(zero, e0[:, 0])[2]
    resumed = wm.observe(emb, action, state=s0, belief=zero)
    for field in Posterior._fields:
        torch.testing.assert_close(getattr(full, field), getattr(resumed, field), msg=field)

    with pytest.raises(ValueError, match="L = 4"):
        wm.observe(torch.randn(2, 5, wm.embedding_dim), action, state=state, belief=belief)
    with pytest.raises(ValueError, match="L \\+ 1 = 5"):
        wm.observe(emb, action)


def test_float_frames_in_unit_range_are_rejected():
    # ToTensorImage-style [0, 1] floats would quantise to one constant level: refuse them.
    from mspp_torchrl.world_model import preprocess_pixels

    with pytest.raises(ValueError, match="pixels must hold integer values"):
        preprocess_pixels(torch.rand(3, 8, 8))
    whole = torch.randint(0, 256, (3, 8, 8)).float()
    assert torch.equal(preprocess_pixels(whole, dequantize=False),
                       preprocess_pixels(whole.to(torch.uint8), dequantize=False))


# ------------------------------------------------------------------------------------------
# (i) sequences that run over episode ends (replay cross_episodes=True): is_init restarts
def _episodes_batch(batch: int, lengths: list[int], *, pixels: bool = False) -> TensorDict:
    """``[batch, sum(lengths)]`` rows: consecutive episodes of ``lengths`` steps (the first
    may be the tail of a longer one). Each episode has its own ``o_0 .. o_n``: its last
    ``("next", observation)`` (a terminal one) is not the next episode's first observation.
    ``is_init`` is ``True`` at every episode's first row, as the replay samples it."""
    obs_key = "pixels" if pixels else "observation"
    parts = []
    for n in lengths:
        if pixels:
            obs = torch.randint(0, 256, (batch, n + 1, *PIXELS), dtype=torch.uint8)
        else:
            obs = torch.randn(batch, n + 1, OBS_DIM)
        is_init = torch.zeros(batch, n, 1, dtype=torch.bool)
        is_init[:, 0] = True
        terminated = torch.zeros(batch, n, 1, dtype=torch.bool)
        terminated[:, -1] = True
        parts.append(TensorDict({
            obs_key: obs[:, :-1],
            "action": torch.rand(batch, n, ACT_DIM) * 2 - 1,
            "is_init": is_init,
            "next": {obs_key: obs[:, 1:], "reward": torch.randn(batch, n, 1),
                     "terminated": terminated, "done": terminated.clone()},
        }, batch_size=[batch, n]))
    return torch.cat(parts, dim=1)


@pytest.mark.parametrize("pixels", [False, True], ids=["states", "pixels"])
def test_window_over_an_episode_end_equals_its_two_episodes(pixels):
    """A window of 3 steps of episode A (the last one terminal) and 4 of episode B gives, row
    for row, the latents and the losses of a window of A's 3 steps and one of B's 4 steps with
    the same noise: the latent restarts at B's first row from B's own first observation, and
    no term holds the jump from A's terminal observation into B.

    Same noise: state model, real noise; A's window draws exactly what the long window draws
    before B starts (the first posterior, then a prior and a posterior sample per step), and
    the restart draws one posterior sample for the batch, as B's window does first, so running
    B's window right after A's continues the same random stream. Pixel model: all noise zero
    (the restart encodes B's first frame in a pass of its own, with its own dequantisation).
    """
    wm = _pixel_model() if pixels else _state_model()
    loss_fn = WorldModelLoss(wm)
    len_a, len_b = 3, 4
    window = _episodes_batch(2, [len_a, len_b], pixels=pixels)
    part_a, part_b = window[:, :len_a].clone(), window[:, len_a:].clone()
    noise = _zero_noise if pixels else contextlib.nullcontext
    with noise():
        torch.manual_seed(1)
        out_a, out_b = _values(loss_fn(part_a)), _values(loss_fn(part_b))
        torch.manual_seed(1)
        out = _values(loss_fn(window))
    for key in out:  # every term is a mean over the rows: the rows' weighted mean
        expected = (len_a * out_a[key] + len_b * out_b[key]) / (len_a + len_b)
        assert out[key] == pytest.approx(expected, rel=1e-5, abs=1e-6), key
    for key in ("state", "belief"):
        torch.testing.assert_close(
            window["next", key], torch.cat([part_a["next", key], part_b["next", key]], 1)
        )
    assert (window["next", "belief"][:, :len_a] != 0).all()

    # Control: without is_init the long window filters through the episode end, and B's rows
    # come out different (so the equality above is the restart's doing).
    blind = window.exclude("is_init")
    with noise():
        torch.manual_seed(1)
        loss_fn(blind)
    assert not torch.allclose(blind["next", "belief"][:, len_a:], part_b["next", "belief"])


def test_mixed_restarts_in_one_batch_match_each_episode_alone():
    """Three windows in one batch: starts at rows 2; none; 1 and 4. Each window's latents and
    per-row losses are those of its episodes computed one by one (zero noise, so each piece
    can be filtered on its own), and a window without a start is untouched by its
    neighbours' restarts."""
    wm = _state_model()
    loss_fn = WorldModelLoss(wm)
    layouts = [[2, 4], [6], [1, 3, 2]]
    windows = [_episodes_batch(1, lengths) for lengths in layouts]
    mixed = torch.cat(windows, dim=0)
    with _zero_noise():
        out = _values(loss_fn(mixed))
        per_row = {key: [] for key in out}
        for i, (w, lengths) in enumerate(zip(windows, layouts)):
            t = 0
            for n in lengths:
                piece = w[:, t:t + n].clone()
                values = _values(loss_fn(piece))
                for key in per_row:
                    per_row[key] += [values[key]] * n
                for key in ("state", "belief"):
                    torch.testing.assert_close(mixed["next", key][i, t:t + n],
                                               piece["next", key][0])
                t += n
    for key in out:
        assert out[key] == pytest.approx(sum(per_row[key]) / 18, rel=1e-5, abs=1e-6), key


@pytest.mark.parametrize("pixels", [False, True], ids=["states", "pixels"])
@pytest.mark.parametrize("flags", ["absent", "row 0", "none set"])
def test_no_start_inside_the_window_changes_nothing(pixels, flags):
    """is_init absent, True at row 0 only (every sampled slice), or all False: the same loss,
    latents and random draws, bit for bit."""
    wm = _pixel_model() if pixels else _state_model()
    loss_fn = WorldModelLoss(wm)
    batch = _batch(2, 5, pixels=pixels)
    reference = batch.clone()
    if flags != "absent":
        is_init = torch.zeros(2, 5, 1, dtype=torch.bool)
        is_init[:, 0] = flags == "row 0"
        batch["is_init"] = is_init
    torch.manual_seed(3)
    ref = loss_fn(reference)
    ref_after = torch.rand(1)
    torch.manual_seed(3)
    out = loss_fn(batch)
    assert torch.rand(1) == ref_after  # the same number of random draws
    for key in ref.keys():
        assert torch.equal(out[key], ref[key]), key
    for key in ("state", "belief"):
        assert torch.equal(batch["next", key], reference["next", key])


def test_restart_encodes_only_the_restarting_rows():
    wm = _state_model()
    rows = []
    wm.encoder.register_forward_hook(lambda mod, args, out: rows.append(args[0].shape[0]))
    loss_fn = WorldModelLoss(wm)
    loss_fn(_batch(3, 6))
    assert rows == [3 * 7]  # o_0 .. o_L of every window, in one call
    rows.clear()
    batch = _episodes_batch(3, [2, 1, 3])  # starts at rows 2 and 3 of every window
    loss_fn(batch)
    assert sorted(rows) == [3 * 2, 3 * 7]  # plus the first observations of 6 new episodes
    assert loss_fn.tensor_keys.is_init == "is_init"


def test_restarts_reach_gradients_of_the_new_episode_observation():
    """The new episode's first observation (the root ``observation`` of its first row)
    conditions the restart, so it gets a gradient; the loss reads no other root but row 0's."""
    wm = _state_model()
    loss_fn = WorldModelLoss(wm)
    batch = _episodes_batch(2, [3, 3])
    obs = batch["observation"].clone().requires_grad_(True)
    batch["observation"] = obs
    out = loss_fn(batch)
    (out["loss_model_reco"] + out["loss_model_reward"] + out["loss_model_kl"]).backward()
    grad = obs.grad.abs().sum(-1)
    assert (grad[:, 0] > 0).all()  # the window's o_0
    assert (grad[:, 3] > 0).all()  # row 3: the new episode's o_0, read by the restart
    # The other rows' own observations are the previous rows' ("next", observation): the
    # loss reads those, not the root copies.
    assert (grad[:, [1, 2, 4, 5]] == 0).all()


def test_observe_restart_arguments_are_checked():
    wm = _state_model()
    emb, action = torch.randn(2, 5, wm.embedding_dim), torch.rand(2, 4, ACT_DIM)
    starts = torch.tensor([[False, False, True, False]] * 2)
    with pytest.raises(ValueError, match="init_embedding.*required"):
        wm.observe(emb, action, is_init=starts)
    with pytest.raises(ValueError, match=r"is_init must have shape \[\*batch, L\] = \[2, 4\]"):
        wm.observe(emb, action, is_init=starts[:, :3])
    with pytest.raises(ValueError, match="init_embedding must have shape"):
        wm.observe(emb, action, is_init=starts, init_embedding=torch.randn(2, 4, 3))
    # Starts at row 0 only need no init_embedding (the window starts there anyway).
    first = torch.zeros(2, 4, 1, dtype=torch.bool)
    first[:, 0] = True
    assert wm.observe(emb, action, is_init=first).state.shape == (2, 4, wm.state_dim)
    batch = _episodes_batch(2, [2, 2])
    batch["is_init"] = torch.ones(2, 4, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"'is_init' must have shape \[\*batch, L\]"):
        WorldModelLoss(wm)(batch)


def test_api_pages_list_every_settable_key_with_its_default():
    """TorchRL-style: each loss's API page lists its _AcceptedKeys and their defaults."""
    import dataclasses
    from pathlib import Path

    from mspp_torchrl.objectives import PruningActorsLoss

    docs = Path(__file__).resolve().parents[1] / "docs" / "api"
    for loss, page in ((WorldModelLoss, "world_model.md"), (PruningActorsLoss, "objectives.md")):
        text = (docs / page).read_text()
        for f in dataclasses.fields(loss._AcceptedKeys):
            default = f"`{f.default!r}`".replace("'", '"') if f.default is not None else "`None`"
            assert f"| `{f.name}` | {default}" in text, (page, f.name)


def test_wrong_obs_shape_is_named():
    """Issue 23: not `shape '[-1, 4]' is invalid for input of size 5`."""
    wm = RSSMWorldModel(obs_shape=(4,), action_dim=ACT_DIM, **SIZES)
    with pytest.raises(ValueError) as err:
        wm.encode(torch.randn(2, 3, 5))
    assert str(err.value) == ("obs_shape (4,) does not match observation (5,) "
                              "(observations of shape (2, 3, 5))")
    pixel = RSSMWorldModel(obs_shape=PIXELS, action_dim=ACT_DIM, **SIZES)
    with pytest.raises(ValueError, match=r"^obs_shape \(3, 64, 64\) does not match observation "
                                         r"\(3, 32, 32\) "):
        pixel.encode(torch.zeros(2, 3, 32, 32, dtype=torch.uint8))
    # The loss path (embed of preprocessed frames) says the same.
    batch = TensorDict({"observation": torch.randn(2, 3, 5), "action": torch.zeros(2, 3, 1),
                        ("next", "observation"): torch.randn(2, 3, 5),
                        ("next", "reward"): torch.zeros(2, 3, 1)}, [2, 3])
    with pytest.raises(ValueError, match=r"^obs_shape \(4,\) does not match observation \(5,\)"):
        WorldModelLoss(wm)(batch)
