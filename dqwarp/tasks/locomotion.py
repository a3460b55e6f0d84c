"""Low-level task: the B1 + Z1 walks on rough terrain on (vx, yaw-rate) commands while the arm tracks an EE goal.

rsl-rl ``VecEnv``. Actions: 12 leg joint offsets (policy order FR, FL, RR, RL x hip, thigh, calf) at 50 Hz,
executed by the legs' PD drives; the arm follows the end-effector goal by damped-least-squares IK before every
physics step; the gripper holds its default by PD.

Observation groups (``TensorDict``, batch ``num_envs``):

* ``"policy"`` (N, 67): proprioception, see :func:`dqwarp.kernels.locomotion.compute_locomotion_obs_kernel`.
* ``"history"`` (N, H * 67): the last H proprioception frames, oldest first.
* ``"privileged"`` (N, 21): critic-only physical parameters and state.

Rewards: the paper's low-level table plus end-effector tracking (``LOCO_REWARD_TERMS``; ``docs/llp_rewards.md``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from dqwarp import b1z1_constants as rc
from dqwarp.kernels import locomotion as kl
from dqwarp.tasks.obs_buffers import ObsSnapshots
from dqwarp.terrain import TerrainConfig, make_terrain_cfg
from dqwarp.world import World, make_world_cfg

__all__ = [
    "LOCO_REWARD_TERMS",
    "LocomotionConfig",
    "LocomotionTask",
    "make_locomotion_cfg",
    "reward_weights",
    "step_log",
]

LOCO_REWARD_TERMS: tuple[tuple[str, float], ...] = (
    ("track_lin_vel", 2.0),
    ("track_yaw", 0.5),
    ("ang_vel_xy", 0.05),
    ("torques", 2.0e-5),
    ("action_rate", 0.015),
    ("collision", 0.001),
    ("feet_air_time", 2.0),
    ("default_pose", 1.0),
    ("lin_vel_z", -1.5),
    ("base_height", -5.0),
    ("swing_force", -0.5),
    ("stance_vel", -0.5),
    ("track_ee", 1.0),
    ("alive", 1.0),
    ("roll", -2.0),
    ("hip_pos", -0.3),
    ("lin_vel_y", 0.0),
    ("lin_vel_overshoot", 0.0),
    ("track_lin_vel_early", 0.0),
)
"""(name, weight) of each reward term, in kernel column order. Weights as in the paper's table (a term's sign is
in its definition, costs negative, unless the table puts it on the weight), except ``action_rate``: the table's
0.25 makes the exploration noise alone (std 0.8) cost about 4x the largest tracking reward, so the clipped total
carried no signal (measured, docs/llp_rewards.md); dqwarp uses the original code's 0.015 (ANCHORS.md 2.4).
``alive`` is the original code's survival term (VBC leg stream ``alive 1.0``), not in the paper's table: without
it a 0.55 M-step CPU run learned to fall ever faster (episode length 45 -> 17 steps). ``roll`` (|roll| [rad]) and
``hip_pos`` (sum of the squared hip abduction offsets from the default pose [rad^2]) are the original code's leg-stream
stabilisers with its weights (ANCHORS.md 2.4), not in the paper's table either: added on 2026-12-13 against the
walking policy's falls (forward dives with roll; docs/log/llp.md). ``lin_vel_y`` (squared lateral
velocity [m^2/s^2]) is in neither: the commands have no lateral component and ``track_lin_vel`` scores only the
forward one, so a policy may walk crabwise unpunished (iteration 4000 drifted sideways at 0.4-0.8 m/s while walking
forward in DQ-Bench, docs/log/llp.md, 2026-12-14). Its default weight is 0, as in the original; ``--weight
lin_vel_y=-2`` turns it on (docs/llp_rewards.md). ``lin_vel_overshoot`` (forward speed beyond the command, as a
fraction of it) is in neither either: ``track_lin_vel`` is capped at the command, so overshooting costs nothing
(iteration 4850 walked about 30 % faster than commanded); ``--weight lin_vel_overshoot=-2`` (``track_lin_vel``'s
weight negated) makes the two a tent peaked at the command. Default 0. ``track_lin_vel_early`` is that tent again
during the first ``LocomotionConfig.early_window_s`` of each base command (in neither either): the evaluation's
step response put two thirds of the forward-speed error's mean square in the first 0.2 s after a command jump; a
weight on it pays the response more than the episode's tracking does. Default 0."""


def reward_weights(terms, known=LOCO_REWARD_TERMS) -> tuple[tuple[str, ...], list[float]]:
    """Kernel-ordered reward names and weights of a ``(name, weight)`` list.

    Terms may come in any order; a term that is not listed gets weight 0 (a run configured before the term existed
    trains and evaluates as it did).

    Args:
        terms: ``(name, weight)`` pairs, names from ``known``.
        known: every term of the kernel, in its column order, with default weights (:data:`LOCO_REWARD_TERMS`, or
            the high level's :data:`dqwarp.tasks.dqbench.HL_REWARD_TERMS`).

    Returns:
        The names in kernel column order and their weights.

    Raises:
        ValueError: On an unknown or repeated name.
    """
    names = tuple(t[0] for t in known)
    given = [t[0] for t in terms]
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise ValueError(f"unknown reward term(s) {unknown}; known: {list(names)}")
    if len(set(given)) != len(given):
        raise ValueError(f"reward term listed twice in {given}")
    w = dict((t[0], float(t[1])) for t in terms)
    return names, [w.get(nm, 0.0) for nm in names]


@dataclass(frozen=True, kw_only=True)
class LocomotionConfig:
    """Low-level task configuration. Units: m, s, rad."""

    num_envs: int = 64
    device: str = "cpu"
    physics: str | None = None
    """Physics backend (:data:`dqwarp.physics.PHYSICS_BACKENDS`); ``None``: the device's default (MuJoCo C on the
    CPU, mujoco_warp on CUDA)."""
    physics_threads: int = 1
    """Threads of the MuJoCo C batch (``physics="mujoco_c"``)."""
    seed: int = 0
    world_offset: int = 0
    """Global index of this task's first world. Every per-world random stream (resets, commands, terrain, domain
    randomisation, pushes) depends on the seed and the global world index only, so a task split over processes
    (:class:`dqwarp.sharded.ShardedTask`) evolves each world exactly as one task holding all worlds."""
    terrain: TerrainConfig = field(default_factory=make_terrain_cfg)
    episode_s: float = 10.0
    """Episode length [s] (500 control steps)."""
    action_scale: tuple[float, float, float] = (0.4, 0.45, 0.45)
    """Scale of the (hip, thigh, calf) actions [rad]."""
    action_clip: float = 10.0
    leg_kp: float | None = 300.0
    """Leg PD stiffness [N m/rad]; None: the robot spec's 80 (the original's). Zero action in the default stance on
    flat ground: at 80/2 the robot sinks to the termination height within 1 s even without domain randomisation; at
    200/5 it stands without randomisation (trunk 0.385 m, 16 cm below the 0.55 m target) but with the added base mass
    or the COM offset 30 of 32 worlds fall within 3 s; at 300/8 with all of it 2 of 32 (trunk 0.45 m). The same
    policy (iteration 1225, trained at 200/5) fell 3 instead of 23 times standing and 25 instead of 64 times walking
    at 0.5 m/s (32 worlds, 4 s, rough) at 300/8 (docs/log/llp.md, 2026-12-13)."""
    leg_kd: float | None = 8.0
    """Leg PD damping [N m s/rad]; None: the robot spec's 2."""
    gripper_kp: float | None = None
    gripper_kd: float | None = None
    """Gripper drive gains [N m/rad, N m s/rad]; None: the robot spec's 400 / 40 (the LLP holds the gripper open)."""
    reward_terms: tuple[tuple[str, float], ...] = LOCO_REWARD_TERMS
    only_positive_rewards: bool = True
    """Clip the summed reward at 0 (legged_gym's default): with the paper's weights the costs outweigh the rewards
    early in training, and an unclipped total teaches the policy to fall as fast as possible."""
    termination_penalty: float = -1.0
    """Reward of a termination (fall), added after the clip at 0 (about 100 steps' worth of the clipped reward)."""
    base_height_target: float = 0.55
    """Target trunk height above the terrain [m]."""
    cmd_period_s: float = 3.0
    early_window_s: float = 0.5
    """Span [s] after each base command's sampling in which ``track_lin_vel_early`` pays (its weight is 0 unless a
    run sets one)."""
    vx_range: tuple[float, float] = (-0.8, 0.8)
    yaw_range: tuple[float, float] = (-1.0, 1.0)
    stand_prob: float = 0.0
    """Probability that a command sample is zero (stand) regardless of its values (besides the small-command rule:
    |vx| <= 0.2 and |yaw| <= 0.5). The original: 0 (12.5 % standing with forward-only speeds, 6 % with both
    signs); training for the benchmark, whose grasps need the robot standing still while the arm reaches, may raise
    it. The evaluation always uses 0."""
    ee_center: tuple[float, float, float] = (0.3, 0.0, 0.7)
    """Centre of the EE goal sphere in the heading frame; z is a height above the terrain [m]."""
    ee_l_range: tuple[float, float] = (0.4, 0.95)
    ee_pitch_range: tuple[float, float] = (-math.pi / 2.5, math.pi / 3)
    ee_yaw_range: tuple[float, float] = (-1.2, 1.2)
    ee_traj_time_s: tuple[float, float] = (1.0, 3.0)
    ee_hold_time_s: tuple[float, float] = (0.5, 2.0)
    ee_rpy_noise: float = 0.5
    ik_damping: float = 0.05
    ik_orn_weight: float = 1.0
    """Weight [m/rad] of the orientation error against the position error in the IK."""
    ik_max_step: float = 0.2
    """Largest IK joint step per physics step [rad]: how far an arm joint's target may lead the joint."""
    ik_max_rate: float = 1.0e3
    """Largest change of an arm joint's target per physics step [rad] (a joint velocity limit; the default
    leaves it off)."""
    ik_max_pos_error: float = 1.0e3
    """Longest position error [m] the IK steps along (a far goal is approached along the shortened error; the
    default leaves it off: the training goals move smoothly)."""
    ik_max_orn_error: float = 1.0e3
    """Largest orientation error [rad] the IK steps along (as ``ik_max_pos_error``)."""
    gait_freq_hz: float = 2.0
    gait_duration: float = 0.5
    gait_kappa: float = 0.07
    gait_prior_lift: float = 0.0
    """Swing lift of the gait prior [rad]: the calf flexes by 2x this at mid-swing (0.2 lifts a foot about 10 cm),
    added to the policy's leg targets while walking (:func:`dqwarp.kernels.locomotion.gait_prior`). 0: off (the
    original's policy outputs the whole offset)."""
    gait_prior_stride: float = 0.0
    """Thigh stride amplitude of the gait prior per commanded speed [rad per m/s]; 0: no stride."""
    gait_prior_turn: float = 0.0
    """Hip (abduction) swing amplitude of the gait prior per commanded yaw rate [rad per rad/s]; 0: none."""
    history_len: int = 10
    term_roll_pitch: float = 0.8
    term_height: float = 0.2
    """Terminate below this trunk height above the terrain [m]."""
    spawn_xy: float = 0.5
    spawn_yaw: float = math.pi / 2
    base_height: float = 0.58
    """Spawn trunk height above the highest terrain under the trunk and feet [m] (the default stance stands
    0.55 m tall: the feet start 3 cm in the air)."""
    terrain_curriculum: bool = False
    """Per-world terrain levels (see ``update_terrain_level_kernel``): up after a full episode, down after a fall
    in its first half; level l draws heights in [0, l / (terrain_levels - 1) * max_height_m]. Off: every world on
    the full roughness (what the evaluation uses)."""
    terrain_levels: int = 10
    terrain_init_level_max: int = 3
    """Initial levels are uniform in [0, terrain_init_level_max]."""
    motor_strength: tuple[float, float] = (0.7, 1.3)
    added_mass_kg: tuple[float, float] = (0.0, 15.0)
    com_offset_m: float = 0.15
    friction_range: tuple[float, float] = (0.65, 2.0)
    """Robot-terrain friction per world, written to every shape of the world (MuJoCo takes the larger of two
    geoms' coefficients). The original drew the robot's shapes from U[0.3, 3.0] against terrain of friction 1.0,
    combined by PhysX's default average: an effective U[0.65, 2.0]."""
    push_interval_s: float = 8.0
    push_vel: float = 0.5
    capture: bool = True
    with_objects: bool = False
    """Add the platform and an object to every world (the benchmark task); their shapes keep the world's own
    friction, only the robot's and the terrain's are randomised."""
    objects: tuple[str, ...] | str = "seen"
    """Objects of the worlds when ``with_objects`` (see :attr:`dqwarp.world.WorldConfig.objects`)."""
    object_friction: float = 2.0
    """Friction of the objects' shapes when ``with_objects`` (:attr:`dqwarp.world.WorldConfig.object_friction`, the
    original's 2.0)."""
    contact_cone: str = "pyramidal"
    contact_impratio: float = 1.0
    """MuJoCo friction cone and impedance ratio (:attr:`dqwarp.world.WorldConfig.contact_cone`,
    ``contact_impratio``)."""
    platform_distance: float = 2.0
    """Distance [m] of the platform's start ahead of the robot's spawn when ``with_objects``."""
    njmax: int = 128
    """MuJoCo constraint rows per world (:attr:`dqwarp.world.WorldConfig.njmax`); rows beyond it are dropped. The
    LLP's worlds use at most about 55; a grasp adds the object's contacts with the jaws and the platform (the
    benchmark task sets 256: a cup of several convex parts closing in the jaws used 153; docs/log/dqbench.md,
    2026-12-16)."""
    external_commands: bool = False
    """The owner writes the base commands (``commands_t``) and the world-frame EE goal (``set_ee_goal``) before each
    step; the task's own command sampling is off (the benchmark task, whose high level commands the LLP)."""
    auto_reset: bool = True
    """Reset finished worlds inside :meth:`step`. ``False``: ``dones_t`` / ``terminated_t`` report them and the
    owner calls :meth:`reset` (the benchmark task, whose episodes outlast the LLP's)."""


def make_locomotion_cfg(**overrides) -> LocomotionConfig:
    """Default low-level task configuration with keyword overrides."""
    return dataclasses.replace(LocomotionConfig(), **overrides)


class LocomotionTask:
    """The low-level task as an rsl-rl ``VecEnv``; see the module docstring."""

    def __init__(self, cfg: LocomotionConfig, substep_hook=None):
        """Build the worlds and the task state.

        Args:
            cfg: Task configuration.
            substep_hook: Optional ``fn(state)`` run before every physics step after the arm IK (kernel launches
                only, it is captured with the step): the benchmark task moves its platform reference here.
        """
        import torch
        from tensordict import TensorDict

        self.cfg = cfg
        self.num_envs = n = cfg.num_envs
        self.num_actions = kl.N_LEG
        self.control_dt = 0.02
        self.max_episode_length = int(round(cfg.episode_s / self.control_dt))
        wcfg = make_world_cfg(
            num_worlds=n,
            device=cfg.device,
            physics=cfg.physics,
            physics_threads=cfg.physics_threads,
            seed=cfg.seed,
            world_offset=cfg.world_offset,
            terrain=cfg.terrain,
            with_objects=cfg.with_objects,
            objects=cfg.objects,
            object_friction=cfg.object_friction,
            contact_cone=cfg.contact_cone,
            contact_impratio=cfg.contact_impratio,
            platform_pos=(cfg.platform_distance, 0.0, 0.4),
            njmax=cfg.njmax,
            base_height=cfg.base_height,
            leg_kp=cfg.leg_kp,
            leg_kd=cfg.leg_kd,
            gripper_kp=cfg.gripper_kp,
            gripper_kd=cfg.gripper_kd,
            capture=False,
        )
        self._ik_ready = False
        self._extra_hook = substep_hook
        self.world = world = World(wcfg, substep_hook=self._ik_hook)
        self.device_wp = world.device
        dev = self.device_wp
        self.device = str(world.root_pose.device)
        spec = rc.robot_spec()
        jspec = {j["name"]: j for j in spec["joints"]}
        self._policy_to_newton = wp.array([world.joint_index[nm] for nm in rc.ROBOT_JOINTS], dtype=int, device=dev)
        self._default = wp.array(world.default_dof_pos.numpy(), dtype=float, device=dev)
        self._effort = wp.array([jspec[nm]["effort_Nm"] for nm in world.joint_names], dtype=float, device=dev)
        self._action_scale = wp.array(list(cfg.action_scale) * 4, dtype=float, device=dev)
        self._leg_kp = cfg.leg_kp if cfg.leg_kp is not None else jspec["FR_hip_joint"]["kp_Nm_per_rad"]
        self._leg_kd = cfg.leg_kd if cfg.leg_kd is not None else jspec["FR_hip_joint"]["kd_Nms_per_rad"]
        self.reward_names, weights = reward_weights(cfg.reward_terms)
        self._weights = wp.array(weights, dtype=float, device=dev)

        arm_axes = {nm: tuple(float(jspec[nm]["axis"] == a) for a in "XYZ") for nm in rc.ARM_JOINTS}
        self._arm_bodies = wp.array(
            [world.body_index[jspec[nm]["child"]] for nm in rc.ARM_JOINTS], dtype=int, device=dev
        )
        self._arm_axes = wp.array([arm_axes[nm] for nm in rc.ARM_JOINTS], dtype=wp.vec3, device=dev)
        self._arm_coords = wp.array([7 + world.joint_index[nm] for nm in rc.ARM_JOINTS], dtype=int, device=dev)
        self._arm_limits = wp.array(
            [(jspec[nm]["lower_rad"], jspec[nm]["upper_rad"]) for nm in rc.ARM_JOINTS], dtype=wp.vec2, device=dev
        )
        self._calf_bodies = wp.array(
            [world.body_index[f"{leg}_calf"] for leg in ("FR", "FL", "RR", "RL")], dtype=int, device=dev
        )
        self._thigh_bodies = wp.array(
            [world.body_index[f"{leg}_thigh"] for leg in ("FR", "FL", "RR", "RL")], dtype=int, device=dev
        )
        self._arm_base_offset = wp.vec3(0.3, 0.0, 0.09)

        if world.terrain is not None:
            self._heights = world.terrain.heights
            self._half = world.terrain.half_extent_m
        else:
            self._heights = wp.zeros((n, 2, 2), dtype=float, device=dev)
            self._half = (1.0e3, 1.0e3)

        # task state (owners allocate, kernels write)
        z = lambda *shape, dtype=float: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        off = cfg.world_offset  # the seeds of worlds [off, off + n) of one stream over the global world index
        self._rng = wp.array(
            np.random.default_rng(cfg.seed).integers(1, 2**31, off + n)[off:].astype(np.uint32),
            dtype=wp.uint32,
            device=dev,
        )
        self._actions = z(n, kl.N_LEG)
        self._leg_actions = z(n, kl.N_LEG)
        self._last_leg_actions = z(n, kl.N_LEG)
        self._motor = wp.array(np.ones((n, kl.N_LEG), np.float32), dtype=float, device=dev)
        self._commands = z(n, 2)
        self._cmd_timer = z(n)
        self._ee_sph_start = z(n, dtype=wp.vec3)
        self._ee_sph_end = z(n, dtype=wp.vec3)
        self._ee_rpy_delta = z(n, dtype=wp.vec3)
        self._ee_traj_t = z(n)
        self._ee_traj_T = wp.array(np.ones(n, np.float32), dtype=float, device=dev)
        self._ee_hold_T = wp.array(np.ones(n, np.float32), dtype=float, device=dev)
        self._ee_goal_pos = z(n, dtype=wp.vec3)
        self._ee_goal_quat = wp.array(np.tile([0, 0, 0, 1], (n, 1)).astype(np.float32), dtype=wp.quat, device=dev)
        self._gait_phase = z(n)
        self._foot_contact = z(n, 4)
        self._foot_air = z(n, 4)
        self._episode_length = z(n, dtype=wp.int32)
        self._reward_terms = z(n, kl.N_TERMS)
        self._reward = z(n)
        self._terminated = z(n, dtype=wp.bool)
        self._time_out = z(n, dtype=wp.bool)
        self._done = z(n, dtype=wp.bool)
        self._all = wp.array(np.ones(n, bool), dtype=wp.bool, device=dev)
        self._proprio = z(n, kl.PROPRIO_DIM)
        self._history = z(n, cfg.history_len, kl.PROPRIO_DIM)
        self._privileged = z(n, kl.PRIV_DIM)
        self._priv_params = self._randomize_physics()
        self._terrain_level = z(n, dtype=wp.int32)
        self._curriculum = cfg.terrain_curriculum and world.terrain is not None and cfg.terrain.mode == "rough"
        if self._curriculum:
            if not 0 <= cfg.terrain_init_level_max < cfg.terrain_levels or cfg.terrain_levels < 2:
                raise ValueError("terrain levels: need 2 <= terrain_levels and 0 <= terrain_init_level_max < it")
            lv = np.array(
                [
                    np.random.default_rng([cfg.seed + 2, off + i]).integers(0, cfg.terrain_init_level_max + 1)
                    for i in range(n)
                ],
                np.int32,
            )
            self._terrain_level.assign(lv)
            world.terrain.scale.assign((lv / (cfg.terrain_levels - 1)).astype(np.float32))

        t = wp.to_torch
        self.actions_t = t(self._actions)
        self.rewards_t = t(self._reward)
        self.dones_t = t(self._done)
        self.time_outs_t = t(self._time_out)
        self._episode_length_t = t(self._episode_length)
        self.reward_terms_t = t(self._reward_terms)
        self.commands_t = t(self._commands)
        self.ee_goal_t = t(self._ee_goal_pos)
        self.terrain_level_t = t(self._terrain_level)
        self.terminated_t = t(self._terminated)
        self.obs = TensorDict(
            {
                "policy": t(self._proprio),
                "history": t(self._history).view(n, -1),
                "privileged": t(self._privileged),
            },
            batch_size=[n],
            device=self.device,
        )
        self._obs_out = ObsSnapshots(self.obs)  # what get_observations() / step() return
        self.extras: dict = {"time_outs": self.time_outs_t, "log": {}}
        self.cfg_dict = dataclasses.asdict(cfg)

        self._reset(self._all)
        self._ik_ready = True
        if cfg.capture:
            self.capture()
        self._push_steps = int(round(cfg.push_interval_s / self.control_dt))
        self.common_step_counter = 0
        self._target_wp = wp.from_torch(world.joint_target)
        self._none = wp.zeros(n, dtype=wp.bool, device=dev)
        self._qd_t = wp.to_torch(world.state_0.joint_qd).view(n, -1)
        del torch

    def capture(self) -> None:
        """Warm up the control step (IK and substep hooks included), reset, and record it as a Warp graph that
        :meth:`World.step` replays. An owner whose substep hook needs state built after the task builds it with
        ``capture=False`` and calls this when ready."""
        self.world._simulate()
        self._reset(self._all)
        self.world.capture()
        self.compute_obs(self._all)

    @property
    def episode_length_buf(self):
        """Control steps since each world's episode start (N,) int32 (a view of the task's buffer)."""
        return self._episode_length_t

    @episode_length_buf.setter
    def episode_length_buf(self, value) -> None:
        # rsl-rl assigns a new tensor to randomise episode starts: copy it into the buffer the kernels use
        self._episode_length_t.copy_(value)

    # ------------------------------------------------------------------ helpers
    def _randomize_physics(self) -> wp.array:
        """Per-world added base mass, COM offset and friction (once, at construction); returns (N, 5) params."""
        import newton

        cfg, w, n = self.cfg, self.world, self.num_envs
        m = w.model
        bpw = w.bodies_per_world
        trunk = w.body_index["trunk"]
        mass = m.body_mass.numpy()
        inv_mass = m.body_inv_mass.numpy()
        com = m.body_com.numpy()
        # one generator per world, seeded by (seed, global world index): a world's draws do not depend on N
        added, dcom, mu = np.empty(n), np.empty((n, 3)), np.empty(n)
        for i in range(n):
            rng = np.random.default_rng([cfg.seed + 1, cfg.world_offset + i])
            added[i] = rng.uniform(*cfg.added_mass_kg)
            dcom[i] = rng.uniform(-cfg.com_offset_m, cfg.com_offset_m, 3)
            mu[i] = rng.uniform(*cfg.friction_range)
        dcom[:, 2] *= 0.3  # keep the COM inside the trunk's height
        idx = np.arange(n) * bpw + trunk
        mass[idx] += added
        inv_mass[idx] = 1.0 / mass[idx]
        com[idx] += dcom
        m.body_mass.assign(mass)
        m.body_inv_mass.assign(inv_mass)
        m.body_com.assign(com)
        shape_mu = m.shape_material_mu.numpy()
        shape_world = m.shape_world.numpy()
        shape_body = m.shape_body.numpy()
        for s in range(m.shape_count):
            wid = shape_world[s]
            # robot shapes and the world's terrain (static, body -1); platform and object keep their friction
            if wid >= 0 and (shape_body[s] < 0 or shape_body[s] - wid * bpw < w.robot_bodies):
                shape_mu[s] = mu[wid]
        m.shape_material_mu.assign(shape_mu)
        w.notify_model_changed(newton.ModelFlags.BODY_INERTIAL_PROPERTIES | newton.ModelFlags.SHAPE_PROPERTIES)
        params = np.concatenate([added[:, None], dcom, mu[:, None]], 1).astype(np.float32)
        return wp.array(params, dtype=float, device=w.device)

    def _ik_hook(self, state) -> None:
        if not self._ik_ready:
            return
        self._launch_ik(state)
        if self._extra_hook is not None:
            self._extra_hook(state)

    def _launch_ik(self, state) -> None:
        w = self.world
        wp.launch(
            kl.arm_ik_kernel,
            dim=self.num_envs,
            inputs=[
                state.body_q,
                state.joint_q,
                w.bodies_per_world,
                w.coords_per_world,
                self._arm_bodies,
                self._arm_axes,
                self._arm_coords,
                self._arm_limits,
                w.ee_body,
                w.ee_offset,
                self._ee_goal_pos,
                self._ee_goal_quat,
                self.cfg.ik_damping,
                self.cfg.ik_orn_weight,
                self.cfg.ik_max_step,
                self.cfg.ik_max_rate,
                self.cfg.ik_max_pos_error,
                self.cfg.ik_max_orn_error,
            ],
            outputs=[w.control.joint_target_q],
            device=w.device,
        )

    def _update_commands(self, mask: wp.array, dt: float) -> None:
        """Advance the commands and EE goals by ``dt`` [s] (0: time stands still) and resample those of the worlds
        in ``mask``."""
        c = self.cfg
        wp.launch(
            kl.update_commands_kernel,
            dim=self.num_envs,
            inputs=[
                mask,
                self.world._root_pose,
                self._heights,
                self._half[0],
                self._half[1],
                dt,
                c.cmd_period_s,
                wp.vec2(*c.vx_range),
                wp.vec2(*c.yaw_range),
                c.stand_prob,
                wp.vec3(*c.ee_center),
                wp.vec2(*c.ee_l_range),
                wp.vec2(*c.ee_pitch_range),
                wp.vec2(*c.ee_yaw_range),
                wp.vec2(*c.ee_traj_time_s),
                wp.vec2(*c.ee_hold_time_s),
                c.ee_rpy_noise,
            ],
            outputs=[
                self._rng,
                self._commands,
                self._cmd_timer,
                self._ee_sph_start,
                self._ee_sph_end,
                self._ee_rpy_delta,
                self._ee_traj_t,
                self._ee_traj_T,
                self._ee_hold_T,
                self._ee_goal_pos,
                self._ee_goal_quat,
            ],
            device=self.device_wp,
        )

    def _reset(self, mask: wp.array) -> None:
        c, w = self.cfg, self.world
        if w.terrain is not None:
            w.terrain.resample(mask)  # first: the spawn height is taken from the new terrain
        wp.launch(
            kl.reset_locomotion_kernel,
            dim=self.num_envs,
            inputs=[
                mask,
                self._heights,
                self._half[0],
                self._half[1],
                c.spawn_xy,
                c.spawn_yaw,
                c.base_height,
                wp.vec2(*c.motor_strength),
            ],
            outputs=[
                self._rng,
                w.spawn_root,
                self._motor,
                self._leg_actions,
                self._last_leg_actions,
                self._gait_phase,
                self._foot_air,
                self._foot_contact,
                self._episode_length,
            ],
            device=self.device_wp,
        )
        w.reset(mask, resample_terrain=False)
        if not c.external_commands:
            # new commands for the reset worlds; no time passes for the others (advancing them here too ran
            # every command timer at twice its rate: the base commands changed every 1.5 s, not every 3 s, until
            # 2026-12-14, docs/log/llp.md)
            self._update_commands(mask, 0.0)

    def compute_obs(self, mask: wp.array, shift: bool = True) -> None:
        """Observations of the current state into the working buffers.

        Args:
            mask: Worlds (N,) ``wp.bool`` whose history restarts (every slot gets the current frame).
            shift: Push the current frame into the history (once per control step); False replaces the newest
                frame instead, for an owner that changed the commands or the EE goal between steps (the DQ-Bench
                task): pushing there too fed the LLP a history with every frame twice.
        """
        w = self.world
        wp.launch(
            kl.compute_locomotion_obs_kernel,
            dim=self.num_envs,
            inputs=[
                w.gathered,
                self._default,
                self._policy_to_newton,
                self._leg_actions,
                self._foot_contact,
                self._commands,
                self._ee_goal_pos,
                self._arm_base_offset,
                self._gait_phase,
                self._heights,
                self._half[0],
                self._half[1],
                self._priv_params,
                self._motor,
                mask,
                shift,
            ],
            outputs=[self._last_leg_actions, self._proprio, self._history, self._privileged],
            device=self.device_wp,
        )

    # ------------------------------------------------------------------ VecEnv
    def get_observations(self):
        """Current observations: a snapshot of the working buffers ``self.obs``, unchanged by the next ``step()``
        (see :mod:`dqwarp.tasks.obs_buffers`)."""
        return self._obs_out.publish()

    def step(self, actions):
        """One 20 ms control step. Returns ``(obs, rewards (N,), dones (N,), extras)``."""
        w, c = self.world, self.cfg
        self.actions_t.copy_(actions)
        wp.launch(
            kl.apply_leg_actions_kernel,
            dim=self.num_envs,
            inputs=[
                self._actions,
                self._default,
                self._action_scale,
                self._motor,
                self._policy_to_newton,
                c.action_clip,
                self._gait_phase,
                self._commands,
                c.gait_duration,
                c.gait_prior_lift,
                c.gait_prior_stride,
                c.gait_prior_turn,
            ],
            outputs=[self._leg_actions, self._target_wp],
            device=self.device_wp,
        )
        w.step()
        wp.launch(
            kl.compute_locomotion_step_kernel,
            dim=self.num_envs,
            inputs=[
                w.gathered,
                w.state_0.body_q,
                w.state_0.body_qd,
                w.model.body_com,
                w.bodies_per_world,
                self._calf_bodies,
                self._thigh_bodies,
                self._heights,
                self._half[0],
                self._half[1],
                self._target_wp,
                self._default,
                self._policy_to_newton,
                self._leg_kp,
                self._leg_kd,
                self._effort,
                self._leg_actions,
                self._last_leg_actions,
                self._commands,
                self._cmd_timer,
                c.early_window_s,
                self._ee_goal_pos,
                self._weights,
                self.control_dt,
                c.base_height_target,
                c.gait_freq_hz,
                c.gait_duration,
                c.gait_kappa,
                self.max_episode_length,
                c.term_roll_pitch,
                c.term_height,
                int(c.only_positive_rewards),
                c.termination_penalty,
                w._nonfinite,
            ],
            outputs=[
                self._gait_phase,
                self._foot_contact,
                self._foot_air,
                self._episode_length,
                self._reward_terms,
                self._reward,
                self._terminated,
                self._time_out,
                self._done,
            ],
            device=self.device_wp,
        )
        if not c.auto_reset:
            self.compute_obs(self._none)
            self.extras["log"] = step_log(self.reward_names, self.reward_terms_t, self.terrain_level_t)
            self.common_step_counter += 1
            return self._obs_out.publish(), self.rewards_t, self.dones_t, self.extras
        if self._curriculum:
            wp.launch(
                kl.update_terrain_level_kernel,
                dim=self.num_envs,
                inputs=[self._done, self._time_out, self._episode_length, self.max_episode_length, c.terrain_levels],
                outputs=[self._terrain_level, w.terrain.scale],
                device=self.device_wp,
            )
        self._reset(self._done)
        if not c.external_commands:
            self._update_commands(self._none, self.control_dt)
        self.compute_obs(self._done)
        self.extras["log"] = step_log(self.reward_names, self.reward_terms_t, self.terrain_level_t)
        self.common_step_counter += 1
        if self._push_steps > 0 and self.common_step_counter % self._push_steps == 0:
            self._push()
        return self._obs_out.publish(), self.rewards_t, self.dones_t, self.extras

    def reset(self, mask: wp.array) -> None:
        """Reset the masked worlds (N,) ``wp.bool`` and refresh their observations (for owners with
        ``auto_reset=False``; write their commands and EE goal afterwards when ``external_commands``)."""
        self._reset(mask)
        self.compute_obs(mask, shift=False)  # no time passed for the other worlds

    @property
    def command_arrays(self) -> tuple[wp.array, wp.array, wp.array]:
        """``(commands (N, 2) [vx m/s, yaw rate rad/s], ee_goal_pos (N,) vec3 world [m], ee_goal_quat (N,) quat
        (x, y, z, w) world)``: the arrays the LLP observations and the IK read; an owner with
        ``external_commands`` writes them (kernels) before each step."""
        return self._commands, self._ee_goal_pos, self._ee_goal_quat

    def _push(self) -> None:
        """Random horizontal push of every base [m/s] (every ``push_interval_s``).

        The kick of a world is a hash of (seed, global world index, push count), so it does not depend on how many
        worlds this task holds nor on torch's global RNG."""
        import torch

        dev = self._qd_t.device
        k = self.common_step_counter // self._push_steps
        ids = torch.arange(self.cfg.world_offset, self.cfg.world_offset + self.num_envs, device=dev, dtype=torch.int64)
        key = _hash32(torch.full_like(ids, (self.cfg.seed * 0x9E3779B1 + k) & 0xFFFFFFFF))
        h0 = _hash32(key ^ _hash32(ids * 2))
        h1 = _hash32(key ^ _hash32(ids * 2 + 1))
        u = (torch.stack([h0, h1], 1) >> 8).to(torch.float32) * (1.0 / 2**24)  # 24 bits: exact, in [0, 1)
        self._qd_t[:, 0:2] += (u * 2 - 1) * self.cfg.push_vel


def step_log(reward_names, reward_terms, terrain_level=None) -> dict:
    """Per-step scalars for rsl-rl's logger (new tensors, reduced on the device: the logger keeps them until the
    iteration ends and reads them then).

    Args:
        reward_names: Names of the reward columns.
        reward_terms: Weighted per-term rewards of the step, (N, n_terms).
        terrain_level: Terrain curriculum level per world, (N,) int; ``None``: not logged.
    """
    means = reward_terms.mean(0)
    log = {f"reward/{nm}": means[k] for k, nm in enumerate(reward_names)}
    if terrain_level is not None:
        log["curriculum/terrain_level"] = terrain_level.float().mean()
    return log


def _hash32(x):
    """32-bit integer mix (xorshift-multiply, constants below 2**31 so int64 products cannot overflow) of an int64
    tensor holding values in [0, 2**32)."""
    x = x & 0xFFFFFFFF
    x = x ^ (x >> 16)
    x = (x * 0x21F0AAAD) & 0xFFFFFFFF
    x = x ^ (x >> 15)
    x = (x * 0x735A2D97) & 0xFFFFFFFF
    return x ^ (x >> 15)
