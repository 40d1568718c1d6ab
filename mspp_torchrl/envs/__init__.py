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

What the rest of the package reads of an env (its backend ``kind``, whether its episodes end
early, its episode limit, video frame rate, RNG state, dm_control ``Environment``) are methods
of the base class [`FrameSkipEnv`][mspp_torchrl.envs.FrameSkipEnv], found through the wrappers
by [`base_env`][mspp_torchrl.envs.base_env].
[`episodes_end_early`][mspp_torchrl.envs.episodes_end_early] answers from a task name alone,
through the one table of backends, [`BACKENDS`][mspp_torchrl.envs.BACKENDS].

The modules: ``envs.base`` (the base class), ``envs.dmc`` and ``envs.gym`` (the backends),
``envs.factory`` (the table, ``make_env``, ``env_specs`` and the functions of an env's
traits); every name is importable from ``mspp_torchrl.envs``.

``MUJOCO_GL`` defaults to ``egl`` (set when this module is imported, before MuJoCo or
dm_control are loaded): on headless machines without a display ``glfw`` fails, and ``osmesa``
may not be installed.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from mspp_torchrl.envs.base import MIN_IMAGE_SIZE, FrameSkipEnv, base_env  # noqa: E402
from mspp_torchrl.envs.dmc import DMCEnv  # noqa: E402
from mspp_torchrl.envs.factory import (  # noqa: E402
    BACKENDS,
    EnvSpecs,
    backend,
    dm_control_env,
    env_rng_state,
    env_specs,
    episode_limit,
    episodes_end_early,
    make_env,
    set_env_rng_state,
    video_fps,
)
from mspp_torchrl.envs.gym import GymEnv  # noqa: E402

# Older private names, kept for code that reached into the module.
_FrameSkipEnv = FrameSkipEnv
_DMCEnv = DMCEnv
_GymEnv = GymEnv
_base = base_env

__all__ = [
    "BACKENDS",
    "MIN_IMAGE_SIZE",
    "DMCEnv",
    "EnvSpecs",
    "FrameSkipEnv",
    "GymEnv",
    "backend",
    "base_env",
    "dm_control_env",
    "env_rng_state",
    "env_specs",
    "episode_limit",
    "episodes_end_early",
    "make_env",
    "set_env_rng_state",
    "video_fps",
]
