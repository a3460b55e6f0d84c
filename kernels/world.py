"""Warp kernels of the simulated world: platform wrench, state views, resets, health checks, solver warnings.

One thread per world (``world_id = wp.tid()``). Per-world layouts are contiguous: world ``w`` owns bodies
``[w * bodies_per_world, (w + 1) * bodies_per_world)`` and likewise for joint coordinates and dofs.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.struct
class GatheredState:
    """The per-world state that :func:`gather_world_state_kernel` writes at the end of every control step, for the
    task kernels that read it (N worlds, J = 19 robot joints in Newton order).

    Attributes:
        root_pose: (N, 7) trunk position [m] and quaternion (x, y, z, w), world frame.
        root_vel: (N, 6) trunk linear [m/s] and angular [rad/s] velocity (Newton free-joint convention).
        dof_pos: (N, J) robot joint positions [rad].
        dof_vel: (N, J) robot joint velocities [rad/s].
        ee_pose: (N, 7) end-effector point [m] and link06 orientation (x, y, z, w).
        platform_pose: (N, 7) platform body pose (zeros in worlds without objects).
        object_pose: (N, 7) object body pose (zeros in worlds without objects).
    """

    root_pose: wp.array2d[float]
    root_vel: wp.array2d[float]
    dof_pos: wp.array2d[float]
    dof_vel: wp.array2d[float]
    ee_pose: wp.array2d[float]
    platform_pose: wp.array2d[float]
    object_pose: wp.array2d[float]


@wp.func
def rotation_error(q: wp.quat, q_ref: wp.quat) -> wp.vec3:
    """Rotation vector [rad] that takes ``q`` to ``q_ref`` (world frame)."""
    dq = q_ref * wp.quat_inverse(q)
    if dq[3] < 0.0:
        dq = wp.quat(-dq[0], -dq[1], -dq[2], -dq[3])
    axis = wp.vec3(dq[0], dq[1], dq[2])
    s = wp.length(axis)
    if s < 1.0e-9:
        return 2.0 * axis
    return axis * (2.0 * wp.atan2(s, dq[3]) / s)


@wp.kernel
def apply_platform_wrench_kernel(
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    platform_body: int,
    bodies_per_world: int,
    ref_pos: wp.array[wp.vec3],
    ref_vel: wp.array[wp.vec3],
    ref_quat: wp.array[wp.quat],
    mass: float,
    gravity: float,
    kp_lin: float,
    kd_lin: float,
    kp_ang: float,
    kd_ang: float,
    max_force: float,
    # output
    body_f: wp.array[wp.spatial_vector],
):
    """PD wrench [N, N m] on each world's platform towards its reference pose, plus gravity compensation."""
    world_id = wp.tid()
    b = world_id * bodies_per_world + platform_body
    x = body_q[b]
    v = body_qd[b]
    p = wp.transform_get_translation(x)
    q = wp.transform_get_rotation(x)
    lin_v = wp.vec3(v[0], v[1], v[2])
    ang_v = wp.vec3(v[3], v[4], v[5])
    f = kp_lin * (ref_pos[world_id] - p) + kd_lin * (ref_vel[world_id] - lin_v) + wp.vec3(0.0, 0.0, mass * gravity)
    fn = wp.length(f)
    if fn > max_force:
        f = f * (max_force / fn)
    t = kp_ang * rotation_error(q, ref_quat[world_id]) - kd_ang * ang_v
    body_f[b] = wp.spatial_vector(f, t)


@wp.kernel
def gather_world_state_kernel(
    joint_q: wp.array[float],
    joint_qd: wp.array[float],
    body_q: wp.array[wp.transform],
    coords_per_world: int,
    dofs_per_world: int,
    bodies_per_world: int,
    robot_coords: int,
    ee_body: int,
    ee_offset: wp.vec3,
    platform_body: int,
    object_body: int,
    diverged: wp.array[wp.bool],
    # output
    root_pose: wp.array2d[float],
    root_vel: wp.array2d[float],
    dof_pos: wp.array2d[float],
    dof_vel: wp.array2d[float],
    ee_pose: wp.array2d[float],
    platform_pose: wp.array2d[float],
    object_pose: wp.array2d[float],
    nonfinite: wp.array[wp.bool],
):
    """Copy each world's state into fixed per-world buffers and flag worlds whose state is not finite, or that the
    physics backend reported as diverged (``diverged``, MuJoCo C's in-place resets).

    Poses are (px, py, pz, qx, qy, qz, qw) [m]; root velocity is (v, w) [m/s, rad/s] as in ``joint_qd``.
    """
    w = wp.tid()
    c0 = w * coords_per_world
    d0 = w * dofs_per_world
    bad = False
    for i in range(7):
        root_pose[w, i] = joint_q[c0 + i]
        bad = bad or not wp.isfinite(joint_q[c0 + i])
    for i in range(6):
        root_vel[w, i] = joint_qd[d0 + i]
        bad = bad or not wp.isfinite(joint_qd[d0 + i])
    for i in range(robot_coords - 7):
        dof_pos[w, i] = joint_q[c0 + 7 + i]
        dof_vel[w, i] = joint_qd[d0 + 6 + i]
        bad = bad or not (wp.isfinite(joint_q[c0 + 7 + i]) and wp.isfinite(joint_qd[d0 + 6 + i]))
    xe = body_q[w * bodies_per_world + ee_body]
    pe = wp.transform_point(xe, ee_offset)
    qe = wp.transform_get_rotation(xe)
    for i in range(3):
        ee_pose[w, i] = pe[i]
    for i in range(4):
        ee_pose[w, 3 + i] = qe[i]
    if platform_body >= 0:
        xp = body_q[w * bodies_per_world + platform_body]
        xo = body_q[w * bodies_per_world + object_body]
        for i in range(7):
            platform_pose[w, i] = xp[i]
            object_pose[w, i] = xo[i]
            bad = bad or not (wp.isfinite(xp[i]) and wp.isfinite(xo[i]))
    nonfinite[w] = bad or diverged[w]


@wp.kernel
def reset_worlds_kernel(
    mask: wp.array[wp.bool],
    default_q: wp.array2d[float],
    root_pose: wp.array2d[float],
    platform_pos: wp.array[wp.vec3],
    object_pos: wp.array[wp.vec3],
    coords_per_world: int,
    dofs_per_world: int,
    robot_coords: int,
    # output
    joint_q: wp.array[float],
    joint_qd: wp.array[float],
    joint_target: wp.array[float],
    ref_pos: wp.array[wp.vec3],
    ref_vel: wp.array[wp.vec3],
    diverged: wp.array[wp.bool],
):
    """Reset the masked worlds: robot at ``root_pose`` in its default joint pose (``joint_target`` too), platform and
    object at rest.

    ``default_q`` (num_worlds, coords_per_world) holds the per-world default coordinates; ``root_pose``
    (num_worlds, 7) the robot base pose; ``platform_pos``/``object_pos`` (num_worlds,) the platform and object
    centres [m] (both upright).
    """
    w = wp.tid()
    if not mask[w]:
        return
    diverged[w] = False
    c0 = w * coords_per_world
    d0 = w * dofs_per_world
    for i in range(coords_per_world):
        joint_q[c0 + i] = default_q[w, i]
    for i in range(7):
        joint_q[c0 + i] = root_pose[w, i]
    # the robot's PD targets start at the default pose too (the arm IK moves its targets from their last value)
    for i in range(7, robot_coords):
        joint_target[c0 + i] = default_q[w, i]
    for i in range(dofs_per_world):
        joint_qd[d0 + i] = 0.0
    ref_vel[w] = wp.vec3(0.0, 0.0, 0.0)
    if coords_per_world == robot_coords:
        return
    # platform free joint follows the robot's coordinates, then the object's
    pc = c0 + robot_coords
    oc = pc + 7
    for i in range(3):
        joint_q[pc + i] = platform_pos[w][i]
        joint_q[oc + i] = object_pos[w][i]
    for i in range(3):
        joint_q[pc + 3 + i] = 0.0
        joint_q[oc + 3 + i] = 0.0
    joint_q[pc + 6] = 1.0
    joint_q[oc + 6] = 1.0
    ref_pos[w] = platform_pos[w]


@wp.kernel
def push_state_to_batch_kernel(
    qpos: wp.array2d[float],
    qvel: wp.array2d[float],
    ctrl: wp.array2d[float],
    qfrc_applied: wp.array2d[float],
    xfrc_applied: wp.array2d[wp.spatial_vector],
    qpos_off: int,
    qvel_off: int,
    ctrl_off: int,
    qfrc_off: int,
    xfrc_off: int,
    # output
    batch_state: wp.array2d[wp.float64],
):
    """Copy one world's MuJoCo inputs (mujoco_warp's ``Data`` layout, float32) into its MuJoCo C batch row (float64).

    ``batch_state`` (num_worlds, nstate) is the ``mujoco.batch.Batch.state`` of the MuJoCo C backend; the offsets
    are the columns where each component starts in a row.
    """
    w = wp.tid()
    for i in range(qpos.shape[1]):
        batch_state[w, qpos_off + i] = wp.float64(qpos[w, i])
    for i in range(qvel.shape[1]):
        batch_state[w, qvel_off + i] = wp.float64(qvel[w, i])
        batch_state[w, qfrc_off + i] = wp.float64(qfrc_applied[w, i])
    for i in range(ctrl.shape[1]):
        batch_state[w, ctrl_off + i] = wp.float64(ctrl[w, i])
    for b in range(xfrc_applied.shape[1]):
        f = xfrc_applied[w, b]
        for k in range(6):
            batch_state[w, xfrc_off + 6 * b + k] = wp.float64(f[k])


@wp.kernel
def pull_state_from_batch_kernel(
    batch_state: wp.array2d[wp.float64],
    warning: wp.array3d[wp.int32],
    qpos_off: int,
    qvel_off: int,
    # output
    warning_seen: wp.array2d[wp.int32],
    diverged: wp.array[wp.bool],
    qpos: wp.array2d[float],
    qvel: wp.array2d[float],
):
    """Copy one world's integrated MuJoCo C state (float64) back into mujoco_warp's ``Data`` layout (float32).

    MuJoCo C answers a diverging simulation (warnings ``mjWARN_BADQPOS``, ``BADQVEL``, ``BADQACC``: rows 3-5 of
    ``warning[w]`` in ``mujoco.mjtWarning`` order, whose counts in column 1 rise) by resetting it to the model's
    ``qpos0`` in place. Such a world is marked in ``diverged`` (cleared by its next reset) and written back as NaN,
    so that :class:`~dqwarp.world.World` flags it non-finite and the task resets it as it does on mujoco_warp.
    """
    w = wp.tid()
    bad = False
    for k in range(3, 6):
        c = warning[w, k, 1]
        if c != warning_seen[w, k]:
            bad = True
            warning_seen[w, k] = c
    if bad:
        diverged[w] = True
    nan = wp.nan
    for i in range(qpos.shape[1]):
        if bad:
            qpos[w, i] = nan
        else:
            qpos[w, i] = float(batch_state[w, qpos_off + i])
    for i in range(qvel.shape[1]):
        if bad:
            qvel[w, i] = nan
        else:
            qvel[w, i] = float(batch_state[w, qvel_off + i])


@wp.kernel
def contact_flags_from_sensors_kernel(
    sensordata: wp.array2d[wp.float64],
    columns: wp.array2d[wp.int32],
    # output
    flags: wp.array2d[wp.int32],
):
    """Per world and role, 1 when any of the role's MuJoCo contact sensors (``columns[role]``: columns of
    ``sensordata``, -1 padded) found a contact, else 0. ``sensordata`` (num_worlds, nsensordata) is the MuJoCo C
    batch's; ``flags`` (num_worlds, roles)."""
    w = wp.tid()
    for r in range(columns.shape[0]):
        found = wp.float64(0.0)
        for k in range(columns.shape[1]):
            c = columns[r, k]
            if c >= 0:
                found += sensordata[w, c]
        if found > wp.float64(0.0):
            flags[w, r] = 1
        else:
            flags[w, r] = 0


@wp.kernel
def count_overflow_kernel(
    overflow: wp.array[wp.int32],
    # output
    counts: wp.array[wp.int64],
):
    """Add each world's overflow bitmask of the last physics step (mujoco_warp's ``Data.overflow``) to the counts:
    ``counts[b]`` (32,) gains 1 for every world whose bit ``b`` is set."""
    world_id = wp.tid()
    bits = overflow[world_id]
    if bits == 0:
        return
    for b in range(32):
        if (bits >> b) & 1 != 0:
            wp.atomic_add(counts, b, wp.int64(1))
