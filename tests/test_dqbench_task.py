"""The DQ-Bench task as a VecEnv: observation groups, the EE goal frame, grasp re-posing, partial resets."""

import dataclasses

import numpy as np
import pytest
import torch
import warp as wp

from dqwarp.grasps import load_grasp_bank, quat_xyzw_to_matrix, repose_grasps
from dqwarp.kernels import dqbench as kb
from dqwarp.tasks.dqbench import EPISODE_FIELDS, HL_REWARD_TERMS, BenchTask, make_bench_cfg

N = 2


@pytest.fixture(scope="module")
def task():
    return BenchTask(make_bench_cfg(num_envs=N, levels=(0, 1), seed=3))


def _yaw_frame(root, offset):
    x, y, z, w = root[3:7]
    fwd = quat_xyzw_to_matrix(np.array([x, y, z, w])) @ np.array([1.0, 0.0, 0.0])
    yaw = np.arctan2(fwd[1], fwd[0])
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    origin = root[:3] + quat_xyzw_to_matrix(np.array([x, y, z, w])) @ offset
    return origin, rot


def test_groups_shapes_and_finite(task):
    obs = task.get_observations()
    assert obs["teacher"].shape == (N, kb.TEACHER_DIM)
    assert obs["proprio"].shape == (N, kb.PROPRIO_DIM)
    assert obs["grasps"].shape == (N, task.num_grasps * kb.GRASP_FEATURES)
    assert obs["object_feature"].shape == (N, task.cfg.object_feature_dim)
    for _ in range(2):
        obs, rew, dones, extras = task.step(torch.zeros(N, task.num_actions))
    assert rew.shape == (N,) and dones.shape == (N,) and extras["time_outs"].shape == (N,)
    for v in obs.values():
        assert torch.isfinite(v).all()
    # the teacher group ends with the proprioception block
    torch.testing.assert_close(obs["teacher"][:, 19:], obs["proprio"])
    assert task.last_episode.shape == (N, len(EPISODE_FIELDS))


def test_returned_observations_survive_the_next_step(task):
    obs = task.get_observations()
    before = obs.clone()
    out, *_ = task.step(torch.zeros(N, task.num_actions))
    for k in obs.keys():
        assert torch.equal(obs[k], before[k]) and torch.equal(out[k], task.obs[k]), k
    assert not torch.equal(out["proprio"], before["proprio"])


def test_goal_frame_and_grasps_match_numpy(task):
    walk = torch.zeros(N, task.num_actions)
    walk[:, 7] = 0.3  # walking: the world goal follows the trunk every low-level step
    task.step(walk)
    w = task.world
    offset = np.array([0.3, 0.0, 0.09])
    t = task.obs["teacher"].numpy()
    g = task.obs["grasps"].numpy().reshape(N, task.num_grasps, kb.GRASP_FEATURES)
    _, gpos, _ = task.low.command_arrays
    for i in range(N):
        origin, rot = _yaw_frame(w.root_pose[i].numpy(), offset)
        obj = w.object_pose[i].numpy()
        np.testing.assert_allclose(t[i, 0:3], rot.T @ (obj[:3] - origin), atol=1e-4)
        # world EE goal = goal frame x goal (written before the last low-level step, base moved since: loose)
        goal_local = t[i, 26:29]
        np.testing.assert_allclose(gpos.numpy()[i], origin + rot @ goal_local, atol=0.03)
        bank = task._grasp_poses.numpy()[i]
        pw, qw = repose_grasps(bank[:, :3], bank[:, 3:], obj[:3], obj[3:])
        np.testing.assert_allclose(g[i, :, 0:3], (pw - origin) @ rot, atol=1e-4)
        ax = np.einsum("kij,j->ki", quat_xyzw_to_matrix(qw), [1.0, 0.0, 0.0])
        np.testing.assert_allclose(g[i, :, 3:6], ax @ rot, atol=1e-4)
        # the width of each grasp (the bank's contact separation) does not depend on the pose
        bank_w = load_grasp_bank(task.object_ids[i]).widths
        np.testing.assert_allclose(g[i, :, 10], bank_w[np.arange(task.num_grasps) % len(bank_w)], atol=1e-6)


def test_object_feature_holds_each_worlds_stored_feature(task):
    from dqwarp.models.pointnet import load_object_features

    _, features = load_object_features(task.object_ids)
    assert (features > 0).any(axis=1).all()  # real features, not the former zero slot
    np.testing.assert_array_equal(task.get_observations()["object_feature"].numpy(), features)
    task.step(torch.zeros(N, task.num_actions))
    task.reset(task._all)
    np.testing.assert_array_equal(task.get_observations()["object_feature"].numpy(), features)


def test_config_rejects_a_feature_width_other_than_the_stored_one():
    with pytest.raises(ValueError, match="object_feature_dim"):
        make_bench_cfg(object_feature_dim=512)


def test_step_returns_the_high_level_reward_and_logs_its_terms(task):
    _, rew, _, extras = task.step(torch.zeros(N, task.num_actions))
    terms = task.reward_terms_t
    assert terms.shape == (N, len(HL_REWARD_TERMS)) and task.reward_names == tuple(n for n, _ in HL_REWARD_TERMS)
    torch.testing.assert_close(rew, terms.sum(1))
    assert (terms != 0).any(1).all()  # not the former zero reward
    assert (terms[:, task.reward_names.index("base_orn")] > 0).all()  # the robots face the platform ahead
    for k, name in enumerate(task.reward_names):
        torch.testing.assert_close(extras["log"][f"reward/{name}"], terms[:, k].mean())


def test_a_turn_beyond_the_yaw_limit_ends_the_episode(task):
    saved = task.cfg
    task.cfg = dataclasses.replace(saved, yaw_limit_deg=2.0)  # the turn of a step or two
    try:
        turn = torch.zeros(N, task.num_actions)
        turn[:, 8] = 0.6  # the largest yaw rate [rad/s]: about 5 deg per high-level step
        ended = torch.zeros(N, dtype=torch.bool)
        for _ in range(4):
            _, _, dones, extras = task.step(turn)
            if extras["log"]["bench/yaw_limit"] > 0:
                ended |= dones & ~task.time_outs_t
        assert ended.any()
    finally:
        task.cfg = saved


def test_random_episode_lengths_reach_the_step_counter(task):
    task.episode_length_buf = torch.full((N,), task.max_episode_length - 1)  # what rsl-rl's random init does
    assert (task.episode_length_buf == task.max_episode_length - 1).all()
    _, _, dones, extras = task.step(torch.zeros(N, task.num_actions))
    assert dones.all() and extras["time_outs"].all()


def test_partial_reset_leaves_other_worlds_untouched(task):
    for _ in range(2):
        task.step(torch.zeros(N, task.num_actions))
    before = task.world.root_pose.clone()
    counts = task.counts_t.clone()
    mask = wp.array(np.array([False, True]), dtype=wp.bool, device=task.device_wp)
    task.reset(mask)
    torch.testing.assert_close(task.world.root_pose[0], before[0])
    assert torch.equal(task.counts_t[0], counts[0])
    assert task.counts_t[1, kb.C_STEP] == 0 and task.counts_t[1, kb.C_SUCCESS_STEP] == -1
    assert not torch.equal(task.world.root_pose[1], before[1])


def test_config_rejects_bad_levels():
    with pytest.raises(ValueError, match="levels"):
        make_bench_cfg(levels=(5,))


@pytest.mark.parametrize("angle", [-1.6, 0.0, 0.3])
def test_config_rejects_a_gripper_opening_outside_the_joint_range(angle):
    with pytest.raises(ValueError, match="gripper_open"):
        make_bench_cfg(gripper_open=angle)


def test_object_and_platform_keep_the_originals_friction(task):
    """The LLP's per-world friction randomisation writes the robot's and the ground's shapes only; the platform
    and the object keep the original's 2.0 (ANCHORS.md 1.2)."""
    m = task.world.model
    mu = m.shape_material_mu.numpy()
    body = m.shape_body.numpy()
    labels = list(m.body_label)
    kinds = {"platform": [], "object": [], "robot": []}
    for s, b in enumerate(body):
        if b < 0:
            continue
        name = labels[b].rsplit("/", 1)[-1]
        kind = "platform" if name == "platform" else "object" if name.startswith("object_") else "robot"
        kinds[kind].append(mu[s])
    assert kinds["platform"] and kinds["object"] and kinds["robot"]
    np.testing.assert_allclose(kinds["platform"], task.world.cfg.platform_friction)
    np.testing.assert_allclose(kinds["object"], task.low.cfg.object_friction)
    assert task.low.cfg.object_friction == 2.0
    lo, hi = task.low.cfg.friction_range
    assert lo <= min(kinds["robot"]) and max(kinds["robot"]) <= hi


def test_the_solver_keeps_the_benchmarks_row_budget(task):
    """The benchmark's worlds get its own constraint-row budget (a grasp needs more rows than walking; rows beyond
    it are dropped), and the solver has it."""
    from dqwarp.tasks.dqbench import BenchConfig
    from dqwarp.tasks.locomotion import LocomotionConfig

    assert BenchConfig().low.njmax > LocomotionConfig().njmax
    assert task.low.cfg.njmax == BenchConfig().low.njmax
    assert task.world.solver.mjw_data.njmax == BenchConfig().low.njmax


def test_the_benchmark_takes_the_llps_leg_settings_but_keeps_its_own(tmp_path):
    """From the LLP checkpoint's config.json: leg fields yes; IK, gripper, contact model, object friction, row
    budget and the evaluation's own fields (worlds, seed) no."""
    import json

    from dqwarp.tasks.dqbench import llp_task_fields

    task_cfg = {
        "leg_kp": 123.0,
        "action_scale": [0.1, 0.2, 0.3],
        "njmax": 64,
        "ik_damping": 0.9,
        "gripper_kp": 99.0,
        "contact_cone": "pyramidal",
        "object_friction": 0.1,
        "num_envs": 7,
        "seed": 5,
    }
    (tmp_path / "config.json").write_text(json.dumps({"task": task_cfg}))
    got = llp_task_fields(tmp_path / "model_1.pt")
    assert got == {"leg_kp": 123.0, "action_scale": (0.1, 0.2, 0.3)}


def test_the_llp_sees_one_history_frame_per_control_step(task):
    """Each low-level step the LLP's history holds, one slot back, the frame it acted on the step before (the
    task refreshes the newest frame with its commands and goal, and pushes only on a control step). Pushing on
    the refresh as well fed the LLP every frame twice, and it barely turned (docs/log/dqbench.md, 2026-12-14)."""
    from dqwarp.kernels import locomotion as kl

    seen = []
    llp = task.llp

    def spy(obs):
        seen.append((obs["policy"].clone(), obs["history"].view(N, -1, kl.PROPRIO_DIM).clone()))
        return llp(obs)

    task.llp = spy
    try:
        act = torch.zeros(N, task.num_actions)
        act[:, 7] = 0.4  # walking, so that consecutive frames differ
        for _ in range(2):
            task.step(act)
    finally:
        task.llp = llp
    assert len(seen) >= 14
    for (frame, _), (_, history) in zip(seen[:-1], seen[1:], strict=True):
        assert torch.equal(history[:, -2], frame)
    for frame, history in seen:
        assert torch.equal(history[:, -1], frame)
        assert not torch.equal(history[:, -1], history[:, -2])


def test_the_open_gripper_goes_to_the_configured_angle():
    task = BenchTask(make_bench_cfg(num_envs=1, levels=(0,), seed=1, gripper_open=-1.0))
    act = torch.zeros(1, kb.N_HL_ACTIONS)
    act[:, 6] = 1.0  # open
    for _ in range(6):
        obs, *_ = task.step(act)
    target = task.world.control.joint_target_q.numpy()[task._gripper_coord]
    assert target == pytest.approx(-1.0)
    assert float(obs["teacher"][0, kb.T_GRIPPER_Q]) == pytest.approx(-1.0, abs=0.1)


def _stacked(images: np.ndarray, frame: int) -> np.ndarray:
    """Frame ``frame`` (0 oldest .. 2 newest) of a (N, 12, H, W) stack in the layout of a full frame (N, 4, H, W):
    base mask, base depth, wrist mask, wrist depth."""
    return np.concatenate([images[:, (v * 3 + frame) * 2 : (v * 3 + frame) * 2 + 2] for v in range(2)], axis=1)


def test_images_are_rendered_the_delay_before_the_step_ends_and_reset_at_once():
    """The newest stacked frame is the scene ``image_delay_steps`` low-level steps before the step ended (not its
    end), the older ones those of the previous steps; a reset world's three frames all show its new episode."""
    task = BenchTask(make_bench_cfg(num_envs=2, levels=(1,), seed=5, render=True, image_delay_steps=(3, 2)))
    r = task.renderer
    r.render_full()
    start = _stacked(task.obs["images"].numpy(), 0)
    for j in range(3):
        np.testing.assert_array_equal(_stacked(task.obs["images"].numpy(), j), r.frame.numpy())
    assert start[:, [0, 2]].sum() > 0, "the object is in view"
    frames = []

    def grab():
        r.render_full()
        frames.append(r.frame.numpy().copy())

    task.on_low_step = grab
    walk = torch.zeros(2, task.num_actions)
    walk[:, 7] = 0.4
    newest, differs = [], 0
    for k in range(3):
        frames.clear()
        n_ll, d = task.cfg.ll_steps[k % 2], task.cfg.image_delay_steps[k % 2]
        obs, _, dones, _ = task.step(walk)
        assert not dones.any()
        assert len(frames) == n_ll
        images = obs["images"].numpy()
        np.testing.assert_array_equal(_stacked(images, 2), frames[n_ll - 1 - d])
        newest.append(frames[n_ll - 1 - d])
        differs += not np.array_equal(frames[n_ll - 1 - d], frames[-1])
        if k >= 1:
            np.testing.assert_array_equal(_stacked(images, 1), newest[k - 1])
    assert differs >= 2, "the moving platform changes the images within a step"
    task.on_low_step = None
    task.reset(wp.array([True, False], dtype=wp.bool))
    r.render_full()
    images = task.obs["images"].numpy()
    for j in range(3):
        np.testing.assert_array_equal(_stacked(images, j)[0], r.frame.numpy()[0])
    np.testing.assert_array_equal(_stacked(images, 2)[1], newest[-1][1])


def test_config_rejects_an_image_delay_beyond_the_step():
    with pytest.raises(ValueError, match="image_delay_steps"):
        make_bench_cfg(image_delay_steps=(7,))
    with pytest.raises(ValueError, match="image_delay_steps"):
        make_bench_cfg(image_delay_steps=())
