"""Configuration: presets, overrides, validation, and the CLI's exit code 2 on bad values."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from mspp_torchrl.config import (
    COMPONENT_ARGUMENTS,
    DEFAULT_PRESET,
    FIELDS,
    PRESETS,
    RESUMABLE_OVERRIDES,
    TASK_SETTINGS,
    ConfigError,
    TrainConfig,
    component_kwargs,
    config_from_dict,
    config_to_dict,
    help_text,
    make_config,
    parse_overrides,
    validate_config,
)

ROOT = Path(__file__).resolve().parents[1]


def test_every_field_is_documented():
    fields = dataclasses.fields(TrainConfig)
    assert all(f.metadata.get("help") for f in fields)
    page = (ROOT / "docs" / "guides" / "presets.md").read_text()
    missing = [f.name for f in fields if f"`{f.name}`" not in page]
    assert not missing, f"fields missing from docs/guides/presets.md: {missing}"
    # The table is generated: defaults and preset values on the page are the code's.
    from mspp_torchrl.config import fields_markdown

    assert fields_markdown() in page, "regenerate the table with config.fields_markdown()"


def test_the_defaults_are_what_runs_and_paper_holds_the_papers_values():
    # TrainConfig() and --help show what a run without overrides runs: the default preset.
    defaults = TrainConfig()
    assert defaults.preset == DEFAULT_PRESET == "cpu"
    assert defaults == make_config() == parse_overrides([]) == config_from_dict({})
    text = help_text()
    for f in dataclasses.fields(TrainConfig):
        assert f"  {f.name}={getattr(defaults, f.name)!r}" in text, f.name
    # Each preset holds every field the presets set (complete data); the others are the same
    # in every preset.
    names = {name for name, f in FIELDS.items() if "presets" in f.metadata}
    assert all(set(values) == names for values in PRESETS.values())
    same = set(FIELDS) - names - {"preset"}
    for preset in PRESETS:
        cfg = make_config(preset)
        assert all(getattr(cfg, n) == getattr(defaults, n) for n in same), preset
    paper = make_config("paper")
    assert paper.from_pixels and (paper.batch_size, paper.seq_len) == (50, 50)
    assert (paper.num_candidates, paper.top_k, paper.optim_steps) == (1200, 100, 10)
    assert (paper.model_lr, paper.actor_lr, paper.adam_eps) == (1e-3, 8e-5, 1e-7)
    assert (paper.collect_interval, paper.training_repeats) == (100, 5)


def test_resumable_overrides_are_declared_on_the_fields():
    assert set(RESUMABLE_OVERRIDES) == {
        "total_env_steps", "stop_after_episodes", "progress", "num_threads", "compile",
        "video_size", "collector", "num_workers", "envs_per_worker", "ray_address"}


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_are_valid(preset):
    validate_config(make_config(preset), check_env=False)


def test_cli_overrides_win_over_the_preset_in_any_order():
    a = parse_overrides(["env=dmc:cartpole-balance", "algo=dreamer", "seed=3", "preset=debug",
                         "total_env_steps=20000", "batch_size=5"])
    b = parse_overrides(["batch_size=5", "total_env_steps=20000", "preset=debug",
                         "algo=dreamer", "seed=3", "env=dmc:cartpole-balance"])
    assert a == b
    assert (a.env, a.algo, a.seed, a.total_env_steps, a.batch_size) == (
        "dmc:cartpole-balance", "dreamer", 3, 20000, 5)
    assert a.seq_len == PRESETS["debug"]["seq_len"]
    assert parse_overrides([]).preset == "cpu"
    assert parse_overrides([]).from_pixels is False
    assert parse_overrides(["repeats=[1,3]"]).repeats == [1, 3]
    assert parse_overrides(["env=gym:HalfCheetah-v5"]).env == "gym:HalfCheetah-v5"


def test_task_settings_apply_after_the_preset_and_lose_to_explicit_fields(tmp_path):
    cheetah = "gym:HalfCheetah-v5"
    for cfg in (make_config("cpu", env=cheetah), parse_overrides([f"env={cheetah}"]),
                parse_overrides([f"env={cheetah}", "preset=cpu"]),
                config_from_dict({"env": cheetah})):
        assert (cfg.frame_skip, cfg.total_env_steps) == (4, 25_000)
        assert cfg.batch_size == PRESETS["cpu"]["batch_size"]  # the rest is the preset's
    # A field given explicitly wins, wherever it stands on the line. The entry's budget counts
    # agent steps of its frame skip: with another frame skip the preset's budget stands.
    cfg = parse_overrides(["frame_skip=8", f"env={cheetah}"])
    assert (cfg.frame_skip, cfg.total_env_steps) == (8, PRESETS["cpu"]["total_env_steps"])
    cfg = make_config("cpu", env=cheetah, total_env_steps=100)
    assert (cfg.frame_skip, cfg.total_env_steps) == (4, 100)
    # Only the named preset's table, only the env named exactly.
    assert make_config("paper", env=cheetah).frame_skip == PRESETS["paper"]["frame_skip"] == 2
    assert make_config("debug", env=cheetah).total_env_steps == PRESETS["debug"]["total_env_steps"]
    for env in ("gym:HalfCheetah-v4", "gym:Ant-v4", "dmc:hopper-hop", "dmc:cartpole-balance"):
        assert make_config("cpu", env=env).frame_skip == 8
    # A run resumes with the values it started with (a run from before the table keeps 8).
    old = config_to_dict(make_config("cpu", env=cheetah, frame_skip=8, total_env_steps=12_500))
    (tmp_path / "config.json").write_text(json.dumps(old))
    resumed = parse_overrides([f"resume={tmp_path}"])
    assert (resumed.frame_skip, resumed.total_env_steps) == (8, 12_500)


def test_presets_and_task_settings_cannot_be_changed_at_run_time():
    # One process, one table: a change would reach every later run without a trace in its
    # config. A run changes a value through its overrides; its lists are its own.
    with pytest.raises(TypeError):
        PRESETS["cpu"]["batch_size"] = 3
    with pytest.raises(TypeError):
        TASK_SETTINGS["cpu"]["gym:Ant-v5"]["frame_skip"] = 2
    with pytest.raises(TypeError):
        PRESETS["new"] = {}
    with pytest.raises(AttributeError):
        PRESETS["cpu"]["repeats"].append(5)
    cfg = make_config("cpu")
    cfg.repeats.append(5)
    assert make_config("cpu").repeats == [1, 2, 3, 4] == list(PRESETS["cpu"]["repeats"])


@pytest.mark.parametrize(("preset", "env"), [
    (preset, env) for preset, table in TASK_SETTINGS.items() for env in table])
def test_every_task_setting_is_valid_keeps_the_budget_and_is_documented(preset, env):
    values = TASK_SETTINGS[preset][env]
    assert preset in PRESETS and set(values) <= set(FIELDS)
    cfg = make_config(preset, env=env)
    validate_config(cfg, check_env=False)
    # The same budget in simulator steps as the preset's on any other task.
    base = PRESETS[preset]
    assert (cfg.frame_skip * cfg.total_env_steps
            == base["frame_skip"] * base["total_env_steps"])
    # One row of the task table of docs/guides/presets.md names the entry and every value.
    page = (ROOT / "docs" / "guides" / "presets.md").read_text()
    rows = [line for line in page.splitlines()
            if line.startswith(f"| `{preset}` | `{env}` |")]
    assert len(rows) == 1, f"one row for {preset} / {env} in docs/guides/presets.md"
    for name, value in values.items():
        assert f"`{name}={value}`" in rows[0]


def test_config_round_trips_through_a_dict():
    cfg = make_config("debug", algo="planet", repeats=[2, 4], name="x")
    assert config_from_dict(config_to_dict(cfg)) == cfg


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"algo": "sac"}, "algo"),
        ({"repeats": [1, 1]}, "repeats"),
        ({"repeats": [0, 2]}, "repeats"),
        ({"repeats": []}, "repeats"),
        ({"top_k": 33}, "top_k"),
        ({"top_k": 1}, "top_k"),
        ({"batch_size": 0}, "batch_size"),
        ({"total_env_steps": -5}, "total_env_steps"),
        ({"collect_interval": 0}, "collect_interval"),
        ({"model_lr": 0.0}, "model_lr"),
        ({"gamma": 1.5}, "gamma"),
        ({"logger": "mlflow"}, "logger"),
        ({"device": "tpu"}, "device"),
        ({"seq_len": 200}, "seq_len"),  # > 125 steps per episode at frame_skip 8
        ({"env": "dmc:nope-nothing"}, "env"),
        ({"env": "cartpole"}, "env"),
        ({"from_pixels": True, "image_size": 32}, "image_size"),
        ({"precision": "fp16"}, "precision"),
    ],
)
def test_invalid_values_name_the_field(overrides, field):
    cfg = make_config("debug", **overrides)
    with pytest.raises(ConfigError) as info:
        validate_config(cfg)
    message = str(info.value)
    assert message.startswith(f"{field}="), message
    assert "\n" not in message


def test_unknown_preset_and_field():
    with pytest.raises(ConfigError, match=r"^preset='fast'"):
        parse_overrides(["preset=fast"])
    with pytest.raises(ConfigError, match=r"^bogus="):
        parse_overrides(["bogus=1"])
    with pytest.raises(ConfigError, match="seed"):
        parse_overrides(["seed=abc"])


# A value of the wrong type for every field type of TrainConfig: (command-line text, the same
# value in Python, the words the message uses for the type).
WRONG_TYPE = {
    int: ("abc", "abc", "expected an integer"),
    float: ("abc", "abc", "expected a number"),
    bool: ("maybe", "maybe", "expected true or false"),
    str: ("[1,2]", [1, 2], "expected a string"),
    str | None: ("[1,2]", [1, 2], "expected a string or null"),
    int | None: ("abc", "abc", "expected an integer or null"),
    float | None: ("abc", "abc", "expected a number or null"),
    bool | None: ("maybe", "maybe", "expected true or false or null"),
    list[int]: ("[1,x]", [1, "x"], "expected a list of integers, e.g. [1,2]"),
}
FIELD_TYPES = typing.get_type_hints(TrainConfig)


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(TrainConfig)])
def test_a_value_of_the_wrong_type_names_the_field_the_value_and_the_type(name):
    assert FIELD_TYPES[name] in WRONG_TYPE, f"add a wrong value for {FIELD_TYPES[name]}"
    text, value, words = WRONG_TYPE[FIELD_TYPES[name]]
    expected = f"{name}={value!r}: {words}"
    for build in (
        lambda: parse_overrides([f"{name}={text}"]),
        lambda: make_config(**{name: value}),
        lambda: config_from_dict({name: value}),
        lambda: config_from_dict({"preset": "debug", "seed": 1, name: value}),
    ):
        with pytest.raises(ConfigError) as info:
            build()
        assert str(info.value) == expected


def test_type_conversion_follows_the_command_line():
    # OmegaConf's rules, as for an override: the text of an integer is an integer, and so on.
    cfg = make_config("debug", seed="3", free_nats=1, repeats=(1, 3), name=7)
    assert (cfg.seed, cfg.free_nats, cfg.repeats, cfg.name) == (3, 1.0, [1, 3], "7")
    assert type(cfg.free_nats) is float and type(cfg.repeats) is list
    assert cfg == parse_overrides(["preset=debug", "seed=3", "free_nats=1", "repeats=[1,3]",
                                   "name=7"])
    with pytest.raises(ConfigError, match=r"^seed=1\.5: expected an integer$"):
        parse_overrides(["seed=1.5"])
    with pytest.raises(ConfigError, match=r"^seed=None: expected an integer$"):
        parse_overrides(["seed=null"])


@pytest.mark.parametrize(
    ("key", "close"),
    [("batchsize", "batch_size"), ("batch-size", "batch_size"), ("topk", "top_k"),
     ("seeds", "seed"), ("pixels", "from_pixels"), ("learning_rate", None), ("nope", None)],
)
def test_an_unknown_field_suggests_the_closest(key, close):
    hint = f"; did you mean {close}?" if close else ""
    with pytest.raises(ConfigError) as info:
        parse_overrides([f"{key}=3"])
    assert str(info.value) == f"{key}='3': unknown field{hint} (see mspp-train --help)"
    python = f"{key}=3: unknown field{hint} (see mspp_torchrl.config.TrainConfig)"
    for build in (lambda: make_config("debug", **{key: 3}), lambda: config_from_dict({key: 3})):
        with pytest.raises(ConfigError) as info:
            build()
        assert str(info.value) == python


def test_a_wrong_type_with_resume_is_named_before_the_run_is_read(tmp_path):
    with pytest.raises(ConfigError, match=r"^total_env_steps='many': expected an integer$"):
        parse_overrides([f"resume={tmp_path}", "total_env_steps=many"])


def _cli(*args: str, env: dict | None = None, cwd: Path | None = None):
    full_env = {**os.environ, **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "mspp_torchrl.pipeline", *args],
        capture_output=True, text=True, timeout=120, env=full_env, cwd=cwd,
    )


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["env=dmc:nope-nothing"], "env"),
        (["env=gym:NoSuchEnv-v0"], "env"),
        (["algo=sac"], "algo"),
        (["preset=fast"], "preset"),
        (["repeats=[1,1]"], "repeats"),
        (["repeats=[0]"], "repeats"),
        (["top_k=64", "num_candidates=32"], "top_k"),
        (["batch_size=0"], "batch_size"),
        (["total_env_steps=0"], "total_env_steps"),
        (["eval_episodes=-1"], "eval_episodes"),
        (["bogus=3"], "bogus"),
        (["batchsize=3"], "did you mean batch_size?"),
        (["seed=abc"], "seed='abc': expected an integer"),
        (["free_nats=x"], "free_nats='x': expected a number"),
        (["logger=tensorboard"], "logger"),  # not installed here
        (["resume=/nonexistent/run"], "resume"),
    ],
)
def test_main_invalid_configuration_returns_2_with_one_line(tmp_path, capsys, args, field):
    from mspp_torchrl.pipeline import main

    if field == "logger":
        import importlib.util

        if importlib.util.find_spec("tensorboard") is not None:
            pytest.skip("tensorboard is installed")
    assert main(["preset=debug", f"runs_root={tmp_path}", *args]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert field in lines[0]
    assert not any(tmp_path.iterdir()), "no run directory may be created"


@pytest.mark.parametrize(
    ("args", "field"),
    [(["env=dmc:nope-nothing"], "env"), (["repeats=[1,1]"], "repeats"),
     (["top_k=64"], "top_k")],
)
def test_cli_invalid_configuration_exits_2_with_one_line(tmp_path, args, field):
    proc = _cli("preset=debug", f"runs_root={tmp_path}", *args, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert f"{field}=" in lines[0] and "Traceback" not in proc.stderr
    assert not any(tmp_path.iterdir()), "no run directory may be created"


def test_cli_pixels_with_an_env_that_cannot_render_exits_2(tmp_path):
    # GLFW needs an X display: without DISPLAY, MuJoCo cannot create a rendering context.
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    env["MUJOCO_GL"] = "glfw"
    proc = subprocess.run(
        [sys.executable, "-m", "mspp_torchrl.pipeline", "preset=debug", "from_pixels=true",
         f"runs_root={tmp_path}"],
        capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path,
    )
    if proc.returncode == 0:
        pytest.skip("GLFW rendering works on this machine")
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "from_pixels=True" in lines[0], proc.stderr
    assert not any(tmp_path.iterdir())


def test_help_lists_every_field(capsys):
    from mspp_torchrl.pipeline import main

    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for f in dataclasses.fields(TrainConfig):
        assert f"  {f.name}=" in out
    assert "--print-config" in out and "--cfg job" in out


def test_precision_auto_is_resolved_per_device_and_reaches_every_component():
    from mspp_torchrl.precision import native_bf16
    from mspp_torchrl.runs import build_run, planner_kwargs

    cfg = make_config("debug")
    assert (cfg.precision, cfg.compile) == ("fp32", False)  # machine fields, in no preset
    assert all("precision" not in values for values in PRESETS.values())
    with pytest.raises(ConfigError, match=r"^precision='fp16': choose one of auto, fp32, bf16$"):
        validate_config(make_config("debug", precision="fp16"), check_env=False)
    # auto: bf16 for the update where the CPU multiplies bfloat16 natively, the planner
    # fp32 (its small matrices lose to the casts at the cpu preset's 100 candidates).
    expected = "bf16" if native_bf16("cpu") else "fp32"
    run = build_run(cfg, envs=False, device="cpu")
    assert run.precision == {"update": "fp32", "planner": "fp32"}  # the default
    run = build_run(make_config("debug", precision="auto"), envs=False, device="cpu")
    assert run.precision == {"update": expected, "planner": "fp32"}
    assert (run.world_model_loss.precision, run.agents.precision) == (expected, expected)
    assert run.planner.precision == run.planner.fused.precision == "fp32"
    assert planner_kwargs(cfg, "cpu")["precision"] == "fp32"
    run = build_run(make_config("debug", precision="bf16", compile=True), envs=False)
    assert run.precision == {"update": "bf16", "planner": "bf16"}
    assert (run.planner.fused.precision, run.agents.compile_steps,
            run.planner.fused.compile_steps) == ("bf16", True, True)
    assert "compile" in RESUMABLE_OVERRIDES and "precision" not in RESUMABLE_OVERRIDES


#: What every preset resolved to before the presets became complete data (issue 20): the
#: redesign may not change a number. Changed since, with no effect on learning: video_size (new),
#: video (debug: false), overlap_collection and continue_head (new, off everywhere),
#: dreamer_repeat (new, 1: Dreamer); and num_threads (cpu: 0, issue 21), which changes float
#: rounding only.
PRESET_VALUES = json.loads((ROOT / "tests" / "data" / "preset_values.json").read_text())


@pytest.mark.parametrize("preset", sorted(PRESET_VALUES))
def test_every_preset_resolves_to_the_values_it_always_had(preset):
    assert sorted(PRESETS) == sorted(PRESET_VALUES)
    expected = PRESET_VALUES[preset]
    assert config_to_dict(make_config(preset)) == expected
    assert config_to_dict(parse_overrides([f"preset={preset}"])) == expected
    assert config_to_dict(config_from_dict({"preset": preset})) == expected
    if preset == "cpu":  # the default preset: what a run without preset= gets
        assert config_to_dict(parse_overrides([])) == expected
        assert config_to_dict(config_from_dict({})) == expected


# A bound each component checks itself (check_arguments), named by the config field: the
# component's argument names in the reason are the config's too.
@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"top_k": 64}, "top_k=64: must be <= num_candidates (32)"),
        ({"top_k": 1}, "top_k=1: must be ... >= 2"),
        ({"planning_horizon": 0}, "planning_horizon=0: must be ... >= 1"),
        ({"cem_min_std": -1.0}, "cem_min_std=-1.0: must be ...>= 0"),
        ({"planning_discount": 0.0}, "planning_discount=0.0: must ...(0, 1]"),
        ({"cem_smoothing": 1.5}, "cem_smoothing=1.5: must ...(0, 1]"),
        ({"planner_proposals": "grid"},
         "planner_proposals='grid': choose one of gaussian, broadcast, rollout"),
        ({"actor_init_std": 1.0, "actor_min_std": 2.0},
         "actor_min_std=2.0: must lie in [0, actor_init_std=1.0)"),
        ({"actor_init_std": 0.0}, "actor_init_std=0.0: must be a finite number > 0"),
        ({"actor_mean_scale": float("inf")}, "actor_mean_scale=inf: must be a finite number > 0"),
        ({"actor_entropy": -0.1}, "actor_entropy=-0.1: must be a finite number >= 0"),
        ({"imagination_horizon": 0}, "imagination_horizon=0: must be an integer >= 1"),
        ({"actor_hidden": 0}, "actor_hidden=0: must be an integer >= 1"),
        ({"gamma": 1.5}, "gamma=1.5: must lie in [0, 1]"),
        ({"lmbda": -0.5}, "lmbda=-0.5: must lie in [0, 1]"),
        ({"repeats": [1, 1]}, "repeats=[1, 1]: repeats must not contain duplicates"),
        ({"kl_balance": 1.0}, "kl_balance=1.0: must be None or lie in (0, 1)"),
        ({"free_nats": -1.0}, "free_nats=-1.0: must be a finite number >= 0"),
        ({"reco_scale": 0.0}, "reco_scale=0.0: must be a finite number > 0"),
        ({"reward_scale": -2.0}, "reward_scale=-2.0: must be a finite number > 0"),
        ({"model_lr": 0.0}, "model_lr=0.0: must be a finite number > 0"),  # config-only
        ({"batch_size": 0}, "batch_size=0: must be an integer >= 1"),  # config-only
        ({"imagination_starts": 0}, "imagination_starts=0: must be an integer >= 1"),
    ],
)
def test_component_bounds_are_named_by_the_config_field(overrides, message):
    # "...": wording that is the component's own (e.g. "an int" or "an integer").
    with pytest.raises(ConfigError) as info:
        validate_config(make_config("debug", **overrides), check_env=False)
    pattern = ".*".join(re.escape(part) for part in message.split("..."))
    assert re.match(pattern, str(info.value)), str(info.value)
    assert "\n" not in str(info.value)


def test_component_arguments_is_the_one_table_of_names():
    import inspect

    from mspp_torchrl.objectives import PruningActorsLoss
    from mspp_torchrl.planners import MSPPPlanner
    from mspp_torchrl.runs import planner_kwargs
    from mspp_torchrl.world_model import RSSMWorldModel, WorldModelLoss

    assert all(name in FIELDS for table in COMPONENT_ARGUMENTS.values() for name in table)
    # Every argument is one of the component's constructor's.
    for component, cls in (("world_model", RSSMWorldModel), ("world_model_loss", WorldModelLoss),
                           ("agents", PruningActorsLoss), ("planner", MSPPPlanner)):
        params = inspect.signature(cls.__init__).parameters
        arguments = [a for args in COMPONENT_ARGUMENTS[component].values() for a in args]
        assert set(arguments) <= set(params), component
    # The table gives what the run is built with today.
    for preset in PRESETS:
        cfg = make_config(preset)
        built = planner_kwargs(cfg, "cpu")
        table = component_kwargs(cfg, "planner")
        assert table == {k: built[k] for k in table}, preset
        agents = component_kwargs(cfg, "agents")
        assert (agents["horizon"], agents["min_std"], agents["value_hidden"]) == (
            cfg.imagination_horizon, cfg.actor_min_std, cfg.actor_hidden)


def test_the_algorithms_of_the_config_are_the_runs_table():
    """`algo` is mapped to components in runs.ALGORITHMS alone; the config lists its names."""
    from mspp_torchrl.config import ALGOS
    from mspp_torchrl.runs import ALGORITHMS, agent_repeats, build_run

    assert ALGOS == tuple(ALGORITHMS)
    for algo in ALGOS:
        run = build_run(make_config("debug", algo=algo), envs=False)
        repeats = agent_repeats(run.cfg)
        assert (run.agents is None) == (repeats is None)
        assert repeats is None or run.agents.repeats == repeats
        acts = type(run.planner).__name__
        assert acts == {"planner": "MSPPPlanner", "actor": "ActorPolicy"}[
            ALGORITHMS[algo].acts], algo
