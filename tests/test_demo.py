"""``make demo``: its run, and the references it prints on the same evaluation episodes."""

from __future__ import annotations

import json
import logging
import re
import subprocess
import sys

import pytest

from mspp_torchrl import demo
from mspp_torchrl.config import parse_overrides
from mspp_torchrl.diagnostics import reference_returns
from mspp_torchrl.runs import eval_seed

# A tiny version of the demo: its overrides, then smaller sizes (later overrides win).
TINY = ("total_env_steps=375", "seed_episodes=2", "collect_interval=2", "batch_size=4",
        "seq_len=8", "hidden_dim=16", "belief_dim=16", "state_dim=4", "embedding_dim=16",
        "actor_hidden=16", "imagination_horizon=3", "imagination_starts=8",
        "planning_horizon=3", "num_candidates=8", "top_k=2", "optim_steps=1",
        "eval_episodes=2", "video=false", "num_threads=1", "progress=false")


def test_demo_overrides_are_the_cpu_preset_on_cartpole_swingup():
    cfg = parse_overrides(list(demo.DEMO_OVERRIDES))
    assert (cfg.preset, cfg.algo, cfg.env) == ("cpu", "mspp", "dmc:cartpole-swingup")
    # Everything else is the cpu preset (the recipe of the swing-up study), but the budget.
    preset = parse_overrides(["preset=cpu", "algo=mspp", "env=dmc:cartpole-swingup"])
    changed = {k for k, v in vars(cfg).items() if vars(preset)[k] != v}
    assert changed == {"total_env_steps", "eval_every", "checkpoint_every"}
    assert cfg.total_env_steps == demo.DEMO_ENV_STEPS
    # 5 seed episodes + 10 trained episodes of 1000 / frame_skip agent steps.
    assert demo.DEMO_ENV_STEPS == (cfg.seed_episodes + 10) * (1000 // cfg.frame_skip)


def test_demo_prints_its_return_beside_the_references_on_the_same_episodes(tmp_path, capsys):
    run_dir = tmp_path / "demo_run"
    assert demo.main([*TINY, f"name={run_dir}"]) == 0
    out = capsys.readouterr().out
    rows = dict(re.findall(r"demo:\s+(\w+)\s+(-?[\d.]+) \+-", out))
    assert set(rows) == {"mspp", "zero", "random", "scripted"}, out
    cfg = parse_overrides([*demo.DEMO_OVERRIDES, *TINY])
    refs = reference_returns(cfg.env, frame_skip=cfg.frame_skip, episodes=2,
                             seed=eval_seed(cfg.seed))
    for name in ("zero", "random", "scripted"):
        assert float(rows[name]) == pytest.approx(refs[name]["mean"], abs=0.05)
    # On swing-up the pole starts hanging: doing nothing earns almost nothing, random actions
    # swing it a little, so random is the bar (the scripted controller is not: it is
    # written for cartpole).
    assert float(rows["zero"]) < 10 < float(rows["random"]) < float(rows["scripted"])
    # The verdict compares the unrounded means the run saved (its final evaluation and the
    # references), and prints them rounded.
    final = json.loads((run_dir / "summary.json").read_text())["final_eval"]["return_mean"]
    saved = json.loads((run_dir / "references.json").read_text())["policies"]
    verdict = "above" if final > saved["random"]["mean"] else "not above"
    assert (f"mspp is {verdict} the best reference that knows nothing of the task, random "
            f"({rows['mspp']} vs {rows['random']})") in out
    assert float(rows["mspp"]) == pytest.approx(final, abs=0.05)
    # The numbers printed are those the run saved in references.json.
    for name in ("zero", "random", "scripted"):
        assert float(rows[name]) == pytest.approx(saved[name]["mean"], abs=0.05)
    assert f"demo: references      {run_dir}/references.json" in out
    assert "375 agent steps (3000 simulator steps at frame skip 8)" in out
    # make demo's entry point drops TorchRL's storage INFO line (a filter on its logger).
    record = logging.LogRecord("torchrl", logging.INFO, __file__, 1,
                               "Initialized LazyTensorStorage with torch.Size([4]) shape",
                               None, None)
    assert not logging.getLogger("torchrl").filter(record)


def test_best_reference_is_the_better_of_zero_and_random_never_the_scripted_controller():
    refs = {"zero": {"mean": 742.6}, "random": {"mean": 259.1}, "scripted": {"mean": 999.8}}
    assert demo.best_reference(refs) == "zero"
    refs["random"]["mean"] = 800.0
    assert demo.best_reference(refs) == "random"
    with pytest.raises(ValueError, match="refs: no 'random' entry"):
        demo.best_reference({"zero": {"mean": 1.0}, "scripted": {"mean": 2.0}})


def test_demo_reads_the_saved_references_instead_of_recomputing(tmp_path):
    cfg = parse_overrides([*demo.DEMO_OVERRIDES, *TINY])
    fake = {"zero": {"mean": 1.0, "std": 0.0, "returns": [1.0, 1.0]}}
    header = {"env": cfg.env, "frame_skip": cfg.frame_skip, "from_pixels": cfg.from_pixels,
              "episodes": cfg.eval_episodes, "seed": eval_seed(cfg.seed)}
    (tmp_path / "references.json").write_text(json.dumps({**header, "policies": fake}))
    assert demo.run_references(cfg, tmp_path) == fake
    # saved for other evaluation episodes: recomputed
    (tmp_path / "references.json").write_text(json.dumps(
        {**header, "seed": 1, "policies": fake}))
    assert set(demo.run_references(cfg, tmp_path)) == {"zero", "random", "scripted"}


def test_storage_info_lines_are_dropped_by_the_entry_points_only():
    code = ("import logging, mspp_torchrl.pipeline, mspp_torchrl.demo\n"
            "from mspp_torchrl.console import quiet_storage_logs\n"
            "log = logging.getLogger('torchrl')\n"
            "r = logging.LogRecord('torchrl', logging.INFO, 'x', 1, "
            "'Initialized LazyTensorStorage with torch.Size([4]) shape', None, None)\n"
            "before = bool(log.filter(r))\n"
            "quiet_storage_logs()\n"
            "print(before, bool(log.filter(r)))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    assert out.split() == ["True", "False"]  # importing changes nothing; the call does


def test_demo_rejects_a_bad_override(capsys):
    assert demo.main(["batch_size=0"]) == 2
    assert "batch_size" in capsys.readouterr().err
