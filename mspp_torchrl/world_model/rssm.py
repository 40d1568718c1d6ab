"""The RSSM world model of PlaNet / Dreamer-v1 (paper Sec. 3.2, Eq. 1).

Deterministic belief ``h_{t+1} = GRU(h_t, s_t, a_t)``, stochastic state from the prior
``p(s_{t+1} | h_{t+1})`` or the posterior ``q(s_{t+1} | h_{t+1}, e(o_{t+1}))``, an observation
decoder ``p(o_t | s_t, h_t)`` and a reward head ``p(r_t | s_t, h_t)``, both unit-variance Gaussians
read by their means. The transition cells are TorchRL's `RSSMPrior` and
`RSSMPosterior`; this module adds the plain-tensor loops around them
(any batch shape, explicit noise for reproducible comparisons).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded
from torchrl.modules import ObsDecoder, ObsEncoder, RSSMPosterior, RSSMPrior

from mspp_torchrl.world_model.networks import (
    ContinueHead,
    RewardHead,
    StateDecoder,
    StateEncoder,
)

__all__ = ["RSSMWorldModel", "Posterior", "preprocess_pixels"]

_PIXEL_SHAPE = (3, 64, 64)
_CONV_EMBEDDING = 1024  # ObsEncoder(channels=32, num_layers=4) on 64x64 images: 256 x 2 x 2


def _std_normal(like: torch.Tensor) -> torch.Tensor:
    """Float32 standard-normal noise of ``like``'s shape: the draws of ``randn_like`` of a
    float32 tensor of that shape, whatever ``like``'s dtype (so the random stream does not
    depend on the precision). ``torch.randn_like`` is looked up at call time, as TorchRL's
    cells look it up (tests replace it to zero the noise)."""
    return torch.randn_like(like, dtype=torch.float32, memory_format=torch.contiguous_format)


def preprocess_pixels(
    pixels: torch.Tensor, *, bit_depth: int = 5, dequantize: bool = True
) -> torch.Tensor:
    """Maps uint8 pixels to floats in [-0.5, 0.5) at ``bit_depth`` bits (PlaNet convention).

    With ``dequantize=True`` uniform noise fills each quantisation bin (training); without it,
    each value sits at the centre of its bin, the noise's mean, so acting sees the same average
    input the model was trained on.

    Args:
        pixels: uint8 (or integer-valued float) tensor with values in [0, 255].
        bit_depth: bits kept per channel (5 in PlaNet, Dreamer and MSPP).
        dequantize: add uniform dequantisation noise of one bin's width.

    Returns:
        A float32 tensor of the same shape.

    Examples:
        >>> x = torch.tensor([0, 8, 255], dtype=torch.uint8)
        >>> preprocess_pixels(x, dequantize=False)
        tensor([-0.4844, -0.4531,  0.4844])
    """
    if pixels.is_floating_point() and bool((pixels != pixels.round()).any()):
        raise ValueError(
            "pixels must hold integer values in [0, 255] (uint8 frames, as make_env stores "
            f"them), got floating values in [{float(pixels.min()):.3g}, {float(pixels.max()):.3g}]"
        )
    bins = 2**bit_depth
    # In place on one fresh float copy: frames are the largest tensors of a pixel update.
    x = pixels.to(torch.float32, copy=True).div_(2 ** (8 - bit_depth)).floor_().div_(bins)
    if dequantize:
        return x.add_(torch.rand_like(x).div_(bins)).sub_(0.5)
    return x.sub_(0.5 - 0.5 / bins)


class Posterior(NamedTuple):
    """Latents of [`RSSMWorldModel.observe`][mspp_torchrl.world_model.RSSMWorldModel.observe], each
    ``[*batch, L, dim]`` for steps 1..L.
    """

    state: torch.Tensor
    belief: torch.Tensor
    prior_mean: torch.Tensor
    prior_std: torch.Tensor
    posterior_mean: torch.Tensor
    posterior_std: torch.Tensor


def _flat(x: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
    return x.reshape(-1, x.shape[-1]), x.shape[:-1]


class RSSMWorldModel(nn.Module):
    """Recurrent state-space model with encoder, decoder, reward head and, optionally, a
    continuation head.

    Pixel observations (``obs_shape == (3, 64, 64)``, uint8) use TorchRL's convolutional
    ``ObsEncoder``/``ObsDecoder`` and are preprocessed to ``bit_depth`` bits inside the model,
    so the replay keeps uint8. Vector observations use MLPs.

    Args:
        obs_shape: shape of one observation: ``(D,)`` for states, ``(3, 64, 64)`` for pixels.
        action_dim: size of the continuous action.
        state_dim: size of the stochastic state s_t (30 in the paper's code).
        belief_dim: size of the deterministic belief h_t (200).
        hidden_dim: width of the transition and head MLPs (200).
        embedding_dim: size of the observation embedding (1024).
        min_std: lower bound of the prior/posterior standard deviations (0.1).
        bit_depth: pixel bit depth (5).
        mlp_layers: hidden layers of the state encoder/decoder and of the reward head.
        continue_head: also learn p(c | s, h), whether the episode goes on after a latent
            ([`ContinueHead`][mspp_torchrl.world_model.ContinueHead]; DreamerV2's discount
            predictor, not in the paper). For tasks that end early (Gymnasium's Ant and Hopper
            fall): without it, imagination and planning cannot tell that a fall ends the
            rewards. ``False`` builds the paper's model, with the same parameters and random
            draws as before the option existed.

    Raises:
        ValueError: for an observation shape that is neither a vector nor 3x64x64, or a
            non-positive size.

    Examples:
        >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=4, belief_dim=8,
        ...                     hidden_dim=16, embedding_dim=16)
        >>> obs = torch.randn(2, 6, 5)           # [B, L + 1, D]: o_0 .. o_L
        >>> action = torch.rand(2, 5, 1) * 2 - 1  # [B, L, A]:     a_0 .. a_{L-1}
        >>> post = wm.observe(wm.encode(obs), action)
        >>> post.state.shape, post.belief.shape
        (torch.Size([2, 5, 4]), torch.Size([2, 5, 8]))
        >>> wm.reward(post.state, post.belief).shape
        torch.Size([2, 5, 1])
    """

    def __init__(
        self,
        *,
        obs_shape: tuple[int, ...],
        action_dim: int,
        state_dim: int = 30,
        belief_dim: int = 200,
        hidden_dim: int = 200,
        embedding_dim: int = 1024,
        min_std: float = 0.1,
        bit_depth: int = 5,
        mlp_layers: int = 2,
        continue_head: bool = False,
    ):
        super().__init__()
        obs_shape = tuple(int(s) for s in obs_shape)
        sizes = dict(
            action_dim=action_dim,
            state_dim=state_dim,
            belief_dim=belief_dim,
            hidden_dim=hidden_dim,
            embedding_dim=embedding_dim,
        )
        for name, value in sizes.items():
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if min_std <= 0:
            raise ValueError(f"min_std must be > 0, got {min_std!r}")
        if len(obs_shape) == 1 and obs_shape[0] >= 1:
            self.from_pixels = False
        elif obs_shape == _PIXEL_SHAPE:
            self.from_pixels = True
        else:
            raise ValueError(
                f"obs_shape must be (D,) for state observations or {_PIXEL_SHAPE} for pixels, "
                f"got {obs_shape!r}"
            )
        self.obs_shape = obs_shape
        self.action_dim = action_dim
        self.state_dim = state_dim
        self.belief_dim = belief_dim
        self.hidden_dim = hidden_dim
        self.embedding_dim = embedding_dim
        self.bit_depth = bit_depth

        if self.from_pixels:
            conv = ObsEncoder(channels=32, num_layers=4, in_channels=3)
            self.encoder = (
                conv
                if embedding_dim == _CONV_EMBEDDING
                else nn.Sequential(conv, nn.Linear(_CONV_EMBEDDING, embedding_dim))
            )
            self.decoder = ObsDecoder(channels=32, num_layers=4, latent_dim=state_dim + belief_dim)
        else:
            self.encoder = StateEncoder(
                obs_shape[0], embedding_dim=embedding_dim, hidden_dim=hidden_dim, layers=mlp_layers
            )
            self.decoder = StateDecoder(
                state_dim, belief_dim, obs_dim=obs_shape[0], hidden_dim=hidden_dim,
                layers=mlp_layers,
            )
        action_spec = Bounded(-1.0, 1.0, shape=(action_dim,))
        self.prior = RSSMPrior(
            action_spec,
            hidden_dim=hidden_dim,
            rnn_hidden_dim=belief_dim,
            state_dim=state_dim,
            scale_lb=min_std,
            action_dim=action_dim,
        )
        # TorchRL's RSSMPrior reads the belief with a Linear(hidden_dim, .), which only works
        # when belief_dim == hidden_dim; give it the right input width.
        self.prior.rnn_to_prior_projector[0] = nn.Linear(belief_dim, hidden_dim)
        self.posterior = RSSMPosterior(
            hidden_dim=hidden_dim,
            state_dim=state_dim,
            scale_lb=min_std,
            rnn_hidden_dim=belief_dim,
            obs_embed_dim=embedding_dim,
        )
        self.reward_head = RewardHead(
            state_dim, belief_dim, hidden_dim=hidden_dim, layers=mlp_layers
        )
        if not isinstance(continue_head, bool):
            raise ValueError(f"continue_head must be a bool, got {continue_head!r}")
        # Built last: without it, every other parameter draws what it drew before.
        self.continue_head = (
            ContinueHead(state_dim, belief_dim, hidden_dim=hidden_dim, layers=mlp_layers)
            if continue_head else None
        )

    # ----------------------------------------------------------------------------------------
    # Observations
    def preprocess(self, observation: torch.Tensor, *, dequantize: bool = True) -> torch.Tensor:
        """Float observation as the model sees it (5-bit pixels in [-0.5, 0.5), states as is)."""
        if self.from_pixels:
            return preprocess_pixels(observation, bit_depth=self.bit_depth, dequantize=dequantize)
        return observation.float()

    def encode(self, observation: torch.Tensor, *, dequantize: bool = True) -> torch.Tensor:
        """Embedding ``e(o)`` of observations of any batch shape ``[*batch, *obs_shape]``."""
        return self.embed(self.preprocess(observation, dequantize=dequantize))

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """Embedding of already preprocessed observations (see
        [`preprocess`][mspp_torchrl.world_model.RSSMWorldModel.preprocess]).

        Raises:
            ValueError: the observations' trailing dims are not ``obs_shape`` (e.g.
                ``obs_shape (4,) does not match observation (5,)``).
        """
        tail = tuple(x.shape[max(x.ndim - len(self.obs_shape), 0):])
        if tail != self.obs_shape:
            raise ValueError(f"obs_shape {self.obs_shape} does not match observation {tail} "
                             f"(observations of shape {tuple(x.shape)})")
        batch = x.shape[: x.ndim - len(self.obs_shape)]
        emb = self.encoder(x.reshape(-1, *self.obs_shape))
        return emb.reshape(*batch, self.embedding_dim)

    def decode(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        """Mean of p(o | s, h) in the preprocessed observation space."""
        s, batch = _flat(state)
        out = self.decoder(s, belief.reshape(-1, self.belief_dim))
        return out.reshape(*batch, *self.obs_shape)

    def reward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        """Mean predicted reward ``[*batch, 1]``."""
        return self.reward_head(state, belief)

    def continuation(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor | None:
        """Probability ``[*batch, 1]`` that the episode goes on after the latent; ``None``
        without a continuation head (the paper's model: episodes never end in imagination).

        Examples:
            >>> wm = RSSMWorldModel(obs_shape=(3,), action_dim=1, state_dim=2, belief_dim=4,
            ...                     hidden_dim=8, embedding_dim=8, continue_head=True)
            >>> c = wm.continuation(torch.zeros(5, 2), torch.zeros(5, 4))
            >>> c.shape, bool(((c > 0) & (c < 1)).all())
            (torch.Size([5, 1]), True)
        """
        if self.continue_head is None:
            return None
        # In float32 also under autocast: bf16 resolves probabilities near 1 only to 1/256.
        return torch.sigmoid(self.continue_head(state, belief).float())

    # ----------------------------------------------------------------------------------------
    # Transitions
    def initial(
        self, batch_shape: tuple[int, ...], device=None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero state and belief: the latent before the first observation of an episode."""
        device = device if device is not None else next(self.parameters()).device
        return (
            torch.zeros(*batch_shape, self.state_dim, device=device),
            torch.zeros(*batch_shape, self.belief_dim, device=device),
        )

    def prior_step(
        self,
        state: torch.Tensor,
        belief: torch.Tensor,
        action: torch.Tensor,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One imagined step: returns ``(prior_mean, prior_std, next_state, next_belief)``.

        Args:
            state: ``[*batch, state_dim]``.
            belief: ``[*batch, belief_dim]``.
            action: ``[*batch, action_dim]``.
            noise: standard-normal noise ``[*batch, state_dim]`` for the sample; ``None`` draws
                fresh noise; a zero tensor gives the prior mean.
        """
        s, batch = _flat(state)
        flat_noise = None if noise is None else noise.reshape(-1, self.state_dim)
        mean, std, nxt, h = self.prior(
            s, belief.reshape(-1, self.belief_dim), action.reshape(-1, self.action_dim), flat_noise
        )
        return (
            mean.reshape(*batch, -1),
            std.reshape(*batch, -1),
            nxt.reshape(*batch, -1),
            h.reshape(*batch, -1),
        )

    def posterior_step(
        self, belief: torch.Tensor, embedding: torch.Tensor, noise: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Posterior ``q(s | h, e(o))``: returns ``(mean, std, state)``."""
        return self.posterior(belief, embedding, noise)

    def observe(
        self,
        embedding: torch.Tensor,
        action: torch.Tensor,
        *,
        state: torch.Tensor | None = None,
        belief: torch.Tensor | None = None,
        is_init: torch.Tensor | None = None,
        init_embedding: torch.Tensor | None = None,
    ) -> Posterior:
        """Filters a sequence: posterior latents for steps 1..L.

        The first embedding ``e(o_0)`` gives the posterior s_0 from the zero belief (as the
        acting policy does at an episode's first step) unless ``state``/``belief`` are given,
        in which case ``embedding`` holds only ``e(o_1..o_L)``. Then for t = 0..L-1:
        ``h_{t+1}, p(s_{t+1}) = prior(s_t, h_t, a_t)`` and ``s_{t+1} ~ q(h_{t+1}, e(o_{t+1}))``.

        Episode starts inside the sequence (a replay slice that runs over an episode end):
        where ``is_init[..., t]`` is ``True`` for a ``t >= 1``, action ``a_t`` is taken in a
        new episode whose first observation is ``o'_t``; ``o_t`` (the one ``embedding``
        holds) is the last observation of the episode before. The latent restarts there as
        the acting policy restarts it: ``h_t = 0`` and ``s_t ~ q(0, e(o'_t))`` with
        ``e(o'_t) = init_embedding[..., t, :]``; the prior step with ``a_t`` then goes on
        from it. The posterior of step t returned is still the one of ``o_t`` (a real
        observation of the ending episode); nothing from before t reaches steps t + 1
        onwards. ``is_init[..., 0]`` is ignored (step 0 starts from ``state``/``belief`` or
        from ``e(o_0)`` anyway). With no start at a ``t >= 1`` the computation, random draws
        included, is the one without ``is_init``.

        Args:
            embedding: ``[*batch, L + 1, E]`` (or ``[*batch, L, E]`` with ``state``/``belief``).
            action: ``[*batch, L, A]``.
            state: optional start state ``[*batch, state_dim]``.
            belief: optional start belief ``[*batch, belief_dim]``.
            is_init: optional episode-start flags ``[*batch, L]`` (or ``[*batch, L, 1]``).
            init_embedding: ``[*batch, L, E]`` embeddings of the first observations of the
                episodes that start at the ``is_init`` steps; read only there (other
                entries may be anything, e.g. zeros). Needed when ``is_init`` has a start
                at ``t >= 1``.

        Returns:
            A [`Posterior`][mspp_torchrl.world_model.Posterior] of ``[*batch, L, dim]`` tensors.

        Raises:
            ValueError: an embedding or ``is_init`` of the wrong length or shape, or a start
                inside the sequence without ``init_embedding``.

        Examples:
            Four actions; a new episode starts at step 2. What came before it (here
            ``e(o_0..o_2)`` and ``a_0, a_1``) does not reach the latents of steps 3 and 4.

            >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=4, belief_dim=8,
            ...                     hidden_dim=16, embedding_dim=16)
            >>> init_emb = torch.randn(1, 4, 16)  # only init_emb[:, 2] = e(o'_2) is read
            >>> is_init = torch.tensor([[False, False, True, False]])
            >>> def run(emb, action):
            ...     torch.manual_seed(0)
            ...     return wm.observe(emb, action, is_init=is_init, init_embedding=init_emb)
            >>> emb, action = torch.randn(1, 5, 16), torch.rand(1, 4, 1)
            >>> q = run(emb, action)
            >>> emb[:, :3], action[:, :2] = torch.randn(1, 3, 16), torch.rand(1, 2, 1)
            >>> r = run(emb, action)
            >>> torch.equal(q.belief[:, 2:], r.belief[:, 2:]), torch.equal(q.belief, r.belief)
            (True, False)
        """
        seq_len = action.shape[-2]
        restarts = self._restarts(is_init, init_embedding, action)
        if state is None or belief is None:
            if embedding.shape[-2] != seq_len + 1:
                raise ValueError(
                    f"embedding must have L + 1 = {seq_len + 1} steps when no start latent is "
                    f"given, got {embedding.shape[-2]}"
                )
            state, belief = self.initial(embedding.shape[:-2], embedding.device)
            # The posterior's noise is drawn here in float32 (as RSSMPosterior would draw it
            # in float32): under bf16 autocast the draws stay those of the float32 model.
            _, _, state = self.posterior_step(belief, embedding[..., 0, :], _std_normal(state))
            state = state.float()
            embedding = embedding[..., 1:, :]
        elif embedding.shape[-2] != seq_len:
            raise ValueError(
                f"embedding must have L = {seq_len} steps with a start latent, "
                f"got {embedding.shape[-2]}"
            )
        # The posterior's first Linear reads [h_t, e(o_t)]: apply its embedding half to all
        # steps in one matmul, leaving only the belief half inside the loop. unbind() (not
        # indexing) keeps the backward pass from filling a full-size zero gradient per step.
        first = self.posterior.obs_rnn_to_post_projector[0]
        w_belief = first.weight[:, : self.belief_dim]
        embedded = F.linear(embedding, first.weight[:, self.belief_dim :], first.bias)
        rest = self.posterior.obs_rnn_to_post_projector[1:]
        out: list[tuple[torch.Tensor, ...]] = []
        for t, (act_t, emb_t) in enumerate(zip(action.unbind(-2), embedded.unbind(-2))):
            if t in restarts:
                # A new episode starts at t: h_t = 0, s_t ~ q(0, e(o'_t)). The noise is drawn
                # for the whole batch (as the first step's is), used where it restarts.
                where, r_mean, r_std = restarts[t]
                fresh = r_mean + torch.randn_like(r_std) * r_std
                state = torch.where(where, fresh, state)
                belief = torch.where(where, torch.zeros_like(belief), belief)
            # The prior's sample is not used, but its noise is drawn (float32, see above) to
            # keep the random stream of prior_step's default draw.
            p_mean, p_std, _, belief = self.prior_step(state, belief, act_t, _std_normal(state))
            # Under bf16 autocast the network outputs are bfloat16: the latents carried to
            # the next step and the distribution parameters are kept float32 (no-ops in fp32).
            p_mean, p_std, belief = p_mean.float(), p_std.float(), belief.float()
            q_mean, q_std = (x.float() for x in rest(emb_t + F.linear(belief, w_belief)))
            state = q_mean + torch.randn_like(q_std) * q_std
            out.append((state, belief, p_mean, p_std, q_mean, q_std))
        return Posterior(*(torch.stack(x, dim=-2) for x in zip(*out)))

    def _restarts(
        self,
        is_init: torch.Tensor | None,
        init_embedding: torch.Tensor | None,
        action: torch.Tensor,
    ) -> dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """``{t: (where [*batch, 1], mean, std [*batch, state_dim])}`` of the posteriors
        ``q(0, e(o'_t))`` at the steps ``t >= 1`` where some sequence starts an episode.

        They depend on the embeddings only (zero belief), so all of them are computed in
        one call before the loop, on the restarting sequences' rows only.
        """
        if is_init is None:
            return {}
        batch, seq_len = action.shape[:-2], action.shape[-2]
        if is_init.ndim == len(batch) + 2 and is_init.shape[-1] == 1:
            is_init = is_init.squeeze(-1)
        if is_init.shape != (*batch, seq_len):
            raise ValueError(
                f"is_init must have shape [*batch, L] = {[*batch, seq_len]} (or with a "
                f"trailing 1), got {list(is_init.shape)}"
            )
        starts = is_init.bool().clone()
        starts[..., 0] = False
        steps = starts.reshape(-1, seq_len).any(0).nonzero().flatten().tolist()  # one sync
        if not steps:
            return {}
        if init_embedding is None:
            raise ValueError(
                "is_init marks episode starts inside the sequence (at steps "
                f"{steps[:5]}{'...' if len(steps) > 5 else ''}): init_embedding, the "
                "embeddings of those episodes' first observations, is required"
            )
        if init_embedding.shape != (*batch, seq_len, self.embedding_dim):
            raise ValueError(
                f"init_embedding must have shape [*batch, L, E] = "
                f"{[*batch, seq_len, self.embedding_dim]}, got {list(init_embedding.shape)}"
            )
        zero = init_embedding.new_zeros(1, self.belief_dim)
        emb = init_embedding[starts]  # [K, E]: the restarting rows only
        mean, std = self.posterior.obs_rnn_to_post_projector(
            torch.cat([zero.expand(emb.shape[0], -1), emb], dim=-1)
        )
        mean, std = mean.float(), std.float()  # float32 under bf16 autocast too
        shape = (*batch, seq_len, self.state_dim)
        dense_mean = mean.new_zeros(shape).index_put((starts,), mean)
        dense_std = std.new_ones(shape).index_put((starts,), std)
        return {
            t: (starts[..., t, None], dense_mean[..., t, :], dense_std[..., t, :]) for t in steps
        }
