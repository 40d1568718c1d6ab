"""The scripts in benchmarks/, end to end at tiny sizes.

Timings are not checked (no wall-clock thresholds): what is checked is that every script runs,
that its JSON (or printed) report has every field with sane values (each side of a ratio
present and positive, the ratio equal to their quotient, counts as configured), and that the
prototypes in the benchmarks compute what the library computes. ``diagnose.py`` and the
full ``sample_efficiency.py`` study have their own tests (tests/test_diagnose.py,
tests/test_sample_efficiency.py).
"""

from __future__ import annotations

import doctest
import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

from mspp_torchrl.precision import CPU_FLAGS, cpu_features, cpu_line

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
SCRIPTS = ["bench_actors", "bench_collect", "bench_phases", "bench_planner", "bench_world_model",
           "diagnose", "gpu_check", "metrics_fingerprint", "sample_efficiency"]


def _load(name: str):
    """A benchmark script as a module of its own (``bench_<name>`` is not a package)."""
    spec = importlib.util.spec_from_file_location(f"_benchmark_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def _restore_threads():
    """The scripts call ``torch.set_num_threads``; later tests get the count back."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def _check_ratio(ratio: float, num: float, den: float):
    assert _positive(num) and _positive(den), (num, den)
    assert ratio == pytest.approx(num / den, rel=1e-9)


def test_every_script_is_covered_and_its_doctests_pass():
    assert sorted(p.stem for p in BENCHMARKS.glob("*.py")) == SCRIPTS
    for name in SCRIPTS:
        module = _load(name)
        failed, _ = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert failed == 0, name


# ------------------------------------------------------------------------------------------
# bench_actors.py
@pytest.fixture(scope="module")
def bench_actors():
    return _load("bench_actors")


def test_bench_actors_tiny_run_with_the_prototypes(bench_actors, tmp_path, capsys):
    out = tmp_path / "actors.json"
    variants = ["ours4_all", "ours4_stepwise", "ours4_bf16"]
    result = bench_actors.main(["--sizes", "16", "--repeats", "1", "--warmup", "0",
                                "--threads", "1", "--variants", *variants,
                                "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["command"].startswith("python benchmarks/bench_actors.py --sizes 16")
    assert result["threads"] == 1 and result["horizon"] == bench_actors.HORIZON
    run = result["runs"]["16"]
    names = ["ours4", "ours1", "torchrl1", *variants]
    med = {}
    for name in names:
        assert run[name]["n"] == 1 and len(run[name]["times_s"]) == 1
        med[name] = run[name]["median_s"]
        assert _positive(med[name]) and run[name]["min_s"] <= med[name] <= run[name]["max_s"]
        assert _positive(run[name]["gemm_gmacs"]) and _positive(run[name]["gflops_per_s"])
    ratios = run["ratios"]
    _check_ratio(ratios["a_ours4_over_torchrl1"], med["ours4"], med["torchrl1"])
    _check_ratio(ratios["b_ours4_over_ours1"], med["ours4"], med["ours1"])
    _check_ratio(ratios["torchrl1_over_ours1"], med["torchrl1"], med["ours1"])
    for name in variants:
        _check_ratio(ratios[f"a_{name}_over_torchrl1"], med[name], med["torchrl1"])
        _check_ratio(ratios[f"b_{name}_over_ours1"], med[name], med["ours1"])
    _check_ratio(ratios["ours4_all_over_ours4"], med["ours4_all"], med["ours4"])
    _check_ratio(ratios["ours4_bf16_over_ours4"], med["ours4_bf16"], med["ours4"])
    # The work model by hand: four agents evaluate only the 15 + 8 + 5 + 4 = 32 deciding
    # actors; when every actor runs at every step (ours4_all), 4 x 15: four times one agent.
    model = result["work_model_macs_per_state_step"]
    rest = model["prior_fwd_bwd"] + model["reward_fwd_bwd"] + model["value_fwd_bwd"]
    one = 15 * (rest + model["actor_fwd_bwd"])
    deciding = (4 * 15 * rest + 32 * model["actor_fwd_bwd"]) / one
    assert ratios["work_b_ours4_over_ours1"] == pytest.approx(deciding)
    assert ratios["work_a_ours4_over_torchrl1"] == pytest.approx(deciding)
    assert ratios["work_ours4_all_over_ours1"] == pytest.approx(4.0)
    for name in ("ours4_stepwise", "ours4_bf16"):
        assert ratios[f"work_{name}_over_ours1"] == pytest.approx(deciding)
    assert run["ours4_all"]["gemm_gmacs"] == pytest.approx(16 * 4 * one / 1e9)
    printed = capsys.readouterr().out
    assert "(a) ours4 / torchrl1" in printed and "ours4_all: (a)" in printed
    _check_cpu(result["cpu"], printed)


@pytest.mark.parametrize("variant", ["AllActorsLoss", "StepwiseHeadsLoss"])
def test_bench_actors_prototypes_equal_the_library(bench_actors, variant):
    """Same weights, same noise: the all-actors path's and the prototype's losses and
    gradients are the library's (to float rounding)."""
    from mspp_torchrl.objectives import PruningActorsLoss
    from mspp_torchrl.world_model import RSSMWorldModel

    wm = RSSMWorldModel(obs_shape=(3,), action_dim=2, state_dim=4, belief_dim=6,
                        hidden_dim=8, embedding_dim=8)
    sizes = dict(repeats=(1, 2, 3), horizon=5, actor_hidden=8, value_hidden=8, init_std=1.0)
    ref = PruningActorsLoss(wm, **sizes)
    proto = getattr(bench_actors, variant)(wm, **sizes)
    proto.load_state_dict(ref.state_dict())
    state, belief = torch.randn(7, 4), torch.randn(7, 6)
    noise = dict(action_noise=torch.randn(3, 7, 5, 2), prior_noise=torch.randn(3, 7, 5, 4))
    expected = ref.losses(ref.imagine(state, belief, **noise))
    if variant == "AllActorsLoss":
        imag = proto.imagine(state, belief, **noise)
        assert imag._fields == ref.imagine(state, belief, **noise)._fields
        got = proto.losses(imag)
        assert set(got.keys()) == set(expected.keys())
    else:
        got = proto.fused(state, belief, **noise)
        assert set(got.keys()) == {k for k in expected.keys() if k.startswith("loss_")}
    for key in got.keys():
        torch.testing.assert_close(got[key], expected[key], msg=key)
    for losses in (expected, got):
        sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
    for (name, p_ref), p_proto in zip(ref.named_parameters(), proto.parameters()):
        torch.testing.assert_close(p_proto.grad, p_ref.grad, msg=name)


# ------------------------------------------------------------------------------------------
# bench_collect.py
def _check_collect(result: dict, engines: list[str], rounds: int, frames_per_round: int):
    assert list(result["engines"]) == engines
    for name, out in result["engines"].items():
        assert len(out["rounds"]) == rounds
        assert out["frames"] == rounds * frames_per_round, name
        assert _positive(out["collect_s"]) and out["startup_s"] >= 0
        _check_ratio(out["steps_per_s"], out["frames"], out["collect_s"])
        assert _positive(out["steps_per_s_median"])
        if out["cpu_s"] is not None:  # psutil installed
            _check_ratio(out["steps_per_cpu_s"], out["frames"], out["cpu_s"])
    for name, ratio in result.get("speedup_vs_sync", {}).items():
        _check_ratio(ratio, result["engines"][name]["steps_per_s"],
                     result["engines"]["sync"]["steps_per_s"])
    assert set(result.get("speedup_vs_sync", {})) == set(engines) - {"sync"}


def test_bench_collect_sync_at_the_debug_preset(tmp_path, capsys):
    from mspp_torchrl.config import PRESETS

    bench = _load("bench_collect")
    out = tmp_path / "collect.json"
    result = bench.main(["--preset", "debug", "--rounds", "2", "--engines", "sync",
                         "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    planner = result["config"]["planner"]
    assert result["config"]["preset"] == "debug"
    assert planner["num_candidates"] == PRESETS["debug"]["num_candidates"]
    # cartpole-balance: 1000 simulator steps = 125 agent steps at the debug frame skip 8.
    _check_collect(result, ["sync"], rounds=2, frames_per_round=1000 // 8)
    printed = capsys.readouterr().out
    assert "debug preset planner" in printed
    _check_cpu(result["cpu"], printed)


@pytest.mark.slow
def test_bench_collect_parallel_engines_at_the_debug_preset(tmp_path):
    bench = _load("bench_collect")
    engines = "sync,multi,ray" if importlib.util.find_spec("ray") else "sync,multi"
    result = bench.main(["--preset", "debug", "--rounds", "1", "--workers", "1",
                         "--engines", engines])
    names = ["sync", "multi(1x1)"] + (["ray(1x1)"] if "ray" in engines else [])
    _check_collect(result, names, rounds=1, frames_per_round=125)


def test_bench_collect_refuses_bad_sizes(capsys):
    bench = _load("bench_collect")
    for argv, message in ((["--rounds", "0"], "--rounds=0: must be >= 1"),
                          (["--workers", "0"], "--workers=0: must be >= 1"),
                          (["--engines", "sync,gpu"], "--engines='sync,gpu'")):
        with pytest.raises(SystemExit) as exit_info:
            bench.main(argv)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# bench_planner.py
TINY_PLANNER = ["--horizon", "3", "--iterations", "2", "--candidates", "16", "--top-k", "4",
                "--state-dim", "4", "--belief-dim", "8", "--hidden-dim", "8",
                "--warmup", "0", "--repeats", "2", "--threads", "1",
                "--matmul-size", "32", "--matmul-repeats", "2"]


def test_bench_planner_tiny_run(tmp_path, capsys):
    bench = _load("bench_planner")
    out = tmp_path / "planner.json"
    result = bench.main([*TINY_PLANNER, "--variants", "mspp_mspp_bf16", "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    names = ["cem_no_grad", "cem_grad", "mspp_planet_fused", "mspp_planet_generic",
             "mspp_mspp_fused", "mspp_mspp_bf16"]
    med = result["seconds_per_action_median"]
    assert list(med) == names
    for name in names:
        assert len(result["seconds_per_action_samples"][name]) == 2
        assert _positive(med[name]) and result["seconds_per_action_min"][name] <= med[name]
        assert _positive(result["achieved_gflops"][name])
    for name in names[2:]:
        _check_ratio(result["ratio_vs_cem_no_grad"][name], med[name], med["cem_no_grad"])
        _check_ratio(result["ratio_vs_cem_grad"][name], med[name], med["cem_grad"])
    _check_ratio(result["ratio_vs_mspp_fused"]["mspp_mspp_bf16"], med["mspp_mspp_bf16"],
                 med["mspp_mspp_fused"])
    assert list(result["first_call_s"]) == ["mspp_mspp_bf16"]
    assert _positive(result["first_call_s"]["mspp_mspp_bf16"])
    assert result["config"]["device"] == "cpu"
    peak = result["matmul_gflops"]
    assert peak["n"] == 32 and peak["peak"] == max(peak["before"], peak["after"]) > 0
    # Matmul FLOPs of one step by hand (2 a multiply-accumulate): prior projector [s, a] 5 -> 8
    # (80), GRU 2 * 3 * 8 * (8 + 8) (768), prior head 8 -> 8 -> 2 x 4 (128 + 128), reward head
    # [s, h] 12 -> 8 -> 8 -> 1 (192 + 128 + 16).
    per_step = result["step_matmul_flops_per_candidate"]
    assert per_step == 80 + 768 + 128 + 128 + 192 + 128 + 16
    # J x H x U candidate-steps per call, plus the chosen plan's H-step rollout for MSPPPlanner.
    assert result["planning_call_gflop"]["cem"] == pytest.approx(per_step * 16 * 3 * 2 / 1e9)
    assert result["planning_call_gflop"]["mspp"] == pytest.approx(
        per_step * (16 * 3 * 2 + 3) / 1e9)
    _check_cpu(result["cpu"], capsys.readouterr().out)


def test_bench_planner_refuses_bad_sizes(capsys):
    bench = _load("bench_planner")
    with pytest.raises(SystemExit):
        bench.main(["--candidates", "4", "--top-k", "8"])
    assert "--top-k=8: must be <= --candidates=4" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(["--matmul-size", "0"])
    assert "--matmul-size=0: must be >= 1" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# bench_world_model.py
def test_bench_world_model_tiny_run(tmp_path, capsys):
    """TorchRL's Dreamer wiring and our prototypes stay valid (the prototypes' losses and
    gradients are checked against ours inside the script)."""
    bench = _load("bench_world_model")
    out = tmp_path / "bench.json"
    args = ("--cases states pixels --repeats-states 1 --repeats-pixels 1 --warmup 0 "
            "--states-batch 2 3 --pixels-batch 1 2 --threads 1 --bf16").split()
    report = bench.main([*args, "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(report))
    assert [r["case"] for r in report["results"]] == ["states", "pixels"]
    assert [(r["batch"], r["seq_len"]) for r in report["results"]] == [(2, 3), (1, 2)]
    for res in report["results"]:
        med = res["median_s"]
        assert set(med) >= {"ours", "torchrl", "ours+unbind", "ours+unbind+precompute",
                            "ours_bf16", "torchrl_bf16"}
        assert ("ours+unbind+onepass" in med) == (res["case"] == "pixels")
        for name, value in med.items():
            assert len(res["times_s"][name]) == 1 and _positive(value)
            _check_ratio(res["ratio_over_torchrl"][name], value, med["torchrl"])
        _check_ratio(res["ratio_ours_over_torchrl"], med["ours"], med["torchrl"])
        assert set(res["prototype_max_rel_diff"]) == set(med) - {
            "ours", "torchrl", "ours_bf16", "torchrl_bf16"}
        assert all(0 <= diff < 1e-4 for diff in res["prototype_max_rel_diff"].values())
        # Same architectures and sizes on both sides: identical parameter counts.
        assert len(set(res["parameters"].values())) == 1, res["parameters"]
    _check_cpu(report["cpu"], capsys.readouterr().out)


# ------------------------------------------------------------------------------------------
# bench_phases.py
def test_bench_phases_at_the_debug_preset(tmp_path, capsys):
    bench = _load("bench_phases")
    out = tmp_path / "phases.json"
    result = bench.main(["--preset", "debug", "--threads", "1", "--repeats", "2", "--warmup",
                         "1", "--act-steps", "3", "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    keys = [f"{phase}/{prec}/1" for phase in ("update", "act") for prec in ("fp32", "bf16")]
    assert sorted(result["median_s"]) == sorted(keys)
    for key in keys:
        assert len(result["times_s"][key]) == 2 and _positive(result["median_s"][key])
        assert result["min_s"][key] <= result["median_s"][key]
    for phase in ("update", "act"):
        _check_ratio(result["ratio_vs_fp32_eager"][f"{phase}/bf16/1"],
                     result["median_s"][f"{phase}/bf16/1"],
                     result["median_s"][f"{phase}/fp32/1"])
        assert len(result["warmup_s"][f"{phase}/fp32"]) == 1
    assert result["ratio_vs_one_thread"] == {}  # one thread count only
    assert result["config"]["batch_size"] == 8 and result["config"]["repeats"] == [1, 2, 3, 4]
    printed = capsys.readouterr().out
    assert "update/bf16/1" in printed
    _check_cpu(result["cpu"], printed)


def test_bench_phases_times_each_imagination_starts_value(capsys):
    bench = _load("bench_phases")
    result = bench.main(["--preset", "debug", "--threads", "1", "--repeats", "2", "--warmup",
                         "0", "--phases", "update", "--precisions", "fp32", "--starts", "8",
                         "2"])
    keys = ["update/fp32@starts8/1", "update/fp32@starts2/1"]
    assert sorted(result["median_s"]) == sorted(keys)
    assert list(result["ratio_vs_first_starts"]) == ["update/fp32@starts2/1"]
    _check_ratio(result["ratio_vs_first_starts"]["update/fp32@starts2/1"],
                 result["median_s"]["update/fp32@starts2/1"],
                 result["median_s"]["update/fp32@starts8/1"])
    assert result["ratio_vs_fp32_eager"] == {}  # fp32 eager is each starts value's own base
    assert result["config"]["imagination_starts"] == 8
    assert "x the first --starts" in capsys.readouterr().out


def test_bench_phases_counts_matmul_flops_by_hand():
    bench = _load("bench_phases")
    a = torch.randn(3, 4, requires_grad=True)
    b = torch.randn(4, 5, requires_grad=True)
    # Forward a @ b: 2 * 3 * 4 * 5 = 120 flops; backward: grad_a = g @ b^T and grad_b = a^T @ g,
    # 120 each.
    assert bench.matmul_gflop(lambda: (a @ b).sum().backward()) * 1e9 == pytest.approx(360)
    with torch.no_grad():
        assert bench.matmul_gflop(lambda: torch.bmm(a.expand(2, 3, 4), b.expand(2, 4, 5))
                                  ) * 1e9 == pytest.approx(240)
        assert bench.matmul_gflop(lambda: a + 1.0) == 0.0  # elementwise ops are not counted


def test_bench_phases_share_of_the_matmul_rate(capsys, monkeypatch):
    bench = _load("bench_phases")
    rates = {1: 50.0, 2: 80.0}  # a different rate per thread count: each pair uses its own
    monkeypatch.setattr(bench, "matmul_rate", lambda size, threads, device: rates[threads])
    result = bench.main(["--preset", "debug", "--threads", "1", "2", "--repeats", "1",
                         "--warmup", "0", "--precisions", "fp32", "bf16", "--starts", "8", "2",
                         "--act-steps", "2", "--flops", "--peak-size", "64"])
    gflop = result["gflop"]
    assert result["matmul_rate_gflops"] == {"1": 50.0, "2": 80.0}
    # Counted once per shape: bf16 reuses fp32's count; 2 start states imagine fewer products
    # than 8.
    assert gflop["update/bf16@starts8"] == gflop["update/fp32@starts8"]
    assert 0 < gflop["update/fp32@starts2"] < gflop["update/fp32@starts8"]
    assert gflop["act/fp32@starts8"] == gflop["act/fp32@starts2"] > 0  # acting imagines nothing
    assert len(result["median_s"]) == 16
    for key, seconds in result["median_s"].items():
        count, threads = gflop["/".join(key.split("/")[:2])], int(key.split("/")[2])
        assert result["achieved_gflops"][key] == pytest.approx(count / seconds)
        assert result["share_of_matmul_rate"][key] == pytest.approx(
            count / seconds / rates[threads])
    assert "of the fp32 matmul rate" in capsys.readouterr().out


def test_bench_phases_counts_eager_variants_first_and_shares_their_counts():
    bench = _load("bench_phases")

    class Stub:
        def __init__(self, name, compiled, starts):
            self.name, self.compiled, self.starts = name, compiled, starts
            self.update = lambda: (name, "update")

    counted = []

    def count(fn):
        name, _ = fn()
        counted.append(name)
        return 3.0 if name.endswith("starts8") else 2.0

    # Compiled variants listed before their eager twins (--compile on off).
    variants = [Stub("fp32+compile@starts8", True, 8), Stub("fp32@starts8", False, 8),
                Stub("fp32+compile@starts2", True, 2), Stub("fp32@starts2", False, 2)]
    out = bench.phase_gflop(variants, ["update"], count)
    assert out == {"update/fp32+compile@starts8": 3.0, "update/fp32@starts8": 3.0,
                   "update/fp32+compile@starts2": 2.0, "update/fp32@starts2": 2.0}
    assert counted == ["fp32@starts8", "fp32@starts2"]  # each eager variant once, no compiled


def test_bench_phases_refuses_bad_sizes(capsys):
    bench = _load("bench_phases")
    for argv, message in ((["--repeats", "0"], "--repeats=0: must be >= 1"),
                          (["--threads", "0"], "--threads=[0]: every count must be >= 1"),
                          (["--starts", "0"], "--starts=[0]: every count must be >= 1"),
                          (["--peak-size", "0"], "--peak-size=0: must be >= 1"),
                          (["--flops", "--compile", "on"],
                           "--flops with --compile on: the products are counted on the eager "
                           "variants; add --compile off")):
        with pytest.raises(SystemExit) as exit_info:
            bench.main(argv)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# gpu_check.py / gpu_check.sh: the CPU dry path (--device cpu --tiny)
def _check_gpu_report(result: dict, parts: list[str]):
    assert result["tiny"] is True and result["machine"]["device"] == "cpu"
    assert result["errors"] == {}, result["errors"]
    assert sorted(result["benchmarks"]) == sorted(p for p in parts if p != "train")
    bench = result["benchmarks"]
    assert bench["bench_actors"]["device"] == "cpu"
    assert {"ours4", "ours4_all", "ours4_bf16"} <= set(bench["bench_actors"]["runs"]["16"])
    assert "mspp_mspp_bf16" in bench["bench_planner"]["seconds_per_action_median"]
    assert {"ours_bf16", "torchrl_bf16"} <= set(
        bench["bench_world_model"]["results"][0]["median_s"])
    assert bench["bench_phases"]["preset"] == "debug"
    assert list(bench["bench_collect"]["engines"]) == ["sync"]
    assert _positive(result["wall_s"])


def test_gpu_check_dry_run_on_cpu_without_the_training_run(tmp_path):
    check = _load("gpu_check")
    out = tmp_path / "gpu.json"
    result = check.main(["--device", "cpu", "--tiny", "--skip", "train", "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    _check_gpu_report(result, [p for p in check.PARTS if p != "train"])
    assert "train" not in result
    assert result["machine"]["cpu"] == cpu_features()


@pytest.mark.slow
def test_gpu_check_sh_dry_path_with_the_pixel_run(tmp_path):
    """The shell script's own command with --device cpu --tiny: every part, the tiny
    paper-preset pixel run included (about a minute: it renders pixels on the CPU)."""
    import os
    import subprocess

    out = tmp_path / "gpu.json"
    script = BENCHMARKS / "gpu_check.sh"
    assert os.access(script, os.X_OK)
    # gpu_check.sh fixes --device cuda; its CPU twin is the same command with --device cpu.
    text = script.read_text()
    assert "benchmarks/gpu_check.py --device cuda --json" in text
    proc = subprocess.run([sys.executable, str(BENCHMARKS / "gpu_check.py"), "--device", "cpu",
                           "--tiny", "--json", str(out)], capture_output=True, text=True,
                          timeout=900, cwd=BENCHMARKS.parent)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    from_module = _load("gpu_check")
    _check_gpu_report(result, list(from_module.PARTS))
    train = result["train"]
    assert train["command"].startswith("mspp-train preset=paper ")
    assert "video=false" in train["command"] and "total_env_steps=375" in train["command"]
    assert train["env_steps"] == 375 and train["updates"] == 2 and train["device"] == "cpu"
    assert set(train["seconds"]) == {"update", "collect", "evaluate"}
    assert all(v > 0 for v in train["seconds"].values())
    _check_ratio(train["seconds_per_update"], train["seconds"]["update"], train["updates"])
    _check_ratio(train["acting_steps_per_s"], train["env_steps"], train["seconds"]["collect"])
    _check_ratio(train["updates_per_s"], train["updates"], train["seconds"]["update"])
    assert result["machine"]["cpu"] == cpu_features()


def test_gpu_check_refuses_cuda_without_a_gpu(capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    check = _load("gpu_check")
    with pytest.raises(SystemExit) as exit_info:
        check.main(["--device", "cuda", "--json", "unused.json"])
    assert exit_info.value.code == 2
    assert "--device=cuda: CUDA is not available" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# sample_efficiency.py (the study itself: tests/test_sample_efficiency.py)
@pytest.fixture()
def study():
    return _load("sample_efficiency")


def test_sample_efficiency_dry_run_prints_every_run(study, tmp_path, capsys):
    argv = ["--results-dir", str(tmp_path), "--algos", "mspp", "planet", "--seeds", "0", "1",
            "--dry-run", "--", "total_env_steps=500"]
    assert study.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    # Longest first (MSPP before PlaNet), seeds interleaved; all fresh.
    assert [line.split(" ", 1)[0] for line in lines] == [
        "mspp_seed0", "mspp_seed1", "planet_seed0", "planet_seed1"]
    for line in lines:
        label = line.split(" ", 1)[0]
        algo, seed = label.split("_seed")
        assert "[fresh]" in line and "-m mspp_torchrl.pipeline" in line
        # The extra override replaces the study's budget; exactly one of each key.
        for item in (f"algo={algo}", f"seed={seed}", "env=dmc:cartpole-balance",
                     "preset=cpu", "total_env_steps=500", "video=false", f"name={label}"):
            assert f" {item}" in line, (item, line)
        assert line.count("total_env_steps=") == 1
    assert not (tmp_path / "cartpole-balance").exists()  # a dry run writes nothing


def test_sample_efficiency_writes_repo_relative_paths(study, tmp_path, monkeypatch, capsys):
    # A study under the repository root names its paths relative to the root: the command in
    # command.txt and table.md, and the logs in the console output (committed as
    # pool_output.txt).
    monkeypatch.setattr(study, "REPO_ROOT", tmp_path.resolve())
    monkeypatch.setattr(study, "_command", lambda run, status: [sys.executable, "-c", "pass"])
    results = tmp_path / "results"
    argv = ["--results-dir", str(results), "--algos", "dreamer", "--seeds", "0",
            "--workers", "1"]
    assert study.main(argv) == 1  # the stand-in run exits without finishing
    command = "python benchmarks/sample_efficiency.py --results-dir results --algos dreamer " \
              "--seeds 0 --workers 1"
    study_dir = results / "cartpole-balance"
    assert (study_dir / "command.txt").read_text() == command + "\n"
    assert f"Command: `{command}`" in (study_dir / "table.md").read_text()
    captured = capsys.readouterr()
    assert "(log: results/cartpole-balance/logs/dreamer_seed0.log)" in captured.out
    assert "see results/cartpole-balance/logs/dreamer_seed0.log" in captured.err
    assert str(tmp_path) not in captured.out + captured.err
    # --report-only keeps the recorded command.
    assert study.main([*argv, "--report-only"]) == 0
    assert f"Command: `{command}`" in (study_dir / "table.md").read_text()


def test_metrics_fingerprint_of_a_short_run_equals_itself_and_sees_a_change(
        tmp_path, capsys, monkeypatch):
    fp = _load("metrics_fingerprint")
    out = tmp_path / "fp.json"
    args = ["--runs", "debug-planet", "--override", "total_env_steps=250"]
    assert fp.main([*args, "--json", str(out)]) == 0
    prints = json.loads(out.read_text())
    files = prints["debug-planet"]
    assert "eval/return_mean.csv" in files and "train/episode_return.csv" in files
    assert not any(name.startswith("time/") for name in files)
    # The same run again is identical (a second real run: the training is deterministic).
    assert fp.main([*args, "--compare", str(out)]) == 0
    # A changed fingerprint is reported and fails (the run's files replayed, not retrained).
    replayed = dict(files)
    monkeypatch.setattr(fp, "run_one", lambda name, root, extra: replayed)
    prints["debug-planet"]["eval/return_mean.csv"] = "0" * 64
    out.write_text(json.dumps(prints))
    assert fp.main([*args, "--compare", str(out)]) == 1
    assert "debug-planet: eval/return_mean.csv differs" in capsys.readouterr().out


def _check_cpu(info: dict, printed: str) -> None:
    """A benchmark's JSON names this machine's CPU and its bf16/AMX flags, and its output
    prints them (issue 21: every speed figure names the CPU)."""
    assert info == cpu_features()
    assert cpu_line(info) in printed.splitlines()
    if info["flags"] is not None:
        assert set(info["flags"]) == set(CPU_FLAGS)
