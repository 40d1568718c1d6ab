"""Diagnostics that take learning apart: references, the oracle model, action contrast, foresight.

* [`reference_policies`][mspp_torchrl.diagnostics.reference_policies] (zero action, uniform
  random, a scripted controller where one is easy): the floor a learned agent must beat, on
  the same evaluation episodes;
* [`OracleModel`][mspp_torchrl.diagnostics.OracleModel] (DMC),
  [`GymOracleModel`][mspp_torchrl.diagnostics.GymOracleModel] (Gymnasium MuJoCo) and
  [`OraclePolicy`][mspp_torchrl.diagnostics.OraclePolicy]: the planner with the true simulator
  as its model, so a planner setting is judged with learning taken out;
* [`action_contrast`][mspp_torchrl.diagnostics.action_contrast]: whether a trained world model
  ranks alternative action sequences as the simulator does;
* [`termination_foresight`][mspp_torchrl.diagnostics.termination_foresight]: whether a world
  model with a continuation head predicts, open loop, the real ends of held-out episodes
  ([`terminal_observations`][mspp_torchrl.diagnostics.terminal_observations]: what those ends
  look like in the replay; [`replay_rows`][mspp_torchrl.diagnostics.replay_rows]: the
  replay's stored transitions);
* actor health (pre-tanh mean and std, ``|a|``, saturated share per agent) is logged by
  [`PruningActorsLoss`][mspp_torchrl.objectives.PruningActorsLoss] during training.

``benchmarks/diagnose.py`` runs them for a task or a trained run.
"""

from mspp_torchrl.diagnostics.contrast import (
    action_contrast,
    action_sequences,
    contrast_scores,
    model_returns,
)
from mspp_torchrl.diagnostics.foresight import (
    foresight_curves,
    replay_rows,
    survival_table,
    terminal_observations,
    termination_foresight,
)
from mspp_torchrl.diagnostics.oracle import (
    GymOracleModel,
    NoSimulatorError,
    OracleModel,
    OraclePolicy,
    oracle_model,
    rollout_value_fn,
)
from mspp_torchrl.diagnostics.reference import (
    CartpoleController,
    RandomPolicy,
    ZeroPolicy,
    reference_policies,
    reference_returns,
)

__all__ = [
    "CartpoleController",
    "GymOracleModel",
    "NoSimulatorError",
    "OracleModel",
    "OraclePolicy",
    "RandomPolicy",
    "ZeroPolicy",
    "action_contrast",
    "action_sequences",
    "contrast_scores",
    "foresight_curves",
    "model_returns",
    "oracle_model",
    "reference_policies",
    "reference_returns",
    "replay_rows",
    "rollout_value_fn",
    "survival_table",
    "terminal_observations",
    "termination_foresight",
]
