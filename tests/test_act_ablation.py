"""benchmarks/act_ablation.py rebuilds a run's models exactly: acting with the actor alone on
the run's evaluation seed reproduces the run's own final evaluation, episode for episode."""

import importlib.util
import json
from pathlib import Path

import pytest

from mspp_torchrl.config import make_config
from mspp_torchrl.pipeline import train

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "act_ablation.py"


@pytest.fixture(scope="module")
def ablation():
    spec = importlib.util.spec_from_file_location("act_ablation", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_actor_variant_reproduces_the_runs_final_evaluation(ablation, tmp_path):
    # eval_every larger than the run: the only evaluation is the final one, on a fresh eval
    # env, so its episodes start where the ablation's fresh env (same seed) starts.
    cfg = make_config("debug", algo="dreamer", eval_every=1000, eval_episodes=2, video=False,
                      progress=False, runs_root=str(tmp_path), name="run")
    summary = train(cfg)
    assert summary["status"] == "finished"
    out = tmp_path / "ablation.json"
    assert ablation.main([str(tmp_path / "run"), "--episodes", "2", "--open-loop", "5",
                          "--json", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert set(results) == {"planner", "planner+value", "actor", "open_loop"}
    # mode="dreamer" acts with tanh(mean) of agent i = 1: the run's own evaluation policy.
    assert results["actor"]["returns"] == pytest.approx(summary["final_eval"]["returns"],
                                                        abs=1e-4)
    for name in ("planner", "planner+value"):
        returns = results[name]["returns"]
        assert len(returns) == 2 and all(0.0 <= r <= 125 * 8 for r in returns)
    check = results["open_loop"]
    assert check["windows"] >= 1 and check["steps"] == 5
    assert check["mean_abs_reward_error"] >= 0.0


def test_planet_run_is_refused_with_the_argument_named(ablation, tmp_path, capsys):
    run = tmp_path / "planet_run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algo": "planet", "preset": "debug"}))
    (run / "checkpoint.pt").write_bytes(b"")
    assert ablation.main([str(run)]) == 2
    assert "run_dir=" in capsys.readouterr().err
    assert ablation.main([str(tmp_path / "missing")]) == 2
    assert "no checkpoint.pt" in capsys.readouterr().err
    assert ablation.main([str(run), "--episodes", "0"]) == 2
    assert "--episodes=0: must be >= 1" in capsys.readouterr().err
    assert ablation.main([str(run), "--open-loop", "-1"]) == 2
    assert "--open-loop=-1: must be >= 0" in capsys.readouterr().err
