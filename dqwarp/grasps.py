"""Antipodal grasp banks for the Z1 gripper: sampler, collision model, storage.

The teacher's Grasp Fusion Module attends over K = 30 grasp candidates per object, stored in the object frame and
re-posed with the object's current pose every step. The original computed them with Contact-GraspNet from one
rendered view; dqwarp samples them on the object's own collision geometry (the convex pieces that the physics uses)
with a classic antipodal sampler, rejects those whose approach or closing would hit the object or the platform, scores
the rest and keeps the best K, spread over approach directions. ``tools/build_grasp_banks.py`` writes them to
``assets_usd/grasps/<ycb_id>.json``; ``docs/grasps.md`` has the definitions and the table.

Frames and conventions (all lengths in metres, angles in radians):

* **Object frame**: the frame of ``assets_usd/objects/<ycb_id>.usda`` (``dqwarp.objects``): origin at the bounding-box
  centre, z up in the resting pose. The platform is the plane ``z = platform_z`` (default: the lowest point of the
  collision geometry, where the object rests on it).
* **Grasp pose = end-effector target**: the pose of the EE frame ``/b1z1/link06/ee`` (link06 + (0.186, 0, 0), same
  axes as link06) in the object frame, so that ``object_pose * grasp_pose`` is directly the world EE target. Its
  axes: **x = approach** (from the wrist toward the fingertips, pointing into the object), **z = closing** (from the
  fixed lower jaw, the stator merged into link06, toward the moving upper jaw ``gripperMover``), y = z cross x. The
  object is held between the stator's tip pad (its top face, the plane z = -0.010 in the EE frame) and the mover's tip
  pad (modelled as a parallel jaw, ``GripperModel``), so the two contacts sit at ``(x_d, 0, -0.010)`` and
  ``(x_d, 0, -0.010 + width)`` in the EE frame, the contact depth x_d along the tip pads, in [-0.015, 0.015].
* Quaternions are **(x, y, z, w)**, Newton's and Warp's order (``wp.quat``).

Example:
    >>> from dqwarp.grasps import load_grasp_bank
    >>> bank = load_grasp_bank("055_baseball")
    >>> bank.poses.shape      # (count, 7): position [m], quaternion (x, y, z, w), object frame
    (30, 7)
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import trimesh

__all__ = [
    "BANK_FORMAT",
    "GRASPS_DIR",
    "GraspBank",
    "GraspSamplerConfig",
    "GraspSet",
    "GripperModel",
    "bank_path",
    "build_object_grasps",
    "gripper_model_from_spec",
    "load_grasp_bank",
    "make_grasp_sampler_cfg",
    "matrix_to_quat_xyzw",
    "quat_xyzw_to_matrix",
    "repose_grasps",
    "sample_antipodal_grasps",
    "save_grasp_bank",
    "stack_grasp_banks",
]

GRASPS_DIR = Path(__file__).resolve().parents[1] / "assets_usd" / "grasps"
BANK_FORMAT = "dqwarp-grasp-bank/1"
_DECIMALS = 6  # stored precision: 1 um, 1e-6 rad


# ---------------------------------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True, kw_only=True)
class GraspSamplerConfig:
    """Settings of the antipodal grasp sampler (build variants with ``dataclasses.replace``).

    Attributes:
        max_opening_m: the Z1 gripper's usable jaw opening at the tip pads [m]. The facts give no stroke; the object
            selection assumed 8-10 cm (``reference/YCB_SELECTION.md``). The jaw geometry: fully open (90 deg), the
            mover's tip pad stands 9.5 cm above the lower pad; 8.5 cm is reached at about 65 deg, where the pad
            still faces the object.
        width_margin_m: clearance kept below ``max_opening_m`` [m]; grasps wider than the difference are rejected.
        min_width_m: narrowest feature grasped [m] (the closed jaws leave a 1 mm gap).
        friction_cone_deg: half-angle of the friction cone [deg]; both contact normals must lie within it around the
            contact line (20 deg ~ friction coefficient 0.36, below the simulated 1.0 for margin on scan noise).
        n_surface_samples: surface points drawn on the collision geometry, each the first contact of one ray.
        n_approach: approach directions per contact pair, evenly spaced around the closing axis (random offset).
        n_depths: contact depths per approach, evenly over the tip pads' length (ends included: thin flat objects
            need the contact at the fingertips).
        standoff_m: length of the straight approach swept by the open gripper before the final pose [m].
        finger_length_m: length of the parallel jaws from the palm to the fingertips [m]: the tip pads (3 cm) and
            the front of the sloped boxes behind them, where the real swinging jaw still runs nearly parallel.
        forearm_length_m: length of the box that stands in for the arm behind link06, along -x [m].
        forearm_half_width_m: its half width in y and z [m].
        collision_tol_m: penetration allowed into a gripper box [m] (the contacts themselves lie on box faces).
        n_collision_points: surface points of the object tested against the gripper boxes (plus the hull vertices).
        platform_z_m: platform top in the object frame [m]; ``None``: the lowest point of the collision geometry.
        platform_clearance_m: smallest height of any jaw or wrist box above the platform [m].
        max_upward_approach_deg: steepest approach from below the horizontal [deg] (approach z <= sin of it).
        score_weights: weights of the (antipodal, centre-of-mass, approach) terms; see ``sample_antipodal_grasps``.
        com_scale_m: length scale of the centre-of-mass term [m].
        nms_distance_m: two grasps whose centres are closer than this [m] ...
        nms_angle_deg: ... and whose orientations differ by less than this [deg] count as duplicates.
        k: grasps kept per object.
        batch_size: candidates collision-checked per batch.
        seed: random seed (combined with the object id by ``build_object_grasps``).
    """

    max_opening_m: float = 0.085
    width_margin_m: float = 0.005
    min_width_m: float = 0.005
    friction_cone_deg: float = 20.0
    n_surface_samples: int = 2000
    n_approach: int = 12
    n_depths: int = 3
    standoff_m: float = 0.10
    finger_length_m: float = 0.045
    forearm_length_m: float = 0.12
    forearm_half_width_m: float = 0.035
    collision_tol_m: float = 0.0015
    n_collision_points: int = 1500
    platform_z_m: float | None = None
    platform_clearance_m: float = 0.002
    max_upward_approach_deg: float = 15.0
    score_weights: tuple[float, float, float] = (0.4, 0.3, 0.3)
    com_scale_m: float = 0.05
    nms_distance_m: float = 0.015
    nms_angle_deg: float = 30.0
    k: int = 30
    batch_size: int = 512
    seed: int = 0

    @property
    def max_width_m(self) -> float:
        """Widest grasp accepted [m]."""
        return self.max_opening_m - self.width_margin_m


def make_grasp_sampler_cfg(**overrides) -> GraspSamplerConfig:
    """The base sampler config (the one the committed banks use), with optional field overrides.

    Raises:
        TypeError: for an unknown field.
        ValueError: for inconsistent values.
    """
    cfg = replace(GraspSamplerConfig(), **overrides)
    if cfg.max_width_m <= cfg.min_width_m:
        raise ValueError(f"max opening minus margin ({cfg.max_width_m} m) must exceed min_width_m ({cfg.min_width_m})")
    if cfg.n_approach < 1 or cfg.n_depths < 1 or cfg.k < 1:
        raise ValueError("n_approach >= 1, n_depths >= 1 and k >= 1 are required")
    if not 0.0 < cfg.friction_cone_deg < 90.0:
        raise ValueError(f"friction_cone_deg must lie in (0, 90), got {cfg.friction_cone_deg}")
    return cfg


# ---------------------------------------------------------------------------------------------------------------------
# rotations


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in (x, y, z, w) order to rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def matrix_to_quat_xyzw(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4) in (x, y, z, w) order, with w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, r in enumerate(flat):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0.0:
            s = 2.0 * math.sqrt(tr + 1.0)
            out[i] = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            out[i] = (0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s)
        elif r[1, 1] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            out[i] = ((r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s)
        else:
            s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            out[i] = ((r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 3] < 0.0] *= -1.0
    return out.reshape(m.shape[:-2] + (4,))


def _quat_wxyz_to_matrix(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix (3, 3) of a (w, x, y, z) quaternion, the robot spec's order."""
    w, x, y, z = q
    return quat_xyzw_to_matrix(np.array([x, y, z, w]))


def _rot_y(theta: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) about +y by ``theta`` [rad] (a revolute joint with axis Y at angle theta)."""
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def repose_grasps(
    positions: np.ndarray, quaternions: np.ndarray, object_position: np.ndarray, object_quaternion: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Object-frame grasps to world EE targets for one object pose (a numpy reference for the teacher's kernel).

    Args:
        positions: grasp positions (K, 3) [m], object frame.
        quaternions: grasp orientations (K, 4), (x, y, z, w), object frame.
        object_position: object position (3,) [m], world frame.
        object_quaternion: object orientation (4,), (x, y, z, w), world frame.

    Returns:
        World EE positions (K, 3) [m] and orientations (K, 4), (x, y, z, w).
    """
    r_obj = quat_xyzw_to_matrix(object_quaternion)
    rot = np.einsum("ij,kjl->kil", r_obj, quat_xyzw_to_matrix(quaternions))
    return np.asarray(positions) @ r_obj.T + np.asarray(object_position), matrix_to_quat_xyzw(rot)


# ---------------------------------------------------------------------------------------------------------------------
# gripper model


@dataclass(frozen=True, kw_only=True)
class GripperModel:
    """The Z1 gripper as a parallel-jaw gripper, in the EE frame (see the module docstring).

    The Z1's upper jaw swings about a hinge; the bank treats it as a parallel jaw: the lower jaw is the physics'
    stator boxes, the upper jaw is the mover's tip pad held parallel to it at the grasp width, from the palm to the
    fingertip (``GraspSamplerConfig.finger_length_m``), and the palm fills the space between the jaws from there back
    to the fully open mover at the hinge. The approach is made fully open (the
    policy's gripper command is binary), with the real open mover. Boxes are (centres (B, 3) [m], rotations (B, 3, 3)
    box-to-EE, half extents (B, 3) [m]).

    Attributes:
        stator_boxes: boxes fixed to link06 (the stator jaw and the wrist capsule's bounding box).
        open_mover_boxes: the mover's boxes at the open joint limit.
        wrist_x_m: x of link06's origin (the wrist-rotate joint) [m]; the arm lies behind it.
        pad_z_m: z of the stator tip pad's top face, the lower contact plane [m].
        pad_x_m: x interval of the tip pads [m].
        finger_half_width_m: half width of the upper finger along y [m].
        finger_thickness_m: thickness of the upper finger along z [m].
        open_mover_front_x_m: x of the front of the fully open mover [m] (the palm reaches back to it).
        palm_half_width_m: half width of the palm along y [m].
        jaw_bottom_z_m: lowest z of the stator jaw [m] (the palm reaches down to it).
        open_top_z_m: highest z of the open mover [m] (the upper finger closes from there).
    """

    stator_boxes: tuple[np.ndarray, np.ndarray, np.ndarray]
    open_mover_boxes: tuple[np.ndarray, np.ndarray, np.ndarray]
    wrist_x_m: float
    pad_z_m: float
    pad_x_m: tuple[float, float]
    finger_half_width_m: float
    finger_thickness_m: float
    open_mover_front_x_m: float
    palm_half_width_m: float
    jaw_bottom_z_m: float
    open_top_z_m: float


def _boxes(shapes: list[dict], offset: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spec shapes (boxes, capsules as their bounding boxes) to (centres, rotations, half extents), shifted."""
    centres, rotations, halves = [], [], []
    for shape in shapes:
        rot = _quat_wxyz_to_matrix(shape["quat_wxyz"])
        if shape["type"] == "box":
            half = 0.5 * np.asarray(shape["size"], dtype=np.float64)
        elif shape["type"] == "capsule":  # axis z, USD length excludes the caps
            r = float(shape["radius"])
            half = np.array([r, r, 0.5 * float(shape["length"]) + r])
        else:
            raise ValueError(f"gripper shape type {shape['type']!r} is not modelled")
        centres.append(np.asarray(shape["pos"], dtype=np.float64) - offset)
        rotations.append(rot)
        halves.append(half)
    return np.array(centres), np.array(rotations), np.array(halves)


def gripper_model_from_spec(spec: dict | None = None) -> GripperModel:
    """Build the gripper model from dqwarp's robot spec (the collision shapes the physics uses).

    Args:
        spec: the robot spec; default ``dqwarp.b1z1_constants.robot_spec()``.

    Raises:
        KeyError: if the spec lacks link06, gripperMover, the EE frame or the gripper joint.
        ValueError: if the EE frame or the hinge are not as the model assumes.
    """
    if spec is None:
        from dqwarp.b1z1_constants import robot_spec

        spec = robot_spec()
    bodies = {b["name"]: b for b in spec["bodies"]}
    joints = {j["name"]: j for j in spec["joints"]}
    ee = spec["frames"]["ee"]
    if ee["body"] != "link06" or list(ee["quat_wxyz"]) != [1.0, 0.0, 0.0, 0.0]:
        raise ValueError(f"the gripper model assumes the EE frame on link06 with link06's axes, got {ee}")
    joint = joints["z1_jointGripper"]
    if joint["parent"] != "link06" or joint["axis"] != "Y" or joint["axis_sign"] != 1.0:
        raise ValueError(f"the gripper model assumes a +Y hinge on link06, got {joint}")
    ee_pos = np.asarray(ee["pos"], dtype=np.float64)
    stator = _boxes(bodies["link06"]["shapes"], ee_pos)
    mover = _boxes(bodies["gripperMover"]["shapes"], np.zeros(3))
    # The open mover in the EE frame: rotated by the open limit about +y at the hinge.
    hinge = np.asarray(joint["pos"], dtype=np.float64) - ee_pos
    r_open = _rot_y(np.asarray(float(joint["lower_rad"])))
    open_mover = (mover[0] @ r_open.T + hinge, np.einsum("ij,bjk->bik", r_open, mover[1]), mover[2])
    # Tip pads: the stator box and the mover box that reach farthest along x.
    s_tip = int(np.argmax(_box_corners(stator)[..., 0].max(axis=1)))
    m_tip = int(np.argmax(_box_corners(mover)[..., 0].max(axis=1)))
    if not (np.allclose(stator[1][s_tip], np.eye(3)) and np.allclose(mover[1][m_tip], np.eye(3))):
        raise ValueError("the gripper model assumes axis-aligned tip pads")
    stator_corners = _box_corners(stator)
    open_corners = _box_corners(open_mover)
    jaw = [i for i in range(len(stator[0])) if stator[0][i, 2] < 0.0]  # boxes below the hinge axis: the lower jaw
    return GripperModel(
        stator_boxes=stator,
        open_mover_boxes=open_mover,
        wrist_x_m=float(-ee_pos[0]),
        pad_z_m=float(stator[0][s_tip, 2] + stator[2][s_tip, 2]),
        pad_x_m=(float(stator[0][s_tip, 0] - stator[2][s_tip, 0]), float(stator[0][s_tip, 0] + stator[2][s_tip, 0])),
        finger_half_width_m=float(mover[2][m_tip, 1]),
        finger_thickness_m=float(2.0 * mover[2][m_tip, 2]),
        open_mover_front_x_m=float(open_corners[..., 0].max()),
        palm_half_width_m=float(np.abs(open_corners[..., 1]).max()),
        jaw_bottom_z_m=float(stator_corners[jaw][..., 2].min()),
        open_top_z_m=float(open_corners[..., 2].max()),
    )


# ---------------------------------------------------------------------------------------------------------------------
# the object as a union of convex pieces


@dataclass(frozen=True)
class _Pieces:
    """Convex pieces as padded half-space sets: inside iff n . x <= d for all of a piece's planes.

    Attributes:
        normals: outward face normals (P, F, 3), zero-padded.
        offsets: plane offsets (P, F) [m], padded with 1 (0 . x <= 1 never binds).
        triangles: all faces (T, 3, 3) [m], outward wound; owner: their piece (T,); face_normals (T, 3); areas (T,).
        volumes: piece volumes (P,) [m^3]; centroids: piece volume centroids (P, 3) [m]; vertices: (V, 3) [m].
    """

    normals: np.ndarray
    offsets: np.ndarray
    triangles: np.ndarray
    owner: np.ndarray
    face_normals: np.ndarray
    areas: np.ndarray
    volumes: np.ndarray
    centroids: np.ndarray
    vertices: np.ndarray


def _as_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh, trimesh.Trimesh):
        return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    vertices, faces = mesh
    return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def _make_pieces(mesh, convex_tol: float = 1e-4) -> _Pieces:
    """Half-space form of convex pieces, each a Trimesh or (vertices (V, 3), faces (F, 3)).

    Raises:
        ValueError: if there is no piece, or a piece is not convex (a vertex more than ``convex_tol`` [m] outside
            one of its face planes).
    """
    items = [mesh] if isinstance(mesh, trimesh.Trimesh) else list(mesh)
    if not items:
        raise ValueError("no geometry to sample grasps on")
    tri_list, normal_list, owner, volumes, centroids, verts = [], [], [], [], [], []
    for i, item in enumerate(items):
        v, f = _as_arrays(item)
        tri = v[f]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area2 = np.linalg.norm(cross, axis=1)
        keep = area2 > 1e-12
        tri, cross, area2 = tri[keep], cross[keep], area2[keep]
        n = cross / area2[:, None]
        inner = v.mean(axis=0)
        flip = np.einsum("fc,fc->f", n, tri.mean(axis=1) - inner) < 0.0  # wind every face outward
        n[flip] *= -1.0
        tri[flip] = tri[flip][:, ::-1]
        heights = v @ n.T - np.einsum("fc,fc->f", n, tri[:, 0])
        if heights.max() > convex_tol:
            raise ValueError(f"piece {i} is not convex (a vertex lies {heights.max():.2e} m outside a face)")
        # Volume and centroid from tetrahedra (inner point, face).
        tet = np.einsum("fc,fc->f", tri[:, 0] - inner, np.cross(tri[:, 1] - inner, tri[:, 2] - inner)) / 6.0
        volumes.append(tet.sum())
        centroids.append((tet[:, None] * (tri.sum(axis=1) + inner) / 4.0).sum(axis=0) / tet.sum())
        tri_list.append(tri)
        normal_list.append(n)
        owner.append(np.full(len(tri), i))
        verts.append(v)
    n_faces = max(len(n) for n in normal_list)
    normals = np.zeros((len(items), n_faces, 3))
    offsets = np.ones((len(items), n_faces))
    for i, (tri, n) in enumerate(zip(tri_list, normal_list, strict=True)):
        normals[i, : len(n)] = n
        offsets[i, : len(n)] = np.einsum("fc,fc->f", n, tri[:, 0])
    triangles = np.concatenate(tri_list)
    face_normals = np.concatenate(normal_list)
    areas = 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
    return _Pieces(
        normals=normals,
        offsets=offsets,
        triangles=triangles,
        owner=np.concatenate(owner),
        face_normals=face_normals,
        areas=areas,
        volumes=np.asarray(volumes),
        centroids=np.asarray(centroids),
        vertices=np.concatenate(verts),
    )


def _signed_depth(points: np.ndarray, pieces: _Pieces) -> np.ndarray:
    """Largest plane distance per point and piece (N, P) [m]: < 0 inside, > 0 outside."""
    return (np.einsum("nc,pfc->npf", points, pieces.normals) - pieces.offsets[None]).max(axis=2)


def _ray_exit(origins: np.ndarray, dirs: np.ndarray, pieces: _Pieces) -> tuple[np.ndarray, ...]:
    """Where rays first leave the union of pieces (walking through overlapping pieces), and where they leave it last.

    Args:
        origins: ray origins on the surface (N, 3) [m].
        dirs: unit directions into the object (N, 3).

    Returns:
        First exit distance (N,) [m] (NaN where the ray does not start inside the union), its outward normal (N, 3),
        last exit distance (N,) [m] (the far side of a hollow object: a cup's far wall) and its normal (N, 3).
    """
    denom = np.einsum("nc,pfc->npf", dirs, pieces.normals)
    num = pieces.offsets[None] - np.einsum("nc,pfc->npf", origins, pieces.normals)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / denom
    t_exit_f = np.where(denom > 1e-12, t, np.inf)
    t_enter_f = np.where(denom < -1e-12, t, -np.inf)
    # Parallel planes the origin lies outside of make the piece's interval empty.
    parallel_out = (np.abs(denom) <= 1e-12) & (num < -1e-9)
    t_exit = t_exit_f.min(axis=2)
    exit_face = t_exit_f.argmin(axis=2)
    t_enter = t_enter_f.max(axis=2)
    ok = (t_enter <= t_exit) & ~parallel_out.any(axis=2) & (t_exit > 1e-7)
    eps = 1e-6
    end = np.zeros(len(origins))
    started = (ok & (t_enter <= eps)).any(axis=1)
    piece = np.full(len(origins), -1)
    for _ in range(pieces.normals.shape[0]):
        reach = ok & (t_enter <= end[:, None] + eps) & (t_exit > end[:, None] + 1e-9)
        if not reach.any():
            break
        cand = np.where(reach, t_exit, -np.inf)
        best = cand.argmax(axis=1)
        grow = reach.any(axis=1)
        end = np.where(grow, cand[np.arange(len(origins)), best], end)
        piece = np.where(grow, best, piece)
    rows = np.arange(len(origins))
    normal = pieces.normals[np.maximum(piece, 0), exit_face[rows, np.maximum(piece, 0)]]
    end = np.where(started & (piece >= 0), end, np.nan)
    last_t = np.where(ok, t_exit, -np.inf)
    last_piece = last_t.argmax(axis=1)
    last = np.where(np.isfinite(end), last_t[rows, last_piece], np.nan)
    last_normal = pieces.normals[last_piece, exit_face[rows, last_piece]]
    return end, normal, last, last_normal


def _sample_surface(pieces: _Pieces, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted points (M, 3) [m] and outward normals (M, 3) on the union's boundary (M <= n)."""
    tris, normals, owner, area = pieces.triangles, pieces.face_normals, pieces.owner, pieces.areas
    face = rng.choice(len(tris), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    t = tris[face]
    points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    depth = _signed_depth(points, pieces)
    depth[np.arange(n), owner[face]] = np.inf  # a point is on its own piece's boundary
    on_boundary = depth.min(axis=1) > -1e-5
    return points[on_boundary], normals[face[on_boundary]]


# ---------------------------------------------------------------------------------------------------------------------
# grasp sets


@dataclass(frozen=True, kw_only=True)
class GraspSet:
    """Grasps in the object frame, best first.

    Attributes:
        positions: EE target positions (N, 3) [m].
        quaternions: EE target orientations (N, 4), (x, y, z, w); x = approach, z = closing (stator to mover).
        widths: contact separation along the closing axis (N,) [m].
        scores: total score in [0, 1] (N,).
        score_terms: (antipodal, centre-of-mass, approach) terms in [0, 1] (N, 3).
        contacts: stator and mover contact points (N, 2, 3) [m].
        stats: counts of the sampling stages (surface points, antipodal pairs, candidates, checked, collision-free,
            distinct), for reports.
    """

    positions: np.ndarray
    quaternions: np.ndarray
    widths: np.ndarray
    scores: np.ndarray
    score_terms: np.ndarray
    contacts: np.ndarray
    stats: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.widths)

    @property
    def rotations(self) -> np.ndarray:
        """EE orientations as matrices (N, 3, 3), columns = EE axes in the object frame."""
        return quat_xyzw_to_matrix(self.quaternions) if len(self) else np.zeros((0, 3, 3))

    @property
    def approach(self) -> np.ndarray:
        """Approach directions (N, 3), unit, object frame."""
        return self.rotations[:, :, 0]

    @property
    def closing(self) -> np.ndarray:
        """Closing directions (N, 3), unit, object frame (from the stator contact to the mover contact)."""
        return self.rotations[:, :, 2]

    @property
    def centers(self) -> np.ndarray:
        """Grasp centres, the midpoints of the contacts (N, 3) [m]."""
        return self.contacts.mean(axis=1)


def _aabb_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Corners (8, 3) of an axis-aligned box."""
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def _box_corners(boxes) -> np.ndarray:
    """Corners (B, 8, 3) of oriented boxes in their frame."""
    centres, rotations, halves = boxes
    signs = _aabb_corners(-np.ones(3), np.ones(3))
    return centres[:, None, :] + np.einsum("bij,bkj->bki", rotations, signs[None] * halves[:, None, :])


class _Collider:
    """Collision and platform tests of gripper poses against one object (see ``sample_antipodal_grasps``).

    Gripper volume per pose, as axis-aligned boxes in the EE frame: the approach sweep (each stator box and each box
    of the fully open mover, as its bounding box, extended back along -x by ``standoff_m``; they contain the final
    lower jaw), a forearm box behind link06, and per grasp width w the upper finger swept from the open height down to
    w (x from the palm to the fingertip) and the palm (between the jaws, from the palm back to the open mover).
    """

    def __init__(self, points: np.ndarray, gripper: GripperModel, cfg: GraspSamplerConfig, platform_z: float):
        self.points = points.astype(np.float32)
        self.n_coarse = min(256, len(points))
        self.gripper = gripper
        self.cfg = cfg
        self.platform_z = platform_z
        tol = cfg.collision_tol_m
        corners = np.concatenate([_box_corners(gripper.stator_boxes), _box_corners(gripper.open_mover_boxes)])
        lo, hi = corners.min(axis=1), corners.max(axis=1)
        lo[:, 0] -= cfg.standoff_m
        self.sweep_corners = np.array([_aabb_corners(a, b) for a, b in zip(lo, hi, strict=True)]).reshape(-1, 3)
        # The arm (link05 and beyond) stands in as a box behind link06's origin, along -x (no platform test: the
        # platform is barely larger than the object, the arm is beyond its edge).
        half = cfg.forearm_half_width_m
        lo_f = np.array([[gripper.wrist_x_m - cfg.forearm_length_m, -half, -half]])
        hi_f = np.array([[gripper.wrist_x_m, half, half]])
        # Fixed boxes (lo, hi), shrunk by the tolerance, largest first (they reject the most poses).
        lo_all, hi_all = np.concatenate([lo, lo_f]) + tol, np.concatenate([hi, hi_f]) - tol
        order = np.argsort(-np.prod(hi_all - lo_all, axis=1), kind="stable")
        self.aabbs = [(lo_all[i].astype(np.float32), hi_all[i].astype(np.float32)) for i in order]

    def width_boxes(self, widths: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """The upper finger's closing sweep and the palm for each width (B,), as (lo (B, 3), hi (B, 3)) [m]."""
        g, n = self.gripper, len(widths)
        top = g.pad_z_m + widths + g.finger_thickness_m
        palm_x = g.pad_x_m[1] - self.cfg.finger_length_m
        finger = (
            np.stack([np.full(n, palm_x), np.full(n, -g.finger_half_width_m), g.pad_z_m + widths], axis=1),
            np.stack([np.full(n, g.pad_x_m[1]), np.full(n, g.finger_half_width_m), np.full(n, g.open_top_z_m)], axis=1),
        )
        palm_back = min(g.open_mover_front_x_m, palm_x)
        palm = (
            np.stack([np.full(n, palm_back), np.full(n, -g.palm_half_width_m), np.full(n, g.jaw_bottom_z_m)], axis=1),
            np.stack([np.full(n, palm_x), np.full(n, g.palm_half_width_m), top], axis=1),
        )
        return [finger, palm]

    def reject(self, positions: np.ndarray, rotations: np.ndarray, widths: np.ndarray) -> np.ndarray:
        """Which poses (B,) collide with the object or come too close to the platform.

        Args:
            positions: EE positions (B, 3) [m], object frame.
            rotations: EE orientations (B, 3, 3), object frame.
            widths: grasp widths (B,) [m].
        """
        cfg, tol = self.cfg, self.cfg.collision_tol_m
        boxes = self.width_boxes(widths)
        corners = [np.broadcast_to(self.sweep_corners, (len(widths), *self.sweep_corners.shape))]
        for lo, hi in boxes:
            sel = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
            corners.append(np.where(sel[None].astype(bool), hi[:, None, :], lo[:, None, :]))
        corners = np.concatenate(corners, axis=1)  # (B, C, 3), EE frame
        # Platform: every corner of the jaws, the palm and the wrist capsule (final pose, closing, approach sweep).
        z = positions[:, 2:3] + np.einsum("bj,bkj->bk", rotations[:, 2, :], corners)
        alive = np.flatnonzero(z.min(axis=1) >= self.platform_z + cfg.platform_clearance_m)
        shrunk = [((lo + tol).astype(np.float32), (hi - tol).astype(np.float32)) for lo, hi in boxes]
        # Coarse points first: most rejected poses are rejected by a few hundred points.
        for points in (self.points[: self.n_coarse], self.points):
            if len(alive) == 0:
                break
            per_pose = [(lo[alive], hi[alive]) for lo, hi in shrunk]
            alive = alive[~self._collides(points, positions[alive], rotations[alive], per_pose)]
        bad = np.ones(len(positions), dtype=bool)
        bad[alive] = False
        return bad

    def _collides(self, points, positions, rotations, per_pose) -> np.ndarray:
        """Whether any object point (P, 3) lies in a gripper box, per pose (B,); tests stop at a pose's first hit."""
        local = np.matmul(points[None] - positions.astype(np.float32)[:, None], rotations.astype(np.float32))
        local = np.ascontiguousarray(np.moveaxis(local, 2, 0))  # (3, B, P): contiguous per-axis comparisons
        hit = np.zeros(len(positions), dtype=bool)
        for lo, hi in per_pose:  # the finger and the palm reject most poses: test them first
            idx = np.flatnonzero(~hit)
            hit[idx] = _inside(local[:, idx], lo[idx].T[:, :, None], hi[idx].T[:, :, None])
        for lo, hi in self.aabbs:
            idx = np.flatnonzero(~hit)
            if len(idx) == 0:
                return hit
            hit[idx] = _inside(local[:, idx], lo, hi)
        return hit


def _inside(local: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether any point of each pose (points as (3, B, P)) lies strictly inside the box lo < p < hi; (B,).

    ``lo`` and ``hi`` are (3,) for one box, or (3, B, 1) for one box per pose.
    """
    inside = (local[0] > lo[0]) & (local[0] < hi[0])
    inside &= (local[1] > lo[1]) & (local[1] < hi[1])
    inside &= (local[2] > lo[2]) & (local[2] < hi[2])
    return inside.any(axis=1)


def _orthonormal_basis(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (N, 3) completing each unit z (N, 3) to a right-handed frame."""
    helper = np.where(np.abs(z[:, 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    e1 = np.cross(helper, z)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(z, e1)


def _rotation_angle(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Geodesic angles [rad] between rotations (S, 3, 3) and one rotation (3, 3)."""
    cos = (np.einsum("sij,ij->s", r_a, r_b) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def _select(candidates, valid, centres, rotations, k: int, dist: float, angle: float, chosen: list[int]) -> list[int]:
    """Extend a greedy non-maximum suppression with candidates (in score order); at most k indices.

    A candidate is a duplicate of a chosen grasp if their centres are closer than ``dist`` [m] and their orientations
    differ by less than ``angle`` [rad].
    """
    chosen = list(chosen)
    for i in candidates:
        if len(chosen) >= k:
            break
        if not valid[i]:
            continue
        if chosen and dist > 0.0:
            c = np.asarray(chosen)
            near = np.linalg.norm(centres[c] - centres[i], axis=1) < dist
            if near.any() and (_rotation_angle(rotations[c[near]], rotations[i]) < angle).any():
                continue
        chosen.append(int(i))
    return chosen


def sample_antipodal_grasps(
    mesh: trimesh.Trimesh | Sequence[trimesh.Trimesh],
    cfg: GraspSamplerConfig | None = None,
    *,
    com: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
    gripper: GripperModel | None = None,
) -> GraspSet:
    """Sample, check, score and select antipodal grasps for the Z1 gripper on one object.

    1. Sample ``n_surface_samples`` area-weighted points with outward normals on the boundary of the union of the
       convex pieces. From each point p1 (normal n1), cast a ray along -n1 through the union (across overlapping
       pieces) to where it leaves: the opposite contact p2 (normal n2), width w = |p2 - p1|; where the ray crosses
       a hollow, also to where it leaves last (both jaws outside). Where the horizontal projection of -n1 lies within
       n1's friction cone, a second ray runs along it. Keep pairs with ``min_width_m <= w <= max_opening_m -
       width_margin_m`` and both normals within the friction cone around the contact line d.
    2. For each pair: both jaw assignments (stator on p1 or on p2), ``n_approach`` approach directions perpendicular
       to the closing axis, ``n_depths`` contact depths along the tip pads. Approaches steeper than
       ``max_upward_approach_deg`` from below are dropped.
    3. Score: ``w_a * s_anti + w_c * s_com + w_p * s_app`` with s_anti = 1 - max(angle(n1, -d), angle(n2, d)) /
       cone, s_com =
       exp(-|centre - com| / com_scale_m) (centre = midpoint of the contacts) and s_app = (1 - a_z) / 2 (a = approach
       direction: 1 from straight above, 0.5 horizontal; only the elevation counts, as the object turns about z
       while the robot approaches from any side).
    4. In score order, reject candidates whose gripper (``GripperModel``: jaws, palm, wrist, in the final pose,
       while closing and along the approach swept back by ``standoff_m``) comes below ``platform_z +
       platform_clearance_m``, or contains object surface points (those boxes and a forearm box), then keep the
       best ``k`` by greedy non-maximum suppression (``nms_distance_m``, ``nms_angle_deg``). If fewer than k
       distinct grasps exist, near-duplicates of valid grasps fill up (halved thresholds, then none); invalid grasps
       never do.

    Args:
        mesh: the object in its object frame: a convex mesh, or a sequence of convex pieces, each a Trimesh or
            (vertices (V, 3) [m], triangles (F, 3)) (the collision parts of ``dqwarp.objects.load_object_geometry``).
        cfg: sampler settings; default ``make_grasp_sampler_cfg()``.
        com: centre of mass (3,) [m]; default the volume centroid of the pieces.
        rng: random generator; default ``np.random.default_rng(cfg.seed)``.
        gripper: gripper model; default ``gripper_model_from_spec()``.

    Returns:
        Up to ``cfg.k`` grasps, best first (possibly none).
    """
    cfg = cfg if cfg is not None else make_grasp_sampler_cfg()
    rng = rng if rng is not None else np.random.default_rng(cfg.seed)
    gripper = gripper if gripper is not None else gripper_model_from_spec()
    pieces = _make_pieces(mesh)
    if com is None:
        com = (pieces.centroids * pieces.volumes[:, None]).sum(axis=0) / pieces.volumes.sum()
    com = np.asarray(com, dtype=np.float64)
    vertices = pieces.vertices
    platform_z = float(vertices[:, 2].min()) if cfg.platform_z_m is None else float(cfg.platform_z_m)

    # 1. antipodal pairs
    p1, n1 = _sample_surface(pieces, cfg.n_surface_samples, rng)
    n_surface = len(p1)
    cone = math.radians(cfg.friction_cone_deg)
    # Rays along -n1, and along its horizontal projection where that lies inside n1's friction cone: a horizontal
    # closing axis is what a top grasp of a low object needs (the jaws must not tilt toward the platform).
    horiz = -n1 * np.array([1.0, 1.0, 0.0])
    h_norm = np.linalg.norm(horiz, axis=1)
    tilted = (h_norm > math.cos(cone)) & (h_norm < 1.0 - 1e-9)
    p1 = np.concatenate([p1, p1[tilted]])
    n1 = np.concatenate([n1, n1[tilted]])
    d = np.concatenate([-n1[:n_surface], horiz[tilted] / h_norm[tilted, None]])
    t_first, n_first, t_last, n_last = _ray_exit(p1, d, pieces)
    # Each ray gives the pair at its first exit (a pinch of a wall, a rim) and, where the ray crosses a hollow, the
    # pair at its last exit (both jaws outside: across a cup's body).
    hollow = t_last > t_first + 1e-6
    p1, n1, d = np.concatenate([p1, p1[hollow]]), np.concatenate([n1, n1[hollow]]), np.concatenate([d, d[hollow]])
    t, n2 = np.concatenate([t_first, t_last[hollow]]), np.concatenate([n_first, n_last[hollow]])
    cos_cone = math.cos(cone)
    cos1 = np.einsum("nc,nc->n", n1, -d)
    cos2 = np.einsum("nc,nc->n", n2, d)
    with np.errstate(invalid="ignore"):
        ok = (t >= cfg.min_width_m) & (t <= cfg.max_width_m) & (np.minimum(cos1, cos2) >= cos_cone - 1e-12)
    p1, d, t = p1[ok], d[ok], t[ok]
    p2 = p1 + t[:, None] * d
    worst = np.arccos(np.clip(np.minimum(cos1[ok], cos2[ok]), -1.0, 1.0))
    s_anti_pair = np.clip(1.0 - worst / cone, 0.0, 1.0)
    stats = {"surface_points": n_surface, "antipodal_pairs": int(len(t))}

    # 2. candidate poses: pair x jaw assignment x approach x depth
    n_pairs = len(t)
    frac = np.linspace(0.0, 1.0, cfg.n_depths) if cfg.n_depths > 1 else np.array([0.5])
    depths = gripper.pad_x_m[0] + (gripper.pad_x_m[1] - gripper.pad_x_m[0]) * frac  # (D,)
    flip = np.array([False, True])
    stator_c = np.where(flip[None, :, None], p2[:, None], p1[:, None])  # (n, 2, 3)
    mover_c = np.where(flip[None, :, None], p1[:, None], p2[:, None])
    z_axis = np.where(flip[None, :, None], -d[:, None], d[:, None])  # stator -> mover
    e1, e2 = _orthonormal_basis(z_axis.reshape(-1, 3))
    # One approach of each pair points as far down as the closing axis allows (thin flat objects need exactly that
    # one); the others follow evenly around the axis. A vertical closing axis has no preferred phase: random.
    down_e1, down_e2 = -e1[:, 2], -e2[:, 2]  # components of (0, 0, -1) in the (e1, e2) basis
    phase0 = np.where(np.hypot(down_e1, down_e2) > 1e-6, np.arctan2(down_e2, down_e1), 0.0)
    phase0 = phase0 + np.where(np.hypot(down_e1, down_e2) > 1e-6, 0.0, 2.0 * np.pi * np.repeat(rng.random(n_pairs), 2))
    phi = phase0[:, None] + 2.0 * np.pi * np.arange(cfg.n_approach)[None, :] / cfg.n_approach  # (2n, A)
    x_axis = np.cos(phi)[..., None] * e1[:, None] + np.sin(phi)[..., None] * e2[:, None]  # (2n, A, 3)
    z_rep = np.broadcast_to(z_axis.reshape(-1, 1, 3), x_axis.shape)
    rot = np.stack([x_axis, np.cross(z_rep, x_axis), z_rep], axis=-1)  # columns x, y, z: (2n, A, 3, 3)

    n_d = len(depths)
    idx_pair = np.repeat(np.arange(n_pairs), 2 * cfg.n_approach * n_d)
    idx_flip = np.tile(np.repeat(np.arange(2), cfg.n_approach * n_d), n_pairs)
    idx_app = np.tile(np.repeat(np.arange(cfg.n_approach), n_d), 2 * n_pairs)
    idx_depth = np.tile(np.arange(n_d), 2 * cfg.n_approach * n_pairs)
    x_d = depths[idx_depth]
    rotations = rot[2 * idx_pair + idx_flip, idx_app]
    keep = np.flatnonzero(rotations[:, 2, 0] <= math.sin(math.radians(cfg.max_upward_approach_deg)))
    idx_pair, idx_flip, x_d, rotations = idx_pair[keep], idx_flip[keep], x_d[keep], rotations[keep]
    widths = t[idx_pair]
    c_stator = stator_c[idx_pair, idx_flip]
    c_mover = mover_c[idx_pair, idx_flip]
    contact_ee = np.stack([x_d, np.zeros_like(x_d), np.full_like(x_d, gripper.pad_z_m)], axis=1)
    positions = c_stator - np.einsum("bij,bj->bi", rotations, contact_ee)
    stats["candidates"] = len(widths)

    # 3. scores
    centres = 0.5 * (c_stator + c_mover)
    terms = np.stack(
        [
            s_anti_pair[idx_pair],
            np.exp(-np.linalg.norm(centres - com, axis=1) / cfg.com_scale_m),
            0.5 * (1.0 - rotations[:, 2, 0]),
        ],
        axis=1,
    )
    scores = terms @ np.asarray(cfg.score_weights, dtype=np.float64)
    order = np.argsort(-scores, kind="stable")

    # 4. collision checks in score order, then selection
    points = np.concatenate([_sample_surface(pieces, cfg.n_collision_points, rng)[0], vertices])
    collider = _Collider(points, gripper, cfg, platform_z)
    valid = np.zeros(len(scores), dtype=bool)
    checked = 0
    chosen: list[int] = []
    nms_angle = math.radians(cfg.nms_angle_deg)
    for start in range(0, len(order), cfg.batch_size):
        batch = order[start : start + cfg.batch_size]
        valid[batch] = ~collider.reject(positions[batch], rotations[batch], widths[batch])
        checked += len(batch)
        # Batches follow the score order, so extending the greedy selection batch by batch is the global greedy one.
        chosen = _select(batch, valid, centres, rotations, cfg.k, cfg.nms_distance_m, nms_angle, chosen)
        if len(chosen) == cfg.k:
            break
    stats.update(checked=int(checked), collision_free=int(valid.sum()), distinct=len(chosen))
    if len(chosen) < cfg.k:  # every candidate was checked: fill with near-duplicates of valid grasps
        for scale in (0.5, 0.0):
            rest = order[valid[order] & ~np.isin(order, chosen)]
            chosen = _select(
                rest, valid, centres, rotations, cfg.k, scale * cfg.nms_distance_m, scale * nms_angle, chosen
            )
        chosen = [int(i) for i in order if i in set(chosen)]  # best first
    sel = np.asarray(chosen, dtype=np.int64)
    return GraspSet(
        positions=positions[sel],
        quaternions=matrix_to_quat_xyzw(rotations[sel]) if len(sel) else np.zeros((0, 4)),
        widths=widths[sel],
        scores=scores[sel],
        score_terms=terms[sel],
        contacts=np.stack([c_stator[sel], c_mover[sel]], axis=1),
        stats=stats,
    )


# ---------------------------------------------------------------------------------------------------------------------
# banks on disk


def bank_path(object_id: str, grasps_dir: str | Path | None = None) -> Path:
    """Path of an object's grasp bank, ``<grasps_dir or assets_usd/grasps>/<object_id>.json``."""
    return Path(grasps_dir if grasps_dir is not None else GRASPS_DIR) / f"{object_id}.json"


def build_object_grasps(object_id: str, cfg: GraspSamplerConfig | None = None) -> GraspSet:
    """Sample the grasp bank of one manifest object on its collision pieces, with its centre of mass.

    The random stream is seeded by (``cfg.seed``, CRC-32 of the id), so each object's bank is reproducible on its
    own, whichever subset is built.

    Raises:
        KeyError: for an id not in the object manifest.
    """
    from dqwarp.objects import get_object, load_object_geometry

    cfg = cfg if cfg is not None else make_grasp_sampler_cfg()
    geometry = load_object_geometry(get_object(object_id))
    pieces = [(v.astype(np.float64), f) for v, f in geometry.collision_parts]
    rng = np.random.default_rng([cfg.seed, zlib.crc32(object_id.encode())])
    return sample_antipodal_grasps(pieces, cfg, com=geometry.com_m, rng=rng)


def _round(a: np.ndarray) -> list:
    return np.round(np.asarray(a, dtype=np.float64), _DECIMALS).tolist()


def bank_to_json(object_id: str, grasps: GraspSet, cfg: GraspSamplerConfig) -> dict:
    """The JSON document of one bank (see ``docs/grasps.md``)."""
    return {
        "format": BANK_FORMAT,
        "object_id": object_id,
        "frame": "object frame of assets_usd/objects/<object_id>.usda (origin at the bounding-box centre, z up)",
        "pose": "EE frame /b1z1/link06/ee: x approach, z closing (stator to mover), y = z x x; EE target directly",
        "units": {"length": "m", "angle": "rad"},
        "quaternion_order": "xyzw",
        "count": len(grasps),
        "k": cfg.k,
        "config": asdict(cfg),
        "stats": grasps.stats,
        "positions_m": _round(grasps.positions),
        "quaternions_xyzw": _round(grasps.quaternions),
        "widths_m": _round(grasps.widths),
        "scores": _round(grasps.scores),
        "score_terms": _round(grasps.score_terms),
        "contacts_m": _round(grasps.contacts),
    }


def save_grasp_bank(
    object_id: str, grasps: GraspSet, cfg: GraspSamplerConfig, grasps_dir: str | Path | None = None
) -> Path:
    """Write one bank as JSON (stable key order, 6 decimals) and return its path.

    Raises:
        ValueError: if the set is empty (an object without any grasp is an error, not an empty bank).
    """
    if len(grasps) == 0:
        raise ValueError(f"{object_id}: no valid grasp; stats {grasps.stats}")
    path = bank_path(object_id, grasps_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(bank_to_json(object_id, grasps, cfg), indent=1) + "\n")
    return path


@dataclass(frozen=True, kw_only=True)
class GraspBank:
    """One object's stored grasps, object frame, best first.

    Attributes:
        object_id: YCB id.
        positions: EE target positions (count, 3) [m].
        quaternions: EE target orientations (count, 4), (x, y, z, w).
        widths: contact separations (count,) [m].
        scores: scores in [0, 1] (count,).
        contacts: stator and mover contacts (count, 2, 3) [m].
        k: the bank size asked for; ``count <= k``.
    """

    object_id: str
    positions: np.ndarray
    quaternions: np.ndarray
    widths: np.ndarray
    scores: np.ndarray
    contacts: np.ndarray
    k: int

    @property
    def count(self) -> int:
        """Number of stored grasps."""
        return len(self.widths)

    @property
    def poses(self) -> np.ndarray:
        """(count, 7) float32: position [m] then quaternion (x, y, z, w), object frame."""
        return np.concatenate([self.positions, self.quaternions], axis=1).astype(np.float32)


def load_grasp_bank(object_id: str, grasps_dir: str | Path | None = None) -> GraspBank:
    """Read one object's grasp bank.

    Raises:
        FileNotFoundError: if the bank is missing (rebuild with ``tools/build_grasp_banks.py``).
        ValueError: if it is corrupt: wrong format, shapes, count, or non-finite or non-unit values.
    """
    path = bank_path(object_id, grasps_dir)
    if not path.is_file():
        raise FileNotFoundError(f"grasp bank not found: {path} (build it with tools/build_grasp_banks.py)")
    try:
        doc = json.loads(path.read_text())
        if doc.get("format") != BANK_FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, expected {BANK_FORMAT!r}")
        count = int(doc["count"])
        arrays = {
            "positions": (np.asarray(doc["positions_m"], dtype=np.float64).reshape(-1, 3), (count, 3)),
            "quaternions": (np.asarray(doc["quaternions_xyzw"], dtype=np.float64).reshape(-1, 4), (count, 4)),
            "widths": (np.asarray(doc["widths_m"], dtype=np.float64), (count,)),
            "scores": (np.asarray(doc["scores"], dtype=np.float64), (count,)),
            "contacts": (np.asarray(doc["contacts_m"], dtype=np.float64).reshape(-1, 2, 3), (count, 2, 3)),
        }
        for name, (a, shape) in arrays.items():
            if a.shape != shape or not np.isfinite(a).all():
                raise ValueError(f"{name}: shape {a.shape}, expected {shape}, or non-finite values")
        if count < 1 or count > int(doc["k"]):
            raise ValueError(f"count {count} outside [1, k={doc['k']}]")
        if not np.allclose(np.linalg.norm(arrays["quaternions"][0], axis=1), 1.0, atol=1e-5):
            raise ValueError("quaternions are not unit")
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"corrupt grasp bank {path}: {exc}") from exc
    return GraspBank(object_id=object_id, k=int(doc["k"]), **{name: a for name, (a, _) in arrays.items()})


def stack_grasp_banks(
    object_ids: Sequence[str], k: int = 30, grasps_dir: str | Path | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Banks of several objects as one fixed-size array for the teacher's memory bank.

    Objects with fewer than ``k`` grasps repeat their own grasps cyclically (valid grasps, never made-up ones);
    the mask marks the first occurrences.

    Returns:
        Poses (n_objects, k, 7) float32 (position [m], quaternion (x, y, z, w), object frame), the mask of
        original entries (n_objects, k) bool and the grasp widths (n_objects, k) float32 [m].
    """
    poses = np.zeros((len(object_ids), k, 7), dtype=np.float32)
    original = np.zeros((len(object_ids), k), dtype=bool)
    widths = np.zeros((len(object_ids), k), dtype=np.float32)
    for i, object_id in enumerate(object_ids):
        bank = load_grasp_bank(object_id, grasps_dir)
        idx = np.arange(k) % bank.count
        poses[i] = bank.poses[idx]
        original[i] = np.arange(k) < bank.count
        widths[i] = bank.widths[idx]
    return poses, original, widths
