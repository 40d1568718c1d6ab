"""Every script in examples/ runs (as a subprocess, at tiny sizes) and prints what it claims."""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCRIPTS = ["compose_collector.py", "imagine.py", "planner_only.py", "train_paper.py"]
# A fresh model trained on a few random steps: the examples' tiny sizes.
TINY_MODEL = ["--state-dim", "4", "--belief-dim", "16", "--hidden", "16",
              "--collect-steps", "32", "--train-updates", "2", "--context", "3"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONWARNINGS"] = "ignore"
    return env


def run(script: str, *args: str, cwd: Path, timeout: float = 240) -> str:
    """Runs an example; returns its stdout (fails the test with stderr on a non-zero exit)."""
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args], cwd=cwd, env=_env(),
        capture_output=True, text=True, timeout=timeout,
    )
    assert proc.returncode == 0, f"{script} {args} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    return proc.stdout


def test_every_example_has_help(tmp_path):
    # Started together: most of each run is importing torch / torchrl.
    procs = {
        s: subprocess.Popen([sys.executable, str(EXAMPLES / s), "--help"], cwd=tmp_path,
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for s in SCRIPTS
    }
    for script, proc in procs.items():
        out, err = proc.communicate(timeout=240)
        assert proc.returncode == 0, f"{script} --help: {err[-2000:]}"
        assert out.startswith("usage:") and "--" in out, script
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(SCRIPTS)


def load(script: str):
    """An example as a module (in this process: its imports are most of a subprocess's time)."""
    sys.path.insert(0, str(EXAMPLES))  # planner_only imports imagine
    try:
        spec = importlib.util.spec_from_file_location(Path(script).stem, EXAMPLES / script)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(EXAMPLES))
    return module


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_flag_has_a_help_text_and_shows_its_default(script):
    parser = load(script).build_parser()
    actions = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
    assert len(actions) >= 6, script
    for action in actions:
        name = "/".join(action.option_strings) or action.dest
        assert action.help and action.help.strip(), f"{script} {name}: no help text"
        formatter = parser.formatter_class(prog=parser.prog)
        formatter.add_argument(action)
        text = " ".join(formatter.format_help().split())  # undo the line wrapping
        assert f"(default: {action.default})" in text, f"{script} {name}: {text}"


@pytest.mark.parametrize(
    ("script", "args", "message"),
    [
        ("compose_collector.py", ["--top-k", "500"], "--top-k 500: must be <= --candidates (100)"),
        ("compose_collector.py", ["--top-k", "1"], "--top-k 1: must be >= 2"),
        ("compose_collector.py", ["--candidates", "3", "--top-k", "2"],
         "--candidates 3: must be >= the number of agents (4, --repeats)"),
        ("compose_collector.py", ["--repeats", "1", "1"],
         "--repeats 1 1: repeats must not contain duplicates, got (1, 1)"),
        ("compose_collector.py", ["--episodes", "0"], "--episodes 0: must be >= 1"),
        ("compose_collector.py", ["--seed", "-1"], "--seed -1: must be >= 0"),
        ("compose_collector.py", ["--domain", "cartpol"],
         "--domain cartpol --task balance: not a dm_control task (e.g. --domain cartpole "
         "--task balance)"),
        ("compose_collector.py", ["--seq-len", "600"],
         "--seq-len 600: must be <= the episode length (500 steps)"),
        ("imagine.py", ["--steps", "0"], "--steps 0: must be >= 1"),
        ("imagine.py", ["--train-updates", "-1"], "--train-updates -1: must be >= 0"),
        ("imagine.py", ["--repeats", "0", "2"],
         "--repeats 0 2: repeats must be integers >= 1, got (0, 2)"),
        ("imagine.py", ["--env", "dmc:cartpole-swing"],
         "--env dmc:cartpole-swing: unknown task 'swing' for domain 'cartpole'; known tasks: "
         "balance, balance_sparse, swingup, swingup_sparse, three_poles, two_poles"),
        ("imagine.py", ["--checkpoint", "{tmp}/none"],
         "--checkpoint {tmp}/none: no such file or directory"),
        ("imagine.py", ["--checkpoint", "{tmp}"],
         "--checkpoint {tmp}: no checkpoint.pt in that directory"),
        ("planner_only.py", ["--top-k", "2000"], "--top-k 2000: must be <= --candidates (1200)"),
        ("planner_only.py", ["--candidates", "3", "--top-k", "2"],
         "--candidates 3: must be >= the number of agents (4, --repeats)"),
        ("planner_only.py", ["--mpc-steps", "-1"], "--mpc-steps -1: must be >= 0"),
        ("planner_only.py", ["--trials", "0"], "--trials 0: must be >= 1"),
        ("train_paper.py", ["--dry-run", "--seed", "-1"],
         "--seed -1: must be an integer in [0, 2**32)"),
        ("train_paper.py", ["--dry-run", "--device", "tpu"],
         "--device tpu: expected 'auto', 'cpu', 'cuda' or 'cuda:<n>'"),
        ("train_paper.py", ["--dry-run", "--env", "cartpole"],
         "--env cartpole: expected 'dmc:<domain>-<task>' or 'gym:<EnvId>'"),
    ],
)
def test_a_bad_argument_exits_2_with_one_line_naming_the_flag(tmp_path, capsys, script, args,
                                                               message):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    message = message.replace("{tmp}", str(tmp_path))
    threads = torch.get_num_threads()
    try:
        with pytest.raises(SystemExit) as info:
            load(script).main(args)
    finally:
        torch.set_num_threads(threads)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].endswith(f": error: {message}"), err
    assert not any(p.name != "none" for p in tmp_path.iterdir()), "no output may be written"


def test_compose_collector_bad_top_k_exits_2_without_a_traceback(tmp_path):
    # The reported case, end to end: the script as a user runs it.
    proc = subprocess.run([sys.executable, str(EXAMPLES / "compose_collector.py"), "--top-k",
                           "500"], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert proc.stderr.splitlines()[-1] == (
        "compose_collector.py: error: --top-k 500: must be <= --candidates (100)")


def test_compose_collector_world_model_loss_decreases(tmp_path):
    out = run(
        "compose_collector.py", "--max-episode-steps", "60", "--seed-episodes", "1",
        "--episodes", "2", "--updates", "20", "--batch-size", "8", "--seq-len", "16",
        "--horizon", "5", "--hidden", "32", "--belief-dim", "32", "--state-dim", "8",
        "--candidates", "32", "--top-k", "8", "--optim-steps", "2", "--planning-horizon", "4",
        cwd=tmp_path,
    )
    # TorchRL logs its replay storage to stdout: plain text in a pipe, no colour codes.
    assert "[torchrl][INFO]" in out and "\x1b[" not in out
    episodes = re.findall(r"^episode +(\d+) \| steps +(\d+)", out, flags=re.M)
    assert [int(e) for e, _ in episodes] == [0, 1, 2]
    assert int(episodes[-1][1]) == 180  # 3 episodes cut at 60 steps, all in the replay
    first, last = map(float, re.search(r"world-model loss: first update ([\d.]+) -> last "
                                       r"updates ([\d.]+)", out).groups())
    assert last < first, out
    # The planner's top-K share per agent (episodes 1 and 2) is a distribution over 4 agents.
    shares = re.findall(r"top-K share ((?:i=\d:[\d.]+ ?)+)", out)
    assert len(shares) == 2
    for line in shares:
        values = [float(v) for v in re.findall(r"i=\d:([\d.]+)", line)]
        assert len(values) == 4 and abs(sum(values) - 1) < 0.02


def _parse_agents(out: str) -> dict[int, tuple[list[str], list[str]]]:
    decide = dict(re.findall(r"decide +i=(\d+): ([D. ]+)$", out, flags=re.M))
    actions = dict(re.findall(r"actions i=(\d+): (.+)$", out, flags=re.M))
    assert decide.keys() == actions.keys() and decide
    return {int(i): (decide[i].split(), actions[i].split()) for i in decide}


def test_imagine_actions_repeat_in_blocks_of_i(tmp_path):
    steps = 9
    out = run("imagine.py", *TINY_MODEL, "--steps", str(steps), cwd=tmp_path)
    agents = _parse_agents(out)
    assert sorted(agents) == [1, 2, 3, 4]
    for i, (decide, actions) in agents.items():
        assert len(actions) == len(decide) == steps
        assert decide == ["D" if t % i == 0 else "." for t in range(steps)], (i, decide)
        for t in range(steps):
            assert actions[t] == actions[t - t % i], (i, t, actions)  # constant inside blocks
    assert len(set(agents[1][1])) > 1  # agent i = 1 re-decides at every step
    assert not list(tmp_path.glob("*.mp4"))  # no video for a state model


def test_imagine_pixel_model_writes_the_imagined_frames(tmp_path):
    import imageio.v2 as imageio

    steps = 4
    out = run("imagine.py", *TINY_MODEL, "--pixels", "--repeats", "1", "2", "--steps",
              str(steps), "--video", "imagined.mp4", cwd=tmp_path)
    assert sorted(_parse_agents(out)) == [1, 2]
    frames = imageio.mimread(tmp_path / "imagined.mp4")
    assert len(frames) == steps + 1  # the start latent, then one frame per imagined step
    assert frames[0].shape == (64, 2 * 64, 3)  # agents side by side
    assert max(float(f.std()) for f in frames) > 0  # decoded images, not a blank


def _debug_checkpoint(path: Path) -> Path:
    """A run directory in the pipeline's format (config.json, checkpoint.pt), untrained."""
    import json

    from mspp_torchrl.checkpoint import atomic_save
    from mspp_torchrl.config import config_to_dict, make_config
    from mspp_torchrl.runs import build_run

    cfg = make_config("debug", repeats=[1, 3])
    run = build_run(cfg, envs=False)
    path.mkdir()
    (path / "config.json").write_text(json.dumps(config_to_dict(cfg)))
    return atomic_save({"config": config_to_dict(cfg), "state": {"env_steps": 0},
                        "world_model": run.world_model.state_dict(),
                        "agents": run.agents.state_dict()},
                       path / "checkpoint.pt")


def test_planner_only_shares_sum_to_one(tmp_path):
    _debug_checkpoint(tmp_path / "run")
    out = run("planner_only.py", "--checkpoint", str(tmp_path / "run"), "--candidates", "32",
              "--top-k", "8", "--optim-steps", "2", "--planning-horizon", "4", "--trials", "2",
              "--mpc-steps", "3", cwd=tmp_path)
    assert "loaded" in out and "(mspp, dmc:cartpole-balance" in out
    for mode in ("mspp", "planet"):
        assert len(re.findall(rf"^trial \d {mode} *: action [-+][\d.]+ \| predicted return",
                              out, flags=re.M)) == 2
        assert re.search(rf"^MPC {mode} *: real return +[-\d.]+ over 3 steps", out, flags=re.M)
    shares = re.findall(r"^ +(?:iter0_)?top_k_share +(.+)$", out, flags=re.M)
    assert len(shares) == 4  # final and iteration-0 share, 2 trials
    for line in shares:
        values = dict(re.findall(r"i=(\d):([\d.]+)", line))
        assert sorted(values) == ["1", "3"]
        assert abs(sum(map(float, values.values())) - 1) < 1e-6  # multiples of 1/8: exact


def test_train_paper_dry_run_prints_the_paper_config(tmp_path, capsys):
    import json

    out = run("train_paper.py", "--dry-run", "--algo", "dreamer", "--seed", "3",
              "total_env_steps=100000", cwd=tmp_path, timeout=120)
    config = json.loads(out[: out.index("\n}") + 2])
    assert config["preset"] == "paper" and config["from_pixels"] is True
    assert (config["batch_size"], config["seq_len"], config["num_candidates"]) == (50, 50, 1200)
    assert (config["algo"], config["seed"], config["total_env_steps"]) == ("dreamer", 3, 100000)
    command = re.search(r"^command: (.+)$", out, flags=re.M).group(1)
    assert "preset=paper" in command and "algo=dreamer" in command
    assert "total_env_steps=100000" in command
    # An invalid override: exit status 2, one line naming the field (in-process, to save time).
    assert load("train_paper.py").main(["--dry-run", "top_k=5000"]) == 2
    assert "top_k=5000" in capsys.readouterr().err


@pytest.mark.slow
def test_imagine_and_planner_from_a_trained_pipeline_run(tmp_path):
    from mspp_torchrl.config import make_config
    from mspp_torchrl.pipeline import train

    torch.set_num_threads(1)
    summary = train(make_config("debug", runs_root=str(tmp_path), name="run", progress=False,
                                video=False))
    run_dir = summary["run_dir"]
    out = run("imagine.py", "--checkpoint", run_dir, "--steps", "8", cwd=tmp_path)
    assert f"loaded {run_dir}" in out
    assert sorted(_parse_agents(out)) == [1, 2, 3, 4]
    out = run("planner_only.py", "--checkpoint", run_dir, "--candidates", "64", "--top-k",
              "8", "--trials", "1", "--mpc-steps", "5", cwd=tmp_path)
    assert "MPC mspp" in out and "MPC planet" in out
