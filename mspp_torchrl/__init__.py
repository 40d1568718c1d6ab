"""MSPP (Multi-Step Pruning Policy) as TorchRL components.

The public pieces, in the order data flows through them:

- [`make_env`][mspp_torchrl.envs.make_env]: DMC / Gymnasium MuJoCo envs from pixels or states.
- [`make_sequence_replay`][mspp_torchrl.replay.make_sequence_replay]: ``[B, L]`` single-episode
  slices.
- ``RSSMWorldModel``, ``WorldModelLoss``, ``RSSMWorldModelEnv``: the world model (paper Sec. 3.2).
- ``ActionRepeat``, ``PruningActorsLoss``: the pruning agents (Sec. 3.3).
- ``MSPPPlanner``, ``make_real_world_policy``: cross-entropy fusion and the acting policy
  (Sec. 3.4, Algorithm 1).
- ``train(cfg)``: the whole training loop (Algorithm 2), also the ``mspp-train`` command.
- ``ParallelCollector``, ``EnvFactory``, ``batch_to_replay``: collection with TorchRL's
  ``MultiSyncCollector`` / ``RayCollector`` (``collector=multi|ray``).
- [`mspp_torchrl.tabular`][mspp_torchrl.tabular]: the pruning-policy theory on finite MDPs (Sec.
  3.3.1-3.3.3).

This package root is the top of the layer order drawn in ``CONTRIBUTING.md`` (and checked by
``tests/test_layers.py``): it may import any module of the package, and no module of the
package imports it (the version is in ``mspp_torchrl.version``).
``train`` is imported on first use, so that ``import mspp_torchrl`` does not load Hydra and
the training loop.
"""

from mspp_torchrl.collect import (
    EnvFactory,
    ParallelCollector,
    batch_to_replay,
    make_env_factories,
)
from mspp_torchrl.envs import MIN_IMAGE_SIZE, make_env
from mspp_torchrl.functional import lambda_return
from mspp_torchrl.objectives import PruningActors, PruningActorsLoss, PruningValues
from mspp_torchrl.planners import MSPPPlanner
from mspp_torchrl.policy import RealWorldPolicy, make_real_world_policy
from mspp_torchrl.replay import make_sequence_replay, sample_sequences
from mspp_torchrl.transforms import ActionRepeat
from mspp_torchrl.version import __version__ as __version__
from mspp_torchrl.world_model import RSSMWorldModel, RSSMWorldModelEnv, WorldModelLoss

__all__ = [
    "MIN_IMAGE_SIZE",
    "ActionRepeat",
    "EnvFactory",
    "MSPPPlanner",
    "ParallelCollector",
    "RealWorldPolicy",
    "PruningActors",
    "PruningActorsLoss",
    "PruningValues",
    "RSSMWorldModel",
    "RSSMWorldModelEnv",
    "WorldModelLoss",
    "batch_to_replay",
    "lambda_return",
    "make_env",
    "make_env_factories",
    "make_real_world_policy",
    "make_sequence_replay",
    "sample_sequences",
    "train",
]


def __getattr__(name: str):
    # ``mspp_torchrl.train(cfg)`` without importing Hydra and the pipeline at package import
    # (the root is the top layer: importing the pipeline from here is not an upward import).
    if name == "train":
        from mspp_torchrl.pipeline import train

        return train
    raise AttributeError(f"module 'mspp_torchrl' has no attribute {name!r}")
