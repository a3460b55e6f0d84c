"""The DQ-Bench episode schedule: which episodes a table counts, decided before the run.

For one (seed, split) the schedule holds every (level, object) pair of the split the same number of times
(``episodes_per_object``); each episode carries a key derived from (seed, split, level, object, index) only, from
which the task draws the episode's whole initial state (terrain, platform height and trajectory, robot spawn noise,
motor strength, the robot's added mass, COM offset and friction). Episodes are then dealt to worlds: each world
holds one object for its life (:class:`~dqwarp.world.World` builds one object per world), so an object's episodes
go to that object's worlds, in rounds of at most ``num_envs`` objects. Every scheduled episode is run to its end and
counted; worlds whose queue is empty idle. Which world runs an episode changes with ``num_envs``, what the episode
is does not.

Pure numpy and stdlib; the task side is :class:`dqwarp.tasks.dqbench.BenchTask`'s ``schedule`` argument.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "SPLIT_CODES",
    "ScheduledEpisode",
    "WorldQueues",
    "episode_key",
    "make_schedule",
    "objects_config_for",
    "plan_rounds",
]

SPLIT_CODES = {"seen": 0, "unseen": 1}
"""Stable integer code of each split inside an episode's key."""


@dataclass(frozen=True, kw_only=True)
class ScheduledEpisode:
    """One episode of the schedule.

    Attributes:
        seed: Evaluation seed.
        split: ``"seen"`` or ``"unseen"``.
        level: DQ-Bench level (0-4).
        object_id: YCB id.
        episode_index: Index of the episode among those of its (level, object) pair, 0-based.
        key: Seed of the episode's initial state, in [1, 2^31).
    """

    seed: int
    split: str
    level: int
    object_id: str
    episode_index: int
    key: int


def episode_key(seed: int, split: str, level: int, object_id: str, episode_index: int) -> int:
    """Seed of one episode's initial state, a function of its identity only (not of worlds or order).

    Args:
        seed: Evaluation seed (>= 0).
        split: ``"seen"`` or ``"unseen"``.
        level: Level (0-4).
        object_id: YCB id (hashed with CRC-32, stable across runs and machines).
        episode_index: Index of the episode in its (level, object) pair (>= 0).

    Returns:
        An integer in [1, 2^31).
    """
    words = [int(seed), SPLIT_CODES[split], int(level), zlib.crc32(object_id.encode()), int(episode_index)]
    return int(np.random.default_rng(words).integers(1, 2**31))


def make_schedule(
    *, seed: int, split: str, levels: Sequence[int], objects: Sequence[str], episodes_per_object: int
) -> tuple[ScheduledEpisode, ...]:
    """Every (level, object) pair ``episodes_per_object`` times, ordered by object, level, index.

    Args:
        seed: Evaluation seed.
        split: The objects' split.
        levels: Levels, each listed once.
        objects: YCB ids of the split, each listed once.
        episodes_per_object: Episodes per (level, object) pair (>= 1).

    Raises:
        ValueError: On repeated levels or objects, an empty list, or fewer than one episode per pair.
    """
    if episodes_per_object < 1:
        raise ValueError(f"episodes_per_object must be >= 1, got {episodes_per_object}")
    if not levels or not objects or len(set(levels)) != len(levels) or len(set(objects)) != len(objects):
        raise ValueError(f"levels and objects must be non-empty without repeats: {levels}, {objects}")
    return tuple(
        ScheduledEpisode(
            seed=seed,
            split=split,
            level=int(lv),
            object_id=ob,
            episode_index=k,
            key=episode_key(seed, split, lv, ob, k),
        )
        for ob in objects
        for lv in levels
        for k in range(episodes_per_object)
    )


@dataclass(frozen=True, kw_only=True)
class WorldQueues:
    """The episodes one task of ``num_envs`` worlds runs: world ``w`` holds ``objects[w]`` and runs the episodes
    ``episodes[w]`` (indices into the schedule) in order.

    Attributes:
        objects: YCB id of each world's object, length N.
        episodes: Per world, the schedule indices of its episodes, in the order it runs them (may be empty).
        keys: (N, Q) int64 episode keys (Q the longest queue; 0 past a queue's end).
        levels: (N, Q) int32 episode levels (0 past a queue's end).
        lengths: (N,) int32 queue lengths.
    """

    objects: tuple[str, ...]
    episodes: tuple[tuple[int, ...], ...]
    keys: np.ndarray
    levels: np.ndarray
    lengths: np.ndarray

    @property
    def num_worlds(self) -> int:
        """Number of worlds N."""
        return len(self.objects)


def _queues(schedule, objects: list[str], num_envs: int) -> WorldQueues:
    by_object = {ob: [i for i, e in enumerate(schedule) if e.object_id == ob] for ob in objects}
    base, extra = divmod(num_envs, len(objects))
    world_objects: list[str] = []
    queues: list[tuple[int, ...]] = []
    for j, ob in enumerate(objects):
        eps = by_object[ob]
        # the object's episodes, ordered index-major so that every level progresses in every world
        eps = sorted(eps, key=lambda i: (schedule[i].episode_index, schedule[i].level))
        nw = base + (1 if j < extra else 0)
        for w in range(nw):
            world_objects.append(ob)
            queues.append(tuple(eps[w::nw]))
    q = max(len(x) for x in queues)
    keys = np.zeros((num_envs, q), np.int64)
    levels = np.zeros((num_envs, q), np.int32)
    for w, eps in enumerate(queues):
        keys[w, : len(eps)] = [schedule[i].key for i in eps]
        levels[w, : len(eps)] = [schedule[i].level for i in eps]
    lengths = np.array([len(x) for x in queues], np.int32)
    return WorldQueues(objects=tuple(world_objects), episodes=tuple(queues), keys=keys, levels=levels, lengths=lengths)


def plan_rounds(schedule: Sequence[ScheduledEpisode], num_envs: int) -> list[WorldQueues]:
    """Deal a schedule's episodes to tasks of ``num_envs`` worlds, one object per world.

    The objects (in schedule order) go in rounds of at most ``num_envs``; within a round the worlds are shared
    out as evenly as possible between its objects (the first ``num_envs % objects`` get one more), and each
    object's episodes are dealt round-robin over its worlds. Every scheduled episode lands in exactly one queue.

    Args:
        schedule: The episodes (:func:`make_schedule`).
        num_envs: Worlds per task (>= 1).

    Returns:
        One :class:`WorldQueues` per round.

    Raises:
        ValueError: If ``num_envs < 1`` or the schedule is empty.
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if not schedule:
        raise ValueError("empty schedule")
    objects = list(dict.fromkeys(e.object_id for e in schedule))
    return [_queues(schedule, objects[i : i + num_envs], num_envs) for i in range(0, len(objects), num_envs)]


def objects_config_for(world_objects: Sequence[str], seed: int) -> tuple[str, ...]:
    """The ``objects`` tuple to give a task of ``len(world_objects)`` worlds (``world_offset`` 0) so that world
    ``w`` holds ``world_objects[w]``.

    :class:`~dqwarp.world.World` deals a tuple of ids to its worlds through a permutation drawn from the seed
    (``_object_assignment``: world ``w`` gets ``ids[perm[w]]``, ``perm = default_rng(seed).permutation(len(ids))``);
    this returns the tuple whose permuted order is ``world_objects``. The task checks the result after building
    its world (:class:`~dqwarp.tasks.dqbench.BenchTask` with a ``schedule``).
    """
    n = len(world_objects)
    perm = np.random.default_rng(seed).permutation(n)
    ids = [""] * n
    for w in range(n):
        ids[perm[w]] = world_objects[w]
    return tuple(ids)
