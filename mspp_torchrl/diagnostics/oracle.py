"""The true simulator as the planner's model: judge a planner setting with learning taken out.

[`OracleModel`][mspp_torchrl.diagnostics.OracleModel] gives a DMC task's MuJoCo physics the
interface [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner] rolls candidates through
(``prior_step(state, belief, action, noise)`` and ``reward(state, belief)``): the "state" is
MuJoCo's full physics state (``mjSTATE_FULLPHYSICS``: time, qpos, qvel, actuator state), every
candidate of a planning call is stepped in one ``mujoco.rollout`` call (in C), and the reward
is the task's own dense reward after every control step, summed over the frame skip exactly
as [`make_env`][mspp_torchrl.envs.make_env] sums it. The "belief" carries the last step's
reward (size 1), which ``reward`` returns. With it the planner plans with exact dynamics and
the exact reward, so what it scores is the planner setting alone (horizon, candidates, CEM
iterations, terminal value), not a learned model.

[`OraclePolicy`][mspp_torchrl.diagnostics.OraclePolicy] acts in the real env with such a
planner, reading the env's physics state at every step;
[`rollout_value_fn`][mspp_torchrl.diagnostics.rollout_value_fn] is a crude terminal value for
it (the discounted return of a fixed action held for a number of steps).

DMC tasks (whose reward is a function of the physics state and the control) use
``OracleModel``: the single-pole cartpole tasks a vectorised copy of the task's reward (checked
against the task's own ``get_reward`` in the tests); other DMC tasks fall back to setting the
physics state row by row and calling ``get_reward`` (exact, but slower). Gymnasium's MuJoCo
tasks (``gym:HalfCheetah-v5``, ``gym:Ant-v5``, ``gym:Hopper-v5``, ...), whose reward and
termination are computed inside ``step``, use
[`GymOracleModel`][mspp_torchrl.diagnostics.GymOracleModel]: every candidate is stepped by
the task's own ``step`` on a private copy of the env (the task's rewards and terminations,
one Python call per simulator step). [`oracle_model`][mspp_torchrl.diagnostics.oracle_model]
picks the one for an env.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["GymOracleModel", "NoSimulatorError", "OracleModel", "OraclePolicy", "oracle_model",
           "rollout_value_fn"]


def _dmc_parts(env: Any):
    from mspp_torchrl.envs import base_env

    base = base_env(env)
    return base, base.dm_control_env()


def _cartpole_reward(task: Any) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """Vectorised dense reward of dm_control's single-pole ``Balance`` task."""
    from dm_control.utils import rewards

    def reward(qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        upright = (np.cos(qpos[:, 1]) + 1.0) / 2.0
        centered = (1.0 + rewards.tolerance(qpos[:, 0], margin=2)) / 2.0
        small_control = (4.0 + rewards.tolerance(
            ctrl[:, 0], margin=1, value_at_margin=0, sigmoid="quadratic")) / 5.0
        small_velocity = (1.0 + rewards.tolerance(qvel[:, 1], margin=5)) / 2.0
        return upright * small_control * small_velocity * centered

    return reward


class NoSimulatorError(ValueError):
    """The env's task has no MuJoCo simulator to plan with (e.g. ``gym:Pendulum-v1``)."""


class _Oracle(nn.Module):
    """What the planner calls on an oracle: one agent step of every row and the carried
    reward. Subclasses set ``state_dim``, ``belief_dim``, ``action_dim``, ``frame_skip`` and
    define ``physics_state`` and ``rollout``."""

    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor,
                                                                         torch.Tensor]:
        raise NotImplementedError

    def prior_step(
        self, state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor,
        noise: torch.Tensor | None = None,
    ) -> tuple[None, None, torch.Tensor, torch.Tensor]:
        """One agent step of every row: ``(None, None, next_state, reward [*batch, 1])``.

        ``belief`` and ``noise`` are ignored (the dynamics are deterministic).
        """
        batch = state.shape[:-1]
        last, reward = self.rollout(state.reshape(-1, self.state_dim),
                                    action.reshape(-1, 1, self.action_dim))
        return None, None, last.reshape(*batch, -1), reward.reshape(*batch, 1)

    def reward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        """The reward of the step that led to ``state`` (carried in ``belief``)."""
        return belief

    def close(self) -> None:
        """Frees what the oracle holds (nothing for a DMC oracle)."""


class OracleModel(_Oracle):
    """A DMC task's true dynamics and reward behind the world-model interface of the planner.

    Args:
        env: an env of [`make_env`][mspp_torchrl.envs.make_env] for a ``dmc:`` task; its
            frame skip and reward are used (the env itself is not stepped).

    Attributes:
        state_dim: size of the physics state (``mjSTATE_FULLPHYSICS``).
        belief_dim: 1 (the carried reward).
        action_dim: the task's action size.
        frame_skip: agent-level frame skip of ``env``.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> env = make_env("dmc:cartpole-balance", frame_skip=2, seed=0)
        >>> oracle = OracleModel(env)
        >>> td = env.reset()
        >>> s = oracle.physics_state(env).unsqueeze(0)       # [1, state_dim]
        >>> td = env.step(td.set("action", torch.full((1,), 0.3)))
        >>> _, _, s1, r = oracle.prior_step(s, torch.zeros(1, 1), torch.full((1, 1), 0.3))
        >>> bool(torch.isclose(r[0, 0], td["next", "reward"][0].double(), atol=1e-5))
        True
        >>> bool(torch.allclose(s1[0], oracle.physics_state(env)))  # the same next state
        True
        >>> env.close()
    """

    def __init__(self, env: Any):
        super().__init__()
        import mujoco

        base, dm_env = _dmc_parts(env)
        physics = dm_env.physics
        self._env = env
        self._physics = physics
        self._task = dm_env.task
        self._model = physics.model.ptr
        self._data = [mujoco.MjData(self._model)]
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.state_dim = int(mujoco.mj_stateSize(self._model, self._spec))
        self.belief_dim = 1
        self.action_dim = int(self._model.nu)
        self.frame_skip = int(base.frame_skip)
        self._n_sub = int(getattr(dm_env, "_n_sub_steps", 1))
        self._base = base
        nq, nv = self._model.nq, self._model.nv
        self._qpos = slice(1, 1 + nq)  # FULLPHYSICS layout: time, qpos, qvel, act, ...
        self._qvel = slice(1 + nq, 1 + nq + nv)
        is_cartpole = type(self._task).__module__.endswith("suite.cartpole") and nq == 2
        self._fast_reward = _cartpole_reward(self._task) if is_cartpole else None

    # -- state in and out of the real env --------------------------------------------------------
    def physics_state(self, env: Any | None = None) -> torch.Tensor:
        """The current full physics state of ``env`` (default: the env given at construction)."""
        import mujoco

        physics = self._physics if env is None else _dmc_parts(env)[1].physics
        state = np.empty(self.state_dim)
        mujoco.mj_getState(physics.model.ptr, physics.data.ptr, state, self._spec)
        return torch.from_numpy(state)

    # -- the planner's interface ------------------------------------------------------------------
    def _rewards(self, states: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """Task rewards ``[rows, steps]`` of states ``[rows, steps, nstate]`` reached under
        controls ``[rows, steps, nu]``."""
        rows, steps = states.shape[:2]
        if self._fast_reward is not None:
            flat = states.reshape(rows * steps, -1)
            flat_ctrl = ctrl.reshape(rows * steps, -1)
            return self._fast_reward(flat[:, self._qpos], flat[:, self._qvel], flat_ctrl).reshape(
                rows, steps)
        import mujoco

        physics, out = self._physics, np.empty((rows, steps))
        saved = np.empty(self.state_dim)
        mujoco.mj_getState(self._model, physics.data.ptr, saved, self._spec)
        saved_ctrl = physics.data.ctrl.copy()
        try:
            for i in range(rows):
                for j in range(steps):
                    physics.data.ctrl[:] = ctrl[i, j]
                    mujoco.mj_setState(self._model, physics.data.ptr, states[i, j], self._spec)
                    mujoco.mj_forward(self._model, physics.data.ptr)
                    out[i, j] = self._task.get_reward(physics)
        finally:
            mujoco.mj_setState(self._model, physics.data.ptr, saved, self._spec)
            physics.data.ctrl[:] = saved_ctrl
            mujoco.mj_forward(self._model, physics.data.ptr)
        return out

    @torch.no_grad()
    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor,
                                                                         torch.Tensor]:
        """Agent steps of every row in one ``mujoco.rollout`` call.

        Args:
            state: ``[rows, state_dim]`` physics states.
            actions: ``[rows, steps, action_dim]`` actions in [-1, 1] (clipped, then mapped
                to the actuator range as the env does), each held for the frame skip.

        Returns:
            The last physics states ``[rows, state_dim]`` and the rewards of every agent step
            ``[rows, steps]`` (float64, on ``state``'s device).
        """
        from mujoco import rollout

        rows, steps = actions.shape[:2]
        s = state.reshape(rows, self.state_dim).detach().to("cpu", torch.float64).numpy()
        # [rows, steps, nu], mapped to the actuators as the env maps its actions
        ctrl = self._base.sim_action(actions.detach().to("cpu", torch.float64).numpy())
        per_step = self.frame_skip * self._n_sub
        controls = np.repeat(ctrl, per_step, axis=1)  # every physics step of an agent step
        states, _ = rollout.rollout(self._model, self._data, np.ascontiguousarray(s), controls)
        # The task rewards the state after each control step (n_sub physics steps each).
        after = states[:, self._n_sub - 1 :: self._n_sub]  # [rows, steps * frame_skip, n]
        ctrl_per = np.repeat(ctrl, self.frame_skip, axis=1)
        reward = self._rewards(after, ctrl_per).reshape(rows, steps, self.frame_skip).sum(-1)
        last = torch.from_numpy(np.ascontiguousarray(states[:, -1])).to(state.device)
        return last, torch.from_numpy(reward).to(state.device)

class GymOracleModel(_Oracle):
    """A Gymnasium MuJoCo task's true dynamics, reward and termination behind the planner's
    world-model interface (as [`OracleModel`][mspp_torchrl.diagnostics.OracleModel] for DMC).

    Every row is stepped by the task's own ``step`` on a private copy of the env
    (``gymnasium.make`` of the same id, unwrapped), so rewards and terminations are the task's
    own, summed over the frame skip and stopped at a termination as
    [`make_env`][mspp_torchrl.envs.make_env] does; after a termination a row stays where it
    is and earns 0. The "state" of a row is

    * MuJoCo's integration state (``mjSTATE_INTEGRATION``: time, qpos, qvel, actuator state,
      the solver's warm start, controls, applied forces), so a step from it repeats the real
      env's step bit for bit;
    * the body positions ``xpos`` and centres of mass ``xipos`` as the real env holds them
      between steps: MuJoCo computes them at the start of its last physics step, one substep
      behind qpos, and a task may read them before it simulates (Ant-v5's forward reward
      reads the torso's ``xpos``, Humanoid-v5's its ``xipos`` centre of mass), so they are
      carried, not recomputed;
    * an *alive* flag: 1, or 0 once the task has terminated (an unhealthy Ant or Hopper).

    Args:
        env: an env of [`make_env`][mspp_torchrl.envs.make_env] for a ``gym:`` MuJoCo task
            (state observations); its frame skip and action rescaling are used.

    Attributes:
        state_dim: size of the integration state + 6 x the number of bodies + 1.
        belief_dim: 1 (the carried reward).
        action_dim: the task's action size.
        frame_skip: agent-level frame skip of ``env``.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> env = make_env("gym:HalfCheetah-v5", frame_skip=2, seed=0)
        >>> oracle = GymOracleModel(env)
        >>> td = env.reset()
        >>> s = oracle.physics_state(env).unsqueeze(0)
        >>> action = torch.full((1, 6), 0.5)
        >>> td = env.step(td.set("action", action[0]))
        >>> _, _, s1, r = oracle.prior_step(s, torch.zeros(1, 1), action)
        >>> bool(torch.isclose(r[0, 0], td["next", "reward"][0].double(), atol=1e-4))
        True
        >>> bool(torch.equal(s1[0], oracle.physics_state(env)))  # the same next state
        True
        >>> env.close(); oracle.close()
    """

    def __init__(self, env: Any):
        super().__init__()
        import gymnasium as gym
        import mujoco

        from mspp_torchrl.envs import base_env
        from mspp_torchrl.envs.gym import _mujoco_warnings_to_logging

        base = base_env(env)
        real = getattr(getattr(base, "_env", None), "unwrapped", None)
        if base.kind != "gym" or not hasattr(real, "data") or not hasattr(real, "model"):
            task = getattr(getattr(real, "spec", None), "id", None)
            raise NoSimulatorError(
                "env must be a Gymnasium MuJoCo env of make_env ('gym:HalfCheetah-v5', ...), "
                f"got a {base.kind!r} env"
                + (f" of {task!r}, which has no MuJoCo model" if task else
                   f" ({type(base).__name__})")
            )
        self._real = real
        with _mujoco_warnings_to_logging():  # not into MUJOCO_LOG.TXT in the working dir
            self._sim = gym.make(real.spec.id).unwrapped  # stepped by the planner, not the env
        self._sim.reset(seed=0)
        model = self._sim.model
        self._spec = mujoco.mjtState.mjSTATE_INTEGRATION
        n_mj, n_pos = int(mujoco.mj_stateSize(model, self._spec)), 3 * int(model.nbody)
        # State layout: integration state, xpos, xipos, alive flag.
        self._mj = slice(0, n_mj)
        self._xpos = slice(n_mj, n_mj + n_pos)
        self._xipos = slice(n_mj + n_pos, n_mj + 2 * n_pos)
        self.state_dim = n_mj + 2 * n_pos + 1
        self.belief_dim = 1
        self.action_dim = int(model.nu)
        self.frame_skip = int(base.frame_skip)
        self._base = base

    def close(self) -> None:
        """Closes the private copy of the env."""
        self._sim.close()

    def _read(self, model: Any, data: Any, out: np.ndarray) -> None:
        """Writes ``data``'s state (everything but the alive flag) into ``out``."""
        import mujoco

        mujoco.mj_getState(model, data, out[self._mj], self._spec)
        out[self._xpos] = data.xpos.reshape(-1)
        out[self._xipos] = data.xipos.reshape(-1)

    def physics_state(self, env: Any | None = None) -> torch.Tensor:
        """The current state of ``env`` (default: the env given at construction), alive."""
        from mspp_torchrl.envs import base_env

        real = self._real if env is None else base_env(env)._env.unwrapped
        state = np.empty(self.state_dim)
        self._read(real.model, real.data, state)
        state[-1] = 1.0
        return torch.from_numpy(state)

    @torch.no_grad()
    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor,
                                                                         torch.Tensor]:
        """Agent steps of every row, one row after the other through the task's ``step``.

        Args:
            state: ``[rows, state_dim]`` states (see the class).
            actions: ``[rows, steps, action_dim]`` actions in [-1, 1] (clipped, then mapped
                to the action box as the env does), each held for the frame skip.

        Returns:
            The last states ``[rows, state_dim]`` and the rewards of every agent step
            ``[rows, steps]`` (float64, on ``state``'s device).
        """
        import mujoco

        rows, steps = actions.shape[:2]
        s = state.reshape(rows, self.state_dim).detach().to("cpu", torch.float64).numpy()
        # Mapped to the action box and cast as the real env does (GymEnv._sim_step).
        a = self._base.sim_action(actions.detach().to("cpu", torch.float64).numpy()).astype(
            self._base._act_dtype)
        sim, model, data = self._sim, self._sim.model, self._sim.data
        last, reward = s.copy(), np.zeros((rows, steps))
        for i in range(rows):
            if last[i, -1] < 0.5:  # terminated: absorbing, no reward
                continue
            mujoco.mj_setState(model, data, np.ascontiguousarray(s[i, self._mj]), self._spec)
            mujoco.mj_forward(model, data)  # everything derived from the state ...
            data.xpos[:] = s[i, self._xpos].reshape(-1, 3)  # ... but the positions as the
            data.xipos[:] = s[i, self._xipos].reshape(-1, 3)  # real env holds them
            alive = True
            for t in range(steps):
                for _ in range(self.frame_skip):
                    _, r, terminated, _, _ = sim.step(a[i, t])
                    reward[i, t] += r
                    if terminated:
                        alive = False
                        break
                if not alive:
                    break
            self._read(model, data, last[i])
            last[i, -1] = float(alive)
        return (torch.from_numpy(last).to(state.device),
                torch.from_numpy(reward).to(state.device))


def oracle_model(env: Any) -> OracleModel | GymOracleModel:
    """The oracle of ``env``'s task: [`OracleModel`][mspp_torchrl.diagnostics.OracleModel]
    for a ``dmc:`` task, [`GymOracleModel`][mspp_torchrl.diagnostics.GymOracleModel] for a
    Gymnasium MuJoCo task.

    Raises:
        NoSimulatorError: a Gymnasium task without MuJoCo physics (e.g. ``gym:Pendulum-v1``).
        ValueError: any other env that is not a DMC task (``OracleModel``'s check).

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> env = make_env("gym:Hopper-v5", frame_skip=4, seed=0)
        >>> oracle = oracle_model(env)
        >>> type(oracle).__name__, oracle.frame_skip
        ('GymOracleModel', 4)
        >>> oracle.close(); env.close()
    """
    from mspp_torchrl.envs import base_env

    return OracleModel(env) if base_env(env).kind == "dmc" else GymOracleModel(env)


def rollout_value_fn(
    oracle: OracleModel | GymOracleModel, *, steps: int = 100, discount: float = 0.99,
    action: float = 0.0,
) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """A terminal value for the oracle planner: hold ``action`` for ``steps`` agent steps.

    ``v(s) = sum_{t < steps} discount^t r_t`` of the rollout from ``s`` with the constant
    action (0 by default, "do nothing"): a crude value that still sees a pole that will fall
    or a cart that will hit the rail, beyond a short planning horizon.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> env = make_env("dmc:cartpole-balance", frame_skip=2, seed=0)
        >>> _ = env.reset()
        >>> oracle = OracleModel(env)
        >>> value = rollout_value_fn(oracle, steps=10, discount=1.0)
        >>> s = oracle.physics_state().unsqueeze(0)
        >>> v = value(s, torch.zeros(1, 1))
        >>> v.shape, bool(0 < v.item() <= 20)
        (torch.Size([1, 1]), True)
        >>> env.close()
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if not 0 < discount <= 1:
        raise ValueError(f"discount must lie in (0, 1], got {discount!r}")

    def value_fn(state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        s = state.reshape(-1, oracle.state_dim)
        actions = torch.full((s.shape[0], steps, oracle.action_dim), float(action))
        _, rewards = oracle.rollout(s, actions)
        weights = discount ** torch.arange(steps, dtype=torch.float64, device=rewards.device)
        return (rewards @ weights).reshape(*state.shape[:-1], 1)

    return value_fn


class OraclePolicy(TensorDictModuleBase):
    """Acts in a DMC or Gymnasium MuJoCo env with a planner whose model is the env's own
    physics.

    At every step the env's current physics state is read (exactly, with ``mj_getState``)
    and handed to ``planner.plan(state, belief)``; the observation is not used.

    Args:
        env: the env the policy acts in (the one whose ``rollout`` calls it).
        planner: an [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner] over an
            [`OracleModel`][mspp_torchrl.diagnostics.OracleModel] of the same task
            or a [`GymOracleModel`][mspp_torchrl.diagnostics.GymOracleModel]
            (``proposal="gaussian"``: its candidates start from N(0, I)).

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> from mspp_torchrl.episodes import evaluate_policy
        >>> from mspp_torchrl.planners import MSPPPlanner
        >>> from mspp_torchrl.world_model import RSSMWorldModelEnv
        >>> env = make_env("dmc:cartpole-balance", frame_skip=8, seed=0)
        >>> oracle = OracleModel(env)
        >>> planner = MSPPPlanner(RSSMWorldModelEnv(oracle), proposal="gaussian",
        ...                       planning_horizon=4, optim_steps=2, num_candidates=32,
        ...                       top_k=4)
        >>> result = evaluate_policy(env, OraclePolicy(env, planner), 1, seed=0, limit=10)
        >>> len(result["returns"])
        1
        >>> env.close()
    """

    def __init__(self, env: Any, planner: nn.Module):
        super().__init__()
        model = getattr(planner, "world_model", None)
        if not isinstance(model, _Oracle):
            raise ValueError(
                "planner must plan with an OracleModel or GymOracleModel (planner.world_model), "
                f"got {type(model).__name__}"
            )
        self.env = env
        self.planner = planner
        self.in_keys = ["is_init"]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        oracle = self.planner.world_model
        state = oracle.physics_state(self.env).unsqueeze(0)
        action, _ = self.planner.plan(state, torch.zeros(1, 1, dtype=state.dtype))
        spec = self.env.action_spec
        return tensordict.set("action", action[0].to(spec.dtype).to(spec.device))
