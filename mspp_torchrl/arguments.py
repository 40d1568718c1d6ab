"""Argument checks shared by the components' ``check_arguments`` methods.

Every component that takes numeric settings
([`WorldModelLoss`][mspp_torchrl.world_model.WorldModelLoss],
[`PruningActorsLoss`][mspp_torchrl.objectives.PruningActorsLoss], the planner) checks them in one
static ``check_arguments(**kwargs)`` that its ``__init__`` calls, and raises a ``ValueError``
whose message starts with ``<argument>=<value!r>: <why>``.
[`validate_config`][mspp_torchrl.config.validate_config] calls the same methods with the
config's values and renames the argument to the config field (see
[`COMPONENT_ARGUMENTS`][mspp_torchrl.config.COMPONENT_ARGUMENTS]), so each bound is written once.
"""

from __future__ import annotations

import inspect
import math
import numbers
from collections.abc import Callable
from typing import Any

__all__ = ["argument_error", "check_int", "check_number", "with_defaults"]

Bound = float | tuple[str, float]


def argument_error(name: str, value: Any, why: str) -> ValueError:
    """The ``ValueError`` of a bad argument: ``<name>=<value!r>: <why>``.

    Examples:
        >>> argument_error("top_k", 1, "must be an integer >= 2")
        ValueError('top_k=1: must be an integer >= 2')
    """
    return ValueError(f"{name}={value!r}: {why}")


def check_int(name: str, value: Any, minimum: int) -> None:
    """Checks that ``value`` is an integer (not a bool) ``>= minimum``.

    Examples:
        >>> check_int("horizon", 3, 1)
        >>> check_int("horizon", 0, 1)
        Traceback (most recent call last):
        ...
        ValueError: horizon=0: must be an integer >= 1
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise argument_error(name, value, f"must be an integer >= {minimum}")


def _text(bound: Bound) -> str:
    return f"{bound[0]}={bound[1]}" if isinstance(bound, tuple) else f"{bound}"


def _value(bound: Bound) -> float:
    return bound[1] if isinstance(bound, tuple) else bound


def check_number(
    name: str,
    value: Any,
    *,
    above: Bound | None = None,
    at_least: Bound | None = None,
    below: Bound | None = None,
    at_most: Bound | None = None,
    optional: bool = False,
) -> None:
    """Checks that ``value`` is a finite real number (not a bool) within the given bounds.

    Args:
        name: the argument's name in the message.
        value: the value to check.
        above: exclusive lower bound; a ``(name, value)`` pair names another argument.
        at_least: inclusive lower bound.
        below: exclusive upper bound.
        at_most: inclusive upper bound.
        optional: ``None`` is accepted too (the message says so).

    Raises:
        ValueError: ``<name>=<value!r>: must ...`` (e.g. ``must lie in (0, 1]``,
            ``must be a finite number >= 0``).

    Examples:
        >>> check_number("gamma", 0.99, at_least=0, at_most=1)
        >>> check_number("min_std", 2.0, at_least=0, below=("init_std", 1.0))
        Traceback (most recent call last):
        ...
        ValueError: min_std=2.0: must lie in [0, init_std=1.0)
        >>> check_number("kl_balance", 1.0, above=0, below=1, optional=True)
        Traceback (most recent call last):
        ...
        ValueError: kl_balance=1.0: must be None or lie in (0, 1)
        >>> check_number("free_nats", "x", at_least=0)
        Traceback (most recent call last):
        ...
        ValueError: free_nats='x': must be a finite number >= 0
    """
    if optional and value is None:
        return
    low = (above, "(", ">") if above is not None else (at_least, "[", ">=")
    high = (below, ")", "<") if below is not None else (at_most, "]", "<=")
    if low[0] is not None and high[0] is not None:
        why = f"lie in {low[1]}{_text(low[0])}, {_text(high[0])}{high[1]}"
    elif low[0] is not None:
        why = f"be a finite number {low[2]} {_text(low[0])}"
    elif high[0] is not None:
        why = f"be a finite number {high[2]} {_text(high[0])}"
    else:
        why = "be a finite number"
    why = ("must be None or " if optional else "must ") + why
    ok = (not isinstance(value, bool) and isinstance(value, numbers.Real)
          and math.isfinite(value))
    if ok and low[0] is not None:
        ok = value > _value(low[0]) if above is not None else value >= _value(low[0])
    if ok and high[0] is not None:
        ok = value < _value(high[0]) if below is not None else value <= _value(high[0])
    if not ok:
        raise argument_error(name, value, why)


def with_defaults(function: Callable[..., Any], given: dict[str, Any]) -> dict[str, Any]:
    """``given`` completed with the defaults of ``function``'s keyword arguments.

    The component's ``__init__`` holds each default once; ``check_arguments(**given)`` checks
    a partial set of arguments against the others' defaults.

    Raises:
        TypeError: a name ``function`` has no defaulted argument for.

    Examples:
        >>> def f(x, *, a=1, b=2): ...
        >>> with_defaults(f, {"b": 5})
        {'a': 1, 'b': 5}
    """
    defaults = {name: p.default for name, p in inspect.signature(function).parameters.items()
                if p.default is not inspect.Parameter.empty}
    unknown = sorted(set(given) - set(defaults))
    if unknown:
        raise TypeError(f"{getattr(function, '__qualname__', function)}: unexpected "
                        f"argument(s) {', '.join(unknown)}")
    return {**defaults, **given}
