"""The ``mspp-train --help`` text and the field table of ``docs/guides/presets.md``."""

from __future__ import annotations

import dataclasses
from typing import Any

from mspp_torchrl.config.fields import DEFAULT_PRESET, PRESETS, TrainConfig

__all__ = ["fields_markdown", "help_text"]



def _cell(value: Any) -> str:
    if value is None:
        return "`None`"
    if isinstance(value, list):
        return "`[" + ",".join(str(v) for v in value) + "]`"
    return f"`{value}`"


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def _other_presets(f: dataclasses.Field) -> dict[str, Any]:
    """The field's value in each preset but the default one, where it differs from the default
    (empty for a field no preset sets)."""
    values = f.metadata.get("presets", {})
    return {p: v for p, v in values.items() if p != DEFAULT_PRESET and v != _default(f)}


def fields_markdown() -> str:
    """The "Every field" table of ``docs/guides/presets.md`` (a test keeps the page equal).

    Columns: the field, its default (the value a run without overrides gets: the default
    preset's, ``cpu``), the values of the other presets where they differ (empty: the same as
    the default) and the help text.

    Examples:
        >>> fields_markdown().splitlines()[0]
        '| field | default (`cpu`) | `paper` | `debug` | meaning |'
    """
    import html

    others = [p for p in PRESETS if p != DEFAULT_PRESET]
    head = " | ".join(f"`{p}`" for p in others)
    lines = [f"| field | default (`{DEFAULT_PRESET}`) | {head} | meaning |",
             "| --- | --- | " + "--- | " * len(others) + "--- |"]
    for f in dataclasses.fields(TrainConfig):
        differ = _other_presets(f)
        cells = " | ".join(_cell(differ[p]) if p in differ else "" for p in others)
        meaning = html.escape(f.metadata["help"], quote=False).replace("|", "\\|")
        lines.append(f"| `{f.name}` | {_cell(_default(f))} | {cells} | {meaning} |")
    return "\n".join(lines)


def help_text() -> str:
    """The ``mspp-train --help`` text: usage, presets and every field with its help.

    Each field is shown with the value a run without overrides gets (the default preset,
    ``cpu``), then, in brackets, the other presets' values where they differ.

    Examples:
        >>> text = help_text()
        >>> [line for line in text.splitlines() if line.startswith("  batch_size=")]
        ['  batch_size=16 [paper: 50, debug: 8]: B: sequences per update batch.']
    """
    lines = [
        "usage: mspp-train [key=value ...]   (Hydra overrides; e.g. env=dmc:cartpole-balance "
        "algo=dreamer seed=3 preset=cpu total_env_steps=20000)",
        "       mspp-train resume=RUN_DIR [total_env_steps=N]",
        "       mspp-train [key=value ...] --print-config   (or --cfg job): print the resolved "
        "config (preset and overrides applied, validated) as YAML and exit; nothing is run",
        f"presets: {', '.join(PRESETS)} (a preset sets defaults; explicit overrides win)",
        f"fields (key=what runs without overrides, i.e. preset={DEFAULT_PRESET} "
        "[the other presets' values where they differ]):",
    ]
    for f in dataclasses.fields(TrainConfig):
        differ = _other_presets(f)
        extra = (" [" + ", ".join(f"{p}: {v!r}" for p, v in differ.items()) + "]"
                 if differ else "")
        lines.append(f"  {f.name}={_default(f)!r}{extra}: {f.metadata['help']}")
    return "\n".join(lines)
