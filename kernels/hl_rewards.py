"""High-level (teacher) rewards of DQ-Bench: every term in one kernel, one thread per world.

Definitions, weights and the choices where the paper and the authors' code disagree: ``docs/teacher.md``. The
task (:class:`dqwarp.tasks.dqbench.BenchTask`) launches :func:`compute_hl_rewards_kernel` once per high-level step,
after the episode outcomes (``dqwarp.kernels.dqbench.compute_outcomes_kernel``, whose ``held`` counter and grip
test it reads), and :func:`reset_hl_rewards_kernel` at every episode start.

Staged task terms, exactly one stage per world and step: **completion** while the object is held (the success's
hold), else **lift** while the jaws grip it, else **approach**. Assistant terms are added in every stage. The
sum has no time-step scale (one high-level step is the unit, as the original's).
"""

import warp as wp

from dqwarp.kernels.dqbench import C_HELD, F_SUCCESS, F_YAW_LIMIT, N_HL_ACTIONS, _pose, gripping
from dqwarp.kernels.terrain import terrain_height

wp.set_module_options({"enable_backward": False})

N_ARM = 6
ARM_START = 12
"""The arm's joints are columns ``ARM_START : ARM_START + N_ARM`` of the policy order (``policy_to_newton``)."""

# reward term columns (order = dqwarp.tasks.dqbench.HL_REWARD_TERMS)
APPROACH = 0
LIFT = 1
COMPLETION = 2
ACC = 3
COMMAND = 4
ACTION_RATE = 5
EE_ORN = 6
BASE_ORN = 7
BASE_APPROACH = 8
BASE_HEIGHT = 9
YAW = 10
N_HL_TERMS = 11

# per-world reward state (columns of ``state``)
S_MIN_DIST = 0
"""Smallest EE-object distance [m] of the episode so far (approach)."""
S_MAX_HEIGHT = 1
"""Largest lift of the object above its resting height on the platform [m] of the episode so far (lift)."""
S_YAW0 = 2
"""Trunk yaw [rad] at the episode's start."""
S_ARM_VEL = 3
"""Arm joint velocities [rad/s] of the previous high-level step (6 columns, policy order)."""
S_ACTION = S_ARM_VEL + N_ARM
"""Previous raw high-level action (``N_HL_ACTIONS`` columns)."""
N_STATE = S_ACTION + N_HL_ACTIONS

_vec_terms = wp.types.vector(length=N_HL_TERMS, dtype=float)


@wp.func
def yaw_of(q: wp.quat) -> float:
    """Heading [rad] of a quaternion (x, y, z, w): the angle of its x axis in the horizontal plane."""
    fx = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
    fy = 2.0 * (q[0] * q[1] + q[3] * q[2])
    return wp.atan2(fy, fx)


@wp.func
def wrap_angle(a: float) -> float:
    """An angle [rad] wrapped to [-pi, pi]."""
    return wp.atan2(wp.sin(a), wp.cos(a))


@wp.func
def _lift_height(
    object_pose: wp.array2d[float],
    platform_pose: wp.array2d[float],
    env_id: int,
    platform_half_height: float,
    rest_height: float,
) -> float:
    """The object's origin above its resting height on the platform's top [m] (0 resting, the outcomes' lift)."""
    return object_pose[env_id, 2] - platform_pose[env_id, 2] - platform_half_height - rest_height


@wp.func
def _distance(ee_pose: wp.array2d[float], object_pose: wp.array2d[float], env_id: int) -> float:
    pe = wp.vec3(ee_pose[env_id, 0], ee_pose[env_id, 1], ee_pose[env_id, 2])
    po = wp.vec3(object_pose[env_id, 0], object_pose[env_id, 1], object_pose[env_id, 2])
    return wp.length(po - pe)


@wp.kernel
def reset_hl_rewards_kernel(
    mask: wp.array[wp.bool],
    root_pose: wp.array2d[float],
    dof_vel: wp.array2d[float],
    policy_to_newton: wp.array[int],
    ee_pose: wp.array2d[float],
    object_pose: wp.array2d[float],
    platform_pose: wp.array2d[float],
    platform_half_height: float,
    rest_height: wp.array[float],
    # output
    state: wp.array2d[float],
):
    """Episode start of the masked worlds: the running minimum distance and maximum lift start at their values
    now (no reward for where the episode begins), the initial yaw is the trunk's, the previous arm velocity the
    current one, the previous action zero (the task's last action after a reset)."""
    env_id = wp.tid()
    if not mask[env_id]:
        return
    state[env_id, S_MIN_DIST] = _distance(ee_pose, object_pose, env_id)
    state[env_id, S_MAX_HEIGHT] = _lift_height(
        object_pose, platform_pose, env_id, platform_half_height, rest_height[env_id]
    )
    bq = wp.quat(root_pose[env_id, 3], root_pose[env_id, 4], root_pose[env_id, 5], root_pose[env_id, 6])
    state[env_id, S_YAW0] = yaw_of(bq)
    for i in range(N_ARM):
        state[env_id, S_ARM_VEL + i] = dof_vel[env_id, policy_to_newton[ARM_START + i]]
    for i in range(N_HL_ACTIONS):
        state[env_id, S_ACTION + i] = 0.0


@wp.kernel
def compute_hl_rewards_kernel(
    root_pose: wp.array2d[float],
    dof_pos: wp.array2d[float],
    dof_vel: wp.array2d[float],
    policy_to_newton: wp.array[int],
    gripper_col: int,
    gripper_closed_q: float,
    closed_eps: float,
    ee_pose: wp.array2d[float],
    object_pose: wp.array2d[float],
    platform_pose: wp.array2d[float],
    platform_half_height: float,
    rest_height: wp.array[float],
    contact_flags: wp.array2d[wp.int32],
    counts: wp.array2d[wp.int32],
    commands: wp.array2d[float],
    actions: wp.array2d[float],
    heights: wp.array3d[float],
    half_x: float,
    half_y: float,
    arm_base_offset: wp.vec3,
    weights: wp.array[float],
    lift_margin: float,
    command_radius: float,
    base_distance: float,
    base_height_target: float,
    yaw_penalty_angle: float,
    yaw_limit: float,
    # output
    state: wp.array2d[float],
    flags: wp.array2d[wp.int32],
    reward_terms: wp.array2d[float],
    reward: wp.array[float],
    done: wp.array[wp.bool],
):
    """The high-level reward of one step per world, its weighted terms, and the yaw termination.

    Args:
        root_pose: (N, 7) trunk pose (position [m], quaternion x, y, z, w), world frame.
        dof_pos, dof_vel: (N, 19) joint positions [rad] and velocities [rad/s], Newton order; ``policy_to_newton``
            (19,) maps the policy order to it (arm = policy columns 12-17); ``gripper_col`` is the gripper.
        gripper_closed_q, closed_eps: the grip test's closed joint angle and margin [rad]
            (:func:`~dqwarp.kernels.dqbench.gripping`).
        ee_pose, object_pose, platform_pose: (N, 7) world poses.
        platform_half_height: half the platform's height [m]; rest_height (N,) the object's resting height [m].
        contact_flags: (N, 4) the object's contacts (fixed jaw, moving jaw, platform, ground).
        counts: (N, N_COUNTS) the outcome counters after this step's outcomes (``C_HELD``: held steps in a row).
        commands: (N, 2) base commands [m/s, rad/s] after clipping and zeroing.
        actions: (N, 9) this step's raw high-level action.
        heights, half_x, half_y: terrain node heights (N, rows, cols) [m] and half extents [m].
        arm_base_offset: the arm base in the trunk frame [m].
        weights: (N_HL_TERMS,) term weights.
        lift_margin: lift [m] above which the object counts as lifted (the success's).
        command_radius: the command term acts while the object is this close [m] to the arm base (horizontally).
        base_distance: the base-approach term peaks at this horizontal trunk-object distance [m].
        base_height_target: trunk height above the terrain [m] the base-height term pays for.
        yaw_penalty_angle: the yaw term acts beyond this turn from the initial yaw [rad].
        yaw_limit: the episode ends beyond this turn [rad] (``F_YAW_LIMIT``); 0 or less: never.
        state: (N, N_STATE) running reward state (``S_*``), read and advanced.
        flags: (N, N_FLAGS) outcome flags; ``F_YAW_LIMIT`` is set here.
        reward_terms: (N, N_HL_TERMS) weighted terms; reward: (N,) their sum (0 if not finite).
        done: (N,) set for worlds that hit the yaw limit before a success.
    """
    env_id = wp.tid()
    xb = _pose(root_pose, env_id)
    bp = wp.transform_get_translation(xb)
    bq = wp.transform_get_rotation(xb)
    po = wp.vec3(object_pose[env_id, 0], object_pose[env_id, 1], object_pose[env_id, 2])
    xe = _pose(ee_pose, env_id)
    pe = wp.transform_get_translation(xe)
    to_obj = po - pe
    d = wp.length(to_obj)
    h = _lift_height(object_pose, platform_pose, env_id, platform_half_height, rest_height[env_id])
    grip = gripping(flags, dof_pos, contact_flags, env_id, gripper_col, gripper_closed_q, closed_eps)
    held = counts[env_id, C_HELD] > 0
    d_min = state[env_id, S_MIN_DIST]
    h_max = state[env_id, S_MAX_HEIGHT]

    # staged task terms: one stage per step
    approach = wp.float32(0.0)
    lift = wp.float32(0.0)
    completion = wp.float32(0.0)
    if held:
        completion = 1.0
    elif grip:
        lift = wp.tanh(10.0 * wp.max(h - h_max, 0.0))
    else:
        approach = wp.tanh(10.0 * wp.max(d_min - d, 0.0))
    state[env_id, S_MIN_DIST] = wp.min(d_min, d)
    state[env_id, S_MAX_HEIGHT] = wp.max(h_max, h)

    # arm joint acceleration over the step, and the action rate
    dv2 = wp.float32(0.0)
    for i in range(N_ARM):
        v = dof_vel[env_id, policy_to_newton[ARM_START + i]]
        dv = v - state[env_id, S_ARM_VEL + i]
        dv2 += dv * dv
        state[env_id, S_ARM_VEL + i] = v
    da2 = wp.float32(0.0)
    for i in range(N_HL_ACTIONS):
        a = actions[env_id, i]
        da = a - state[env_id, S_ACTION + i]
        da2 += da * da
        state[env_id, S_ACTION + i] = a

    # base command near the object: stand still to grasp
    pa = wp.transform_point(xb, arm_base_offset)
    command = wp.float32(0.0)
    if wp.length(wp.vec2(po[0] - pa[0], po[1] - pa[1])) < command_radius:
        vx = wp.abs(commands[env_id, 0])
        command = -vx + 0.25 * wp.exp(-vx)

    # the EE's approach axis toward the object
    ee_orn = wp.float32(0.0)
    if d > 0.01:
        ee_orn = wp.dot(wp.quat_rotate(wp.transform_get_rotation(xe), wp.vec3(1.0, 0.0, 0.0)), to_obj / d)

    # the trunk's heading toward the object and its distance to it (horizontal)
    fwd = wp.quat_rotate(bq, wp.vec3(1.0, 0.0, 0.0))
    f2 = wp.vec2(fwd[0], fwd[1])
    o2 = wp.vec2(po[0] - bp[0], po[1] - bp[1])
    dxy = wp.length(o2)
    base_orn = wp.float32(0.0)
    if wp.length(f2) > 1.0e-6 and dxy > 1.0e-6:
        base_orn = wp.dot(f2 / wp.length(f2), o2 / dxy)

    # trunk height while the object is gripped and lifted
    base_height = wp.float32(0.0)
    if grip and h > lift_margin:
        hb = bp[2] - terrain_height(heights, env_id, half_x, half_y, bp[0], bp[1])
        base_height = wp.exp(-wp.abs(hb - base_height_target))

    # turning away from the initial heading
    turn = wp.abs(wrap_angle(yaw_of(bq) - state[env_id, S_YAW0]))
    yaw = wp.float32(0.0)
    if turn > yaw_penalty_angle:
        yaw = wp.tanh(turn)
    if yaw_limit > 0.0 and turn > yaw_limit and flags[env_id, F_SUCCESS] == 0:
        flags[env_id, F_YAW_LIMIT] = 1
        done[env_id] = True

    r = _vec_terms(
        approach,
        lift,
        completion,
        1.0 - wp.exp(-wp.sqrt(dv2)),
        command,
        1.0 - wp.exp(-wp.sqrt(da2)),
        ee_orn,
        base_orn,
        1.0 + wp.tanh(-10.0 * wp.abs(dxy - base_distance)),
        base_height,
        yaw,
    )
    total = wp.float32(0.0)
    for k in range(N_HL_TERMS):
        v = r[k] * weights[k]
        reward_terms[env_id, k] = v
        total += v
    if not wp.isfinite(total):
        total = 0.0
    reward[env_id] = total
