"""Pieces the planners share: the candidate split, the agents' terminal value, eval mode."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import contextmanager

import torch
from torch import nn

__all__ = ["ValueFn", "agents_value_fn", "eval_mode", "resolve_actors", "split_candidates"]

#: A terminal value ``value_fn(state, belief) -> [..., 1]``.
ValueFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def split_candidates(total: int, parts: int) -> list[int]:
    """Splits ``total`` candidates across ``parts`` agents as evenly as possible.

    The first ``total % parts`` agents get one candidate more (Algorithm 1, lines 3-5: J
    candidates shared by the agents of I).

    Args:
        total: number of candidates J.
        parts: number of agents |I|.

    Returns:
        The per-agent counts, summing to ``total``.

    Examples:
        >>> split_candidates(1200, 4)
        [300, 300, 300, 300]
        >>> split_candidates(10, 4)
        [3, 3, 2, 2]
    """
    base, extra = divmod(total, parts)
    return [base + (k < extra) for k in range(parts)]


def agents_value_fn(values: nn.Module, reduce: str = "mean") -> ValueFn:
    """A planner ``value_fn`` from the agents' stacked value networks (a terminal value).

    ``value_fn(state, belief)`` evaluates every agent's ``v_psi_i(s, h)`` and reduces them over
    the agents: ``"mean"`` (the ensemble), ``"max"`` (the most optimistic agent) or ``"min"``.
    With it, ``MSPPPlanner`` scores a candidate by ``sum_t d^t r_t + d^H v(s_H, h_H)`` (a
    bootstrapped H-step return, as TD-MPC does); Algorithm 1 has no terminal value.

    Args:
        values: a [`PruningValues`][mspp_torchrl.objectives.PruningValues] (or a
            ``PruningActorsLoss``, whose ``.values`` is used).
        reduce: ``"mean"``, ``"max"`` or ``"min"`` over the agents.

    Returns:
        The ``value_fn``, mapping ``[*batch, dim]`` latents to ``[*batch, 1]`` values.

    Examples:
        >>> from mspp_torchrl.objectives import PruningValues
        >>> values = PruningValues(3, state_dim=2, belief_dim=4, hidden=8)
        >>> fn = agents_value_fn(values)
        >>> s, h = torch.randn(5, 2), torch.randn(5, 4)
        >>> torch.allclose(fn(s, h), values(s, h).mean(0))
        True
    """
    values = getattr(values, "values", values)
    if not isinstance(values, nn.Module) or not hasattr(values, "n"):
        raise ValueError(
            "values must be a PruningValues (or an object whose .values is one), got "
            f"{type(values).__name__}"
        )
    ops = {"mean": lambda v: v.mean(0), "max": lambda v: v.amax(0), "min": lambda v: v.amin(0)}
    if reduce not in ops:
        raise ValueError(f"reduce must be one of {tuple(ops)}, got {reduce!r}")
    op = ops[reduce]

    def value_fn(state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return op(values(state, belief))

    return value_fn


@contextmanager
def eval_mode(*modules: nn.Module | None):
    """Puts modules in eval mode for the duration of a block and restores their modes.

    Args:
        *modules: modules to switch (``None`` entries are skipped).

    Examples:
        >>> net = nn.Linear(2, 2)
        >>> with eval_mode(net):
        ...     net.training
        False
        >>> net.training
        True
    """
    mods = [m for m in modules if isinstance(m, nn.Module)]
    modes = [m.training for m in mods]
    try:
        for m in mods:
            m.train(False)
        yield
    finally:
        for m, mode in zip(mods, modes):
            m.train(mode)


def resolve_actors(agents) -> nn.Module | None:
    """A ``PruningActors`` (or look-alike), or the ``.actors`` of a loss that holds one.

    Raises:
        ValueError: ``agents`` is neither (the message names its type).

    Examples:
        >>> from types import SimpleNamespace
        >>> from mspp_torchrl.objectives import PruningActors
        >>> actors = PruningActors((1, 2), state_dim=2, belief_dim=4, action_dim=1, hidden=8)
        >>> resolve_actors(SimpleNamespace(actors=actors)) is actors, resolve_actors(None)
        (True, None)
    """
    if agents is None:
        return None
    actors = getattr(agents, "actors", None)
    if isinstance(actors, nn.Module) and hasattr(actors, "n"):
        return actors
    if callable(agents) and hasattr(agents, "n"):
        return agents
    raise ValueError(
        "agents must be a PruningActors (stacked actors with .n), an object whose .actors is "
        f"one, or None; got {type(agents).__name__}"
    )
