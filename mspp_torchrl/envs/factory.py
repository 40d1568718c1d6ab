"""The backend registry (one table: name prefix -> backend class), ``make_env`` and the
functions that read an env's traits."""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torchrl.envs import Compose, InitTracker, RewardSum, StepCounter, TransformedEnv

from mspp_torchrl.envs.base import MIN_IMAGE_SIZE, FrameSkipEnv, _is_int, base_env
from mspp_torchrl.envs.dmc import DMCEnv
from mspp_torchrl.envs.gym import GymEnv

__all__ = [
    "BACKENDS",
    "EnvSpecs",
    "backend",
    "dm_control_env",
    "env_rng_state",
    "env_specs",
    "episode_limit",
    "episodes_end_early",
    "make_env",
    "set_env_rng_state",
    "video_fps",
]

BACKENDS: dict[str, type[FrameSkipEnv]] = {cls.kind: cls for cls in (DMCEnv, GymEnv)}
"""The env backends by the prefix of their names (``"dmc:cartpole-balance"``,
``"gym:HalfCheetah-v5"``); each class's ``kind`` is its prefix. A new backend is a
[`FrameSkipEnv`][mspp_torchrl.envs.FrameSkipEnv] subclass and one entry here."""


def backend(name: str) -> type[FrameSkipEnv]:
    """The backend class of an env name, from its prefix alone (nothing is built or imported).

    Args:
        name: ``"<prefix>:<rest>"`` with a prefix of
            [`BACKENDS`][mspp_torchrl.envs.BACKENDS] (the rest is checked by ``make_env``).

    Raises:
        ValueError: ``name`` is not a string or its prefix is unknown.

    Examples:
        >>> backend("dmc:cartpole-balance").kind, backend("gym:Hopper-v5").kind
        ('dmc', 'gym')
        >>> try:
        ...     backend("atari:Pong")
        ... except ValueError as err:
        ...     print(str(err).split(";")[0])
        name='atari:Pong': unknown suite prefix 'atari'
    """
    if not isinstance(name, str):
        raise ValueError(f"name must be a string like 'dmc:cartpole-balance', got {name!r}")
    prefix, sep, _ = name.partition(":")
    if sep and prefix in BACKENDS:
        return BACKENDS[prefix]
    raise ValueError(
        f"name={name!r}: unknown suite prefix {prefix if sep else None!r}; expected "
        "'dmc:<domain>-<task>' or 'gym:<EnvId>'"
    )


def episodes_end_early(name: str) -> bool:
    """Whether episodes of the task ``name`` may end before their time limit, without building
    the env: ``False`` for DMC (fixed-length episodes), ``True`` for Gymnasium MuJoCo (e.g.
    Hopper falling). The same as the built env's
    [`episodes_end_early`][mspp_torchrl.envs.FrameSkipEnv.episodes_end_early].

    Raises:
        ValueError: unknown prefix (see [`backend`][mspp_torchrl.envs.backend]).

    Examples:
        >>> episodes_end_early("dmc:cartpole-balance"), episodes_end_early("gym:Hopper-v5")
        (False, True)
    """
    return backend(name).episodes_end_early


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
    base = backend(name).from_name(
        name,
        name.partition(":")[2],
        from_pixels=from_pixels,
        frame_skip=frame_skip,
        seed=seed,
        image_size=image_size,
        device=device,
    )
    return TransformedEnv(base, Compose(InitTracker(), StepCounter(), RewardSum()))


# ---------------------------------------------------------------------------------------------
# The env's traits as functions of any make_env env (TransformedEnv or base)
def env_rng_state(env: Any) -> dict[str, Any]:
    """The env's own random state (its initial-state sampler) as plain python values: the
    base env's [`get_rng_state`][mspp_torchrl.envs.FrameSkipEnv.get_rng_state], the format
    checkpoints hold.

    Restore it with [`set_env_rng_state`][mspp_torchrl.envs.set_env_rng_state].

    Examples:
        >>> env = make_env("dmc:cartpole-balance", seed=0)
        >>> state = env_rng_state(env)
        >>> first = env.reset()["observation"]
        >>> set_env_rng_state(env, state)
        >>> bool((env.reset()["observation"] == first).all())
        True
        >>> env.close()
    """
    return base_env(env).get_rng_state()


def set_env_rng_state(env: Any, state: dict[str, Any]) -> None:
    """Restores [`env_rng_state`][mspp_torchrl.envs.env_rng_state] output (the next reset draws
    what it would have): the base env's
    [`set_rng_state`][mspp_torchrl.envs.FrameSkipEnv.set_rng_state].

    Args:
        env: an env of ``make_env`` of the same kind (DMC or Gymnasium) as the saved one.
        state: the saved state, as returned or as loaded from a checkpoint.

    Raises:
        ValueError: ``state`` is of an env of another kind.
    """
    base_env(env).set_rng_state(state)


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
    return base_env(env).dm_control_env()


def episode_limit(env: Any) -> int:
    """Agent steps of a full episode of a [`make_env`][mspp_torchrl.envs.make_env] env: the
    base env's [`episode_limit`][mspp_torchrl.envs.FrameSkipEnv.episode_limit].

    Examples:
        >>> env = make_env("dmc:cartpole-balance", frame_skip=2, seed=0)
        >>> episode_limit(env)
        500
        >>> env.close()
    """
    return base_env(env).episode_limit()


def video_fps(env: Any) -> float:
    """Real-time frame rate of one frame per agent step, clamped to [5, 60] (for videos): the
    base env's [`video_fps`][mspp_torchrl.envs.FrameSkipEnv.video_fps].

    Examples:
        >>> env = make_env("dmc:cartpole-balance", frame_skip=2, seed=0)
        >>> video_fps(env)  # control step 0.01 s, 2 per agent step
        50.0
        >>> env.close()
    """
    return base_env(env).video_fps()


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
        limit = base_env(env).episode_limit()
    finally:
        env.close()
    if from_pixels:
        return EnvSpecs("pixels", (3, image_size, image_size), action_dim, limit)
    return EnvSpecs("observation", obs_shape, action_dim, limit)
