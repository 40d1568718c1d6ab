"""Tabular pruning policy iteration (MSPP, He et al. 2025, Sec. 3.3.1-3.3.3).

A finite MDP is given by transition probabilities ``P[s, a, s']``, expected rewards ``R[s, a]``
and a discount ``gamma``. A *repeat-i pruning policy* ``pi^i`` (Eq. 2-5) picks a deterministic
action ``pi(s)`` at a decision state and executes it for ``i`` consecutive steps; the next
decision is taken at ``s_{tau+i}``. Its action value (Eq. 6) satisfies

    Q(s, a) = R_i[s, a] + gamma^i * sum_{s'} P_i[s, a, s'] * Q(s', pi(s')),

with the i-step reward ``R_i[s, a] = sum_{z<i} gamma^z (P_a^z R_a)[s]`` and the i-step
transition ``P_i[s, a, :] = (P_a^i)[s, :]`` (``P_a = P[:, a, :]``, ``R_a = R[:, a]``). This is an
ordinary MDP over "macro actions" with discount ``gamma^i``, so evaluation (Lemma 1),
improvement (Lemma 2) and their alternation (Theorem 1) behave exactly as in the paper.

All functions accept numpy arrays or torch tensors, compute in float64 numpy, and return the
kind they were given (torch if any array argument is a tensor, on that tensor's device).
"""

from __future__ import annotations

import itertools
import numbers
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

__all__ = [
    "PolicyIterationStep",
    "PruningPolicyIterationResult",
    "ValueIterationResult",
    "brute_force_best_value",
    "multi_step_model",
    "pruning_bellman_operator",
    "pruning_policy_evaluation",
    "pruning_policy_improvement",
    "pruning_policy_iteration",
    "value_iteration",
]

_ROW_SUM_ATOL = 1e-6


# --------------------------------------------------------------------------- validation / io
def _torch_like(*xs: Any) -> torch.Tensor | None:
    return next((x for x in xs if isinstance(x, torch.Tensor)), None)


def _out(x: np.ndarray, like: torch.Tensor | None) -> Any:
    return x if like is None else torch.from_numpy(np.ascontiguousarray(x)).to(like.device)


def _as_float(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must contain only finite values")
    return arr


def _check_mdp(P: Any, R: Any) -> tuple[np.ndarray, np.ndarray]:
    p, r = _as_float(P, "P"), _as_float(R, "R")
    if p.ndim != 3 or p.shape[0] != p.shape[2] or 0 in p.shape:
        raise ValueError(f"P must have shape [S, A, S] with S, A >= 1, got {tuple(p.shape)}")
    if r.shape != p.shape[:2]:
        raise ValueError(f"R must have shape [S, A] = {list(p.shape[:2])}, got {tuple(r.shape)}")
    if (p < 0).any():
        s, a, t = np.argwhere(p < 0)[0]
        raise ValueError(f"P must be non-negative, got P[{s}, {a}, {t}] = {p[s, a, t]}")
    sums = p.sum(axis=2)
    bad = np.abs(sums - 1.0) > _ROW_SUM_ATOL
    if bad.any():
        s, a = np.argwhere(bad)[0]
        raise ValueError(
            f"P rows must sum to 1 (tolerance {_ROW_SUM_ATOL}), got sum(P[{s}, {a}, :]) = "
            f"{sums[s, a]}"
        )
    return p, r


def _check_gamma(gamma: Any) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, numbers.Real) or not 0 <= gamma < 1:
        raise ValueError(f"gamma must be a real number with 0 <= gamma < 1, got {gamma!r}")
    return float(gamma)


def _check_int(value: Any, name: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _check_tol(tol: Any, name: str = "tol") -> float:
    if isinstance(tol, bool) or not isinstance(tol, numbers.Real) or not tol > 0:
        raise ValueError(f"{name} must be a positive real number, got {tol!r}")
    return float(tol)


def _check_policy(policy: Any, n_states: int, n_actions: int) -> np.ndarray:
    if isinstance(policy, torch.Tensor):
        policy = policy.detach().cpu().numpy()
    pol = np.asarray(policy)
    if pol.dtype == bool or not np.issubdtype(pol.dtype, np.integer):
        raise ValueError(f"policy must be an integer array, got dtype {pol.dtype}")
    if pol.shape != (n_states,):
        raise ValueError(f"policy must have shape [S] = [{n_states}], got {tuple(pol.shape)}")
    if ((pol < 0) | (pol >= n_actions)).any():
        s = int(np.argmax((pol < 0) | (pol >= n_actions)))
        raise ValueError(f"policy[{s}] = {pol[s]} is not an action in [0, {n_actions})")
    return pol.astype(np.int64)


def _check_q(q: Any, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    arr = _as_float(q, name)
    if arr.ndim != 2 or (shape is not None and arr.shape != shape):
        want = "[S, A]" if shape is None else f"[S, A] = {list(shape)}"
        raise ValueError(f"{name} must have shape {want}, got {tuple(arr.shape)}")
    return arr


# --------------------------------------------------------------------------- core (numpy)
def _model(p: np.ndarray, r: np.ndarray, gamma: float, repeat: int) -> tuple[np.ndarray, ...]:
    # R_i[s, a] = sum_{z<i} gamma^z (P_a^z R_a)[s]  and  P_i[s, a, :] = (P_a^i)[s, :]  (Eq. 6).
    p_a = p.transpose(1, 0, 2)  # [A, S, S]
    power = np.broadcast_to(np.eye(p.shape[0]), p_a.shape).copy()  # P_a^0
    r_i = np.zeros(r.T.shape)  # [A, S]
    for z in range(repeat):
        r_i += gamma**z * np.einsum("ast,ta->as", power, r)
        power = power @ p_a
    return r_i.T.copy(), power.transpose(1, 0, 2).copy()


def _backup(r_i: np.ndarray, p_i: np.ndarray, c: float, v: np.ndarray) -> np.ndarray:
    # T Q(s, a) = R_i[s, a] + gamma^i E_{s' ~ P_i}[V(s')]  (Eq. 7, with V(s') = Q(s', pi(s'))).
    return r_i + c * (p_i @ v)


def _evaluate(r_i, p_i, c, pol, tol, max_iter, q):
    idx = np.arange(pol.shape[0])
    for n in range(1, max_iter + 1):
        q_new = _backup(r_i, p_i, c, q[idx, pol])  # Q_{n+1} = T^{pi^i} Q_n  (Eq. 8)
        delta = np.abs(q_new - q).max()
        q = q_new
        # Eq. 9: ||Q_{n+1} - Q^pi|| <= c ||Q_n - Q^pi||, hence
        # ||Q_{n+1} - Q^pi|| <= c / (1 - c) * ||Q_{n+1} - Q_n||; stop once that bound is <= tol.
        if c * delta <= tol * (1.0 - c):
            return q, n, True
    return q, max_iter, False


def _greedy(q: np.ndarray, atol: float = 0.0) -> np.ndarray:
    # Eq. 10: argmax over actions; the lowest index among actions within atol of the max wins.
    return np.argmax(q >= q.max(axis=1, keepdims=True) - atol, axis=1).astype(np.int64)


# --------------------------------------------------------------------------- public API
def multi_step_model(P: Any, R: Any, *, gamma: float, repeat: int) -> tuple[Any, Any]:
    """Build the i-step reward and transition of repeating each action ``repeat`` times (Eq. 6).

    Args:
        P: Transition probabilities, shape ``[S, A, S]``.
        R: Expected one-step rewards, shape ``[S, A]``.
        gamma: Discount factor, ``0 <= gamma < 1``.
        repeat: Number ``i >= 1`` of consecutive repetitions of the action.

    Returns:
        ``(R_i, P_i)`` with ``R_i[s, a] = sum_{z<i} gamma^z (P_a^z R_a)[s]`` (shape ``[S, A]``)
        and ``P_i[s, a, :] = (P_a^i)[s, :]`` (shape ``[S, A, S]``).

    Raises:
        ValueError: If an argument has the wrong shape or value.

    Examples:
        >>> import numpy as np
        >>> P = np.zeros((2, 2, 2)); P[0, 0, 0] = P[1, 0, 1] = P[0, 1, 1] = P[1, 1, 0] = 1.0
        >>> R = np.array([[0.0, 1.0], [2.0, 0.0]])
        >>> r2, p2 = multi_step_model(P, R, gamma=0.5, repeat=2)
        >>> r2.tolist(), p2[:, 1, :].tolist()  # "switch" twice returns to the start
        ([[0.0, 1.0], [3.0, 0.5]], [[1.0, 0.0], [0.0, 1.0]])
    """
    p, r = _check_mdp(P, R)
    r_i, p_i = _model(p, r, _check_gamma(gamma), _check_int(repeat, "repeat"))
    like = _torch_like(P, R)
    return _out(r_i, like), _out(p_i, like)


def pruning_bellman_operator(
    Q: Any, P: Any, R: Any, policy: Any, *, gamma: float, repeat: int
) -> Any:
    """Apply the extended Bellman backup ``T^{pi^i}`` (Eq. 7) once.

    Args:
        Q: Current action values ``Q_n``, shape ``[S, A]``.
        P: Transition probabilities, shape ``[S, A, S]``.
        R: Expected one-step rewards, shape ``[S, A]``.
        policy: Deterministic policy, integer array of shape ``[S]``.
        gamma: Discount factor, ``0 <= gamma < 1``.
        repeat: Number ``i >= 1`` of consecutive repetitions of the action.

    Returns:
        ``Q_{n+1} = R_i + gamma^i P_i Q_n(., pi(.))`` (Eq. 8), shape ``[S, A]``.

    Raises:
        ValueError: If an argument has the wrong shape or value.

    Examples:
        >>> import numpy as np
        >>> P = np.zeros((2, 2, 2)); P[0, 0, 0] = P[1, 0, 1] = P[0, 1, 1] = P[1, 1, 0] = 1.0
        >>> R = np.array([[0.0, 1.0], [2.0, 0.0]])
        >>> Q1 = pruning_bellman_operator(np.zeros((2, 2)), P, R, np.array([1, 0]),
        ...                               gamma=0.5, repeat=2)
        >>> Q1.tolist()  # from Q_0 = 0 one sweep gives the i-step reward R_i
        [[0.0, 1.0], [3.0, 0.5]]
    """
    p, r = _check_mdp(P, R)
    gamma, repeat = _check_gamma(gamma), _check_int(repeat, "repeat")
    q = _check_q(Q, "Q", r.shape)
    pol = _check_policy(policy, *r.shape)
    r_i, p_i = _model(p, r, gamma, repeat)
    q_new = _backup(r_i, p_i, gamma**repeat, q[np.arange(r.shape[0]), pol])
    return _out(q_new, _torch_like(Q, P, R))


def pruning_policy_evaluation(
    P: Any,
    R: Any,
    policy: Any,
    *,
    gamma: float,
    repeat: int,
    tol: float = 1e-10,
    max_iter: int = 100_000,
    q0: Any = None,
) -> tuple[Any, int]:
    """Evaluate a repeat-i pruning policy by iterating ``T^{pi^i}`` (Eq. 7-8, Lemma 1).

    ``Q[s, a]`` is the value of taking ``a`` for ``repeat`` consecutive steps from ``s`` and then
    following ``policy`` with the same repeat (Eq. 6). Iteration stops once the contraction
    bound of Eq. 9 guarantees ``max |Q - Q^pi| <= tol``.

    Args:
        P: Transition probabilities, shape ``[S, A, S]``.
        R: Expected one-step rewards, shape ``[S, A]``.
        policy: Deterministic policy, integer array of shape ``[S]``.
        gamma: Discount factor, ``0 <= gamma < 1``.
        repeat: Number ``i >= 1`` of consecutive repetitions of each chosen action.
        tol: Target sup-norm error with respect to the true ``Q^{pi^i}``.
        max_iter: Maximum number of sweeps.
        q0: Initial ``Q_0`` of shape ``[S, A]`` (default zeros).

    Returns:
        ``(Q, iterations)``: the action values, shape ``[S, A]``, and the number of sweeps.

    Raises:
        ValueError: If an argument has the wrong shape or value.

    Warns:
        RuntimeWarning: If ``max_iter`` sweeps did not reach ``tol``.

    Examples:
        >>> import numpy as np
        >>> P = np.zeros((2, 2, 2)); P[0, 0, 0] = P[1, 0, 1] = P[0, 1, 1] = P[1, 1, 0] = 1.0
        >>> R = np.array([[0.0, 1.0], [2.0, 0.0]])
        >>> Q, n = pruning_policy_evaluation(P, R, np.array([1, 0]), gamma=0.5, repeat=2)
        >>> np.round(Q, 4).tolist()
        [[0.3333, 1.3333], [4.0, 1.5]]
    """
    p, r = _check_mdp(P, R)
    gamma, repeat = _check_gamma(gamma), _check_int(repeat, "repeat")
    pol = _check_policy(policy, *r.shape)
    tol, max_iter = _check_tol(tol), _check_int(max_iter, "max_iter")
    q = np.zeros(r.shape) if q0 is None else _check_q(q0, "q0", r.shape)
    r_i, p_i = _model(p, r, gamma, repeat)
    q, n, converged = _evaluate(r_i, p_i, gamma**repeat, pol, tol, max_iter, q)
    if not converged:
        warnings.warn(
            f"pruning_policy_evaluation: tol={tol} not reached in max_iter={max_iter} sweeps",
            RuntimeWarning,
            stacklevel=2,
        )
    return _out(q, _torch_like(P, R, policy, q0)), n


def pruning_policy_improvement(Q: Any, *, atol: float = 0.0) -> Any:
    """Greedy pruning policy improvement (Eq. 10, Lemma 2).

    Args:
        Q: Action values ``Q^{pi_old^i}``, shape ``[S, A]``.
        atol: Actions within ``atol`` of the row maximum count as tied; ties go to the lowest
            action index. ``0`` means exact ties only.

    Returns:
        The deterministic greedy policy, integer array of shape ``[S]``.

    Raises:
        ValueError: If ``Q`` is not a finite 2-D array or ``atol`` is negative.

    Examples:
        >>> import numpy as np
        >>> pruning_policy_improvement(np.array([[0.3, 1.3], [4.0, 1.5], [2.0, 2.0]])).tolist()
        [1, 0, 0]
    """
    q = _check_q(Q, "Q")
    if isinstance(atol, bool) or not isinstance(atol, numbers.Real) or not atol >= 0:
        raise ValueError(f"atol must be a real number >= 0, got {atol!r}")
    return _out(_greedy(q, float(atol)), _torch_like(Q))


@dataclass(frozen=True)
class PolicyIterationStep:
    """One evaluated policy in
    [`pruning_policy_iteration`][mspp_torchrl.tabular.pruning_policy_iteration]'s history.

    Attributes:
        policy: The policy ``pi_n^i`` that was evaluated, shape ``[S]``.
        v: Its decision-state values ``V(s) = Q(s, pi(s))``, shape ``[S]``.
        evaluation_iterations: Number of ``T^{pi^i}`` sweeps used to evaluate it.
    """

    policy: Any
    v: Any
    evaluation_iterations: int


@dataclass(frozen=True)
class PruningPolicyIterationResult:
    """Result of [`pruning_policy_iteration`][mspp_torchrl.tabular.pruning_policy_iteration].

    Attributes:
        policy: Stable (optimal) repeat-i policy, shape ``[S]``.
        q: Its action values ``Q^{pi_*^i}``, shape ``[S, A]``.
        v: Its values ``V(s) = Q(s, pi(s))`` at decision states, shape ``[S]``.
        history: One [`PolicyIterationStep`][mspp_torchrl.tabular.PolicyIterationStep] per evaluated
            policy, last one is ``policy``.
        iterations: Number of evaluate/improve rounds (``len(history)``).
    """

    policy: Any
    q: Any
    v: Any
    history: list[PolicyIterationStep] = field(repr=False)
    iterations: int


@dataclass(frozen=True)
class ValueIterationResult:
    """Result of [`value_iteration`][mspp_torchrl.tabular.value_iteration].

    Attributes:
        policy: Greedy policy of the final ``q``, shape ``[S]``.
        q: Optimal action values, shape ``[S, A]``.
        v: Optimal values, shape ``[S]``.
        iterations: Number of Bellman optimality sweeps.
    """

    policy: Any
    q: Any
    v: Any
    iterations: int


def pruning_policy_iteration(
    P: Any,
    R: Any,
    *,
    gamma: float,
    repeat: int,
    policy0: Any = None,
    tol: float = 1e-10,
    tie_tol: float = 1e-8,
    max_iter: int = 1_000,
    eval_max_iter: int = 100_000,
) -> PruningPolicyIterationResult:
    """Pruning policy iteration (Theorem 1): alternate Eq. 7-8 evaluation and Eq. 10 improvement.

    Starting from ``policy0`` (default: action 0 everywhere), each round evaluates the policy
    (warm-started from the previous ``Q``) and replaces it by the greedy one until it no longer
    changes. The result is optimal among deterministic repeat-i policies, state by state.

    Args:
        P: Transition probabilities, shape ``[S, A, S]``.
        R: Expected one-step rewards, shape ``[S, A]``.
        gamma: Discount factor, ``0 <= gamma < 1``.
        repeat: Number ``i >= 1`` of consecutive repetitions of each chosen action.
        policy0: Initial policy, integer array of shape ``[S]``.
        tol: Sup-norm accuracy of each policy evaluation.
        tie_tol: Actions whose values differ by at most this are treated as tied in the
            improvement step (lowest index wins), so evaluation round-off cannot make the
            policy flip between equally good actions. Must exceed ``tol``.
        max_iter: Maximum number of evaluate/improve rounds.
        eval_max_iter: Maximum number of sweeps per evaluation.

    Returns:
        A [`PruningPolicyIterationResult`][mspp_torchrl.tabular.PruningPolicyIterationResult].

    Raises:
        ValueError: If an argument has the wrong shape or value.
        RuntimeError: If the policy is not stable after ``max_iter`` rounds.

    Examples:
        >>> import numpy as np
        >>> P = np.zeros((2, 2, 2)); P[0, 0, 0] = P[1, 0, 1] = P[0, 1, 1] = P[1, 1, 0] = 1.0
        >>> R = np.array([[0.0, 1.0], [2.0, 0.0]])
        >>> res = pruning_policy_iteration(P, R, gamma=0.5, repeat=2)
        >>> res.policy.tolist(), np.round(res.v, 4).tolist(), res.iterations
        ([1, 0], [1.3333, 4.0], 2)
    """
    p, r = _check_mdp(P, R)
    gamma, repeat = _check_gamma(gamma), _check_int(repeat, "repeat")
    tol, tie_tol = _check_tol(tol), _check_tol(tie_tol, "tie_tol")
    if tie_tol <= tol:
        raise ValueError(f"tie_tol must be larger than tol={tol}, got {tie_tol!r}")
    max_iter = _check_int(max_iter, "max_iter")
    eval_max_iter = _check_int(eval_max_iter, "eval_max_iter")
    pol = np.zeros(r.shape[0], np.int64) if policy0 is None else _check_policy(policy0, *r.shape)
    like = _torch_like(P, R, policy0)
    r_i, p_i = _model(p, r, gamma, repeat)
    idx, q, history = np.arange(r.shape[0]), np.zeros(r.shape), []
    for _ in range(max_iter):
        q, n, converged = _evaluate(r_i, p_i, gamma**repeat, pol, tol, eval_max_iter, q)
        if not converged:
            warnings.warn(
                f"pruning_policy_iteration: evaluation did not reach tol={tol} in "
                f"eval_max_iter={eval_max_iter} sweeps",
                RuntimeWarning,
                stacklevel=2,
            )
        history.append(PolicyIterationStep(_out(pol, like), _out(q[idx, pol], like), n))
        new_pol = _greedy(q, tie_tol)  # Eq. 10 / Lemma 2
        if np.array_equal(new_pol, pol):  # stable policy => optimal (Theorem 1, Eq. 13-14)
            return PruningPolicyIterationResult(
                _out(pol, like), _out(q, like), _out(q[idx, pol], like), history, len(history)
            )
        pol = new_pol
    raise RuntimeError(f"pruning_policy_iteration: policy not stable after max_iter={max_iter}")


def value_iteration(
    P: Any,
    R: Any,
    *,
    gamma: float,
    repeat: int = 1,
    tol: float = 1e-10,
    max_iter: int = 100_000,
) -> ValueIterationResult:
    """Value iteration ``V <- max_a [R_i + gamma^i P_i V]``; ``repeat=1`` is the ordinary one.

    Args:
        P: Transition probabilities, shape ``[S, A, S]``.
        R: Expected one-step rewards, shape ``[S, A]``.
        gamma: Discount factor, ``0 <= gamma < 1``.
        repeat: Number ``i >= 1`` of repetitions per decision (default 1: ordinary MDP).
        tol: Target sup-norm error of ``V`` (stopping rule as in Eq. 9).
        max_iter: Maximum number of sweeps.

    Returns:
        A [`ValueIterationResult`][mspp_torchrl.tabular.ValueIterationResult] with the optimal
        ``q``, ``v`` and greedy ``policy``.

    Raises:
        ValueError: If an argument has the wrong shape or value.

    Warns:
        RuntimeWarning: If ``max_iter`` sweeps did not reach ``tol``.

    Examples:
        >>> import numpy as np
        >>> P = np.zeros((2, 2, 2)); P[0, 0, 0] = P[1, 0, 1] = P[0, 1, 1] = P[1, 1, 0] = 1.0
        >>> R = np.array([[0.0, 1.0], [2.0, 0.0]])
        >>> res = value_iteration(P, R, gamma=0.5)
        >>> res.policy.tolist(), np.round(res.v, 4).tolist()
        ([1, 0], [3.0, 4.0])
    """
    p, r = _check_mdp(P, R)
    gamma, repeat = _check_gamma(gamma), _check_int(repeat, "repeat")
    tol, max_iter = _check_tol(tol), _check_int(max_iter, "max_iter")
    r_i, p_i = _model(p, r, gamma, repeat)
    c, v, n, converged = gamma**repeat, np.zeros(r.shape[0]), 0, False
    while not converged and n < max_iter:
        n += 1
        v_new = _backup(r_i, p_i, c, v).max(axis=1)  # Bellman optimality backup
        converged = c * np.abs(v_new - v).max() <= tol * (1.0 - c)  # same bound as Eq. 9
        v = v_new
    if not converged:
        warnings.warn(
            f"value_iteration: tol={tol} not reached in max_iter={max_iter} sweeps",
            RuntimeWarning,
            stacklevel=2,
        )
    q = _backup(r_i, p_i, c, v)
    like = _torch_like(P, R)
    return ValueIterationResult(_out(_greedy(q), like), _out(q, like), _out(v, like), n)


def brute_force_best_value(
    P: Any, R: Any, *, gamma: float, repeat: int, max_policies: int = 100_000
) -> Any:
    """Elementwise-best ``V`` over all ``A**S`` deterministic repeat-i policies.

    Each policy is evaluated exactly by solving ``(I - gamma^i P_pi) V = R_pi`` with the
    i-step model of Eq. 6. Meant as a reference for tests and documentation.

    Args:
        P: Transition probabilities, shape ``[S, A, S]``.
        R: Expected one-step rewards, shape ``[S, A]``.
        gamma: Discount factor, ``0 <= gamma < 1``.
        repeat: Number ``i >= 1`` of consecutive repetitions of each chosen action.
        max_policies: Refuse to enumerate more than this many policies.

    Returns:
        ``V_best[s] = max_pi V^{pi^i}(s)``, shape ``[S]``.

    Raises:
        ValueError: If an argument has the wrong shape or value, or ``A**S > max_policies``.

    Examples:
        >>> import numpy as np
        >>> P = np.zeros((2, 2, 2)); P[0, 0, 0] = P[1, 0, 1] = P[0, 1, 1] = P[1, 1, 0] = 1.0
        >>> R = np.array([[0.0, 1.0], [2.0, 0.0]])
        >>> np.round(brute_force_best_value(P, R, gamma=0.5, repeat=2), 4).tolist()
        [1.3333, 4.0]
    """
    p, r = _check_mdp(P, R)
    gamma, repeat = _check_gamma(gamma), _check_int(repeat, "repeat")
    max_policies = _check_int(max_policies, "max_policies")
    n_states, n_actions = r.shape
    if n_actions**n_states > max_policies:
        raise ValueError(
            f"brute_force_best_value would enumerate A**S = {n_actions}**{n_states} = "
            f"{n_actions**n_states} policies, more than max_policies={max_policies}"
        )
    r_i, p_i = _model(p, r, gamma, repeat)
    c, idx, eye = gamma**repeat, np.arange(n_states), np.eye(n_states)
    best = np.full(n_states, -np.inf)
    policies = itertools.product(range(n_actions), repeat=n_states)
    while chunk := list(itertools.islice(policies, 4096)):
        pols = np.array(chunk)  # [N, S]
        v = np.linalg.solve(eye - c * p_i[idx, pols], r_i[idx, pols][..., None])[..., 0]
        best = np.maximum(best, v.max(axis=0))
    return _out(best, _torch_like(P, R))
