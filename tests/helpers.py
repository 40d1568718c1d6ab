"""Helpers shared by the test modules (imported as ``helpers``: pytest puts ``tests/`` on the
path of its test files)."""

from __future__ import annotations

from pathlib import Path

#: Where a run directory keeps its scalar CSVs.
SCALARS = Path("metrics") / "scalars"


def read_scalars(run_dir: Path, *, timing: bool = True) -> dict[str, str]:
    """Every scalar CSV of a run, ``{"<group>/<name>.csv": text}``; ``timing=False`` leaves out
    the wall-clock seconds (``time/``), the one part of a run that is not reproducible."""
    root = run_dir / SCALARS
    return {str(p.relative_to(root)): p.read_text() for p in sorted(root.rglob("*.csv"))
            if timing or p.relative_to(root).parts[0] != "time"}
