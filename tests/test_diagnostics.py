"""Diagnostics: reference policies, the oracle model and the action-contrast check."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mspp_torchrl.diagnostics import (
    GymOracleModel,
    NoSimulatorError,
    OracleModel,
    OraclePolicy,
    RandomPolicy,
    ZeroPolicy,
    action_sequences,
    contrast_scores,
    model_returns,
    oracle_model,
    reference_policies,
    rollout_value_fn,
)
from mspp_torchrl.envs import make_env
from mspp_torchrl.evaluate import evaluate_policy


@pytest.fixture()
def env():
    e = make_env("dmc:cartpole-balance", frame_skip=2, seed=3)
    yield e
    e.close()


def test_reference_policies_on_cartpole_balance_bracket_the_task(env):
    # The measured facts docs/results.md relies on: zero ~750, random ~330, scripted ~1000.
    results = {name: evaluate_policy(env, policy, 2, seed=11)["mean"]
               for name, policy in reference_policies(env).items()}
    assert set(results) == {"zero", "random", "scripted"}
    assert 650 < results["zero"] < 850
    assert 200 < results["random"] < 450
    assert results["scripted"] > 990
    # Same seed, same episodes: the zero policy's returns repeat exactly.
    assert evaluate_policy(env, ZeroPolicy(env.action_spec), 2, seed=11)["mean"] == results[
        "zero"]


@pytest.mark.parametrize(("frame_skip", "balance", "swingup"), [(2, 990, 750), (8, 990, 400)])
def test_scripted_controller_balances_and_swings_up(frame_skip, balance, swingup):
    for task, floor in (("balance", balance), ("swingup", swingup)):
        env = make_env(f"dmc:cartpole-{task}", frame_skip=frame_skip, seed=0)
        policy = reference_policies(env)["scripted"]
        assert policy.frame_skip == frame_skip
        ret = evaluate_policy(env, policy, 2, seed=0)["mean"]
        env.close()
        assert ret > floor, (task, frame_skip, ret)  # zero action: ~750 / ~0


def test_scripted_controller_only_for_single_pole_cartpole():
    env = make_env("dmc:pendulum-swingup", frame_skip=2, seed=0)
    assert sorted(reference_policies(env)) == ["random", "zero"]
    env.close()


def test_random_policy_is_uniform_and_seeded(env):
    policy = RandomPolicy(env.action_spec)
    a = evaluate_policy(env, policy, 1, seed=5)["returns"]
    b = evaluate_policy(env, policy, 1, seed=5)["returns"]
    assert a == b
    torch.manual_seed(0)
    from tensordict import TensorDict

    actions = policy(TensorDict({"observation": torch.zeros(20000, 5)}, [20000]))["action"]
    assert abs(float(actions.mean())) < 0.02 and abs(float(actions.var()) - 1 / 3) < 0.01


def test_oracle_reward_equals_the_tasks_own_reward(env):
    """The vectorised cartpole reward vs dm_control's get_reward on random states."""
    import mujoco

    oracle = OracleModel(env)
    base = env.base_env._env
    physics = base.physics
    rng = np.random.default_rng(0)
    states = []
    env.reset()
    for _ in range(20):
        physics.data.qpos[:] = rng.uniform(-2, 2, size=2)
        physics.data.qvel[:] = rng.uniform(-6, 6, size=2)
        state = np.empty(oracle.state_dim)
        mujoco.mj_getState(physics.model.ptr, physics.data.ptr, state, oracle._spec)
        states.append(state)
    states = np.stack(states)[:, None]  # [20, 1, nstate]
    ctrl = rng.uniform(-1, 1, size=(20, 1, 1))
    fast = oracle._rewards(states, ctrl)
    oracle._fast_reward = None  # the generic path: task.get_reward on each state
    slow = oracle._rewards(states, ctrl)
    assert np.allclose(fast, slow, atol=1e-12)
    assert slow.std() > 0.05  # the states differ in reward


def test_oracle_steps_like_the_real_env(env):
    oracle = OracleModel(env)
    td = env.reset()
    state = oracle.physics_state(env).unsqueeze(0)
    actions = torch.tensor([0.7, -0.4, 1.0, -1.0, 0.0])
    total, belief = 0.0, torch.zeros(1, 1)
    for a in actions:
        td = env.step(td.set("action", a.view(1)))
        _, _, state, belief = oracle.prior_step(state, belief, a.view(1, 1))
        assert torch.allclose(state[0], oracle.physics_state(env))
        assert float(belief) == pytest.approx(float(td["next", "reward"]), abs=1e-5)
        total += float(td["next", "reward"])
        td = td["next"]
    assert total > 0


def test_rollout_value_is_the_discounted_zero_action_return(env):
    oracle = OracleModel(env)
    env.reset()
    s = oracle.physics_state(env).unsqueeze(0)
    value = rollout_value_fn(oracle, steps=6, discount=0.9)(s, torch.zeros(1, 1))
    expected, state, belief = 0.0, s, torch.zeros(1, 1)
    for t in range(6):
        _, _, state, belief = oracle.prior_step(state, belief, torch.zeros(1, 1))
        expected += 0.9**t * float(belief)
    assert float(value) == pytest.approx(expected, rel=1e-9)


def test_oracle_planner_beats_random_and_its_score_sees_the_rail(env):
    """Planning with the true model (tiny search, 60 steps): far better than random."""
    from mspp_torchrl.planners import MSPPPlanner
    from mspp_torchrl.world_model import RSSMWorldModelEnv

    oracle = OracleModel(env)
    planner = MSPPPlanner(RSSMWorldModelEnv(oracle), proposal="gaussian", planning_horizon=8,
                          optim_steps=3, num_candidates=64, top_k=8)
    planned = evaluate_policy(env, OraclePolicy(env, planner), 1, seed=2, limit=60)["mean"]
    rand = evaluate_policy(env, RandomPolicy(env.action_spec), 1, seed=2, limit=60)["mean"]
    assert planned > rand + 10


def test_oracle_policy_needs_an_oracle_planner(env):
    from mspp_torchrl.planners import MSPPPlanner
    from mspp_torchrl.world_model import RSSMWorldModel

    wm = RSSMWorldModel(obs_shape=(5,), action_dim=1, state_dim=2, belief_dim=4,
                        hidden_dim=8, embedding_dim=8)
    planner = MSPPPlanner(world_model=wm, proposal="gaussian", num_candidates=8, top_k=2)
    with pytest.raises(ValueError, match="OracleModel"):
        OraclePolicy(env, planner)


def test_oracle_refuses_gym_tasks():
    env = make_env("gym:Pendulum-v1", frame_skip=1, seed=0)
    with pytest.raises(ValueError, match="DMC env"):
        OracleModel(env)
    # A Gymnasium task without MuJoCo physics has no oracle at all.
    with pytest.raises(NoSimulatorError, match=r"^env must be a Gymnasium MuJoCo env of make_env \("
                                         r"'gym:HalfCheetah-v5', \.\.\.\), got a 'gym' env of "
                                         r"'Pendulum-v1', which has no MuJoCo model$"):
        oracle_model(env)
    env.close()


def _random_actions(env, steps: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(steps, *env.action_spec.shape, generator=g) * 2 - 1


@pytest.mark.parametrize("frame_skip", [1, 3])
def test_gym_oracle_steps_bit_for_bit_like_the_real_env(frame_skip, tmp_path, monkeypatch):
    """HalfCheetah-v5: the oracle's next states equal the real env's exactly, its rewards to
    float32 rounding (the env's reward is float32), over 40 random agent steps."""
    monkeypatch.chdir(tmp_path)
    env = make_env("gym:HalfCheetah-v5", frame_skip=frame_skip, seed=4)
    oracle = oracle_model(env)
    # Its private env's MuJoCo warnings (HalfCheetah's deprecated settotalmass) go to logging.
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert isinstance(oracle, GymOracleModel) and oracle.frame_skip == frame_skip
    try:
        td = env.reset()
        state, belief = oracle.physics_state(env).unsqueeze(0), torch.zeros(1, 1)
        for a in _random_actions(env, 40, seed=1):
            td = env.step(td.set("action", a))
            _, _, state, belief = oracle.prior_step(state, belief, a.view(1, -1))
            assert torch.equal(state[0], oracle.physics_state(env))
            assert float(belief) == pytest.approx(float(td["next", "reward"]), abs=1e-4)
            td = td["next"]
        # Rows are independent: two rows from the same state with different actions, and a
        # row whose actions repeat the first's, in one call.
        start = oracle.physics_state(env).unsqueeze(0).expand(3, -1)
        acts = _random_actions(env, 5, seed=2).unsqueeze(0).repeat(3, 1, 1)
        acts[1] = -acts[1]
        last, rewards = oracle.rollout(start, acts)
        assert torch.equal(last[0], last[2]) and torch.equal(rewards[0], rewards[2])
        assert not torch.equal(rewards[0], rewards[1])
    finally:
        env.close()
        oracle.close()


def test_gym_oracle_rewards_read_the_positions_the_real_env_holds():
    """Ant-v5's forward reward reads the torso position MuJoCo computed inside the previous
    physics step (one substep behind qpos): carried in the state, its rewards are the env's to
    float32 rounding (recomputing the positions from qpos was off by up to 0.05 per step)."""
    env = make_env("gym:Ant-v5", frame_skip=2, seed=0)
    oracle = oracle_model(env)
    try:
        td = env.reset()
        state, belief = oracle.physics_state(env).unsqueeze(0), torch.zeros(1, 1)
        for a in _random_actions(env, 30, seed=3) * 0.3:  # small pushes: it stays up
            td = env.step(td.set("action", a))
            _, _, state, belief = oracle.prior_step(state, belief, a.view(1, -1))
            assert torch.equal(state[0], oracle.physics_state(env))
            assert float(belief) == pytest.approx(float(td["next", "reward"]), abs=1e-4)
            assert not bool(td["next", "done"])
            td = td["next"]
    finally:
        env.close()
        oracle.close()


def test_gym_oracle_terminates_as_the_real_env_and_stays_put():
    """Hopper-v5 falls under random actions: the oracle's alive flag drops at the same agent
    step as the env's ``terminated``, with the same reward, and the row then earns 0."""
    env = make_env("gym:Hopper-v5", frame_skip=4, seed=0)
    oracle = oracle_model(env)
    try:
        td = env.reset()
        state, belief = oracle.physics_state(env).unsqueeze(0), torch.zeros(1, 1)
        steps = 0
        for a in _random_actions(env, 100, seed=0):
            steps += 1
            td = env.step(td.set("action", a))
            _, _, state, belief = oracle.prior_step(state, belief, a.view(1, -1))
            assert torch.equal(state[0, :-1], oracle.physics_state(env)[:-1])
            assert float(belief) == pytest.approx(float(td["next", "reward"]), abs=1e-4)
            done = bool(td["next", "terminated"])
            assert float(state[0, -1]) == (0.0 if done else 1.0)
            if done:
                break
            td = td["next"]
        assert done and steps < 100
        later, rewards = oracle.rollout(state, _random_actions(env, 3, seed=5).unsqueeze(0))
        assert torch.equal(later, state) and torch.equal(rewards, torch.zeros(1, 3,
                                                                              dtype=torch.float64))
    finally:
        env.close()
        oracle.close()


# -- action contrast ----------------------------------------------------------------------------
def test_contrast_scores_known_answers():
    true = torch.tensor([[1.0, 2.0, 3.0, 4.0], [4.0, 1.0, 3.0, 2.0]])
    same = contrast_scores(true.clone(), true)
    assert same["rank_correlation"] == pytest.approx(1.0)
    assert same["spread_ratio"] == pytest.approx(1.0) and same["mean_abs_error"] == 0
    reversed_ = contrast_scores(-true, true)
    assert reversed_["rank_correlation"] == pytest.approx(-1.0)
    flat = contrast_scores(torch.full_like(true, 5.0), true)
    assert flat["rank_correlation"] == 0 and flat["spread_ratio"] == 0
    # Hand-computed: one swapped pair of 4 -> Spearman 1 - 6 * 2 / (4 * 15) = 0.8.
    swapped = contrast_scores(torch.tensor([[2.0, 1.0, 3.0, 4.0]]), true[:1])
    assert swapped["rank_correlation"] == pytest.approx(0.8)
    with pytest.raises(ValueError, match="S >= 2"):
        contrast_scores(torch.zeros(2, 1), torch.zeros(2, 1))


def test_contrast_scores_ties_share_ranks():
    # Predicted ties on two sequences: average ranks (Spearman with ties).
    scores = contrast_scores(torch.tensor([[1.0, 1.0, 2.0]]), torch.tensor([[1.0, 2.0, 3.0]]))
    # ranks (0.5, 0.5, 2) vs (0, 1, 2): centred (-0.5,-0.5,1), (-1,0,1) -> 1.5 / sqrt(1.5*2)
    assert scores["rank_correlation"] == pytest.approx(1.5 / (1.5 * 2) ** 0.5)


def test_action_contrast_of_the_simulator_itself_is_perfect(env):
    """A model with a known answer: the oracle as the 'world model' gives rank 1, spread 1."""
    oracle = OracleModel(env)
    starts = []
    td = env.reset()
    for t in range(40):
        td = env.step(td.set("action", torch.zeros(1)))["next"]
        if t % 10 == 0:
            starts.append(oracle.physics_state(env))
    s = torch.stack(starts)
    seqs = action_sequences(8, 1, noise=3).unsqueeze(0).expand(len(starts), -1, -1, -1)
    true = model_returns(oracle, s, torch.zeros(len(starts), 1, dtype=torch.float64), seqs)
    scores = contrast_scores(true.clone(), true)
    assert scores["rank_correlation"] == pytest.approx(1.0)
    assert scores["spread_ratio"] == pytest.approx(1.0)
    # The sequences really differ in return (the check has something to rank).
    assert float(true.std(-1).mean()) > 0.1
    # A model that ignores the actions has no contrast: rank correlation 0, spread 0.
    const = contrast_scores(true.mean(-1, keepdim=True).expand_as(true), true)
    assert const["rank_correlation"] == 0 and const["spread_ratio"] == 0


def test_action_sequences_are_fixed():
    a, b = action_sequences(5, 2, seed=1), action_sequences(5, 2, seed=1)
    assert torch.equal(a, b) and a.shape == (8, 5, 2)
    assert torch.equal(a[:5, 0, 0], torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0]))
    assert bool((a[5:].abs() <= 1).all()) and not torch.equal(a[5], a[6])


def test_action_contrast_of_a_run_replays_its_own_windows():
    from mspp_torchrl.config import make_config
    from mspp_torchrl.diagnostics import action_contrast
    from mspp_torchrl.runs import build_run

    torch.manual_seed(0)
    run = build_run(make_config("debug", algo="dreamer", frame_skip=4), envs=False)
    check = action_contrast(run, episodes=1, horizon=5, every=40)
    assert check["starts"] == 7 and check["sequences"] == 9  # 250 steps, windows at 0..240
    assert check["replay_error"] < 1e-4
    assert check["sequence_names"][-1] == "policy" and len(check["true"]) == 9
    # An untrained model has no idea: its rank correlation is far from the simulator's 1.
    assert check["rank_correlation"] < 0.9


def test_action_contrast_of_a_gymnasium_run_replays_its_own_windows():
    """On a Gymnasium MuJoCo task the simulator is GymOracleModel: it replays the policy's own
    windows to float32 rounding of the env's rewards (the self-check of the physics states)."""
    from mspp_torchrl.config import make_config
    from mspp_torchrl.diagnostics import action_contrast
    from mspp_torchrl.runs import build_run

    torch.manual_seed(0)
    run = build_run(make_config("debug", algo="dreamer", env="gym:HalfCheetah-v5"), envs=False)
    check = action_contrast(run, episodes=1, horizon=4, every=60)
    assert check["starts"] == 3 and check["sequences"] == 9  # 125 agent steps: 0, 60, 120
    assert check["replay_error"] < 1e-3
    # The constant sequences differ in true return (the ranking has something to rank).
    assert max(check["true"][:5]) - min(check["true"][:5]) > 0.1


def test_action_contrast_without_a_simulator_closes_the_env():
    from mspp_torchrl.config import make_config
    from mspp_torchrl.diagnostics import action_contrast
    from mspp_torchrl.runs import build_run

    run = build_run(make_config("debug", algo="dreamer", env="gym:Pendulum-v1", frame_skip=1),
                    envs=False)
    made = []
    make_env = run.make_env
    run.make_env = lambda seed: made.append(make_env(seed)) or made[-1]
    with pytest.raises(NoSimulatorError, match="'Pendulum-v1', which has no MuJoCo model"):
        action_contrast(run, episodes=1, horizon=3)
    assert len(made) == 1 and made[0].is_closed


def test_survival_table_matches_a_step_by_step_rollout_of_the_model():
    """The batched table (every start at once) against one open-loop rollout per start."""
    from mspp_torchrl.diagnostics import survival_table
    from mspp_torchrl.world_model import RSSMWorldModel

    torch.manual_seed(0)
    wm = RSSMWorldModel(obs_shape=(4,), action_dim=2, state_dim=3, belief_dim=6,
                        hidden_dim=16, embedding_dim=8, continue_head=True)
    with torch.no_grad():
        wm.continue_head.net[-1].weight.mul_(20.0)  # survival far from a constant
    steps, horizon = 6, 3
    state, belief = torch.randn(steps, 3), torch.randn(steps, 6)
    actions = torch.rand(steps, 2) * 2 - 1
    table = survival_table(wm, state, belief, actions, horizon)
    assert table.shape == (steps, horizon) and table.dtype == torch.float64
    with torch.no_grad():
        for t in range(steps):
            s, b, alive = state[t:t + 1], belief[t:t + 1], 1.0
            for k in range(1, horizon + 1):
                if t + k > steps:
                    assert math.isnan(table[t, k - 1])
                    continue
                _, _, s, b = wm.prior_step(s, b, actions[t + k - 1:t + k], torch.zeros_like(s))
                alive *= float(wm.continuation(s, b))
                assert table[t, k - 1].item() == pytest.approx(alive, rel=1e-5)
    assert float(table[~table.isnan()].std()) > 0.01
    # A survival is a product of probabilities: along each start it never rises with k.
    assert bool((table[:, 1:] <= table[:, :-1]).logical_or(table[:, 1:].isnan()).all())
    with pytest.raises(ValueError, match="horizon=0: must be an integer >= 1"):
        survival_table(wm, state, belief, actions, 0)


def test_foresight_curves_need_one_flag_per_table():
    from mspp_torchrl.diagnostics import foresight_curves

    table = torch.ones(3, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="got 2 tables, 1 flags"):
        foresight_curves([table, table], [True])
    # A NaN of the model inside the episode is not taken for "undefined": it shows.
    table[0, 0] = math.nan
    assert math.isnan(foresight_curves([table], [False])["no_end"][0])


def test_terminal_observations_refuse_pixels_and_a_wrong_index():
    from tensordict import TensorDict

    from mspp_torchrl.diagnostics import terminal_observations

    pixels = TensorDict({"pixels": torch.zeros(4, 3, 8, 8), "next": {
        "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
    with pytest.raises(ValueError, match="a pixel replay has none"):
        terminal_observations(pixels, 0)
    rows = TensorDict({"observation": torch.zeros(4, 3), "next": {
        "observation": torch.zeros(4, 3), "terminated": torch.zeros(4, 1, dtype=torch.bool)}},
        [4])
    with pytest.raises(ValueError, match="index=3: the observation has 3 entries"):
        terminal_observations(rows, 3)
    none_ended = terminal_observations(rows, -1, above=0.5)
    assert none_ended["ended"] == 0 and all(math.isnan(v) for v in none_ended["terminal"])
    assert none_ended["all"] == [0.0, 0.0, 0.0] and none_ended["all_above"] == 0
    # The other arguments are named too, before torch's own message could stand for them.
    with pytest.raises(ValueError, match=r"quantiles\[1\]=1.5: must lie in \[0, 1\]"):
        terminal_observations(rows, 0, quantiles=(0.5, 1.5))
    with pytest.raises(ValueError, match="quantiles=0.5: must be a non-empty sequence"):
        terminal_observations(rows, 0, quantiles=0.5)
    with pytest.raises(ValueError, match="above=nan: must be None or be a finite number"):
        terminal_observations(rows, 0, above=float("nan"))
    with pytest.raises(ValueError, match="the rows are empty"):
        terminal_observations(rows[:0], 0)


def test_termination_foresight_needs_a_continuation_head():
    from mspp_torchrl.config import make_config
    from mspp_torchrl.diagnostics import termination_foresight
    from mspp_torchrl.runs import build_run

    run = build_run(make_config("debug", algo="dreamer"), envs=False)
    with pytest.raises(ValueError, match="continue_head=False"):
        termination_foresight(run, episodes=1)
    with pytest.raises(ValueError, match="episodes=0: must be an integer >= 1"):
        termination_foresight(run, episodes=0)


def test_termination_foresight_on_hopper_reads_the_real_ends():
    """A constant continuation 0.5 makes every survival 0.5^k; the episodes played are the
    evaluation's own (same returns), and a falling Hopper ends them."""
    from mspp_torchrl.config import make_config
    from mspp_torchrl.diagnostics import termination_foresight
    from mspp_torchrl.episodes import evaluate_policy
    from mspp_torchrl.runs import build_run

    torch.manual_seed(0)
    run = build_run(make_config("debug", algo="dreamer", env="gym:Hopper-v5", frame_skip=2,
                                continue_head=True), envs=False)
    run.world_model.continuation = lambda s, b: torch.full((*s.shape[:-1], 1), 0.5)
    sight = termination_foresight(run, episodes=2, horizon=3, seed=7)
    assert sight["horizon"] == 3 and sight["episodes"] == 2 and len(sight["lengths"]) == 2
    assert sight["ended"] == 2 and max(sight["lengths"]) < run.episode_limit
    assert sight["before_end"] == pytest.approx([0.5, 0.25, 0.125])
    assert sight["no_end"] == pytest.approx([0.5, 0.25, 0.125])
    # Windows that do not end with an episode: (T - k + 1) - 1 per episode and k.
    assert sight["no_end_windows"] == [sum(n - k for n in sight["lengths"]) for k in (1, 2, 3)]
    env = run.make_env(7)
    try:
        same = evaluate_policy(env, run.policy, 2, seed=7)
    finally:
        env.close()
    assert sight["returns"] == pytest.approx(same["returns"], abs=1e-4)


def test_replay_rows_need_a_loaded_state_run():
    from mspp_torchrl.config import make_config
    from mspp_torchrl.diagnostics import replay_rows, terminal_observations
    from mspp_torchrl.runs import build_run

    built = build_run(make_config("debug"), envs=False)
    with pytest.raises(ValueError, match="this run has none"):
        replay_rows(built)
    with pytest.raises(ValueError, match="this run has none"):  # terminal_observations reads it
        terminal_observations(built, 0)
    pixels = build_run(make_config("debug", from_pixels=True), envs=False)
    with pytest.raises(ValueError, match="this run has from_pixels=True"):
        replay_rows(pixels)
