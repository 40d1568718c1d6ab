"""Plain console output when it is not a terminal (a log file, a pipe, a CI job).

TorchRL installs one handler on its ``torchrl`` logger whose formatter wraps every record in
ANSI colour codes (``\\x1b[92m...\\x1b[0m``), whatever the stream; redirected to a file they
show up as ``^[[92m`` garbage. [`plain_logs_unless_tty`][mspp_torchrl.console.plain_logs_unless_tty]
strips them from the handlers whose stream is not a terminal (or from all of them when the
``NO_COLOR`` environment variable is set, https://no-color.org). ``mspp-train`` calls it at
start; a script of your own can too.

[`quiet_storage_logs`][mspp_torchrl.console.quiet_storage_logs] drops TorchRL's
``Initialized LazyTensorStorage with ... shape`` INFO lines (one per replay buffer, of no use
to a user); ``mspp-train`` and ``make demo`` call it. Neither runs on import: a program that
imports this package keeps TorchRL's logging as it was.
"""

from __future__ import annotations

import logging
import os
import re

__all__ = ["plain_logs_unless_tty", "quiet_storage_logs"]

_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class _PlainFormatter(logging.Formatter):
    """Another formatter's output, without its ANSI colour codes (the layout is unchanged)."""

    def __init__(self, inner: logging.Formatter) -> None:
        super().__init__()
        self.inner = inner

    def format(self, record: logging.LogRecord) -> str:
        return _ANSI.sub("", self.inner.format(record))


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


def plain_logs_unless_tty(logger_name: str = "torchrl") -> int:
    """Strips the colour codes of a logger's stream handlers that do not write to a terminal.

    Imports ``torchrl`` first (that is when it installs its coloured handler). Calling it
    again is harmless.

    Args:
        logger_name: the logger whose handlers to change (default: TorchRL's).

    Returns:
        How many handlers were made plain by this call.

    Examples:
        >>> import io, logging
        >>> from mspp_torchrl.console import plain_logs_unless_tty
        >>> log = logging.getLogger("example.coloured")
        >>> handler = logging.StreamHandler(io.StringIO())  # not a terminal
        >>> handler.setFormatter(logging.Formatter("\\x1b[92m[%(levelname)s]\\x1b[0m %(message)s"))
        >>> log.addHandler(handler)
        >>> plain_logs_unless_tty("example.coloured"), plain_logs_unless_tty("example.coloured")
        (1, 0)
        >>> log.warning("hello")
        >>> handler.stream.getvalue()
        '[WARNING] hello\\n'
    """
    if logger_name == "torchrl":
        import torchrl  # noqa: F401  (installs torchrl_logger's handler)

    no_color = bool(os.environ.get("NO_COLOR"))
    changed = 0
    for handler in logging.getLogger(logger_name).handlers:
        if not isinstance(handler, logging.StreamHandler):
            continue
        if isinstance(handler.formatter, _PlainFormatter):
            continue
        if no_color or not _is_tty(handler.stream):
            handler.setFormatter(_PlainFormatter(handler.formatter or logging.Formatter()))
            changed += 1
    return changed


class _DropStorageInit(logging.Filter):
    """Drops the ``Initialized Lazy...Storage with ... shape`` records of TorchRL's storages."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.levelno <= logging.INFO
                    and str(record.msg).startswith(("Initialized LazyTensorStorage",
                                                    "Initialized LazyMemmapStorage")))


def quiet_storage_logs(logger_name: str = "torchrl") -> bool:
    """Drops TorchRL's ``Initialized LazyTensorStorage`` (and ``LazyMemmapStorage``) INFO lines.

    A filter on the logger (its other records, warnings included, pass). Kept when
    ``RL_LOGGING_LEVEL=DEBUG`` asks for everything. Calling it again is harmless.

    Args:
        logger_name: the logger to filter (default: TorchRL's).

    Returns:
        Whether this call added the filter.

    Examples:
        >>> import io, logging
        >>> from mspp_torchrl.console import quiet_storage_logs
        >>> log = logging.getLogger("example.storage")
        >>> log.setLevel(logging.INFO)
        >>> log.propagate = False
        >>> handler = logging.StreamHandler(io.StringIO())
        >>> log.addHandler(handler)
        >>> quiet_storage_logs("example.storage"), quiet_storage_logs("example.storage")
        (True, False)
        >>> log.info("Initialized LazyTensorStorage with torch.Size([10]) shape")
        >>> log.info("something else")
        >>> handler.stream.getvalue()
        'something else\\n'
    """
    if os.environ.get("RL_LOGGING_LEVEL", "").upper() == "DEBUG":
        return False
    logger = logging.getLogger(logger_name)
    if any(isinstance(f, _DropStorageInit) for f in logger.filters):
        return False
    logger.addFilter(_DropStorageInit())
    return True
