"""Pure tensor maths used by the losses and planners."""

from __future__ import annotations

import torch

__all__ = ["lambda_return"]


def lambda_return(
    reward: torch.Tensor,
    next_value: torch.Tensor,
    *,
    gamma: float,
    lmbda: float,
    continuation: torch.Tensor | None = None,
) -> torch.Tensor:
    """TD(lambda) targets ``V_lambda`` of paper Eq. 17-18 over a finite imagined horizon.

    TorchRL's time convention: time is dim -2 and the feature dim -1 has size 1;
    ``reward[..., t, :]`` is ``r_t``, the reward of the transition ``s_t -> s_{t+1}``, and
    ``next_value[..., t, :]`` is ``v(s_{t+1})``. The recursion

    ``V_t = r_t + gamma * ((1 - lmbda) * v(s_{t+1}) + lmbda * V_{t+1})``, with
    ``V_{T} = v(s_T)`` (bootstrap at the horizon),

    equals Eq. 17, ``lmbda^{H-1} V_N^H + (1 - lmbda) sum_{n<H} lmbda^{n-1} V_N^n``, where
    ``V_N^n`` is the n-step return of Eq. 18 truncated at the horizon.

    Args:
        reward: ``[..., T, 1]`` rewards.
        next_value: ``[..., T, 1]`` values of the next states.
        gamma: discount factor in [0, 1].
        lmbda: lambda in [0, 1]; 0 gives one-step targets, 1 the discounted sum of rewards
            plus the discounted bootstrap value.
        continuation: optional ``[..., T, 1]`` probabilities ``c(s_{t+1})`` that the episode
            goes on after ``s_{t+1}`` (a world model's continuation head; DreamerV2): the
            discount of step t becomes ``gamma * c(s_{t+1})``, so nothing after a terminal
            latent counts. ``None`` is ``c = 1`` (the paper's Eq. 17-18).

    Returns:
        ``[..., T, 1]`` targets, ``V_lambda(s_t)`` at index t.

    Raises:
        ValueError: if the shapes differ, the trailing dim is not 1, or gamma / lmbda lie
            outside [0, 1].

    Examples:
        >>> r = torch.tensor([[1.0], [2.0]])
        >>> v = torch.tensor([[10.0], [20.0]])
        >>> lambda_return(r, v, gamma=0.5, lmbda=0.5)  # V_1 = 2 + 10; V_0 = 1 + 0.5 (5 + 6)
        tensor([[ 6.5000],
                [12.0000]])
        >>> c = torch.tensor([[0.0], [1.0]])  # the episode ends at s_1: V_0 = r_0
        >>> lambda_return(r, v, gamma=0.5, lmbda=0.5, continuation=c)
        tensor([[ 1.],
                [12.]])
    """
    if reward.shape != next_value.shape:
        raise ValueError(
            f"reward and next_value must have the same shape, got {tuple(reward.shape)} and "
            f"{tuple(next_value.shape)}"
        )
    if reward.ndim < 2 or reward.shape[-1] != 1:
        raise ValueError(
            f"reward must be [..., T, 1] (time dim -2, feature dim 1), got {tuple(reward.shape)}"
        )
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must lie in [0, 1], got {gamma!r}")
    if not 0.0 <= lmbda <= 1.0:
        raise ValueError(f"lmbda must lie in [0, 1], got {lmbda!r}")
    horizon = reward.shape[-2]
    if continuation is not None and continuation.shape != reward.shape:
        raise ValueError(
            f"continuation must have the shape of reward {tuple(reward.shape)}, got "
            f"{tuple(continuation.shape)}"
        )
    # The discount of every step: gamma, or gamma * c(s_{t+1}) per step with continuations.
    discount = gamma if continuation is None else gamma * continuation
    # Fold the (1 - lambda) bootstrap of every step in first: one fused op over the horizon.
    blended = reward + discount * (1.0 - lmbda) * next_value
    targets = []
    last = next_value[..., -1, :]
    for t in reversed(range(horizon)):
        d = discount if continuation is None else discount[..., t, :]
        if t == horizon - 1:
            last = reward[..., t, :] + d * last
        else:
            last = blended[..., t, :] + d * lmbda * last
        targets.append(last)
    return torch.stack(targets[::-1], dim=-2)
