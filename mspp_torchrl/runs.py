"""One place that turns a config into a run, and a run directory back into one.

[`build_run`][mspp_torchrl.runs.build_run] builds everything a training or evaluation run
needs from a [`TrainConfig`][mspp_torchrl.config.TrainConfig]: the training and evaluation envs
(with their seeds and the belief primer appended), the world model and its loss, the pruning
agents and their loss, the planner and the real-world acting policy.
[`load_run`][mspp_torchrl.runs.load_run] does the same from a run directory (its
``config.json``) and loads the weights of its last checkpoint. The training loop
(``mspp-train``), ``mspp-eval``, the benchmarks, the examples and the tests all build through
these two functions, so the pieces of a run are wired the same way everywhere.

Seeds: the training env is seeded with ``cfg.seed`` and the evaluation env with
[`eval_seed`][mspp_torchrl.runs.eval_seed]``(cfg.seed)``, a fixed offset that keeps the
evaluation episodes apart from the training episodes of every seed of a study.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mspp_torchrl.config import (
    RESUMABLE_OVERRIDES,
    ConfigError,
    TrainConfig,
    component_kwargs,
    config_from_dict,
    config_to_dict,
)

__all__ = [
    "ALGORITHMS",
    "CHECKPOINT_NAME",
    "EVAL_SEED_OFFSET",
    "Algorithm",
    "Run",
    "agent_repeats",
    "build_run",
    "eval_seed",
    "load_run",
    "load_weights",
    "planner_kwargs",
    "read_run_config",
    "resolve_device",
]

#: File name of a run's checkpoint inside its directory.
CHECKPOINT_NAME = "checkpoint.pt"
#: Offset between a run's seed and its evaluation env's seed (see
#: [`eval_seed`][mspp_torchrl.runs.eval_seed]).
EVAL_SEED_OFFSET = 1_000_003


def eval_seed(seed: int) -> int:
    """Seed of the evaluation env of a run with seed ``seed``.

    ``(seed + 1_000_003) % 2**32``: far from the training seeds ``0, 1, 2, ...`` of a study, so
    no run evaluates on another run's training episodes.

    Examples:
        >>> eval_seed(0), eval_seed(2**32 - 1)
        (1000003, 1000002)
    """
    return (int(seed) + EVAL_SEED_OFFSET) % 2**32


def resolve_device(device: str) -> torch.device:
    """The torch device of a config's ``device`` field (``"auto"``: CUDA when present).

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@dataclass(frozen=True)
class Algorithm:
    """What one ``algo`` is built from (the one place an algorithm is mapped to components).

    Attributes:
        repeats: the repeats I of the pruning agents it trains: ``"config"`` for the config's
            ``repeats``, ``"dreamer_repeat"`` for the one agent of the config's
            ``dreamer_repeat``, or ``None`` (no agents).
        acts: ``"planner"`` (the CEM planner, [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner])
            or ``"actor"`` (the one agent's actor alone,
            [`ActorPolicy`][mspp_torchrl.policy.ActorPolicy], re-deciding every i agent steps).
        proposal: the planner's iteration 0: a name of
            [`PROPOSALS`][mspp_torchrl.planners.PROPOSALS], or ``"config"`` for the config's
            ``planner_proposals``.
    """

    repeats: str | None
    acts: str
    proposal: str


ALGORITHMS: dict[str, Algorithm] = {
    "mspp": Algorithm(repeats="config", acts="planner", proposal="config"),
    "dreamer": Algorithm(repeats="dreamer_repeat", acts="actor", proposal="gaussian"),
    "planet": Algorithm(repeats=None, acts="planner", proposal="gaussian"),
}
"""The algorithms of ``algo``: MSPP and the paper's two baselines on the same code path
(``dreamer``'s proposal is what ``Run.make_planner`` plans with for it)."""


def agent_repeats(cfg: TrainConfig) -> tuple[int, ...] | None:
    """The repeats of the agents ``cfg.algo`` trains (``None``: no agents).

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> [agent_repeats(make_config("debug", algo=a)) for a in ("mspp", "dreamer", "planet")]
        [(1, 2, 3, 4), (1,), None]
        >>> agent_repeats(make_config("debug", algo="dreamer", dreamer_repeat=3))
        (3,)
    """
    repeats = ALGORITHMS[cfg.algo].repeats
    if repeats is None:
        return None
    return tuple(cfg.repeats) if repeats == "config" else (int(cfg.dreamer_repeat),)


def planner_kwargs(cfg: TrainConfig, device: str | torch.device | None = None) -> dict[str, Any]:
    """The keyword arguments of the run's [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner].

    Everything but ``world_model``, ``agents`` and ``value_fn``: the config's planner fields
    through [`component_kwargs`][mspp_torchrl.config.component_kwargs], the proposal the
    algorithm's ([`ALGORITHMS`][mspp_torchrl.runs.ALGORITHMS]), the precision the config's
    (``"auto"`` resolved for the planner on ``device``, default the config's device).

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> kw = planner_kwargs(make_config("debug"))
        >>> kw["proposal"], kw["num_candidates"], kw["top_k"], kw["precision"], kw["compile"]
        ('broadcast', 32, 4, 'fp32', False)
        >>> planner_kwargs(make_config("debug", algo="planet"))["proposal"]
        'gaussian'
    """
    from mspp_torchrl.precision import resolve_precision

    dev = resolve_device(cfg.device) if device is None else torch.device(device)
    kwargs = component_kwargs(cfg, "planner")  # the config's planner fields, renamed once
    proposal = ALGORITHMS[cfg.algo].proposal
    if proposal != "config":
        kwargs["proposal"] = proposal
    return dict(kwargs, precision=resolve_precision(cfg.precision, dev, "planner"),
                compile=cfg.compile)


@dataclass
class Run:
    """The pieces of one run, wired together (see [`build_run`][mspp_torchrl.runs.build_run]).

    Attributes:
        cfg: the run's config.
        device: the torch device of the models and envs.
        world_model: the [`RSSMWorldModel`][mspp_torchrl.world_model.RSSMWorldModel].
        world_model_loss: its [`WorldModelLoss`][mspp_torchrl.world_model.WorldModelLoss].
        agents: the [`PruningActorsLoss`][mspp_torchrl.objectives.PruningActorsLoss] holding
            every agent (``None`` for ``algo=planet``).
        planner: what acts in the latent space: the
            [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner] (``mspp``, ``planet``) or the one
            agent's [`ActorPolicy`][mspp_torchrl.policy.ActorPolicy] (``dreamer``; the agent of
            ``dreamer_repeat``, which ``policy`` asks every ``dreamer_repeat`` agent steps).
        policy: the real-world policy (encoder -> posterior -> planner -> prior).
        env: the training env (seed ``cfg.seed``), ``None`` when built without envs.
        eval_env: the evaluation env (seed ``eval_seed(cfg.seed)``), or ``None``.
        obs_key: ``"observation"`` or ``"pixels"``.
        episode_limit: agent steps of a full episode.
        precision: the precision of each part, ``{"update": ..., "planner": ...}``, each
            ``"fp32"`` or ``"bf16"`` (the config's ``precision``, ``"auto"`` resolved per
            part for ``device``, see
            [`resolve_precision`][mspp_torchrl.precision.resolve_precision]).
        run_dir: the run directory (set by [`load_run`][mspp_torchrl.runs.load_run]).
        checkpoint: the loaded checkpoint (by ``load_run``), else ``None``.
    """

    cfg: TrainConfig
    device: torch.device
    world_model: nn.Module
    world_model_loss: nn.Module
    agents: nn.Module | None
    planner: nn.Module
    policy: nn.Module
    env: Any
    eval_env: Any
    obs_key: str
    episode_limit: int
    precision: dict[str, str] = field(
        default_factory=lambda: {"update": "fp32", "planner": "fp32"})
    run_dir: Path | None = None
    checkpoint: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def eval_seed(self) -> int:
        """The evaluation env's seed."""
        return eval_seed(self.cfg.seed)

    def make_planner(self, **overrides: Any) -> nn.Module:
        """A CEM planner over this run's world model and agents, with some settings changed.

        Args:
            **overrides: [`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner] keyword arguments
                that replace the run's (e.g. ``proposal="gaussian"``, ``planning_horizon=30``,
                ``value_fn=None``); the default proposal is the run's algorithm's.
        """
        from mspp_torchrl.planners import MSPPPlanner

        kwargs = dict(planner_kwargs(self.cfg, self.device),
                      value_fn=getattr(self.planner, "value_fn", None))
        kwargs.update(overrides)
        return MSPPPlanner(world_model=self.world_model, agents=self.agents,
                           **kwargs).to(self.device)

    def make_actor_policy(self, repeat: int | None = None) -> nn.Module:
        """Acting with agent ``repeat``'s actor alone (Dreamer's acting), for this run's env.

        Pass it to ``make_policy(actor, decide_every=actor.repeat)`` to act as the agent was
        trained (re-deciding every i steps), or with ``decide_every=1`` to ask it every step.

        Args:
            repeat: the agent's repeat i; default the run's one agent for ``algo=dreamer``
                (its ``dreamer_repeat``), else agent i = 1.

        Raises:
            ValueError: the run has no agents (``algo=planet``) or none with this repeat.
        """
        from mspp_torchrl.policy import ActorPolicy
        from mspp_torchrl.world_model import RSSMWorldModelEnv

        if repeat is None:
            repeat = self.cfg.dreamer_repeat if self.cfg.algo == "dreamer" else 1
        if self.agents is None:
            raise ValueError(f"repeat={repeat!r}: the run (algo={self.cfg.algo}) has no agents")
        space = RSSMWorldModelEnv(self.world_model).action_spec.space
        return ActorPolicy(self.agents, repeat=repeat,
                           exploration_noise=self.cfg.exploration_noise,
                           low=space.low, high=space.high).to(self.device)

    def make_policy(self, planner: nn.Module, *, decide_every: int = 1) -> nn.Module:
        """A real-world policy like ``self.policy`` around another planner (asked every
        ``decide_every`` agent steps, see
        [`RealWorldPolicy`][mspp_torchrl.policy.RealWorldPolicy])."""
        from mspp_torchrl.policy import make_real_world_policy

        return make_real_world_policy(self.world_model, planner, observation_key=self.obs_key,
                                      frame_skip=self.cfg.frame_skip, decide_every=decide_every)

    def make_env(self, seed: int, *, primer: bool = True) -> Any:
        """A new env of the run's task (seeded), with the belief primer appended."""
        from mspp_torchrl.envs import make_env

        cfg = self.cfg
        env = make_env(cfg.env, from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip,
                       seed=seed, image_size=cfg.image_size, device=self.device)
        if primer:
            env.append_transform(self.policy.make_tensordict_primer())
        return env

    def close(self) -> None:
        """Closes the run's envs."""
        for env in (self.env, self.eval_env):
            if env is not None and not env.is_closed:
                env.close()


def build_run(cfg: TrainConfig | dict[str, Any], *, envs: bool = True,
              device: str | torch.device | None = None) -> Run:
    """Builds every piece of a run from its config (weights freshly initialised).

    Torch's global RNG is *not* seeded here (the caller seeds it first when the initial
    weights must be reproducible, as ``train`` does).

    Args:
        cfg: the config (or its dict form); it is not validated here (see
            [`validate_config`][mspp_torchrl.config.validate_config]).
        envs: build the training and evaluation envs (``False``: only read the task's specs
            from a temporary state env).
        device: overrides the config's ``device``.

    Returns:
        The [`Run`][mspp_torchrl.runs.Run].

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> run = build_run(make_config("debug", algo="mspp"))
        >>> type(run.planner).__name__, run.agents.repeats, run.episode_limit, run.eval_seed
        ('MSPPPlanner', (1, 2, 3, 4), 125, 1000003)
        >>> td = run.eval_env.rollout(3, run.policy)
        >>> td["action"].shape, td["belief"].shape
        (torch.Size([3, 1]), torch.Size([3, 32]))
        >>> run.close()
    """
    from mspp_torchrl.envs import env_specs, make_env
    from mspp_torchrl.objectives import PruningActorsLoss
    from mspp_torchrl.planners import MSPPPlanner, agents_value_fn
    from mspp_torchrl.policy import ActorPolicy, make_real_world_policy
    from mspp_torchrl.precision import resolve_precision
    from mspp_torchrl.world_model import RSSMWorldModel, RSSMWorldModelEnv, WorldModelLoss

    if not isinstance(cfg, TrainConfig):
        cfg = config_from_dict(cfg)
    dev = resolve_device(cfg.device) if device is None else torch.device(device)
    specs = env_specs(cfg.env, from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip,
                      image_size=cfg.image_size)

    # Each component's arguments come from the config through one table of names
    # (mspp_torchrl.config.COMPONENT_ARGUMENTS); precision, compile and the algorithm's
    # choices are decided here.
    world_model = RSSMWorldModel(obs_shape=specs.obs_shape, action_dim=specs.action_dim,
                                 **component_kwargs(cfg, "world_model")).to(dev)
    precision = {part: resolve_precision(cfg.precision, dev, part)
                 for part in ("update", "planner")}
    world_model_loss = WorldModelLoss(world_model, **component_kwargs(cfg, "world_model_loss"),
                                      precision=precision["update"])
    # The algorithm's components (ALGORITHMS): the agents it trains, what acts.
    algorithm, repeats = ALGORITHMS[cfg.algo], agent_repeats(cfg)
    agents = None
    if repeats is not None:
        kwargs = dict(component_kwargs(cfg, "agents"), repeats=repeats)
        agents = PruningActorsLoss(world_model, **kwargs, precision=precision["update"],
                                   compile=cfg.compile).to(dev)
    decide_every = 1
    if algorithm.acts == "actor":
        # The one agent (repeat i) acts alone, re-deciding every i agent steps as it was
        # trained to (Eq. 19); the action bounds are the world model's latent env's.
        (decide_every,) = repeats
        space = RSSMWorldModelEnv(world_model).action_spec.space
        planner = ActorPolicy(agents, repeat=decide_every,
                              exploration_noise=cfg.exploration_noise,
                              low=space.low, high=space.high).to(dev)
    else:
        value_fn = None
        if cfg.planner_value != "none":
            value_fn = agents_value_fn(agents.values, reduce=cfg.planner_value)
        planner = MSPPPlanner(world_model=world_model, agents=agents, value_fn=value_fn,
                              **planner_kwargs(cfg, dev)).to(dev)
    policy = make_real_world_policy(world_model, planner, observation_key=specs.obs_key,
                                    frame_skip=cfg.frame_skip, decide_every=decide_every)

    env = eval_env = None
    if envs:
        def build(seed: int):
            e = make_env(cfg.env, from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip,
                         seed=seed, image_size=cfg.image_size, device=dev)
            e.append_transform(policy.make_tensordict_primer())
            return e

        env, eval_env = build(cfg.seed), build(eval_seed(cfg.seed))
    return Run(cfg=cfg, device=dev, world_model=world_model, world_model_loss=world_model_loss,
               agents=agents, planner=planner, policy=policy, env=env, eval_env=eval_env,
               obs_key=specs.obs_key, episode_limit=specs.episode_limit, precision=precision)


def read_run_config(run_dir: str | Path) -> TrainConfig:
    """The config saved in ``RUN_DIR/config.json``.

    Raises:
        ConfigError: no readable ``config.json`` there, or one that is not a JSON object of
            config fields (the message names ``run_dir``).

    Examples:
        >>> import tempfile
        >>> run_dir = Path(tempfile.mkdtemp())
        >>> _ = (run_dir / "config.json").write_text('["preset", "debug"]')
        >>> try:
        ...     read_run_config(run_dir)
        ... except ConfigError as err:
        ...     print(str(err).split(": ", 1)[1])
        config.json is not a JSON object (it holds a list): not a config written by mspp-train
    """
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise ConfigError(f"run_dir={str(run_dir)!r}: no config.json there: not a run directory")
    try:
        values = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"run_dir={str(run_dir)!r}: unreadable config.json: {err}") from None
    if not isinstance(values, dict):
        kind = {list: "a list", str: "a string", type(None): "null", bool: "a boolean"}.get(
            type(values), "a number")
        raise ConfigError(f"run_dir={str(run_dir)!r}: config.json is not a JSON object (it "
                          f"holds {kind}): not a config written by mspp-train")
    return config_from_dict(values)


#: Fields a run's checkpoint may record differently from its ``config.json`` without its weights
#: changing shape: what ``resume=`` may change, and ``resume`` itself.
_NOT_ARCHITECTURE = frozenset({*RESUMABLE_OVERRIDES, "resume"})


def _shape_mismatch(module: nn.Module, state: dict[str, Any], prefix: str) -> str | None:
    """The first parameter whose saved shape differs from the model's, or that one side lacks."""
    own = module.state_dict()
    for key, value in state.items():
        if key not in own:
            return f"{prefix}.{key} is in the checkpoint but not in the model"
        if hasattr(value, "shape") and tuple(value.shape) != tuple(own[key].shape):
            return (f"{prefix}.{key} has shape {list(value.shape)} in the checkpoint, "
                    f"{list(own[key].shape)} in the model")
    missing = [key for key in own if key not in state]
    return f"{prefix}.{missing[0]} is missing from the checkpoint" if missing else None


def load_weights(run: Run, saved: dict[str, Any], run_dir: str | Path) -> None:
    """Loads a checkpoint's world model and agents into a run built from the run's config.

    When the weights do not fit the model that ``config.json`` builds (e.g. an edited
    ``hidden_dim``), the error is one line that names the run directory, the config fields that
    differ from the config saved in the checkpoint, and the first parameter whose shape
    differs.

    Args:
        run: the run, built with [`build_run`][mspp_torchrl.runs.build_run] from
            ``RUN_DIR/config.json``.
        saved: the checkpoint (from [`load_checkpoint`][mspp_torchrl.checkpoint.load_checkpoint]).
        run_dir: the run directory (for the message).

    Raises:
        ConfigError: the checkpoint holds no weights of ``mspp-train``, or they do not fit the
            model (``run_dir=...: config.json does not match checkpoint.pt: ...``).

    Examples:
        >>> from mspp_torchrl.config import make_config
        >>> trained = build_run(make_config("debug"), envs=False)
        >>> saved = {"world_model": trained.world_model.state_dict(),
        ...          "agents": trained.agents.state_dict(),
        ...          "config": config_to_dict(trained.cfg)}
        >>> load_weights(build_run(make_config("debug"), envs=False), saved, "runs/r")
        >>> edited = build_run(make_config("debug", hidden_dim=64), envs=False)
        >>> try:
        ...     load_weights(edited, saved, "runs/r")
        ... except ConfigError as err:
        ...     print(str(err).split(": ", 1)[0], "|", str(err).split(": ")[2].split(" (")[0])
        run_dir='runs/r' | hidden_dim=64 in config.json, 32 in the checkpoint
    """
    where = f"run_dir={str(run_dir)!r}"
    parts = [("world_model", run.world_model)]
    if run.agents is not None:
        parts.append(("agents", run.agents))
    for name, _ in parts:
        if not isinstance(saved, dict) or not isinstance(saved.get(name), dict):
            raise ConfigError(f"{where}: {CHECKPOINT_NAME} holds no {name!r} weights: not a "
                              "checkpoint written by mspp-train")
    try:
        for name, module in parts:
            module.load_state_dict(saved[name])
    except RuntimeError:
        pass
    else:
        return
    # Which config fields disagree (the checkpoint saves its run's config), and where.
    differ = []
    recorded = saved.get("config")
    if isinstance(recorded, dict):
        current = config_to_dict(run.cfg)
        differ = [f"{key}={current[key]!r} in config.json, {recorded[key]!r} in the checkpoint"
                  for key in current
                  if key not in _NOT_ARCHITECTURE and key in recorded
                  and current[key] != recorded[key]]
    shape = next((found for name, module in parts
                  if (found := _shape_mismatch(module, saved[name], name)) is not None), None)
    what = "; ".join(differ) or "the weights do not fit the model config.json builds"
    raise ConfigError(f"{where}: config.json does not match {CHECKPOINT_NAME}: {what}"
                      + (f" ({shape})" if shape else ""))


def load_run(run_dir: str | Path, *, envs: bool = True,
             device: str | torch.device | None = None) -> Run:
    """Rebuilds a finished or interrupted run from its directory, with its trained weights.

    Reads ``RUN_DIR/config.json``, builds the run with
    [`build_run`][mspp_torchrl.runs.build_run] and loads the world model and agents from
    ``RUN_DIR/checkpoint.pt`` (with [`load_checkpoint`][mspp_torchrl.checkpoint.load_checkpoint],
    which refuses files that hold anything but tensors and plain data). The models are left in
    eval mode.

    Args:
        run_dir: the run directory (as written by ``mspp-train``).
        envs: build the run's envs too.
        device: overrides the saved config's ``device`` (e.g. ``"cpu"`` for a run trained on a
            GPU).

    Returns:
        The [`Run`][mspp_torchrl.runs.Run], with ``run_dir`` and ``checkpoint`` set.

    Raises:
        ConfigError: not a run directory, no checkpoint in it, a ``config.json`` whose model
            does not fit the checkpoint's weights (see
            [`load_weights`][mspp_torchrl.runs.load_weights]), or a ``device`` that is no
            torch device here (the message names ``run_dir`` or ``device``).
        CheckpointError: a damaged ``checkpoint.pt``, or one holding objects other than
            tensors and plain data (the message names the file; see
            [`load_checkpoint`][mspp_torchrl.checkpoint.load_checkpoint]).

    Examples:
        >>> import tempfile
        >>> from mspp_torchrl.config import make_config
        >>> from mspp_torchrl.pipeline import train
        >>> root = tempfile.mkdtemp()
        >>> cfg = make_config("debug", total_env_steps=250, seed_episodes=2, runs_root=root,
        ...                   name="r", progress=False, video=False)
        >>> summary = train(cfg)
        >>> run = load_run(summary["run_dir"], envs=False)
        >>> run.checkpoint["state"]["env_steps"], run.cfg.total_env_steps
        (250, 250)
    """
    from mspp_torchrl.checkpoint import load_checkpoint
    from mspp_torchrl.config.validation import _check_device

    if device is not None:
        _check_device(str(device))  # "device=<value>: <why>" before anything is read
        device = resolve_device(str(device))
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    path = run_dir / CHECKPOINT_NAME
    if not path.is_file():
        raise ConfigError(f"run_dir={str(run_dir)!r}: no {CHECKPOINT_NAME} there (the run was "
                          "stopped before its first checkpoint)")
    saved = load_checkpoint(path)
    run = build_run(cfg, envs=envs, device=device)
    try:
        load_weights(run, saved, run_dir)
    except ConfigError:
        run.close()
        raise
    run.world_model.eval()
    if run.agents is not None:
        run.agents.eval()
    run.run_dir = run_dir
    run.checkpoint = saved
    return run
