"""Which config field becomes which argument of which component, written once.

[`COMPONENT_ARGUMENTS`][mspp_torchrl.config.COMPONENT_ARGUMENTS] is the one table of the names:
[`component_kwargs`][mspp_torchrl.config.component_kwargs] reads a component's keyword arguments
from a config with it (``runs.build_run`` builds the components from them), and
[`validate_config`][mspp_torchrl.config.validate_config] calls each component's
``check_arguments`` with them, turning the component's ``ValueError``
(``<argument>=<value>: <why>``) into a [`ConfigError`][mspp_torchrl.config.ConfigError] that names
the config field (``cem_min_std=-1.0: ...``), so each bound is checked once, in the component.
"""

from __future__ import annotations

import inspect
import re
from collections.abc import Callable
from typing import Any

from mspp_torchrl.config.fields import ConfigError, TrainConfig

__all__ = ["COMPONENT_ARGUMENTS", "check_components", "component_kwargs"]

COMPONENT_ARGUMENTS: dict[str, dict[str, tuple[str, ...]]] = {
    # mspp_torchrl.world_model.RSSMWorldModel
    "world_model": {
        "state_dim": ("state_dim",), "belief_dim": ("belief_dim",),
        "hidden_dim": ("hidden_dim",), "embedding_dim": ("embedding_dim",),
        "continue_head": ("continue_head",),
    },
    # mspp_torchrl.world_model.WorldModelLoss
    "world_model_loss": {
        "free_nats": ("free_nats",), "kl_balance": ("kl_balance",),
        "reco_scale": ("reco_scale",), "reward_scale": ("reward_scale",),
    },
    # mspp_torchrl.objectives.PruningActorsLoss
    "agents": {
        "repeats": ("repeats",),
        "imagination_horizon": ("horizon",),
        "gamma": ("gamma",),
        "lmbda": ("lmbda",),
        "actor_hidden": ("actor_hidden", "value_hidden"),  # one width for both networks
        "actor_init_std": ("init_std",),
        "actor_min_std": ("min_std",),
        "actor_mean_scale": ("mean_scale",),
        "actor_entropy": ("entropy_coef",),
        "return_norm": ("return_norm",),
    },
    # mspp_torchrl.planners.MSPPPlanner
    "planner": {
        "planning_horizon": ("planning_horizon",),
        "optim_steps": ("optim_steps",),
        "num_candidates": ("num_candidates",),
        "top_k": ("top_k",),
        "exploration_noise": ("exploration_noise",),
        "cem_min_std": ("min_std",),
        "planning_discount": ("discount",),
        "cem_smoothing": ("smoothing",),
        "planner_proposals": ("proposal",),
        "planner_sample_prior": ("sample_prior",),
    },
}
"""For each component, config field -> the constructor argument(s) it becomes.

Only what passes straight from the config (renamed or not) is here; what ``build_run`` derives
is not: the ``algo`` (which decides the components, and the agents' ``repeats`` for
``dreamer``), ``precision`` (resolved per device), ``compile`` and the planner's value
function. ``frame_skip`` (the env's action repeat), ``repeats`` (the agents' I) and
``training_repeats`` (G, actor-critic updates per update step, read by the training loop) are
three different things; ``actor_hidden`` sizes both the actor and the value networks.
"""


def _table(component: str) -> dict[str, tuple[str, ...]]:
    if component not in COMPONENT_ARGUMENTS:
        raise ValueError(f"component={component!r}: choose one of "
                         f"{', '.join(COMPONENT_ARGUMENTS)}")
    return COMPONENT_ARGUMENTS[component]


def component_kwargs(cfg: TrainConfig, component: str) -> dict[str, Any]:
    """The keyword arguments of ``component`` read from ``cfg`` (see `COMPONENT_ARGUMENTS`).

    Args:
        cfg: the config.
        component: ``"world_model"``, ``"world_model_loss"``, ``"agents"`` or ``"planner"``.

    Returns:
        Argument name -> value (lists copied, so the component cannot change the config).

    Raises:
        ValueError: an unknown component.

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> kw = component_kwargs(make_config("debug"), "agents")
        >>> kw["horizon"], kw["actor_hidden"], kw["value_hidden"], kw["repeats"]
        (5, 32, 32, [1, 2, 3, 4])
        >>> component_kwargs(make_config("cpu"), "planner")["proposal"]
        'rollout'
    """
    kwargs: dict[str, Any] = {}
    for name, arguments in _table(component).items():
        value = getattr(cfg, name)
        for argument in arguments:
            kwargs[argument] = list(value) if isinstance(value, list) else value
    return kwargs


def _accepted(check: Callable[..., Any], kwargs: dict[str, Any]) -> dict[str, Any]:
    """The part of ``kwargs`` that ``check`` takes (all of it when it takes ``**kwargs``)."""
    params = inspect.signature(check).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return kwargs
    names = {p.name for p in params}
    return {k: v for k, v in kwargs.items() if k in names}


def _checkers() -> dict[str, Callable[..., None]]:
    from mspp_torchrl.objectives import PruningActorsLoss
    from mspp_torchrl.planners import MSPPPlanner
    from mspp_torchrl.world_model import WorldModelLoss

    return {"world_model_loss": WorldModelLoss.check_arguments,
            "agents": PruningActorsLoss.check_arguments,
            "planner": MSPPPlanner.check_arguments}


def _field_error(cfg: TrainConfig, component: str, kwargs: dict[str, Any],
                 err: ValueError) -> ConfigError:
    """The component's ``<argument>=<value>: <why>`` as ``<field>=<value>: <why>``, every
    argument named in ``why`` renamed to its field as well."""
    text = " ".join(str(err).split())
    fields = {argument: name for name, arguments in _table(component).items()
              for argument in arguments}
    match = re.match(r"(\w+)=", text)
    argument = match.group(1) if match else None
    if argument not in fields:  # not an argument the config sets: say which component
        return ConfigError(f"{component}: {text}")
    prefix = f"{argument}={kwargs[argument]!r}: "
    why = text[len(prefix):] if text.startswith(prefix) else text.split(": ", 1)[-1]
    renamed = {a: f for a, f in fields.items() if a != f}
    if renamed:
        pattern = r"\b(" + "|".join(map(re.escape, renamed)) + r")\b"
        why = re.sub(pattern, lambda m: renamed[m.group(1)], why)
    field = fields[argument]
    return ConfigError(f"{field}={getattr(cfg, field)!r}: {why}")


def check_components(cfg: TrainConfig) -> None:
    """Checks the config's values with each component's own ``check_arguments``.

    Raises:
        ConfigError: ``<field>=<value>: <why>`` (the component's reason, its argument names
            replaced by the config fields).

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> check_components(make_config("debug"))
        >>> check_components(make_config("debug", actor_init_std=1.0, actor_min_std=2.0))
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: actor_min_std=2.0: must lie in [0, actor_init_std=1.0)
    """
    for component, check in _checkers().items():
        kwargs = component_kwargs(cfg, component)
        try:
            check(**_accepted(check, kwargs))
        except ValueError as err:
            raise _field_error(cfg, component, kwargs, err) from None
