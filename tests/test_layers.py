"""The package's import layering: no import cycle, and no module imports a higher layer.

Every ``import`` and ``from ... import`` of every module of ``mspp_torchrl`` is read with
``ast`` (module level, function level and ``TYPE_CHECKING`` blocks alike: an import that runs
late is still a dependency). ``from mspp_torchrl import envs`` is an import of the submodule
``mspp_torchrl.envs``; ``import mspp_torchrl`` (or a name taken from the root) is an import of
the package root. The parent packages Python initialises on the way to a submodule are not
counted (every module would import the root otherwise).

``LAYERS`` below is the one layer table; ``CONTRIBUTING.md`` ("Layers") shows the same table
and ``test_contributing_draws_the_same_layer_table`` keeps the two equal.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "mspp_torchrl"

#: Lowest first. A module may import modules of its own layer or of lower layers, never of a
#: higher one; each entry is a top-level module or subpackage of ``mspp_torchrl`` (a
#: subpackage's modules share its layer), ``mspp_torchrl`` itself being the package root.
LAYERS: list[tuple[str, ...]] = [
    ("rng", "version", "arguments", "functional", "precision", "console", "schedule", "transforms",
     "tabular"),
    ("envs", "replay", "reporting"),
    ("world_model",),
    ("objectives",),
    ("planners",),
    ("policy",),
    ("episodes", "collect", "checkpoint"),
    ("config",),
    ("runs",),
    ("diagnostics",),
    ("evaluate", "session", "collection", "acting"),
    ("pipeline",),
    ("demo", "plotting", "mspp_torchrl"),
]


def _modules() -> dict[str, Path]:
    mods = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _resolve(name: str) -> str:
    """The module of ``MODULES`` that a dotted name (module or module.attribute) lives in."""
    while name not in MODULES:
        name = name.rpartition(".")[0]
    return name


def _imports(module: str) -> set[str]:
    """The package modules that ``module`` imports, anywhere in its file."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(_resolve(a.name) for a in node.names
                         if a.name.split(".")[0] == "mspp_torchrl")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source.split(".")[0] != "mspp_torchrl":
                continue
            for alias in node.names:  # ``from pkg import submodule`` imports the submodule
                full = f"{source}.{alias.name}"
                found.add(full if full in MODULES else _resolve(source))
    found.discard(module)
    return found


GRAPH = {module: _imports(module) for module in MODULES}


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


LAYER_OF = {unit: i for i, units in enumerate(LAYERS) for unit in units}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component with more than one module (Tarjan)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_parser_sees_module_and_function_level_imports():
    # envs.factory imports envs.base at module level; checkpoint imports envs inside functions.
    assert "mspp_torchrl.envs.base" in GRAPH["mspp_torchrl.envs.factory"]
    assert "mspp_torchrl.envs" in GRAPH["mspp_torchrl.checkpoint"]
    assert "mspp_torchrl.rng" in GRAPH["mspp_torchrl.checkpoint"]
    # ``from mspp_torchrl.envs import make_env`` is an import of the package envs itself.
    assert "mspp_torchrl.envs" in GRAPH["mspp_torchrl.diagnostics.reference"]
    # The cycle finder finds a planted cycle.
    planted = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(planted) == [["a", "b", "c"]]


def test_every_module_has_a_layer():
    missing = sorted({_unit(m) for m in MODULES} - set(LAYER_OF))
    assert not missing, f"place these modules in LAYERS (and CONTRIBUTING.md): {missing}"
    unknown = sorted(set(LAYER_OF) - {_unit(m) for m in MODULES})
    assert not unknown, f"LAYERS names modules that do not exist: {unknown}"


def test_no_import_cycle():
    cycles = _cycles(GRAPH)
    assert not cycles, f"import cycles among mspp_torchrl modules: {cycles}"


def test_no_module_imports_a_higher_layer():
    upward = sorted(
        (m, t) for m, targets in GRAPH.items() for t in targets
        if LAYER_OF[_unit(t)] > LAYER_OF[_unit(m)]
    )
    lines = [f"{m} (layer {LAYER_OF[_unit(m)]}) imports {t} (layer {LAYER_OF[_unit(t)]})"
             for m, t in upward]
    assert not upward, "imports of a higher layer:\n" + "\n".join(lines)


def test_contributing_draws_the_same_layer_table():
    text = (ROOT / "CONTRIBUTING.md").read_text()
    section = text.split("\n## Layers\n", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| (\d+) \| ([^|]+) \|", section, flags=re.M)
    assert [int(i) for i, _ in rows] == list(range(len(rows)))
    drawn = [tuple(re.findall(r"`([\w.]+)`", names)) for _, names in rows]
    assert drawn == LAYERS
