"""Scripted privileged expert: the oracle row of DQ-Bench and the proof that the physics permits grasps.

It reads only the benchmark task's ``"teacher"`` and ``"grasps"`` observation groups (robot frame: arm base,
trunk heading) and outputs the high-level action (:data:`dqwarp.kernels.dqbench.N_HL_ACTIONS`): it walks to the
platform while turning toward the object, picks the best bank grasp that approaches from the robot's side and
not from below, leads the moving object by its velocity, moves the EE goal to a pre-grasp point behind the grasp,
then onto it, closes the gripper and lifts.

Phases per world: 0 approach (walk, arm tucked), 1 pre-grasp, 2 grasp, 3 close, 4 lift. ``reset(mask)`` at
episode starts (the evaluator calls it with the task's dones).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from dqwarp.kernels import dqbench as kb

__all__ = ["ExpertConfig", "ScriptedExpert"]

# column offsets of the "teacher" group (kernels/dqbench.py compute_bench_obs_kernel)
_OBJ_P, _OBJ_V, _EE_P, _GOAL_P, _GOAL_R = slice(0, 3), slice(7, 10), slice(19, 22), slice(26, 29), slice(29, 32)


@dataclass(frozen=True, kw_only=True)
class ExpertConfig:
    """Gains and thresholds of the scripted expert. Units: m, s, rad."""

    stand_off: float = 0.45
    """Desired forward distance [m] of the object from the arm base while grasping."""
    reach_start: float = 0.9
    """Start reaching when the object is this close [m] to the arm base (horizontally)."""
    vx_gain: float = 1.2
    yaw_gain: float = 2.0
    lead_s: float = 0.3
    """Lead the object by its velocity times this time [s] (the arm's tracking lag)."""
    pre_grasp: float = 0.10
    """Pre-grasp point this far [m] behind the grasp along its approach axis."""
    pre_tol: float = 0.04
    grasp_tol: float = 0.025
    close_steps: int = 3
    lift_height: float = 0.2
    lift_rate: float = 0.03
    min_approach_x: float = 0.2
    """Only grasps whose approach axis points away from the robot (x component above this)."""
    max_approach_z: float = 0.3
    """No grasps approaching from below (approach z above this)."""


def _rpy_from_axes(ax: torch.Tensor, az: torch.Tensor) -> torch.Tensor:
    """(r, p, y) with R = Rz(y) Ry(p) Rx(r) of the frame whose x axis is ``ax`` and z axis ``az`` (..., 3)."""
    ay = torch.cross(az, ax, dim=-1)
    r20, r21, r22, r10, r00 = ax[..., 2], ay[..., 2], az[..., 2], ax[..., 1], ax[..., 0]
    p = torch.asin((-r20).clamp(-1.0, 1.0))
    r = torch.atan2(r21, r22)
    y = torch.atan2(r10, r00)
    return torch.stack([r, p, y], -1)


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
        self.lift_z = torch.zeros(num_envs)

    def reset(self, mask: torch.Tensor) -> None:
        """Forget the state of the worlds in ``mask`` (N,) bool (new episodes)."""
        # out of place: the state may have been made under torch.inference_mode
        self.phase = torch.where(mask, 0, self.phase)
        self.choice = torch.where(mask, -1, self.choice)
        self.timer = torch.where(mask, 0, self.timer)
        self.lift_z = torch.where(mask, 0.0, self.lift_z)

    def _pick(self, grasps: torch.Tensor, ee_p: torch.Tensor, ee_x: torch.Tensor) -> torch.Tensor:
        """Index of the best admissible grasp per world, -1 when none: approach from the robot's side and not from
        below, then the least turn of the EE's approach axis and the shortest reach."""
        c = self.cfg
        ax, valid = grasps[..., 3:6], grasps[..., 9] > 0.5
        ok = valid & (ax[..., 0] > c.min_approach_x) & (ax[..., 2] < c.max_approach_z)
        turn = (ax * ee_x[:, None]).sum(-1)
        reach = (grasps[..., 0:3] - ee_p[:, None]).norm(dim=-1)
        key = torch.where(ok, turn - 2.0 * reach, torch.full_like(turn, -1e9))
        best = key.argmax(1)
        return torch.where(ok.any(1), best, torch.full_like(best, -1))

    def __call__(self, obs) -> torch.Tensor:
        c = self.cfg
        t = obs["teacher"]
        n = t.shape[0]
        g = obs["grasps"].view(n, self.num_grasps, kb.GRASP_FEATURES)
        obj_p, obj_v, ee_p = t[:, _OBJ_P], t[:, _OBJ_V], t[:, _EE_P]
        goal_p, goal_r = t[:, _GOAL_P], t[:, _GOAL_R]
        act = torch.zeros(n, kb.N_HL_ACTIONS)
        # base: stand off in front of the object, facing it, matching its velocity
        bearing = torch.atan2(obj_p[:, 1], obj_p[:, 0])
        act[:, 7] = c.vx_gain * (obj_p[:, 0] - c.stand_off) + obj_v[:, 0]
        act[:, 8] = c.yaw_gain * bearing
        dist = obj_p[:, :2].norm(dim=1)
        # grasp choice, kept for the episode once made
        need = (self.choice < 0) & (dist < c.reach_start)
        if need.any():
            qe = t[:, 22:26]  # EE quaternion (x, y, z, w), robot frame: its x axis
            x, y, z, w = qe.unbind(1)
            ee_x = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], 1)
            self.choice = torch.where(need, self._pick(g, ee_p, ee_x), self.choice)
        has = self.choice >= 0
        self.phase = torch.where((self.phase == 0) & has, torch.ones_like(self.phase), self.phase)
        idx = self.choice.clamp(min=0)
        sel = g[torch.arange(n), idx]
        ax, az = sel[:, 3:6], sel[:, 6:9]
        target = sel[:, 0:3] + obj_v * c.lead_s
        pre = target - c.pre_grasp * ax
        rpy = _rpy_from_axes(ax, az)
        err_pre = (ee_p - pre).norm(dim=1)
        err_t = (ee_p - target).norm(dim=1)
        ph = self.phase
        ph = torch.where((ph == 1) & (err_pre < c.pre_tol), torch.full_like(ph, 2), ph)
        ph = torch.where((ph == 2) & (err_t < c.grasp_tol), torch.full_like(ph, 3), ph)
        self.timer = torch.where(ph == 3, self.timer + 1, torch.zeros_like(self.timer))
        ph = torch.where((ph == 3) & (self.timer > c.close_steps), torch.full_like(ph, 4), ph)
        self.phase = ph
        self.lift_z = torch.where(ph == 4, (self.lift_z + c.lift_rate).clamp(max=c.lift_height), self.lift_z)
        want = torch.where((ph == 1)[:, None], pre, target)
        lift_goal = goal_p + torch.stack([torch.zeros(n), torch.zeros(n), torch.full((n,), c.lift_rate)], 1)
        want = torch.where((ph >= 3)[:, None], torch.where((ph == 4)[:, None], lift_goal, goal_p), want)
        dp = torch.where((ph >= 1)[:, None], want - goal_p, torch.zeros_like(goal_p))
        act[:, 0:3] = dp
        dr = torch.where((ph >= 1)[:, None], _wrap(rpy - goal_r), torch.zeros_like(goal_r))
        act[:, 3:6] = torch.where((ph >= 3)[:, None], torch.zeros_like(dr), dr)
        act[:, 6] = torch.where(ph >= 3, -1.0, 1.0)
        # while holding, keep the base still relative to the object and stop turning
        act[:, 7:9] = torch.where((ph >= 3)[:, None], act[:, 7:9] * 0.5, act[:, 7:9])
        return act
