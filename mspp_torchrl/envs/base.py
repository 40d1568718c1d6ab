"""The env base class: frame skip, rendering, and the traits every backend answers."""

from __future__ import annotations

import contextlib
import math
import numbers
from typing import Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from mspp_torchrl.rng import from_plain, to_plain

__all__ = ["MIN_IMAGE_SIZE", "FrameSkipEnv", "base_env"]

#: Smallest accepted ``image_size``: smaller frames carry almost no information, and a strided
#: convolutional encoder shrinks them to nothing. (The world-model encoder expects 64 x 64.)
MIN_IMAGE_SIZE = 16


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


class FrameSkipEnv(EnvBase):
    """Base of every env backend: frame skip inside ``_step``, one render per agent step.

    [`make_env`][mspp_torchrl.envs.make_env] returns a ``TransformedEnv`` around one of these
    ([`base_env`][mspp_torchrl.envs.base_env] finds it). Besides the TorchRL env API it answers
    what the rest of the package asks of an env, whatever its backend:

    * [`kind`][mspp_torchrl.envs.FrameSkipEnv.kind]: the backend, also the prefix of its
      names (``"dmc"``, ``"gym"``);
    * [`episodes_end_early`][mspp_torchrl.envs.FrameSkipEnv.episodes_end_early]: whether an
      episode may terminate before its time limit;
    * [`episode_limit`][mspp_torchrl.envs.FrameSkipEnv.episode_limit] and
      [`video_fps`][mspp_torchrl.envs.FrameSkipEnv.video_fps];
    * [`get_rng_state`][mspp_torchrl.envs.FrameSkipEnv.get_rng_state] /
      [`set_rng_state`][mspp_torchrl.envs.FrameSkipEnv.set_rng_state]: the initial-state
      sampler, as plain python values;
    * [`dm_control_env`][mspp_torchrl.envs.FrameSkipEnv.dm_control_env] (DMC only);
    * [`render_rgb`][mspp_torchrl.envs.FrameSkipEnv.render_rgb].

    A backend subclass sets ``kind`` and ``episodes_end_early``, implements
    ``from_name(name, rest, **kwargs)`` (checks the part of ``name`` after the prefix and builds
    the env), ``_sim_reset()``, ``_sim_step(action) -> (reward, terminated, truncated)``,
    ``_state() -> np.ndarray`` (the flat observation after the last call), ``_render() ->
    np.ndarray [H, W, 3] uint8``, ``_render_sized(size)``, ``_set_seed``, ``_close_sim``,
    ``_rng_state()`` / ``_set_rng_state(state)`` (numpy values allowed), and keeps its simulator
    in ``self._env``; it is registered in ``mspp_torchrl.envs.factory.BACKENDS``.

    Examples:
        >>> from mspp_torchrl.envs import FrameSkipEnv, base_env, make_env
        >>> base = base_env(make_env("dmc:cartpole-balance", frame_skip=2, seed=0))
        >>> isinstance(base, FrameSkipEnv), base.kind, base.episodes_end_early
        (True, 'dmc', False)
        >>> base.episode_limit(), base.video_fps()
        (500, 50.0)
        >>> base.close()
    """

    kind: ClassVar[str] = ""
    """The backend, also the prefix of its env names (``"dmc"`` or ``"gym"``)."""

    episodes_end_early: ClassVar[bool] = True
    """Whether an episode may end (terminate) before the time limit: ``False`` for the DMC
    suite's fixed-length tasks, ``True`` for Gymnasium MuJoCo (e.g. Hopper falling)."""

    # Tell EnvBase's metaclass not to wrap this env in a FrameSkipTransform.
    _has_frame_skip = True

    def _setup(
        self,
        *,
        obs_dim: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        frame_skip: int,
        from_pixels: bool,
        image_size: int,
    ) -> None:
        self.frame_skip = int(frame_skip)
        self.from_pixels = from_pixels
        self.image_size = int(image_size)
        self.obs_key = "pixels" if from_pixels else "observation"
        low = np.asarray(action_low, dtype=np.float64).reshape(-1)
        high = np.asarray(action_high, dtype=np.float64).reshape(-1)
        self._act_scale = (high - low) / 2.0
        self._act_offset = (high + low) / 2.0
        self._rescale = not (np.all(low == -1.0) and np.all(high == 1.0))
        self._needs_reset = True

        device = self.device
        self.action_spec = Bounded(
            low=-1.0, high=1.0, shape=(low.size,), dtype=torch.float32, device=device
        )
        if from_pixels:
            obs_spec = Bounded(
                low=0,
                high=255,
                shape=(3, self.image_size, self.image_size),
                dtype=torch.uint8,
                device=device,
            )
        else:
            obs_spec = Unbounded(shape=(obs_dim,), dtype=torch.float32, device=device)
        self.observation_spec = Composite({self.obs_key: obs_spec}, shape=(), device=device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=device)
        flag = Categorical(2, shape=(1,), dtype=torch.bool, device=device)
        self.full_done_spec = Composite(
            done=flag.clone(),
            terminated=flag.clone(),
            truncated=flag.clone(),
            shape=(),
            device=device,
        )

    # -- hooks -------------------------------------------------------------------------------
    def _sim_reset(self) -> None:
        raise NotImplementedError

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        raise NotImplementedError

    def _state(self) -> np.ndarray:
        raise NotImplementedError

    def _render(self) -> np.ndarray:
        raise NotImplementedError

    def _close_sim(self) -> None:
        raise NotImplementedError

    def _render_sized(self, size: int) -> np.ndarray:
        raise NotImplementedError

    def _rng_state(self) -> dict[str, Any]:
        raise NotImplementedError

    def _set_rng_state(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    # -- traits ------------------------------------------------------------------------------
    def episode_limit(self) -> int:
        """Agent steps of a full episode: the task's time limit over ``frame_skip``.

        DMC tasks end after their step limit (1000 simulator steps for the suite's tasks);
        Gymnasium tasks after their ``TimeLimit`` (they may terminate earlier).

        Examples:
            >>> from mspp_torchrl.envs import base_env, make_env
            >>> base = base_env(make_env("dmc:cartpole-balance", frame_skip=3, seed=0))
            >>> base.episode_limit()  # ceil(1000 / 3)
            334
            >>> base.close()
        """
        inner = self._env
        limit = getattr(inner, "_step_limit", None)  # dm_control's control.Environment
        if limit is None:
            spec = getattr(inner, "spec", None)
            limit = getattr(spec, "max_episode_steps", None) or 1000
        return int(math.ceil(float(limit) / self.frame_skip))

    def video_fps(self) -> float:
        """Real-time frame rate of one frame per agent step, clamped to [5, 60] (for videos).

        30 when the simulator does not say its time step.

        Examples:
            >>> from mspp_torchrl.envs import base_env, make_env
            >>> base = base_env(make_env("dmc:cartpole-balance", frame_skip=4, seed=0))
            >>> base.video_fps()  # control step 0.01 s, 4 per agent step
            25.0
            >>> base.close()
        """
        inner = self._env
        dt = None
        with contextlib.suppress(Exception):
            dt = float(inner.control_timestep())  # dm_control
        if dt is None:
            dt = getattr(getattr(inner, "unwrapped", inner), "dt", None)
        if not dt:
            return 30.0
        return float(min(max(1.0 / (dt * self.frame_skip), 5.0), 60.0))

    def get_rng_state(self) -> dict[str, Any]:
        """The env's own random state (its initial-state sampler), as plain python values.

        ``{"kind": ..., "state": ...}`` and, for Gymnasium, ``"pending_seed"`` (the seed the
        next reset applies). DMC: the task's ``np.random.RandomState`` state; Gymnasium: the
        unwrapped env's generator state (``None`` before the first reset). numpy arrays are
        stored as python numbers ([`to_plain`][mspp_torchrl.rng.to_plain]), so the state loads
        with ``torch.load(..., weights_only=True)``; this is the format checkpoints hold.

        Examples:
            >>> from mspp_torchrl.envs import base_env, make_env
            >>> base = base_env(make_env("dmc:cartpole-balance", seed=0))
            >>> state = base.get_rng_state()
            >>> state["kind"], state["state"][0]
            ('dmc', 'MT19937')
            >>> base.close()
        """
        state = dict(self._rng_state())
        if state["state"] is not None:
            state["state"] = to_plain(state["state"])
        return state

    def set_rng_state(self, state: dict[str, Any]) -> None:
        """Restores [`get_rng_state`][mspp_torchrl.envs.FrameSkipEnv.get_rng_state] output: the
        next reset draws what it would have.

        Args:
            state: a state of an env of the same ``kind``, as returned or as loaded from a
                checkpoint (states with numpy arrays inside are accepted as well).

        Raises:
            ValueError: ``state`` is of an env of another kind.
        """
        if not isinstance(state, dict) or state.get("kind") != self.kind:
            got = state.get("kind") if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"state is of a {got!r} env, env is a {self.kind!r} env")
        state = dict(state)
        if state["state"] is not None:
            state["state"] = from_plain(state["state"])
        self._set_rng_state(state)

    @property
    def action_scale(self) -> np.ndarray:
        """Half-width of the task's action box, float64 ``[A]``: a step applies
        ``clip(action, -1, 1) * action_scale + action_offset`` when
        [`rescales_actions`][mspp_torchrl.envs.FrameSkipEnv.rescales_actions]."""
        return self._act_scale

    @property
    def action_offset(self) -> np.ndarray:
        """Centre of the task's action box, float64 ``[A]``."""
        return self._act_offset

    @property
    def rescales_actions(self) -> bool:
        """Whether the task's action box differs from ``[-1, 1]`` (identity otherwise).

        Examples:
            >>> from mspp_torchrl.envs import base_env, make_env
            >>> base = base_env(make_env("dmc:cartpole-balance", seed=0))
            >>> base.rescales_actions, base.action_scale.tolist(), base.action_offset.tolist()
            (False, [1.0], [0.0])
            >>> base.close()
        """
        return self._rescale

    def sim_action(self, action: np.ndarray) -> np.ndarray:
        """The simulator's action for agent actions ``[..., A]``: clipped to [-1, 1], then
        mapped to the task's action box when
        [`rescales_actions`][mspp_torchrl.envs.FrameSkipEnv.rescales_actions] (float64). What
        ``step`` applies, and what the oracles apply to their candidates.

        Examples:
            >>> from mspp_torchrl.envs import base_env, make_env
            >>> base = base_env(make_env("gym:Pendulum-v1", frame_skip=1, seed=0))
            >>> base.sim_action(np.array([[0.5], [3.0]])).tolist()  # box [-2, 2]
            [[1.0], [2.0]]
            >>> base.close()
        """
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        if self._rescale:
            action = action * self._act_scale + self._act_offset
        return action

    def dm_control_env(self) -> Any:
        """The dm_control ``Environment`` inside a DMC env (its ``physics`` and ``task``).

        Raises:
            ValueError: the env is not a DMC env.
        """
        raise ValueError(
            f"env must be a DMC env of make_env ('dmc:<domain>-<task>'), got a {self.kind!r} "
            f"env ({type(self).__name__})"
        )

    # -- public rendering --------------------------------------------------------------------
    def render_rgb(self, size: int | None = None) -> np.ndarray:
        """Renders the current simulator state as an RGB frame, for state and pixel envs alike.

        Does not step or otherwise change the simulation, and does not touch the frames a
        pixel env observes. DMC tasks render through camera 0 and Gymnasium tasks through the
        env's default camera, as pixel observations do. Renderers for sizes other than a pixel
        env's own ``image_size`` are built on first use, kept, and freed by ``close()``.

        Args:
            size: height and width in pixels, an integer >= ``MIN_IMAGE_SIZE`` (16) and no
                larger than the model's offscreen buffer; ``None`` means ``image_size``.

        Returns:
            A new ``numpy`` array, uint8 ``[size, size, 3]``.

        Raises:
            ValueError: ``size`` is not an integer in the range above.
            RuntimeError: the env is closed.
        """
        size = self.image_size if size is None else size
        if not _is_int(size) or size < MIN_IMAGE_SIZE:
            raise ValueError(f"size must be an integer >= {MIN_IMAGE_SIZE}, got {size!r}")
        if self.__dict__.get("is_closed", True):
            raise RuntimeError("render_rgb() called on a closed env")
        if self.from_pixels and size == self.image_size:
            frame = self._render()
        else:
            frame = self._render_sized(int(size))
        return np.array(frame, dtype=np.uint8, copy=True)

    # -- EnvBase API -------------------------------------------------------------------------
    def _observe(self) -> torch.Tensor:
        if self.from_pixels:
            frame = np.ascontiguousarray(np.asarray(self._render()).transpose(2, 0, 1))
            return torch.from_numpy(frame)
        return torch.from_numpy(np.asarray(self._state(), dtype=np.float32))

    def _flags(self, terminated: bool, truncated: bool) -> dict[str, torch.Tensor]:
        return {
            "done": torch.tensor([terminated or truncated]),
            "terminated": torch.tensor([terminated]),
            "truncated": torch.tensor([truncated]),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        self._sim_reset()
        self._needs_reset = False
        out = {self.obs_key: self._observe(), **self._flags(False, False)}
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._needs_reset:
            raise RuntimeError(
                "step() called before reset() or after the episode ended; call reset() first."
            )
        action = self.sim_action(
            tensordict.get("action").detach().to("cpu", torch.float64).numpy().reshape(-1))
        reward = 0.0
        terminated = truncated = False
        for _ in range(self.frame_skip):
            r, terminated, truncated = self._sim_step(action)
            reward += r
            if terminated or truncated:
                break
        self._needs_reset = terminated or truncated
        out = {
            self.obs_key: self._observe(),
            "reward": torch.tensor([reward], dtype=torch.float32),
            **self._flags(terminated, truncated),
        }
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if not self.__dict__.get("is_closed", True):
            try:
                self._close_sim()
            finally:
                self.is_closed = True


def base_env(env: Any) -> FrameSkipEnv:
    """The [`FrameSkipEnv`][mspp_torchrl.envs.FrameSkipEnv] inside an env of
    [`make_env`][mspp_torchrl.envs.make_env], through any ``TransformedEnv`` wrappers.

    Raises:
        TypeError: ``env`` was not made by ``make_env``.

    Examples:
        >>> from mspp_torchrl.envs import base_env, make_env
        >>> env = make_env("dmc:cartpole-balance", seed=0)
        >>> base_env(env) is env.base_env, base_env(env.base_env) is env.base_env
        (True, True)
        >>> env.close()
    """
    base = env
    for _ in range(32):  # unwrap TransformedEnv(TransformedEnv(...)) chains
        if isinstance(base, FrameSkipEnv):
            return base
        base = getattr(base, "base_env", None)
    raise TypeError(f"env must be made by mspp_torchrl.envs.make_env, got {type(env).__name__}")
