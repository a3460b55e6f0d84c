"""The MuJoCo C backend against mujoco_warp: trajectories from identical states, per-world model fields, terrain,
partial resets, allocation, refusals."""

import re

import newton
import numpy as np
import pytest
import warp as wp

from dqwarp.terrain import make_terrain_cfg
from dqwarp.world import World, make_world_cfg

# Tolerances of the parity test (float32 mujoco_warp against float64 MuJoCo C with a float32 state, 50 control
# steps = 1 s of a robot held by PD on rough terrain with an object on the platform). Measured (this
# scene, seed 5): trunk 7.9 mm (the feet's contacts on the rough terrain), objects 0.18 mm.
TRUNK_TOL_M = 0.02
OBJECT_TOL_M = 0.002
OBJECTS = ("005_tomato_soup_can", "057_racquetball", "033_spatula", "025_mug")


def _cfg(physics, **kw):
    base = dict(num_worlds=4, objects=OBJECTS, leg_kp=250.0, leg_kd=6.0, seed=5, physics=physics)
    return make_world_cfg(**{**base, **kw})


@pytest.fixture(scope="module")
def pair():
    return World(_cfg("mujoco_warp")), World(_cfg("mujoco_c"))


def test_trajectories_agree_with_mujoco_warp(pair):
    warp_world, c_world = pair
    assert [o.ycb_id for o in warp_world.objects] == [o.ycb_id for o in c_world.objects]
    np.testing.assert_array_equal(warp_world.terrain.heights.numpy(), c_world.terrain.heights.numpy())
    trunk, obj = [], []
    for _ in range(50):
        warp_world.step()
        c_world.step()
        trunk.append(np.abs(warp_world.root_pose.numpy()[:, :3] - c_world.root_pose.numpy()[:, :3]).max())
        obj.append(np.abs(warp_world.object_pose.numpy()[:, :3] - c_world.object_pose.numpy()[:, :3]).max())
    assert max(trunk) < TRUNK_TOL_M, trunk
    assert max(obj) < OBJECT_TOL_M, obj
    assert max(trunk) > 0.0  # two different integrators, not one world read twice
    assert not c_world.nonfinite.numpy().any()


def test_each_world_runs_its_own_object_and_terrain(pair):
    _, c_world = pair
    phys = c_world.physics
    dataid = c_world.solver.mjw_model.geom_dataid.numpy()
    for w, model in enumerate(phys.models):
        ng = dataid.shape[1]
        np.testing.assert_array_equal(model.geom_dataid[:ng], dataid[w % dataid.shape[0]])
        np.testing.assert_array_equal(model.hfield_data, c_world.terrain.normalized.numpy()[w])
        used = model.geom_dataid[(model.geom_type == 7) & (model.geom_contype != 0)]
        assert (model.mesh_graphadr[used] >= 0).all() and (model.mesh_polynum[used] > 0).all()
    assert not np.array_equal(phys.models[0].hfield_data, phys.models[1].hfield_data)


def test_resampled_terrain_reaches_only_its_world(pair):
    _, c_world = pair
    phys = c_world.physics
    before = [m.hfield_data.copy() for m in phys.models]
    mask = wp.array([False, True, False, False], dtype=wp.bool)
    c_world.terrain.resample(mask)
    after = [m.hfield_data for m in phys.models]
    assert not np.array_equal(before[1], after[1])
    for w in (0, 2, 3):
        np.testing.assert_array_equal(before[w], after[w])
    np.testing.assert_array_equal(after[1], c_world.terrain.normalized.numpy()[1])


def test_changed_model_fields_reach_each_world():
    w = World(_cfg("mujoco_c", num_worlds=2, terrain=make_terrain_cfg(mode="flat"), capture=False))
    trunk = w.body_index["trunk"]
    mass = w.model.body_mass.numpy()
    mass[w.bodies_per_world + trunk] += 7.0  # world 1 only
    w.model.body_mass.assign(mass)
    w.notify_model_changed(newton.ModelFlags.BODY_INERTIAL_PROPERTIES)
    mjw = w.solver.mjw_model.body_mass.numpy()
    b = int(np.flatnonzero(w.solver.mjc_body_to_newton.numpy()[1] == w.bodies_per_world + trunk)[0])
    assert w.physics.models[1].body_mass[b] == pytest.approx(mjw[1, b])
    assert w.physics.models[1].body_mass[b] == pytest.approx(w.physics.models[0].body_mass[b] + 7.0, abs=1e-4)


def test_partial_reset_leaves_other_worlds_untouched():
    a, b = World(_cfg("mujoco_c", capture=False)), World(_cfg("mujoco_c", capture=False))
    for _ in range(10):
        a.step()
        b.step()
    a.reset(wp.array([False, False, True, False], dtype=wp.bool))
    for _ in range(10):
        a.step()
        b.step()
    others = [0, 1, 3]
    np.testing.assert_array_equal(a.root_pose.numpy()[others], b.root_pose.numpy()[others])
    np.testing.assert_array_equal(a.object_pose.numpy()[others], b.object_pose.numpy()[others])
    assert not np.array_equal(a.root_pose.numpy()[2], b.root_pose.numpy()[2])


def test_step_allocates_nothing(pair):
    _, c_world = pair
    c_world.step()
    reports = []
    with wp.ScopedMemoryTracker("step", report_func=reports.append):
        for _ in range(3):
            c_world.step()
    assert re.search(r"Total allocations:\s*\n\s*Peak usage", reports[0]), reports[0]


def test_diverging_world_is_flagged_nonfinite():
    w = World(_cfg("mujoco_c", num_worlds=2, terrain=make_terrain_cfg(mode="flat")))
    w.step()
    qvel = w.physics.batch.bind("qvel")
    warning = w.physics.batch.warning
    w.physics._warning_seen.numpy()[1, 5] = warning[1, 5, 1] - 1  # as if MuJoCo C had just reset world 1
    w.step()
    assert w.nonfinite.numpy().tolist() == [False, True]
    w.reset_nonfinite()
    w.step()
    assert not w.nonfinite.numpy().any() and np.isfinite(qvel).all()


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(physics="physx"), "valid are mujoco_warp, mujoco_c"),
        (dict(physics="mujoco_c", device="cuda:0"), "CPU only"),
        (dict(physics="mujoco_c", physics_threads=0), "physics_threads"),
    ],
)
def test_bad_physics_is_refused(overrides, message):
    with pytest.raises(ValueError, match=message):
        World(make_world_cfg(with_objects=False, **overrides))


def test_object_contacts_on_the_platform(pair):
    _, c_world = pair
    flags = wp.zeros((c_world.num_worlds, 4), dtype=wp.int32)
    for _ in range(5):
        c_world.step()
    c_world.physics.object_contacts(flags)
    # every object rests on its platform, far from the robot's jaws and above the ground
    np.testing.assert_array_equal(flags.numpy(), np.tile([0, 0, 1, 0], (c_world.num_worlds, 1)))


def test_object_contacts_find_the_ground():
    w = World(_cfg("mujoco_c", num_worlds=2, terrain=make_terrain_cfg(mode="flat"), capture=False))
    w.spawn_object.assign(np.array([[1.0, 1.0, 0.2], [1.0, 1.0, 0.2]], np.float32))  # beside the platform
    w.reset(w._all_mask)
    for _ in range(40):
        w.step()
    flags = wp.zeros((2, 4), dtype=wp.int32)
    w.physics.object_contacts(flags)
    np.testing.assert_array_equal(flags.numpy(), [[0, 0, 0, 1], [0, 0, 0, 1]])


@pytest.mark.parametrize(
    "cli, args, message",
    [
        ("train", ["--physics", "mujoco_c", "--device", "cuda"], "runs on the CPU only"),
        ("eval", ["--physics", "physx"], "invalid choice: 'physx'"),
        ("render", ["--physics", "mujoco_c", "--device", "cuda:0", "--out", "unused"], "runs on the CPU only"),
    ],
)
def test_cli_refuses_bad_physics_before_start_up(cli, args, message):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", f"dqwarp.{cli}", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and message in r.stderr, r.stderr[-500:]
    assert "Traceback" not in r.stderr
