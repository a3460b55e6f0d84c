"""DQ-Bench high-level task kernels: action decoding, the EE goal in the world, episode outcomes, observations.

Frames. The **goal frame** of a world is the arm base (trunk + ``arm_base_offset``) with the trunk's heading only
(yaw), z up: the high-level EE goal is accumulated there, so it does not tilt with the trunk on rough terrain.
"Robot frame" observations use the same frame.

Outcome definitions (one evaluation per high-level step, after its low-level steps; ``docs/dqbench.md``):

* ``held``: the gripper is commanded closed, its joint is held apart (more than ``closed_eps`` from closed: something
  is between the jaws) and settled (speed below ``grip_settle_speed``), the object touches both the fixed and the
  moving jaw and neither the platform nor the ground (solver contacts of the last physics step,
  :class:`dqwarp.contacts.ObjectContacts`), and its origin is more than ``lift_margin`` above its resting height on
  the platform's top (``lifted``). **Success** after ``hold_steps`` consecutive held steps; ``steps_to_success`` is
  the first step of that hold (the paper's TSC), ``steps_to_hold_end`` the step the success is declared.
* **attempt**: the gripper command switches from open to closed while the EE point is within ``attempt_radius``
  of the object.
* **re-adjustment** (before a success): a second close (any open-to-closed switch after the first), a re-approach
  (the EE came within ``near_radius`` of the object and later went beyond ``far_radius``, the original's rule), or
  a retreat (once the EE came within ``attempt_radius``, its distance to the object exceeds the smallest so far by
  more than ``retreat_distance``: give-ups, backing off to another grasp, a lift that left the object behind).
* **one-shot**: a success without re-adjustment.
* **drop**: the object was held, then not, before success (the episode goes on).
* **fell off**: the object's origin is below the platform's top by more than ``fall_margin`` while not held;
  ends the episode.
* **robot fell**: the low-level task's termination (roll, pitch, height); ends the episode.
* **time-out**: ``max_steps`` high-level steps.
"""

import warp as wp

from dqwarp.kernels.locomotion import _quat_from_rpy, _roll_pitch, _yaw_quat, is_walking
from dqwarp.kernels.world import GatheredState

wp.set_module_options({"enable_backward": False})

N_HL_ACTIONS = 9
"""High-level action: EE goal position increment (3) [m], rpy increment (3) [rad], gripper (1: >= 0 open, < 0
close), base forward velocity (1) [m/s], yaw rate (1) [rad/s]."""
PROPRIO_DIM = 67
TEACHER_DIM = 19 + PROPRIO_DIM
GRASP_FEATURES = 11
"""Per grasp candidate: position (3), approach axis (3), closing axis (3) in the robot frame, valid flag (1),
width [m] (1)."""

# columns of the ``teacher`` group (layout: compute_bench_obs_kernel), for host-side readers (the scripted expert,
# tools/probe_expert.py)
T_OBJ_POS = slice(0, 3)
T_OBJ_VEL = slice(7, 10)
T_PLATFORM_POS = slice(13, 16)
T_BASE_VEL = slice(16, 19)
T_EE_POS = slice(19, 22)
T_EE_QUAT = slice(22, 26)
T_GOAL_POS = slice(26, 29)
T_GOAL_RPY = slice(29, 32)
T_GRIPPER_Q = 32
T_GRIPPER_CLOSED = 33
T_BASE_ANG_VEL = slice(38, 41)

# per-world outcome flags (columns of ``flags``)
F_SUCCESS = 0
F_ONE_SHOT = 1
F_DROPPED = 2
F_FELL_OFF = 3
F_ROBOT_FELL = 4
F_TIME_OUT = 5
F_REAPPROACH = 6
F_NEAR = 7
F_WAS_HELD = 8
F_CLOSED = 9
F_PREV_CLOSED = 10
F_CLOSED_ONCE = 11
F_ADJUSTED = 12
F_YAW_LIMIT = 13
"""The trunk turned beyond the yaw limit (``dqwarp.kernels.hl_rewards``; training only): the episode ended."""
N_FLAGS = 14
# per-world counters (columns of ``counts``)
C_STEP = 0
C_HELD = 1
C_ATTEMPTS = 2
C_SUCCESS_STEP = 3
C_HOLD_END = 4
C_FIRST_LIFT = 5
N_COUNTS = 6


@wp.func
def _frame(root_pose: wp.array2d[float], env_id: int, arm_base_offset: wp.vec3) -> wp.transform:
    """Goal frame of a world: arm base position, trunk heading."""
    bp = wp.vec3(root_pose[env_id, 0], root_pose[env_id, 1], root_pose[env_id, 2])
    bq = wp.quat(root_pose[env_id, 3], root_pose[env_id, 4], root_pose[env_id, 5], root_pose[env_id, 6])
    return wp.transform(bp + wp.quat_rotate(bq, arm_base_offset), _yaw_quat(bq))


@wp.func
def _pose(a: wp.array2d[float], env_id: int) -> wp.transform:
    p = wp.vec3(a[env_id, 0], a[env_id, 1], a[env_id, 2])
    return wp.transform(p, wp.quat(a[env_id, 3], a[env_id, 4], a[env_id, 5], a[env_id, 6]))


@wp.func
def gripping(
    flags: wp.array2d[wp.int32],
    dof_pos: wp.array2d[float],
    contact_flags: wp.array2d[wp.int32],
    env_id: int,
    gripper_col: int,
    gripper_closed_q: float,
    closed_eps: float,
) -> bool:
    """The jaws grip the object: the gripper is commanded closed (``F_CLOSED``), its joint is more than
    ``closed_eps`` [rad] from closed (something is between the jaws) and the object touches both the fixed and the
    moving jaw (``contact_flags`` columns 0 and 1). ``held`` adds settled, free and lifted (module docstring)."""
    closed = flags[env_id, F_CLOSED] == 1
    apart = wp.abs(dof_pos[env_id, gripper_col] - gripper_closed_q) > closed_eps
    return closed and apart and contact_flags[env_id, 0] == 1 and contact_flags[env_id, 1] == 1


@wp.kernel
def reset_bench_episode_kernel(
    mask: wp.array[wp.bool],
    init_goal_pos: wp.vec3,
    init_goal_rpy: wp.vec3,
    # output
    goal_pos: wp.array[wp.vec3],
    goal_rpy: wp.array[wp.vec3],
    last_action: wp.array2d[float],
    flags: wp.array2d[wp.int32],
    counts: wp.array2d[wp.int32],
    min_dist: wp.array[float],
):
    """Episode start of the masked worlds: initial EE goal (goal frame), zero last action, cleared outcomes."""
    env_id = wp.tid()
    if not mask[env_id]:
        return
    goal_pos[env_id] = init_goal_pos
    goal_rpy[env_id] = init_goal_rpy
    for i in range(N_HL_ACTIONS):
        last_action[env_id, i] = 0.0
    for i in range(N_FLAGS):
        flags[env_id, i] = 0
    for i in range(N_COUNTS):
        counts[env_id, i] = 0
    counts[env_id, C_SUCCESS_STEP] = -1
    counts[env_id, C_HOLD_END] = -1
    counts[env_id, C_FIRST_LIFT] = -1
    min_dist[env_id] = 1.0e6


RNG_PLATFORM = 0
RNG_LOW = 1
RNG_TERRAIN = 2
RNG_PHYSICS = 3
"""Offsets of an episode's random streams: ``wp.rand_init(key, offset)`` seeds the platform's, the low-level
task's (spawn noise, motor strength), the terrain's and the robot's randomised physics (added mass, COM offset,
friction)."""


@wp.kernel
def begin_scheduled_episode_kernel(
    mask: wp.array[wp.bool],
    keys: wp.array2d[wp.int32],
    ep_levels: wp.array2d[wp.int32],
    lengths: wp.array[wp.int32],
    begin: bool,
    added_mass_range: wp.vec2,
    com_offset: float,
    friction_range: wp.vec2,
    trunk_body: int,
    bodies_per_world: int,
    base_mass: wp.array[float],
    base_com: wp.array[wp.vec3],
    dr_shapes: wp.array2d[wp.int32],
    # output
    cursor: wp.array[wp.int32],
    slot: wp.array[wp.int32],
    platform_levels: wp.array[wp.int32],
    platform_rng: wp.array[wp.uint32],
    low_rng: wp.array[wp.uint32],
    terrain_rng: wp.array[wp.uint32],
    body_mass: wp.array[float],
    body_inv_mass: wp.array[float],
    body_com: wp.array[wp.vec3],
    shape_mu: wp.array[float],
    priv_params: wp.array2d[float],
):
    """Start the next scheduled episode of each masked world whose queue is not done.

    The episode's key (``keys[w, cursor[w]]``) seeds every random stream the reset draws from (``RNG_*``) and
    draws the robot's randomised physics: trunk mass + U(``added_mass_range``) [kg], COM + U(+-``com_offset``)
    [m] (z scaled by 0.3, as :meth:`~dqwarp.tasks.locomotion.LocomotionTask._randomize_physics`), and the friction
    U(``friction_range``) of the robot's shapes and the terrain (``dr_shapes`` (N, S) shape indices, -1 padding);
    ``priv_params`` (N, 5) gets (added mass, COM offset (3), friction), the LLP's privileged view of them.

    With ``begin`` False (the next high-level step would not start the 7/8 low-level-step cycle at its start) the
    world is seeded the same way but waits: ``slot`` -1, the cursor stays, and the task ends that one-step
    episode (:func:`end_waiting_kernel`), so that every scheduled episode sees the same cycle whatever world runs
    it. ``slot`` (N,) is the queue index of the world's running episode, -1 while waiting or idle (queue done).
    """
    w = wp.tid()
    if not mask[w]:
        return
    c = cursor[w]
    if c >= lengths[w]:
        slot[w] = -1
        return
    key = keys[w, c]
    platform_levels[w] = ep_levels[w, c]
    platform_rng[w] = wp.rand_init(key, RNG_PLATFORM)
    low_rng[w] = wp.rand_init(key, RNG_LOW)
    terrain_rng[w] = wp.rand_init(key, RNG_TERRAIN)
    state = wp.rand_init(key, RNG_PHYSICS)
    added = wp.randf(state, added_mass_range[0], added_mass_range[1])
    dx = wp.randf(state, -com_offset, com_offset)
    dy = wp.randf(state, -com_offset, com_offset)
    dz = 0.3 * wp.randf(state, -com_offset, com_offset)
    mu = wp.randf(state, friction_range[0], friction_range[1])
    b = w * bodies_per_world + trunk_body
    m = base_mass[w] + added
    body_mass[b] = m
    body_inv_mass[b] = 1.0 / m
    body_com[b] = base_com[w] + wp.vec3(dx, dy, dz)
    for i in range(dr_shapes.shape[1]):
        s = dr_shapes[w, i]
        if s >= 0:
            shape_mu[s] = mu
    priv_params[w, 0] = added
    priv_params[w, 1] = dx
    priv_params[w, 2] = dy
    priv_params[w, 3] = dz
    priv_params[w, 4] = mu
    if begin:
        slot[w] = c
        cursor[w] = c + 1
    else:
        slot[w] = -1


@wp.kernel
def end_waiting_kernel(
    slot: wp.array[wp.int32],
    cursor: wp.array[wp.int32],
    lengths: wp.array[wp.int32],
    # output
    done: wp.array[wp.bool],
):
    """End the step of every world waiting to start its next scheduled episode (``slot`` -1, queue not done)."""
    w = wp.tid()
    if slot[w] < 0 and cursor[w] < lengths[w]:
        done[w] = True


@wp.func
def _unwrap_near(a: float, ref: float) -> float:
    """``a`` [rad] plus the multiple of 2 pi that brings it nearest to ``ref``."""
    return a + 6.283185307179586 * wp.round((ref - a) / 6.283185307179586)


@wp.func
def rpy_near(q: wp.quat, ref: wp.vec3) -> wp.vec3:
    """The roll-pitch-yaw (``R = Rz(y) Ry(p) Rx(r)``) of the rotation ``q`` nearest to ``ref`` [rad]: of the two
    Euler triples of a rotation, each angle unwrapped to ``ref``'s, the closer one; within about 0.06 deg of the
    gimbal lock (pitch +-pi/2, where only roll - yaw or roll + yaw is defined) the yaw stays ``ref``'s."""
    m = wp.quat_to_matrix(q)
    cp = wp.sqrt(m[2, 1] * m[2, 1] + m[2, 2] * m[2, 2])
    p = wp.atan2(-m[2, 0], cp)  # not asin: float32's asin near +-1 is off by up to 5e-4 rad
    out = wp.vec3(0.0, 0.0, 0.0)
    if cp < 1.0e-3:
        y = ref[2]
        r = 0.0
        if m[2, 0] < 0.0:  # pitch +pi/2: R01 = sin(r - y), R11 = cos(r - y)
            r = y + wp.atan2(m[0, 1], m[1, 1])
        else:  # pitch -pi/2: R01 = -sin(r + y), R11 = cos(r + y)
            r = wp.atan2(-m[0, 1], m[1, 1]) - y
        out = wp.vec3(_unwrap_near(r, ref[0]), p, y)
    else:
        r = wp.atan2(m[2, 1], m[2, 2])
        y = wp.atan2(m[1, 0], m[0, 0])
        a = wp.vec3(_unwrap_near(r, ref[0]), _unwrap_near(p, ref[1]), _unwrap_near(y, ref[2]))
        b = wp.vec3(
            _unwrap_near(r + 3.141592653589793, ref[0]),
            _unwrap_near(3.141592653589793 - p, ref[1]),
            _unwrap_near(y + 3.141592653589793, ref[2]),
        )
        da = wp.abs(a[0] - ref[0]) + wp.abs(a[1] - ref[1]) + wp.abs(a[2] - ref[2])
        db = wp.abs(b[0] - ref[0]) + wp.abs(b[1] - ref[1]) + wp.abs(b[2] - ref[2])
        out = wp.where(db < da, b, a)
    return out


@wp.func
def turn_rpy_in_own_frame(rpy: wp.vec3, w: wp.vec3) -> wp.vec3:
    """The roll-pitch-yaw [rad] of ``R(rpy) exp(w)``: the orientation ``rpy`` turned by the rotation vector ``w``
    [rad] given in its own frame, as the Euler triple nearest to ``rpy`` (:func:`rpy_near`)."""
    angle = wp.length(w)
    dq = wp.quat_identity()
    if angle > 1.0e-9:
        dq = wp.quat_from_axis_angle(w / angle, angle)
    return rpy_near(_quat_from_rpy(rpy[0], rpy[1], rpy[2]) * dq, rpy)


@wp.kernel
def decode_hl_actions_kernel(
    actions: wp.array2d[float],
    pos_clip: float,
    rot_clip: float,
    rot_in_goal_frame: bool,
    goal_lo: wp.vec3,
    goal_hi: wp.vec3,
    vx_max: float,
    yaw_max: float,
    gripper_coord: int,
    coords_per_world: int,
    gripper_open: float,
    gripper_closed: float,
    # output
    goal_pos: wp.array[wp.vec3],
    goal_rpy: wp.array[wp.vec3],
    commands: wp.array2d[float],
    joint_target_q: wp.array[float],
    flags: wp.array2d[wp.int32],
    last_action: wp.array2d[float],
):
    """Apply one high-level action per world (``N_HL_ACTIONS``): accumulate the clipped EE-goal increments in the goal
    frame and clip the goal to the workspace box (the rotation increment added to the goal's rpy, or with
    ``rot_in_goal_frame`` applied as a rotation vector in the goal orientation's own frame,
    :func:`turn_rpy_in_own_frame`), set the gripper's joint target, clip the base commands and zero
    them both when they do not make the LLP walk (:func:`~dqwarp.kernels.locomotion.is_walking`, the rule its
    training zeroes commands by; DQ's ``--small_value_set_zero``): the LLP was trained with exact zeros for
    standing and never saw a nonzero command with its walking flag off."""
    env_id = wp.tid()
    a0 = wp.clamp(actions[env_id, 0], -pos_clip, pos_clip)
    a1 = wp.clamp(actions[env_id, 1], -pos_clip, pos_clip)
    a2 = wp.clamp(actions[env_id, 2], -pos_clip, pos_clip)
    p = goal_pos[env_id] + wp.vec3(a0, a1, a2)
    goal_pos[env_id] = wp.vec3(
        wp.clamp(p[0], goal_lo[0], goal_hi[0]),
        wp.clamp(p[1], goal_lo[1], goal_hi[1]),
        wp.clamp(p[2], goal_lo[2], goal_hi[2]),
    )
    w = wp.vec3(
        wp.clamp(actions[env_id, 3], -rot_clip, rot_clip),
        wp.clamp(actions[env_id, 4], -rot_clip, rot_clip),
        wp.clamp(actions[env_id, 5], -rot_clip, rot_clip),
    )
    r = goal_rpy[env_id]
    if rot_in_goal_frame:
        goal_rpy[env_id] = turn_rpy_in_own_frame(r, w)
    else:
        goal_rpy[env_id] = r + w
    closed = actions[env_id, 6] < 0.0
    tq = gripper_open
    if closed:
        tq = gripper_closed
    joint_target_q[env_id * coords_per_world + gripper_coord] = tq
    flags[env_id, F_CLOSED] = wp.where(closed, 1, 0)
    vx = wp.clamp(actions[env_id, 7], -vx_max, vx_max)
    yaw = wp.clamp(actions[env_id, 8], -yaw_max, yaw_max)
    if not is_walking(vx, yaw):
        vx = 0.0
        yaw = 0.0
    commands[env_id, 0] = vx
    commands[env_id, 1] = yaw
    for i in range(N_HL_ACTIONS):
        last_action[env_id, i] = actions[env_id, i]


@wp.kernel
def goal_to_world_kernel(
    root_pose: wp.array2d[float],
    arm_base_offset: wp.vec3,
    goal_pos: wp.array[wp.vec3],
    goal_rpy: wp.array[wp.vec3],
    commands: wp.array2d[float],
    hold_if_standing: bool,
    # output
    ee_goal_pos: wp.array[wp.vec3],
    ee_goal_quat: wp.array[wp.quat],
):
    """World-frame EE goal from the goal-frame goal and the current trunk pose.

    Run once per high-level step after the action (``hold_if_standing`` False: every world) and before every
    low-level step with ``hold_if_standing`` True: worlds whose base commands are both zero keep the world goal of
    the decision, so that the arm's IK holds the EE still while the trunk sways; walking worlds carry it along.
    """
    env_id = wp.tid()
    if hold_if_standing and commands[env_id, 0] == 0.0 and commands[env_id, 1] == 0.0:
        return
    f = _frame(root_pose, env_id, arm_base_offset)
    r = goal_rpy[env_id]
    ee_goal_pos[env_id] = wp.transform_point(f, goal_pos[env_id])
    ee_goal_quat[env_id] = wp.transform_get_rotation(f) * _quat_from_rpy(r[0], r[1], r[2])


@wp.kernel
def set_harness_reference_kernel(
    reset_mask: wp.array[wp.bool],
    root_pose: wp.array2d[float],
    drop: float,
    # output
    ref_pos: wp.array[wp.vec3],
    ref_quat: wp.array[wp.quat],
):
    """Harness reference of the reset worlds: the trunk's spawn pose, ``drop`` [m] lower (standing height)."""
    env_id = wp.tid()
    if not reset_mask[env_id]:
        return
    ref_pos[env_id] = wp.vec3(root_pose[env_id, 0], root_pose[env_id, 1], root_pose[env_id, 2] - drop)
    ref_quat[env_id] = wp.quat(root_pose[env_id, 3], root_pose[env_id, 4], root_pose[env_id, 5], root_pose[env_id, 6])


@wp.kernel
def compute_outcomes_kernel(
    object_pose: wp.array2d[float],
    platform_pose: wp.array2d[float],
    ee_pose: wp.array2d[float],
    dof_pos: wp.array2d[float],
    dof_vel: wp.array2d[float],
    gripper_col: int,
    gripper_closed_q: float,
    contact_flags: wp.array2d[wp.int32],
    rest_height: wp.array[float],
    platform_half_height: float,
    robot_terminated: wp.array[wp.bool],
    lift_margin: float,
    closed_eps: float,
    grip_settle_speed: float,
    hold_steps: int,
    attempt_radius: float,
    near_radius: float,
    far_radius: float,
    retreat_distance: float,
    fall_margin: float,
    max_steps: int,
    # output
    flags: wp.array2d[wp.int32],
    counts: wp.array2d[wp.int32],
    min_dist: wp.array[float],
    done: wp.array[wp.bool],
):
    """Advance every world's outcome state by one high-level step (definitions in the module docstring).

    Args:
        object_pose, platform_pose, ee_pose: (N, 7) world poses (position [m], quaternion x, y, z, w).
        dof_pos, dof_vel: (N, 19) robot joint positions [rad] and velocities [rad/s]; column ``gripper_col`` is the
            gripper (closed at ``gripper_closed_q``).
        contact_flags: (N, 4) int, the object touches (fixed jaw, moving jaw, platform, ground) in the last
            physics step (:class:`dqwarp.contacts.ObjectContacts`).
        rest_height: (N,) height [m] of the object's origin above the platform's top when resting on it.
        platform_half_height: Half the platform's height [m].
        robot_terminated: (N,) the low-level task's fall flag of this step.
        flags: (N, N_FLAGS) int flags, counts: (N, N_COUNTS) int counters (``F_*``, ``C_*``).
        min_dist: (N,) smallest EE-object distance [m] of the episode so far (before a success).
        done: (N,) episode ended this step.
    """
    env_id = wp.tid()
    step = counts[env_id, C_STEP] + 1
    counts[env_id, C_STEP] = step
    po = wp.vec3(object_pose[env_id, 0], object_pose[env_id, 1], object_pose[env_id, 2])
    top = platform_pose[env_id, 2] + platform_half_height
    pe = wp.vec3(ee_pose[env_id, 0], ee_pose[env_id, 1], ee_pose[env_id, 2])
    d = wp.length(po - pe)
    closed = flags[env_id, F_CLOSED] == 1
    grip = gripping(flags, dof_pos, contact_flags, env_id, gripper_col, gripper_closed_q, closed_eps)
    settled = wp.abs(dof_vel[env_id, gripper_col]) < grip_settle_speed
    free = contact_flags[env_id, 2] == 0 and contact_flags[env_id, 3] == 0
    lifted = po[2] - top - rest_height[env_id] > lift_margin
    held = grip and settled and free and lifted
    success = flags[env_id, F_SUCCESS] == 1
    if lifted and counts[env_id, C_FIRST_LIFT] < 0:
        counts[env_id, C_FIRST_LIFT] = step
    # F_CLOSED is this step's command (decode kernel), F_PREV_CLOSED the previous step's
    new_close = closed and flags[env_id, F_PREV_CLOSED] == 0
    if new_close and d < attempt_radius:
        counts[env_id, C_ATTEMPTS] = counts[env_id, C_ATTEMPTS] + 1
    if not success:
        # re-adjustments before the success: a second close, a re-approach, a retreat of the EE
        if new_close and flags[env_id, F_CLOSED_ONCE] == 1:
            flags[env_id, F_ADJUSTED] = 1
        if d < near_radius:
            flags[env_id, F_NEAR] = 1
        if flags[env_id, F_NEAR] == 1 and d > far_radius:
            flags[env_id, F_REAPPROACH] = 1
            flags[env_id, F_ADJUSTED] = 1
        m = wp.min(min_dist[env_id], d)
        min_dist[env_id] = m
        if m < attempt_radius and d > m + retreat_distance:
            flags[env_id, F_ADJUSTED] = 1
    if new_close:
        flags[env_id, F_CLOSED_ONCE] = 1
    flags[env_id, F_PREV_CLOSED] = wp.where(closed, 1, 0)
    if held:
        counts[env_id, C_HELD] = counts[env_id, C_HELD] + 1
        flags[env_id, F_WAS_HELD] = 1
    else:
        if flags[env_id, F_WAS_HELD] == 1 and not success:
            flags[env_id, F_DROPPED] = 1
        counts[env_id, C_HELD] = 0
    if not success and counts[env_id, C_HELD] >= hold_steps:
        success = True
        flags[env_id, F_SUCCESS] = 1
        counts[env_id, C_SUCCESS_STEP] = step - hold_steps + 1
        counts[env_id, C_HOLD_END] = step
        if flags[env_id, F_ADJUSTED] == 0:
            flags[env_id, F_ONE_SHOT] = 1
    fell_off = (not held) and po[2] < top - fall_margin
    if fell_off and not success:
        flags[env_id, F_FELL_OFF] = 1
    if robot_terminated[env_id] and not success:
        flags[env_id, F_ROBOT_FELL] = 1
    end = success or flags[env_id, F_FELL_OFF] == 1 or flags[env_id, F_ROBOT_FELL] == 1
    if not end and step >= max_steps:
        flags[env_id, F_TIME_OUT] = 1
        end = True
    done[env_id] = end


@wp.kernel
def compute_bench_obs_kernel(
    gathered: GatheredState,
    default_pos: wp.array[float],
    policy_to_newton: wp.array[int],
    body_qd: wp.array[wp.spatial_vector],
    object_body: int,
    bodies_per_world: int,
    arm_base_offset: wp.vec3,
    goal_pos: wp.array[wp.vec3],
    goal_rpy: wp.array[wp.vec3],
    commands: wp.array2d[float],
    flags: wp.array2d[wp.int32],
    last_action: wp.array2d[float],
    grasp_poses: wp.array2d[wp.transform],
    grasp_valid: wp.array2d[wp.float32],
    grasp_width: wp.array2d[wp.float32],
    # output
    teacher: wp.array2d[float],
    proprio: wp.array2d[float],
    grasps: wp.array3d[float],
):
    """Observation groups of the high-level task, all in the robot (goal) frame.

    ``teacher`` (N, TEACHER_DIM = 86): object position [m] (3), quaternion (4, x y z w, w >= 0), linear [m/s] (3)
    and angular [rad/s] (3) velocity; platform position (3); base linear velocity (3); then the ``proprio`` block.
    ``proprio`` (N, PROPRIO_DIM = 67), what the student may see: EE position (3) and quaternion (4), EE goal position
    (3) and rpy (3), gripper joint [rad] (1) and command (1: closed), base commands (2), roll and pitch (2), base
    angular velocity (3, base frame), leg and arm joint positions minus default (18, policy order), their velocities
    x 0.05 (18), last high-level action (9).
    ``grasps`` (N, K, GRASP_FEATURES): each bank grasp re-posed with the object's current pose: position (3),
    approach axis (3), closing axis (3), valid (1), width [m] (1, the separation of its two contacts).
    """
    env_id = wp.tid()
    root_pose = gathered.root_pose
    root_vel = gathered.root_vel
    dof_pos = gathered.dof_pos
    dof_vel = gathered.dof_vel
    ee_pose = gathered.ee_pose
    platform_pose = gathered.platform_pose
    object_pose = gathered.object_pose
    f = _frame(root_pose, env_id, arm_base_offset)
    fi = wp.transform_inverse(f)
    qf = wp.transform_get_rotation(f)
    xo = _pose(object_pose, env_id)
    po = wp.transform_point(fi, wp.transform_get_translation(xo))
    qo = wp.quat_inverse(qf) * wp.transform_get_rotation(xo)
    if qo[3] < 0.0:
        qo = wp.quat(-qo[0], -qo[1], -qo[2], -qo[3])
    v = body_qd[env_id * bodies_per_world + object_body]
    vo = wp.quat_rotate_inv(qf, wp.vec3(v[0], v[1], v[2]))
    wo = wp.quat_rotate_inv(qf, wp.vec3(v[3], v[4], v[5]))
    pp = wp.transform_point(fi, wp.vec3(platform_pose[env_id, 0], platform_pose[env_id, 1], platform_pose[env_id, 2]))
    vb = wp.quat_rotate_inv(qf, wp.vec3(root_vel[env_id, 0], root_vel[env_id, 1], root_vel[env_id, 2]))
    k = 0
    for i in range(3):
        teacher[env_id, k + i] = po[i]
    k += 3
    for i in range(4):
        teacher[env_id, k + i] = qo[i]
    k += 4
    for i in range(3):
        teacher[env_id, k + i] = vo[i]
        teacher[env_id, k + 3 + i] = wo[i]
        teacher[env_id, k + 6 + i] = pp[i]
        teacher[env_id, k + 9 + i] = vb[i]
    k += 12
    # proprioception (shared by the teacher and the student)
    xe = _pose(ee_pose, env_id)
    pe = wp.transform_point(fi, wp.transform_get_translation(xe))
    qe = wp.quat_inverse(qf) * wp.transform_get_rotation(xe)
    if qe[3] < 0.0:
        qe = wp.quat(-qe[0], -qe[1], -qe[2], -qe[3])
    bq = wp.quat(root_pose[env_id, 3], root_pose[env_id, 4], root_pose[env_id, 5], root_pose[env_id, 6])
    rp = _roll_pitch(bq)
    wb = wp.quat_rotate_inv(bq, wp.vec3(root_vel[env_id, 3], root_vel[env_id, 4], root_vel[env_id, 5]))
    g = goal_pos[env_id]
    r = goal_rpy[env_id]
    j = 0
    for i in range(3):
        proprio[env_id, j + i] = pe[i]
    j += 3
    for i in range(4):
        proprio[env_id, j + i] = qe[i]
    j += 4
    for i in range(3):
        proprio[env_id, j + i] = g[i]
        proprio[env_id, j + 3 + i] = r[i]
    j += 6
    gcol = policy_to_newton[18]
    proprio[env_id, j] = dof_pos[env_id, gcol]
    proprio[env_id, j + 1] = wp.float32(flags[env_id, F_CLOSED])
    proprio[env_id, j + 2] = commands[env_id, 0]
    proprio[env_id, j + 3] = commands[env_id, 1]
    proprio[env_id, j + 4] = rp[0]
    proprio[env_id, j + 5] = rp[1]
    j += 6
    for i in range(3):
        proprio[env_id, j + i] = wb[i]
    j += 3
    for i in range(18):
        c = policy_to_newton[i]
        proprio[env_id, j + i] = dof_pos[env_id, c] - default_pos[c]
        proprio[env_id, j + 18 + i] = 0.05 * dof_vel[env_id, c]
    j += 36
    for i in range(N_HL_ACTIONS):
        proprio[env_id, j + i] = last_action[env_id, i]
    for i in range(PROPRIO_DIM):
        teacher[env_id, k + i] = proprio[env_id, i]
    # grasp candidates re-posed with the object
    xr = wp.transform_multiply(fi, xo)
    for c in range(grasp_poses.shape[1]):
        xg = wp.transform_multiply(xr, grasp_poses[env_id, c])
        p = wp.transform_get_translation(xg)
        q = wp.transform_get_rotation(xg)
        ax = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
        az = wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0))
        for i in range(3):
            grasps[env_id, c, i] = p[i]
            grasps[env_id, c, 3 + i] = ax[i]
            grasps[env_id, c, 6 + i] = az[i]
        grasps[env_id, c, 9] = grasp_valid[env_id, c]
        grasps[env_id, c, 10] = grasp_width[env_id, c]
