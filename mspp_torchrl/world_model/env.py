"""``RSSMWorldModelEnv``: the learned dynamics as a TorchRL environment (imagination)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import ModelBasedEnvBase

from mspp_torchrl.world_model.rssm import RSSMWorldModel

__all__ = ["RSSMWorldModelEnv"]


class RSSMWorldModelEnv(ModelBasedEnvBase):
    """Steps the RSSM prior over the latent ``{state, belief}`` and reports the mean reward.

    The observation (and state) spec holds only what imagination needs: ``state`` and
    ``belief``. ``reset(td)`` starts from the latents in ``td`` (e.g. the posterior states of
    a training batch, any batch shape: the env is batch-unlocked); ``reset()`` without a
    tensordict (or an empty one) starts from the zero latent. A ``td`` with a ``state`` or
    ``belief`` of another last dim, with only one of them, or with other entries but neither
    is an error naming the key (and both shapes). Imagined episodes never terminate, also for a
    model with a continuation head: the env reports rewards only, and the planners and
    ``PruningActorsLoss`` do the weighting by ``world_model.continuation``.

    As every TorchRL env, ``reset(td)`` and ``rollout(..., tensordict=td)`` write into ``td``
    (``done``/``terminated``, ``action``, ``next``): pass
    ``batch["next"].select("state", "belief")`` rather than a replay batch itself, whose
    real ``done`` flags would be overwritten.

    Args:
        world_model: the [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel].
        sample_prior: sample ``s_{t+1}`` from the prior (``True``, as in Dreamer's imagination)
            or take the prior mean.
        noise_key: if set and present in the input of a step, that entry is used as the
            standard-normal noise of the prior sample (reproducible comparisons of two
            imagination paths); otherwise fresh noise is drawn.
        device: device of the env.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=2, state_dim=4, belief_dim=8,
        ...                     hidden_dim=16, embedding_dim=16)
        >>> env = RSSMWorldModelEnv(wm)
        >>> check_env_specs(env)
        >>> start = TensorDict({"state": torch.randn(7, 4), "belief": torch.randn(7, 8)}, [7])
        >>> traj = env.rollout(15, auto_reset=False, tensordict=env.reset(start))
        >>> traj.shape, traj["next", "reward"].shape
        (torch.Size([7, 15]), torch.Size([7, 15, 1]))
    """

    def __init__(
        self,
        world_model: RSSMWorldModel,
        *,
        sample_prior: bool = True,
        noise_key: NestedKey | None = None,
        device: torch.device | str = "cpu",
    ):
        super().__init__(world_model, device=device, batch_size=torch.Size([]))
        self.sample_prior = sample_prior
        self.noise_key = noise_key
        state = Unbounded(shape=(world_model.state_dim,), dtype=torch.float32, device=device)
        belief = Unbounded(shape=(world_model.belief_dim,), dtype=torch.float32, device=device)
        self.observation_spec = Composite(state=state, belief=belief.clone())
        self.state_spec = Composite(state=state.clone(), belief=belief.clone())
        self.action_spec = Bounded(
            -1.0, 1.0, shape=(world_model.action_dim,), dtype=torch.float32, device=device
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=device)

    # Imagination never terminates: skip the done checks (a device sync per step on GPU).
    def any_done(self, tensordict: TensorDictBase) -> bool:
        return False

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _start_latents(self, tensordict: TensorDictBase | None
                       ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(state, belief)`` of ``reset(td)``'s ``td``; ``None`` (the zero latent) for no
        ``td`` or one without entries but the reset/done flags; a one-line error otherwise."""
        if tensordict is None:
            return None
        keys = set(tensordict.keys())
        if not keys & {"state", "belief"}:
            flags = {k for k in (*self.done_keys, *self.reset_keys) if isinstance(k, str)}
            others = sorted(str(k) for k in keys - flags)
            if others:
                raise KeyError(
                    f"reset(td): td has {others} but neither 'state' nor 'belief': "
                    "RSSMWorldModelEnv starts from td['state'] and td['belief'] (reset() "
                    "without a td starts from the zero latent)"
                )
            return None
        wm: RSSMWorldModel = self.world_model
        latents = []
        for key, dim in (("state", wm.state_dim), ("belief", wm.belief_dim)):
            if key not in keys:
                raise KeyError(f"reset(td): td has no {key!r} (it has {sorted(map(str, keys))}): "
                               "RSSMWorldModelEnv starts from both td['state'] and td['belief']")
            value = tensordict.get(key)
            if value.shape[-1:] != (dim,):
                expected = (*tensordict.batch_size, dim)
                raise ValueError(f"reset(td): td[{key!r}] has shape {tuple(value.shape)}, "
                                 f"expected {expected} (the world model's {key}_dim is {dim})")
            latents.append(value)
        return latents[0], latents[1]

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        wm: RSSMWorldModel = self.world_model
        latents = self._start_latents(tensordict)
        if latents is not None:
            batch = tensordict.batch_size
            state, belief = latents
        else:
            batch = tensordict.batch_size if tensordict is not None else self.batch_size
            state, belief = wm.initial(tuple(batch), self.device)
        return TensorDict(
            {
                "state": state,
                "belief": belief,
                "done": torch.zeros(*batch, 1, dtype=torch.bool, device=self.device),
                "terminated": torch.zeros(*batch, 1, dtype=torch.bool, device=self.device),
            },
            batch_size=batch,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        wm: RSSMWorldModel = self.world_model
        state, belief = tensordict.get("state"), tensordict.get("belief")
        action = tensordict.get("action")
        noise = None
        if self.noise_key is not None:
            noise = tensordict.get(self.noise_key, None)
        if not self.sample_prior:
            noise = torch.zeros_like(state)
        _, _, next_state, next_belief = wm.prior_step(state, belief, action, noise)
        reward = wm.reward(next_state, next_belief)
        done = torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "state": next_state,
                "belief": next_belief,
                "reward": reward,
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        # Imagination draws its noise from torch's global generator: seed it with torch.
        return None
