"""Imagined rollouts of every pruning agent in a world model, with ``ActionRepeat``.

Loads a training checkpoint of ``mspp-train`` (``--checkpoint RUN_DIR`` or
``RUN_DIR/checkpoint.pt``), or builds a fresh world model and agents and trains them briefly
on random-action data. It then filters a short real episode prefix into the posterior latent
(s_t, h_t), wraps each agent i in ``ActionRepeat(policy, repeat=i)`` and rolls it out in
``RSSMWorldModelEnv`` (the learned prior as a TorchRL env). For each agent it prints the
imagined actions, so the repeat schedule is visible (agent i re-decides every i steps), and
the predicted rewards. For pixel models it also writes the decoded imagined frames, one
column per agent, as an mp4 (open-loop prediction: no observation after the start)::

    python examples/imagine.py                          # fresh state model, brief training
    python examples/imagine.py --pixels --video out.mp4  # fresh pixel model
    python examples/imagine.py --checkpoint runs/<run>   # a trained run (states or pixels)
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402

from mspp_torchrl import ActionRepeat, RSSMWorldModelEnv  # noqa: E402
from mspp_torchrl.config import make_config  # noqa: E402
from mspp_torchrl.console import plain_logs_unless_tty  # noqa: E402
from mspp_torchrl.envs import make_env  # noqa: E402
from mspp_torchrl.objectives import PruningActorsLoss, validate_repeats  # noqa: E402
from mspp_torchrl.pipeline import make_optimizers, update_step  # noqa: E402
from mspp_torchrl.reporting import write_video  # noqa: E402
from mspp_torchrl.runs import build_run, load_run  # noqa: E402
from mspp_torchrl.world_model import RSSMWorldModel  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", default=None,
                   help="mspp-train run directory or its checkpoint.pt (None: a fresh model)")
    p.add_argument("--env", default="dmc:cartpole-balance", help="task of a fresh model")
    p.add_argument("--pixels", action="store_true", help="fresh model: 64x64 pixel observations")
    p.add_argument("--repeats", type=int, nargs="+", default=[1, 2, 3, 4],
                   help="fresh model: the agents' repeats I")
    p.add_argument("--state-dim", type=int, default=16,
                   help="fresh model: size of the RSSM state s_t")
    p.add_argument("--belief-dim", type=int, default=64,
                   help="fresh model: size of the RSSM belief h_t")
    p.add_argument("--hidden", type=int, default=64, help="fresh model: network widths")
    p.add_argument("--collect-steps", type=int, default=200,
                   help="fresh model: random-action env steps to train on")
    p.add_argument("--train-updates", type=int, default=None,
                   help="fresh model: world-model + agent updates on them (None: 50 for "
                   "states, 10 for pixels)")
    p.add_argument("--context", type=int, default=5,
                   help="real steps filtered into the start latent")
    p.add_argument("--steps", type=int, default=12, help="imagined steps per agent")
    p.add_argument("--deterministic", action="store_true",
                   help="act with tanh(loc) instead of sampling the actors")
    p.add_argument("--video", default="imagined.mp4", help="mp4 of a pixel model's imagination")
    p.add_argument("--seed", type=int, default=0, help="seed of torch and the env")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    return p


#: The smallest value of each integer flag (None, where allowed, means "the default rule").
MINIMUM = {"--state-dim": 1, "--belief-dim": 1, "--hidden": 1, "--collect-steps": 1,
           "--train-updates": 0, "--context": 1, "--steps": 1, "--seed": 0, "--threads": 1}


def check_args(p: argparse.ArgumentParser, args: argparse.Namespace,
               minimum: dict[str, int]) -> argparse.Namespace:
    """A bad value exits with status 2 and one line naming the flag (``p.error``)."""
    for flag, low in minimum.items():
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is not None and value < low:
            p.error(f"{flag} {value}: must be >= {low}")
    if args.seed >= 2**32:
        p.error(f"--seed {args.seed}: must be < 2**32")
    try:
        validate_repeats(args.repeats)
    except ValueError as err:
        p.error(f"--repeats {' '.join(map(str, args.repeats))}: {err}")
    if args.checkpoint is not None:
        path = Path(args.checkpoint)
        if path.is_dir() and not (path / "checkpoint.pt").is_file():
            p.error(f"--checkpoint {args.checkpoint}: no checkpoint.pt in that directory")
        if not path.exists():
            p.error(f"--checkpoint {args.checkpoint}: no such file or directory")
    else:
        try:
            make_env(args.env, seed=args.seed).close()  # make_env's own check of the name
        except ValueError as err:
            p.error(f"--env {args.env}: {str(err).removeprefix(f'name={args.env!r}: ')}")
    return args


def parse_args(argv=None) -> argparse.Namespace:
    p = build_parser()
    return check_args(p, p.parse_args(argv), MINIMUM)


# -------------------------------------------------------------------------------------------
# World model and agents: from a checkpoint, or fresh and briefly trained
def load_checkpoint(path: str):
    """A trained run's world model, agents and (evaluation-seeded) env, via ``load_run``."""
    path = Path(path)
    run = load_run(path if path.is_dir() else path.parent, envs=False)  # <- mspp_torchrl
    cfg = run.cfg
    if run.agents is None:
        raise SystemExit(f"{path}: algo={cfg.algo!r} has no pruning agents to imagine with")
    print(f"loaded {run.run_dir} ({cfg.algo}, {cfg.env}, pixels={cfg.from_pixels}, "
          f"{run.checkpoint['state']['env_steps']} env steps)")
    return run.world_model, run.agents, run.make_env(run.eval_seed, primer=False)


def fresh_model(args):
    """A fresh run of the example's sizes (``build_run``), briefly trained on random data."""
    cfg = make_config(  # <- mspp_torchrl: the debug preset, resized by the flags
        "debug", env=args.env, from_pixels=args.pixels, frame_skip=2, seed=args.seed,
        repeats=list(args.repeats), state_dim=args.state_dim, belief_dim=args.belief_dim,
        hidden_dim=args.hidden, embedding_dim=args.hidden, actor_hidden=args.hidden,
        imagination_horizon=15,
    )
    run = build_run(cfg, envs=False)
    env = run.make_env(args.seed, primer=False)
    if args.train_updates is None:
        args.train_updates = 10 if args.pixels else 50
    if args.train_updates > 0:
        # Random-action data, cut into [B, L] windows (each filtered from a zero belief).
        data = env.rollout(args.collect_steps, break_when_any_done=False)
        seq_len = min(16, data.shape[0])
        n = data.shape[0] // seq_len
        batch = data[: n * seq_len].reshape(n, seq_len)
        optimizers = make_optimizers(run)
        for u in range(args.train_updates):
            losses = update_step(run, optimizers, batch)  # <- the pipeline's own update step
            if u == 0 or u == args.train_updates - 1:
                total = sum(v for k, v in losses.items() if k.startswith("loss_model"))
                print(f"train update {u + 1}/{args.train_updates}: world-model loss "
                      f"{total:.3f}")
    return run.world_model, run.agents, env


# -------------------------------------------------------------------------------------------
@torch.no_grad()
def start_latent(wm: RSSMWorldModel, env, steps: int):
    """Posterior (s_t, h_t) after filtering ``steps`` real random-action steps."""
    obs_key = env.base_env.obs_key
    traj = env.rollout(steps, break_when_any_done=False)
    obs = torch.cat([traj[obs_key][:1], traj["next", obs_key]], 0)  # o_0 .. o_steps
    post = wm.observe(wm.encode(obs, dequantize=False), traj["action"])
    return post.state[-1:], post.belief[-1:], traj["next", obs_key][-1]


def agent_policy(agents: PruningActorsLoss, k: int, deterministic: bool) -> TensorDictModule:
    """Agent k's actor as a TensorDict module: ``(state, belief) -> action``."""
    index = torch.tensor([k])

    def act(state, belief):
        loc, scale = agents.actors(state, belief, agents=index)  # pre-tanh, [1, *batch, A]
        if deterministic:
            return torch.tanh(loc[0])
        return torch.tanh(loc[0] + scale[0] * torch.randn_like(loc[0]))

    return TensorDictModule(act, in_keys=["state", "belief"], out_keys=["action"])


def to_uint8(decoded: torch.Tensor) -> torch.Tensor:
    """Decoder output (preprocessed space, about [-0.5, 0.5]) back to uint8 pixels."""
    return ((decoded + 0.5) * 256.0).clamp(0, 255).to(torch.uint8)


def main(argv=None) -> dict:
    args = parse_args(argv)
    plain_logs_unless_tty()  # no colour codes in TorchRL's log lines in a file
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    wm, agents, env = load_checkpoint(args.checkpoint) if args.checkpoint else fresh_model(args)
    wm.eval()
    state, belief, _ = start_latent(wm, env, args.context)
    env.close()

    imagination = RSSMWorldModelEnv(wm)  # the learned prior as a TorchRL env
    start = TensorDict({"state": state, "belief": belief}, batch_size=[1])
    results, frames = {}, []
    with torch.no_grad():
        for k, repeat in enumerate(agents.repeats):
            policy = ActionRepeat(agent_policy(agents, k, args.deterministic), repeat=repeat)
            traj = imagination.rollout(args.steps, policy, auto_reset=False,
                                       tensordict=imagination.reset(start.clone()))
            actions = traj["action"][0]  # [steps, A]
            phase = traj["action_repeat", "phase"][0, :, 0]
            reward = traj["next", "reward"][0, :, 0]
            results[repeat] = {"actions": actions, "phase": phase, "reward": reward}
            print(f"agent i={repeat}: imagined return {float(reward.sum()):+.3f}")
            print(f"  decide  i={repeat}: "
                  + " ".join("D" if int(p) == 0 else "." for p in phase))
            print(f"  actions i={repeat}: "
                  + " ".join(",".join(f"{a:+.4f}" for a in step.tolist()) for step in actions))
            if wm.from_pixels:
                states = torch.cat([state, traj["next", "state"][0]], 0)
                beliefs = torch.cat([belief, traj["next", "belief"][0]], 0)
                frames.append(to_uint8(wm.decode(states, beliefs)))  # [steps + 1, 3, 64, 64]
    out = {"results": results, "video": None}
    if frames:
        video = torch.cat(frames, dim=-1)  # agents side by side: [steps + 1, 3, 64, 64 * n]
        path = write_video(video, args.video, fps=10, overwrite=True)
        print(f"wrote {path}: {video.shape[0]} frames of {video.shape[-2]}x{video.shape[-1]} "
              f"(agents {', '.join(f'i={r}' for r in agents.repeats)} left to right)")
        out["video"] = str(path)
    print(f"done in {time.time() - t0:.1f}s")
    return out


if __name__ == "__main__":
    main()
