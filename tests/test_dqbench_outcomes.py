"""DQ-Bench episode outcomes and action decoding, on hand-built traces (kernels/dqbench.py)."""

import numpy as np
import pytest
import warp as wp

from dqwarp.kernels import dqbench as kb

GRIP_COL = 18
CLOSED_Q = 0.0
OPEN_Q = -1.5708
TOP = 0.5  # platform top [m] (platform centre 0.45, half height 0.05)
REST = 0.04  # object origin above the top when resting
PARAMS = dict(
    lift_margin=0.08,
    closed_eps=0.02,
    grip_settle_speed=0.3,
    hold_steps=5,
    attempt_radius=0.12,
    near_radius=0.3,
    far_radius=0.5,
    retreat_distance=0.1,
    fall_margin=0.015,
    max_steps=100,
)


def _frame(obj_z, ee_dist=0.02, closed=True, grip_q=-0.3, obj_x=0.0, fell=False, jaws=None, on=None, grip_v=0.0):
    """One high-level step of one world: object at (obj_x, 0, obj_z), EE ``ee_dist`` above it along z.

    ``jaws``: the object touches both jaws (default: closed, held apart, EE within 5 cm: a clamped object);
    ``on``: it touches the platform (default: within 5 mm of its resting height); ``grip_v``: gripper speed."""
    if jaws is None:
        jaws = closed and abs(grip_q - CLOSED_Q) > 0.02 and ee_dist < 0.05
    if on is None:
        on = obj_z < TOP + REST + 0.005
    return dict(
        obj=(obj_x, 0.0, obj_z),
        ee=(obj_x, 0.0, obj_z + ee_dist),
        closed=closed,
        grip_q=grip_q,
        grip_v=grip_v,
        fell=fell,
        contacts=(int(jaws), int(jaws), int(on), 0),
    )


def _run(trace, **over):
    """Feed a trace to compute_outcomes_kernel; returns (flags, counts, done per step)."""
    p = {**PARAMS, **over}
    flags = wp.zeros((1, kb.N_FLAGS), dtype=wp.int32)
    counts = wp.zeros((1, kb.N_COUNTS), dtype=wp.int32)
    mask = wp.array([True], dtype=wp.bool)
    goal = wp.zeros(1, dtype=wp.vec3)
    min_dist = wp.zeros(1, dtype=float)
    wp.launch(
        kb.reset_bench_episode_kernel,
        dim=1,
        inputs=[mask, wp.vec3(), wp.vec3()],
        outputs=[goal, goal, wp.zeros((1, kb.N_HL_ACTIONS), dtype=float), flags, counts, min_dist],
    )
    done = wp.zeros(1, dtype=wp.bool)
    dones = []
    for f in trace:
        fl = flags.numpy()
        fl[0, kb.F_CLOSED] = int(f["closed"])
        flags.assign(fl)
        pose = lambda p3: wp.array(np.array([[*p3, 0, 0, 0, 1]], np.float32), dtype=float)  # noqa: E731
        dof = np.zeros((1, 19), np.float32)
        dof[0, GRIP_COL] = f["grip_q"]
        vel = np.zeros((1, 19), np.float32)
        vel[0, GRIP_COL] = f["grip_v"]
        wp.launch(
            kb.compute_outcomes_kernel,
            dim=1,
            inputs=[
                pose(f["obj"]),
                pose((0.0, 0.0, TOP - 0.05)),
                pose(f["ee"]),
                wp.array(dof, dtype=float),
                wp.array(vel, dtype=float),
                GRIP_COL,
                CLOSED_Q,
                wp.array(np.array([f["contacts"]], np.int32), dtype=wp.int32),
                wp.array([REST], dtype=float),
                0.05,
                wp.array([f["fell"]], dtype=wp.bool),
                p["lift_margin"],
                p["closed_eps"],
                p["grip_settle_speed"],
                p["hold_steps"],
                p["attempt_radius"],
                p["near_radius"],
                p["far_radius"],
                p["retreat_distance"],
                p["fall_margin"],
                p["max_steps"],
            ],
            outputs=[flags, counts, min_dist, done],
        )
        dones.append(bool(done.numpy()[0]))
        if dones[-1]:
            break
    return flags.numpy()[0], counts.numpy()[0], dones


REST_Z = TOP + REST
LIFT_Z = REST_Z + 0.12


def _approach(n=3):
    """Open gripper coming down onto the resting object from 0.4 m away."""
    return [_frame(REST_Z, ee_dist=0.4 - 0.15 * i, closed=False, grip_q=OPEN_Q) for i in range(n)]


def test_real_grasp_succeeds_after_hold_steps_and_is_one_shot():
    trace = _approach() + [_frame(REST_Z)] * 2 + [_frame(LIFT_Z)] * 6
    flags, counts, dones = _run(trace)
    assert flags[kb.F_SUCCESS] == 1 and flags[kb.F_ONE_SHOT] == 1
    assert counts[kb.C_ATTEMPTS] == 1
    # held from step 6 (index 5) on; success declared after 5 consecutive held steps, at step 10; TSC is the
    # hold's first step, the declaration its end
    assert counts[kb.C_SUCCESS_STEP] == 6 and counts[kb.C_HOLD_END] == 10 and len(dones) == 10 and dones[-1]
    assert counts[kb.C_FIRST_LIFT] == 6
    assert flags[kb.F_DROPPED] == 0 and flags[kb.F_FELL_OFF] == 0


def test_held_for_fewer_steps_than_required_is_no_success_and_a_drop():
    trace = _approach() + [_frame(REST_Z)] + [_frame(LIFT_Z)] * 4 + [_frame(LIFT_Z, ee_dist=0.3, closed=True)] * 3
    flags, counts, dones = _run(trace)
    assert flags[kb.F_SUCCESS] == 0 and flags[kb.F_DROPPED] == 1 and not any(dones)


def test_knocked_into_the_air_is_not_a_success():
    """The object flies above the platform but is not between closed jaws (gripper open, or EE far)."""
    flags, _, _ = _run(_approach() + [_frame(LIFT_Z + 0.2, ee_dist=0.25, closed=False, grip_q=OPEN_Q)] * 8)
    assert flags[kb.F_SUCCESS] == 0
    flags, _, _ = _run(_approach() + [_frame(LIFT_Z + 0.2, ee_dist=0.2, closed=True)] * 8)
    assert flags[kb.F_SUCCESS] == 0


def test_pinned_against_the_platform_is_not_a_success():
    """Closed on the object but the object stays at its resting height (pressed, not lifted)."""
    flags, _, dones = _run(_approach() + [_frame(REST_Z + 0.01)] * 20)
    assert flags[kb.F_SUCCESS] == 0 and not any(dones)


def test_tipped_over_is_not_a_success():
    """Tipping lowers the object's origin toward the top: never above the lift margin."""
    flags, _, _ = _run(_approach() + [_frame(REST_Z - 0.02, closed=True)] * 10)
    assert flags[kb.F_SUCCESS] == 0


def test_fully_closed_gripper_holds_nothing():
    """Jaws closed to the limit (nothing between them) next to a lifted object: not in the gripper."""
    flags, _, _ = _run(_approach() + [_frame(LIFT_Z, grip_q=CLOSED_Q - 0.005)] * 8)
    assert flags[kb.F_SUCCESS] == 0


def test_object_falling_off_ends_the_episode():
    flags, _, dones = _run(_approach() + [_frame(TOP - 0.03, ee_dist=0.3, closed=False, grip_q=OPEN_Q)])
    assert flags[kb.F_FELL_OFF] == 1 and dones[-1] and flags[kb.F_SUCCESS] == 0
    # within the fall margin below the top it is still on the platform (a flat object resting low)
    flags, _, dones = _run([_frame(TOP - 0.01, ee_dist=0.3, closed=False, grip_q=OPEN_Q)])
    assert flags[kb.F_FELL_OFF] == 0 and not dones[-1]


def test_robot_fall_and_time_out_end_the_episode():
    flags, _, dones = _run(_approach() + [_frame(REST_Z, ee_dist=0.3, closed=False, grip_q=OPEN_Q, fell=True)])
    assert flags[kb.F_ROBOT_FELL] == 1 and dones[-1]
    flags, counts, dones = _run([_frame(REST_Z, ee_dist=0.3, closed=False, grip_q=OPEN_Q)] * 7, max_steps=7)
    assert flags[kb.F_TIME_OUT] == 1 and dones == [False] * 6 + [True] and counts[kb.C_STEP] == 7


def test_second_attempt_or_reapproach_is_not_one_shot():
    # close far from the object (not an attempt), open, close near (attempt 1), open, close near again (attempt 2)
    regrasp = (
        _approach()
        + [_frame(REST_Z)]
        + [_frame(REST_Z, closed=False, grip_q=OPEN_Q)]
        + [_frame(REST_Z)]
        + [_frame(LIFT_Z)] * 5
    )
    flags, counts, _ = _run(regrasp)
    assert flags[kb.F_SUCCESS] == 1 and counts[kb.C_ATTEMPTS] == 2 and flags[kb.F_ONE_SHOT] == 0
    away = (
        _approach()
        + [_frame(REST_Z, ee_dist=0.6, closed=False, grip_q=OPEN_Q)]
        + [_frame(REST_Z)]
        + [_frame(LIFT_Z)] * 5
    )
    flags, counts, _ = _run(away)
    assert flags[kb.F_SUCCESS] == 1 and counts[kb.C_ATTEMPTS] == 1 and flags[kb.F_REAPPROACH] == 1
    assert flags[kb.F_ONE_SHOT] == 0
    # a close far from the object is no attempt, but closing again is a re-adjustment (the paper's "without any
    # re-adjustment")
    far_close = [_frame(REST_Z, ee_dist=0.4, closed=True)] + _approach() + [_frame(REST_Z)] + [_frame(LIFT_Z)] * 5
    flags, counts, _ = _run(far_close)
    assert counts[kb.C_ATTEMPTS] == 1 and flags[kb.F_SUCCESS] == 1 and flags[kb.F_ONE_SHOT] == 0


def _open(ee_dist):
    return _frame(REST_Z, ee_dist=ee_dist, closed=False, grip_q=OPEN_Q)


def test_a_give_up_or_a_retreat_without_a_second_close_is_not_one_shot():
    """The EE came to 4 cm, backed off to 18 cm (another grasp: a give-up, no close, no 0.5 m re-approach), came
    back and grasped once: a success, not one-shot. Backing off 8 cm (below the retreat distance) keeps it."""
    tail = [_frame(REST_Z)] + [_frame(LIFT_Z)] * 5
    flags, counts, _ = _run(_approach() + [_open(0.04), _open(0.18), _open(0.04)] + tail)
    assert flags[kb.F_SUCCESS] == 1 and counts[kb.C_ATTEMPTS] == 1 and flags[kb.F_REAPPROACH] == 0
    assert flags[kb.F_ONE_SHOT] == 0
    flags, _, _ = _run(_approach() + [_open(0.04), _open(0.12), _open(0.04)] + tail)
    assert flags[kb.F_ONE_SHOT] == 1
    # before the EE came within the attempt radius, moving away is no retreat (the approach, the robot's sway)
    flags, _, _ = _run(_approach(2) + [_open(0.2), _open(0.3), _open(0.04)] + tail)
    assert flags[kb.F_ONE_SHOT] == 1


def test_retreat_after_the_first_close_is_not_one_shot():
    """Closed at 2 cm, the EE rose 12 cm without the object (the object stays), then came back with the jaws still
    closed and the object lifted with them: a success with one close, not one-shot."""
    trace = (
        _approach()
        + [_frame(REST_Z)]
        + [_frame(REST_Z, ee_dist=0.14, grip_q=CLOSED_Q - 0.001)]
        + [_frame(REST_Z)]
        + [_frame(LIFT_Z)] * 5
    )
    flags, counts, _ = _run(trace)
    assert flags[kb.F_SUCCESS] == 1 and counts[kb.C_ATTEMPTS] == 1 and flags[kb.F_ONE_SHOT] == 0


def test_held_needs_both_jaws_a_settled_joint_and_no_support():
    """The same lifted trace fails with one jaw's contact missing, with the gripper still swinging, or with the
    object still touching the platform (a pivot) or the ground."""
    base = _approach() + [_frame(REST_Z)]
    ok, _, _ = _run(base + [_frame(LIFT_Z)] * 5)
    assert ok[kb.F_SUCCESS] == 1
    for frame in (
        dict(jaws=False),
        dict(grip_v=0.5),
        dict(on=True),
    ):
        flags, _, _ = _run(base + [_frame(LIFT_Z, **frame)] * 8)
        assert flags[kb.F_SUCCESS] == 0, frame
    one_jaw = [{**_frame(LIFT_Z), "contacts": (1, 0, 0, 0)}] * 8
    assert _run(base + one_jaw)[0][kb.F_SUCCESS] == 0
    on_ground = [{**_frame(LIFT_Z), "contacts": (1, 1, 0, 1)}] * 8
    assert _run(base + on_ground)[0][kb.F_SUCCESS] == 0


def test_decode_accumulates_clipped_increments_in_the_workspace():
    n = 4
    actions = np.array(
        [
            [0.5, -0.01, 0.0, 0.3, 0.0, -0.05, 1.0, 2.0, -3.0],
            [0.01, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0, -0.1, 0.2],  # small speeds: zeroed
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.1, 0.55],  # small vx, yaw above 0.5 (the LLP walks): kept
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.18, 0.4],  # the LLP would not walk (DQ's 0.15 / 0.35 kept it)
        ],
        np.float32,
    )
    goal = wp.array(
        np.array([[0.78, 0.0, 0.0], [0.4, 0.0, -0.58], [0.4, 0.0, 0.0], [0.4, 0.0, 0.0]], np.float32), dtype=wp.vec3
    )
    rpy = wp.zeros(n, dtype=wp.vec3)
    cmds = wp.zeros((n, 2), dtype=float)
    coords = 10
    target = wp.zeros(n * coords, dtype=float)
    flags = wp.zeros((n, kb.N_FLAGS), dtype=wp.int32)
    last = wp.zeros((n, kb.N_HL_ACTIONS), dtype=float)
    wp.launch(
        kb.decode_hl_actions_kernel,
        dim=n,
        inputs=[
            wp.array(actions, dtype=float),
            0.05,
            0.1,
            False,
            wp.vec3(0.0, -0.7, -0.6),
            wp.vec3(0.8, 0.7, 0.6),
            0.45,
            0.6,
            3,
            coords,
            OPEN_Q,
            CLOSED_Q,
        ],
        outputs=[goal, rpy, cmds, target, flags, last],
    )
    np.testing.assert_allclose(
        goal.numpy(), [[0.8, -0.01, 0.0], [0.41, 0.0, -0.6], [0.4, 0.0, 0.0], [0.4, 0.0, 0.0]], atol=1e-6
    )
    np.testing.assert_allclose(rpy.numpy()[0], [0.1, 0.0, -0.05], atol=1e-6)
    np.testing.assert_allclose(rpy.numpy()[1:], 0.0, atol=1e-6)
    np.testing.assert_allclose(cmds.numpy(), [[0.45, -0.6], [0.0, 0.0], [0.1, 0.55], [0.0, 0.0]], atol=1e-6)
    t = target.numpy().reshape(n, coords)
    assert t[0, 3] == pytest.approx(OPEN_Q) and t[1, 3] == pytest.approx(CLOSED_Q)
    assert flags.numpy()[:, kb.F_CLOSED].tolist() == [0, 1, 0, 0]
    np.testing.assert_array_equal(last.numpy(), actions)


def _rpy_matrix_np(rpy):
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _exp_np(w):
    a = np.linalg.norm(w)
    if a < 1e-12:
        return np.eye(3)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / a
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def test_decode_turns_the_goal_in_its_own_frame():
    """rot_in_goal_frame: the new rpy's rotation is R(rpy) exp(w) (numpy, w clipped per component), as the Euler
    triple nearest to the old one: continuous through the wrap and at the gimbal lock of top-down goals."""
    rng = np.random.default_rng(0)
    n = 256
    rpy0 = np.stack([rng.uniform(-4, 4, n), rng.uniform(-1.6, 1.6, n), rng.uniform(-4, 4, n)], 1)
    rpy0[:32, 1] = np.pi / 2 + rng.uniform(-1e-4, 1e-4, 32)  # at the lock
    rpy0[32:48, 1] = -np.pi / 2
    w = rng.uniform(-0.15, 0.15, (n, 3))
    w[:48:2] = 0.0  # no turn at the lock: the same triple back
    actions = np.zeros((n, kb.N_HL_ACTIONS), np.float32)
    actions[:, 3:6] = w
    actions[:, 6] = 1.0
    goal = wp.array(np.full((n, 3), 0.4, np.float32), dtype=wp.vec3)
    rpy = wp.array(rpy0.astype(np.float32), dtype=wp.vec3)
    coords = 10
    outs = [goal, rpy, wp.zeros((n, 2), dtype=float), wp.zeros(n * coords, dtype=float),
            wp.zeros((n, kb.N_FLAGS), dtype=wp.int32), wp.zeros((n, kb.N_HL_ACTIONS), dtype=float)]
    wp.launch(
        kb.decode_hl_actions_kernel,
        dim=n,
        inputs=[wp.array(actions, dtype=float), 0.05, 0.1, True, wp.vec3(0.0, -0.7, -0.6), wp.vec3(0.8, 0.7, 0.6),
                0.45, 0.6, 3, coords, OPEN_Q, CLOSED_Q],
        outputs=outs,
    )
    new = rpy.numpy()
    wc = np.clip(w, -0.1, 0.1)
    for i in range(n):
        want = _rpy_matrix_np(rpy0[i]) @ _exp_np(wc[i])
        np.testing.assert_allclose(_rpy_matrix_np(new[i]), want, atol=1e-3, err_msg=str(i))  # 1e-3 off the lock
        # a turn of at most 0.17 rad moves a triple away from the lock by little (near it roll and yaw swing by
        # up to pi: only their sum or difference is defined there); at the lock the yaw stays
        if i >= 48 and np.cos(rpy0[i, 1]) > 0.5:
            assert np.abs(new[i] - rpy0[i]).max() < 1.0, (i, rpy0[i], new[i])
    np.testing.assert_allclose(new[:48:2], rpy0[:48:2], atol=2e-4)


def test_goal_to_world_holds_the_goal_of_standing_worlds():
    """hold_if_standing: worlds with zero base commands keep their world goal, walking ones get the new trunk pose."""
    n = 2
    root = np.zeros((n, 7), np.float32)
    root[:, 2], root[:, 6] = 0.5, 1.0
    goal = wp.array(np.array([[0.4, 0.0, 0.1]] * n, np.float32), dtype=wp.vec3)
    rpy = wp.zeros(n, dtype=wp.vec3)
    cmds = wp.array(np.array([[0.0, 0.0], [0.3, 0.0]], np.float32), dtype=float)
    gp, gq = wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=wp.quat)

    def run(pose, hold):
        wp.launch(
            kb.goal_to_world_kernel,
            dim=n,
            inputs=[wp.array(pose, dtype=float), wp.vec3(0.3, 0.0, 0.09), goal, rpy, cmds, hold],
            outputs=[gp, gq],
        )
        return gp.numpy().copy()

    first = run(root, False)
    np.testing.assert_allclose(first, [[0.7, 0.0, 0.69]] * n, atol=1e-6)
    moved = root.copy()
    moved[:, 0] += 0.05  # the trunk moved 5 cm forward
    np.testing.assert_allclose(run(moved, True), [[0.7, 0.0, 0.69], [0.75, 0.0, 0.69]], atol=1e-6)
    np.testing.assert_allclose(run(moved, False), [[0.75, 0.0, 0.69]] * n, atol=1e-6)
