"""The fields of [`TrainConfig`][mspp_torchrl.config.TrainConfig], each with its help text, its
value in every preset and the config's own checks, declared once.

A field set by the presets is declared ``_field(help, paper=..., cpu=..., debug=...)``: a preset
it does not name takes the ``paper`` value (``cpu`` and ``debug`` are layered on ``paper``). A
field no preset sets (what to run, where, on which machine) is declared ``_field(help, value)``.
The dataclass default of every field is its value in the default preset
([`DEFAULT_PRESET`][mspp_torchrl.config.DEFAULT_PRESET], ``cpu``): ``TrainConfig()`` is what a run
without overrides runs, and ``mspp-train --help`` shows it.

Examples:
    >>> PRESETS["paper"]["batch_size"], PRESETS["cpu"]["batch_size"], PRESETS["debug"]["top_k"]
    (50, 16, 4)
    >>> PRESETS["debug"]["imagination_starts"] is None  # debug is layered on paper, not cpu
    True
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

__all__ = [
    "ALGOS",
    "COLLECTORS",
    "DEFAULT_PRESET",
    "FIELDS",
    "LOGGERS",
    "PLANNER_VALUES",
    "PRECISION_CHOICES",
    "PRESETS",
    "RESUMABLE_OVERRIDES",
    "TASK_SETTINGS",
    "ConfigError",
    "TrainConfig",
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

#: The presets, each layered on ``paper`` (a field a preset does not name takes paper's value).
_LAYERED_ON = {"paper": None, "cpu": "paper", "debug": "paper"}
DEFAULT_PRESET = "cpu"
"""The preset of a run that names none (the ``preset`` field's default)."""


class ConfigError(ValueError):
    """An invalid configuration value; the message names the field and the value."""


ConfigError.__module__ = "mspp_torchrl.config"


def _field(
    text: str,
    value: Any = dataclasses.MISSING,
    /,
    *,
    resumable: bool = False,
    at_least: int | None = None,
    positive: bool = False,
    **presets: Any,
) -> Any:
    """A dataclass field with its help text, its preset values and the config's own checks.

    Args:
        text: the help text (``mspp-train --help``, ``docs/guides/presets.md``).
        value: the value of a field that no preset sets (give it or ``paper=``, not both).
        resumable: ``resume=RUN_DIR`` may change it (see `RESUMABLE_OVERRIDES`).
        at_least: the config checks an integer ``>= at_least`` (``None`` too for an optional
            field); for fields no component checks.
        positive: the config checks a finite number ``> 0``; for fields no component checks.
        **presets: the field's value in each preset (``paper`` required); the others default
            to the value of the preset they are layered on.
    """
    if (value is dataclasses.MISSING) == (not presets) or (presets and "paper" not in presets):
        raise TypeError("_field: give either the value or paper= (and other presets)")
    unknown = set(presets) - set(_LAYERED_ON)
    if unknown:
        raise TypeError(f"_field: unknown preset(s) {sorted(unknown)}")
    metadata: dict[str, Any] = {"help": text, "resumable": resumable, "at_least": at_least,
                                "positive": positive}
    if presets:
        resolved: dict[str, Any] = {}
        for name, base in _LAYERED_ON.items():  # bases come first
            resolved[name] = presets[name] if name in presets else resolved[base]
        metadata["presets"] = resolved
        value = resolved[DEFAULT_PRESET]
    if isinstance(value, list):
        return dataclasses.field(default_factory=lambda: list(value), metadata=metadata)
    return dataclasses.field(default=value, metadata=metadata)


@dataclass
class TrainConfig:
    """Every setting of a training run (see ``docs/guides/presets.md`` for the table).

    The defaults are the default preset's values (``cpu``): ``TrainConfig()`` is what
    ``mspp-train`` runs without overrides (on an env of the preset's task table,
    `TASK_SETTINGS`, build it with ``make_config``, which applies the table).
    [`make_config`][mspp_torchrl.config.make_config] (and the command line) apply the named
    preset, then the explicit overrides. Each field's metadata holds its help text
    (``"help"``), its value in every preset (``"presets"``, for the fields the presets set)
    and the checks the config itself makes (``"at_least"``, ``"positive"``; the components
    check the rest, see [`COMPONENT_ARGUMENTS`][mspp_torchrl.config.COMPONENT_ARGUMENTS]).

    Examples:
        >>> cfg = TrainConfig()
        >>> cfg.preset, cfg.from_pixels, cfg.batch_size, cfg.repeats
        ('cpu', False, 16, [1, 2, 3, 4])
        >>> FIELDS["batch_size"].metadata["presets"]
        {'paper': 50, 'cpu': 16, 'debug': 8}
        >>> all("help" in f.metadata for f in dataclasses.fields(TrainConfig))
        True
    """

    # The cpu preset: state observations, sized for a 2-core CPU (12,500 agent steps = 100k
    # simulator steps). Its learning levers are deviations from the paper, each measured in
    # docs/results.md and docs/deviations.md: a control step of 8 simulator steps and a 12-step
    # planning horizon (the planner sees about 1 s ahead), the CEM std bounded below, the
    # agents' policies rolled out as iteration 0, the prior mean in the planner's rollouts,
    # and tanh-Gaussian actors that start near-uniform and keep their entropy. The debug
    # preset: tiny networks and budget, a few seconds.

    # -- what to run -----------------------------------------------------------------------
    env: str = _field("Task, 'dmc:<domain>-<task>' or 'gym:<EnvId>'.", "dmc:cartpole-balance")
    algo: str = _field(
        "'mspp' (pruning agents + fused CEM planner), 'dreamer' (one agent, i = "
        "dreamer_repeat, 1: Dreamer, acts with its actor) or 'planet' (no agents, CEM from "
        "N(0, I)).",
        "mspp",
    )
    preset: str = _field("Defaults to start from: 'paper', 'cpu' or 'debug'.", DEFAULT_PRESET)
    seed: int = _field("Seed of torch, numpy, random and the environments.", 0)
    # -- environment -----------------------------------------------------------------------
    from_pixels: bool = _field("Observe 64x64 RGB pixels instead of the state vector.",
                               paper=True, cpu=False, debug=False)
    image_size: int = _field("Frame height and width (the world model needs 64).",
                             paper=64, at_least=16)
    frame_skip: int = _field(
        "Simulator steps per agent step (env action repeat); the cpu preset's task table "
        "(TASK_SETTINGS) sets 4 for gym:HalfCheetah-v5 and gym:Ant-v5.",
        paper=2, cpu=8, debug=8, at_least=1)
    # -- budget and schedule (Algorithm 2) ------------------------------------------------
    total_env_steps: int = _field(
        "Training budget in agent steps of training episodes (seed episodes included, "
        "evaluation episodes not). Training stops after the episode that reaches it. The cpu "
        "preset's is 100k simulator steps on every task (25,000 on gym:HalfCheetah-v5 and "
        "gym:Ant-v5).",
        paper=500_000, cpu=12_500, debug=750, at_least=1, resumable=True,
    )
    seed_episodes: int = _field("S: random-action episodes collected first.",
                                paper=5, debug=2, at_least=1)
    collect_interval: int = _field(
        "C: update steps per episode collected (counted per episode_limit agent steps, so "
        "per full-length episode).", paper=100, debug=5, at_least=1)
    batch_size: int = _field("B: sequences per update batch.",
                             paper=50, cpu=16, debug=8, at_least=1)
    seq_len: int = _field("L: steps per sequence (at most the episode length).",
                          paper=50, cpu=32, debug=10, at_least=1)
    replay_capacity: int = _field("Transitions kept in the replay (oldest dropped).",
                                  paper=1_000_000, cpu=100_000, debug=10_000, at_least=1)
    cross_episodes: bool | None = _field(
        "Replay windows may run over episode ends (the world model restarts at is_init), "
        "needed where episodes end before seq_len steps; null: on for 'gym:' tasks, off "
        "for 'dmc:' tasks (fixed-length episodes, sampled as the reference code does).",
        paper=None,
    )
    # -- world model ---------------------------------------------------------------------
    state_dim: int = _field("Size of the stochastic RSSM state s_t.",
                            paper=30, cpu=20, debug=8, at_least=1)
    belief_dim: int = _field("Size of the deterministic RSSM belief h_t.",
                             paper=200, cpu=100, debug=32, at_least=1)
    hidden_dim: int = _field("Width of the RSSM and head MLPs.",
                             paper=200, cpu=100, debug=32, at_least=1)
    embedding_dim: int = _field("Size of the observation embedding.",
                                paper=1024, cpu=100, debug=32, at_least=1)
    free_nats: float = _field("Lower clip of the per-step KL.", paper=3.0)
    reco_scale: float = _field(
        "Weight of the reconstruction term: 1 is Eq. 1's unit-variance Gaussian decoder; "
        "s is a decoder std of 1/sqrt(s) (state observations need precision far below 1).",
        paper=1.0,
    )
    reward_scale: float = _field(
        "Weight of the reward term: 1 is Eq. 1's unit-variance reward head; s is a reward std "
        "of 1/sqrt(s).",
        paper=1.0,
    )
    kl_balance: float | None = _field(
        "KL balancing alpha in (0, 1) (DreamerV2: 0.8; the prior learns faster than the "
        "posterior is pulled to it); null: the plain KL of Eq. 1.",
        paper=None,
    )
    continue_head: bool = _field(
        "Also learn whether the episode goes on after each latent (DreamerV2's continuation "
        "head, not in the paper) and weigh imagined and planned rewards by it, for tasks that "
        "end early (Ant, Hopper falling); false: the paper's model, whose imagined episodes "
        "never end.",
        paper=False,
    )
    model_lr: float = _field("Adam learning rate of the world model.", paper=1e-3, positive=True)
    # -- pruning agents (actor-critic in imagination) -------------------------------------
    repeats: list[int] = _field("I: the repeat i of each pruning agent (algo=mspp).",
                                paper=[1, 2, 3, 4])
    dreamer_repeat: int = _field(
        "algo=dreamer: the repeat i of its one agent, which acts alone (paper Fig. 3; 1 is "
        "Dreamer): trained with Eq. 19's schedule in imagination, and re-deciding every i "
        "agent steps in the real env, its action repeated in between.",
        paper=1, at_least=1,
    )
    training_repeats: int = _field("G: actor-critic updates per update step.",
                                   paper=5, cpu=1, debug=1, at_least=1)
    imagination_horizon: int = _field("H: imagined steps per actor-critic update.",
                                      paper=15, debug=5)
    imagination_starts: int | None = _field(
        "Start states of each imagination: a random subset of the batch's B x L posterior "
        "latents (null: all of them, as Dreamer-v1 and the paper's code).",
        paper=None, cpu=128, at_least=1,
    )
    gamma: float = _field("Discount of the lambda-returns.", paper=0.99)
    lmbda: float = _field("TD(lambda) parameter.", paper=0.95)
    actor_hidden: int = _field("Hidden width of the actor and value MLPs.",
                               paper=200, cpu=100, debug=32)
    actor_lr: float = _field("Adam learning rate of the actors.", paper=8e-5, positive=True)
    value_lr: float = _field("Adam learning rate of the value networks.", paper=8e-5,
                             positive=True)
    adam_eps: float = _field("Adam epsilon of every optimiser.", paper=1e-7, positive=True)
    grad_clip: float = _field("Gradient-norm clip (world model; each agent separately).",
                              paper=100.0, positive=True)
    actor_init_std: float = _field("Initial pre-tanh std of the actors (Dreamer-v1: 5).",
                                   paper=5.0, cpu=1.0)
    actor_min_std: float = _field("Lower bound of the actors' pre-tanh std.", paper=1e-4)
    actor_mean_scale: float = _field("Bound of the actors' pre-tanh mean (Dreamer-v1: 5).",
                                     paper=5.0)
    actor_entropy: float = _field(
        "Weight of the squashed-action entropy bonus in the actor loss (0: Eq. 20 as in the "
        "paper).",
        paper=0.0, cpu=3e-3,
    )
    return_norm: bool = _field(
        "Divide the actor objective by max(1, S), S a moving 5-95 percentile range of the "
        "lambda-returns (DreamerV3), so actor_entropy is relative to the return scale.",
        paper=False, cpu=True,
    )
    pretrain_updates: int = _field(
        "Extra update steps right after the seed episodes, before the first trained episode "
        "(0: none, Algorithm 2).",
        paper=0, at_least=0,
    )
    # -- planner (Algorithm 1) -----------------------------------------------------------
    planning_horizon: int = _field("Planning horizon of the CEM planner.",
                                   paper=8, cpu=12, debug=4)
    optim_steps: int = _field("U: CEM iterations per action.", paper=10, cpu=4, debug=2)
    num_candidates: int = _field("J: CEM candidates per iteration.",
                                 paper=1200, cpu=100, debug=32)
    top_k: int = _field("K: candidates kept to refit the CEM Gaussian (2 <= K <= J).",
                        paper=100, cpu=10, debug=4)
    exploration_noise: float = _field("Std of the Gaussian action noise while training.",
                                      paper=0.3)
    planner_value: str = _field(
        "Terminal value of the planner's score: 'none' (Algorithm 1) or 'mean' / 'max' / "
        "'min' of the agents' value networks at the plan's last latent (algo=mspp).",
        paper="none",
    )
    planning_discount: float = _field(
        "Per-step discount of the planner's score (1: Algorithm 1's plain reward sum).",
        paper=1.0,
    )
    cem_smoothing: float = _field(
        "Eq. 29's alpha in (0, 1]: weight of the elite refit against the previous CEM "
        "distribution (1: plain refit, Algorithm 1).",
        paper=1.0,
    )
    cem_min_std: float = _field("Lower bound of the CEM std (0: none, Algorithm 1).",
                                paper=0.0, cpu=0.3)
    planner_sample_prior: bool = _field(
        "Score the planner's candidates with sampled prior transitions (Algorithm 1, PlaNet) "
        "or, false, with the prior mean.",
        paper=True, cpu=False,
    )
    planner_proposals: str = _field(
        "Iteration 0 of the planner (algo=mspp): 'broadcast' (Algorithm 1: each agent's action "
        "distribution at the current state, fresh noise per step) or 'rollout' (each agent's "
        "policy rolled out in the world model, re-deciding every i steps).",
        paper="broadcast", cpu="rollout",
    )
    # -- evaluation, outputs, checkpoints ------------------------------------------------
    eval_every: int = _field(
        "Evaluate every N training episodes (counted as N x episode_limit agent steps) and "
        "at the end.", paper=10, debug=2, at_least=1)
    eval_episodes: int = _field("Deterministic evaluation episodes per evaluation.",
                                paper=5, debug=1, at_least=1)
    video: bool = _field("Write an mp4 of the first episode of every evaluation.",
                         paper=True, debug=False)
    video_size: int = _field(
        "Height and width of the evaluation videos (rendered apart from the observations, "
        "which keep image_size).", paper=256, at_least=16, resumable=True)
    checkpoint_every: int = _field(
        "Checkpoint every N training episodes (counted as N x episode_limit agent steps) "
        "and at the end.", paper=10, debug=2, at_least=1)
    logger: str = _field("'csv', 'tensorboard' or 'wandb' (offline unless WANDB_MODE).", "csv")
    runs_root: str = _field("Parent directory of the default run directories.", "runs")
    name: str | None = _field(
        "Run directory name under runs_root (an absolute path is used as is); default "
        "'<env>_<algo>_seed<seed>_<YYYYmmdd-HHMMSS>'. An existing directory is refused.",
        None,
    )
    resume: str | None = _field("RUN_DIR to continue from its last checkpoint.", None)
    stop_after_episodes: int | None = _field(
        "Debugging: stop (checkpoint, exit 0, resumable) once this many training episodes "
        "have been collected, as if interrupted at that episode boundary.",
        None, at_least=1, resumable=True,
    )
    # -- machine -------------------------------------------------------------------------
    device: str = _field("'auto' (CUDA when present), 'cpu', 'cuda' or 'cuda:<n>'.", "auto")
    num_threads: int = _field(
        "torch CPU threads; 0 = all cores (one run uses the whole machine; "
        "benchmarks/sample_efficiency.py passes 1 to run seeds side by side).",
        paper=0, cpu=0, debug=1, at_least=0, resumable=True)
    deterministic: bool = _field("torch.use_deterministic_algorithms (warn-only on CUDA).", True)
    precision: str = _field(
        "'fp32', 'bf16' (bfloat16 matrix products in the world-model update, imagination "
        "and the planner's rollouts; losses, KL, lambda-returns, latents, optimiser state "
        "and CEM statistics stay float32) or 'auto': on a CPU with native bfloat16 (AMX / "
        "AVX512-BF16) bf16 for the update and fp32 for the planner (measured faster at the "
        "cpu preset), fp32 elsewhere, CUDA included (not measured yet). Resolved at the "
        "start of each session; summary.json records it. Default fp32: the learning results "
        "of docs/results.md are fp32 runs (docs/guides/performance.md).",
        "fp32",
    )
    compile: bool = _field(
        "torch.compile the steps of the hot loops (imagination step, fused planner step); "
        "the first calls of each shape compile (about a minute on a 2-core CPU; needs a C++ "
        "compiler on CPU).",
        False, resumable=True,
    )
    progress: bool = _field("Show a tqdm progress bar over environment steps.", True,
                            resumable=True)
    # -- collection (scale-out; docs/guides/distributed.md) ------------------------------
    # They change how the data are collected, not the algorithm, so resume may change them
    # (a run that collects with multi/ray is not bit-exact on resume anyway).
    collector: str = _field(
        "Collection engine: 'sync' (one env in this process, one episode per phase), "
        "'multi' (TorchRL MultiSyncCollector, num_workers processes) or 'ray' (TorchRL "
        "RayCollector, num_workers Ray actors).",
        "sync", resumable=True,
    )
    num_workers: int = _field("Collector workers (processes or Ray actors); 1 for 'sync'.", 1,
                              at_least=1, resumable=True)
    envs_per_worker: int = _field(
        "Envs each worker steps together (one batched planner call); 1 for 'sync'.", 1,
        at_least=1, resumable=True,
    )
    overlap_collection: bool = _field(
        "collector=sync: act each trained episode after the first in a second process while "
        "the update phase before it runs, with the weights from before that phase (one phase "
        "of lag; the training process runs one torch thread fewer meanwhile). Deterministic; "
        "resumes exactly.",
        False,
    )
    ray_address: str | None = _field(
        "collector=ray: the Ray cluster to join ('<head>:6379', 'ray://<head>:10001' or "
        "'auto'); null starts a local cluster with num_workers CPUs.",
        None, resumable=True,
    )


FIELDS: dict[str, dataclasses.Field] = {f.name: f for f in dataclasses.fields(TrainConfig)}
"""Every field of [`TrainConfig`][mspp_torchrl.config.TrainConfig] by name (``dataclasses.Field``;
its ``metadata`` holds the help text, the preset values and the checks)."""

RESUMABLE_OVERRIDES = tuple(name for name, f in FIELDS.items() if f.metadata["resumable"])
"""The fields ``resume=RUN_DIR`` may change (``resumable=True`` in their declaration); every
other field is part of a run's identity."""


def _read_only(value: Any) -> Any:
    """``value`` with every dict in it a read-only view and every list a tuple: a preset is
    data, the same for every run of the process (a run changes a value through its overrides,
    and a config gets lists of its own)."""
    if isinstance(value, dict):
        return MappingProxyType({k: _read_only(v) for k, v in value.items()})
    return tuple(value) if isinstance(value, list) else value


PRESETS: Mapping[str, Mapping[str, Any]] = _read_only({
    preset: {name: f.metadata["presets"][preset] for name, f in FIELDS.items()
             if "presets" in f.metadata}
    for preset in _LAYERED_ON
})
"""Presets as data: each maps every field the presets set to its value in that preset.

``paper`` is the paper's setting (Sec. 4 and its reference code), ``cpu`` (the default) state
observations sized for a 2-core CPU (100 episodes of cartpole-balance in about an hour),
``debug`` a few seconds; ``cpu`` and ``debug`` are layered on ``paper``. Read-only (a run
changes a value through its overrides; lists are tuples here, each config gets its own list).
"""

TASK_SETTINGS: Mapping[str, Mapping[str, Mapping[str, Any]]] = _read_only({
    "cpu": {
        # The oracle planner (the true simulator as its model, the cpu preset's J, U, H) scores
        # 6.9 at frame skip 8 and 810.1 at frame skip 4 (docs/guides/presets.md, "Per-task
        # settings"): 8 is too coarse a control rate for HalfCheetah. The budget stays 100k
        # simulator steps.
        "gym:HalfCheetah-v5": {"frame_skip": 4, "total_env_steps": 25_000},
        # Ant: the same oracle scores 230.6 at frame skip 8, below the zero action's 993.2, and
        # 1033.3 at frame skip 4 (results/paper-tasks/): the finer control rate again.
        "gym:Ant-v5": {"frame_skip": 4, "total_env_steps": 25_000},
    },
})
"""Per-task values of a preset, ``{preset: {env: {field: value}}}``: applied after the preset,
to the fields a run does not set itself, on the env named exactly (``gym:HalfCheetah-v4`` has
no entry; one recipe for every task, an entry only where a measurement shows the need, each in
``docs/guides/presets.md``). An entry's ``total_env_steps`` counts agent steps of its
``frame_skip``, so it applies only where that frame skip does: with ``frame_skip`` given
explicitly, the preset's budget stands. [`make_config`][mspp_torchrl.config.make_config], the
command line and [`config_from_dict`][mspp_torchrl.config.config_from_dict] apply it;
``TrainConfig(...)`` itself does not (its defaults are the ``cpu`` preset's on every env), nor
does a resumed run (its saved values stand). Read-only, as `PRESETS`: a run changes a value
through its overrides.

Examples:
    >>> from mspp_torchrl.config import make_config
    >>> cfg = make_config("cpu", env="gym:HalfCheetah-v5")
    >>> cfg.frame_skip, cfg.total_env_steps, cfg.frame_skip * cfg.total_env_steps
    (4, 25000, 100000)
    >>> cfg = make_config("cpu", env="gym:HalfCheetah-v5", frame_skip=8)  # explicit wins
    >>> cfg.frame_skip, cfg.total_env_steps  # and the preset's budget with it
    (8, 12500)
    >>> make_config("paper", env="gym:HalfCheetah-v5").frame_skip  # the cpu preset's table only
    2
"""
