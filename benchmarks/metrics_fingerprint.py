"""Fingerprints of the metric CSVs of fixed runs: the check that a refactor changes no number.

Trains each run of ``--runs`` (default: the ``debug`` preset with ``algo=mspp``, ``dreamer`` and
``planet``, and the ``make demo`` run: the ``cpu`` preset on cartpole-swingup, its 15 episodes),
each in a fresh process with one torch thread, and records the SHA-256 of every metric CSV of
each run folder except the wall-clock ``time/*`` files. ``--json OUT`` writes them;
``--compare BASE`` compares them with an earlier ``--json`` file, prints every file that
differs, and exits 1 when one does. Typical use around a refactor::

    python benchmarks/metrics_fingerprint.py --json before.json      # on the old tree
    python benchmarks/metrics_fingerprint.py --compare before.json   # on the new tree

Examples:
    >>> sorted(RUNS)
    ['debug-dreamer', 'debug-mspp', 'debug-planet', 'demo']
    >>> RUNS["debug-mspp"]
    ('preset=debug', 'algo=mspp', 'seed=0')
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

#: The runs fingerprinted by default: name -> ``mspp-train`` overrides (``demo``: the demo's).
RUNS: dict[str, tuple[str, ...]] = {
    "debug-mspp": ("preset=debug", "algo=mspp", "seed=0"),
    "debug-dreamer": ("preset=debug", "algo=dreamer", "seed=0"),
    "debug-planet": ("preset=debug", "algo=planet", "seed=0"),
    "demo": ("DEMO",),
}


def fingerprint(run_dir: Path) -> dict[str, str]:
    """SHA-256 of every ``metrics/scalars/**.csv`` of a run folder, ``time/*`` left out.

    Examples:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "metrics/scalars/time").mkdir(parents=True)
        >>> _ = (root / "metrics/scalars/a.csv").write_text("1,2\\n")
        >>> _ = (root / "metrics/scalars/time/update_s.csv").write_text("1,0.5\\n")
        >>> list(fingerprint(root))
        ['a.csv']
    """
    scalars = run_dir / "metrics" / "scalars"
    out = {}
    for path in sorted(scalars.rglob("*.csv")):
        rel = path.relative_to(scalars).as_posix()
        if not rel.startswith("time/"):
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def _overrides(name: str, extra: list[str]) -> list[str]:
    if RUNS[name] == ("DEMO",):
        from mspp_torchrl.demo import DEMO_OVERRIDES

        return [*DEMO_OVERRIDES, *extra]
    return [*RUNS[name], *extra]


def run_one(name: str, root: Path, extra: list[str]) -> dict[str, str]:
    """Trains run ``name`` in a fresh process under ``root``; returns its fingerprint."""
    run_dir = root / name
    args = [*_overrides(name, extra), f"name={run_dir}", "progress=false", "num_threads=1"]
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    subprocess.run([sys.executable, "-m", "mspp_torchrl.pipeline", *args], check=True, env=env,
                   stdout=subprocess.DEVNULL)
    return fingerprint(run_dir)


def compare(now: dict, base: dict) -> list[str]:
    """The lines naming every run and file whose fingerprint differs (empty: identical).

    Examples:
        >>> compare({"r": {"a.csv": "1"}}, {"r": {"a.csv": "1"}})
        []
        >>> compare({"r": {"a.csv": "2"}}, {"r": {"a.csv": "1", "b.csv": "3"}})
        ['r: a.csv differs', 'r: b.csv missing now']
    """
    lines = []
    for run in sorted(set(now) | set(base)):
        a, b = now.get(run, {}), base.get(run, {})
        for rel in sorted(set(a) | set(b)):
            if rel not in a:
                lines.append(f"{run}: {rel} missing now")
            elif rel not in b:
                lines.append(f"{run}: {rel} new")
            elif a[rel] != b[rel]:
                lines.append(f"{run}: {rel} differs")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", choices=sorted(RUNS), default=sorted(RUNS))
    parser.add_argument("--json", type=Path, help="write the fingerprints here")
    parser.add_argument("--compare", type=Path, help="an earlier --json file to compare with")
    parser.add_argument("--override", nargs="*", default=[],
                        help="extra overrides for every run (e.g. total_env_steps=250)")
    args = parser.parse_args(argv)
    if args.json is not None and args.json.exists():
        parser.error(f"--json {args.json}: already exists; choose another file")
    with tempfile.TemporaryDirectory(prefix="mspp_fingerprint_") as tmp:
        prints = {name: run_one(name, Path(tmp), args.override) for name in args.runs}
    for name, files in prints.items():
        print(f"{name}: {len(files)} metric CSVs")
    if args.json is not None:
        args.json.write_text(json.dumps(prints, indent=1, sort_keys=True) + "\n")
    if args.compare is not None:
        base = json.loads(args.compare.read_text())
        base = {k: v for k, v in base.items() if k in prints}
        diff = compare(prints, base)
        print("\n".join(diff) if diff else f"identical to {args.compare} "
              f"({sum(map(len, prints.values()))} files)")
        return 1 if diff else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
