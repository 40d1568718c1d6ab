"""``ResizePixels``: a torchvision-free TorchRL pixel pipeline into the pixel world model.

Values (hand-computed area means and antialiased bilinear weights), dtype, layouts and specs;
``check_env_specs`` on TorchRL's own dm_control wrappers (single and batched); reset and step
frames; the same picture as ``make_env``'s direct 64 x 64 render; and the end-to-end path
``DMControlEnv(from_pixels=True)`` + ``ResizePixels(64)`` -> ``RealWorldPolicy`` ->
``WorldModelLoss``.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from dm_control import suite
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import (
    Compose,
    DMControlEnv,
    DMControlWrapper,
    InitTracker,
    SerialEnv,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from mspp_torchrl.envs import make_env
from mspp_torchrl.objectives.networks import PruningActors
from mspp_torchrl.planners import MSPPPlanner
from mspp_torchrl.policy import make_real_world_policy
from mspp_torchrl.transforms import ResizePixels
from mspp_torchrl.world_model import RSSMWorldModel, WorldModelLoss

# A 4 x 4 image and its 2 x 2 block means, by hand: (0+2+4+6)/4 = 3, (10+20+30+40)/4 = 25,
# (100*4)/4 = 100, (255+255+255+251)/4 = 254.
IMAGE = torch.tensor([[0, 2, 10, 20],
                      [4, 6, 30, 40],
                      [100, 100, 255, 255],
                      [100, 100, 255, 251]], dtype=torch.uint8)
MEANS = [[3, 25], [100, 254]]


def _dmc_pixels(height: int, width: int, *, seed: int = 0, frame_skip: int = 1):
    """TorchRL's dm_control wrapper rendering ``height x width`` frames (channels last).

    ``DMControlEnv(...)`` renders at dm_control's default 240 x 320: in TorchRL 0.14 its
    ``render_kwargs`` reach the task constructor, so small frames go through the wrapper.
    """
    return DMControlWrapper(
        suite.load("cartpole", "balance", task_kwargs={"random": seed}),
        from_pixels=True, pixels_only=True, frame_skip=frame_skip,
        render_kwargs={"height": height, "width": width},
    )


# -- values ---------------------------------------------------------------------------------
def test_area_means_hand_computed_channels_last_and_first():
    rgb = torch.stack([IMAGE, IMAGE // 2, 255 - IMAGE], dim=-1)  # [4, 4, 3]
    # IMAGE // 2 blocks: (0+1+2+3)/4 = 1.5 -> 2 and (5+10+15+20)/4 = 12.5 -> 12 (rounded to
    # the nearest, ties to even), 50, (127+127+127+125)/4 = 126.5 -> 126.
    # 255 - IMAGE blocks: (255+253+251+249)/4 = 252, (245+235+225+215)/4 = 230, 155, 4/4 = 1.
    expected = torch.tensor([MEANS, [[2, 12], [50, 126]], [[252, 230], [155, 1]]],
                            dtype=torch.uint8)
    t = ResizePixels(size=2, in_keys=["pixels"])
    for image in (rgb, rgb.permute(2, 0, 1)):  # [H, W, 3] and [3, H, W]
        out = t(TensorDict({"pixels": image}, []))["pixels"]
        assert out.dtype == torch.uint8 and out.shape == (3, 2, 2)
        assert torch.equal(out, expected)


def test_leading_dims_and_floats_kept():
    rgb = IMAGE[..., None].expand(4, 4, 3)
    batch = rgb.expand(2, 5, 4, 4, 3)  # [env, time, H, W, C]
    out = ResizePixels(2)(TensorDict({"pixels": batch}, [2, 5]))["pixels"]
    assert out.shape == (2, 5, 3, 2, 2) and out.dtype == torch.uint8
    assert (out == torch.tensor(MEANS, dtype=torch.uint8)).all()
    # One key as a string, and a nested out_key.
    t = ResizePixels(2, in_keys="pixels", out_keys=[("small", "pixels")])
    assert t.in_keys == ["pixels"] and t.out_keys == [("small", "pixels")]
    out = t(TensorDict({"pixels": rgb}, []))
    assert torch.equal(out["small", "pixels"][0], torch.tensor(MEANS, dtype=torch.uint8))
    # Floating frames keep their dtype and are not rounded.
    x = torch.tensor([[0.0, 1.0], [2.0, 3.0]])[None].expand(3, 2, 2)
    f = ResizePixels(1)._resize(x)
    assert f.dtype == torch.float32 and torch.allclose(f, torch.full((3, 1, 1), 1.5))


def test_non_integer_area_windows_and_identity():
    # 3 -> 2: adaptive average windows [0, 2) and [1, 3) (they overlap by one pixel).
    row = torch.tensor([0.0, 3.0, 9.0])
    x = row.expand(3, 3)[None].expand(3, 3, 3)  # [3, H=3, W=3]: the layout must be given
    out = ResizePixels((3, 2), channels_last=False)._resize(x)
    assert torch.allclose(out[0, 0], torch.tensor([1.5, 6.0]))
    # The target size already: returned unchanged (channels first).
    rgb = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)
    assert torch.equal(ResizePixels(64)._resize(rgb), rgb.permute(2, 0, 1))


def test_bilinear_antialias_weights_hand_computed():
    # 4 -> 2 with antialias: output pixel 0 is centred on input 0.5 with a triangle of
    # half-width 2, weights 0.75, 0.75, 0.25 on inputs 0, 1, 2 (normalised by 1.75).
    row = torch.tensor([0.0, 10.0, 20.0, 30.0])
    x = row.expand(4, 4)[None].expand(3, 4, 4)
    out = ResizePixels(2, mode="bilinear")._resize(x)
    expected = torch.tensor([(0.75 * 0 + 0.75 * 10 + 0.25 * 20) / 1.75,
                             (0.25 * 10 + 0.75 * 20 + 0.75 * 30) / 1.75])
    assert torch.allclose(out[0, 0], expected, atol=1e-5)
    # uint8: a constant frame stays exactly constant in both modes.
    flat = torch.full((96, 80, 3), 77, dtype=torch.uint8)
    for mode in ("area", "bilinear"):
        assert (ResizePixels(64, mode=mode)._resize(flat) == 77).all()


def test_replay_buffer_transform_resizes_stored_frames():
    rgb = IMAGE[..., None].expand(4, 4, 3)
    buffer = ReplayBuffer(storage=LazyTensorStorage(8), transform=ResizePixels(2), batch_size=3)
    buffer.extend(TensorDict({"pixels": rgb.expand(5, 4, 4, 3)}, [5]))
    sample = buffer.sample()
    assert sample["pixels"].shape == (3, 3, 2, 2) and sample["pixels"].dtype == torch.uint8
    assert (sample["pixels"] == torch.tensor(MEANS, dtype=torch.uint8)).all()
    assert buffer.storage[0]["pixels"].shape == (4, 4, 3)  # stored at full size


# -- specs and errors -------------------------------------------------------------------------
def test_observation_spec_shape_dtype_and_class():
    t = ResizePixels(64)
    bounded = Bounded(low=0, high=255, shape=(2, 240, 320, 3), dtype=torch.uint8)
    spec = t.transform_observation_spec(bounded)
    assert isinstance(spec, Bounded) and spec.dtype == torch.uint8
    assert spec.shape == (2, 3, 64, 64)
    assert (spec.space.low == 0).all() and (spec.space.high == 255).all()
    free = t.transform_observation_spec(Unbounded(shape=(3, 96, 96), dtype=torch.uint8))
    assert isinstance(free, Unbounded) and free.shape == (3, 64, 64)
    assert free.dtype == torch.uint8
    assert spec.is_in(t._resize(bounded.rand()))


@pytest.mark.parametrize("kwargs, match", [
    (dict(size=0), "size must be an integer >= 1 .* got 0"),
    (dict(size=(64, 64, 3)), r"size must be .* got \(64, 64, 3\)"),
    (dict(size=64.0), "size must be .* got 64.0"),
    (dict(size=True), "size must be .* got True"),
    (dict(size=64, mode="bicubic"), "mode must be one of .* got 'bicubic'"),
    (dict(size=64, channels_last=1), "channels_last must be None, True or False, got 1"),
    (dict(size=64, in_keys=["a", "b"], out_keys=["c"]), "out_keys=.* one key per in_key"),
])
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ResizePixels(**kwargs)


@pytest.mark.parametrize("image, match", [
    (torch.zeros(3, 5, 3, dtype=torch.uint8), r"cannot tell the layout of 'pixels' .*\(3, 5, 3\)"),
    (torch.zeros(8, 8, 4, dtype=torch.uint8), r"cannot tell the layout .*\(8, 8, 4\)"),
    (torch.zeros(8, 8, dtype=torch.uint8), r"'pixels' must be an image .* shape \(8, 8\)"),
    (torch.zeros(8, 8, 3, dtype=torch.int64), "'pixels' must be uint8 or floating, got dtype "
                                              "torch.int64"),
])
def test_bad_images_are_named(image, match):
    with pytest.raises(ValueError, match=match):
        ResizePixels(4)(TensorDict({"pixels": image}, []))


# -- TorchRL envs -------------------------------------------------------------------------------
def test_check_env_specs_dmcontrol_env_default_frames():
    # The user's env as written: DMControlEnv renders 240 x 320 channels-last frames.
    env = TransformedEnv(
        DMControlEnv("cartpole", "balance", from_pixels=True, pixels_only=True),
        ResizePixels(64))
    assert env.base_env.observation_spec["pixels"].shape == (240, 320, 3)
    spec = env.observation_spec["pixels"]
    assert spec.shape == (3, 64, 64) and spec.dtype == torch.uint8
    check_env_specs(env, seed=0)
    env.close()


def test_reset_and_step_frames_are_the_resized_renders():
    # out_keys apart from in_keys: the raw render stays, so each output is checked against it.
    env = TransformedEnv(_dmc_pixels(32, 48), ResizePixels(16, out_keys=["small"]))
    assert env.observation_spec["small"].shape == (3, 16, 16)
    assert env.observation_spec["pixels"].shape == (32, 48, 3)
    check_env_specs(env, seed=0)
    td = env.reset()
    ref = ResizePixels(16)._resize(td["pixels"])
    assert td["small"].dtype == torch.uint8 and torch.equal(td["small"], ref)
    traj = env.rollout(3)
    for frames, small in ((traj["pixels"], traj["small"]),
                          (traj["next", "pixels"], traj["next", "small"])):
        assert small.shape == (3, 3, 16, 16)
        assert torch.equal(small, ResizePixels(16)._resize(frames))
    assert not torch.equal(traj["next", "small"][0], traj["next", "small"][-1])  # it moves
    env.close()


def test_batched_env_specs_and_rollout():
    env = TransformedEnv(
        SerialEnv(2, lambda: _dmc_pixels(24, 24)),
        Compose(ResizePixels(16), InitTracker()))
    assert env.observation_spec["pixels"].shape == (2, 3, 16, 16)
    check_env_specs(env, seed=0)
    traj = env.rollout(3)
    assert traj["next", "pixels"].shape == (2, 3, 3, 16, 16)
    assert traj["pixels"].dtype == torch.uint8
    env.close()


def test_same_picture_as_make_env_direct_render():
    """A 128 x 128 render area-resized to 64 x 64 is, up to object edges, make_env's frame.

    On cartpole, cheetah and walker the mean absolute difference was 1.5-2.3 of 255 (below
    the 8-level step of the model's 5-bit pixels); the direct render is MuJoCo's own.
    """
    env = make_env("dmc:cartpole-balance", from_pixels=True, seed=0)
    td = env.reset()
    for _ in range(3):
        td = env.rand_step(td)["next"]
    big = torch.from_numpy(env.render_rgb(128).copy())  # [128, 128, 3]
    resized = ResizePixels(64)._resize(big)
    assert resized.shape == td["pixels"].shape == (3, 64, 64)
    diff = (resized.int() - td["pixels"].int()).abs().float()
    assert diff.mean() < 4.0, float(diff.mean())
    env.close()


def test_end_to_end_policy_and_world_model_loss():
    wm = RSSMWorldModel(obs_shape=(3, 64, 64), action_dim=1, state_dim=4, belief_dim=8,
                        hidden_dim=16, embedding_dim=32)
    agents = PruningActors((1, 2), state_dim=4, belief_dim=8, action_dim=1, hidden=16)
    planner = MSPPPlanner(world_model=wm, agents=agents, proposal="broadcast",
                          planning_horizon=2, optim_steps=1, num_candidates=8, top_k=2)
    policy = make_real_world_policy(wm, planner, observation_key="pixels")
    env = TransformedEnv(
        DMControlEnv("cartpole", "balance", from_pixels=True, pixels_only=True, frame_skip=2),
        Compose(ResizePixels(64), InitTracker()))
    env.append_transform(policy.make_tensordict_primer())
    env.set_seed(0)
    with torch.no_grad():
        traj = env.rollout(4, policy)
    assert traj["pixels"].shape == traj["next", "pixels"].shape == (4, 3, 64, 64)
    assert traj["pixels"].dtype == torch.uint8
    assert traj["belief"].shape == (4, 8)
    assert torch.equal(traj["belief"][1:], traj["next", "belief"][:-1])  # the belief is carried
    assert not torch.equal(traj["next", "belief"][0], traj["next", "belief"][-1])

    loss = WorldModelLoss(wm)  # picks "pixels" from the model
    batch = traj.unsqueeze(0)  # [B=1, L=4]
    out = loss(batch)
    total = out["loss_model_reco"] + out["loss_model_reward"] + out["loss_model_kl"]
    assert torch.isfinite(total)
    total.backward()
    grads = [p.grad for p in wm.encoder.parameters()]
    assert all(g is not None for g in grads) and any(bool(g.abs().sum() > 0) for g in grads)
    assert batch["next", "belief"].shape == (1, 4, 8)  # the posterior latents, for the agents
    env.close()


def test_compose_guide_pixels_block_runs():
    """The ```python block of docs/guides/compose.md's "Pixels" section, as written."""
    page = (Path(__file__).resolve().parents[1] / "docs" / "guides" / "compose.md").read_text()
    section = page.split("\n## Pixels\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1
    namespace: dict = {}
    exec(compile(blocks[0], "compose.md#pixels", "exec"), namespace)
    traj, losses = namespace["traj"], namespace["losses"]
    assert traj["pixels"].shape == (4, 3, 64, 64) and traj["pixels"].dtype == torch.uint8
    assert all(torch.isfinite(losses[k]) for k in
               ("loss_model_reco", "loss_model_reward", "loss_model_kl"))
    namespace["env"].close()
