"""Tests for mspp_torchrl.tabular: Lemma 1, Lemma 2, Theorem 1 of the MSPP paper (Sec. 3.3)."""

from __future__ import annotations

import contextlib
import io
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from mspp_torchrl.tabular import (
    PruningPolicyIterationResult,
    brute_force_best_value,
    multi_step_model,
    pruning_bellman_operator,
    pruning_policy_evaluation,
    pruning_policy_improvement,
    pruning_policy_iteration,
    value_iteration,
)


def random_mdp(seed: int, n_states: int = 5, n_actions: int = 3):
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.full(n_states, 0.5), size=(n_states, n_actions))
    R = rng.normal(size=(n_states, n_actions))
    return P, R


def true_q(P, R, policy, gamma, repeat):
    """Q^{pi^i} by a direct linear solve on the one-step *augmented* chain.

    Augmented state (s, a, k): in s, committed to a, k repeats already done. This does not use
    the i-step model of the module, so it checks R_i / P_i as well as the iteration.
    """
    S, A = R.shape
    n = S * A * repeat

    def idx(s, a, k):
        return (s * A + a) * repeat + k

    M, r = np.zeros((n, n)), np.zeros(n)
    for s in range(S):
        for a in range(A):
            for k in range(repeat):
                i = idx(s, a, k)
                r[i] = R[s, a]
                for t in range(S):
                    j = idx(t, a, k + 1) if k + 1 < repeat else idx(t, policy[t], 0)
                    M[i, j] += P[s, a, t]
    v = np.linalg.solve(np.eye(n) - gamma * M, r)
    return np.array([[v[idx(s, a, 0)] for a in range(A)] for s in range(S)])


def two_state_mdp():
    # Deterministic: action 0 = stay, action 1 = switch state.
    P = np.zeros((2, 2, 2))
    P[0, 0, 0] = P[1, 0, 1] = P[0, 1, 1] = P[1, 1, 0] = 1.0
    R = np.array([[0.0, 1.0], [2.0, 0.0]])  # R[0, switch] = 1, R[1, stay] = 2
    return P, R


# --------------------------------------------------------------------------- Lemma 1 / Eq. 9
@pytest.mark.parametrize("repeat", [1, 2, 3, 4])
@pytest.mark.parametrize("seed", range(3))
def test_evaluation_sweep_contracts_by_gamma_power(seed, repeat):
    gamma = 0.9
    P, R = random_mdp(seed)
    rng = np.random.default_rng(100 + seed)
    policy = rng.integers(0, R.shape[1], size=R.shape[0])
    q_star = true_q(P, R, policy, gamma, repeat)
    q = rng.normal(scale=20.0, size=R.shape)
    err = np.abs(q - q_star).max()
    for _ in range(15):
        q = pruning_bellman_operator(q, P, R, policy, gamma=gamma, repeat=repeat)
        new_err = np.abs(q - q_star).max()
        assert new_err <= gamma**repeat * err + 1e-9
        err = new_err
    q_eval, n = pruning_policy_evaluation(P, R, policy, gamma=gamma, repeat=repeat, tol=1e-10)
    np.testing.assert_allclose(q_eval, q_star, rtol=0, atol=1e-9)
    assert n >= 1


def test_evaluation_single_sweep_matches_operator_and_warns():
    P, R = random_mdp(7)
    policy = np.array([0, 1, 2, 0, 1])
    q0 = np.ones(R.shape)
    with pytest.warns(RuntimeWarning, match="max_iter"):
        q1, n = pruning_policy_evaluation(P, R, policy, gamma=0.8, repeat=2, max_iter=1, q0=q0)
    assert n == 1
    np.testing.assert_allclose(q1, pruning_bellman_operator(q0, P, R, policy, gamma=0.8, repeat=2))


def test_multi_step_model_repeat_one_is_identity_and_matches_powers():
    P, R = random_mdp(3)
    r1, p1 = multi_step_model(P, R, gamma=0.7, repeat=1)
    np.testing.assert_allclose(r1, R)
    np.testing.assert_allclose(p1, P)
    r3, p3 = multi_step_model(P, R, gamma=0.7, repeat=3)
    for a in range(R.shape[1]):
        Pa, Ra = P[:, a, :], R[:, a]
        np.testing.assert_allclose(r3[:, a], Ra + 0.7 * Pa @ Ra + 0.49 * Pa @ Pa @ Ra)
        np.testing.assert_allclose(p3[:, a, :], np.linalg.matrix_power(Pa, 3))


# --------------------------------------------------------------------------- Lemma 2 / Eq. 10
@pytest.mark.parametrize("repeat", [1, 2, 3])
def test_improvement_never_decreases_q(repeat):
    gamma, strictly_better = 0.9, 0
    for seed in range(6):
        P, R = random_mdp(seed)
        old = np.random.default_rng(seed).integers(0, R.shape[1], size=R.shape[0])
        q_old, _ = pruning_policy_evaluation(P, R, old, gamma=gamma, repeat=repeat)
        new = pruning_policy_improvement(q_old)
        np.testing.assert_array_equal(new, np.argmax(q_old, axis=1))
        q_new, _ = pruning_policy_evaluation(P, R, new, gamma=gamma, repeat=repeat)
        assert (q_new >= q_old - 1e-9).all()
        strictly_better += int((q_new > q_old + 1e-6).any())
    assert strictly_better > 0  # the check is not vacuous


def test_improvement_tie_breaking_lowest_index():
    q = np.array([[1.0, 3.0, 3.0], [2.0, 2.0, 2.0], [0.0, 1.0, 1.0 + 1e-12]])
    assert pruning_policy_improvement(q).tolist() == [1, 0, 2]
    assert pruning_policy_improvement(q, atol=1e-9).tolist() == [1, 0, 1]


# --------------------------------------------------------------------------- Theorem 1
@pytest.mark.parametrize("repeat", [1, 2, 3, 4])
@pytest.mark.parametrize("seed", range(4))
def test_policy_iteration_matches_brute_force(seed, repeat):
    P, R = random_mdp(seed, n_states=4, n_actions=3)
    res = pruning_policy_iteration(P, R, gamma=0.9, repeat=repeat)
    assert isinstance(res, PruningPolicyIterationResult)
    best = brute_force_best_value(P, R, gamma=0.9, repeat=repeat)
    np.testing.assert_allclose(res.v, best, rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.v, res.q[np.arange(4), res.policy])
    np.testing.assert_allclose(res.q, true_q(P, R, res.policy, 0.9, repeat), atol=1e-8)
    # Monotone improvement along the iterations (proof of Theorem 1) and stable final policy.
    vs = [step.v for step in res.history]
    assert all((b >= a - 1e-9).all() for a, b in zip(vs, vs[1:]))
    assert res.iterations == len(res.history)
    np.testing.assert_array_equal(res.history[-1].policy, res.policy)


@pytest.mark.parametrize("seed", range(5))
def test_repeat_one_is_ordinary_optimal_policy(seed):
    P, R = random_mdp(seed, n_states=6, n_actions=4)
    pi = pruning_policy_iteration(P, R, gamma=0.95, repeat=1)
    vi = value_iteration(P, R, gamma=0.95)
    np.testing.assert_array_equal(pi.policy, vi.policy)
    np.testing.assert_allclose(pi.v, vi.v, atol=1e-8)
    np.testing.assert_allclose(pi.q, vi.q, atol=1e-8)
    # Repeating can never beat the unconstrained optimum.
    for repeat in (2, 3):
        assert (pruning_policy_iteration(P, R, gamma=0.95, repeat=repeat).v <= vi.v + 1e-8).all()
        vi_i = value_iteration(P, R, gamma=0.95, repeat=repeat)
        pi_i = pruning_policy_iteration(P, R, gamma=0.95, repeat=repeat)
        np.testing.assert_allclose(pi_i.v, vi_i.v, atol=1e-8)


def test_gamma_zero_is_myopic():
    P, R = random_mdp(11)
    res = pruning_policy_iteration(P, R, gamma=0.0, repeat=3)
    np.testing.assert_allclose(res.v, R.max(axis=1))
    np.testing.assert_array_equal(res.policy, R.argmax(axis=1))


# --------------------------------------------------------------------------- hand-computed case
def test_two_state_by_hand():
    # States 0, 1; action 0 = stay, 1 = switch; R[0, switch] = 1, R[1, stay] = 2, else 0.
    # gamma = 0.5, repeat = 2 (so gamma^2 = 0.25), policy pi = [switch, stay].
    #   Q(1, stay)   = 2 + 0.5*2 + 0.25*Q(1, stay)          => Q = 3 / 0.75 = 4
    #   Q(0, switch) = 1 + 0.5*0 + 0.25*Q(0, switch)        => Q = 1 / 0.75 = 4/3
    #                  (switch twice lands back in state 0)
    #   Q(0, stay)   = 0 + 0 + 0.25*V(0) = 0.25 * 4/3       =  1/3
    #   Q(1, switch) = 0 + 0.5*1 + 0.25*V(1) = 0.5 + 1      =  1.5
    # With repeat 2 a decision in state 0 always comes back to state 0, so the best V(0) is
    # 4/3, while the ordinary (repeat 1) optimum is 1 + 0.5 * 4 = 3.
    P, R = two_state_mdp()
    q, _ = pruning_policy_evaluation(P, R, np.array([1, 0]), gamma=0.5, repeat=2)
    np.testing.assert_allclose(q, [[1 / 3, 4 / 3], [4.0, 1.5]], atol=1e-9)
    assert pruning_policy_improvement(q).tolist() == [1, 0]
    res = pruning_policy_iteration(P, R, gamma=0.5, repeat=2)
    np.testing.assert_allclose(res.v, [4 / 3, 4.0], atol=1e-9)
    np.testing.assert_allclose(value_iteration(P, R, gamma=0.5).v, [3.0, 4.0], atol=1e-9)


# --------------------------------------------------------------------------- docs worked example
def corridor(n_states: int = 5, goal: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Same builder as in docs/guides/tabular.md (keep in sync)."""
    P = np.zeros((n_states, 3, n_states))
    for s in range(n_states):
        for a, move in enumerate((-1, 0, 1)):
            P[s, a, min(max(s + move, 0), n_states - 1)] = 1.0
    R = np.zeros((n_states, 3))
    R[goal, :] = 1.0
    return P, R


@pytest.mark.parametrize(
    "goal, table",
    [
        (3, ["7.2900", "3.8368", "7.2900", "2.3168"]),
        (4, ["6.5610", "6.5610", "6.5610", "6.5610"]),
    ],
)
def test_guide_corridor_table(goal, table):
    P, R = corridor(goal=goal)
    got = []
    for repeat in (1, 2, 3, 4):
        res = pruning_policy_iteration(P, R, gamma=0.9, repeat=repeat)
        np.testing.assert_allclose(
            res.v, brute_force_best_value(P, R, gamma=0.9, repeat=repeat), atol=1e-8
        )
        got.append(f"{float(res.v[0]):.4f}")
    assert got == table
    if goal == 3:  # closed forms quoted in the guide
        np.testing.assert_allclose(float(table[1]), 0.9**3 / (1 - 0.9**2), atol=5e-5)
        np.testing.assert_allclose(float(table[3]), (0.9**3 + 0.9**5) / (1 - 0.9**8), atol=5e-5)


GUIDE = Path(__file__).resolve().parents[1] / "docs" / "guides" / "tabular.md"


def test_guide_script_output_and_table_match_code():
    text = GUIDE.read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    expected_output = re.search(r"```text\n(.*?)```", text, re.S).group(1)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        exec(compile(code, str(GUIDE), "exec"), {"__name__": "guide"})
    assert buf.getvalue() == expected_output
    rows = re.findall(r"^\| (interior goal|goal at the wall)[^|]*\|(.*)\|$", text, re.M)
    assert len(rows) == 2
    for (_, cells), goal in zip(rows, (3, 4)):
        P, R = corridor(goal=goal)
        want = [float(c) for c in cells.split("|")]
        got = [
            float(pruning_policy_iteration(P, R, gamma=0.9, repeat=i).v[0]) for i in (1, 2, 3, 4)
        ]
        np.testing.assert_allclose(got, want, atol=5e-5)


@pytest.mark.parametrize("seed", range(4))
def test_multiple_repeat_never_better(seed):
    P, R = random_mdp(seed)
    v = {i: pruning_policy_iteration(P, R, gamma=0.9, repeat=i).v for i in (1, 2, 3, 4)}
    for i in (2, 3, 4):
        assert (v[i] <= v[1] + 1e-8).all()
    assert (v[4] <= v[2] + 1e-8).all()


# --------------------------------------------------------------------------- numpy vs torch
def test_torch_and_numpy_agree():
    P, R = random_mdp(5)
    Pt, Rt = torch.from_numpy(P).float(), torch.from_numpy(R).float()
    res_np = pruning_policy_iteration(P, R, gamma=0.9, repeat=2)
    res_t = pruning_policy_iteration(Pt, Rt, gamma=0.9, repeat=2)
    assert isinstance(res_t.v, torch.Tensor) and res_t.v.dtype == torch.float64
    assert isinstance(res_t.policy, torch.Tensor) and res_t.policy.dtype == torch.int64
    assert isinstance(res_np.v, np.ndarray)
    # float32 inputs are upcast: compare against float32-rounded numpy inputs.
    res_np32 = pruning_policy_iteration(
        Pt.double().numpy(), Rt.double().numpy(), gamma=0.9, repeat=2
    )
    np.testing.assert_array_equal(res_t.policy.numpy(), res_np32.policy)
    np.testing.assert_allclose(res_t.q.numpy(), res_np32.q, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res_np32.policy, res_np.policy)

    Pd, Rd = torch.from_numpy(P), torch.from_numpy(R)
    pol = res_np.policy
    q_np, n_np = pruning_policy_evaluation(P, R, pol, gamma=0.9, repeat=3)
    q_t, n_t = pruning_policy_evaluation(Pd, Rd, torch.from_numpy(pol), gamma=0.9, repeat=3)
    assert isinstance(q_t, torch.Tensor) and n_t == n_np
    np.testing.assert_allclose(q_t.numpy(), q_np, rtol=0, atol=1e-12)
    assert pruning_policy_improvement(q_t).tolist() == pruning_policy_improvement(q_np).tolist()
    np.testing.assert_allclose(
        value_iteration(Pd, Rd, gamma=0.9).v.numpy(), value_iteration(P, R, gamma=0.9).v
    )
    np.testing.assert_allclose(
        brute_force_best_value(Pd, Rd, gamma=0.9, repeat=2).numpy(),
        brute_force_best_value(P, R, gamma=0.9, repeat=2),
    )
    r_t, p_t = multi_step_model(Pd, Rd, gamma=0.9, repeat=2)
    r_n, p_n = multi_step_model(P, R, gamma=0.9, repeat=2)
    np.testing.assert_allclose(r_t.numpy(), r_n)
    np.testing.assert_allclose(p_t.numpy(), p_n)


# --------------------------------------------------------------------------- validation
def _bad_p():
    P, R = two_state_mdp()
    wrong_ndim, not_square = P[:, :, 0], np.ones((2, 2, 3)) / 3
    negative = P.copy()
    negative[0, 0] = [1.5, -0.5]
    not_normalised = P.copy()
    not_normalised[1, 1, 0] = 0.9
    with_nan = P.copy()
    with_nan[0, 0, 0] = np.nan
    return [wrong_ndim, not_square, negative, not_normalised, with_nan]


@pytest.mark.parametrize("bad_p", _bad_p())
def test_bad_p(bad_p):
    _, R = two_state_mdp()
    with pytest.raises(ValueError, match=r"\bP\b"):
        pruning_policy_iteration(bad_p, R, gamma=0.9, repeat=2)


def test_bad_p_messages_show_value():
    P, R = two_state_mdp()
    P[1, 1, 0] = 0.9
    with pytest.raises(ValueError, match=r"sum\(P\[1, 1, :\]\) = 0\.9"):
        pruning_policy_evaluation(P, R, np.array([0, 0]), gamma=0.9, repeat=1)
    P[1, 1, 0], P[1, 1, 1] = 1.5, -0.5
    with pytest.raises(ValueError, match=r"P\[1, 1, 1\] = -0\.5"):
        value_iteration(P, R, gamma=0.9)


@pytest.mark.parametrize("bad_r", [np.zeros((2, 3)), np.zeros(2), np.array([[0, np.inf], [0, 0]])])
def test_bad_r(bad_r):
    P, _ = two_state_mdp()
    with pytest.raises(ValueError, match=r"\bR\b"):
        value_iteration(P, bad_r, gamma=0.9)


@pytest.mark.parametrize("gamma", [1.0, -0.1, 1.5, True, "0.9", None])
def test_bad_gamma(gamma):
    P, R = two_state_mdp()
    with pytest.raises(ValueError, match="gamma"):
        pruning_policy_iteration(P, R, gamma=gamma, repeat=1)
    with pytest.raises(ValueError, match="gamma"):
        value_iteration(P, R, gamma=gamma)


@pytest.mark.parametrize("repeat", [0, -1, 1.5, 2.0, True, None])
def test_bad_repeat(repeat):
    P, R = two_state_mdp()
    with pytest.raises(ValueError, match=f"repeat.*{repeat!r}"):
        pruning_policy_evaluation(P, R, np.array([0, 1]), gamma=0.9, repeat=repeat)
    with pytest.raises(ValueError, match="repeat"):
        brute_force_best_value(P, R, gamma=0.9, repeat=repeat)


@pytest.mark.parametrize(
    "policy",
    [
        np.array([0, 2]),
        np.array([-1, 0]),
        np.array([0.0, 1.0]),
        np.array([0, 1, 0]),
        np.array([[0, 1]]),
        np.array([True, False]),
    ],
)
def test_bad_policy(policy):
    P, R = two_state_mdp()
    with pytest.raises(ValueError, match="policy"):
        pruning_policy_evaluation(P, R, policy, gamma=0.9, repeat=2)
    with pytest.raises(ValueError, match="policy"):
        pruning_policy_iteration(P, R, gamma=0.9, repeat=2, policy0=policy)


_POL = np.array([0, 1])
_KW = {"gamma": 0.9, "repeat": 1}


@pytest.mark.parametrize(
    "name, fn, args, kwargs",
    [
        ("tol", pruning_policy_evaluation, (_POL,), {**_KW, "tol": 0.0}),
        ("max_iter", pruning_policy_evaluation, (_POL,), {**_KW, "max_iter": 0}),
        ("q0", pruning_policy_evaluation, (_POL,), {**_KW, "q0": np.zeros((3, 2))}),
        ("tie_tol", pruning_policy_iteration, (), {**_KW, "tie_tol": 1e-12}),
        ("eval_max_iter", pruning_policy_iteration, (), {**_KW, "eval_max_iter": 0}),
        ("max_policies", brute_force_best_value, (), {**_KW, "max_policies": 3}),
    ],
)
def test_bad_misc_arguments(name, fn, args, kwargs):
    P, R = two_state_mdp()
    with pytest.raises(ValueError, match=name):
        fn(P, R, *args, **kwargs)


def test_bad_q_arguments():
    P, R = two_state_mdp()
    with pytest.raises(ValueError, match=r"\bQ\b"):
        pruning_policy_improvement(np.zeros(3))
    with pytest.raises(ValueError, match=r"\bQ\b"):
        pruning_bellman_operator(np.zeros((2, 3)), P, R, _POL, **_KW)
    with pytest.raises(ValueError, match="atol"):
        pruning_policy_improvement(np.zeros((2, 2)), atol=-1.0)


def test_brute_force_guard():
    P, R = random_mdp(0, n_states=11, n_actions=3)  # 3**11 = 177147 > 1e5
    with pytest.raises(ValueError, match=r"3\*\*11 = 177147.*max_policies=100000"):
        brute_force_best_value(P, R, gamma=0.9, repeat=1)


def test_no_warnings_on_default_settings():
    P, R = random_mdp(2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pruning_policy_iteration(P, R, gamma=0.99, repeat=1)
        value_iteration(P, R, gamma=0.99)
