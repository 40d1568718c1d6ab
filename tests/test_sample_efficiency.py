"""benchmarks/sample_efficiency.py: overrides, resume decisions, the report's numbers, and a
tiny end-to-end study that is resumed (not re-run) the second time."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
from torchrl.record.loggers import CSVLogger

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "sample_efficiency.py"


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("sample_efficiency", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["sample_efficiency"] = module
    spec.loader.exec_module(module)
    return module


def _run(study, root: Path, algo: str = "mspp", seed: int = 0):
    return study.Run(algo, seed, root / "runs" / f"{algo}_seed{seed}",
                     root / "logs" / f"{algo}_seed{seed}.log",
                     [f"algo={algo}", f"seed={seed}", "total_env_steps=100", "num_threads=1",
                      "progress=false", "video=false"])


def test_merge_later_override_wins_and_keeps_order(study):
    merged = study._merge(["a=1", "b=2", "a=3", "c=4"])
    assert merged == ["b=2", "a=3", "c=4"]
    with pytest.raises(SystemExit, match="'oops'"):
        study._merge(["oops"])


def test_prepare_fresh_resume_finished_and_stale(study, tmp_path):
    run = _run(study, tmp_path)
    status, cmd = study.prepare(run)
    assert status == "fresh" and "algo=mspp" in cmd and not any("resume=" in c for c in cmd)

    run.run_dir.mkdir(parents=True)
    (run.run_dir / "checkpoint.pt").write_bytes(b"x")
    status, cmd = study.prepare(run)
    # A resume passes only the resumable fields; identity comes from the saved config.
    assert status == "resume"
    assert f"resume={run.run_dir}" in cmd and "algo=mspp" not in cmd
    assert {"total_env_steps=100", "num_threads=1", "progress=false"} <= set(cmd)

    (run.run_dir / "summary.json").write_text(json.dumps({"status": "stopped"}))
    assert study._status(run) == "resume"
    (run.run_dir / "summary.json").write_text(json.dumps({"status": "finished"}))
    assert study._status(run) == "finished"

    # A directory without checkpoint is renamed aside with its files, then started afresh.
    stale = _run(study, tmp_path, seed=1)
    stale.run_dir.mkdir(parents=True)
    (stale.run_dir / "config.json").write_text("{}")
    status, _ = study.prepare(stale)
    assert status == "fresh" and not stale.run_dir.exists()
    (aside,) = (tmp_path / "runs").glob("mspp_seed1.incomplete-*")
    assert (aside / "config.json").read_text() == "{}"


def _fake_run(root: Path, algo: str, seed: int, evals: dict[int, float], final: float | None):
    run_dir = root / "runs" / f"{algo}_seed{seed}"
    logger = CSVLogger(exp_name="metrics", log_dir=str(run_dir))
    for step, value in evals.items():
        logger.log_scalar("eval/return_mean", value, step=step)
        logger.log_scalar("eval/return_std", 1.0, step=step)
    if algo == "mspp":
        for step in evals:
            logger.log_scalar("plan/topk_share_1", 0.75, step=step)
            logger.log_scalar("plan/topk_share_2", 0.25, step=step)
            logger.log_scalar("train/actor_std_1", 0.125, step=step)
            logger.log_scalar("train/action_saturated_1", 0.5, step=step)
    config = {"algo": algo, "env": "dmc:cartpole-balance", "seed": seed,
              "total_env_steps": 50_000, "frame_skip": 2, "eval_episodes": 2}
    (run_dir / "config.json").write_text(json.dumps(config))
    if final is not None:
        (run_dir / "summary.json").write_text(json.dumps({
            "status": "finished", "config": config, "wall_time_s": 600.0,
            "final_eval": {"return_mean": final}, "versions": {"torch": "x"},
            "git_commit": "abc",
        }))
    return run_dir


def test_report_numbers_are_hand_computable(study, tmp_path):
    # Seeds 0 and 1 finished at 800 and 900; evaluations every 5000 steps from 7500, so the
    # return at 10k is the interpolation 100 + (300 - 100) * 2500/5000 = 200 (seed 0) and
    # 300 (seed 1): 250 +- 50 (population std).
    _fake_run(tmp_path, "mspp", 0, {7500: 100.0, 12500: 300.0, 25000: 500.0, 50000: 800.0},
              800.0)
    _fake_run(tmp_path, "mspp", 1, {7500: 200.0, 12500: 400.0, 25000: 600.0, 50000: 900.0},
              900.0)
    # A dreamer run still going: not counted as finished, curve only up to 25k.
    _fake_run(tmp_path, "dreamer", 0, {7500: 50.0, 25000: 150.0}, None)
    runs = [_run(study, tmp_path, "mspp", 0), _run(study, tmp_path, "mspp", 1),
            _run(study, tmp_path, "dreamer", 0)]
    spec = dict(study.STUDIES["cartpole-balance"], report_steps=[10_000, 25_000, 50_000])
    table = study.write_report("unit", spec, runs, tmp_path / "out", "python x.py").read_text()
    rows = {line.split(" | ")[0].strip("| "): line for line in table.splitlines()
            if line.startswith("| mspp | 2/2") or line.startswith("| dreamer | 0/1")}
    # Mean over all evaluations (plain mean): (100 + 300 + 500 + 800) / 4 = 425 and 525:
    # 475 +- 50.
    assert rows["mspp"] == ("| mspp | 2/2 | 850.0 ± 50.0 | 475.0 ± 50.0 | 250.0 ± 50.0 | "
                            "550.0 ± 50.0 | 850.0 ± 50.0 | 10.0 |")
    # Dreamer: 10k interpolated 50 + 100 * 2500/17500; 50k not reached yet; no finished seed
    # for the final return and its mean over evaluations.
    assert rows["dreamer"].startswith("| dreamer | 0/1 | – | – | 64.3 ± 0.0 | 150.0 ± 0.0 | – |")
    assert "0.75 / 0.25" in table  # top-K shares of the MSPP runs
    # Actor health of agent i = 1 (mean of the last 5 values), then the top-K shares.
    assert "| 0.125 | 0.500 | 0.75 / 0.25 |" in table
    # The reference policies on the seeds' own evaluation episodes (2 each, frame skip 2).
    refs = json.loads((tmp_path / "out" / "references.json").read_text())["returns"]
    assert set(refs) == {"zero", "random", "scripted"} and set(refs["zero"]) == {"0", "1"}
    zero = sum(refs["zero"].values()) / 2
    assert 650 < zero < 850 and min(refs["scripted"].values()) > 990
    assert f"| zero (reference) | – | {zero:.1f} ± " in table
    header = next(line for line in table.splitlines() if line.startswith("| algo | seeds"))
    assert header.split(" | ")[3] == "mean over evaluations"
    # A reference policy has no curve: no mean over evaluations.
    assert f"| zero (reference) | – | {zero:.1f} ± " in table
    zero_row = next(line for line in table.splitlines() if line.startswith("| zero"))
    assert zero_row.split(" | ")[3] == "–"
    assert "Best: **scripted**" in table
    assert "Command: `python x.py`" in table
    out = tmp_path / "out"
    assert (out / "sample_efficiency.png").stat().st_size > 0
    assert (out / "topk_shares.png").stat().st_size > 0
    curves = (out / "curves.csv").read_text().splitlines()
    assert curves[0] == "variant,seed,step,eval_return_mean,eval_return_std"
    assert "mspp,1,12500,400.000,1.000" in curves and len(curves) == 1 + 4 + 4 + 2


def test_mean_over_evaluations_counts_a_relogged_evaluation_once(study, tmp_path):
    run_dir = _fake_run(tmp_path, "dreamer", 0, {1000: 100.0, 2000: 300.0}, 300.0)
    # A resumed run logs its last evaluation again: the same step, the same value.
    CSVLogger(exp_name="metrics", log_dir=str(run_dir)).log_scalar("eval/return_mean", 300.0,
                                                                    step=2000)
    from mspp_torchrl import reporting

    assert len(reporting.read_scalars(run_dir)["eval/return_mean"]) == 3
    spec = dict(study.STUDIES["cartpole-balance"], report_steps=[1000, 2000])
    table = study.write_report("unit", spec, [_run(study, tmp_path, "dreamer", 0)],
                               tmp_path / "out", "python x.py").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| dreamer"))
    assert row.split(" | ")[3] == "200.0 ± 0.0"  # (100 + 300) / 2, not (100 + 300 + 300) / 3


@pytest.mark.slow
def test_tiny_study_runs_then_is_not_rerun(study, tmp_path, capsys):
    argv = ["--results-dir", str(tmp_path), "--algos", "dreamer", "--seeds", "0",
            "--workers", "1", "--", "preset=debug", "total_env_steps=500"]
    assert study.main(argv) == 0
    summary = json.loads(
        (tmp_path / "cartpole-balance" / "runs" / "dreamer_seed0" / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["env_steps"] >= 500
    assert summary["config"]["video"] is False and summary["num_threads"] == 1
    table = (tmp_path / "cartpole-balance" / "table.md").read_text()
    final = summary["final_eval"]["return_mean"]
    assert f"| dreamer | 1/1 | {final:.1f} ± 0.0 |" in table
    capsys.readouterr()
    assert study.main(argv) == 0  # the second call finds it finished and only reports
    assert "finished already: dreamer_seed0" in capsys.readouterr().out


CPU_STUDIES = ["cartpole-balance", "cartpole-swingup", "hopper-hop", "halfcheetah", "ant",
               "cartpole-balance-agents"]


def test_the_variant_check_covers_every_prepared_study(study):
    assert sorted(study.STUDIES) == sorted([*CPU_STUDIES, "paper-pixels"])


@pytest.mark.parametrize("name", [*CPU_STUDIES, "paper-pixels"])
def test_every_variant_of_a_prepared_study_is_a_valid_config(study, name):
    from mspp_torchrl.config import parse_overrides, validate_config
    from mspp_torchrl.runs import agent_repeats

    spec = study.STUDIES[name]
    repeats = {}
    for variant, overrides in study.study_variants(spec).items():
        cfg = parse_overrides(study._merge([
            f"env={spec['env']}", f"preset={spec['preset']}", *spec["overrides"], *overrides]))
        validate_config(cfg, check_env=False)
        repeats[variant] = (cfg.algo, agent_repeats(cfg))
        if spec["preset"] == "cpu":  # every cpu-preset study: 100k simulator steps
            assert spec["total_env_steps"] * cfg.frame_skip == 100_000
    if name == "cartpole-balance-agents":  # the paper's Fig. 4 agent sets and Fig. 3 agents
        assert repeats == {
            "mspp2": ("mspp", (1, 2)), "mspp3": ("mspp", (1, 2, 3)),
            "mspp4": ("mspp", (1, 2, 3, 4)), "single2": ("dreamer", (2,)),
            "single3": ("dreamer", (3,)), "single4": ("dreamer", (4,))}
    if name in ("halfcheetah", "ant"):  # the cpu preset's task table: frame skip 4, same budget
        assert (cfg.frame_skip, spec["total_env_steps"]) == (4, 25_000)
        assert spec["report_steps"] == [5_000, 12_500, 25_000]


@pytest.mark.parametrize(("env", "total"), [("gym:HalfCheetah-v5", 25_000),
                                            ("gym:Ant-v5", 25_000),
                                            ("dmc:walker-walk", 12_500)])
def test_a_cpu_study_on_another_env_takes_that_tasks_budget(study, tmp_path, capsys, env, total):
    argv = ["--results-dir", str(tmp_path), "--variants", "mspp", "--seeds", "0",
            "--env", env, "--dry-run"]
    assert study.main(argv) == 0
    assert f" total_env_steps={total} " in capsys.readouterr().out


def test_a_run_directory_made_with_other_settings_is_named_and_not_resumed(
        study, tmp_path, capsys):
    from mspp_torchrl.config import config_to_dict, parse_overrides

    run = _run(study, tmp_path)
    assert study.settings_mismatch(run) is None  # nothing there yet
    run.run_dir.mkdir(parents=True)
    (run.run_dir / "checkpoint.pt").write_bytes(b"x")
    saved = config_to_dict(parse_overrides(run.overrides))
    (run.run_dir / "config.json").write_text(json.dumps(saved))
    assert study.settings_mismatch(run) is None  # the same settings: resumed
    # Resumable fields (here the budget) may differ; a field of the run's identity may not.
    (run.run_dir / "config.json").write_text(json.dumps({**saved, "total_env_steps": 7}))
    assert study.settings_mismatch(run) is None
    (run.run_dir / "config.json").write_text(json.dumps({**saved, "frame_skip": 2}))
    assert study.settings_mismatch(run) == "frame_skip=2 where the study runs frame_skip=8"

    # The study refuses to start before anything runs, naming the directory and the field.
    cheetah = tmp_path / "halfcheetah" / "runs" / "mspp_seed0"
    cheetah.mkdir(parents=True)
    (cheetah / "checkpoint.pt").write_bytes(b"x")
    old = config_to_dict(parse_overrides(["env=gym:HalfCheetah-v5", "frame_skip=8"]))
    (cheetah / "config.json").write_text(json.dumps(old))
    argv = ["--study", "halfcheetah", "--variants", "mspp", "--seeds", "0",
            "--results-dir", str(tmp_path)]
    assert study.main(argv) == 2
    err = capsys.readouterr().err
    assert "mspp_seed0: made with other settings" in err
    assert "frame_skip=8 where the study runs frame_skip=4" in err
    assert not (tmp_path / "halfcheetah" / "logs").exists()  # nothing was started
    assert (cheetah / "checkpoint.pt").read_bytes() == b"x"  # nor moved or overwritten


def test_a_bad_override_after_the_separator_exits_2_naming_it(study, tmp_path, capsys):
    argv = ["--results-dir", str(tmp_path), "--study", "halfcheetah", "--dry-run",
            "--", "total_env_steps=abc"]
    assert study.main(argv) == 2
    assert "total_env_steps='abc': expected an integer" in capsys.readouterr().err
    assert not (tmp_path / "halfcheetah").exists()


# -- the archive: a study whose run directories are gone ------------------------------------
def _archive_study(study, tmp_path, seeds=(0, 1)):
    """Two finished mspp seeds and one dreamer seed, the references cached (no simulator)."""
    evals = {0: {5000: 100.0, 10000: 300.0}, 1: {5000: 200.0, 10000: 600.0}}
    for seed in seeds:
        _fake_run(tmp_path, "mspp", seed, evals[seed], evals[seed][10000])
    _fake_run(tmp_path, "dreamer", 0, {5000: 50.0, 10000: 150.0}, 150.0)
    out = tmp_path / "out"
    out.mkdir()
    key = {"env": "dmc:cartpole-balance", "frame_skip": 2, "eval_episodes": 2, "seeds": [0, 1]}
    (out / "references.json").write_text(json.dumps(
        {"key": key, "returns": {"zero": {"0": 700.0, "1": 710.0}}}))
    runs = [_run(study, tmp_path, "mspp", 0), _run(study, tmp_path, "mspp", 1),
            _run(study, tmp_path, "dreamer", 0)]
    spec = dict(study.STUDIES["cartpole-balance"], report_steps=[5000, 10000])
    return runs, spec, out


def _without_provenance(table: str) -> list[str]:
    """The table without what says where and when it was read: the archived runs' paragraph,
    their status's "(archived)", the report's time."""
    lines = table.splitlines()
    if any(line.startswith("Read from") for line in lines):
        at = next(i for i, line in enumerate(lines) if line.startswith("Read from"))
        lines = lines[:at] + lines[at + 2:]
    return [line.replace(" (archived)", "") for line in lines
            if not line.startswith("- report written")]


def test_a_report_from_the_archive_equals_the_one_from_the_run_directories(study, tmp_path):
    runs, spec, out = _archive_study(study, tmp_path)
    first = study.write_report("unit", spec, runs, out, "python x.py").read_text()
    archive, curves = (out / "runs.json").read_text(), (out / "curves.csv").read_text()
    entry = json.loads(archive)["runs"]["mspp_seed1"]
    assert entry["final_return"] == 600.0 and entry["wall_time_s"] == 600.0
    assert entry["diagnostics"][6:8] == ["0.125", "0.500"]  # actor std and saturation
    topk = (out / "topk_shares.csv").read_text()
    assert topk.splitlines() == ["variant,seed,agent,step,share",
                                 *[f"mspp,{seed},{agent},{step},{share}"
                                   for seed in (0, 1) for agent, share in ((1, 0.75), (2, 0.25))
                                   for step in (5000, 10000)]]
    # The run directories go (another machine); the report reads the archive instead, the
    # top-K plot too.
    (tmp_path / "runs").rename(tmp_path / "gone")
    (out / "topk_shares.png").unlink()
    second = study.write_report("unit", spec, runs, out, "python x.py").read_text()
    assert _without_provenance(second) == _without_provenance(first)
    assert (out / "topk_shares.png").stat().st_size > 0
    assert (out / "topk_shares.csv").read_text() == topk
    assert "| mspp | 1 | finished (archived) | 10,000 | 600.0 | 600.0 |" in second
    assert ("Read from `runs.json` and `curves.csv` (no finished run directory of theirs where "
            "this report was written): dreamer_seed0, mspp_seed0, mspp_seed1.") in second
    # mspp: finals 300 and 600 (450 +- 150), means over evaluations 200 and 400 (300 +- 100).
    assert "| mspp | 2/2 | 450.0 ± 150.0 | 300.0 ± 100.0 | 150.0 ± 50.0 | 450.0 ± 150.0 | " \
           "10.0 |" in second
    assert (out / "runs.json").read_text() == archive
    assert (out / "curves.csv").read_text() == curves


def test_a_new_seed_joins_the_archived_ones(study, tmp_path):
    runs, spec, out = _archive_study(study, tmp_path, seeds=(0,))
    study.write_report("unit", spec, [runs[0], runs[2]], out, "python x.py")
    # Seed 0's directory is gone and its wall time unknown (an archive made from an older
    # table); seed 1 runs now.
    (tmp_path / "runs" / "mspp_seed0").rename(tmp_path / "gone")
    archive = json.loads((out / "runs.json").read_text())
    archive["runs"]["mspp_seed0"]["wall_time_s"] = None
    (out / "runs.json").write_text(json.dumps(archive))
    _fake_run(tmp_path, "mspp", 1, {5000: 200.0, 10000: 600.0}, 600.0)
    table = study.write_report("unit", spec, runs, out, "python x.py").read_text()
    assert "| mspp | 2/2 | 450.0 ± 150.0 | 300.0 ± 100.0 | 150.0 ± 50.0 | 450.0 ± 150.0 | " \
           "10.0 (n=1) |" in table
    assert "| mspp | 0 | finished (archived) |" in table and "| mspp | 1 | finished |" in table
    rows = (out / "curves.csv").read_text().splitlines()
    assert "mspp,0,10000,300.000,1.000" in rows and "mspp,1,10000,600.000,1.000" in rows


def test_a_report_of_fewer_variants_keeps_the_other_runs_archived(study, tmp_path):
    runs, spec, out = _archive_study(study, tmp_path)
    study.write_report("unit", spec, runs, out, "python x.py")
    (tmp_path / "runs" / "dreamer_seed0").rename(tmp_path / "gone")
    table = study.write_report("unit", spec, runs[:2], out, "python x.py").read_text()
    assert "| dreamer |" not in table
    assert "dreamer_seed0" in json.loads((out / "runs.json").read_text())["runs"]
    assert "dreamer,0,10000,150.000,1.000" in (out / "curves.csv").read_text().splitlines()
    # Shown again when asked for, from the archive.
    table = study.write_report("unit", spec, runs, out, "python x.py").read_text()
    assert "| dreamer | 0 | finished (archived) | 10,000 | 150.0 | 150.0 |" in table


def test_an_unreadable_archive_stops_the_report_naming_it(study, tmp_path):
    runs, spec, out = _archive_study(study, tmp_path)
    (out / "runs.json").write_text("{not json")
    with pytest.raises(SystemExit, match="runs.json: not a study archive"):
        study.write_report("unit", spec, runs, out, "python x.py")
    assert (out / "runs.json").read_text() == "{not json"  # left as it was


def test_an_archived_finished_run_is_not_run_again_nor_replaced(study, tmp_path, capsys):
    runs, spec, out = _archive_study(study, tmp_path)
    study.write_report("unit", spec, runs, out, "python x.py")
    archive = (out / "runs.json").read_text()
    (tmp_path / "runs").rename(tmp_path / "gone")
    # The study's pool skips it (here a dry run of a study whose archive says finished).
    results = tmp_path / "results"
    (results / "cartpole-balance").mkdir(parents=True)
    (results / "cartpole-balance" / "runs.json").write_text(json.dumps(
        {"runs": {"mspp_seed0": {"variant": "mspp", "seed": 0, "status": "finished"}}}))
    assert study.main(["--results-dir", str(results), "--variants", "mspp", "--seeds", "0", "1",
                       "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "mspp_seed0 [finished, archived in runs.json]: not run" in printed
    assert "mspp_seed1 [fresh]:" in printed
    # A directory of the same run, started again by hand and stopped after one evaluation,
    # does not replace the finished archived run: the table and the archive keep it.
    run_dir = _fake_run(tmp_path, "mspp", 1, {5000: 999.0}, None)
    assert run_dir == runs[1].run_dir
    table = study.write_report("unit", spec, runs, out, "python x.py").read_text()
    assert "| mspp | 1 | finished (archived) | 10,000 | 600.0 | 600.0 |" in table
    assert (out / "runs.json").read_text() == archive
    assert "mspp,1,10000,600.000,1.000" in (out / "curves.csv").read_text().splitlines()
    assert "keeps the finished run of runs.json for mspp_seed1" in capsys.readouterr().err


def test_curve_rows_of_an_older_study_without_archive_are_kept(study, tmp_path):
    runs, spec, out = _archive_study(study, tmp_path)
    (out / "curves.csv").write_text("variant,seed,step,eval_return_mean,eval_return_std\n"
                                    "None,7,5000,12.500,nan\n")  # not a run of this report
    study.write_report("unit", spec, runs, out, "python x.py")
    rows = (out / "curves.csv").read_text().splitlines()
    assert rows[-1] == "None,7,5000,12.500,nan" and len(rows) == 1 + 2 + 2 + 2 + 1


def test_the_archive_keeps_unrounded_returns_and_skips_runs_without_summary(study, tmp_path):
    runs, spec, out = _archive_study(study, tmp_path)
    # An evaluation at 850.75 prints 850.8 from the run and from the archive (curves.csv
    # keeps 3 decimals; the entry keeps the value itself).
    CSVLogger(exp_name="metrics", log_dir=str(runs[2].run_dir)).log_scalar(
        "eval/return_mean", 850.7499, step=20000)
    (runs[1].run_dir / "summary.json").unlink()  # still running: no summary yet
    table = study.write_report("unit", spec, runs, out, "python x.py").read_text()
    entry = json.loads((out / "runs.json").read_text())["runs"]["dreamer_seed0"]
    assert entry["best_return"] == 850.7499 and entry["last_return"] == 850.7499
    assert "| dreamer | 0 | finished | 20,000 | 850.7 | 850.7 |" in table
    assert "- commit(s) of the runs: abc\n" in table  # not "None, abc"
    assert '- versions: {"torch": "x"}\n' in table
    (tmp_path / "runs").rename(tmp_path / "gone")
    table = study.write_report("unit", spec, runs, out, "python x.py").read_text()
    assert "| dreamer | 0 | finished (archived) | 20,000 | 850.7 | 850.7 |" in table


def test_a_report_written_meanwhile_keeps_its_runs(study, tmp_path, monkeypatch):
    runs, spec, out = _archive_study(study, tmp_path)
    study.write_report("unit", spec, [runs[2]], out, "python x.py")  # dreamer only
    (tmp_path / "runs" / "dreamer_seed0").rename(tmp_path / "gone")
    # Another study command reports mspp while this one references the seeds: its
    # entries and rows (here: a second dreamer report's) land between the two reads.
    real = study.study_references

    def meanwhile(*args, **kwargs):
        archive = json.loads((out / "runs.json").read_text())
        archive["runs"]["dreamer_seed9"] = {**archive["runs"]["dreamer_seed0"], "seed": 9}
        (out / "runs.json").write_text(json.dumps(archive))
        with (out / "curves.csv").open("a") as f:
            f.write("dreamer,9,5000,1.000,0.000\n")
        return real(*args, **kwargs)

    monkeypatch.setattr(study, "study_references", meanwhile)
    study.write_report("unit", spec, runs[:2], out, "python x.py")
    assert {"dreamer_seed0", "dreamer_seed9", "mspp_seed0", "mspp_seed1"} == set(
        json.loads((out / "runs.json").read_text())["runs"])
    assert "dreamer,9,5000,1.000,0.000" in (out / "curves.csv").read_text().splitlines()


def test_each_study_command_is_appended_to_command_txt_and_listed(study, tmp_path,
                                                                   monkeypatch):
    # A study run in stages (seed 0, then seed 1) keeps both command lines and a note written
    # by hand; the same command run again (a resume) is not repeated; the table lists them.
    monkeypatch.setattr(study, "_command", lambda run, status: [sys.executable, "-c", "pass"])
    results = tmp_path / "results"
    base = ["--results-dir", "results", "--algos", "dreamer", "--workers", "1"]
    monkeypatch.chdir(tmp_path)
    study.main([*base, "--seeds", "0"])  # exits 1: the stand-in run does not finish
    recorded = results / "cartpole-balance" / "command.txt"
    with recorded.open("a") as f:
        f.write("# seed 0 stopped at a checkpoint\n")
    study.main([*base, "--seeds", "1"])
    study.main([*base, "--seeds", "1"])
    study.main([*base, "--seeds", "0", "1", "--report-only"])
    first = "python benchmarks/sample_efficiency.py --results-dir results --algos dreamer " \
            "--workers 1 --seeds 0"
    second = first[:-1] + "1"
    assert recorded.read_text().splitlines() == [first, "# seed 0 stopped at a checkpoint",
                                                 second]
    table = (results / "cartpole-balance" / "table.md").read_text()
    assert (f"Commands, in order (`command.txt`):\n\n- `{first}`\n"
            f"- seed 0 stopped at a checkpoint\n- `{second}`\n\n| algo |") in table
