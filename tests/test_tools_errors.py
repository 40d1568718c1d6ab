"""The tools on a broken run: ``mspp-eval RUN`` and ``mspp-train resume=RUN`` print one line on
stderr and exit 2 (issue 23, "tracebacks from the tools"), one bad-input row each, as
``tests/test_config.py`` tables ``mspp-train``'s bad values."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mspp_torchrl.config import make_config


@pytest.fixture(autouse=True)
def _threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished debug run (250 env steps), copied by each row before it is broken."""
    from mspp_torchrl.pipeline import train

    root = tmp_path_factory.mktemp("runs")
    cfg = make_config("debug", total_env_steps=250, seed_episodes=2, runs_root=str(root),
                      name="run", progress=False, video=False)
    assert train(cfg)["status"] == "finished"
    return root / "run"


def _edit_config(run: Path, **changes) -> None:
    path = run / "config.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | changes))


def _cut_checkpoint(run: Path) -> None:
    path = run / "checkpoint.pt"
    path.write_bytes(path.read_bytes()[:5000])


def _random_checkpoint(run: Path) -> None:
    path = run / "checkpoint.pt"
    path.write_bytes(np.random.default_rng(0).bytes(path.stat().st_size))


#: (id, how the run is broken, what the one line says ({run}: the run directory)).
BROKEN = [
    ("truncated-checkpoint", _cut_checkpoint,
     "{run}/checkpoint.pt: damaged or not a checkpoint (5,000 bytes; torch.load: "),
    ("random-checkpoint", _random_checkpoint, "{run}/checkpoint.pt: damaged or not a checkpoint ("),
    ("hidden_dim-edited", lambda run: _edit_config(run, hidden_dim=64),
     "run_dir='{run}': config.json does not match checkpoint.pt: hidden_dim=64 in config.json, "
     "32 in the checkpoint (world_model."),
    ("repeats-edited", lambda run: _edit_config(run, repeats=[1, 2]),
     "run_dir='{run}': config.json does not match checkpoint.pt: repeats=[1, 2] in config.json, "
     "[1, 2, 3, 4] in the checkpoint (agents."),
    ("config-a-list", lambda run: (run / "config.json").write_text("[1, 2]"),
     "config.json is not a JSON object (it holds a list)"),
    ("no-checkpoint", lambda run: (run / "checkpoint.pt").unlink(),
     "run_dir='{run}': no checkpoint.pt there"),
]


def _broken_copy(trained: Path, tmp_path: Path, breaker) -> Path:
    run = tmp_path / "broken"
    shutil.copytree(trained, run)
    breaker(run)
    return run


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize(("breaker", "says"), [row[1:] for row in BROKEN],
                         ids=[row[0] for row in BROKEN])
def test_mspp_eval_on_a_broken_run_exits_2_with_one_line(trained, tmp_path, capsys, breaker,
                                                          says):
    from mspp_torchrl.evaluate import main

    run = _broken_copy(trained, tmp_path, breaker)
    assert main([str(run), "--episodes", "1", "--no-reference"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("mspp-eval: ") and says.format(run=run) in line, line


@pytest.mark.parametrize(("breaker", "says"), [row[1:] for row in BROKEN if row[0] !=
                                               "no-checkpoint"],
                         ids=[row[0] for row in BROKEN if row[0] != "no-checkpoint"])
def test_mspp_train_resume_of_a_broken_run_exits_2_with_one_line(trained, tmp_path, capsys,
                                                                  breaker, says):
    from mspp_torchrl.pipeline import main

    run = _broken_copy(trained, tmp_path, breaker)
    assert main([f"resume={run}", "total_env_steps=500"]) == 2
    err = capsys.readouterr().err
    # The run directory line comes first when the run dir was opened.
    err = "\n".join(line for line in err.splitlines()
                    if not line.startswith("mspp-train: run directory"))
    line = _one_line(err)
    assert line.startswith("mspp-train: ") and says.format(run=run) in line, line


@pytest.mark.parametrize(
    ("device", "says"),
    [("gpu0", "--device='gpu0': expected 'auto', 'cpu', 'cuda' or 'cuda:<n>'"),
     ("cuda:99", "--device='cuda:99': "),
     pytest.param("cuda", "--device='cuda': CUDA is not available on this machine",
                  marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA here"))],
)
def test_mspp_eval_checks_device_before_loading(trained, capsys, device, says):
    from mspp_torchrl.evaluate import main

    assert main([str(trained), "--device", device]) == 2
    assert _one_line(capsys.readouterr().err).startswith(f"mspp-eval: {says}")


def test_mspp_eval_cli_with_a_damaged_checkpoint_exits_2_without_traceback(trained, tmp_path):
    run = _broken_copy(trained, tmp_path, _cut_checkpoint)
    proc = subprocess.run([sys.executable, "-m", "mspp_torchrl.evaluate", str(run)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip() and "[INFO]" not in line]
    assert lines == [f"mspp-eval: {run}/checkpoint.pt: damaged or not a checkpoint (5,000 bytes; "
                     "torch.load: OSError: [Errno 22] Invalid argument); nothing was loaded"]


@pytest.mark.parametrize(("overrides", "says"), [
    ({"algo": "planet"}, "(algo=planet) has no actor; act with --act planner"),
    ({"repeats": [2, 3]}, "has no agent i = 1 (repeat=1: the agents' repeats are (2, 3)); act "
                          "with --act planner"),
], ids=["planet", "repeats-2-3"])
def test_mspp_eval_act_actor_without_agent_one_exits_2_with_one_line(tmp_path, capsys,
                                                                     overrides, says):
    from mspp_torchrl.evaluate import main
    from mspp_torchrl.pipeline import train

    cfg = make_config("debug", total_env_steps=150, seed_episodes=1, eval_episodes=1,
                      runs_root=str(tmp_path), name="run", progress=False, video=False,
                      **overrides)
    assert train(cfg)["status"] == "finished"
    capsys.readouterr()
    run = tmp_path / "run"
    assert main([str(run), "--act", "actor", "--episodes", "1", "--no-reference"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line == f"mspp-eval: --act=actor: the run {str(run)!r} {says}"


def test_mspp_eval_help_gives_each_default_once(capsys):
    from mspp_torchrl.evaluate import main

    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "initial-state seed (default: the run's evaluation seed)" in text
    assert "(default: None)" not in text and text.count("(default:") == 4  # episodes act seed
    assert "(default: cpu)" in text and "(default: 10)" in text  # device
