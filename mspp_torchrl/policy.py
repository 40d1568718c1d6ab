"""The acting policy for a real environment: filter the RSSM, plan, carry the belief.

[`make_real_world_policy`][mspp_torchrl.policy.make_real_world_policy] wraps a world model and a
planner (usually an [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner]) into a TensorDict module for
TorchRL's ``env.rollout``, `Collector` and
`MultiSyncCollector` (Algorithm 2, lines 19-21). At step t:

========================  =============================================================
reads                     ``observation`` o_t, ``is_init``, ``belief`` h_t (carried); with
                          ``decide_every > 1`` also ``("action_repeat", "phase")`` and
                          ``("action_repeat", "action")`` (written back, carried)
``belief``                h_t as used: zero where ``is_init`` (or absent at the first step)
``state``                 s_t = posterior q(s | h_t, e(o_t)): mean (deterministic) or a
                          sample (exploring)
``action``                a_t = planner(s_t, h_t); with ``decide_every=i`` only at
                          Eq. 19's decision steps, a_{t-1} repeated otherwise
``("next", "belief")``    h_{t+1} = GRU(h_t, s_t, a_t), the prior's belief; TorchRL's
                          ``step_mdp`` carries it to step t + 1
========================  =============================================================

The env must carry ``belief`` from step to step (the policy raises a ``KeyError`` on an env
step without it). TorchRL's collectors add what the policy needs themselves when built with
``auto_register_policy_transforms=True`` (they find ``make_tensordict_primer``); otherwise
append
[`make_tensordict_primer`][mspp_torchrl.policy.RealWorldPolicy.make_tensordict_primer]'s
primer to it (as for TorchRL's ``LSTMModule``), and an ``InitTracker`` so that the policy sees
episode starts.

The policy refuses an env it was not built for, with a ``ValueError`` naming both values: the
primer checks the env it is appended to (its frame skip, when the policy knows the one it was
trained at, its observation shape and its action size), ``forward`` checks each observation's
shape, and [`check_env`][mspp_torchrl.policy.RealWorldPolicy.check_env] checks an env on demand
(``evaluate_policy`` calls it).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Compose, FrameSkipTransform, TensorDictPrimer, TransformedEnv
from torchrl.envs.utils import ExplorationType, exploration_type

from mspp_torchrl.planners.common import eval_mode, resolve_actors
from mspp_torchrl.transforms import schedule_step

__all__ = ["ActorPolicy", "BeliefPrimer", "RealWorldPolicy", "make_real_world_policy"]


def _latent(tensordict: TensorDictBase, key: NestedKey, who: str) -> torch.Tensor:
    """``tensordict[key]``, or a one-line ``KeyError`` saying how to get latents from a real env."""
    value = tensordict.get(key, None)
    if value is None:
        keys = sorted(str(k) for k in tensordict.keys())
        raise KeyError(
            f"{who}: {key!r} is missing from the tensordict (keys: {keys}): it acts on the "
            "latents state/belief; on a real env wrap it with "
            "make_real_world_policy(world_model, planner), which filters them from the "
            "observations"
        )
    return value


def _env_frame_skip(env: Any) -> int | None:
    """Simulator steps per agent step of a ``make_env`` env (times any TorchRL
    ``FrameSkipTransform``), or ``None`` for other envs (unknown)."""
    factor, base = 1, env
    for _ in range(32):
        if not isinstance(base, TransformedEnv):
            break
        transforms = base.transform if isinstance(base.transform, Compose) else [base.transform]
        for t in transforms:
            if isinstance(t, FrameSkipTransform):
                factor *= int(t.frame_skip)
        base = base.base_env
    own = getattr(base, "frame_skip", None) if getattr(base, "_has_frame_skip", False) else None
    return None if own is None else int(own) * factor


def _check_env_matches(
    env: EnvBase,
    *,
    frame_skip: int | None,
    frame_skip_env: EnvBase | None = None,
    observation_key: NestedKey,
    obs_shape: tuple[int, ...] | None,
    action_dim: int | None,
) -> None:
    """Raises a one-line ``ValueError`` naming both values where ``env`` is not the policy's.

    ``env``'s specs give the observation and action sizes (entries it lacks are not checked);
    ``frame_skip_env`` (default ``env``) gives the frame skip; ``None`` values are not checked.
    """
    if frame_skip is not None:
        steps = _env_frame_skip(env if frame_skip_env is None else frame_skip_env)
        if steps is not None and steps != frame_skip:
            raise ValueError(
                f"frame_skip: the policy was trained at {frame_skip}, the env steps {steps} "
                f"(build the env with make_env(..., frame_skip={frame_skip}))"
            )
    if obs_shape is not None:
        spec = env.observation_spec
        if observation_key in spec.keys(True):
            shape = tuple(spec[observation_key].shape)
            tail = shape[max(len(shape) - len(obs_shape), 0):]
            if tail != tuple(obs_shape):
                raise ValueError(
                    f"observation {observation_key!r}: the policy's world model takes "
                    f"{tuple(obs_shape)}, the env gives {tail}"
                )
    if action_dim is not None:
        shape = tuple(env.action_spec.shape)
        if shape[-1:] != (action_dim,):
            raise ValueError(
                f"action: the policy's world model acts with {action_dim} dims, the env's "
                f"action spec has shape {shape}"
            )


class BeliefPrimer(TensorDictPrimer):
    """TorchRL's ``TensorDictPrimer`` of the belief that also checks the env it joins.

    Built by
    [`RealWorldPolicy.make_tensordict_primer`][mspp_torchrl.policy.RealWorldPolicy.make_tensordict_primer].
    When appended to an env (``env.append_transform``, ``TransformedEnv(env, primer)`` or a
    collector's ``auto_register_policy_transforms=True``), it compares the env with the policy:
    the frame skip of a ``make_env`` env (when the policy knows the one it was trained at), the
    shape of ``observation_key`` and the action size, and raises a ``ValueError`` naming both
    values on a mismatch. It primes exactly as ``TensorDictPrimer`` does.

    Args:
        primers: the belief spec (as for ``TensorDictPrimer``).
        frame_skip: the policy's frame skip (``None``: not checked).
        observation_key: the observation entry the policy reads.
        obs_shape: the world model's observation shape (``None``: not checked).
        action_dim: the world model's action size (``None``: not checked).
        **kwargs: ``TensorDictPrimer``'s other arguments (``default_value``, ...).

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> spec = Composite(belief=Unbounded(shape=(8,)))
        >>> primer = BeliefPrimer(spec, frame_skip=8, observation_key="observation",
        ...                       obs_shape=(5,), action_dim=1, default_value=0.0)
        >>> env = make_env("dmc:cartpole-balance", frame_skip=2, seed=0)
        >>> env.append_transform(primer)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: frame_skip: the policy was trained at 8, the env steps 2 ...
        >>> env.close()
    """

    def __init__(
        self,
        primers: Composite,
        *,
        frame_skip: int | None = None,
        observation_key: NestedKey = "observation",
        obs_shape: tuple[int, ...] | None = None,
        action_dim: int | None = None,
        **kwargs: Any,
    ):
        super().__init__(primers, **kwargs)
        self.policy_frame_skip = None if frame_skip is None else int(frame_skip)
        self.policy_observation_key = unravel_key(observation_key)
        self.policy_obs_shape = None if obs_shape is None else tuple(int(s) for s in obs_shape)
        self.policy_action_dim = None if action_dim is None else int(action_dim)

    def set_container(self, container: Any) -> None:
        super().set_container(container)
        # The env the transform now belongs to (through Compose containers), if any yet:
        # TransformedEnv(env, Compose(..., primer)) attaches the Compose later, and calls this
        # again then.
        env = container
        for _ in range(32):
            if env is None or isinstance(env, EnvBase):
                break
            ref = env.__dict__.get("_container") if isinstance(env, Compose) else None
            env = ref() if ref is not None else None
        if not isinstance(env, EnvBase):
            return
        try:
            _check_env_matches(
                self.parent,  # the env up to this transform: what the policy sees
                frame_skip=self.policy_frame_skip,
                frame_skip_env=env,
                observation_key=self.policy_observation_key,
                obs_shape=self.policy_obs_shape,
                action_dim=self.policy_action_dim,
            )
        except ValueError:
            # env.append_transform(primer) refused: leave the env as it was before the call.
            if isinstance(container, Compose) and getattr(env, "transform", None) is container:
                kept = [t for t in container.transforms if t is not self]
                if len(kept) < len(container.transforms):
                    container.transforms = nn.ModuleList(kept)
                    env.empty_cache()
            self.reset_parent()
            raise
        finally:
            self.__dict__["_parent"] = None  # rebuilt lazily by TorchRL when needed


class ActorPolicy(TensorDictModuleBase):
    """Acts with one pruning agent's actor alone, no search (Dreamer's acting).

    The action is the agent's ``tanh(loc)`` (deterministic) or, while exploring
    (``exploration_type() is ExplorationType.RANDOM``), a sample ``tanh(loc + scale * eps)``
    plus ``exploration_noise * N(0, I)``, clipped to the action bounds (Dreamer-v1's additive
    Gaussian exploration, as in the paper's reference code). It has the planner's
    ``plan(state, belief) -> (action, metrics)`` (no metrics), so it takes the planner's place
    in [`RealWorldPolicy`][mspp_torchrl.policy.RealWorldPolicy]; as a TensorDict module it
    reads ``state``/``belief`` and writes ``action``.

    Args:
        agents: a [`PruningActors`][mspp_torchrl.objectives.PruningActors] or an object whose
            ``.actors`` is one (e.g. ``PruningActorsLoss``).
        repeat: which agent acts: the one with this repeat i (Dreamer: 1). ``ActorPolicy``
            itself answers every call; to hold its actions for i steps, as the agent was
            trained, wrap it in ``RealWorldPolicy(decide_every=i)`` (or ``ActionRepeat``).
        exploration_noise: std of the Gaussian noise added while exploring.
        low: lower action bound ``[A]`` (default -1).
        high: upper action bound ``[A]`` (default 1).
        state_key: input key of s_t.
        belief_key: input key of h_t.
        action_key: output key of a_t.

    Examples:
        >>> from tensordict import TensorDict
        >>> from mspp_torchrl.objectives import PruningActors
        >>> actors = PruningActors((1, 2), state_dim=2, belief_dim=4, action_dim=1, hidden=8)
        >>> actor = ActorPolicy(actors, repeat=1)
        >>> td = actor(TensorDict({"state": torch.zeros(3, 2), "belief": torch.zeros(3, 4)}, [3]))
        >>> loc, _ = actors(torch.zeros(3, 2), torch.zeros(3, 4))
        >>> bool(torch.equal(td["action"], torch.tanh(loc[0])))  # agent i = 1's mean action
        True
    """

    def __init__(
        self,
        agents: nn.Module,
        *,
        repeat: int = 1,
        exploration_noise: float = 0.3,
        low: torch.Tensor | None = None,
        high: torch.Tensor | None = None,
        state_key: NestedKey = "state",
        belief_key: NestedKey = "belief",
        action_key: NestedKey = "action",
    ):
        super().__init__()
        actors = resolve_actors(agents)
        if actors is None:
            raise ValueError("agents=None: ActorPolicy acts with one of the agents' actors")
        repeats = tuple(getattr(actors, "repeats", (1,) * int(actors.n)))
        if repeat not in repeats:
            raise ValueError(f"repeat={repeat!r}: the agents' repeats are {repeats}")
        if isinstance(exploration_noise, bool) or not exploration_noise >= 0:
            raise ValueError(f"exploration_noise={exploration_noise!r}: must be >= 0")
        self.actors = actors
        self.repeat = int(repeat)
        self.agent = repeats.index(repeat)
        self.exploration_noise = float(exploration_noise)
        low = torch.full((1,), -1.0) if low is None else torch.as_tensor(low).float()
        high = torch.full((1,), 1.0) if high is None else torch.as_tensor(high).float()
        self.register_buffer("low", low.detach().clone(), persistent=False)
        self.register_buffer("high", high.detach().clone(), persistent=False)
        self.state_key = unravel_key(state_key)
        self.belief_key = unravel_key(belief_key)
        self.action_key = unravel_key(action_key)
        self.metric_keys: list[NestedKey] = []
        self.last_metrics: dict[str, torch.Tensor] = {}
        self.in_keys = [self.state_key, self.belief_key]
        self.out_keys = [self.action_key]

    def plan(self, state: torch.Tensor, belief: torch.Tensor
             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The action for latents of any batch shape, and no metrics."""
        batch = state.shape[:-1]
        exploring = exploration_type() is ExplorationType.RANDOM
        with torch.no_grad(), eval_mode(self.actors):
            # One row per latent, as the planner computes (the same products bit for bit).
            loc, scale = self.actors(state.reshape(-1, state.shape[-1]),
                                     belief.reshape(-1, belief.shape[-1]))
            loc, scale = loc[self.agent], scale[self.agent]
            if not exploring:
                action = torch.tanh(loc)
            else:
                action = torch.tanh(loc + scale * torch.randn_like(loc))
                if self.exploration_noise > 0:
                    noisy = action + self.exploration_noise * torch.randn_like(action)
                    action = torch.maximum(torch.minimum(noisy, self.high), self.low)
        return action.reshape(*batch, -1), {}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the action for the latents in ``tensordict``."""
        action, _ = self.plan(_latent(tensordict, self.state_key, "ActorPolicy"),
                              _latent(tensordict, self.belief_key, "ActorPolicy"))
        return tensordict.set(self.action_key, action)


class RealWorldPolicy(TensorDictModuleBase):
    """Encoder -> posterior -> planner -> prior belief update, for one real env step.

    Everything runs under ``torch.no_grad()`` with the world model (and the planner) in eval
    mode; their training modes are restored afterwards. Pixel observations are preprocessed
    without dequantisation noise (the centre of each bin, the noise's mean).

    Args:
        world_model: the [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel] (``encode``,
            ``posterior_step``, ``prior_step``, ``belief_dim``).
        planner: a module with ``plan(state, belief) -> (action, metrics)`` (an
            [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner]); its ``metric_keys`` are
            written too.
        observation_key: key of o_t (default: ``"pixels"`` for a pixel world model,
            ``from_pixels``, else ``"observation"``).
        is_init_key: key of the episode-start flag (TorchRL's ``InitTracker``).
        state_key: output key of s_t.
        belief_key: key of the carried belief h_t.
        action_key: output key of a_t.
        frame_skip: the frame skip the world model was trained at (simulator steps per agent
            step); the primer then refuses an env of another frame skip. ``None``: unknown,
            not checked.
        decide_every: the planner is asked for an action only every ``decide_every`` agent
            steps of an episode (Eq. 19's schedule, counted from ``is_init``), and the last
            decided action is taken again in between: a pruning agent i acting alone (paper
            Fig. 3, ``ActorPolicy(repeat=i)`` with ``decide_every=i``). The world model still
            filters every observation. The schedule is kept in the tensordict as
            [`ActionRepeat`][mspp_torchrl.transforms.ActionRepeat] keeps it
            (``("action_repeat", "phase")``, ``("action_repeat", "action")``). Only for a
            planner without metrics (1: decide every step).

    Raises:
        ValueError: (at the primer's append, in ``forward`` or ``check_env``) an env of another
            frame skip, observation shape or action size; the message names both values. At
            construction: a ``decide_every`` that is not an integer >= 1, or > 1 with a
            planner that writes metrics.
        KeyError: (in ``forward``) the observation entry is missing, or with
            ``decide_every > 1`` the ``is_init`` entry; the message names it.

    Examples:
        >>> from tensordict import TensorDict
        >>> from mspp_torchrl.planners import MSPPPlanner
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=4, belief_dim=8,
        ...                     hidden_dim=16, embedding_dim=16)
        >>> planner = MSPPPlanner(world_model=wm, proposal="gaussian", planning_horizon=3,
        ...                       optim_steps=2, num_candidates=16, top_k=4)
        >>> policy = RealWorldPolicy(wm, planner)
        >>> td = TensorDict({"observation": torch.randn(2, 5), "belief": torch.randn(2, 8),
        ...                  "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
        >>> td = policy(td)
        >>> td["action"].shape, td["state"].shape, td["next", "belief"].shape
        (torch.Size([2, 1]), torch.Size([2, 4]), torch.Size([2, 8]))
        >>> bool((td["belief"] == 0).all())  # episode starts use the zero belief
        True
    """

    def __init__(
        self,
        world_model: nn.Module,
        planner: nn.Module,
        *,
        observation_key: NestedKey | None = None,
        is_init_key: NestedKey = "is_init",
        state_key: NestedKey = "state",
        belief_key: NestedKey = "belief",
        action_key: NestedKey = "action",
        frame_skip: int | None = None,
        decide_every: int = 1,
    ):
        super().__init__()
        if isinstance(decide_every, bool) or not isinstance(decide_every, int) or (
            decide_every < 1
        ):
            raise ValueError(f"decide_every must be an integer >= 1, got {decide_every!r}")
        if decide_every > 1 and getattr(planner, "metric_keys", []):
            raise ValueError(
                f"decide_every={decide_every}: {type(planner).__name__} writes metrics at every "
                "step; decide_every is for an agent acting alone (ActorPolicy)")
        if frame_skip is not None and (
            isinstance(frame_skip, bool) or not isinstance(frame_skip, int) or frame_skip < 1
        ):
            raise ValueError(f"frame_skip must be an integer >= 1 or None, got {frame_skip!r}")
        if observation_key is None:
            # As WorldModelLoss: a pixel world model reads the env's pixels.
            observation_key = "pixels" if getattr(world_model, "from_pixels", False) else (
                "observation")
        if not callable(getattr(planner, "plan", None)):
            raise ValueError(
                "planner must have a plan(state, belief) method (e.g. MSPPPlanner), got "
                f"{type(planner).__name__}"
            )
        self.world_model = world_model
        self.planner = planner
        self.frame_skip = frame_skip
        obs_shape = getattr(world_model, "obs_shape", None)
        self.obs_shape = None if obs_shape is None else tuple(int(d) for d in obs_shape)
        action_dim = getattr(world_model, "action_dim", None)
        self.action_dim = None if action_dim is None else int(action_dim)
        self.observation_key = unravel_key(observation_key)
        self.is_init_key = unravel_key(is_init_key)
        self.state_key = unravel_key(state_key)
        self.belief_key = unravel_key(belief_key)
        self.action_key = unravel_key(action_key)
        self.metric_keys = list(getattr(planner, "metric_keys", []))
        self.decide_every = decide_every
        # ActionRepeat's layout of the schedule (its default cache_key).
        self.phase_key = ("action_repeat", "phase")
        self.decided_key = ("action_repeat", *_as_tuple(self.action_key))
        schedule = [self.phase_key, self.decided_key] if decide_every > 1 else []
        self.in_keys = [self.observation_key, self.is_init_key, self.belief_key, *schedule]
        self.out_keys = [
            self.state_key,
            self.belief_key,
            self.action_key,
            unravel_key(("next", self.belief_key)),
            *self.metric_keys,
            *schedule,
        ]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """A `TensorDictPrimer` that zero-fills ``belief`` (a
        [`BeliefPrimer`][mspp_torchrl.policy.BeliefPrimer]).

        Append it to the env (or pass it to a collector's env) so that resets allocate and
        zero the belief and ``step_mdp`` carries ``("next", "belief")`` to the next step.
        Appended, it checks the env against the policy (see ``check_env``).

        Examples:
            >>> from mspp_torchrl.planners import MSPPPlanner
            >>> from mspp_torchrl.world_model import RSSMWorldModel
            >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=4,
            ...                     belief_dim=8, hidden_dim=16, embedding_dim=16)
            >>> planner = MSPPPlanner(world_model=wm, proposal="gaussian", num_candidates=8,
            ...                       top_k=2)
            >>> primer = RealWorldPolicy(wm, planner).make_tensordict_primer()
            >>> primer.primers["belief"].shape
            torch.Size([8])
        """
        spec = Unbounded(shape=(int(self.world_model.belief_dim),), dtype=torch.float32)
        return BeliefPrimer(Composite({self.belief_key: spec}), default_value=0.0,
                            frame_skip=self.frame_skip, observation_key=self.observation_key,
                            obs_shape=self.obs_shape, action_dim=self.action_dim)

    def check_env(self, env: EnvBase) -> None:
        """Raises a one-line ``ValueError`` naming both values if ``env`` is not this policy's.

        Compares the frame skip of a ``make_env`` env with ``frame_skip`` (when known), the
        shape of the env's ``observation_key`` entry with the world model's ``obs_shape`` and
        the env's action size with its ``action_dim``.

        Examples:
            >>> from mspp_torchrl.envs import make_env
            >>> from mspp_torchrl.planners import MSPPPlanner
            >>> from mspp_torchrl.world_model import RSSMWorldModel
            >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=4,
            ...                     belief_dim=8, hidden_dim=16, embedding_dim=16)
            >>> planner = MSPPPlanner(world_model=wm, proposal="gaussian", num_candidates=8,
            ...                       top_k=2)
            >>> policy = RealWorldPolicy(wm, planner, frame_skip=8)
            >>> policy.check_env(make_env("dmc:cartpole-balance", frame_skip=8, seed=0))
            >>> policy.check_env(make_env("dmc:cartpole-balance", seed=0))  # doctest: +ELLIPSIS
            Traceback (most recent call last):
            ...
            ValueError: frame_skip: the policy was trained at 8, the env steps 2 ...
        """
        _check_env_matches(env, frame_skip=self.frame_skip,
                           observation_key=self.observation_key, obs_shape=self.obs_shape,
                           action_dim=self.action_dim)

    def _carried_belief(self, tensordict: TensorDictBase, batch, device) -> torch.Tensor:
        belief = tensordict.get(self.belief_key, None)
        is_init = tensordict.get(self.is_init_key, None)
        if belief is None:
            if is_init is not None:
                # An env step (InitTracker's flag is there) without the carried belief: the
                # env has no primer, and TorchRL would silently keep this step's (zero)
                # belief at every later step instead of the prior's update.
                raise KeyError(
                    f"{self.belief_key!r} is missing from the env's tensordict: append "
                    "policy.make_tensordict_primer() to the env (e.g. "
                    "env.append_transform(policy.make_tensordict_primer())) so that every "
                    "reset allocates the belief and every step carries it"
                )
            return torch.zeros(*batch, int(self.world_model.belief_dim), device=device)
        if is_init is not None:
            # Episode start: h_0 = 0 (the RSSM's initial belief).
            belief = torch.where(is_init.reshape(*batch, 1), torch.zeros_like(belief), belief)
        return belief

    def _repeated_action(self, tensordict: TensorDictBase, state: torch.Tensor,
                         belief: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """a_t: the planner's where Eq. 19's schedule decides, a_{t-1} elsewhere (Eq. 2)."""
        if self.is_init_key not in tensordict.keys(include_nested=True):
            # Without episode starts the schedule would run straight across resets.
            raise KeyError(
                f"decide_every={self.decide_every}: the tensordict has no "
                f"is_init_key={self.is_init_key!r}, so the schedule cannot restart at episode "
                "starts: append TorchRL's InitTracker to the env (make_env does)")
        decide, phase = schedule_step(tensordict, self.decide_every, phase_key=self.phase_key,
                                      init_key=self.is_init_key)  # [*batch, 1]
        if bool(decide.all()):  # every episode start, so no decided action is needed here
            action, metrics = self.planner.plan(state, belief)
        else:
            decided = tensordict.get(self.decided_key)
            action, metrics = decided, {}
            if bool(decide.any()):
                planned, metrics = self.planner.plan(state, belief)
                action = torch.where(decide, planned, decided)
        tensordict.set(self.phase_key, phase)
        tensordict.set(self.decided_key, action)
        return action, metrics

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes ``state``, ``belief``, ``action``, ``("next", "belief")`` and metrics."""
        wm = self.world_model
        obs = tensordict.get(self.observation_key, None)
        if obs is None:
            keys = sorted(str(k) for k in tensordict.keys())
            raise KeyError(
                f"observation_key={self.observation_key!r} is missing from the tensordict "
                f"(keys: {keys}): pass the env's observation entry as "
                "make_real_world_policy(..., observation_key=...)"
            )
        if self.obs_shape is not None:
            tail = tuple(obs.shape[max(obs.ndim - len(self.obs_shape), 0):])
            if tail != self.obs_shape:
                raise ValueError(
                    f"observation {self.observation_key!r}: the policy's world model takes "
                    f"{self.obs_shape}, the env gives {tail}"
                )
        batch = tensordict.batch_size
        exploring = exploration_type() is ExplorationType.RANDOM
        with torch.no_grad(), eval_mode(wm, self.planner):
            belief = self._carried_belief(tensordict, batch, obs.device)
            embedding = wm.encode(obs, dequantize=False)
            mean, _, sample = wm.posterior_step(belief, embedding)  # s_t ~ q(s | h_t, e(o_t))
            state = sample if exploring else mean
            if self.decide_every == 1:
                action, metrics = self.planner.plan(state, belief)  # Algorithm 1
            else:
                action, metrics = self._repeated_action(tensordict, state, belief)
            _, _, _, next_belief = wm.prior_step(
                state, belief, action, torch.zeros_like(state)
            )  # h_{t+1} = GRU(h_t, s_t, a_t); the noise only affects the unused prior sample
        tensordict.set(self.state_key, state)
        tensordict.set(self.belief_key, belief)
        tensordict.set(self.action_key, action)
        tensordict.set(("next", *_as_tuple(self.belief_key)), next_belief)
        for key in self.metric_keys:
            tensordict.set(key, metrics[key[-1]])
        return tensordict


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def make_real_world_policy(
    world_model: nn.Module,
    planner: nn.Module,
    *,
    observation_key: NestedKey | None = None,
    is_init_key: NestedKey = "is_init",
    state_key: NestedKey = "state",
    belief_key: NestedKey = "belief",
    action_key: NestedKey = "action",
    frame_skip: int | None = None,
    decide_every: int = 1,
) -> RealWorldPolicy:
    """Builds the acting policy for a real env (see
    [`RealWorldPolicy`][mspp_torchrl.policy.RealWorldPolicy]).

    Args:
        world_model: the [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel].
        planner: the planner (an [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner]).
        observation_key: key of o_t (default: ``"pixels"`` for a pixel world model, else
            ``"observation"``).
        is_init_key: key of the episode-start flag.
        state_key: output key of s_t.
        belief_key: key of the carried belief.
        action_key: output key of the action.
        frame_skip: the frame skip the world model was trained at (``None``: not checked);
            the primer refuses an env of another frame skip.
        decide_every: ask the planner every this many agent steps and repeat its action in
            between (a pruning agent acting alone; see
            [`RealWorldPolicy`][mspp_torchrl.policy.RealWorldPolicy]).

    Returns:
        The policy; append ``policy.make_tensordict_primer()`` to the env.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from mspp_torchrl.envs import make_env
        >>> from mspp_torchrl.planners import MSPPPlanner
        >>> from mspp_torchrl.world_model import RSSMWorldModel
        >>> env = make_env("dmc:cartpole-balance", seed=0)
        >>> wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=4, belief_dim=8,
        ...                     hidden_dim=16, embedding_dim=16)
        >>> planner = MSPPPlanner(world_model=wm, proposal="gaussian", planning_horizon=3,
        ...                       optim_steps=2, num_candidates=16, top_k=4)
        >>> policy = make_real_world_policy(wm, planner)
        >>> env = TransformedEnv(env, policy.make_tensordict_primer())
        >>> traj = env.rollout(4, policy)
        >>> traj["belief"].shape, bool((traj["belief"][1:] == traj["next", "belief"][:-1]).all())
        (torch.Size([4, 8]), True)
    """
    return RealWorldPolicy(
        world_model,
        planner,
        observation_key=observation_key,
        is_init_key=is_init_key,
        state_key=state_key,
        belief_key=belief_key,
        action_key=action_key,
        frame_skip=frame_skip,
        decide_every=decide_every,
    )
