"""Contacts of each world's object with the gripper's jaws, the platform and the ground.

:class:`ObjectContacts` owns the per-world flags the benchmark's grasp rule reads (``docs/dqbench.md``, "Episode
outcomes"). The contract, for any physics backend: after a physics step, :meth:`ObjectContacts.update` writes
``flags`` (N, 4) int32, row ``w`` = (touches the fixed jaw, touches the moving jaw, touches the platform,
touches the ground: terrain or plane), 1 or 0, from the contacts the backend's last collision pass found for
world ``w``'s object (MuJoCo's contacts: those within the geoms' margin, which ``WorldConfig.contact_gap`` 0
makes touching or penetrating ones). Only kernels are launched (no allocation, no host read), so it may run inside
the task's step or a captured graph.

Backends: the mujoco_warp solver of :class:`~dqwarp.world.World` (``world.solver.mjw_data.contact``, its pool of
``naconmax`` slots of which ``nacon`` are filled, each with a world id and two MuJoCo geom ids that the solver's
``mjc_geom_to_newton_shape`` (nworld, ngeom) maps to Newton shapes). The MuJoCo C backend
(:mod:`dqwarp.physics_c`) has no contact list in its batch's outputs: its worlds' models carry MuJoCo contact
sensors between the object and the same four roles (the fixed jaw's boxes, the moving jaw, the platform, the world
body), and :meth:`dqwarp.physics_c.MujocoCPhysics.object_contacts` turns their counts into the same flags.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from dqwarp.kernels import contacts as kc

__all__ = ["CONTACT_ROLES", "ObjectContacts"]

CONTACT_ROLES = ("fixed_jaw", "moving_jaw", "platform", "ground")
"""Columns of :attr:`ObjectContacts.flags`."""

FIXED_JAW_BODY = "link06"
"""The body of the Z1's fixed jaw; its box shapes are the jaw (its capsule is the wrist)."""
MOVING_JAW_BODY = "gripperMover"
"""The body of the Z1's hinged jaw; all its shapes are the jaw."""


def shape_roles(world) -> np.ndarray:
    """Role of every Newton shape of a :class:`~dqwarp.world.World` (host, once): (S,) int32, one of
    ``kernels.contacts.ROLE_*`` or -1."""
    import newton

    m = world.model
    body = m.shape_body.numpy()
    typ = m.shape_type.numpy()
    bpw = world.bodies_per_world
    fixed, moving = world.body_index[FIXED_JAW_BODY], world.body_index[MOVING_JAW_BODY]
    roles = np.full(m.shape_count, -1, np.int32)
    for s in range(m.shape_count):
        b = int(body[s])
        if b < 0:  # static: the terrain heightfield or the ground plane
            roles[s] = kc.ROLE_GROUND
            continue
        local = b % bpw
        if local == world.object_body:
            roles[s] = kc.ROLE_OBJECT
        elif local == world.platform_body:
            roles[s] = kc.ROLE_PLATFORM
        elif local == fixed and typ[s] == int(newton.GeoType.BOX):
            roles[s] = kc.ROLE_FIXED_JAW
        elif local == moving:
            roles[s] = kc.ROLE_MOVING_JAW
    return roles


class ObjectContacts:
    """Per-world contact flags of the object (see the module docstring for the contract).

    Attributes:
        flags: (N, 4) int32, columns :data:`CONTACT_ROLES`, written by :meth:`update`.
        flags_t: Zero-copy torch view of ``flags``.

    Args:
        world: A :class:`~dqwarp.world.World` built with ``with_objects=True``.
        max_dist: Contacts farther apart than this [m] do not count (MuJoCo reports those within the margin).
    """

    def __init__(self, world, max_dist: float = 0.0):
        if world.object_body < 0:
            raise ValueError("ObjectContacts needs a World built with with_objects=True")
        self.world = world
        self.max_dist = float(max_dist)
        dev = world.device
        self._shape_role = wp.array(shape_roles(world), dtype=wp.int32, device=dev)
        self.flags = wp.zeros((world.num_worlds, kc.N_CONTACT_ROLES), dtype=wp.int32, device=dev)
        self.flags_t = wp.to_torch(self.flags)
        solver = world.solver
        if world.physics is not None:
            if self.max_dist != 0.0:
                raise ValueError("the MuJoCo C backend's contact sensors count touching contacts only: max_dist 0")
            if not world.physics.has_object_contacts:
                raise ValueError("the MuJoCo C model carries no object contact sensors")
        elif getattr(solver, "mjw_data", None) is None or solver.mjc_geom_to_newton_shape is None:
            raise NotImplementedError(
                f"ObjectContacts reads mujoco_warp's contacts; {type(solver).__name__} has none (add its branch)"
            )

    def update(self) -> None:
        """Write :attr:`flags` from the last physics step's contacts (kernels only)."""
        w = self.world
        if w.physics is not None:  # MuJoCo C: the contact sensors compiled into every world's model
            w.physics.object_contacts(self.flags)
            return
        data = w.solver.mjw_data
        wp.launch(kc.clear_contact_flags_kernel, dim=w.num_worlds, outputs=[self.flags], device=w.device)
        wp.launch(
            kc.object_contact_flags_mjw_kernel,
            dim=data.naconmax,
            inputs=[
                data.nacon,
                data.contact.geom,
                data.contact.worldid,
                data.contact.dist,
                w.solver.mjc_geom_to_newton_shape,
                self._shape_role,
                self.max_dist,
            ],
            outputs=[self.flags],
            device=w.device,
        )
