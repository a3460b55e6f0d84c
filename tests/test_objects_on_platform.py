"""Every YCB object rests on the static platform for 1 s: no drift, no jitter, no sinking.

Objects are spawned 2 mm above the platform in their canonical pose; they get 0.5 s to settle into their stable
pose (a fruit rolls onto its flat side, a tool tips onto its handle), then must rest for 1 s.
"""

import numpy as np
import pytest

from dqwarp.objects import load_manifest
from dqwarp.terrain import make_terrain_cfg
from dqwarp.world import World, make_world_cfg

DRIFT_XY_M = 0.01
SINK_M = 0.002
FINAL_SPEED_M_S = 0.02
TILT_RAD = 0.05


@pytest.fixture(scope="module", params=["mujoco_warp", "mujoco_c"])
def world(request):
    ids = tuple(o.ycb_id for o in load_manifest())
    return World(make_world_cfg(num_worlds=len(ids), objects=ids, leg_kp=250.0, leg_kd=6.0,
                                terrain=make_terrain_cfg(mode="flat"), seed=0, physics=request.param))


def test_each_object_rests_on_the_platform(world):
    for _ in range(25):  # 0.5 s to settle
        world.step()
    start = world.object_pose.numpy().copy()
    top = world.platform_pose.numpy()[:, 2] + 0.5 * world.cfg.platform_size[2]
    for _ in range(50):  # 1 s
        world.step()
    end = world.object_pose.numpy()
    speed = np.linalg.norm(world.body_qd.numpy()[:, world.object_body, :3], axis=1)
    drift = np.linalg.norm(end[:, :2] - start[:, :2], axis=1)
    sink = start[:, 2] - end[:, 2]
    tilt = 2 * np.arccos(np.clip(np.abs(np.sum(end[:, 3:] * start[:, 3:], axis=1)), 0, 1))
    bad = []
    for w, ob in enumerate(world.objects):
        if drift[w] > DRIFT_XY_M or sink[w] > SINK_M or speed[w] > FINAL_SPEED_M_S or tilt[w] > TILT_RAD:
            bad.append((ob.ycb_id, round(float(drift[w]), 4), round(float(sink[w]), 4), round(float(speed[w]), 4),
                        round(float(tilt[w]), 3)))
    assert not bad, f"(id, drift, sink, speed, tilt): {bad}"
    assert np.all(world.platform_pose.numpy()[:, 2] + 0.5 * world.cfg.platform_size[2] - top < 0.003)
