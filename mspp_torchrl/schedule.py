"""Algorithm 2's schedule counted in agent steps, so that it holds when episodes end early.

Algorithm 2 counts per episode: C update steps (``collect_interval``) before each collected
episode, an evaluation every ``eval_every`` and a checkpoint every ``checkpoint_every``
episodes. On a task whose episodes can end after a few decisions (Hopper, Ant: a fall ends the
episode) that count makes the updates per collected step, and the evaluations per step,
explode. Here one *episode's worth* is ``episode_limit`` agent steps (a full-length episode),
and every count is taken over trained agent steps:

* update steps done before the next trained collection phase:
  ``C * n + floor(C * trained_steps / episode_limit) + pretrain_updates``
  (``n``: envs collected per phase, 1 for ``collector=sync``);
* evaluate (checkpoint) when ``floor(trained_steps / (N * episode_limit))`` grows, with
  ``N = eval_every`` (``checkpoint_every``), and at the end of the budget.

On full-length episodes (every DMC task; Gymnasium tasks that run to their time limit)
``trained_steps`` is a whole number of episode limits after each phase, so both rules are
exactly Algorithm 2's per-episode counts (the same updates, evaluations and checkpoints at
the same steps). On short episodes the update-to-data ratio stays C per ``episode_limit``
steps. The functions are plain integer arithmetic; the loop keeps ``trained_steps`` in its
[`LoopState`][mspp_torchrl.session.LoopState].
"""

from __future__ import annotations

__all__ = ["crossed", "updates_due"]


def updates_due(collect_interval: int, trained_steps: int, episode_limit: int, *,
                num_envs: int = 1, pretrain_updates: int = 0) -> int:
    """Update steps that must be done (in all) before the next trained collection phase.

    Args:
        collect_interval: C, update steps per ``episode_limit`` agent steps collected.
        trained_steps: agent steps of the trained (not random) episodes collected so far.
        episode_limit: agent steps of a full-length episode.
        num_envs: envs collected per phase (``multi``/``ray``: one episode's worth each).
        pretrain_updates: extra update steps before the first trained phase.

    Returns:
        The cumulative number of update steps due.

    Examples:
        On full-length episodes of 125 steps: C before the first episode, C more per episode.

        >>> [updates_due(5, k * 125, 125) for k in range(3)]
        [5, 10, 15]

        On episodes of 4 steps the ratio stays 5 updates per 125 collected steps.

        >>> [updates_due(5, k * 4, 125) for k in (0, 6, 7, 31, 32)]
        [5, 5, 6, 9, 10]
        >>> updates_due(5, 0, 125, num_envs=2, pretrain_updates=3)
        13
    """
    return (collect_interval * num_envs + (collect_interval * trained_steps) // episode_limit
            + pretrain_updates)


def crossed(every: int, before: int, after: int, episode_limit: int) -> bool:
    """Whether trained steps going from ``before`` to ``after`` cross a multiple of ``every``
    episode limits (an evaluation or checkpoint is due).

    Args:
        every: ``eval_every`` or ``checkpoint_every``, in full-length episodes.
        before: trained agent steps before the phase.
        after: trained agent steps after it.
        episode_limit: agent steps of a full-length episode.

    Examples:
        Every 2 episodes of 125 steps: after the 2nd and 4th full episodes, not the 3rd.

        >>> [crossed(2, k * 125, (k + 1) * 125, 125) for k in range(4)]
        [False, True, False, True]

        Short episodes: due once 250 trained steps have been collected, whatever the count.

        >>> crossed(2, 248, 252, 125), crossed(2, 252, 256, 125)
        (True, False)
    """
    period = every * episode_limit
    return after > 0 and after // period > before // period
