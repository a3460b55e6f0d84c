"""Tests for per-world terrain: config, kernels, and that SolverMuJoCo collides with the resampled heights."""

import re
import warnings

import newton
import numpy as np
import pytest
import warp as wp

from dqwarp.kernels.terrain import sample_terrain_height_kernel
from dqwarp.terrain import Terrain, TerrainConfig, add_terrain, make_terrain_cfg

DEVICE = "cpu"
NUM_WORLDS = 3
RADIUS = 0.05
DT = 0.005
STEPS_PER_REPLAY = 4
# Small, gentle terrain so the test is fast and a sphere settles: 2 x 2 m, lattice 0.5 m (slopes <= 0.2).
CFG = make_terrain_cfg(size_m=(2.0, 2.0), sample_cell_m=0.5)


def _build(cfg: TerrainConfig, num_worlds: int = NUM_WORLDS):
    """Build num_worlds worlds, each with a terrain and a free sphere; return (model, solver)."""
    builder = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    # Rolling friction (condim 6) lets the sphere stop on a slope instead of rolling down it.
    sphere_cfg = newton.ModelBuilder.ShapeConfig(mu=1.0, mu_rolling=0.05)
    for _ in range(num_worlds):
        builder.begin_world()
        add_terrain(builder, cfg)
        body = builder.add_body(xform=wp.transform((0.0, 0.0, 0.5), wp.quat_identity()))
        builder.add_shape_sphere(body, radius=RADIUS, cfg=sphere_cfg, custom_attributes={"mujoco:condim": 6})
        builder.end_world()
    with warnings.catch_warnings():
        # Newton warns that heightfield-vs-heightfield contacts are unsupported; worlds never touch here.
        warnings.simplefilter("ignore", newton.NewtonWarning)
        model = builder.finalize(device=DEVICE)
    return model, newton.solvers.SolverMuJoCo(model)


def _mask(*worlds: int) -> wp.array:
    return wp.array([w in worlds for w in range(NUM_WORLDS)], dtype=wp.bool, device=DEVICE)


def _snapshot(terrain: Terrain, solver, model) -> dict[str, np.ndarray]:
    """Copy every array the terrain writes, per world: shape (num_worlds, nrow * ncol) or (num_worlds,)."""
    adr = terrain._hfield_adr.numpy()
    offsets = terrain._elevation_adr.numpy()
    n = terrain.heights.shape[1] * terrain.heights.shape[2]
    # On CPU .numpy() aliases the Warp memory, hence the copies.
    hfield = solver.mjw_model.hfield_data.numpy()
    elevations = model.heightfield_elevations.numpy()
    return {
        "heights": terrain.heights.numpy().reshape(NUM_WORLDS, n).copy(),
        "hfield_data": np.stack([hfield[a : a + n] for a in adr]),
        "elevations": np.stack([elevations[o : o + n] for o in offsets]),
        "rng_state": terrain.rng_state.numpy().copy(),
    }


def _triangle_height_reference(heights, world, half_x, half_y, x, y):
    """Numpy reference of the heightfield surface: two triangles per cell, diagonal (r, c) - (r + 1, c + 1)."""
    nrow, ncol = heights.shape[1:]
    u = (np.clip(x, -half_x, half_x) + half_x) * (ncol - 1) / (2.0 * half_x)
    v = (np.clip(y, -half_y, half_y) + half_y) * (nrow - 1) / (2.0 * half_y)
    c = np.minimum(u.astype(int), ncol - 2)
    r = np.minimum(v.astype(int), nrow - 2)
    fx, fy = u - c, v - r
    h00, h10 = heights[world, r, c], heights[world, r, c + 1]
    h01, h11 = heights[world, r + 1, c], heights[world, r + 1, c + 1]
    lower = h00 + fx * (h10 - h00) + fy * (h11 - h10)
    upper = h00 + fy * (h01 - h00) + fx * (h11 - h01)
    return np.where(fx >= fy, lower, upper)


def _terrain_height(heights: wp.array, half_extent, world: np.ndarray, xy: np.ndarray) -> np.ndarray:
    out = wp.zeros(len(world), dtype=wp.float32, device=DEVICE)
    wp.launch(
        sample_terrain_height_kernel,
        dim=len(world),
        inputs=[
            heights,
            half_extent[0],
            half_extent[1],
            wp.array(world, dtype=wp.int32, device=DEVICE),
            wp.array(xy, dtype=wp.vec2, device=DEVICE),
        ],
        outputs=[out],
        device=DEVICE,
    )
    return out.numpy()


@pytest.fixture(scope="module")
def scene():
    """Three worlds with terrain and a sphere, and a CPU graph of one 20 ms control step (4 physics steps)."""
    model, solver = _build(CFG)
    terrain = Terrain(model, solver, CFG, seed=3)
    state_0, state_1, control = model.state(), model.state(), model.control()
    solver.step(state_0, state_1, control, None, DT)  # warm-up: compiles kernels and fills lazy buffers
    with wp.ScopedCapture(device=DEVICE) as capture:
        for _ in range(STEPS_PER_REPLAY // 2):
            solver.step(state_0, state_1, control, None, DT)
            solver.step(state_1, state_0, control, None, DT)
    return {"model": model, "solver": solver, "terrain": terrain, "state": state_0, "graph": capture.graph}


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"mode": "stairs"}, "mode must be one of"),
        ({"max_height_m": 0.0}, "max_height_m must be positive"),
        ({"size_m": (8.0, -1.0)}, "size_m must be two positive"),
        ({"size_m": (8.0,)}, "size_m must be two positive"),
        ({"cell_m": 0.0}, "cell_m must be positive"),
        ({"cell_m": 0.3}, "whole multiples of cell_m"),
        ({"sample_cell_m": 0.05}, "sample_cell_m must be at least cell_m"),
        ({"height_step_m": -0.01}, "height_step_m must lie in"),
        ({"height_step_m": 0.2}, "height_step_m must lie in"),
    ],
)
def test_config_rejects_bad_values(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_terrain_cfg(**overrides)


def test_config_derived_shapes():
    cfg = make_terrain_cfg()
    assert cfg.grid_shape == (161, 161)
    assert cfg.half_extent_m == (8.0, 8.0)
    assert cfg.lattice_shape == (81, 81)
    cfg = make_terrain_cfg(size_m=(2.0, 1.0), sample_cell_m=0.3)
    assert cfg.grid_shape == (11, 21)
    assert cfg.lattice_shape == (5, 8)


def test_add_terrain_needs_world_context():
    with pytest.raises(ValueError, match="begin_world"):
        add_terrain(newton.ModelBuilder(), CFG)


def test_heights_in_range_and_written_to_solver(scene):
    terrain = scene["terrain"]
    copies = _snapshot(terrain, scene["solver"], scene["model"])
    heights = copies["heights"]
    assert heights.min() >= 0.0 and heights.max() <= CFG.max_height_m + 1e-7
    assert np.ptp(heights, axis=1).min() > 0.5 * CFG.max_height_m  # really rough, in every world
    # mujoco_warp and Newton store heights normalised by the asset's height range.
    np.testing.assert_allclose(copies["hfield_data"] * CFG.max_height_m, heights, atol=1e-6)
    np.testing.assert_allclose(copies["elevations"] * CFG.max_height_m, heights, atol=1e-6)
    # Lattice nodes (every 5th grid node here) carry quantised heights.
    nodes = terrain.heights.numpy()[:, ::5, ::5]
    np.testing.assert_allclose(nodes / CFG.height_step_m, np.round(nodes / CFG.height_step_m), atol=1e-3)


def test_resample_changes_only_masked_world(scene):
    terrain, solver, model = scene["terrain"], scene["solver"], scene["model"]
    before = _snapshot(terrain, solver, model)
    terrain.resample(_mask(1))
    after = _snapshot(terrain, solver, model)
    for name in before:
        np.testing.assert_array_equal(after[name][[0, 2]], before[name][[0, 2]], err_msg=name)
        assert not np.array_equal(after[name][1], before[name][1]), name
    np.testing.assert_allclose(after["hfield_data"][1] * CFG.max_height_m, after["heights"][1], atol=1e-6)


def test_sphere_rests_on_resampled_terrain(scene):
    """Drop a sphere in every world after resampling world 1; replaying the captured step must see the new data."""
    model, terrain, state = scene["model"], scene["terrain"], scene["state"]
    worlds = np.arange(NUM_WORLDS)
    old = wp.clone(terrain.heights)
    terrain.resample(_mask(1))
    # Drop world 1's sphere where the old and new terrains differ most, so resting on the old one would fail.
    grid = np.stack(np.meshgrid(np.linspace(-0.6, 0.6, 25), np.linspace(-0.6, 0.6, 25)), axis=-1).reshape(-1, 2)
    ones = np.ones(len(grid), dtype=np.int32)
    change = _terrain_height(terrain.heights, CFG.half_extent_m, ones, grid)
    change -= _terrain_height(old, CFG.half_extent_m, ones, grid)
    xy = np.array([[0.1, -0.2], grid[np.argmax(np.abs(change))], [-0.3, 0.25]], dtype=np.float32)

    q = state.joint_q.numpy().reshape(NUM_WORLDS, 7)
    q[:, :2] = xy
    q[:, 2] = _terrain_height(terrain.heights, CFG.half_extent_m, worlds, xy) + RADIUS + 0.05
    q[:, 3:] = (0.0, 0.0, 0.0, 1.0)
    state.joint_q.assign(q.reshape(-1))
    state.joint_qd.zero_()
    newton.eval_fk(model, state.joint_q, state.joint_qd, state)
    for _ in range(40):  # 0.8 s
        wp.capture_launch(scene["graph"])

    q = state.joint_q.numpy().reshape(NUM_WORLDS, 7)
    speed = np.linalg.norm(state.joint_qd.numpy().reshape(NUM_WORLDS, 6)[:, :3], axis=1)
    assert speed.max() < 0.01, f"spheres did not come to rest: {speed} m/s"
    rest = q[:, :2].copy()
    ground = _terrain_height(terrain.heights, CFG.half_extent_m, worlds, rest)
    np.testing.assert_allclose(q[:, 2], ground + RADIUS, atol=0.01)
    old_ground = _terrain_height(old, CFG.half_extent_m, worlds, rest)
    assert abs(q[1, 2] - old_ground[1] - RADIUS) > 0.02


@pytest.mark.parametrize(("nrow", "ncol", "half_x", "half_y"), [(2, 2, 0.5, 0.5), (11, 21, 1.0, 0.5), (7, 5, 0.3, 2.0)])
def test_terrain_height_matches_numpy_reference(nrow, ncol, half_x, half_y):
    rng = np.random.default_rng(nrow * ncol)
    heights = rng.uniform(0.0, 0.1, size=(2, nrow, ncol)).astype(np.float32)
    n = 500
    world = rng.integers(0, 2, size=n).astype(np.int32)
    # 10 % margin outside the extent checks the clamp to the edge.
    xy = rng.uniform(-1.1, 1.1, size=(n, 2)) * (half_x, half_y)
    got = _terrain_height(wp.array(heights, device=DEVICE), (half_x, half_y), world, xy.astype(np.float32))
    expected = _triangle_height_reference(heights, world, half_x, half_y, xy[:, 0], xy[:, 1])
    np.testing.assert_allclose(got, expected, atol=1e-6)
    # Exact at the grid nodes.
    r, c = np.meshgrid(np.arange(nrow), np.arange(ncol), indexing="ij")
    nodes = np.stack([-half_x + c * 2 * half_x / (ncol - 1), -half_y + r * 2 * half_y / (nrow - 1)], -1).reshape(-1, 2)
    got = _terrain_height(
        wp.array(heights, device=DEVICE), (half_x, half_y), np.ones(len(nodes), np.int32), nodes.astype(np.float32)
    )
    np.testing.assert_allclose(got, heights[1].reshape(-1), atol=1e-6)


def test_same_seed_same_terrain():
    model, solver = _build(CFG)
    first = Terrain(model, solver, CFG, seed=11).heights.numpy().copy()
    again = Terrain(model, solver, CFG, seed=11)
    np.testing.assert_array_equal(again.heights.numpy(), first)
    again.resample()
    assert not np.array_equal(again.heights.numpy(), first)
    np.testing.assert_array_equal(Terrain(model, solver, CFG, seed=11).heights.numpy(), first)
    assert not np.array_equal(Terrain(model, solver, CFG, seed=12).heights.numpy(), first)


def test_flat_mode_gives_zeros():
    cfg = make_terrain_cfg(mode="flat", size_m=(2.0, 2.0))
    model, solver = _build(cfg)
    terrain = Terrain(model, solver, cfg, seed=0)
    terrain.resample(_mask(0, 2))
    assert not np.any(terrain.heights.numpy())
    assert not np.any(solver.mjw_model.hfield_data.numpy())
    assert not np.any(model.heightfield_elevations.numpy())


def test_resample_allocates_nothing(scene):
    terrain = scene["terrain"]
    mask = _mask(0)
    terrain.resample(mask)  # first launch outside the tracker
    reports = []
    with wp.ScopedMemoryTracker("resample", report_func=reports.append):
        terrain.resample(mask)
        terrain.resample()
    assert re.search(r"Total allocations:\s*\n\s*Peak usage", reports[0]), reports[0]


def test_resample_rejects_bad_mask(scene):
    terrain = scene["terrain"]
    with pytest.raises(ValueError, match="env_mask"):
        terrain.resample(wp.zeros(NUM_WORLDS, dtype=wp.int32, device=DEVICE))
    with pytest.raises(ValueError, match="env_mask"):
        terrain.resample(wp.zeros(NUM_WORLDS + 1, dtype=wp.bool, device=DEVICE))


def test_terrain_rejects_mismatched_config(scene):
    with pytest.raises(ValueError, match="TerrainConfig"):
        Terrain(scene["model"], scene["solver"], make_terrain_cfg(size_m=(2.0, 2.0), max_height_m=0.2))


def test_resample_replays_in_a_captured_graph(scene):
    """A captured resample (e.g. inside a captured reset) draws new terrain for the masked world on each replay."""
    terrain, solver, model = scene["terrain"], scene["solver"], scene["model"]
    mask = _mask(2)
    terrain.resample(mask)  # compile outside the capture
    with wp.ScopedCapture(device=DEVICE) as capture:
        terrain.resample(mask)
    before = _snapshot(terrain, solver, model)
    wp.capture_launch(capture.graph)
    after = _snapshot(terrain, solver, model)
    for name in before:
        np.testing.assert_array_equal(after[name][:2], before[name][:2], err_msg=name)
        assert not np.array_equal(after[name][2], before[name][2]), name


def test_scale_bounds_heights_per_world(scene):
    """``Terrain.scale`` (the curriculum level) caps each world's next terrain; scale 0 is flat."""
    terrain = scene["terrain"]
    terrain.scale.assign(np.array([0.0, 0.3, 1.0], np.float32))
    try:
        terrain.resample()
        h = terrain.heights.numpy()
        assert np.all(h[0] == 0.0)
        assert h[1].max() <= 0.3 * CFG.max_height_m + 1e-6 and h[1].max() > 0.0
        assert h[2].max() > 0.3 * CFG.max_height_m
    finally:
        terrain.scale.fill_(1.0)
        terrain.resample()
