"""Training configuration: a Hydra structured config, three presets, validation.

[`TrainConfig`][mspp_torchrl.config.TrainConfig] is a dataclass registered in Hydra's
``ConfigStore`` (as TorchRL's own example scripts register theirs). Command lines are Hydra
overrides::

    mspp-train env=dmc:cartpole-balance algo=dreamer seed=3 preset=cpu total_env_steps=20000

``env=dmc:cartpole-balance`` needs no quoting: ``:`` and ``-`` are legal in an unquoted
Hydra value. A preset (``paper``, ``cpu``, ``debug``; `PRESETS`) sets the fields it holds,
then its per-task values for the env (`TASK_SETTINGS`: the ``cpu`` preset's frame skip 4 on
HalfCheetah and Ant); every field given explicitly on the command line (or as a keyword of
[`make_config`][mspp_torchrl.config.make_config]) wins over the preset, wherever it appears on the
line. Without ``preset=`` the ``cpu`` preset runs, and the dataclass defaults (what
``mspp-train --help`` shows) are its values.

[`validate_config`][mspp_torchrl.config.validate_config] checks every field before any work starts
and raises [`ConfigError`][mspp_torchrl.config.ConfigError] whose one-line message starts with
``<field>=<value>``; the console script prints it and exits with status 2. The components check
their own arguments (``check_arguments``); the config renames them to its fields with the one
table [`COMPONENT_ARGUMENTS`][mspp_torchrl.config.COMPONENT_ARGUMENTS]. The same one-line form
holds for a value of the wrong type (``seed='abc': expected an integer``) and an unknown field,
which is answered with the closest real one
(``batchsize='3': unknown field; did you mean batch_size?``), on the command line, in
[`make_config`][mspp_torchrl.config.make_config] and in
[`config_from_dict`][mspp_torchrl.config.config_from_dict].

The package's modules: ``fields`` (the dataclass, its fields with their preset values and
``PRESETS``), ``parsing`` (command line, keywords, dicts), ``components`` (the table of
component arguments), ``validation`` and ``text`` (``--help`` and the docs table).
"""

from mspp_torchrl.config.components import (
    COMPONENT_ARGUMENTS,
    check_components,
    component_kwargs,
)
from mspp_torchrl.config.fields import (
    ALGOS,
    COLLECTORS,
    DEFAULT_PRESET,
    FIELDS,
    LOGGERS,
    PLANNER_VALUES,
    PRECISION_CHOICES,
    PRESETS,
    RESUMABLE_OVERRIDES,
    TASK_SETTINGS,
    ConfigError,
    TrainConfig,
)
from mspp_torchrl.config.parsing import (
    config_from_dict,
    config_to_dict,
    default_run_name,
    make_config,
    parse_overrides,
    task_settings_note,
)
from mspp_torchrl.config.text import fields_markdown, help_text
from mspp_torchrl.config.validation import validate_config

__all__ = [
    "ALGOS",
    "COLLECTORS",
    "COMPONENT_ARGUMENTS",
    "DEFAULT_PRESET",
    "FIELDS",
    "LOGGERS",
    "PLANNER_VALUES",
    "PRECISION_CHOICES",
    "PRESETS",
    "ConfigError",
    "TrainConfig",
    "RESUMABLE_OVERRIDES",
    "TASK_SETTINGS",
    "check_components",
    "component_kwargs",
    "config_from_dict",
    "default_run_name",
    "fields_markdown",
    "help_text",
    "config_to_dict",
    "make_config",
    "parse_overrides",
    "task_settings_note",
    "validate_config",
]
