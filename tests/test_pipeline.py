"""End-to-end runs of the training pipeline on the debug preset (subprocesses, CPU)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import imageio.v2 as imageio
import pytest
import torch
from helpers import SCALARS, read_scalars

from mspp_torchrl.checkpoint import load_checkpoint
from mspp_torchrl.diagnostics import reference_returns
from mspp_torchrl.precision import cpu_features
from mspp_torchrl.runs import eval_seed

SUMMARY_FIELDS = {
    "config", "versions", "git_commit", "device", "cpu", "wall_time_s", "env_steps",
    "final_eval", "paths",
}


def run_cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mspp_torchrl.pipeline", "preset=debug", "progress=false",
         *args],
        capture_output=True, text=True, timeout=timeout,
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="module")
def mspp_run(runs) -> Path:
    """One uninterrupted debug run of algo=mspp, shared by the output and resume tests."""
    run_dir = runs / "mspp"
    proc = run_cli("algo=mspp", f"name={run_dir}", "video=true")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "eval return" in proc.stdout
    (runs / "mspp.stdout").write_text(proc.stdout)
    (runs / "mspp.stderr").write_text(proc.stderr)
    return run_dir


def check_outputs(run_dir: Path, algo: str, video: bool = False) -> None:
    scalars = read_scalars(run_dir)
    expected = {"train/episode_return.csv", "eval/return_mean.csv", "eval/return_std.csv",
                "train/loss_model_reco.csv", "train/loss_model_reward.csv",
                "train/loss_model_kl.csv", "train/kl.csv"}
    if algo == "mspp":
        expected |= {f"train/loss_actor_{i}.csv" for i in (1, 2, 3, 4)}
        expected |= {f"plan/topk_share_{i}.csv" for i in (1, 2, 3, 4)}
    elif algo == "dreamer":
        expected |= {"train/loss_actor_1.csv", "train/loss_value_1.csv"}
        assert "train/loss_actor_2.csv" not in scalars
    else:
        assert not any("loss_actor" in name for name in scalars)
    assert expected <= set(scalars), sorted(expected - set(scalars))
    # Debug preset: 2 seed + 4 trained episodes of 125 steps; eval after trained 2 and 4.
    returns = [line.split(",") for line in scalars["train/episode_return.csv"].split()]
    assert [int(step) for step, _ in returns] == [125, 250, 375, 500, 625, 750]
    evals = [line.split(",") for line in scalars["eval/return_mean.csv"].split()]
    assert [int(step) for step, _ in evals] == [500, 750]

    assert (run_dir / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    videos = sorted((run_dir / "videos").glob("*.mp4"))
    if not video:  # the debug preset's video=false
        assert videos == []
    else:
        assert [v.name for v in videos] == ["eval_00004.mp4", "eval_00006.mp4"]
        assert all(v.stat().st_size > 1000 for v in videos)
        # Watchable: video_size 256 x 256 (the observations stay 64 x 64), the whole
        # episode (125 steps).
        frames = imageio.mimread(videos[-1])
        assert len(frames) == 126 and frames[0].shape == (256, 256, 3)
    # No empty folders of TorchRL's CSVLogger beside metrics/scalars.
    assert sorted(p.name for p in (run_dir / "metrics").iterdir()) == ["scalars"]
    check_references(run_dir)

    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert state["state"]["episodes"] == 6 and state["state"]["env_steps"] == 750
    assert all(torch.isfinite(v).all() for v in state["world_model"].values())

    summary = json.loads((run_dir / "summary.json").read_text())
    assert SUMMARY_FIELDS <= set(summary)
    assert summary["cpu"] == cpu_features()  # model, logical CPUs, bf16/AMX flags
    assert summary["config"]["algo"] == algo and summary["env_steps"] == 750
    assert set(summary["versions"]) >= {"torch", "torchrl", "tensordict", "mspp_torchrl"}
    assert summary["device"] == "cpu"
    # precision=fp32 (the default) for every part; compile off.
    assert summary["precision"] == {"update": "fp32", "planner": "fp32"}
    assert summary["compile"] is False
    # The seconds of each phase are the sums of their time/*_s rows.
    for phase in ("update", "collect", "evaluate"):
        rows = scalars[f"time/{phase}_s.csv"].split()
        assert summary["seconds"][phase] == pytest.approx(
            sum(float(row.split(",")[1]) for row in rows), rel=1e-6)
    final = summary["final_eval"]
    assert float(evals[-1][1]) == pytest.approx(final["return_mean"])
    assert final["return_std"] >= 0
    for key in ("plot", "video", "checkpoint") if video else ("plot", "checkpoint"):
        assert Path(summary["paths"][key]).is_file(), key
    if not video:
        assert summary["paths"]["video"] is None
    assert json.loads((run_dir / "config.json").read_text())["algo"] == algo


def check_references(run_dir: Path) -> None:
    """references.json: the reference policies on the run's evaluation episodes."""
    saved = json.loads((run_dir / "references.json").read_text())
    assert {k: saved[k] for k in ("env", "frame_skip", "from_pixels", "episodes", "seed")} == {
        "env": "dmc:cartpole-balance", "frame_skip": 8, "from_pixels": False, "episodes": 1,
        "seed": eval_seed(0)}
    assert set(saved["policies"]) == {"zero", "random", "scripted"}
    expected = reference_returns("dmc:cartpole-balance", frame_skip=8, episodes=1,
                                 seed=eval_seed(0))
    assert saved["policies"] == expected  # the same episodes, the same numbers
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["paths"]["references"] == str(run_dir / "references.json")
    assert summary["simulator_steps"] == 8 * summary["env_steps"]


def test_mspp_debug_run_writes_every_output(mspp_run):
    check_outputs(mspp_run, "mspp", video=True)


def test_a_run_without_progress_bar_prints_one_line_per_evaluation(runs, mspp_run):
    stderr, stdout = (runs / "mspp.stderr").read_text(), (runs / "mspp.stdout").read_text()
    evals = [line.split(",") for line in
             (mspp_run / SCALARS / "eval" / "return_mean.csv").read_text().split()]
    lines = [line for line in stderr.splitlines() if " eval at " in line]
    assert len(lines) == len(evals) == 2, stderr
    for line, (step, value), episodes in zip(lines, evals, (4, 6)):
        pattern = (rf"mspp-train: eval at {step}/750 agent steps \({int(step) * 8} simulator "
                   rf"steps, {episodes} episodes\): return {float(value):.1f} \+- 0\.0; "
                   r"elapsed \d+:\d\d:\d\d, ETA \d+:\d\d:\d\d$")
        assert re.fullmatch(pattern, line), line
    assert lines[-1].endswith("ETA 0:00:00")
    # mspp-train's own lines only: no TorchRL storage INFO line, no colour codes.
    assert "LazyTensorStorage" not in stderr + stdout and "\x1b[" not in stderr + stdout
    assert "750 agent steps (6000 simulator steps)" in stdout


def test_references_leave_every_random_stream_as_it_was(tmp_path):
    import random
    from types import SimpleNamespace

    import numpy as np

    from mspp_torchrl.config import make_config
    from mspp_torchrl.session import Session

    cfg = make_config("debug")
    fake = SimpleNamespace(run_dir=tmp_path, cfg=cfg, run=SimpleNamespace(eval_seed=eval_seed(0)))
    torch.manual_seed(5), np.random.seed(5), random.seed(5)
    expected = torch.rand(3), np.random.rand(3), random.random()
    torch.manual_seed(5), np.random.seed(5), random.seed(5)
    Session.save_references(fake)
    got = torch.rand(3), np.random.rand(3), random.random()
    assert torch.equal(got[0], expected[0]) and (got[1] == expected[1]).all()
    assert got[2] == expected[2]
    saved = json.loads((tmp_path / "references.json").read_text())
    assert saved["seconds"] > 0 and set(saved["policies"]) == {"zero", "random", "scripted"}
    before = (tmp_path / "references.json").read_bytes()
    Session.save_references(fake)  # once per run: a resumed run keeps the file
    assert (tmp_path / "references.json").read_bytes() == before


@pytest.mark.parametrize("algo", ["dreamer", "planet"])
def test_baseline_debug_runs_write_every_output(runs, algo):
    run_dir = runs / algo
    proc = run_cli(f"algo={algo}", f"name={run_dir}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    check_outputs(run_dir, algo)


def test_a_second_run_with_the_same_name_does_not_overwrite(mspp_run):
    before = {p: p.stat().st_mtime_ns for p in mspp_run.rglob("*") if p.is_file()}
    proc = run_cli(f"name={mspp_run}")
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "name=" in lines[0] and "already exists" in lines[0]
    after = {p: p.stat().st_mtime_ns for p in mspp_run.rglob("*") if p.is_file()}
    assert before == after


def test_stopped_and_resumed_run_logs_exactly_what_an_uninterrupted_one_does(runs, mspp_run):
    run_dir = runs / "resumed"
    # Stop after the first trained episode (2 seed episodes + 1), i.e. in the middle of the
    # eval/checkpoint schedule, then continue.
    proc = run_cli(f"name={run_dir}", "stop_after_episodes=3")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"resume={run_dir}" in proc.stdout
    assert not (run_dir / "summary.json").exists()
    assert load_checkpoint(run_dir / "checkpoint.pt")["state"]["episodes"] == 3
    proc = run_cli(f"resume={run_dir}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    expected, got = read_scalars(mspp_run), read_scalars(run_dir)
    assert sorted(expected) == sorted(got)
    # Every scalar but the wall-clock seconds of each phase (time/*) is reproduced exactly.
    timing = {name for name in expected if name.startswith("time/")}
    assert timing == {"time/update_s.csv", "time/collect_s.csv", "time/evaluate_s.csv"}
    different = [name for name in expected if expected[name] != got[name]
                 and name not in timing]
    assert not different, different
    steps = [[line.split(",")[0] for line in table[name].split()]
             for table in (expected, got) for name in sorted(timing)]
    assert steps[:3] == steps[3:]  # the same rows, at the same steps
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final_eval"] == json.loads((mspp_run / "summary.json").read_text())[
        "final_eval"]


def test_resume_refuses_identity_changes(mspp_run):
    proc = subprocess.run(
        [sys.executable, "-m", "mspp_torchrl.pipeline", f"resume={mspp_run}", "batch_size=3"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2 and "batch_size=" in proc.stderr


def test_sigterm_writes_a_loadable_checkpoint_and_exits_0(runs):
    run_dir = runs / "sigterm"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mspp_torchrl.pipeline", "preset=debug", "progress=false",
         f"name={run_dir}", "total_env_steps=100000", "video=false"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    returns = run_dir / SCALARS / "train" / "episode_return.csv"
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if returns.exists() and len(returns.read_text().split()) >= 3:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-3000:]
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    assert "SIGTERM" in out and f"resume={run_dir}" in out
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert state["state"]["episodes"] >= 3
    rows = len(returns.read_text().split())
    assert state["logs"]["scalars/train/episode_return.csv"] == returns.stat().st_size
    assert rows == state["state"]["episodes"]


def test_non_finite_loss_stops_with_exit_3_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    from mspp_torchrl import pipeline
    from mspp_torchrl.world_model import WorldModelLoss

    calls = {"n": 0}
    original = WorldModelLoss.forward

    def poisoned(self, tensordict):
        out = original(self, tensordict)
        calls["n"] += 1
        if calls["n"] >= 8:  # update step 8: after the checkpoint of episode 3
            out["loss_model_reward"] = out["loss_model_reward"] * float("nan")
        return out

    monkeypatch.setattr(WorldModelLoss, "forward", poisoned)
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    run_dir = tmp_path / "nan"
    try:
        code = pipeline.main(["preset=debug", "progress=false", "video=false",
                              f"name={run_dir}", "checkpoint_every=1"])
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)
    assert code == pipeline.EXIT_NON_FINITE == 3
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert state["state"]["episodes"] == 3 and state["state"]["updates"] == 5
    assert all(torch.isfinite(v).all() for v in state["world_model"].values())
    assert not (run_dir / "summary.json").exists()


def test_non_finite_message_names_the_loss_and_step(tmp_path, monkeypatch, capsys):
    from mspp_torchrl import pipeline
    from mspp_torchrl.world_model import WorldModelLoss

    original = WorldModelLoss.forward

    def poisoned(self, tensordict):
        out = original(self, tensordict)
        out["loss_model_kl"] = out["loss_model_kl"] + float("inf")
        return out

    monkeypatch.setattr(WorldModelLoss, "forward", poisoned)
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    try:
        code = pipeline.main(["preset=debug", "progress=false", "video=false",
                              f"name={tmp_path / 'inf'}"])
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)
    err = capsys.readouterr().err
    assert code == 3
    assert "loss_model_kl=inf" in err and "update step 1" in err


def test_main_print_config_prints_the_resolved_yaml_and_runs_nothing(tmp_path, capsys):
    import yaml

    from mspp_torchrl import pipeline
    from mspp_torchrl.config import config_to_dict, make_config

    args = ["batch_size=4", "preset=debug", "seed=3", f"runs_root={tmp_path}"]
    assert pipeline.main([*args, "--print-config"]) == 0
    out = capsys.readouterr().out
    printed = yaml.safe_load(out)
    # The preset applied under the explicit overrides, every field, in the dataclass's order.
    expected = config_to_dict(make_config("debug", batch_size=4, seed=3, runs_root=str(tmp_path)))
    assert printed == expected and list(printed) == list(expected)
    assert (printed["batch_size"], printed["seq_len"], printed["seed"]) == (4, 10, 3)
    assert pipeline.main(["--cfg", "job", *args]) == 0  # Hydra's spelling, anywhere on the line
    assert capsys.readouterr().out == out
    assert not any(tmp_path.iterdir()), "--print-config must not create a run directory"
    # Validated: an invalid value is refused as without the flag; only --cfg job exists.
    assert pipeline.main([*args, "top_k=64", "--print-config"]) == pipeline.EXIT_CONFIG
    assert "top_k=64: must be <= num_candidates (32)" in capsys.readouterr().err
    assert pipeline.main([*args, "--cfg", "hydra"]) == pipeline.EXIT_CONFIG
    assert "only '--cfg job'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_debug_preset_learns_cartpole_balance(tmp_path):
    """A learning check (not a timing check): the trained policy beats random actions."""
    from mspp_torchrl.config import make_config
    from mspp_torchrl.envs import make_env

    cfg = make_config("debug")
    env = make_env("dmc:cartpole-balance", frame_skip=cfg.frame_skip, seed=123)
    torch.manual_seed(123)
    random_returns = [float(env.rollout(1000)["next", "reward"].sum()) for _ in range(5)]
    env.close()
    random_mean = sum(random_returns) / len(random_returns)

    run_dir = tmp_path / "learn"
    proc = run_cli(f"name={run_dir}", *LEARNING_OVERRIDES, "video=false", timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    final = json.loads((run_dir / "summary.json").read_text())["final_eval"]
    assert final["return_mean"] > random_mean + 50, (final, random_returns)


#: The learning check: the debug preset with more world-model updates per episode, a larger
#: planner and a 12-episode budget (PlaNet, the cheapest of the three per update). It shows that
#: training learns (measured in docs/guides/presets.md), not that it solves the task.
LEARNING_OVERRIDES = (
    "algo=planet", "total_env_steps=1500", "collect_interval=100", "batch_size=16",
    "seq_len=20", "num_candidates=200", "top_k=20", "optim_steps=5", "planning_horizon=8",
    "hidden_dim=64", "belief_dim=64", "embedding_dim=64", "state_dim=16", "eval_every=100",
    "eval_episodes=3",
)


def test_update_step_imagines_from_a_subset_of_start_states(monkeypatch):
    """imagination_starts: a random subset of the B x L posterior latents (without repeats)."""
    from mspp_torchrl.config import make_config
    from mspp_torchrl.objectives import PruningActorsLoss
    from mspp_torchrl.pipeline import make_optimizers, update_step
    from mspp_torchrl.runs import build_run

    seen = []
    original = PruningActorsLoss.imagine

    def spy(self, state, belief, **kwargs):
        seen.append((state.shape, state.clone()))
        return original(self, state, belief, **kwargs)

    monkeypatch.setattr(PruningActorsLoss, "imagine", spy)
    torch.manual_seed(0)
    for starts, expected in ((None, 80), (12, 12), (500, 80)):
        run = build_run(make_config("debug", imagination_starts=starts), envs=False)
        batch = _random_batch(run)
        update_step(run, make_optimizers(run), batch)
        shape, state = seen[-1]
        assert shape == (expected, run.cfg.state_dim)
        posterior = batch["next", "state"].reshape(-1, run.cfg.state_dim)
        # Every start state is one of the batch's posterior states, none twice.
        match = (state[:, None] == posterior[None]).all(-1)
        assert bool(match.any(1).all()) and len({int(i) for i in match.float().argmax(1)}) == (
            expected)


def test_update_step_optimises_every_world_model_loss_term():
    """A new ``loss_model_*`` term of the world-model loss is optimised, not only logged: its
    gradient (d/dp 0.5 * ||p||^2 = p) is added to the parameter's, and it is logged."""
    from mspp_torchrl.config import make_config
    from mspp_torchrl.pipeline import make_optimizers, update_step
    from mspp_torchrl.runs import build_run

    class WithExtraTerm(torch.nn.Module):
        def __init__(self, loss, param):
            super().__init__()
            self.loss, self.param = loss, param

        def forward(self, batch):
            out = self.loss(batch)
            out["loss_model_extra"] = 0.5 * self.param.pow(2).sum()
            return out

    def one_update(extra: bool):
        torch.manual_seed(0)  # the same weights, batch and posterior samples in both updates
        # planet: no agents; an unreachable clip: the gradients are not rescaled.
        run = build_run(make_config("debug", algo="planet", grad_clip=1e9), envs=False)
        batch = _random_batch(run)
        param = next(run.world_model.parameters())
        before = param.detach().clone()
        if extra:
            run.world_model_loss = WithExtraTerm(run.world_model_loss, param)
        out = update_step(run, make_optimizers(run), batch)
        grad = torch.zeros_like(param) if param.grad is None else param.grad.clone()
        return before, grad, out

    before, grad, out = one_update(extra=False)
    before_x, grad_x, out_x = one_update(extra=True)
    assert torch.equal(before, before_x)
    assert "loss_model_extra" not in out
    assert out_x["loss_model_extra"] == pytest.approx(0.5 * float(before.pow(2).sum()))
    torch.testing.assert_close(grad_x - grad, before)
    assert {k: v for k, v in out_x.items() if k != "loss_model_extra"}.keys() == out.keys()


def test_progress_bar_shows_the_sum_of_every_model_loss_term(tmp_path):
    from mspp_torchrl.config import make_config
    from mspp_torchrl.session import LoopState, Session

    session = Session(make_config("debug"), None, tmp_path, LoopState(), {}, None, None)
    session.record_update({"loss_model_reco": 1.0, "loss_model_kl": 2.0,
                           "loss_model_extra": 4.0, "loss_actor_1": 100.0})
    assert session.postfix["wm"] == "7"
    assert session.state.phase_sums["loss_model_extra"] == 4.0


def _random_batch(run):
    from tensordict import TensorDict

    b, length = run.cfg.batch_size, run.cfg.seq_len
    return TensorDict({
        "observation": torch.randn(b, length, 5), "action": torch.rand(b, length, 1) * 2 - 1,
        "next": {"observation": torch.randn(b, length, 5), "reward": torch.rand(b, length, 1)},
    }, [b, length])


def test_pretrain_updates_come_before_the_first_trained_episode(tmp_path):
    from mspp_torchrl.config import make_config
    from mspp_torchrl.pipeline import train

    threads = torch.get_num_threads()
    try:
        summary = train(make_config("debug", algo="planet", pretrain_updates=7, video=False,
                                    progress=False, runs_root=str(tmp_path), name="p"))
    finally:
        torch.set_num_threads(threads)
    cfg = summary["config"]
    trained = summary["episodes"] - cfg["seed_episodes"]
    assert summary["updates"] == 7 + cfg["collect_interval"] * trained
    # The first update phase (logged at the first trained episode) averaged 7 + C updates:
    # its world-model losses exist from that episode on, not before.
    reco = (tmp_path / "p" / SCALARS / "train" / "loss_model_reco.csv").read_text().split()
    assert [int(line.split(",")[0]) for line in reco][0] == 125 * (cfg["seed_episodes"] + 1)
