"""``python -m dqwarp.export_usd``: write a USD stage of simulated worlds, animated with time samples.

Each world ``w`` is ``/World/world_<w>`` (shifted by ``--spacing`` along y for viewing): the robot references
``assets_usd/b1z1.usda`` (relative path) and every robot body gets time-sampled ``xformOp:translate`` /
``xformOp:orient``; the platform is a ``Cube``, the object references its ``assets_usd/objects/<id>.usda``, the
terrain is a ``Mesh``. One time code per control step (``timeCodesPerSecond`` = 50).

Without ``--policy`` the robot holds its default pose under PD (Kp 250, Kd 6) beside a static platform. With
``--policy scripted --level L`` the worlds run DQ-Bench episodes (:class:`~dqwarp.tasks.dqbench.BenchTask`: the
frozen LLP walks and reaches on the scripted expert's commands, the platform moves at level ``L``); ``--steps`` then
counts high-level steps (7-8 control steps each, all recorded). A world whose episode ends starts a new one (its
terrain mesh shows the first episode's terrain).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import numpy as np

from dqwarp.cli import ArgumentParser, UsageError, at_least, checked_physics, cli_main, object_ids
from dqwarp.physics import add_physics_argument

__all__ = ["USD_SUFFIXES", "export_episode", "main"]

USD_SUFFIXES = (".usda", ".usdc", ".usd")
"""File name endings of a USD stage that ``Usd.Stage.CreateNew`` writes."""


def _rel(target: Path, start: Path) -> str:
    return os.path.relpath(target.resolve(), start.resolve().parent)


def export_episode(
    out: Path,
    *,
    worlds: int = 2,
    steps: int = 100,
    objects: tuple[str, ...] | str = "seen",
    seed: int = 0,
    terrain: str = "rough",
    spacing: float = 4.0,
    policy: str | None = None,
    level: int = 1,
    physics: str | None = None,
) -> Path:
    """Simulate ``worlds`` worlds and write the animated stage to ``out``.

    Args:
        policy: ``None`` (PD hold, ``steps`` control steps) or ``"scripted"`` (DQ-Bench episodes at ``level`` driven
            by the scripted expert, ``steps`` high-level steps).
        physics: Physics backend (:data:`dqwarp.physics.PHYSICS_BACKENDS`).
    """
    from pxr import Gf, Sdf, Usd, UsdGeom
    from tqdm import tqdm

    from dqwarp import b1z1_constants as rc
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.world import World, make_world_cfg

    task = expert = None
    if policy is None:
        world = World(
            make_world_cfg(
                num_worlds=worlds,
                seed=seed,
                objects=objects,
                leg_kp=250.0,
                leg_kd=6.0,
                terrain=make_terrain_cfg(mode=terrain),
                physics=physics,
            )
        )
    elif policy == "scripted":
        from dqwarp.policies.scripted import ScriptedExpert
        from dqwarp.tasks.dqbench import BenchTask, make_bench_cfg

        low = dataclasses.replace(make_bench_cfg().low, physics=physics)
        task = BenchTask(make_bench_cfg(num_envs=worlds, seed=seed, objects=objects, levels=(level,), low=low))
        expert = ScriptedExpert(task.num_envs, task.num_grasps)
        world = task.world
    else:
        raise ValueError(f"policy must be None or 'scripted', got {policy!r}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    stage = Usd.Stage.CreateNew(str(out))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(1.0 / (world.cfg.dt * world.cfg.substeps))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(steps)
    root = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(root.GetPrim())
    robot_ref = _rel(rc.ROBOT_USD, out)
    body_ops = []
    pz = world.cfg.platform_size
    for w in range(worlds):
        wx = UsdGeom.Xform.Define(stage, f"/World/world_{w}")
        wx.AddTranslateOp().Set(Gf.Vec3d(0.0, w * spacing, 0.0))
        robot = stage.DefinePrim(f"/World/world_{w}/robot")
        robot.GetReferences().AddReference(robot_ref)
        ops = []
        for name in world.body_names:
            prim = stage.GetPrimAtPath(f"/World/world_{w}/robot/{name}")
            xf = UsdGeom.Xformable(prim)
            t_op, o_op = (xf.GetOrderedXformOps() + [None, None])[:2]
            ops.append((t_op, o_op))
        plat = UsdGeom.Cube.Define(stage, f"/World/world_{w}/platform")
        plat.CreateSizeAttr(1.0)
        pt, po = plat.AddTranslateOp(), plat.AddOrientOp()
        plat.AddScaleOp().Set(Gf.Vec3f(*pz))
        plat.CreateDisplayColorAttr([(0.35, 0.35, 0.4)])
        obj = world.objects[w]
        oprim = stage.DefinePrim(f"/World/world_{w}/object")
        oprim.GetReferences().AddReference(_rel(rc.ASSETS_DIR / obj.usd, out))
        oprim.SetCustomDataByKey("ycb_id", obj.ycb_id)
        ox = UsdGeom.Xformable(oprim)
        ox.ClearXformOpOrder()
        ot, oo = ox.AddTranslateOp(opSuffix="anim"), ox.AddOrientOp(opSuffix="anim")
        if world.terrain is not None:
            _terrain_mesh(stage, f"/World/world_{w}/terrain", world, w)
        body_ops.append((ops, (pt, po), (ot, oo)))
    if world.terrain is None:
        g = UsdGeom.Mesh.Define(stage, "/World/ground")
        s = 0.5 * spacing * max(worlds, 2) + 4.0
        g.CreatePointsAttr([(-s, -s, 0), (s, -s, 0), (s, s, 0), (-s, s, 0)])
        g.CreateFaceVertexCountsAttr([4])
        g.CreateFaceVertexIndicesAttr([0, 1, 2, 3])

    def record(t: int) -> None:
        bq = world.body_q.numpy()
        for w, (ops, (pt, po), (ot, oo)) in enumerate(body_ops):
            for b, (t_op, o_op) in enumerate(ops):
                p, q = bq[w, b, :3], bq[w, b, 3:]
                t_op.Set(Gf.Vec3d(*p.tolist()), t)
                o_op.Set(Gf.Quatf(float(q[3]), float(q[0]), float(q[1]), float(q[2])), t)
            for (tt, oo_), b in (((pt, po), world.platform_body), ((ot, oo), world.object_body)):
                p, q = bq[w, b, :3], bq[w, b, 3:]
                tt.Set(Gf.Vec3d(*p.tolist()), t)
                if isinstance(oo_, UsdGeom.XformOp) and oo_.GetPrecision() == UsdGeom.XformOp.PrecisionFloat:
                    oo_.Set(Gf.Quatf(float(q[3]), float(q[0]), float(q[1]), float(q[2])), t)
                else:
                    oo_.Set(Gf.Quatd(float(q[3]), float(q[0]), float(q[1]), float(q[2])), t)

    record(0)
    if task is None:
        for t in tqdm(range(1, steps + 1), desc="export", unit="step"):
            world.step()
            record(t)
        frames = steps
    else:
        import torch

        counter = [0]

        def on_low_step() -> None:
            counter[0] += 1
            record(counter[0])

        task.on_low_step = on_low_step
        obs = task.get_observations()
        for _ in tqdm(range(steps), desc="export", unit="hl-step"):
            with torch.inference_mode():
                actions = expert(obs)
            obs, _, dones, _ = task.step(actions)
            expert.reset(dones)
        frames = counter[0]
        stage.SetEndTimeCode(frames)
    stage.GetRootLayer().customLayerData = {
        "dqwarp:worlds": worlds,
        "dqwarp:seed": seed,
        "dqwarp:steps": frames,
        "dqwarp:policy": policy or "pd-hold",
        "dqwarp:level": level if policy else 0,
    }
    stage.GetRootLayer().Save()
    del Sdf
    return out


def _terrain_mesh(stage, path: str, world, w: int) -> None:
    from pxr import UsdGeom

    h = world.terrain.heights.numpy()[w]
    nrow, ncol = h.shape
    hx, hy = world.terrain.half_extent_m
    xs = np.linspace(-hx, hx, ncol)
    ys = np.linspace(-hy, hy, nrow)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx, gy, h], -1).reshape(-1, 3)
    r, c = np.meshgrid(np.arange(nrow - 1), np.arange(ncol - 1), indexing="ij")
    i00 = (r * ncol + c).ravel()
    quads = np.stack([i00, i00 + 1, i00 + ncol + 1, i00 + ncol], 1)
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(pts.astype(np.float32).tolist())
    m.CreateFaceVertexCountsAttr([4] * len(quads))
    m.CreateFaceVertexIndicesAttr(quads.ravel().tolist())
    m.CreateDisplayColorAttr([(0.45, 0.42, 0.38)])


@cli_main("export_usd")
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser("export_usd", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="USD file to write (.usda, .usdc or .usd)")
    ap.add_argument("--worlds", type=at_least(1), default=2, help="number of worlds")
    ap.add_argument("--steps", type=at_least(0), default=100, help="control steps to simulate (20 ms each)")
    ap.add_argument("--object", default=None, help="YCB id of the object in every world (default: seen objects)")
    ap.add_argument("--seed", type=int, default=0, help="seed of object assignment and terrain")
    ap.add_argument("--terrain", choices=("rough", "flat"), default="rough", help="terrain (without --policy)")
    ap.add_argument("--policy", choices=("scripted",), default=None, help="run DQ-Bench episodes with this policy")
    ap.add_argument("--level", type=int, choices=(0, 1, 2, 3, 4), default=1, help="platform level with --policy")
    ap.add_argument("--verbose", action="store_true", help="Warp's start-up and module-load log")
    add_physics_argument(ap)
    args = ap.parse_args(argv)
    args.physics = checked_physics(args.physics)
    if args.out.suffix not in USD_SUFFIXES:
        raise UsageError(f"--out {args.out}: a USD file ends in {', '.join(USD_SUFFIXES)}")
    if args.out.is_dir():
        raise UsageError(f"--out {args.out} is a folder; name the USD file to write")
    objects = object_ids((args.object,), "--object") if args.object else "seen"
    from dqwarp.warp_setup import init_warp

    init_warp(verbose=args.verbose)
    path = export_episode(
        args.out,
        worlds=args.worlds,
        steps=args.steps,
        objects=objects,
        seed=args.seed,
        terrain=args.terrain,
        policy=args.policy,
        level=args.level,
        physics=args.physics,
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
