"""Left-right (sagittal) mirror of the LLP's observations and actions, for rsl-rl's symmetry extension.

The B1 + Z1 is symmetric about its sagittal (x-z) plane: the legs' hips sit at (+-0.3455, +-0.072) m, the arm base
at (0.3, 0, 0.09) m, every arm joint origin lies in the x-z plane, and the default pose is mirrored (hips +-0.2
rad, waist, forearm roll 0). Reflecting a state in that plane (y -> -y) gives a state that the robot can be in, and
the reflected action is the one a symmetric policy takes there. rsl-rl's :class:`~rsl_rl.extensions.Symmetry`
appends the reflected (observation, action) pairs to every mini-batch (``use_data_augmentation``) and/or penalises
the difference between the policy's action on a reflected observation and the reflected action
(``use_mirror_loss``; Mittal et al., ICRA 2024).

What the reflection does to each quantity (policy joint order FR, FL, RR, RL x hip, thigh, calf, then the arm):

* roll -> -roll, pitch kept; angular velocity (wx, wy, wz) -> (-wx, wy, -wz) (a pseudo-vector); linear velocity
  and positions (x, y, z) -> (x, -y, z); the commanded yaw rate changes sign, the forward speed does not.
* Legs: the right and left legs swap (FR <-> FL, RR <-> RL); a hip (abduction, axis x) changes sign, thigh and calf
  (axis y) keep theirs. This holds for joint angles relative to the default pose, velocities and actions, because
  the default hips are mirrored (-0.2 right, +0.2 left), and for per-leg quantities (contacts, motor strengths).
* Arm: joints about z (waist, forearm roll) and x (wrist rotate) change sign, those about y (shoulder, elbow,
  wrist angle) keep theirs. The wrist rotate is mirrored about its default 1.57 rad rather than about 0 (the
  observations hold angles relative to the default, so both are a change of sign there): the
  exact reflection of the gripper at roll +pi/2 is the gripper at -pi/2, which the goals never ask for; the same
  gripper rolled by pi about its own axis is at +pi/2 again, and differs from the exact reflection only by the
  gripper's mass asymmetry about that axis, which the legs do not feel. (The goal orientations are mirrored the
  same way: rpy (r, p, y) -> (pi - r, p, -y).)
* Gait clock: ``sin(2 pi (phase + offset_f))`` with the trot offsets FR 0, FL 0.5, RR 0.5, RL 0 swaps between the
  legs, which is the reflected robot's clock at ``phase + 0.5``; the gait prior of
  :func:`~dqwarp.kernels.locomotion.gait_prior` is equivariant under that shift (stride amplitude
  ``vx + s 0.2 yaw`` with the leg's side ``s``, hip swing ``turn * yaw``), so the reflected action needs no
  other correction. The walking flag is kept.

Layouts: :data:`dqwarp.kernels.locomotion.PROPRIO_DIM` (67, documented in ``compute_locomotion_obs_kernel``) and
:data:`~dqwarp.kernels.locomotion.PRIV_DIM` (21).
"""

from __future__ import annotations

import numpy as np

from dqwarp.kernels import locomotion as kl

__all__ = ["ACTION_MIRROR", "PRIVILEGED_MIRROR", "PROPRIO_MIRROR", "mirror", "mirror_llp"]

_LEG_PERM = np.array([3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8])
_LEG_SIGN = np.tile([-1.0, 1.0, 1.0], 4)
_ARM_SIGN = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
_FEET_PERM = np.array([1, 0, 3, 2])


class _Map:
    """``out[..., i] = sign[i] * x[..., perm[i]]`` (a signed permutation along the last axis)."""

    def __init__(self, dim: int) -> None:
        self.perm = np.arange(dim)
        self.sign = np.ones(dim)
        self._k = 0

    def take(self, n: int, perm=None, sign=None) -> _Map:
        """The next ``n`` entries: permuted within the block by ``perm``, signed by ``sign``."""
        k = self._k
        if perm is not None:
            self.perm[k : k + n] = k + np.asarray(perm)
        if sign is not None:
            self.sign[k : k + n] = sign
        self._k = k + n
        return self

    def done(self) -> tuple[np.ndarray, np.ndarray]:
        if self._k != len(self.perm):
            raise AssertionError(f"mirror map covers {self._k} of {len(self.perm)} entries")
        return self.perm, self.sign


def _joint_block(m: _Map) -> _Map:
    """Legs (12) then arm (6) of one joint quantity, relative to the default pose."""
    return m.take(12, _LEG_PERM, _LEG_SIGN).take(6, sign=_ARM_SIGN)


def _proprio_map():
    m = _Map(kl.PROPRIO_DIM)
    m.take(2, sign=[-1.0, 1.0])  # roll, pitch
    m.take(3, sign=[-1.0, 1.0, -1.0])  # base angular velocity
    _joint_block(m)  # joint positions - default
    _joint_block(m)  # joint velocities x 0.05
    m.take(12, _LEG_PERM, _LEG_SIGN)  # last leg actions
    m.take(4, _FEET_PERM)  # foot contacts
    m.take(2, sign=[1.0, -1.0])  # commands vx, yaw rate
    m.take(3, sign=[1.0, -1.0, 1.0])  # EE goal relative to the arm base
    m.take(4, _FEET_PERM)  # gait clock
    m.take(1)  # walking flag
    return m.done()


def _privileged_map():
    m = _Map(kl.PRIV_DIM)
    m.take(3, sign=[1.0, -1.0, 1.0])  # base linear velocity
    m.take(1)  # height above the terrain
    m.take(1)  # added base mass
    m.take(3, sign=[1.0, -1.0, 1.0])  # base COM offset
    m.take(1)  # friction
    m.take(12, _LEG_PERM)  # motor strength - 1 (per joint, no sign)
    return m.done()


def _action_map():
    m = _Map(12)
    m.take(12, _LEG_PERM, _LEG_SIGN)
    return m.done()


PROPRIO_MIRROR = _proprio_map()
"""``(perm, sign)`` of the proprioception (67,): ``out[i] = sign[i] * x[perm[i]]``."""
PRIVILEGED_MIRROR = _privileged_map()
"""``(perm, sign)`` of the privileged group (21,)."""
ACTION_MIRROR = _action_map()
"""``(perm, sign)`` of the 12 leg actions."""

_GROUPS = {"policy": PROPRIO_MIRROR, "history": PROPRIO_MIRROR, "privileged": PRIVILEGED_MIRROR}
_cache: dict = {}


def _tensors(spec, device, dtype):
    key = (id(spec), str(device), dtype)
    if key not in _cache:
        import torch

        perm, sign = spec
        _cache[key] = (
            torch.as_tensor(perm, device=device, dtype=torch.long),
            torch.as_tensor(sign, device=device, dtype=dtype),
        )
    return _cache[key]


def mirror(x, spec):
    """Reflect ``x`` (..., D) with a ``(perm, sign)`` map of size ``d`` that divides ``D`` (a stack of
    ``D / d`` frames, such as the history, is reflected frame by frame). Returns a new tensor of the same shape."""
    perm, sign = _tensors(spec, x.device, x.dtype)
    d = perm.shape[0]
    if x.shape[-1] % d:
        raise ValueError(f"last dimension {x.shape[-1]} is not a multiple of the map's {d}")
    frames = x.reshape(*x.shape[:-1], x.shape[-1] // d, d)
    return (frames[..., perm] * sign).reshape(x.shape)


def mirror_llp(env=None, obs=None, actions=None):
    """rsl-rl's ``data_augmentation_func`` for the LLP: the batch followed by its reflection.

    Args:
        env: the task (unused: the layouts are fixed).
        obs: ``TensorDict`` (B,) with the groups ``"policy"`` (B, 67), ``"history"`` (B, H * 67) and/or
            ``"privileged"`` (B, 21), or None.
        actions: leg actions (B, 12), or None.

    Returns:
        ``(obs (2B,), actions (2B, 12))``, originals first; each None where its input is None.

    Raises:
        KeyError: on an observation group this map does not know.
    """
    import torch
    from tensordict import TensorDict

    out_obs = out_act = None
    if obs is not None:
        unknown = set(obs.keys()) - set(_GROUPS)
        if unknown:
            raise KeyError(f"no mirror map for observation groups {sorted(unknown)}; known: {sorted(_GROUPS)}")
        mirrored = TensorDict({k: mirror(obs[k], _GROUPS[k]) for k in obs.keys()}, batch_size=obs.batch_size)
        out_obs = torch.cat([obs, mirrored], dim=0)
    if actions is not None:
        out_act = torch.cat([actions, mirror(actions, ACTION_MIRROR)], dim=0)
    return out_obs, out_act
