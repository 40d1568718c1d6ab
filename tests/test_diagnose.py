"""benchmarks/diagnose.py and mspp-eval on a trained debug run: the same episodes everywhere."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from mspp_torchrl.config import make_config
from mspp_torchrl.evaluate import main as eval_main

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "diagnose.py"


def _no_bare_constant(word: str):
    pytest.fail(f"the JSON holds the bare word {word} (not strict JSON)")


@pytest.fixture(scope="module")
def diagnose():
    spec = importlib.util.spec_from_file_location("diagnose", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def _threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def dreamer_run(tmp_path_factory) -> tuple[Path, dict]:
    from mspp_torchrl.pipeline import train

    root = tmp_path_factory.mktemp("runs")
    cfg = make_config("debug", algo="dreamer", eval_every=1000, eval_episodes=2, video=False,
                      progress=False, runs_root=str(root), name="run")
    summary = train(cfg)
    assert summary["status"] == "finished"
    return root / "run", summary


@pytest.mark.slow
def test_run_ablation_reproduces_the_runs_final_evaluation(diagnose, dreamer_run, tmp_path):
    run_dir, summary = dreamer_run
    out = tmp_path / "diag.json"
    assert diagnose.main(["run", str(run_dir), "--episodes", "2", "--contrast-episodes", "1",
                          "--wide-search", "8", "4", "--planner", "num_candidates=8",
                          "top_k=4", "--planner", "proposal=gaussian", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    acting = result["acting"]
    assert set(acting) == {"as trained", "planner, agents' terminal value",
                           "planner, no terminal value", "actor i=1 alone", "planner, J8/K4",
                           "planner, num_candidates=8 top_k=4", "planner, proposal=gaussian"}
    # --planner changes the same arguments as --wide-search: the same episodes, bit for bit.
    assert acting["planner, num_candidates=8 top_k=4"] | {"seconds": 0} == (
        acting["planner, J8/K4"] | {"seconds": 0})
    # proposal=gaussian plans with CEM from N(0, I) instead of acting with the actor.
    assert acting["planner, proposal=gaussian"]["returns"] != summary["final_eval"]["returns"]
    # The run's policy on its fixed evaluation episodes: exactly its own final evaluation.
    assert acting["as trained"]["returns"] == summary["final_eval"]["returns"]
    assert acting["actor i=1 alone"]["returns"] == summary["final_eval"]["returns"]  # dreamer
    # A Dreamer run acts with its actor; its planner variants plan with CEM from N(0, I)
    # (runs.ALGORITHMS), so a search of another size acts differently from the actor.
    assert acting["planner, J8/K4"]["returns"] != summary["final_eval"]["returns"]
    assert set(result["references"]) == {"zero", "random", "scripted"}
    assert result["references"]["scripted"]["mean"] > result["references"]["random"]["mean"]
    check = result["contrast"]
    assert check["replay_error"] < 1e-4 and check["sequences"] == 9
    assert -1 <= check["rank_correlation"] <= 1 and check["spread_ratio"] >= 0


@pytest.mark.slow
def test_run_ablation_of_a_single_pruning_agent_acts_as_it_was_trained(diagnose, tmp_path):
    from mspp_torchrl.pipeline import train

    cfg = make_config("debug", algo="dreamer", dreamer_repeat=2, eval_every=1000,
                      eval_episodes=1, video=False, progress=False,
                      runs_root=str(tmp_path), name="single2")
    summary = train(cfg)
    out = tmp_path / "diag.json"
    assert diagnose.main(["run", str(tmp_path / "single2"), "--episodes", "1",
                          "--contrast-episodes", "1", "--json", str(out)]) == 0
    acting = json.loads(out.read_text())["acting"]
    assert {"as trained", "actor i=2 alone", "actor i=2, every step"} <= set(acting)
    # Agent i = 2 re-deciding every 2 agent steps is how the run acted: its own evaluation.
    final = summary["final_eval"]["returns"]
    assert acting["as trained"]["returns"] == acting["actor i=2 alone"]["returns"] == final
    # Asked at every step instead, the same actor acts (and scores) differently.
    assert acting["actor i=2, every step"]["returns"] != final


@pytest.mark.slow
def test_mspp_eval_matches_the_run_and_prints_the_references(dreamer_run, tmp_path, capsys):
    run_dir, summary = dreamer_run
    out = tmp_path / "eval.json"
    assert eval_main([str(run_dir), "--episodes", "2", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "planner" in printed and "zero" in printed and "(reference)" in printed
    result = json.loads(out.read_text())
    assert result["results"]["planner"]["returns"] == summary["final_eval"]["returns"]
    assert result["seed"] == 1_000_003 and result["episodes"] == 2
    # Deterministic: a second call prints the same returns; an existing --json is kept.
    assert eval_main([str(run_dir), "--episodes", "2", "--no-reference"]) == 0
    again = capsys.readouterr().out
    mean = f"{result['results']['planner']['mean']:8.1f}"
    assert mean in again
    with pytest.raises(SystemExit) as info:
        eval_main([str(run_dir), "--json", str(out)])
    assert info.value.code == 2 and "already exists" in capsys.readouterr().err


def test_mspp_eval_refuses_what_is_not_a_run(tmp_path, capsys):
    assert eval_main([str(tmp_path)]) == 2
    assert f"run_dir={str(tmp_path)!r}: no config.json there" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        eval_main([str(tmp_path), "--episodes", "0"])
    assert info.value.code == 2 and "--episodes=0: must be >= 1" in capsys.readouterr().err
    (tmp_path / "config.json").write_text(json.dumps({"preset": "debug"}))
    assert eval_main([str(tmp_path)]) == 2
    assert "no checkpoint.pt there" in capsys.readouterr().err


def test_run_planner_overrides_name_a_planner_argument(diagnose, capsys):
    with pytest.raises(SystemExit) as info:
        diagnose.main(["run", "some_run", "--planner", "horizon=20"])
    assert info.value.code == 2
    assert "--planner 'horizon=20': expected KEY=VALUE with KEY one of proposal," in (
        capsys.readouterr().err)


def test_references_subcommand(diagnose, tmp_path):
    out = tmp_path / "ref.json"
    assert diagnose.main(["references", "--episodes", "1", "--frame-skip", "8", "--hold", "1",
                          "4", "--json", str(out)]) == 0
    refs = json.loads(out.read_text())["references"]
    assert set(refs) == {"zero", "random", "scripted", "zero, held 4", "random, held 4",
                         "scripted, held 4"}
    assert refs["scripted"]["mean"] > refs["zero"]["mean"] > refs["random"]["mean"]
    # Holding the zero action changes nothing; the scripted controller re-deciding every
    # 4 agent steps (32 simulator steps) loses the pole.
    assert refs["zero, held 4"]["returns"] == refs["zero"]["returns"]
    assert refs["scripted, held 4"]["mean"] < refs["scripted"]["mean"] - 300


def test_oracle_subcommand_is_deterministic(diagnose, tmp_path):
    args = ["oracle", "--episodes", "1", "--frame-skip", "8", "--candidates", "32", "--top-k",
            "4", "--optim-steps", "2", "--horizon", "4", "--limit", "20"]
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert diagnose.main([*args, "--json", str(a)]) == 0
    assert diagnose.main([*args, "--json", str(b)]) == 0
    ra, rb = json.loads(a.read_text())["oracle"], json.loads(b.read_text())["oracle"]
    assert list(ra) == ["J32/K4/U2/H4 value=none"]
    assert ra[next(iter(ra))]["returns"] == rb[next(iter(rb))]["returns"]


def test_oracle_subcommand_on_a_gymnasium_mujoco_task(diagnose, tmp_path):
    out = tmp_path / "cheetah.json"
    assert diagnose.main(["oracle", "--env", "gym:HalfCheetah-v5", "--episodes", "1",
                          "--frame-skip", "8", "--candidates", "8", "--top-k", "2",
                          "--optim-steps", "1", "--horizon", "2", "--limit", "3", "--json",
                          str(out)]) == 0
    result = json.loads(out.read_text())
    (row,) = result["oracle"].values()
    assert len(row["returns"]) == 1 and row["horizon"] == 2
    # The file says what produced it: task, frame skip, seed and the search's settings.
    arguments = result["arguments"]
    assert (arguments["env"], arguments["frame_skip"], arguments["candidates"]) == (
        "gym:HalfCheetah-v5", 8, 8)
    from mspp_torchrl.runs import eval_seed

    assert arguments["seed"] == eval_seed(0) and "json" not in arguments


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["oracle", "--top-k", "500"], "--top-k 500: must lie in [2, --candidates (100)]"),
        (["oracle", "--env", "gym:Pendulum-v1", "--limit", "1"],
         "--env gym:Pendulum-v1: env must be a Gymnasium MuJoCo env of make_env"),
        (["references", "--seed", "-1"], "--seed -1: must lie in [0, 2**32)"),
        (["run", "nowhere"], "run_dir nowhere: no checkpoint.pt there"),
        (["run", "nowhere", "--wide-search", "10", "20"], "--wide-search 10 20: need 2 <= K <= J"),
        (["oracle", "--episodes", "0"], "--episodes must be >= 1, got 0"),
    ],
)
def test_bad_arguments_exit_2_naming_the_flag(diagnose, capsys, args, message):
    with pytest.raises(SystemExit) as info:
        diagnose.main(args)
    assert info.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_run_ablation_reads_the_termination_foresight_of_a_continuation_head(diagnose, tmp_path,
                                                                             capsys):
    from mspp_torchrl.pipeline import train

    cfg = make_config("debug", algo="dreamer", env="gym:Hopper-v5", frame_skip=2,
                      continue_head=True, total_env_steps=400, eval_every=1000,
                      eval_episodes=1, video=False, progress=False, runs_root=str(tmp_path),
                      name="hop")
    assert train(cfg)["status"] == "finished"
    out = tmp_path / "diag.json"
    assert diagnose.main(["run", str(tmp_path / "hop"), "--episodes", "1",
                          "--contrast-episodes", "0", "--foresight-episodes", "2",
                          "--json", str(out)]) == 0
    sight = json.loads(out.read_text(), parse_constant=_no_bare_constant)["foresight"]
    assert sight["episodes"] == 2 and sight["horizon"] == cfg.planning_horizon
    assert len(sight["before_end"]) == len(sight["no_end"]) == cfg.planning_horizon
    # The windows behind no_end, counted by hand: every start t with t + k <= T, less the one
    # that ends with a terminated episode (here: shorter than Hopper-v5's 500 agent steps).
    lengths = sight["lengths"]
    assert sight["ended"] == sum(n < 500 for n in lengths)
    assert sight["no_end_windows"] == [
        sum(max(n - k + 1, 0) - (n < 500 and n >= k) for n in lengths)
        for k in range(1, cfg.planning_horizon + 1)]
    # A window no episode reached is null in the JSON (strict: no bare NaN), every other one a
    # probability.
    before_end_windows = [sum(k <= n < 500 for n in lengths)
                          for k in range(1, cfg.planning_horizon + 1)]
    for curve, windows in ((sight["no_end"], sight["no_end_windows"]),
                           (sight["before_end"], before_end_windows)):
        assert [v is None for v in curve] == [w == 0 for w in windows]
        assert all(0 <= v <= 1 for v in curve if v is not None)
    printed = capsys.readouterr().out
    assert "termination foresight, 2 episodes" in printed
    # Every training episode shorter than the episode limit ended in a terminated step of the
    # replay (observation[0]: the torso height, Hopper-v5's "healthy" z above 0.7).
    assert diagnose.main(["run", str(tmp_path / "hop"), "--episodes", "1",
                          "--contrast-episodes", "0", "--foresight-episodes", "0",
                          "--terminal-obs", "0", "--above", "0.7"]) == 0
    train_lengths = np.loadtxt(tmp_path / "hop" / "metrics" / "scalars" / "train" /
                         "episode_length.csv", delimiter=",", ndmin=2)[:, 1]
    found = re.search(r"observation\[0\] in the replay: (\d+) of (\d+) steps terminated",
                      capsys.readouterr().out)
    ended, rows = int(found[1]), int(found[2])
    assert ended == int((train_lengths < 500).sum()) > 0  # 500: Hopper-v5 at frame skip 2
    assert rows >= train_lengths.sum() and rows >= 400  # the last episode may still be running
    # replay_rows reads the same stored transitions.
    from mspp_torchrl.diagnostics import replay_rows
    from mspp_torchrl.runs import load_run

    stored = replay_rows(load_run(tmp_path / "hop", envs=False))
    assert stored.shape == (rows,) and int(stored["next", "terminated"].sum()) == ended
    # A wrong index is refused before the long parts run, naming the flag and the entries.
    with pytest.raises(SystemExit) as info:
        diagnose.main(["run", str(tmp_path / "hop"), "--terminal-obs", "11"])
    assert info.value.code == 2
    assert ("diagnose.py: error: --terminal-obs 11: index=11: the observation has 11 entries"
            in capsys.readouterr().err)


@pytest.mark.parametrize(("flags", "message"), [
    (["--foresight-episodes", "-1"], "--foresight-episodes -1: must be >= 0"),
    (["--above", "1.0"], "--above 1.0: needs --terminal-obs INDEX"),
])
def test_run_ablation_refuses_bad_foresight_flags(diagnose, tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit) as info:
        diagnose.main(["run", str(tmp_path), *flags])
    assert info.value.code == 2
    assert message in capsys.readouterr().err


def test_json_is_strict_a_value_that_is_not_a_number_is_null(diagnose):
    # A foresight window that no episode reached is NaN; Python's json writes it as the bare
    # word NaN, which a strict reader (a browser, jq) rejects. strict_json writes null instead.
    curves = {"foresight": {"survival": [1.0, float("nan")], "bounds": (float("-inf"), 0.5)},
              "count": 3, "name": "x"}
    cleaned = diagnose.strict_json(curves)
    assert cleaned == {"foresight": {"survival": [1.0, None], "bounds": [None, 0.5]},
                       "count": 3, "name": "x"}
    text = json.dumps(cleaned, allow_nan=False)
    assert json.loads(text, parse_constant=_no_bare_constant) == cleaned
