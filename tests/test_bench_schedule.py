"""The fixed episode schedule: balanced pairs, every episode in one queue, and the same episodes (initial states,
trajectories, records) whatever the number of worlds."""

import numpy as np
import pytest
import torch

from dqwarp.schedule import episode_key, make_schedule, objects_config_for, plan_rounds

OBJECTS = ("055_baseball", "003_cracker_box")


def test_schedule_balances_every_level_object_pair():
    s = make_schedule(seed=100, split="seen", levels=(1, 3), objects=("a", "b", "c"), episodes_per_object=4)
    pairs = {}
    for e in s:
        pairs.setdefault((e.level, e.object_id), []).append(e.episode_index)
    assert sorted(pairs) == [(lv, ob) for lv in (1, 3) for ob in "abc"]
    assert all(sorted(v) == [0, 1, 2, 3] for v in pairs.values())
    keys = [e.key for e in s]
    assert len(set(keys)) == len(keys) and min(keys) >= 1 and max(keys) < 2**31
    # a key is the episode's identity, not its position: the same with other levels or objects around it
    other = make_schedule(seed=100, split="seen", levels=(3,), objects=("c",), episodes_per_object=2)
    assert [e.key for e in other] == [episode_key(100, "seen", 3, "c", k) for k in range(2)]
    assert other[1].key == next(e.key for e in s if (e.level, e.object_id, e.episode_index) == (3, "c", 1))
    assert episode_key(101, "seen", 3, "c", 1) != other[1].key
    with pytest.raises(ValueError):
        make_schedule(seed=0, split="seen", levels=(1, 1), objects=("a",), episodes_per_object=1)


@pytest.mark.parametrize("num_envs", [1, 2, 3, 5, 7, 16])
def test_rounds_hold_every_episode_once_one_object_per_world(num_envs):
    s = make_schedule(seed=100, split="seen", levels=(1, 2), objects=tuple("abcde"), episodes_per_object=3)
    rounds = plan_rounds(s, num_envs)
    seen = []
    for q in rounds:
        assert q.num_worlds == num_envs and q.keys.shape[0] == num_envs
        for w, eps in enumerate(q.episodes):
            assert all(s[i].object_id == q.objects[w] for i in eps)
            assert q.lengths[w] == len(eps)
            assert list(q.keys[w, : len(eps)]) == [s[i].key for i in eps]
            assert list(q.levels[w, : len(eps)]) == [s[i].level for i in eps]
            seen += eps
        # worlds are shared out evenly between the round's objects
        counts = [q.objects.count(o) for o in dict.fromkeys(q.objects)]
        assert max(counts) - min(counts) <= 1
    assert sorted(seen) == list(range(len(s)))
    assert len(rounds) == -(-5 // num_envs)


def test_objects_config_puts_each_object_in_its_world():
    from dqwarp.world import WorldConfig, _object_assignment

    want = ("055_baseball", "003_cracker_box", "055_baseball", "011_banana", "003_cracker_box")
    ids = objects_config_for(want, seed=7)
    got = [o.ycb_id for o in _object_assignment(WorldConfig(num_worlds=5, seed=7, objects=ids))]
    assert tuple(got) == want


def _run(num_envs: int, max_steps: int):
    """Run the tiny schedule with the scripted expert; per scheduled episode, the teacher observation of every one
    of its steps (the reset's included) and its result row."""
    from dqwarp.policies.scripted import ScriptedExpert
    from dqwarp.tasks.dqbench import BenchTask, make_bench_cfg

    s = make_schedule(seed=100, split="seen", levels=(1,), objects=OBJECTS, episodes_per_object=2)
    traces, results = {}, {}
    for q in plan_rounds(s, num_envs):
        cfg = make_bench_cfg(
            num_envs=num_envs, seed=100, objects=objects_config_for(q.objects, 100), max_steps=max_steps
        )
        task = BenchTask(cfg, schedule=q)
        expert = ScriptedExpert(task.num_envs, task.num_grasps)
        obs = task.get_observations()
        for _ in range(3 * max_steps + 4):
            slot = task.episode_slot_t.clone()
            step = task.counts_t[:, 0].clone()
            for w in range(num_envs):
                if slot[w] >= 0:
                    traces[(q.episodes[w][slot[w]], int(step[w]))] = obs["teacher"][w].clone()
            with torch.inference_mode():
                obs, _, dones, _ = task.step(expert(obs))
            expert.reset(dones)
            for w in torch.nonzero(dones).flatten().tolist():
                if task.last_episode_slot[w] >= 0:
                    results[q.episodes[w][task.last_episode_slot[w]]] = task.last_episode[w].tolist()
    return s, traces, results


def test_the_same_episodes_whatever_the_number_of_worlds():
    """2 objects x 1 level x 2 episodes on 2, 4 and 8 worlds: every scheduled episode ends and is counted once,
    starts from the same state and, on 4 and 8 worlds (where it runs on other worlds), follows the same trajectory
    bit for bit: the physics and the expert are per world. On fewer than 4 rows torch's matrix products round
    differently (gemv against gemm), so the LLP's actions, and from there the trajectories, differ at float
    rounding (1e-6 after one step): 2 worlds are held to equal records and equal initial states. 5 steps per
    episode: odd, so worlds wait a step for the 7/8 low-level-step cycle."""
    runs = {n: _run(n, max_steps=5) for n in (2, 4, 8)}
    s, traces, results = runs[8]
    assert sorted(results) == list(range(len(s))) and all(r[-1] == 5 for r in results.values())
    assert len(traces) == len(s) * 5
    starts = np.stack([traces[(i, 0)].numpy() for i in range(len(s))])
    # different episodes of the same pair start differently (platform height, spawn noise)
    assert np.abs(starts[0] - starts[1]).max() > 1e-3
    for n in (2, 4):
        _, tr, res = runs[n]
        assert res == results, n
        assert sorted(tr) == sorted(traces), n
        for k, v in traces.items():
            if n == 4 or k[1] == 0:
                assert torch.equal(tr[k], v), f"{n} worlds, episode {k}"
