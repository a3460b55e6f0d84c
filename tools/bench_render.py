"""Benchmark of the depth + mask renderer against Newton's SensorCamera and open3d's Embree ray caster.

Same scene, same run: N worlds (robot, platform, object on flat ground, after a few control steps), two 96 x 54
cameras per world. Methods:

* ``ours_fast``: :meth:`DepthMaskRenderer.update`, the policy path (object rays only, culled occluders), including
  the ring buffer and the 12-channel stack; object geometry ``collision`` (identical images) and ``visual``;
* ``ours_full``: :meth:`DepthMaskRenderer.render_full`, every pixel (collision geometry);
* ``newton_sensor_camera``: ``newton.sensors.SensorCamera`` full frame, forward depth + shape index, with
  ``model.bvh_refit_shapes`` each frame (robot shapes made visible for it);
* ``open3d_cast`` / ``open3d_rebuild_and_cast``: ``open3d.t.geometry.RaycastingScene`` over the same triangles
  (worlds side by side in one scene), cast only, and with the per-frame scene rebuild moving bodies need.

Two object placements: ``spawn`` (object on the platform 2 m ahead, small in the base view, absent from the wrist
view) and ``near`` (object 0.10 m beyond the end effector: large in the wrist view). Prints JSON and a summary;
``--json``/``--md`` write docs files. Usage::

    nice -n 15 python tools/bench_render.py --json docs/bench_render.json --md docs/bench_render.md
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

REPO = Path(__file__).resolve().parents[1]


_CPU_TIMES: list[float] = []
"""Process CPU seconds per frame of each :func:`_timeit` call, in call order (read by :func:`bench`)."""


def _timeit(fn, frames: int) -> float:
    """Wall seconds per frame (after one warm-up frame); the process CPU seconds per frame go to ``_CPU_TIMES``.

    Warp's CPU kernels run on the calling thread, so CPU time is the compute time without the time the process
    waits for a core on a loaded machine (open3d casts on several threads: its CPU time sums them).
    """
    fn()
    wp.synchronize()
    t0 = time.perf_counter()
    c0 = time.process_time()
    for _ in range(frames):
        fn()
    wp.synchronize()
    _CPU_TIMES.append((time.process_time() - c0) / frames)
    return (time.perf_counter() - t0) / frames


def _place_near_gripper(world) -> None:
    import torch

    ee = world.ee_pose.clone()
    x, y, z, w = ee[:, 3], ee[:, 4], ee[:, 5], ee[:, 6]
    fwd = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], 1)
    world.body_q[:, world.object_body, :3] = ee[:, :3] + 0.10 * fwd
    world.body_q[:, world.object_body, 3:] = torch.tensor([0.0, 0.0, 0.0, 1.0])


def _scene_triangles(world, scene) -> list[tuple[int, np.ndarray, np.ndarray, int]]:
    """Triangle sets in body frames for open3d: (global body, vertices, faces, class) per primitive and object."""
    import trimesh

    from dqwarp import render as rd
    from dqwarp.objects import load_object_geometry

    parts = []
    prim_body = scene.prim_body.numpy()
    prim_local = scene.prim_local.numpy()
    prim_type = scene.prim_type.numpy()
    prim_size = scene.prim_size.numpy()
    prim_class = scene.prim_class.numpy()
    for p in range(len(prim_body)):
        t, s = int(prim_type[p]), prim_size[p]
        if t == 7:
            m = trimesh.creation.box(extents=2 * s)
        elif t == 3:
            m = trimesh.creation.icosphere(subdivisions=3, radius=s[0])
        else:
            m = trimesh.creation.capsule(height=2 * s[1], radius=s[0], count=[16, 16])
        q = prim_local[p, 3:]
        mat = trimesh.transformations.quaternion_matrix([q[3], q[0], q[1], q[2]])
        mat[:3, 3] = prim_local[p, :3]
        m.apply_transform(mat)
        parts.append(
            (int(prim_body[p]), np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32), int(prim_class[p]))
        )
    obj_body = scene.object_body.numpy()
    for w in range(world.num_worlds):
        geo = rd.object_mesh_arrays(load_object_geometry(world.objects[w]), "collision")
        parts.append((int(obj_body[w]), geo[0], geo[1].astype(np.uint32), rd.CLASS_OBJECT))
    return parts


def _open3d_methods(world, renderer, parts, frames: int) -> dict:
    import open3d as o3d

    n, bpw = world.num_worlds, world.bodies_per_world
    spacing = 20.0  # worlds side by side along x in one scene
    h, w = renderer.height, renderer.width

    ground = (
        np.array([[-4, -4, 0], [4, -4, 0], [4, 4, 0], [-4, 4, 0]], np.float32),
        np.array([[0, 1, 2], [0, 2, 3]], np.uint32),
    )

    def build():
        bq = world.body_q.numpy().reshape(-1, 7)
        scene = o3d.t.geometry.RaycastingScene(nthreads=0)
        for b, v, f, _ in parts:
            p, q = bq[b, :3], bq[b, 3:]
            x, y, z, ww = q
            rot = np.array(
                [
                    [1 - 2 * (y * y + z * z), 2 * (x * y - ww * z), 2 * (x * z + ww * y)],
                    [2 * (x * y + ww * z), 1 - 2 * (x * x + z * z), 2 * (y * z - ww * x)],
                    [2 * (x * z - ww * y), 2 * (y * z + ww * x), 1 - 2 * (x * x + y * y)],
                ],
                np.float32,
            )
            verts = v @ rot.T + p + np.array([spacing * (b // bpw), 0, 0], np.float32)
            scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(f))
        for k in range(n):
            scene.add_triangles(
                o3d.core.Tensor(ground[0] + np.array([spacing * k, 0, 0], np.float32)), o3d.core.Tensor(ground[1])
            )
        return scene

    renderer.render_full()
    cam = renderer.camera_pose.numpy().reshape(-1, 7)
    tan = renderer.scene.view_tan.numpy()
    rays = np.zeros((cam.shape[0], h, w, 6), np.float32)
    xs = ((np.arange(w) + 0.5) / w - 0.5) * 2
    ys = -((np.arange(h) + 0.5) / h - 0.5) * 2
    for v in range(cam.shape[0]):
        x, y, z, ww = cam[v, 3:]
        rot = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - ww * z), 2 * (x * z + ww * y)],
                [2 * (x * y + ww * z), 1 - 2 * (x * x + z * z), 2 * (y * z - ww * x)],
                [2 * (x * z - ww * y), 2 * (y * z + ww * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        gx, gy = np.meshgrid(xs * tan[v, 0], ys * tan[v, 1])
        d = np.stack([gx, gy, -np.ones_like(gx)], -1) @ rot.T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        rays[v, ..., :3] = cam[v, :3] + np.array([spacing * (v // renderer.views_per_world), 0, 0])
        rays[v, ..., 3:] = d
    rays_t = o3d.core.Tensor(rays.reshape(-1, 6))
    scene = build()
    t_cast = _timeit(lambda: scene.cast_rays(rays_t), frames)
    t_all = _timeit(lambda: build().cast_rays(rays_t), frames)
    n_rays = rays.shape[0] * h * w
    return {
        "open3d_cast": {"ms_per_frame": t_cast * 1e3, "mrays_per_s": n_rays / t_cast / 1e6, "rays": n_rays},
        "open3d_rebuild_and_cast": {"ms_per_frame": t_all * 1e3, "mrays_per_s": n_rays / t_all / 1e6, "rays": n_rays},
        "open3d_version": o3d.__version__,
    }


def bench(num_worlds: int, frames: int, placement: str, with_open3d: bool) -> dict:
    import newton
    from newton.sensors import SensorCamera

    from dqwarp import render as rd
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.world import World, make_world_cfg

    world = World(
        make_world_cfg(num_worlds=num_worlds, objects="seen", terrain=make_terrain_cfg(mode="flat"), capture=False)
    )
    for _ in range(10):
        world.step()
    if placement == "near":
        _place_near_gripper(world)
    model = world.model
    out = {"worlds": num_worlds, "placement": placement, "views": 2 * num_worlds}
    full_rays = 2 * num_worlds * 96 * 54
    ours = {}
    for geometry in ("collision", "visual"):
        r = rd.DepthMaskRenderer(world, rd.make_depth_mask_cfg(object_geometry=geometry))
        t = _timeit(r.update, frames)
        cast = r.cast_pixels()
        ours[geometry] = r
        out[f"ours_fast_{geometry}"] = {
            "ms_per_frame": t * 1e3,
            "cpu_ms_per_frame": _CPU_TIMES[-1] * 1e3,
            "rays_cast": cast,
            "mrays_per_s_cast": cast / t / 1e6,
            "full_frame_equivalent_mrays_per_s": full_rays / t / 1e6,
        }
    r = ours["collision"]
    t = _timeit(r.render_full, frames)
    out["ours_full"] = {
        "ms_per_frame": t * 1e3,
        "cpu_ms_per_frame": _CPU_TIMES[-1] * 1e3,
        "mrays_per_s": full_rays / t / 1e6,
        "rays": full_rays,
    }

    # Newton SensorCamera on the same model: robot shapes are authored invisible (collision guides): show them
    flags = model.shape_flags.numpy()
    model.shape_flags.assign(flags | int(newton.ShapeFlags.VISIBLE))
    cam = SensorCamera(model, load_textures=False)
    vfov = 2.0 * math.atan(r.scene.view_tan.numpy()[0, 1])
    rays = SensorCamera.compute_camera_rays_pinhole(96, 54, camera_fov=vfov, device=model.device)
    views = 2 * num_worlds
    depth = cam.allocate_image_depth_forward(views, 96, 54)
    index = cam.allocate_image_shape_index(views, 96, 54)
    world_indices = wp.array(np.repeat(np.arange(num_worlds), 2).astype(np.int32), dtype=wp.int32)
    r.render_full()
    transforms = wp.array(r.camera_pose.numpy().reshape(-1, 7), dtype=wp.transformf)

    def newton_frame():
        model.bvh_refit_shapes(world.state_0)
        cam.update(
            world.state_0,
            transforms,
            rays,
            forward_depth_image=depth,
            shape_index_image=index,
            world_indices=world_indices,
        )

    t = _timeit(newton_frame, frames)
    out["newton_sensor_camera"] = {
        "ms_per_frame": t * 1e3,
        "cpu_ms_per_frame": _CPU_TIMES[-1] * 1e3,
        "mrays_per_s": full_rays / t / 1e6,
        "rays": full_rays,
    }
    model.shape_flags.assign(flags)
    # identical images? ours full frame (collision geometry) against SensorCamera
    newton_frame()
    nd = depth.numpy().reshape(num_worlds, 2, 54, 96)
    od = r.depth.numpy()
    sb = model.shape_body.numpy()
    obj_shapes = np.flatnonzero((sb >= 0) & (sb % world.bodies_per_world == world.object_body))
    nmask = np.isin(index.numpy().reshape(num_worlds, 2, 54, 96), obj_shapes)
    omask = r.label.numpy() == rd.CLASS_OBJECT
    both = (nd > 0) & (od > 0)
    out["agreement_ours_full_vs_newton"] = {
        "depth_within_1mm_of_pixels_hit_by_both": float(np.mean(np.abs(nd[both] - od[both]) < 1e-3)),
        "hit_agreement": float(np.mean((nd > 0) == (od > 0))),
        "object_mask_iou": float((nmask & omask).sum() / max((nmask | omask).sum(), 1)),
        "object_pixels_newton": int(nmask.sum()),
        "object_pixels_ours": int(omask.sum()),
    }
    # fast path: its newest frame against our full-frame policy channels (delay 0)
    r0 = rd.DepthMaskRenderer(world, rd.make_depth_mask_cfg(object_geometry="collision", delay_frames=0))
    r0.update()
    r0.render_full()
    im = r0.images.numpy()
    newest = np.concatenate([im[:, 4:6], im[:, 10:12]], axis=1)
    out["fast_equals_full_policy_image"] = bool(np.array_equal(newest, r0.frame.numpy()))
    base = out["newton_sensor_camera"]["ms_per_frame"]
    out["speedup_vs_newton"] = {
        k: base / out[k]["ms_per_frame"] for k in ("ours_fast_collision", "ours_fast_visual", "ours_full")
    }
    base_cpu = out["newton_sensor_camera"]["cpu_ms_per_frame"]
    out["cpu_time_speedup_vs_newton"] = {
        k: base_cpu / out[k]["cpu_ms_per_frame"] for k in ("ours_fast_collision", "ours_fast_visual", "ours_full")
    }
    if with_open3d:
        out.update(_open3d_methods(world, r, _scene_triangles(world, r.scene), frames))
        for k in ("open3d_cast", "open3d_rebuild_and_cast"):
            out["speedup_vs_newton"][k] = base / out[k]["ms_per_frame"]
    return out


def _open3d_status() -> tuple[bool, str]:
    try:
        import open3d  # noqa: F401
    except Exception as e:  # ImportError, or OSError for a missing system library
        return False, f"open3d not importable: {e!r}"
    return True, "ok"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--worlds", type=int, nargs="+", default=[16, 64, 256], help="world counts")
    parser.add_argument("--frames", type=int, default=5, help="timed frames per method")
    parser.add_argument("--placements", nargs="+", default=["spawn", "near"], choices=["spawn", "near"])
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--md", type=Path, default=None, help="write a Markdown table here")
    args = parser.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    has_o3d, o3d_note = _open3d_status()
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
        ).stdout
    except OSError:
        commit = ""
    results = []
    for n in args.worlds:
        for placement in args.placements:
            res = bench(n, args.frames, placement, has_o3d)
            results.append(res)
            print(json.dumps(res), flush=True)
    doc = {
        "command": "nice -n 15 python tools/bench_render.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "commit": commit.strip(),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs (shared with a "
        "training run: absolute times are low; ratios are from one run, but wall times swing with its load, see the "
        "CPU-time table)",
        "warp": wp.config.version,
        "open3d": o3d_note,
        "frames": args.frames,
        "results": results,
    }
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1))
    if args.md:
        args.md.write_text(_markdown(doc))
    for res in results:
        s = res["speedup_vs_newton"]
        print(
            f"N={res['worlds']:4d} {res['placement']:5s}: newton {res['newton_sensor_camera']['ms_per_frame']:.1f} ms, "
            f"ours fast {res['ours_fast_collision']['ms_per_frame']:.2f} ms ({s['ours_fast_collision']:.1f}x), "
            f"ours full {res['ours_full']['ms_per_frame']:.1f} ms ({s['ours_full']:.2f}x)"
        )
    return 0


def _markdown(doc: dict) -> str:
    lines = [
        "# Renderer benchmark (`tools/bench_render.py`)",
        "",
        f"Command: `{doc['command']}` (commit {doc['commit']}, Warp {doc['warp']}, {doc['frames']} timed frames per "
        "method after one warm-up frame).",
        "",
        f"Machine: {doc['machine']}. open3d: {doc['open3d']}.",
        "",
        "Scene: N worlds of the `World` on flat ground (the SensorCamera renders heightfields from the mesh built at",
        "finalize, which the terrain resampling does not update, so flat ground keeps the images identical), two",
        "96 x 54 cameras per world. `spawn`: object on the platform 2 m ahead; `near`: object 0.10 m beyond the end",
        "effector. ms per frame = all views of all worlds; Mrays/s counts full-frame rays (96 x 54 x 2N), for",
        "`ours fast` the rays actually cast are given separately.",
        "",
        "| N | placement | Newton SensorCamera | ours fast (collision) | ours fast (visual) | rays cast | ours full"
        " | open3d cast | open3d rebuild + cast | object IoU ours vs Newton | depth < 1 mm |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["results"]:
        s = r["speedup_vs_newton"]

        def cell(key, r=r, s=s):
            if key not in r:
                return "n/a"
            return f"{r[key]['ms_per_frame']:.1f} ms ({s[key]:.2f}x)"

        ag = r["agreement_ours_full_vs_newton"]
        nw = r["newton_sensor_camera"]
        lines.append(
            f"| {r['worlds']} | {r['placement']} | {nw['ms_per_frame']:.1f} ms, {nw['mrays_per_s']:.2f} Mrays/s | "
            f"{cell('ours_fast_collision')} | {cell('ours_fast_visual')} | {r['ours_fast_collision']['rays_cast']} | "
            f"{cell('ours_full')} | {cell('open3d_cast')} | {cell('open3d_rebuild_and_cast')} | "
            f"{ag['object_mask_iou']:.4f} | {ag['depth_within_1mm_of_pixels_hit_by_both']:.4f} |"
        )
    lines += [
        "",
        "Speed-ups in brackets are against Newton's SensorCamera in the same run. `ours fast` is the whole policy",
        "update (poses, projection, casting, ring buffer, 12-channel stack); its image equals the full-frame render",
        "on the policy channels (`fast_equals_full_policy_image` in the JSON). Per view and frame it culls the",
        "robot and platform primitives to those that can lie between the camera and the object's bounding sphere, and",
        "only rays that reach that sphere query the object's mesh (most of the `near` cost: about 300 ns per mesh",
        "query on this CPU).",
        "",
        "Wall times on the shared machine swing with the training run's load between methods; process CPU time",
        "(Warp's CPU kernels run on the calling thread) leaves out the waits for a core. Same run, CPU time per frame",
        "and speed-up against Newton's SensorCamera:",
        "",
        "| N | placement | Newton SensorCamera | ours fast (collision) | ours fast (visual) | ours full |",
        "|---|---|---|---|---|---|",
    ]
    for r in doc["results"]:
        c = r["cpu_time_speedup_vs_newton"]
        cells = " | ".join(
            f"{r[k]['cpu_ms_per_frame']:.1f} ms ({c[k]:.2f}x)"
            for k in ("ours_fast_collision", "ours_fast_visual", "ours_full")
        )
        lines.append(
            f"| {r['worlds']} | {r['placement']} | {r['newton_sensor_camera']['cpu_ms_per_frame']:.1f} ms | {cells} |"
        )
    lines += [
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
