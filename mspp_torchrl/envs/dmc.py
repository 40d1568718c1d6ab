"""The DeepMind Control Suite backend (``"dmc:<domain>-<task>"``)."""

from __future__ import annotations

import os
from typing import Any, ClassVar

import numpy as np
import torch

from mspp_torchrl.envs.base import FrameSkipEnv

__all__ = ["DMCEnv"]


class DMCEnv(FrameSkipEnv):
    """dm_control suite task; observation entries concatenated in the task's own order.

    Names: ``"dmc:<domain>-<task>"``. Episodes have a fixed length (the suite's time limit).
    """

    kind: ClassVar[str] = "dmc"
    episodes_end_early: ClassVar[bool] = False

    @classmethod
    def from_name(cls, name: str, rest: str, **kwargs: Any) -> DMCEnv:
        """Builds ``name`` (``rest``: the part after ``"dmc:"``) or raises a ``ValueError``
        naming it and the known domains or tasks."""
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
        return cls(domain, task, **kwargs)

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

    def _rng_state(self) -> dict[str, Any]:
        # The task's initial-state sampler state (numpy's ``RandomState.get_state()``).
        return {"kind": "dmc", "state": self._env.task._random.get_state()}

    def _set_rng_state(self, state: dict[str, Any]) -> None:
        self._env.task._random.set_state(state["state"])

    def dm_control_env(self) -> Any:
        """The dm_control ``Environment`` inside (its ``physics`` and ``task``)."""
        return self._env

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
