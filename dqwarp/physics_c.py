"""The MuJoCo C physics backend of :class:`~dqwarp.world.World`: Newton's model, stepped by ``mujoco.batch``.

Newton builds the model and its ``SolverMuJoCo`` converts it, as on the mujoco_warp backend; every step still runs
Newton's push (Newton state and control into MuJoCo's ``qpos``/``qvel``/``ctrl``/``xfrc_applied``, Warp kernels)
and pull (MuJoCo's coordinates back into the Newton state and its forward kinematics, Warp kernels). Only the
integration moves: instead of ``mujoco_warp.step`` on the float32 ``mjw_data``, a Warp kernel copies each world's
inputs into its row of a ``mujoco.batch.Batch`` (float64, one ``MjData`` per thread, C thread pool), the batch
runs one ``mj_step`` per world, and a second kernel copies ``qpos``/``qvel`` back. The batch's state rows are
wrapped by Warp without a copy, so nothing passes through numpy on the way.

Each world runs on its own ``MjModel``, a copy of the one Newton compiled (``solver.mj_model``), which already holds
the meshes of every object in the scene. Its per-world fields (masses, inertias, COMs, friction, gains, gravity
compensation, the object's geoms: ``geom_dataid``, sizes, bounds) are copied from mujoco_warp's per-world model
arrays, so randomisation and per-world objects reach both backends the same way; geoms that pad a world's object to
the layout of the largest one (mesh geoms without a mesh) are kept out of collision. The terrain is one shared
heightfield asset in the compiled model; each world's copy holds its own heights, which :class:`~dqwarp.terrain.
Terrain` writes after every resample (:meth:`MujocoCPhysics.upload_terrain`).

Precision: MuJoCo C integrates in float64, but Newton's state is float32 and is pushed into the batch every physics
step, so the state is rounded to float32 once per step (the warm start stays float64 inside the batch).
"""

from __future__ import annotations

import contextlib
import copy

import numpy as np
import warp as wp

from dqwarp.kernels import world as kw

__all__ = ["CONTACT_ROLES", "MujocoCPhysics", "PER_WORLD_FIELD_PREFIXES", "capture_compiled_specs"]

PER_WORLD_FIELD_PREFIXES = ("body_", "geom_", "dof_", "jnt_", "actuator_", "eq_", "pair_", "tendon_", "site_")
"""MjModel fields copied per world from mujoco_warp's per-world arrays (plus ``qpos0`` and ``qpos_spring``)."""

_SOLVER_OPTIONS = ("iterations", "ls_tolerance", "ccd_iterations", "ccd_tolerance", "noslip_iterations",
                   "noslip_tolerance", "cone", "solver", "integrator")
"""Solver options taken from mujoco_warp's model (the compiled ``MjModel`` holds the same ``impratio``)."""


@contextlib.contextmanager
def capture_compiled_specs():
    """Keep every ``(MjSpec, MjModel)`` that ``mujoco.MjSpec.compile`` makes inside the block (a list).

    Newton's ``SolverMuJoCo`` compiles its model from an ``MjSpec`` it does not keep; the MuJoCo C backend needs it
    to compile the mesh data of every world's object (:func:`_compile_c_model`)."""
    import mujoco

    compiled: list = []
    original = mujoco.MjSpec.compile

    def compile_and_keep(spec, *args, **kwargs):
        model = original(spec, *args, **kwargs)
        compiled.append((spec, model))
        return model

    mujoco.MjSpec.compile = compile_and_keep
    try:
        yield compiled
    finally:
        mujoco.MjSpec.compile = original


CONTACT_ROLES = ("fixed_jaw", "moving_jaw", "platform", "ground")
"""Columns of :meth:`MujocoCPhysics.object_contacts`: what the object touches."""

_FIXED_JAW_BODY, _MOVING_JAW_BODY = "link06", "gripperMover"


def _compile_c_model(spec, model):
    """Recompile ``model`` (compiled from ``spec``) for MuJoCo C: every mesh's collision data, the object's contacts.

    MuJoCo compiles collision data (convex hull graph, polygons for multi-point contacts) only for meshes that a geom
    uses, and Newton's model uses world 0's object only: one geom per unused mesh is added to the last body, so the
    new geoms come after all others and every index of ``model`` stays valid; they are kept out of collision. When
    the last body is the object (a world with objects), contact sensors ("found": the number of contacts) between
    the object and each of :data:`CONTACT_ROLES` are added: the fixed jaw's box geoms (not the wrist's capsule), the
    moving jaw's body, the platform's body, the world body (terrain or plane).

    Returns:
        The model and the sensor columns (len(CONTACT_ROLES), k) int32 of each role, -1 padded (k = 0 without
        an object).
    """
    import mujoco

    def name(kind, i):
        return mujoco.mj_id2name(model, kind, i) or ""

    spec = spec.copy()
    last_name = name(mujoco.mjtObj.mjOBJ_BODY, model.nbody - 1)
    last = spec.body(last_name)
    unused = [i for i in range(model.nmesh) if model.mesh_graphadr[i] < 0 or model.mesh_polynum[i] == 0]
    for i in unused:
        last.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name(mujoco.mjtObj.mjOBJ_MESH, i),
                      contype=1, conaffinity=1, mass=0.0, group=5)
    roles: list[list[int]] = [[] for _ in CONTACT_ROLES]
    if last_name.startswith("object"):
        bodies = [name(mujoco.mjtObj.mjOBJ_BODY, b) for b in range(model.nbody)]
        fixed = [bodies.index(bn) for bn in bodies if bn.endswith(_FIXED_JAW_BODY)]
        jaws = [g for g in range(model.ngeom)
                if model.geom_bodyid[g] in fixed and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
        targets = [(0, mujoco.mjtObj.mjOBJ_GEOM, name(mujoco.mjtObj.mjOBJ_GEOM, g)) for g in jaws]
        targets += [(1, mujoco.mjtObj.mjOBJ_BODY, bn) for bn in bodies if bn.endswith(_MOVING_JAW_BODY)]
        targets += [(2, mujoco.mjtObj.mjOBJ_BODY, "platform"), (3, mujoco.mjtObj.mjOBJ_BODY, "world")]
        for role, kind, target in targets:
            sensor = spec.add_sensor(type=mujoco.mjtSensor.mjSENS_CONTACT, objtype=kind, objname=target,
                                     reftype=mujoco.mjtObj.mjOBJ_BODY, refname=last_name)
            sensor.intprm[0] = 1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND)
            sensor.intprm[1] = 0  # no reduction
            sensor.intprm[2] = 1  # one contact's data: "found" still counts them all
            roles[role].append(len(spec.sensors) - 1)
        if not all(roles):
            raise RuntimeError(f"the MuJoCo model lacks a body for the contact roles {CONTACT_ROLES}: {roles}")
    full = spec.compile()
    ng = model.ngeom
    sizes = ("nq", "nv", "nu", "nbody", "nmesh")
    same = all(getattr(full, k) == getattr(model, k) for k in sizes)
    if not same or full.ngeom != ng + len(unused) or not np.array_equal(full.geom_bodyid[:ng], model.geom_bodyid):
        raise RuntimeError("recompiling the MuJoCo model with all meshes changed its layout")
    full.geom_contype[ng:] = 0
    full.geom_conaffinity[ng:] = 0
    full.geom_rbound[ng:] = 0.0
    width = max((len(r) for r in roles), default=0)
    columns = np.full((len(CONTACT_ROLES), width), -1, np.int32)
    for role, sensors in enumerate(roles):
        columns[role, : len(sensors)] = [full.sensor_adr[i] for i in sensors]
    return full, columns


class MujocoCPhysics:
    """MuJoCo C batches behind a ``SolverMuJoCo``: owns the per-world ``MjModel`` copies, the batch and its views.

    After construction, ``solver.step`` integrates with MuJoCo C instead of mujoco_warp (the solver's integration
    step is replaced on this instance only); everything before and after it is Newton's.

    Args:
        solver: Newton's ``SolverMuJoCo`` of the world (mujoco_warp data and model, ``separate_worlds``).
        spec: The ``MjSpec`` that ``solver.mj_model`` was compiled from (:func:`capture_compiled_specs`).
        dt: Physics step [s].
        nthread: Threads of the batch's pool (1 runs on the calling thread).
        ls_iterations: MuJoCo C's line-search iterations (its default, 50). The other solver settings are
            mujoco_warp's (``WorldConfig``) but for this and ``tolerance``: its 10 line-search iterations leave
            MuJoCo C's Newton solver stopping early on elliptic cones at a high ``impratio`` (measured: a cube
            resting on the gripper's fixed jaw, impratio 50, thrown off at 6 m/s with a final gradient of 192;
            20 iterations suffice there).
        tolerance: MuJoCo C's solver tolerance (its default, 1e-8; mujoco_warp's float32 solver stops at 1e-6).
            At 1e-6 the wood block ``070-b`` resting on the platform crept at 3.6 cm/s after 1.5 s (mujoco_warp
            2.0 cm/s, 1e-8 0.4 cm/s).
        terrain_data: ``None`` (no per-world terrain), or the (num_worlds, nrow * ncol) float32 array into which
            :class:`~dqwarp.terrain.Terrain` writes each world's normalised heights; the compiled model must hold
            exactly one heightfield, shared by all worlds.
    """

    def __init__(
        self,
        solver,
        spec,
        dt: float,
        nthread: int = 1,
        terrain_data: wp.array | None = None,
        ls_iterations: int = 50,
        tolerance: float = 1e-8,
    ):
        import mujoco
        import mujoco.batch

        self.solver = solver
        mjw_model, mjw_data = solver.mjw_model, solver.mjw_data
        self.num_worlds = n = mjw_data.qpos.shape[0]
        base, self._contact_columns = _compile_c_model(spec, solver.mj_model)
        base.opt.timestep = dt
        # the solver settings mujoco_warp runs with, but for MuJoCo C's own line search and tolerance (see Args)
        for name in _SOLVER_OPTIONS:
            value = getattr(mjw_model.opt, name, None)
            if value is None:
                continue
            value = value.numpy().ravel()[0] if isinstance(value, wp.array) else value
            setattr(base.opt, name, type(getattr(base.opt, name))(value))
        base.opt.ls_iterations = int(ls_iterations)
        base.opt.tolerance = float(tolerance)
        # the compiled body bounding-volume trees are world 0's object; mujoco_warp has no mid-phase either
        base.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
        if terrain_data is not None and base.nhfield != 1:
            raise ValueError(f"the MuJoCo C backend needs one shared terrain heightfield, the model has {base.nhfield}")
        self.base_model = base
        self.models = [copy.copy(base) for _ in range(n)]
        self.sync_model()
        self.batch = mujoco.batch.Batch(base, nsim=n, nthread=max(1, int(nthread)))
        self.batch.set_models(self.models)
        self.batch.reset()

        self._terrain_data = terrain_data
        if terrain_data is not None:
            self._terrain_np = terrain_data.numpy()  # a view on CPU
            self.upload_terrain(None)

        # zero-copy Warp views of the batch's state rows; offsets from the bound views (columns of a row)
        state = self.batch.state
        if not state.flags["C_CONTIGUOUS"] or state.dtype != np.float64:
            raise RuntimeError("mujoco.batch state rows must be C-contiguous float64")
        self._state = wp.array(state, dtype=wp.float64, device="cpu", copy=False)

        def column(name: str) -> int:
            view = self.batch.bind(name)
            return int((view.ctypes.data - state.ctypes.data) // state.itemsize)

        self._offsets = {k: column(k) for k in ("qpos", "qvel", "ctrl", "qfrc_applied", "xfrc_applied")}
        self._sensordata = wp.array(self.batch.bind("sensordata"), dtype=wp.float64, device="cpu", copy=False)
        self._contact_columns_wp = wp.array(self._contact_columns, dtype=wp.int32, device="cpu")
        self._warning = wp.array(self.batch.warning, dtype=wp.int32, device="cpu", copy=False)
        self.diverged = wp.zeros(n, dtype=wp.bool, device="cpu")
        """Worlds that MuJoCo C reset in place after a divergence (N,); cleared by the world's reset."""
        self._warning_seen = wp.array(self.batch.warning[:, :, 1].copy(), dtype=wp.int32, device="cpu")
        self._mjw_data = mjw_data
        self._push_inputs = [mjw_data.qpos, mjw_data.qvel, mjw_data.ctrl, mjw_data.qfrc_applied,
                             mjw_data.xfrc_applied] + [self._offsets[k] for k in ("qpos", "qvel", "ctrl",
                                                                                   "qfrc_applied", "xfrc_applied")]
        self._recording: list | None = None
        self._graphs: list | None = None
        solver._mujoco_warp_step = self.integrate

    # ------------------------------------------------------------------ model
    def sync_model(self) -> None:
        """Copy mujoco_warp's per-world model arrays into the worlds' ``MjModel`` copies (after every change that
        Newton propagated with ``notify_model_changed``), and keep padding geoms out of collision."""
        import mujoco

        mjw = self.solver.mjw_model
        n = self.num_worlds
        base = self.solver.mj_model  # the layout of mujoco_warp's arrays (the models may have more geoms)
        for name in dir(mjw):
            if not (name.startswith(PER_WORLD_FIELD_PREFIXES) or name in ("qpos0", "qpos_spring")):
                continue
            arr = getattr(mjw, name, None)
            ref = getattr(base, name, None)
            if not isinstance(arr, wp.array) or not isinstance(ref, np.ndarray) or ref.size == 0:
                continue
            lead = arr.shape[0]
            values = arr.numpy()
            if lead not in (1, n) or values.size != lead * ref.size:
                continue
            values = values.reshape(lead, *ref.shape)
            rows = ref.shape[0]
            for w, model in enumerate(self.models):
                getattr(model, name)[:rows] = values[w % lead]
        mesh = int(mujoco.mjtGeom.mjGEOM_MESH)
        for model in self.models:
            # flags the compiler derived from world 0's poses (a body's COM at its origin, a geom at its body's
            # frame, a diagonal mass matrix) need not hold for other worlds' objects: 0 is always correct
            model.body_sameframe[:] = 0
            model.geom_sameframe[:] = 0
            model.body_simple[:] = 0
            model.dof_simplenum[:] = 0
            pad = (model.geom_type == mesh) & (model.geom_dataid < 0)
            model.geom_contype[pad] = 0
            model.geom_conaffinity[pad] = 0
            model.geom_rbound[pad] = 0.0

    def upload_terrain(self, mask: wp.array | None) -> None:
        """Copy the normalised heights of the masked worlds (all when ``None``) into their models' heightfield.

        A host loop over the masked worlds (on the CPU, the mask and the heights are read in place)."""
        if self._terrain_data is None:
            return
        worlds = range(self.num_worlds) if mask is None else np.flatnonzero(mask.numpy())
        for w in worlds:
            self.models[w].hfield_data[:] = self._terrain_np[w]

    @property
    def has_object_contacts(self) -> bool:
        """Whether the model carries the object's contact sensors (a world with objects)."""
        return self._contact_columns.shape[1] > 0

    def object_contacts(self, flags: wp.array) -> None:
        """Write what each world's object touched in the last physics step into ``flags`` (N, 4) int32, columns
        :data:`CONTACT_ROLES`, 1 or 0 (MuJoCo C's contacts of the collision pass that began the step: those within
        the geoms' margin). Launches one kernel."""
        if not self.has_object_contacts:
            raise ValueError("this world has no object: its model carries no contact sensors")
        wp.launch(kw.contact_flags_from_sensors_kernel, dim=self.num_worlds,
                  inputs=[self._sensordata, self._contact_columns_wp], outputs=[flags], device="cpu")

    # ------------------------------------------------------------------ stepping
    def capture(self, simulate) -> None:
        """Record ``simulate()`` (one control step) as Warp graphs split at every ``mj_step``, for :meth:`replay`.

        The batch steps from the host, so it cannot sit inside a Warp graph: while recording, each integration
        closes the graph recorded so far (Newton's push, this backend's copy into the batch) and opens the next
        (the copy back, Newton's pull, the next substep's kernels)."""
        graphs: list = []
        self._recording = graphs
        wp.capture_begin(device="cpu")
        try:
            simulate()
        finally:
            graphs.append(wp.capture_end(device="cpu"))
            self._recording = None
        self._graphs = graphs

    @property
    def captured(self) -> bool:
        """Whether :meth:`capture` recorded the control step."""
        return self._graphs is not None

    def replay(self) -> None:
        """One control step from the graphs of :meth:`capture`, with the batch's ``mj_step`` between them."""
        graphs = self._graphs
        for graph in graphs[:-1]:
            wp.capture_launch(graph)
            self.batch.step()
        wp.capture_launch(graphs[-1])

    def integrate(self) -> None:
        """One physics step of every world: mujoco_warp's inputs into the batch, ``mj_step``, the state back."""
        wp.launch(kw.push_state_to_batch_kernel, dim=self.num_worlds, inputs=self._push_inputs,
                  outputs=[self._state], device="cpu")
        if self._recording is not None:
            self._recording.append(wp.capture_end(device="cpu"))
            wp.capture_begin(device="cpu")
        else:
            self.batch.step()
        wp.launch(
            kw.pull_state_from_batch_kernel,
            dim=self.num_worlds,
            inputs=[self._state, self._warning, self._offsets["qpos"], self._offsets["qvel"]],
            outputs=[self._warning_seen, self.diverged, self._mjw_data.qpos, self._mjw_data.qvel],
            device="cpu",
        )
