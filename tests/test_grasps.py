"""The antipodal grasp sampler (dqwarp.grasps) on analytic shapes, and the committed grasp banks."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from dqwarp import grasps
from dqwarp.objects import load_manifest

REPO = Path(__file__).resolve().parents[1]
BOX_DIMS = (0.05, 0.082, 0.2)  # x fits the opening (8 cm widest), y and z do not
CYL_R, CYL_H, CYL_SECTIONS = 0.03, 0.12, 48


@pytest.fixture(scope="module")
def cfg() -> grasps.GraspSamplerConfig:
    return grasps.make_grasp_sampler_cfg(n_surface_samples=600, n_collision_points=800)


@pytest.fixture(scope="module")
def gripper() -> grasps.GripperModel:
    return grasps.gripper_model_from_spec()


@pytest.fixture(scope="module")
def box_grasps(cfg) -> grasps.GraspSet:
    return grasps.sample_antipodal_grasps(trimesh.creation.box(extents=BOX_DIMS), cfg)


@pytest.fixture(scope="module")
def cylinder_grasps(cfg) -> grasps.GraspSet:
    mesh = trimesh.creation.cylinder(radius=CYL_R, height=CYL_H, sections=CYL_SECTIONS)
    return grasps.sample_antipodal_grasps(mesh, cfg)


def _check_common(g: grasps.GraspSet, cfg, gripper, platform_z: float) -> None:
    """Frame conventions, EE-target geometry and platform clearance shared by every grasp set."""
    assert 0 < len(g) <= cfg.k
    rot = g.rotations
    np.testing.assert_allclose(np.einsum("nij,nik->njk", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    # Approach perpendicular to the closing axis, never steeply from below.
    np.testing.assert_allclose(np.einsum("nc,nc->n", g.approach, g.closing), 0.0, atol=1e-9)
    assert (g.approach[:, 2] <= math.sin(math.radians(cfg.max_upward_approach_deg)) + 1e-9).all()
    # Contacts in the EE frame: on the stator pad plane and one width above it, on the EE's x axis, along the pads.
    local = np.einsum("nij,nki->nkj", rot, g.contacts - g.positions[:, None])
    np.testing.assert_allclose(local[:, :, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(local[:, 0, 2], gripper.pad_z_m, atol=1e-9)
    np.testing.assert_allclose(local[:, 1, 2] - local[:, 0, 2], g.widths, atol=1e-9)
    np.testing.assert_allclose(local[:, 0, 0], local[:, 1, 0], atol=1e-9)
    assert ((local[:, 0, 0] >= gripper.pad_x_m[0] - 1e-9) & (local[:, 0, 0] <= gripper.pad_x_m[1] + 1e-9)).all()
    assert (g.widths <= cfg.max_width_m + 1e-12).all() and (g.widths >= cfg.min_width_m).all()
    # Every stator box corner and the fingertips (final pose) are above the platform.
    stator = grasps._box_corners(gripper.stator_boxes).reshape(-1, 3)
    z = g.positions[:, 2:3] + np.einsum("nj,kj->nk", rot[:, 2, :], stator)
    assert z.min() >= platform_z + cfg.platform_clearance_m - 1e-9
    tip = np.stack([np.full(len(g), gripper.pad_x_m[1]), np.zeros(len(g)), gripper.pad_z_m + g.widths], axis=1)
    assert (g.positions[:, 2] + np.einsum("nj,nj->n", rot[:, 2, :], tip) >= platform_z).all()
    assert (np.diff(g.scores) <= 1e-12).all(), "best first"
    assert ((g.scores >= 0.0) & (g.scores <= 1.0)).all()
    np.testing.assert_allclose(np.linalg.norm(g.quaternions, axis=1), 1.0, atol=1e-12)


def test_box_closes_across_the_face_that_fits(box_grasps, cfg, gripper):
    g = box_grasps
    _check_common(g, cfg, gripper, platform_z=-BOX_DIMS[2] / 2)
    assert len(g) == cfg.k
    # Only the 5 cm dimension fits the opening: every grasp closes along x with width 0.05 m, contacts on the x faces.
    np.testing.assert_allclose(g.widths, BOX_DIMS[0], atol=1e-9)
    np.testing.assert_allclose(np.abs(g.closing[:, 0]), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(g.contacts[:, :, 0]), BOX_DIMS[0] / 2, atol=1e-9)
    np.testing.assert_allclose(g.score_terms[:, 0], 1.0, atol=1e-9)  # faces are exactly antipodal
    # The pincher grasps near an edge: top grasps near the top face, side grasps near a vertical edge.
    top = g.approach[:, 2] < -0.9
    assert top.any()
    assert (g.centers[top, 2] >= BOX_DIMS[2] / 2 - cfg.finger_length_m - cfg.collision_tol_m).all()


def test_box_wider_than_the_opening_has_no_grasp(cfg):
    cube = trimesh.creation.box(extents=(0.09, 0.1, 0.085))  # every side wider than 8 cm
    g = grasps.sample_antipodal_grasps(cube, cfg)
    assert len(g) == 0 and g.stats["antipodal_pairs"] == 0
    with pytest.raises(ValueError, match="no valid grasp"):
        grasps.save_grasp_bank("cube", g, cfg, grasps_dir=REPO / "never_written")


def test_cylinder_closes_across_its_axis(cylinder_grasps, cfg, gripper):
    g = cylinder_grasps
    _check_common(g, cfg, gripper, platform_z=-CYL_H / 2)
    assert len(g) == cfg.k
    # Width 2r across the axis (flat to flat of the prism up to corner to corner); the 12 cm axis does not fit.
    flat = 2 * CYL_R * math.cos(math.pi / CYL_SECTIONS)
    assert ((g.widths >= flat - 1e-9) & (g.widths <= 2 * CYL_R + 1e-9)).all()
    np.testing.assert_allclose(g.closing[:, 2], 0.0, atol=1e-9)
    # The contact line passes through the axis (up to half a facet of the prism).
    assert (np.linalg.norm(g.centers[:, :2], axis=1) <= CYL_R * math.sin(math.pi / CYL_SECTIONS) + 1e-9).all()


def test_rays_walk_through_overlapping_pieces():
    # Two overlapping boxes make one 0.05 x 0.08 x 0.1 box; a ray across y must leave at the far piece.
    a = trimesh.creation.box(extents=(0.05, 0.05, 0.1))
    a.apply_translation((0, -0.015, 0))
    b = trimesh.creation.box(extents=(0.05, 0.05, 0.1))
    b.apply_translation((0, 0.015, 0))
    pieces = grasps._make_pieces([a, b])
    t, n, t_last, _ = grasps._ray_exit(
        np.array([[0.0, 0.04, 0.0], [0.025, 0.0, 0.01]]), np.array([[0, -1.0, 0], [-1.0, 0, 0]]), pieces
    )
    np.testing.assert_allclose(t, [0.08, 0.05], atol=1e-12)
    np.testing.assert_allclose(t_last, t, atol=1e-12)
    np.testing.assert_allclose(n, [[0, -1, 0], [-1, 0, 0]], atol=1e-12)
    # Two boxes with a gap (a hollow): the first exit is the near wall, the last exit the far wall.
    c = trimesh.creation.box(extents=(0.05, 0.01, 0.1))
    c.apply_translation((0, -0.025, 0))
    d = trimesh.creation.box(extents=(0.05, 0.01, 0.1))
    d.apply_translation((0, 0.025, 0))
    t, _, t_last, n_last = grasps._ray_exit(
        np.array([[0.0, 0.03, 0.0]]), np.array([[0, -1.0, 0]]), grasps._make_pieces([c, d])
    )
    np.testing.assert_allclose([t[0], t_last[0]], [0.01, 0.06], atol=1e-12)
    np.testing.assert_allclose(n_last, [[0, -1, 0]], atol=1e-12)
    points, _ = grasps._sample_surface(pieces, 2000, np.random.default_rng(0))
    inner = (np.abs(points[:, 0]) < 0.025 - 1e-6) & (np.abs(points[:, 2]) < 0.05 - 1e-6)
    assert (np.abs(np.abs(points[inner, 1]) - 0.04) < 1e-9).all(), "no sample on the faces buried in the overlap"
    with pytest.raises(ValueError, match="not convex"):
        grasps._make_pieces(trimesh.creation.annulus(r_min=0.01, r_max=0.02, height=0.02))


def test_gripper_model_matches_the_robot_spec(gripper):
    # link06 boxes of the spec, in the EE frame (EE = link06 + (0.186, 0, 0)): the stator tip pad 0.03 x 0.06 x 0.02
    # at (0, 0, -0.02); the mover's tip pad 0.026 x 0.06 x 0.018; the mover opens to -pi/2 about the hinge at
    # x = -0.086, which puts its front face at -0.086 + 0.009 and its top at 0.085 + 0.013.
    assert gripper.pad_z_m == pytest.approx(-0.010)
    assert gripper.pad_x_m == pytest.approx((-0.015, 0.015))
    assert gripper.finger_half_width_m == pytest.approx(0.03)
    assert gripper.finger_thickness_m == pytest.approx(0.018)
    assert gripper.open_mover_front_x_m == pytest.approx(-0.086 + 0.0095, abs=2e-3)
    assert gripper.open_top_z_m == pytest.approx(0.098, abs=2e-3)
    assert gripper.jaw_bottom_z_m == pytest.approx(-0.038, abs=2e-3)
    assert gripper.wrist_x_m == pytest.approx(-0.186)


def test_config_is_frozen_and_validated():
    cfg = grasps.make_grasp_sampler_cfg()
    assert cfg.k == 30 and cfg.max_width_m == pytest.approx(0.080)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.k = 5
    with pytest.raises(ValueError):
        grasps.make_grasp_sampler_cfg(width_margin_m=0.085)
    with pytest.raises(TypeError):
        grasps.make_grasp_sampler_cfg(no_such_field=1)


def test_quaternions_and_reposing():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    np.testing.assert_allclose(grasps.matrix_to_quat_xyzw(grasps.quat_xyzw_to_matrix(q)), q, atol=1e-12)
    # (x, y, z, w): a quarter turn about z maps x to y.
    qz = np.array([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    np.testing.assert_allclose(grasps.quat_xyzw_to_matrix(qz) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    pos, quat = grasps.repose_grasps(np.array([[0.1, 0, 0]]), q[:1], np.array([1.0, 2.0, 3.0]), qz)
    np.testing.assert_allclose(pos, [[1.0, 2.1, 3.0]], atol=1e-12)
    expected = grasps.quat_xyzw_to_matrix(qz) @ grasps.quat_xyzw_to_matrix(q[0])
    np.testing.assert_allclose(grasps.quat_xyzw_to_matrix(quat[0]), expected, atol=1e-12)


def test_committed_banks_load_with_documented_shapes():
    ids = [s.ycb_id for s in load_manifest()]
    assert len(ids) == 43
    for object_id in ids:
        bank = grasps.load_grasp_bank(object_id)
        n = bank.count
        assert 1 <= n <= bank.k == 30
        assert bank.poses.shape == (n, 7) and bank.poses.dtype == np.float32
        assert bank.positions.shape == (n, 3) and bank.quaternions.shape == (n, 4) and bank.contacts.shape == (n, 2, 3)
        assert np.isfinite(bank.poses).all()
        assert (np.linalg.norm(bank.positions, axis=1) < 0.4).all(), "EE targets near the object"
        assert (bank.widths <= 0.080 + 1e-6).all() and (np.diff(bank.scores) <= 1e-6).all()
    poses, original, widths = grasps.stack_grasp_banks(ids)
    assert poses.shape == (43, 30, 7) and original.shape == (43, 30) and original[:, 0].all()
    assert widths.shape == (43, 30) and (widths > 0).all() and (widths <= 0.080 + 1e-6).all()
    with pytest.raises(FileNotFoundError, match="build_grasp_banks"):
        grasps.load_grasp_bank("no_such_object")


def test_committed_bank_is_reproducible():
    spec = importlib.util.spec_from_file_location("build_grasp_banks", REPO / "tools" / "build_grasp_banks.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    cfg = grasps.make_grasp_sampler_cfg()
    object_id = "062_dice"  # small and fast; the full check is `tools/build_grasp_banks.py --check`
    assert tool.compare_bank(object_id, grasps.build_object_grasps(object_id, cfg), cfg, grasps.GRASPS_DIR) == []
