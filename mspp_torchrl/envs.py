"""Environment factory: DeepMind Control Suite and Gymnasium MuJoCo tasks as TorchRL envs.

[`make_env`][mspp_torchrl.envs.make_env] returns a TorchRL
[`TransformedEnv`](https://pytorch.org/rl/stable/reference/generated/torchrl.envs.transforms.TransformedEnv.html)
whose base env implements frame skip itself: the simulator is stepped ``frame_skip`` times per
agent step, the rewards are summed, the loop stops as soon as the episode ends, and (for pixel
envs) a single frame is rendered at the end. TorchRL's ``FrameSkipTransform`` is not used: it
renders every sub-step and does not stop at the end of an episode.

One agent step, as returned by ``env.rand_step(env.reset())`` (state env; pixel envs carry
``pixels`` instead of ``observation``)::

    TensorDict(batch_size=[])
        action            float32 [A]       in [-1, 1]
        observation       float32 [D]       (pixel envs: pixels uint8 [3, H, W])
        done, terminated, truncated   bool [1]
        is_init           bool    [1]       InitTracker: True right after a reset
        step_count        int64   [1]       StepCounter: agent steps since the reset
        episode_reward    float32 [1]       RewardSum: return so far
        next: TensorDict
            observation   float32 [D]       (or pixels uint8 [3, H, W])
            reward        float32 [1]       sum over the frame-skip sub-steps
            done, terminated, truncated   bool [1]
            is_init, step_count, episode_reward

``MUJOCO_GL`` defaults to ``egl`` (set when this module is imported, before MuJoCo or
dm_control are loaded): on headless machines without a display ``glfw`` fails, and ``osmesa``
may not be installed.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import contextlib  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import numbers  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from typing import Any, NamedTuple  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, Unbounded  # noqa: E402
from torchrl.envs import (  # noqa: E402
    Compose,
    EnvBase,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)

__all__ = [
    "MIN_IMAGE_SIZE",
    "EnvSpecs",
    "dm_control_env",
    "env_rng_state",
    "env_specs",
    "episode_limit",
    "make_env",
    "set_env_rng_state",
    "video_fps",
]

#: Smallest accepted ``image_size``: smaller frames carry almost no information, and a strided
#: convolutional encoder shrinks them to nothing. (The world-model encoder expects 64 x 64.)
MIN_IMAGE_SIZE = 16

_DMC_PREFIX = "dmc"
_GYM_PREFIX = "gym"


_logger = logging.getLogger(__name__)


def _log_mujoco_warning(message: Any) -> None:
    if isinstance(message, bytes):
        message = message.decode(errors="replace")
    _logger.info("MuJoCo: %s", message)


@contextlib.contextmanager
def _mujoco_warnings_to_logging() -> Iterator[None]:
    """Routes MuJoCo warnings to ``logging`` (level INFO) while building a model.

    Without a handler MuJoCo appends its warnings (e.g. HalfCheetah-v5's deprecated
    ``settotalmass``) to ``MUJOCO_LOG.TXT`` in the working directory. The previous handler
    (dm_control installs one on import) is restored afterwards.
    """
    import mujoco

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(_log_mujoco_warning)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _check_args(name: Any, from_pixels: Any, frame_skip: Any, seed: Any, image_size: Any) -> None:
    if not isinstance(name, str):
        raise ValueError(f"name must be a string like 'dmc:cartpole-balance', got {name!r}")
    if not isinstance(from_pixels, bool):
        raise ValueError(f"from_pixels must be a bool, got {from_pixels!r}")
    if not _is_int(frame_skip) or frame_skip < 1:
        raise ValueError(f"frame_skip must be an integer >= 1, got {frame_skip!r}")
    if not _is_int(image_size) or image_size < MIN_IMAGE_SIZE:
        raise ValueError(f"image_size must be an integer >= {MIN_IMAGE_SIZE}, got {image_size!r}")
    if seed is not None and (not _is_int(seed) or not 0 <= seed < 2**32):
        raise ValueError(f"seed must be None or an integer in [0, 2**32), got {seed!r}")


class _FrameSkipEnv(EnvBase):
    """Single-env base: frame skip inside ``_step``, one render per agent step.

    Subclasses implement ``_sim_reset()``, ``_sim_step(action) -> (reward, terminated,
    truncated)``, ``_state() -> np.ndarray`` (the flat observation after the last call),
    ``_render() -> np.ndarray [H, W, 3] uint8``, ``_set_seed`` and ``_close_sim``.
    """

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
        action = tensordict.get("action").detach().to("cpu", torch.float64).numpy()
        action = np.clip(action.reshape(-1), -1.0, 1.0)
        if self._rescale:
            action = action * self._act_scale + self._act_offset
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


class _DMCEnv(_FrameSkipEnv):
    """dm_control suite task; observation entries concatenated in the task's own order."""

    def __init__(
        self,
        domain: str,
        task: str,
        *,
        from_pixels: bool,
        frame_skip: int,
        seed: int | None,
        image_size: int,
        device: torch.device | str,
    ) -> None:
        from dm_control import suite
        from dm_env import specs as dm_specs

        super().__init__(device=device, batch_size=torch.Size([]))
        name = f"dmc:{domain}-{task}"
        self._env = suite.load(domain, task, task_kwargs={"random": seed})
        self.is_closed = False
        act = self._env.action_spec()
        if isinstance(act, dm_specs.DiscreteArray) or not np.issubdtype(act.dtype, np.floating):
            self.close()
            raise ValueError(f"name={name!r}: discrete action spaces are not supported")
        obs_spec = self._env.observation_spec()
        layout, start = {}, 0
        for key, spec in obs_spec.items():
            size = int(np.prod(spec.shape))
            layout[key] = slice(start, start + size)
            start += size
        #: Where each dm_control observation entry lives in the flat ``observation`` vector.
        self.observation_layout = layout
        self._last_obs = None
        self._camera = None
        self._extra_cameras: dict[int, Any] = {}  # render_rgb() at other sizes
        if from_pixels:
            from dm_control.mujoco import engine

            try:
                # One camera for the env's lifetime: physics.render() builds (and frees) a
                # new Camera and scene on every call (cost: docs/install.md).
                self._camera = engine.Camera(
                    self._env.physics, height=image_size, width=image_size, camera_id=0
                )
                self._camera.render()
            except Exception as err:  # any rendering failure
                self.close()
                raise ValueError(
                    f"from_pixels=True: {name!r} cannot render {image_size}x{image_size} frames "
                    f"(image_size={image_size}, MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {err}"
                ) from err
        self._setup(
            obs_dim=start,
            action_low=np.broadcast_to(act.minimum, act.shape),
            action_high=np.broadcast_to(act.maximum, act.shape),
            frame_skip=frame_skip,
            from_pixels=from_pixels,
            image_size=image_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        # The task draws every episode's initial state from this RandomState.
        self._env.task._random = np.random.RandomState(seed)
        self._needs_reset = True

    def get_rng_state(self) -> dict[str, Any]:
        """The task's initial-state sampler state (numpy's ``RandomState.get_state()``)."""
        return {"kind": "dmc", "state": self._env.task._random.get_state()}

    def set_rng_state(self, state: dict[str, Any]) -> None:
        """Restores [`get_rng_state`][mspp_torchrl.envs._DMCEnv.get_rng_state] output."""
        self._env.task._random.set_state(state["state"])

    def _sim_reset(self) -> None:
        self._last_obs = self._env.reset().observation

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        ts = self._env.step(action)
        self._last_obs = ts.observation
        if ts.last():
            # dm_control ends episodes with discount 0 on termination, 1 on the time limit.
            terminated = bool(ts.discount == 0.0)
            return float(ts.reward or 0.0), terminated, not terminated
        return float(ts.reward or 0.0), False, False

    def _state(self) -> np.ndarray:
        obs = self._last_obs
        return np.concatenate(
            [np.asarray(obs[k], dtype=np.float32).ravel() for k in self.observation_layout]
        )

    def _render(self) -> np.ndarray:
        return self._camera.render()

    def _render_sized(self, size: int) -> np.ndarray:
        camera = self._extra_cameras.get(size)
        if camera is None:
            from dm_control.mujoco import engine

            offscreen = self._env.physics.model.vis.global_
            if size > min(offscreen.offwidth, offscreen.offheight):
                raise ValueError(
                    f"size={size} exceeds the model's offscreen buffer "
                    f"({offscreen.offwidth}x{offscreen.offheight})"
                )
            camera = engine.Camera(self._env.physics, height=size, width=size, camera_id=0)
            self._extra_cameras[size] = camera
        return camera.render()

    def _close_sim(self) -> None:
        self._camera = None
        self._extra_cameras = {}
        physics = getattr(self._env, "physics", None)
        free = getattr(physics, "free", None)
        if free is not None:
            free()
        self._env.close()


class _GymEnv(_FrameSkipEnv):
    """Gymnasium task with a continuous (Box) action space; the env's own TimeLimit applies."""

    def __init__(
        self,
        env_id: str,
        *,
        from_pixels: bool,
        frame_skip: int,
        seed: int | None,
        image_size: int,
        device: torch.device | str,
    ) -> None:
        import gymnasium as gym

        super().__init__(device=device, batch_size=torch.Size([]))
        name = f"gym:{env_id}"
        kwargs = {}
        if from_pixels:
            kwargs = {"render_mode": "rgb_array", "width": image_size, "height": image_size}
        try:
            with _mujoco_warnings_to_logging():
                self._env = gym.make(env_id, **kwargs)
        except TypeError as err:
            if not from_pixels:
                raise
            raise ValueError(
                f"from_pixels=True: {name!r} cannot render {image_size}x{image_size} frames "
                f"(image_size={image_size}; it does not accept width/height): {err}"
            ) from err
        self.is_closed = False
        act = self._env.action_space
        if not isinstance(act, gym.spaces.Box) or not np.issubdtype(act.dtype, np.floating):
            self.close()
            raise ValueError(
                f"name={name!r}: only continuous (Box) action spaces are supported, got {act}"
            )
        if not (np.all(np.isfinite(act.low)) and np.all(np.isfinite(act.high))):
            self.close()
            raise ValueError(f"name={name!r}: action bounds must be finite to rescale, got {act}")
        self._obs_space = self._env.observation_space
        self._flat_obs = isinstance(self._obs_space, gym.spaces.Box)
        obs_dim = gym.spaces.flatdim(self._obs_space)
        #: Where the gym observation lives in the flat ``observation`` vector.
        self.observation_layout = {"observation": slice(0, obs_dim)}
        self._act_dtype = act.dtype
        self._pending_seed = seed
        self._last_obs = None
        self._extra_renderers: dict[int, Any] = {}  # render_rgb() at other sizes
        if from_pixels:
            try:
                self._env.reset(seed=seed)
                frame = self._env.render()
                shape = None if frame is None else np.asarray(frame).shape
            except Exception as err:  # any rendering failure
                self.close()
                raise ValueError(
                    f"from_pixels=True: {name!r} cannot render frames "
                    f"(image_size={image_size}): {err}"
                ) from err
            if shape != (image_size, image_size, 3):
                self.close()
                raise ValueError(
                    f"from_pixels=True: {name!r} rendered frames of shape {shape}, expected "
                    f"({image_size}, {image_size}, 3) for image_size={image_size}"
                )
        self._setup(
            obs_dim=obs_dim,
            action_low=act.low,
            action_high=act.high,
            frame_skip=frame_skip,
            from_pixels=from_pixels,
            image_size=image_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        # Applied by the next reset (gymnasium seeds through reset(seed=...)).
        self._pending_seed = seed
        self._needs_reset = True

    def get_rng_state(self) -> dict[str, Any]:
        """The pending reset seed and the unwrapped env's generator state (or ``None``)."""
        gen = getattr(self._env.unwrapped, "_np_random", None)
        return {"kind": "gym", "pending_seed": self._pending_seed,
                "state": None if gen is None else gen.bit_generator.state}

    def set_rng_state(self, state: dict[str, Any]) -> None:
        """Restores [`get_rng_state`][mspp_torchrl.envs._GymEnv.get_rng_state] output."""
        import gymnasium as gym

        self._pending_seed = state["pending_seed"]
        if state["state"] is not None:
            gen, _ = gym.utils.seeding.np_random(0)
            gen.bit_generator.state = state["state"]
            self._env.unwrapped._np_random = gen

    def _sim_reset(self) -> None:
        seed, self._pending_seed = self._pending_seed, None
        self._last_obs, _ = self._env.reset(seed=seed)

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        obs, reward, terminated, truncated, _ = self._env.step(action.astype(self._act_dtype))
        self._last_obs = obs
        return float(reward), bool(terminated), bool(truncated)

    def _state(self) -> np.ndarray:
        if self._flat_obs:
            return np.asarray(self._last_obs, dtype=np.float32).reshape(-1)
        import gymnasium as gym

        return np.asarray(gym.spaces.flatten(self._obs_space, self._last_obs), dtype=np.float32)

    def _render(self) -> np.ndarray:
        return self._env.render()

    def _render_sized(self, size: int) -> np.ndarray:
        unwrapped = self._env.unwrapped
        own = getattr(unwrapped, "mujoco_renderer", None)
        if own is None or not hasattr(unwrapped, "model"):
            raise ValueError(
                f"render_rgb(size={size}): {unwrapped.__class__.__name__} is not a MuJoCo env"
            )
        renderer = self._extra_renderers.get(size)
        if renderer is None:
            from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

            offscreen = unwrapped.model.vis.global_
            if size > min(offscreen.offwidth, offscreen.offheight):
                raise ValueError(
                    f"size={size} exceeds the model's offscreen buffer "
                    f"({offscreen.offwidth}x{offscreen.offheight})"
                )
            renderer = MujocoRenderer(
                unwrapped.model,
                unwrapped.data,
                default_cam_config=own.default_cam_config,
                width=size,
                height=size,
                max_geom=own.max_geom,
                camera_id=own.camera_id,
                visual_options=dict(own._vopt),
            )
            self._extra_renderers[size] = renderer
        # Each renderer has its own GL context: make ours current, then give the env's own
        # renderer (pixel envs) its context back so its next frame goes to the right buffer.
        renderer._get_viewer("rgb_array").make_context_current()
        try:
            return renderer.render("rgb_array")
        finally:
            if own.viewer is not None:
                own.viewer.make_context_current()

    def _close_sim(self) -> None:
        renderers = self.__dict__.get("_extra_renderers", {})  # close() may run mid-__init__
        self._extra_renderers = {}
        for renderer in renderers.values():
            for viewer in renderer._viewers.values():
                viewer.free()
        self._env.close()


def _make_base_env(
    name: str,
    *,
    from_pixels: bool,
    frame_skip: int,
    seed: int | None,
    image_size: int,
    device: torch.device | str,
) -> _FrameSkipEnv:
    prefix, sep, rest = name.partition(":")
    kwargs = {
        "from_pixels": from_pixels,
        "frame_skip": frame_skip,
        "seed": seed,
        "image_size": image_size,
        "device": device,
    }
    if sep and prefix == _DMC_PREFIX:
        from dm_control import suite

        domain, sep, task = rest.partition("-")
        domains = sorted({d for d, _ in suite.ALL_TASKS})
        if not sep or not task:
            raise ValueError(
                f"name={name!r}: expected 'dmc:<domain>-<task>' (e.g. 'dmc:cartpole-balance')"
            )
        if domain not in domains:
            raise ValueError(
                f"name={name!r}: unknown dm_control domain {domain!r}; known domains: "
                f"{', '.join(domains)}"
            )
        tasks = sorted(t for d, t in suite.ALL_TASKS if d == domain)
        if task not in tasks:
            raise ValueError(
                f"name={name!r}: unknown task {task!r} for domain {domain!r}; known tasks: "
                f"{', '.join(tasks)}"
            )
        return _DMCEnv(domain, task, **kwargs)
    if sep and prefix == _GYM_PREFIX:
        import gymnasium as gym

        if rest not in gym.registry:
            raise ValueError(
                f"name={name!r}: unknown Gymnasium id {rest!r} (e.g. 'gym:HalfCheetah-v5')"
            )
        return _GymEnv(rest, **kwargs)
    raise ValueError(
        f"name={name!r}: unknown suite prefix {prefix if sep else None!r}; expected "
        f"'{_DMC_PREFIX}:<domain>-<task>' or '{_GYM_PREFIX}:<EnvId>'"
    )


def make_env(
    name: str,
    *,
    from_pixels: bool = False,
    frame_skip: int = 2,
    seed: int | None = None,
    image_size: int = 64,
    device: torch.device | str = "cpu",
) -> TransformedEnv:
    """Builds a DMC or Gymnasium continuous-control task as a TorchRL env.

    The base env steps the simulator ``frame_skip`` times per agent step with the same action,
    sums the rewards, stops early when the episode ends and, for pixel envs, renders one frame
    at the end. It is wrapped in ``TransformedEnv(base, Compose(InitTracker(), StepCounter(),
    RewardSum()))``, which adds ``is_init``, ``step_count`` and ``episode_reward``.

    Actions are float32 in ``[-1, 1]``; they are clipped to that box and mapped linearly onto
    the task's own bounds (identity for the MuJoCo tasks, whose bounds already are
    ``[-1, 1]``). Episodes end on the task's own limits: 1000 simulator steps for DMC (500
    agent steps at ``frame_skip=2``, sets ``truncated``) and the registered ``TimeLimit`` for
    Gymnasium (1000 steps for the MuJoCo v5 tasks, sets ``truncated``); Gymnasium terminations
    (e.g. Hopper falling) set ``terminated``. A frame-skip loop that reaches the end stops
    there, so the last agent step may cover fewer sub-steps. ``done = terminated | truncated``.

    Observations:

    * states, DMC: every entry of the task's observation dict, flattened and concatenated in
      the task's own (fixed) order, as float32 ``observation``; the slices are in
      ``env.base_env.observation_layout`` (cartpole: ``position`` [3] then ``velocity`` [2]).
    * states, Gymnasium: the observation as float32 ``observation`` (non-Box spaces are
      flattened with ``gymnasium.spaces.flatten``).
    * pixels: uint8 ``pixels`` [3, image_size, image_size] (channels first), rendered directly
      at that size (DMC: camera 0; Gymnasium: the env's default camera) and only once per
      agent step. Pixel envs carry no state ``observation``.

    Seeding: ``seed`` seeds the task's initial-state sampler, so two envs built with the same
    seed give the same first observation and, for the same actions, the same rollout; later
    episodes continue the same random stream. ``env.set_seed(s)`` re-seeds the next reset.

    Args:
        name: ``"dmc:<domain>-<task>"`` (split on the first ``-``, so
            ``"dmc:ball_in_cup-catch"`` and ``"dmc:point_mass-easy"`` work) or
            ``"gym:<EnvId>"`` (e.g. ``"gym:HalfCheetah-v5"``).
        from_pixels: observe uint8 ``pixels`` instead of the state vector.
        frame_skip: simulator steps per agent step (>= 1).
        seed: seed of the initial-state sampler, in ``[0, 2**32)``; ``None`` draws one from
            the OS.
        image_size: height and width of rendered frames; an integer >= ``MIN_IMAGE_SIZE``
            (16). Checked even for state envs.
        device: device of the returned tensors.

    Returns:
        A ``TransformedEnv`` with batch size ``[]`` that passes
        ``torchrl.envs.utils.check_env_specs``. Its base env (``env.base_env``) has
        ``frame_skip``, ``from_pixels``, ``image_size``, ``obs_key`` (``"observation"`` or
        ``"pixels"``) and ``observation_layout`` attributes.

    Raises:
        ValueError: unknown suite prefix, domain, task or Gymnasium id (names the ``name``
            argument); a discrete or unbounded action space; ``frame_skip`` < 1,
            ``image_size`` < 16 or not an int, an invalid ``seed``; ``from_pixels=True`` for
            an env that cannot render ``image_size`` x ``image_size`` frames.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> env = make_env("dmc:cartpole-balance", seed=0)
        >>> env.action_spec.shape, env.observation_spec["observation"].shape
        (torch.Size([1]), torch.Size([5]))
        >>> td = env.rollout(3)
        >>> td["next", "reward"].shape, td["next", "step_count"][:, 0].tolist()
        (torch.Size([3, 1]), [1, 2, 3])
        >>> bool(td["is_init"][0]), bool(td["is_init"][1])
        (True, False)
        >>> again = make_env("dmc:cartpole-balance", seed=0)
        >>> bool((again.reset()["observation"] == td[0]["observation"]).all())
        True
        >>> env.close(); again.close()
    """
    _check_args(name, from_pixels, frame_skip, seed, image_size)
    base = _make_base_env(
        name,
        from_pixels=from_pixels,
        frame_skip=frame_skip,
        seed=seed,
        image_size=image_size,
        device=device,
    )
    return TransformedEnv(base, Compose(InitTracker(), StepCounter(), RewardSum()))


# ---------------------------------------------------------------------------------------------
# What the rest of the package reads of an env
def _base(env: Any) -> _FrameSkipEnv:
    base = env
    for _ in range(32):  # unwrap TransformedEnv(TransformedEnv(...)) chains
        if isinstance(base, _FrameSkipEnv):
            return base
        base = getattr(base, "base_env", None)
    raise TypeError(f"env must be made by mspp_torchrl.envs.make_env, got {type(env).__name__}")


def env_rng_state(env: Any) -> dict[str, Any]:
    """The env's own random state (its initial-state sampler), numpy types included.

    DMC: the task's ``np.random.RandomState`` state; Gymnasium: the pending reset seed and
    the unwrapped env's generator state. Restore it with
    [`set_env_rng_state`][mspp_torchrl.envs.set_env_rng_state];
    [`mspp_torchrl.checkpoint`][mspp_torchrl.checkpoint] stores it as plain python values.

    Examples:
        >>> env = make_env("dmc:cartpole-balance", seed=0)
        >>> state = env_rng_state(env)
        >>> first = env.reset()["observation"]
        >>> set_env_rng_state(env, state)
        >>> bool((env.reset()["observation"] == first).all())
        True
        >>> env.close()
    """
    return _base(env).get_rng_state()


def set_env_rng_state(env: Any, state: dict[str, Any]) -> None:
    """Restores [`env_rng_state`][mspp_torchrl.envs.env_rng_state] output (the next reset draws
    what it would have); the env must be of the same kind (DMC or Gymnasium)."""
    base = _base(env)
    kind = "dmc" if isinstance(base, _DMCEnv) else "gym"
    if state.get("kind") != kind:
        raise ValueError(f"state is of a {state.get('kind')!r} env, env is a {kind!r} env")
    base.set_rng_state(state)


def dm_control_env(env: Any) -> Any:
    """The dm_control ``Environment`` inside a ``dmc:`` env of
    [`make_env`][mspp_torchrl.envs.make_env] (its ``physics`` and ``task``).

    Raises:
        ValueError: ``env`` is not a DMC env.

    Examples:
        >>> env = make_env("dmc:cartpole-balance", seed=0)
        >>> type(dm_control_env(env).task).__name__
        'Balance'
        >>> env.close()
    """
    base = _base(env)
    if not isinstance(base, _DMCEnv):
        raise ValueError(
            f"env must be a DMC env of make_env ('dmc:<domain>-<task>'), got {type(base).__name__}"
        )
    return base._env


def episode_limit(env: Any) -> int:
    """Agent steps of a full episode of a [`make_env`][mspp_torchrl.envs.make_env] env.

    DMC tasks end after their step limit (1000 simulator steps for the suite's tasks);
    Gymnasium tasks after their ``TimeLimit`` (they may terminate earlier).

    Examples:
        >>> env = make_env("dmc:cartpole-balance", frame_skip=2, seed=0)
        >>> episode_limit(env)
        500
        >>> env.close()
    """
    base = _base(env)
    inner = base._env
    limit = getattr(inner, "_step_limit", None)  # dm_control's control.Environment
    if limit is None:
        spec = getattr(inner, "spec", None)
        limit = getattr(spec, "max_episode_steps", None) or 1000
    return int(math.ceil(float(limit) / base.frame_skip))


def video_fps(env: Any) -> float:
    """Real-time frame rate of one frame per agent step, clamped to [5, 60] (for videos).

    Examples:
        >>> env = make_env("dmc:cartpole-balance", frame_skip=2, seed=0)
        >>> video_fps(env)  # control step 0.01 s, 2 per agent step
        50.0
        >>> env.close()
    """
    base = _base(env)
    inner = base._env
    dt = None
    with contextlib.suppress(Exception):
        dt = float(inner.control_timestep())  # dm_control
    if dt is None:
        dt = getattr(getattr(inner, "unwrapped", inner), "dt", None)
    if not dt:
        return 30.0
    return float(min(max(1.0 / (dt * base.frame_skip), 5.0), 60.0))


class EnvSpecs(NamedTuple):
    """What a model needs to know of a task (see [`env_specs`][mspp_torchrl.envs.env_specs])."""

    obs_key: str
    obs_shape: tuple[int, ...]
    action_dim: int
    episode_limit: int


def env_specs(name: str, *, from_pixels: bool = False, frame_skip: int = 2,
              image_size: int = 64) -> EnvSpecs:
    """The observation key and shape, action size and episode length of a task.

    Reads them from a temporary *state* env (nothing is rendered, also for
    ``from_pixels=True``, whose observation is ``pixels`` uint8 ``[3, image_size,
    image_size]``).

    Args:
        name: as for [`make_env`][mspp_torchrl.envs.make_env].
        from_pixels: the observation the run uses.
        frame_skip: simulator steps per agent step.
        image_size: frame size of pixel observations.

    Examples:
        >>> env_specs("dmc:cartpole-balance")
        EnvSpecs(obs_key='observation', obs_shape=(5,), action_dim=1, episode_limit=500)
        >>> env_specs("dmc:cartpole-balance", from_pixels=True, frame_skip=8).obs_shape
        (3, 64, 64)
    """
    env = make_env(name, from_pixels=False, frame_skip=frame_skip, seed=0,
                   image_size=image_size)
    try:
        obs_shape = tuple(int(s) for s in env.observation_spec["observation"].shape)
        action_dim = int(env.action_spec.shape[-1])
        limit = episode_limit(env)
    finally:
        env.close()
    if from_pixels:
        return EnvSpecs("pixels", (3, image_size, image_size), action_dim, limit)
    return EnvSpecs("observation", obs_shape, action_dim, limit)
