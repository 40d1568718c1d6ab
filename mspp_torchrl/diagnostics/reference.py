"""Reference policies: what a learned agent must beat on the same evaluation episodes.

A learning result is judged against the best of these, not against random actions alone: on
``dmc:cartpole-balance`` the pole starts upright, so doing nothing scores about 750 while
uniform random actions score about 330 and a balancing controller about 1000.

* [`ZeroPolicy`][mspp_torchrl.diagnostics.ZeroPolicy]: the all-zero action;
* [`RandomPolicy`][mspp_torchrl.diagnostics.RandomPolicy]: uniform random actions in the
  action bounds (torch's RNG, seeded by
  [`evaluate_policy`][mspp_torchrl.episodes.evaluate_policy]);
* [`CartpoleController`][mspp_torchrl.diagnostics.CartpoleController]: a scripted controller
  for the DMC cartpole tasks, from the state observation (a PD law on the pole angle and the
  cart near the top, an energy-pumping swing-up below).

[`reference_policies`][mspp_torchrl.diagnostics.reference_policies] returns those that apply
to an env. All three read only the observation and write ``"action"``, so they run in
``env.rollout`` and TorchRL collectors like any policy.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["CartpoleController", "RandomPolicy", "ZeroPolicy", "reference_policies",
           "reference_returns"]


class _ActionPolicy(TensorDictModuleBase):
    def __init__(self, action_spec: Any, *, observation_key: str = "observation"):
        super().__init__()
        self.action_spec = action_spec
        self.in_keys = [observation_key]
        self.out_keys = ["action"]

    def _batch(self, tensordict: TensorDictBase) -> torch.Size:
        return tensordict.batch_size


class ZeroPolicy(_ActionPolicy):
    """Always the zero action (the "do nothing" reference).

    Args:
        action_spec: the env's action spec (gives the shape and device).
        observation_key: the observation entry (unused; declared as the input).

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
        >>> traj = env.rollout(3, ZeroPolicy(env.action_spec))
        >>> traj["action"].abs().sum().item()
        0.0
        >>> env.close()
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        spec = self.action_spec
        action = torch.zeros(*self._batch(tensordict), *spec.shape, dtype=spec.dtype,
                             device=spec.device)
        return tensordict.set("action", action)


class RandomPolicy(_ActionPolicy):
    """Uniform random actions in the action bounds (torch's global RNG).

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
        >>> traj = env.rollout(50, RandomPolicy(env.action_spec))
        >>> bool(traj["action"].abs().max() <= 1), bool(traj["action"].std() > 0.3)
        (True, True)
        >>> env.close()
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        spec = self.action_spec
        low, high = spec.space.low, spec.space.high
        u = torch.rand(*self._batch(tensordict), *spec.shape, device=spec.device)
        return tensordict.set("action", (low + (high - low) * u).to(spec.dtype))


class CartpoleController(_ActionPolicy):
    """A scripted controller for DMC cartpole (``balance``, ``swingup`` and their sparse twins).

    Reads the state observation ``[x, cos(theta), sin(theta), x_dot, theta_dot]`` (theta = 0
    upright). Near the top (``cos(theta) > switch``) a PD law
    ``u = 4 sin(theta) + theta_dot + 0.3 x + 0.6 x_dot`` balances the pole and centres the
    cart; below it an energy pump ``u = a E theta_dot cos(theta) - k (x + x_dot / 2)`` with
    ``E = j theta_dot^2 / 2 + cos(theta) - 1`` swings it up. The pump's constants depend on
    how often the controller acts: ``(a, j, k, switch) = (5, 0.1, 0.1, 0.8)`` below frame skip
    8, ``(2, 0.05, 0.1, 0.9)`` from 8 on (hand-tuned; the measured returns are in
    ``docs/guides/diagnostics.md``).

    Args:
        action_spec: the env's action spec.
        observation_key: the state observation entry.
        frame_skip: simulator steps per agent step of the env it acts in.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> from mspp_torchrl.episodes import evaluate_policy
        >>> env = make_env("dmc:cartpole-balance", frame_skip=2, seed=0)
        >>> evaluate_policy(env, CartpoleController(env.action_spec), 1, seed=0)["mean"] > 990
        True
        >>> env.close()
    """

    def __init__(self, action_spec: Any, *, observation_key: str = "observation",
                 frame_skip: int = 2):
        super().__init__(action_spec, observation_key=observation_key)
        self.frame_skip = int(frame_skip)
        self.pump, self.inertia, self.centre, self.switch = (
            (5.0, 0.1, 0.1, 0.8) if frame_skip < 8 else (2.0, 0.05, 0.1, 0.9))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0])
        x, c, s, xd, w = obs.unbind(-1)
        pd = 4.0 * s + w + 0.3 * x + 0.6 * xd
        energy = 0.5 * self.inertia * w * w + c - 1.0
        pump = self.pump * energy * w * c - self.centre * (x + 0.5 * xd)
        u = torch.where(c > self.switch, pd, pump).clamp(-1.0, 1.0)
        return tensordict.set("action", u.unsqueeze(-1).to(self.action_spec.dtype))


def _is_dmc_cartpole(env: Any) -> bool:
    from mspp_torchrl.envs import dm_control_env

    try:
        inner = dm_control_env(env)
    except ValueError:
        return False
    task = type(inner.task).__module__
    return task.endswith("suite.cartpole") and env.base_env.obs_key == "observation" and (
        inner.physics.model.nq == 2  # one pole
    )


def reference_policies(env: Any) -> dict[str, TensorDictModuleBase]:
    """The reference policies that apply to an env of [`make_env`][mspp_torchrl.envs.make_env].

    ``"zero"`` and ``"random"`` always; ``"scripted"`` (a
    [`CartpoleController`][mspp_torchrl.diagnostics.CartpoleController]) for the single-pole
    DMC cartpole tasks from states.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
        >>> sorted(reference_policies(env))
        ['random', 'scripted', 'zero']
        >>> env.close()
    """
    spec = env.action_spec
    key = getattr(env.base_env, "obs_key", "observation")
    policies: dict[str, TensorDictModuleBase] = {
        "zero": ZeroPolicy(spec, observation_key=key),
        "random": RandomPolicy(spec, observation_key=key),
    }
    if _is_dmc_cartpole(env):
        policies["scripted"] = CartpoleController(spec, observation_key=key,
                                                  frame_skip=env.base_env.frame_skip)
    return policies


def reference_returns(env_name: str, *, frame_skip: int, episodes: int, seed: int,
                      from_pixels: bool = False) -> dict[str, dict[str, Any]]:
    """Every reference policy's returns on the evaluation episodes of ``seed``.

    The episodes are those [`evaluate_policy`][mspp_torchrl.episodes.evaluate_policy] plays
    with the same ``seed`` (a run's evaluation seed is
    [`eval_seed`][mspp_torchrl.runs.eval_seed] of its seed), so a learned policy and its
    references are compared on the same initial states.

    Args:
        env_name: a task of [`make_env`][mspp_torchrl.envs.make_env].
        frame_skip: the run's frame skip.
        episodes: number of evaluation episodes (>= 1).
        seed: the evaluation seed.
        from_pixels: pixel observations (the scripted controller needs states and is left out).

    Returns:
        ``{policy: {"mean", "std", "returns"}}`` for the policies of
        [`reference_policies`][mspp_torchrl.diagnostics.reference_policies].

    Examples:
        >>> refs = reference_returns("dmc:cartpole-balance", frame_skip=8, episodes=1, seed=3)
        >>> sorted(refs), refs["zero"]["mean"] > refs["random"]["mean"]
        (['random', 'scripted', 'zero'], True)
    """
    from mspp_torchrl.envs import make_env
    from mspp_torchrl.episodes import evaluate_policy

    env = make_env(env_name, frame_skip=frame_skip, from_pixels=from_pixels, seed=0)
    try:
        out = {}
        for name, policy in reference_policies(env).items():
            result = evaluate_policy(env, policy, episodes, seed=seed)
            out[name] = {k: result[k] for k in ("mean", "std", "returns")}
        return out
    finally:
        env.close()
