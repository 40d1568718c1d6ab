"""The world-model objective: the ELBO of paper Eq. 1 as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.objectives import LossModule

from mspp_torchrl.arguments import check_number, with_defaults
from mspp_torchrl.precision import autocast, check_precision
from mspp_torchrl.world_model.rssm import RSSMWorldModel

__all__ = ["WorldModelLoss", "gaussian_kl"]


def gaussian_kl(
    mean_q: torch.Tensor, std_q: torch.Tensor, mean_p: torch.Tensor, std_p: torch.Tensor
) -> torch.Tensor:
    """KL(q || p) of diagonal Gaussians, summed over the last dim.

    Examples:
        >>> z = torch.zeros(1, 2)
        >>> gaussian_kl(z, torch.ones(1, 2), z + 1, torch.ones(1, 2))  # 2 dims x 0.5
        tensor([1.])
    """
    var_ratio = (std_q / std_p).pow(2)
    kl = 0.5 * (var_ratio + ((mean_q - mean_p) / std_p).pow(2) - 1 - var_ratio.log())
    return kl.sum(-1)


class WorldModelLoss(LossModule):
    """Negative ELBO of the RSSM (paper Eq. 1): reconstruction + reward NLL + clipped KL.

    Input: a ``[*batch, L]`` tensordict of consecutive transitions (as a `SliceSampler`
    gives): the observation ``o_t``, ``action`` ``a_t``, ``("next", observation)`` ``o_{t+1}``
    and ``("next", "reward")`` ``r_{t+1}``. The model filters from ``o_0`` (zero belief, like
    the acting policy at an episode start) through the L actions (see
    [`RSSMWorldModel.observe`][mspp_torchrl.world_model.RSSMWorldModel.observe]).

    Sequences that run over episode ends (``make_sequence_replay(..., cross_episodes=True)``)
    carry ``is_init``: at a row t >= 1 where it is ``True`` a new episode starts, and the
    latent restarts as the acting policy's does, from the zero belief and the posterior of
    that row's own observation (not the ``("next", observation)`` of row t - 1, the last
    observation of the episode before). The loss terms stay on every row's ``"next"``
    entries, all of them real transitions: row t - 1's is the ending episode's last one (a
    terminal observation and reward included), row t's the new episode's first one. The jump
    from one episode into the next is in no term. Only the observations of those rows are
    encoded in addition; without ``is_init``, or with it ``True`` at row 0 only, the loss is
    exactly that of a single-episode batch.

    Each term is averaged over batch and time and summed over its own dims only, so its value
    does not depend on the batch size (TorchRL's ``DreamerModelLoss`` also sums a state
    observation's batch and time dims):

    - ``loss_model_reco``: ``0.5 * ||o_{t+1} - decoder(s_{t+1}, h_{t+1})||^2`` summed over the
      observation's dims (unit-variance Gaussian NLL up to a constant),
    - ``loss_model_reward``: ``0.5 * (r_{t+1} - reward(s_{t+1}, h_{t+1}))^2``,
    - ``loss_model_kl``: ``max(KL(q(s_{t+1}) || p(s_{t+1})), free_nats)``, the KL summed over the
      state dims and clipped per step before the mean (as the paper's reference code does),
    - ``loss_model_continue``, only for a model with a continuation head (``continue_head=True``,
      not in the paper): the Bernoulli NLL of ``c_{t+1} = 1 - terminated_{t+1}`` under
      ``continuation(s_{t+1}, h_{t+1})`` (``("next", "terminated")``; a time-limit end,
      ``truncated``, is not an end of the task and keeps ``c = 1``).

    The output also holds the unclipped ``kl`` as a detached metric. The detached posterior
    latents are written into the input tensordict at ``("next", state)`` and
    ``("next", belief)`` (shape ``[*batch, L, dim]``): the start states of imagination, read
    by [`PruningActorsLoss`][mspp_torchrl.objectives.PruningActorsLoss] from ``batch["next"]``.

    Args:
        world_model: the [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel].
        free_nats: lower clip of the per-step KL (3 in the paper's code).
        kl_scale: weight of the KL term.
        kl_balance: ``None`` (the paper's plain KL) or alpha in (0, 1): the KL term becomes
            ``2 (alpha KL(sg(q) || p) + (1 - alpha) KL(q || sg(p)))`` (DreamerV2's KL
            balancing, scaled so that alpha = 0.5 has the plain KL's gradient), so the prior
            learns to predict the posterior faster than the posterior is pulled to the prior.
        reward_scale: weight of the reward term.
        reco_scale: weight of the reconstruction term.
        continue_scale: weight of the continuation term (read only with a continuation head).
        observation_key: observation entry; ``"pixels"`` for pixel models and
            ``"observation"`` otherwise when ``None``.
        precision: ``"fp32"`` or ``"bf16"``: with ``"bf16"`` the encoder, the filtering
            (prior and posterior networks), the decoder and the reward head run under
            bfloat16 autocast, while the latents carried from step to step, the KL and every
            loss term are computed in float32 (see
            [`mspp_torchrl.precision`][mspp_torchrl.precision]); the random draws are the
            same as in float32.

    Raises:
        ValueError: a bad argument, named with its value (see `check_arguments`).

    Examples:
        >>> from tensordict import TensorDict
        >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=4, belief_dim=8,
        ...                     hidden_dim=16, embedding_dim=16)
        >>> loss_fn = WorldModelLoss(wm)
        >>> batch = TensorDict({
        ...     "observation": torch.randn(3, 10, 5), "action": torch.rand(3, 10, 1),
        ...     "next": {"observation": torch.randn(3, 10, 5), "reward": torch.randn(3, 10, 1)},
        ... }, batch_size=[3, 10])
        >>> losses = loss_fn(batch)
        >>> sorted(k for k in losses.keys() if k.startswith("loss_"))
        ['loss_model_kl', 'loss_model_reco', 'loss_model_reward']
        >>> float(losses["loss_model_kl"]) >= 3.0
        True
        >>> batch["next", "belief"].shape
        torch.Size([3, 10, 8])

        ``is_init`` at row 0 only (as every sampled slice has it) leaves the loss as it is
        without the flag; an episode start inside the sequences (row 6) changes it:

        >>> def reco(is_init):
        ...     torch.manual_seed(0)
        ...     return loss_fn(batch.clone().set("is_init", is_init))["loss_model_reco"]
        >>> first = torch.zeros(3, 10, 1, dtype=torch.bool)
        >>> first[:, 0] = True
        >>> _ = torch.manual_seed(0)
        >>> bool(loss_fn(batch)["loss_model_reco"] == reco(first))
        True
        >>> later = first.clone()
        >>> later[:, 6] = True
        >>> bool(reco(first) == reco(later))
        False
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (set with `set_keys`).

        Attributes:
            observation: observation entry, read at the root (o_0) and under ``"next"``.
                ``None`` picks ``"pixels"`` or ``"observation"`` from the model.
            action: the action ``a_t``.
            reward: reward entry under ``"next"``.
            state: where the posterior state is written under ``"next"``.
            belief: where the posterior belief is written under ``"next"``.
            is_init: the episode-start flag (TorchRL's ``InitTracker``), read when present.
            terminated: the termination flag under ``"next"``, read by a model with a
                continuation head.
        """

        observation: NestedKey | None = None
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        state: NestedKey = "state"
        belief: NestedKey = "belief"
        is_init: NestedKey = "is_init"
        terminated: NestedKey = "terminated"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        world_model: RSSMWorldModel,
        *,
        free_nats: float = 3.0,
        kl_scale: float = 1.0,
        kl_balance: float | None = None,
        reward_scale: float = 1.0,
        reco_scale: float = 1.0,
        continue_scale: float = 1.0,
        observation_key: NestedKey | None = None,
        precision: str = "fp32",
    ):
        super().__init__()
        self.check_arguments(free_nats=free_nats, kl_scale=kl_scale, kl_balance=kl_balance,
                             reward_scale=reward_scale, reco_scale=reco_scale,
                             continue_scale=continue_scale, precision=precision)
        self.precision = precision
        self.world_model = world_model
        self.free_nats = float(free_nats)
        self.kl_scale = kl_scale
        self.kl_balance = None if kl_balance is None else float(kl_balance)
        self.reward_scale = reward_scale
        self.reco_scale = reco_scale
        self.continue_scale = continue_scale
        if observation_key is None:
            observation_key = "pixels" if world_model.from_pixels else "observation"
        self.set_keys(observation=observation_key)

    @classmethod
    def check_arguments(cls, **kwargs: Any) -> None:
        """Checks the loss's numeric arguments without building it (``__init__`` calls it).

        Args:
            **kwargs: any of ``free_nats`` (finite, >= 0), ``kl_scale`` (finite, >= 0),
                ``kl_balance`` (``None`` or in (0, 1)), ``reward_scale``, ``reco_scale`` and
                ``continue_scale`` (finite, > 0), ``precision`` (see
                [`check_precision`][mspp_torchrl.precision.check_precision]); the others take
                the constructor's defaults.

        Raises:
            ValueError: ``<argument>=<value!r>: <why>`` for the first bad one.
            TypeError: a name that is not one of the constructor's keyword arguments.

        Examples:
            >>> WorldModelLoss.check_arguments(free_nats=3.0, kl_balance=0.8)
            >>> WorldModelLoss.check_arguments(kl_balance=1.5)
            Traceback (most recent call last):
            ...
            ValueError: kl_balance=1.5: must be None or lie in (0, 1)
        """
        args = with_defaults(cls.__init__, kwargs)
        check_number("free_nats", args["free_nats"], at_least=0)
        check_number("kl_scale", args["kl_scale"], at_least=0)
        check_number("kl_balance", args["kl_balance"], above=0, below=1, optional=True)
        check_number("reward_scale", args["reward_scale"], above=0)
        check_number("reco_scale", args["reco_scale"], above=0)
        check_number("continue_scale", args["continue_scale"], above=0)
        check_precision(args["precision"])

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _episode_starts(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The rows t >= 1 where an episode starts, ``[*batch, L]``, and the embeddings of
        their own observations ``[*batch, L, E]`` (zeros elsewhere); ``(None, None)`` when
        there are none, so the usual path runs unchanged (no extra encoding, no extra draws).
        """
        is_init = tensordict.get(self.tensor_keys.is_init, None)
        if is_init is None:
            return None, None
        if is_init.ndim == tensordict.ndim + 1 and is_init.shape[-1] == 1:
            is_init = is_init.squeeze(-1)
        if is_init.shape != tensordict.batch_size:
            raise ValueError(
                f"{self.tensor_keys.is_init!r} must have shape [*batch, L] (or with a "
                f"trailing 1) = {list(tensordict.batch_size)}, got {list(is_init.shape)}"
            )
        starts = is_init.bool().clone()
        starts[..., 0] = False  # row 0 starts from the zero belief anyway
        if not bool(starts.any()):
            return None, None
        wm = self.world_model
        # Only the restarting rows' observations: K frames, not another [*batch, L] pass.
        frames = wm.preprocess(tensordict[self.tensor_keys.observation][starts])
        embedding = wm.embed(frames)
        dense = embedding.new_zeros(*starts.shape, wm.embedding_dim)
        return starts, dense.index_put((starts,), embedding)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        wm = self.world_model
        if tensordict.ndim < 1:
            raise ValueError(
                f"tensordict must have a time dim ([*batch, L]), got batch_size "
                f"{tuple(tensordict.batch_size)}"
            )
        time_dim = -1 - len(wm.obs_shape)
        # Indexing (not .get) so that a missing entry raises a KeyError naming it.
        obs0 = tensordict[keys.observation].narrow(time_dim, 0, 1)
        next_obs = tensordict["next", keys.observation]
        action = tensordict[keys.action]
        reward = tensordict["next", keys.reward]

        # Preprocess o_0 .. o_L once: the encoder sees the same (dequantised) frames that are
        # the reconstruction targets, and the encoder runs in one batched call.
        frames = wm.preprocess(torch.cat([obs0, next_obs], dim=time_dim))
        # The networks run inside the autocast region (bf16), the loss terms after it in
        # float32: .float() casts the outputs back (no-ops in fp32).
        with autocast(self.precision, frames.device):
            starts, init_embedding = self._episode_starts(tensordict)
            # Restart arguments only when needed: single-episode batches call observe as before.
            restarts = ({} if starts is None
                        else {"is_init": starts, "init_embedding": init_embedding})
            post = wm.observe(wm.embed(frames), action, **restarts)
            decoded = wm.decode(post.state, post.belief).float()
            predicted_reward = wm.reward(post.state, post.belief).float()
            head = getattr(wm, "continue_head", None)
            continue_logit = None if head is None else head(post.state, post.belief).float()

        # Reconstruction: NLL of o_{t+1} under N(decoder(s, h), I), summed over obs dims only.
        target = frames.narrow(time_dim, 1, frames.shape[time_dim] - 1)
        obs_dims = tuple(range(-len(wm.obs_shape), 0))
        reco = 0.5 * (decoded - target).pow(2).sum(obs_dims)
        # Reward: NLL of r_{t+1} under N(reward(s, h), 1).
        reward_nll = 0.5 * (predicted_reward - reward).pow(2).sum(-1)
        # KL(q || p) summed over state dims, clipped per step at free nats, then averaged.
        kl = gaussian_kl(post.posterior_mean, post.posterior_std, post.prior_mean, post.prior_std)
        if self.kl_balance is None:
            kl_clipped = kl.clamp_min(self.free_nats)
        else:
            # KL balancing (DreamerV2): the prior moves towards the posterior with weight
            # alpha, the posterior towards the prior with 1 - alpha. Scaled by 2: the value
            # is twice the clipped KL and alpha = 0.5 has the plain KL's gradient. Each term
            # is clipped per step at free nats like the plain KL.
            sg = lambda x: x.detach()  # noqa: E731
            to_prior = gaussian_kl(sg(post.posterior_mean), sg(post.posterior_std),
                                   post.prior_mean, post.prior_std)
            to_post = gaussian_kl(post.posterior_mean, post.posterior_std,
                                  sg(post.prior_mean), sg(post.prior_std))
            a = self.kl_balance
            kl_clipped = 2 * (a * to_prior.clamp_min(self.free_nats)
                              + (1 - a) * to_post.clamp_min(self.free_nats))

        out = {
            "loss_model_reco": self.reco_scale * reco.mean(),
            "loss_model_reward": self.reward_scale * reward_nll.mean(),
            "loss_model_kl": self.kl_scale * kl_clipped.mean(),
            "kl": kl.mean().detach(),
        }
        if continue_logit is not None:
            # Continuation: NLL of c_{t+1} = 1 - terminated_{t+1} under Bernoulli(sigmoid(logit)).
            terminated = tensordict["next", keys.terminated]
            target = 1.0 - terminated.reshape(continue_logit.shape).float()
            out["loss_model_continue"] = self.continue_scale * F.binary_cross_entropy_with_logits(
                continue_logit, target)

        tensordict.set(("next", keys.state), post.state.detach())
        tensordict.set(("next", keys.belief), post.belief.detach())
        return TensorDict(out, batch_size=[])
