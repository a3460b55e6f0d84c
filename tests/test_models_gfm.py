"""The Grasp Fusion Module and its pose conversions, against numpy references and the task's observation kernel."""

import math

import numpy as np
import pytest
import torch
import warp as wp

from dqwarp.grasps import load_grasp_bank, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from dqwarp.grasps import repose_grasps as repose_grasps_np
from dqwarp.kernels import dqbench as kb
from dqwarp.models.gfm import (
    GRASP_FEATURES,
    GraspFusion,
    grasp_pose6,
    matrix_to_rpy,
    pose6_from_pose7,
    quat_to_matrix,
    repose_grasps,
    rotation_vector,
    rpy_to_matrix,
)
from dqwarp.models.teacher import OBJECT_POSE, OBJECT_VELOCITY, TEACHER_STATE_DIM
from dqwarp.world import gathered_state

B, K = 5, 30


def _random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the task's EE-goal convention, numpy reference."""
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    o, z = np.ones_like(r), np.zeros_like(r)
    rx = np.stack(
        [np.stack([o, z, z], -1), np.stack([z, np.cos(r), -np.sin(r)], -1), np.stack([z, np.sin(r), np.cos(r)], -1)], -2
    )
    ry = np.stack(
        [np.stack([np.cos(p), z, np.sin(p)], -1), np.stack([z, o, z], -1), np.stack([-np.sin(p), z, np.cos(p)], -1)], -2
    )
    rz = np.stack(
        [np.stack([np.cos(y), -np.sin(y), z], -1), np.stack([np.sin(y), np.cos(y), z], -1), np.stack([z, z, o], -1)], -2
    )
    return rz @ ry @ rx


def _inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    feature, pose = torch.randn(B, 128, generator=g), torch.randn(B, 6, generator=g)
    grasps = torch.randn(B, K, 6, generator=g)
    valid = torch.rand(B, K, generator=g) > 0.3
    valid[:, 0] = True
    return feature, pose, grasps, valid


def _gfm_numpy(m: GraspFusion, feature, pose, grasps, valid, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The GFM written out in numpy from its weights."""
    w = {n: p.detach().double().numpy() for n, p in m.named_parameters()}
    f, x, g, v = (t.double().numpy() for t in (feature, pose, grasps, valid))
    q = np.concatenate([f, x], -1) @ w["query.weight"].T + w["query.bias"]
    k = g @ w["key.weight"].T + w["key.bias"]
    val = g @ w["value.weight"].T + w["value.bias"]
    logits = np.einsum("be,bke->bk", q, k) * scale
    logits = np.where(v > 0, logits, -np.inf)
    a = np.exp(logits - logits.max(-1, keepdims=True))
    a /= a.sum(-1, keepdims=True)
    return np.einsum("bk,bke->be", a, val) @ w["out.weight"].T + w["out.bias"], a


def test_gfm_shapes_and_parameter_count():
    m = GraspFusion()
    fused, weights = m(*_inputs())
    assert fused.shape == (B, 6) and weights.shape == (B, K)
    torch.testing.assert_close(weights.sum(-1), torch.ones(B))
    query = (128 + 6) * 64 + 64  # Linear(134 -> 64)
    key = value = 6 * 64 + 64  # Linear(6 -> 64), each
    out = 64 * 6 + 6  # Linear(64 -> 6)
    assert sum(p.numel() for p in m.parameters()) == query + key + value + out == 9926


@pytest.mark.parametrize("scaled", [False, True])
def test_gfm_against_numpy(scaled):
    torch.manual_seed(1)
    m = GraspFusion(scaled=scaled)
    inputs = _inputs(2)
    fused, weights = m(*inputs)
    ref_fused, ref_weights = _gfm_numpy(m, *inputs, scale=1 / 8 if scaled else 1.0)
    np.testing.assert_allclose(weights.detach().numpy(), ref_weights, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(fused.detach().numpy(), ref_fused, rtol=1e-4, atol=1e-5)


def test_gfm_is_invariant_to_the_order_of_the_candidates():
    torch.manual_seed(3)
    m = GraspFusion()
    feature, pose, grasps, valid = _inputs(4)
    fused, weights = m(feature, pose, grasps, valid)
    perm = torch.randperm(K)
    fused_p, weights_p = m(feature, pose, grasps[:, perm], valid[:, perm])
    torch.testing.assert_close(fused_p, fused, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(weights_p, weights[:, perm])


def test_masked_candidates_take_no_weight():
    torch.manual_seed(5)
    m = GraspFusion()
    feature, pose, grasps, valid = _inputs(6)
    fused, weights = m(feature, pose, grasps, valid)
    assert (weights[~valid] == 0).all() and (weights[valid] > 0).all()
    changed = torch.where(valid[..., None], grasps, 100.0 * torch.randn_like(grasps))
    fused_c, _ = m(feature, pose, changed, valid)
    torch.testing.assert_close(fused_c, fused)
    # a row without a valid candidate: zero weights, finite output (the output layer's bias)
    none = valid.clone()
    none[1] = False
    fused_n, weights_n = m(feature, pose, grasps, none)
    assert (weights_n[1] == 0).all() and torch.isfinite(fused_n).all()
    torch.testing.assert_close(fused_n[1], m.out.bias)


def test_rpy_round_trip_including_gimbal_lock():
    rng = np.random.default_rng(7)
    rot = quat_xyzw_to_matrix(_random_quats(rng, 200))
    # exactly top-down (pitch +pi/2) and bottom-up (-pi/2) frames with a rotation about the vertical
    for sign in (1.0, -1.0):
        rot = np.concatenate(
            [rot, _rpy_matrix(np.array([[0.3, sign * math.pi / 2, 0.0], [-2.0, sign * math.pi / 2, 1.1]]))]
        )
    rpy = matrix_to_rpy(torch.from_numpy(rot)).numpy()
    np.testing.assert_allclose(_rpy_matrix(rpy), rot, atol=1e-6)
    assert (np.abs(rpy[:, 1]) <= math.pi / 2 + 1e-12).all()


def test_pose6_of_quaternions_and_of_axes_agree():
    rng = np.random.default_rng(8)
    q = _random_quats(rng, 50)
    rot = quat_xyzw_to_matrix(q)
    np.testing.assert_allclose(quat_to_matrix(torch.from_numpy(q)).numpy(), rot, atol=1e-12)
    pos = rng.normal(size=(50, 3))
    pose6 = pose6_from_pose7(torch.from_numpy(np.concatenate([pos, q], 1))).numpy()
    feats = np.concatenate([pos, rot[:, :, 0], rot[:, :, 2], np.ones((50, 1)), np.full((50, 1), 0.04)], 1)
    g6, valid = grasp_pose6(torch.from_numpy(feats)[None])
    np.testing.assert_allclose(g6[0].numpy(), pose6, atol=1e-9)
    np.testing.assert_allclose(pose6[:, :3], pos)
    np.testing.assert_allclose(_rpy_matrix(pose6[:, 3:]), rot, atol=1e-9)
    assert valid.all()


def test_repose_against_numpy_reference():
    rng = np.random.default_rng(9)
    bank = load_grasp_bank("025_mug")
    random_bank = np.concatenate([rng.normal(scale=0.1, size=(K, 3)), _random_quats(rng, K)], 1)
    for grasps in (bank.poses.astype(np.float64), random_bank):
        obj_p, obj_q = rng.normal(size=3), _random_quats(rng, 1)[0]
        ref_p, ref_q = repose_grasps_np(grasps[:, :3], grasps[:, 3:], obj_p, obj_q)
        got = repose_grasps(torch.from_numpy(grasps), torch.from_numpy(np.concatenate([obj_p, obj_q]))).numpy()
        np.testing.assert_allclose(got[:, :3], ref_p, atol=1e-12)
        np.testing.assert_allclose(got[:, 3:], ref_q, atol=1e-9)
    # batched: (B, K, 7) grasps with (B, 7) poses
    poses = np.concatenate([rng.normal(size=(3, 3)), _random_quats(rng, 3)], 1)
    batch = repose_grasps(torch.from_numpy(np.stack([random_bank] * 3)), torch.from_numpy(poses)).numpy()
    for b in range(3):
        ref_p, _ = repose_grasps_np(random_bank[:, :3], random_bank[:, 3:], poses[b, :3], poses[b, 3:])
        np.testing.assert_allclose(batch[b, :, :3], ref_p, atol=1e-12)


def _launch_obs_kernel(rng: np.random.Generator, bank: np.ndarray, valid: np.ndarray):
    """The task's observation kernel on one synthetic world: returns (teacher, grasps, object pose and velocity in
    the robot frame by numpy)."""
    n, k, ndof = 1, bank.shape[0], 19
    yaw = 0.7
    root = np.array([[0.3, -0.2, 0.55, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]], np.float32)
    offset = np.array([0.3, 0.0, 0.1], np.float32)
    obj_q = _random_quats(rng, 1)
    obj = np.concatenate([[[1.4, 0.5, 0.6]], obj_q], 1).astype(np.float32)
    vel = rng.normal(size=6).astype(np.float32)
    f32 = lambda a: wp.array(np.asarray(a, np.float32), dtype=float)  # noqa: E731
    teacher = wp.zeros((n, kb.TEACHER_DIM), dtype=float)
    proprio = wp.zeros((n, kb.PROPRIO_DIM), dtype=float)
    grasps = wp.zeros((n, k, kb.GRASP_FEATURES), dtype=float)
    wp.launch(
        kb.compute_bench_obs_kernel,
        dim=n,
        inputs=[
            gathered_state(
                root_pose=f32(root),
                root_vel=f32(np.zeros((n, 6))),
                dof_pos=f32(np.zeros((n, ndof))),
                dof_vel=f32(np.zeros((n, ndof))),
                ee_pose=f32(root),
                platform_pose=f32(obj),
                object_pose=f32(obj),
            ),
            f32(np.zeros(ndof)),
            wp.array(np.arange(ndof, dtype=np.int32), dtype=int),
            wp.array(vel[None], dtype=wp.spatial_vector),
            0,
            1,
            wp.vec3(*offset),
            wp.zeros(n, dtype=wp.vec3),
            wp.zeros(n, dtype=wp.vec3),
            f32(np.zeros((n, 2))),
            wp.zeros((n, kb.N_FLAGS), dtype=wp.int32),
            f32(np.zeros((n, kb.N_HL_ACTIONS))),
            wp.array(bank[None].astype(np.float32), dtype=wp.transform),
            wp.array(valid[None].astype(np.float32), dtype=wp.float32),
            wp.array(np.full((n, k), 0.05, np.float32), dtype=wp.float32),
        ],
        outputs=[teacher, proprio, grasps],
        device="cpu",
    )
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    origin = root[0, :3] + rz @ offset
    obj_pos = rz.T @ (obj[0, :3] - origin)
    obj_quat = matrix_to_quat_xyzw(rz.T @ quat_xyzw_to_matrix(obj_q[0]))
    return teacher.numpy(), grasps.numpy(), obj_pos, obj_quat, np.concatenate([rz.T @ vel[:3], rz.T @ vel[3:]])


def test_layout_and_repose_match_the_task_kernel():
    """The teacher's column slices and the torch re-posing agree with what the task's kernel publishes."""
    assert TEACHER_STATE_DIM == kb.TEACHER_DIM and GRASP_FEATURES == kb.GRASP_FEATURES
    rng = np.random.default_rng(10)
    bank = load_grasp_bank("004_sugar_box").poses.astype(np.float64)[:K]
    valid = np.arange(len(bank)) % 4 != 3
    teacher, grasps, obj_pos, obj_quat, obj_vel = _launch_obs_kernel(rng, bank, valid)
    pose = teacher[0, OBJECT_POSE]
    np.testing.assert_allclose(pose[:3], obj_pos, atol=1e-5)
    np.testing.assert_allclose(pose[3:], obj_quat, atol=1e-5)
    np.testing.assert_allclose(teacher[0, OBJECT_VELOCITY], obj_vel, atol=1e-5)
    # torch re-posing of the object-frame bank with the published object pose = the published candidates
    reposed = repose_grasps(torch.from_numpy(bank), torch.from_numpy(pose.astype(np.float64))).numpy()
    rot = quat_xyzw_to_matrix(reposed[:, 3:])
    np.testing.assert_allclose(grasps[0, :, 0:3], reposed[:, :3], atol=1e-5)
    np.testing.assert_allclose(grasps[0, :, 3:6], rot[:, :, 0], atol=1e-5)
    np.testing.assert_allclose(grasps[0, :, 6:9], rot[:, :, 2], atol=1e-5)
    g6, mask = grasp_pose6(torch.from_numpy(grasps.astype(np.float64)))
    np.testing.assert_array_equal(mask[0].numpy(), valid)
    np.testing.assert_allclose(_rpy_matrix(g6[0, :, 3:].numpy()), rot, atol=1e-5)


def test_rotation_vector_inverts_the_exponential_up_to_a_half_turn():
    """Random axes and angles in [0, pi) (a third within 0.14 rad of pi, where the skew part vanishes): the rotation
    vector of exp(angle * axis) is angle * axis; rpy_to_matrix is the numpy reference's matrix."""
    rng = np.random.default_rng(4)
    n = 300
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, np.pi - 1e-3, n)
    angle[: n // 3] = rng.uniform(np.pi - 0.14, np.pi - 1e-3, n // 3)
    angle[-5:] = 0.0
    k = np.zeros((n, 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(0, 2, 1)
    rot = np.eye(3) + np.sin(angle)[:, None, None] * k + (1 - np.cos(angle))[:, None, None] * k @ k
    w = rotation_vector(torch.tensor(rot, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(w, axis * angle[:, None], atol=2e-3)
    rpy = rng.uniform(-3, 3, (n, 3))
    np.testing.assert_allclose(rpy_to_matrix(torch.tensor(rpy)).numpy(), _rpy_matrix(rpy), atol=1e-12)
