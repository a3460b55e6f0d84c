"""Warp kernels of the depth + mask renderer (``dqwarp.render``): pinhole ray casting against the robot's
primitives, the platform, the terrain (heightfield or ground plane) and the object's triangle mesh.

Conventions:

* A camera looks along its local ``-Z`` with ``+Y`` up and ``+X`` right (USD). Pixel ``(x, y)`` (``y`` down) casts
  the ray through its centre: direction ``normalize(((x + 0.5) / W - 0.5) * 2 tan_x, -((y + 0.5) / H - 0.5) * 2 tan_y,
  -1)`` in the camera frame, with ``tan_x = tan(hfov / 2)`` and ``tan_y = tan_x * H / W``.
* Depth is the perpendicular distance to the image plane [m] (ray length times the direction's forward component);
  0 where no surface is hit within ``max_t``.
* Surfaces are one-sided as seen from outside: a ray that starts inside a primitive does not see it (a rasteriser
  with back-face culling shows nothing either). Heightfield and mesh triangles are two-sided.
* The terrain of a world is the grid of ``dqwarp.kernels.terrain`` (nodes centred at the world origin, each cell
  split along the ``(r, c)``-``(r + 1, c + 1)`` diagonal): the simulated contact surface.
* Image rectangles are ``wp.vec4i(x0, y0, x1, y1)`` with exclusive ends; ``x1 <= x0`` is empty. The fast path casts
  only inside a view's rectangle (the object's projected bounding sphere) and writes zeros elsewhere; each stored
  image carries the rectangle outside which it is zero, so that re-using a buffer clears only what was written.

The casting kernels read the scene through three structs that their owner (``dqwarp.render.DepthMaskRenderer``)
builds once: :class:`Cameras`, :class:`Occluders` (every surface but the object) and :class:`TargetObject`; what a
kernel writes stays an explicit output argument.

Classes written to the label image: :data:`CLASS_NONE`, :data:`CLASS_ROBOT`, :data:`CLASS_PLATFORM`,
:data:`CLASS_GROUND`, :data:`CLASS_OBJECT`.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

PRIM_SPHERE = wp.constant(3)
"""Primitive type ids (Newton's ``GeoType`` values)."""
PRIM_CAPSULE = wp.constant(4)
PRIM_BOX = wp.constant(7)

CLASS_NONE = wp.constant(0)
CLASS_ROBOT = wp.constant(1)
CLASS_PLATFORM = wp.constant(2)
CLASS_GROUND = wp.constant(3)
CLASS_OBJECT = wp.constant(4)

_NO_HIT = wp.constant(-1.0)


# --------------------------------------------------------------------------------------------- scene structs
@wp.struct
class Cameras:
    """The V = N * ``views_per_world`` cameras; view ``v`` belongs to world ``v // views_per_world``.

    Attributes:
        pose: (V,) world pose of each camera (USD camera frame), written by :func:`compute_camera_poses_kernel`.
        tan: (V,) (tan(hfov / 2), tan(vfov / 2)).
        views_per_world: cameras per world.
    """

    pose: wp.array[wp.transform]
    tan: wp.array[wp.vec2]
    views_per_world: int


@wp.struct
class Occluders:
    """Every surface of N worlds but the object: posed primitives, ground plane, terrain heightfield.

    Primitives of world ``w`` are ``[prim_start[w], prim_start[w + 1])``.

    Attributes:
        prim_start: (N + 1,) offsets of each world's primitives.
        prim_pose: (P,) world pose of each primitive, written by :func:`compute_prim_poses_kernel`.
        prim_type: (P,) Newton ``GeoType`` (:data:`PRIM_SPHERE`, :data:`PRIM_CAPSULE` along local z,
            :data:`PRIM_BOX`).
        prim_size: (P,) sphere (radius, 0, 0), capsule (radius, half height, 0), box half extents [m].
        prim_radius: (P,) bounding-sphere radius about the primitive's origin [m].
        prim_class: (P,) label class (:data:`CLASS_ROBOT`, :data:`CLASS_PLATFORM`).
        ground_plane: 1 when every world has a z = 0 ground plane, else 0.
        terrain: (N, nrow, ncol) node heights [m] of each world's heightfield (rows along y); any shape when
            ``terrain_half[0]`` is 0.
        terrain_half: (half_x, half_y, max_height) [m] of the heightfield; (0, 0, 0) when there is none.
    """

    prim_start: wp.array[wp.int32]
    prim_pose: wp.array[wp.transform]
    prim_type: wp.array[wp.int32]
    prim_size: wp.array[wp.vec3]
    prim_radius: wp.array[wp.float32]
    prim_class: wp.array[wp.int32]
    ground_plane: int
    terrain: wp.array3d[wp.float32]
    terrain_half: wp.vec3


@wp.struct
class TargetObject:
    """The object of each of N worlds: its pose, mesh and bounding sphere.

    Attributes:
        body_q: (num_bodies,) body poses; the object of world ``w`` is at ``body_q[body[w]]``.
        body: (N,) object body of each world.
        mesh: (N,) ``wp.Mesh`` id of each world's object (vertices in the object body frame).
        center: (N,) bounding-sphere centre in the object frame [m].
        radius: (N,) bounding-sphere radius [m].
    """

    body_q: wp.array[wp.transform]
    body: wp.array[wp.int32]
    mesh: wp.array[wp.uint64]
    center: wp.array[wp.vec3]
    radius: wp.array[wp.float32]


# ----------------------------------------------------------------------------------------------- ray primitives
@wp.func
def _ray_sphere(o: wp.vec3, d: wp.vec3, r: float) -> float:
    """Entry distance of a unit-direction ray into a sphere at the origin, or -1 (also from inside)."""
    b = wp.dot(o, d)
    c = wp.dot(o, o) - r * r
    if c <= 0.0 or b > 0.0:
        return _NO_HIT
    disc = b * b - c
    if disc < 0.0:
        return _NO_HIT
    return -b - wp.sqrt(disc)


@wp.func
def _ray_box(o: wp.vec3, d: wp.vec3, half: wp.vec3) -> float:
    """Entry distance of a ray into an axis-aligned box centred at the origin (slab test), or -1."""
    t0 = -1.0e30
    t1 = 1.0e30
    for i in range(3):
        if wp.abs(d[i]) < 1.0e-12:
            if wp.abs(o[i]) > half[i]:
                return _NO_HIT
        else:
            inv = 1.0 / d[i]
            ta = (-half[i] - o[i]) * inv
            tb = (half[i] - o[i]) * inv
            t0 = wp.max(t0, wp.min(ta, tb))
            t1 = wp.min(t1, wp.max(ta, tb))
    if t0 > t1 or t0 <= 0.0:
        return _NO_HIT
    return t0


@wp.func
def _ray_capsule(o: wp.vec3, d: wp.vec3, r: float, h: float) -> float:
    """Entry distance of a unit-direction ray into a capsule along local z (radius r, half-height h), or -1.

    The capsule is the union of a finite cylinder and two end spheres; seen from outside, its entry point is the
    nearest entry into those pieces (the cylinder's flat caps lie inside the spheres).
    """
    # origin inside the capsule: not visible
    zc = wp.clamp(o[2], -h, h)
    if wp.length_sq(o - wp.vec3(0.0, 0.0, zc)) <= r * r:
        return _NO_HIT
    best = 1.0e30
    a = d[0] * d[0] + d[1] * d[1]
    if a > 1.0e-12:
        b = o[0] * d[0] + o[1] * d[1]
        c = o[0] * o[0] + o[1] * o[1] - r * r
        disc = b * b - a * c
        if disc >= 0.0:
            t = (-b - wp.sqrt(disc)) / a
            if t > 0.0 and wp.abs(o[2] + t * d[2]) <= h:
                best = t
    ts = _ray_sphere(o - wp.vec3(0.0, 0.0, h), d, r)
    if ts > 0.0:
        best = wp.min(best, ts)
    ts = _ray_sphere(o + wp.vec3(0.0, 0.0, h), d, r)
    if ts > 0.0:
        best = wp.min(best, ts)
    if best >= 1.0e30:
        return _NO_HIT
    return best


@wp.func
def _ray_triangle(o: wp.vec3, d: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> float:
    """Distance along the ray to a two-sided triangle (Moller-Trumbore), or -1."""
    e1 = b - a
    e2 = c - a
    p = wp.cross(d, e2)
    det = wp.dot(e1, p)
    if wp.abs(det) < 1.0e-12:
        return _NO_HIT
    inv = 1.0 / det
    s = o - a
    u = wp.dot(s, p) * inv
    if u < 0.0 or u > 1.0:
        return _NO_HIT
    q = wp.cross(s, e1)
    v = wp.dot(d, q) * inv
    if v < 0.0 or u + v > 1.0:
        return _NO_HIT
    t = wp.dot(e2, q) * inv
    if t <= 0.0:
        return _NO_HIT
    return t


@wp.func
def _ray_heightfield(
    o: wp.vec3,
    d: wp.vec3,
    max_t: float,
    heights: wp.array3d[wp.float32],
    world: int,
    half_x: float,
    half_y: float,
    z_max: float,
) -> float:
    """Nearest hit of a ray with a world's terrain grid within (0, max_t), or -1.

    Clips the ray to the terrain's box [-half_x, half_x] x [-half_y, half_y] x [0, z_max], then walks the cells it
    crosses in order (2-D DDA); the first cell with a hit holds the nearest one.
    """
    nrow = heights.shape[1]
    ncol = heights.shape[2]
    lo = wp.vec3(-half_x, -half_y, -1.0e-4)
    hi = wp.vec3(half_x, half_y, z_max + 1.0e-4)
    t0 = 0.0
    t1 = max_t
    for i in range(3):
        if wp.abs(d[i]) < 1.0e-12:
            if o[i] < lo[i] or o[i] > hi[i]:
                return _NO_HIT
        else:
            inv = 1.0 / d[i]
            ta = (lo[i] - o[i]) * inv
            tb = (hi[i] - o[i]) * inv
            t0 = wp.max(t0, wp.min(ta, tb))
            t1 = wp.min(t1, wp.max(ta, tb))
    if t0 > t1:
        return _NO_HIT
    cx = 2.0 * half_x / float(ncol - 1)
    cy = 2.0 * half_y / float(nrow - 1)
    p = o + t0 * d
    c = wp.clamp(int(wp.floor((p[0] + half_x) / cx)), 0, ncol - 2)
    r = wp.clamp(int(wp.floor((p[1] + half_y) / cy)), 0, nrow - 2)
    step_c = 1
    step_r = 1
    next_tx = 1.0e30
    next_ty = 1.0e30
    dtx = 1.0e30
    dty = 1.0e30
    if d[0] > 1.0e-12:
        next_tx = (-half_x + float(c + 1) * cx - o[0]) / d[0]
        dtx = cx / d[0]
    elif d[0] < -1.0e-12:
        step_c = -1
        next_tx = (-half_x + float(c) * cx - o[0]) / d[0]
        dtx = -cx / d[0]
    if d[1] > 1.0e-12:
        next_ty = (-half_y + float(r + 1) * cy - o[1]) / d[1]
        dty = cy / d[1]
    elif d[1] < -1.0e-12:
        step_r = -1
        next_ty = (-half_y + float(r) * cy - o[1]) / d[1]
        dty = -cy / d[1]
    for _step in range(nrow + ncol):
        x0 = -half_x + float(c) * cx
        y0 = -half_y + float(r) * cy
        p00 = wp.vec3(x0, y0, heights[world, r, c])
        p10 = wp.vec3(x0 + cx, y0, heights[world, r, c + 1])
        p01 = wp.vec3(x0, y0 + cy, heights[world, r + 1, c])
        p11 = wp.vec3(x0 + cx, y0 + cy, heights[world, r + 1, c + 1])
        best = 1.0e30
        t = _ray_triangle(o, d, p00, p10, p11)
        if t > 0.0:
            best = t
        t = _ray_triangle(o, d, p00, p11, p01)
        if t > 0.0:
            best = wp.min(best, t)
        if best < max_t:
            return best
        # next cell: the nearer of the two boundary crossings
        if next_tx < next_ty:
            if next_tx > t1:
                return _NO_HIT
            c += step_c
            next_tx += dtx
        else:
            if next_ty > t1:
                return _NO_HIT
            r += step_r
            next_ty += dty
        if c < 0 or c > ncol - 2 or r < 0 or r > nrow - 2:
            return _NO_HIT
    return _NO_HIT


@wp.func
def _ray_prim(o: wp.vec3, d: wp.vec3, pose: wp.transform, kind: int, size: wp.vec3, radius: float) -> float:
    """Entry distance of a world-frame unit ray into one posed primitive, or -1 (bounding-sphere test first)."""
    oc = wp.transform_get_translation(pose) - o
    b = wp.dot(oc, d)
    if wp.length_sq(oc) - b * b > radius * radius or b < -radius:
        return _NO_HIT
    q = wp.transform_get_rotation(pose)
    ol = wp.quat_rotate_inv(q, -oc)
    dl = wp.quat_rotate_inv(q, d)
    if kind == PRIM_BOX:
        return _ray_box(ol, dl, size)
    if kind == PRIM_SPHERE:
        return _ray_sphere(ol, dl, size[0])
    if kind == PRIM_CAPSULE:
        return _ray_capsule(ol, dl, size[0], size[1])
    return _NO_HIT


@wp.func
def _pixel_ray(cam: wp.transform, x: int, y: int, width: int, height: int, tan: wp.vec2):
    """World-frame origin, unit direction and perpendicular-depth factor of the ray through a pixel centre.

    ``tan`` = (tan(hfov / 2), tan(vfov / 2)).
    """
    u = (float(x) + 0.5) / float(width) - 0.5
    v = (float(y) + 0.5) / float(height) - 0.5
    dc = wp.vec3(u * 2.0 * tan[0], -v * 2.0 * tan[1], -1.0)
    inv_len = 1.0 / wp.length(dc)
    d = wp.quat_rotate(wp.transform_get_rotation(cam), dc * inv_len)
    return wp.transform_get_translation(cam), d, inv_len


@wp.func
def _ray_object(o: wp.vec3, d: wp.vec3, max_t: float, mesh: wp.uint64, pose: wp.transform) -> float:
    """Nearest hit of a world ray with the object's mesh (object frame) within max_t, or -1."""
    q = wp.transform_get_rotation(pose)
    ol = wp.quat_rotate_inv(q, o - wp.transform_get_translation(pose))
    dl = wp.quat_rotate_inv(q, d)
    hit = wp.mesh_query_ray(mesh, ol, dl, max_t)
    if hit.result and hit.t > 0.0:
        return hit.t
    return _NO_HIT


@wp.func
def _nearest_occluder(
    o: wp.vec3,
    d: wp.vec3,
    view: int,
    world: int,
    occ: Occluders,
    occ_count: wp.array[wp.int32],
    occ_list: wp.array2d[wp.int32],
) -> float:
    """Nearest entry of the ray into the view's candidate occluder primitives or the ground plane (1e30: none).

    The candidates are the view's culled list (:func:`cull_occluders_kernel`), or all of the world's primitives when
    the list overflowed. Primitives left out cannot be hit before the object's bounding sphere is left, so for every
    ray that can hit the object the answer below its hit distance is the same as over all primitives.
    """
    best = float(1.0e30)  # noqa: UP018 (mutated in a loop: Warp needs a variable)
    n = occ_count[view]
    if n <= occ_list.shape[1]:
        for i in range(n):
            p = occ_list[view, i]
            t = _ray_prim(o, d, occ.prim_pose[p], occ.prim_type[p], occ.prim_size[p], occ.prim_radius[p])
            if t > 0.0:
                best = wp.min(best, t)
    else:
        for p in range(occ.prim_start[world], occ.prim_start[world + 1]):
            t = _ray_prim(o, d, occ.prim_pose[p], occ.prim_type[p], occ.prim_size[p], occ.prim_radius[p])
            if t > 0.0:
                best = wp.min(best, t)
    if occ.ground_plane != 0:
        if d[2] < 0.0 and o[2] > 0.0:
            best = wp.min(best, -o[2] / d[2])
    return best


@wp.func
def _terrain_occludes(o: wp.vec3, d: wp.vec3, t_obj: float, world: int, occ: Occluders) -> bool:
    """Whether the terrain lies on the ray strictly before ``t_obj``.

    A segment whose two ends are above the terrain's maximum height cannot meet it (no grid walk).
    """
    half = occ.terrain_half
    if half[0] <= 0.0:
        return False
    top = half[2] + 1.0e-4
    if o[2] > top and o[2] + t_obj * d[2] > top:
        return False
    t = _ray_heightfield(o, d, t_obj, occ.terrain, world, half[0], half[1], half[2])
    return t > 0.0 and t < t_obj


@wp.func
def _normalized_depth(depth: float, near_cut: float, far_clip: float) -> float:
    """The original's depth processing: clip at ``far_clip``, zero at or below ``near_cut``, divide by ``far_clip``."""
    if depth <= near_cut:
        return 0.0
    return wp.min(depth, far_clip) / far_clip


@wp.func
def _in_rect(rect: wp.vec4i, x: int, y: int) -> bool:
    return x >= rect[0] and x < rect[2] and y >= rect[1] and y < rect[3]


@wp.func
def _row_span(a: wp.vec4i, b: wp.vec4i, y: int):
    """Columns [x0, x1) of row y covered by rectangle a or b (x1 <= x0 when neither covers the row)."""
    x0 = 1073741824
    x1 = -1
    if a[2] > a[0] and y >= a[1] and y < a[3]:
        x0 = wp.min(x0, a[0])
        x1 = wp.max(x1, a[2])
    if b[2] > b[0] and y >= b[1] and y < b[3]:
        x0 = wp.min(x0, b[0])
        x1 = wp.max(x1, b[2])
    return x0, x1


# ---------------------------------------------------------------------------------------------------- kernels
@wp.kernel
def compute_prim_poses_kernel(
    body_q: wp.array[wp.transform],
    prim_body: wp.array[wp.int32],
    prim_local: wp.array[wp.transform],
    # output
    prim_pose: wp.array[wp.transform],
):
    """World pose of every primitive: its body's pose times its local pose (static when the body is -1)."""
    p = wp.tid()
    b = prim_body[p]
    if b >= 0:
        prim_pose[p] = wp.transform_multiply(body_q[b], prim_local[p])
    else:
        prim_pose[p] = prim_local[p]


@wp.kernel
def compute_camera_poses_kernel(
    body_q: wp.array[wp.transform],
    view_body: wp.array[wp.int32],
    view_mount: wp.array[wp.transform],
    # output
    camera_pose: wp.array[wp.transform],
):
    """World pose of every camera (USD camera frame): its body's pose times its mount."""
    v = wp.tid()
    camera_pose[v] = wp.transform_multiply(body_q[view_body[v]], view_mount[v])


@wp.kernel
def project_object_bounds_kernel(
    cams: Cameras,
    obj: TargetObject,
    width: int,
    height: int,
    # output
    view_rect: wp.array[wp.vec4i],
):
    """Pixel rectangle of each view that can see the object: the projection of its bounding sphere, 1 px wider.

    A sphere that reaches the camera plane gives the whole image; one entirely behind it gives an empty rectangle.
    """
    v = wp.tid()
    world = v // cams.views_per_world
    cam = cams.pose[v]
    centre = wp.transform_point(obj.body_q[obj.body[world]], obj.center[world])
    c = wp.quat_rotate_inv(wp.transform_get_rotation(cam), centre - wp.transform_get_translation(cam))
    r = obj.radius[world]
    tan = cams.tan[v]
    tan_x = tan[0]
    tan_y = tan[1]
    z = -c[2]
    if z + r <= 0.0:
        view_rect[v] = wp.vec4i(0, 0, 0, 0)
        return
    if z - r <= 1.0e-3:
        view_rect[v] = wp.vec4i(0, 0, width, height)
        return
    # tangent slopes s = x / z of the sphere's silhouette in the (x, z) and (y, z) planes
    den = z * z - r * r
    rx = r * wp.sqrt(c[0] * c[0] + den)
    ry = r * wp.sqrt(c[1] * c[1] + den)
    sx0 = (c[0] * z - rx) / den
    sx1 = (c[0] * z + rx) / den
    sy0 = (c[1] * z - ry) / den
    sy1 = (c[1] * z + ry) / den
    # pixel centre x sees slope ((x + 0.5) / W - 0.5) 2 tan_x; row y sees -((y + 0.5) / H - 0.5) 2 tan_y
    fx0 = (sx0 / (2.0 * tan_x) + 0.5) * float(width) - 0.5
    fx1 = (sx1 / (2.0 * tan_x) + 0.5) * float(width) - 0.5
    fy0 = (0.5 - sy1 / (2.0 * tan_y)) * float(height) - 0.5
    fy1 = (0.5 - sy0 / (2.0 * tan_y)) * float(height) - 0.5
    x0 = wp.clamp(int(wp.ceil(wp.clamp(fx0, -2.0, float(width) + 2.0))) - 1, 0, width)
    x1 = wp.clamp(int(wp.floor(wp.clamp(fx1, -2.0, float(width) + 2.0))) + 2, 0, width)
    y0 = wp.clamp(int(wp.ceil(wp.clamp(fy0, -2.0, float(height) + 2.0))) - 1, 0, height)
    y1 = wp.clamp(int(wp.floor(wp.clamp(fy1, -2.0, float(height) + 2.0))) + 2, 0, height)
    if x1 <= x0 or y1 <= y0:
        view_rect[v] = wp.vec4i(0, 0, 0, 0)
    else:
        view_rect[v] = wp.vec4i(x0, y0, x1, y1)


@wp.kernel
def cull_occluders_kernel(
    cams: Cameras,
    obj: TargetObject,
    occ: Occluders,
    # output
    occ_count: wp.array[wp.int32],
    occ_list: wp.array2d[wp.int32],
):
    """Per view, the primitives that can hide the object: those whose bounding sphere meets the convex hull of the
    camera centre and the object's bounding sphere (grown by 2 mm), i.e. the cone from the camera to that sphere up
    to its far side. Any occluding hit lies on a segment from the camera to an object hit inside the sphere, so in
    that hull; primitives outside it cannot change the fast path's image.

    ``occ_list`` (V, K) gets the first K candidates; ``occ_count`` (V,) their number, K + 1 when they do not fit or
    the camera is inside the grown sphere (then every primitive of the world is tested).
    """
    v = wp.tid()
    world = v // cams.views_per_world
    cap = occ_list.shape[1]
    o = wp.transform_get_translation(cams.pose[v])
    centre = wp.transform_point(obj.body_q[obj.body[world]], obj.center[world])
    margin = 1.0e-3
    rs = obj.radius[world] + 2.0 * margin
    axis = centre - o
    dist = wp.length(axis)
    if dist <= rs + margin:
        occ_count[v] = cap + 1
        return
    axis = axis / dist
    sin_a = rs / dist
    cos_a = wp.sqrt(1.0 - sin_a * sin_a)
    n = int(0)  # noqa: UP018 (mutated in a loop: Warp needs a variable)
    for p in range(occ.prim_start[world], occ.prim_start[world + 1]):
        w = wp.transform_get_translation(occ.prim_pose[p]) - o
        rp = occ.prim_radius[p] + margin
        x = wp.dot(w, axis)
        y = wp.length(w - x * axis)
        # signed distance to the cone's side (1-Lipschitz), the apex side and the far side of the sphere
        if y * cos_a - x * sin_a <= rp and x >= -rp and x <= dist + rs + rp:
            if n < cap:
                occ_list[v, n] = p
            n += 1
    if n > cap:
        n = cap + 1
    occ_count[v] = n


@wp.kernel
def render_full_kernel(
    cams: Cameras,
    occ: Occluders,
    obj: TargetObject,
    max_t: float,
    # output
    depth: wp.array3d[wp.float32],
    label: wp.array3d[wp.int32],
):
    """Closest hit of every pixel of every view: depth [m] (0: no hit) and class, shape (V, H, W).

    The object is tested first and keeps ties, exactly as the fast path decides occlusion.
    """
    v, y, x = wp.tid()
    height = depth.shape[1]
    width = depth.shape[2]
    world = v // cams.views_per_world
    o, d, zf = _pixel_ray(cams.pose[v], x, y, width, height, cams.tan[v])
    best = max_t
    cls = CLASS_NONE
    t = _ray_object(o, d, max_t, obj.mesh[world], obj.body_q[obj.body[world]])
    if t > 0.0:
        best = t
        cls = CLASS_OBJECT
    for p in range(occ.prim_start[world], occ.prim_start[world + 1]):
        t = _ray_prim(o, d, occ.prim_pose[p], occ.prim_type[p], occ.prim_size[p], occ.prim_radius[p])
        if t > 0.0 and t < best:
            best = t
            cls = occ.prim_class[p]
    if occ.ground_plane != 0:
        if d[2] < 0.0 and o[2] > 0.0:
            t = -o[2] / d[2]
            if t < best:
                best = t
                cls = CLASS_GROUND
    half = occ.terrain_half
    if half[0] > 0.0:
        t = _ray_heightfield(o, d, best, occ.terrain, world, half[0], half[1], half[2])
        if t > 0.0 and t < best:
            best = t
            cls = CLASS_GROUND
    if cls == CLASS_NONE:
        depth[v, y, x] = 0.0
    else:
        depth[v, y, x] = best * zf
    label[v, y, x] = cls


@wp.kernel
def policy_from_full_kernel(
    depth: wp.array3d[wp.float32],
    label: wp.array3d[wp.int32],
    views_per_world: int,
    near_cut: float,
    far_clip: float,
    # output
    frame: wp.array4d[wp.float32],
):
    """Policy channels of full-frame images: per world (N, 2 * views, H, W), channel 2 v = object mask of view v,
    2 v + 1 = mask times normalized depth."""
    v, y, x = wp.tid()
    world = v // views_per_world
    view = v - world * views_per_world
    m = 0.0
    dn = 0.0
    if label[v, y, x] == CLASS_OBJECT:
        m = 1.0
        dn = _normalized_depth(depth[v, y, x], near_cut, far_clip)
    frame[world, 2 * view, y, x] = m
    frame[world, 2 * view + 1, y, x] = dn


@wp.kernel
def render_object_rows_kernel(
    cams: Cameras,
    occ: Occluders,
    obj: TargetObject,
    max_t: float,
    near_cut: float,
    far_clip: float,
    view_rect: wp.array[wp.vec4i],
    occ_count: wp.array[wp.int32],
    occ_list: wp.array2d[wp.int32],
    counter: wp.array[wp.int32],
    ring_slots: int,
    fill: wp.array[wp.int32],
    fill_only: int,
    # output
    ring: wp.array3d[wp.float32],
    ring_rect: wp.array[wp.vec4i],
):
    """Fast path, one thread per (view, row): object mask and masked normalized depth of the current frame into the
    ring slot ``counter % ring_slots``. With ``fill_only`` set, only the views of worlds flagged in ``fill`` (N,)
    are rendered and the others' slots are left as they are.

    Rays are cast only inside the view's rectangle, and only those that reach the object's bounding sphere (grown
    by 0.1 mm) query the object's mesh. Per ray, the nearest of the view's candidate occluders
    (:func:`cull_occluders_kernel`) and the ground plane comes first: one nearer than the sphere's entry hides the
    object whatever its mesh gives, and the mesh is not queried; otherwise the object's hit is visible when no
    occluder or terrain lies before it (the same decision as :func:`render_full_kernel`). Pixels of the slot's
    previous rectangle outside the new one are cleared. ``ring`` has shape
    (slots * V * 2, H, W), image ``(slot * V + v) * 2 + k`` with k = 0 mask, 1 depth; ``ring_rect`` (slots * V,)
    is read here and updated by :func:`commit_ring_rect_kernel`.
    """
    v, y = wp.tid()
    world = v // cams.views_per_world
    if fill_only != 0 and fill[world] == 0:
        return
    height = ring.shape[1]
    width = ring.shape[2]
    num_views = view_rect.shape[0]
    slot = counter[0] % ring_slots
    img = slot * num_views + v
    rect = view_rect[v]
    x0, x1 = _row_span(rect, ring_rect[img], y)
    if x1 <= x0:
        return
    cam = cams.pose[v]
    tan = cams.tan[v]
    mesh = obj.mesh[world]
    pose = obj.body_q[obj.body[world]]
    centre = wp.transform_point(pose, obj.center[world])
    reach = obj.radius[world] + 1.0e-4
    for x in range(x0, x1):
        m = 0.0
        dn = 0.0
        if _in_rect(rect, x, y):
            o, d, zf = _pixel_ray(cam, x, y, width, height, tan)
            oc = centre - o
            b = wp.dot(oc, d)
            perp_sq = wp.length_sq(oc - b * d)
            if perp_sq <= reach * reach and b > -reach:
                # lower bound of any object hit along this ray: the sphere's entry less 1 mm (rounding)
                t_enter = b - wp.sqrt(wp.max(reach * reach - perp_sq, 0.0)) - 1.0e-3
                t_occ = _nearest_occluder(o, d, v, world, occ, occ_count, occ_list)
                if t_occ >= t_enter:
                    t = _ray_object(o, d, max_t, mesh, pose)
                    if t > 0.0 and t_occ >= t:
                        if not _terrain_occludes(o, d, t, world, occ):
                            m = 1.0
                            dn = _normalized_depth(t * zf, near_cut, far_clip)
        ring[2 * img, y, x] = m
        ring[2 * img + 1, y, x] = dn


@wp.kernel
def commit_ring_rect_kernel(
    view_rect: wp.array[wp.vec4i],
    counter: wp.array[wp.int32],
    ring_slots: int,
    fill: wp.array[wp.int32],
    fill_only: int,
    views_per_world: int,
    # output
    ring_rect: wp.array[wp.vec4i],
):
    """Record the rectangle of the frame just written into the current ring slot (with ``fill_only``, only for the
    views of worlds flagged in ``fill``, as :func:`render_object_rows_kernel`)."""
    v = wp.tid()
    if fill_only != 0 and fill[v // views_per_world] == 0:
        return
    ring_rect[(counter[0] % ring_slots) * view_rect.shape[0] + v] = view_rect[v]


@wp.kernel
def fill_ring_rows_kernel(
    fill: wp.array[wp.int32],
    views_per_world: int,
    counter: wp.array[wp.int32],
    ring_slots: int,
    # output
    ring: wp.array3d[wp.float32],
    ring_rect: wp.array[wp.vec4i],
):
    """For worlds flagged in ``fill`` (reset), copy the current slot's images into every other slot, row by row.

    One thread per (world, view, slot, row); rectangles are updated afterwards by :func:`commit_fill_kernel`.
    """
    world, view, s, y = wp.tid()
    if fill[world] == 0:
        return
    num_views = ring_rect.shape[0] // ring_slots
    cur = counter[0] % ring_slots
    if s == cur:
        return
    v = world * views_per_world + view
    src = cur * num_views + v
    dst = s * num_views + v
    src_rect = ring_rect[src]
    x0, x1 = _row_span(src_rect, ring_rect[dst], y)
    for x in range(x0, x1):
        m = 0.0
        dn = 0.0
        if _in_rect(src_rect, x, y):
            m = ring[2 * src, y, x]
            dn = ring[2 * src + 1, y, x]
        ring[2 * dst, y, x] = m
        ring[2 * dst + 1, y, x] = dn


@wp.kernel
def commit_fill_kernel(
    views_per_world: int,
    counter: wp.array[wp.int32],
    ring_slots: int,
    # output
    fill: wp.array[wp.int32],
    ring_rect: wp.array[wp.vec4i],
):
    """Give every slot of a filled world the current slot's rectangles and clear its fill flag."""
    world = wp.tid()
    if fill[world] == 0:
        return
    num_views = ring_rect.shape[0] // ring_slots
    cur = counter[0] % ring_slots
    for view in range(views_per_world):
        v = world * views_per_world + view
        r = ring_rect[cur * num_views + v]
        for s in range(ring_slots):
            ring_rect[s * num_views + v] = r
    fill[world] = 0


@wp.kernel
def gather_history_rows_kernel(
    ring: wp.array3d[wp.float32],
    ring_rect: wp.array[wp.vec4i],
    counter: wp.array[wp.int32],
    ring_slots: int,
    views_per_world: int,
    delay: int,
    stride: int,
    # output
    obs: wp.array4d[wp.float32],
    obs_rect: wp.array[wp.vec4i],
):
    """Stack the delayed frames into the policy image, one thread per (world, view, frame, row).

    Frame j of F (0 = oldest) is the one rendered ``delay + (F - 1 - j) * stride`` updates before the current one;
    it goes to channels ``(view * F + j) * 2 + k`` (k = 0 mask, 1 masked depth) of ``obs`` (N, 2 * F * views, H, W).
    ``obs_rect`` (N * views * F,) is read here and updated by :func:`commit_history_rect_kernel`.
    """
    world, view, j, y = wp.tid()
    frames = obs.shape[1] // (2 * views_per_world)
    num_views = ring_rect.shape[0] // ring_slots
    age = delay + (frames - 1 - j) * stride
    slot = ((counter[0] - age) % ring_slots + ring_slots) % ring_slots
    src = slot * num_views + world * views_per_world + view
    src_rect = ring_rect[src]
    x0, x1 = _row_span(src_rect, obs_rect[(world * views_per_world + view) * frames + j], y)
    ch = (view * frames + j) * 2
    for x in range(x0, x1):
        m = 0.0
        dn = 0.0
        if _in_rect(src_rect, x, y):
            m = ring[2 * src, y, x]
            dn = ring[2 * src + 1, y, x]
        obs[world, ch, y, x] = m
        obs[world, ch + 1, y, x] = dn


@wp.kernel
def commit_history_rect_kernel(
    ring_rect: wp.array[wp.vec4i],
    counter: wp.array[wp.int32],
    ring_slots: int,
    views_per_world: int,
    frames: int,
    delay: int,
    stride: int,
    # output
    obs_rect: wp.array[wp.vec4i],
):
    """Record the rectangle of each stacked frame (see :func:`gather_history_rows_kernel`)."""
    world, view, j = wp.tid()
    num_views = ring_rect.shape[0] // ring_slots
    age = delay + (frames - 1 - j) * stride
    slot = ((counter[0] - age) % ring_slots + ring_slots) % ring_slots
    obs_rect[(world * views_per_world + view) * frames + j] = ring_rect[
        slot * num_views + world * views_per_world + view
    ]


@wp.kernel
def advance_counter_kernel(
    # output
    counter: wp.array[wp.int32],
):
    """Count one rendered frame."""
    counter[0] = counter[0] + 1


@wp.kernel
def rewind_counter_kernel(
    ring_slots: int,
    # output
    counter: wp.array[wp.int32],
):
    """Step the frame count back by one, modulo ``ring_slots`` (it stays non-negative): the current slot becomes
    that of the newest frame, so that a re-render overwrites it."""
    counter[0] = counter[0] + ring_slots - 1


@wp.kernel
def set_fill_kernel(
    mask: wp.array[wp.bool],
    # output
    fill: wp.array[wp.int32],
):
    """Flag the masked worlds so that the next update fills their whole history with its frame."""
    world = wp.tid()
    if mask[world]:
        fill[world] = 1
