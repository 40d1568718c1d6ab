"""Training configuration: a Hydra structured config, three presets, validation.

[`TrainConfig`][mspp_torchrl.config.TrainConfig] is a dataclass registered in Hydra's
``ConfigStore`` (as TorchRL's own example scripts register theirs). Command lines are Hydra
overrides::

    mspp-train env=dmc:cartpole-balance algo=dreamer seed=3 preset=cpu total_env_steps=20000

``env=dmc:cartpole-balance`` needs no quoting: ``:`` and ``-`` are legal in an unquoted
Hydra value. A preset (``paper``, ``cpu``, ``debug``; `PRESETS`) sets the defaults of
the fields it lists; every field given explicitly on the command line (or as a keyword of
[`make_config`][mspp_torchrl.config.make_config]) wins over the preset, wherever it appears on the
line.

[`validate_config`][mspp_torchrl.config.validate_config] checks every field before any work starts
and raises [`ConfigError`][mspp_torchrl.config.ConfigError] whose one-line message starts with
``<field>=<value>``; the console script prints it and exits with status 2. The same holds for a
value of the wrong type (``seed='abc': expected an integer``) and an unknown field, which is
answered with the closest real one (``batchsize='3': unknown field; did you mean batch_size?``),
on the command line, in [`make_config`][mspp_torchrl.config.make_config] and in
[`config_from_dict`][mspp_torchrl.config.config_from_dict].
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import numbers
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

__all__ = [
    "ALGOS",
    "COLLECTORS",
    "LOGGERS",
    "PLANNER_VALUES",
    "PRECISION_CHOICES",
    "PRESETS",
    "ConfigError",
    "TrainConfig",
    "RESUMABLE_OVERRIDES",
    "config_from_dict",
    "default_run_name",
    "fields_markdown",
    "help_text",
    "config_to_dict",
    "make_config",
    "parse_overrides",
    "validate_config",
]

#: The training algorithms: MSPP, and the two baselines on the same code path.
ALGOS = ("mspp", "dreamer", "planet")
#: The supported TorchRL loggers.
LOGGERS = ("csv", "tensorboard", "wandb")
#: The collection engines (see [`mspp_torchrl.collect`][mspp_torchrl.collect]).
COLLECTORS = ("sync", "multi", "ray")
#: Terminal values of the planner's score (``planner_value``).
PLANNER_VALUES = ("none", "mean", "max", "min")
#: Values of ``precision`` (``"auto"``: chosen per device, see
#: [`resolve_precision`][mspp_torchrl.precision.resolve_precision]).
PRECISION_CHOICES = ("auto", "fp32", "bf16")

_CONFIG_NAME = "mspp_train"


class ConfigError(ValueError):
    """An invalid configuration value; the message names the field and the value."""


def _help(text: str, default: Any) -> Any:
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"help": text})
    return field(default=default, metadata={"help": text})


@dataclass
class TrainConfig:
    """Every setting of a training run (see ``docs/guides/presets.md`` for the table).

    The dataclass defaults are the ``paper`` preset;
    [`make_config`][mspp_torchrl.config.make_config] (and the command line) apply a preset on top of
    them, then the explicit overrides. Each field's help text is in
    ``dataclasses.fields(TrainConfig)[i].metadata["help"]``.

    Examples:
        >>> cfg = TrainConfig()
        >>> cfg.algo, cfg.batch_size, cfg.seq_len, cfg.repeats
        ('mspp', 50, 50, [1, 2, 3, 4])
        >>> all("help" in f.metadata for f in dataclasses.fields(TrainConfig))
        True
    """

    # -- what to run -----------------------------------------------------------------------
    env: str = _help("Task, 'dmc:<domain>-<task>' or 'gym:<EnvId>'.", "dmc:cartpole-balance")
    algo: str = _help(
        "'mspp' (pruning agents + fused CEM planner), 'dreamer' (one agent, i = 1, acts "
        "with its actor) or 'planet' (no agents, CEM from N(0, I)).",
        "mspp",
    )
    preset: str = _help("Defaults to start from: 'paper', 'cpu' or 'debug'.", "cpu")
    seed: int = _help("Seed of torch, numpy, random and the environments.", 0)
    # -- environment -----------------------------------------------------------------------
    from_pixels: bool = _help("Observe 64x64 RGB pixels instead of the state vector.", True)
    image_size: int = _help("Frame height and width (the world model needs 64).", 64)
    frame_skip: int = _help("Simulator steps per agent step (env action repeat).", 2)
    # -- budget and schedule (Algorithm 2) ------------------------------------------------
    total_env_steps: int = _help(
        "Training budget in agent steps of training episodes (seed episodes included, "
        "evaluation episodes not). Training stops after the episode that reaches it.",
        500_000,
    )
    seed_episodes: int = _help("S: random-action episodes collected first.", 5)
    collect_interval: int = _help("C: update steps between two collected episodes.", 100)
    batch_size: int = _help("B: sequences per update batch.", 50)
    seq_len: int = _help("L: steps per sequence (at most the episode length).", 50)
    replay_capacity: int = _help("Transitions kept in the replay (oldest dropped).", 1_000_000)
    cross_episodes: bool | None = _help(
        "Replay windows may run over episode ends (the world model restarts at is_init), "
        "needed where episodes end before seq_len steps; null: on for 'gym:' tasks, off "
        "for 'dmc:' tasks (fixed-length episodes, sampled as the reference code does).",
        None,
    )
    # -- world model ---------------------------------------------------------------------
    state_dim: int = _help("Size of the stochastic RSSM state s_t.", 30)
    belief_dim: int = _help("Size of the deterministic RSSM belief h_t.", 200)
    hidden_dim: int = _help("Width of the RSSM and head MLPs.", 200)
    embedding_dim: int = _help("Size of the observation embedding.", 1024)
    free_nats: float = _help("Lower clip of the per-step KL.", 3.0)
    reco_scale: float = _help(
        "Weight of the reconstruction term: 1 is Eq. 1's unit-variance Gaussian decoder; "
        "s is a decoder std of 1/sqrt(s) (state observations need precision far below 1).",
        1.0,
    )
    reward_scale: float = _help(
        "Weight of the reward term: 1 is Eq. 1's unit-variance reward head; s is a reward std "
        "of 1/sqrt(s).",
        1.0,
    )
    kl_balance: float | None = _help(
        "KL balancing alpha in (0, 1) (DreamerV2: 0.8; the prior learns faster than the "
        "posterior is pulled to it); null: the plain KL of Eq. 1.",
        None,
    )
    model_lr: float = _help("Adam learning rate of the world model.", 1e-3)
    # -- pruning agents (actor-critic in imagination) -------------------------------------
    repeats: list[int] = _help("I: the repeat i of each pruning agent (algo=mspp).", [1, 2, 3, 4])
    training_repeats: int = _help("G: actor-critic updates per update step.", 5)
    imagination_horizon: int = _help("H: imagined steps per actor-critic update.", 15)
    imagination_starts: int | None = _help(
        "Start states of each imagination: a random subset of the batch's B x L posterior "
        "latents (null: all of them, as Dreamer-v1 and the paper's code).",
        None,
    )
    gamma: float = _help("Discount of the lambda-returns.", 0.99)
    lmbda: float = _help("TD(lambda) parameter.", 0.95)
    actor_hidden: int = _help("Hidden width of the actor and value MLPs.", 200)
    actor_lr: float = _help("Adam learning rate of the actors.", 8e-5)
    value_lr: float = _help("Adam learning rate of the value networks.", 8e-5)
    adam_eps: float = _help("Adam epsilon of every optimiser.", 1e-7)
    grad_clip: float = _help("Gradient-norm clip (world model; each agent separately).", 100.0)
    actor_init_std: float = _help("Initial pre-tanh std of the actors (Dreamer-v1: 5).", 5.0)
    actor_min_std: float = _help("Lower bound of the actors' pre-tanh std.", 1e-4)
    actor_mean_scale: float = _help("Bound of the actors' pre-tanh mean (Dreamer-v1: 5).", 5.0)
    actor_entropy: float = _help(
        "Weight of the squashed-action entropy bonus in the actor loss (0: Eq. 20 as in the "
        "paper).",
        0.0,
    )
    return_norm: bool = _help(
        "Divide the actor objective by max(1, S), S a moving 5-95 percentile range of the "
        "lambda-returns (DreamerV3), so actor_entropy is relative to the return scale.",
        False,
    )
    pretrain_updates: int = _help(
        "Extra update steps right after the seed episodes, before the first trained episode "
        "(0: none, Algorithm 2).",
        0,
    )
    # -- planner (Algorithm 1) -----------------------------------------------------------
    planning_horizon: int = _help("Planning horizon of the CEM planner.", 8)
    optim_steps: int = _help("U: CEM iterations per action.", 10)
    num_candidates: int = _help("J: CEM candidates per iteration.", 1200)
    top_k: int = _help("K: candidates kept to refit the CEM Gaussian (2 <= K <= J).", 100)
    exploration_noise: float = _help("Std of the Gaussian action noise while training.", 0.3)
    planner_value: str = _help(
        "Terminal value of the planner's score: 'none' (Algorithm 1) or 'mean' / 'max' / "
        "'min' of the agents' value networks at the plan's last latent (algo=mspp).",
        "none",
    )
    planning_discount: float = _help(
        "Per-step discount of the planner's score (1: Algorithm 1's plain reward sum).", 1.0
    )
    cem_smoothing: float = _help(
        "Eq. 29's alpha in (0, 1]: weight of the elite refit against the previous CEM "
        "distribution (1: plain refit, Algorithm 1).",
        1.0,
    )
    cem_min_std: float = _help("Lower bound of the CEM std (0: none, Algorithm 1).", 0.0)
    planner_sample_prior: bool = _help(
        "Score the planner's candidates with sampled prior transitions (Algorithm 1, PlaNet) "
        "or, false, with the prior mean.",
        True,
    )
    planner_proposals: str = _help(
        "Iteration 0 of the planner (algo=mspp): 'broadcast' (Algorithm 1: each agent's action "
        "distribution at the current state, fresh noise per step) or 'rollout' (each agent's "
        "policy rolled out in the world model, re-deciding every i steps).",
        "broadcast",
    )
    # -- evaluation, outputs, checkpoints ------------------------------------------------
    eval_every: int = _help("Evaluate every N training episodes (and at the end).", 10)
    eval_episodes: int = _help("Deterministic evaluation episodes per evaluation.", 5)
    video: bool = _help("Write an mp4 of the first episode of every evaluation.", True)
    checkpoint_every: int = _help("Checkpoint every N training episodes (and at the end).", 10)
    logger: str = _help("'csv', 'tensorboard' or 'wandb' (offline unless WANDB_MODE).", "csv")
    runs_root: str = _help("Parent directory of the default run directories.", "runs")
    name: str | None = _help(
        "Run directory name under runs_root (an absolute path is used as is); default "
        "'<env>_<algo>_seed<seed>_<YYYYmmdd-HHMMSS>'. An existing directory is refused.",
        None,
    )
    resume: str | None = _help("RUN_DIR to continue from its last checkpoint.", None)
    stop_after_episodes: int | None = _help(
        "Debugging: stop (checkpoint, exit 0, resumable) once this many training episodes "
        "have been collected, as if interrupted at that episode boundary.",
        None,
    )
    # -- machine -------------------------------------------------------------------------
    device: str = _help("'auto' (CUDA when present), 'cpu', 'cuda' or 'cuda:<n>'.", "auto")
    num_threads: int = _help("torch CPU threads; 0 = all cores.", 0)
    deterministic: bool = _help("torch.use_deterministic_algorithms (warn-only on CUDA).", True)
    precision: str = _help(
        "'fp32', 'bf16' (bfloat16 matrix products in the world-model update, imagination "
        "and the planner's rollouts; losses, KL, lambda-returns, latents, optimiser state "
        "and CEM statistics stay float32) or 'auto': on a CPU with native bfloat16 (AMX / "
        "AVX512-BF16) bf16 for the update and fp32 for the planner (measured faster at the "
        "cpu preset), fp32 elsewhere, CUDA included (not measured yet). Resolved at the "
        "start of each session; summary.json records it. Default fp32: the learning results "
        "of docs/results.md are fp32 runs (docs/guides/performance.md).",
        "fp32",
    )
    compile: bool = _help(
        "torch.compile the steps of the hot loops (imagination step, fused planner step); "
        "the first calls of each shape compile (about a minute on a 2-core CPU; needs a C++ "
        "compiler on CPU).",
        False,
    )
    progress: bool = _help("Show a tqdm progress bar over environment steps.", True)
    # -- collection (scale-out; docs/guides/distributed.md) ------------------------------
    collector: str = _help(
        "Collection engine: 'sync' (one env in this process, one episode per phase), "
        "'multi' (TorchRL MultiSyncCollector, num_workers processes) or 'ray' (TorchRL "
        "RayCollector, num_workers Ray actors).",
        "sync",
    )
    num_workers: int = _help("Collector workers (processes or Ray actors); 1 for 'sync'.", 1)
    envs_per_worker: int = _help(
        "Envs each worker steps together (one batched planner call); 1 for 'sync'.", 1
    )
    ray_address: str | None = _help(
        "collector=ray: the Ray cluster to join ('<head>:6379', 'ray://<head>:10001' or "
        "'auto'); null starts a local cluster with num_workers CPUs.",
        None,
    )


#: Fields that are part of a run's identity: ``resume=RUN_DIR`` may not change them.
#: The collection fields change how the data are collected, not the algorithm, so they may
#: change too (a run that collects with ``multi``/``ray`` is not bit-exact on resume anyway).
RESUMABLE_OVERRIDES = (
    "total_env_steps", "stop_after_episodes", "progress", "num_threads", "compile",
    "collector", "num_workers", "envs_per_worker", "ray_address",
)

_PAPER = {f.name: (f.default_factory() if f.default_factory is not dataclasses.MISSING
                   else f.default)
          for f in dataclasses.fields(TrainConfig)
          if f.name not in ("env", "algo", "preset", "seed", "logger", "runs_root", "name",
                            "resume", "stop_after_episodes", "device", "num_threads",
                            "deterministic", "precision", "compile", "progress",
                            "collector", "num_workers",
                            "envs_per_worker", "ray_address")}

#: Presets as data: each maps field names to the defaults it sets. ``paper`` is the paper's
#: setting (Sec. 4 and its reference code), ``cpu`` state observations sized for a 2-core
#: CPU (50k steps of cartpole-balance in about an hour), ``debug`` a few seconds.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": _PAPER,
    "cpu": {
        # State observations, sized for a 2-core CPU. The learning levers below are
        # deviations from the paper, each measured in docs/results.md and
        # docs/deviations.md: a control step of 8 simulator steps and a 12-step planning
        # horizon (the planner sees about 1 s ahead), the CEM std bounded below, the agents'
        # policies rolled out as iteration 0, the prior mean in the planner's rollouts, and
        # tanh-Gaussian actors that start near-uniform and keep their entropy.
        "from_pixels": False,
        "frame_skip": 8,
        "total_env_steps": 12_500,  # 100k simulator steps
        "seed_episodes": 5,
        "collect_interval": 100,
        "batch_size": 16,
        "seq_len": 32,
        "replay_capacity": 100_000,
        "state_dim": 20,
        "belief_dim": 100,
        "hidden_dim": 100,
        "embedding_dim": 100,
        "training_repeats": 1,
        "imagination_horizon": 15,
        "imagination_starts": 128,
        "actor_hidden": 100,
        "actor_init_std": 1.0,
        "return_norm": True,
        "actor_entropy": 3e-3,
        "planning_horizon": 12,
        "optim_steps": 4,
        "num_candidates": 100,
        "top_k": 10,
        "cem_min_std": 0.3,
        "planner_proposals": "rollout",
        "planner_sample_prior": False,
        "eval_every": 10,
        "eval_episodes": 5,
        "checkpoint_every": 10,
        "num_threads": 1,
    },
    "debug": {
        "from_pixels": False,
        "frame_skip": 8,
        "total_env_steps": 750,
        "seed_episodes": 2,
        "collect_interval": 5,
        "batch_size": 8,
        "seq_len": 10,
        "replay_capacity": 10_000,
        "state_dim": 8,
        "belief_dim": 32,
        "hidden_dim": 32,
        "embedding_dim": 32,
        "training_repeats": 1,
        "imagination_horizon": 5,
        "actor_hidden": 32,
        "planning_horizon": 4,
        "optim_steps": 2,
        "num_candidates": 32,
        "top_k": 4,
        "eval_every": 2,
        "eval_episodes": 1,
        "checkpoint_every": 2,
        "num_threads": 1,
    },
}

_FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}


def _register() -> None:
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=_CONFIG_NAME, node=TrainConfig)


def _fail(name: str, value: Any, why: str) -> ConfigError:
    return ConfigError(f"{name}={value!r}: {why}")


# ---------------------------------------------------------------------------------------------
# Field names and types: the messages of parse_overrides, make_config and config_from_dict
_TYPES = typing.get_type_hints(TrainConfig)
_TYPE_WORDS = {int: ("an integer", "integers"), float: ("a number", "numbers"),
               bool: ("true or false", "booleans"), str: ("a string", "strings")}
_CLI_HINT = " (see mspp-train --help)"
_API_HINT = " (see mspp_torchrl.config.TrainConfig)"


def _expected(tp: Any) -> str:
    """What a value of type ``tp`` looks like, in words: ``int | None`` -> 'an integer or null'."""
    args = typing.get_args(tp)
    if type(None) in args:
        return " or ".join(_expected(a) for a in args if a is not type(None)) + " or null"
    if typing.get_origin(tp) is list and len(args) == 1:
        plural = _TYPE_WORDS.get(args[0], (None, f"{args[0].__name__} values"))[1]
        return f"a list of {plural}" + (", e.g. [1,2]" if args[0] is int else "")
    return _TYPE_WORDS.get(tp, (f"a {getattr(tp, '__name__', tp)}",))[0]


def _unknown(key: str, value: Any, hint: str) -> ConfigError:
    # An unknown key is most often a typo of a real one: name the closest. The cutoff (difflib's
    # default is 0.6) keeps far-fetched guesses out: learning_rate is not training_repeats.
    close = difflib.get_close_matches(key, list(_FIELDS), n=1, cutoff=0.7)
    suggestion = f"; did you mean {close[0]}?" if close else ""
    return _fail(key, value, f"unknown field{suggestion}{hint}")


@functools.lru_cache(maxsize=1)
def _schema() -> DictConfig:
    # OmegaConf.merge copies its first argument, so the cached schema is never changed.
    return OmegaConf.structured(TrainConfig)


def _typed(values: dict[str, Any], hint: str) -> dict[str, Any]:
    """``values`` converted to their fields' types by OmegaConf, as Hydra converts overrides.

    Raises ConfigError for the first unknown key (with the closest field name) or the first
    value that does not convert (``<field>=<value>: expected <type>``).
    """
    from omegaconf.errors import InterpolationResolutionError

    for key in values:
        if key not in _FIELDS:
            raise _unknown(key, values[key], hint)
    try:
        checked = OmegaConf.to_object(OmegaConf.merge(_schema(), values))
    except Exception as err:
        # OmegaConf's own message ("Value 'abc' of type 'str' could not be converted to
        # Integer full_key: seed object_type=TrainConfig") does not say what is expected: find
        # the value and say it in words.
        for key, value in values.items():
            try:
                OmegaConf.to_object(OmegaConf.merge(_schema(), {key: value}))
            except InterpolationResolutionError as inner:
                raise _fail(key, value, _first_line(inner)) from None
            except Exception:
                raise _fail(key, value, f"expected {_expected(_TYPES[key])}") from None
        raise ConfigError(_first_line(err)) from None
    return {key: getattr(checked, key) for key in values}


def _first_line(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def parse_overrides(argv: list[str]) -> TrainConfig:
    """Builds a config from Hydra command-line overrides (``key=value`` strings).

    The preset named by ``preset=...`` (default ``cpu``) fills every field it lists that is
    not given explicitly; then the overrides are applied by Hydra's ``compose`` on the
    structured [`TrainConfig`][mspp_torchrl.config.TrainConfig] (types are checked by OmegaConf).
    ``resume=RUN_DIR`` reads the run's saved config instead; only `RESUMABLE_OVERRIDES` may change
    with it (other fields may be repeated with their saved values).

    Args:
        argv: the overrides, e.g. ``["env=dmc:cartpole-balance", "preset=debug"]``.

    Returns:
        The (not yet validated) config.

    Raises:
        ConfigError: an unknown key (the message names the closest field), a value of the
            wrong type (``<field>=<value>: expected <type>``), an unknown preset, a malformed
            override, or a resume with overrides it does not allow.

    Examples:
        >>> cfg = parse_overrides(["env=dmc:cartpole-balance", "preset=debug", "batch_size=4"])
        >>> cfg.env, cfg.preset, cfg.batch_size, cfg.seq_len == PRESETS["debug"]["seq_len"]
        ('dmc:cartpole-balance', 'debug', 4, True)
        >>> parse_overrides(["batch_size=4", "preset=debug"]).batch_size  # explicit wins
        4
        >>> parse_overrides(["nope=1"])
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: nope='1': unknown field (see mspp-train --help)
        >>> parse_overrides(["batchsize=3"])  # doctest: +NORMALIZE_WHITESPACE
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: batchsize='3': unknown field; did you mean batch_size?
        (see mspp-train --help)
        >>> parse_overrides(["seed=abc"])
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: seed='abc': expected an integer
    """
    from hydra import compose, initialize
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    explicit: dict[str, Any] = {}
    for item in argv:
        try:
            override = parser.parse_override(item)
        except Exception as err:  # Hydra's grammar errors
            key = item.split("=", 1)[0]
            why = _first_line(err)
            raise ConfigError(f"{key}: cannot parse override {item!r}: {why}") from None
        key = override.key_or_group
        if key not in _FIELDS:
            value = item.split("=", 1)[1] if "=" in item else None
            raise _unknown(key, value, _CLI_HINT)
        if override.is_sweep_override():
            raise _fail(key, item.split("=", 1)[1], "sweeps are not supported")
        explicit[key] = override.value()
    # Checked here, not left to compose: its error says only "Error merging override seed=abc".
    explicit = _typed(explicit, _CLI_HINT)

    if explicit.get("resume") is not None:
        return _resume_config(explicit)

    _register()
    GlobalHydra.instance().clear()
    try:
        with initialize(version_base=None, config_path=None):
            composed = compose(config_name=_CONFIG_NAME, overrides=list(argv))
    except Exception as err:  # type errors, missing values
        raise ConfigError(_first_line(err)) from None
    finally:
        GlobalHydra.instance().clear()
    cfg = OmegaConf.to_object(composed)
    return _apply_preset(cfg, explicit.keys())


def _apply_preset(cfg: TrainConfig, explicit) -> TrainConfig:
    preset = cfg.preset
    if preset not in PRESETS:
        raise _fail("preset", preset, f"unknown preset; choose one of {', '.join(PRESETS)}")
    values = {k: v for k, v in PRESETS[preset].items() if k not in explicit}
    values = {k: list(v) if isinstance(v, list) else v for k, v in values.items()}
    return dataclasses.replace(cfg, **values)


def _resume_config(explicit: dict[str, Any]) -> TrainConfig:
    run_dir = Path(str(explicit["resume"]))
    path = run_dir / "config.json"
    if not path.is_file():
        raise _fail("resume", str(run_dir), "no config.json there: not a run directory")
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise _fail("resume", str(run_dir), f"unreadable config.json: {_first_line(err)}") from None
    # Overrides that repeat the saved value are harmless; any other change is refused.
    extra = sorted(
        k for k in set(explicit) - {"resume", *RESUMABLE_OVERRIDES}
        if explicit[k] != saved.get(k)
    )
    if extra:
        raise _fail(
            extra[0], explicit[extra[0]],
            f"cannot be changed when resuming (allowed: {', '.join(RESUMABLE_OVERRIDES)})",
        )
    saved["stop_after_episodes"] = None  # a debugging stop applies to one session only
    saved.setdefault("cross_episodes", False)  # older runs: replays without stream ids
    saved.update({k: v for k, v in explicit.items() if k != "resume"})
    saved["resume"] = str(run_dir)
    return config_from_dict(saved)


def make_config(preset: str = "cpu", **overrides: Any) -> TrainConfig:
    """A config from a preset and keyword overrides (the Python twin of the command line).

    Args:
        preset: ``"paper"``, ``"cpu"`` or ``"debug"``.
        **overrides: field values; they win over the preset. Each is converted to its field's
            type as on the command line (OmegaConf's rules: ``"3"`` -> ``3`` for an integer).

    Returns:
        The (not yet validated) config.

    Raises:
        ConfigError: an unknown preset or field (the message names the closest field), or a
            value of the wrong type.

    Examples:
        >>> cfg = make_config("debug", algo="planet", seed=3)
        >>> cfg.algo, cfg.seed, cfg.from_pixels, cfg.top_k
        ('planet', 3, False, 4)
        >>> make_config("paper").from_pixels
        True
        >>> make_config("debug", top_k="many")
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: top_k='many': expected an integer
        >>> make_config("debug", topk=8)  # doctest: +NORMALIZE_WHITESPACE
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: topk=8: unknown field; did you mean top_k?
        (see mspp_torchrl.config.TrainConfig)
    """
    typed = _typed({"preset": preset, **overrides}, _API_HINT)
    cfg = dataclasses.replace(TrainConfig(preset=typed.pop("preset")), **typed)
    return _apply_preset(cfg, typed.keys())


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The config as a plain dict (JSON/YAML-ready).

    Examples:
        >>> config_to_dict(make_config("debug"))["batch_size"]
        8
    """
    return dataclasses.asdict(cfg)


def config_from_dict(values: dict[str, Any] | DictConfig) -> TrainConfig:
    """A config from a (possibly partial) dict, type-checked by OmegaConf.

    The dict's ``preset`` (default: the dataclass default) supplies every field the dict does
    not give, exactly as [`make_config`][mspp_torchrl.config.make_config] does;
    [`config_to_dict`][mspp_torchrl.config.config_to_dict] output round-trips.

    Examples:
        >>> cfg = make_config("debug", seed=7)
        >>> config_from_dict(config_to_dict(cfg)) == cfg
        True
        >>> config_from_dict({"preset": "debug", "seed": 3}) == make_config("debug", seed=3)
        True
        >>> config_from_dict({"repeats": [1, "two"]})
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: repeats=[1, 'two']: expected a list of integers, e.g. [1,2]
    """
    if isinstance(values, DictConfig):
        values = OmegaConf.to_container(values, resolve=True)
    values = dict(values)
    preset = values.pop("preset", _FIELDS["preset"].default)
    return make_config(preset, **values)


# ---------------------------------------------------------------------------------------------
# Validation
def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _positive_int(cfg: TrainConfig, name: str, minimum: int = 1) -> None:
    value = getattr(cfg, name)
    if not _is_int(value) or value < minimum:
        raise _fail(name, value, f"must be an integer >= {minimum}")


def _positive_float(cfg: TrainConfig, name: str, *, allow_zero: bool = False) -> None:
    value = getattr(cfg, name)
    ok = isinstance(value, numbers.Real) and math.isfinite(value) and (
        value >= 0 if allow_zero else value > 0
    )
    if not ok:
        raise _fail(name, value, "must be a finite number " + (">= 0" if allow_zero else "> 0"))


def validate_config(cfg: TrainConfig, *, check_env: bool = True) -> None:
    """Checks every field; raises [`ConfigError`][mspp_torchrl.config.ConfigError] naming the first
    bad one.

    Checked: ``env`` (builds it once when ``check_env``; ``from_pixels=True`` also renders a
    frame), ``algo``, ``preset``, ``repeats`` (via
    [`validate_repeats`][mspp_torchrl.objectives.validate_repeats]), positive sizes and budgets,
    ``2 <= top_k <= num_candidates``, ``num_candidates >= len(repeats)`` for ``mspp``,
    ``seq_len`` at most the episode length and the replay capacity, learning rates and
    clips, ``gamma``/``lmbda`` in [0, 1], ``device`` (CUDA present when asked for),
    ``precision`` (``auto``, ``fp32`` or ``bf16``; bf16 on CUDA only where supported),
    ``logger`` (its package installed), ``image_size`` 64 for pixels, ``collector``,
    ``num_workers`` and ``envs_per_worker`` (1 each for ``sync``), ``ray_address`` (only
    with ``collector=ray``; the ``ray`` package installed).

    Args:
        cfg: the config.
        check_env: build the env to check its name and, for pixels, that it renders.

    Raises:
        ConfigError: with a one-line message ``<field>=<value>: <why>``.

    Examples:
        >>> validate_config(make_config("debug"), check_env=False)
        >>> validate_config(make_config("debug", top_k=64), check_env=False)
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: top_k=64: must be <= num_candidates (32)
        >>> validate_config(make_config("debug", repeats=[1, 1]), check_env=False)
        ... # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        mspp_torchrl.config.ConfigError: repeats=[1, 1]: ...duplicates, got (1, 1)
    """
    from mspp_torchrl.objectives import validate_repeats

    if cfg.algo not in ALGOS:
        raise _fail("algo", cfg.algo, f"unknown algorithm; choose one of {', '.join(ALGOS)}")
    if cfg.preset not in PRESETS:
        raise _fail("preset", cfg.preset, f"unknown preset; choose one of {', '.join(PRESETS)}")
    if not isinstance(cfg.env, str) or ":" not in cfg.env:
        raise _fail("env", cfg.env, "expected 'dmc:<domain>-<task>' or 'gym:<EnvId>'")
    try:
        validate_repeats(cfg.repeats)
    except ValueError as err:
        raise _fail("repeats", cfg.repeats, str(err)) from None
    if not _is_int(cfg.seed) or not 0 <= cfg.seed < 2**32:
        raise _fail("seed", cfg.seed, "must be an integer in [0, 2**32)")
    for name in (
        "total_env_steps", "seed_episodes", "collect_interval", "batch_size", "seq_len",
        "replay_capacity", "state_dim", "belief_dim", "hidden_dim", "embedding_dim",
        "training_repeats", "imagination_horizon", "actor_hidden", "planning_horizon",
        "optim_steps", "num_candidates", "eval_every", "eval_episodes", "checkpoint_every",
        "frame_skip",
    ):
        _positive_int(cfg, name)
    _positive_int(cfg, "pretrain_updates", 0)
    if cfg.imagination_starts is not None:
        _positive_int(cfg, "imagination_starts")
    _positive_int(cfg, "top_k", 2)
    _positive_int(cfg, "image_size", 16)
    _positive_int(cfg, "num_threads", 0)
    if cfg.stop_after_episodes is not None:
        _positive_int(cfg, "stop_after_episodes")
    if cfg.top_k > cfg.num_candidates:
        raise _fail("top_k", cfg.top_k, f"must be <= num_candidates ({cfg.num_candidates})")
    if cfg.algo == "mspp" and cfg.num_candidates < len(cfg.repeats):
        raise _fail(
            "num_candidates", cfg.num_candidates,
            f"must be >= the number of agents ({len(cfg.repeats)})",
        )
    if cfg.seq_len > cfg.replay_capacity:
        raise _fail("seq_len", cfg.seq_len, f"must be <= replay_capacity ({cfg.replay_capacity})")
    for name in ("model_lr", "actor_lr", "value_lr", "adam_eps", "grad_clip"):
        _positive_float(cfg, name)
    for name in ("actor_init_std", "actor_mean_scale", "reco_scale", "reward_scale"):
        _positive_float(cfg, name)
    for name in ("free_nats", "exploration_noise", "actor_min_std", "actor_entropy",
                 "cem_min_std"):
        _positive_float(cfg, name, allow_zero=True)
    if cfg.actor_min_std >= cfg.actor_init_std:
        raise _fail("actor_min_std", cfg.actor_min_std,
                    f"must be < actor_init_std ({cfg.actor_init_std})")
    if cfg.kl_balance is not None and not (
        isinstance(cfg.kl_balance, numbers.Real) and 0.0 < cfg.kl_balance < 1.0
    ):
        raise _fail("kl_balance", cfg.kl_balance, "must be null or lie in (0, 1)")
    for name in ("planning_discount", "cem_smoothing"):
        value = getattr(cfg, name)
        if not (isinstance(value, numbers.Real) and 0.0 < value <= 1.0):
            raise _fail(name, value, "must lie in (0, 1]")
    if cfg.planner_proposals not in ("broadcast", "rollout"):
        raise _fail("planner_proposals", cfg.planner_proposals,
                    "choose one of broadcast, rollout")
    if cfg.planner_value not in PLANNER_VALUES:
        raise _fail("planner_value", cfg.planner_value,
                    f"choose one of {', '.join(PLANNER_VALUES)}")
    if cfg.planner_value != "none" and cfg.algo != "mspp":
        raise _fail("planner_value", cfg.planner_value,
                    f"needs the agents' value networks of algo='mspp' (algo={cfg.algo!r})")
    for name in ("gamma", "lmbda"):
        value = getattr(cfg, name)
        if not (isinstance(value, numbers.Real) and 0.0 <= value <= 1.0):
            raise _fail(name, value, "must lie in [0, 1]")
    if cfg.from_pixels and cfg.image_size != 64:
        raise _fail("image_size", cfg.image_size, "the pixel world model needs 64 (3x64x64)")
    if cfg.logger not in LOGGERS:
        raise _fail("logger", cfg.logger, f"unknown logger; choose one of {', '.join(LOGGERS)}")
    package = {"tensorboard": "tensorboard", "wandb": "wandb"}.get(cfg.logger)
    if package is not None:
        import importlib.util

        if importlib.util.find_spec(package) is None:
            raise _fail("logger", cfg.logger, f"the {package!r} package is not installed "
                        f"(pip install mspp_torchrl[{package}])")
    _check_device(cfg.device)
    _check_precision(cfg)
    _check_collector(cfg)
    if check_env:
        _check_env(cfg)


def _check_collector(cfg: TrainConfig) -> None:
    if cfg.collector not in COLLECTORS:
        raise _fail("collector", cfg.collector,
                    f"unknown collector; choose one of {', '.join(COLLECTORS)}")
    _positive_int(cfg, "num_workers")
    _positive_int(cfg, "envs_per_worker")
    if cfg.collector == "sync":
        for name in ("num_workers", "envs_per_worker"):
            if getattr(cfg, name) != 1:
                raise _fail(name, getattr(cfg, name), "collector='sync' runs one env in the "
                            "training process; use collector=multi or collector=ray")
    if cfg.ray_address is not None:
        if cfg.collector != "ray":
            raise _fail("ray_address", cfg.ray_address,
                        f"only used with collector='ray' (collector={cfg.collector!r})")
        if not isinstance(cfg.ray_address, str) or not cfg.ray_address.strip():
            raise _fail("ray_address", cfg.ray_address,
                        "expected '<head>:6379', 'ray://<head>:10001', 'auto' or null")
    if cfg.collector == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise _fail("collector", cfg.collector, "the 'ray' package is not installed "
                        "(pip install mspp_torchrl[ray])")


def _check_precision(cfg: TrainConfig) -> None:
    if cfg.precision not in PRECISION_CHOICES:
        raise _fail("precision", cfg.precision, f"choose one of {', '.join(PRECISION_CHOICES)}")
    if not isinstance(cfg.compile, bool):
        raise _fail("compile", cfg.compile, "expected true or false")
    if cfg.precision == "bf16" and cfg.device not in ("auto", "cpu"):
        import torch

        if not torch.cuda.is_bf16_supported():
            raise _fail("precision", cfg.precision,
                        f"device {cfg.device!r} has no bfloat16 support; use fp32")


def _check_device(device: str) -> None:
    import torch

    if device in ("auto", "cpu"):
        return
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise _fail("device", device, "expected 'auto', 'cpu', 'cuda' or 'cuda:<n>'") from None
    if dev.type != "cuda":
        raise _fail("device", device, "expected 'auto', 'cpu', 'cuda' or 'cuda:<n>'")
    if not torch.cuda.is_available():
        raise _fail("device", device, "CUDA is not available on this machine")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise _fail("device", device, f"only {torch.cuda.device_count()} CUDA device(s)")


def _check_env(cfg: TrainConfig) -> None:
    import gc
    import sys
    import warnings

    # Building an env that cannot render makes the GL libraries warn and half-built contexts
    # complain in __del__; keep the one-line message clean by silencing both meanwhile.
    hook = sys.unraisablehook
    sys.unraisablehook = lambda *_: None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _build_envs(cfg)
    finally:
        gc.collect()
        sys.unraisablehook = hook


def _build_envs(cfg: TrainConfig) -> None:
    from mspp_torchrl.envs import episode_limit, make_env

    try:
        env = make_env(cfg.env, from_pixels=False, frame_skip=cfg.frame_skip, seed=0,
                       image_size=cfg.image_size)
    except ValueError as err:
        raise _fail("env", cfg.env, _first_line(err).replace(f"name={cfg.env!r}: ", "")) from None
    try:
        limit = episode_limit(env)
    finally:
        env.close()
    if cfg.seq_len > limit:
        raise _fail("seq_len", cfg.seq_len, f"must be <= the episode length ({limit} steps)")
    if cfg.from_pixels:
        why = None
        try:
            env = make_env(cfg.env, from_pixels=True, frame_skip=cfg.frame_skip, seed=0,
                           image_size=cfg.image_size)
            env.close()
        except Exception as err:
            why = _first_line(err).replace("from_pixels=True: ", "")
        if why is not None:  # raised outside the except block: the failed env can be freed
            raise _fail("from_pixels", True, f"env {cfg.env!r} cannot render: {why}")


def default_run_name(cfg: TrainConfig, now: str) -> str:
    """``<env>_<algo>_seed<seed>_<now>`` with the env's ``:`` replaced by ``-``.

    Examples:
        >>> default_run_name(make_config("debug"), "20250101-120000")
        'dmc-cartpole-balance_mspp_seed0_20250101-120000'
    """
    env = cfg.env.replace(":", "-").replace(os.sep, "-")
    return f"{env}_{cfg.algo}_seed{cfg.seed}_{now}"


def _cell(value: Any) -> str:
    if value is None:
        return "`None`"
    if isinstance(value, list):
        return "`[" + ",".join(str(v) for v in value) + "]`"
    return f"`{value}`"


def fields_markdown() -> str:
    """The "Every field" table of ``docs/guides/presets.md`` (a test keeps the page equal).

    Columns: the field, its dataclass default (the ``paper`` preset), the values the ``cpu``
    and ``debug`` presets set (empty: the default applies) and the help text.

    Examples:
        >>> fields_markdown().splitlines()[0]
        '| field | default / `paper` | `cpu` | `debug` | meaning |'
    """
    import html

    lines = ["| field | default / `paper` | `cpu` | `debug` | meaning |",
             "| --- | --- | --- | --- | --- |"]
    for f in dataclasses.fields(TrainConfig):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else (
            f.default
        )
        cells = [_cell(PRESETS[p][f.name]) if f.name in PRESETS[p] else ""
                 for p in ("cpu", "debug")]
        meaning = html.escape(f.metadata["help"], quote=False).replace("|", "\\|")
        lines.append(f"| `{f.name}` | {_cell(default)} | {cells[0]} | {cells[1]} | {meaning} |")
    return "\n".join(lines)


def help_text() -> str:
    """The ``mspp-train --help`` text: usage, presets and every field with its help.

    Examples:
        >>> "total_env_steps" in help_text()
        True
    """
    lines = [
        "usage: mspp-train [key=value ...]   (Hydra overrides; e.g. env=dmc:cartpole-balance "
        "algo=dreamer seed=3 preset=cpu total_env_steps=20000)",
        "       mspp-train resume=RUN_DIR [total_env_steps=N]",
        "       mspp-train [key=value ...] --print-config   (or --cfg job): print the resolved "
        "config (preset and overrides applied, validated) as YAML and exit; nothing is run",
        f"presets: {', '.join(PRESETS)} (a preset sets defaults; explicit overrides win)",
        "fields (default = paper preset):",
    ]
    for f in dataclasses.fields(TrainConfig):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else (
            f.default
        )
        lines.append(f"  {f.name}={default!r}: {f.metadata['help']}")
    return "\n".join(lines)
