"""[`validate_config`][mspp_torchrl.config.validate_config]: every field checked before any work.

The components check their own arguments (``check_arguments``, called through
[`check_components`][mspp_torchrl.config.check_components]); this module checks what only the
config knows: the env, the algorithm, the preset, the device, the logger, the collector, the
sizes and rates no component takes (from the fields' ``at_least`` / ``positive`` metadata) and
the bounds between fields of different components.
"""

from __future__ import annotations

import math
import numbers
import typing
from typing import Any

from mspp_torchrl.config.components import check_components
from mspp_torchrl.config.fields import (
    ALGOS,
    COLLECTORS,
    FIELDS,
    LOGGERS,
    PLANNER_VALUES,
    PRECISION_CHOICES,
    PRESETS,
    TrainConfig,
)
from mspp_torchrl.config.parsing import _fail, _first_line

__all__ = ["validate_config"]

_TYPES = typing.get_type_hints(TrainConfig)


# ---------------------------------------------------------------------------------------------
# Validation
def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _positive_int(cfg: TrainConfig, name: str, minimum: int = 1) -> None:
    value = getattr(cfg, name)
    if not _is_int(value) or value < minimum:
        raise _fail(name, value, f"must be an integer >= {minimum}")


def _positive_float(cfg: TrainConfig, name: str, *, allow_zero: bool = False) -> None:
    value = getattr(cfg, name)
    ok = isinstance(value, numbers.Real) and math.isfinite(value) and (
        value >= 0 if allow_zero else value > 0
    )
    if not ok:
        raise _fail(name, value, "must be a finite number " + (">= 0" if allow_zero else "> 0"))


def _check_field_bounds(cfg: TrainConfig) -> None:
    """The bounds declared on the fields (``at_least``, ``positive``): what no component takes."""
    for name, f in FIELDS.items():
        value = getattr(cfg, name)
        if f.metadata["at_least"] is not None:
            optional = type(None) in typing.get_args(_TYPES[name])
            if not (optional and value is None):
                _positive_int(cfg, name, f.metadata["at_least"])
        if f.metadata["positive"]:
            _positive_float(cfg, name)


def validate_config(cfg: TrainConfig, *, check_env: bool = True) -> None:
    """Checks every field; raises [`ConfigError`][mspp_torchrl.config.ConfigError] naming the first
    bad one.

    Checked: ``env`` (builds it once when ``check_env``; ``from_pixels=True`` also renders a
    frame), ``algo``, ``preset``, ``seed``, the sizes, budgets and rates that the fields
    declare (``at_least`` / ``positive`` in their metadata), then every argument of the world
    model loss, the agents and the planner by the component's own ``check_arguments`` (see
    [`check_components`][mspp_torchrl.config.check_components]: ``repeats``,
    ``2 <= top_k <= num_candidates``, ``actor_min_std < actor_init_std``, ``kl_balance``,
    ``planner_proposals``, ...), ``num_candidates >= len(repeats)`` for ``mspp``,
    ``dreamer_repeat`` 1 unless ``algo=dreamer``, ``seq_len``
    at most the episode length and the replay capacity, ``planner_value``, ``device`` (CUDA
    present when asked for), ``precision`` (``auto``, ``fp32`` or ``bf16``; bf16 on CUDA only
    where supported), ``logger`` (its package installed), ``image_size`` 64 for pixels,
    ``collector``, ``num_workers`` and ``envs_per_worker`` (1 each for ``sync``),
    ``overlap_collection`` (``sync`` only), ``ray_address`` (only with ``collector=ray``;
    the ``ray`` package installed).

    Args:
        cfg: the config.
        check_env: build the env to check its name and, for pixels, that it renders.

    Raises:
        ConfigError: with a one-line message ``<field>=<value>: <why>``.

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> validate_config(make_config("debug"), check_env=False)
        >>> validate_config(make_config("debug", top_k=64), check_env=False)
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: top_k=64: must be <= num_candidates (32)
        >>> validate_config(make_config("debug", repeats=[1, 1]), check_env=False)
        ... # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: repeats=[1, 1]: ...duplicates, got (1, 1)
        >>> validate_config(make_config("debug", cem_min_std=-1.0), check_env=False)
        ... # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: cem_min_std=-1.0: must ...>= 0
    """
    if cfg.algo not in ALGOS:
        raise _fail("algo", cfg.algo, f"unknown algorithm; choose one of {', '.join(ALGOS)}")
    if cfg.preset not in PRESETS:
        raise _fail("preset", cfg.preset, f"unknown preset; choose one of {', '.join(PRESETS)}")
    if not isinstance(cfg.env, str) or ":" not in cfg.env:
        raise _fail("env", cfg.env, "expected 'dmc:<domain>-<task>' or 'gym:<EnvId>'")
    if not _is_int(cfg.seed) or not 0 <= cfg.seed < 2**32:
        raise _fail("seed", cfg.seed, "must be an integer in [0, 2**32)")
    _check_field_bounds(cfg)
    check_components(cfg)
    # Bounds between fields of different components.
    if cfg.algo == "mspp" and cfg.num_candidates < len(cfg.repeats):
        raise _fail(
            "num_candidates", cfg.num_candidates,
            f"must be >= the number of agents ({len(cfg.repeats)})",
        )
    if cfg.dreamer_repeat != 1 and cfg.algo != "dreamer":
        raise _fail("dreamer_repeat", cfg.dreamer_repeat,
                    f"only algo='dreamer' has one agent acting alone (algo={cfg.algo!r}; "
                    "MSPP's agents are repeats=[...])")
    if cfg.seq_len > cfg.replay_capacity:
        raise _fail("seq_len", cfg.seq_len, f"must be <= replay_capacity ({cfg.replay_capacity})")
    if cfg.planner_value not in PLANNER_VALUES:
        raise _fail("planner_value", cfg.planner_value,
                    f"choose one of {', '.join(PLANNER_VALUES)}")
    if cfg.planner_value != "none" and cfg.algo != "mspp":
        raise _fail("planner_value", cfg.planner_value,
                    f"needs the agents' value networks of algo='mspp' (algo={cfg.algo!r})")
    if cfg.from_pixels and cfg.image_size != 64:
        raise _fail("image_size", cfg.image_size, "the pixel world model needs 64 (3x64x64)")
    if cfg.logger not in LOGGERS:
        raise _fail("logger", cfg.logger, f"unknown logger; choose one of {', '.join(LOGGERS)}")
    package = {"tensorboard": "tensorboard", "wandb": "wandb"}.get(cfg.logger)
    if package is not None:
        import importlib.util

        if importlib.util.find_spec(package) is None:
            raise _fail("logger", cfg.logger, f"the {package!r} package is not installed "
                        f"(pip install mspp_torchrl[{package}])")
    _check_device(cfg.device)
    _check_precision(cfg)
    _check_collector(cfg)
    if check_env:
        _check_env(cfg)


def _check_collector(cfg: TrainConfig) -> None:
    if cfg.collector not in COLLECTORS:
        raise _fail("collector", cfg.collector,
                    f"unknown collector; choose one of {', '.join(COLLECTORS)}")
    if cfg.collector == "sync":
        for name in ("num_workers", "envs_per_worker"):
            if getattr(cfg, name) != 1:
                raise _fail(name, getattr(cfg, name), "collector='sync' runs one env in the "
                            "training process; use collector=multi or collector=ray")
    if not isinstance(cfg.overlap_collection, bool):
        raise _fail("overlap_collection", cfg.overlap_collection, "expected true or false")
    if cfg.overlap_collection and cfg.collector != "sync":
        raise _fail("overlap_collection", cfg.overlap_collection,
                    f"needs collector='sync' (collector={cfg.collector!r} already acts in "
                    "worker processes)")
    if cfg.ray_address is not None:
        if cfg.collector != "ray":
            raise _fail("ray_address", cfg.ray_address,
                        f"only used with collector='ray' (collector={cfg.collector!r})")
        if not isinstance(cfg.ray_address, str) or not cfg.ray_address.strip():
            raise _fail("ray_address", cfg.ray_address,
                        "expected '<head>:6379', 'ray://<head>:10001', 'auto' or null")
    if cfg.collector == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise _fail("collector", cfg.collector, "the 'ray' package is not installed "
                        "(pip install mspp_torchrl[ray])")


def _check_precision(cfg: TrainConfig) -> None:
    if cfg.precision not in PRECISION_CHOICES:
        raise _fail("precision", cfg.precision, f"choose one of {', '.join(PRECISION_CHOICES)}")
    if not isinstance(cfg.compile, bool):
        raise _fail("compile", cfg.compile, "expected true or false")
    if cfg.precision == "bf16" and cfg.device not in ("auto", "cpu"):
        import torch

        if not torch.cuda.is_bf16_supported():
            raise _fail("precision", cfg.precision,
                        f"device {cfg.device!r} has no bfloat16 support; use fp32")


def _check_device(device: str) -> None:
    import torch

    if device in ("auto", "cpu"):
        return
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise _fail("device", device, "expected 'auto', 'cpu', 'cuda' or 'cuda:<n>'") from None
    if dev.type != "cuda":
        raise _fail("device", device, "expected 'auto', 'cpu', 'cuda' or 'cuda:<n>'")
    if not torch.cuda.is_available():
        raise _fail("device", device, "CUDA is not available on this machine")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise _fail("device", device, f"only {torch.cuda.device_count()} CUDA device(s)")


def _check_env(cfg: TrainConfig) -> None:
    import gc
    import sys
    import warnings

    # Building an env that cannot render makes the GL libraries warn and half-built contexts
    # complain in __del__; keep the one-line message clean by silencing both meanwhile.
    hook = sys.unraisablehook
    sys.unraisablehook = lambda *_: None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _build_envs(cfg)
    finally:
        gc.collect()
        sys.unraisablehook = hook


def _build_envs(cfg: TrainConfig) -> None:
    from mspp_torchrl.envs import episode_limit, make_env

    try:
        env = make_env(cfg.env, from_pixels=False, frame_skip=cfg.frame_skip, seed=0,
                       image_size=cfg.image_size)
    except ValueError as err:
        raise _fail("env", cfg.env, _first_line(err).replace(f"name={cfg.env!r}: ", "")) from None
    try:
        limit = episode_limit(env)
    finally:
        env.close()
    if cfg.seq_len > limit:
        raise _fail("seq_len", cfg.seq_len, f"must be <= the episode length ({limit} steps)")
    if cfg.from_pixels:
        why = None
        try:
            env = make_env(cfg.env, from_pixels=True, frame_skip=cfg.frame_skip, seed=0,
                           image_size=cfg.image_size)
            env.close()
        except Exception as err:
            why = _first_line(err).replace("from_pixels=True: ", "")
        if why is not None:  # raised outside the except block: the failed env can be freed
            raise _fail("from_pixels", True, f"env {cfg.env!r} cannot render: {why}")


