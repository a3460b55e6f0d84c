"""Benchmark :class:`dqwarp.world.World` against plain MuJoCo C on the same physics.

For each world count N, in one run:

* **ours, eager** and **ours, captured**: control steps of ``World`` (``substeps`` x ``dt`` each), reported as
  env-steps/s = N x control steps / wall time. The captured rate replays the recorded Warp graph
  (``World.step``); the eager rate runs the same step with plain launches.
* **MuJoCo C**: ``world.solver.mj_model`` (the MjModel that Newton builds for one world) with ``opt.timestep`` set
  to the world's ``dt``, stepped by ``mujoco.rollout`` on ``--mujoco-threads`` threads for N trajectories of
  ``steps x substeps`` physics steps, from world 0's initial state, with ctrl = the default joint targets. The
  platform's PD wrench of ``World`` has no MuJoCo counterpart, so the rollout holds the platform with a constant
  upward ``xfrc_applied`` equal to the weight of platform + object. Rough terrain: world 0's heights are copied
  into the MjModel. Reported as physics steps/s and env-steps/s (= physics steps/s / substeps).

Every rate is the median over ``--repeats`` timed repeats (after a warm-up). Warp runs CPU kernels on the calling
thread only, so the tool also reports the rate by that thread's CPU time (``cpu_env_steps_per_s``), which is less
sensitive to other processes on the machine; the load average is recorded before and after.

Objects: the real ``dqwarp.objects`` is used when it can select the configured objects; otherwise (module or
manifest missing) a stand-in 6 x 6 x 10 cm, 0.2 kg box is injected and the JSON says so.

Run ``python tools/bench_world.py [--worlds 16 64 256] [--steps 50] [--repeats 3] [--terrain flat|rough]
[--no-objects] [--set nconmax=16 njmax=96] [--out docs/bench_world.json]``. It prints the JSON and a one-line
summary and writes ``--out`` and a Markdown table next to it (``--md``).
"""

from __future__ import annotations

import argparse
import ast
import copy
import json
import os
import statistics
import sys
import time
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

DEFAULT_OUT = REPO / "docs" / "bench_world.json"
WARMUP_STEPS = 10  # 0.2 s at the default 4 x 5 ms: the feet have touched down


# ----------------------------------------------------------------------------------------------- objects
def _standin_objects_module() -> types.ModuleType:
    """A minimal ``dqwarp.objects`` replacement: every world gets the same 6 x 6 x 10 cm, 0.2 kg box."""
    import trimesh

    mod = types.ModuleType("dqwarp.objects")

    @dataclass(frozen=True)
    class _Spec:
        ycb_id: str
        dims_m: tuple

    @dataclass(frozen=True)
    class _Geometry:
        collision_parts: list
        mass_kg: float
        com_m: tuple
        inertia_kgm2: np.ndarray

    dims = (0.06, 0.06, 0.1)
    mass = 0.2
    inertia = np.diag(
        [mass / 12.0 * (dims[1] ** 2 + dims[2] ** 2), mass / 12.0 * (dims[0] ** 2 + dims[2] ** 2),
         mass / 12.0 * (dims[0] ** 2 + dims[1] ** 2)]
    )

    def select_objects(split):
        return [_Spec("standin_box", dims)]

    def get_object(ycb_id):
        return _Spec(str(ycb_id), dims)

    def load_object_geometry(spec):
        box = trimesh.creation.box(spec.dims_m)
        parts = [(box.vertices.astype(np.float32), box.faces.astype(np.int32))]
        return _Geometry(parts, mass, (0.0, 0.0, 0.0), inertia)

    mod.select_objects = select_objects
    mod.get_object = get_object
    mod.load_object_geometry = load_object_geometry
    return mod


def resolve_objects(objects) -> str:
    """Make ``dqwarp.objects`` importable; return ``"dqwarp.objects"`` or a note on the stand-in used."""
    try:
        import dqwarp.objects as real

        if isinstance(objects, str):
            real.select_objects(objects)
        else:
            for o in objects:
                real.get_object(o)
        return "dqwarp.objects"
    except Exception as e:  # module missing, manifest not built, unknown id
        sys.modules["dqwarp.objects"] = _standin_objects_module()
        import dqwarp

        dqwarp.objects = sys.modules["dqwarp.objects"]
        return f"stand-in box 0.06 x 0.06 x 0.10 m, 0.2 kg ({type(e).__name__}: {e})"


# ----------------------------------------------------------------------------------------------- helpers
def parse_overrides(items: list[str]) -> dict:
    """``["nconmax=16", "contact_gap=0.0"]`` -> dict with Python-literal values (strings stay strings)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--set expects key=value, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key.strip().replace("-", "_")] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key.strip().replace("-", "_")] = value
    return out


def _median(xs):
    return float(statistics.median(xs))


def _time_steps(step, nsteps: int) -> tuple[float, float]:
    """Run ``step`` nsteps times; return (wall seconds, this thread's CPU seconds)."""
    import warp as wp

    wp.synchronize()
    t0, c0 = time.perf_counter(), time.thread_time()
    for _ in range(nsteps):
        step()
    wp.synchronize()
    return time.perf_counter() - t0, time.thread_time() - c0


def _standing(world) -> dict:
    """Base height [m] and up-vector z of the trunk, over worlds (a physics sanity check of the timed run)."""
    q = world.root_pose
    up_z = 1.0 - 2.0 * (q[:, 3] ** 2 + q[:, 4] ** 2)
    return {
        "base_z_mean": round(float(q[:, 2].mean()), 4),
        "up_z_min": round(float(up_z.min()), 4),
        "nonfinite_worlds": int(world.nonfinite.sum()),
    }


def _mujoco_initial(world) -> tuple[np.ndarray, np.ndarray]:
    """World 0's joint coordinates and velocities in MuJoCo order (free joints: quaternion xyzw -> wxyz)."""
    import newton

    model = world.model
    c, d = world.coords_per_world, world.dofs_per_world
    q = world.state_0.joint_q.numpy()[:c].astype(np.float64)
    qd = world.state_0.joint_qd.numpy()[:d].astype(np.float64)
    jtype = model.joint_type.numpy()
    qstart = model.joint_q_start.numpy()
    qdstart = model.joint_qd_start.numpy()
    jworld = model.joint_world.numpy()
    for j in np.flatnonzero(jworld == 0):
        if jtype[j] == int(newton.JointType.FREE):
            s = qstart[j]
            x, y, z, w = q[s + 3 : s + 7]
            q[s + 3 : s + 7] = (w, x, y, z)
            # Newton's free-joint velocity: linear of the body origin in world frame, angular in world frame;
            # MuJoCo's: linear in world frame, angular in the body frame. The benchmark starts at rest, so only
            # check that here instead of converting.
            if np.any(np.abs(qd[qdstart[j] : qdstart[j] + 6]) > 1e-6):
                raise RuntimeError("initial state is not at rest; velocity conversion not implemented")
    return q, qd


def bench_mujoco_c(world, steps: int, repeats: int, nthread: int, terrain_mode: str) -> dict:
    """Roll out world.solver.mj_model for N x steps x substeps physics steps with mujoco.rollout."""
    import mujoco
    from mujoco import rollout

    cfg = world.cfg
    n = world.num_worlds
    m = copy.copy(world.solver.mj_model)
    m.opt.timestep = cfg.dt
    hfield_copied = False
    if terrain_mode != "flat" and m.nhfield:
        mjw_h = world.solver.mjw_model.hfield_data.numpy()
        if mjw_h.shape[0] == m.hfield_data.shape[0]:
            m.hfield_data[:] = mjw_h  # world 0's geoms point at world 0's asset, now with its real heights
            hfield_copied = True
    data = [mujoco.MjData(m) for _ in range(nthread)]

    qpos, qvel = _mujoco_initial(world)
    if qpos.shape[0] != m.nq or qvel.shape[0] != m.nv:
        raise RuntimeError(f"state size mismatch: Newton world {qpos.shape[0]}/{qvel.shape[0]}, MuJoCo {m.nq}/{m.nv}")
    d0 = data[0]
    mujoco.mj_resetData(m, d0)
    d0.qpos[:] = qpos
    d0.qvel[:] = qvel
    mujoco.mj_forward(m, d0)
    spec_state = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state0 = np.empty(mujoco.mj_stateSize(m, spec_state))
    mujoco.mj_getState(m, d0, state0, spec_state)

    # ctrl = the default joint targets, in MuJoCo actuator order (what Newton writes into mjw_data.ctrl)
    ctrl = world.solver.mjw_data.ctrl.numpy()[0].astype(np.float64)
    xfrc = np.zeros((m.nbody, 6))
    platform = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "platform")
    if platform >= 0:
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(m.nbody)]
        held = m.body_mass[platform] + sum(m.body_mass[b] for b, name in enumerate(names) if name.startswith("object"))
        xfrc[platform, 2] = -m.opt.gravity[2] * held
    control_spec = int(mujoco.mjtState.mjSTATE_CTRL) | int(mujoco.mjtState.mjSTATE_XFRC_APPLIED)
    control = np.concatenate([ctrl, xfrc.ravel()])[None, None, :]
    nstep = steps * cfg.substeps
    initial = np.tile(state0, (n, 1))
    out_state = np.empty((n, nstep, state0.shape[0]))
    walls, cpus = [], []
    with rollout.Rollout(nthread=nthread) as r:
        r.rollout(m, data, initial[:, :], control, control_spec=control_spec, nstep=min(nstep, 10),
                  state=out_state[:, : min(nstep, 10)])  # warm-up (thread pool start)
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            r.rollout(m, data, initial, control, control_spec=control_spec, nstep=nstep, state=out_state)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
    phys = n * nstep
    qpos_end = out_state[:, -1, 1 : 1 + m.nq]  # FULLPHYSICS starts with time
    up_z = 1.0 - 2.0 * (qpos_end[:, 4] ** 2 + qpos_end[:, 5] ** 2)  # MuJoCo quaternion (w, x, y, z) at 3:7
    wall = _median(walls)
    return {
        "nthread": nthread,
        "physics_steps": phys,
        "physics_steps_per_s": round(phys / wall, 1),
        "env_steps_per_s": round(phys / wall / cfg.substeps, 1),
        "cpu_physics_steps_per_s": round(phys / _median(cpus), 1),
        "base_z_mean": round(float(qpos_end[:, 2].mean()), 4),
        "up_z_min": round(float(up_z.min()), 4),
        "finite": bool(np.isfinite(out_state[:, -1]).all()),
        "terrain_from_world_0": hfield_copied,
    }


def bench_one(n: int, args, overrides: dict) -> dict:
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.world import World, make_world_cfg

    cfg = make_world_cfg(num_worlds=n, terrain=make_terrain_cfg(mode=args.terrain), with_objects=not args.no_objects,
                         capture=True, **overrides)
    t0 = time.perf_counter()
    world = World(cfg)
    build_s = time.perf_counter() - t0
    row = {"worlds": n, "build_s": round(build_s, 1)}
    for _ in range(WARMUP_STEPS):
        world.step()

    def run(step, label):
        walls, cpus = [], []
        for _ in range(args.repeats):
            w, c = _time_steps(step, args.steps)
            walls.append(w)
            cpus.append(c)
        row[label] = {
            "env_steps_per_s": round(n * args.steps / _median(walls), 1),
            "cpu_env_steps_per_s": round(n * args.steps / _median(cpus), 1),
            "ms_per_control_step": round(1e3 * _median(walls) / args.steps, 3),
            "repeats_env_steps_per_s": [round(n * args.steps / w, 1) for w in walls],
        }

    if not args.skip_eager:
        if hasattr(world, "_graph"):
            graph, world._graph = world._graph, None  # World.step() falls back to eager launches
            run(world.step, "eager")
            world._graph = graph
        else:  # World changed: build an uncaptured twin
            eager = World(make_world_cfg(**{**cfg.__dict__, "capture": False}))
            for _ in range(WARMUP_STEPS):
                eager.step()
            run(eager.step, "eager")
            del eager
    run(world.step, "captured")

    # physics check and MuJoCo C reference, both from the initial state: reset, read it, then run `steps` steps
    import warp as wp

    world.reset(wp.array(np.ones(n, dtype=bool), dtype=wp.bool, device=world.device))
    row["mujoco_c"] = bench_mujoco_c(world, args.steps, args.repeats, args.mujoco_threads, args.terrain)
    for _ in range(args.steps):
        world.step()
    row["captured"]["standing"] = _standing(world)
    row["standing_time_s"] = round(args.steps * cfg.substeps * cfg.dt, 3)
    row["ratio_captured_over_mujoco_c"] = round(
        row["captured"]["env_steps_per_s"] / row["mujoco_c"]["env_steps_per_s"], 3
    )
    if "eager" in row:
        row["ratio_eager_over_mujoco_c"] = round(
            row["eager"]["env_steps_per_s"] / row["mujoco_c"]["env_steps_per_s"], 3
        )
    row["model"] = {
        "nv": int(world.solver.mj_model.nv),
        "ngeom": int(world.solver.mj_model.ngeom),
        "nxn_pairs_per_world": int(world.solver.mjw_model.nxn_geom_pair_filtered.shape[0]),
        "jacobian": "sparse" if world.solver.mjw_model.is_sparse else "dense",
    }
    del world
    return row


def write_markdown(result: dict, path: Path) -> None:
    c = result["config"]
    lines = [
        "# World benchmark",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Terrain `{c['terrain']}`, objects: {result['objects']}, dt {c['dt']} s x {c['substeps']} substeps, "
        f"overrides {c['overrides'] or 'none'}. Load average before/after: {result['load_before']} / "
        f"{result['load_after']} ({result['cpu_count']} CPUs). Rates are medians over {c['repeats']} repeats of "
        f"{c['steps']} control steps; env-steps/s = worlds x control steps / wall s. The CPU-time column uses the "
        "Warp thread's CPU time (less sensitive to other processes). Base z: mean trunk height of the worlds "
        f"{result['results'][0]['standing_time_s']} s after the initial state, ours vs the MuJoCo C rollout.",
        "",
        "| worlds | eager env-steps/s | captured env-steps/s | captured (CPU time) | MuJoCo C physics steps/s "
        f"({c['mujoco_threads']} thr) | MuJoCo C env-steps/s | captured / MuJoCo C | base z ours / C [m] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["results"]:
        e = r.get("eager", {}).get("env_steps_per_s", "-")
        lines.append(
            f"| {r['worlds']} | {e} | {r['captured']['env_steps_per_s']} | {r['captured']['cpu_env_steps_per_s']} | "
            f"{r['mujoco_c']['physics_steps_per_s']} | {r['mujoco_c']['env_steps_per_s']} | "
            f"{r['ratio_captured_over_mujoco_c']} | {r['captured']['standing']['base_z_mean']} / "
            f"{r['mujoco_c']['base_z_mean']} |"
        )
    lines.append("")
    path.write_text("\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[16, 64, 256], help="world counts to measure")
    ap.add_argument("--steps", type=int, default=50, help="control steps per timed repeat")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats (medians are reported)")
    ap.add_argument("--terrain", choices=("flat", "rough"), default="flat")
    ap.add_argument("--no-objects", action="store_true", help="leave out platform and object (locomotion worlds)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="WorldConfig overrides, e.g. nconmax=16")
    ap.add_argument("--mujoco-threads", type=int, default=2, help="threads of the mujoco.rollout reference")
    ap.add_argument("--skip-eager", action="store_true", help="measure the captured step only")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output")
    ap.add_argument("--md", type=Path, default=None, help="Markdown table (default: --out with .md)")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or min(args.worlds) < 1:
        ap.error("--steps, --repeats and --worlds must be positive")
    overrides = parse_overrides(args.set)

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    import mujoco
    import newton

    from dqwarp.world import WorldConfig

    if args.no_objects:
        objects_note = "none (--no-objects)"
    else:
        objects_note = resolve_objects(overrides.get("objects", WorldConfig().objects))
    base = WorldConfig()
    load_before = [round(x, 2) for x in os.getloadavg()]
    t_start = time.perf_counter()
    rows = []
    for n in args.worlds:
        rows.append(bench_one(n, args, overrides))
        print(f"[bench_world] {n} worlds done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr, flush=True)
    result = {
        "command": " ".join(["python tools/bench_world.py", *(sys.argv[1:] if argv is None else argv)]),
        "config": {
            "terrain": args.terrain,
            "with_objects": not args.no_objects,
            "dt": overrides.get("dt", base.dt),
            "substeps": overrides.get("substeps", base.substeps),
            "steps": args.steps,
            "repeats": args.repeats,
            "warmup_steps": WARMUP_STEPS,
            "mujoco_threads": args.mujoco_threads,
            "overrides": overrides,
            "nconmax": overrides.get("nconmax", base.nconmax),
            "njmax": overrides.get("njmax", base.njmax),
        },
        "objects": objects_note,
        "versions": {
            "warp": wp.__version__,
            "newton": getattr(newton, "__version__", "?"),
            "mujoco": mujoco.__version__,
        },
        "cpu_count": os.cpu_count(),
        "load_before": load_before,
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "total_s": round(time.perf_counter() - t_start, 1),
        "results": rows,
    }
    text = json.dumps(result, indent=2)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    write_markdown(result, args.md or args.out.with_suffix(".md"))
    summary = ", ".join(
        f"N={r['worlds']}: eager {r.get('eager', {}).get('env_steps_per_s', '-')} / captured "
        f"{r['captured']['env_steps_per_s']} / MuJoCo-C {r['mujoco_c']['env_steps_per_s']} env-steps/s "
        f"(x{r['ratio_captured_over_mujoco_c']})"
        for r in rows
    )
    print(f"bench_world [{args.terrain}, load {load_before[0]}]: {summary}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
