"""Warp kernels for per-world rough terrain stored in MuJoCo heightfields.

Grid convention (the one MuJoCo and Newton heightfields use): the terrain of a world is a regular grid of
``nrow x ncol`` nodes centred at the world origin. Row ``r`` lies at ``y = -half_y + r * 2 half_y / (nrow - 1)``,
column ``c`` at ``x = -half_x + c * 2 half_x / (ncol - 1)``. Heights are in metres above the world's z = 0.

Between nodes the surface is piecewise linear: each cell is split into two triangles along the diagonal from
node ``(r, c)`` to node ``(r + 1, c + 1)``. That is the surface mujoco_warp collides with (the prism loop in
``mujoco_warp/_src/collision_convex.py``, ``ccd_hfield_kernel``) and the one Newton's own heightfield queries use
(``newton/_src/utils/heightfield.py``, ``_heightfield_surface_query``), so :func:`terrain_height` is exact for
the simulated contact surface rather than a bilinear approximation of it.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def terrain_height(
    heights: wp.array3d[wp.float32],
    world: wp.int32,
    half_x: wp.float32,
    half_y: wp.float32,
    x: wp.float32,
    y: wp.float32,
) -> wp.float32:
    """Height of a world's terrain surface at a point of that world's frame.

    Args:
        heights: Node heights [m], shape (num_worlds, nrow, ncol).
        world: World index.
        half_x: Half extent of the terrain along x [m].
        half_y: Half extent of the terrain along y [m].
        x: Query x in the world frame [m]; clamped to the terrain extent.
        y: Query y in the world frame [m]; clamped to the terrain extent.

    Returns:
        Terrain height [m] on the triangulated surface. Outside the extent it is the height at the nearest edge
        point, although nothing supports a body there.
    """
    nrow = heights.shape[1]
    ncol = heights.shape[2]
    u = (wp.clamp(x, -half_x, half_x) + half_x) * wp.float32(ncol - 1) / (2.0 * half_x)
    v = (wp.clamp(y, -half_y, half_y) + half_y) * wp.float32(nrow - 1) / (2.0 * half_y)
    c = wp.min(wp.int32(u), ncol - 2)
    r = wp.min(wp.int32(v), nrow - 2)
    fx = u - wp.float32(c)
    fy = v - wp.float32(r)
    h00 = heights[world, r, c]
    h11 = heights[world, r + 1, c + 1]
    if fx >= fy:
        return h00 + fx * (heights[world, r, c + 1] - h00) + fy * (h11 - heights[world, r, c + 1])
    return h00 + fy * (heights[world, r + 1, c] - h00) + fx * (h11 - heights[world, r + 1, c])


@wp.kernel
def seed_terrain_rng_kernel(
    seed: wp.int32,
    # output
    rng_state: wp.array[wp.uint32],
):
    """Seed one RNG state per world with ``wp.rand_init(seed, world)``."""
    world = wp.tid()
    rng_state[world] = wp.rand_init(seed, world)


@wp.kernel
def sample_terrain_nodes_kernel(
    env_mask: wp.array[wp.bool],
    max_height: wp.float32,
    height_step: wp.float32,
    scale: wp.array[wp.float32],
    # output
    rng_state: wp.array[wp.uint32],
    nodes: wp.array3d[wp.float32],
):
    """Draw new random-uniform heights on the sampling lattice of every masked world.

    Heights are uniform in [0, scale * max_height]. With ``height_step > 0`` they are drawn from the levels
    ``0, height_step, 2 height_step, ...`` up to ``scale * max_height`` (legged_gym's random uniform terrain).

    Args:
        env_mask: Worlds to resample, shape (num_worlds,).
        max_height: Largest height [m].
        height_step: Height quantum [m]; 0 samples continuously.
        scale: Per-world roughness in [0, 1] (a terrain curriculum's level), shape (num_worlds,).
        rng_state: Per-world RNG state, shape (num_worlds,); advanced in place.
        nodes: Lattice heights [m], shape (num_worlds, rows, cols).
    """
    world = wp.tid()
    if not env_mask[world]:
        return
    state = rng_state[world]
    top = wp.clamp(scale[world], 0.0, 1.0) * max_height
    levels = wp.int32(0)
    if height_step > 0.0:
        levels = wp.int32(wp.floor(top / height_step + 1.0e-4)) + 1
    for r in range(nodes.shape[1]):
        for c in range(nodes.shape[2]):
            if levels > 0:
                nodes[world, r, c] = wp.min(wp.float32(wp.randi(state, 0, levels)) * height_step, top)
            else:
                nodes[world, r, c] = wp.randf(state, 0.0, top)
    rng_state[world] = state


@wp.kernel
def write_terrain_heights_kernel(
    env_mask: wp.array[wp.bool],
    nodes: wp.array3d[wp.float32],
    node_spacing: wp.float32,
    cell_x: wp.float32,
    cell_y: wp.float32,
    inv_height_range: wp.float32,
    hfield_adr: wp.array[wp.int32],
    elevation_adr: wp.array[wp.int32],
    # output
    heights: wp.array3d[wp.float32],
    hfield_data: wp.array[wp.float32],
    elevations: wp.array[wp.float32],
):
    """Interpolate the sampling lattice onto the terrain grid and write it to every copy of the heightfield.

    One thread per (world, grid row), so that unmasked worlds cost one early exit per row on the CPU. The lattice
    (spacing ``node_spacing``, origin at the grid's first node) is interpolated bilinearly, which smooths the
    terrain when the lattice is coarser than the grid.

    Args:
        env_mask: Worlds to write, shape (num_worlds,).
        nodes: Lattice heights [m], shape (num_worlds, rows, cols).
        node_spacing: Lattice spacing [m].
        cell_x: Grid spacing along x [m].
        cell_y: Grid spacing along y [m].
        inv_height_range: 1 / (height range of the heightfield assets) [1/m]; both copies store heights
            normalised to [0, 1].
        hfield_adr: Start of each world's heightfield in mujoco_warp's ``hfield_data``, shape (num_worlds,).
        elevation_adr: Start of each world's heightfield in Newton's ``Model.heightfield_elevations``,
            shape (num_worlds,).
        heights: Grid heights [m], shape (num_worlds, nrow, ncol).
        hfield_data: mujoco_warp ``Model.hfield_data`` (normalised), shape (nhfielddata,).
        elevations: Newton ``Model.heightfield_elevations`` (normalised), shape (total elevation samples,).
    """
    world, r = wp.tid()
    if not env_mask[world]:
        return
    v = wp.float32(r) * cell_y / node_spacing
    j = wp.min(wp.int32(v), nodes.shape[1] - 2)
    fv = v - wp.float32(j)
    ncol = heights.shape[2]
    for c in range(ncol):
        u = wp.float32(c) * cell_x / node_spacing
        i = wp.min(wp.int32(u), nodes.shape[2] - 2)
        fu = u - wp.float32(i)
        low = (1.0 - fu) * nodes[world, j, i] + fu * nodes[world, j, i + 1]
        high = (1.0 - fu) * nodes[world, j + 1, i] + fu * nodes[world, j + 1, i + 1]
        h = (1.0 - fv) * low + fv * high
        heights[world, r, c] = h
        index = r * ncol + c
        hfield_data[hfield_adr[world] + index] = h * inv_height_range
        elevations[elevation_adr[world] + index] = h * inv_height_range


@wp.kernel
def sample_terrain_height_kernel(
    heights: wp.array3d[wp.float32],
    half_x: wp.float32,
    half_y: wp.float32,
    world: wp.array[wp.int32],
    xy: wp.array[wp.vec2],
    # output
    height: wp.array[wp.float32],
):
    """Evaluate :func:`terrain_height` at query points, one thread per point.

    Args:
        heights: Node heights [m], shape (num_worlds, nrow, ncol).
        half_x: Half extent along x [m].
        half_y: Half extent along y [m].
        world: World of each query, shape (num_points,).
        xy: Query points in their world's frame [m], shape (num_points,).
        height: Terrain height [m], shape (num_points,).
    """
    i = wp.tid()
    p = xy[i]
    height[i] = terrain_height(heights, world[i], half_x, half_y, p[0], p[1])
