"""Per-world rough terrain: one Newton heightfield per world, resampled in place at episode resets.

How the heights reach the physics. :func:`add_terrain` gives every world its own :class:`newton.Heightfield`
(0 to ``max_height_m``, normalised to [0, 1] by Newton). ``SolverMuJoCo`` sees that the worlds' heightfields
differ, so it registers one MuJoCo hfield asset per world and sets the per-world ``geom_dataid`` to it. After
``mujoco_warp.put_model`` the heights of world ``w`` are ``nrow * ncol`` normalised floats at
``mjw_model.hfield_data[hfield_adr[id_w]:]``, scaled by ``hfield_size[id_w][2]`` (= ``max_height_m``) in the
collision kernels. :class:`Terrain` overwrites those floats (and Newton's ``Model.heightfield_elevations`` copy)
with kernels only, so a captured physics graph reads the new terrain on its next replay. Nothing else depends on
the data: the hfield geom bounds (``geom_aabb``, ``geom_rbound``) come from the fixed asset size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import newton
import numpy as np
import warp as wp

from dqwarp.kernels.terrain import (
    sample_terrain_nodes_kernel,
    seed_terrain_rng_kernel,
    write_terrain_heights_kernel,
)

__all__ = ["TERRAIN_MODES", "Terrain", "TerrainConfig", "add_terrain", "make_terrain_cfg"]

TERRAIN_MODES = ("flat", "rough")
"""Valid values of :attr:`TerrainConfig.mode`."""


@dataclass(frozen=True, kw_only=True)
class TerrainConfig:
    """Terrain of one world: a square grid of heights centred at the world origin.

    Attributes:
        mode: ``"rough"`` (random uniform heights, resampled at each reset) or ``"flat"`` (all heights zero).
        max_height_m: Largest terrain height [m]; heights lie in [0, max_height_m]. Also the height range of the
            heightfield asset in flat mode.
        size_m: Terrain extent along (x, y) [m]; each must be a whole number of ``cell_m``. Nothing supports a body
            beyond it. The default 16 x 16 m keeps every robot on it: at 8 x 8 m every fall of the LLP's evaluation
            (29 in 128 episodes of 10 s, LLP iteration 5000 of run v21) was a robot that had walked off the
            edge (all at |x| or |y| of 3.8-4.2 m, none before 3.8 s), and so were training terminations.
        cell_m: Grid spacing of the heightfield [m].
        sample_cell_m: Spacing of the lattice on which random heights are drawn [m], at least ``cell_m``. The
            lattice is interpolated bilinearly onto the grid, so a coarser lattice gives gentler slopes (the
            "downsampled scale" of legged_gym's random uniform terrain). Equal to ``cell_m``: one independent
            height per grid node.
        height_step_m: Height quantum [m]: heights are drawn from 0, step, 2 step, ... up to ``max_height_m``.
            0 draws continuous heights.
    """

    mode: str = "rough"
    max_height_m: float = 0.1
    size_m: tuple[float, float] = (16.0, 16.0)
    cell_m: float = 0.1
    sample_cell_m: float = 0.2
    height_step_m: float = 0.005

    def __post_init__(self):
        if self.mode not in TERRAIN_MODES:
            raise ValueError(f"TerrainConfig.mode must be one of {TERRAIN_MODES}, got {self.mode!r}")
        if not self.max_height_m > 0.0:
            raise ValueError(f"TerrainConfig.max_height_m must be positive, got {self.max_height_m}")
        if len(self.size_m) != 2 or not all(s > 0.0 for s in self.size_m):
            raise ValueError(f"TerrainConfig.size_m must be two positive lengths, got {self.size_m}")
        if not self.cell_m > 0.0:
            raise ValueError(f"TerrainConfig.cell_m must be positive, got {self.cell_m}")
        for size in self.size_m:
            cells = size / self.cell_m
            if cells < 1.0 or abs(cells - round(cells)) > 1.0e-6 * cells:
                raise ValueError(f"TerrainConfig.size_m {self.size_m} must be whole multiples of cell_m {self.cell_m}")
        if not self.sample_cell_m >= self.cell_m:
            raise ValueError(
                f"TerrainConfig.sample_cell_m must be at least cell_m {self.cell_m}, got {self.sample_cell_m}"
            )
        if not 0.0 <= self.height_step_m <= self.max_height_m:
            raise ValueError(f"TerrainConfig.height_step_m must lie in [0, max_height_m], got {self.height_step_m}")

    @property
    def grid_shape(self) -> tuple[int, int]:
        """Heightfield nodes (nrow, ncol): rows along y, columns along x."""
        return round(self.size_m[1] / self.cell_m) + 1, round(self.size_m[0] / self.cell_m) + 1

    @property
    def half_extent_m(self) -> tuple[float, float]:
        """Half extents (x, y) [m]."""
        return 0.5 * self.size_m[0], 0.5 * self.size_m[1]

    @property
    def lattice_shape(self) -> tuple[int, int]:
        """Sampling-lattice nodes (rows, cols), enough to cover the grid."""
        rows = math.ceil(self.size_m[1] / self.sample_cell_m - 1.0e-6) + 1
        cols = math.ceil(self.size_m[0] / self.sample_cell_m - 1.0e-6) + 1
        return rows, cols


def make_terrain_cfg(**overrides) -> TerrainConfig:
    """Build the default terrain (rough, 0-0.1 m, 16 x 16 m, 0.1 m cells) with field overrides.

    Args:
        **overrides: :class:`TerrainConfig` fields to change, e.g. ``mode="flat"``.

    Returns:
        The validated configuration.
    """
    return TerrainConfig(**overrides)


def add_terrain(
    builder: newton.ModelBuilder,
    cfg: TerrainConfig,
    *,
    shape_cfg: newton.ModelBuilder.ShapeConfig | None = None,
    shared_asset: bool = False,
) -> int:
    """Add the terrain heightfield of the builder's current world, centred at the world origin.

    Call it once per world between ``builder.begin_world()`` and ``builder.end_world()``. It refuses a builder
    outside a world context, such as a sub-builder meant for ``replicate()``, whose copies would all share one
    heightfield asset.

    In rough mode the initial heights are a placeholder, uniform random and seeded by the world index, so that
    every world's heightfield differs and ``SolverMuJoCo`` gives each world its own asset. :class:`Terrain`
    overwrites them with its seeded terrain when it is constructed. In flat mode all heights are zero.

    Args:
        builder: Builder inside a world context.
        cfg: Terrain configuration.
        shape_cfg: Contact properties of the terrain; ``builder.default_shape_cfg`` if ``None``.
        shared_asset: Start every world's heights at zero, so that ``SolverMuJoCo`` compiles one heightfield asset
            for all worlds (the MuJoCo C backend, whose per-world models each hold their own heights).

    Returns:
        Index of the heightfield shape.
    """
    world = builder.current_world
    if world < 0:
        raise ValueError("add_terrain() must be called inside builder.begin_world() / end_world()")
    nrow, ncol = cfg.grid_shape
    half_x, half_y = cfg.half_extent_m
    if cfg.mode == "rough" and not shared_asset:
        data = np.random.default_rng(world).uniform(0.0, 1.0, size=(nrow, ncol))
    else:
        data = np.zeros((nrow, ncol))
    heightfield = newton.Heightfield(
        data=data, nrow=nrow, ncol=ncol, hx=half_x, hy=half_y, min_z=0.0, max_z=cfg.max_height_m
    )
    return builder.add_shape_heightfield(heightfield=heightfield, cfg=shape_cfg, label="terrain")


class Terrain:
    """Owner of the per-world terrain heights, their RNG and their resampling.

    Construction finds each world's heightfield in the Newton model and in the mujoco_warp model (host reads,
    once), seeds one RNG state per world with ``wp.rand_init(seed, world)`` and samples every world's terrain.
    :meth:`resample` then only launches kernels into preallocated arrays, so it may run between replays of a
    captured physics graph (or inside a captured graph of its own).

    Attributes:
        cfg: Terrain configuration.
        num_worlds: Number of worlds.
        device: Device of the model and of every array here.
        heights: Grid heights [m], shape (num_worlds, nrow, ncol), rows along y. Written by :meth:`resample`;
            treat as read-only (``wp.to_torch(terrain.heights)`` is a zero-copy torch view). Pass it, with
            :attr:`half_extent_m`, to ``dqwarp.kernels.terrain.terrain_height`` in other kernels.
        rng_state: Per-world RNG state, shape (num_worlds,).
        scale: Per-world roughness in [0, 1], shape (num_worlds,), 1 at construction: the next :meth:`resample`
            of world ``w`` draws heights in [0, scale[w] * max_height_m]. Written by a terrain curriculum.
    """

    def __init__(
        self,
        model: newton.Model,
        solver: newton.solvers.SolverMuJoCo,
        cfg: TerrainConfig,
        seed: int = 0,
        world_offset: int = 0,
        on_resample=None,
    ):
        """Bind the terrain to a finalized model and its MuJoCo solver and sample the initial terrain.

        Args:
            model: Model with one :func:`add_terrain` heightfield per world.
            solver: ``SolverMuJoCo`` built on ``model`` with ``use_mujoco_cpu=False``.
            cfg: The configuration the heightfields were built with.
            seed: RNG seed; equal seeds give equal terrains.
            world_offset: Global index of the model's first world: world ``w`` is seeded with
                ``wp.rand_init(seed, world_offset + w)``, so a shard of a larger set of worlds draws the same terrain.
            on_resample: ``None``: the heights go into ``solver.mjw_model.hfield_data`` (mujoco_warp; one asset per
                world). Otherwise the worlds share one asset (:func:`add_terrain` with ``shared_asset=True``), the
                normalised heights go into :attr:`normalized` (num_worlds, nrow * ncol) instead, and
                ``on_resample(mask)`` is called after every resample with the resampled worlds' mask (``None``:
                all); the MuJoCo C backend copies them into its models there.
        """
        if not isinstance(solver, newton.solvers.SolverMuJoCo) or solver.use_mujoco_cpu:
            raise TypeError("Terrain needs a SolverMuJoCo running mujoco_warp (use_mujoco_cpu=False)")
        self.cfg = cfg
        self.num_worlds = model.world_count
        self.device = model.device
        shapes = self._find_terrain_shapes(model)
        elevation_adr = self._find_elevation_addresses(model, shapes)
        self._elevations = model.heightfield_elevations
        nrow, ncol = cfg.grid_shape
        self._on_resample = on_resample
        self.normalized = None
        """Normalised heights (num_worlds, nrow * ncol) in [0, 1], or ``None`` (they live in mujoco_warp's model)."""
        if on_resample is None:
            hfield_adr = self._find_hfield_addresses(solver, shapes)
            self._hfield_data = solver.mjw_model.hfield_data
        else:
            hfield_adr = np.arange(self.num_worlds) * (nrow * ncol)
            self.normalized = wp.zeros((self.num_worlds, nrow * ncol), dtype=wp.float32, device=self.device)
            self._hfield_data = self.normalized.flatten()

        self.heights = wp.zeros((self.num_worlds, nrow, ncol), dtype=wp.float32, device=self.device)
        self.rng_state = wp.zeros(self.num_worlds, dtype=wp.uint32, device=self.device)
        self.scale = wp.ones(self.num_worlds, dtype=wp.float32, device=self.device)
        self._nodes = wp.zeros((self.num_worlds, *cfg.lattice_shape), dtype=wp.float32, device=self.device)
        self._hfield_adr = wp.array(hfield_adr, dtype=wp.int32, device=self.device)
        self._elevation_adr = wp.array(elevation_adr, dtype=wp.int32, device=self.device)
        self._all_worlds = wp.full(self.num_worlds, True, dtype=wp.bool, device=self.device)

        # seed the global worlds [0, offset + N) and keep this model's [offset, offset + N)
        states = self.rng_state
        if world_offset:
            states = wp.zeros(world_offset + self.num_worlds, dtype=wp.uint32, device=self.device)
        wp.launch(seed_terrain_rng_kernel, dim=states.shape[0], inputs=[seed], outputs=[states], device=self.device)
        if world_offset:
            wp.copy(self.rng_state, states, src_offset=world_offset, count=self.num_worlds)
        self.resample()

    @property
    def half_extent_m(self) -> tuple[float, float]:
        """Half extents (x, y) [m] of every world's terrain."""
        return self.cfg.half_extent_m

    def resample(self, env_mask: wp.array | None = None) -> None:
        """Draw new terrain for the masked worlds and write it where the solver reads it.

        Only launches kernels; no allocation and no host read. The next physics step uses the new heights.
        Bodies resting on a resampled world's terrain are not moved: reset them in the same step.

        Args:
            env_mask: ``wp.array[wp.bool]`` of shape (num_worlds,), True for worlds to resample; ``None`` means
                all worlds.
        """
        mask = self._all_worlds if env_mask is None else env_mask
        if mask.dtype != wp.bool or mask.shape != (self.num_worlds,):
            raise ValueError(f"env_mask must be a wp.array[wp.bool] of shape ({self.num_worlds},)")
        cfg = self.cfg
        if cfg.mode == "rough":
            wp.launch(
                sample_terrain_nodes_kernel,
                dim=self.num_worlds,
                inputs=[mask, cfg.max_height_m, cfg.height_step_m, self.scale],
                outputs=[self.rng_state, self._nodes],
                device=self.device,
            )
        wp.launch(
            write_terrain_heights_kernel,
            dim=self.heights.shape[:2],
            inputs=[
                mask,
                self._nodes,
                cfg.sample_cell_m,
                cfg.cell_m,
                cfg.cell_m,
                1.0 / cfg.max_height_m,
                self._hfield_adr,
                self._elevation_adr,
            ],
            outputs=[self.heights, self._hfield_data, self._elevations],
            device=self.device,
        )
        if self._on_resample is not None:
            self._on_resample(env_mask)

    def _find_terrain_shapes(self, model: newton.Model) -> np.ndarray:
        """Return the heightfield shape of each world, shape (num_worlds,), checked against the config."""
        hfield_shapes = np.flatnonzero(model.shape_type.numpy() == int(newton.GeoType.HFIELD))
        worlds = model.shape_world.numpy()[hfield_shapes]
        counts = np.bincount(worlds[worlds >= 0], minlength=self.num_worlds)
        if np.any(worlds < 0) or np.any(counts != 1):
            raise ValueError(
                f"Terrain needs exactly one heightfield in every world (found per world: {counts.tolist()}, "
                f"global: {int(np.sum(worlds < 0))}); add it with add_terrain() inside each world"
            )
        shapes = hfield_shapes[np.argsort(worlds)]
        nrow, ncol = self.cfg.grid_shape
        half_x, half_y = self.cfg.half_extent_m
        expected = (nrow, ncol, half_x, half_y, 0.0, self.cfg.max_height_m)
        for shape in shapes:
            hf = model.shape_source[shape]
            found = (hf.nrow, hf.ncol, hf.hx, hf.hy, hf.min_z, hf.max_z)
            if found[:2] != expected[:2] or not np.allclose(found[2:], expected[2:]):
                raise ValueError(
                    f"heightfield of shape {shape} has (nrow, ncol, hx, hy, min_z, max_z) = {found}, but the "
                    f"TerrainConfig gives {expected}; build the model with add_terrain() and the same config"
                )
        if not np.allclose(model.shape_scale.numpy()[shapes], 1.0):
            raise ValueError("terrain heightfields must be added with unit scale")
        return shapes

    def _find_hfield_addresses(self, solver: newton.solvers.SolverMuJoCo, shapes: np.ndarray) -> np.ndarray:
        """Return the start of each world's heights in ``mjw_model.hfield_data``, shape (num_worlds,)."""
        mjw = solver.mjw_model
        geom_to_shape = solver.mjc_geom_to_newton_shape.numpy()
        if geom_to_shape.shape[0] != self.num_worlds:
            raise ValueError("Terrain needs SolverMuJoCo(separate_worlds=True) with one MuJoCo world per world")
        geom_dataid = mjw.geom_dataid.numpy()
        adr, nrow, ncol = mjw.hfield_adr.numpy(), mjw.hfield_nrow.numpy(), mjw.hfield_ncol.numpy()
        size_z = mjw.hfield_size.numpy()[:, 2]
        hfield_ids = np.empty(self.num_worlds, dtype=np.int64)
        for world, shape in enumerate(shapes):
            geoms = np.flatnonzero(geom_to_shape[world] == shape)
            if geoms.size != 1:
                raise ValueError(f"the terrain of world {world} is not a MuJoCo geom (is its collision disabled?)")
            hfield_ids[world] = geom_dataid[world % geom_dataid.shape[0], geoms[0]]
        if self.cfg.mode == "rough" and np.unique(hfield_ids).size != self.num_worlds:
            raise ValueError(
                "worlds share a MuJoCo heightfield asset, so their terrain cannot differ; call add_terrain() "
                "inside each begin_world()/end_world() instead of replicating a builder that holds it"
            )
        nrow_cfg, ncol_cfg = self.cfg.grid_shape
        if np.any(nrow[hfield_ids] != nrow_cfg) or np.any(ncol[hfield_ids] != ncol_cfg):
            raise ValueError("MuJoCo heightfield grid does not match the TerrainConfig")
        if not np.allclose(size_z[hfield_ids], self.cfg.max_height_m):
            raise ValueError("MuJoCo heightfield height range does not match TerrainConfig.max_height_m")
        return adr[hfield_ids]

    def _find_elevation_addresses(self, model: newton.Model, shapes: np.ndarray) -> np.ndarray:
        """Return the start of each world's heights in ``model.heightfield_elevations``, shape (num_worlds,)."""
        index = model.shape_heightfield_index.numpy()[shapes]
        return model.heightfield_data.numpy()["data_offset"][index]
