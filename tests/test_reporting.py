"""Tests for mspp_torchrl.reporting and the mspp-plot CLI (mspp_torchrl.plotting)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import matplotlib.image as mpimg
import numpy as np
import pytest
import torch
from torchrl.record.loggers import CSVLogger

from mspp_torchrl import reporting
from mspp_torchrl.envs import make_env
from mspp_torchrl.plotting import main as plot_main
from mspp_torchrl.reporting import (
    aggregate_runs,
    plot_learning_curve,
    plot_runs,
    plot_topk_shares,
    read_scalars,
    render_frame,
    run_info,
    write_video,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _make_run(root: Path, dirname: str, series: dict[str, list[tuple[int, float]]]) -> Path:
    """A run dir written exactly like the pipeline does: TorchRL's CSVLogger."""
    run = root / dirname
    logger = CSVLogger(exp_name="metrics", log_dir=str(run))
    for name, rows in series.items():
        for step, value in rows:
            logger.log_scalar(name, value, step=step)
    for fd in logger.experiment.files.values():
        fd.close()
    return run


def _assert_png(path: Path) -> np.ndarray:
    assert path.is_file()
    assert path.read_bytes()[:8] == PNG_MAGIC
    image = mpimg.imread(path)
    assert image.ndim == 3 and image.shape[0] >= 200 and image.shape[1] >= 300
    rgb = image[..., :3]
    assert rgb.std() > 0.01  # not blank
    assert (rgb < 0.5).mean() > 0.001  # some dark pixels (lines, text)
    return image


def _no_temp_files(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if ".tmp" in p.name]


# -- read_scalars -------------------------------------------------------------------------------
def test_read_scalars_exact_values_sorted(tmp_path):
    run = _make_run(
        tmp_path,
        "run",
        {
            "eval/return_mean": [(2000, 7.25), (0, -1.5), (1000, 3.0)],
            "train/episode_return": [(500, 10.0), (1500, 12.5)],
            "plan/topk_share_0": [(1000, 0.6)],
        },
    )
    assert (run / "metrics" / "scalars" / "eval" / "return_mean.csv").is_file()
    scalars = read_scalars(run)
    assert list(scalars) == ["eval/return_mean", "plan/topk_share_0", "train/episode_return"]
    ev = scalars["eval/return_mean"]
    assert list(ev.columns) == ["step", "value"]
    assert ev["step"].tolist() == [0, 1000, 2000]
    assert ev["value"].tolist() == [-1.5, 3.0, 7.25]
    assert ev["step"].dtype == np.int64 and ev["value"].dtype == np.float64
    assert scalars["train/episode_return"].values.tolist() == [[500, 10.0], [1500, 12.5]]
    assert scalars["plan/topk_share_0"].values.tolist() == [[1000, 0.6]]


def test_read_scalars_partial_last_line_and_empty(tmp_path):
    scalars_dir = tmp_path / "run" / "metrics" / "scalars" / "eval"
    scalars_dir.mkdir(parents=True)
    # a row being written: "3000,3." of "3000,3.25" must not be read as 3.0
    (scalars_dir / "return_mean.csv").write_text("1000,1.5\n\n2000,2.5\n3000,3.")
    (scalars_dir / "return_std.csv").write_text("")
    (scalars_dir / "other.csv").write_text("10,1.0\n20")
    scalars = read_scalars(tmp_path / "run")
    assert scalars["eval/return_mean"].values.tolist() == [[1000, 1.5], [2000, 2.5]]
    assert len(scalars["eval/return_std"]) == 0
    assert list(scalars["eval/return_std"].columns) == ["step", "value"]
    assert scalars["eval/other"].values.tolist() == [[10, 1.0]]


def test_read_scalars_malformed_middle_row_warns(tmp_path):
    folder = tmp_path / "run" / "metrics" / "scalars"
    folder.mkdir(parents=True)
    (folder / "x.csv").write_text("1,1.0\ngarbage\n2,nan\n3,3.0\n")
    with pytest.warns(UserWarning, match="malformed"):
        frame = read_scalars(tmp_path / "run")["x"]
    assert frame["step"].tolist() == [1, 2, 3]
    assert np.isnan(frame["value"][1]) and frame["value"][2] == 3.0


def test_read_scalars_no_scalars_and_missing_dir(tmp_path):
    assert read_scalars(tmp_path) == {}
    with pytest.raises(FileNotFoundError, match="run_dir"):
        read_scalars(tmp_path / "nope")


# -- run_info -----------------------------------------------------------------------------------
def test_run_info_sources(tmp_path):
    run = tmp_path / "dmc-cartpole-balance_mspp_seed4_20261213-021500"
    run.mkdir()
    assert run_info(run) | {"run_dir": None} == {
        "algo": "mspp", "env": "dmc:cartpole-balance", "seed": 4, "run_dir": None
    }
    odd = tmp_path / "my-env_x_y_planet_seed12"
    odd.mkdir()
    assert [run_info(odd)[k] for k in ("env", "algo", "seed")] == ["my-env_x_y", "planet", 12]
    (run / "config.json").write_text(json.dumps({"algo": "dreamer", "env": "dmc:x-y", "seed": 9}))
    info = run_info(run)
    assert (info["algo"], info["env"], info["seed"]) == ("dreamer", "dmc:x-y", 9)
    summary = {"config": {"algo": "mspp", "env": {"name": "dmc:cartpole-balance"}, "seed": 1}}
    (run / "summary.json").write_text(json.dumps(summary))
    info = run_info(run)
    assert (info["algo"], info["env"], info["seed"]) == ("mspp", "dmc:cartpole-balance", 1)
    (run / "summary.json").write_text('{"config": {"algo": "ms')  # being written
    assert run_info(run)["algo"] == "dreamer"
    other = tmp_path / "whatever"
    other.mkdir()
    assert (run_info(other)["algo"], run_info(other)["seed"]) == ("unknown", None)


# -- aggregate_runs -----------------------------------------------------------------------------
def test_aggregate_two_seeds_mean_std_population(tmp_path):
    a = _make_run(tmp_path, "cartpole_mspp_seed0_t", {"eval/return_mean": [(0, 1.0), (100, 1.0)]})
    b = _make_run(tmp_path, "cartpole_mspp_seed1_t", {"eval/return_mean": [(0, 3.0), (100, 5.0)]})
    curve = aggregate_runs([a, b])["mspp"]
    assert list(curve.columns) == ["step", "mean", "std", "n"]
    assert curve["step"].tolist() == [0.0, 100.0]
    # values 1 and 3 -> mean 2, population std 1; values 1 and 5 -> mean 3, std 2
    assert curve["mean"].tolist() == [2.0, 3.0]
    assert curve["std"].tolist() == [1.0, 2.0]
    assert curve["n"].tolist() == [2, 2]
    # interpolation on an explicit grid: at step 50 the runs are 1.0 and 4.0
    curve = aggregate_runs([a, b], grid=[0, 50, 100])["mspp"]
    assert curve["mean"].tolist() == [2.0, 2.5, 3.0]
    assert curve["std"].tolist() == [1.0, 1.5, 2.0]
    # int grid: 3 evenly spaced points over [0, 100]
    assert aggregate_runs([a, b], grid=3)["mspp"]["step"].tolist() == [0.0, 50.0, 100.0]


def test_aggregate_only_within_each_run_range_and_groups(tmp_path):
    long = _make_run(
        tmp_path, "env_mspp_seed0_t", {"eval/return_mean": [(0, 0.0), (100, 10.0), (200, 20.0)]}
    )
    short = _make_run(tmp_path, "env_mspp_seed1_t", {"eval/return_mean": [(0, 2.0), (100, 4.0)]})
    base = _make_run(tmp_path, "env_dreamer_seed0_t", {"eval/return_mean": [(50, 7.0)]})
    no_metric = _make_run(tmp_path, "env_dreamer_seed1_t", {"train/episode_return": [(0, 1.0)]})
    curves = aggregate_runs([long, short, base, no_metric])
    assert list(curves) == ["dreamer", "mspp"]
    mspp = curves["mspp"]
    assert mspp["step"].tolist() == [0.0, 100.0, 200.0]
    assert mspp["mean"].tolist() == [1.0, 7.0, 20.0]
    assert mspp["std"].tolist() == [1.0, 3.0, 0.0]
    assert mspp["n"].tolist() == [2, 2, 1]  # the short run does not extrapolate to 200
    assert curves["dreamer"].values.tolist() == [[50.0, 7.0, 0.0, 1]]
    # grid points outside every run are dropped
    assert aggregate_runs([base], grid=[0, 50, 60])["dreamer"]["step"].tolist() == [50.0]
    assert aggregate_runs([no_metric]) == {}


def test_aggregate_groups_by_env_when_several(tmp_path):
    a = _make_run(tmp_path, "a", {"eval/return_mean": [(0, 1.0)]})
    b = _make_run(tmp_path, "b", {"eval/return_mean": [(0, 3.0)]})
    for run, env in [(a, "dmc:cartpole-balance"), (b, "dmc:walker-walk")]:
        (run / "summary.json").write_text(json.dumps({"config": {"algo": "mspp", "env": env}}))
    assert sorted(aggregate_runs([a, b])) == [
        "mspp [dmc:cartpole-balance]", "mspp [dmc:walker-walk]"
    ]


def test_aggregate_duplicate_steps_averaged_and_other_metric(tmp_path):
    run = _make_run(
        tmp_path,
        "e_mspp_seed0_t",
        {"train/episode_return": [(10, 1.0), (10, 3.0), (20, float("nan")), (30, 5.0)]},
    )
    curve = aggregate_runs([run], name="train/episode_return")["mspp"]
    assert curve["step"].tolist() == [10.0, 30.0]
    assert curve["mean"].tolist() == [2.0, 5.0]


# -- plots --------------------------------------------------------------------------------------
def _series(n_eval: int = 5, with_train: bool = True, with_eval: bool = True, offset: float = 0):
    out: dict[str, list[tuple[int, float]]] = {}
    if with_eval:
        out["eval/return_mean"] = [(i * 1000, 100.0 * i + offset) for i in range(n_eval)]
        out["eval/return_std"] = [(i * 1000, 10.0) for i in range(n_eval)]
    if with_train:
        out["train/episode_return"] = [(i * 250, 20.0 * i + offset) for i in range(4 * n_eval)]
    return out


@pytest.mark.parametrize(
    "with_train,with_eval",
    [(True, True), (True, False), (False, True)],
    ids=["both", "train", "eval"],
)
def test_plot_learning_curve(tmp_path, with_train, with_eval):
    run = _make_run(tmp_path, "cartpole_mspp_seed0_t", _series(with_train=with_train,
                                                              with_eval=with_eval))
    path = plot_learning_curve(run)
    assert path == run / "learning_curve.png"
    _assert_png(path)
    assert _no_temp_files(run)
    # explicit path, replaces an existing file
    out = tmp_path / "sub" / "lc.png"
    out.parent.mkdir()
    out.write_bytes(b"old")
    assert plot_learning_curve(run, out) == out
    _assert_png(out)


def test_plot_learning_curve_nothing_to_plot(tmp_path):
    run = _make_run(tmp_path, "r", {"plan/topk_share_0": [(0, 0.5)]})
    with pytest.raises(ValueError, match="no 'train/episode_return' or 'eval/return_mean'"):
        plot_learning_curve(run)
    assert not (run / "learning_curve.png").exists()


def test_plot_runs_and_topk(tmp_path):
    runs = []
    for algo in ("mspp", "dreamer"):
        for seed in range(2):
            series = _series(offset=10.0 * seed + (50 if algo == "mspp" else 0))
            if algo == "mspp":
                for i, share in enumerate([0.5, 0.3, 0.2]):
                    series[f"plan/topk_share_{i}"] = [(s * 1000, share) for s in range(5)]
            runs.append(_make_run(tmp_path, f"cartpole_{algo}_seed{seed}_t", series))
    out = tmp_path / "figs" / "fig4.png"
    assert plot_runs(runs, out, title="Cartpole") == out
    _assert_png(out)
    assert _no_temp_files(out.parent)
    _assert_png(plot_runs(runs, tmp_path / "train.png", name="train/episode_return"))
    _assert_png(plot_topk_shares(runs, tmp_path / "topk.png"))  # baselines are ignored
    _assert_png(plot_topk_shares(runs[0], tmp_path / "topk1.png"))
    with pytest.raises(ValueError, match="topk_share"):
        plot_topk_shares(runs[2:], tmp_path / "none.png")
    with pytest.raises(ValueError, match="no.*rows for scalar 'eval/nope'"):
        plot_runs(runs, tmp_path / "x.png", name="eval/nope")
    with pytest.raises(ValueError, match="empty"):
        plot_runs([], tmp_path / "x.png")


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    run = _make_run(tmp_path, "r", _series())
    out = tmp_path / "lc.png"
    out.write_bytes(b"previous")

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr("matplotlib.figure.Figure.savefig", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        plot_learning_curve(run, out)
    assert out.read_bytes() == b"previous"
    assert _no_temp_files(tmp_path)


# -- write_video --------------------------------------------------------------------------------
def _frames(t: int = 6, h: int = 64, w: int = 64) -> np.ndarray:
    frames = np.zeros((t, h, w, 3), dtype=np.uint8)
    for i in range(t):
        frames[i, :, : (i + 1) * w // t] = (200, 80, 30)
    return frames


@pytest.mark.parametrize("layout", ["thwc-numpy", "tchw-torch", "tchw-numpy", "thwc-torch"])
def test_write_video_roundtrip(tmp_path, layout):
    frames = _frames()
    arg = frames if layout.startswith("thwc") else frames.transpose(0, 3, 1, 2)
    if layout.endswith("torch"):
        arg = torch.from_numpy(np.ascontiguousarray(arg))
    path = write_video(arg, tmp_path / "v.mp4", fps=10)
    assert path == tmp_path / "v.mp4"
    back = np.stack(imageio.mimread(path))
    assert back.shape == (6, 64, 64, 3)
    # lossy, but close: mean abs error well below the 200-level content
    assert np.abs(back.astype(int) - frames.astype(int)).mean() < 12
    assert _no_temp_files(tmp_path)


def test_write_video_odd_size_padded(tmp_path):
    back = np.stack(imageio.mimread(write_video(_frames(3, 33, 47), tmp_path / "odd.mp4")))
    assert back.shape == (3, 34, 48, 3)


def test_write_video_refuses_overwrite(tmp_path):
    path = tmp_path / "v.mp4"
    path.write_bytes(b"keep me")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_video(_frames(), path)
    assert path.read_bytes() == b"keep me"
    write_video(_frames(4), path, overwrite=True)
    assert len(imageio.mimread(path)) == 4
    assert _no_temp_files(tmp_path)


@pytest.mark.parametrize(
    "frames,match",
    [
        (np.zeros((2, 8, 8, 3), dtype=np.float32), "frames must have dtype uint8"),
        (torch.zeros(2, 3, 8, 8), "frames must have dtype uint8"),
        (np.zeros((8, 8, 3), dtype=np.uint8), r"frames must have shape"),
        (np.zeros((2, 4, 8, 8), dtype=np.uint8), r"frames must have shape"),
        (np.zeros((0, 8, 8, 3), dtype=np.uint8), r"frames must have shape"),
        ([[0]], "frames must be a torch.Tensor or numpy.ndarray"),
    ],
)
def test_write_video_validation(tmp_path, frames, match):
    with pytest.raises(ValueError, match=match):
        write_video(frames, tmp_path / "v.mp4")
    assert not (tmp_path / "v.mp4").exists()


def test_write_video_bad_fps(tmp_path):
    with pytest.raises(ValueError, match="fps"):
        write_video(_frames(), tmp_path / "v.mp4", fps=0)
    write_video(_frames(3), tmp_path / "v.mp4", fps=np.float32(12.5))  # any real number
    assert len(imageio.mimread(tmp_path / "v.mp4")) == 3


# -- render_frame -------------------------------------------------------------------------------
def test_render_frame_dmc_state_env():
    env = make_env("dmc:cartpole-balance", seed=0)
    try:
        td = env.reset()
        first = render_frame(env)
        assert first.dtype == torch.uint8 and first.shape == (3, 64, 64)
        assert first.float().std() > 1.0  # not a constant image
        assert torch.equal(render_frame(env), first)  # rendering does not step
        action = torch.ones(env.action_spec.shape)
        for _ in range(15):
            td = env.step(td.set("action", action))["next"]
        later = render_frame(env)
        assert (later.int() - first.int()).abs().float().mean() > 0.5
        assert render_frame(env.base_env, size=32).shape == (3, 32, 32)
        with pytest.raises(ValueError, match="size"):
            render_frame(env, size=8)
    finally:
        env.close()


def test_render_frame_pixel_env_matches_observation_and_does_not_disturb_it():
    env = make_env("dmc:cartpole-balance", seed=0, from_pixels=True)
    ref = make_env("dmc:cartpole-balance", seed=0, from_pixels=True)
    try:
        td, td_ref = env.reset(), ref.reset()
        assert torch.equal(render_frame(env), td["pixels"])
        action = torch.full(env.action_spec.shape, 0.5)
        for _ in range(3):
            render_frame(env, size=96)
            td = env.step(td.set("action", action))["next"]
            td_ref = ref.step(td_ref.set("action", action))["next"]
            assert torch.equal(td["pixels"], td_ref["pixels"])
    finally:
        env.close()
        ref.close()


def test_render_frame_gym_state_env():
    env = make_env("gym:HalfCheetah-v5", seed=0)
    try:
        env.reset()
        frame = render_frame(env, size=48)
        assert frame.dtype == torch.uint8 and frame.shape == (3, 48, 48)
        assert frame.float().std() > 1.0
    finally:
        env.close()


def test_render_frame_gym_pixel_env_keeps_observations():
    # the extra renderer has its own GL context: the env's own frames must be unaffected
    env = make_env("gym:HalfCheetah-v5", seed=0, from_pixels=True)
    ref = make_env("gym:HalfCheetah-v5", seed=0, from_pixels=True)
    try:
        td, td_ref = env.reset(), ref.reset()
        assert torch.equal(render_frame(env), td["pixels"])
        actions = torch.rand(3, *env.action_spec.shape, generator=torch.Generator().manual_seed(0))
        for action in actions * 2 - 1:
            assert render_frame(env, size=96).shape == (3, 96, 96)
            td = env.step(td.set("action", action))["next"]
            td_ref = ref.step(td_ref.set("action", action))["next"]
            assert torch.equal(td["pixels"], td_ref["pixels"])
    finally:
        env.close()
        ref.close()
    with pytest.raises(RuntimeError, match="closed"):
        render_frame(env)


def test_render_frame_rejects_other_envs():
    with pytest.raises(TypeError, match="make_env"):
        render_frame(object())


def test_eval_video_of_state_env(tmp_path):
    env = make_env("dmc:cartpole-balance", seed=0)
    try:
        td = env.reset()
        frames = [render_frame(env)]
        for _ in range(4):
            td = env.rand_step(td)["next"]
            frames.append(render_frame(env))
    finally:
        env.close()
    path = write_video(torch.stack(frames), tmp_path / "eval.mp4")
    assert np.stack(imageio.mimread(path)).shape == (5, 64, 64, 3)


# -- CLI ----------------------------------------------------------------------------------------
def _cli_runs(tmp_path: Path) -> Path:
    root = tmp_path / "runs"
    for algo in ("mspp", "dreamer"):
        for seed in range(2):
            _make_run(root, f"cartpole_{algo}_seed{seed}_t", _series(offset=seed))
    return root


def test_cli_good_input(tmp_path, capsys):
    root = _cli_runs(tmp_path)
    out = tmp_path / "fig.png"
    runs = [str(p) for p in sorted(root.iterdir())]
    assert plot_main([*runs, "-o", str(out), "--title", "T"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[-1] == str(out) and printed[0].startswith("mspp-plot: 4 runs in 2 curves")
    assert printed[1:3] == ["  dreamer: 2 runs (seeds 0, 1); preset=?, frame_skip=?, "
                            "total_env_steps=?",
                            "  mspp: 2 runs (seeds 0, 1); preset=?, frame_skip=?, "
                            "total_env_steps=?"]
    _assert_png(out)
    # a parent folder expands to its run sub-folders; --metric and --grid
    out2 = tmp_path / "train.png"
    assert plot_main([str(root), "-o", str(out2), "--metric", "train/episode_return",
                      "--grid", "20"]) == 0
    _assert_png(out2)


def test_cli_bad_input(tmp_path, capsys):
    root = _cli_runs(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        [str(tmp_path / "missing")],
        [str(empty)],
        [str(root), "--metric", "eval/nope", "-o", str(tmp_path / "x.png")],
        [str(root), "--grid", "1"],
    ]
    for argv in cases:
        assert plot_main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("mspp-plot: error: ") and err.count("\n") == 1, err
        assert "Traceback" not in err
    assert not (tmp_path / "x.png").exists()
    assert plot_main([]) == 2  # argparse usage error
    assert plot_main(["--help"]) == 0
    assert "RUN_DIR" in capsys.readouterr().out


def test_cli_subprocess_exit_codes(tmp_path):
    root = _cli_runs(tmp_path)
    env = {**os.environ, "MPLBACKEND": "Agg"}
    cmd = [sys.executable, "-m", "mspp_torchrl.plotting"]
    good = subprocess.run([*cmd, str(root), "-o", str(tmp_path / "f.png")], env=env,
                          capture_output=True, text=True, timeout=120)
    assert good.returncode == 0, good.stderr
    bad = subprocess.run([*cmd, str(tmp_path / "missing")], env=env, capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "does not exist" in bad.stderr
    helped = subprocess.run([*cmd, "--help"], env=env, capture_output=True, text=True,
                            timeout=120)
    assert helped.returncode == 0 and "--metric" in helped.stdout


def test_module_all_is_documented_on_the_api_page():
    import inspect
    import re

    # __all__ is exactly the package's public functions (defined in its modules, re-exported).
    public = {name for name, obj in vars(reporting).items()
              if inspect.isfunction(obj) and obj.__module__.startswith(reporting.__name__ + ".")
              and not name.startswith("_")}
    for module in (reporting.scalars, reporting.figures, reporting.video, reporting.archive,
                   reporting.study):
        for name, obj in vars(module).items():
            if (inspect.isfunction(obj) and obj.__module__ == module.__name__
                    and not name.startswith("_")):
                assert name in reporting.__all__, f"{module.__name__}.{name} not re-exported"
    assert set(reporting.__all__) == public
    page = (Path(__file__).resolve().parents[1] / "docs" / "api" / "reporting.md").read_text()
    assert "::: mspp_torchrl.reporting" in page  # the rendered reference of every docstring
    # The page's function table: one row per name, with the function's real parameter names.
    rows = dict(re.findall(r"^\| `(\w+)\(([^)]*)\)` \|", page, flags=re.M))
    assert set(rows) == set(reporting.__all__)
    for name in reporting.__all__:
        func = getattr(reporting, name)
        params = inspect.signature(func).parameters
        listed = [arg.split("=")[0].strip() for arg in rows[name].split(",") if arg.strip()]
        assert listed and all(arg in params for arg in listed), (name, listed, list(params))
        # Google style with a runnable example (collected by --doctest-modules).
        doc = inspect.getdoc(func)
        assert "Args:" in doc and "Examples:" in doc and ">>> " in doc, name
        assert all(f"{arg}:" in doc for arg in params), (name, "an argument is not documented")


def test_aggregate_by_labels_and_plot_with_references(tmp_path):
    # Two variants of the same algo (an ablation): labels split what the algo would merge.
    runs = [_make_run(tmp_path, f"cartpole_mspp_seed{s}_{v}", {
        "eval/return_mean": [(0, base + s), (100, base + 2 + s)]})
        for v, base in (("a", 10.0), ("b", 20.0)) for s in (0, 1)]
    merged = aggregate_runs(runs)
    assert list(merged) == ["mspp"] and merged["mspp"]["n"].tolist() == [4, 4]
    split = aggregate_runs(runs, labels=["plain", "plain", "tuned", "tuned"])
    assert list(split) == ["plain", "tuned"]
    assert split["plain"]["mean"].tolist() == [10.5, 12.5]
    assert split["tuned"]["mean"].tolist() == [20.5, 22.5]
    with pytest.raises(ValueError, match="one entry per run directory"):
        aggregate_runs(runs, labels=["x"])
    path = reporting.plot_runs(runs, tmp_path / "fig.png", labels=["p", "p", "t", "t"],
                               references={"zero action": 15.0, "random": 5.0})
    _assert_png(path)


# -- grouping: runs are grouped by everything that makes them comparable -------------------------
def _configured_run(root: Path, dirname: str, values: list[float], **config) -> Path:
    from mspp_torchrl.config import config_to_dict, make_config

    run = _make_run(root, dirname, {"eval/return_mean": list(zip([0, 100], values))})
    preset = config.pop("preset", "debug")
    (run / "config.json").write_text(json.dumps(config_to_dict(make_config(preset, **config))))
    return run


def test_runs_that_differ_only_in_seed_and_bookkeeping_form_one_group(tmp_path):
    a = _configured_run(tmp_path, "a", [1.0, 1.0], seed=0, name="a", device="cpu")
    b = _configured_run(tmp_path, "b", [3.0, 5.0], seed=1, name="b", num_threads=2,
                        progress=True, eval_every=5, runs_root="elsewhere")
    curves = aggregate_runs([a, b])
    assert list(curves) == ["mspp"]
    curve = curves["mspp"]
    assert curve["mean"].tolist() == [2.0, 3.0] and curve["std"].tolist() == [1.0, 2.0]
    assert curve["n"].tolist() == [2, 2]
    assert curve.attrs["runs"] == [a, b] and curve.attrs["seeds"] == [0, 1]
    assert curve.attrs["fields"] == {}
    assert curve.attrs["description"] == (
        "mspp: 2 runs (seeds 0, 1); preset=debug, frame_skip=8, total_env_steps=750")


def test_a_debug_run_and_a_cpu_run_of_one_algo_never_merge(tmp_path):
    # The case: one "mspp (n=1)" curve from 184 to 948 that no run produced.
    debug = _configured_run(tmp_path, "debug", [184.0, 200.0], preset="debug")
    demo = _configured_run(tmp_path, "demo", [900.0, 948.0], preset="cpu")
    curves = aggregate_runs([debug, demo])
    # The fields that only follow the preset (batch size, budget, ...) are said by it.
    assert list(curves) == ["mspp, preset=cpu", "mspp, preset=debug"]
    assert curves["mspp, preset=debug"]["mean"].tolist() == [184.0, 200.0]
    assert curves["mspp, preset=cpu"]["mean"].tolist() == [900.0, 948.0]
    assert [c["n"].tolist() for c in curves.values()] == [[1, 1], [1, 1]]
    assert curves["mspp, preset=cpu"].attrs["fields"] == {"preset": "cpu"}
    # Another seed of the debug run joins its group only.
    again = _configured_run(tmp_path, "debug1", [186.0, 204.0], preset="debug", seed=1)
    curves = aggregate_runs([debug, demo, again])
    assert curves["mspp, preset=debug"]["mean"].tolist() == [185.0, 202.0]
    assert curves["mspp, preset=cpu"]["mean"].tolist() == [900.0, 948.0]


def test_a_field_changed_within_a_preset_splits_and_names_itself(tmp_path):
    runs = [_configured_run(tmp_path, "a", [1.0, 2.0]),
            _configured_run(tmp_path, "b", [3.0, 4.0], hidden_dim=64),
            _configured_run(tmp_path, "c", [5.0, 6.0], frame_skip=2, total_env_steps=500),
            _configured_run(tmp_path, "d", [7.0, 8.0], algo="dreamer")]
    curves = aggregate_runs(runs)
    assert sorted(curves) == [
        "dreamer, frame_skip=8, total_env_steps=750, hidden_dim=32",
        "mspp, frame_skip=2, total_env_steps=500, hidden_dim=32",
        "mspp, frame_skip=8, total_env_steps=750, hidden_dim=32",
        "mspp, frame_skip=8, total_env_steps=750, hidden_dim=64",
    ]
    assert curves["mspp, frame_skip=8, total_env_steps=750, hidden_dim=64"]["mean"].tolist() == [
        3.0, 4.0]
    # labels= still overrides the grouping.
    assert list(aggregate_runs(runs, labels=["x"] * 4)) == ["x"]


def test_mspp_plot_prints_what_it_grouped(tmp_path, capsys):
    debug = [_configured_run(tmp_path, f"d{s}", [1.0 + s, 2.0], seed=s) for s in (0, 1)]
    cpu = _configured_run(tmp_path, "cpu", [900.0, 948.0], preset="cpu")
    no_eval = _make_run(tmp_path, "no_eval", {"train/episode_return": [(0, 1.0)]})
    out = tmp_path / "fig.png"
    assert plot_main([*map(str, [*debug, cpu, no_eval]), "-o", str(out)]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "mspp-plot: 3 runs in 2 curves of eval/return_mean (grouped by algo, env and config); "
        "1 without eval/return_mean left out:",
        "  mspp, preset=cpu: 1 run (seed 0); preset=cpu, frame_skip=8, total_env_steps=12500",
        "  mspp, preset=debug: 2 runs (seeds 0, 1); preset=debug, frame_skip=8, "
        "total_env_steps=750",
        str(out),
    ]
    _assert_png(out)


# -- what a run's figures and videos tell a reader (issue 23) ------------------------------------
def _captured_figure(monkeypatch) -> list:
    from mspp_torchrl.reporting import figures

    saved = []
    original = figures._save_figure

    def capture(fig, path):
        saved.append(fig)
        return original(fig, path)

    monkeypatch.setattr(figures, "_save_figure", capture)
    return saved


def test_learning_curve_draws_the_saved_references_and_names_its_steps(tmp_path, monkeypatch):
    run = _make_run(tmp_path, "run", {"eval/return_mean": [(500, 300.0), (750, 400.0)]})
    (run / "config.json").write_text(json.dumps({"algo": "mspp", "frame_skip": 8}))
    (run / "references.json").write_text(json.dumps({"policies": {
        "zero": {"mean": 772.1, "std": 0.0, "returns": [772.1]},
        "random": {"mean": 258.3, "std": 0.0, "returns": [258.3]},
        "scripted": {"mean": 999.7, "std": 0.0, "returns": [999.7]}}}))
    saved = _captured_figure(monkeypatch)
    assert plot_learning_curve(run).read_bytes()[:8] == PNG_MAGIC
    (fig,) = saved
    ax = fig.axes[0]
    assert ax.get_xlabel() == "agent steps (x frame skip 8 = simulator steps)"
    # the top axis counts simulator steps: agent steps x 8
    (top,) = [child for child in ax.child_axes]
    assert top.get_xlabel() == "simulator steps"
    lines = {line.get_label(): line for line in ax.get_lines()}
    for label, value in (("zero action: 772", 772.1), ("random actions: 258", 258.3),
                         ("scripted controller: 1000", 999.7)):
        assert list(lines[label].get_ydata()) == [value, value], label
    assert {t.get_text() for t in ax.get_legend().get_texts()} >= {
        "zero action: 772", "random actions: 258", "scripted controller: 1000"}


def test_learning_curve_without_references_or_config_still_plots(tmp_path, monkeypatch):
    run = _make_run(tmp_path, "bare", {"eval/return_mean": [(500, 300.0)]})
    saved = _captured_figure(monkeypatch)
    plot_learning_curve(run)
    ax = saved[0].axes[0]
    assert ax.get_xlabel() == "agent steps (frame skip unknown)"
    assert not ax.child_axes and not any(":" in line.get_label() for line in ax.get_lines())


def test_evaluation_frames_of_a_pixel_env_at_another_size_leave_the_returns_alone():
    from mspp_torchrl.diagnostics import RandomPolicy
    from mspp_torchrl.episodes import evaluate_policy

    env = make_env("dmc:cartpole-balance", seed=0, frame_skip=8, from_pixels=True)
    try:
        policy = RandomPolicy(env.action_spec, observation_key="pixels")
        plain = evaluate_policy(env, policy, 1, seed=3, limit=20)
        small = evaluate_policy(env, policy, 1, seed=3, limit=20, record=True)
        big = evaluate_policy(env, policy, 1, seed=3, limit=20, record=True,
                              frame_size=96)
    finally:
        env.close()
    assert plain["returns"] == small["returns"] == big["returns"]
    assert small["frames"].shape == (21, 3, 64, 64)  # the observations themselves
    assert big["frames"].shape == (21, 3, 96, 96)


def test_fields_added_later_group_old_runs_with_new_ones_and_unread_fields_name_nothing(
        tmp_path):
    from mspp_torchrl.config import PRESETS, make_config
    from mspp_torchrl.reporting.scalars import ADDED_FIELDS

    for preset in PRESETS:  # the value every earlier run ran with is each preset's default
        cfg = make_config(preset)
        assert {k: getattr(cfg, k) for k in ADDED_FIELDS} == ADDED_FIELDS
    old = _configured_run(tmp_path, "old", [1.0, 3.0], algo="dreamer")
    config = json.loads((old / "config.json").read_text())
    del config["dreamer_repeat"], config["overlap_collection"]  # written before the fields
    (old / "config.json").write_text(json.dumps(config))
    new = _configured_run(tmp_path, "new", [3.0, 5.0], algo="dreamer", seed=1)
    single3 = _configured_run(tmp_path, "s3", [7.0, 9.0], algo="dreamer", dreamer_repeat=3)
    mspp2 = _configured_run(tmp_path, "m2", [2.0, 2.0], repeats=[1, 2])
    curves = aggregate_runs([old, new, single3, mspp2])
    # dreamer_repeat tells the dreamer groups apart; MSPP's one group needs no field (the
    # fields an algorithm does not read, repeats for dreamer, dreamer_repeat for mspp, none).
    assert sorted(curves) == ["dreamer, dreamer_repeat=1", "dreamer, dreamer_repeat=3", "mspp"]
    assert curves["dreamer, dreamer_repeat=1"]["mean"].tolist() == [2.0, 4.0]
    assert curves["dreamer, dreamer_repeat=1"].attrs["seeds"] == [0, 1]
    mspp3 = _configured_run(tmp_path, "m3", [4.0, 4.0], repeats=[1, 2, 3])
    assert sorted(aggregate_runs([new, mspp2, mspp3])) == [
        "dreamer", "mspp, repeats=[1,2,3]", "mspp, repeats=[1,2]"]
