"""Warp kernels of the low-level (locomotion + end-effector tracking) task.

One thread per world (``env_id = wp.tid()``). Joint arrays of the world are in Newton's order; the task passes
``policy_to_newton`` (19,) to read them in the policy's order (FR, FL, RR, RL legs, then arm, then gripper).
Quaternions are (x, y, z, w). Reward terms are documented in ``docs/llp_rewards.md``.
"""

import warp as wp

from dqwarp.kernels.terrain import terrain_height
from dqwarp.kernels.world import GatheredState, rotation_error

wp.set_module_options({"enable_backward": False})

N_LEG = 12
N_ARM = 6
N_TERMS = 19
PROPRIO_DIM = 67
PROPRIO_WALKING = PROPRIO_DIM - 1
"""Column of the walking flag (:func:`is_walking` of the commands, 1.0 or 0.0) in the ``policy`` observation."""
PRIV_DIM = 21

_vec_terms = wp.types.vector(length=N_TERMS, dtype=float)

# reward term columns (order = LOCO_REWARD_TERMS in dqwarp/tasks/locomotion.py)
TRACK_LIN_VEL = 0
TRACK_YAW = 1
ANG_VEL_XY = 2
TORQUES = 3
ACTION_RATE = 4
COLLISION = 5
FEET_AIR_TIME = 6
DEFAULT_POSE = 7
LIN_VEL_Z = 8
BASE_HEIGHT = 9
SWING_FORCE = 10
STANCE_VEL = 11
TRACK_EE = 12
ALIVE = 13
ROLL = 14
HIP_POS = 15
LIN_VEL_Y = 16
LIN_VEL_OVERSHOOT = 17
TRACK_LIN_VEL_EARLY = 18


@wp.func
def _yaw_quat(q: wp.quat) -> wp.quat:
    """Heading-only part of an orientation."""
    fwd = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    return wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), wp.atan2(fwd[1], fwd[0]))


@wp.func
def _roll_pitch(q: wp.quat) -> wp.vec2:
    """Roll and pitch [rad] of an orientation (ZYX Euler)."""
    x = q[0]
    y = q[1]
    z = q[2]
    w = q[3]
    roll = wp.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = wp.asin(wp.clamp(2.0 * (w * y - z * x), -1.0, 1.0))
    return wp.vec2(roll, pitch)


@wp.func
def _quat_from_rpy(r: float, p: float, y: float) -> wp.quat:
    """Fixed-axis XYZ roll-pitch-yaw to a quaternion, R = Rz(y) Ry(p) Rx(r)."""
    qx = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), r)
    qy = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), p)
    qz = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), y)
    return qz * qy * qx


@wp.func
def sphere_to_cart(s: wp.vec3) -> wp.vec3:
    """(length, pitch, yaw) [m, rad, rad] to a Cartesian offset [m]."""
    return wp.vec3(s[0] * wp.cos(s[1]) * wp.cos(s[2]), s[0] * wp.cos(s[1]) * wp.sin(s[2]), s[0] * wp.sin(s[1]))


WALK_VX = wp.constant(0.2)
WALK_YAW = wp.constant(0.5)
"""Thresholds of :func:`is_walking` [m/s, rad/s] (host code that predicts the flag reads them too)."""


@wp.func
def is_walking(vx_cmd: float, yaw_cmd: float) -> bool:
    """The walking flag of the commands: ``|vx| > WALK_VX`` (0.2 m/s) or ``|yaw rate| > WALK_YAW`` (0.5 rad/s);
    otherwise the gait clock stands still and all feet are in stance."""
    return wp.abs(vx_cmd) > WALK_VX or wp.abs(yaw_cmd) > WALK_YAW


@wp.func
def trot_offset(foot: int) -> float:
    """Gait-clock phase offset of a foot (FR, FL, RR, RL): a trot, diagonal pairs (FR, RL) and (FL, RR) half a
    period apart."""
    return wp.where(foot == 1 or foot == 2, 0.5, 0.0)


@wp.func
def desired_contact(phase: float, duration: float, kappa: float) -> float:
    """Smoothed desired stance indicator in [0, 1] of a foot at gait ``phase`` in [0, 1) (stance first)."""
    p = phase - wp.floor(phase)
    a = 0.5 * (1.0 + wp.erf((p - 0.0) / (kappa * wp.sqrt(2.0))))
    b = 0.5 * (1.0 + wp.erf((p - duration) / (kappa * wp.sqrt(2.0))))
    c = 0.5 * (1.0 + wp.erf((p - 1.0) / (kappa * wp.sqrt(2.0))))
    return a * (1.0 - b) + c


@wp.func
def reward_track_lin_vel(cmd_vx: float, v_body: wp.vec3, small: float) -> float:
    """VBC's ``tracking_lin_vel_max``: forward progress as a fraction of the command, capped at 1.

    ``min(sign(c) v_x, |c|) / |c|`` for ``|c| >= small`` [m/s] (standing still earns 0, going the wrong way is
    negative), ``exp(-|v_x|)`` for a small command. The paper's ``exp(-(c - v_x)^2 / 0.25)`` pays a robot that
    stands about 55 % of the term for commands in [0, 0.8] m/s, and training settled there (``docs/llp_rewards.md``).
    """
    c = wp.abs(cmd_vx)
    if c < small:
        return wp.exp(-wp.abs(v_body[0]))
    return wp.min(wp.sign(cmd_vx) * v_body[0], c) / c


@wp.func
def cost_lin_vel_overshoot(cmd_vx: float, v_body: wp.vec3, small: float) -> float:
    """Forward speed beyond the command as a fraction of it: ``max(sign(c) v_x - |c|, 0) / |c|`` for ``|c| >=
    small`` [m/s], else 0. :func:`reward_track_lin_vel` is capped at the command and pays overshooting as much as
    tracking: iteration 4850 walked 0.14-0.20 m/s faster than commanded in both directions (mean 0.84 m/s for
    commands of 0.64, -0.86 for -0.66; settled steps, docs/log/llp.md, 2026-12-16). With the weight of
    ``track_lin_vel`` negated the two make a tent that peaks at the command."""
    c = wp.abs(cmd_vx)
    if c < small:
        return 0.0
    return wp.max(wp.sign(cmd_vx) * v_body[0] - c, 0.0) / c


@wp.func
def reward_track_lin_vel_early(track: float, overshoot: float, age: float, window: float) -> float:
    """The forward-speed tent (``track``, :func:`reward_track_lin_vel`, less ``overshoot``,
    :func:`cost_lin_vel_overshoot`, both of this step) during the first ``window`` [s] of a base command (``age``
    [s] since it was sampled), else 0. The evaluation's commands jump by up to 1.6 m/s at once, and the first 0.2 s
    after a jump carried two thirds of the forward-speed error's mean square (iteration 7975: RMS 0.53 and 0.34 m/s
    in the first two 0.1 s bins, 0.073 from 1 s on; docs/log/llp.md, 2026-12-17): a weight on this term
    pays a faster response more than the whole episode's tracking does."""
    if age >= window:
        return 0.0
    return track - overshoot


@wp.func
def reward_track_yaw(cmd_yaw: float, w_body: wp.vec3, sigma: float) -> float:
    return wp.exp(-(cmd_yaw - w_body[2]) * (cmd_yaw - w_body[2]) / sigma)


@wp.func
def cost_ang_vel_xy(w_body: wp.vec3) -> float:
    return -(w_body[0] * w_body[0] + w_body[1] * w_body[1])


@wp.func
def cost_lin_vel_z(v_body: wp.vec3) -> float:
    return v_body[2] * v_body[2]


@wp.func
def cost_lin_vel_y(v_body: wp.vec3) -> float:
    """Squared lateral velocity of the trunk [m^2/s^2] (base frame; the commands never ask for one)."""
    return v_body[1] * v_body[1]


@wp.func
def cost_base_height(h: float, target: float) -> float:
    return wp.abs(h - target)


@wp.func
def reward_track_ee(p: wp.vec3, p_ref: wp.vec3) -> float:
    d = p - p_ref
    return wp.exp(-2.0 * (wp.abs(d[0]) + wp.abs(d[1]) + wp.abs(d[2])))


@wp.func
def gait_prior(
    foot: int,
    joint: int,
    phase: float,
    duration: float,
    vx_cmd: float,
    yaw_cmd: float,
    lift: float,
    stride: float,
    turn: float,
) -> float:
    """Offset [rad] of the gait prior (a trajectory generator under the policy) for joint ``joint`` (0 hip, 1 thigh,
    2 calf) of foot ``foot`` (FR, FL, RR, RL) at gait ``phase`` while walking.

    Swing (clock phase of the foot in ``[duration, 1)``): the calf flexes by ``-2 lift * s`` with
    ``s = sin(pi (p - duration) / (1 - duration))``, which raises the foot about 10 cm at ``lift = 0.2``. The
    thigh does not take part in the lift: flexing it by ``+-lift * s`` as well made the robot walk backwards under
    zero actions (-0.22 / -0.25 m/s at +1 / -1 x lift of 0.2, against -0.06 m/s calf-only; flat, no
    randomisation, ``tools/llp_speed.py --zero-policy``; docs/log/llp.md, 2026-12-13).

    Stride: the thigh swings by ``-A cos(2 pi p)`` with ``A = stride * (vx + s_f 0.2 yaw)`` [rad; stride in rad
    per m/s], ``s_f = +1`` for the right feet: with ``duration`` 0.5 (the default) the foot moves back during
    stance and forward during swing, farther on the outer side of a turn (0.2 m: the feet's lateral offset from
    the trunk's axis).

    Turn: the hip (abduction) swings by ``s_x turn yaw cos(2 pi p)`` [rad; turn in rad per rad/s], ``s_x = +1``
    for the front feet and -1 for the rear ones: the feet sweep the arc of a turn in place (front feet to the
    right and rear feet to the left during stance for a left turn).
    """
    p = phase + trot_offset(foot)
    p = p - wp.floor(p)
    if joint == 0:
        return wp.where(foot < 2, 1.0, -1.0) * turn * yaw_cmd * wp.cos(2.0 * wp.pi * p)
    s = 0.0
    if p >= duration:
        s = wp.sin(wp.pi * (p - duration) / (1.0 - duration))
    if joint == 2:
        return -2.0 * lift * s
    side = wp.where(foot == 0 or foot == 2, 1.0, -1.0)
    amp = stride * (vx_cmd + side * 0.2 * yaw_cmd)
    return -amp * wp.cos(2.0 * wp.pi * p)


@wp.kernel
def apply_leg_actions_kernel(
    actions: wp.array2d[float],
    default_pos: wp.array[float],
    action_scale: wp.array[float],
    motor_strength: wp.array2d[float],
    policy_to_newton: wp.array[int],
    clip: float,
    gait_phase: wp.array[float],
    commands: wp.array2d[float],
    gait_duration: float,
    prior_lift: float,
    prior_stride: float,
    prior_turn: float,
    # output
    leg_actions: wp.array2d[float],
    joint_target: wp.array2d[float],
):
    """Leg targets [rad] = default + clip(a) * scale * motor strength (+ the gait prior while walking, see
    :func:`gait_prior`; off when its amplitudes are 0), written in Newton order."""
    env_id = wp.tid()
    vx_cmd = commands[env_id, 0]
    yaw_cmd = commands[env_id, 1]
    walking = is_walking(vx_cmd, yaw_cmd)
    for i in range(N_LEG):
        a = wp.clamp(actions[env_id, i], -clip, clip)
        leg_actions[env_id, i] = a
        j = policy_to_newton[i]
        q = default_pos[j] + a * action_scale[i] * motor_strength[env_id, i]
        if walking:
            q += gait_prior(
                i // 3,
                i % 3,
                gait_phase[env_id],
                gait_duration,
                vx_cmd,
                yaw_cmd,
                prior_lift,
                prior_stride,
                prior_turn,
            )
        joint_target[env_id, j] = q


@wp.func
def _solve_spd6(a: wp.spatial_matrix, b: wp.spatial_vector):
    """Solve A x = b for a symmetric positive-definite 6x6 A (Cholesky)."""
    chol = wp.spatial_matrix()
    for i in range(6):
        for j in range(i + 1):
            s = a[i, j]
            for k in range(j):
                s -= chol[i, k] * chol[j, k]
            if i == j:
                chol[i, i] = wp.sqrt(wp.max(s, 1.0e-12))
            else:
                chol[i, j] = s / chol[j, j]
    y = wp.spatial_vector()
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= chol[i, k] * y[k]
        y[i] = s / chol[i, i]
    x = wp.spatial_vector()
    for ii in range(6):
        i = 5 - ii
        s = y[i]
        for k in range(i + 1, 6):
            s -= chol[k, i] * x[k]
        x[i] = s / chol[i, i]
    return x


@wp.kernel
def arm_ik_kernel(
    body_q: wp.array[wp.transform],
    joint_q: wp.array[float],
    bodies_per_world: int,
    coords_per_world: int,
    arm_bodies: wp.array[int],
    arm_axes: wp.array[wp.vec3],
    arm_coords: wp.array[int],
    arm_limits: wp.array[wp.vec2],
    ee_body: int,
    ee_offset: wp.vec3,
    ee_goal_pos: wp.array[wp.vec3],
    ee_goal_quat: wp.array[wp.quat],
    damping: float,
    orn_weight: float,
    max_step: float,
    max_rate: float,
    max_pos_error: float,
    max_orn_error: float,
    # output
    joint_target: wp.array[float],
):
    """Damped least squares IK step: target = q + J^T (J J^T + lambda^2 I)^-1 e for the 6 arm joints.

    ``J`` (6 x 6) is the geometric Jacobian of the end-effector point (rows: linear, angular, world frame);
    ``e`` = (position error [m], rotation-vector error [rad]); the angular rows of ``J`` and ``e`` are scaled by
    ``orn_weight`` [m/rad] (1 = the original's unweighted error). ``arm_bodies[i]`` is the child body of arm joint
    ``i`` (its origin is the joint origin), ``arm_axes[i]`` the joint axis in that body's frame,
    ``arm_coords[i]`` the joint's coordinate index inside a world, ``arm_limits[i]`` its (lower, upper) limit [rad]:
    the step is scaled down as a whole (its direction kept) so that no joint moves by more than ``max_step``
    [rad], and the target is clipped to the limits (a target beyond a limit only presses the joint against it,
    and the DLS keeps pushing the joints that could still move into the same bad posture). Errors longer than
    ``max_pos_error`` [m] or ``max_orn_error`` [rad] are shortened to it first: the DLS step is a linearisation,
    and for a goal 0.5 m and 2 rad away it points the joints the wrong way.
    The target then moves by at most ``max_rate`` [rad] from its previous value (``joint_target`` is read before it
    is written): a joint velocity limit that does not also cap the PD's effort, as ``max_step`` does (a target
    0.05 rad ahead of a joint with Kp 400 and Kd 40 drives it at most at 0.5 rad/s, less against gravity).
    """
    env_id = wp.tid()
    b0 = env_id * bodies_per_world
    xe = body_q[b0 + ee_body]
    pe = wp.transform_point(xe, ee_offset)
    e_lin = ee_goal_pos[env_id] - pe
    e_ang = rotation_error(wp.transform_get_rotation(xe), ee_goal_quat[env_id])
    # far goals: step towards them along the clamped error (the linearisation holds near the current pose only)
    n_lin = wp.length(e_lin)
    if n_lin > max_pos_error:
        e_lin = e_lin * (max_pos_error / n_lin)
    n_ang = wp.length(e_ang)
    if n_ang > max_orn_error:
        e_ang = e_ang * (max_orn_error / n_ang)
    e_ang = orn_weight * e_ang
    jac = wp.spatial_matrix()
    for i in range(N_ARM):
        xb = body_q[b0 + arm_bodies[i]]
        axis = wp.quat_rotate(wp.transform_get_rotation(xb), arm_axes[i])
        lin = wp.cross(axis, pe - wp.transform_get_translation(xb))
        for r in range(3):
            jac[r, i] = lin[r]
            jac[3 + r, i] = orn_weight * axis[r]
    a = jac * wp.transpose(jac)
    for i in range(6):
        a[i, i] = a[i, i] + damping * damping
    e = wp.spatial_vector(e_lin[0], e_lin[1], e_lin[2], e_ang[0], e_ang[1], e_ang[2])
    y = _solve_spd6(a, e)
    c0 = env_id * coords_per_world
    dq = wp.spatial_vector()
    big = 0.0
    for i in range(N_ARM):
        for r in range(6):
            dq[i] += jac[r, i] * y[r]
        big = wp.max(big, wp.abs(dq[i]))
    scale = wp.min(1.0, max_step / wp.max(big, 1.0e-9))
    for i in range(N_ARM):
        c = c0 + arm_coords[i]
        lim = arm_limits[i]
        t = wp.clamp(joint_q[c] + scale * dq[i], lim[0], lim[1])
        prev = joint_target[c]
        joint_target[c] = wp.clamp(t, prev - max_rate, prev + max_rate)


@wp.kernel
def update_commands_kernel(
    reset_mask: wp.array[wp.bool],
    root_pose: wp.array2d[float],
    heights: wp.array3d[float],
    half_x: float,
    half_y: float,
    dt: float,
    cmd_period: float,
    vx_range: wp.vec2,
    yaw_range: wp.vec2,
    stand_prob: float,
    ee_center: wp.vec3,
    ee_l_range: wp.vec2,
    ee_pitch_range: wp.vec2,
    ee_yaw_range: wp.vec2,
    ee_traj_time: wp.vec2,
    ee_hold_time: wp.vec2,
    ee_rpy_noise: float,
    # output
    rng: wp.array[wp.uint32],
    commands: wp.array2d[float],
    cmd_timer: wp.array[float],
    ee_sph_start: wp.array[wp.vec3],
    ee_sph_end: wp.array[wp.vec3],
    ee_rpy_delta: wp.array[wp.vec3],
    ee_traj_t: wp.array[float],
    ee_traj_T: wp.array[float],
    ee_hold_T: wp.array[float],
    ee_goal_pos: wp.array[wp.vec3],
    ee_goal_quat: wp.array[wp.quat],
):
    """Advance the base-velocity and end-effector commands; resample on schedule or on reset.

    Base commands (vx [m/s], yaw rate [rad/s]) are resampled every ``cmd_period`` [s] and zeroed when both are
    small (|vx| <= 0.2 and |yaw| <= 0.5) or, with probability ``stand_prob``, regardless. The end-effector goal
    moves linearly in spherical coordinates (length, pitch, yaw) about ``ee_center`` (in the heading frame; z is a
    height above the terrain under the base) from the previous goal to a new sample over ``ee_traj_time`` [s],
    holds for ``ee_hold_time`` [s], then resamples. Goal orientation: roll pi/2, pitch -pitch_goal + 0.38, yaw =
    goal yaw, each plus a uniform
    offset of +-``ee_rpy_noise``, composed with the heading.
    """
    env_id = wp.tid()
    state = rng[env_id]
    reset = reset_mask[env_id]
    t = cmd_timer[env_id] + dt
    if reset or t >= cmd_period:
        t = 0.0
        vx = wp.randf(state, vx_range[0], vx_range[1])
        yaw = wp.randf(state, yaw_range[0], yaw_range[1])
        stand = wp.randf(state) < stand_prob
        if stand or not is_walking(vx, yaw):
            vx = 0.0
            yaw = 0.0
        commands[env_id, 0] = vx
        commands[env_id, 1] = yaw
    cmd_timer[env_id] = t

    tt = ee_traj_t[env_id] + dt
    if reset:
        ee_sph_start[env_id] = wp.vec3(0.5, 0.3927, 0.0)
        ee_sph_end[env_id] = wp.vec3(0.7, 0.0, 0.0)
        ee_rpy_delta[env_id] = wp.vec3(0.0, 0.0, 0.0)
        ee_traj_T[env_id] = wp.randf(state, ee_traj_time[0], ee_traj_time[1])
        ee_hold_T[env_id] = wp.randf(state, ee_hold_time[0], ee_hold_time[1])
        tt = 0.0
    elif tt >= ee_traj_T[env_id] + ee_hold_T[env_id]:
        ee_sph_start[env_id] = ee_sph_end[env_id]
        ee_sph_end[env_id] = wp.vec3(
            wp.randf(state, ee_l_range[0], ee_l_range[1]),
            wp.randf(state, ee_pitch_range[0], ee_pitch_range[1]),
            wp.randf(state, ee_yaw_range[0], ee_yaw_range[1]),
        )
        ee_rpy_delta[env_id] = wp.vec3(
            wp.randf(state, -ee_rpy_noise, ee_rpy_noise),
            wp.randf(state, -ee_rpy_noise, ee_rpy_noise),
            wp.randf(state, -ee_rpy_noise, ee_rpy_noise),
        )
        ee_traj_T[env_id] = wp.randf(state, ee_traj_time[0], ee_traj_time[1])
        ee_hold_T[env_id] = wp.randf(state, ee_hold_time[0], ee_hold_time[1])
        tt = 0.0
    ee_traj_t[env_id] = tt
    rng[env_id] = state

    alpha = wp.min(tt / ee_traj_T[env_id], 1.0)
    sph = (1.0 - alpha) * ee_sph_start[env_id] + alpha * ee_sph_end[env_id]
    bp = wp.vec3(root_pose[env_id, 0], root_pose[env_id, 1], root_pose[env_id, 2])
    bq = wp.quat(root_pose[env_id, 3], root_pose[env_id, 4], root_pose[env_id, 5], root_pose[env_id, 6])
    qyaw = _yaw_quat(bq)
    ground = terrain_height(heights, env_id, half_x, half_y, bp[0], bp[1])
    center = wp.vec3(bp[0], bp[1], ground) + wp.quat_rotate(qyaw, ee_center)
    ee_goal_pos[env_id] = center + wp.quat_rotate(qyaw, sphere_to_cart(sph))
    d = ee_rpy_delta[env_id]
    ee_goal_quat[env_id] = qyaw * _quat_from_rpy(1.5708 + d[0], -sph[1] + 0.38 + d[1], sph[2] + d[2])


@wp.kernel
def compute_locomotion_step_kernel(
    gathered: GatheredState,
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    body_com: wp.array[wp.vec3],
    bodies_per_world: int,
    calf_bodies: wp.array[int],
    thigh_bodies: wp.array[int],
    heights: wp.array3d[float],
    half_x: float,
    half_y: float,
    joint_target: wp.array2d[float],
    default_pos: wp.array[float],
    policy_to_newton: wp.array[int],
    leg_kp: float,
    leg_kd: float,
    effort: wp.array[float],
    leg_actions: wp.array2d[float],
    last_leg_actions: wp.array2d[float],
    commands: wp.array2d[float],
    cmd_timer: wp.array[float],
    early_window: float,
    ee_goal_pos: wp.array[wp.vec3],
    weights: wp.array[float],
    dt: float,
    base_height_target: float,
    gait_freq: float,
    gait_duration: float,
    gait_kappa: float,
    max_episode_steps: int,
    term_roll_pitch: float,
    term_height: float,
    only_positive: int,
    termination_penalty: float,
    nonfinite: wp.array[wp.bool],
    # output
    gait_phase: wp.array[float],
    foot_contact: wp.array2d[float],
    foot_air_time: wp.array2d[float],
    episode_length: wp.array[wp.int32],
    reward_terms: wp.array2d[float],
    reward: wp.array[float],
    terminated: wp.array[wp.bool],
    time_out: wp.array[wp.bool],
    done: wp.array[wp.bool],
):
    """Gait clock, foot contacts and air time, the 19 reward terms (weighted, times ``dt``), terminations.

    ``cmd_timer`` (N,) [s] is the age of each world's base command (0 on the first step under a command resampled
    within an episode, one control step on an episode's first step; it never advances with external commands, the
    DQ-Bench task's, whose rewards do not use these terms), ``early_window`` [s] the span of
    ``track_lin_vel_early``.

    With ``only_positive`` the total (not the logged terms) is clipped at 0, as legged_gym does, so that ending an
    episode early never pays; ``termination_penalty`` is added after the clip on a termination (legged_gym's
    ``termination`` term): with the clip alone, steps whose costs outweigh the rewards are worth 0, and so is
    falling (measured: the mean episode length peaked at 133 steps and fell back to 69 within 60 iterations).

    Foot contact: the foot sphere (radius 0.04 m) within 1.5 cm of the terrain surface. Collisions: knees
    (calf origins) within 6 cm of the terrain, and the trunk below 0.25 m above the terrain.
    """
    env_id = wp.tid()
    root_pose = gathered.root_pose
    root_vel = gathered.root_vel
    dof_pos = gathered.dof_pos
    dof_vel = gathered.dof_vel
    ee_pose = gathered.ee_pose
    bp = wp.vec3(root_pose[env_id, 0], root_pose[env_id, 1], root_pose[env_id, 2])
    bq = wp.quat(root_pose[env_id, 3], root_pose[env_id, 4], root_pose[env_id, 5], root_pose[env_id, 6])
    v_body = wp.quat_rotate_inv(bq, wp.vec3(root_vel[env_id, 0], root_vel[env_id, 1], root_vel[env_id, 2]))
    w_body = wp.quat_rotate_inv(bq, wp.vec3(root_vel[env_id, 3], root_vel[env_id, 4], root_vel[env_id, 5]))
    h = bp[2] - terrain_height(heights, env_id, half_x, half_y, bp[0], bp[1])
    vx_cmd = commands[env_id, 0]
    yaw_cmd = commands[env_id, 1]
    walking = is_walking(vx_cmd, yaw_cmd)

    phase = gait_phase[env_id]
    if walking:
        phase = phase + dt * gait_freq
        phase = phase - wp.floor(phase)
    else:
        phase = 0.0
    gait_phase[env_id] = phase

    # feet: FR, FL, RR, RL
    b0 = env_id * bodies_per_world
    air_reward = 0.0
    swing = 0.0
    stance = 0.0
    n_coll = 0.0
    for f in range(4):
        c_des = 1.0
        if walking:
            c_des = desired_contact(phase + trot_offset(f), gait_duration, gait_kappa)
        cb = b0 + calf_bodies[f]
        xc = body_q[cb]
        pf = wp.transform_point(xc, wp.vec3(0.0, 0.0, -0.35))
        vc = body_qd[cb]
        com_w = wp.transform_point(xc, body_com[cb])
        vf = wp.vec3(vc[0], vc[1], vc[2]) + wp.cross(wp.vec3(vc[3], vc[4], vc[5]), pf - com_w)
        gap = pf[2] - 0.04 - terrain_height(heights, env_id, half_x, half_y, pf[0], pf[1])
        contact = 0.0
        if gap < 0.015:
            contact = 1.0
        first = contact > 0.5 and foot_contact[env_id, f] < 0.5 and foot_air_time[env_id, f] > 0.0
        if first and walking and f < 2:  # front feet, as the original's feet_air_time
            air_reward += foot_air_time[env_id, f] - 0.5
        if contact > 0.5:
            foot_air_time[env_id, f] = 0.0
        else:
            foot_air_time[env_id, f] = foot_air_time[env_id, f] + dt
        foot_contact[env_id, f] = contact
        swing += (1.0 - c_des) * contact
        stance += c_des * (1.0 - wp.exp(-vf[2] * vf[2] / 0.5))
        knee = wp.transform_get_translation(xc)
        if knee[2] - terrain_height(heights, env_id, half_x, half_y, knee[0], knee[1]) < 0.06:
            n_coll += 1.0
        xt = wp.transform_get_translation(body_q[b0 + thigh_bodies[f]])
        if xt[2] - terrain_height(heights, env_id, half_x, half_y, xt[0], xt[1]) < 0.06:
            n_coll += 1.0
    if h < 0.25:
        n_coll += 1.0

    tau2 = 0.0
    rate = 0.0
    dev = 0.0
    hip = 0.0
    for i in range(N_LEG):
        j = policy_to_newton[i]
        tau = leg_kp * (joint_target[env_id, j] - dof_pos[env_id, j]) - leg_kd * dof_vel[env_id, j]
        tau = wp.clamp(tau, -effort[j], effort[j])
        tau2 += tau * tau
        da = leg_actions[env_id, i] - last_leg_actions[env_id, i]
        rate += da * da
        dev += wp.abs(dof_pos[env_id, j] - default_pos[j])
        if i % 3 == 0:
            hip += (dof_pos[env_id, j] - default_pos[j]) * (dof_pos[env_id, j] - default_pos[j])
    pe = wp.vec3(ee_pose[env_id, 0], ee_pose[env_id, 1], ee_pose[env_id, 2])

    r = _vec_terms()
    r[TRACK_LIN_VEL] = reward_track_lin_vel(vx_cmd, v_body, 0.2)
    r[TRACK_YAW] = reward_track_yaw(yaw_cmd, w_body, 0.25)
    r[ANG_VEL_XY] = cost_ang_vel_xy(w_body)
    r[TORQUES] = -tau2
    r[ACTION_RATE] = -rate
    r[COLLISION] = -n_coll
    r[FEET_AIR_TIME] = air_reward
    r[DEFAULT_POSE] = wp.exp(-0.05 * dev)
    r[LIN_VEL_Z] = cost_lin_vel_z(v_body)
    r[BASE_HEIGHT] = cost_base_height(h, base_height_target)
    r[SWING_FORCE] = swing
    r[STANCE_VEL] = stance
    r[TRACK_EE] = reward_track_ee(pe, ee_goal_pos[env_id])
    r[ALIVE] = 1.0
    rp = _roll_pitch(bq)
    r[ROLL] = wp.abs(rp[0])
    r[HIP_POS] = hip
    r[LIN_VEL_Y] = cost_lin_vel_y(v_body)
    r[LIN_VEL_OVERSHOOT] = cost_lin_vel_overshoot(vx_cmd, v_body, 0.2)
    r[TRACK_LIN_VEL_EARLY] = reward_track_lin_vel_early(
        r[TRACK_LIN_VEL], r[LIN_VEL_OVERSHOOT], cmd_timer[env_id], early_window
    )
    total = wp.float32(0.0)  # a dynamic variable: the loop over N_TERMS > 16 is not unrolled
    for k in range(N_TERMS):
        v = r[k] * weights[k] * dt
        reward_terms[env_id, k] = v
        total += v
    steps = episode_length[env_id] + 1
    episode_length[env_id] = steps
    bad = nonfinite[env_id] or not wp.isfinite(total)
    term = bad or wp.abs(rp[0]) > term_roll_pitch or wp.abs(rp[1]) > term_roll_pitch or h < term_height
    tout = steps >= max_episode_steps
    if only_positive != 0:
        total = wp.max(total, 0.0)
    if term:
        total += termination_penalty  # after the clip, as legged_gym adds its termination term
    if bad:
        total = 0.0
    reward[env_id] = total
    terminated[env_id] = term
    time_out[env_id] = tout and not term
    done[env_id] = term or tout


@wp.kernel
def reset_locomotion_kernel(
    done: wp.array[wp.bool],
    heights: wp.array3d[float],
    half_x: float,
    half_y: float,
    spawn_xy: float,
    spawn_yaw: float,
    base_height: float,
    motor_range: wp.vec2,
    # output
    rng: wp.array[wp.uint32],
    spawn_root: wp.array2d[float],
    motor_strength: wp.array2d[float],
    leg_actions: wp.array2d[float],
    last_leg_actions: wp.array2d[float],
    gait_phase: wp.array[float],
    foot_air_time: wp.array2d[float],
    foot_contact: wp.array2d[float],
    episode_length: wp.array[wp.int32],
):
    """Per-episode task state of the finished worlds: spawn pose on the terrain, motor strength, clocks.

    The trunk spawns ``base_height`` above the highest terrain point under it and under the default feet."""
    env_id = wp.tid()
    if not done[env_id]:
        return
    state = rng[env_id]
    x = wp.randf(state, -spawn_xy, spawn_xy)
    y = wp.randf(state, -spawn_xy, spawn_xy)
    yaw = wp.randf(state, -spawn_yaw, spawn_yaw)
    q = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw)
    spawn_root[env_id, 0] = x
    spawn_root[env_id, 1] = y
    # on the highest ground under the trunk and the four feet (default stance about (+-0.35, +-0.2) m), so
    # that no foot starts inside a bump
    ground = terrain_height(heights, env_id, half_x, half_y, x, y)
    for f in range(4):
        fx = 0.35 * (1.0 - 2.0 * wp.float32(f / 2))
        fy = 0.2 * (1.0 - 2.0 * wp.float32(f % 2))
        p = wp.quat_rotate(q, wp.vec3(fx, fy, 0.0))
        ground = wp.max(ground, terrain_height(heights, env_id, half_x, half_y, x + p[0], y + p[1]))
    spawn_root[env_id, 2] = base_height + ground
    for i in range(4):
        spawn_root[env_id, 3 + i] = q[i]
    for i in range(N_LEG):
        motor_strength[env_id, i] = wp.randf(state, motor_range[0], motor_range[1])
        leg_actions[env_id, i] = 0.0
        last_leg_actions[env_id, i] = 0.0
    for f in range(4):
        foot_air_time[env_id, f] = 0.0
        foot_contact[env_id, f] = 1.0
    gait_phase[env_id] = 0.0
    episode_length[env_id] = 0
    rng[env_id] = state


@wp.kernel
def compute_locomotion_obs_kernel(
    gathered: GatheredState,
    default_pos: wp.array[float],
    policy_to_newton: wp.array[int],
    leg_actions: wp.array2d[float],
    foot_contact: wp.array2d[float],
    commands: wp.array2d[float],
    ee_goal_pos: wp.array[wp.vec3],
    arm_base_offset: wp.vec3,
    gait_phase: wp.array[float],
    heights: wp.array3d[float],
    half_x: float,
    half_y: float,
    priv_params: wp.array2d[float],
    motor_strength: wp.array2d[float],
    reset_mask: wp.array[wp.bool],
    shift: bool,
    # output
    last_leg_actions: wp.array2d[float],
    proprio: wp.array2d[float],
    history: wp.array3d[float],
    privileged: wp.array2d[float],
):
    """Proprioception (67), its history (H, 67; oldest first, filled with the current frame on reset), privileged.

    Proprioception: roll, pitch [rad] (2); base angular velocity, base frame [rad/s] (3); joint positions minus
    default, legs + arm, policy order [rad] (18); joint velocities x 0.05 (18); last leg actions (12); foot
    contacts (4); commands vx [m/s], yaw rate [rad/s] (2); end-effector goal relative to the arm base, base frame
    [m] (3); gait clock sin(2 pi phase_f) for 4 feet (4); walking flag (1).
    History: with ``shift`` the frames move one back and the new one is the newest (a control step passed);
    without, the new frame replaces the newest (the commands or the goal changed, time did not); worlds in
    ``reset_mask`` get the new frame in every slot.
    Privileged: base linear velocity, base frame [m/s] (3); base height above terrain [m] (1); added base mass
    [kg], base COM offset [m] (3), friction (1) from ``priv_params`` (5); motor strength - 1 (12).
    """
    env_id = wp.tid()
    root_pose = gathered.root_pose
    root_vel = gathered.root_vel
    dof_pos = gathered.dof_pos
    dof_vel = gathered.dof_vel
    bp = wp.vec3(root_pose[env_id, 0], root_pose[env_id, 1], root_pose[env_id, 2])
    bq = wp.quat(root_pose[env_id, 3], root_pose[env_id, 4], root_pose[env_id, 5], root_pose[env_id, 6])
    rp = _roll_pitch(bq)
    w_body = wp.quat_rotate_inv(bq, wp.vec3(root_vel[env_id, 3], root_vel[env_id, 4], root_vel[env_id, 5]))
    v_body = wp.quat_rotate_inv(bq, wp.vec3(root_vel[env_id, 0], root_vel[env_id, 1], root_vel[env_id, 2]))
    k = 0
    proprio[env_id, 0] = rp[0]
    proprio[env_id, 1] = rp[1]
    for i in range(3):
        proprio[env_id, 2 + i] = w_body[i]
    k = 5
    for i in range(N_LEG + N_ARM):
        j = policy_to_newton[i]
        proprio[env_id, k + i] = dof_pos[env_id, j] - default_pos[j]
        proprio[env_id, k + N_LEG + N_ARM + i] = 0.05 * dof_vel[env_id, j]
    k = 5 + 2 * (N_LEG + N_ARM)
    for i in range(N_LEG):
        proprio[env_id, k + i] = leg_actions[env_id, i]
        last_leg_actions[env_id, i] = leg_actions[env_id, i]
    k += N_LEG
    for f in range(4):
        proprio[env_id, k + f] = foot_contact[env_id, f]
    k += 4
    proprio[env_id, k] = commands[env_id, 0]
    proprio[env_id, k + 1] = commands[env_id, 1]
    k += 2
    arm_base = wp.transform_point(wp.transform(bp, bq), arm_base_offset)
    g = wp.quat_rotate_inv(bq, ee_goal_pos[env_id] - arm_base)
    for i in range(3):
        proprio[env_id, k + i] = g[i]
    k += 3
    walking = is_walking(commands[env_id, 0], commands[env_id, 1])
    for f in range(4):
        proprio[env_id, k + f] = wp.sin(2.0 * wp.pi * (gait_phase[env_id] + trot_offset(f)))
    k += 4
    proprio[env_id, PROPRIO_WALKING] = wp.where(walking, 1.0, 0.0)

    n_hist = history.shape[1]
    for t in range(n_hist):
        for i in range(PROPRIO_DIM):
            if reset_mask[env_id]:
                history[env_id, t, i] = proprio[env_id, i]
            elif t < n_hist - 1:
                if shift:
                    history[env_id, t, i] = history[env_id, t + 1, i]
            else:
                history[env_id, t, i] = proprio[env_id, i]

    for i in range(3):
        privileged[env_id, i] = v_body[i]
    privileged[env_id, 3] = bp[2] - terrain_height(heights, env_id, half_x, half_y, bp[0], bp[1])
    for i in range(5):
        privileged[env_id, 4 + i] = priv_params[env_id, i]
    for i in range(N_LEG):
        privileged[env_id, 9 + i] = motor_strength[env_id, i] - 1.0


@wp.kernel
def update_terrain_level_kernel(
    done: wp.array[wp.bool],
    time_out: wp.array[wp.bool],
    episode_length: wp.array[wp.int32],
    max_episode_length: wp.int32,
    num_levels: wp.int32,
    # output
    level: wp.array[wp.int32],
    terrain_scale: wp.array[float],
):
    """Terrain curriculum (legged_gym's idea, promotion by survival): a world whose episode ran to its time-out
    moves one level up, one that fell in the first half of its episode one level down; the next terrain of the
    world has roughness ``level / (num_levels - 1)`` of the full height.

    Args:
        done: Worlds whose episode ended this step, shape (N,).
        time_out: Worlds that reached the time-out, shape (N,).
        episode_length: Control steps of the ended episode, shape (N,).
        max_episode_length: Control steps of a full episode.
        num_levels: Number of levels (>= 2).
        level: Per-world level in [0, num_levels), shape (N,); updated in place.
        terrain_scale: Per-world roughness in [0, 1] read by the terrain sampler, shape (N,).
    """
    env_id = wp.tid()
    if not done[env_id]:
        return
    lv = level[env_id]
    if time_out[env_id]:
        lv = wp.min(lv + 1, num_levels - 1)
    elif episode_length[env_id] * 2 < max_episode_length:
        lv = wp.max(lv - 1, 0)
    level[env_id] = lv
    terrain_scale[env_id] = wp.float32(lv) / wp.float32(num_levels - 1)
