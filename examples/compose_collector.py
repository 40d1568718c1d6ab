"""MSPP inside a plain TorchRL training loop.

This is the loop a TorchRL user would write for a model-based agent: their own environment
(TorchRL's ``DMControlEnv`` plus transforms), a TorchRL ``Collector``, a replay buffer, their
own optimisers and update loop. Only the model-based pieces come from ``mspp_torchrl``; every
line that uses it is marked ``# <- mspp_torchrl``. Everything else is TorchRL / PyTorch.

Defaults: state cartpole-balance (frame skip 2, 500-step episodes), 2 random seed episodes,
then 3 episodes collected with the MSPP planner, 40 update steps before each: 2,500 env
steps, minutes on a CPU (measured in docs/guides/compose.md). That is far too few to learn
the task: the point is the composition (``mspp-train preset=cpu`` is the CPU-sized training
run). It prints one line per collected episode and a summary::

    python examples/compose_collector.py
    python examples/compose_collector.py --env-backend mspp   # our make_env instead
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (not needed for states)

import torch  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import (  # noqa: E402
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType  # noqa: E402

from mspp_torchrl.console import plain_logs_unless_tty  # <- mspp_torchrl
from mspp_torchrl.envs import make_env  # <- mspp_torchrl (only for --env-backend mspp)
from mspp_torchrl.objectives import PruningActorsLoss, validate_repeats  # <- mspp_torchrl
from mspp_torchrl.planners import MSPPPlanner  # <- mspp_torchrl
from mspp_torchrl.policy import make_real_world_policy  # <- mspp_torchrl
from mspp_torchrl.replay import make_sequence_replay, sample_sequences  # <- mspp_torchrl
from mspp_torchrl.world_model import RSSMWorldModel, WorldModelLoss  # <- mspp_torchrl


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--domain", default="cartpole", help="dm_control domain")
    p.add_argument("--task", default="balance", help="dm_control task of the domain")
    p.add_argument("--env-backend", choices=("torchrl", "mspp"), default="torchrl",
                   help="torchrl: DMControlEnv + transforms; mspp: mspp_torchrl.envs.make_env")
    p.add_argument("--frame-skip", type=int, default=2, help="simulator steps per agent step")
    p.add_argument("--seed-episodes", type=int, default=2, help="S: random episodes first")
    p.add_argument("--episodes", type=int, default=3, help="episodes collected by the planner")
    p.add_argument("--updates", type=int, default=40, help="C: update steps per episode")
    p.add_argument("--batch-size", type=int, default=16, help="B: sequences per update batch")
    p.add_argument("--seq-len", type=int, default=32, help="L: steps per sequence")
    p.add_argument("--repeats", type=int, nargs="+", default=[1, 2, 3, 4],
                   help="I: the repeat i of each pruning agent")
    p.add_argument("--horizon", type=int, default=15, help="H: imagination horizon")
    p.add_argument("--state-dim", type=int, default=16, help="size of the RSSM state s_t")
    p.add_argument("--belief-dim", type=int, default=64, help="size of the RSSM belief h_t")
    p.add_argument("--hidden", type=int, default=64, help="world-model and agent widths")
    p.add_argument("--planning-horizon", type=int, default=8, help="CEM planning horizon")
    p.add_argument("--optim-steps", type=int, default=4, help="U: CEM iterations")
    p.add_argument("--candidates", type=int, default=100, help="J: CEM candidates")
    p.add_argument("--top-k", type=int, default=10,
                   help="K: candidates kept to refit the CEM Gaussian (2 <= K <= J)")
    p.add_argument("--max-episode-steps", type=int, default=None,
                   help="cut episodes to this many agent steps (tests use it); None: no cut")
    p.add_argument("--seed", type=int, default=0, help="seed of torch and the env")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (more than 1 is slower for these small nets on a busy CPU)")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    """The arguments, checked: a bad value exits with status 2 and one line naming the flag."""
    p = build_parser()
    args = p.parse_args(argv)
    minimum = {"--frame-skip": 1, "--seed-episodes": 1, "--episodes": 1, "--updates": 1,
               "--batch-size": 1, "--seq-len": 1, "--horizon": 1, "--state-dim": 1,
               "--belief-dim": 1, "--hidden": 1, "--planning-horizon": 1, "--optim-steps": 1,
               "--candidates": 1, "--top-k": 2, "--max-episode-steps": 1, "--seed": 0,
               "--threads": 1}
    for flag, low in minimum.items():
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is not None and value < low:
            p.error(f"{flag} {value}: must be >= {low}")
    if args.seed >= 2**32:
        p.error(f"--seed {args.seed}: must be < 2**32")
    if args.top_k > args.candidates:
        p.error(f"--top-k {args.top_k}: must be <= --candidates ({args.candidates})")
    if args.candidates < len(args.repeats):
        p.error(f"--candidates {args.candidates}: must be >= the number of agents "
                f"({len(args.repeats)}, --repeats)")
    try:
        validate_repeats(args.repeats)  # <- mspp_torchrl
    except ValueError as err:
        p.error(f"--repeats {' '.join(map(str, args.repeats))}: {err}")
    from dm_control import suite

    if (args.domain, args.task) not in suite.ALL_TASKS:
        p.error(f"--domain {args.domain} --task {args.task}: not a dm_control task (e.g. "
                "--domain cartpole --task balance)")
    return args


def make_user_env(args) -> TransformedEnv:
    """The environment, built the TorchRL way (or with our ``make_env``)."""
    if args.env_backend == "mspp":
        env = make_env(f"dmc:{args.domain}-{args.task}", frame_skip=args.frame_skip,  # <- mspp
                       seed=args.seed)
    else:
        base = DMControlEnv(args.domain, args.task, frame_skip=args.frame_skip)
        obs_keys = list(base.observation_spec.keys())  # cartpole: position, velocity
        env = TransformedEnv(base, Compose(
            CatTensors(in_keys=obs_keys, out_key="observation"),  # one state vector
            DoubleToFloat(),  # dm_control returns float64
            InitTracker(),    # is_init: the policy resets its belief at episode starts
            StepCounter(max_steps=args.max_episode_steps),
            RewardSum(),
        ))
        env.set_seed(args.seed)
    if args.env_backend == "mspp" and args.max_episode_steps:
        env.append_transform(StepCounter(max_steps=args.max_episode_steps, step_count_key="cut"))
    return env


def main(argv=None) -> dict:
    args = parse_args(argv)
    plain_logs_unless_tty()  # <- mspp_torchrl: no colour codes in TorchRL's log lines in a file
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    t0 = time.time()

    # ---- environment --------------------------------------------------------------------
    env = make_user_env(args)
    td = env.reset()
    episode_len = int(env.rollout(10_000, break_when_any_done=True).shape[0])  # 500 here
    if args.seq_len > episode_len:  # a sequence lies inside one episode
        env.close()
        build_parser().error(f"--seq-len {args.seq_len}: must be <= the episode length "
                             f"({episode_len} steps)")
    obs_dim = env.observation_spec["observation"].shape[-1]
    action_dim = env.action_spec.shape[-1]
    del td

    # ---- model-based pieces (ours) ------------------------------------------------------
    world_model = RSSMWorldModel(  # <- mspp_torchrl
        obs_shape=(obs_dim,), action_dim=action_dim, state_dim=args.state_dim,
        belief_dim=args.belief_dim, hidden_dim=args.hidden, embedding_dim=args.hidden)
    model_loss = WorldModelLoss(world_model, free_nats=3.0)  # <- mspp_torchrl
    agents = PruningActorsLoss(  # <- mspp_torchrl
        world_model, repeats=args.repeats, horizon=args.horizon,
        actor_hidden=args.hidden, value_hidden=args.hidden)
    planner = MSPPPlanner(  # <- mspp_torchrl
        world_model=world_model, agents=agents, proposal="broadcast",
        planning_horizon=args.planning_horizon, optim_steps=args.optim_steps,
        num_candidates=args.candidates, top_k=args.top_k, exploration_noise=0.3)
    policy = make_real_world_policy(world_model, planner)  # <- mspp_torchrl
    env.append_transform(policy.make_tensordict_primer())  # <- mspp_torchrl: carry the belief

    # ---- TorchRL data pipeline ------------------------------------------------------------
    # One collector batch = one whole episode; the first S batches use random actions.
    collector = Collector(
        env, policy, frames_per_batch=episode_len,
        total_frames=episode_len * (args.seed_episodes + args.episodes),
        init_random_frames=episode_len * args.seed_episodes,
        exploration_type=ExplorationType.RANDOM,  # planner adds its exploration noise
    )
    replay = make_sequence_replay(  # <- mspp_torchrl: [B, L] single-episode slices
        100_000, slice_len=args.seq_len, batch_size=args.batch_size)
    keep = ["observation", "action", "is_init", ("collector", "traj_ids"),
            ("next", "observation"), ("next", "reward"), ("next", "done"),
            ("next", "terminated"), ("next", "truncated")]

    # ---- the user's own optimisers --------------------------------------------------------
    model_opt = torch.optim.Adam(world_model.parameters(), lr=1e-3, eps=1e-7)
    actor_opt = torch.optim.Adam(agents.actor_parameters(), lr=8e-5, eps=1e-7)
    value_opt = torch.optim.Adam(agents.value_parameters(), lr=8e-5, eps=1e-7)

    def update() -> dict[str, float]:
        batch = sample_sequences(replay)  # <- mspp_torchrl: [B, L]
        # World model (Eq. 1); writes the posterior latents into batch["next"].
        wm = model_loss(batch)  # <- mspp_torchrl
        wm_total = wm["loss_model_reco"] + wm["loss_model_reward"] + wm["loss_model_kl"]
        model_opt.zero_grad()
        wm_total.backward()
        torch.nn.utils.clip_grad_norm_(world_model.parameters(), 100.0)
        model_opt.step()
        # Pruning agents in imagination from those posterior latents (Eq. 15-21).
        ac = agents(batch["next"])  # <- mspp_torchrl
        ac_total = sum(v for k, v in ac.items() if k.startswith("loss_"))
        actor_opt.zero_grad()
        value_opt.zero_grad()
        ac_total.backward()
        agents.clip_grad_norm_(100.0)  # <- mspp_torchrl: each agent clipped on its own
        actor_opt.step()
        value_opt.step()
        out = {"wm": float(wm_total.detach()), "kl": float(wm["kl"])}
        out.update({k: float(v.detach()) for k, v in ac.items() if k.startswith("imagined_return")})
        return out

    first_wm = last_wm = None
    history = []
    for i, batch in enumerate(collector):
        replay.extend(batch.reshape(-1).select(*keep))
        ret = float(batch["next", "reward"].sum())
        line = f"episode {i:2d} | steps {len(replay):5d} | return {ret:7.1f}"
        if i >= args.seed_episodes:  # the planner acted: its top-K share per agent
            share = batch["planner", "top_k_share"].mean(0).tolist()
            line += " | top-K share " + " ".join(
                f"i={r}:{s:.2f}" for r, s in zip(args.repeats, share))
        print(line + f" | {time.time() - t0:5.1f}s", flush=True)
        if i + 1 >= args.seed_episodes + args.episodes:
            break  # the last episode is collected: no update after it
        if i + 1 < args.seed_episodes:
            continue  # still collecting seed episodes
        stats = [update() for _ in range(args.updates)]
        first_wm = stats[0]["wm"] if first_wm is None else first_wm
        tail = stats[-max(1, len(stats) // 4):]
        last_wm = sum(s["wm"] for s in tail) / len(tail)
        imagined = {k: sum(s[k] for s in stats) / len(stats)
                    for k in stats[0] if k.startswith("imagined")}
        history.append(last_wm)
        print(f"  updates x{args.updates}: world-model loss first {stats[0]['wm']:.3f} "
              f"last {last_wm:.3f} | kl {stats[-1]['kl']:.2f} | imagined return "
              + " ".join(f"{k.split('_')[-1]}:{v:.2f}" for k, v in imagined.items()),
              flush=True)
    collector.shutdown()
    env.close()
    print(f"world-model loss: first update {first_wm:.4f} -> last updates {last_wm:.4f}")
    print(f"done: {len(replay)} env steps in {time.time() - t0:.1f}s")
    return {"first_wm": first_wm, "last_wm": last_wm, "history": history}


if __name__ == "__main__":
    main()
