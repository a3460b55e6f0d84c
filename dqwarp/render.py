"""Depth and object-mask images from the base and wrist cameras of every world (Warp ray casting).

Two cameras per world, read from the ``Camera`` prims of ``assets_usd/b1z1.usda`` (``/b1z1/trunk/base_camera``,
``/b1z1/link06/wrist_camera``: local pose on the body, focal length and aperture, resolution 96 x 54, hfov 69 deg),
follow their bodies: camera pose = ``body_q[body] * mount``. Each pixel casts one pinhole ray through its centre
against the world's robot primitives (boxes, capsules, spheres), the platform, the terrain (the per-world heightfield
of :class:`dqwarp.terrain.Terrain`, or the ground plane of flat worlds) and the object's triangle mesh, so every body
in front of the object occludes it.

Policy image (the original's processing, ANCHORS 1.7 / 3.6, DQ numbers): depth is the perpendicular distance to the
image plane [m], clipped at ``far_clip_m`` (3 m), set to 0 at or below ``near_cut_m`` (0.15 m) and divided by
``far_clip_m``; the mask is 1 where the object is the nearest surface; the policy gets the mask and mask * depth.
Frames pass through a ring buffer (a perception delay of ``delay_frames`` updates, 0 by default: the benchmark
task delays its frames within the high-level step instead) and three of them are stacked into
:attr:`DepthMaskRenderer.images`, shape (num_envs, 12, 54, 96), channel order::

    channel = (view * 3 + frame) * 2 + k     view: 0 base, 1 wrist;  frame: 0 oldest .. 2 newest;  k: 0 mask, 1 depth

Frame ``j`` is the one rendered ``delay_frames + (2 - j) * history_stride`` updates before the current one.

Two render paths:

* :meth:`DepthMaskRenderer.update` (the policy path, fast): projects the object's bounding sphere into each view and
  casts only the rays inside that rectangle; per view and frame, the primitives that can lie between the camera
  and that sphere are culled into a short list (at most :data:`OCCLUDER_LIST_MAX`, else all), and a ray that
  reaches the sphere tests those and the ground first, then the object's mesh unless an occluder is nearer than the
  sphere, then the terrain up to the object's hit (skipped when both ends lie above its maximum height).
  Everything outside is zero in the policy image, and the culling only leaves out surfaces that cannot lie before
  the object, so this equals the full-frame render pixel for pixel (tested). Only kernel launches: no host sync, no
  allocation, capturable.
* :meth:`DepthMaskRenderer.render_full`: every pixel, nearest hit with its class (:attr:`depth`, :attr:`label`),
  and the policy channels of that frame (:attr:`frame`); for inspection, tests and the CLI.

CLI::

    python -m dqwarp.render --worlds 2 --seed 0 --level 0 --out out/render

simulates a few control steps and writes, per world and view, raw depth (``.npy``, metres, 0 where nothing is hit),
the object mask (``.npy``), PNG previews and ``cameras.json`` (camera and object poses, USD camera convention).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from dqwarp.render_args import LEVELS, OBJECT_GEOMETRIES, checked_render_args

if __name__ == "__main__":  # python -m dqwarp.render: a bad argument is refused before Warp is imported
    checked_render_args(sys.argv[1:])

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from dqwarp import b1z1_constants as rc  # noqa: E402
from dqwarp.kernels import render as kr  # noqa: E402

__all__ = [
    "CAMERA_PRIMS",
    "LEVELS",
    "DepthMaskConfig",
    "DepthMaskRenderer",
    "RenderScene",
    "make_depth_mask_cfg",
    "read_cameras",
    "scene_from_world",
]

CAMERA_PRIMS = (("base", "/b1z1/trunk/base_camera"), ("wrist", "/b1z1/link06/wrist_camera"))
"""(view name, camera prim in the robot USD), in view order."""

CLASS_NONE, CLASS_ROBOT, CLASS_PLATFORM, CLASS_GROUND, CLASS_OBJECT = 0, 1, 2, 3, 4
"""Values of :attr:`DepthMaskRenderer.label`."""

OCCLUDER_LIST_MAX = 16
"""Candidate occluders kept per view by the fast path's per-frame culling (more: every primitive is tested)."""


@dataclass(frozen=True, kw_only=True)
class DepthMaskConfig:
    """Configuration of :class:`DepthMaskRenderer`. Units: m."""

    near_cut_m: float = 0.15
    """Depths at or below this are set to 0 in the policy image (the original's 0.15 m)."""
    far_clip_m: float = 3.0
    """Depths are clipped here and divided by it (DQ: 3 m; VBC used 2 m)."""
    delay_frames: int = 0
    """Perception delay in updates: the newest stacked frame is the one rendered this many updates earlier. The
    benchmark task renders once per high-level step, a few low-level steps before its end
    (:attr:`dqwarp.tasks.dqbench.DQBenchConfig.image_delay_steps`, the original's 60-80 ms), and keeps 0 here."""
    history_frames: int = 3
    """Frames stacked per view."""
    history_stride: int = 1
    """Updates between two stacked frames."""
    object_geometry: str = "visual"
    """``"visual"``: the object's render mesh (``/Object/visual``, at most 2000 triangles); ``"collision"``: its
    convex collision parts (what the Newton model holds, as Newton's ``SensorCamera`` sees it)."""
    max_distance_m: float = 100.0
    """Rays end here; raw depth is 0 beyond."""

    def __post_init__(self):
        if not 0.0 <= self.near_cut_m < self.far_clip_m:
            raise ValueError(f"need 0 <= near_cut_m < far_clip_m, got {self.near_cut_m}, {self.far_clip_m}")
        if self.delay_frames < 0 or self.history_frames < 1 or self.history_stride < 1:
            raise ValueError(
                "need delay_frames >= 0, history_frames >= 1, history_stride >= 1, got "
                f"{self.delay_frames}, {self.history_frames}, {self.history_stride}"
            )
        if self.object_geometry not in OBJECT_GEOMETRIES:
            raise ValueError(f"object_geometry must be one of {tuple(OBJECT_GEOMETRIES)}, got {self.object_geometry!r}")
        if not self.max_distance_m > self.far_clip_m:
            raise ValueError(f"max_distance_m must exceed far_clip_m, got {self.max_distance_m}")

    @property
    def ring_slots(self) -> int:
        """Frames the ring buffer keeps: ``delay_frames + (history_frames - 1) * history_stride + 1``."""
        return self.delay_frames + (self.history_frames - 1) * self.history_stride + 1


def make_depth_mask_cfg(**overrides) -> DepthMaskConfig:
    """The default renderer configuration (DQ's processing, no delay in updates, 3 frames), with validated
    overrides."""
    return dataclasses.replace(DepthMaskConfig(), **overrides)


@dataclass(frozen=True, kw_only=True)
class CameraSpec:
    """One camera of the robot USD.

    Attributes:
        view: ``"base"`` or ``"wrist"``.
        prim: camera prim path.
        body: name of the body the camera is mounted on.
        position: mount translation in the body frame (3,) [m].
        quat_xyzw: mount rotation (x, y, z, w), USD camera frame (-Z forward, +Y up) in the body frame.
        width: image width [px].
        height: image height [px].
        fov_x_deg: horizontal field of view [deg].
    """

    view: str
    prim: str
    body: str
    position: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]
    width: int
    height: int
    fov_x_deg: float


def read_cameras(usd_path: str | Path = rc.ROBOT_USD) -> list[CameraSpec]:
    """Read the base and wrist cameras (:data:`CAMERA_PRIMS`) from the robot USD.

    Raises:
        ValueError: if a camera prim is missing, is not a camera, or the two resolutions differ.
    """
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(usd_path))
    cams = []
    for view, path in CAMERA_PRIMS:
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsA(UsdGeom.Camera):
            raise ValueError(f"{usd_path}: no camera prim {path}")
        cam = UsdGeom.Camera(prim)
        xf = cam.GetLocalTransformation()  # Gf.Matrix4d, row-vector convention: p' = p * M
        t = xf.ExtractTranslation()
        q = xf.ExtractRotationQuat().GetNormalized()
        res = prim.GetAttribute("dqwarp:resolution").Get()
        focal = cam.GetFocalLengthAttr().Get()
        aperture = cam.GetHorizontalApertureAttr().Get()
        cams.append(
            CameraSpec(
                view=view,
                prim=path,
                body=prim.GetParent().GetName(),
                position=(float(t[0]), float(t[1]), float(t[2])),
                quat_xyzw=(*(float(c) for c in q.GetImaginary()), float(q.GetReal())),
                width=int(res[0]),
                height=int(res[1]),
                fov_x_deg=math.degrees(2.0 * math.atan(0.5 * aperture / focal)),
            )
        )
    if len({(c.width, c.height) for c in cams}) != 1:
        raise ValueError(f"{usd_path}: cameras have different resolutions")
    return cams


@dataclass(kw_only=True)
class RenderScene:
    """What the ray caster sees, for N worlds with ``views_per_world`` cameras each (device arrays).

    Bodies are indexed globally (rows of ``body_q``). Primitives are grouped by world: those of world ``w`` are
    ``[prim_start[w], prim_start[w + 1])``.

    Attributes:
        num_worlds: N.
        body_q: body poses, (num_bodies,) transform; read at every update (bind the simulation state's array).
        prim_start: (N + 1,) int32 offsets of each world's primitives.
        prim_body: (P,) int32 body of each primitive (-1: static, ``prim_local`` is its world pose).
        prim_local: (P,) transform, primitive pose in its body frame.
        prim_type: (P,) int32 Newton ``GeoType`` (SPHERE, CAPSULE along local z, BOX).
        prim_size: (P,) vec3: sphere (radius, 0, 0), capsule (radius, half height, 0), box half extents [m].
        prim_radius: (P,) float32 bounding-sphere radius about the primitive's origin [m].
        prim_class: (P,) int32 label class (robot, platform).
        ground_plane: whether a z = 0 ground plane is in every world.
        terrain: (N, nrow, ncol) float32 node heights [m] of each world's heightfield (rows along y), or a dummy
            (1, 2, 2) array when there is none.
        terrain_half: (half_x, half_y, max_height) [m] of the heightfield; (0, 0, 0) when there is none.
        object_body: (N,) int32 object body of each world.
        object_mesh: (N,) uint64 ``wp.Mesh`` id of each world's object (vertices in the object body frame).
        object_center: (N,) vec3 bounding-sphere centre in the object frame [m].
        object_radius: (N,) float32 bounding-sphere radius [m].
        meshes: the ``wp.Mesh`` objects (kept alive here).
        views_per_world: cameras per world.
        view_body: (N * views_per_world,) int32 body of each camera (view ``v`` belongs to world ``v // views``).
        view_mount: (N * views_per_world,) transform, camera pose in its body frame (USD camera frame).
        view_tan: (N * views_per_world,) vec2 (tan(hfov / 2), tan(vfov / 2)).
        width: image width [px].
        height: image height [px].
        cameras: the camera specs, one per view of a world.
    """

    num_worlds: int
    body_q: wp.array
    prim_start: wp.array
    prim_body: wp.array
    prim_local: wp.array
    prim_type: wp.array
    prim_size: wp.array
    prim_radius: wp.array
    prim_class: wp.array
    ground_plane: bool
    terrain: wp.array
    terrain_half: wp.vec3
    object_body: wp.array
    object_mesh: wp.array
    object_center: wp.array
    object_radius: wp.array
    meshes: list
    views_per_world: int
    view_body: wp.array
    view_mount: wp.array
    view_tan: wp.array
    width: int
    height: int
    cameras: list[CameraSpec]

    @property
    def device(self):
        """Warp device of the scene's arrays."""
        return self.body_q.device


def object_mesh_arrays(geometry, object_geometry: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float32 [m] and triangles (F, 3) int32 of an object's rendered geometry.

    Args:
        geometry: :class:`dqwarp.objects.ObjectGeometry`.
        object_geometry: ``"visual"`` (render mesh) or ``"collision"`` (convex parts merged into one mesh).
    """
    if object_geometry == "visual":
        return np.asarray(geometry.render_vertices, np.float32), np.asarray(geometry.render_faces, np.int32)
    verts, faces, base = [], [], 0
    for v, f in geometry.collision_parts:
        verts.append(v)
        faces.append(f + base)
        base += len(v)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int32)


def bounding_sphere(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (3,) and radius of a sphere around all vertices (box centre, farthest vertex) [m]."""
    centre = 0.5 * (vertices.min(0) + vertices.max(0))
    return centre.astype(np.float32), float(np.linalg.norm(vertices - centre, axis=1).max()) * 1.0001 + 1e-5


def scene_from_world(world, object_geometry: str = "visual", cameras: list[CameraSpec] | None = None) -> RenderScene:
    """Build the render scene of a :class:`dqwarp.world.World` (host reads of the model, once).

    Robot shapes become primitives of class robot, the platform box class platform; the object body's shapes are
    replaced by its mesh (``object_geometry``); the heightfield comes from ``world.terrain.heights`` (resampled
    in place, so the renderer always sees the current terrain); a ground plane renders as z = 0.

    Raises:
        ValueError: for shapes the ray caster does not support (anything but sphere, capsule, box on bodies, one
            heightfield per world, a ground plane at z = 0), or a world without objects.
    """
    import newton

    if world.object_body < 0:
        raise ValueError("the renderer needs a World with objects (with_objects=True): the mask is of the object")
    from dqwarp.objects import load_object_geometry

    model = world.model
    dev = model.device
    n = world.num_worlds
    bpw = world.bodies_per_world
    stype = model.shape_type.numpy()
    sbody = model.shape_body.numpy()
    sworld = model.shape_world.numpy()
    sxf = model.shape_transform.numpy()
    sscale = model.shape_scale.numpy()
    prims = [[] for _ in range(n)]
    ground = False
    has_hfield = False
    supported = {int(newton.GeoType.SPHERE), int(newton.GeoType.CAPSULE), int(newton.GeoType.BOX)}
    for s in range(model.shape_count):
        t, b, w = int(stype[s]), int(sbody[s]), int(sworld[s])
        if t == int(newton.GeoType.PLANE):
            if not np.allclose(sxf[s], [0, 0, 0, 0, 0, 0, 1], atol=1e-6):
                raise ValueError(f"shape {s}: only a ground plane at z = 0 is supported")
            ground = True
            continue
        if t == int(newton.GeoType.HFIELD):
            has_hfield = True
            continue
        local = b % bpw if b >= 0 else -1
        if local == world.object_body:
            continue
        if t not in supported:
            raise ValueError(f"shape {s} ({model.shape_label[s]}): type {newton.GeoType(t).name} is not rendered")
        sc = sscale[s]
        if t == int(newton.GeoType.SPHERE):
            size, radius = (sc[0], 0.0, 0.0), sc[0]
        elif t == int(newton.GeoType.CAPSULE):
            size, radius = (sc[0], sc[1], 0.0), sc[0] + sc[1]
        else:
            size, radius = tuple(sc), float(np.linalg.norm(sc))
        cls = CLASS_PLATFORM if local == world.platform_body else CLASS_ROBOT
        if w < 0:
            raise ValueError(f"shape {s} ({model.shape_label[s]}): only the ground plane may be global")
        prims[w].append((b, sxf[s], t, size, radius * 1.0001 + 1e-5, cls))
    if has_hfield and world.terrain is None:
        raise ValueError("the model has heightfields but the World has no Terrain owner")
    flat = [p for world_prims in prims for p in world_prims]
    start = np.cumsum([0] + [len(p) for p in prims]).astype(np.int32)

    cams = cameras if cameras is not None else read_cameras()
    geos, meshes, mesh_of = {}, [], {}
    centres, radii, ids = [], [], []
    for spec in world.objects:
        if spec.ycb_id not in mesh_of:
            v, f = object_mesh_arrays(load_object_geometry(spec), object_geometry)
            mesh = wp.Mesh(
                points=wp.array(v, dtype=wp.vec3, device=dev), indices=wp.array(f.ravel(), dtype=wp.int32, device=dev)
            )
            meshes.append(mesh)
            mesh_of[spec.ycb_id] = mesh
            geos[spec.ycb_id] = bounding_sphere(v)
        c, r = geos[spec.ycb_id]
        centres.append(c)
        radii.append(r)
        ids.append(mesh_of[spec.ycb_id].id)

    views = len(cams)
    view_body = np.array([w * bpw + world.body_index[c.body] for w in range(n) for c in cams], np.int32)
    view_mount = np.array([[*c.position, *c.quat_xyzw] for _ in range(n) for c in cams], np.float32)
    view_tan = np.array(
        [
            [math.tan(math.radians(c.fov_x_deg) / 2), math.tan(math.radians(c.fov_x_deg) / 2) * c.height / c.width]
            for _ in range(n)
            for c in cams
        ],
        np.float32,
    )
    if world.terrain is not None:
        hx, hy = world.terrain.half_extent_m
        terrain, half = world.terrain.heights, wp.vec3(hx, hy, world.terrain.cfg.max_height_m)
    else:
        terrain, half = wp.zeros((1, 2, 2), dtype=wp.float32, device=dev), wp.vec3(0.0, 0.0, 0.0)
    return RenderScene(
        num_worlds=n,
        body_q=world.state_0.body_q,
        prim_start=wp.array(start, dtype=wp.int32, device=dev),
        prim_body=wp.array(np.array([p[0] for p in flat], np.int32), dtype=wp.int32, device=dev),
        prim_local=wp.array(np.array([p[1] for p in flat], np.float32).reshape(-1, 7), dtype=wp.transform, device=dev),
        prim_type=wp.array(np.array([p[2] for p in flat], np.int32), dtype=wp.int32, device=dev),
        prim_size=wp.array(np.array([p[3] for p in flat], np.float32).reshape(-1, 3), dtype=wp.vec3, device=dev),
        prim_radius=wp.array(np.array([p[4] for p in flat], np.float32), dtype=wp.float32, device=dev),
        prim_class=wp.array(np.array([p[5] for p in flat], np.int32), dtype=wp.int32, device=dev),
        ground_plane=ground,
        terrain=terrain,
        terrain_half=half,
        object_body=wp.array(np.arange(n, dtype=np.int32) * bpw + world.object_body, dtype=wp.int32, device=dev),
        object_mesh=wp.array(np.array(ids, np.uint64), dtype=wp.uint64, device=dev),
        object_center=wp.array(np.array(centres, np.float32), dtype=wp.vec3, device=dev),
        object_radius=wp.array(np.array(radii, np.float32), dtype=wp.float32, device=dev),
        meshes=meshes,
        views_per_world=views,
        view_body=wp.array(view_body, dtype=wp.int32, device=dev),
        view_mount=wp.array(view_mount, dtype=wp.transform, device=dev),
        view_tan=wp.array(view_tan, dtype=wp.vec2, device=dev),
        width=cams[0].width,
        height=cams[0].height,
        cameras=list(cams),
    )


def _struct(cls, **fields):
    """An instance of the ``@wp.struct`` ``cls`` with the given fields (arrays are referenced, not copied)."""
    value = cls()
    for name, field_value in fields.items():
        setattr(value, name, field_value)
    return value


class DepthMaskRenderer:
    """Owner of the camera images of N worlds: allocates everything here, launches kernels in :meth:`update`.

    Args:
        scene: a :class:`dqwarp.world.World` (its scene is built with :func:`scene_from_world`) or a
            :class:`RenderScene`.
        cfg: configuration; default :func:`make_depth_mask_cfg`.

    Torch views (zero-copy, made once; N worlds, H x W = 54 x 96, views 0 base / 1 wrist):

    * ``images`` (N, 2 * F * 2, H, W) float32: the policy image, channel ``(view * F + frame) * 2 + k`` (k = 0 mask,
      1 mask * normalized depth; frame 0 oldest), F = ``history_frames``; written by :meth:`update`.
    * ``depth`` (N, 2, H, W) float32: raw perpendicular depth [m], 0 where nothing is hit; by :meth:`render_full`.
    * ``label`` (N, 2, H, W) int32: class of the nearest surface (``CLASS_*``); by :meth:`render_full`.
    * ``frame`` (N, 4, H, W) float32: the policy channels of the full-frame render, channel ``view * 2 + k``.
    * ``camera_pose`` (N, 2, 7): camera position [m] and quaternion (x, y, z, w) in the world frame, USD camera
      convention (-Z forward, +Y up); by either path.
    """

    def __init__(self, scene, cfg: DepthMaskConfig | None = None):
        self.cfg = cfg = cfg if cfg is not None else make_depth_mask_cfg()
        if not isinstance(scene, RenderScene):
            scene = scene_from_world(scene, cfg.object_geometry)
        self.scene = sc = scene
        self.device = dev = sc.device
        n, views, h, w = sc.num_worlds, sc.views_per_world, sc.height, sc.width
        self.num_worlds, self.views_per_world, self.height, self.width = n, views, h, w
        nv = n * views
        slots = cfg.ring_slots
        frames = cfg.history_frames
        self._prim_pose = wp.zeros(max(sc.prim_body.shape[0], 1), dtype=wp.transform, device=dev)
        self._camera_pose = wp.zeros(nv, dtype=wp.transform, device=dev)
        self._view_rect = wp.zeros(nv, dtype=wp.vec4i, device=dev)
        self._occ_count = wp.zeros(nv, dtype=wp.int32, device=dev)
        self._occ_list = wp.zeros((nv, OCCLUDER_LIST_MAX), dtype=wp.int32, device=dev)
        self._ring = wp.zeros((slots * nv * 2, h, w), dtype=wp.float32, device=dev)
        self._ring_rect = wp.zeros(slots * nv, dtype=wp.vec4i, device=dev)
        self._images = wp.zeros((n, views * frames * 2, h, w), dtype=wp.float32, device=dev)
        self._images_rect = wp.zeros(nv * frames, dtype=wp.vec4i, device=dev)
        self._counter = wp.zeros(1, dtype=wp.int32, device=dev)
        self._fill = wp.zeros(n, dtype=wp.int32, device=dev)
        self._depth = wp.zeros((nv, h, w), dtype=wp.float32, device=dev)
        self._label = wp.zeros((nv, h, w), dtype=wp.int32, device=dev)
        self._frame = wp.zeros((n, views * 2, h, w), dtype=wp.float32, device=dev)
        # what the casting kernels read, grouped once: the scene's arrays and the poses computed above
        self._cams = _struct(kr.Cameras, pose=self._camera_pose, tan=sc.view_tan, views_per_world=views)
        self._occ = _struct(
            kr.Occluders,
            prim_start=sc.prim_start,
            prim_pose=self._prim_pose,
            prim_type=sc.prim_type,
            prim_size=sc.prim_size,
            prim_radius=sc.prim_radius,
            prim_class=sc.prim_class,
            ground_plane=int(sc.ground_plane),
            terrain=sc.terrain,
            terrain_half=sc.terrain_half,
        )
        self._obj = _struct(
            kr.TargetObject,
            body_q=sc.body_q,
            body=sc.object_body,
            mesh=sc.object_mesh,
            center=sc.object_center,
            radius=sc.object_radius,
        )

        self.images = wp.to_torch(self._images)
        self.depth = wp.to_torch(self._depth).view(n, views, h, w)
        self.label = wp.to_torch(self._label).view(n, views, h, w)
        self.frame = wp.to_torch(self._frame)
        self.camera_pose = wp.to_torch(self._camera_pose).view(n, views, 7)
        self.view_rect = wp.to_torch(self._view_rect).view(n, views, 4)
        """Rectangle (x0, y0, x1, y1), ends exclusive, of the pixels the last :meth:`update` cast per view
        (N, views, 4) int32."""

    # ------------------------------------------------------------------ shared stages
    def _poses(self) -> None:
        sc = self.scene
        if sc.prim_body.shape[0] > 0:
            wp.launch(
                kr.compute_prim_poses_kernel,
                dim=sc.prim_body.shape[0],
                inputs=[sc.body_q, sc.prim_body, sc.prim_local],
                outputs=[self._prim_pose],
                device=self.device,
            )
        wp.launch(
            kr.compute_camera_poses_kernel,
            dim=self._camera_pose.shape[0],
            inputs=[sc.body_q, sc.view_body, sc.view_mount],
            outputs=[self._camera_pose],
            device=self.device,
        )

    # ------------------------------------------------------------------ policy path
    def update(self) -> None:
        """Render the current frame (object rays only) into the ring buffer and restack :attr:`images`.

        Reads ``scene.body_q``; launches kernels only (no allocation, no host sync), so it can be captured.
        """
        self._render(fill_only=False)

    def refill(self) -> None:
        """Re-render now, into the newest slot, the worlds flagged by :meth:`reset` (their whole history becomes
        the current frame, as their next :meth:`update` would make it) and restack :attr:`images`; the other worlds
        keep their frames and no update is counted. For an owner that renders in the middle of its step and resets
        worlds at its end: their first observation then shows the new episode. Kernels only, as :meth:`update`.
        """
        wp.launch(
            kr.rewind_counter_kernel, dim=1, inputs=[self.cfg.ring_slots], outputs=[self._counter], device=self.device
        )
        self._render(fill_only=True)

    def _render(self, fill_only: bool) -> None:
        cfg, dev = self.cfg, self.device
        nv, slots = self._camera_pose.shape[0], cfg.ring_slots
        n, views, frames = self.num_worlds, self.views_per_world, cfg.history_frames
        self._poses()
        wp.launch(
            kr.project_object_bounds_kernel,
            dim=nv,
            inputs=[self._cams, self._obj, self.width, self.height],
            outputs=[self._view_rect],
            device=dev,
        )
        wp.launch(
            kr.cull_occluders_kernel,
            dim=nv,
            inputs=[self._cams, self._obj, self._occ],
            outputs=[self._occ_count, self._occ_list],
            device=dev,
        )
        wp.launch(
            kr.render_object_rows_kernel,
            dim=(nv, self.height),
            inputs=[
                self._cams,
                self._occ,
                self._obj,
                cfg.max_distance_m,
                cfg.near_cut_m,
                cfg.far_clip_m,
                self._view_rect,
                self._occ_count,
                self._occ_list,
                self._counter,
                slots,
                self._fill,
                int(fill_only),
            ],
            outputs=[self._ring, self._ring_rect],
            device=dev,
        )
        wp.launch(
            kr.commit_ring_rect_kernel,
            dim=nv,
            inputs=[self._view_rect, self._counter, slots, self._fill, int(fill_only), views],
            outputs=[self._ring_rect],
            device=dev,
        )
        if slots > 1:
            wp.launch(
                kr.fill_ring_rows_kernel,
                dim=(n, views, slots, self.height),
                inputs=[self._fill, views, self._counter, slots],
                outputs=[self._ring, self._ring_rect],
                device=dev,
            )
        wp.launch(
            kr.commit_fill_kernel,
            dim=n,
            inputs=[views, self._counter, slots],
            outputs=[self._fill, self._ring_rect],
            device=dev,
        )
        wp.launch(
            kr.gather_history_rows_kernel,
            dim=(n, views, frames, self.height),
            inputs=[self._ring, self._ring_rect, self._counter, slots, views, cfg.delay_frames, cfg.history_stride],
            outputs=[self._images, self._images_rect],
            device=dev,
        )
        wp.launch(
            kr.commit_history_rect_kernel,
            dim=(n, views, frames),
            inputs=[self._ring_rect, self._counter, slots, views, frames, cfg.delay_frames, cfg.history_stride],
            outputs=[self._images_rect],
            device=dev,
        )
        wp.launch(kr.advance_counter_kernel, dim=1, outputs=[self._counter], device=dev)

    def reset(self, mask: wp.array) -> None:
        """Worlds selected by ``mask`` (N,) ``wp.bool`` forget their history: the next :meth:`update` writes its
        frame into every slot of their ring buffer, so their stacked frames all show that frame. Kernels only."""
        wp.launch(kr.set_fill_kernel, dim=self.num_worlds, inputs=[mask], outputs=[self._fill], device=self.device)

    # ------------------------------------------------------------------ full frame
    def render_full(self) -> None:
        """Render every pixel of every view: :attr:`depth`, :attr:`label`, :attr:`frame`, :attr:`camera_pose`."""
        cfg, dev = self.cfg, self.device
        nv = self._camera_pose.shape[0]
        self._poses()
        wp.launch(
            kr.render_full_kernel,
            dim=(nv, self.height, self.width),
            inputs=[self._cams, self._occ, self._obj, cfg.max_distance_m],
            outputs=[self._depth, self._label],
            device=dev,
        )
        wp.launch(
            kr.policy_from_full_kernel,
            dim=(nv, self.height, self.width),
            inputs=[self._depth, self._label, self.views_per_world, cfg.near_cut_m, cfg.far_clip_m],
            outputs=[self._frame],
            device=dev,
        )

    def cast_pixels(self) -> int:
        """Pixels the last :meth:`update` cast rays for (host read; for benchmarks, not for the step)."""
        r = self._view_rect.numpy()
        return int(np.sum(np.maximum(r[:, 2] - r[:, 0], 0) * np.maximum(r[:, 3] - r[:, 1], 0)))


# ---------------------------------------------------------------------------------------------------------- CLI
def save_previews(depth: np.ndarray, mask: np.ndarray, path: Path, title: str = "") -> None:
    """Write one PNG of a view: raw depth (0 = nothing hit, black) beside the object mask over it.

    Args:
        depth: (H, W) [m].
        mask: (H, W) 0/1.
        path: output PNG.
        title: figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(7.2, 2.3), dpi=110)
    vmax = float(np.percentile(depth[depth > 0], 99)) if np.any(depth > 0) else 1.0
    shown = np.ma.masked_where(depth <= 0, depth)
    cmap = plt.get_cmap("viridis").copy()
    cmap.set_bad("black")
    im = axes[0].imshow(shown, cmap=cmap, vmin=0.0, vmax=vmax, interpolation="nearest")
    fig.colorbar(im, ax=axes[0], fraction=0.03, pad=0.02, label="depth [m]")
    axes[0].set_title("depth", fontsize=8)
    axes[1].imshow(shown, cmap="gray", vmin=0.0, vmax=vmax, interpolation="nearest")
    axes[1].imshow(np.ma.masked_where(mask < 0.5, mask), cmap="autumn", alpha=0.8, interpolation="nearest")
    axes[1].set_title(f"object mask ({int(mask.sum())} px)", fontsize=8)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _quat_wxyz(q_xyzw) -> list[float]:
    return [float(q_xyzw[3]), float(q_xyzw[0]), float(q_xyzw[1]), float(q_xyzw[2])]


def write_images(
    renderer: DepthMaskRenderer, world, out: Path, *, previews: bool = True, progress: bool = False
) -> list[dict]:
    """Render the full frame and write raw depth, masks, previews and ``cameras.json`` into ``out``.

    Args:
        renderer: the renderer of ``world``.
        world: the worlds rendered.
        out: output folder (created).
        previews: also write a PNG preview per image.
        progress: show a progress bar over the worlds (the previews take most of the time).

    Returns:
        The entries of ``cameras.json``.
    """
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    renderer.render_full()
    depth = renderer.depth.cpu().numpy()
    label = renderer.label.cpu().numpy()
    cam_pose = renderer.camera_pose.cpu().numpy()
    obj_pose = world.object_pose.cpu().numpy()
    prim = OBJECT_GEOMETRIES[renderer.cfg.object_geometry]
    entries = []
    for w in tqdm(range(renderer.num_worlds), desc="images", unit="world", disable=not progress):
        spec = world.objects[w]
        for v, cam in enumerate(renderer.scene.cameras):
            stem = f"world{w:03d}_{cam.view}"
            mask = (label[w, v] == CLASS_OBJECT).astype(np.uint8)
            np.save(out / f"{stem}_depth.npy", depth[w, v])
            np.save(out / f"{stem}_mask.npy", mask)
            if previews:
                save_previews(depth[w, v], mask, out / f"{stem}.png", f"world {w}, {cam.view} camera, {spec.ycb_id}")
            entries.append(
                {
                    "world": w,
                    "view": cam.view,
                    "depth": f"{stem}_depth.npy",
                    "mask": f"{stem}_mask.npy",
                    "width": renderer.width,
                    "height": renderer.height,
                    "fov_x_deg": cam.fov_x_deg,
                    "position": [float(x) for x in cam_pose[w, v, :3]],
                    "quaternion_wxyz": _quat_wxyz(cam_pose[w, v, 3:]),
                    "object": {
                        "usd": str(Path(spec.usd_path).resolve().relative_to(rc.REPO_DIR)),
                        "prim": prim,
                        "position": [float(x) for x in obj_pose[w, :3]],
                        "quaternion_wxyz": _quat_wxyz(obj_pose[w, 3:]),
                    },
                }
            )
    (out / "cameras.json").write_text(json.dumps(entries, indent=1))
    return entries


def save_scene_preview(renderer: DepthMaskRenderer, world_index: int, path: Path, title: str = "") -> None:
    """One PNG of both views of a world (call after :meth:`DepthMaskRenderer.render_full`): depth with the mask."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    depth = renderer.depth[world_index].cpu().numpy()
    label = renderer.label[world_index].cpu().numpy()
    fig, axes = plt.subplots(1, len(renderer.scene.cameras), figsize=(8.0, 2.6), dpi=120)
    cmap = plt.get_cmap("viridis").copy()
    cmap.set_bad("black")
    for ax, v, cam in zip(axes, range(depth.shape[0]), renderer.scene.cameras, strict=True):
        d = np.ma.masked_where(depth[v] <= 0, depth[v])
        ax.imshow(d, cmap=cmap, vmin=0.0, vmax=renderer.cfg.far_clip_m, interpolation="nearest")
        m = (label[v] == CLASS_OBJECT).astype(float)
        ax.imshow(np.ma.masked_where(m < 0.5, m), cmap="autumn", alpha=0.75, interpolation="nearest")
        ax.set_title(f"{cam.view} camera: depth 0-{renderer.cfg.far_clip_m:g} m, object in red", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """``python -m dqwarp.render``: simulate a few steps and write depth, masks, previews and cameras.json (the
    arguments: :func:`dqwarp.render_args.checked_render_args`)."""
    args = checked_render_args(argv)
    from dqwarp.solver_warnings import solver_warnings
    from dqwarp.warp_setup import init_warp

    init_warp(verbose=args.verbose)
    with solver_warnings("render", verbose=args.verbose):
        return _render(args)


def _render(args) -> int:
    """The body of :func:`main` (after its checks)."""
    objects = args.objects
    from dqwarp.platform import PlatformTrajectory, make_platform_cfg
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.world import World, make_world_cfg

    holder = []  # the platform is built on the world: its substep kernel joins once it exists (eager stepping)
    world = World(
        make_world_cfg(
            num_worlds=args.worlds,
            seed=args.seed,
            objects=objects,
            device=args.device,
            physics=args.physics,
            terrain=make_terrain_cfg(mode=args.terrain),
            capture=False,
        ),
        substep_hook=lambda state: holder and holder[0].substep(state),
    )
    platform = PlatformTrajectory(world, make_platform_cfg(), args.level, seed=args.seed)
    holder.append(platform)
    platform.reset(world._all_mask)
    world.reset(world._all_mask)
    from tqdm import tqdm

    for _ in tqdm(range(args.steps), desc="physics", unit="step", disable=args.no_progress):
        world.step()
    renderer = DepthMaskRenderer(world, make_depth_mask_cfg(object_geometry=args.object_geometry))
    entries = write_images(renderer, world, args.out, previews=not args.no_previews, progress=not args.no_progress)
    if args.preview is not None:
        args.preview.parent.mkdir(parents=True, exist_ok=True)
        save_scene_preview(
            renderer,
            0,
            args.preview,
            f"world 0 ({world.objects[0].ycb_id}), seed {args.seed}, after {args.steps} steps",
        )
    print(json.dumps({"out": str(args.out), "images": len(entries), "cameras_json": str(args.out / "cameras.json")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
