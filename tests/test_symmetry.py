"""The left-right mirror of the LLP (dqwarp.symmetry): an involution, consistent with the physics, and usable by
rsl-rl's symmetry extension."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from dqwarp.kernels import locomotion as kl
from dqwarp.symmetry import ACTION_MIRROR, PRIVILEGED_MIRROR, PROPRIO_MIRROR, mirror, mirror_llp


@pytest.mark.parametrize("spec", [PROPRIO_MIRROR, PRIVILEGED_MIRROR, ACTION_MIRROR])
def test_each_map_is_a_signed_permutation_and_an_involution(spec):
    perm, sign = spec
    assert sorted(perm) == list(range(len(perm)))
    assert set(np.abs(sign)) == {1.0}
    x = torch.randn(5, 3 * len(perm))  # a stack of three frames, as the history
    assert torch.equal(mirror(mirror(x, spec), spec), x)
    assert not torch.allclose(mirror(x, spec), x)


def test_the_proprioception_mirrors_the_last_actions_as_the_actions():
    perm, sign = PROPRIO_MIRROR
    a_perm, a_sign = ACTION_MIRROR
    k = 5 + 2 * 18  # roll/pitch, angular velocity, joint positions and velocities
    assert list(perm[k : k + 12] - k) == list(a_perm) and list(sign[k : k + 12]) == list(a_sign)


def test_mirror_llp_appends_the_mirrored_batch():
    b, h = 6, 10
    obs = TensorDict(
        {
            "policy": torch.randn(b, kl.PROPRIO_DIM),
            "history": torch.randn(b, h * kl.PROPRIO_DIM),
            "privileged": torch.randn(b, kl.PRIV_DIM),
        },
        batch_size=[b],
    )
    act = torch.randn(b, 12)
    out, out_act = mirror_llp(obs=obs, actions=act)
    assert out.batch_size[0] == 2 * b and out_act.shape == (2 * b, 12)
    for k in obs.keys():
        assert torch.equal(out[k][:b], obs[k])
    assert torch.equal(out["policy"][b:], mirror(obs["policy"], PROPRIO_MIRROR))
    frames = out["history"][b:].view(b, h, kl.PROPRIO_DIM)
    assert torch.equal(frames[:, 3], mirror(obs["history"].view(b, h, -1)[:, 3], PROPRIO_MIRROR))
    assert torch.equal(out_act[b:], mirror(act, ACTION_MIRROR))
    assert mirror_llp(obs=None, actions=act)[0] is None
    with pytest.raises(KeyError, match="grasps"):
        mirror_llp(obs=TensorDict({"grasps": torch.zeros(b, 3)}, batch_size=[b]))


def _quat_rpy(r, p, y):
    """x, y, z, w of Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = np.cos(r / 2), np.sin(r / 2), np.cos(p / 2), np.sin(p / 2), np.cos(y / 2), np.sin(y / 2)
    x = sr * cp * cy - cr * sp * sy
    y_ = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    return np.array([x, y_, z, cr * cp * cy + sr * sp * sy])


def test_a_mirrored_world_observes_the_mirror_of_the_original():
    """Two worlds on flat ground without randomisation: world 1 gets the mirrored commands, EE goal, gait phase
    and actions of world 0. Its observations must be the mirror of world 0's (up to the solver's asymmetries),
    and far from world 0's own."""
    from dqwarp.tasks.locomotion import LocomotionTask, make_locomotion_cfg
    from dqwarp.terrain import make_terrain_cfg

    cfg = make_locomotion_cfg(
        num_envs=2,
        seed=3,
        terrain=make_terrain_cfg(mode="flat"),
        spawn_xy=0.0,
        spawn_yaw=0.0,
        added_mass_kg=(0.0, 0.0),
        com_offset_m=0.0,
        friction_range=(1.0, 1.0),
        motor_strength=(1.0, 1.0),
        push_interval_s=0.0,
        external_commands=True,
    )
    task = LocomotionTask(cfg)
    cmds, goal_pos, goal_quat = task.command_arrays
    cmds.assign(np.array([[0.5, 0.4], [0.5, -0.4]], np.float32))
    base = task.world._root_pose.numpy()[:, :3]
    offset = np.array([0.6, 0.15, 0.35])
    goal_pos.assign(np.stack([base[0] + offset, base[1] + offset * [1, -1, 1]]).astype(np.float32))
    r, p, y = 1.9, 0.3, 0.4
    goal_quat.assign(np.stack([_quat_rpy(r, p, y), _quat_rpy(np.pi - r, p, -y)]).astype(np.float32))
    phase = task._gait_phase.numpy()
    phase[1] = 0.5
    task._gait_phase.assign(phase)
    gen = torch.Generator().manual_seed(0)
    worst = {"policy": 0.0, "privileged": 0.0}
    plain = 0.0
    for _ in range(20):
        a0 = (torch.rand(1, 12, generator=gen) - 0.5) * 0.6
        obs, _, dones, _ = task.step(torch.cat([a0, mirror(a0, ACTION_MIRROR)]))
        assert not dones.any()
        for group, spec in (("policy", PROPRIO_MIRROR), ("privileged", PRIVILEGED_MIRROR)):
            o = obs[group]
            worst[group] = max(worst[group], (o[1] - mirror(o[:1], spec)[0]).abs().max().item())
        plain = max(plain, (obs["policy"][1] - obs["policy"][0]).abs().max().item())
    assert worst["policy"] < 0.05, worst  # measured 0.026
    assert worst["privileged"] < 0.01, worst  # measured 0.004
    assert plain > 0.5  # measured 1.9: the worlds do differ
