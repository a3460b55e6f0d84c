"""The Grasp Fusion Module (GFM) of DQ-Net's teacher, and the pose conversions it needs.

The GFM as the paper's appendix ("GFM Details") gives it, with the authors' code where the paper is silent
(``reference/TEACHER_STUDENT.md`` 1.3, 2.5):

* query ``q = Linear(134 -> 64)([f, x])`` of the 128-D object feature ``f`` (the teacher's feature encoder's output)
  and the object's 6-D pose ``x``;
* key ``k_i = Linear(6 -> 64)(g_i)`` and value ``v_i = Linear(6 -> 64)(g_i)`` (two layers, as the code) of each of
  the K candidate grasps ``g_i``, re-posed with the object's current pose, as 6-D poses;
* ``alpha = softmax_i(q . k_i)`` (no scaling, as the paper's formula; the code divides by sqrt(64):
  ``scaled=True``), with invalid candidates masked out (weight exactly 0);
* fused grasp ``Linear(64 -> 6)(sum_i alpha_i v_i)``. It has no supervision of its own: it is learned through the
  policy's loss, so "grasp pose" is nominal.

**6-D pose**: position [m] (3) then roll, pitch, yaw [rad] (3) with ``R = Rz(yaw) Ry(pitch) Rx(roll)``, the
convention of the task's EE-goal rpy (``dqwarp.kernels.locomotion._quat_from_rpy``), all in the robot frame of the
``teacher`` and ``grasps`` observation groups (arm base, trunk heading). At pitch +-pi/2 only roll - yaw (pitch
+pi/2) or roll + yaw (pitch -pi/2) is defined: the yaw is set to 0 there. Close to it the Euler angles of nearly
equal rotations can differ by a lot (top-down grasps sit there); that is the paper's representation, kept as is.

**Re-posing**: the task re-poses the bank (object frame, ``dqwarp.grasps``) with the object's current pose in its
observation kernel (``compute_bench_obs_kernel``) and publishes position + approach and closing axes per grasp
(``grasps`` group, 11 features); :func:`grasp_pose6` turns those into 6-D poses. :func:`repose_grasps` is the same
re-posing in torch, for object-frame banks (the torch twin of ``dqwarp.grasps.repose_grasps`` and of the kernel).

Quaternions are (x, y, z, w), Newton's and Warp's order.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = [
    "GRASP_FEATURES",
    "GraspFusion",
    "frame_from_axes",
    "grasp_pose6",
    "grasp_pose6_goal_frame",
    "matrix_to_rpy",
    "pose6_from_pose7",
    "pose6_goal_frame",
    "quat_to_matrix",
    "repose_grasps",
    "rotation_vector",
    "rpy_to_matrix",
]

GRASP_FEATURES = 11
"""Features per candidate in the task's ``grasps`` group: position (3), approach axis (3), closing axis (3), valid
(1), width [m] (1) (``dqwarp.kernels.dqbench.GRASP_FEATURES``)."""


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternions (..., 4), (x, y, z, w), normalised first, to rotation matrices (..., 3, 3)."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1)
    r1 = torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1)
    r2 = torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return torch.stack([r0, r1, r2], -2)


def _quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton products ``a * b`` of quaternions (..., 4), (x, y, z, w)."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        -1,
    )


def matrix_to_rpy(m: torch.Tensor, lock_tol: float = 0.05) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) to (roll, pitch, yaw) (..., 3) [rad], ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    Args:
        m: rotation matrices.
        lock_tol: where ``cos(pitch) = hypot(R[2, 1], R[2, 2])`` is below this (within about 2.9 deg of pitch
            +-pi/2, the gimbal lock) the yaw is 0 and the roll takes the whole rotation about the vertical. Near the
            lock roll and yaw are each ill-conditioned (only their sum or difference is defined by the frame): a
            top-down grasp on an object tilted by 0.1 deg swung them by up to pi, and float32 rounding alone made
            TorchScript and ONNX Runtime disagree on them (1.2e-6 off vertical: 6e-3 in the teacher's actions).
            With a tolerance of 0.05 the angles are stable there; the frame is reproduced to within about
            ``lock_tol`` (exactly at the lock).

    Returns:
        Angles: roll and yaw in (-pi, pi], pitch in [-pi/2, pi/2].
    """
    r20 = m[..., 2, 0]
    pitch = torch.asin((-r20).clamp(-1.0, 1.0))
    lock = m[..., 2, 1].square() + m[..., 2, 2].square() < lock_tol**2  # hypot: no ONNX op
    roll_lock = torch.where(r20 < 0, torch.atan2(m[..., 0, 1], m[..., 1, 1]), torch.atan2(-m[..., 0, 1], m[..., 1, 1]))
    roll = torch.where(lock, roll_lock, torch.atan2(m[..., 2, 1], m[..., 2, 2]))
    yaw = torch.where(lock, torch.zeros_like(r20), torch.atan2(m[..., 1, 0], m[..., 0, 0]))
    return torch.stack([roll, pitch, yaw], -1)


def frame_from_axes(ax: torch.Tensor, az: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) whose columns are the x axis ``ax``, ``az`` cross ``ax`` and the z axis ``az``
    (..., 3), e.g. a grasp's approach and closing axes."""
    return torch.stack([ax, torch.cross(az, ax, dim=-1), az], -1)


def rpy_to_matrix(rpy: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) ``Rz(y) Ry(p) Rx(r)`` of (r, p, y) (..., 3) [rad]."""
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    row0 = torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = torch.stack([-sp, cp * sr, cp * cr], -1)
    return torch.stack([row0, row1, row2], -2)


def rotation_vector(m: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) (axis times angle [rad], angle in [0, pi]) of rotation matrices (..., 3, 3).

    The axis is the skew part's direction, and within 0.14 rad of a half turn (where that part vanishes) the unit
    column of ``(S - cos(angle) I) / (1 - cos(angle)) = a a^T`` (``S`` the symmetric part) with the largest
    diagonal, signed along the skew part."""
    v = torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    cos = ((m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2] - 1.0) / 2.0).clamp(-1.0, 1.0)
    s = 0.5 * torch.linalg.vector_norm(v, dim=-1)
    angle = torch.atan2(s, cos)  # not arccos: in float32 it is off by up to 5e-4 rad near 0
    k = torch.where(s > 1e-6, angle / (2.0 * s.clamp(min=1e-9)), torch.full_like(s, 0.5))
    eye = torch.eye(3, dtype=m.dtype, device=m.device)
    aat = (0.5 * (m + m.transpose(-1, -2)) - cos[..., None, None] * eye) / (1.0 - cos).clamp(min=1e-6)[..., None, None]
    diag = torch.diagonal(aat, dim1=-2, dim2=-1)
    j = diag.argmax(-1, keepdim=True)  # (..., 1)
    col = torch.gather(aat, -1, j[..., None, :].expand(aat.shape[:-1] + (1,)))[..., 0]
    axis = col / torch.gather(diag, -1, j).clamp(min=1e-12).sqrt()
    axis = torch.where((axis * v).sum(-1, keepdim=True) < 0.0, -axis, axis)
    return torch.where((angle > math.pi - 0.14)[..., None], axis * angle[..., None], v * k[..., None])


def pose6_goal_frame(pose: torch.Tensor, goal_pos: torch.Tensor, goal_rot: torch.Tensor) -> torch.Tensor:
    """Poses (..., 7) (position [m], quaternion (x, y, z, w), robot frame) relative to the EE goal, as 6-D poses
    (..., 6): the position less the goal's (robot frame, [m]) and the rotation vector (goal frame, [rad]) of
    ``R_goal^T R``, the turn from the goal orientation to the pose's.

    Args:
        pose: poses (B, ..., 7).
        goal_pos: goal positions (B, 3).
        goal_rot: goal rotation matrices (B, 3, 3).
    """
    extra = pose.dim() - 2  # dimensions between the batch and the pose
    gp = goal_pos.reshape(goal_pos.shape[:1] + (1,) * extra + (3,))
    gr = goal_rot.reshape(goal_rot.shape[:1] + (1,) * extra + (3, 3))
    return _relative6(pose[..., :3], quat_to_matrix(pose[..., 3:7]), gp, gr)


def _relative6(pos: torch.Tensor, rot: torch.Tensor, goal_pos: torch.Tensor, goal_rot: torch.Tensor) -> torch.Tensor:
    return torch.cat([pos - goal_pos, rotation_vector(goal_rot.transpose(-1, -2) @ rot)], -1)


def grasp_pose6_goal_frame(
    grasps: torch.Tensor, goal_pos: torch.Tensor, goal_rot: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The task's grasp candidates (B, K, 11, as :func:`grasp_pose6`) as 6-D poses relative to the EE goal (B, K, 6)
    (as :func:`pose6_goal_frame`: position less the goal's [m], rotation vector of ``R_goal^T R_grasp`` [rad]), and
    their valid mask (B, K). ``goal_pos`` (B, 3) [m], ``goal_rot`` (B, 3, 3)."""
    m = frame_from_axes(grasps[..., 3:6], grasps[..., 6:9])
    return _relative6(grasps[..., :3], m, goal_pos[:, None, :], goal_rot[:, None]), grasps[..., 9] > 0.5


def pose6_from_pose7(pose: torch.Tensor) -> torch.Tensor:
    """Poses (..., 7) (position [m], quaternion (x, y, z, w)) to 6-D poses (..., 6) (position [m], rpy [rad])."""
    return torch.cat([pose[..., :3], matrix_to_rpy(quat_to_matrix(pose[..., 3:7]))], -1)


def grasp_pose6(grasps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The task's grasp candidates as 6-D poses and their validity.

    Args:
        grasps: candidates (..., K, 11): position [m] (3), approach axis (3, the EE x axis), closing axis (3, the EE
            z axis), valid (1), width [m] (1), robot frame (the task's ``grasps`` group, (N, K * 11), viewed as
            (N, K, 11)).

    Returns:
        6-D poses (..., K, 6) (position [m], rpy [rad]) and the valid mask (..., K) bool (flag > 0.5).
    """
    m = frame_from_axes(grasps[..., 3:6], grasps[..., 6:9])
    return torch.cat([grasps[..., :3], matrix_to_rpy(m)], -1), grasps[..., 9] > 0.5


def repose_grasps(grasp_poses: torch.Tensor, object_pose: torch.Tensor) -> torch.Tensor:
    """Object-frame grasps to the frame the object's pose is given in: ``T_object * T_grasp`` for each candidate.

    Args:
        grasp_poses: grasps (..., K, 7) in the object frame: position [m], quaternion (x, y, z, w) (the bank's
            ``GraspBank.poses``).
        object_pose: object poses (..., 7): position [m], quaternion (x, y, z, w), e.g. ``teacher[:, 0:7]`` (robot
            frame) or a world pose.

    Returns:
        Re-posed grasps (..., K, 7): position [m], unit quaternion (x, y, z, w) with w >= 0.
    """
    p_obj = object_pose[..., None, :3]
    q_obj = object_pose[..., None, 3:7]
    q_obj = q_obj / torch.linalg.vector_norm(q_obj, dim=-1, keepdim=True)
    rot = quat_to_matrix(q_obj)  # (..., 1, 3, 3)
    pos = p_obj + (rot @ grasp_poses[..., :3, None])[..., 0]
    quat = _quat_multiply(q_obj.expand_as(grasp_poses[..., 3:7]), grasp_poses[..., 3:7])
    quat = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
    quat = torch.where(quat[..., 3:4] < 0, -quat, quat)
    return torch.cat([pos, quat], -1)


class GraspFusion(nn.Module):
    """Attention of the object query over its grasp candidates (the module docstring has the definition).

    Args:
        feature_dim: object feature size (128).
        pose_dim: object pose size (6).
        grasp_dim: per-candidate size (6).
        embed_dim: query / key / value size (64).
        out_dim: fused grasp size (6).
        scaled: divide the logits by sqrt(embed_dim) (the authors' code) instead of the paper's plain dot product.
    """

    def __init__(
        self,
        *,
        feature_dim: int = 128,
        pose_dim: int = 6,
        grasp_dim: int = 6,
        embed_dim: int = 64,
        out_dim: int = 6,
        scaled: bool = False,
    ):
        super().__init__()
        self.query = nn.Linear(feature_dim + pose_dim, embed_dim)
        self.key = nn.Linear(grasp_dim, embed_dim)
        self.value = nn.Linear(grasp_dim, embed_dim)
        self.out = nn.Linear(embed_dim, out_dim)
        self.logit_scale = 1.0 / math.sqrt(embed_dim) if scaled else 1.0

    def forward(
        self,
        feature: torch.Tensor,
        pose: torch.Tensor,
        grasps: torch.Tensor,
        valid: torch.Tensor,
        values: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Fuse the candidates.

        Args:
            feature: object features (B, feature_dim).
            pose: object poses (B, pose_dim).
            grasps: candidates (B, K, grasp_dim), the keys' input (and the values').
            valid: mask (B, K) bool; invalid candidates get weight 0. A row without any valid candidate gets all
                weights 0 (its fused value is 0, the output the bias of ``out``).
            values: the same candidates (B, K, grasp_dim) in another frame as the values' input (default
                ``grasps``).

        Returns:
            The fused grasp (B, out_dim) and the attention weights (B, K) (each row sums to 1, or 0 without valid
            candidates).
        """
        q = self.query(torch.cat([feature, pose], -1))  # (B, E)
        k = self.key(grasps)  # (B, K, E)
        v = self.value(grasps if values is None else values)
        logits = (k * q[:, None, :]).sum(-1) * self.logit_scale  # (B, K)
        any_valid = valid.any(dim=-1, keepdim=True)
        logits = torch.where(valid, logits, torch.full_like(logits, -math.inf))
        logits = torch.where(any_valid, logits, torch.zeros_like(logits))
        weights = torch.softmax(logits, dim=-1) * any_valid.to(logits.dtype)
        fused = (weights[..., None] * v).sum(-2)  # (B, E)
        return self.out(fused), weights
