"""World-model update time: ours (``WorldModelLoss``) against TorchRL's ``DreamerModelLoss``.

One update = loss forward + backward + gradient clipping at 100 + Adam step, the same on both
sides, at the paper's sizes (state 30, belief 200, hidden 200, embedding 1024):

* ``states``: 50 x 50 batch of 5-dim observations (cartpole), action dim 1, MLP encoder and
  decoder (2 hidden ELU layers of 200) on both sides;
* ``pixels``: 16 x 50 batch of 3 x 64 x 64 frames, TorchRL's ``ObsEncoder``/``ObsDecoder`` on
  both sides. Ours reads uint8 frames and does the 5-bit preprocessing and dequantisation
  *inside* the timed update (that is what the loss does). TorchRL's pipeline expects float
  frames: they are converted once, *outside* the timed region (its example does it in the env
  transforms before the replay buffer), so TorchRL is not charged for it.

TorchRL's world model is built the way its Dreamer example builds it: ``ObsEncoder`` (or an MLP),
``RSSMPrior``/``RSSMPosterior`` wrapped in ``RSSMRollout``, ``ObsDecoder`` (or an MLP) and a
reward MLP behind unit-scale ``IndependentNormal`` heads, all as tensordict modules with the
example's key names, joined by ``WorldModelWrapper``, trained by ``DreamerModelLoss`` with its
defaults (free nats 3, per-step clamp). Its input carries the zero ``state``/``belief`` primer.

Two more columns time prototypes of a faster ``RSSMWorldModel.observe`` (benchmark code, not
the library's; see `prototype_observe`): ``ours+unbind`` takes the per-step inputs with
``unbind`` instead of indexing inside the loop, ``ours+unbind+precompute`` also computes the
embedding half of the posterior's first Linear (and the action half of the prior's) for all
steps in one matmul before the loop. Both draw the same random numbers in the same order, so
their losses and gradients match ``observe``'s to float precision (checked before timing).

Each case: warm-up updates, then ``repeats`` rounds that time one update of every variant in
turn (interleaved, so a change in machine load hits all of them alike); the median is
reported, with the min and the load average. Run::

    python benchmarks/bench_world_model.py --json bench_world_model.json

``--bf16`` adds two columns: ``ours_bf16`` (``WorldModelLoss(precision="bf16")``: the
networks under bfloat16 autocast, the KL and the loss terms in float32) and ``torchrl_bf16``
(TorchRL's update under the same autocast, like for like).

Options: ``--cases states pixels``, ``--repeats-states``, ``--repeats-pixels``, ``--warmup``,
``--threads``, ``--no-prototype``, ``--bf16``, ``--device`` (default ``cpu``; CUDA timings
synchronise after each update), ``--profile`` (torch.profiler table of one update of ours).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
import torchrl
from tensordict import TensorDict
from tensordict.nn import TensorDictModule as Mod
from tensordict.nn import TensorDictSequential as Seq
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import (
    MLP,
    IndependentNormal,
    ObsDecoder,
    ObsEncoder,
    RSSMPosterior,
    RSSMPrior,
    RSSMRollout,
    SafeModule,
    SafeProbabilisticModule,
    SafeProbabilisticTensorDictSequential,
    WorldModelWrapper,
)
from torchrl.objectives import DreamerModelLoss

from mspp_torchrl.precision import cpu_features, cpu_line
from mspp_torchrl.world_model import Posterior, RSSMWorldModel, WorldModelLoss, gaussian_kl

STATE, BELIEF, HIDDEN, EMBED = 30, 200, 200, 1024
OBS_DIM, ACT_DIM = 5, 1
PIXELS = (3, 64, 64)
GRAD_CLIP = 100.0
LR, EPS = 1e-3, 1e-7


# ------------------------------------------------------------------------------------------
# TorchRL's world model, wired as in its Dreamer example
def _normal_head(module: nn.Module, in_keys, out_key, event_dim: int):
    """A unit-scale ``IndependentNormal`` head over ``module``'s output (example style)."""
    loc = ("next", "loc") if isinstance(out_key, tuple) else "loc"
    return SafeProbabilisticTensorDictSequential(
        SafeModule(module, in_keys=in_keys, out_keys=[loc]),
        SafeProbabilisticModule(
            in_keys=[loc],
            out_keys=[out_key],
            distribution_class=IndependentNormal,
            distribution_kwargs={"scale": 1.0, "event_dim": event_dim},
        ),
    )


def torchrl_world_model(pixels: bool) -> tuple[WorldModelWrapper, str]:
    """TorchRL's Dreamer world model at our sizes; returns it and its observation key."""
    obs_key = "pixels" if pixels else "observation"
    if pixels:
        encoder: nn.Module = ObsEncoder(channels=32, num_layers=4, in_channels=3)
        decoder: nn.Module = ObsDecoder(channels=32, num_layers=4, latent_dim=STATE + BELIEF)
    else:
        act = nn.ELU
        encoder = MLP(
            in_features=OBS_DIM,
            out_features=EMBED,
            depth=2,
            num_cells=HIDDEN,
            activation_class=act,
        )
        decoder = MLP(
            in_features=STATE + BELIEF,
            out_features=OBS_DIM,
            depth=2,
            num_cells=HIDDEN,
            activation_class=act,
        )
    prior = RSSMPrior(
        Bounded(-1.0, 1.0, shape=(ACT_DIM,)),
        hidden_dim=HIDDEN,
        rnn_hidden_dim=BELIEF,
        state_dim=STATE,
        action_dim=ACT_DIM,
    )
    posterior = RSSMPosterior(
        hidden_dim=HIDDEN, state_dim=STATE, rnn_hidden_dim=BELIEF, obs_embed_dim=EMBED
    )
    reward = MLP(
        in_features=STATE + BELIEF,
        out_features=1,
        depth=2,
        num_cells=HIDDEN,
        activation_class=nn.ELU,
    )
    rollout = RSSMRollout(
        Mod(
            prior,
            in_keys=["state", "belief", "action"],
            out_keys=[("next", "prior_mean"), ("next", "prior_std"), "_", ("next", "belief")],
        ),
        Mod(
            posterior,
            in_keys=[("next", "belief"), ("next", "encoded_latents")],
            out_keys=[("next", "posterior_mean"), ("next", "posterior_std"), ("next", "state")],
        ),
    )
    latent = [("next", "state"), ("next", "belief")]
    transition = Seq(
        Mod(encoder, in_keys=[("next", obs_key)], out_keys=[("next", "encoded_latents")]),
        rollout,
        _normal_head(decoder, latent, ("next", f"reco_{obs_key}"), 3 if pixels else 1),
    )
    reward_model = _normal_head(reward, latent, ("next", "reward"), 1)
    return WorldModelWrapper(transition, reward_model), obs_key


# ------------------------------------------------------------------------------------------
# Prototypes of a faster ``observe`` (measured here, not library code)
def prototype_observe(wm: RSSMWorldModel, *, precompute: bool) -> Callable[..., Posterior]:
    """``wm.observe`` with the per-step inputs taken by ``unbind`` instead of indexing.

    ``observe`` reads ``embedding[..., t, :]`` inside its loop. The backward of each such
    index allocates a zero tensor of the *whole* embedding (``[B, L + 1, E]``: 10 MB at 50 x 50
    x 1024) and adds it into the embedding's gradient: ``L + 1`` fills and adds of the full
    tensor, O(L^2) memory traffic (``aten::fill_`` and ``aten::add_`` in the profile).
    ``embedding.unbind(-2)`` has a single backward (a stack). This prototype does that.

    With ``precompute=True`` it also hoists the input halves of the first Linears out of the
    loop: posterior ``Linear([h, e]) = W_h h + (W_e e + b)`` with ``W_e e + b`` for all L + 1
    steps in one ``[B (L + 1), E] x [E, hidden]`` matmul; prior ``Linear([s, a]) = W_s s +
    (W_a a + b)`` likewise. Random numbers are drawn exactly as ``observe`` draws them (the
    prior sample's noise, then the posterior's, per step), so with the same seed the results
    agree with ``observe`` to float precision.
    """
    post_lin, post_act, post_out, post_split = wm.posterior.obs_rnn_to_post_projector
    prior_lin, prior_act = wm.prior.action_state_projector
    rnn, to_prior = wm.prior.rnn, wm.prior.rnn_to_prior_projector
    h_dim, s_dim = wm.belief_dim, wm.state_dim

    def posterior(belief, emb_part):
        pre = F.linear(belief, post_lin.weight[:, :h_dim]) + emb_part
        mean, std = post_split(post_out(post_act(pre)))
        return mean, std, mean + torch.randn_like(std) * std

    def observe(embedding: torch.Tensor, action: torch.Tensor, **_) -> Posterior:
        state, belief = wm.initial(embedding.shape[:-2], embedding.device)
        if not precompute:
            embs, acts = embedding.unbind(-2), action.unbind(-2)
            _, _, state = wm.posterior_step(belief, embs[0])
            out = []
            for t, a_t in enumerate(acts):
                p_mean, p_std, _, belief = wm.prior_step(state, belief, a_t)
                q_mean, q_std, state = wm.posterior_step(belief, embs[t + 1])
                out.append((state, belief, p_mean, p_std, q_mean, q_std))
            return Posterior(*(torch.stack(x, dim=-2) for x in zip(*out)))
        emb_parts = F.linear(embedding, post_lin.weight[:, h_dim:], post_lin.bias).unbind(-2)
        act_parts = F.linear(action, prior_lin.weight[:, s_dim:], prior_lin.bias).unbind(-2)
        w_state = prior_lin.weight[:, :s_dim]
        _, _, state = posterior(belief, emb_parts[0])
        out = []
        for t, a_part in enumerate(act_parts):
            belief = rnn(prior_act(F.linear(state, w_state) + a_part), belief)
            p_mean, p_std = to_prior(belief)
            torch.randn_like(p_std)  # the prior sample's noise, drawn (unused) as in observe
            q_mean, q_std, state = posterior(belief, emb_parts[t + 1])
            out.append((state, belief, p_mean, p_std, q_mean, q_std))
        return Posterior(*(torch.stack(x, dim=-2) for x in zip(*out)))

    return observe


PROTOTYPES = {"ours+unbind": False, "ours+unbind+precompute": True, "ours+unbind+onepass": False}
PIXEL_ONLY = {"ours+unbind+onepass"}


def fused_preprocess_pixels(pixels: torch.Tensor, bit_depth: int = 5) -> torch.Tensor:
    """``preprocess_pixels`` (with dequantisation) in one allocation: integer division on
    uint8, then in-place add/div/sub. Same distribution, about half the time."""
    out = torch.floor_divide(pixels, 2 ** (8 - bit_depth)).float()
    return out.add_(torch.rand_like(out)).div_(2**bit_depth).sub_(0.5)


class OnePassLoss(WorldModelLoss):
    """Prototype of a ``WorldModelLoss.forward`` that preprocesses the frames once.

    ``WorldModelLoss`` preprocesses o_0..o_L for the encoder and then o_1..o_L again for the
    reconstruction target, with fresh dequantisation noise (two passes of ~7 elementwise ops
    over [B, L, 3, 64, 64]). Here both read one dequantised tensor (as PlaNet's reference code
    does: the target is the same noisy frame the encoder saw), made by the fused function.
    """

    def forward(self, tensordict):
        keys, wm = self.tensor_keys, self.world_model
        time_dim = -1 - len(wm.obs_shape)
        obs = torch.cat(
            [
                tensordict.get(keys.observation).narrow(time_dim, 0, 1),
                tensordict.get(("next", keys.observation)),
            ],
            dim=time_dim,
        )
        x = fused_preprocess_pixels(obs, wm.bit_depth) if wm.from_pixels else obs.float()
        batch = x.shape[: x.ndim - len(wm.obs_shape)]
        embedding = wm.encoder(x.reshape(-1, *wm.obs_shape)).reshape(*batch, wm.embedding_dim)
        post = wm.observe(embedding, tensordict.get(keys.action))
        target = x.narrow(time_dim, 1, x.shape[time_dim] - 1)
        obs_dims = tuple(range(-len(wm.obs_shape), 0))
        reco = 0.5 * (wm.decode(post.state, post.belief) - target).pow(2).sum(obs_dims)
        reward = tensordict.get(("next", keys.reward))
        reward_nll = 0.5 * (wm.reward(post.state, post.belief) - reward).pow(2).sum(-1)
        kl = gaussian_kl(post.posterior_mean, post.posterior_std, post.prior_mean, post.prior_std)
        tensordict.set(("next", keys.state), post.state.detach())
        tensordict.set(("next", keys.belief), post.belief.detach())
        return TensorDict(
            {
                "loss_model_reco": self.reco_scale * reco.mean(),
                "loss_model_reward": self.reward_scale * reward_nll.mean(),
                "loss_model_kl": self.kl_scale * kl.clamp_min(self.free_nats).mean(),
                "kl": kl.mean().detach(),
            },
            batch_size=[],
        )


def _loss_class(prototype: str | None):
    return OnePassLoss if prototype == "ours+unbind+onepass" else WorldModelLoss


# ------------------------------------------------------------------------------------------
# Updates
def _data(batch: int, seq_len: int, pixels: bool, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    if pixels:
        obs = torch.randint(0, 256, (batch, seq_len + 1, *PIXELS), dtype=torch.uint8, generator=g)
    else:
        obs = torch.randn(batch, seq_len + 1, OBS_DIM, generator=g)
    return {
        "obs": obs,
        "action": torch.rand(batch, seq_len, ACT_DIM, generator=g) * 2 - 1,
        "reward": torch.randn(batch, seq_len, 1, generator=g),
    }


def _step_fn(loss_fn, params, batch_of: Callable[[], TensorDict], split_output: bool,
             bf16: bool = False):
    """One update; ``bf16`` runs the loss's forward under bfloat16 autocast (TorchRL's side,
    which has no precision setting of its own)."""
    opt = torch.optim.Adam(params, lr=LR, eps=EPS)
    device = params[0].device

    def step() -> float:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = loss_fn(batch_of())
        if split_output:
            out = out[0]
        loss = (out["loss_model_reco"] + out["loss_model_reward"] + out["loss_model_kl"]).float()
        opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP)
        opt.step()
        return float(loss.detach().sum())  # (a device sync)

    return step


def ours_update(data, pixels: bool, *, prototype: str | None = None, precision: str = "fp32",
                device: str | torch.device = "cpu"):
    """Our update; returns ``(step, parameter count, world model)``."""
    torch.manual_seed(0)
    wm = RSSMWorldModel(
        obs_shape=PIXELS if pixels else (OBS_DIM,),
        action_dim=ACT_DIM,
        state_dim=STATE,
        belief_dim=BELIEF,
        hidden_dim=HIDDEN,
        embedding_dim=EMBED,
    ).to(device)
    if prototype is not None:
        wm.observe = prototype_observe(wm, precompute=PROTOTYPES[prototype])
    kwargs = {} if prototype is not None else {"precision": precision}
    loss_fn = _loss_class(prototype)(wm, free_nats=3.0, **kwargs)
    params = list(loss_fn.parameters())
    batch = _our_batch(data, loss_fn.tensor_keys.observation).to(device)
    return _step_fn(loss_fn, params, lambda: batch, False), sum(p.numel() for p in params), wm


def _our_batch(data, key) -> TensorDict:
    obs, (b, seq_len) = data["obs"], data["action"].shape[:2]
    return TensorDict(
        {
            key: obs[:, :-1],
            "action": data["action"],
            "next": {key: obs[:, 1:], "reward": data["reward"]},
        },
        batch_size=[b, seq_len],
    )


def torchrl_update(data, pixels: bool, *, bf16: bool = False,
                   device: str | torch.device = "cpu"):
    """TorchRL's update; returns ``(step, parameter count)``."""
    torch.manual_seed(0)
    world_model, obs_key = torchrl_world_model(pixels)
    world_model = world_model.to(device)
    loss_fn = DreamerModelLoss(world_model)
    if not pixels:
        loss_fn.set_keys(pixels=obs_key, reco_pixels=f"reco_{obs_key}")
    obs, (b, seq_len) = data["obs"], data["action"].shape[:2]
    # Float frames, converted outside the timed region (TorchRL's env transforms do it).
    next_obs = obs[:, 1:].float().div(255.0) - 0.5 if pixels else obs[:, 1:]
    batch = TensorDict(
        {
            "state": torch.zeros(b, seq_len, STATE),
            "belief": torch.zeros(b, seq_len, BELIEF),
            "action": data["action"],
            "next": {obs_key: next_obs.contiguous(), "reward": data["reward"]},
        },
        batch_size=[b, seq_len],
    ).to(device)
    params = list(world_model.parameters())
    # The loss renames ("next", "reward") on a shallow copy; hand it a fresh shallow copy.
    return (_step_fn(loss_fn, params, lambda: batch.copy(), True, bf16=bf16),
            sum(p.numel() for p in params))


def check_prototype(data, pixels: bool, prototype: str) -> float:
    """Largest relative difference of a prototype's loss figures and gradients from ours.

    Same weights, same seed, a 4-sequence slice of the data. The one-pass prototype changes
    which dequantisation noise the target gets, so it is compared with all noise set to zero.
    """
    ref = ours_update(data, pixels)[2]
    proto = ours_update(data, pixels, prototype=prototype)[2]
    proto.load_state_dict(ref.state_dict())
    small = {k: v[:4] for k, v in data.items()}
    zero = prototype in PIXEL_ONLY
    saved = torch.rand_like, torch.randn_like
    figures, grads = [], []
    try:
        if zero:
            torch.rand_like = torch.randn_like = lambda x, *a, **k: torch.zeros_like(x)
        for wm, cls in ((ref, WorldModelLoss), (proto, _loss_class(prototype))):
            loss_fn = cls(wm)
            torch.manual_seed(42)
            out = loss_fn(_our_batch(small, loss_fn.tensor_keys.observation))
            (out["loss_model_reco"] + out["loss_model_reward"] + out["loss_model_kl"]).backward()
            figures.append([out[k].item() for k in ("loss_model_reco", "loss_model_reward", "kl")])
            grads.append(torch.cat([p.grad.flatten() for p in wm.parameters()]))
    finally:
        torch.rand_like, torch.randn_like = saved
    worst = max(abs(a - b) / max(abs(a), 1e-12) for a, b in zip(*figures))
    worst = max(worst, float((grads[0] - grads[1]).norm() / grads[0].norm()))
    if worst > 1e-4:
        raise AssertionError(f"{prototype}: losses/gradients differ from observe's: {figures}")
    return worst


# ------------------------------------------------------------------------------------------
def run_case(
    name: str, pixels: bool, batch: int, seq_len: int, repeats: int, warmup: int, prototype: bool,
    bf16: bool = False, device: str = "cpu",
) -> dict:
    data = _data(batch, seq_len, pixels)
    variants: dict[str, Callable[[], float]] = {}
    params, checks = {}, {}
    variants["ours"], params["ours"], _ = ours_update(data, pixels, device=device)
    variants["torchrl"], params["torchrl"] = torchrl_update(data, pixels, device=device)
    if bf16:
        variants["ours_bf16"], params["ours_bf16"], _ = ours_update(
            data, pixels, precision="bf16", device=device)
        variants["torchrl_bf16"], params["torchrl_bf16"] = torchrl_update(
            data, pixels, bf16=True, device=device)
    if prototype:
        for key in PROTOTYPES:
            if key in PIXEL_ONLY and not pixels:
                continue
            checks[key] = check_prototype(data, pixels, key)
            variants[key], params[key], _ = ours_update(data, pixels, prototype=key,
                                                        device=device)
    for _ in range(warmup):
        for step in variants.values():
            step()
    times: dict[str, list[float]] = {k: [] for k in variants}
    load_before = os.getloadavg()
    for _ in range(repeats):
        for key, step in variants.items():
            t0 = time.perf_counter()
            step()
            times[key].append(time.perf_counter() - t0)
    load_after = os.getloadavg()
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "case": name,
        "batch": batch,
        "seq_len": seq_len,
        "repeats": repeats,
        "warmup": warmup,
        "median_s": med,
        "min_s": {k: min(v) for k, v in times.items()},
        "times_s": times,
        "ratio_over_torchrl": {k: v / med["torchrl"] for k, v in med.items()},
        "ratio_ours_over_torchrl": med["ours"] / med["torchrl"],
        "parameters": params,
        "prototype_max_rel_diff": checks,
        "loadavg_1min_before_after": [load_before[0], load_after[0]],
    }


def profile_ours(pixels: bool, batch: int, seq_len: int, rows: int = 25,
                 precision: str = "fp32", device: str = "cpu") -> str:
    from torch.profiler import ProfilerActivity, profile

    step = ours_update(_data(batch, seq_len, pixels), pixels, precision=precision,
                       device=device)[0]
    step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--cases", nargs="+", default=["states", "pixels"], choices=["states", "pixels"]
    )
    parser.add_argument("--repeats-states", type=int, default=15)
    parser.add_argument("--repeats-pixels", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--states-batch", type=int, nargs=2, default=[50, 50], metavar=("B", "L"))
    parser.add_argument("--pixels-batch", type=int, nargs=2, default=[16, 50], metavar=("B", "L"))
    parser.add_argument("--no-prototype", dest="prototype", action="store_false")
    parser.add_argument("--bf16", action="store_true",
                        help="also time ours and TorchRL's update in bfloat16")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:<n>)")
    parser.add_argument("--profile", action="store_true", help="print a profile of ours")
    parser.add_argument("--json", type=str, default=None, help="write every figure here")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    info = {
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "threads": torch.get_num_threads(),
        "device": args.device,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.uname().processor,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "cpu": cpu_features(),
    }
    print(
        f"torch {info['torch']}, torchrl {info['torchrl']}, {info['threads']} threads, "
        f"{info['cpu_count']} CPUs, {info['platform']}"
    )
    print(cpu_line(info["cpu"]))
    results = []
    t_start = time.perf_counter()
    for case in args.cases:
        pixels = case == "pixels"
        batch, seq_len = args.pixels_batch if pixels else args.states_batch
        repeats = args.repeats_pixels if pixels else args.repeats_states
        res = run_case(case, pixels, batch, seq_len, repeats, args.warmup, args.prototype,
                       bf16=args.bf16, device=args.device)
        results.append(res)
        med = res["median_s"]
        line = (
            f"{case:>6} {batch}x{seq_len}: ours {med['ours']:.3f} s, "
            f"torchrl {med['torchrl']:.3f} s, ours/torchrl {res['ratio_ours_over_torchrl']:.2f}"
        )
        for key in [*(["ours_bf16", "torchrl_bf16"] if args.bf16 else []),
                    *(PROTOTYPES if args.prototype else ())]:
            if key not in med:
                continue
            line += f" | {key} {med[key]:.3f} s ({res['ratio_over_torchrl'][key]:.2f}x)"
        line += f"  [median of {repeats}; load {res['loadavg_1min_before_after'][0]:.1f}]"
        print(line, flush=True)
        if args.profile:
            for precision in ("fp32", "bf16") if args.bf16 else ("fp32",):
                print(f"Profile of ours ({precision}), {case}:")
                print(profile_ours(pixels, batch, seq_len, precision=precision,
                                   device=args.device))
    report = {**info, "total_wall_s": time.perf_counter() - t_start, "results": results}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
        print(f"wrote {args.json}")
    return report


if __name__ == "__main__":
    main()
