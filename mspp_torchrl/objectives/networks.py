"""Stacked networks: one set of weights per pruning agent, evaluated in one batched call.

Every weight carries a leading agent dim ``n``; a layer is one ``torch.baddbmm`` over all
agents, so imagination runs all agents in a single computation (no Python loop over agents),
and agent k's output depends on agent k's weights alone (gradient isolation by construction).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["StackedMLP", "PruningActors", "PruningValues", "squashed_entropy"]

_HALF_LOG_2PI_E = 0.5 * math.log(2 * math.pi * math.e)
_LOG_2 = math.log(2.0)


def squashed_entropy(loc: torch.Tensor, scale: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """One-sample estimate of the entropy of ``a = tanh(u)``, ``u ~ N(loc, scale^2)``.

    ``H(a) = H(u) + E[log(1 - tanh(u)^2)]`` (change of variables), summed over the action
    dims; ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`` is exact and stays finite
    for saturated ``u``, where ``1 - tanh(u)^2`` underflows. Differentiable in ``loc`` and
    ``scale`` through the reparameterised sample ``u = loc + scale * eps``.

    Args:
        loc: pre-tanh mean ``[..., A]``.
        scale: pre-tanh std ``[..., A]``.
        u: the pre-tanh sample ``[..., A]``.

    Returns:
        ``[...]`` entropy estimates (nats).

    Examples:
        >>> loc, scale = torch.zeros(1), torch.full((1,), 1e-3)
        >>> h = squashed_entropy(loc, scale, loc)  # tiny std at 0: tanh is the identity
        >>> torch.allclose(h, torch.log(scale) + _HALF_LOG_2PI_E)
        True
        >>> bool(squashed_entropy(loc + 20, scale, loc + 20) < -30)  # saturated: finite, very low
        True
    """
    log_det = 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))
    return (torch.log(scale) + _HALF_LOG_2PI_E + log_det).sum(-1)


class StackedMLP(nn.Module):
    """``n`` independent ELU MLPs with stacked weights.

    Args:
        n: number of stacked networks (agents).
        in_features: input width.
        out_features: output width.
        hidden: hidden width.
        layers: number of hidden layers.

    Examples:
        >>> net = StackedMLP(3, 4, 2, hidden=8, layers=2)
        >>> net(torch.zeros(3, 5, 4)).shape   # [n, N, in] -> [n, N, out]
        torch.Size([3, 5, 2])
    """

    def __init__(self, n: int, in_features: int, out_features: int, *, hidden: int, layers: int):
        super().__init__()
        widths = [in_features] + [hidden] * layers + [out_features]
        self.n = n
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for w_in, w_out in zip(widths[:-1], widths[1:]):
            # Same initialisation as nn.Linear, independently for every agent.
            bound = 1.0 / math.sqrt(w_in)
            self.weights.append(nn.Parameter(torch.empty(n, w_in, w_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, w_out).uniform_(-bound, bound)))

    def forward(
        self, x: torch.Tensor, agents: torch.Tensor | slice | None = None, *,
        frozen: bool = False,
    ) -> torch.Tensor:
        """Applies network k to ``x[k]``; ``x`` is ``[n, *batch, in]``.

        Args:
            x: the inputs, ``[n, *batch, in]`` (or ``[m, *batch, in]`` with ``agents``).
            agents: optional subset of m networks: a 1-D index tensor (row j goes through
                network ``agents[j]``) or a ``slice`` of the agent dim (a contiguous range,
                whose weights are views, not copies). The other networks are not computed.
            frozen: use the weights without recording their gradient (gradients still reach
                ``x``), as ``torchrl.objectives.utils.hold_out_net`` does by switching
                ``requires_grad`` off, but without changing the parameters, so that the call
                can sit inside a compiled function.

        A subset gives agent k's outputs of the full call up to float32 rounding, not always
        bit for bit: torch's vectorised ELU computes the last partial vector register of a
        tensor with scalar code, and which entries fall there depends on how many agents share
        the call (bit for bit where each agent's block fills whole registers; see
        ``docs/guides/performance.md``).

        Examples:
            >>> net = StackedMLP(3, 4, 2, hidden=8, layers=1)
            >>> x = torch.randn(3, 5, 4)
            >>> torch.allclose(net(x[1:3], slice(1, 3)), net(x)[1:3], rtol=1e-5, atol=1e-6)
            True
            >>> torch.allclose(net(x[[0, 2]], torch.tensor([0, 2])), net(x)[[0, 2]],
            ...                rtol=1e-5, atol=1e-6)
            True
        """
        m = _agent_count(agents, self.n)
        batch = x.shape[1:-1]
        h = x.reshape(m, -1, x.shape[-1])
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if isinstance(agents, slice):
                w, b = w[agents], b[agents]
            elif agents is not None:
                w, b = w.index_select(0, agents), b.index_select(0, agents)
            if frozen:
                w, b = w.detach(), b.detach()
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = F.elu(h)
        return h.reshape(m, *batch, h.shape[-1])


def _agent_count(agents: slice | torch.Tensor | None, n: int) -> int:
    """How many of ``n`` stacked agents ``agents`` selects (``None``: all of them)."""
    if agents is None:
        return n
    if isinstance(agents, slice):
        return len(range(*agents.indices(n)))
    return agents.numel()


def _per_agent(x: torch.Tensor, n: int, agent_dim: bool) -> torch.Tensor:
    return x if agent_dim else x.unsqueeze(0).expand(n, *x.shape)


class PruningActors(nn.Module):
    """Tanh-Gaussian actors ``q_phi_i(a | s, h)``, one per repeat i (paper Eq. 15, 19).

    Dreamer-v1's parameterisation: pre-tanh mean ``mean_scale * tanh(m / mean_scale)`` and
    std ``softplus(s + softplus^{-1}(init_std)) + min_std``; the action is
    ``tanh(mean + std * noise)`` in [-1, 1].

    Args:
        repeats: the repeat i of each agent, e.g. ``(1, 2, 3, 4)``.
        state_dim: size of the RSSM state.
        belief_dim: size of the RSSM belief.
        action_dim: size of the action.
        hidden: hidden width (200 in the paper, Sec. 4.2).
        layers: number of hidden layers.
        init_std: std of the pre-tanh Gaussian at initialisation.
        min_std: lower bound of the std.
        mean_scale: bound of the pre-tanh mean.

    Examples:
        >>> actors = PruningActors((1, 2), state_dim=3, belief_dim=4, action_dim=2, hidden=8)
        >>> loc, scale = actors(torch.zeros(6, 3), torch.zeros(6, 4))  # shared latents
        >>> loc.shape, bool((scale > 0).all())
        (torch.Size([2, 6, 2]), True)
        >>> action = actors.sample(torch.zeros(6, 3), torch.zeros(6, 4))
        >>> action.shape, bool(action.abs().max() <= 1)
        (torch.Size([2, 6, 2]), True)
    """

    def __init__(
        self,
        repeats: tuple[int, ...],
        *,
        state_dim: int,
        belief_dim: int,
        action_dim: int,
        hidden: int = 200,
        layers: int = 3,
        init_std: float = 5.0,
        min_std: float = 1e-4,
        mean_scale: float = 5.0,
    ):
        super().__init__()
        self.repeats = tuple(int(r) for r in repeats)
        self.n = len(self.repeats)
        self.action_dim = action_dim
        self.net = StackedMLP(
            self.n, state_dim + belief_dim, 2 * action_dim, hidden=hidden, layers=layers
        )
        self.raw_init_std = math.log(math.expm1(init_std))
        self.min_std = min_std
        self.mean_scale = mean_scale

    def forward(
        self,
        state: torch.Tensor,
        belief: torch.Tensor,
        *,
        agent_dim: bool = False,
        agents: torch.Tensor | slice | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh ``(loc, scale)``, each ``[n, *batch, action_dim]``.

        Args:
            state: ``[*batch, state_dim]`` shared by all agents, or ``[n, *batch, state_dim]``
                with ``agent_dim=True``.
            belief: same layout with ``belief_dim``.
            agent_dim: whether the inputs already carry the leading agent dim.
            agents: optional subset of m agents, an index tensor or a ``slice`` (see
                [`StackedMLP.forward`][mspp_torchrl.objectives.StackedMLP.forward]);
                the inputs then carry a leading dim of size m (with ``agent_dim=True``) and
                so do the outputs.
        """
        x = torch.cat([state, belief], dim=-1)
        m = _agent_count(agents, self.n)
        out = self.net(_per_agent(x, m, agent_dim), agents)
        mean, std = out.chunk(2, dim=-1)
        loc = self.mean_scale * torch.tanh(mean / self.mean_scale)
        scale = F.softplus(std + self.raw_init_std) + self.min_std
        return loc, scale

    def sample(
        self,
        state: torch.Tensor,
        belief: torch.Tensor,
        *,
        agent_dim: bool = False,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Reparameterised action ``tanh(loc + scale * noise)``, ``[n, *batch, action_dim]``."""
        loc, scale = self(state, belief, agent_dim=agent_dim)
        if noise is None:
            noise = torch.randn_like(loc)
        return torch.tanh(loc + scale * noise)


class PruningValues(nn.Module):
    """Value networks ``v_psi_i(s, h)``, one per agent (paper Eq. 16), stacked.

    Args:
        n: number of agents.
        state_dim: size of the RSSM state.
        belief_dim: size of the RSSM belief.
        hidden: hidden width.
        layers: number of hidden layers.

    Examples:
        >>> values = PruningValues(2, state_dim=3, belief_dim=4, hidden=8)
        >>> values(torch.zeros(2, 5, 3), torch.zeros(2, 5, 4), agent_dim=True).shape
        torch.Size([2, 5, 1])
    """

    def __init__(self, n: int, *, state_dim: int, belief_dim: int, hidden: int = 200,
                 layers: int = 3):
        super().__init__()
        self.n = n
        self.net = StackedMLP(n, state_dim + belief_dim, 1, hidden=hidden, layers=layers)

    def forward(
        self, state: torch.Tensor, belief: torch.Tensor, *, agent_dim: bool = False,
        frozen: bool = False,
    ) -> torch.Tensor:
        """``[n, *batch, 1]`` values (inputs laid out as in
        [`PruningActors.forward`][mspp_torchrl.objectives.PruningActors.forward]).

        With ``frozen=True`` the value parameters get no gradient (the inputs do), as under
        ``hold_out_net(values)`` (see
        [`StackedMLP.forward`][mspp_torchrl.objectives.StackedMLP.forward]).
        """
        x = torch.cat([state, belief], dim=-1)
        return self.net(_per_agent(x, self.n, agent_dim), frozen=frozen)
