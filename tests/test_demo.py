"""``make demo``: its run, and the references it prints on the same evaluation episodes."""

from __future__ import annotations

import re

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


def test_demo_overrides_are_the_cpu_preset_on_cartpole_balance_with_kl_balancing():
    cfg = parse_overrides(list(demo.DEMO_OVERRIDES))
    assert (cfg.preset, cfg.algo, cfg.env) == ("cpu", "mspp", "dmc:cartpole-balance")
    assert cfg.kl_balance == 0.8
    # Everything else is the cpu preset.
    preset = parse_overrides(["preset=cpu", "algo=mspp", "env=dmc:cartpole-balance"])
    changed = {k for k, v in vars(cfg).items() if vars(preset)[k] != v}
    assert changed == {"total_env_steps", "eval_every", "checkpoint_every", "kl_balance"}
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
    # The zero-action policy keeps an upright pole up for most of the reward.
    assert float(rows["zero"]) > 600
    verdict = "above" if float(rows["mspp"]) > float(rows["zero"]) else "not above"
    assert f"mspp is {verdict} the zero-action policy" in out
    assert (run_dir / "summary.json").is_file()


def test_demo_rejects_a_bad_override(capsys):
    assert demo.main(["batch_size=0"]) == 2
    assert "batch_size" in capsys.readouterr().err
