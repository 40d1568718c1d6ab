"""Small networks of the world model: MLP encoder/decoder for state observations, reward and
continuation heads.

Pixel observations use TorchRL's own `ObsEncoder` /
`ObsDecoder` (the PlaNet/Dreamer-v1 convolutional pair); state
observations use the MLPs below, which follow the same call signatures so the world model
treats both kinds alike.
"""

from __future__ import annotations

import torch
from torch import nn


def mlp(in_features: int, out_features: int, *, hidden: int, layers: int) -> nn.Sequential:
    """An ELU multilayer perceptron with ``layers`` hidden layers of width ``hidden``.

    Args:
        in_features: input width.
        out_features: output width (the last layer is linear).
        hidden: width of every hidden layer.
        layers: number of hidden layers (0 gives a single linear map).

    Returns:
        The network as an `torch.nn.Sequential`.

    Examples:
        >>> net = mlp(4, 2, hidden=8, layers=2)
        >>> net(torch.zeros(3, 4)).shape
        torch.Size([3, 2])
    """
    widths = [in_features] + [hidden] * layers
    modules: list[nn.Module] = []
    for w_in, w_out in zip(widths[:-1], widths[1:]):
        modules += [nn.Linear(w_in, w_out), nn.ELU()]
    modules.append(nn.Linear(widths[-1], out_features))
    return nn.Sequential(*modules)


class StateEncoder(nn.Module):
    """Encodes a state observation vector into the embedding read by the RSSM posterior.

    Args:
        obs_dim: size of the observation vector.
        embedding_dim: size of the embedding.
        hidden_dim: width of the hidden layers.
        layers: number of hidden layers.

    Examples:
        >>> enc = StateEncoder(5, embedding_dim=16, hidden_dim=32)
        >>> enc(torch.zeros(2, 7, 5)).shape
        torch.Size([2, 7, 16])
    """

    def __init__(self, obs_dim: int, *, embedding_dim: int, hidden_dim: int, layers: int = 2):
        super().__init__()
        self.net = mlp(obs_dim, embedding_dim, hidden=hidden_dim, layers=layers)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.net(observation)


class StateDecoder(nn.Module):
    """Mean of the Gaussian observation model p(o_t | s_t, h_t) for state observations.

    Args:
        state_dim: size of the stochastic state s_t.
        belief_dim: size of the deterministic belief h_t.
        obs_dim: size of the observation vector.
        hidden_dim: width of the hidden layers.
        layers: number of hidden layers.

    Examples:
        >>> dec = StateDecoder(3, 4, obs_dim=5, hidden_dim=8)
        >>> dec(torch.zeros(2, 3), torch.zeros(2, 4)).shape
        torch.Size([2, 5])
    """

    def __init__(
        self, state_dim: int, belief_dim: int, *, obs_dim: int, hidden_dim: int, layers: int = 2
    ):
        super().__init__()
        self.net = mlp(state_dim + belief_dim, obs_dim, hidden=hidden_dim, layers=layers)

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([state, belief], dim=-1))


class _ScalarHead(nn.Module):
    """An MLP of the latent ``[s, h]`` to one number per latent (the reward and continuation
    heads share it)."""

    def __init__(self, state_dim: int, belief_dim: int, *, hidden_dim: int, layers: int = 2):
        super().__init__()
        self.net = mlp(state_dim + belief_dim, 1, hidden=hidden_dim, layers=layers)

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([state, belief], dim=-1))


class RewardHead(_ScalarHead):
    """Mean of the unit-variance Gaussian reward model p(r_t | s_t, h_t) (paper Sec. 3.2).

    Only the mean is ever read (targets, planner scores): sampling a unit-variance head would
    add noise to every imagined return (TorchRL pitfall 2).

    Args:
        state_dim: size of the stochastic state.
        belief_dim: size of the deterministic belief.
        hidden_dim: width of the hidden layers.
        layers: number of hidden layers.

    Examples:
        >>> head = RewardHead(3, 4, hidden_dim=8)
        >>> head(torch.zeros(6, 3), torch.zeros(6, 4)).shape
        torch.Size([6, 1])
    """


class ContinueHead(_ScalarHead):
    """Logit of the Bernoulli continuation model p(c_t = 1 | s_t, h_t) (DreamerV2's discount
    predictor; not in the paper, which has no model of episode ends).

    ``c_t = 0`` marks a terminal latent: the episode ended on the transition into it (its
    reward is still earned, nothing after it is). The planners and the imagined returns weigh
    every later reward by the probability that the imagined episode is still running. The
    arguments are [`RewardHead`][mspp_torchrl.world_model.RewardHead]'s (the same MLP).

    Examples:
        >>> head = ContinueHead(3, 4, hidden_dim=8)
        >>> head(torch.zeros(6, 3), torch.zeros(6, 4)).shape  # logits
        torch.Size([6, 1])
    """
