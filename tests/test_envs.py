"""Tests for mspp_torchrl.envs.make_env (DMC and Gymnasium, states and pixels)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mspp_torchrl.envs import MIN_IMAGE_SIZE, make_env


@pytest.fixture
def envs():
    """Collects envs built by a test and closes them afterwards."""
    made = []

    def _make(*args, **kwargs):
        env = make_env(*args, **kwargs)
        made.append(env)
        return env

    yield _make
    for env in made:
        env.close()


def _fixed_actions(n: int, dim: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, dim, generator=gen) * 2 - 1


def _run(env, actions: torch.Tensor):
    """Resets, then steps with the given actions; returns (first obs, [obs], [reward], [td])."""
    td = env.reset()
    key = env.base_env.obs_key
    first = td[key].clone()
    obs, rewards, steps = [], [], []
    for a in actions:
        td["action"] = a
        td = env.step(td)
        steps.append(td["next"].clone())
        obs.append(td["next", key].clone())
        rewards.append(td["next", "reward"].clone())
        done = bool(td["next", "done"])
        td = td["next"]
        if done:
            break
    return first, torch.stack(obs), torch.stack(rewards), steps


# --- specs, shapes, dtypes ------------------------------------------------------------------


def test_dmc_pixels_specs_and_frames(envs):
    env = envs("dmc:cartpole-balance", from_pixels=True, image_size=64, seed=0)
    check_env_specs(env)
    spec = env.observation_spec["pixels"]
    assert spec.shape == (3, 64, 64) and spec.dtype == torch.uint8
    assert "observation" not in env.observation_spec.keys()
    td = env.rollout(3)
    pix = td["next", "pixels"]
    assert pix.shape == (3, 3, 64, 64) and pix.dtype == torch.uint8
    # A real image, rendered at 64x64 by camera 0 (not blank, not a constant fill).
    assert pix.float().std() > 10
    ref = env.base_env._env.physics.render(height=64, width=64, camera_id=0)
    assert torch.equal(pix[-1], torch.from_numpy(ref.copy()).permute(2, 0, 1))


def test_dmc_states_specs_and_layout(envs):
    from dm_control import suite

    env = envs("dmc:cartpole-balance", seed=3)
    check_env_specs(env)
    spec = env.observation_spec["observation"]
    assert spec.shape == (5,) and spec.dtype == torch.float32
    layout = env.base_env.observation_layout
    assert list(layout) == ["position", "velocity"]
    assert layout["position"] == slice(0, 3) and layout["velocity"] == slice(3, 5)
    # Same seed -> same initial state as dm_control itself; entries concatenated in order.
    raw = suite.load("cartpole", "balance", task_kwargs={"random": 3}).reset().observation
    expected = np.concatenate([raw["position"], raw["velocity"]]).astype(np.float32)
    env.set_seed(3)
    obs = env.reset()["observation"]
    assert obs.dtype == torch.float32
    np.testing.assert_array_equal(obs.numpy(), expected)


def test_dmc_scalar_observation_entries_are_flattened(envs):
    env = envs("dmc:walker-walk", seed=0)
    layout = env.base_env.observation_layout
    assert layout["height"] == slice(14, 15)  # a 0-d entry takes one slot
    assert env.reset()["observation"].shape == (24,)


def test_gym_halfcheetah_states(envs):
    import gymnasium as gym

    env = envs("gym:HalfCheetah-v5", seed=5)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (17,)
    assert env.action_spec.shape == (6,)
    raw = gym.make("HalfCheetah-v5")
    expected, _ = raw.reset(seed=5)
    raw.close()
    env.set_seed(5)
    obs = env.reset()["observation"]
    assert obs.dtype == torch.float32
    np.testing.assert_allclose(obs.numpy(), expected.astype(np.float32))


def test_gym_halfcheetah_pixels(envs):
    env = envs("gym:HalfCheetah-v5", from_pixels=True, image_size=64, seed=0)
    check_env_specs(env)
    pix = env.rollout(2)["next", "pixels"]
    assert pix.shape == (2, 3, 64, 64) and pix.dtype == torch.uint8
    assert pix.float().std() > 10


def test_transforms_keys(envs):
    env = envs("dmc:cartpole-balance", seed=0)
    td = env.rollout(4)
    assert td["is_init"].squeeze(-1).tolist() == [True, False, False, False]
    assert td["step_count"].squeeze(-1).tolist() == [0, 1, 2, 3]
    assert td["next", "step_count"].squeeze(-1).tolist() == [1, 2, 3, 4]
    torch.testing.assert_close(
        td["next", "episode_reward"].squeeze(-1), td["next", "reward"].squeeze(-1).cumsum(0)
    )
    for key in ("done", "terminated", "truncated"):
        assert td["next", key].dtype == torch.bool and td["next", key].shape == (4, 1)
    assert td["next", "reward"].dtype == torch.float32


# --- frame skip -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["dmc:cartpole-swingup", "gym:HalfCheetah-v5"])
def test_frame_skip_sums_rewards(envs, name):
    n = 25
    env2 = envs(name, frame_skip=2, seed=11)
    env1 = envs(name, frame_skip=1, seed=11)
    actions = _fixed_actions(n, env2.action_spec.shape[-1])
    first2, obs2, rew2, _ = _run(env2, actions)
    first1, obs1, rew1, _ = _run(env1, actions.repeat_interleave(2, dim=0))
    torch.testing.assert_close(first2, first1, rtol=0, atol=0)
    assert rew1.abs().sum() > 0
    torch.testing.assert_close(rew2, rew1[0::2] + rew1[1::2], rtol=1e-6, atol=1e-6)
    # The observation after agent step k is the one after sub-step 2k+1.
    torch.testing.assert_close(obs2, obs1[1::2], rtol=0, atol=0)


def test_one_render_per_agent_step(envs, monkeypatch):
    from dm_control.mujoco import engine

    env = envs("dmc:cartpole-balance", from_pixels=True, frame_skip=4, seed=0)
    calls = []
    original = engine.Camera.render

    def spy(self, *args, **kwargs):
        calls.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(engine.Camera, "render", spy)
    monkeypatch.setattr(
        engine.Physics, "render", lambda *a, **k: pytest.fail("physics.render called")
    )
    steps = []
    original_step = env.base_env._env.step
    monkeypatch.setattr(env.base_env._env, "step", lambda a: steps.append(1) or original_step(a))
    td = env.reset()
    assert len(calls) == 1
    for _ in range(3):
        td = env.rand_step(td)["next"]
    assert len(steps) == 12  # 3 agent steps x 4 sub-steps
    assert len(calls) == 4  # one frame at reset + one per agent step


def test_one_render_per_agent_step_gym(envs, monkeypatch):
    env = envs("gym:HalfCheetah-v5", from_pixels=True, frame_skip=3, seed=0)
    renderer = env.base_env._env.unwrapped.mujoco_renderer
    calls = []
    original = renderer.render
    monkeypatch.setattr(renderer, "render", lambda *a, **k: calls.append(1) or original(*a, **k))
    td = env.reset()
    for _ in range(2):
        td = env.rand_step(td)["next"]
    assert len(calls) == 3


# --- episode ends ---------------------------------------------------------------------------


@pytest.mark.parametrize(("frame_skip", "length"), [(2, 500), (3, 334), (1000, 1), (600, 2)])
def test_dmc_episode_length(envs, frame_skip, length):
    env = envs("dmc:cartpole-balance", frame_skip=frame_skip, seed=0)
    td = env.rollout(2000, break_when_any_done=True)
    assert td.shape == (length,)
    assert td["next", "step_count"][-1].item() == length
    assert td["next", "truncated"].squeeze(-1).tolist() == [False] * (length - 1) + [True]
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    assert not td["next", "terminated"].any()
    torch.testing.assert_close(td["next", "episode_reward"][-1], td["next", "reward"].sum(0))


def test_step_after_episode_end_requires_reset(envs):
    env = envs("dmc:cartpole-balance", frame_skip=1000, seed=0)
    td = env.rand_step(env.reset())
    assert td["next", "truncated"].item()
    with pytest.raises(RuntimeError, match="reset"):
        env.rand_step(td["next"])
    # The rollout machinery resets automatically.
    out = env.rollout(3, break_when_any_done=False)
    assert out["is_init"].squeeze(-1).tolist() == [True, True, True]


def test_gym_truncation_at_time_limit(envs):
    env = envs("gym:HalfCheetah-v5", frame_skip=2, seed=0)
    td = env.rollout(2000, break_when_any_done=True)
    assert td.shape == (500,)
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"].any()
    assert td["next", "done"].sum() == 1


def test_gym_termination(envs):
    env = envs("gym:Hopper-v5", frame_skip=2, seed=0)
    actions = torch.ones(500, 3)  # full torque on every joint: Hopper falls quickly
    _, _, _, steps = _run(env, actions)
    assert len(steps) < 100
    last = steps[-1]
    assert last["terminated"].item() and last["done"].item() and not last["truncated"].item()
    assert not any(s["done"].item() for s in steps[:-1])


# --- seeding --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["dmc:cartpole-swingup", "gym:Hopper-v5"])
def test_seed_reproducible(envs, name):
    a, b, c = envs(name, seed=7), envs(name, seed=7), envs(name, seed=8)
    actions = _fixed_actions(20, a.action_spec.shape[-1], seed=1)
    first_a, obs_a, rew_a, _ = _run(a, actions)
    first_b, obs_b, rew_b, _ = _run(b, actions)
    first_c, _, _, _ = _run(c, actions)
    assert torch.equal(first_a, first_b) and torch.equal(obs_a, obs_b)
    assert torch.equal(rew_a, rew_b)
    assert not torch.equal(first_a, first_c)
    # set_seed re-seeds the next reset.
    a.set_seed(7)
    assert torch.equal(a.reset()[a.base_env.obs_key], first_a)


# --- actions --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name", ["dmc:cartpole-balance", "dmc:walker-walk", "gym:HalfCheetah-v5", "gym:Ant-v5"]
)
def test_action_spec_is_unit_box(envs, name):
    spec = envs(name, seed=0).action_spec
    assert spec.dtype == torch.float32
    assert torch.equal(spec.space.low, -torch.ones(spec.shape))
    assert torch.equal(spec.space.high, torch.ones(spec.shape))


def test_actions_rescaled_linearly_and_clipped(envs, monkeypatch):
    env = envs("gym:Pendulum-v1", frame_skip=1, seed=0)  # native bounds [-2, 2]
    sent = []
    original = env.base_env._env.step
    monkeypatch.setattr(env.base_env._env, "step", lambda a: sent.append(a.copy()) or original(a))
    td = env.reset()
    for value in (-1.0, -0.5, 0.0, 0.25, 1.0, 1.5, -3.0):
        td["action"] = torch.tensor([value])
        td = env.step(td)["next"]
    np.testing.assert_allclose(np.concatenate(sent), [-2.0, -1.0, 0.0, 0.5, 2.0, 2.0, -2.0])


# --- argument errors ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    [
        "cartpole-balance",
        "foo:bar",
        "dmc:cartpole",
        "dmc:cartpole-",
        "dmc:nodomain-balance",
        "dmc:cartpole-notask",
        "gym:NoSuchEnv-v0",
        "gym:",
    ],
)
def test_bad_names_rejected(name):
    with pytest.raises(ValueError, match=r"name=") as info:
        make_env(name)
    assert repr(name) in str(info.value)


def test_discrete_action_space_rejected():
    with pytest.raises(ValueError, match=r"name='gym:CartPole-v1'.*continuous"):
        make_env("gym:CartPole-v1")


@pytest.mark.parametrize("image_size", [0, -64, 8, MIN_IMAGE_SIZE - 1, 64.0, True, "64", None])
def test_bad_image_size_rejected(image_size):
    with pytest.raises(ValueError, match="image_size"):
        make_env("dmc:cartpole-balance", from_pixels=True, image_size=image_size)


def test_image_larger_than_framebuffer_rejected():
    with pytest.raises(ValueError, match="image_size=2048"):
        make_env("dmc:cartpole-balance", from_pixels=True, image_size=2048)


@pytest.mark.parametrize("frame_skip", [0, -1, 1.5, True])
def test_bad_frame_skip_rejected(frame_skip):
    with pytest.raises(ValueError, match="frame_skip"):
        make_env("dmc:cartpole-balance", frame_skip=frame_skip)


@pytest.mark.parametrize("seed", [-1, 2**32, 1.0, "0"])
def test_bad_seed_rejected(seed):
    with pytest.raises(ValueError, match="seed"):
        make_env("dmc:cartpole-balance", seed=seed)


def test_pixels_for_env_that_cannot_render_rejected():
    # Pendulum renders with pygame at a fixed size: no width/height arguments.
    with pytest.raises(ValueError, match=r"from_pixels=True: 'gym:Pendulum-v1'"):
        make_env("gym:Pendulum-v1", from_pixels=True)


# --- long runs ------------------------------------------------------------------------------


@pytest.mark.slow
def test_dmc_pixel_episode_length(envs):
    env = envs("dmc:cartpole-balance", from_pixels=True, frame_skip=2, seed=0)
    td = env.rollout(1000, break_when_any_done=True)
    assert td.shape == (500,) and td["next", "truncated"][-1].item()
    assert td["next", "pixels"].shape == (500, 3, 64, 64)


# -- the env's traits ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "kind", "ends_early", "limit", "fps"),
    [("dmc:cartpole-balance", "dmc", False, 500, 50.0),
     ("gym:HalfCheetah-v5", "gym", True, 500, 10.0)],
)
def test_traits_are_methods_of_the_base_env(envs, name, kind, ends_early, limit, fps):
    from mspp_torchrl.envs import (
        BACKENDS,
        FrameSkipEnv,
        base_env,
        episode_limit,
        episodes_end_early,
        video_fps,
    )

    if kind == "gym":
        pytest.importorskip("gymnasium")
    env = envs(name, frame_skip=2, seed=0)
    base = base_env(env)
    assert isinstance(base, FrameSkipEnv) and type(base) is BACKENDS[kind]
    assert base.kind == kind and base.episodes_end_early is ends_early
    # The name alone answers as the built env does (the loop asks before building one).
    assert episodes_end_early(name) is ends_early
    # HalfCheetah-v5: TimeLimit 1000, dt = 5 * 0.01 s, so 1 / (0.05 * 2) = 10 frames per second.
    assert base.episode_limit() == episode_limit(env) == limit
    assert base.video_fps() == video_fps(env) == fps


def test_the_backend_table_names_the_prefixes():
    from mspp_torchrl.envs import BACKENDS, backend, episodes_end_early

    assert sorted(BACKENDS) == ["dmc", "gym"]
    assert all(cls.kind == prefix for prefix, cls in BACKENDS.items())
    for bad in ("atari:Pong", "cartpole-balance", 3):
        with pytest.raises(ValueError, match="name"):
            episodes_end_early(bad)
    with pytest.raises(ValueError, match=r"name='atari:Pong': unknown suite prefix 'atari'"):
        backend("atari:Pong")


def test_base_env_and_dm_control_env_name_what_they_got(envs):
    from mspp_torchrl.envs import base_env, dm_control_env

    with pytest.raises(TypeError, match="made by mspp_torchrl.envs.make_env, got int"):
        base_env(3)
    env = envs("dmc:cartpole-balance", seed=0)
    assert dm_control_env(env) is base_env(env).dm_control_env()
    assert type(dm_control_env(env).task).__name__ == "Balance"
    pytest.importorskip("gymnasium")
    gym_env = envs("gym:HalfCheetah-v5", seed=0)
    with pytest.raises(ValueError, match="must be a DMC env .* got a 'gym' env"):
        dm_control_env(gym_env)


def test_the_action_box_is_public(envs):
    from mspp_torchrl.envs import base_env

    base = base_env(envs("dmc:cartpole-balance", seed=0))
    assert base.rescales_actions is False
    np.testing.assert_array_equal(base.action_scale, [1.0])
    np.testing.assert_array_equal(base.action_offset, [0.0])


def test_old_private_names_still_resolve():
    from mspp_torchrl import envs as envs_module

    assert envs_module._FrameSkipEnv is envs_module.FrameSkipEnv
    assert envs_module._DMCEnv is envs_module.DMCEnv
    assert envs_module._GymEnv is envs_module.GymEnv
    assert envs_module._base is envs_module.base_env
