"""Tests of the depth + mask renderer (dqwarp.render, dqwarp.kernels.render) on the CPU.

* an independent reference: a float64 numpy ray caster (brute-force Moller-Trumbore over triangles: the object's
  real YCB render mesh, a box, tessellated sphere and capsule, the terrain grid) on a small synthetic scene;
* the fast path (object rays only, culled occluders) equals the full-frame render pixel for pixel on the policy
  image, also in the near scene with the gripper in front of the object and with an overflowing occluder list;
* the ring buffer returns the frames from 4, 5 and 6 updates earlier; reset fills the history; capture replays;
* golden images of a World (`DQWARP_UPDATE_GOLDENS=1` regenerates them and writes PNG previews);
* camera mounts follow the bodies; the CLI writes cameras.json and simulates the platform levels.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
import warp as wp

from dqwarp import render as rd
from dqwarp.objects import get_object, load_object_geometry

GOLDEN_DIR = Path(__file__).parent / "goldens" / "render"
UPDATE_GOLDENS = os.environ.get("DQWARP_UPDATE_GOLDENS", "0") == "1"
W, H, FOV_X = 96, 54, 69.0


# ------------------------------------------------------------------------------------------ synthetic scene
def _look_at(eye, target) -> np.ndarray:
    """Quaternion (x, y, z, w) of a USD camera at ``eye`` looking at ``target`` with world z up."""
    f = np.asarray(target, float) - np.asarray(eye, float)
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    m = np.stack([right, up, -f], axis=1)  # columns: camera x, y, z in the world
    return trimesh.transformations.quaternion_from_matrix(np.block([[m, np.zeros((3, 1))], [0, 0, 0, 1]]))[[1, 2, 3, 0]]


def _quat_matrix(q_xyzw) -> np.ndarray:
    x, y, z, w = q_xyzw
    return trimesh.transformations.quaternion_matrix([w, x, y, z])[:3, :3]


# per world: bodies 0 object, 1 box occluder, 2 camera; static sphere and capsule; terrain 1 x 1 m
CAMERAS = [((0.03, -0.45, 0.25), (0.0, 0.0, 0.15)), ((0.35, 0.25, 0.40), (0.0, 0.0, 0.14))]
OBJECT_POS = np.array([0.0, 0.0, 0.16])
BOX_POS, BOX_HALF = np.array([0.025, -0.22, 0.16]), np.array([0.008, 0.01, 0.05])
SPHERE_POS, SPHERE_R = np.array([-0.03, -0.20, 0.175]), 0.015
CAPSULE_POS, CAPSULE_RH = np.array([0.17, 0.12, 0.27]), (0.015, 0.04)


@pytest.fixture(scope="module")
def mug():
    return rd.object_mesh_arrays(load_object_geometry(get_object("025_mug")), "visual")


def _synthetic_scene(mug, num_worlds: int = 2, seed: int = 0) -> rd.RenderScene:
    v, f = mug
    rng = np.random.default_rng(seed)
    terrain = rng.uniform(0.0, 0.08, size=(num_worlds, 11, 11)).astype(np.float32)
    body_q = []
    prims = []
    views = []
    for w in range(num_worlds):
        b0 = 3 * w
        yaw = 0.4 * w
        body_q += [
            [*(OBJECT_POS + [0.01 * w, 0, 0]), 0, 0, math.sin(yaw / 2), math.cos(yaw / 2)],
            [*BOX_POS, 0, 0, 0, 1],
            [0, 0, 0, 0, 0, 0, 1],
        ]
        capsule_q = trimesh.transformations.quaternion_about_axis(0.7, [1, 0, 0])  # w, x, y, z
        prims += [
            (b0 + 1, [0, 0, 0, 0, 0, 0, 1], 7, BOX_HALF, float(np.linalg.norm(BOX_HALF)), rd.CLASS_PLATFORM),
            (-1, [*SPHERE_POS, 0, 0, 0, 1], 3, (SPHERE_R, 0, 0), SPHERE_R, rd.CLASS_ROBOT),
            (-1, [*CAPSULE_POS, *capsule_q[1:], capsule_q[0]], 4, (*CAPSULE_RH, 0), sum(CAPSULE_RH), rd.CLASS_ROBOT),
        ]
        for eye, target in CAMERAS:
            views.append((b0 + 2, [*eye, *_look_at(eye, target)]))
    dev = "cpu"
    mesh = wp.Mesh(points=wp.array(v, dtype=wp.vec3, device=dev), indices=wp.array(f.ravel(), dtype=wp.int32))
    c, r = rd.bounding_sphere(v)
    tan_x = math.tan(math.radians(FOV_X) / 2)
    cams = [
        rd.CameraSpec(
            view=name,
            prim="",
            body="camera",
            position=(0, 0, 0),
            quat_xyzw=(0, 0, 0, 1),
            width=W,
            height=H,
            fov_x_deg=FOV_X,
        )
        for name in ("base", "wrist")
    ]
    per_world = [3] * num_worlds
    return rd.RenderScene(
        num_worlds=num_worlds,
        body_q=wp.array(np.array(body_q, np.float32), dtype=wp.transform, device=dev),
        prim_start=wp.array(np.cumsum([0, *per_world]).astype(np.int32), dtype=wp.int32),
        prim_body=wp.array(np.array([p[0] for p in prims], np.int32), dtype=wp.int32),
        prim_local=wp.array(np.array([p[1] for p in prims], np.float32), dtype=wp.transform),
        prim_type=wp.array(np.array([p[2] for p in prims], np.int32), dtype=wp.int32),
        prim_size=wp.array(np.array([p[3] for p in prims], np.float32), dtype=wp.vec3),
        prim_radius=wp.array(np.array([p[4] for p in prims], np.float32) * 1.001, dtype=wp.float32),
        prim_class=wp.array(np.array([p[5] for p in prims], np.int32), dtype=wp.int32),
        ground_plane=False,
        terrain=wp.array(terrain, dtype=wp.float32),
        terrain_half=wp.vec3(0.5, 0.5, 0.08),
        object_body=wp.array(np.arange(num_worlds, dtype=np.int32) * 3, dtype=wp.int32),
        object_mesh=wp.array(np.full(num_worlds, mesh.id, np.uint64), dtype=wp.uint64),
        object_center=wp.array(np.tile(c, (num_worlds, 1)), dtype=wp.vec3),
        object_radius=wp.array(np.full(num_worlds, r, np.float32), dtype=wp.float32),
        meshes=[mesh],
        views_per_world=2,
        view_body=wp.array(np.array([vb for vb, _ in views], np.int32), dtype=wp.int32),
        view_mount=wp.array(np.array([m for _, m in views], np.float32), dtype=wp.transform),
        view_tan=wp.array(np.tile([tan_x, tan_x * H / W], (2 * num_worlds, 1)).astype(np.float32), dtype=wp.vec2),
        width=W,
        height=H,
        cameras=cams,
    )


# --------------------------------------------------------------------------------- independent reference
def _triangles(mug, scene: rd.RenderScene, world: int) -> list[tuple[np.ndarray, int]]:
    """Every surface of a synthetic world as groups of float64 triangles (T, 3, 3) with their class."""
    bq = scene.body_q.numpy()[3 * world]
    v, f = mug
    obj = (v.astype(np.float64) @ _quat_matrix(bq[3:]).T + bq[:3])[f]
    box = trimesh.creation.box(extents=2 * BOX_HALF)
    box.apply_translation(BOX_POS)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=SPHERE_R)
    sphere.apply_translation(SPHERE_POS)
    capsule = trimesh.creation.capsule(height=2 * CAPSULE_RH[1], radius=CAPSULE_RH[0], count=[32, 32])
    capsule.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1, 0, 0]))
    capsule.apply_translation(CAPSULE_POS)
    heights = scene.terrain.numpy()[world].astype(np.float64)
    n = heights.shape[0]
    xs = np.linspace(-0.5, 0.5, n)
    node = np.stack([*np.meshgrid(xs, xs, indexing="xy"), heights], axis=-1)  # [row (y), col (x)]
    p00, p10, p01, p11 = node[:-1, :-1], node[:-1, 1:], node[1:, :-1], node[1:, 1:]
    ter = np.concatenate(
        [np.stack([p00, p10, p11], -2).reshape(-1, 3, 3), np.stack([p00, p11, p01], -2).reshape(-1, 3, 3)]
    )
    return [
        (obj, rd.CLASS_OBJECT),
        (np.asarray(box.triangles), rd.CLASS_PLATFORM),
        (np.asarray(sphere.triangles), rd.CLASS_ROBOT),
        (np.asarray(capsule.triangles), rd.CLASS_ROBOT),
        (ter, rd.CLASS_GROUND),
    ]


def _nearest_hits(o: np.ndarray, d: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Ray parameter of the nearest two-sided triangle hit per ray (inf: none), Moller-Trumbore in float64."""
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    s = o - tris[:, 0]
    q = np.cross(s, e1)
    tq = np.einsum("tk,tk->t", e2, q)
    best = np.full(len(d), np.inf)
    for i in range(0, len(d), 128):
        dd = d[i : i + 128]
        p = np.cross(dd[:, None, :], e2[None])
        det = np.einsum("rtk,tk->rt", p, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            u = np.einsum("rtk,tk->rt", p, s) * inv
            v = (dd @ q.T) * inv
            t = tq[None] * inv
        ok = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        best[i : i + 128] = np.where(ok, t, np.inf).min(axis=1)
    return best


def _reference_render(groups, eye, q_xyzw, tan_x):
    """Float64 brute-force ray caster: perpendicular depth (H, W) [m] and class (H, W) of the nearest surface.

    Each triangle group is tested only for the rays that pass its bounding sphere.
    """
    tan_y = tan_x * H / W
    xs = ((np.arange(W) + 0.5) / W * 2 - 1) * tan_x
    ys = (1 - (np.arange(H) + 0.5) / H * 2) * tan_y
    gx, gy = np.meshgrid(xs, ys)
    d_cam = np.stack([gx, gy, -np.ones_like(gx)], -1).reshape(-1, 3)  # z = -1: ray parameter = perpendicular depth
    d = d_cam @ _quat_matrix(q_xyzw).T
    o = np.asarray(eye, float)
    best = np.full(len(d), np.inf)
    cls = np.zeros(len(d), int)
    for tris, c in groups:
        pts = tris.reshape(-1, 3)
        centre = 0.5 * (pts.min(0) + pts.max(0))
        radius = np.linalg.norm(pts - centre, axis=1).max() * 1.01
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        b = (centre - o) @ dn.T
        near = np.linalg.norm(centre - o) ** 2 - b**2 <= radius**2
        t = np.full(len(d), np.inf)
        t[near] = _nearest_hits(o, d[near], tris)
        closer = t < best
        best[closer] = t[closer]
        cls[closer] = c
    return np.where(np.isfinite(best), best, 0.0).reshape(H, W), cls.reshape(H, W)


def test_matches_independent_reference(mug):
    scene = _synthetic_scene(mug, num_worlds=2)
    r = rd.DepthMaskRenderer(scene)
    r.render_full()
    depth, label = r.depth.numpy(), r.label.numpy()
    tan_x = math.tan(math.radians(FOV_X) / 2)
    mounts = scene.view_mount.numpy()
    occluded_somewhere = False
    for w in range(2):
        groups = _triangles(mug, scene, w)
        for v in range(2):
            eye, q = mounts[2 * w + v, :3], mounts[2 * w + v, 3:]
            ref_depth, ref_cls = _reference_render(groups, eye, q, tan_x)
            ours = label[w, v] == rd.CLASS_OBJECT
            ref = ref_cls == rd.CLASS_OBJECT
            iou = (ours & ref).sum() / max((ours | ref).sum(), 1)
            assert ref.sum() > 40, "the object should be in view"
            assert iou >= 0.99, f"world {w} view {v}: mask IoU {iou:.4f}"
            both = ours & ref
            err = np.abs(depth[w, v][both] - ref_depth[both]).max()
            assert err <= 0.005, f"world {w} view {v}: object depth error {err * 1e3:.2f} mm"
            assert np.mean(label[w, v] == ref_cls) >= 0.99
            hit = (label[w, v] > 0) & (ref_cls > 0)
            assert np.mean(np.abs(depth[w, v][hit] - ref_depth[hit]) <= 0.005) >= 0.99
            # the occluders really hide part of the object in view 0 (box, sphere in front of the mug)
            alone = _reference_render(groups[:1], eye, q, tan_x)[1] == rd.CLASS_OBJECT
            occluded_somewhere |= bool((alone & ~ref).sum() > 20)
    assert occluded_somewhere, "the test scene should contain occlusion"


# ---------------------------------------------------------------------------------------- fast == full
def _move_object(scene: rd.RenderScene, k: int) -> None:
    bq = scene.body_q.numpy()
    for w in range(scene.num_worlds):
        bq[3 * w, 0] = 0.03 * math.sin(0.9 * k + w)
        bq[3 * w, 2] = OBJECT_POS[2] + 0.02 * math.cos(0.7 * k)
        bq[3 * w, 3:] = [0, 0, math.sin(0.2 * k), math.cos(0.2 * k)]
    scene.body_q.assign(bq)


def _newest(r: rd.DepthMaskRenderer) -> np.ndarray:
    """The newest stacked frame (N, 4, H, W) in the full-frame channel order (view * 2 + k)."""
    im = r.images.numpy()
    f = r.cfg.history_frames
    return np.concatenate([im[:, (v * f + f - 1) * 2 : (v * f + f) * 2] for v in range(r.views_per_world)], axis=1)


def test_fast_path_equals_full_frame(mug):
    scene = _synthetic_scene(mug)
    r = rd.DepthMaskRenderer(scene, rd.make_depth_mask_cfg(delay_frames=0))
    for k in range(4):
        _move_object(scene, k)
        r.update()
        r.render_full()
        np.testing.assert_array_equal(_newest(r), r.frame.numpy())
        assert r.frame.numpy()[:, 0].sum() > 100
        assert r.cast_pixels() < 0.5 * scene.num_worlds * 2 * W * H


def test_ring_buffer_delay_and_reset(mug):
    scene = _synthetic_scene(mug)
    cfg = rd.make_depth_mask_cfg(delay_frames=4)  # delay 4, 3 frames, stride 1
    assert cfg.ring_slots == 7
    r = rd.DepthMaskRenderer(scene, cfg)
    frames = []
    for k in range(10):
        _move_object(scene, k)
        r.render_full()
        frames.append(r.frame.numpy().copy())
        r.update()
        im = r.images.numpy()
        for j in range(3):
            age = 4 + (2 - j)
            want = frames[k - age] if k >= age else np.zeros_like(frames[0])
            for v in range(2):
                np.testing.assert_array_equal(im[:, (v * 3 + j) * 2 : (v * 3 + j) * 2 + 2], want[:, 2 * v : 2 * v + 2])
    assert not np.array_equal(frames[-1], frames[-5])
    # reset world 0: its whole history becomes the next frame; world 1 keeps its delay
    r.reset(wp.array([True, False], dtype=wp.bool))
    _move_object(scene, 10)
    r.render_full()
    frames.append(r.frame.numpy().copy())
    r.update()
    im = r.images.numpy()
    for j in range(3):
        for v in range(2):
            ch = (v * 3 + j) * 2
            np.testing.assert_array_equal(im[0, ch : ch + 2], frames[10][0, 2 * v : 2 * v + 2])
            np.testing.assert_array_equal(im[1, ch : ch + 2], frames[10 - 4 - (2 - j)][1, 2 * v : 2 * v + 2])


@pytest.mark.parametrize("delay", [0, 2])
def test_refill_renders_reset_worlds_now(mug, delay):
    """After ``reset`` + ``refill`` a reset world's every stacked frame is the current one at once; the other worlds
    keep their stacked frames; the next update goes on from the refilled history, with no frame counted twice."""
    scene = _synthetic_scene(mug)
    r = rd.DepthMaskRenderer(scene, rd.make_depth_mask_cfg(delay_frames=delay))
    frames = []
    for k in range(6):
        _move_object(scene, k)
        r.render_full()
        frames.append(r.frame.numpy().copy())
        r.update()
    before = r.images.numpy().copy()
    _move_object(scene, 6)  # the reset moves the object
    r.render_full()
    now = r.frame.numpy().copy()
    assert not np.array_equal(now[0], frames[5][0])
    r.reset(wp.array([True, False], dtype=wp.bool))
    r.refill()
    im = r.images.numpy()
    np.testing.assert_array_equal(im[1], before[1])
    for j in range(3):
        for v in range(2):
            ch = (v * 3 + j) * 2
            np.testing.assert_array_equal(im[0, ch : ch + 2], now[0, 2 * v : 2 * v + 2])
    # the next frame: world 0's history is [now, now, next] (delay 0) or all now (delay 2); world 1's is shifted
    _move_object(scene, 7)
    r.render_full()
    nxt = r.frame.numpy().copy()
    r.update()
    im = r.images.numpy()
    hist1 = frames + [nxt]  # world 1's frames by update: the refill added none
    hist0 = frames[:5] + [now, nxt]
    for j in range(3):
        age = delay + (2 - j)
        for v in range(2):
            ch = (v * 3 + j) * 2
            np.testing.assert_array_equal(im[1, ch : ch + 2], hist1[len(hist1) - 1 - age][1, 2 * v : 2 * v + 2])
            np.testing.assert_array_equal(im[0, ch : ch + 2], hist0[max(len(hist0) - 1 - age, 5)][0, 2 * v : 2 * v + 2])


def test_update_is_capturable(mug):
    scene_a, scene_b = _synthetic_scene(mug), _synthetic_scene(mug)
    eager = rd.DepthMaskRenderer(scene_a)
    captured = rd.DepthMaskRenderer(scene_b)
    eager.update()
    captured.update()  # warm-up: compiles; recording a CPU graph does not execute it
    with wp.ScopedCapture(device="cpu") as cap:
        captured.update()
    for k in range(8):
        _move_object(scene_a, k)
        _move_object(scene_b, k)
        eager.update()
        wp.capture_launch(cap.graph)
        np.testing.assert_array_equal(eager.images.numpy(), captured.images.numpy())
    assert captured.images.numpy().sum() > 0


@pytest.mark.parametrize("cuts", ["default", "inside the object"])
def test_depth_processing(mug, cuts):
    """Policy channels = mask and mask * (depth clipped at far, 0 at or below near, / far), as the original."""
    scene = _synthetic_scene(mug)
    near, far = 0.15, 3.0
    if cuts != "default":  # cuts at the 30 % and 70 % quantiles of the object's depths: both act
        probe = rd.DepthMaskRenderer(scene)
        probe.render_full()
        near, far = np.quantile(probe.depth.numpy()[probe.label.numpy() == rd.CLASS_OBJECT], [0.3, 0.7])
    r = rd.DepthMaskRenderer(scene, rd.make_depth_mask_cfg(near_cut_m=near, far_clip_m=far, delay_frames=0))
    r.render_full()
    depth, label, frame = r.depth.numpy(), r.label.numpy(), r.frame.numpy()
    for v in range(2):
        mask = label[:, v] == rd.CLASS_OBJECT
        want = np.where(mask & (depth[:, v] > near), np.minimum(depth[:, v], far) / far, 0.0)
        np.testing.assert_array_equal(frame[:, 2 * v], mask.astype(np.float32))
        np.testing.assert_allclose(frame[:, 2 * v + 1], want, rtol=1e-6)
    if cuts != "default":
        d = frame[:, 1::2][label == rd.CLASS_OBJECT]
        assert np.any(d == 0.0) and np.any(d == 1.0)


def test_config_validation():
    assert rd.make_depth_mask_cfg().ring_slots == 3
    assert rd.make_depth_mask_cfg(delay_frames=4).ring_slots == 7
    assert rd.make_depth_mask_cfg(delay_frames=4, history_stride=7).ring_slots == 19
    for bad in ({"object_geometry": "bogus"}, {"near_cut_m": 4.0}, {"delay_frames": -1}, {"history_frames": 0}):
        with pytest.raises(ValueError):
            rd.make_depth_mask_cfg(**bad)


# --------------------------------------------------------------------------------------- World scenes
@pytest.fixture(scope="module")
def world():
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.world import World, make_world_cfg

    # the goldens were rendered on an 8 x 8 m terrain (the default until 2026-12-16): its heights follow its size
    terrain = make_terrain_cfg(size_m=(8.0, 8.0))
    return World(
        make_world_cfg(num_worlds=2, objects=("025_mug", "055_baseball"), seed=3, capture=False, terrain=terrain)
    )


def _place_objects_near_gripper(world) -> None:
    """World 0: the object 0.10 m beyond the end effector (wrist view, gripper in front); world 1 untouched."""
    import torch

    ee = world.ee_pose[0].clone()
    x, y, z, w = ee[3:].tolist()
    forward = torch.tensor([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    world.body_q[0, world.object_body, :3] = ee[:3] + 0.10 * forward
    world.body_q[0, world.object_body, 3:] = torch.tensor([0.0, 0.0, 0.0, 1.0])


def test_world_cameras_follow_bodies(world):
    cams = rd.read_cameras()
    assert [c.view for c in cams] == ["base", "wrist"]
    assert [c.body for c in cams] == ["trunk", "link06"]
    assert all(abs(c.fov_x_deg - 69.0) < 1e-3 and (c.width, c.height) == (96, 54) for c in cams)
    np.testing.assert_allclose(cams[1].position, [0.0955, 0.22, -0.03175], atol=1e-6)
    r = rd.DepthMaskRenderer(world)
    r.render_full()
    bq = world.body_q.numpy()
    for w in range(2):
        for v, c in enumerate(cams):
            body = bq[w, world.body_index[c.body]]
            rb = _quat_matrix(body[3:])
            np.testing.assert_allclose(r.camera_pose.numpy()[w, v, :3], body[:3] + rb @ np.array(c.position), atol=1e-5)
            np.testing.assert_allclose(
                _quat_matrix(r.camera_pose.numpy()[w, v, 3:]), rb @ _quat_matrix(c.quat_xyzw), atol=1e-5
            )


def test_world_fast_equals_full_and_golden(world, tmp_path):
    _place_objects_near_gripper(world)
    r = rd.DepthMaskRenderer(world, rd.make_depth_mask_cfg(delay_frames=0))
    r.update()
    r.render_full()
    np.testing.assert_array_equal(_newest(r), r.frame.numpy())
    depth, label = r.depth.numpy(), r.label.numpy()
    assert (label[0, 1] == rd.CLASS_OBJECT).sum() > 200, "object in front of the gripper fills the wrist view"
    assert (label[0, 1] == rd.CLASS_ROBOT).sum() > 20, "the gripper jaws are in the wrist view"
    assert (label[1, 0] == rd.CLASS_OBJECT).sum() > 5, "the object on the platform is in the base view"
    assert (label[1, 0] == rd.CLASS_PLATFORM).sum() > 5
    golden = GOLDEN_DIR / "world_seed3.npz"
    if UPDATE_GOLDENS:
        GOLDEN_DIR.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(golden, depth=depth, label=label, images=r.images.numpy())
        for w in range(2):
            for v, c in enumerate(r.scene.cameras):
                rd.save_previews(depth[w, v], label[w, v] == rd.CLASS_OBJECT, GOLDEN_DIR / f"world{w}_{c.view}.png")
    ref = np.load(golden)
    np.testing.assert_allclose(depth, ref["depth"], atol=1e-4)
    assert np.mean(label == ref["label"]) >= 0.999
    np.testing.assert_allclose(r.images.numpy(), ref["images"], atol=1e-4)

    entries = rd.write_images(r, world, tmp_path, previews=False)
    data = json.loads((tmp_path / "cameras.json").read_text())
    assert data == entries and len(data) == 4
    e = data[1]
    assert (e["world"], e["view"], e["width"], e["height"]) == (0, "wrist", 96, 54)
    assert e["object"]["usd"] == f"assets_usd/objects/{world.objects[0].ycb_id}.usda"
    assert e["object"]["prim"] == "/Object/visual"
    np.testing.assert_array_equal(np.load(tmp_path / e["mask"]), (label[0, 1] == rd.CLASS_OBJECT).astype(np.uint8))
    np.testing.assert_allclose(np.load(tmp_path / e["depth"]), depth[0, 1])
    assert abs(np.linalg.norm(e["quaternion_wxyz"]) - 1.0) < 1e-5


def _place_object_behind_jaw(world, renderer: rd.DepthMaskRenderer) -> None:
    """World 0: the object 0.08 m beyond the gripper pixel nearest the wrist image's centre, on that pixel's ray
    (call after ``render_full``), so that the jaw hides part of it."""
    import torch

    label = renderer.label.numpy()[0, 1]
    ys, xs = np.nonzero(label == rd.CLASS_ROBOT)
    i = np.argmin((xs - W / 2) ** 2 + (ys - H / 2) ** 2)
    x, y = int(xs[i]), int(ys[i])
    tan_x, tan_y = renderer.scene.view_tan.numpy()[1]
    ray = np.array([((x + 0.5) / W - 0.5) * 2 * tan_x, -((y + 0.5) / H - 0.5) * 2 * tan_y, -1.0])  # depth 1
    pose = renderer.camera_pose.numpy()[0, 1]
    target = pose[:3] + _quat_matrix(pose[3:]) @ (ray * (renderer.depth.numpy()[0, 1, y, x] + 0.08))
    world.body_q[0, world.object_body, :3] = torch.tensor(target, dtype=torch.float32)
    world.body_q[0, world.object_body, 3:] = torch.tensor([0.0, 0.0, 0.0, 1.0])


def test_world_culled_fast_path_equals_full_frame_near(world):
    """Near scene with the gripper in front of the object in the wrist view: the fast path with its per-view culled
    occluder list, and with an overflowing list (every primitive tested), equals the full frame pixel for pixel."""
    import dataclasses

    saved = world.body_q.clone()
    try:
        _place_objects_near_gripper(world)
        r = rd.DepthMaskRenderer(world, rd.make_depth_mask_cfg(delay_frames=0))
        r.render_full()
        _place_object_behind_jaw(world, r)
        r.update()
        r.render_full()
        np.testing.assert_array_equal(_newest(r), r.frame.numpy())
        label = r.label.numpy()
        per_world = int(r.scene.prim_start.numpy()[1])
        count = r._occ_count.numpy()
        wrist = 1  # view 1 of world 0
        assert 0 < count[wrist] <= rd.OCCLUDER_LIST_MAX, "the wrist view's candidates fit the list"
        assert count[wrist] < per_world, "culling leaves primitives out"
        assert (label[0, 1] == rd.CLASS_OBJECT).sum() > 50
        # the arm really hides part of the object: the object alone shows more pixels in the wrist view
        alone = rd.DepthMaskRenderer(dataclasses.replace(r.scene, prim_start=wp.zeros_like(r.scene.prim_start)))
        alone.render_full()
        hidden = (alone.label.numpy()[0, 1] == rd.CLASS_OBJECT) & (label[0, 1] == rd.CLASS_ROBOT)
        assert hidden.sum() > 10, "the gripper should occlude the object in the wrist view"
        # an overflowing list (capacity 1) falls back to every primitive of the world: same image
        r1 = rd.DepthMaskRenderer(world, rd.make_depth_mask_cfg(delay_frames=0))
        r1._occ_list = wp.zeros((r1._occ_list.shape[0], 1), dtype=wp.int32)
        r1.update()
        assert r1._occ_count.numpy()[wrist] == 2
        np.testing.assert_array_equal(r1.images.numpy(), r.images.numpy())
    finally:
        world.body_q.copy_(saved)


def test_cli_rejects_unknown_levels(tmp_path, capsys):
    with pytest.raises(SystemExit):
        rd.main(["--level", "7", "--out", str(tmp_path)])
    assert "level 7 does not exist" in capsys.readouterr().err


def test_cli_level_moves_the_platform(tmp_path):
    """``--level 2`` simulates the moving platform: the object is rendered where it has ridden to."""
    assert rd.main(["--worlds", "1", "--level", "2", "--steps", "25", "--out", str(tmp_path), "--no-previews"]) == 0
    data = json.loads((tmp_path / "cameras.json").read_text())
    assert len(data) == 2 and np.load(tmp_path / data[0]["mask"]).sum() > 0
    assert abs(data[0]["object"]["position"][1]) > 0.02  # level 2 moves sideways at >= 0.15 m/s (after a ramp)
