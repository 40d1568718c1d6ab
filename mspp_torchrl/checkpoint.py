"""Crash-safe checkpoints: atomic writes, every RNG state, replay contents, log positions.

A checkpoint is one ``torch.save`` file written atomically by
[`atomic_save`][mspp_torchrl.checkpoint.atomic_save]: the bytes go to a temporary file in the same
directory, are ``fsync``-ed, and ``os.replace`` swaps it for the old file (then the directory is
``fsync``-ed). A process killed at any moment, even half-way through a write, leaves either the
previous checkpoint or the new one, never a torn file; stray ``*.tmp`` files are ignored and removed
by the next write.

What a training checkpoint holds (see [`mspp_torchrl.pipeline`][mspp_torchrl.pipeline]): model
and optimiser state dicts, the replay ([`replay_state`][mspp_torchrl.checkpoint.replay_state]),
every RNG ([`rng_state`][mspp_torchrl.checkpoint.rng_state]: torch CPU and CUDA, numpy's global,
python ``random``, and each env's own initial-state sampler via
[`env_rng_state`][mspp_torchrl.envs.env_rng_state]), the loop counters, and the byte length
of every CSV log file ([`log_positions`][mspp_torchrl.checkpoint.log_positions]) so that a
resumed run truncates them back ([`truncate_logs`][mspp_torchrl.checkpoint.truncate_logs])
before appending, leaving no duplicated rows.

Replays: a state (in-memory) replay is saved whole with TorchRL's ``rb.state_dict()``. A
pixel replay's ``LazyMemmapStorage`` already lives on disk inside the run directory; the
checkpoint stores only its directory, length and write cursor, after ``fsync``-ing its files
([`flush_memmap`][mspp_torchrl.checkpoint.flush_memmap]). Rows written after a checkpoint are simply
overwritten by the resumed run; exact resumption therefore needs the ring buffer not to have wrapped
over older rows since the checkpoint (always true while fewer than ``capacity`` transitions are
stored).

Safe to load: a checkpoint holds only tensors and plain python values (numbers, strings,
``None``, lists, tuples, dicts), so [`load_checkpoint`][mspp_torchrl.checkpoint.load_checkpoint]
reads it with ``torch.load(..., weights_only=True)``, whose unpickler builds tensors, those
types and torch's own dtypes/devices/sizes, and calls nothing else named in the file: a
checkpoint from someone else cannot run code when it is loaded. numpy RNG states (numpy arrays
inside, which only numpy's unpickling hooks could rebuild) are stored as python numbers and
converted back exactly by [`set_rng_state`][mspp_torchrl.checkpoint.set_rng_state] /
[`set_env_rng_state`][mspp_torchrl.envs.set_env_rng_state]. A file holding anything else
(another program's objects, or a checkpoint of an older ``mspp_torchrl`` with numpy arrays
inside) is refused with [`CheckpointError`][mspp_torchrl.checkpoint.CheckpointError]; there is
no unsafe fallback.
"""

from __future__ import annotations

import os
import pickle
import random
import re
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from torchrl.envs import EnvBase

__all__ = [
    "CheckpointError",
    "atomic_save",
    "flush_memmap",
    "load_checkpoint",
    "load_replay_state",
    "log_positions",
    "replay_state",
    "rng_state",
    "set_rng_state",
    "truncate_logs",
]

_TMP_SUFFIX = ".tmp"


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # e.g. platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (temporary file, fsync, ``os.replace``).

    Args:
        obj: anything ``torch.save`` accepts.
        path: destination; its directory must exist.

    Returns:
        The destination path.

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = atomic_save({"step": 1}, d / "ckpt.pt")
        >>> _ = atomic_save({"step": 2}, d / "ckpt.pt")
        >>> load_checkpoint(d / "ckpt.pt")["step"], sorted(p.name for p in d.iterdir())
        (2, ['ckpt.pt'])
    """
    path = Path(path)
    directory = path.parent
    for stale in directory.glob(f".{path.name}.*{_TMP_SUFFIX}"):
        stale.unlink(missing_ok=True)  # left by a writer that was killed
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=_TMP_SUFFIX, dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(directory)
    return path


class CheckpointError(ValueError):
    """A checkpoint file the safe loader refused; nothing in it was loaded or executed."""


# How torch's weights-only unpickler names the global it refused (torch 2.6+ messages).
_REFUSED_GLOBAL = (
    re.compile(r"GLOBAL (\S+) was not an allowed global"),
    re.compile(r"unsupported GLOBAL (\S+) whose module"),
)
# A global a pickler writes: a dotted python name (module.qualname). Random bytes that happen to
# start with the GLOBAL opcode name something else.
_PYTHON_NAME = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+")
# What the weights-only unpickler says when a well-formed pickle asks for an object it does not
# allow (besides a refused GLOBAL): a class it may not instantiate or build, a function it may
# not call. Any other failure of the unpickler is bytes that are no pickle (a damaged file).
_DISALLOWED_OBJECT = ("Can only create new object", "Can only build", "Trying to call reduce")


def _unpickler_reason(error: pickle.UnpicklingError) -> str:
    # torch's own wording wraps the unpickler's reason in advice to load unsafely; keep the
    # reason only.
    inner = error.__context__
    reason = str(inner) if isinstance(inner, pickle.UnpicklingError) else str(error)
    return reason.strip().splitlines()[-1] if reason.strip() else type(error).__name__


def _refused_global(error: pickle.UnpicklingError) -> str | None:
    message = str(error)
    for pattern in _REFUSED_GLOBAL:
        found = pattern.search(message)
        if found:
            return found.group(1)
    return None


def _refusal(path: Path, error: pickle.UnpicklingError) -> CheckpointError:
    found = _refused_global(error)
    what = (f"here `{found}`" if found is not None
            else f"the weights-only unpickler said: {_unpickler_reason(error)}")
    return CheckpointError(
        f"refused to load checkpoint {path}: it holds objects other than tensors and plain "
        f"python types (numbers, strings, None, lists, tuples, dicts) ({what}), so it was not "
        "loaded and nothing in it was executed. Checkpoints of mspp_torchrl versions that "
        "stored numpy RNG states as numpy arrays are refused the same way."
    )


def _is_damaged(error: pickle.UnpicklingError) -> bool:
    """Whether the unpickler failed on bytes that are no pickle (rather than on a well-formed
    pickle that names a class or function it does not allow)."""
    found = _refused_global(error)
    if found is not None:
        return _PYTHON_NAME.fullmatch(found) is None
    return not _unpickler_reason(error).startswith(_DISALLOWED_OBJECT)


def _damaged(path: Path, reason: str) -> CheckpointError:
    try:
        size = f"{path.stat().st_size:,} bytes"
    except OSError:
        size = "size unknown"
    return CheckpointError(f"{path}: damaged or not a checkpoint ({size}; torch.load: {reason}); "
                           "nothing was loaded")


def _first_sentence(error: BaseException) -> str:
    text = " ".join(str(error).split())
    text = text.split(". ")[0].rstrip(".")
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Loads a checkpoint written by [`atomic_save`][mspp_torchrl.checkpoint.atomic_save] (on the
    CPU) without running any code from the file.

    The file is read with ``torch.load(path, map_location="cpu", weights_only=True)``: its
    unpickler builds tensors and plain python values (numbers, strings, ``None``, lists, tuples,
    dicts) and torch's own dtypes, devices and sizes only, and refuses every other class or
    function named in the file before calling it. Everything this module and ``mspp-train``
    write is made of those, so loading a run from someone else is safe. There is no fallback to
    an unsafe load. (The only other globals torch accepts are those the loading process itself
    registered with ``torch.serialization.add_safe_globals``; ``mspp_torchrl`` registers none.)

    A file that is no ``torch.save`` output at all (truncated, overwritten, another format) is
    reported as damaged, in one line naming it, its size and torch's reason; the refusal above
    is kept for well-formed files that name a disallowed class or function.

    Args:
        path: the checkpoint file.

    Returns:
        The saved object (for training checkpoints a dict; see
        [`mspp_torchrl.pipeline`][mspp_torchrl.pipeline]).

    Raises:
        CheckpointError: the file holds anything else, e.g. a pickled python object of another
            program, or numpy arrays (checkpoints of older versions, with numpy RNG states);
            the message names the path and the refused global. Or the file is damaged or no
            checkpoint (``<path>: damaged or not a checkpoint (...)``).
        FileNotFoundError: ``path`` does not exist (``IsADirectoryError``,
            ``PermissionError``: it cannot be opened).

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = atomic_save({"step": 3, "rng": rng_state()}, d / "ckpt.pt")
        >>> saved = load_checkpoint(d / "ckpt.pt")
        >>> saved["step"], sorted(saved["rng"])
        (3, ['cuda', 'envs', 'numpy', 'random', 'torch'])
        >>> _ = atomic_save({"rng": np.random.get_state()}, d / "old.pt")  # a numpy array inside
        >>> try:
        ...     load_checkpoint(d / "old.pt")
        ... except CheckpointError as e:
        ...     print("old.pt" in str(e), "numpy" in str(e), "not loaded" in str(e))
        True True True
        >>> _ = (d / "cut.pt").write_bytes((d / "ckpt.pt").read_bytes()[:100])  # truncated
        >>> try:
        ...     load_checkpoint(d / "cut.pt")
        ... except CheckpointError as e:
        ...     print(str(e).split(" (")[0].endswith("cut.pt: damaged or not a checkpoint"))
        True
    """
    path = Path(path)
    try:
        # weights_only passed explicitly: TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD cannot override it.
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if _is_damaged(e):
            raise _damaged(path, _unpickler_reason(e)) from None
        raise _refusal(path, e) from None
    except (FileNotFoundError, IsADirectoryError, PermissionError):
        raise
    except Exception as e:  # a damaged file fails anywhere in torch's reader
        # Seen: RuntimeError (PytorchStreamReader: no zip central directory), OSError (Errno
        # 22, a zip cut inside a record), EOFError (empty), KeyError / ValueError (text).
        raise _damaged(path, _first_sentence(e)) from None


# ---------------------------------------------------------------------------------------------
# RNG states
# numpy RNG states hold numpy arrays (the MT19937 key) and numpy scalars, which the weights-only
# unpickler refuses: they are stored as plain python values (mspp_torchrl.rng.to_plain), exactly.
# The package is imported inside the functions: this file loads alone (tests/test_checkpoint.py).


def rng_state(envs: dict[str, EnvBase] | None = None) -> dict[str, Any]:
    """Every RNG state: torch (CPU, all CUDA devices), numpy global, ``random``, envs.

    Only tensors and plain python values: numpy's global state is stored as
    ``np.random.get_state()`` with its key array as python ints, so a checkpoint holding it
    loads with ``torch.load(..., weights_only=True)``.

    Args:
        envs: named envs whose own RNGs are saved too
            ([`env_rng_state`][mspp_torchrl.envs.env_rng_state]).

    Examples:
        >>> state = rng_state()
        >>> a = torch.rand(2), np.random.rand(), random.random()
        >>> set_rng_state(state)
        >>> b = torch.rand(2), np.random.rand(), random.random()
        >>> bool((a[0] == b[0]).all()) and a[1:] == b[1:]
        True
    """
    from mspp_torchrl.envs import env_rng_state
    from mspp_torchrl.rng import to_plain

    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": to_plain(np.random.get_state()),
        "random": random.getstate(),
        "envs": {name: env_rng_state(env) for name, env in (envs or {}).items()},
    }


def set_rng_state(state: dict[str, Any], envs: dict[str, EnvBase] | None = None) -> None:
    """Restores [`rng_state`][mspp_torchrl.checkpoint.rng_state] output (and the RNGs of the named
    ``envs``).

    Args:
        state: the saved state, as returned or as loaded from a checkpoint.
        envs: the envs to restore, under the names they were saved with.
    """
    from mspp_torchrl.envs import set_env_rng_state
    from mspp_torchrl.rng import from_plain

    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(from_plain(state["numpy"]))
    random.setstate(state["random"])
    for name, env in (envs or {}).items():
        set_env_rng_state(env, state["envs"][name])


# ---------------------------------------------------------------------------------------------
# Replay
def _is_memmap(rb) -> bool:
    from torchrl.data import LazyMemmapStorage

    return isinstance(rb.storage, LazyMemmapStorage)


def flush_memmap(directory: str | os.PathLike) -> None:
    """``fsync`` every file under a memmap storage directory (writes reach the disk)."""
    for path in Path(directory).rglob("*"):
        if path.is_file():
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def replay_state(rb, *, root: str | os.PathLike | None = None) -> dict[str, Any]:
    """What a checkpoint needs of a replay from ``make_sequence_replay``.

    In-memory storage: ``rb.state_dict()`` (the data included). Memory-mapped storage: its
    directory (relative to ``root`` when given, so a moved run directory still resumes),
    length and writer cursor only, after [`flush_memmap`][mspp_torchrl.checkpoint.flush_memmap]; the
    data stay where they are. Both are tensors and plain python values (TorchRL's state dict of
    a ``make_sequence_replay`` buffer: the storage's tensors, its length and the writer's
    cursor, the batch size and an empty prefetch queue), so a checkpoint holding them loads
    with ``torch.load(..., weights_only=True)``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from mspp_torchrl.replay import make_sequence_replay
        >>> rb = make_sequence_replay(100, slice_len=2, batch_size=1)
        >>> _ = rb.extend(TensorDict({"x": torch.arange(5.)}, [5]))
        >>> state = replay_state(rb)
        >>> rb2 = make_sequence_replay(100, slice_len=2, batch_size=1)
        >>> load_replay_state(rb2, state)
        >>> len(rb2), rb2[:]["x"].tolist()
        (5, [0.0, 1.0, 2.0, 3.0, 4.0])
    """
    if not _is_memmap(rb):
        return {"kind": "memory", "state_dict": rb.state_dict()}
    storage = rb.storage
    directory = Path(storage.scratch_dir)
    if storage.initialized:
        flush_memmap(directory)
    if root is not None:
        try:
            directory = directory.resolve().relative_to(Path(root).resolve())
        except ValueError:
            pass
    return {
        "kind": "memmap",
        "directory": str(directory),
        "initialized": bool(storage.initialized),
        "len": int(len(storage)),
        "writer": rb._writer.state_dict(),
    }


def load_replay_state(rb, state: dict[str, Any], *, root: str | os.PathLike | None = None):
    """Restores [`replay_state`][mspp_torchrl.checkpoint.replay_state] output into a fresh buffer of
    the same configuration.

    For a memmap state the fresh buffer's (still empty) storage is re-pointed at the saved
    directory; rows beyond the saved length are ignored and later overwritten.
    """
    if state["kind"] == "memory":
        rb.load_state_dict(state["state_dict"])
        return
    from tensordict import TensorDict

    storage = rb.storage
    directory = Path(state["directory"])
    if root is not None and not directory.is_absolute():
        directory = Path(root) / directory
    fresh = Path(storage.scratch_dir)
    if fresh != directory and fresh.is_dir() and not any(fresh.iterdir()):
        fresh.rmdir()
    storage.scratch_dir = str(directory)
    if state["initialized"]:
        storage._storage = TensorDict.load_memmap(directory)
        storage.initialized = True
    storage._len = state["len"]
    storage._bump_mutation_revision()
    rb._writer.load_state_dict(state["writer"])


# ---------------------------------------------------------------------------------------------
# Log positions
def log_positions(directory: str | os.PathLike) -> dict[str, int]:
    """Byte length of every ``*.csv`` under ``directory`` (keys relative to it).

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "a.csv").write_text("1,2.0\\n")
        >>> log_positions(d)
        {'a.csv': 6}
    """
    directory = Path(directory)
    if not directory.is_dir():
        return {}
    return {
        str(p.relative_to(directory)): p.stat().st_size for p in sorted(directory.rglob("*.csv"))
    }


def truncate_logs(directory: str | os.PathLike, positions: dict[str, int]) -> None:
    """Cuts every CSV under ``directory`` back to its length in ``positions``.

    Files absent from ``positions`` (created after the checkpoint) are removed.

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "a.csv").write_text("1,2.0\\n")
        >>> pos = log_positions(d)
        >>> with open(d / "a.csv", "a") as f:
        ...     _ = f.write("2,3.0\\n")
        >>> _ = (d / "b.csv").write_text("1,1.0\\n")
        >>> truncate_logs(d, pos)
        >>> (d / "a.csv").read_text(), (d / "b.csv").exists()
        ('1,2.0\\n', False)
    """
    directory = Path(directory)
    if not directory.is_dir():
        return
    for path in directory.rglob("*.csv"):
        key = str(path.relative_to(directory))
        if key not in positions:
            path.unlink()
            continue
        with open(path, "r+b") as f:
            f.truncate(positions[key])
            f.flush()
            os.fsync(f.fileno())
