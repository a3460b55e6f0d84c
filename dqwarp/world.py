"""N simulated worlds of DQ-Bench: the B1 + Z1 robot, a platform, one YCB object, terrain (Newton + MuJoCo).

The :class:`World` owns the Newton model, the ``SolverMuJoCo`` solver, every buffer and the captured control step.
One control step is ``substeps`` physics steps of ``dt`` (default 4 x 5 ms = 20 ms, 50 Hz); each physics step first
applies the platform's PD wrench. Two physics backends step the same model (``WorldConfig.physics``): MuJoCo C
batches (:mod:`dqwarp.physics_c`, the default on the CPU), whose control step is recorded as Warp graphs split at
each physics step, and mujoco_warp (the default on CUDA), whose whole control step (wrench, solver, state gather) is
recorded once as a Warp graph and replayed (CPU graph capture, Warp 1.19), which removes most of the host overhead
of eager mujoco_warp. ``docs/physics.md`` compares them.

Layout: world ``w`` owns bodies ``[w * B, (w + 1) * B)``, coordinates ``[w * C, (w + 1) * C)`` and dofs
``[w * D, (w + 1) * D)``: first the robot (free base, 19 revolute joints), then the platform (free), then the object
(free). Joint order inside the robot is Newton's (depth-first), not the authoring order: use :attr:`World.joint_index`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from dqwarp import b1z1_constants as rc
from dqwarp.kernels import world as kw
from dqwarp.physics import PHYSICS_BACKENDS, default_physics, validate_physics
from dqwarp.terrain import TerrainConfig, make_terrain_cfg

__all__ = [
    "PHYSICS_BACKENDS",
    "World",
    "WorldConfig",
    "default_physics",
    "gathered_state",
    "make_world_cfg",
    "validate_physics",
]

_VALID_DEVICES_HINT = "'cpu' or 'cuda' / 'cuda:N' (when a CUDA device is present)"


@dataclass(frozen=True, kw_only=True)
class WorldConfig:
    """Configuration of :class:`World`. Units: m, kg, s, rad."""

    num_worlds: int = 16
    """Number of parallel worlds."""
    device: str = "cpu"
    """Warp device: ``"cpu"`` (default) or a CUDA device."""
    seed: int = 0
    """Seed of object assignment, terrain and resets."""
    physics: str | None = None
    """Physics backend, one of :data:`dqwarp.physics.PHYSICS_BACKENDS`: ``"mujoco_warp"`` (CPU or CUDA) or
    ``"mujoco_c"`` (CPU only); ``None``: :func:`dqwarp.physics.default_physics` of ``device`` (MuJoCo C on the CPU,
    mujoco_warp on CUDA). :attr:`World.physics_backend` is the one in use."""
    physics_threads: int = 1
    """Threads of the MuJoCo C batch (``mujoco_c`` only); 1 steps the worlds on the calling thread."""
    world_offset: int = 0
    """Global index of the first world (a shard of a larger set of worlds): the object assignment and the terrain
    RNG of a world depend on the seed and its global index only."""
    dt: float = 0.005
    """Physics step [s]."""
    substeps: int = 4
    """Physics steps per control step (must be even: the captured graph swaps the two states)."""
    objects: tuple[str, ...] | str = "seen"
    """YCB ids, or a split name (``"seen"``, ``"unseen"``, ``"all"``); assigned to worlds by a seeded permutation."""
    terrain: TerrainConfig = field(default_factory=make_terrain_cfg)
    """Terrain of every world."""
    leg_kp: float | None = None
    """Leg PD stiffness [N m/rad]; ``None`` = the spec (80, the original's value, meant for a policy that adds
    offsets: pure PD at 80 squats to about 0.28 m)."""
    leg_kd: float | None = None
    """Leg PD damping [N m s/rad]; ``None`` = the spec (2)."""
    gripper_kp: float | None = None
    """Gripper position-drive stiffness [N m/rad]; ``None`` = the spec (400, the low-level asset's)."""
    gripper_kd: float | None = None
    """Gripper position-drive damping [N m s/rad]; ``None`` = the spec (40)."""
    base_height: float = 0.58
    """Initial trunk height above the terrain [m] (default pose: feet about 1-3 cm above ground)."""
    platform_size: tuple[float, float, float] = (0.2, 0.2, 0.1)
    """Platform box extents [m]."""
    platform_mass: float = 5.0
    """Platform mass [kg]."""
    platform_pos: tuple[float, float, float] = (2.0, 0.0, 0.4)
    """Platform centre relative to the robot's start [m] (z: above the terrain)."""
    platform_gains: tuple[float, float, float, float] = (4000.0, 300.0, 20.0, 1.2)
    """Platform PD wrench gains: (kp_lin [N/m], kd_lin [N s/m], kp_ang [N m/rad], kd_ang [N m s/rad]). The wrench
    is explicit (applied before each physics step), so ``kd * dt / inertia`` must stay well below 1: the 5 kg
    platform has about 0.02 kg m^2 of inertia, hence the small angular gains (about 30 rad/s, critically damped)."""
    platform_max_force: float = 800.0
    """Bound on the platform's PD force [N]."""
    friction: float = 1.0
    """Coulomb friction of the robot's and the ground's shapes (the LLP task randomises both per world)."""
    platform_friction: float = 2.0
    """Coulomb friction of the platform's shape: the original's 2.0 (ANCHORS.md 1.2)."""
    object_friction: float = 2.0
    """Coulomb friction of the object's shapes: the original's 2.0 on all of them (ANCHORS.md 1.2, 5). MuJoCo takes
    the larger of two geoms' coefficients, so the object's sets its contacts with the jaws and the platform."""
    contact_gap: float = 0.0
    """Contact detection band [m] beyond touching. MuJoCo-Warp only reports the contacts inside the band (they exert
    no force), so a positive gap costs contact slots and narrow-phase work without changing the dynamics."""
    nconmax: int = 16
    """Contact slots per world. mujoco_warp pools them over all worlds (``nconmax * num_worlds``) and launches every
    narrow-phase kernel over the whole pool, so this is a speed setting: standing uses about 5 per world, a robot
    collapsed on the ground about 10."""
    njmax: int = 128
    """Constraint rows per world; most solver kernels run over ``num_worlds * njmax``. Standing uses 20-40 rows, a
    robot collapsed on rough terrain about 55 (rows beyond ``njmax`` are dropped in that world)."""
    full_ground_contacts: bool = False
    """Let every robot shape collide with the ground. ``False`` (default): only the foot spheres and the trunk do;
    thigh, calf and arm shapes against a heightfield cost about 30 % of a rough-terrain step and touch the ground only
    after a fall (the task counts knee/thigh collisions kinematically, not from solver contacts)."""
    solver_iterations: int = 50
    """MuJoCo Newton-solver iterations."""
    ls_iterations: int = 10
    """MuJoCo line-search iterations (mujoco_warp)."""
    c_ls_iterations: int = 50
    """MuJoCo C line-search iterations (``physics="mujoco_c"``; MuJoCo's default): 10 leave MuJoCo C's Newton
    solver stopping early on elliptic cones at a high ``contact_impratio`` (:mod:`dqwarp.physics_c`)."""
    c_tolerance: float = 1e-8
    """MuJoCo C solver tolerance (``physics="mujoco_c"``; MuJoCo's default; mujoco_warp's float32 solver runs at
    1e-6, at which MuJoCo C leaves a resting wood block creeping at 3.6 cm/s)."""
    multiccd: bool = True
    """MuJoCo multi-point convex collision: several contacts per convex-convex pair instead of one. Without it a
    convex object hull rests on the platform on a single contact point and jitters (measured: up to 4 cm/s after
    1 s on 24 of the 43 objects); with it the objects come to rest."""
    contact_cone: str = "pyramidal"
    """MuJoCo friction cone, ``"pyramidal"`` (MuJoCo's default, what the LLP trains with) or ``"elliptic"``."""
    contact_impratio: float = 1.0
    """MuJoCo's ratio of frictional to normal constraint impedance (MuJoCo's default 1). MuJoCo's friction is soft:
    at 1 a contact below its friction limit still creeps, and a grasped object slides out of the jaws; MuJoCo
    recommends elliptic cones with a larger ratio (about 10) for grasping."""
    capture: bool = True
    """Record the control step as a Warp graph and replay it (else: eager launches)."""
    with_objects: bool = True
    """Add the platform and the object to every world (the locomotion task leaves them out)."""


def make_world_cfg(**overrides) -> WorldConfig:
    """The default world configuration, with keyword overrides (validated)."""
    return dataclasses.replace(WorldConfig(), **overrides)


def _validate(cfg: WorldConfig) -> None:
    if cfg.physics is not None:
        validate_physics(cfg.physics, cfg.device)
    if cfg.physics_threads < 1:
        raise ValueError(f"physics_threads must be >= 1, got {cfg.physics_threads}")
    if cfg.num_worlds < 1:
        raise ValueError(f"num_worlds must be >= 1, got {cfg.num_worlds}")
    if cfg.world_offset < 0:
        raise ValueError(f"world_offset must be >= 0, got {cfg.world_offset}")
    if cfg.substeps < 2 or cfg.substeps % 2:
        raise ValueError(f"substeps must be even and >= 2, got {cfg.substeps}")
    if cfg.dt <= 0:
        raise ValueError(f"dt must be positive, got {cfg.dt}")
    if min(cfg.friction, cfg.platform_friction, cfg.object_friction) <= 0.0:
        raise ValueError("friction, platform_friction and object_friction must be > 0")
    if cfg.contact_cone not in ("pyramidal", "elliptic"):
        raise ValueError(f"contact_cone must be 'pyramidal' or 'elliptic', got {cfg.contact_cone!r}")
    if not cfg.contact_impratio >= 1.0:
        raise ValueError(f"contact_impratio must be >= 1, got {cfg.contact_impratio}")
    dev = str(cfg.device)
    if dev != "cpu" and not dev.startswith("cuda"):
        raise ValueError(f"unknown device {dev!r}: valid are {_VALID_DEVICES_HINT}")
    if dev.startswith("cuda") and not wp.is_cuda_available():
        raise ValueError(f"device {dev!r} requested but no CUDA device is available; valid here: 'cpu'")


def _object_assignment(cfg: WorldConfig):
    from dqwarp.objects import get_object, select_objects

    if isinstance(cfg.objects, str):
        specs = select_objects(cfg.objects)
    else:
        if not cfg.objects:
            raise ValueError("objects must name at least one YCB id")
        specs = [get_object(o) for o in cfg.objects]
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(specs))
    return [specs[order[(cfg.world_offset + w) % len(specs)]] for w in range(cfg.num_worlds)]


def gathered_state(**arrays) -> kw.GatheredState:
    """A :class:`dqwarp.kernels.world.GatheredState` holding the given (N, k) float arrays (referenced, not copied).

    Args:
        **arrays: every field of the struct: ``root_pose``, ``root_vel``, ``dof_pos``, ``dof_vel``, ``ee_pose``,
            ``platform_pose``, ``object_pose``.

    Raises:
        ValueError: when a field is missing or unknown.
    """
    fields = set(kw.GatheredState.vars)
    if set(arrays) != fields:
        raise ValueError(f"GatheredState needs exactly {sorted(fields)}, got {sorted(arrays)}")
    value = kw.GatheredState()
    for name, array in arrays.items():
        setattr(value, name, array)
    return value


class World:
    """N worlds of robot + platform + object on terrain, stepped by Newton's SolverMuJoCo.

    Torch views (zero-copy, made once, valid for the life of the world; shapes with N = ``num_worlds``):

    * ``root_pose`` (N, 7): trunk position [m] and quaternion (x, y, z, w), world frame.
    * ``root_vel`` (N, 6): trunk linear [m/s] and angular [rad/s] velocity (Newton free-joint convention).
    * ``dof_pos`` / ``dof_vel`` (N, 19): robot joint positions [rad] / velocities [rad/s], Newton order.
    * ``joint_target`` (N, 19): PD position targets [rad], Newton order (writes reach the solver).
    * ``ee_pose`` (N, 7): end-effector point and link06 orientation (x, y, z, w).
    * ``platform_pose`` / ``object_pose`` (N, 7): poses of the platform and object bodies.
    * ``nonfinite`` (N,) bool: worlds whose state turned non-finite in the last step.

    For kernels, :attr:`gathered` holds the Warp arrays behind the views from ``root_pose`` to ``object_pose`` as
    one struct.

    Args:
        cfg: configuration.
        substep_hook: optional ``hook(state)`` called before every physics step with the current
            ``newton.State``; it must only launch kernels (it is recorded into the captured graph). The
            low-level task uses it for the arm's IK.
    """

    def __init__(self, cfg: WorldConfig, substep_hook=None):
        import newton
        import torch

        _validate(cfg)
        self.cfg = cfg
        self.device = wp.get_device(cfg.device)
        self.num_worlds = n = cfg.num_worlds
        spec = rc.robot_spec()
        if not rc.ROBOT_USD.is_file():
            raise FileNotFoundError(f"robot asset not found: {rc.ROBOT_USD} (build it with tools/build_robot_usd.py)")
        self.objects = _object_assignment(cfg) if cfg.with_objects else []
        self._substep_hook = substep_hook

        robot = newton.ModelBuilder()
        robot.rigid_gap = cfg.contact_gap
        robot.default_shape_cfg.mu = cfg.friction
        newton.solvers.SolverMuJoCo.register_custom_attributes(robot)
        try:
            robot.add_usd(str(rc.ROBOT_USD), enable_self_collisions=False)
        except Exception as e:  # pxr raises many types on a corrupt layer
            raise ValueError(f"cannot load robot asset {rc.ROBOT_USD}: {e}") from e
        names = [lbl.rsplit("/", 1)[-1] for lbl in robot.joint_label]
        self.joint_names: tuple[str, ...] = tuple(names[1:])
        missing = set(rc.ROBOT_JOINTS) - set(self.joint_names)
        if missing or len(self.joint_names) != len(rc.ROBOT_JOINTS):
            raise ValueError(f"robot asset {rc.ROBOT_USD} has joints {self.joint_names}, missing {sorted(missing)}")
        self.joint_index = {name: i for i, name in enumerate(self.joint_names)}
        """Column of each robot joint in ``dof_pos``/``dof_vel``/``joint_target``."""
        self.body_names = tuple(lbl.rsplit("/", 1)[-1] for lbl in robot.body_label)
        self.body_index = {name: i for i, name in enumerate(self.body_names)}
        """Index of each robot body inside a world's block of bodies."""
        jspec = {j["name"]: j for j in spec["joints"]}
        for i, name in enumerate(self.joint_names):
            j = jspec[name]
            qs, ds = robot.joint_q_start[i + 1], robot.joint_qd_start[i + 1]
            robot.joint_q[qs] = j["default_rad"]
            robot.joint_target_q[qs] = j["default_rad"]
            if j["group"] == "leg":
                robot.joint_target_ke[ds] = cfg.leg_kp if cfg.leg_kp is not None else j["kp_Nm_per_rad"]
                robot.joint_target_kd[ds] = cfg.leg_kd if cfg.leg_kd is not None else j["kd_Nms_per_rad"]
            elif j["group"] == "gripper":
                if cfg.gripper_kp is not None:
                    robot.joint_target_ke[ds] = cfg.gripper_kp
                if cfg.gripper_kd is not None:
                    robot.joint_target_kd[ds] = cfg.gripper_kd
        self.robot_coords = robot.joint_coord_count
        self.robot_dofs = robot.joint_dof_count
        self.robot_bodies = robot.body_count

        main = newton.ModelBuilder()
        main.rigid_gap = cfg.contact_gap
        main.default_shape_cfg.mu = cfg.friction
        newton.solvers.SolverMuJoCo.register_custom_attributes(main)
        from dqwarp.terrain import add_terrain

        self.physics_backend = cfg.physics or default_physics(cfg.device)
        """The physics backend in use (``cfg.physics``, or the device's default)."""
        use_c = self.physics_backend == "mujoco_c"

        # robot shapes that do not collide with the ground (terrain or plane): all but the foot spheres and the trunk
        feet = set(rc.FEET_BODIES)

        def _touches_ground(shape: int) -> bool:
            body = robot.body_label[robot.shape_body[shape]].rsplit("/", 1)[-1]
            return body == "trunk" or (body in feet and robot.shape_type[shape] == newton.GeoType.SPHERE)

        robot_off_ground = (
            [] if cfg.full_ground_contacts else [s for s in range(robot.shape_count) if not _touches_ground(s)]
        )
        plane_filtered: list[int] = []  # shapes kept off the shared ground plane (flat terrain)

        def _filter_ground(ground: int | None, shapes: list[int]) -> None:
            if ground is None:
                plane_filtered.extend(shapes)
            else:
                for shape in shapes:
                    main.add_shape_collision_filter_pair(ground, shape)

        if cfg.with_objects:
            from dqwarp.objects import load_object_geometry

        geometry_cache = {}
        self._object_lift: dict[str, float] = {}
        px, py, pz = cfg.platform_pos
        for w in range(n):
            main.begin_world()
            shape0 = main.shape_count
            main.add_builder(robot)
            off_ground = [shape0 + s for s in robot_off_ground]
            if not cfg.with_objects:
                if cfg.terrain.mode != "flat":
                    _filter_ground(add_terrain(main, cfg.terrain, shared_asset=use_c), off_ground)
                else:
                    _filter_ground(None, off_ground)
                main.end_world()
                continue
            plat = main.add_body(
                xform=wp.transform((px, py, pz), wp.quat_identity()),
                mass=cfg.platform_mass,
                label="platform",
                lock_inertia=True,
            )
            hx, hy, hz = (0.5 * s for s in cfg.platform_size)
            pcfg = newton.ModelBuilder.ShapeConfig(density=0.0, mu=cfg.platform_friction, gap=cfg.contact_gap)
            main.add_shape_box(plat, hx=hx, hy=hy, hz=hz, cfg=pcfg)
            i_box = cfg.platform_mass / 12.0
            main.body_inertia[plat] = wp.mat33(
                i_box * (4 * hy * hy + 4 * hz * hz),
                0.0,
                0.0,
                0.0,
                i_box * (4 * hx * hx + 4 * hz * hz),
                0.0,
                0.0,
                0.0,
                i_box * (4 * hx * hx + 4 * hy * hy),
            )
            ob = self.objects[w]
            if ob.ycb_id not in geometry_cache:
                geo = load_object_geometry(ob)
                meshes = [newton.Mesh(v, f.reshape(-1), compute_inertia=False) for v, f in geo.collision_parts]
                geometry_cache[ob.ycb_id] = (geo, meshes)
                # object origin height above the platform top so that its lowest point rests 2 mm above it
                self._object_lift[ob.ycb_id] = 0.002 - min(float(v[:, 2].min()) for v, _ in geo.collision_parts)
            geo, meshes = geometry_cache[ob.ycb_id]
            obj = main.add_body(
                xform=wp.transform((px, py, pz + hz + self._object_lift[ob.ycb_id]), wp.quat_identity()),
                mass=geo.mass_kg,
                com=wp.vec3(*geo.com_m),
                inertia=wp.mat33(*np.asarray(geo.inertia_kgm2, dtype=float).ravel()),
                label=f"object_{ob.ycb_id}",
                lock_inertia=True,
            )
            ocfg = newton.ModelBuilder.ShapeConfig(density=0.0, mu=cfg.object_friction, gap=cfg.contact_gap)
            for mesh in meshes:
                main.add_shape_convex_hull(obj, mesh=mesh, cfg=ocfg)
            if cfg.terrain.mode != "flat":
                _filter_ground(add_terrain(main, cfg.terrain, shared_asset=use_c), off_ground)
            else:
                _filter_ground(None, off_ground)
            main.end_world()
        if cfg.terrain.mode == "flat":
            plane = main.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(mu=cfg.friction, gap=cfg.contact_gap))
            for shape in plane_filtered:
                main.add_shape_collision_filter_pair(plane, shape)
        import warnings

        with warnings.catch_warnings():  # the worlds' terrain heightfields never meet (one per world)
            warnings.filterwarnings("ignore", message=r"Heightfield-vs-heightfield collision is not supported")
            self.model = model = main.finalize(device=self.device)
        if model.world_count != n:
            raise RuntimeError(f"expected {n} worlds, model has {model.world_count}")
        self.bodies_per_world = model.body_count // n
        self.coords_per_world = model.joint_coord_count // n
        self.dofs_per_world = model.joint_dof_count // n
        self.platform_body = self.robot_bodies if cfg.with_objects else -1
        self.object_body = self.robot_bodies + 1 if cfg.with_objects else -1
        self.ee_body = self.body_index[rc.EE_BODY]
        self.ee_offset = wp.vec3(*spec["frames"]["ee"]["pos"])

        import contextlib

        from dqwarp.physics_c import capture_compiled_specs

        # the MuJoCo C backend recompiles the MjSpec Newton compiles (and does not keep). mujoco_warp raises the
        # contact slots to the initial state's contact count (24 in the benchmark's scene) with a NewtonWarning on
        # every start: recorded as ``nconmax_effective`` instead of printed
        with (
            capture_compiled_specs() if use_c else contextlib.nullcontext([]) as compiled,
            warnings.catch_warnings(),
        ):
            warnings.filterwarnings("ignore", message=r".*Value for nconmax is changed")
            self.solver = newton.solvers.SolverMuJoCo(
                model,
                nconmax=cfg.nconmax,
                njmax=cfg.njmax,
                iterations=cfg.solver_iterations,
                ls_iterations=cfg.ls_iterations,
                enable_multiccd=cfg.multiccd,
                cone=cfg.contact_cone,
                impratio=cfg.contact_impratio,
            )
        mj_spec = next((sp for sp, m in compiled if m is self.solver.mj_model), None)
        self.nconmax_effective = max(cfg.nconmax, int(self.solver.mj_data.ncon))
        """Contact slots per world after mujoco_warp's adjustment (at least the initial state's contact count)."""
        self.state_0, self.state_1 = model.state(), model.state()
        self.control = model.control()
        self.terrain = None
        self.physics = None
        """The MuJoCo C backend (:class:`dqwarp.physics_c.MujocoCPhysics`), or ``None`` on mujoco_warp."""
        from dqwarp import solver_warnings

        self.solver_warning_counts = wp.zeros(solver_warnings.NUM_BITS, dtype=wp.int64, device=self.device)
        """(32,) int64: per bit of mujoco_warp's overflow bitmask (``mujoco_warp.OverflowType``, named in
        :data:`dqwarp.solver_warnings.MESSAGES`; bit 10: linesearch iterations limit reached), the (world, physics
        step) pairs that set it, counted by :meth:`step` on mujoco_warp (zeros on MuJoCo C). Read it at the end of a
        run, not per step (:mod:`dqwarp.solver_warnings`)."""
        if not use_c:
            if not solver_warnings.print_each():  # its kernels print each occurrence from this bitmask (default all)
                self.solver.mjw_model.opt.warn_overflow = 0
            tally = solver_warnings.active_tally()
            if tally is not None:
                tally.add(self.solver_warning_counts)
        if cfg.terrain.mode != "flat":
            from dqwarp.terrain import Terrain

            self.terrain = Terrain(
                model,
                self.solver,
                cfg.terrain,
                seed=cfg.seed,
                world_offset=cfg.world_offset,
                on_resample=self._upload_terrain if use_c else None,
            )
        if use_c:
            from dqwarp.physics_c import MujocoCPhysics

            self.physics = MujocoCPhysics(
                self.solver,
                mj_spec,
                cfg.dt,
                nthread=cfg.physics_threads,
                ls_iterations=cfg.c_ls_iterations,
                tolerance=cfg.c_tolerance,
                terrain_data=self.terrain.normalized if self.terrain is not None else None,
            )

        # buffers (owners allocate, kernels write)
        dev = self.device
        self._diverged = self.physics.diverged if self.physics is not None else wp.zeros(n, dtype=wp.bool, device=dev)
        self._default_q = wp.array(model.joint_q.numpy().reshape(n, -1), dtype=float, device=dev)
        root0 = np.zeros((n, 7), dtype=np.float32)
        root0[:, 2] = cfg.base_height
        root0[:, 6] = 1.0
        self.spawn_root = wp.array(root0, dtype=float, device=dev)
        """Robot base pose used by :meth:`reset` (N, 7); the task may rewrite it before a reset."""
        self.spawn_platform = wp.array(
            np.tile(np.array(cfg.platform_pos, np.float32), (n, 1)), dtype=wp.vec3, device=dev
        )
        """Platform centre used by :meth:`reset` (N,) vec3 [m]."""
        obj_z = np.array(
            [pz + 0.5 * cfg.platform_size[2] + self._object_lift[o.ycb_id] for o in self.objects] or [0.0] * n,
            np.float32,
        )
        self.spawn_object = wp.array(
            np.stack([np.full(n, px), np.full(n, py), obj_z], 1).astype(np.float32), dtype=wp.vec3, device=dev
        )
        """Object centre used by :meth:`reset` (N,) vec3 [m]."""
        self.platform_ref_pos = wp.array(self.spawn_platform.numpy(), dtype=wp.vec3, device=dev)
        """Platform reference position (N,) vec3 [m], tracked by the PD wrench each physics step."""
        self.platform_ref_vel = wp.zeros(n, dtype=wp.vec3, device=dev)
        """Platform reference velocity (N,) vec3 [m/s]."""
        self.platform_ref_quat = wp.array(np.tile([0, 0, 0, 1], (n, 1)).astype(np.float32), dtype=wp.quat, device=dev)
        """Platform reference orientation (N,) quat (x, y, z, w)."""
        self._root_pose = wp.zeros((n, 7), dtype=float, device=dev)
        self._root_vel = wp.zeros((n, 6), dtype=float, device=dev)
        nj = len(self.joint_names)
        self._dof_pos = wp.zeros((n, nj), dtype=float, device=dev)
        self._dof_vel = wp.zeros((n, nj), dtype=float, device=dev)
        self._ee_pose = wp.zeros((n, 7), dtype=float, device=dev)
        self._platform_pose = wp.zeros((n, 7), dtype=float, device=dev)
        self._object_pose = wp.zeros((n, 7), dtype=float, device=dev)
        self._nonfinite = wp.zeros(n, dtype=wp.bool, device=dev)
        self._all_mask = wp.array(np.ones(n, dtype=bool), dtype=wp.bool, device=dev)
        self.gathered = gathered_state(
            root_pose=self._root_pose,
            root_vel=self._root_vel,
            dof_pos=self._dof_pos,
            dof_vel=self._dof_vel,
            ee_pose=self._ee_pose,
            platform_pose=self._platform_pose,
            object_pose=self._object_pose,
        )
        """The buffers above as one :class:`dqwarp.kernels.world.GatheredState`, for the task kernels that read
        them (built once; the arrays are the World's, written at the end of every :meth:`step`)."""

        self.root_pose = wp.to_torch(self._root_pose)
        self.root_vel = wp.to_torch(self._root_vel)
        self.dof_pos = wp.to_torch(self._dof_pos)
        self.dof_vel = wp.to_torch(self._dof_vel)
        self.ee_pose = wp.to_torch(self._ee_pose)
        self.platform_pose = wp.to_torch(self._platform_pose)
        self.object_pose = wp.to_torch(self._object_pose)
        self.nonfinite = wp.to_torch(self._nonfinite)
        target = wp.to_torch(self.control.joint_target_q).view(n, self.coords_per_world)
        self.joint_target = target[:, 7 : self.robot_coords]
        self.body_q = wp.to_torch(self.state_0.body_q).view(n, self.bodies_per_world, 7)
        """All body poses (N, bodies_per_world, 7) of the current state (robot bodies first)."""
        self.body_qd = wp.to_torch(self.state_0.body_qd).view(n, self.bodies_per_world, 6)
        """All body velocities (N, bodies_per_world, 6): linear [m/s] then angular [rad/s], world frame."""
        self.default_dof_pos = torch.tensor(
            [jspec[name]["default_rad"] for name in self.joint_names], dtype=torch.float32, device=target.device
        )
        """Default joint angles (19,) [rad], Newton order."""

        self.reset(self._all_mask)
        self._graph = None
        self._simulate()  # warm-up: compiles kernels and fills the solver's lazy buffers
        self.reset(self._all_mask)
        if cfg.capture:
            self.capture()
        self.step_count = 0

    def _upload_terrain(self, mask) -> None:
        if self.physics is not None:  # None while the terrain draws its first heights
            self.physics.upload_terrain(mask)

    def notify_model_changed(self, flags) -> None:
        """Propagate changed Newton model fields (``newton.ModelFlags``) to the physics backend's model."""
        self.solver.notify_model_changed(flags)
        if self.physics is not None:
            self.physics.sync_model()

    # ------------------------------------------------------------------ stepping
    def capture(self) -> None:
        """Record the control step (every substep, the substep hook included) as the Warp graph that :meth:`step`
        replays. Warm the step up first (one eager step compiles the kernels and fills the solver's lazy buffers).
        An owner whose hook needs state built on the world constructs it with ``capture=False`` and calls this
        when that state exists. On the MuJoCo C backend, whose batch steps from the host, the graph is split at
        every physics step (:meth:`dqwarp.physics_c.MujocoCPhysics.capture`)."""
        if self.physics is not None:
            self.physics.capture(self._simulate)
            return
        with wp.ScopedCapture(device=self.device) as cap:
            self._simulate()
        self._graph = cap.graph

    def _simulate(self) -> None:
        kp, kd, kpa, kda = self.cfg.platform_gains
        g = 9.81
        for _ in range(self.cfg.substeps):
            if self._substep_hook is not None:
                self._substep_hook(self.state_0)
            if self.platform_body < 0:
                self._step_solver()
                continue
            wp.launch(
                kw.apply_platform_wrench_kernel,
                dim=self.num_worlds,
                inputs=[
                    self.state_0.body_q,
                    self.state_0.body_qd,
                    self.platform_body,
                    self.bodies_per_world,
                    self.platform_ref_pos,
                    self.platform_ref_vel,
                    self.platform_ref_quat,
                    self.cfg.platform_mass,
                    g,
                    kp,
                    kd,
                    kpa,
                    kda,
                    self.cfg.platform_max_force,
                ],
                outputs=[self.state_0.body_f],
                device=self.device,
            )
            self._step_solver()
        self._gather()

    def _step_solver(self) -> None:
        self.solver.step(self.state_0, self.state_1, self.control, None, self.cfg.dt)
        self.state_0, self.state_1 = self.state_1, self.state_0
        if self.physics is None:  # mujoco_warp: count the step's overflows (Newton clears them before each step)
            wp.launch(
                kw.count_overflow_kernel,
                dim=self.num_worlds,
                inputs=[self.solver.mjw_data.overflow],
                outputs=[self.solver_warning_counts],
                device=self.device,
            )

    def _gather(self) -> None:
        wp.launch(
            kw.gather_world_state_kernel,
            dim=self.num_worlds,
            inputs=[
                self.state_0.joint_q,
                self.state_0.joint_qd,
                self.state_0.body_q,
                self.coords_per_world,
                self.dofs_per_world,
                self.bodies_per_world,
                self.robot_coords,
                self.ee_body,
                self.ee_offset,
                self.platform_body,
                self.object_body,
                self._diverged,
            ],
            outputs=[
                self._root_pose,
                self._root_vel,
                self._dof_pos,
                self._dof_vel,
                self._ee_pose,
                self._platform_pose,
                self._object_pose,
                self._nonfinite,
            ],
            device=self.device,
        )

    def step(self) -> None:
        """Advance every world by one control step (``substeps`` x ``dt``). No host synchronisation."""
        if self._graph is not None:
            wp.capture_launch(self._graph)
        elif self.physics is not None and self.physics.captured:
            self.physics.replay()
        else:
            self._simulate()
        self.step_count += 1

    def reset(self, mask: wp.array, resample_terrain: bool = True) -> None:
        """Reset the worlds selected by ``mask`` (N,) ``wp.bool``: default pose at the spawn poses, at rest.

        Args:
            mask: Worlds to reset.
            resample_terrain: Draw new terrain for those worlds (when it is rough). A caller that places the
                spawn poses on the new terrain resamples it first (``world.terrain.resample(mask)``) and passes
                False. Other worlds are untouched.
        """
        if resample_terrain and self.terrain is not None:
            self.terrain.resample(mask)
        wp.launch(
            kw.reset_worlds_kernel,
            dim=self.num_worlds,
            inputs=[
                mask,
                self._default_q,
                self.spawn_root,
                self.spawn_platform,
                self.spawn_object,
                self.coords_per_world,
                self.dofs_per_world,
                self.robot_coords,
            ],
            outputs=[
                self.state_0.joint_q,
                self.state_0.joint_qd,
                self.control.joint_target_q,
                self.platform_ref_pos,
                self.platform_ref_vel,
                self._diverged,
            ],
            device=self.device,
        )
        import newton

        newton.eval_fk(self.model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0)
        self._gather()

    def reset_nonfinite(self) -> None:
        """Reset the worlds flagged in :attr:`nonfinite` (kernels only, no host sync)."""
        self.reset(self._nonfinite)

    @property
    def sim_time(self) -> float:
        """Simulated time since construction [s]."""
        return self.step_count * self.cfg.substeps * self.cfg.dt

    def __repr__(self) -> str:
        return (
            f"World(num_worlds={self.num_worlds}, device={self.device}, physics={self.physics_backend}, "
            f"terrain={self.cfg.terrain.mode}, "
            f"dt={self.cfg.dt}, substeps={self.cfg.substeps}, "
            f"captured={self._graph is not None or (self.physics is not None and self.physics.captured)})"
        )
