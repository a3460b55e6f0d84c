"""Warp kernels of the moving platform: DQ-Bench levels 0-4 as a reference trajectory for the platform's PD wrench.

One thread per world (``world_id = wp.tid()``). The reference (position, velocity, yaw) lives in the world's
``platform_ref_*`` arrays; :func:`step_platform_reference_kernel` advances it by one physics step and keeps
``ref_vel`` the derivative of ``ref_pos``, so that the PD's damping term does not fight the motion.

Levels (``level`` per world): 0 static; 1 and 2 a fixed trajectory (one speed per episode, a line or, with the arc
option, a circle) that turns at the workspace walls at constant speed; 3 random planar modes (speed, direction, yaw
rate) re-sampled at mode changes, reflected at the walls; 4 as 3 plus a vertical rate. Every change of the
reference velocity is rate limited (``max_accel``), and the yaw rate too (``max_yaw_accel``).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

PI = wp.constant(3.14159265358979)


@wp.func
def _wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi) [rad]."""
    return a - 2.0 * PI * wp.floor((a + PI) / (2.0 * PI))


@wp.func
def _rotate_z(v: wp.vec3, yaw: float) -> wp.vec3:
    """``v`` rotated by ``yaw`` [rad] about z (z component unchanged)."""
    c = wp.cos(yaw)
    s = wp.sin(yaw)
    return wp.vec3(c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


@wp.func
def _ramp(x: float, target: float, max_step: float) -> float:
    """``x`` moved towards ``target`` by at most ``max_step``."""
    return x + wp.clamp(target - x, -max_step, max_step)


@wp.func
def _sample_random_mode(
    rng: wp.array[wp.uint32],
    world_id: int,
    level: int,
    random_speed_max: float,
    yaw_rate_max: float,
    vertical_speed_max: float,
) -> wp.vec4:
    """A level 3/4 mode: (vx, vy) platform-local [m/s] with speed ~ U[0, max] and direction ~ U[-pi, pi),
    vz [m/s] ~ U[-max, max] at level 4 (else 0), yaw rate [rad/s] ~ U[-max, max]. Advances ``rng[world_id]``
    (an array, not a local state: a ``wp.func`` takes its arguments by value)."""
    state = rng[world_id]
    speed = wp.randf(state, 0.0, random_speed_max)
    direction = wp.randf(state, -PI, PI)
    vz = wp.float32(0.0)
    if level == 4:
        vz = wp.randf(state, -vertical_speed_max, vertical_speed_max)
    yaw_rate = wp.randf(state, -yaw_rate_max, yaw_rate_max)
    rng[world_id] = state
    return wp.vec4(speed * wp.cos(direction), speed * wp.sin(direction), vz, yaw_rate)


@wp.func
def _outward_normal(p: wp.vec3, lo: wp.vec3, hi: wp.vec3, margin: wp.vec3) -> wp.vec3:
    """Sum of the outward normals of the workspace walls that ``p`` is within ``margin`` of (zero inside)."""
    n = wp.vec3(0.0, 0.0, 0.0)
    for i in range(3):
        if p[i] > hi[i] - margin[i]:
            n[i] = 1.0
        elif p[i] < lo[i] + margin[i]:
            n[i] = -1.0
    return n


@wp.kernel
def seed_platform_rng_kernel(
    seed: wp.int32,
    world_offset: wp.int32,
    # output
    rng: wp.array[wp.uint32],
):
    """Seed one RNG state per world with ``wp.rand_init(seed, world_offset + world_id)``."""
    world_id = wp.tid()
    rng[world_id] = wp.rand_init(seed, world_offset + world_id)


@wp.kernel
def reset_platform_kernel(
    mask: wp.array[wp.bool],
    level: wp.array[wp.int32],
    start_xy: wp.vec2,
    half_height: float,
    object_lift: wp.array[float],
    top_height_range: wp.vec2,
    level1_speed: wp.vec2,
    level2_speed: wp.vec2,
    arc_probability: float,
    yaw_rate_max: float,
    random_speed_max: float,
    vertical_speed_max: float,
    mode_steps: wp.vec2i,
    # output
    rng: wp.array[wp.uint32],
    spawn_platform: wp.array[wp.vec3],
    spawn_object: wp.array[wp.vec3],
    ref_pos: wp.array[wp.vec3],
    ref_vel: wp.array[wp.vec3],
    ref_quat: wp.array[wp.quat],
    yaw: wp.array[float],
    yaw_rate: wp.array[float],
    yaw_rate_target: wp.array[float],
    speed_target: wp.array[float],
    heading: wp.array[float],
    turn_left: wp.array[float],
    vel_target: wp.array[wp.vec3],
    mode_steps_left: wp.array[wp.int32],
    planar_speed: wp.array[float],
):
    """Start a new episode in the masked worlds: sample the height and the level's motion, place the spawn.

    The platform top is sampled ~ U[top_height_range] [m] above z = 0; the platform centre goes to
    (start_xy, top - half_height), the object to (start_xy, top + object_lift). The reference starts there at rest
    with yaw 0; the motion ramps up from rest in the step kernel.

    Args:
        mask: Worlds to reset, shape (N,).
        level: DQ-Bench level 0-4 per world, shape (N,).
        start_xy: Platform start (x, y) in the world frame [m].
        half_height: Half the platform's height [m].
        object_lift: Height of each world's object origin above the platform top at rest [m], shape (N,).
        top_height_range: Range of the platform top height at reset [m].
        level1_speed: Speed range [m/s] at level 1.
        level2_speed: Speed range [m/s] at level 2.
        arc_probability: Probability of an arc (non-zero yaw rate) at levels 1-2.
        yaw_rate_max: Yaw rates are ~ U[-max, max] [rad/s].
        random_speed_max: Largest planar speed at levels 3-4 [m/s].
        vertical_speed_max: Largest vertical speed at level 4 [m/s].
        mode_steps: Range [lo, hi] (inclusive) of physics steps between mode changes at levels 3-4.
        rng: Per-world RNG state, shape (N,); advanced in place.
        spawn_platform: Platform centre for the world's reset [m], shape (N,).
        spawn_object: Object origin for the world's reset [m], shape (N,).
        ref_pos: Platform reference position [m], shape (N,).
        ref_vel: Platform reference velocity [m/s], shape (N,).
        ref_quat: Platform reference orientation (x, y, z, w), shape (N,).
        yaw: Reference yaw [rad], shape (N,).
        yaw_rate: Current reference yaw rate [rad/s], shape (N,).
        yaw_rate_target: Yaw rate the current one ramps to [rad/s], shape (N,).
        speed_target: Levels 1-2: the episode's speed [m/s], shape (N,).
        heading: Levels 1-2: direction of travel in the world frame [rad], shape (N,).
        turn_left: Levels 1-2: remaining signed turn at a wall [rad], shape (N,).
        vel_target: Levels 3-4: the mode's velocity (platform-local x, y; world z) [m/s], shape (N,).
        mode_steps_left: Levels 3-4: physics steps to the next mode change, shape (N,).
        planar_speed: Planar speed of the reference [m/s], shape (N,).
    """
    world_id = wp.tid()
    if not mask[world_id]:
        return
    state = rng[world_id]
    lvl = level[world_id]
    top = wp.randf(state, top_height_range[0], top_height_range[1])
    p = wp.vec3(start_xy[0], start_xy[1], top - half_height)
    spawn_platform[world_id] = p
    spawn_object[world_id] = wp.vec3(start_xy[0], start_xy[1], top + object_lift[world_id])
    ref_pos[world_id] = p
    ref_vel[world_id] = wp.vec3(0.0, 0.0, 0.0)
    ref_quat[world_id] = wp.quat_identity()
    yaw[world_id] = 0.0
    yaw_rate[world_id] = 0.0
    turn_left[world_id] = 0.0
    planar_speed[world_id] = 0.0

    speed = wp.float32(0.0)
    head = wp.float32(0.0)
    omega = wp.float32(0.0)
    target = wp.vec3(0.0, 0.0, 0.0)
    if lvl == 1 or lvl == 2:
        if lvl == 1:
            speed = wp.randf(state, level1_speed[0], level1_speed[1])
        else:
            speed = wp.randf(state, level2_speed[0], level2_speed[1])
        # the original moves along the platform-local y axis, either way: lateral to the robot
        head = 0.5 * PI
        if wp.randf(state) < 0.5:
            head = -0.5 * PI
        if wp.randf(state) < arc_probability:
            omega = wp.randf(state, -yaw_rate_max, yaw_rate_max)
    elif lvl >= 3:
        rng[world_id] = state
        m = _sample_random_mode(rng, world_id, lvl, random_speed_max, yaw_rate_max, vertical_speed_max)
        state = rng[world_id]
        target = wp.vec3(m[0], m[1], m[2])
        omega = m[3]
    speed_target[world_id] = speed
    heading[world_id] = head
    yaw_rate_target[world_id] = omega
    vel_target[world_id] = target
    mode_steps_left[world_id] = wp.randi(state, mode_steps[0], mode_steps[1] + 1)
    rng[world_id] = state


@wp.kernel
def step_platform_reference_kernel(
    level: wp.array[wp.int32],
    dt: float,
    workspace_lo: wp.vec3,
    workspace_hi: wp.vec3,
    wall_margin: wp.vec3,
    max_accel: float,
    max_yaw_accel: float,
    max_turn_rate: float,
    yaw_rate_max: float,
    random_speed_max: float,
    vertical_speed_max: float,
    mode_steps: wp.vec2i,
    # output
    rng: wp.array[wp.uint32],
    ref_pos: wp.array[wp.vec3],
    ref_vel: wp.array[wp.vec3],
    ref_quat: wp.array[wp.quat],
    yaw: wp.array[float],
    yaw_rate: wp.array[float],
    yaw_rate_target: wp.array[float],
    speed_target: wp.array[float],
    heading: wp.array[float],
    turn_left: wp.array[float],
    vel_target: wp.array[wp.vec3],
    mode_steps_left: wp.array[wp.int32],
    planar_speed: wp.array[float],
):
    """Advance each world's platform reference by one physics step of ``dt`` [s].

    The reference velocity is updated first (rate limited), then the position is integrated with it, so
    ``ref_pos(t + dt) = ref_pos(t) + dt * ref_vel(t + dt)``. The current velocity is read back from ``ref_vel``:
    a world reset that zeroes it makes the motion ramp up again from rest.

    * Levels 1-2: speed ramps to ``speed_target`` at ``max_accel``; the heading turns at the yaw rate (arc) and,
      on entering a wall band with an outward velocity, towards its mirror image at the rate
      ``min(max_turn_rate, max_accel / speed)`` (a constant-speed U-turn).
    * Levels 3-4: a new mode every U[mode_steps] physics steps; the target velocity is platform-local in x, y
      (it turns with the yaw, as in the original) and its outward components are reflected inside a wall band;
      the velocity moves towards it by at most ``max_accel * dt`` (norm) per step.

    Args:
        level: DQ-Bench level 0-4 per world, shape (N,).
        dt: Physics step [s].
        workspace_lo: Lower corner of the box the platform centre stays in (world frame) [m].
        workspace_hi: Upper corner of that box [m].
        wall_margin: Width of the wall band per axis [m] (at least the distance needed to turn or stop).
        max_accel: Bound on the reference's linear acceleration [m/s^2].
        max_yaw_accel: Bound on the reference's yaw acceleration [rad/s^2].
        max_turn_rate: Bound on the turn rate at the walls at levels 1-2 [rad/s].
        yaw_rate_max: Levels 3-4 yaw rates are ~ U[-max, max] [rad/s].
        random_speed_max: Largest planar speed at levels 3-4 [m/s].
        vertical_speed_max: Largest vertical speed at level 4 [m/s].
        mode_steps: Range [lo, hi] (inclusive) of physics steps between mode changes at levels 3-4.
        rng: Per-world RNG state, shape (N,); advanced in place.
        ref_pos: Platform reference position [m], shape (N,).
        ref_vel: Platform reference velocity [m/s], shape (N,).
        ref_quat: Platform reference orientation (x, y, z, w), shape (N,).
        yaw: Reference yaw [rad], shape (N,).
        yaw_rate: Current reference yaw rate [rad/s], shape (N,).
        yaw_rate_target: Yaw rate the current one ramps to [rad/s], shape (N,).
        speed_target: Levels 1-2: the episode's speed [m/s], shape (N,).
        heading: Levels 1-2: direction of travel in the world frame [rad], shape (N,).
        turn_left: Levels 1-2: remaining signed turn at a wall [rad], shape (N,).
        vel_target: Levels 3-4: the mode's velocity (platform-local x, y; world z) [m/s], shape (N,).
        mode_steps_left: Levels 3-4: physics steps to the next mode change, shape (N,).
        planar_speed: Planar speed of the reference [m/s], shape (N,).
    """
    world_id = wp.tid()
    lvl = level[world_id]
    if lvl <= 0:
        planar_speed[world_id] = 0.0
        return
    p = ref_pos[world_id]
    v = ref_vel[world_id]

    if lvl >= 3:
        left = mode_steps_left[world_id] - 1
        if left <= 0:
            m = _sample_random_mode(rng, world_id, lvl, random_speed_max, yaw_rate_max, vertical_speed_max)
            vel_target[world_id] = wp.vec3(m[0], m[1], m[2])
            yaw_rate_target[world_id] = m[3]
            state = rng[world_id]
            left = wp.randi(state, mode_steps[0], mode_steps[1] + 1)
            rng[world_id] = state
        mode_steps_left[world_id] = left

    omega = _ramp(yaw_rate[world_id], yaw_rate_target[world_id], max_yaw_accel * dt)
    yaw_rate[world_id] = omega
    psi = yaw[world_id] + omega * dt
    n = _outward_normal(p, workspace_lo, workspace_hi, wall_margin)

    if lvl <= 2:
        speed = _ramp(wp.length(wp.vec2(v[0], v[1])), speed_target[world_id], max_accel * dt)
        head = heading[world_id]
        d = wp.vec3(wp.cos(head), wp.sin(head), 0.0)
        rem = turn_left[world_id]
        n[2] = 0.0
        if rem == 0.0 and wp.dot(d, n) > 0.0:
            nn = wp.normalize(n)
            r = d - 2.0 * wp.dot(d, nn) * nn
            rem = _wrap_angle(wp.atan2(r[1], r[0]) - head)
        dturn = wp.float32(0.0)
        if rem != 0.0:
            rate = max_turn_rate
            if speed * max_turn_rate > max_accel:
                rate = max_accel / speed
            dturn = wp.clamp(rem, -rate * dt, rate * dt)
            rem = rem - dturn
        turn_left[world_id] = rem
        head = _wrap_angle(head + omega * dt + dturn)
        heading[world_id] = head
        v = wp.vec3(speed * wp.cos(head), speed * wp.sin(head), 0.0)
    else:
        tl = vel_target[world_id]
        tw = _rotate_z(tl, psi)
        reflected = False
        for i in range(3):
            if n[i] * tw[i] > 0.0:
                tw[i] = -tw[i]
                reflected = True
        if reflected:
            vel_target[world_id] = _rotate_z(tw, -psi)
        dv = tw - v
        dvn = wp.length(dv)
        if dvn > max_accel * dt:
            dv = dv * (max_accel * dt / dvn)
        v = v + dv

    yaw[world_id] = _wrap_angle(psi)
    ref_vel[world_id] = v
    ref_pos[world_id] = p + v * dt
    ref_quat[world_id] = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), psi)
    planar_speed[world_id] = wp.length(wp.vec2(v[0], v[1]))
