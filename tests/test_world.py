"""World: standing under PD on flat and rough terrain, capture parity, non-finite worlds flagged and reset."""

import numpy as np
import pytest
import warp as wp

from dqwarp.terrain import make_terrain_cfg
from dqwarp.world import World, make_world_cfg

# Standing band (documented in docs/simulation.md): trunk height [m] above the terrain under PD at Kp 250 / Kd 6
# (the spec's Kp 80 is the policy's gain and squats), and trunk up-vector z.
STAND_Z = (0.40, 0.62)
UPRIGHT = 0.95
STEPS_2S = 100  # 100 control steps x 20 ms


PHYSICS = ["mujoco_warp", "mujoco_c"]


def _stand_cfg(mode: str, capture: bool = True, with_objects: bool = False, physics: str = "mujoco_warp"):
    return make_world_cfg(
        physics=physics,
        num_worlds=8,
        leg_kp=250.0,
        leg_kd=6.0,
        terrain=make_terrain_cfg(mode=mode),
        capture=capture,
        with_objects=with_objects,
        seed=3,
    )


def _up_z(q):
    x, y = q[:, 3], q[:, 4]
    return 1.0 - 2.0 * (x * x + y * y)


@pytest.mark.parametrize("physics", PHYSICS)
@pytest.mark.parametrize("mode", ["flat", "rough"])
def test_stands_for_two_seconds(mode, physics):
    w = World(_stand_cfg(mode, physics=physics))
    for _ in range(STEPS_2S):
        w.step()
    pose = w.root_pose.numpy()
    assert np.isfinite(pose).all()
    ground = 0.0
    if w.terrain is not None:
        h = w.terrain.heights.numpy()
        ground = h.max(axis=(1, 2))  # upper bound of the terrain under the robot
        assert h.max() > 0.02  # the terrain is really rough
    z = pose[:, 2] - ground
    assert (pose[:, 2] > STAND_Z[0]).all() and (z < STAND_Z[1]).all(), pose[:, 2]
    assert (_up_z(pose) > UPRIGHT).all()
    assert not w.nonfinite.numpy().any()


@pytest.mark.parametrize("physics", PHYSICS)
def test_captured_equals_eager(physics):
    a = World(_stand_cfg("flat", capture=True, physics=physics))
    b = World(_stand_cfg("flat", capture=False, physics=physics))
    for _ in range(25):
        a.step()
        b.step()
    np.testing.assert_allclose(a.root_pose.numpy(), b.root_pose.numpy(), atol=1e-5)
    np.testing.assert_allclose(a.dof_pos.numpy(), b.dof_pos.numpy(), atol=1e-4)


@pytest.mark.parametrize("physics", PHYSICS)
def test_nonfinite_world_is_flagged_and_reset(physics):
    w = World(_stand_cfg("flat", physics=physics))
    w.step()
    qd = wp.to_torch(w.state_0.joint_qd).view(w.num_worlds, -1)
    qd[2, 0] = float("nan")  # blow world 2 up on purpose
    w.step()
    flags = w.nonfinite.numpy()
    assert flags[2] and flags.sum() == 1
    w.joint_target[:, -7:] += 0.1  # PD targets of seven joints moved off the default pose
    before = w.root_pose.numpy().copy()
    targets = w.joint_target.numpy().copy()
    w.reset_nonfinite()
    after = w.root_pose.numpy()
    assert np.isfinite(after).all()
    np.testing.assert_allclose(after[2, :3], w.spawn_root.numpy()[2, :3], atol=1e-5)
    others = [i for i in range(w.num_worlds) if i != 2]
    np.testing.assert_array_equal(after[others], before[others])
    # the reset world's PD targets are back at its default pose (the arm IK moves targets from their last value)
    np.testing.assert_allclose(w.joint_target.numpy()[2], w.dof_pos.numpy()[2], atol=1e-6)
    np.testing.assert_array_equal(w.joint_target.numpy()[others], targets[others])
    assert not w.nonfinite.numpy().any()


def test_bad_device_is_refused():
    with pytest.raises(ValueError, match="valid"):
        World(make_world_cfg(device="tpu", with_objects=False))


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("contact_cone", "soft", "contact_cone"),
        ("contact_impratio", 0.5, "contact_impratio"),
        ("object_friction", 0.0, "friction"),
    ],
)
def test_bad_contact_settings_are_refused(field, value, message):
    with pytest.raises(ValueError, match=message):
        World(make_world_cfg(with_objects=False, **{field: value}))


def test_contact_model_reaches_the_solver():
    w = World(
        make_world_cfg(num_worlds=1, with_objects=False, contact_cone="elliptic", contact_impratio=10.0, capture=False)
    )
    opt = w.solver.mjw_model.opt
    assert int(opt.cone) == 1  # mjCONE_ELLIPTIC
    assert float(opt.impratio_invsqrt.numpy().ravel()[0]) == pytest.approx(10.0**-0.5)
