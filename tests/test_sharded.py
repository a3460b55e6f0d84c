"""ShardedTask: the low-level task over worker processes.

Parity with one process (same seed, same actions: the same worlds, to the bit), failure reporting (a killed or
raising worker names itself in the parent) and shutdown (no worker outlives close()). Small world counts: each
worker builds its own task, which costs a few seconds with warm kernel caches.
"""

import dataclasses
import os
import signal
import time
import types

import numpy as np
import pytest
import torch

from dqwarp.sharded import ShardedTask, WorkerError, resolve_workers, shard_sizes
from dqwarp.tasks.locomotion import LocomotionTask, make_locomotion_cfg

N = 4
STEPS = 10
# pushes every 5 steps, so that the 10 compared steps include two of them
CFG = make_locomotion_cfg(num_envs=N, seed=3, push_interval_s=0.1)
# episode lengths that time out worlds 1 and 3 inside the rollout (resets, new terrain and commands)
START_LEN = torch.tensor([0, 495, 3, 497], dtype=torch.int32)


def _alive(pid: int) -> bool:
    return os.path.exists(f"/proc/{pid}")


def _rollout(task) -> list[dict[str, torch.Tensor]]:
    gen = torch.Generator().manual_seed(7)
    task.episode_length_buf = START_LEN.clone()  # as rsl-rl does: assign a new tensor
    frames = [{k: v.clone() for k, v in task.get_observations().items()}]
    for _ in range(STEPS):
        actions = torch.randn(N, task.num_actions, generator=gen)
        obs, rew, dones, extras = task.step(actions)
        frame = {k: v.clone() for k, v in obs.items()}
        frame.update(
            rewards=rew.clone(),
            dones=dones.clone(),
            time_outs=extras["time_outs"].clone(),
            episode_length=task.episode_length_buf.clone(),
            log=torch.stack([extras["log"][f"reward/{nm}"] for nm in task.reward_names]),
        )
        frames.append(frame)
    return frames


@pytest.fixture(scope="module")
def sharded():
    task = ShardedTask(CFG, workers=2)
    yield task
    task.close()


def test_shard_sizes_and_workers():
    assert shard_sizes(5, 2) == [3, 2]
    assert shard_sizes(4, 4) == [1, 1, 1, 1]
    with pytest.raises(ValueError):
        shard_sizes(2, 3)
    assert resolve_workers(0) >= 1 and resolve_workers(3) == 3
    with pytest.raises(ValueError):
        resolve_workers(-1)


def test_train_cli_workers_flag():
    from dqwarp.train import _parser

    assert _parser().parse_args([]).workers == 1  # the single-process task stays the default
    assert resolve_workers(_parser().parse_args(["--workers", "0"]).workers) == len(os.sched_getaffinity(0))


def test_push_depends_on_the_global_world_index_only():
    """The push kick of world g is the same whether it sits in a task of 4 worlds or in a shard of 2."""

    def kicks(offset, n, counter):
        fake = types.SimpleNamespace(
            cfg=make_locomotion_cfg(num_envs=n, world_offset=offset, seed=5),
            num_envs=n,
            common_step_counter=counter,
            _push_steps=400,
            _qd_t=torch.zeros(n, 25),
        )
        LocomotionTask._push(fake)
        return fake._qd_t[:, :2]

    full = kicks(0, 4, 400)
    torch.testing.assert_close(kicks(2, 2, 400), full[2:], rtol=0, atol=0)
    assert full.abs().max() <= CFG.push_vel and full.abs().min() > 0
    assert not torch.equal(kicks(0, 4, 800), full)  # a new kick at every push
    assert not torch.equal(full[0], full[1])


def test_object_assignment_uses_the_global_world_index(monkeypatch):
    import dqwarp.objects
    from dqwarp.world import _object_assignment, make_world_cfg

    fake = [types.SimpleNamespace(ycb_id=f"obj{i}") for i in range(4)]  # no object manifest needed
    monkeypatch.setattr(dqwarp.objects, "select_objects", lambda split: fake)
    full = [o.ycb_id for o in _object_assignment(make_world_cfg(num_worlds=6, seed=2))]
    part = [o.ycb_id for o in _object_assignment(make_world_cfg(num_worlds=3, seed=2, world_offset=3))]
    assert part == full[3:]


def test_sharded_matches_one_process(sharded):
    """2 workers x 2 worlds against 1 process x 4 worlds: the same seed and actions give the same worlds, exactly."""
    assert sharded.num_envs == N and sharded.shards == ((0, 2), (2, 2))
    assert sharded.max_episode_length == 500 and sharded.num_actions == 12
    got = _rollout(sharded)
    ref_task = LocomotionTask(CFG)
    # the shard of worlds [2, 4) draws the same streams as worlds 2 and 3 of the whole (a direct look, in-process)
    shard = LocomotionTask(dataclasses.replace(CFG, num_envs=2, world_offset=2))
    for name in ("_rng", "_priv_params", "_motor", "_commands", "_ee_goal_pos"):
        np.testing.assert_array_equal(getattr(shard, name).numpy(), getattr(ref_task, name).numpy()[2:], err_msg=name)
    np.testing.assert_array_equal(shard.world.terrain.heights.numpy(), ref_task.world.terrain.heights.numpy()[2:])
    np.testing.assert_array_equal(shard.world.terrain.rng_state.numpy(), ref_task.world.terrain.rng_state.numpy()[2:])
    del shard
    want = _rollout(ref_task)
    for world in (1, 3):  # time-outs (and so resets, new terrain and commands) were exercised
        assert any(f["time_outs"][world] for f in want[1:])
    for t, (g, w) in enumerate(zip(got, want, strict=True)):
        assert g.keys() == w.keys()
        for k in w:
            assert g[k].dtype == w[k].dtype and g[k].shape == w[k].shape, (t, k)
            # bitwise: every world's physics, RNG streams and reward are independent of the other worlds
            torch.testing.assert_close(g[k], w[k], rtol=0, atol=0, msg=lambda m, t=t, k=k: f"step {t}, {k}: {m}")
    assert sharded.extras["time_outs"] is sharded.time_outs_t  # the same shared tensor every step
    # what it hands out is a snapshot of the shared buffers that the next step leaves alone (rsl-rl keeps it)
    obs = sharded.get_observations()
    before = obs.clone()
    out, *_ = sharded.step(torch.zeros(N, sharded.num_actions))
    for k in obs.keys():
        assert torch.equal(obs[k], before[k]) and torch.equal(out[k], sharded.obs[k]), k


def test_close_reaps_every_worker(sharded):
    pids = sharded.worker_pids
    assert len(pids) == 2 and all(_alive(p) for p in pids)
    sharded.close()
    assert sharded.worker_pids == ()
    assert not any(_alive(p) for p in pids)
    with pytest.raises(RuntimeError, match="closed"):
        sharded.step(torch.zeros(N, 12))
    sharded.close()  # idempotent


def test_killed_worker_is_reported_and_the_others_reaped():
    zeros = torch.zeros(2, 12)
    with ShardedTask(make_locomotion_cfg(num_envs=2, seed=0), workers=2, step_timeout_s=30) as task:
        pids = task.worker_pids
        task.step(zeros)
        os.kill(pids[1], signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(WorkerError, match=r"worker 1 .*worlds \[1, 2\).*SIGKILL") as err:
            task.step(zeros)
        assert time.monotonic() - t0 < 30
        assert err.value.rank == 1 and err.value.exitcode == -signal.SIGKILL and err.value.pid == pids[1]
        assert task.worker_pids == ()  # the failure shut the other worker down
        assert not any(_alive(p) for p in pids)
        with pytest.raises(RuntimeError, match="worker failure"):
            task.step(zeros)


def test_raising_worker_sends_its_traceback():
    zeros = torch.zeros(2, 12)
    task = ShardedTask(make_locomotion_cfg(num_envs=2, seed=0), workers=2, fault_injection=(0, 1))
    pids = task.worker_pids
    task.step(zeros)
    with pytest.raises(WorkerError, match="worker 0 ") as err:
        task.step(zeros)
    assert "fault injected into worker 0 at step 1" in str(err.value)
    assert "Traceback" in err.value.worker_traceback and err.value.exitcode == 1
    assert not any(_alive(p) for p in pids)
    task.close()
