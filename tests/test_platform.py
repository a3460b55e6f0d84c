"""Platform motion for DQ-Bench levels 0-4: speed bands, heights, walls, mode changes, seeds, partial resets, and
objects riding the PD-driven platform through a 15 s episode per level.

The kinematic tests drive :class:`PlatformTrajectory` on a stand-in world (the reference arrays only); the physics
test runs a real :class:`World` (flat terrain, robot standing 2 m away under PD).
"""

from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from dqwarp.platform import PlatformTrajectory, make_platform_cfg, measure_object_slide
from dqwarp.world import make_world_cfg

DT = 0.005
EPISODE_STEPS = 3000  # 15 s of 5 ms physics steps
HALF_H = 0.05  # half the default platform height [m]
LIFT = 0.03  # stand-in object's rest lift above the platform top [m]
# Object riding the platform (physics test): largest slide on the platform over 15 s after settling; measured
# 0.4-1.5 mm for the ball and the box here, at most 23 mm over all 43 objects (docs/platform.md).
SLIDE_BOUND_M = 0.015
TRACK_BOUND_M = 0.01


def _stand_in_world(n: int, world_offset: int = 0) -> SimpleNamespace:
    """The parts of a World that PlatformTrajectory touches."""
    cfg = make_world_cfg(num_worlds=n, world_offset=world_offset)
    sp = np.tile(np.array(cfg.platform_pos, np.float32), (n, 1))
    so = sp.copy()
    so[:, 2] += HALF_H + LIFT
    return SimpleNamespace(
        cfg=cfg,
        num_worlds=n,
        device=wp.get_device("cpu"),
        platform_body=19,
        spawn_platform=wp.array(sp, dtype=wp.vec3),
        spawn_object=wp.array(so, dtype=wp.vec3),
        platform_ref_pos=wp.array(sp, dtype=wp.vec3),
        platform_ref_vel=wp.zeros(n, dtype=wp.vec3),
        platform_ref_quat=wp.array(np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)).astype(np.float32), dtype=wp.quat),
    )


def _mask(n: int, idx=None) -> wp.array:
    m = np.ones(n, bool) if idx is None else np.isin(np.arange(n), idx)
    return wp.array(m, dtype=wp.bool)


def _snapshot(w, t) -> dict:
    arrays = {
        "pos": w.platform_ref_pos,
        "vel": w.platform_ref_vel,
        "quat": w.platform_ref_quat,
        "spawn_p": w.spawn_platform,
        "spawn_o": w.spawn_object,
    }
    for name in ("rng", "yaw", "yaw_rate", "speed_target", "heading", "vel_target", "mode_steps_left"):
        arrays[name] = getattr(t, name)
    return {k: v.numpy().copy() for k, v in arrays.items()}


@pytest.fixture(scope="module")
def episode():
    """40 worlds per level 0-4, one 15 s episode, the reference recorded every physics step."""
    per = 40
    levels = np.repeat(np.arange(5), per)
    n = len(levels)
    w = _stand_in_world(n)
    cfg = make_platform_cfg()
    t = PlatformTrajectory(w, cfg, levels, seed=7)
    t.reset(_mask(n))
    rec = {"spawn_p": w.spawn_platform.numpy().copy(), "spawn_o": w.spawn_object.numpy().copy()}
    pos, vel, quat, speed, left, yaw = [w.platform_ref_pos.numpy().copy()], [], [], [], [], []
    for _ in range(EPISODE_STEPS):
        t.substep()
        pos.append(w.platform_ref_pos.numpy().copy())
        vel.append(w.platform_ref_vel.numpy().copy())
        quat.append(w.platform_ref_quat.numpy().copy())
        speed.append(t.planar_speed.numpy().copy())
        left.append(t.mode_steps_left.numpy().copy())
        yaw.append(t.yaw.numpy().copy())
    rec.update(
        pos=np.array(pos),
        vel=np.array(vel),
        quat=np.array(quat),
        speed=np.array(speed),
        left=np.array(left),
        yaw=np.array(yaw),
        levels=levels,
        cfg=cfg,
        traj=t,
    )
    return rec


def test_level0_is_static(episode):
    sel = episode["levels"] == 0
    np.testing.assert_array_equal(
        episode["pos"][:, sel], np.broadcast_to(episode["spawn_p"][sel], episode["pos"][:, sel].shape)
    )
    assert not episode["vel"][:, sel].any()


@pytest.mark.parametrize("level,band", [(1, (0.0, 0.15)), (2, (0.15, 0.30))])
def test_fixed_trajectories_keep_one_speed_in_band(episode, level, band):
    sel = episode["levels"] == level
    target = episode["traj"].speed_target.numpy()[sel]
    assert (target >= band[0]).all() and (target <= band[1]).all()
    assert target.max() - target.min() > 0.3 * (band[1] - band[0])  # really sampled over the band
    ramp = int(np.ceil(band[1] / episode["cfg"].max_accel / DT)) + 1  # the start from rest
    speed = episode["speed"][ramp:, sel]
    np.testing.assert_allclose(speed, np.broadcast_to(target, speed.shape), atol=1e-5)
    assert episode["speed"][:, sel].max() <= band[1] + 1e-6


@pytest.mark.parametrize("level", [3, 4])
def test_random_trajectories_stay_below_030(episode, level):
    sel = episode["levels"] == level
    s = episode["speed"][:, sel]
    assert s.max() <= 0.30 + 1e-6
    assert np.percentile(s.max(axis=0), 50) > 0.2  # the band is used, not just its bottom


def test_arcs_at_half_of_levels_1_2(episode):
    sel = (episode["levels"] == 1) | (episode["levels"] == 2)
    rate = episode["traj"].yaw_rate_target.numpy()[sel]
    arcs = np.abs(rate) > 0
    assert 0.2 < arcs.mean() < 0.8
    assert np.abs(rate).max() <= 0.3


def test_vertical_motion_only_at_level4(episode):
    lv = episode["levels"]
    vz = episode["vel"][..., 2]
    assert not vz[:, lv < 4].any()
    z = episode["pos"][..., 2]
    np.testing.assert_array_equal(z[:, lv < 4], np.broadcast_to(z[0, lv < 4], z[:, lv < 4].shape))
    vz4 = np.abs(vz[:, lv == 4])
    assert (vz4.max(axis=0) > 0.03).all()
    assert vz4.max() <= episode["cfg"].vertical_speed_max + 1e-6


def test_heights(episode):
    top0 = episode["spawn_p"][:, 2] + HALF_H
    assert (top0 >= 0.2).all() and (top0 <= 0.7).all()
    assert top0.max() - top0.min() > 0.3
    np.testing.assert_allclose(episode["spawn_o"][:, 2], top0 + LIFT, atol=1e-6)  # the object follows the height
    np.testing.assert_allclose(episode["spawn_o"][:, :2], episode["spawn_p"][:, :2])
    top = episode["pos"][..., 2] + HALF_H
    assert top.min() >= 0.2 - 1e-6 and top.max() <= 0.9 + 1e-6
    assert top[:, episode["levels"] == 4].max() > 0.75  # level 4 uses the band above the reset range


def test_workspace_bounds(episode):
    cfg = episode["cfg"]
    p = episode["pos"]
    assert p[..., 0].min() >= cfg.workspace_x[0] and p[..., 0].max() <= cfg.workspace_x[1]
    assert p[..., 1].min() >= cfg.workspace_y[0] and p[..., 1].max() <= cfg.workspace_y[1]
    moving = episode["levels"] >= 2
    assert (np.abs(p[:, moving, 1]).max(axis=0) > 0.3).mean() > 0.5  # the platform really travels


def test_velocity_is_the_derivative_of_the_position(episode):
    dp = np.diff(episode["pos"], axis=0)
    np.testing.assert_allclose(dp, episode["vel"] * DT, atol=2e-6)
    acc = np.linalg.norm(np.diff(episode["vel"], axis=0), axis=-1) / DT
    cfg = episode["cfg"]
    # rate-limited; a level 1-2 U-turn adds the arc's centripetal part
    assert acc.max() <= cfg.max_accel + cfg.yaw_rate_max * 0.3 + 1e-3


def test_quat_follows_yaw(episode):
    q = episode["quat"]
    np.testing.assert_allclose(q[..., :2], 0.0, atol=1e-7)
    yaw = 2.0 * np.arctan2(q[..., 2], q[..., 3])
    np.testing.assert_allclose(np.cos(yaw), np.cos(episode["yaw"]), atol=1e-4)
    np.testing.assert_allclose(np.sin(yaw), np.sin(episode["yaw"]), atol=1e-4)


def test_mode_changes_every_1p2_to_1p8_s(episode):
    lv = episode["levels"]
    left = episode["left"][:, lv >= 3]
    lo, hi = (round(t / DT) for t in episode["cfg"].mode_interval_s)
    for w in range(left.shape[1]):
        change = np.flatnonzero(np.diff(left[:, w]) > 0) + 1  # the counter is refilled at a change
        assert len(change) >= 7
        gaps = np.diff(np.concatenate([[-1], change]))
        assert (gaps >= lo).all() and (gaps <= hi + 1).all(), gaps


def test_seed_and_world_offset():
    def run(n, offset, seed):
        w = _stand_in_world(n, offset)
        t = PlatformTrajectory(w, make_platform_cfg(), np.array([1, 2, 3, 4] * 3)[offset : offset + n], seed=seed)
        t.reset(_mask(n))
        for _ in range(400):
            t.substep()
        return _snapshot(w, t)

    full = run(12, 0, seed=3)
    shard = run(4, 6, seed=3)
    for k, v in shard.items():
        np.testing.assert_array_equal(v, full[k][6:10], err_msg=k)
    again = run(12, 0, seed=3)
    for k, v in again.items():
        np.testing.assert_array_equal(v, full[k], err_msg=k)
    other = run(12, 0, seed=4)
    assert not np.array_equal(other["spawn_p"], full["spawn_p"])


def test_partial_reset_leaves_other_worlds_alone():
    n = 10
    w = _stand_in_world(n)
    t = PlatformTrajectory(w, make_platform_cfg(), np.array([0, 1, 2, 3, 4] * 2), seed=1)
    t.reset(_mask(n))
    for _ in range(300):
        t.substep()
    before = _snapshot(w, t)
    idx = [1, 4, 7]
    t.reset(_mask(n, idx))
    after = _snapshot(w, t)
    keep = np.setdiff1d(np.arange(n), idx)
    for k in before:
        np.testing.assert_array_equal(after[k][keep], before[k][keep], err_msg=k)
    np.testing.assert_array_equal(after["pos"][idx], after["spawn_p"][idx])
    assert not after["vel"][idx].any()
    assert (after["rng"][idx] != before["rng"][idx]).all()


def test_world_reset_alone_restarts_from_rest():
    """World.reset (e.g. of a non-finite world) zeroes the reference velocity: the motion ramps up again."""
    n = 4
    w = _stand_in_world(n)
    cfg = make_platform_cfg()
    t = PlatformTrajectory(w, cfg, [1, 2, 3, 4], seed=2)
    t.reset(_mask(n))
    for _ in range(400):
        t.substep()
    w.platform_ref_vel.zero_()
    t.substep()
    assert np.linalg.norm(w.platform_ref_vel.numpy(), axis=1).max() <= cfg.max_accel * DT + 1e-6


def test_invalid_arguments():
    w = _stand_in_world(2)
    with pytest.raises(ValueError, match="levels"):
        PlatformTrajectory(w, make_platform_cfg(), [0, 5])
    with pytest.raises(ValueError, match="workspace"):
        PlatformTrajectory(w, make_platform_cfg(workspace_y=(-0.05, 1.0)), 1)
    w.platform_body = -1
    with pytest.raises(ValueError, match="with_objects"):
        PlatformTrajectory(w, make_platform_cfg(), 1)


@pytest.mark.parametrize("physics", ["mujoco_warp", "mujoco_c"])
def test_objects_ride_the_platform_through_every_level(physics):
    """A ball and a box on the PD-driven platform, 15 s at each level 1-4: none falls off or slides far on it."""
    rows = measure_object_slide(
        ("055_baseball", "009_gelatin_box"), levels=(1, 2, 3, 4), seconds=15.0, seed=0, physics=physics
    )
    assert len(rows) == 8 and {r["level"] for r in rows} == {1, 2, 3, 4}
    for r in rows:
        assert r["on_platform"], r
        assert r["slide_m"] <= SLIDE_BOUND_M, r
        assert r["track_m"] <= TRACK_BOUND_M, r
        if r["level"] >= 2:
            assert r["travel_m"] > 0.3, r  # the platform did move
