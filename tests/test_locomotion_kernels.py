"""Low-level task kernels against numpy references: every reward term, and the damped-least-squares IK."""

import json
import math

import numpy as np
import pytest
import warp as wp

from dqwarp import b1z1_constants as rc
from dqwarp.kernels import locomotion as kl
from dqwarp.world import gathered_state

RNG = np.random.default_rng(7)


def _quat_rotate_inv(q, v):
    """Rotate v by the inverse of quaternion q = (x, y, z, w)."""
    x, y, z, w = q
    u = np.array([x, y, z])
    return v * (2 * w * w - 1) - np.cross(u, v) * 2 * w + u * 2 * np.dot(u, v)


def _quat_rotate(q, v):
    x, y, z, w = q
    u = np.array([x, y, z])
    return v * (2 * w * w - 1) + np.cross(u, v) * 2 * w + u * 2 * np.dot(u, v)


def _rand_quat(n, tilt=0.3):
    axis = RNG.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = RNG.uniform(-tilt, tilt, n)
    q = np.concatenate([axis * np.sin(ang / 2)[:, None], np.cos(ang / 2)[:, None]], 1)
    return q.astype(np.float32)


def _desired_contact(phase, duration, kappa):
    from math import erf

    p = phase - math.floor(phase)
    cdf = lambda x: 0.5 * (1 + erf(x / (kappa * math.sqrt(2))))  # noqa: E731
    return cdf(p) * (1 - cdf(p - duration)) + cdf(p - 1.0)


def _ref_track_lin_vel(c, vx):
    """VBC's tracking_lin_vel_max: capped forward progress, exp(-|v_x|) below 0.2 m/s."""
    if abs(c) < 0.2:
        return math.exp(-abs(vx))
    return min(math.copysign(1.0, c) * vx, abs(c)) / abs(c)


def _ref_lin_vel_overshoot(c, vx):
    """Forward speed beyond the command, as a fraction of it; 0 below 0.2 m/s."""
    if abs(c) < 0.2:
        return 0.0
    return max(math.copysign(1.0, c) * vx - abs(c), 0.0) / abs(c)


def test_reward_terms_match_numpy_reference():
    n, bpw, nj = 16, 20, 19
    ground = RNG.uniform(0.0, 0.1, n).astype(np.float32)
    heights = np.repeat(ground[:, None, None], 4, 1).reshape(n, 2, 2).astype(np.float32)
    root = np.zeros((n, 7), np.float32)
    root[:, :2] = RNG.uniform(-1, 1, (n, 2))
    root[:, 2] = ground + RNG.uniform(0.15, 0.65, n)
    root[:, 3:] = _rand_quat(n, 1.2)
    root_vel = RNG.normal(0, 0.5, (n, 6)).astype(np.float32)
    dof_pos = RNG.normal(0, 0.5, (n, nj)).astype(np.float32)
    dof_vel = RNG.normal(0, 2.0, (n, nj)).astype(np.float32)
    ee = RNG.normal(0, 0.5, (n, 7)).astype(np.float32)
    body_q = np.zeros((n * bpw, 7), np.float32)
    body_q[:, :3] = RNG.uniform(-0.5, 0.5, (n * bpw, 3))
    body_q[:, 2] = np.repeat(ground, bpw) + RNG.uniform(0.0, 0.5, n * bpw)
    body_q[:, 3:] = _rand_quat(n * bpw, 3.0)
    body_qd = RNG.normal(0, 1, (n * bpw, 6)).astype(np.float32)
    body_com = RNG.normal(0, 0.05, (n * bpw, 3)).astype(np.float32)
    calf, thigh = np.array([3, 6, 9, 12]), np.array([2, 5, 8, 11])
    target = RNG.normal(0, 0.5, (n, nj)).astype(np.float32)
    default = RNG.normal(0, 0.5, nj).astype(np.float32)
    p2n = RNG.permutation(nj).astype(np.int32)
    kp, kd = 80.0, 2.0
    effort = RNG.uniform(20, 100, nj).astype(np.float32)
    acts = RNG.normal(0, 1, (n, 12)).astype(np.float32)
    last = RNG.normal(0, 1, (n, 12)).astype(np.float32)
    cmd = np.stack([RNG.choice([0.0, 0.1, 0.5, -0.6], n), RNG.choice([0.0, 0.8], n)], 1).astype(np.float32)
    goal = RNG.normal(0, 0.5, (n, 3)).astype(np.float32)
    cmd_age, window = RNG.uniform(0.0, 1.0, n).astype(np.float32), 0.5  # [s]
    weights = RNG.uniform(-2, 2, kl.N_TERMS).astype(np.float32)
    dt, h_target, freq, dur, kappa = 0.02, 0.55, 2.0, 0.5, 0.07
    phase0 = RNG.uniform(0, 1, n).astype(np.float32)
    contact0 = RNG.integers(0, 2, (n, 4)).astype(np.float32)
    air0 = RNG.uniform(0, 0.6, (n, 4)).astype(np.float32)
    ep0 = RNG.integers(0, 500, n).astype(np.int32)
    nonfinite = np.zeros(n, bool)

    d = "cpu"
    A = lambda a, dt_=None: wp.array(a, dtype=dt_ or wp.float32, device=d)  # noqa: E731
    out = dict(
        gait=A(phase0),
        contact=A(contact0),
        air=A(air0),
        ep=A(ep0, wp.int32),
        terms=wp.zeros((n, kl.N_TERMS), dtype=float, device=d),
        rew=wp.zeros(n, dtype=float, device=d),
        term=wp.zeros(n, dtype=wp.bool, device=d),
        tout=wp.zeros(n, dtype=wp.bool, device=d),
        done=wp.zeros(n, dtype=wp.bool, device=d),
    )
    wp.launch(
        kl.compute_locomotion_step_kernel,
        dim=n,
        device=d,
        inputs=[
            gathered_state(
                root_pose=A(root),
                root_vel=A(root_vel),
                dof_pos=A(dof_pos),
                dof_vel=A(dof_vel),
                ee_pose=A(ee),
                platform_pose=A(np.zeros((n, 7), np.float32)),
                object_pose=A(np.zeros((n, 7), np.float32)),
            ),
            wp.array(body_q, dtype=wp.transform, device=d),
            wp.array(body_qd, dtype=wp.spatial_vector, device=d),
            wp.array(body_com, dtype=wp.vec3, device=d),
            bpw,
            A(calf, wp.int32),
            A(thigh, wp.int32),
            A(heights),
            1.0,
            1.0,
            A(target),
            A(default),
            A(p2n, wp.int32),
            kp,
            kd,
            A(effort),
            A(acts),
            A(last),
            A(cmd),
            A(cmd_age),
            window,
            wp.array(goal, dtype=wp.vec3, device=d),
            A(weights),
            dt,
            h_target,
            freq,
            dur,
            kappa,
            500,
            0.8,
            0.2,
            0,
            -0.5,
            wp.array(nonfinite, dtype=wp.bool, device=d),
        ],
        outputs=list(out.values()),
    )
    got = out["terms"].numpy()

    for e in range(n):
        q = root[e, 3:]
        v_b = _quat_rotate_inv(q, root_vel[e, :3])
        w_b = _quat_rotate_inv(q, root_vel[e, 3:])
        h = root[e, 2] - ground[e]
        walking = abs(cmd[e, 0]) > 0.2 or abs(cmd[e, 1]) > 0.5
        phase = (phase0[e] + dt * freq) % 1.0 if walking else 0.0
        air_r = swing = stance = ncoll = 0.0
        for f in range(4):
            off = 0.5 if f in (1, 2) else 0.0
            c_des = _desired_contact(phase + off, dur, kappa) if walking else 1.0
            b = e * bpw + calf[f]
            pf = body_q[b, :3] + _quat_rotate(body_q[b, 3:], np.array([0, 0, -0.35]))
            com_w = body_q[b, :3] + _quat_rotate(body_q[b, 3:], body_com[b])
            vf = body_qd[b, :3] + np.cross(body_qd[b, 3:], pf - com_w)
            contact = float(pf[2] - 0.04 - ground[e] < 0.015)
            first = contact > 0.5 and contact0[e, f] < 0.5 and air0[e, f] > 0
            if first and walking and f < 2:
                air_r += air0[e, f] - 0.5
            swing += (1 - c_des) * contact
            stance += c_des * (1 - math.exp(-(vf[2] ** 2) / 0.5))
            ncoll += float(body_q[b, 2] - ground[e] < 0.06)
            ncoll += float(body_q[e * bpw + thigh[f], 2] - ground[e] < 0.06)
        ncoll += float(h < 0.25)
        j = p2n[:12]
        tau = np.clip(kp * (target[e, j] - dof_pos[e, j]) - kd * dof_vel[e, j], -effort[j], effort[j])
        x, y, z, w = q
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        hips = j[0::3]  # policy order: (hip, thigh, calf) per leg
        ref = (
            np.array(
                [
                    _ref_track_lin_vel(cmd[e, 0], v_b[0]),
                    math.exp(-((cmd[e, 1] - w_b[2]) ** 2) / 0.25),
                    -(w_b[0] ** 2 + w_b[1] ** 2),
                    -np.sum(tau**2),
                    -np.sum((acts[e] - last[e]) ** 2),
                    -ncoll,
                    air_r,
                    math.exp(-0.05 * np.sum(np.abs(dof_pos[e, j] - default[j]))),
                    v_b[2] ** 2,
                    abs(h - h_target),
                    swing,
                    stance,
                    math.exp(-2 * np.sum(np.abs(ee[e, :3] - goal[e]))),
                    1.0,
                    abs(roll),
                    np.sum((dof_pos[e, hips] - default[hips]) ** 2),
                    v_b[1] ** 2,
                    _ref_lin_vel_overshoot(cmd[e, 0], v_b[0]),
                    (_ref_track_lin_vel(cmd[e, 0], v_b[0]) - _ref_lin_vel_overshoot(cmd[e, 0], v_b[0]))
                    * float(cmd_age[e] < window),
                ]
            )
            * weights
            * dt
        )
        np.testing.assert_allclose(got[e], ref, rtol=2e-4, atol=1e-5, err_msg=f"env {e}")
        penalty = -0.5 if out["term"].numpy()[e] else 0.0  # termination penalty, added after the (here off) clip
        np.testing.assert_allclose(out["rew"].numpy()[e], ref.sum() + penalty, rtol=2e-4, atol=1e-5)
    assert (out["ep"].numpy() == ep0 + 1).all()
    assert out["term"].numpy().any() and not out["term"].numpy().all()  # both branches of the penalty
    assert (got[:, kl.LIN_VEL_OVERSHOOT] != 0).any() and (got[:, kl.LIN_VEL_OVERSHOOT] == 0).any()  # both branches
    early = got[:, kl.TRACK_LIN_VEL_EARLY]
    assert (early[cmd_age < window] != 0).all() and (early[cmd_age >= window] == 0).all()  # in and out of the window
    assert (cmd_age < window).any() and (cmd_age >= window).any()


def test_reward_weights_by_name():
    from dqwarp.tasks.locomotion import LOCO_REWARD_TERMS, reward_weights

    names, w = reward_weights(LOCO_REWARD_TERMS)
    assert len(names) == len(w) == kl.N_TERMS
    assert names[kl.ROLL] == "roll" and names[kl.HIP_POS] == "hip_pos" and names[kl.ALIVE] == "alive"
    # a run configured before a term existed: the missing terms get weight 0, order does not matter
    old = [t for t in LOCO_REWARD_TERMS if t[0] not in ("roll", "hip_pos")][::-1]
    names_old, w_old = reward_weights(old)
    assert names_old == names
    assert w_old[kl.ROLL] == 0.0 and w_old[kl.HIP_POS] == 0.0 and w_old[kl.ALIVE] == w[kl.ALIVE]
    with pytest.raises(ValueError, match="unknown"):
        reward_weights([("speed", 1.0)])
    with pytest.raises(ValueError, match="twice"):
        reward_weights([("alive", 1.0), ("alive", 2.0)])


# ----------------------------------------------------------------------------- IK
def _arm_chain():
    spec = json.loads(rc.SPEC_PATH.read_text())
    joints = {j["name"]: j for j in spec["joints"]}
    return [joints[n] for n in rc.ARM_JOINTS], np.array(spec["frames"]["ee"]["pos"])


def _qmat(q):  # (w, x, y, z) -> matrix
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _axis_rot(axis, a):
    k = np.asarray(axis, float)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def _fk(q):
    """Numpy forward kinematics of the arm from the trunk frame: child-body frames and the EE point."""
    chain, ee = _arm_chain()
    R, p = np.eye(3), np.zeros(3)
    frames = []
    for j, a in zip(chain, q, strict=True):
        p = p + R @ np.array(j["pos"])
        R = R @ _qmat(j["quat_wxyz"]) @ _axis_rot(np.eye(3)["XYZ".index(j["axis"])], a)
        frames.append((R.copy(), p.copy()))
    return frames, p + R @ ee, R


def _mat_to_xyzw(R):
    w = math.sqrt(max(1 + np.trace(R), 1e-12)) / 2
    x = (R[2, 1] - R[1, 2]) / (4 * w)
    y = (R[0, 2] - R[2, 0]) / (4 * w)
    z = (R[1, 0] - R[0, 1]) / (4 * w)
    return np.array([x, y, z, w])


def _rotvec(R):
    c = np.clip((np.trace(R) - 1) / 2, -1, 1)
    ang = math.acos(c)
    if ang < 1e-9:
        return np.zeros(3)
    return ang / (2 * math.sin(ang)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def _run_ik(q, goal_p, goal_R, damping=0.05, max_step=10.0, limits=None, max_rate=1.0e3, prev=None):
    chain, ee = _arm_chain()
    frames, _, _ = _fk(q)
    n_b = 8  # bodies: 0 unused, 1..6 arm child bodies, 7 = ee body alias of 6
    body_q = np.zeros((n_b, 7), np.float32)
    body_q[:, 6] = 1
    for i, (R, p) in enumerate(frames):
        body_q[i + 1, :3], body_q[i + 1, 3:] = p, _mat_to_xyzw(R)
    axes = [np.eye(3)["XYZ".index(j["axis"])] for j in chain]
    joint_q = np.zeros(6, np.float32)
    joint_q[:] = q
    d = "cpu"
    target = wp.array(np.asarray(q if prev is None else prev, np.float32), dtype=float, device=d)
    wp.launch(
        kl.arm_ik_kernel,
        dim=1,
        device=d,
        inputs=[
            wp.array(body_q, dtype=wp.transform, device=d),
            wp.array(joint_q, dtype=float, device=d),
            n_b,
            6,
            wp.array(np.arange(1, 7), dtype=int, device=d),
            wp.array(np.array(axes, np.float32), dtype=wp.vec3, device=d),
            wp.array(np.arange(6), dtype=int, device=d),
            wp.array(
                np.array(limits if limits is not None else [(-10.0, 10.0)] * 6, np.float32), dtype=wp.vec2, device=d
            ),
            6,
            wp.vec3(*ee),
            wp.array([goal_p], dtype=wp.vec3, device=d),
            wp.array([_mat_to_xyzw(goal_R)], dtype=wp.quat, device=d),
            damping,
            1.0,
            max_step,
            max_rate,
            1.0e3,
            1.0e3,
        ],
        outputs=[target],
    )
    return target.numpy()


def test_ik_step_matches_numpy_dls_with_finite_difference_jacobian():
    q = np.array([0.3, 1.2, -1.0, -0.4, 0.2, 1.0])
    _, p0, R0 = _fk(q)
    goal_p = p0 + np.array([0.03, -0.02, 0.04])
    goal_R = _axis_rot([0, 0, 1], 0.1) @ R0
    # numpy reference: numerical Jacobian of (position, rotation vector)
    J = np.zeros((6, 6))
    eps = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        _, p1, R1 = _fk(q + dq)
        J[:3, i] = (p1 - p0) / eps
        J[3:, i] = _rotvec(R1 @ R0.T) / eps
    e = np.concatenate([goal_p - p0, _rotvec(goal_R @ R0.T)])
    dtheta = J.T @ np.linalg.solve(J @ J.T + 0.05**2 * np.eye(6), e)
    np.testing.assert_allclose(_run_ik(q, goal_p, goal_R), q + dtheta, atol=2e-4)


def test_ik_targets_stay_within_the_joint_limits():
    q = np.array([0.3, 1.2, -1.0, -0.4, 0.2, 1.0])
    _, p0, R0 = _fk(q)
    goal_p, goal_R = p0 + np.array([0.03, -0.02, 0.04]), _axis_rot([0, 0, 1], 0.1) @ R0
    free = _run_ik(q, goal_p, goal_R)
    moved = np.abs(free - q) > 1e-4
    assert moved.sum() >= 2
    # limits tight around the current posture: every target lands inside them, moving joints on a limit
    lim = [(qi - 1e-3, qi + 1e-3) for qi in q]
    t = _run_ik(q, goal_p, goal_R, limits=lim)
    lo, hi = np.array(lim).T
    assert np.all(t >= lo - 1e-6) and np.all(t <= hi + 1e-6)
    np.testing.assert_allclose(t[moved], np.clip(free, lo, hi)[moved], atol=1e-6)


def test_ik_target_rate_limit_moves_from_the_previous_target():
    q = np.array([0.3, 1.2, -1.0, -0.4, 0.2, 1.0])
    _, p0, R0 = _fk(q)
    goal_p, goal_R = p0 + np.array([0.1, -0.05, -0.1]), _axis_rot([0, 0, 1], 0.3) @ R0
    free = _run_ik(q, goal_p, goal_R)
    # the joint lags its previous target by 0.2 rad: the new target steps at most 0.01 from that target, and
    # (unlike the step limit) it is not pulled back towards the measured position
    prev = q + 0.2
    t = _run_ik(q, goal_p, goal_R, max_rate=0.01, prev=prev)
    np.testing.assert_allclose(t, np.clip(free, prev - 0.01, prev + 0.01), atol=1e-6)
    assert np.all(np.abs(t - prev) <= 0.01 + 1e-6) and np.all(t > q + 0.15)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ik_converges_to_reachable_targets(seed):
    rng = np.random.default_rng(seed)
    q_goal = np.array(
        [
            rng.uniform(-1, 1),
            rng.uniform(0.6, 2.0),
            rng.uniform(-2.0, -0.6),
            rng.uniform(-0.8, 0.8),
            rng.uniform(-0.8, 0.8),
            rng.uniform(-1, 1),
        ]
    )
    _, goal_p, goal_R = _fk(q_goal)
    q = np.array([0.0, 1.48, -0.63, -0.84, 0.0, 1.57])
    spec = {j["name"]: j for j in rc.robot_spec()["joints"]}
    limits = [(spec[nm]["lower_rad"], spec[nm]["upper_rad"]) for nm in rc.ARM_JOINTS]  # the real Z1's
    for _ in range(60):
        q = _run_ik(q, goal_p, goal_R, max_step=0.2, limits=limits).astype(float)
    _, p, R = _fk(q)
    assert np.linalg.norm(p - goal_p) < 2e-3
    assert np.linalg.norm(_rotvec(goal_R @ R.T)) < 1e-2


def test_terrain_level_curriculum_rule():
    """Up one level after a time-out, down one after a fall in the first half, unchanged otherwise; clamped."""
    done = np.array([1, 1, 1, 0, 1, 1], bool)
    time_out = np.array([1, 0, 0, 0, 1, 0], bool)
    length = np.array([500, 100, 300, 10, 500, 10], np.int32)
    level = np.array([3, 3, 3, 3, 9, 0], np.int32)
    lv = wp.array(level, dtype=wp.int32)
    scale = wp.zeros(6, dtype=float)
    wp.launch(
        kl.update_terrain_level_kernel,
        dim=6,
        inputs=[wp.array(done), wp.array(time_out), wp.array(length, dtype=wp.int32), 500, 10],
        outputs=[lv, scale],
    )
    np.testing.assert_array_equal(lv.numpy(), [4, 2, 3, 3, 9, 0])
    np.testing.assert_allclose(scale.numpy()[[0, 1, 2, 4, 5]], np.array([4, 2, 3, 9, 0]) / 9.0, rtol=1e-6)
    assert scale.numpy()[3] == 0.0  # not done: not written


def _sample_commands(stand_prob, n=512, vx=(0.0, 0.8), yaw=(-1.0, 1.0)):
    """One reset of ``update_commands_kernel``: the sampled (vx, yaw) commands (n, 2)."""
    z = lambda *s, dtype=float: wp.zeros(s, dtype=dtype, device="cpu")  # noqa: E731
    root = np.zeros((n, 13), np.float32)
    root[:, 6] = 1.0
    cmds = z(n, 2)
    wp.launch(
        kl.update_commands_kernel,
        dim=n,
        inputs=[
            wp.array(np.ones(n, bool), dtype=wp.bool, device="cpu"),
            wp.array(root, device="cpu"),
            z(n, 4, 4),
            2.0,
            2.0,
            0.02,
            3.0,
            wp.vec2(*vx),
            wp.vec2(*yaw),
            stand_prob,
            wp.vec3(0.3, 0.0, 0.7),
            wp.vec2(0.4, 0.95),
            wp.vec2(-1.2, 1.0),
            wp.vec2(-1.2, 1.2),
            wp.vec2(1.0, 3.0),
            wp.vec2(0.5, 2.0),
            0.5,
        ],
        outputs=[
            wp.array(np.arange(1, n + 1, dtype=np.uint32), device="cpu"),
            cmds,
            z(n),
            z(n, dtype=wp.vec3),
            z(n, dtype=wp.vec3),
            z(n, dtype=wp.vec3),
            z(n),
            z(n),
            z(n),
            z(n, dtype=wp.vec3),
            z(n, dtype=wp.quat),
        ],
        device="cpu",
    )
    return cmds.numpy()


def test_commands_small_ones_zeroed_and_stand_probability():
    c0 = _sample_commands(0.0)
    walking = (np.abs(c0[:, 0]) > 0.2) | (np.abs(c0[:, 1]) > 0.5)
    standing = np.all(c0 == 0.0, axis=1)
    assert np.all(walking | standing)  # small commands are zeroed, nothing in between
    assert 0.05 < standing.mean() < 0.25  # 12.5 % expected for vx in [0, 0.8], yaw in [-1, 1]
    assert c0[:, 0].min() >= 0.0 and c0[:, 0].max() <= 0.8 and np.abs(c0[:, 1]).max() <= 1.0
    assert np.all(_sample_commands(1.0) == 0.0)
    half = np.all(_sample_commands(0.5) == 0.0, axis=1).mean()
    assert 0.45 < half < 0.65  # 0.5 + 0.5 * 0.125


def _ref_gait_prior(f, j, phase, dur, vx, yaw, lift, stride, turn):
    p = (phase + (0.5 if f in (1, 2) else 0.0)) % 1.0
    if j == 0:
        return (1.0 if f < 2 else -1.0) * turn * yaw * math.cos(2 * math.pi * p)
    s = math.sin(math.pi * (p - dur) / (1 - dur)) if p >= dur else 0.0
    if j == 2:
        return -2 * lift * s
    side = 1.0 if f in (0, 2) else -1.0
    return -stride * (vx + side * 0.2 * yaw) * math.cos(2 * math.pi * p)


@pytest.mark.parametrize("lift,stride,turn", [(0.0, 0.0, 0.0), (0.2, 0.5, 0.1)])
def test_leg_actions_with_gait_prior_match_numpy_reference(lift, stride, turn):
    n, nj = 32, 19
    acts = RNG.normal(0, 3, (n, 12)).astype(np.float32)
    default = RNG.normal(0, 0.5, nj).astype(np.float32)
    scale = np.tile([0.4, 0.45, 0.45], 4).astype(np.float32)
    motor = RNG.uniform(0.7, 1.3, (n, 12)).astype(np.float32)
    p2n = RNG.permutation(nj)[:12].astype(np.int32)
    phase = RNG.uniform(0, 1, n).astype(np.float32)
    cmd = np.stack([RNG.choice([0.0, 0.1, 0.5, -0.6], n), RNG.choice([0.0, 0.8, -0.3], n)], 1).astype(np.float32)
    clip, dur = 2.0, 0.5
    target = np.zeros((n, nj), np.float32)
    out_a, out_t = wp.zeros((n, 12), dtype=float), wp.array(target, dtype=float)
    wp.launch(
        kl.apply_leg_actions_kernel,
        dim=n,
        inputs=[
            wp.array(acts, dtype=float),
            wp.array(default, dtype=float),
            wp.array(scale, dtype=float),
            wp.array(motor, dtype=float),
            wp.array(p2n, dtype=int),
            clip,
            wp.array(phase, dtype=float),
            wp.array(cmd, dtype=float),
            dur,
            lift,
            stride,
            turn,
        ],
        outputs=[out_a, out_t],
    )
    for e in range(n):
        walking = abs(cmd[e, 0]) > 0.2 or abs(cmd[e, 1]) > 0.5
        for i in range(12):
            a = np.clip(acts[e, i], -clip, clip)
            q = default[p2n[i]] + a * scale[i] * motor[e, i]
            if walking:
                q += _ref_gait_prior(i // 3, i % 3, phase[e], dur, cmd[e, 0], cmd[e, 1], lift, stride, turn)
            target[e, p2n[i]] = q
    np.testing.assert_allclose(out_a.numpy(), np.clip(acts, -clip, clip), atol=1e-6)
    np.testing.assert_allclose(out_t.numpy(), target, atol=1e-5)
    if lift == stride == turn == 0.0:  # off: the plain PD offsets
        np.testing.assert_allclose(out_t.numpy()[:, p2n], default[p2n] + out_a.numpy() * scale * motor, atol=1e-5)
