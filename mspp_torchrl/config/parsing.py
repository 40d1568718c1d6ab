"""Config from the command line, keywords or a dict: presets applied, types checked by OmegaConf.

Every way in ([`parse_overrides`][mspp_torchrl.config.parse_overrides],
[`make_config`][mspp_torchrl.config.make_config],
[`config_from_dict`][mspp_torchrl.config.config_from_dict]) answers an unknown field with the
closest real one and a value of the wrong type with ``<field>=<value>: expected <type>``.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import os
import typing
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from mspp_torchrl.config.fields import (
    DEFAULT_PRESET,
    FIELDS,
    PRESETS,
    RESUMABLE_OVERRIDES,
    TASK_SETTINGS,
    ConfigError,
    TrainConfig,
)

__all__ = ["config_from_dict", "config_to_dict", "default_run_name", "make_config",
           "parse_overrides", "task_settings_note"]

_CONFIG_NAME = "mspp_train"


def _register() -> None:
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=_CONFIG_NAME, node=TrainConfig)


def _fail(name: str, value: Any, why: str) -> ConfigError:
    return ConfigError(f"{name}={value!r}: {why}")


# ---------------------------------------------------------------------------------------------
# Field names and types: the messages of parse_overrides, make_config and config_from_dict
_TYPES = typing.get_type_hints(TrainConfig)
_TYPE_WORDS = {int: ("an integer", "integers"), float: ("a number", "numbers"),
               bool: ("true or false", "booleans"), str: ("a string", "strings")}
_CLI_HINT = " (see mspp-train --help)"
_API_HINT = " (see mspp_torchrl.config.TrainConfig)"


def _expected(tp: Any) -> str:
    """What a value of type ``tp`` looks like, in words: ``int | None`` -> 'an integer or null'."""
    args = typing.get_args(tp)
    if type(None) in args:
        return " or ".join(_expected(a) for a in args if a is not type(None)) + " or null"
    if typing.get_origin(tp) is list and len(args) == 1:
        plural = _TYPE_WORDS.get(args[0], (None, f"{args[0].__name__} values"))[1]
        return f"a list of {plural}" + (", e.g. [1,2]" if args[0] is int else "")
    return _TYPE_WORDS.get(tp, (f"a {getattr(tp, '__name__', tp)}",))[0]


def _unknown(key: str, value: Any, hint: str) -> ConfigError:
    # An unknown key is most often a typo of a real one: name the closest. The cutoff (difflib's
    # default is 0.6) keeps far-fetched guesses out: learning_rate is not training_repeats.
    close = difflib.get_close_matches(key, list(FIELDS), n=1, cutoff=0.7)
    suggestion = f"; did you mean {close[0]}?" if close else ""
    return _fail(key, value, f"unknown field{suggestion}{hint}")


@functools.lru_cache(maxsize=1)
def _schema() -> DictConfig:
    # OmegaConf.merge copies its first argument, so the cached schema is never changed.
    return OmegaConf.structured(TrainConfig)


def _typed(values: dict[str, Any], hint: str) -> dict[str, Any]:
    """``values`` converted to their fields' types by OmegaConf, as Hydra converts overrides.

    Raises ConfigError for the first unknown key (with the closest field name) or the first
    value that does not convert (``<field>=<value>: expected <type>``).
    """
    from omegaconf.errors import InterpolationResolutionError

    for key in values:
        if key not in FIELDS:
            raise _unknown(key, values[key], hint)
    try:
        checked = OmegaConf.to_object(OmegaConf.merge(_schema(), values))
    except Exception as err:
        # OmegaConf's own message ("Value 'abc' of type 'str' could not be converted to
        # Integer full_key: seed object_type=TrainConfig") does not say what is expected: find
        # the value and say it in words.
        for key, value in values.items():
            try:
                OmegaConf.to_object(OmegaConf.merge(_schema(), {key: value}))
            except InterpolationResolutionError as inner:
                raise _fail(key, value, _first_line(inner)) from None
            except Exception:
                raise _fail(key, value, f"expected {_expected(_TYPES[key])}") from None
        raise ConfigError(_first_line(err)) from None
    return {key: getattr(checked, key) for key in values}


def _first_line(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def parse_overrides(argv: list[str]) -> TrainConfig:
    """Builds a config from Hydra command-line overrides (``key=value`` strings).

    The preset named by ``preset=...`` (default ``cpu``) fills every field it lists that is
    not given explicitly; then the overrides are applied by Hydra's ``compose`` on the
    structured [`TrainConfig`][mspp_torchrl.config.TrainConfig] (types are checked by OmegaConf).
    ``resume=RUN_DIR`` reads the run's saved config instead; only `RESUMABLE_OVERRIDES` may change
    with it (other fields may be repeated with their saved values).

    Args:
        argv: the overrides, e.g. ``["env=dmc:cartpole-balance", "preset=debug"]``.

    Returns:
        The (not yet validated) config.

    Raises:
        ConfigError: an unknown key (the message names the closest field), a value of the
            wrong type (``<field>=<value>: expected <type>``), an unknown preset, a malformed
            override, or a resume with overrides it does not allow.

    Examples:
        >>> cfg = parse_overrides(["env=dmc:cartpole-balance", "preset=debug", "batch_size=4"])
        >>> cfg.env, cfg.preset, cfg.batch_size, cfg.seq_len == PRESETS["debug"]["seq_len"]
        ('dmc:cartpole-balance', 'debug', 4, True)
        >>> parse_overrides(["batch_size=4", "preset=debug"]).batch_size  # explicit wins
        4
        >>> parse_overrides(["nope=1"])
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: nope='1': unknown field (see mspp-train --help)
        >>> parse_overrides(["batchsize=3"])  # doctest: +NORMALIZE_WHITESPACE
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: batchsize='3': unknown field; did you mean batch_size?
        (see mspp-train --help)
        >>> parse_overrides(["seed=abc"])
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: seed='abc': expected an integer
    """
    from hydra import compose, initialize
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    explicit: dict[str, Any] = {}
    for item in argv:
        try:
            override = parser.parse_override(item)
        except Exception as err:  # Hydra's grammar errors
            key = item.split("=", 1)[0]
            why = _first_line(err)
            raise ConfigError(f"{key}: cannot parse override {item!r}: {why}") from None
        key = override.key_or_group
        if key not in FIELDS:
            value = item.split("=", 1)[1] if "=" in item else None
            raise _unknown(key, value, _CLI_HINT)
        if override.is_sweep_override():
            raise _fail(key, item.split("=", 1)[1], "sweeps are not supported")
        explicit[key] = override.value()
    # Checked here, not left to compose: its error says only "Error merging override seed=abc".
    explicit = _typed(explicit, _CLI_HINT)

    if explicit.get("resume") is not None:
        return _resume_config(explicit)

    _register()
    GlobalHydra.instance().clear()
    try:
        with initialize(version_base=None, config_path=None):
            composed = compose(config_name=_CONFIG_NAME, overrides=list(argv))
    except Exception as err:  # type errors, missing values
        raise ConfigError(_first_line(err)) from None
    finally:
        GlobalHydra.instance().clear()
    cfg = OmegaConf.to_object(composed)
    return _apply_preset(cfg, explicit.keys())


def _apply_preset(cfg: TrainConfig, explicit) -> TrainConfig:
    preset = cfg.preset
    if preset not in PRESETS:
        raise _fail("preset", preset, f"unknown preset; choose one of {', '.join(PRESETS)}")
    # The preset, then its per-task values for this env; explicit fields win over both. An
    # entry's budget counts agent steps of its frame skip: it goes where that frame skip goes.
    task = dict(TASK_SETTINGS.get(preset, {}).get(cfg.env, {}))
    if "frame_skip" in explicit:
        task.pop("total_env_steps", None)
    values = {**PRESETS[preset], **task}
    values = {k: v for k, v in values.items() if k not in explicit}
    values = {k: list(v) if isinstance(v, (list, tuple)) else v for k, v in values.items()}
    return dataclasses.replace(cfg, **values)


def _resume_config(explicit: dict[str, Any]) -> TrainConfig:
    run_dir = Path(str(explicit["resume"]))
    path = run_dir / "config.json"
    if not path.is_file():
        raise _fail("resume", str(run_dir), "no config.json there: not a run directory")
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise _fail("resume", str(run_dir), f"unreadable config.json: {_first_line(err)}") from None
    if not isinstance(saved, dict):
        raise _fail("resume", str(run_dir), f"config.json is not a JSON object (it holds a "
                    f"{type(saved).__name__}): not a config written by mspp-train")
    # Overrides that repeat the saved value are harmless; any other change is refused.
    extra = sorted(
        k for k in set(explicit) - {"resume", *RESUMABLE_OVERRIDES}
        if explicit[k] != saved.get(k)
    )
    if extra:
        raise _fail(
            extra[0], explicit[extra[0]],
            f"cannot be changed when resuming (allowed: {', '.join(RESUMABLE_OVERRIDES)})",
        )
    saved["stop_after_episodes"] = None  # a debugging stop applies to one session only
    saved.setdefault("cross_episodes", False)  # older runs: replays without stream ids
    saved.update({k: v for k, v in explicit.items() if k != "resume"})
    saved["resume"] = str(run_dir)
    return config_from_dict(saved)


def make_config(preset: str = DEFAULT_PRESET, **overrides: Any) -> TrainConfig:
    """A config from a preset and keyword overrides (the Python twin of the command line).

    Args:
        preset: ``"paper"``, ``"cpu"`` (the default) or ``"debug"``.
        **overrides: field values; they win over the preset. Each is converted to its field's
            type as on the command line (OmegaConf's rules: ``"3"`` -> ``3`` for an integer).

    Returns:
        The (not yet validated) config.

    Raises:
        ConfigError: an unknown preset or field (the message names the closest field), or a
            value of the wrong type.

    Examples:
        >>> cfg = make_config("debug", algo="planet", seed=3)
        >>> cfg.algo, cfg.seed, cfg.from_pixels, cfg.top_k
        ('planet', 3, False, 4)
        >>> make_config("paper").from_pixels
        True
        >>> make_config("debug", top_k="many")
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: top_k='many': expected an integer
        >>> make_config("debug", topk=8)  # doctest: +NORMALIZE_WHITESPACE
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: topk=8: unknown field; did you mean top_k?
        (see mspp_torchrl.config.TrainConfig)
    """
    typed = _typed({"preset": preset, **overrides}, _API_HINT)
    cfg = dataclasses.replace(TrainConfig(preset=typed.pop("preset")), **typed)
    return _apply_preset(cfg, typed.keys())


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The config as a plain dict (JSON/YAML-ready).

    Examples:
        >>> config_to_dict(make_config("debug"))["batch_size"]
        8
    """
    return dataclasses.asdict(cfg)


def config_from_dict(values: dict[str, Any] | DictConfig) -> TrainConfig:
    """A config from a (possibly partial) dict, type-checked by OmegaConf.

    The dict's ``preset`` (default ``cpu``, `DEFAULT_PRESET`) supplies every field the dict does
    not give, exactly as [`make_config`][mspp_torchrl.config.make_config] does;
    [`config_to_dict`][mspp_torchrl.config.config_to_dict] output round-trips.

    Examples:
        >>> cfg = make_config("debug", seed=7)
        >>> config_from_dict(config_to_dict(cfg)) == cfg
        True
        >>> config_from_dict({"preset": "debug", "seed": 3}) == make_config("debug", seed=3)
        True
        >>> config_from_dict({"repeats": [1, "two"]})
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: repeats=[1, 'two']: expected a list of integers, e.g. [1,2]
    """
    if isinstance(values, DictConfig):
        values = OmegaConf.to_container(values, resolve=True)
    values = dict(values)
    preset = values.pop("preset", DEFAULT_PRESET)
    return make_config(preset, **values)


def default_run_name(cfg: TrainConfig, now: str) -> str:
    """``<env>_<algo>_seed<seed>_<now>`` with the env's ``:`` replaced by ``-``.

    Examples:
        >>> default_run_name(make_config("debug"), "20250101-120000")
        'dmc-cartpole-balance_mspp_seed0_20250101-120000'
    """
    env = cfg.env.replace(":", "-").replace(os.sep, "-")
    return f"{env}_{cfg.algo}_seed{cfg.seed}_{now}"



def task_settings_note(cfg: TrainConfig) -> str | None:
    """One line naming the preset's task settings (`TASK_SETTINGS`) that ``cfg`` runs with, or
    None where it has no entry or departs from it (``mspp-train`` prints it at the start, so
    that a run at another frame skip than the preset's says why).

    Examples:
        >>> task_settings_note(make_config("cpu", env="gym:HalfCheetah-v5"))
        "the cpu preset's task settings for gym:HalfCheetah-v5: frame_skip=4 total_env_steps=25000"
        >>> task_settings_note(make_config("cpu", env="gym:HalfCheetah-v5", frame_skip=8)) is None
        True
        >>> task_settings_note(make_config("cpu")) is None
        True
    """
    task = TASK_SETTINGS.get(cfg.preset, {}).get(cfg.env, {})
    if not task or any(getattr(cfg, name) != value for name, value in task.items()):
        return None
    values = " ".join(f"{name}={value}" for name, value in task.items())
    return f"the {cfg.preset} preset's task settings for {cfg.env}: {values}"
