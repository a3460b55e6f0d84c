"""The low-level task as an rsl-rl VecEnv: shapes, finiteness, partial resets, no allocation, training smoke."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import warp as wp

from dqwarp.kernels import locomotion as kl
from dqwarp.tasks.locomotion import LOCO_REWARD_TERMS, LocomotionTask, make_locomotion_cfg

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
    assert set(extras["log"]) == {f"reward/{name}" for name in task.reward_names} | {"curriculum/terrain_level"}
    for v in obs.values():
        assert torch.isfinite(v).all()


def test_returned_observations_survive_the_next_step(task):
    """rsl-rl keeps the TensorDict given to act() and copies it after step(): step() must not overwrite it."""
    obs = task.get_observations()
    before = obs.clone()
    for k in obs.keys():
        assert torch.equal(obs[k], task.obs[k])  # a copy of the working buffers
    out, *_ = task.step(torch.rand(N, task.num_actions) - 0.5)
    assert out is not obs
    for k in obs.keys():
        assert torch.equal(obs[k], before[k]), k
        assert torch.equal(out[k], task.obs[k]), k
    assert not torch.equal(out["policy"], before["policy"])


def test_ppo_stores_the_observations_its_actions_were_drawn_from(task):
    """Through rsl-rl's own PPO.act / process_env_step: storage slot t holds the observations of step t."""
    from rsl_rl.runners import OnPolicyRunner

    from dqwarp.policies.llp import llp_train_cfg

    runner = OnPolicyRunner(task, llp_train_cfg(num_steps_per_env=3, save_interval=10), log_dir=None, device="cpu")
    alg = runner.alg
    obs = task.get_observations()
    seen = []
    with torch.inference_mode():
        for _ in range(3):
            seen.append(obs.clone())
            actions = alg.act(obs)
            obs, rew, dones, extras = task.step(actions)
            alg.process_env_step(obs, rew, dones, extras)
    for t, expect in enumerate(seen):
        for k in ("policy", "history", "privileged"):
            assert torch.equal(alg.storage.observations[t][k], expect[k]), (t, k)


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
    # the public reset refreshes the observations: the reset world's history restarts, no other world's moves
    task.reset(mask)
    assert torch.equal(task.obs["history"][[0, 2, 3]], hist_before[[0, 2, 3]])
    frames = task.obs["history"][1].view(task.cfg.history_len, -1)
    assert torch.equal(frames, task.obs["policy"][1].expand_as(frames))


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
    first = [
        *cmd,
        *("--seed", "3", "--set", "stand_prob=0.5", "--symmetry", "augment", "--weight", "track_yaw=0.75"),
        *("--ppo", "desired_kl=0.02"),
    ]
    r = subprocess.run(first, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert (run / "config.json").is_file() and (run / "model_2.pt").is_file()
    assert "Mean symmetry loss" in r.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode != 0 and "--resume" in again.stderr + again.stdout
    # a bare --resume continues with the run's own task config and symmetry; --set still overrides a field
    # (--ppo: the run keeps its desired_kl; a learning_rate given with --resume replaces the optimizer's)
    r = subprocess.run(
        [*cmd, "--resume", "--iterations", "5", "--set", "push_vel=0.25"]
        + ["--ppo", "learning_rate=3e-5", "--ppo", "schedule=fixed"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    saved = json.loads((run / "config.json").read_text())
    assert saved["task"]["stand_prob"] == 0.5 and saved["task"]["push_vel"] == 0.25
    assert saved["task"]["seed"] == 3 and saved["task"]["num_envs"] == 8
    assert saved["symmetry"] == "augment" and saved["train"]["algorithm"]["symmetry_cfg"]["use_data_augmentation"]
    weights = dict(saved["task"]["reward_terms"])
    assert weights["track_yaw"] == 0.75 and weights["track_lin_vel"] == dict(LOCO_REWARD_TERMS)["track_lin_vel"]
    assert len(saved["commands"]) == 2 and "--resume" in saved["commands"][1]
    assert "resumed from" in r.stdout and (run / "model_4.pt").is_file()  # iterations 3 and 4
    ckpt = torch.load(run / "model_4.pt", weights_only=False)
    assert ckpt["iter"] == 4
    algorithm = saved["train"]["algorithm"]
    assert saved["ppo"] == {"desired_kl": 0.02, "learning_rate": 3e-5, "schedule": "fixed"}
    assert algorithm["desired_kl"] == 0.02 and algorithm["schedule"] == "fixed"
    first = torch.load(run / "model_2.pt", weights_only=False)["optimizer_state_dict"]["param_groups"][0]["lr"]
    assert first != 3e-5  # (the first run's adaptive rate, which the resume replaced)
    assert ckpt["optimizer_state_dict"]["param_groups"][0]["lr"] == 3e-5


def test_ppo_overrides_parse_and_refuse_bad_input():
    from dqwarp.policies.llp import llp_train_cfg
    from dqwarp.train import ppo_overrides

    out = ppo_overrides(["desired_kl=0.02", "schedule=fixed", "num_mini_batches=8", "entropy_coef=0"])
    assert out == {"desired_kl": 0.02, "schedule": "fixed", "num_mini_batches": 8, "entropy_coef": 0.0}
    assert set(out) <= set(llp_train_cfg(24, 50)["algorithm"])
    for bad, message in (
        ("nope=1", "key one of"),
        ("desired_kl", "key=value"),
        ("schedule=linear", "'adaptive' or 'fixed'"),
        ("learning_rate=fast", "not a number"),
        ("num_mini_batches=2.5", "whole number"),
        ("gamma=1.5", "out of range"),
        ("learning_rate=0", "out of range"),
        ("learning_rate=nan", "finite"),
        ("num_mini_batches=inf", "finite"),
    ):
        with pytest.raises(SystemExit, match=message):
            ppo_overrides([bad])


def test_spawn_on_the_new_terrain_feet_clear_of_it():
    """A reset draws the terrain first and spawns above its highest point under the feet: no foot sphere (radius
    0.04 m at 0.35 m below the knee) starts inside the terrain, however rough."""
    from dqwarp.kernels.terrain import sample_terrain_height_kernel

    t = LocomotionTask(make_locomotion_cfg(num_envs=N, seed=3, terrain_curriculum=False, capture=False))
    legs = ("FR", "FL", "RR", "RL")
    for _ in range(3):
        t._reset(t._all)
        bq = t.world.state_0.body_q.numpy().reshape(N, t.world.bodies_per_world, 7)
        feet = np.zeros((N, 4, 3))
        for k, leg in enumerate(legs):
            pose = bq[:, t.world.body_index[f"{leg}_calf"]]
            for i in range(N):
                x, y, z, w = pose[i, 3:]
                u = np.array([x, y, z])
                v = np.array([0.0, 0.0, -0.35])
                feet[i, k] = pose[i, :3] + v * (2 * w * w - 1) + np.cross(u, v) * 2 * w + u * 2 * np.dot(u, v)
        ground = wp.zeros(N * 4, dtype=float)
        wp.launch(
            sample_terrain_height_kernel,
            dim=N * 4,
            inputs=[
                t._heights,
                t._half[0],
                t._half[1],
                wp.array(np.repeat(np.arange(N), 4).astype(np.int32), dtype=wp.int32),
                wp.array(feet[..., :2].reshape(-1, 2).astype(np.float32), dtype=wp.vec2),
            ],
            outputs=[ground],
        )
        clearance = feet[..., 2].reshape(-1) - 0.04 - ground.numpy()
        assert clearance.min() > 0.0, clearance
        assert clearance.max() < 0.03 + t.cfg.terrain.max_height_m + 0.02, clearance  # 3 cm over the highest bump


def test_curriculum_levels_start_low_and_are_logged():
    t = LocomotionTask(make_locomotion_cfg(num_envs=N, seed=4, capture=False, terrain_curriculum=True))
    lv = t.terrain_level_t.numpy()
    assert lv.min() >= 0 and lv.max() <= t.cfg.terrain_init_level_max
    np.testing.assert_allclose(t.world.terrain.scale.numpy(), lv / (t.cfg.terrain_levels - 1), rtol=1e-6)
    assert t._heights.numpy().max(axis=(1, 2)).max() <= t.cfg.terrain_init_level_max / 9 * 0.1 + 1e-6
    _, _, _, extras = t.step(torch.zeros(N, t.num_actions))
    assert float(extras["log"]["curriculum/terrain_level"]) == pytest.approx(lv.mean())


def test_weight_overrides_change_one_term_and_refuse_bad_input():
    from dqwarp.train import reweighted

    out = dict(reweighted(LOCO_REWARD_TERMS, ["track_yaw=1.5", "roll=-1"]))
    assert out["track_yaw"] == 1.5 and out["roll"] == -1.0
    assert {k: v for k, v in out.items() if k not in ("track_yaw", "roll")} == {
        k: v for k, v in LOCO_REWARD_TERMS if k not in ("track_yaw", "roll")
    }
    for bad, message in (("nope=1", "name one of"), ("track_yaw", "name=weight"), ("track_yaw=x", "not a number")):
        with pytest.raises(SystemExit, match=message):
            reweighted(LOCO_REWARD_TERMS, [bad])


def test_command_timers_advance_one_control_step_per_step(task):
    """The base command is held for cmd_period_s and the EE goal moves at its sampled pace: each step advances the
    timers of the worlds that did not reset by one control step (the reset inside step() advanced them again)."""
    task.step(torch.zeros(N, task.num_actions))
    timer = task._cmd_timer.numpy().copy()
    traj = task._ee_traj_t.numpy().copy()
    _, _, dones, _ = task.step(torch.zeros(N, task.num_actions))
    kept = ~dones.numpy() & (timer + task.control_dt < task.cfg.cmd_period_s)
    assert kept.any()
    np.testing.assert_allclose(task._cmd_timer.numpy()[kept], timer[kept] + task.control_dt, atol=1e-6)
    moving = kept & (task._ee_traj_t.numpy() > traj)  # (not resampled this step)
    np.testing.assert_allclose(task._ee_traj_t.numpy()[moving], traj[moving] + task.control_dt, atol=1e-6)


def test_early_speed_term_pays_only_in_each_commands_first_window(task):
    """``track_lin_vel_early`` reads the task's command timer: its logged column is non-zero on the steps whose
    base command is younger than ``early_window_s`` and zero on the others (the weights set in place for the
    test and restored)."""
    col = kl.TRACK_LIN_VEL_EARLY
    saved = task._weights.numpy().copy()
    w = saved.copy()
    w[col] = 1.0
    task._weights.assign(w)
    try:
        seen = set()
        for _ in range(int(task.cfg.cmd_period_s / task.control_dt) + 10):  # every world resamples in a period
            age = task._cmd_timer.numpy().copy()  # the age the step's reward reads
            task.step(torch.zeros(N, task.num_actions))
            term = task.reward_terms_t[:, col].numpy()
            young = age < task.cfg.early_window_s
            assert (term[young] != 0).all() and (term[~young] == 0).all()
            seen.update(young.tolist())
        assert seen == {True, False}
    finally:
        task._weights.assign(saved)
