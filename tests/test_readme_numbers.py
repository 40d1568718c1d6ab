"""Every figure README.md quotes for a study is the one in that study's committed table.

README's numbers and the reports under ``results/`` drift apart otherwise (issue 23). The
check reads the figures out of both files; nothing here holds a copy of a number.

Rules, per paragraph of README (paragraphs are separated by blank lines):

* a *source* is named by a path in the text: ``results/<study>/`` (that study's ``table.md``)
  or ``docs/guides/presets.md`` (its ``make demo`` section, for the demo's figures, which no
  study table holds);
* every *figure* (a decimal number such as ``971.3``, optionally with ``± 10.1``) is checked
  against the latest source named before it in its paragraph. A figure with no source before
  it fails, so a number quoted in README that is in no table fails too;
* against a table, ``a ± b`` must be one of its cells, and a bare ``a`` a cell or the mean of
  a ``mean ± std`` cell; against the demo section, the figure must occur in its text;
* ``N seeds`` after a study source must be the number of seeds in that table's per-seed rows.

Section and equation numbers (``Sec. 3.2``) and versions (``2.13.0``) are not figures.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: A figure: a decimal number, not part of a longer dotted number, optionally ``± std``.
FIGURE = re.compile(r"(?<![\w.])(\d+\.\d+)(?:\s*±\s*(\d+\.\d+))?(?!\.?\d)")
#: A path naming a source: a study's results folder or the presets guide.
SOURCE = re.compile(r"(?<![\w/.-])(results/([\w-]+)/|docs/guides/presets\.md)")
SEEDS = re.compile(r"\b(\d+) seeds\b")
#: Words that make the number after them a section / equation / algorithm number.
NOT_A_FIGURE = re.compile(r"(Sec|Eq|Alg|Fig|Table)\.?\s*$")
CELL = re.compile(r"^(\d+\.\d+)(?: ± (\d+\.\d+))?$")
DEMO_HEADING = "## `make demo`"


@dataclass
class Source:
    """What one source allows: whole ``a ± b`` figures, bare values, and the seed count."""

    name: str
    figures: set[str] = field(default_factory=set)
    values: set[str] = field(default_factory=set)
    seeds: int | None = None


def _table_rows(text: str) -> list[list[str]]:
    return [[cell.strip() for cell in line.strip().strip("|").split("|")]
            for line in text.splitlines() if line.lstrip().startswith("|")]


def table_source(table_md: Path) -> Source:
    """The cells of every table in a study's ``table.md`` and its seeds."""
    text = table_md.read_text(encoding="utf-8")
    source = Source(str(table_md.relative_to(table_md.parents[2])))
    for row in _table_rows(text):
        for cell in row:
            match = CELL.match(cell)
            if match:
                source.figures.add(cell)
                source.values.add(match.group(1))
    per_seed = text.split("## Per seed", 1)
    assert len(per_seed) == 2, f"{source.name} has no 'Per seed' section"
    rows = _table_rows(per_seed[1].split("\n## ", 1)[0])
    header = rows[0]
    seed_col = header.index("seed")
    source.seeds = len({row[seed_col] for row in rows[2:]})
    return source


def demo_source(presets_md: Path) -> Source:
    """The figures of the presets guide's ``make demo`` section (up to the next section)."""
    text = presets_md.read_text(encoding="utf-8")
    assert DEMO_HEADING in text, f"{presets_md.name} has no {DEMO_HEADING!r} section"
    section = text.split(DEMO_HEADING, 1)[1].split("\n## ", 1)[0]
    source = Source("docs/guides/presets.md (make demo)")
    for match in FIGURE.finditer(section):
        source.figures.add(match.group(0) if match.group(2) else match.group(1))
        source.values.add(match.group(1))
    return source


def load_source(path: str, root: Path = ROOT) -> Source:
    if path.startswith("results/"):
        table = root / path / "table.md"
        assert table.is_file(), f"README names {path} but {path}table.md does not exist"
        return table_source(table)
    return demo_source(root / path)


def check_text(text: str, root: Path = ROOT) -> tuple[list[str], dict[str, int]]:
    """Problems found in ``text`` (README's format) and how many figures each source checked."""
    problems: list[str] = []
    checked: dict[str, int] = {}
    cache: dict[str, Source] = {}
    for paragraph in re.split(r"\n\s*\n", text):
        events = sorted(
            [(m.start(), "source", m) for m in SOURCE.finditer(paragraph)]
            + [(m.start(), "figure", m) for m in FIGURE.finditer(paragraph)
               if not NOT_A_FIGURE.search(paragraph[:m.start()])]
            + [(m.start(), "seeds", m) for m in SEEDS.finditer(paragraph)],
            key=lambda event: event[0],
        )
        current: Source | None = None
        for _, kind, match in events:
            if kind == "source":
                path = match.group(1)
                if path not in cache:
                    cache[path] = load_source(path, root)
                current = cache[path]
                continue
            if kind == "seeds":
                if current is not None and current.seeds is not None \
                        and int(match.group(1)) != current.seeds:
                    problems.append(f"{match.group(0)!r}: {current.name} has "
                                    f"{current.seeds} seed(s)")
                continue
            value, std = match.group(1), match.group(2)
            quoted = match.group(0) if std else value
            if current is None:
                problems.append(f"{quoted!r} is quoted with no source before it in its "
                                "paragraph (name results/<study>/ or the guide that holds it)")
                continue
            checked[current.name] = checked.get(current.name, 0) + 1
            found = (f"{value} ± {std}" in current.figures) if std else (value in current.values)
            if not found:
                problems.append(f"{quoted!r} is not in {current.name}")
    return problems, checked


def test_readme_figures_are_the_committed_tables():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    problems, checked = check_text(text)
    assert not problems, "README.md:\n" + "\n".join(problems)
    # Not vacuous: the README's study figures were found and checked.
    studies = [name for name in checked if name.startswith("results/")]
    assert studies, f"no study figure of README was checked ({checked})"
    assert sum(checked.values()) >= 5, checked


def _write_study(root: Path, study: str, final: str, seeds=(0, 1)) -> None:
    folder = root / "results" / study
    folder.mkdir(parents=True)
    rows = "\n".join(f"| mspp | {s} | finished | 100 | 1.0 | 1.0 |" for s in seeds)
    (folder / "table.md").write_text(
        "# Study\n\n| algo | final eval return |\n| --- | --- |\n"
        f"| mspp | {final} |\n| zero (reference) | 742.6 ± 3.0 |\n\n## Per seed\n\n"
        "| algo | seed | status | last eval step | last eval return | best eval return |\n"
        f"| --- | --- | --- | --- | --- | --- |\n{rows}\n\n## Diagnostics\n",
        encoding="utf-8")


def test_checker_passes_figures_of_the_table(tmp_path):
    _write_study(tmp_path, "s", "971.3 ± 10.1")
    text = ("Intro, Sec. 3.2, torch==2.13.0.\n\nThe study writes `results/s/`: MSPP ends at "
            "971.3 ± 10.1 over 2 seeds, above the zero action (742.6).")
    problems, checked = check_text(text, tmp_path)
    assert problems == [] and checked == {"results/s/table.md": 2}


@pytest.mark.parametrize("text, expected", [
    ("`results/s/`: MSPP ends at 977.7 ± 5.2.", "'977.7 ± 5.2' is not in results/s/table.md"),
    ("`results/s/`: MSPP ends at 971.3 ± 10.2.", "'971.3 ± 10.2' is not in"),
    ("`results/s/`: the zero action scores 742.7.", "'742.7' is not in"),
    ("MSPP ends at 971.3 ± 10.1 (`results/s/`).", "no source before it"),
    ("`results/s/` above.\n\nMSPP ends at 971.3 ± 10.1.", "no source before it"),
    ("`results/s/`: 971.3 ± 10.1 over 3 seeds.", "'3 seeds': results/s/table.md has 2 seed(s)"),
])
def test_checker_fails_a_figure_in_no_table(tmp_path, text, expected):
    _write_study(tmp_path, "s", "971.3 ± 10.1")
    problems, _ = check_text(text, tmp_path)
    assert any(expected in problem for problem in problems), problems


def test_checker_reads_the_demo_section_of_the_presets_guide(tmp_path):
    guide = tmp_path / "docs" / "guides"
    guide.mkdir(parents=True)
    (guide / "presets.md").write_text(
        "## Presets\n\n977.7 ± 5.2\n\n## `make demo`\n\nFinal evaluation 948.2 ± 6.2 against "
        "746.2 ± 14.4.\n\n## Next\n\n123.4\n", encoding="utf-8")
    ok = "`make demo` (`docs/guides/presets.md`) ends at 948.2 against 746.2 ± 14.4."
    assert check_text(ok, tmp_path)[0] == []
    for wrong in ("977.7", "123.4", "948.2 ± 6.3"):
        problems, _ = check_text(f"`docs/guides/presets.md`: {wrong}.", tmp_path)
        assert problems, wrong
