"""Acting ablation on a trained run: the same world model and agents, several ways to act.

Loads ``RUN_DIR/checkpoint.pt`` (any algo that trained agents: ``mspp`` or ``dreamer``) and
evaluates deterministic episodes on the run's task with:

* ``planner``: the run's own acting policy (``mspp``: Algorithm 1 with the run's CEM sizes);
* ``planner+value``: the same CEM, each candidate's score plus ``gamma^H v_1(s_H, h_H)``, the
  value of agent i = 1 at the end of the plan (a terminal value, as TD-MPC does; not in the
  paper's Algorithm 1);
* ``actor``: agent i = 1's actor alone, ``tanh(mean)`` (the planner's ``dreamer`` mode);
* ``planner(horizon=H2)``: the CEM with a longer horizon (``--long-horizon``).

It tells whether the agents learned more than the planner makes of them. It also checks the
world model open loop on one real episode of the actor: from the posterior at several start
steps, the prior mean is rolled through the real actions for ``--open-loop`` steps and its
predicted rewards are compared with the real ones. Usage::

    python benchmarks/act_ablation.py results/cartpole-balance/runs/mspp_seed0 --episodes 2
    python benchmarks/act_ablation.py RUN_DIR --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch


def _acting_env(cfg, world_model, planner, seed: int):
    """The run's task (seeded) with the belief primer, and the real-world policy."""
    from mspp_torchrl.envs import make_env
    from mspp_torchrl.policy import make_real_world_policy

    env = make_env(cfg.env, from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip, seed=seed,
                   image_size=cfg.image_size)
    policy = make_real_world_policy(world_model, planner, observation_key=env.base_env.obs_key)
    env.append_transform(policy.make_tensordict_primer())
    return env, policy


def evaluate(cfg, world_model, planner, episodes: int, seed: int) -> list[float]:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from mspp_torchrl.config import episode_limit

    env, policy = _acting_env(cfg, world_model, planner, seed)
    limit = episode_limit(env)
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            traj = env.rollout(limit, policy, break_when_any_done=True)
            returns.append(float(traj.get(("next", "reward")).sum()))
    env.close()
    return returns


def open_loop_check(cfg, world_model, planner, seed: int, steps: int) -> dict[str, float]:
    """Predicted vs real rewards, open loop (prior mean, real actions), on one episode."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from mspp_torchrl.config import episode_limit

    env, policy = _acting_env(cfg, world_model, planner, seed)
    key = env.base_env.obs_key
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        traj = env.rollout(episode_limit(env), policy, break_when_any_done=True)
        obs = torch.cat([traj.get(key), traj.get(("next", key))[-1:]])  # o_0..o_T
        action, reward = traj.get("action"), traj.get(("next", "reward")).reshape(-1)
        post = world_model.observe(world_model.encode(obs, dequantize=False)[None], action[None])
        real_sum, pred_sum, abs_err = [], [], []
        for t0 in range(25, action.shape[0] - steps, 25):
            # Posterior latent of o_t0 (index t0 - 1: observe returns steps 1..T).
            s, h = post.state[0, t0 - 1], post.belief[0, t0 - 1]
            predicted = []
            for k in range(steps):
                _, _, s, h = world_model.prior_step(s, h, action[t0 + k], torch.zeros_like(s))
                predicted.append(world_model.reward(s, h).reshape(()))
            predicted = torch.stack(predicted)
            real = reward[t0:t0 + steps]
            real_sum.append(float(real.sum()))
            pred_sum.append(float(predicted.sum()))
            abs_err.append(float((predicted - real).abs().mean()))
    env.close()
    n = len(real_sum)
    return {"windows": n, "steps": steps, "real_return": sum(real_sum) / n,
            "predicted_return": sum(pred_sum) / n, "mean_abs_reward_error": sum(abs_err) / n,
            "episode_return": float(reward.sum())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--long-horizon", type=int, default=0,
                        help="also evaluate the CEM with this planning horizon (0: skip)")
    parser.add_argument("--open-loop", type=int, default=15,
                        help="steps of the open-loop model check (0: skip)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    for name in ("episodes", "open_loop", "long_horizon"):
        value, low = getattr(args, name), 1 if name == "episodes" else 0
        if value < low:
            print(f"--{name.replace('_', '-')}={value}: must be >= {low}", file=sys.stderr)
            return 2
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(1)

    from mspp_torchrl.checkpoint import load_checkpoint
    from mspp_torchrl.config import config_from_dict
    from mspp_torchrl.envs import make_env
    from mspp_torchrl.objectives import PruningActorsLoss
    from mspp_torchrl.planners import MSPPPlanner
    from mspp_torchrl.world_model import RSSMWorldModel

    ckpt_path = args.run_dir / "checkpoint.pt"
    if not ckpt_path.is_file():
        print(f"run_dir={str(args.run_dir)!r}: no checkpoint.pt there", file=sys.stderr)
        return 2
    cfg = config_from_dict(json.loads((args.run_dir / "config.json").read_text()))
    if cfg.algo == "planet":
        print(f"run_dir={str(args.run_dir)!r}: algo=planet trained no agents", file=sys.stderr)
        return 2
    saved = load_checkpoint(ckpt_path)
    probe = make_env(cfg.env, from_pixels=cfg.from_pixels, frame_skip=cfg.frame_skip, seed=0,
                     image_size=cfg.image_size)
    obs_shape = tuple(probe.observation_spec[probe.base_env.obs_key].shape)
    action_dim = int(probe.action_spec.shape[-1])
    probe.close()
    world_model = RSSMWorldModel(
        obs_shape=obs_shape, action_dim=action_dim, state_dim=cfg.state_dim,
        belief_dim=cfg.belief_dim, hidden_dim=cfg.hidden_dim, embedding_dim=cfg.embedding_dim)
    world_model.load_state_dict(saved["world_model"])
    repeats = tuple(cfg.repeats) if cfg.algo == "mspp" else (1,)
    agents = PruningActorsLoss(
        world_model, repeats=repeats, horizon=cfg.imagination_horizon, gamma=cfg.gamma,
        lmbda=cfg.lmbda, actor_hidden=cfg.actor_hidden, value_hidden=cfg.actor_hidden)
    agents.load_state_dict(saved["agents"])
    agents.eval()
    first = repeats.index(1)

    def value_1(state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return agents.values(state, belief)[first]

    cem = dict(world_model=world_model, agents=agents, planning_horizon=cfg.planning_horizon,
               optim_steps=cfg.optim_steps, num_candidates=cfg.num_candidates,
               top_k=cfg.top_k, exploration_noise=cfg.exploration_noise)
    mode = "mspp" if cfg.algo == "mspp" else "planet"
    variants = {
        "planner": MSPPPlanner(mode=mode, **cem),
        "planner+value": MSPPPlanner(mode=mode, value_fn=value_1, discount=cfg.gamma, **cem),
        "actor": MSPPPlanner(mode="dreamer", **cem),
    }
    if args.long_horizon:
        long = dict(cem, planning_horizon=args.long_horizon)
        variants[f"planner(horizon={args.long_horizon})"] = MSPPPlanner(mode=mode, **long)
    seed = (cfg.seed + 1_000_003) % 2**32  # the pipeline's evaluation seed
    results = {}
    print(f"{args.run_dir} (algo={cfg.algo}, {saved['state']['env_steps']} env steps), "
          f"{args.episodes} deterministic episodes each, eval seed {seed}")
    for name, planner in variants.items():
        t0 = time.time()
        returns = evaluate(cfg, world_model, planner, args.episodes, seed)
        mean = sum(returns) / len(returns)
        results[name] = {"returns": returns, "mean": mean, "seconds": time.time() - t0}
        print(f"  {name:<24} return {mean:7.1f}  ({', '.join(f'{r:.1f}' for r in returns)}; "
              f"{time.time() - t0:.0f} s)", flush=True)
    if args.open_loop:
        check = open_loop_check(cfg, world_model, variants["actor"], seed, args.open_loop)
        results["open_loop"] = check
        print(f"  open loop, {check['steps']} steps from {check['windows']} starts of one actor "
              f"episode (return {check['episode_return']:.1f}): real reward sum "
              f"{check['real_return']:.2f}, predicted {check['predicted_return']:.2f}, mean "
              f"|error| per step {check['mean_abs_reward_error']:.3f}")
    if args.json:
        args.json.write_text(json.dumps({"run_dir": str(args.run_dir), "results": results},
                                        indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
