"""Console output: no ANSI colour codes when it is not a terminal."""

from __future__ import annotations

import io
import logging
import os
import subprocess
import sys

from mspp_torchrl.console import plain_logs_unless_tty

# TorchRL's layout (torchrl/_utils.py: _CustomFormatter), without the time.
COLOURED = logging.Formatter(
    "\x1b[92m[%(name)s][%(levelname)s]\x1b[0m %(message)s\x1b[92m [END]\x1b[0m"
)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _logger(name: str, stream) -> logging.Logger:
    logger = logging.getLogger(name)
    logger.propagate = False
    logger.setLevel(logging.INFO)
    handler = logging.StreamHandler(stream)
    handler.setFormatter(COLOURED)
    logger.addHandler(handler)
    return logger


def test_colour_is_stripped_from_a_file_and_kept_on_a_terminal(monkeypatch):
    monkeypatch.delenv("NO_COLOR", raising=False)
    file_log = _logger("t.console.file", io.StringIO())
    tty_log = _logger("t.console.tty", _Terminal())
    assert plain_logs_unless_tty("t.console.file") == 1
    assert plain_logs_unless_tty("t.console.file") == 0  # already plain: not wrapped twice
    assert plain_logs_unless_tty("t.console.tty") == 0
    file_log.info("one\ntwo")
    tty_log.info("one")
    assert file_log.handlers[0].stream.getvalue() == "[t.console.file][INFO] one\ntwo [END]\n"
    assert tty_log.handlers[0].stream.getvalue() == (
        "\x1b[92m[t.console.tty][INFO]\x1b[0m one\x1b[92m [END]\x1b[0m\n")


def test_no_color_strips_colour_on_a_terminal_too(monkeypatch):
    monkeypatch.setenv("NO_COLOR", "1")
    log = _logger("t.console.no_color", _Terminal())
    assert plain_logs_unless_tty("t.console.no_color") == 1
    log.warning("w")
    assert log.handlers[0].stream.getvalue() == "[t.console.no_color][WARNING] w [END]\n"


def test_mspp_train_output_redirected_to_a_file_has_no_colour_codes(tmp_path):
    # `mspp-train ... > out.txt 2>&1`: the file holds no escape codes, and not TorchRL's
    # `Initialized LazyTensorStorage` INFO line either, which mspp-train drops (issue 23;
    # test_demo.py::test_storage_info_lines_are_dropped_by_the_entry_points_only has the rest).
    out = tmp_path / "out.txt"
    env = {k: v for k, v in os.environ.items() if k != "RL_LOGGING_LEVEL"}
    with out.open("w") as stream:
        proc = subprocess.run(
            [sys.executable, "-m", "mspp_torchrl.pipeline", "preset=debug", "video=false",
             "stop_after_episodes=1", f"name={tmp_path / 'run'}"],
            stdout=stream, stderr=subprocess.STDOUT, timeout=240, cwd=tmp_path,
            env={**env, "NO_COLOR": ""},  # empty: not set (https://no-color.org)
        )
    text = out.read_text()
    assert proc.returncode == 0, text[-3000:]
    assert "LazyTensorStorage" not in text and "[torchrl][INFO]" not in text, text[-3000:]
    assert "\x1b[" not in text
    assert "stop_after_episodes=1" in text  # the run's own last line is in the file too
