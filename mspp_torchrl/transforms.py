"""``ActionRepeat``: the pruning policy pi^i as a TensorDict policy wrapper (paper Eq. 19)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

__all__ = ["ActionRepeat"]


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
    one to real envs, since collectors keep root entries across resets). The policy is called
    only when some batch entry decides; entries that do not decide get the cached outputs.
    ``repeat=1`` calls the policy at every step and returns its outputs unchanged.

    Args:
        policy: a TensorDict module (``in_keys``/``out_keys``) writing at least ``action_key``.
        repeat: the repeat i >= 1.
        action_key: the action entry.
        cache_key: root entry of the schedule's sub-tensordict.
        init_key: the episode-start flag written by ``InitTracker``.

    Raises:
        ValueError: for a ``repeat`` that is not an integer >= 1, or a policy that does not
            declare ``action_key`` among its out_keys.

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
        self.policy = policy
        self.repeat = repeat
        self.action_key = unravel_key(action_key)
        self.cache_key = cache_key
        self.init_key = unravel_key(init_key)
        policy_out = _as_key_list(getattr(policy, "out_keys", [self.action_key]))
        if self.action_key not in policy_out:
            raise ValueError(
                f"policy must write action_key={action_key!r}; its out_keys are {policy_out}"
            )
        self.policy_out_keys = policy_out
        self.phase_key = (cache_key, "phase")
        self.cached_keys = [(cache_key, *(k if isinstance(k, tuple) else (k,)))
                            for k in policy_out]
        self.in_keys = _as_key_list(getattr(policy, "in_keys", [])) + [
            self.phase_key, *self.cached_keys, self.init_key
        ]
        self.out_keys = policy_out + [self.phase_key, *self.cached_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        prev_phase = tensordict.get(self.phase_key, None)
        if prev_phase is None:
            # Fresh rollout: every entry decides.
            phase = torch.zeros(*batch, 1, dtype=torch.long, device=tensordict.device)
        else:
            phase = (prev_phase + 1) % self.repeat
            is_init = tensordict.get(self.init_key, None)
            if is_init is not None:
                phase = torch.where(is_init.reshape(phase.shape), torch.zeros_like(phase), phase)
        decide = phase == 0  # [*batch, 1]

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
