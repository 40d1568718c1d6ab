"""The Gymnasium backend (``"gym:<EnvId>"``, continuous-control MuJoCo tasks)."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import torch

from mspp_torchrl.envs.base import FrameSkipEnv

__all__ = ["GymEnv"]

_logger = logging.getLogger("mspp_torchrl.envs")  # the name the package logs under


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


class GymEnv(FrameSkipEnv):
    """Gymnasium task with a continuous (Box) action space; the env's own TimeLimit applies.

    Names: ``"gym:<EnvId>"``. Episodes may terminate early (e.g. Hopper falling).
    """

    kind: ClassVar[str] = "gym"
    episodes_end_early: ClassVar[bool] = True

    @classmethod
    def from_name(cls, name: str, rest: str, **kwargs: Any) -> GymEnv:
        """Builds ``name`` (``rest``: the Gymnasium id after ``"gym:"``) or raises a
        ``ValueError`` naming it."""
        import gymnasium as gym

        if rest not in gym.registry:
            raise ValueError(
                f"name={name!r}: unknown Gymnasium id {rest!r} (e.g. 'gym:HalfCheetah-v5')"
            )
        return cls(rest, **kwargs)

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

    def _rng_state(self) -> dict[str, Any]:
        # The pending reset seed and the unwrapped env's generator state (or None).
        gen = getattr(self._env.unwrapped, "_np_random", None)
        return {"kind": "gym", "pending_seed": self._pending_seed,
                "state": None if gen is None else gen.bit_generator.state}

    def _set_rng_state(self, state: dict[str, Any]) -> None:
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
