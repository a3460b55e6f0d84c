"""Which of the gripper's jaws, the platform and the ground each world's object touches, from solver contacts.

Roles (columns of the flags, :data:`N_CONTACT_ROLES`): ``ROLE_FIXED_JAW`` the Z1's fixed jaw (``link06``'s jaw
boxes, not its wrist capsule), ``ROLE_MOVING_JAW`` the hinged upper jaw (``gripperMover``), ``ROLE_PLATFORM``,
``ROLE_GROUND`` (terrain or ground plane). ``shape_role`` (S,) gives each Newton shape its role, ``ROLE_OBJECT`` for
the object's shapes and -1 for all else.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

ROLE_FIXED_JAW = 0
ROLE_MOVING_JAW = 1
ROLE_PLATFORM = 2
ROLE_GROUND = 3
N_CONTACT_ROLES = 4
ROLE_OBJECT = 4


@wp.kernel
def clear_contact_flags_kernel(
    # output
    flags: wp.array2d[wp.int32],
):
    """Zero every world's flags (N, N_CONTACT_ROLES)."""
    env_id = wp.tid()
    for r in range(N_CONTACT_ROLES):
        flags[env_id, r] = 0


@wp.kernel
def object_contact_flags_mjw_kernel(
    nacon: wp.array[wp.int32],
    contact_geom: wp.array[wp.vec2i],
    contact_world: wp.array[wp.int32],
    contact_dist: wp.array[float],
    geom_to_shape: wp.array2d[wp.int32],
    shape_role: wp.array[wp.int32],
    max_dist: float,
    # output
    flags: wp.array2d[wp.int32],
):
    """One thread per contact slot of mujoco_warp's pool: a contact between an object shape and a shape of role
    ``r`` (closer than ``max_dist`` [m]; MuJoCo's distance, negative when penetrating) sets ``flags[world, r]``
    to 1. Run :func:`clear_contact_flags_kernel` first. Every writer writes 1, so the order does not matter."""
    i = wp.tid()
    if i >= nacon[0]:
        return
    if contact_dist[i] > max_dist:
        return
    w = contact_world[i]
    g = contact_geom[i]
    if g[0] < 0 or g[1] < 0:
        return
    s0 = geom_to_shape[w, g[0]]
    s1 = geom_to_shape[w, g[1]]
    if s0 < 0 or s1 < 0:
        return
    r0 = shape_role[s0]
    r1 = shape_role[s1]
    other = -1
    if r0 == ROLE_OBJECT:
        other = r1
    elif r1 == ROLE_OBJECT:
        other = r0
    if other >= 0 and other < N_CONTACT_ROLES:
        flags[w, other] = 1
