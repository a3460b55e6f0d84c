"""The exported USD stage opens with pxr, carries time samples, and its trunk follows the simulation."""

import numpy as np
from pxr import Usd, UsdGeom

from dqwarp.export_usd import export_episode
from dqwarp.terrain import make_terrain_cfg
from dqwarp.world import World, make_world_cfg

STEPS = 10


def test_export_animates_the_simulated_trunk(tmp_path):
    out = export_episode(tmp_path / "scene.usda", worlds=2, steps=STEPS, objects=("025_mug",), seed=4, terrain="rough")
    stage = Usd.Stage.Open(str(out))
    assert stage.GetEndTimeCode() == STEPS
    trunk = stage.GetPrimAtPath("/World/world_1/robot/trunk")
    assert trunk.IsValid()
    translate = UsdGeom.Xformable(trunk).GetOrderedXformOps()[0]
    assert len(translate.GetTimeSamples()) == STEPS + 1
    assert stage.GetPrimAtPath("/World/world_0/object").IsValid()
    assert stage.GetPrimAtPath("/World/world_0/terrain").IsValid()
    # same configuration, simulated again: the exported trunk height is the simulated one
    w = World(
        make_world_cfg(
            num_worlds=2, seed=4, objects=("025_mug",), leg_kp=250.0, leg_kd=6.0, terrain=make_terrain_cfg(mode="rough")
        )
    )
    heights = [w.root_pose.numpy()[1, 2]]
    for _ in range(STEPS):
        w.step()
        heights.append(w.root_pose.numpy()[1, 2])
    exported = [translate.Get(t)[2] for t in range(STEPS + 1)]
    np.testing.assert_allclose(exported, heights, atol=1e-5)


def test_export_scripted_episode_records_every_control_step(tmp_path):
    """``--policy scripted --level 2``: a DQ-Bench episode, each high-level step's 7-8 control steps recorded, the
    platform moving."""
    out = export_episode(
        tmp_path / "ep.usda", worlds=1, steps=3, objects=("025_mug",), seed=1, policy="scripted", level=2
    )
    stage = Usd.Stage.Open(str(out))
    assert stage.GetEndTimeCode() == 7 + 8 + 7
    assert stage.GetRootLayer().customLayerData["dqwarp:policy"] == "scripted"
    plat = UsdGeom.Xformable(stage.GetPrimAtPath("/World/world_0/platform")).GetOrderedXformOps()[0]
    p0, p1 = np.array(plat.Get(0)), np.array(plat.Get(22))
    assert len(plat.GetTimeSamples()) == 23 and np.linalg.norm(p1[:2] - p0[:2]) > 0.01
