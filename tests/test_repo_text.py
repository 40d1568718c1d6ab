"""Tracked text names no absolute path of the machine it was written on.

Docs, code, examples and committed results are read on other machines: a path such as the
development machine's checkout or home folder means nothing there (and leaks its layout).
Every tracked text file (``git ls-files``; binary files are skipped) is searched for the
development machines' work folder, this checkout's absolute root and the home directory.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Suffixes of binary files (not searched); any other file holding a NUL byte or that is not
#: UTF-8 is skipped as binary too.
BINARY_SUFFIXES = frozenset({
    ".png", ".jpg", ".jpeg", ".gif", ".ico", ".svg", ".pdf", ".mp4", ".webm",
    ".pt", ".pth", ".ckpt", ".npy", ".npz", ".pkl", ".pickle", ".gz", ".zip", ".tar",
    ".whl", ".woff", ".woff2", ".ttf", ".so", ".pyc",
})

#: The development machines' work folder (spelt in two parts so that this file does not
#: contain it).
WORK_DIR = "/" + "work" + "/"


def _tracked_files(root: Path) -> list[Path]:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    done = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"{root} is not a git checkout: {done.stderr.strip()}")
    return [root / name for name in done.stdout.split("\0") if name]


def _text(path: Path) -> str | None:
    """The file's text, or None for a binary (or missing) file."""
    if path.suffix.lower() in BINARY_SUFFIXES or not path.is_file():
        return None
    data = path.read_bytes()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _as_path_pattern(folder: str) -> re.Pattern[str]:
    """``folder`` as an absolute path in text: not inside a longer path or word, and followed
    by a separator or the end of the path (``/home/dev`` matches ``/home/dev/x`` and
    ``(/home/dev)``, not ``/home/developer`` or ``/mnt/home/dev``)."""
    return re.compile(r"(?<![\w./-])" + re.escape(folder.rstrip("/")) + r"(?![\w.-])")


def forbidden_patterns(root: Path) -> dict[str, re.Pattern[str]]:
    """What may not appear: the work folder, this checkout's root and the home directory
    (each as it is and resolved; ``/`` alone is never a pattern)."""
    patterns = {"the work folder": re.compile(re.escape(WORK_DIR))}
    for what, folder in (("the repository root", root), ("the home directory", Path.home())):
        for spelling in {str(folder), str(folder.resolve()), os.path.realpath(folder)}:
            if spelling.strip("/"):
                patterns[f"{what} ({spelling})"] = _as_path_pattern(spelling)
    return patterns


def absolute_path_hits(root: Path) -> list[str]:
    """``file:line: what (the line)`` for every forbidden path in ``root``'s tracked text."""
    patterns = forbidden_patterns(root)
    hits = []
    for path in _tracked_files(root):
        text = _text(path)
        if text is None:
            continue
        for number, line in enumerate(text.splitlines(), start=1):
            for what, pattern in patterns.items():
                if pattern.search(line):
                    rel = path.relative_to(root)
                    hits.append(f"{rel}:{number}: {what}: {line.strip()[:160]}")
    return hits


def test_tracked_text_names_no_absolute_path_of_this_machine():
    hits = absolute_path_hits(ROOT)
    assert not hits, "absolute paths in tracked text (use repo-relative paths):\n" + "\n".join(
        hits
    )


def test_patterns_match_paths_and_not_words(tmp_path):
    patterns = forbidden_patterns(tmp_path)
    root = patterns[f"the repository root ({tmp_path})"]
    assert root.search(f"see {tmp_path}/results/table.md")
    assert root.search(f"`{tmp_path}`") and root.search(f"--results-dir={tmp_path}")
    assert not root.search(f"{tmp_path}-other/x") and not root.search(f"/mirror{tmp_path}")
    work = patterns["the work folder"]
    assert work.search("python x.py --results-dir " + WORK_DIR + "main/results")
    assert not work.search("the network/work split") and not work.search("homework/ notes")
    home = _as_path_pattern("/home/dev")
    assert home.search("(/home/dev/.cache)") and home.search("HOME=/home/dev")
    assert not home.search("/home/developer") and not home.search("/mnt/home/dev/x")


def test_hits_name_file_and_line(tmp_path):
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    (tmp_path / "clean.md").write_text("results/cartpole-balance/table.md\n")
    (tmp_path / "bad.md").write_text(f"ok\nlog: {tmp_path}/logs/x.log\n")
    (tmp_path / "bad.py").write_text("NOTES = '" + WORK_DIR + "shared/notes'\n")
    (tmp_path / "plot.png").write_bytes(b"\x89PNG" + WORK_DIR.encode())  # binary: skipped
    (tmp_path / "untracked.md").write_text(WORK_DIR)  # not tracked: not searched
    subprocess.run(["git", "add", "clean.md", "bad.md", "bad.py", "plot.png"], cwd=tmp_path,
                   check=True)
    hits = absolute_path_hits(tmp_path)
    assert [hit.split(": ", 1)[0] for hit in hits] == ["bad.md:2", "bad.py:1"]
    assert "the repository root" in hits[0] and "the work folder" in hits[1]
