"""The low-level task as an rsl-rl VecEnv: shapes, finiteness, partial resets, no allocation, training smoke."""

import subprocess
import sys

import numpy as np
import pytest
import torch
import warp as wp

from dqwarp.kernels import locomotion as kl
from dqwarp.tasks.locomotion import LocomotionTask, make_locomotion_cfg

N = 4


@pytest.fixture(scope="module")
def task():
    return LocomotionTask(make_locomotion_cfg(num_envs=N, seed=1))


def test_create_step_shapes_and_finite(task):
    obs = task.get_observations()
    assert obs["policy"].shape == (N, kl.PROPRIO_DIM)
    assert obs["history"].shape == (N, task.cfg.history_len * kl.PROPRIO_DIM)
    assert obs["privileged"].shape == (N, kl.PRIV_DIM)
    for _ in range(5):
        obs, rew, dones, extras = task.step(torch.zeros(N, task.num_actions))
    assert rew.shape == (N,) and dones.shape == (N,)
    assert extras["time_outs"].shape == (N,)
    assert set(extras["log"]) == {f"reward/{name}" for name in task.reward_names}
    for v in obs.values():
        assert torch.isfinite(v).all()
    assert obs is task.get_observations()  # the same views every step


def test_partial_reset_leaves_other_worlds_untouched(task):
    for _ in range(3):
        task.step(torch.zeros(N, task.num_actions))
    before = task.world.root_pose.clone()
    hist_before = task.obs["history"].clone()
    mask = wp.array(np.array([False, True, False, False]), dtype=wp.bool, device=task.device_wp)
    task._reset(mask)
    after = task.world.root_pose
    assert torch.equal(after[[0, 2, 3]], before[[0, 2, 3]])
    assert not torch.equal(after[1], before[1])
    assert task.episode_length_buf[1] == 0
    assert torch.equal(task.obs["history"][[0, 2, 3]], hist_before[[0, 2, 3]])


def test_step_allocates_nothing_after_warmup(task):
    task.step(torch.zeros(N, task.num_actions))
    report = []
    with wp.ScopedMemoryTracker("step", print=False, report_func=report.append) as tracker:
        for _ in range(3):
            task.step(torch.zeros(N, task.num_actions))
        tracker.report()
    totals = report[0].split("Total allocations:")[1].split("Peak usage:")[0]
    assert totals.strip() == "", report[0]


def test_smoke_training_through_the_runner_and_resume(tmp_path):
    run = tmp_path / "llp"
    cmd = [
        sys.executable,
        "-m",
        "dqwarp.train",
        "--stage",
        "llp",
        "--preset",
        "smoke",
        "--run-dir",
        str(run),
        "--no-progress",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert (run / "config.json").is_file() and (run / "model_2.pt").is_file()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode != 0 and "--resume" in again.stderr + again.stdout
    r = subprocess.run(cmd + ["--resume", "--iterations", "5"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "resumed from" in r.stdout
    ckpt = torch.load(run / "model_4.pt", weights_only=False)
    assert ckpt["iter"] == 4
