"""Scripted privileged expert: the oracle row of DQ-Bench and the proof that the physics permits grasps.

It reads only the benchmark task's ``"teacher"`` and ``"grasps"`` observation groups (robot frame: arm base,
trunk heading) and outputs the high-level action (:data:`dqwarp.kernels.dqbench.N_HL_ACTIONS`): it walks to the
platform while turning toward the object, picks the best bank grasp that approaches from the robot's side and
not from below, leads the moving object by its velocity, moves the EE goal to a pre-grasp point behind the grasp,
then onto it, closes the gripper and lifts.

Phases per world: 0 approach (walk, arm tucked), 1 pre-grasp, 2 grasp, 3 close, 4 lift. ``reset(mask)`` at
episode starts (the evaluator calls it with the task's dones).

A date in the settings' reasons ("log 2026-12-16") names the entry of ``docs/log/dqbench.md`` that measured it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from dqwarp.grasps import GraspSamplerConfig
from dqwarp.kernels import dqbench as kb
from dqwarp.kernels import locomotion as kl
from dqwarp.models.gfm import frame_from_axes, rotation_vector, rpy_to_matrix

__all__ = ["ExpertConfig", "ScriptedExpert"]

MAX_OPENING_M = GraspSamplerConfig().max_opening_m
"""The Z1 gripper's usable opening at the tip pads [m], as the grasp banks assume it."""


@dataclass(frozen=True, kw_only=True)
class ExpertConfig:
    """Gains and thresholds of the scripted expert. Units: m, s, rad."""

    stand_off: float = 0.45
    """Desired forward distance [m] of the object from the arm base while grasping."""
    reach_start: float = 0.9
    """Start reaching when the object is this close [m] to the arm base (horizontally)."""
    vx_gain: float = 1.2
    yaw_gain: float = 2.0
    lead_s: float = 0.15
    """Lead the object by the platform's velocity relative to the robot times this time [s] (one high-level step:
    the goal is set from this step's observation and reached during the next). The platform's, not the object's:
    once the jaws touch the object, leading by its own velocity pushes it further (positive feedback, measured: the
    EE overshot the grasp by 5 cm and knocked objects off). 0.3 s (until log 2026-12-17) put the goal 4 cm ahead of a
    platform at 0.13 m/s while the EE followed its goal (per-axis median 5 mm, distance 1 cm), so the EE sat past
    the object along the closing axis and the descent's gate held the descent for 7-16 steps at a time (level 1, 32
    worlds: 229 of 661 grasp-phase steps held). Level 1, seen, 64 episodes each (seeds 0 1): 0.0 28, 0.08 29, 0.15
    35, 0.2 28, 0.3 25 successes; seeds 2 3 (held out): 0.15 42, 0.3 31."""
    lead_velocity: str = "platform"
    """The velocity the lead (and, while reaching, the base's follow) uses: ``"platform"``, the platform's relative
    to the robot, estimated from its position's finite difference (the expert's memory, ``vel_smoothing``), or
    ``"object"``, the object's velocity as the teacher observes it (the world velocity in the robot frame, the
    ``teacher`` group's 7:10): a function of the current observation, for the DAgger warm start (the lead made 2.9
    cm RMS of the pre-grasp labels that the observation did not explain, docs/log/teacher.md 2026-12-21)."""
    hl_dt: float = 0.15
    """High-level step [s] (7.5 low-level steps of 20 ms on average)."""
    vel_smoothing: float = 0.5
    """Weight of the newest finite difference in the platform velocity estimate (exponential average)."""
    grasp_depth: float = 0.02
    """Go this far [m] past the bank's grasp point along the approach, so that the object sits deeper between the
    jaws: the Z1's upper jaw swings about a hinge 0.086 m behind the EE point, and closing on an object at the tip
    squeezes it out forward (measured on 018_plum: its centre slid from 1.8 to 8 cm past the EE point while the jaw
    closed)."""
    jaw_clearance: float = 0.005
    """Aim the fixed lower jaw this far [m] off the object along the closing axis while descending and closing, at
    most half the spare opening (``(max_opening - width) / 2``, :class:`dqwarp.grasps.GraspSamplerConfig`): within
    the arm's 1-2 cm tracking error the jaw landed on the object's near side and pushed it off the platform (level
    0, 0.75 m start, 16 worlds, log 2026-12-16: in each of the 6 episodes that ended off the platform the first robot
    contact with the object was ``link06``, which carries the fixed jaw, during the descent; in the successful ones
    the jaws touched it only when closing). The closing upper jaw pushes the object onto the lower one. 1.5 cm
    until log 2026-12-17; the descent's gate (log 2026-12-16) keeps the fixed jaw off the object since. With 1.5 cm the
    hinged jaw had to push the object 1.5 cm over the platform (friction 2); on the low objects (flat tools,
    sponge, dice, Lego; 10 of the 12 seen objects with no success at level 1, 0.75 m start) its tilted tip pad
    seems to jam them there (on the fork it stalled 4-5 mm short of the fixed jaw, log 2026-12-17) and the lift left
    them behind. The 12 low seen objects, 0.75 m start, 36 worlds: 12 successes of 39 episodes at 0.005, 3 of 37
    at 0.015. Level 1, seen, 64 episodes each (seeds 0 1): 0 35 (31 % off the platform), 0.005 40, 0.01 36, 0.015
    35 successes; seeds 2 3 (held out): 0.005 48, 0.015 42 (each within the +-6 spread of a difference)."""
    pre_grasp: float = 0.10
    """Pre-grasp point this far [m] behind the grasp along its approach axis."""
    pre_tol: float = 0.04
    grasp_tol: float = 0.02
    descent_step: float = 0.02
    """Largest goal step [m] per high-level step along the approach from the pre-grasp onto the grasp (sideways
    the goal follows the object at the task's ``pos_clip``)."""
    descent_gate: float = 0.005
    """Margin [m] of the descent's gate: while the EE sits more than the clearance less this (at least this) off
    its aim point (``clear`` from the grasp point, without the lead) toward the object along the closing axis, the
    descent holds its depth and corrects sideways (the fixed jaw landed on the object's top and pushed it off,
    log 2026-12-16); 0 turns the gate off. With a clearance of at least twice the margin it holds while the fixed
    jaw's gap to the object is below the margin; at the default clearance (equal to the margin) the floor applies:
    it holds once the fixed jaw is more than the margin over the object's near side."""
    close_steps: int = 3
    """Close for at least this many steps, then until the jaw has settled (``grip_settle``)."""
    close_max_steps: int = 20
    grip_settle: float = 0.02
    """The jaw has settled when its joint moved by less than this [rad] in one high-level step: the soft drive
    (Kp 5) takes 0.5-1.5 s to close on an object, and lifting after a fixed 6 steps (0.9 s) dragged objects whose
    jaw was still swinging (gripper at -1.1 rad of -1.57 open) off the platform."""
    empty_grip: float = 0.02
    """After closing, a gripper joint within this [rad] of its closed limit holds nothing: open and retry."""
    lift_height: float = 0.2
    lift_rate: float = 0.03
    min_approach_x: float = -0.2
    """Only grasps whose approach axis does not point back at the robot (x component above this; top-down grasps,
    x about 0, are the natural ones for objects below the arm base)."""
    max_approach_z: float = 0.3
    """No grasps approaching from below (approach z above this)."""
    wrist_reach: tuple[float, float] = (0.15, 0.6)
    """Admissible distance [m] of the wrist centre (the grasp point minus ``wrist_to_ee`` along the approach) from
    the shoulder joint: the Z1's upper arm is 0.35 m and its forearm 0.29 m long."""
    wrist_to_ee: float = 0.235
    """Distance [m] from the wrist joints to the EE point along the approach axis (link05 -> EE point)."""
    shoulder_z: float = 0.1035
    """Height [m] of the shoulder joint above the arm base (link00 -> link02)."""
    pre_turn: bool = True
    """On the way to the platform (phase 0, after ``settle_steps``) turn the goal orientation toward the grasp the
    robot would pick standing ``stand_off`` in front of the object, facing it; the arm stays tucked."""
    turn_cost: float = 0.5
    """Grasp choice: a radian of the largest rpy step from the goal orientation counts as much as this much less
    alignment of the approach with the shoulder-grasp direction (a cosine). The task turns the goal by at most
    ``BenchConfig.rot_clip`` (0.1 rad) per component and step: at level 1 (2 m start, 16 worlds) the goal of the
    chosen grasp started 2-2.9 rad away and turning it took up to 4 s of the 15 (log 2026-12-16)."""
    down_weight: float = 2.0
    """Grasp choice: add this times the approach axis's downward component (``-approach_z``, the sine of the grasp's
    pitch in the GFM's 6-D pose) to the key, so that top-down grasps win when admissible. A score linear in the 6-D
    pose is what the GFM's attention can express (``q . (W_k g + b)`` is linear in ``g`` for a given object
    query), so the DAgger warm start's attention target can be fitted by it. Tuning seeds, 30 seen objects, 2
    episodes each, the same episodes, with ``rechoose``, against 0 without it (log 2026-12-20): level 1 seeds 0-3
    138 of 240 against 117; level 2 seed 0 14 of 60 against 9; level 4 seed 0 25 of 60 against 16 (the top-down
    approach does not sweep the jaw across the platform, and its pre-grasp point sits above the object)."""
    orn_tol: float = 0.25
    """Pre-grasp orientation tolerance [rad] (approach and closing axes): the jaws close in the grasp's plane."""
    hover: float = 0.08
    hover_radius: float = 0.12
    """While farther than ``hover_radius`` [m] from the pre-grasp point, aim ``hover`` [m] above it."""
    settle_steps: int = 5
    """Keep the arm tucked for this many high-level steps after a reset: the robot drops onto the terrain from
    its spawn height, and reaching at once tipped it (level 0, close start: the trunk rolled 0.1-0.25 rad in the
    first step and 2 of 16 robots rolled over while reaching)."""
    walk_bearing: float = 0.5
    """On the way to the platform the forward command is scaled by ``1 - |bearing| / walk_bearing`` (at least 0):
    the robot turns toward the object before it walks (walking while the object was 0.5-1 rad to the side took the
    robot past it: the LLP turns less while walking, log 2026-12-14)."""
    reach_band: float = 0.2
    bearing_band: float = 0.6
    """While reaching (phases 1 and 4; in 2 and 3 it stands) the base corrects its distance only beyond
    ``reach_band`` [m] from
    ``stand_off`` and its heading only beyond ``bearing_band`` [rad]: base commands near the object make the LLP
    step, and the trunk's sway knocked the objects off the platform (level 0, close start: 2.3 cm median
    platform motion in the robot frame per step and 8 of 10 episodes off the platform, 0.8 cm and 10 of 28 with
    the base still)."""
    follow_band: float = 0.15
    """While reaching, platform speeds [m/s] below this are not followed (see ``reach_band``)."""
    vx_step: float = 0.1
    yaw_step: float = 0.2
    """Largest change of the forward [m/s] and yaw-rate [rad/s] commands per high-level step (0.67 m/s^2, 1.3
    rad/s^2): the LLP was trained on commands held for 3 s, and commands that jumped between their limits from one
    step to the next tipped it over (log 2026-12-14)."""
    min_vx: float = 0.25
    min_yaw: float = 0.55
    """On the way to the platform, a base command that the task would zero (the LLP's standing zone, ``|vx| <=
    0.2`` and ``|yaw| <= 0.5``) becomes the slowest walking one when worth a step: a turn of at least ``min_yaw``
    [rad/s] while ``|yaw| > turn_tol``, else a walk of at least ``min_vx`` [m/s] while ``|vx| > walk_tol``. Without
    it a robot stopped 0.2 m short of the distance where a grasp became admissible and stood there to the end of
    the episode (log 2026-12-14)."""
    turn_tol: float = 0.2
    walk_tol: float = 0.06
    give_up_steps: int = 15
    """Give a grasp up (ban it for the episode, walk back to choosing) when the EE got no closer to its pre-grasp or
    grasp point by ``progress_m`` in this many high-level steps (2.25 s) of phases 1-2 (in log 2026-12-14 EEs stayed
    0.1-0.5 m from their goals for whole episodes: a point the arm cannot reach from where the robot stands)."""
    progress_m: float = 0.01
    orn_give_up_steps: int = 6
    """Give a grasp up after this many high-level steps of the pre-grasp phase in which the goal had turned to
    the grasp's orientation (within ``orn_tol``) but the EE stayed more than twice ``orn_tol`` from it without
    turning ``orn_progress`` [rad] closer than its best."""
    orn_progress: float = 0.05
    stall_steps: int = 8
    """Go on to the next phase after this many steps within twice its tolerance (the IK's residual error)."""
    tube_phases: bool = False
    """Decide between the pre-grasp and the descent from the current observation at every step rather than by the
    phase reached (the expert's memory): the descent while the EE lies in the chosen grasp's tube (within
    ``tube_radius`` of its approach line, between ``pre_tol`` behind the pre-grasp point and ``grasp_tol`` past the
    target, oriented within twice ``orn_tol``), else the way to the pre-grasp point; close once the EE is within
    ``grasp_tol`` of the target, or within twice that with the goal on the target (``goal_tol``) in place of the
    stall counter; the close and lift phases end when the task's gripper flag shows the gripper open. For the DAgger
    warm start: the same observation then gets the same label whether the learner or the expert got there."""
    smooth_turn: bool = False
    """Turn the goal by a damped least-squares step (:func:`_turn_step`: the rotation vector from the goal to the
    grasp orientation mapped to rpy rates, scaled as a whole to ``rot_clip``) instead of the difference of rpy
    triples clipped per component (:func:`_turn`). Both reach the grasp orientation; the step is a smooth function
    of the goal's rpy and the grasp's axes where the difference is not (its nearest-representation choice and the
    gimbal lock of top-down grasps): on random goals and grasps a [512, 256, 128] MLP fitted the clipped differences
    to 0.076 rad RMS (labels 0.098) and these steps to 0.041 (labels 0.080) (docs/log/teacher.md, 2026-12-20)."""
    rot_frame: str = "rpy"
    """The task's ``BenchConfig.rot_frame``, the space of the rotation actions: ``"rpy"`` (increments of the goal's
    rpy) or ``"goal"`` (a rotation vector in the goal's own frame: the step is the rotation vector to the grasp
    orientation scaled as a whole to ``rot_clip``, :func:`_own_frame_step`; ``smooth_turn`` does not apply)."""
    rot_clip: float = 0.1
    """The task's largest rotation step per component [rad] (``BenchConfig.rot_clip``)."""
    hover_blend: float = 0.0
    """The hover fades in over this distance [m] below ``hover_radius`` (0: it switches on at ``hover_radius``),
    so that the pre-grasp label is continuous in the EE's position (the switch moved it by 8 cm; for the DAgger
    warm start)."""
    tube_radius: float = 0.04
    goal_tol: float = 0.01
    rechoose: bool = True
    """Re-choose the grasp from the current observation at every pre-grasp step (phase 1 acts as the way there,
    base included, and picks again; the choice is kept once descending), so that the grasp the expert aims at is a
    function of what the teacher observes (the goal orientation is its hysteresis) rather than of the step at
    which it was first chosen (for the DAgger warm start, :mod:`dqwarp.imitation`). Alone it changed little: level
    1, seen objects, 2 episodes each, tuning seeds 0 and 1, the same episodes: 59 of 120 against 58 without (log
    2026-12-20); with ``down_weight`` see there."""

    def __post_init__(self):
        if self.rot_frame not in ("rpy", "goal"):
            raise ValueError(f"rot_frame must be 'rpy' or 'goal' (BenchConfig.rot_frame), got {self.rot_frame!r}")
        if self.lead_velocity not in ("platform", "object"):
            raise ValueError(f"lead_velocity must be 'platform' or 'object', got {self.lead_velocity!r}")


def expert_config_for(task_cfg, base: ExpertConfig | None = None, **overrides) -> ExpertConfig:
    """``base`` (default :class:`ExpertConfig()`) with ``overrides`` and the rotation steps in the action space of
    the task ``task_cfg`` (a :class:`~dqwarp.tasks.dqbench.BenchConfig`: its ``rot_frame`` and ``rot_clip``, which
    win over both)."""
    return dataclasses.replace(
        base or ExpertConfig(), **{**overrides, "rot_frame": task_cfg.rot_frame, "rot_clip": task_cfg.rot_clip}
    )


def _rpy_from_axes(ax: torch.Tensor, az: torch.Tensor) -> torch.Tensor:
    """(r, p, y) with R = Rz(y) Ry(p) Rx(r) of the frame whose x axis is ``ax`` and z axis ``az`` (..., 3).

    At pitch +-pi/2 (``ax`` straight down or up: exactly top-down grasps) only ``r - y`` (pitch +pi/2, ``ax``
    down) or ``r + y`` (pitch -pi/2, ``ax`` up) is defined: it goes to the roll, with yaw 0 (the atan2 of the
    general case read 0 / 0 there and lost the rotation about the approach axis).
    """
    ay = torch.cross(az, ax, dim=-1)
    r20, r21, r22, r10, r00 = ax[..., 2], ay[..., 2], az[..., 2], ax[..., 1], ax[..., 0]
    p = torch.asin((-r20).clamp(-1.0, 1.0))
    lock = r20.abs() > 1.0 - 1e-6
    r_lock = torch.where(r20 < 0, torch.atan2(ay[..., 0], ay[..., 1]), torch.atan2(-ay[..., 0], ay[..., 1]))
    r = torch.where(lock, r_lock, torch.atan2(r21, r22))
    y = torch.where(lock, torch.zeros_like(r00), torch.atan2(r10, r00))
    return torch.stack([r, p, y], -1)


def _nearest_rpy(rpy: torch.Tensor, ref: torch.Tensor, gimbal_tol: float = 0.02) -> torch.Tensor:
    """The (r, p, y) of the same rotation as ``rpy`` (..., 3) closest to ``ref`` (..., 3), angles wrapped.

    The goal orientation is an accumulated rpy whose increments the task clips per component, so the expert must
    step towards the representation nearest to the current goal: the other branch ``(r + pi, pi - p, y + pi)``,
    and, within ``gimbal_tol`` [rad] of pitch +-pi/2 (top-down grasps sit exactly there), the whole family of equal
    ``r - y`` (pitch +pi/2) or ``r + y`` (pitch -pi/2). Stepping from roll pi/2 to a top-down grasp's arbitrary
    roll/yaw split swung the goal through orientations the Z1 cannot reach (wrist and forearm on their limits).
    """
    r, p, y = rpy.unbind(-1)
    alt = torch.stack([r + math.pi, math.pi - p, y + math.pi], -1)
    rr, yr = ref[..., 0], ref[..., 2]
    up = p > 0
    inv = torch.where(up, r - y, r + y)
    d = 0.5 * _wrap(inv - torch.where(up, rr - yr, rr + yr))
    fam = torch.stack([rr + d, p, torch.where(up, yr - d, yr + d)], -1)
    cands = torch.stack([rpy, alt, fam], -2)
    dist = (_wrap(cands - ref[..., None, :]) ** 2).sum(-1)
    near_lock = (math.pi / 2 - p.abs()) < gimbal_tol
    dist[..., 2] = torch.where(near_lock, dist[..., 2], torch.full_like(dist[..., 2], float("inf")))
    best = dist.argmin(-1)
    out = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 3)).squeeze(-2)
    return _wrap(out)


def _turn(ax: torch.Tensor, az: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """The rpy step (..., 3) [rad], wrapped, from the goal orientation ``ref`` (..., 3) to the frame with x axis
    ``ax`` and z axis ``az``, by the representation of that frame nearest to ``ref`` (:func:`_nearest_rpy`): what
    the task's per-component clip turns the goal by."""
    return _wrap(_nearest_rpy(_rpy_from_axes(ax, az), ref) - ref)


def _turn_step(ax: torch.Tensor, az: torch.Tensor, ref: torch.Tensor, clip: float = 0.1, damping: float = 0.05):
    """The goal's rpy step (..., 3) [rad] toward the frame with x axis ``ax`` and z axis ``az`` from the goal
    orientation ``ref`` (..., 3): the damped least-squares solution ``(E^T E + damping^2 I)^-1 E^T w`` of
    ``E(ref) drpy = w``, ``w`` the rotation vector (robot frame) from the goal to that frame and ``E`` the map from
    rpy rates to angular velocity of ``R = Rz(y) Ry(p) Rx(r)``, scaled as a whole so that no component exceeds
    ``clip`` (the direction is kept; the task clips each component)."""
    m = frame_from_axes(ax, az)
    w = rotation_vector(m @ rpy_to_matrix(ref).transpose(-1, -2))
    p, y = ref[..., 1], ref[..., 2]
    zero = torch.zeros_like(p)
    e = torch.stack(
        [
            torch.stack([y.cos() * p.cos(), y.sin() * p.cos(), -p.sin()], -1),  # roll: Rz Ry x
            torch.stack([-y.sin(), y.cos(), zero], -1),  # pitch: Rz y
            torch.stack([zero, zero, zero + 1.0], -1),  # yaw: z
        ],
        -1,
    )
    et = e.transpose(-1, -2)
    return _scaled_to(torch.linalg.solve(et @ e + damping**2 * torch.eye(3), (et @ w[..., None]))[..., 0], clip)


def _own_frame_step(ax: torch.Tensor, az: torch.Tensor, ref: torch.Tensor, clip: float = 0.1) -> torch.Tensor:
    """The goal's rotation step (..., 3) [rad] toward the frame with x axis ``ax`` and z axis ``az`` as the task's
    ``rot_frame="goal"`` applies it: the rotation vector of ``R(ref)^T R_target`` (the goal orientation's own
    frame), scaled as a whole so that no component exceeds ``clip``."""
    m = frame_from_axes(ax, az)
    return _scaled_to(rotation_vector(rpy_to_matrix(ref).transpose(-1, -2) @ m), clip)


def _scaled_to(d: torch.Tensor, clip: float) -> torch.Tensor:
    """Steps (..., 3) scaled as a whole so that no component exceeds ``clip`` (the direction kept)."""
    return d * (clip / d.abs().amax(-1).clamp(min=1e-9)).clamp(max=1.0)[..., None]


def _quat_axes(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """x and z axes (..., 3) of the rotation of quaternions ``q`` (..., 4: x, y, z, w)."""
    x, y, z, w = q.unbind(-1)
    ax = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1)
    az = torch.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1)
    return ax, az


def _angle(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Angle [rad] between unit vectors (..., 3)."""
    return torch.arccos((u * v).sum(-1).clamp(-1.0, 1.0))


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return (a + math.pi) % (2 * math.pi) - math.pi


class ScriptedExpert:
    """Stateful scripted policy over ``num_envs`` worlds: ``actions = expert(obs)``."""

    def __init__(self, num_envs: int, num_grasps: int, cfg: ExpertConfig | None = None):
        self.cfg = cfg or ExpertConfig()
        self.num_envs, self.num_grasps = num_envs, num_grasps
        self.phase = torch.zeros(num_envs, dtype=torch.long)
        self.choice = torch.full((num_envs,), -1, dtype=torch.long)
        self.timer = torch.zeros(num_envs, dtype=torch.long)
        self.age = torch.zeros(num_envs, dtype=torch.long)
        """High-level steps since the episode started, per world."""
        self.lift_z = torch.zeros(num_envs)
        self.stall = torch.zeros(num_envs, dtype=torch.long)
        self.retries = torch.zeros(num_envs, dtype=torch.long)
        """Retries of the current episode per world (back to the pre-grasp)."""
        self.plat_p = torch.full((num_envs, 3), float("nan"))
        self.plat_v = torch.zeros(num_envs, 3)
        self.grip_q = torch.full((num_envs,), float("nan"))
        self.base_cmd = torch.zeros(num_envs, 2)
        """The last base commands (vx [m/s], yaw rate [rad/s]), rate-limited."""
        self.banned = torch.zeros(num_envs, num_grasps, dtype=torch.bool)
        """Grasps given up in this episode."""
        self.best_err = torch.full((num_envs,), float("inf"))
        self.no_progress = torch.zeros(num_envs, dtype=torch.long)
        self.orn_stuck = torch.zeros(num_envs, dtype=torch.long)
        """Pre-grasp steps with the goal at the grasp's orientation, the EE still far from it and not turning closer."""
        self.best_orn = torch.full((num_envs,), float("inf"))
        self.info: dict[str, torch.Tensor] = {}
        """Diagnostics of the last call, each (N,), for the chosen grasp (the first bank grasp while none is chosen):
        the EE's distance [m] to the pre-grasp point (``err_pre_m``) and to the grasp target (``err_grasp_m``: the
        bank's grasp point led by the platform, ``grasp_depth`` deeper and the jaw clearance aside; not the task's EE
        goal), how far the EE is short of that target along the approach (``short_m``), the orientation error [rad]
        (``orn_rad``), all four before this call's phase changes and give-ups; then whether the descent's gate held
        the descent (``gate_blocked``), how far [m] the EE is off its aim point toward the object along the closing
        axis (``gate_toward_m``, what the gate tests) and the lead's component along that axis
        (``lead_along_closing_m``)."""
        self.given_up = torch.zeros(num_envs, dtype=torch.long)
        """Grasps given up in this episode, per world."""
        self.target_grasp = torch.full((num_envs,), -1, dtype=torch.long)
        """Per world, the bank grasp the last call's action aims at (N,): the chosen one, or on the way to the
        platform the one it turns the goal toward (``pre_turn``); -1 for none. The DAgger warm start's target for
        the GFM's attention."""

    def reset(self, mask: torch.Tensor) -> None:
        """Forget the state of the worlds in ``mask`` (N,) bool (new episodes)."""
        # out of place: the state may have been made under torch.inference_mode
        self.phase = torch.where(mask, 0, self.phase)
        self.choice = torch.where(mask, -1, self.choice)
        self.timer = torch.where(mask, 0, self.timer)
        self.age = torch.where(mask, 0, self.age)
        self.lift_z = torch.where(mask, 0.0, self.lift_z)
        self.stall = torch.where(mask, 0, self.stall)
        self.retries = torch.where(mask, 0, self.retries)
        self.plat_p = torch.where(mask[:, None], float("nan"), self.plat_p)
        self.plat_v = torch.where(mask[:, None], 0.0, self.plat_v)
        self.grip_q = torch.where(mask, float("nan"), self.grip_q)
        self.base_cmd = torch.where(mask[:, None], 0.0, self.base_cmd)
        self.banned = torch.where(mask[:, None], False, self.banned)
        self.best_err = torch.where(mask, float("inf"), self.best_err)
        self.no_progress = torch.where(mask, 0, self.no_progress)
        self.orn_stuck = torch.where(mask, 0, self.orn_stuck)
        self.best_orn = torch.where(mask, float("inf"), self.best_orn)
        self.given_up = torch.where(mask, 0, self.given_up)

    def _pick(self, grasps: torch.Tensor, goal_rpy: torch.Tensor, banned=None) -> torch.Tensor:
        """Index of the best admissible grasp per world, -1 when none (``banned`` (N, K) bool: excluded).

        Admissible: valid, approaching from the robot's side or from above (not from below), with the wrist centre
        within the arm's reach of the shoulder and in front of the arm base. Best: the approach axis closest to the
        direction from the shoulder to the grasp (the least wrist contortion), less ``turn_cost`` per radian of the
        largest roll, pitch or yaw step from the goal orientation ``goal_rpy`` (N, 3) to the grasp's (the task
        clips each per step, so that is what the turn takes; the bank holds both jaw assignments of each contact
        pair).
        """
        c = self.cfg
        p, ax, valid = grasps[..., 0:3], grasps[..., 3:6], grasps[..., 9] > 0.5
        shoulder = torch.tensor([0.0, 0.0, c.shoulder_z])
        wrist = p - c.wrist_to_ee * ax
        r = (wrist - shoulder).norm(dim=-1)
        ok = valid & (ax[..., 0] > c.min_approach_x) & (ax[..., 2] < c.max_approach_z)
        if banned is not None:
            ok &= ~banned
        ok &= (r > c.wrist_reach[0]) & (r < c.wrist_reach[1]) & (wrist[..., 0] > 0.05)
        to_grasp = torch.nn.functional.normalize(p - shoulder, dim=-1)
        ref = goal_rpy[:, None, :].expand(p.shape)
        turn = _turn(ax, grasps[..., 6:9], ref).abs().amax(-1)
        key = (ax * to_grasp).sum(-1) - c.turn_cost * turn - c.down_weight * ax[..., 2]
        key = torch.where(ok, key, torch.full_like(key, -1e9))
        best = key.argmax(1)
        return torch.where(ok.any(1), best, torch.full_like(best, -1))

    def __call__(self, obs) -> torch.Tensor:
        c = self.cfg
        t = obs["teacher"]
        n = t.shape[0]
        g = obs["grasps"].view(n, self.num_grasps, kb.GRASP_FEATURES)
        obj_p, ee_p = t[:, kb.T_OBJ_POS], t[:, kb.T_EE_POS]
        # platform velocity relative to the robot (robot frame), from its position's finite difference
        pp = t[:, kb.T_PLATFORM_POS]
        dv = torch.nan_to_num((pp - self.plat_p) / c.hl_dt)
        self.plat_v = (1.0 - c.vel_smoothing) * self.plat_v + c.vel_smoothing * dv
        self.plat_p = pp.clone()
        if c.tube_phases:
            closing = (self.phase == 4) | ((self.phase == 3) & (self.timer >= 1))  # its close was applied
            reopened = closing & (t[:, kb.T_GRIPPER_CLOSED] < 0.5)
            self.phase = torch.where(reopened, 1, self.phase)
        if c.rechoose:
            again = self.phase == 1
            self.choice = torch.where(again, -1, self.choice)
            self.phase = torch.where(again, 0, self.phase)
        goal_p, goal_r = t[:, kb.T_GOAL_POS], t[:, kb.T_GOAL_RPY]
        act = torch.zeros(n, kb.N_HL_ACTIONS)
        # base: stand off in front of the object, facing it, matching the platform's velocity
        bearing = torch.atan2(obj_p[:, 1], obj_p[:, 0])
        dist = obj_p[:, :2].norm(dim=1)
        reaching = self.phase >= 1
        # on the way: the distance along the bearing, walked only as far as the robot faces the object (turn
        # first); while reaching: the forward offset
        facing = (1.0 - bearing.abs() / c.walk_bearing).clamp(min=0.0)
        approach = (dist - c.stand_off) * facing
        off = torch.where(reaching, obj_p[:, 0] - c.stand_off, approach)
        off = torch.where(reaching & (off.abs() < c.reach_band), torch.zeros_like(off), off)
        turn = torch.where(reaching & (bearing.abs() < c.bearing_band), torch.zeros_like(bearing), bearing)
        # the platform's own forward speed. On the way, the object's velocity (it rides the platform untouched);
        # while reaching, the platform's velocity relative to the robot's frame plus the robot's plus the frame's
        # rotation (omega x p, small near the object). The finite difference alone read turning toward an object
        # 2 m to the side as the platform moving at 1 m/s, and the rotation term amplifies the trunk's wobble
        # (+-1 rad/s) by the object's lateral distance there (log 2026-12-14). Matched while reaching only when it
        # really moves: at rest the estimate is the trunk's sway
        w_z = t[:, kb.T_BASE_ANG_VEL][:, 2]
        follow = self.plat_v[:, 0] + t[:, kb.T_BASE_VEL][:, 0] - w_z * pp[:, 1]
        if c.lead_velocity == "object":
            follow = t[:, kb.T_OBJ_VEL][:, 0]
        follow = torch.where(reaching, follow, t[:, kb.T_OBJ_VEL][:, 0])
        follow = torch.where(reaching & (follow.abs() < c.follow_band), torch.zeros_like(follow), follow)
        vx = c.vx_gain * off + follow
        yaw = c.yaw_gain * turn
        standing = (vx.abs() <= kl.WALK_VX) & (yaw.abs() <= kl.WALK_YAW) & ~reaching  # the task would zero it
        turn_up = standing & (yaw.abs() > c.turn_tol)
        walk_up = standing & ~turn_up & (vx.abs() > c.walk_tol)
        act[:, 8] = torch.where(turn_up, torch.sign(yaw) * c.min_yaw, yaw)
        act[:, 7] = torch.where(walk_up, torch.sign(vx) * c.min_vx, vx)
        ee_x, ee_z = _quat_axes(t[:, kb.T_EE_QUAT])
        # grasp choice, kept for the episode once made
        self.age = self.age + 1
        need = (self.choice < 0) & (dist < c.reach_start) & (self.age > c.settle_steps)
        if need.any():
            self.choice = torch.where(need, self._pick(g, goal_r, self.banned), self.choice)
        has = self.choice >= 0
        self.phase = torch.where((self.phase == 0) & has, torch.ones_like(self.phase), self.phase)
        idx = self.choice.clamp(min=0)
        self.target_grasp = torch.where(has, self.choice, -1)
        sel = g[torch.arange(n), idx]
        ax, az = sel[:, 3:6], sel[:, 6:9]
        clear = (0.5 * (MAX_OPENING_M - sel[:, 10])).clamp(0.0, c.jaw_clearance)  # (N,) [m]
        lead = (t[:, kb.T_OBJ_VEL] if c.lead_velocity == "object" else self.plat_v) * c.lead_s
        target = sel[:, 0:3] + lead + c.grasp_depth * ax - clear[:, None] * az
        pre = target - c.pre_grasp * ax
        turn = _turn(ax, az, goal_r)  # (N, 3) [rad] the goal's way to the grasp orientation
        err_pre = (ee_p - pre).norm(dim=1)
        err_t = (ee_p - target).norm(dim=1)
        # orientation error [rad]: the larger of the approach and closing axes' misalignments
        orn = torch.maximum(_angle(ax, ee_x), _angle(az, ee_z))
        if c.tube_phases:
            # the pre-grasp or the descent by where the EE is now
            rel = ee_p - target
            along = (rel * ax).sum(-1)
            side = (rel - along[:, None] * ax).norm(dim=-1)
            inside = has & (side < c.tube_radius) & (orn < 2.0 * c.orn_tol)
            inside &= (along > -(c.pre_grasp + c.pre_tol)) & (along < c.grasp_tol)
            moving_in = (self.phase == 1) | (self.phase == 2)
            self.phase = torch.where(moving_in, torch.where(inside, 2, 1), self.phase)
        ph = self.phase
        # a phase ends on its tolerances (pre-grasp: position and orientation; grasp: position), or after
        # ``stall_steps`` within twice them (the IK's residual error). The grasp phase has the stall rule since
        # log 2026-12-14 (at level 1 half the episodes timed out in it; over 16 episodes the rule alone changed that
        # little)
        err = torch.where(ph == 1, err_pre, err_t)
        tol = torch.where(ph == 1, c.pre_tol, c.grasp_tol)
        orn_ok = (ph != 1) | (orn < c.orn_tol)
        near = ((ph == 1) | (ph == 2)) & (err < 2.0 * tol) & ((ph == 2) | (orn < 2.0 * c.orn_tol))
        self.stall = torch.where(near, self.stall + 1, torch.zeros_like(self.stall))
        if c.tube_phases:
            # close within ``grasp_tol``, or within twice it once the goal sits on the target
            on = (goal_p - target).norm(dim=1) < c.goal_tol
            advance = ((ph == 1) & (((err < tol) & orn_ok) | (self.stall >= c.stall_steps))) | (
                (ph == 2) & ((err < tol) | (on & (err < 2.0 * tol)))
            )
        else:
            advance = ((ph == 1) | (ph == 2)) & (((err < tol) & orn_ok) | (self.stall >= c.stall_steps))
        ph = torch.where(advance, ph + 1, ph)
        self.stall = torch.where(advance, 0, self.stall)
        # no progress toward the pre-grasp or grasp point: ban this grasp and choose again
        moving_in = (ph == 1) | (ph == 2)
        better = err < self.best_err - c.progress_m
        self.best_err = torch.where(moving_in & ~advance, torch.where(better, err, self.best_err), float("inf"))
        self.no_progress = torch.where(moving_in & ~advance & ~better, self.no_progress + 1, 0)
        # the goal turned to the grasp's orientation but the arm stays far from it (the IK holds a joint at its
        # limit; log 2026-12-16, level 1: 1-2.7 rad off for 20-30 steps with the goal within 0.03 rad); a step in
        # which the EE turned closer by ``orn_progress`` does not count
        goal_turned = turn.abs().amax(-1) < c.orn_tol
        stuck = (ph == 1) & ~advance & goal_turned & (orn > 2.0 * c.orn_tol)
        turning = torch.isfinite(self.best_orn) & (orn < self.best_orn - c.orn_progress)
        self.best_orn = torch.where(stuck, torch.minimum(self.best_orn, orn), float("inf"))
        self.orn_stuck = torch.where(stuck & ~turning, self.orn_stuck + 1, torch.where(stuck, self.orn_stuck, 0))
        give_up = (self.no_progress >= c.give_up_steps) | (self.orn_stuck >= c.orn_give_up_steps)
        if give_up.any():
            rows = torch.nonzero(give_up).flatten()
            self.banned[rows, self.choice[rows]] = True
            self.choice = torch.where(give_up, -1, self.choice)
            ph = torch.where(give_up, 0, ph)
            self.no_progress = torch.where(give_up, 0, self.no_progress)
            self.orn_stuck = torch.where(give_up, 0, self.orn_stuck)
            self.best_orn = torch.where(give_up, float("inf"), self.best_orn)
            self.given_up += give_up.long()
        # retries: back to the pre-grasp when the EE turned away from the grasp on the way in (a jaw caught the
        # object), or when the jaws closed on nothing (the gripper joint at its closed limit after closing)
        turned = (ph == 2) & (orn > 2.0 * c.orn_tol)
        empty = (ph == 4) & (t[:, kb.T_GRIPPER_Q] > -c.empty_grip)
        retry = turned | empty
        ph = torch.where(retry, torch.ones_like(ph), ph)
        self.stall = torch.where(retry, 0, self.stall)
        self.retries += retry.long()
        self.best_err = torch.where(retry, float("inf"), self.best_err)
        self.no_progress = torch.where(retry, 0, self.no_progress)
        # on the way to the pre-grasp, pass above it (the arm must not sweep the object off the platform)
        up = torch.tensor([0.0, 0.0, c.hover])
        if c.hover_blend > 0:
            lift = ((err_pre - c.hover_radius + c.hover_blend) / c.hover_blend).clamp(0.0, 1.0)
            pre_goal = pre + lift[:, None] * up
        else:
            pre_goal = torch.where((err_pre > c.hover_radius)[:, None], pre + up, pre)
        self.timer = torch.where(ph == 3, self.timer + 1, torch.zeros_like(self.timer))
        gq = t[:, kb.T_GRIPPER_Q]
        settled = (gq - self.grip_q).abs() < c.grip_settle  # False on the first step (NaN)
        self.grip_q = gq.clone()
        closed = ((self.timer > c.close_steps) & settled) | (self.timer > c.close_max_steps)
        ph = torch.where((ph == 3) & closed, torch.full_like(ph, 4), ph)
        self.phase = ph
        rise = torch.where((ph == 4) & (self.lift_z < c.lift_height), c.lift_rate, 0.0)
        self.lift_z = torch.where(ph == 4, self.lift_z + rise, torch.zeros_like(self.lift_z))
        want = torch.where((ph == 1)[:, None], pre_goal, target)
        blocked = torch.zeros_like(ph, dtype=torch.bool)
        if c.descent_gate > 0:
            # at the bank's grasp pose the fixed jaw's pad touches the object's near side, so at the aim point
            # (the target without the lead) its gap is ``clear``. While the EE sits more than that (less a margin)
            # off the aim point toward the object along the closing axis, hold the EE's depth along the approach
            # and correct sideways. From the aim point, not the led target: where the object is now
            rel = ee_p - target
            along = (rel * ax).sum(-1)
            toward = ((rel + lead) * az).sum(-1)
            blocked = (ph == 2) & (toward > (clear - c.descent_gate).clamp(min=c.descent_gate))
            want = torch.where(blocked[:, None], target + along.clamp(max=0.0)[:, None] * ax, want)
        # closing keeps tracking the grasp point (the trunk sways); lifting raises the goal
        lift_goal = goal_p + torch.stack([torch.zeros(n), torch.zeros(n), rise], 1)
        want = torch.where((ph == 4)[:, None], lift_goal, want)
        dp = torch.where((ph >= 1)[:, None], want - goal_p, torch.zeros_like(goal_p))
        # the last centimetres onto the grasp slowly along the approach, so that the EE follows its goal closely;
        # sideways the goal keeps up with the moving object (a step clipped as a whole went to following the
        # platform, at 2 cm per step at level 1, and the descent stalled 8-10 cm short, log 2026-12-16)
        d_in = (dp * ax).sum(-1, keepdim=True)
        d_in_clipped = d_in.clamp(-c.descent_step, c.descent_step)
        dp = torch.where((ph == 2)[:, None], dp + (d_in_clipped - d_in) * ax, dp)
        act[:, 0:3] = dp
        def step_to(a, z, r):  # the goal's rotation step toward the frame (a, z)
            if c.rot_frame == "goal":
                return _own_frame_step(a, z, r, c.rot_clip)
            if c.smooth_turn:
                return _turn_step(a, z, r, c.rot_clip)
            return _turn(a, z, r)  # the task clips each component

        plain = c.rot_frame == "rpy" and not c.smooth_turn
        dr = torch.where((ph >= 1)[:, None], turn if plain else step_to(ax, az, goal_r), 0.0)
        if c.pre_turn:
            # on the way (after the settling), turn the goal toward the orientation of the grasp the robot would
            # pick standing ``stand_off`` in front of the object, facing it: the task turns the goal by at most
            # ``rot_clip`` per step, and turning only once reaching took up to 4 s of the 15 (log 2026-12-16)
            way = (ph == 0) & (self.age > c.settle_steps)
            if way.any():
                cb, sb = torch.cos(-bearing)[:, None], torch.sin(-bearing)[:, None]

                def rot(v):
                    x, y = v[..., 0], v[..., 1]
                    return torch.stack([cb * x - sb * y, sb * x + cb * y, v[..., 2]], -1)

                ahead = torch.stack([torch.full_like(dist, c.stand_off), torch.zeros_like(dist), obj_p[:, 2]], -1)
                pos = rot(g[..., 0:3] - obj_p[:, None]) + ahead[:, None]
                gp = torch.cat([pos, rot(g[..., 3:6]), rot(g[..., 6:9]), g[..., 9:]], -1)
                tent = self._pick(gp, goal_r, self.banned)
                st = gp[torch.arange(n), tent.clamp(min=0)]
                dr = torch.where((way & (tent >= 0))[:, None], step_to(st[:, 3:6], st[:, 6:9], goal_r), dr)
                self.target_grasp = torch.where(way & (tent >= 0), tent, self.target_grasp)
        act[:, 3:6] = torch.where((ph >= 3)[:, None], torch.zeros_like(dr), dr)
        act[:, 6] = torch.where(ph >= 3, -1.0, 1.0)
        # lifting, half the base commands; descending and closing, none: the base turned at up to 0.8 rad/s there
        # when the object crossed ``bearing_band`` and swung the jaws into it, and keeping the forward command
        # there (the distance beyond ``reach_band``, the platform's speed beyond ``follow_band``) pushed more
        # objects off (level 1, 64 episodes, LLP iteration 6925: 24 successes and 22 % off the platform against 25 and
        # 16 % standing, log 2026-12-16)
        want_base = act[:, 7:9] * torch.tensor([1.0, 1.0, 0.0, 0.0, 0.5])[ph][:, None]  # per phase 0-4
        step = torch.tensor([c.vx_step, c.yaw_step])
        self.base_cmd = self.base_cmd + torch.maximum(torch.minimum(want_base - self.base_cmd, step), -step)
        act[:, 7:9] = self.base_cmd
        self.info = {
            "err_pre_m": err_pre,
            "err_grasp_m": err_t,
            "short_m": ((target - ee_p) * ax).sum(-1),
            "orn_rad": orn,
            "gate_blocked": blocked,
            "gate_toward_m": toward if c.descent_gate > 0 else torch.zeros(n),
            "lead_along_closing_m": (lead * az).sum(-1),
        }
        return act
