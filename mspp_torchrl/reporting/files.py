"""Atomic file writes: a reader polling a path never sees half a PNG or mp4."""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def _atomic_path(path: Path, *, overwrite: bool = True) -> Iterator[Path]:
    """Yields a temporary path next to ``path`` (same suffix); moves it to ``path`` on success.

    With ``overwrite=False`` the final move fails with ``FileExistsError`` if ``path`` exists by
    then (``os.link`` where the file system supports it, so no race with another writer).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    # Not tempfile.mkstemp: its 0600 mode would stay on the final file. The writer creates
    # this (unique) name with the usual umask-based permissions.
    tmp = path.parent / f".{path.stem}.{os.getpid()}-{uuid.uuid4().hex[:12]}.tmp{path.suffix}"
    try:
        yield tmp
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise FileExistsError(
                    f"path {str(path)!r} already exists; pass overwrite=True to replace it"
                ) from None
            except OSError:  # no hard links here: check, then replace
                if path.exists():
                    raise FileExistsError(
                        f"path {str(path)!r} already exists; pass overwrite=True to replace it"
                    ) from None
                os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
