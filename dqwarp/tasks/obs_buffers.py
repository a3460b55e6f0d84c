"""The observations a task hands out: two preallocated snapshots of its working buffers, used in turn.

A task's kernels write its observations in place into fixed buffers (owners allocate, kernels only write). rsl-rl
must not be handed those buffers themselves: ``PPO.act(obs)`` keeps the TensorDict by reference and
``PPO.process_env_step`` copies it into the rollout storage only after ``env.step()``, so an in-place write would
pair each action with the *next* step's observations. (That happened to every LLP run before 2026-12-14, v1-v16: the
adaptive learning rate sat at its floor of 1e-5 from iteration 126 on, because the stored observations no longer
matched the stored action distributions.) :class:`ObsSnapshots` copies the working buffers into one of two
snapshots per call and returns it, so the TensorDict returned by the previous call stays unchanged until the one
after; it allocates nothing after construction.
"""

from __future__ import annotations

__all__ = ["ObsSnapshots"]


class ObsSnapshots:
    """Alternating copies of a working observation TensorDict.

    Args:
        work: the task's working TensorDict (batch ``num_envs``), whose tensors the kernels write in place.
    """

    def __init__(self, work) -> None:
        self._snaps = (work.clone(), work.clone())
        self._pairs = tuple(tuple((snap[k], work[k]) for k in work.keys()) for snap in self._snaps)
        self._i = 0

    def publish(self):
        """Copy the working buffers into the other snapshot and return it (valid until the call after next)."""
        self._i ^= 1
        for dst, src in self._pairs[self._i]:
            dst.copy_(src)
        return self._snaps[self._i]
