"""lambda_return: hand-computed values, Eq. 17 equivalence, limiting cases, TorchRL agreement."""

import pytest
import torch
from torchrl.objectives.value.functional import vec_td_lambda_return_estimate

from mspp_torchrl.functional import lambda_return


def eq17_lambda_return(reward, next_value, gamma, lmbda):
    """Explicit Eq. 17-18: V_lambda(s_t) = lambda^{K-1} V_N^K + (1-lambda) sum lambda^{n-1} V_N^n,
    K = H - t the steps left before the horizon, V_N^n the n-step return bootstrapped with v."""
    horizon = reward.shape[-2]
    out = torch.zeros_like(reward)
    for t in range(horizon):
        steps_left = horizon - t

        def n_step(n, t=t):
            ret = sum(gamma**k * reward[..., t + k, :] for k in range(n))
            return ret + gamma**n * next_value[..., t + n - 1, :]

        total = lmbda ** (steps_left - 1) * n_step(steps_left)
        for n in range(1, steps_left):
            total = total + (1 - lmbda) * lmbda ** (n - 1) * n_step(n)
        out[..., t, :] = total
    return out


def test_hand_computed_three_steps():
    # r = (1, 2, 3), v(s_1..s_3) = (4, 5, 6), gamma = 0.9, lambda = 0.5
    # V_2 = 3 + 0.9 * 6                                  = 8.4
    # V_1 = 2 + 0.9 * (0.5 * 5 + 0.5 * 8.4)              = 8.03
    # V_0 = 1 + 0.9 * (0.5 * 4 + 0.5 * 8.03)             = 6.4135
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[4.0], [5.0], [6.0]])
    out = lambda_return(r, v, gamma=0.9, lmbda=0.5)
    torch.testing.assert_close(out, torch.tensor([[6.4135], [8.03], [8.4]]))


@pytest.mark.parametrize("horizon", [1, 2, 5, 15])
@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.99])
@pytest.mark.parametrize("lmbda", [0.0, 0.3, 0.95, 1.0])
def test_equals_eq17_explicit_sum(horizon, gamma, lmbda):
    g = torch.Generator().manual_seed(horizon)
    r = torch.randn(4, 3, horizon, 1, generator=g, dtype=torch.float64)
    v = torch.randn(4, 3, horizon, 1, generator=g, dtype=torch.float64)
    torch.testing.assert_close(
        lambda_return(r, v, gamma=gamma, lmbda=lmbda), eq17_lambda_return(r, v, gamma, lmbda)
    )


def test_lambda_zero_is_one_step_target():
    r, v = torch.randn(7, 6, 1), torch.randn(7, 6, 1)
    torch.testing.assert_close(lambda_return(r, v, gamma=0.9, lmbda=0.0), r + 0.9 * v)


def test_lambda_one_is_discounted_monte_carlo_plus_bootstrap():
    horizon, gamma = 6, 0.8
    r, v = torch.randn(5, horizon, 1, dtype=torch.float64), torch.randn(5, horizon, 1,
                                                                        dtype=torch.float64)
    out = lambda_return(r, v, gamma=gamma, lmbda=1.0)
    for t in range(horizon):
        expected = sum(gamma ** (k - t) * r[:, k] for k in range(t, horizon))
        expected = expected + gamma ** (horizon - t) * v[:, -1]
        torch.testing.assert_close(out[:, t], expected)


def test_agrees_with_torchrl_vectorised_estimator_given_time_dim():
    r, v = torch.randn(3, 15, 1), torch.randn(3, 15, 1)
    done = torch.zeros(3, 15, 1, dtype=torch.bool)
    ref = vec_td_lambda_return_estimate(0.99, 0.95, v, r, done, done, time_dim=-2)
    torch.testing.assert_close(lambda_return(r, v, gamma=0.99, lmbda=0.95), ref)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(reward=torch.zeros(3, 1), next_value=torch.zeros(4, 1)), "same shape"),
        (dict(reward=torch.zeros(3, 2), next_value=torch.zeros(3, 2)), "feature dim 1"),
        (dict(reward=torch.zeros(3, 1), next_value=torch.zeros(3, 1), gamma=1.5), "gamma"),
        (dict(reward=torch.zeros(3, 1), next_value=torch.zeros(3, 1), lmbda=-0.1), "lmbda"),
    ],
)
def test_bad_input_is_named(kwargs, match):
    kwargs = {"gamma": 0.9, "lmbda": 0.5, **kwargs}
    with pytest.raises(ValueError, match=match):
        lambda_return(**kwargs)
