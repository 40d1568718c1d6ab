"""The pruning schedule (paper Eq. 19) and ``ActionRepeat``, the pruning policy pi^i.

[`decides`][mspp_torchrl.transforms.decides] is the schedule, written once: agent i re-decides at
step t (counted from the start of a rollout or an episode) when ``t % i == 0`` and repeats its
last action otherwise. Everything that follows the schedule is built on it:
[`ActionRepeat`][mspp_torchrl.transforms.ActionRepeat] (any TorchRL policy as pi^i),
[`decision_table`][mspp_torchrl.transforms.decision_table] (the ``[n_agents, H]`` table of the
batched imagination of ``PruningActorsLoss``) and the planner's agent rollouts
(``MSPPPlanner(proposal="rollout")``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

__all__ = ["ActionRepeat", "decides", "decision_table"]


def decides(step: torch.Tensor | int, repeat: torch.Tensor | int) -> torch.Tensor:
    """Whether an agent with repeat ``repeat`` re-decides at step ``step`` (Eq. 19).

    ``step % repeat == 0``, elementwise with broadcasting; ``step`` counts from the start of
    the rollout or the episode (0: every agent decides).

    Examples:
        >>> decides(torch.arange(7), 3).tolist()
        [True, False, False, True, False, False, True]
        >>> decides(4, torch.tensor([1, 2, 3, 4])).tolist()
        [True, True, False, True]
    """
    return torch.as_tensor(step) % torch.as_tensor(repeat) == 0


def decision_table(repeats, horizon: int, device: torch.device | str | None = None
                   ) -> torch.Tensor:
    """``table[k, t]``: agent k (repeat ``repeats[k]``) decides at step t (Eq. 19).

    Examples:
        >>> decision_table((1, 2, 3), 4).int().tolist()
        [[1, 1, 1, 1], [1, 0, 1, 0], [1, 0, 0, 1]]
    """
    steps = torch.arange(horizon, device=device)
    return decides(steps.unsqueeze(0), torch.as_tensor(repeats, device=device).unsqueeze(-1))


def _as_key_list(keys) -> list[NestedKey]:
    return [unravel_key(k) for k in keys]


class ActionRepeat(TensorDictModuleBase):
    """Re-decides every ``repeat`` steps and repeats the decided outputs in between (Eq. 19).

    At a decision step, ``(tau - t) % repeat == 0`` counted from the start of the rollout or
    the last reset, the wrapped policy is called and its outputs are kept; at the other steps
    the outputs of the last decision step are written again (the pruning plan
    ``a_tau^i = (a, a, ..., a)`` of Eq. 2). The schedule lives in the tensordict, so the
    wrapper works inside ``env.rollout``, inside
    [`RSSMWorldModelEnv`][mspp_torchrl.world_model.RSSMWorldModelEnv] and with TorchRL collectors:

    - ``(cache_key, "phase")``: int64 ``[*batch, 1]``, steps since the last decision
      (0 at decision steps), written at every step;
    - ``(cache_key, <out_key>)``: the wrapped policy's outputs of the last decision step.

    TorchRL's ``step_mdp`` carries these root entries to the next step. The schedule restarts
    where the entries are absent (a fresh rollout) and where ``init_key`` is ``True`` (an
    episode start marked by TorchRL's `InitTracker`; attach
    one to real envs, since collectors keep root entries across resets: a tensordict with a
    ``truncated`` entry, a real env's, whose episodes end and reset inside a rollout, but no
    ``init_key`` is an error for ``repeat > 1``; imagination in
    [`RSSMWorldModelEnv`][mspp_torchrl.world_model.RSSMWorldModelEnv], which never resets
    inside a rollout, needs none). The policy is called
    only when some batch entry decides; entries that do not decide get the cached outputs.
    ``repeat=1`` calls the policy at every step and returns its outputs unchanged.

    Args:
        policy: a TensorDict module (``in_keys``/``out_keys``) writing at least ``action_key``.
        repeat: the repeat i >= 1.
        action_key: the action entry.
        cache_key: root entry of the schedule's sub-tensordict.
        init_key: the episode-start flag written by ``InitTracker``.

    Raises:
        ValueError: for a ``repeat`` that is not an integer >= 1, or a ``policy`` that is not
            a TensorDict module (``in_keys``/``out_keys``) declaring ``action_key`` among its
            out_keys; or (at a call) a real env's tensordict (it has ``truncated``) without
            ``init_key``, whose schedule would run straight across resets.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> counter = iter(range(100))
        >>> policy = TensorDictModule(
        ...     lambda x: torch.full_like(x, float(next(counter))),
        ...     in_keys=["observation"], out_keys=["action"])
        >>> pi3 = ActionRepeat(policy, repeat=3)
        >>> td = TensorDict({"observation": torch.zeros(1)}, [])
        >>> actions = []
        >>> for _ in range(7):
        ...     td = pi3(td)
        ...     actions.append(int(td["action"]))
        >>> actions  # re-decides at steps 0, 3 and 6
        [0, 0, 0, 1, 1, 1, 2]
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        repeat: int,
        *,
        action_key: NestedKey = "action",
        cache_key: str = "action_repeat",
        init_key: NestedKey = "is_init",
    ):
        super().__init__()
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ValueError(f"repeat must be an integer >= 1, got {repeat!r}")
        if not isinstance(policy, TensorDictModuleBase):
            # A plain nn.Module would only fail at the first call, deep inside torch.
            raise ValueError(
                f"policy={type(policy).__name__}: must be a TensorDict module with in_keys and "
                f"out_keys writing {action_key!r} (e.g. TensorDictModule(net, in_keys=[...], "
                f"out_keys=[{action_key!r}]))"
            )
        self.policy = policy
        self.repeat = repeat
        self.action_key = unravel_key(action_key)
        self.cache_key = cache_key
        self.init_key = unravel_key(init_key)
        policy_out = _as_key_list(policy.out_keys)
        if self.action_key not in policy_out:
            raise ValueError(
                f"policy must write action_key={action_key!r}; its out_keys are {policy_out}"
            )
        self.policy_out_keys = policy_out
        self.phase_key = (cache_key, "phase")
        self.cached_keys = [(cache_key, *(k if isinstance(k, tuple) else (k,)))
                            for k in policy_out]
        self.in_keys = _as_key_list(policy.in_keys) + [
            self.phase_key, *self.cached_keys, self.init_key
        ]
        self.out_keys = policy_out + [self.phase_key, *self.cached_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        if self.repeat > 1 and "truncated" in tensordict.keys() and (
            self.init_key not in tensordict.keys(include_nested=True)
        ):
            # A real env (its episodes end) that does not mark episode starts.
            raise ValueError(
                f"ActionRepeat(repeat={self.repeat}): the env's tensordict has 'truncated' but "
                f"no init_key={self.init_key!r}, so the schedule would run across resets: "
                "append TorchRL's InitTracker to the env (env.append_transform(InitTracker()))"
            )
        prev_phase = tensordict.get(self.phase_key, None)
        if prev_phase is None:
            # Fresh rollout: step 0 for every entry.
            step = torch.zeros(*batch, 1, dtype=torch.long, device=tensordict.device)
        else:
            step = prev_phase + 1
            is_init = tensordict.get(self.init_key, None)
            if is_init is not None:
                step = torch.where(is_init.reshape(step.shape), torch.zeros_like(step), step)
        decide = decides(step, self.repeat)  # [*batch, 1]
        phase = step % self.repeat  # steps since the last decision

        if prev_phase is None or bool(decide.all()):
            tensordict = self.policy(tensordict)
        elif bool(decide.any()):
            tensordict = self.policy(tensordict)
            for out_key, cached_key in zip(self.policy_out_keys, self.cached_keys):
                fresh, cached = tensordict.get(out_key), tensordict.get(cached_key)
                mask = decide.reshape(*batch, *([1] * (fresh.ndim - len(batch))))
                tensordict.set(out_key, torch.where(mask, fresh, cached))
        else:
            # No entry decides: the policy is not called; the decision-step outputs repeat.
            for out_key, cached_key in zip(self.policy_out_keys, self.cached_keys):
                tensordict.set(out_key, tensordict.get(cached_key))

        for out_key, cached_key in zip(self.policy_out_keys, self.cached_keys):
            tensordict.set(cached_key, tensordict.get(out_key))
        tensordict.set(self.phase_key, phase)
        return tensordict
