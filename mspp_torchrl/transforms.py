"""The pruning schedule (paper Eq. 19) and ``ActionRepeat``, the pruning policy pi^i.

[`decides`][mspp_torchrl.transforms.decides] is the schedule, written once: agent i re-decides at
step t (counted from the start of a rollout or an episode) when ``t % i == 0`` and repeats its
last action otherwise. Everything that follows the schedule is built on it:
[`ActionRepeat`][mspp_torchrl.transforms.ActionRepeat] (any TorchRL policy as pi^i),
[`decision_table`][mspp_torchrl.transforms.decision_table] (the ``[n_agents, H]`` table of the
batched imagination of ``PruningActorsLoss``) and the planner's agent rollouts
(``MSPPPlanner(proposal="rollout")``).

[`ResizePixels`][mspp_torchrl.transforms.ResizePixels] is a torchvision-free TorchRL resize
for pixel envs built with TorchRL's own wrappers (TorchRL's ``Resize`` needs torchvision).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import ObservationTransform

__all__ = ["ActionRepeat", "ResizePixels", "decides", "decision_table", "schedule_step",
           "validate_repeats"]


def decides(step: torch.Tensor | int, repeat: torch.Tensor | int) -> torch.Tensor:
    """Whether an agent with repeat ``repeat`` re-decides at step ``step`` (Eq. 19).

    ``step % repeat == 0``, elementwise with broadcasting; ``step`` counts from the start of
    the rollout or the episode (0: every agent decides).

    Examples:
        >>> decides(torch.arange(7), 3).tolist()
        [True, False, False, True, False, False, True]
        >>> decides(4, torch.tensor([1, 2, 3, 4])).tolist()
        [True, True, False, True]
    """
    return torch.as_tensor(step) % torch.as_tensor(repeat) == 0


def validate_repeats(repeats: Sequence[int]) -> tuple[int, ...]:
    """Checks a set of repeats: non-empty, integers >= 1, no duplicates.

    Examples:
        >>> validate_repeats([1, 2, 3, 4])
        (1, 2, 3, 4)
        >>> validate_repeats((1, 1))
        Traceback (most recent call last):
        ...
        ValueError: repeats must not contain duplicates, got (1, 1)
    """
    try:
        values = tuple(repeats)
    except TypeError:
        raise ValueError(f"repeats must be a sequence of integers >= 1, got {repeats!r}") from None
    if not values:
        raise ValueError("repeats must not be empty")
    for r in values:
        if isinstance(r, bool) or not isinstance(r, int) or r < 1:
            raise ValueError(f"repeats must be integers >= 1, got {values!r}")
    if len(set(values)) != len(values):
        raise ValueError(f"repeats must not contain duplicates, got {values!r}")
    return values


def decision_table(repeats, horizon: int, device: torch.device | str | None = None
                   ) -> torch.Tensor:
    """``table[k, t]``: agent k (repeat ``repeats[k]``) decides at step t (Eq. 19).

    Examples:
        >>> decision_table((1, 2, 3), 4).int().tolist()
        [[1, 1, 1, 1], [1, 0, 1, 0], [1, 0, 0, 1]]
    """
    steps = torch.arange(horizon, device=device)
    return decides(steps.unsqueeze(0), torch.as_tensor(repeats, device=device).unsqueeze(-1))


def schedule_step(tensordict: TensorDictBase, repeat: int, *, phase_key: NestedKey,
                  init_key: NestedKey) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each entry of ``tensordict`` stands in Eq. 19's schedule at this step.

    The step count is ``phase + 1`` from the tensordict's ``phase_key`` (steps since the last
    decision, written at the previous step), 0 where the entry is absent (a fresh rollout) or
    where ``init_key`` is ``True`` (an episode start). Used by
    [`ActionRepeat`][mspp_torchrl.transforms.ActionRepeat] and by the real-world policy of an
    agent acting alone (``RealWorldPolicy(decide_every=i)``), so both follow one schedule.

    Returns:
        ``(decide, phase)``: bool and int64 ``[*batch, 1]``: whether each entry decides now
        (Eq. 19) and its steps since the last decision (0 where it decides), to be written
        back at ``phase_key``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"phase": torch.tensor([[0], [1], [2]]),
        ...                  "is_init": torch.tensor([[False], [False], [True]])}, [3])
        >>> decide, phase = schedule_step(td, 3, phase_key="phase", init_key="is_init")
        >>> decide.flatten().tolist(), phase.flatten().tolist()
        ([False, False, True], [1, 2, 0])
    """
    batch = tensordict.batch_size
    prev_phase = tensordict.get(phase_key, None)
    is_init = tensordict.get(init_key, None)
    if prev_phase is None:
        # Fresh rollout: step 0 for every entry (on is_init's device where the tensordict has
        # none, e.g. a collector's).
        device = tensordict.device or (None if is_init is None else is_init.device)
        step = torch.zeros(*batch, 1, dtype=torch.long, device=device)
    else:
        step = prev_phase + 1
        if is_init is not None:
            step = torch.where(is_init.reshape(step.shape), torch.zeros_like(step), step)
    return decides(step, repeat), step % repeat


def _as_key_list(keys) -> list[NestedKey]:
    return [unravel_key(k) for k in keys]


class ActionRepeat(TensorDictModuleBase):
    """Re-decides every ``repeat`` steps and repeats the decided outputs in between (Eq. 19).

    At a decision step, ``(tau - t) % repeat == 0`` counted from the start of the rollout or
    the last reset, the wrapped policy is called and its outputs are kept; at the other steps
    the outputs of the last decision step are written again (the pruning plan
    ``a_tau^i = (a, a, ..., a)`` of Eq. 2). The schedule lives in the tensordict, so the
    wrapper works inside ``env.rollout``, inside
    [`RSSMWorldModelEnv`][mspp_torchrl.world_model.RSSMWorldModelEnv] and with TorchRL collectors:

    - ``(cache_key, "phase")``: int64 ``[*batch, 1]``, steps since the last decision
      (0 at decision steps), written at every step;
    - ``(cache_key, <out_key>)``: the wrapped policy's outputs of the last decision step.

    TorchRL's ``step_mdp`` carries these root entries to the next step. The schedule restarts
    where the entries are absent (a fresh rollout) and where ``init_key`` is ``True`` (an
    episode start marked by TorchRL's `InitTracker`; attach
    one to real envs, since collectors keep root entries across resets: a tensordict with a
    ``truncated`` entry, a real env's, whose episodes end and reset inside a rollout, but no
    ``init_key`` is an error for ``repeat > 1``; imagination in
    [`RSSMWorldModelEnv`][mspp_torchrl.world_model.RSSMWorldModelEnv], which never resets
    inside a rollout, needs none). The policy is called
    only when some batch entry decides; entries that do not decide get the cached outputs.
    ``repeat=1`` calls the policy at every step and returns its outputs unchanged.

    Args:
        policy: a TensorDict module (``in_keys``/``out_keys``) writing at least ``action_key``.
        repeat: the repeat i >= 1.
        action_key: the action entry.
        cache_key: root entry of the schedule's sub-tensordict.
        init_key: the episode-start flag written by ``InitTracker``.

    Raises:
        ValueError: for a ``repeat`` that is not an integer >= 1, or a ``policy`` that is not
            a TensorDict module (``in_keys``/``out_keys``) declaring ``action_key`` among its
            out_keys; or (at a call) a real env's tensordict (it has ``truncated``) without
            ``init_key``, whose schedule would run straight across resets.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> counter = iter(range(100))
        >>> policy = TensorDictModule(
        ...     lambda x: torch.full_like(x, float(next(counter))),
        ...     in_keys=["observation"], out_keys=["action"])
        >>> pi3 = ActionRepeat(policy, repeat=3)
        >>> td = TensorDict({"observation": torch.zeros(1)}, [])
        >>> actions = []
        >>> for _ in range(7):
        ...     td = pi3(td)
        ...     actions.append(int(td["action"]))
        >>> actions  # re-decides at steps 0, 3 and 6
        [0, 0, 0, 1, 1, 1, 2]
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        repeat: int,
        *,
        action_key: NestedKey = "action",
        cache_key: str = "action_repeat",
        init_key: NestedKey = "is_init",
    ):
        super().__init__()
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ValueError(f"repeat must be an integer >= 1, got {repeat!r}")
        if not isinstance(policy, TensorDictModuleBase):
            # A plain nn.Module would only fail at the first call, deep inside torch.
            raise ValueError(
                f"policy={type(policy).__name__}: must be a TensorDict module with in_keys and "
                f"out_keys writing {action_key!r} (e.g. TensorDictModule(net, in_keys=[...], "
                f"out_keys=[{action_key!r}]))"
            )
        self.policy = policy
        self.repeat = repeat
        self.action_key = unravel_key(action_key)
        self.cache_key = cache_key
        self.init_key = unravel_key(init_key)
        policy_out = _as_key_list(policy.out_keys)
        if self.action_key not in policy_out:
            raise ValueError(
                f"policy must write action_key={action_key!r}; its out_keys are {policy_out}"
            )
        self.policy_out_keys = policy_out
        self.phase_key = (cache_key, "phase")
        self.cached_keys = [(cache_key, *(k if isinstance(k, tuple) else (k,)))
                            for k in policy_out]
        self.in_keys = _as_key_list(policy.in_keys) + [
            self.phase_key, *self.cached_keys, self.init_key
        ]
        self.out_keys = policy_out + [self.phase_key, *self.cached_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        if self.repeat > 1 and "truncated" in tensordict.keys() and (
            self.init_key not in tensordict.keys(include_nested=True)
        ):
            # A real env (its episodes end) that does not mark episode starts.
            raise ValueError(
                f"ActionRepeat(repeat={self.repeat}): the env's tensordict has 'truncated' but "
                f"no init_key={self.init_key!r}, so the schedule would run across resets: "
                "append TorchRL's InitTracker to the env (env.append_transform(InitTracker()))"
            )
        # A fresh rollout is step 0, where every entry decides (no cached outputs needed).
        decide, phase = schedule_step(tensordict, self.repeat, phase_key=self.phase_key,
                                      init_key=self.init_key)  # [*batch, 1] each

        if bool(decide.all()):
            tensordict = self.policy(tensordict)
        elif bool(decide.any()):
            tensordict = self.policy(tensordict)
            for out_key, cached_key in zip(self.policy_out_keys, self.cached_keys):
                fresh, cached = tensordict.get(out_key), tensordict.get(cached_key)
                mask = decide.reshape(*batch, *([1] * (fresh.ndim - len(batch))))
                tensordict.set(out_key, torch.where(mask, fresh, cached))
        else:
            # No entry decides: the policy is not called; the decision-step outputs repeat.
            for out_key, cached_key in zip(self.policy_out_keys, self.cached_keys):
                tensordict.set(out_key, tensordict.get(cached_key))

        for out_key, cached_key in zip(self.policy_out_keys, self.cached_keys):
            tensordict.set(cached_key, tensordict.get(out_key))
        tensordict.set(self.phase_key, phase)
        return tensordict


_RESIZE_MODES = ("area", "bilinear")


def _key_list(keys) -> list[NestedKey]:
    """One key (a string) or a list of keys, as a list (``list("pixels")`` would split it)."""
    return [keys] if isinstance(keys, str) else list(keys)


class ResizePixels(ObservationTransform):
    """Resizes image observations to ``size`` with ``torch.nn.functional.interpolate``.

    A torchvision-free stand-in for TorchRL's ``Resize`` (which imports torchvision): it takes
    uint8 (or floating) frames ``[*, H, W, C]`` (channels last, as TorchRL's
    ``DMControlEnv(..., from_pixels=True)`` and ``GymEnv(..., from_pixels=True)`` return them)
    or ``[*, C, H, W]`` (channels first) and writes ``[*, C, height, width]``, channels first:
    the ``pixels`` uint8 ``[3, 64, 64]`` that
    [`RSSMWorldModel(obs_shape=(3, 64, 64))`][mspp_torchrl.world_model.RSSMWorldModel] and
    ``make_env(..., from_pixels=True)`` use. The leading dims ``*`` (batched envs, time) are
    kept. The layout is read from the shape: channels last when only the last dim is 3,
    channels first when only the third-to-last is; pass ``channels_last`` otherwise.

    uint8 frames stay uint8: interpolation runs in float32 and the result is rounded to
    the nearest integer (ties to even). Floating frames keep their dtype and are not
    rounded. The observation spec is updated to the new shape (``Bounded`` and ``Unbounded``
    specs keep their class, dtype and device), and the transform applies at reset and at
    every step, and in ``forward`` (e.g. as a replay buffer transform).

    ``mode="area"`` (the default) averages the input pixels each output pixel covers (an
    adaptive average pool): for an integer factor (128 -> 64, 256 -> 64) every output pixel
    is exactly the mean of its block, with no aliasing and nothing mixed in from
    neighbouring blocks (OpenCV's ``INTER_AREA``, Gymnasium's Atari preprocessing). For
    non-integer factors the windows overlap by one pixel. When upscaling it repeats pixels
    like nearest-neighbour. ``mode="bilinear"`` runs with ``antialias=True`` (a triangle
    filter widened by the scale factor, as torchvision's ``Resize`` and PIL do): smoother
    for non-integer factors and for upscaling, but each output pixel also takes weight from
    the neighbouring blocks.

    Args:
        size: output ``height`` and ``width``: an int (square) or ``(height, width)``, each
            an integer >= 1.
        in_keys: image entries to resize; ``["pixels"]`` when ``None``.
        out_keys: where the resized images go; ``in_keys`` when ``None``.
        mode: ``"area"`` or ``"bilinear"`` (with antialiasing).
        channels_last: layout of the input; ``None`` infers it from the shape (above).

    Raises:
        ValueError: for a bad ``size``, ``mode``, ``channels_last`` or ``out_keys`` (named
            with its value); at call time for an image that is not uint8 or floating, has
            fewer than 3 dims or whose layout cannot be inferred (naming the key and shape),
            or an observation spec that is not ``Bounded`` or ``Unbounded``.

    Examples:
        A 4 x 4 channels-last frame becomes a 2 x 2 channels-first one, each pixel the mean
        of a 2 x 2 block:

        >>> import torch
        >>> from tensordict import TensorDict
        >>> frame = torch.tensor([[0, 2, 10, 20],
        ...                       [4, 6, 30, 40],
        ...                       [100, 100, 255, 255],
        ...                       [100, 100, 255, 251]], dtype=torch.uint8)
        >>> frame = frame[..., None].expand(4, 4, 3)  # [H, W, 3]: the same in every channel
        >>> t = ResizePixels(size=2, in_keys=["pixels"])
        >>> out = t(TensorDict({"pixels": frame}, []))["pixels"]
        >>> out.shape, out.dtype
        (torch.Size([3, 2, 2]), torch.uint8)
        >>> out[0].tolist()  # (0 + 2 + 4 + 6) / 4 = 3, (10 + 20 + 30 + 40) / 4 = 25, ...
        [[3, 25], [100, 254]]

        In a TorchRL env (here ``DMControlEnv`` frames, 240 x 320 channels last):

        >>> from torchrl.envs import DMControlEnv, TransformedEnv
        >>> env = TransformedEnv(
        ...     DMControlEnv("cartpole", "balance", from_pixels=True, pixels_only=True),
        ...     ResizePixels(64))
        >>> env.observation_spec["pixels"].shape
        torch.Size([3, 64, 64])
        >>> env.reset()["pixels"].shape
        torch.Size([3, 64, 64])
    """

    def __init__(
        self,
        size: int | tuple[int, int],
        in_keys: list[NestedKey] | None = None,
        out_keys: list[NestedKey] | None = None,
        *,
        mode: str = "area",
        channels_last: bool | None = None,
    ):
        sizes = (size, size) if not isinstance(size, (tuple, list)) else tuple(size)
        if len(sizes) != 2 or any(
            isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in sizes
        ):
            raise ValueError(
                f"size must be an integer >= 1 or a (height, width) pair of them, got {size!r}"
            )
        if mode not in _RESIZE_MODES:
            raise ValueError(f"mode must be one of {_RESIZE_MODES}, got {mode!r}")
        if channels_last is not None and not isinstance(channels_last, bool):
            raise ValueError(f"channels_last must be None, True or False, got {channels_last!r}")
        in_keys = ["pixels"] if in_keys is None else _key_list(in_keys)
        out_keys = list(in_keys) if out_keys is None else _key_list(out_keys)
        if len(out_keys) != len(in_keys):
            raise ValueError(
                f"out_keys={out_keys!r} must have one key per in_key (in_keys={in_keys!r})"
            )
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.size = (int(sizes[0]), int(sizes[1]))
        self.mode = mode
        self.channels_last = channels_last

    def _is_channels_last(self, shape: torch.Size, key: object) -> bool:
        if len(shape) < 3:
            raise ValueError(
                f"ResizePixels: {key!r} must be an image [*, H, W, C] or [*, C, H, W], "
                f"got shape {tuple(shape)}"
            )
        if self.channels_last is not None:
            return self.channels_last
        last, first = shape[-1] == 3, shape[-3] == 3
        if last != first:
            return last
        raise ValueError(
            f"ResizePixels: cannot tell the layout of {key!r} with shape {tuple(shape)} (3 "
            f"channels neither last nor third-to-last, or both); pass channels_last=True "
            f"([*, H, W, C]) or channels_last=False ([*, C, H, W])"
        )

    def _resize(self, image: torch.Tensor, key: object = "pixels") -> torch.Tensor:
        """``[*, H, W, C]`` or ``[*, C, H, W]`` -> ``[*, C, height, width]``, dtype kept."""
        dtype = image.dtype
        if dtype != torch.uint8 and not dtype.is_floating_point:
            raise ValueError(
                f"ResizePixels: {key!r} must be uint8 or floating, got dtype {dtype}"
            )
        if self._is_channels_last(image.shape, key):
            image = image.movedim(-1, -3)
        lead = image.shape[:-3]
        x = image.reshape(-1, *image.shape[-3:])
        if x.shape[-2:] != self.size:
            x = x.float() if dtype == torch.uint8 else x
            if self.mode == "area":
                x = torch.nn.functional.interpolate(x, size=self.size, mode="area")
            else:
                x = torch.nn.functional.interpolate(
                    x, size=self.size, mode="bilinear", align_corners=False, antialias=True
                )
            if dtype == torch.uint8:
                x = x.round_().clamp_(0, 255).to(torch.uint8)
        return x.reshape(*lead, *x.shape[-3:]).contiguous()

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return self._resize(obs)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            value = next_tensordict.get(in_key, None)
            if value is not None:
                next_tensordict.set(out_key, self._resize(value, in_key))
            elif not self.missing_tolerance:
                raise KeyError(f"{self}: {in_key!r} not found in tensordict {next_tensordict}")
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # Transform._reset does nothing: the reset observation is resized here.
        tolerant = self.missing_tolerance
        self.set_missing_tolerance(True)
        try:
            return self._call(tensordict_reset)
        finally:
            self.set_missing_tolerance(tolerant)

    def _resize_spec(self, spec: TensorSpec, key: object) -> TensorSpec:
        channels_last = self._is_channels_last(spec.shape, key)
        channels = spec.shape[-1] if channels_last else spec.shape[-3]
        shape = torch.Size((*spec.shape[:-3], channels, *self.size))
        if isinstance(spec, Bounded):
            return Bounded(
                low=self._resize(spec.space.low, key),
                high=self._resize(spec.space.high, key),
                shape=shape,
                dtype=spec.dtype,
                device=spec.device,
            )
        if isinstance(spec, Unbounded):
            return Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
        raise ValueError(
            f"ResizePixels: the spec of {key!r} must be Bounded or Unbounded, got "
            f"{type(spec).__name__}"
        )

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if not isinstance(observation_spec, Composite):
            return self._resize_spec(observation_spec, self.in_keys[0])
        keys = observation_spec.keys(True, True)
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            if in_key in keys:
                observation_spec[out_key] = self._resize_spec(observation_spec[in_key], in_key)
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(size={self.size}, mode={self.mode!r}, "
            f"in_keys={self.in_keys}, out_keys={self.out_keys})"
        )
