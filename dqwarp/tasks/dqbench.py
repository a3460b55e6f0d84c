"""DQ-Bench: grasp the object riding a moving platform (rsl-rl ``VecEnv`` of the high level).

The task reuses the low-level task (:class:`~dqwarp.tasks.locomotion.LocomotionTask`: world, arm IK, LLP
observations) with the platform and objects in the worlds, the LLP's commands written by this task
(``external_commands``) and its resets driven from here (``auto_reset=False``). One high-level step decodes the
action (EE-goal increments in the goal frame, gripper, base commands), runs ``ll_steps`` low-level steps with the
frozen low-level policy, then evaluates the episode outcomes and the observations in kernels
(``dqwarp/kernels/dqbench.py``; definitions in ``docs/dqbench.md``).

Observation groups (``TensorDict``, batch ``num_envs``; all in the robot frame: arm base, trunk heading):

* ``"teacher"`` (N, 86): object pose and velocity, platform position, base velocity, then ``"proprio"``.
* ``"proprio"`` (N, 67): what the student may see besides images (EE pose, EE goal, gripper, commands, attitude,
  joints, last action).
* ``"grasps"`` (N, K * 11): the object's K bank grasps (``assets_usd/grasps``) re-posed with its current pose.
* ``"object_feature"`` (N, F = 1024): the world's object's PointNet feature
  (:func:`dqwarp.models.pointnet.load_object_features`, written once at construction: a world keeps its object).
* ``"images"`` (N, 12, 54, 96): depth + mask of the two cameras, 3 frames, one per high-level step, each rendered
  ``image_delay_steps`` low-level steps (60-80 ms) before its step ended (when ``render``).

Reward: the high-level reward of the teacher (:data:`HL_REWARD_TERMS`, ``dqwarp/kernels/hl_rewards.py``,
``docs/teacher.md``), each weighted term logged as ``reward/<name>``. With ``yaw_limit_deg`` set (the teacher's
training) a turn of the trunk beyond it from its initial heading ends the episode.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

from dqwarp import b1z1_constants as rc
from dqwarp.contacts import ObjectContacts
from dqwarp.kernels import dqbench as kb
from dqwarp.kernels import hl_rewards as kh
from dqwarp.kernels import world as kw
from dqwarp.policies.llp import BENCH_LLP_CHECKPOINT, load_llp_policy, trained_task_overrides
from dqwarp.tasks.locomotion import LocomotionConfig, LocomotionTask, make_locomotion_cfg, reward_weights, step_log
from dqwarp.tasks.obs_buffers import ObsSnapshots

__all__ = [
    "BENCH_OWN_FIELDS",
    "BenchConfig",
    "BenchTask",
    "EPISODE_COUNTS",
    "EPISODE_FIELDS",
    "HL_REWARD_TERMS",
    "ROT_FRAMES",
    "llp_task_fields",
    "make_bench_cfg",
]

EPISODE_FIELDS = (
    "success",
    "one_shot",
    "dropped",
    "fell_off",
    "robot_fell",
    "time_out",
    "attempts",
    "steps_to_success",
    "steps_to_hold_end",
    "first_lift_step",
    "steps",
)
"""Per-episode results in :attr:`BenchTask.last_episode` (columns, in this order)."""
EPISODE_COUNTS = ("attempts", "steps_to_success", "steps_to_hold_end", "first_lift_step", "steps")
"""The integer columns of :data:`EPISODE_FIELDS` (the others are 0/1 flags)."""

HL_REWARD_TERMS = (
    ("approach", 0.5),
    ("lift", 0.8),
    ("completion", 3.5),
    ("acc", -0.001),
    ("command", 0.05),
    ("action_rate", -0.001),
    ("ee_orn", 0.01),
    ("base_orn", 0.05),
    ("base_approach", 0.01),
    ("base_height", 0.5),
    ("yaw", -0.4),
)
"""(name, weight) of each high-level reward term, in kernel column order (``dqwarp.kernels.hl_rewards``): the
paper's table, with the yaw term's weight negative so that its net sign is a penalty (the authors' code; as
printed, weight -0.4 times -tanh would reward turning), and ``base_orn`` at the code's 0.05 instead of the paper's
0.25: facing the object then paid about 24 per 100-step episode, as much as a success, which ends the episode
(the scripted expert, level 1, 8 worlds: returns 32-72 for successes, 26-40 for failures; at 0.05: 25-63 against
6-21). Definitions and the other choices: ``docs/teacher.md``."""


@dataclass(frozen=True, kw_only=True)
class BenchConfig:
    """High-level task configuration. Units: m, s, rad."""

    num_envs: int = 32
    device: str = "cpu"
    seed: int = 0
    world_offset: int = 0
    levels: tuple[int, ...] = (1,)
    """Platform level of each world, cycled over the worlds (0 static, 1-4 the benchmark's)."""
    objects: tuple[str, ...] | str = "seen"
    """Objects (``"seen"``, ``"unseen"``, ``"all"`` or YCB ids), assigned to worlds from the seed."""
    max_steps: int = 100
    """High-level steps per episode (15 s)."""
    ll_steps: tuple[int, ...] = (7, 8)
    """Low-level steps per high-level step, cycled over the steps (the original: 7 or 8 at random, mean 0.15 s)."""
    pos_clip: float = 0.05
    """Largest EE-goal position increment per high-level step [m] (VBC's static table: 0.02; the platform moves up
    to 0.3 m/s, 0.045 m per step, so 0.02 could not follow it)."""
    rot_clip: float = 0.1
    """Largest EE-goal rotation increment per step and component [rad]."""
    rot_frame: str = "rpy"
    """How actions 3-5 turn the EE goal: ``"rpy"`` adds them to its roll, pitch and yaw (the original's); ``"goal"``
    turns it by them as a rotation vector in its own frame, ``R <- R exp(w)`` (the goal's rpy stays the Euler
    triple nearest to the previous one): the same step turns the goal the same way whatever its orientation, with
    no gimbal lock at the top-down grasps (the teacher's option, ``docs/teacher.md``)."""
    goal_lo: tuple[float, float, float] = (0.0, -0.7, -0.6)
    goal_hi: tuple[float, float, float] = (0.8, 0.7, 0.6)
    """Workspace box of the EE goal in the goal frame [m] (the original's, x up to 0.8)."""
    init_goal_pos: tuple[float, float, float] = (0.46, 0.0, 0.25)
    init_goal_rpy: tuple[float, float, float] = (1.5708, 0.0, 0.0)
    vx_max: float = 0.45
    yaw_max: float = 0.6
    """Base commands are clipped to ``|vx| <= vx_max`` [m/s] and ``|yaw| <= yaw_max`` [rad/s], and zeroed when they
    would not make the LLP walk (:func:`~dqwarp.kernels.locomotion.is_walking`: ``|vx| <= 0.2`` and ``|yaw| <=
    0.5``), as its training zeroes them."""
    lift_margin: float = 0.08
    """Success: the object's origin this high [m] above its resting height on the platform top."""
    gripper_open: float | None = -1.2
    """Joint target [rad] of the open gripper (``None``: the joint's lower limit, -pi/2, the upper jaw at right angles
    to the lower one). -1.2 rad (69 deg) still opens the 8.5 cm the grasp banks assume (reached at about 65 deg,
    :class:`dqwarp.grasps.GraspSamplerConfig`) and sweeps less: from 0.75 m before a static platform (level 0, 32
    episodes, docs/log/dqbench.md, 2026-12-16) 19 successes against 15 fully open, 25 against 21 with the expert's
    jaw clearance. Must lie in the joint's range."""
    closed_eps: float = 0.02
    """Held: the gripper joint stays this far [rad] from fully closed (the jaws are held apart)."""
    grip_settle_speed: float = 0.3
    """Held: the gripper joint moves slower than this [rad/s] (settled). Measured in tests/test_grasp_scenes.py
    (soft drive Kp 5, Kd 2.5): an empty close swings the jaw at 1.7, 1.3, 0.9, 0.7, 0.5 rad/s over its first
    high-level steps and takes about 12 (1.8 s) to come within 0.02 rad of closed; a Rubik's cube clamped between
    the jaws creeps at 0.01-0.22 rad/s while the jaw settles on it."""
    hold_steps: int = 5
    """Consecutive held high-level steps (0.75 s) for a success."""
    retreat_distance: float = 0.1
    """One-shot: once the EE came within ``attempt_radius`` of the object, a distance this much [m] above the
    smallest so far is a retreat (a re-adjustment). Above the trunk's sway at the EE (2-3 cm median per step)."""
    attempt_radius: float = 0.12
    near_radius: float = 0.3
    far_radius: float = 0.5
    """Re-approach: the EE came within ``near_radius`` and later went beyond ``far_radius`` (the original's OSSR)."""
    fall_margin: float = 0.015
    """The object fell off when its origin is this far [m] below the platform top (the original's 0.015)."""
    reward_terms: tuple[tuple[str, float], ...] = HL_REWARD_TERMS
    """High-level reward weights (names of :data:`HL_REWARD_TERMS`; a term not listed weighs 0)."""
    command_radius: float = 0.6
    """The ``command`` term acts while the object is this close [m] to the arm base, horizontally (VBC's command
    penalty radius; the DQ code's 0.2 lies inside the arm's reach, where the expert stands 0.45 m off)."""
    base_distance: float = 0.6
    """The ``base_approach`` term peaks at this horizontal trunk-object distance [m] (the paper's offset)."""
    yaw_penalty_deg: float = 60.0
    """The ``yaw`` term acts beyond this turn [deg] of the trunk from its initial heading."""
    yaw_limit_deg: float | None = None
    """A turn beyond this [deg] ends the episode (flag ``F_YAW_LIMIT``); ``None``: never (the benchmark's episodes
    end by their outcomes only; the teacher trains with the paper's 70)."""
    object_feature_dim: int = 1024
    """Width of the ``object_feature`` group: that of the stored features (``assets_usd/object_features``)."""
    render: bool = False
    """Render the ``"images"`` group (dqwarp.render) once per high-level step."""
    image_delay_steps: tuple[int, ...] = (3, 4)
    """Perception delay: the step's frame is rendered this many low-level steps (0.02 s each) before the high-level
    step ends, cycled over the steps as ``ll_steps`` (the original grabs it 3 or 4 low-level steps before, at
    random: 60-80 ms). A reset world's frames all show its new episode at once."""
    llp_checkpoint: str | None = None
    """Frozen low-level policy; ``None``: the benchmark's pinned one (``checkpoints/llp/bench/model.pt``,
    :data:`dqwarp.policies.llp.BENCH_LLP_CHECKPOINT`)."""
    low: LocomotionConfig = field(
        default_factory=lambda: make_locomotion_cfg(
            spawn_xy=0.0,
            spawn_yaw=0.16,
            push_interval_s=0.0,
            ik_orn_weight=0.3,
            ik_max_rate=0.05,
            ik_max_pos_error=0.05,
            ik_max_orn_error=0.2,
            gripper_kp=5.0,
            gripper_kd=2.5,
            contact_cone="elliptic",
            contact_impratio=50.0,
            njmax=256,
        )
    )
    """Low-level task settings (worlds, seed, objects, commands and resets are set by this task). The LLP's own
    settings come from its checkpoint's ``config.json``, except the arm IK's (not learned): the orientation weight
    0.3 lets position win when a grasp orientation is out of the Z1's reach, and the arm targets move by at most
    0.05 rad per 5 ms physics step, the Z1's joint velocity limit (10 rad/s): without a limit (the LLP's training)
    the arm whipped through a reach-down near the elbow's singularity and knocked the robot over (measured with a
    harnessed trunk: 7 of 14 episodes ended with the robot down). The limit is on the target's rate
    (``ik_max_rate``), not on how far the target leads the joint (``ik_max_step``, 0.2 as in training): a target
    at most 0.05 rad ahead let Kp 400 / Kd 40 drive the arm at 0.5 rad/s at most, and gravity stalled reaches down
    (joints 30-50 cm short of goals that the same IK, run kinematically, reaches). The gripper drive is the
    original high-level environment's (Kp U[2, 5] there, 5 here; Kd 2.5) instead of the low-level asset's 400 / 40:
    the stiff jaw slammed shut in one high-level step and flung light objects out (018_plum), the soft one closes
    in about 0.6 s and squeezes (about 2.5 N m at a 5 cm width). Contacts use MuJoCo's elliptic friction cones
    with an impedance ratio of 50 (the LLP trains at MuJoCo's defaults, pyramidal and 1): MuJoCo's soft friction
    let grasped objects creep out of the jaws; on the close-start diagnostic (level 0, 32 episodes) GSR went
    from 15.6 % (pyramidal, 1) to 28.1 % (elliptic, 10), 43.8 % (50) and 40.6 % (200), and the LLP walks as before
    under it (``docs/log/dqbench.md``, 2026-12-13)."""
    platform_distance: float = 2.0
    """Platform start ahead of the robot [m] (the original: 2 m). Closer starts test grasping without walking."""
    capture: bool = True
    harness: bool = False
    """Diagnostic, not the benchmark: hold the trunk at its spawn pose (3 cm lower: standing height) with a stiff
    PD wrench every physics step, a virtual harness in the real physics (``harness_gains``). It removes the LLP's
    sway and falls, so that what remains is the grasp itself (IK, gripper, contacts, friction)."""
    harness_gains: tuple[float, float, float, float, float] = (20000.0, 2000.0, 3000.0, 300.0, 3000.0)
    """Harness wrench: kp_lin [N/m], kd_lin [N s/m], kp_ang [N m/rad], kd_ang [N m s/rad], max force [N]."""


ROT_FRAMES = ("rpy", "goal")
"""Values of ``BenchConfig.rot_frame``."""


def make_bench_cfg(**overrides) -> BenchConfig:
    """Default benchmark configuration with keyword overrides."""
    cfg = dataclasses.replace(BenchConfig(), **overrides)
    if cfg.num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {cfg.num_envs}")
    bad = [lv for lv in cfg.levels if lv not in (0, 1, 2, 3, 4)]
    if bad or not cfg.levels:
        raise ValueError(f"levels must be a non-empty tuple of 0..4, got {cfg.levels}")
    if not cfg.ll_steps or min(cfg.ll_steps) < 1:
        raise ValueError(f"ll_steps must be positive, got {cfg.ll_steps}")
    if not cfg.image_delay_steps or not all(0 <= d < min(cfg.ll_steps) for d in cfg.image_delay_steps):
        raise ValueError(
            f"image_delay_steps must be a non-empty tuple of 0 .. min(ll_steps) - 1, got {cfg.image_delay_steps}"
        )
    if cfg.rot_frame not in ROT_FRAMES:
        raise ValueError(f"rot_frame must be one of {ROT_FRAMES}, got {cfg.rot_frame!r}")
    reward_weights(cfg.reward_terms, HL_REWARD_TERMS)  # raises on an unknown or repeated term
    from dqwarp.models.pointnet import load_object_features

    width = load_object_features()[1].shape[1]
    if cfg.object_feature_dim != width:
        raise ValueError(f"object_feature_dim must be the stored features' width {width}, got {cfg.object_feature_dim}")
    if cfg.gripper_open is not None:
        lo, hi = gripper_range()
        if not lo <= cfg.gripper_open < hi:
            raise ValueError(
                f"gripper_open must lie in [{lo:.4f}, {hi}) rad (the gripper joint's range), got {cfg.gripper_open}"
            )
    return cfg


def gripper_range() -> tuple[float, float]:
    """The gripper joint's (fully open, closed) limits [rad] from the robot spec."""
    gj = {j["name"]: j for j in rc.robot_spec()["joints"]}[rc.GRIPPER_JOINT]
    return float(gj["lower_rad"]), float(gj["upper_rad"])


BENCH_OWN_FIELDS = ("ik_", "gripper_", "contact_", "object_friction", "njmax")
"""Prefixes of the low-level task fields that stay the benchmark's (:attr:`BenchConfig.low`) whatever the LLP
checkpoint was trained with: the arm IK, the gripper, the contact model, the objects' friction and the solver's
constraint-row budget are not learned."""


def llp_task_fields(checkpoint) -> dict:
    """The fields of an LLP checkpoint's training config (its ``config.json``) that the benchmark's low-level task
    takes: all but the evaluation's own (:func:`dqwarp.policies.llp.trained_task_overrides`) and
    :data:`BENCH_OWN_FIELDS`."""
    return {k: v for k, v in trained_task_overrides(checkpoint).items() if not k.startswith(BENCH_OWN_FIELDS)}


class BenchTask:
    """The DQ-Bench high-level task; see the module docstring.

    Args:
        cfg: Configuration.
        schedule: Optional fixed episode queues (:class:`dqwarp.schedule.WorldQueues`, one per world; ``cfg.objects``
            arranged by :func:`dqwarp.schedule.objects_config_for` and ``cfg.world_offset`` 0). World ``w`` then
            runs exactly its queue's episodes, each from the initial state its key draws (terrain, platform,
            spawn noise, motor strength, the robot's randomised mass, COM and friction: the same episode on any
            world), at the queue's levels (``cfg.levels`` is unused), then idles. :attr:`episode_slot_t` names the
            running episode, :attr:`last_episode_slot` the last finished one. Without a schedule every world
            draws its episodes from its own random streams, at the cycled levels (training).
    """

    def __init__(self, cfg: BenchConfig, schedule=None):
        import torch
        from tensordict import TensorDict

        from dqwarp.grasps import stack_grasp_banks
        from dqwarp.models.pointnet import load_object_features
        from dqwarp.platform import PlatformTrajectory, make_platform_cfg

        self.cfg = cfg
        self.num_envs = n = cfg.num_envs
        self.num_actions = kb.N_HL_ACTIONS
        self.max_episode_length = cfg.max_steps
        ckpt = cfg.llp_checkpoint or str(BENCH_LLP_CHECKPOINT)
        low_cfg = dataclasses.replace(cfg.low, **llp_task_fields(ckpt))
        low_cfg = dataclasses.replace(
            low_cfg,
            num_envs=n,
            device=cfg.device,
            seed=cfg.seed,
            world_offset=cfg.world_offset,
            with_objects=True,
            objects=cfg.objects,
            external_commands=True,
            auto_reset=False,
            terrain_curriculum=False,
            push_interval_s=0.0,
            spawn_xy=cfg.low.spawn_xy,
            spawn_yaw=cfg.low.spawn_yaw,
            episode_s=1.0e6,
            platform_distance=cfg.platform_distance,
            capture=False,
        )
        self._platform = None
        self._harness_ref = None
        self.low = low = LocomotionTask(low_cfg, substep_hook=self._substep)
        self.world = world = low.world
        dev = self.device_wp = world.device
        self.device = low.device
        self.schedule = schedule
        if schedule is not None:
            if schedule.num_worlds != n or cfg.world_offset != 0:
                raise ValueError(
                    f"schedule holds {schedule.num_worlds} worlds, the task {n} (offset {cfg.world_offset})"
                )
            got = tuple(o.ycb_id for o in world.objects)
            if got != tuple(schedule.objects):
                raise ValueError(
                    f"the world's objects {got} are not the schedule's {schedule.objects}: pass "
                    "objects=dqwarp.schedule.objects_config_for(schedule.objects, seed)"
                )
        levels = np.array([cfg.levels[(cfg.world_offset + i) % len(cfg.levels)] for i in range(n)], np.int32)
        self.levels = levels
        d = cfg.platform_distance
        pcfg = make_platform_cfg(workspace_x=(min(0.8, d - 0.3), d + 1.0))
        self._platform = PlatformTrajectory(world, pcfg, levels, seed=cfg.seed)
        self.llp = load_llp_policy(low, Path(ckpt))
        self.llp_checkpoint = ckpt

        z = lambda *shape, dtype=float: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        self._actions = z(n, kb.N_HL_ACTIONS)
        self._goal_pos = z(n, dtype=wp.vec3)
        self._goal_rpy = z(n, dtype=wp.vec3)
        self._last_action = z(n, kb.N_HL_ACTIONS)
        self._flags = z(n, kb.N_FLAGS, dtype=wp.int32)
        self._counts = z(n, kb.N_COUNTS, dtype=wp.int32)
        self._min_dist = z(n)
        self.contacts = ObjectContacts(world)
        """The object's contacts with the jaws, the platform and the ground (:class:`dqwarp.contacts.ObjectContacts`),
        updated once per high-level step, before the outcomes."""
        self._done = z(n, dtype=wp.bool)
        self._robot_fell = z(n, dtype=wp.bool)
        self.reward_names, weights = reward_weights(cfg.reward_terms, HL_REWARD_TERMS)
        self._reward_weights = wp.array(np.array(weights, np.float32), dtype=float, device=dev)
        self._reward_state = z(n, kh.N_STATE)
        self._reward_terms = z(n, kh.N_HL_TERMS)
        self._reward = z(n)
        self._teacher = z(n, kb.TEACHER_DIM)
        self._proprio = z(n, kb.PROPRIO_DIM)
        ids = [o.ycb_id for o in world.objects]
        poses, valid, widths = stack_grasp_banks(ids)
        self.num_grasps = k = poses.shape[1]
        self._grasp_poses = wp.array(poses.reshape(n, k, 7), dtype=wp.transform, device=dev)
        self._grasp_valid = wp.array(valid.astype(np.float32), dtype=wp.float32, device=dev)
        self._grasp_width = wp.array(widths, dtype=wp.float32, device=dev)
        self._grasps = z(n, k, kb.GRASP_FEATURES)
        _, features = load_object_features(ids)  # one row per world: its object's stored PointNet feature
        self._object_feature = wp.array(features, dtype=float, device=dev)
        spawn_p = world.spawn_platform.numpy()
        spawn_o = world.spawn_object.numpy()
        half_h = 0.5 * world.cfg.platform_size[2]
        self._rest_height = wp.array((spawn_o[:, 2] - spawn_p[:, 2] - half_h).astype(np.float32), device=dev)
        self._half_h = half_h
        self._gripper_coord = 7 + world.joint_index[rc.GRIPPER_JOINT]
        self._gripper_col = world.joint_index[rc.GRIPPER_JOINT]
        fully_open, self._gripper_closed = gripper_range()
        self._gripper_open = fully_open if cfg.gripper_open is None else float(cfg.gripper_open)
        self._arm_base_offset = low._arm_base_offset
        self._trunk_body = world.body_index["trunk"]
        if cfg.harness:
            # (position, velocity: zero, quaternion) reference of the trunk, set at each reset
            self._harness_ref = (z(n, dtype=wp.vec3), z(n, dtype=wp.vec3), z(n, dtype=wp.quat))

        t = wp.to_torch
        self.actions_t = t(self._actions)
        self.dones_t = t(self._done)
        self.rewards_t = t(self._reward)
        self.reward_terms_t = t(self._reward_terms)
        """Weighted high-level reward terms of the last step (N, len(HL_REWARD_TERMS)), columns ``reward_names``."""
        self.time_outs_t = torch.zeros(n, dtype=torch.bool)
        self.flags_t = t(self._flags)
        self.counts_t = t(self._counts)
        self._robot_fell_t = t(self._robot_fell)
        self.last_episode = torch.zeros(n, len(EPISODE_FIELDS), dtype=torch.int32)
        """Results of each world's last finished episode (N, len(EPISODE_FIELDS)), written when it ends."""
        self.episode_count = torch.zeros(n, dtype=torch.int64)
        groups = {
            "teacher": t(self._teacher),
            "proprio": t(self._proprio),
            "grasps": t(self._grasps).view(n, -1),
            "object_feature": t(self._object_feature),
        }
        self.renderer = None
        if cfg.render:
            from dqwarp.render import DepthMaskRenderer

            self.renderer = DepthMaskRenderer(world)
            groups["images"] = self.renderer.images
        self.obs = TensorDict(groups, batch_size=[n], device=self.device)
        self._obs_out = ObsSnapshots(self.obs)  # what get_observations() / step() return
        self.extras: dict = {"time_outs": self.time_outs_t, "log": {}}
        self._hl_step = 0
        self._all = wp.array(np.ones(n, bool), dtype=wp.bool, device=dev)
        self._slot = wp.full(n, -1, dtype=wp.int32, device=dev)
        self.episode_slot_t = t(self._slot)
        """Queue index (N,) int32 of each world's running scheduled episode; -1 while waiting, idle or without a
        schedule."""
        self.last_episode_slot = torch.full((n,), -1, dtype=torch.int32)
        """Queue index (N,) int32 of each world's last finished episode (-1: not a scheduled one)."""
        if schedule is not None:
            self._init_schedule(schedule)
        self.on_low_step = None
        """Optional callable run after every low-level step (the USD export records each control step)."""
        if cfg.capture:
            low.capture()  # the platform's substep kernel is in place: record the control step with it
        self.reset(self._all)

    @property
    def episode_length_buf(self):
        """High-level steps of each world's running episode (N,) int32 (a view of the outcome counters)."""
        return self.counts_t[:, kb.C_STEP]

    @episode_length_buf.setter
    def episode_length_buf(self, value) -> None:
        # rsl-rl's init_at_random_ep_len assigns random lengths: the worlds then time out at different steps
        self.counts_t[:, kb.C_STEP] = value.to(self.counts_t.dtype)

    # ------------------------------------------------------------------ internals
    def _init_schedule(self, schedule) -> None:
        """Device copies of the queues, the robot's un-randomised trunk mass and COM, the randomised shapes."""
        w, low, dev, n = self.world, self.low, self.device_wp, self.num_envs
        m, bpw, trunk = w.model, w.bodies_per_world, w.body_index["trunk"]
        self._sched_keys = wp.array(schedule.keys.astype(np.int32), dtype=wp.int32, device=dev)
        self._sched_levels = wp.array(schedule.levels.astype(np.int32), dtype=wp.int32, device=dev)
        self._sched_len = wp.array(schedule.lengths.astype(np.int32), dtype=wp.int32, device=dev)
        self._cursor = wp.zeros(n, dtype=wp.int32, device=dev)
        # the low-level task randomised the trunk at construction: take world 0's draw back off (host reads, once)
        # and use that one value everywhere (every world holds the same robot; per-world differences would be
        # float32 rounding that depends on the world's construction-time draw, i.e. on which world runs an episode)
        prm = low._priv_params.numpy()
        mass0 = np.float32(m.body_mass.numpy()[trunk] - prm[0, 0])
        com0 = (m.body_com.numpy()[trunk] - prm[0, 1:4]).astype(np.float32)
        self._base_mass = wp.array(np.full(n, mass0, np.float32), dtype=float, device=dev)
        self._base_com = wp.array(np.tile(com0, (n, 1)), dtype=wp.vec3, device=dev)
        shape_world, shape_body = m.shape_world.numpy(), m.shape_body.numpy()
        per_world = [[] for _ in range(n)]
        for s in range(m.shape_count):  # the shapes LocomotionTask._randomize_physics gives the world's friction
            wid = shape_world[s]
            if wid >= 0 and (shape_body[s] < 0 or shape_body[s] - wid * bpw < w.robot_bodies):
                per_world[wid].append(s)
        shapes = np.full((n, max(len(x) for x in per_world)), -1, np.int32)
        for i, x in enumerate(per_world):
            shapes[i, : len(x)] = x
        self._dr_shapes = wp.array(shapes, dtype=wp.int32, device=dev)
        self._terrain_rng = w.terrain.rng_state if w.terrain is not None else wp.zeros(n, dtype=wp.uint32, device=dev)

    def _begin_scheduled(self, mask: wp.array) -> None:
        import newton

        w, lc = self.world, self.low.cfg
        m = w.model
        begin = self._hl_step % len(self.cfg.ll_steps) == 0
        wp.launch(
            kb.begin_scheduled_episode_kernel,
            dim=self.num_envs,
            inputs=[
                mask,
                self._sched_keys,
                self._sched_levels,
                self._sched_len,
                begin,
                wp.vec2(*lc.added_mass_kg),
                float(lc.com_offset_m),
                wp.vec2(*lc.friction_range),
                w.body_index["trunk"],
                w.bodies_per_world,
                self._base_mass,
                self._base_com,
                self._dr_shapes,
            ],
            outputs=[
                self._cursor,
                self._slot,
                self._platform.levels,
                self._platform.rng,
                self.low._rng,
                self._terrain_rng,
                m.body_mass,
                m.body_inv_mass,
                m.body_com,
                m.shape_material_mu,
                self.low._priv_params,
            ],
            device=self.device_wp,
        )
        w.notify_model_changed(newton.ModelFlags.BODY_INERTIAL_PROPERTIES | newton.ModelFlags.SHAPE_PROPERTIES)

    def _substep(self, state) -> None:
        if self._platform is not None:
            self._platform.substep(state)
        if self._harness_ref is not None:
            kp, kd, kpa, kda, fmax = self.cfg.harness_gains
            pos, vel, quat = self._harness_ref
            wp.launch(
                kw.apply_platform_wrench_kernel,
                dim=self.num_envs,
                inputs=[
                    state.body_q,
                    state.body_qd,
                    self._trunk_body,
                    self.world.bodies_per_world,
                    pos,
                    vel,
                    quat,
                    0.0,
                    9.81,
                    kp,
                    kd,
                    kpa,
                    kda,
                    fmax,
                ],
                outputs=[state.body_f],
                device=self.device_wp,
            )

    def _goal_to_world(self, hold_if_standing: bool = False) -> None:
        cmds, gp, gq = self.low.command_arrays
        wp.launch(
            kb.goal_to_world_kernel,
            dim=self.num_envs,
            inputs=[
                self.world._root_pose,
                self._arm_base_offset,
                self._goal_pos,
                self._goal_rpy,
                cmds,
                hold_if_standing,
            ],
            outputs=[gp, gq],
            device=self.device_wp,
        )

    def _compute_obs(self) -> None:
        w, low = self.world, self.low
        cmds, _, _ = low.command_arrays
        wp.launch(
            kb.compute_bench_obs_kernel,
            dim=self.num_envs,
            inputs=[
                w.gathered,
                low._default,
                low._policy_to_newton,
                w.state_0.body_qd,
                w.object_body,
                w.bodies_per_world,
                self._arm_base_offset,
                self._goal_pos,
                self._goal_rpy,
                cmds,
                self._flags,
                self._last_action,
                self._grasp_poses,
                self._grasp_valid,
                self._grasp_width,
            ],
            outputs=[self._teacher, self._proprio, self._grasps],
            device=self.device_wp,
        )

    def _compute_rewards(self) -> None:
        """The high-level reward of the step and the yaw limit (after the outcomes: it reads their counters)."""
        c, w, low = self.cfg, self.world, self.low
        cmds, _, _ = low.command_arrays
        yaw_limit = 0.0 if c.yaw_limit_deg is None else math.radians(c.yaw_limit_deg)
        wp.launch(
            kh.compute_hl_rewards_kernel,
            dim=self.num_envs,
            inputs=[
                w._root_pose,
                w._dof_pos,
                w._dof_vel,
                low._policy_to_newton,
                self._gripper_col,
                self._gripper_closed,
                c.closed_eps,
                w._ee_pose,
                w._object_pose,
                w._platform_pose,
                self._half_h,
                self._rest_height,
                self.contacts.flags,
                self._counts,
                cmds,
                self._actions,
                low._heights,
                low._half[0],
                low._half[1],
                self._arm_base_offset,
                self._reward_weights,
                c.lift_margin,
                c.command_radius,
                c.base_distance,
                low.cfg.base_height_target,
                math.radians(c.yaw_penalty_deg),
                yaw_limit,
            ],
            outputs=[self._reward_state, self._flags, self._reward_terms, self._reward, self._done],
            device=self.device_wp,
        )

    def reset(self, mask: wp.array) -> None:
        """Start new episodes in the masked worlds (N,) ``wp.bool``: platform and object, robot, goal, outcomes."""
        c = self.cfg
        if self.schedule is not None:
            self._begin_scheduled(mask)
        self._platform.reset(mask)
        self.low.reset(mask)
        if self._harness_ref is not None:
            wp.launch(
                kb.set_harness_reference_kernel,
                dim=self.num_envs,
                inputs=[mask, self.world._root_pose, 0.03],
                outputs=[self._harness_ref[0], self._harness_ref[2]],
                device=self.device_wp,
            )
        wp.launch(
            kb.reset_bench_episode_kernel,
            dim=self.num_envs,
            inputs=[mask, wp.vec3(*c.init_goal_pos), wp.vec3(*c.init_goal_rpy)],
            outputs=[self._goal_pos, self._goal_rpy, self._last_action, self._flags, self._counts, self._min_dist],
            device=self.device_wp,
        )
        w = self.world
        wp.launch(
            kh.reset_hl_rewards_kernel,
            dim=self.num_envs,
            inputs=[
                mask,
                w._root_pose,
                w._dof_vel,
                self.low._policy_to_newton,
                w._ee_pose,
                w._object_pose,
                w._platform_pose,
                self._half_h,
                self._rest_height,
            ],
            outputs=[self._reward_state],
            device=self.device_wp,
        )
        # zero action: gripper open, base at rest, goal unchanged
        cmds, _, _ = self.low.command_arrays
        wp.to_torch(cmds)[wp.to_torch(mask)] = 0.0
        self._goal_to_world()
        self.low.compute_obs(mask, shift=False)  # the new goal and zero commands; no time passed
        self._compute_obs()
        if self.renderer is not None:
            self.renderer.reset(mask)
            self.renderer.refill()

    # ------------------------------------------------------------------ VecEnv
    def get_observations(self):
        """Current observations: a snapshot of the working buffers ``self.obs``, unchanged by the next ``step()``
        (see :mod:`dqwarp.tasks.obs_buffers`)."""
        return self._obs_out.publish()

    def step(self, actions):
        """One high-level step (``ll_steps`` low-level steps). Returns ``(obs, rewards (N,), dones (N,), extras)``.

        The reward is the high-level one (:data:`HL_REWARD_TERMS`; its weighted terms in :attr:`reward_terms_t`).
        Finished worlds are reset; their results are in :attr:`last_episode` and counted in :attr:`episode_count`.
        """
        import torch

        c, low, w = self.cfg, self.low, self.world
        self.actions_t.copy_(actions)
        cmds, _, _ = low.command_arrays
        wp.launch(
            kb.decode_hl_actions_kernel,
            dim=self.num_envs,
            inputs=[
                self._actions,
                c.pos_clip,
                c.rot_clip,
                c.rot_frame == "goal",
                wp.vec3(*c.goal_lo),
                wp.vec3(*c.goal_hi),
                c.vx_max,
                c.yaw_max,
                self._gripper_coord,
                w.coords_per_world,
                self._gripper_open,
                self._gripper_closed,
            ],
            outputs=[self._goal_pos, self._goal_rpy, cmds, w.control.joint_target_q, self._flags, self._last_action],
            device=self.device_wp,
        )
        self._robot_fell_t.zero_()
        self._goal_to_world()
        n_ll = c.ll_steps[self._hl_step % len(c.ll_steps)]
        render_after = n_ll - 1 - c.image_delay_steps[self._hl_step % len(c.image_delay_steps)]
        for i in range(n_ll):
            if i > 0:  # the walking worlds' goal follows the trunk; the first step has it from the decision
                self._goal_to_world(hold_if_standing=True)
            low.compute_obs(low._none, shift=False)  # this step's commands and goal; low.step pushed the frame
            with torch.inference_mode():
                a = self.llp(low.obs)
            low.step(a)
            self._robot_fell_t |= low.terminated_t
            if self.on_low_step is not None:
                self.on_low_step()
            if self.renderer is not None and i == render_after:
                self.renderer.update()
        self._hl_step += 1
        self.contacts.update()
        wp.launch(
            kb.compute_outcomes_kernel,
            dim=self.num_envs,
            inputs=[
                w._object_pose,
                w._platform_pose,
                w._ee_pose,
                w._dof_pos,
                w._dof_vel,
                self._gripper_col,
                self._gripper_closed,
                self.contacts.flags,
                self._rest_height,
                self._half_h,
                self._robot_fell,
                c.lift_margin,
                c.closed_eps,
                c.grip_settle_speed,
                c.hold_steps,
                c.attempt_radius,
                c.near_radius,
                c.far_radius,
                c.retreat_distance,
                c.fall_margin,
                c.max_steps,
            ],
            outputs=[self._flags, self._counts, self._min_dist, self._done],
            device=self.device_wp,
        )
        self._compute_rewards()
        if self.schedule is not None:
            wp.launch(
                kb.end_waiting_kernel,
                dim=self.num_envs,
                inputs=[self._slot, self._cursor, self._sched_len],
                outputs=[self._done],
                device=self.device_wp,
            )
        done = self.dones_t
        f, k = self.flags_t, self.counts_t
        result = torch.stack(
            [
                f[:, kb.F_SUCCESS],
                f[:, kb.F_ONE_SHOT],
                f[:, kb.F_DROPPED],
                f[:, kb.F_FELL_OFF],
                f[:, kb.F_ROBOT_FELL],
                f[:, kb.F_TIME_OUT],
                k[:, kb.C_ATTEMPTS],
                k[:, kb.C_SUCCESS_STEP],
                k[:, kb.C_HOLD_END],
                k[:, kb.C_FIRST_LIFT],
                k[:, kb.C_STEP],
            ],
            1,
        )
        self.last_episode = torch.where(done[:, None], result, self.last_episode)
        self.last_episode_slot = torch.where(done, self.episode_slot_t, self.last_episode_slot)
        self.episode_count += done.long()
        self.time_outs_t.copy_(f[:, kb.F_TIME_OUT].bool() & done)
        self.extras["log"] = {
            **step_log(self.reward_names, self.reward_terms_t),
            "bench/success": f[:, kb.F_SUCCESS].float().mean(),
            "bench/yaw_limit": f[:, kb.F_YAW_LIMIT].float().mean(),
        }
        self.reset(self._done)
        return self._obs_out.publish(), self.rewards_t, self.dones_t, self.extras

    @property
    def object_ids(self) -> list[str]:
        """YCB id of each world's object."""
        return [o.ycb_id for o in self.world.objects]
