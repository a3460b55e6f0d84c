"""Scripted expert: grasp admissibility and choice, phase gating on position and orientation (synthetic obs)."""

import math

import pytest
import torch
from tensordict import TensorDict

from dqwarp.kernels import dqbench as kb
from dqwarp.models.gfm import rotation_vector as _rotation_vector
from dqwarp.policies.scripted import (
    ExpertConfig,
    ScriptedExpert,
    _nearest_rpy,
    _own_frame_step,
    _rpy_from_axes,
    _turn_step,
    expert_config_for,
)


def _grasp(p, ax, az, valid=1.0, width=0.03):
    return list(p) + list(ax) + list(az) + [valid, width]


def _obs(grasps, obj_p=(0.45, 0.0, -0.2), ee_p=(0.46, 0.0, 0.25), ee_q=(0.0, 0.0, 0.0, 1.0), plat_p=None, gripper=-0.3):
    n = len(grasps)
    t = torch.zeros(n, kb.TEACHER_DIM)
    t[:, 0:3] = torch.tensor(obj_p)
    t[:, 13:16] = torch.tensor(plat_p if plat_p is not None else (obj_p[0], obj_p[1], obj_p[2] - 0.06))
    t[:, 19:22] = torch.tensor(ee_p)
    t[:, 22:26] = torch.tensor(ee_q)
    t[:, 26:29] = torch.tensor(ee_p)
    t[:, 32] = gripper  # gripper joint [rad]: closed 0, open -1.57; -0.3 holds something
    g = torch.tensor(grasps, dtype=torch.float32).view(n, -1)
    return TensorDict({"teacher": t, "grasps": g}, batch_size=[n])


DOWN, FWD, BACK, UP = (0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
Y, Z = (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


def test_pick_rejects_from_below_backward_unreachable_and_invalid():
    ex = ScriptedExpert(1, 5)
    p = (0.45, 0.0, -0.2)
    grasps = [
        _grasp(p, UP, Y),  # from below
        _grasp(p, BACK, Y),  # pointing back at the robot
        _grasp((1.3, 0.0, -0.2), FWD, Y),  # wrist beyond the arm's reach
        _grasp(p, DOWN, Y, valid=0.0),  # padding
        _grasp(p, DOWN, Y),  # top-down: the only admissible one
    ]
    obs = _obs([grasps])
    g = obs["grasps"].view(1, 5, kb.GRASP_FEATURES)
    goal_r = torch.tensor([[math.pi / 2, 0.0, 0.0]])
    assert ex._pick(g, goal_r).tolist() == [4]
    # nothing admissible -> -1
    assert ex._pick(g[:, :4], goal_r).tolist() == [-1]


def test_pick_prefers_the_grasp_the_goal_turns_to_soonest():
    """Both jaw assignments of a pair: the one whose rpy is fewer clipped steps from the goal's wins, whichever
    way the goal points; with turn_cost 0 the approach alignment alone decides (a tie here: the first)."""
    p = (0.45, 0.0, -0.2)
    obs = _obs([[_grasp(p, DOWN, (0.0, -1.0, 0.0)), _grasp(p, DOWN, Y)]])
    g = obs["grasps"].view(1, 2, kb.GRASP_FEATURES)
    ex = ScriptedExpert(1, 2)
    for i, az in enumerate(((0.0, -1.0, 0.0), Y)):
        goal_r = _rpy_from_axes(torch.tensor([FWD]), torch.tensor([az]))
        assert ex._pick(g, goal_r).tolist() == [i]
    ex0 = ScriptedExpert(1, 2, ExpertConfig(turn_cost=0.0))
    assert ex0._pick(g, _rpy_from_axes(torch.tensor([FWD]), torch.tensor([Y]))).tolist() == [0]


@pytest.mark.parametrize(
    "ax, az",
    [
        ((0.3, -0.2, -0.9), None),
        (DOWN, Y),  # exactly top-down: pitch pi/2, gimbal lock
        (DOWN, (0.6, -0.8, 0.0)),
        (UP, (0.0, -1.0, 0.0)),
    ],
)
def test_rpy_from_axes_round_trip(ax, az):
    ax = torch.nn.functional.normalize(torch.tensor([ax]), dim=-1)
    if az is None:
        az = torch.cross(ax, torch.tensor([[0.0, 1.0, 0.0]]), dim=-1)
    az = torch.nn.functional.normalize(torch.as_tensor(az, dtype=torch.float32).view(1, 3), dim=-1)
    r, p, y = _rpy_from_axes(ax, az)[0].tolist()
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = torch.tensor([cy * cp, sy * cp, -sp])
    rz = torch.tensor([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr])
    assert torch.allclose(rx, ax[0], atol=1e-5) and torch.allclose(rz, az[0], atol=1e-5)


def _ee_quat_for(ax, az):
    """Quaternion (x, y, z, w) of the frame with x axis ``ax`` and z axis ``az``."""
    ax, az = torch.tensor(ax), torch.tensor(az)
    ay = torch.cross(az, ax, dim=0)
    m = torch.stack([ax, ay, az], 1)
    w = math.sqrt(max(1e-12, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    return (
        float((m[2, 1] - m[1, 2]) / (4 * w)),
        float((m[0, 2] - m[2, 0]) / (4 * w)),
        float((m[1, 0] - m[0, 1]) / (4 * w)),
        w,
    )


def test_pre_grasp_waits_for_orientation_then_grasp_close_lift():
    cfg = ExpertConfig(stall_steps=1000, settle_steps=0, jaw_clearance=0.0)
    ex = ScriptedExpert(1, 1, cfg)
    p = (0.45, 0.0, -0.2)
    grasps = [[_grasp(p, DOWN, Y)]]
    pre = (p[0], p[1], p[2] + cfg.pre_grasp)
    # at the pre-grasp point but with the default (wrong) orientation: stays in the pre-grasp phase
    for _ in range(3):
        a = ex(_obs(grasps, ee_p=pre))
        assert ex.phase.tolist() == [1]
        assert a[0, 6] > 0  # gripper open
        assert a[0, 3:6].abs().max() > 0  # turning toward the grasp orientation
    q = _ee_quat_for(DOWN, Y)
    ex(_obs(grasps, ee_p=pre, ee_q=q))
    assert ex.phase.tolist() == [2]
    a = ex(_obs(grasps, ee_p=pre, ee_q=q))
    assert a[0, 2] < 0  # descending along the approach
    ex(_obs(grasps, ee_p=p, ee_q=q))
    assert ex.phase.tolist() == [3]
    for _ in range(cfg.close_steps + 1):
        a = ex(_obs(grasps, ee_p=p, ee_q=q))
        assert a[0, 6] < 0  # closed
    assert ex.phase.tolist() == [4]
    a = ex(_obs(grasps, ee_p=p, ee_q=q))
    assert a[0, 2] > 0 and a[0, 6] < 0  # lifting, still closed
    ex.reset(torch.tensor([True]))
    assert ex.phase.tolist() == [0] and ex.choice.tolist() == [-1]


def test_far_from_the_pre_grasp_the_goal_passes_above_it():
    cfg = ExpertConfig(settle_steps=0, jaw_clearance=0.0)
    ex = ScriptedExpert(1, 1, cfg)
    p = (0.45, 0.0, -0.2)
    a = ex(_obs([[_grasp(p, FWD, Z)]], ee_p=(0.2, 0.0, 0.3)))
    pre = torch.tensor(p) + (cfg.grasp_depth - cfg.pre_grasp) * torch.tensor(FWD)
    goal = torch.tensor((0.2, 0.0, 0.3)) + a[0, 0:3]
    assert torch.allclose(goal, pre + torch.tensor([0.0, 0.0, cfg.hover]), atol=1e-5)


def test_the_fixed_jaw_keeps_clear_of_the_object_within_the_spare_opening():
    """Pre-grasp and grasp goals sit jaw_clearance off the grasp along -closing axis, at most half the spare opening."""
    from dqwarp.policies.scripted import MAX_OPENING_M

    cfg = ExpertConfig(settle_steps=0)
    p = (0.45, 0.0, -0.2)
    for width, clear in ((0.03, cfg.jaw_clearance), (MAX_OPENING_M - 0.006, 0.003), (MAX_OPENING_M + 0.01, 0.0)):
        ex = ScriptedExpert(1, 1, cfg)
        ee = (0.45, 0.0, -0.1)  # near the pre-grasp: the goal is the pre-grasp point itself
        a = ex(_obs([[_grasp(p, DOWN, Y, width=width)]], ee_p=ee))
        want = torch.tensor(p) + (cfg.grasp_depth - cfg.pre_grasp) * torch.tensor(DOWN) - clear * torch.tensor(Y)
        assert torch.allclose(torch.tensor(ee) + a[0, 0:3], want, atol=1e-5), width


def test_lead_uses_the_platform_velocity_not_the_object():
    cfg = ExpertConfig(settle_steps=0)
    ex = ScriptedExpert(1, 1, cfg)
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, Y)]]
    pre = (p[0], p[1], p[2] + cfg.pre_grasp)
    ex(_obs(g, ee_p=pre, plat_p=(0.45, 0.0, -0.26)))
    o = _obs(g, ee_p=pre, plat_p=(0.45 + 0.03, 0.0, -0.26))
    o["teacher"][:, 7:10] = torch.tensor([5.0, 5.0, 5.0])  # object pushed: must not matter
    ex(o)
    expect = cfg.vel_smoothing * 0.03 / cfg.hl_dt
    assert abs(float(ex.plat_v[0, 0]) - expect) < 1e-5 and float(ex.plat_v[0, 1].abs()) < 1e-6


def test_lead_velocity_object_leads_by_the_observed_object_velocity():
    """lead_velocity="object": the grasp target moves by the observed object velocity times lead_s, whatever the
    platform's position history (the label is a function of the observation)."""
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, Y)]]
    labels = []
    for lead in ("object", "platform"):
        cfg = ExpertConfig(settle_steps=0, lead_velocity=lead, tube_phases=True)
        ex = ScriptedExpert(1, 1, cfg)
        o = _obs(g, ee_p=(p[0], p[1], p[2] + cfg.pre_grasp - cfg.grasp_depth), plat_p=(0.45, 0.0, -0.26))
        o["teacher"][:, 7:10] = torch.tensor([0.2, -0.1, 0.0])
        ex(o)
        o2 = _obs(g, ee_p=(p[0], p[1], p[2] + cfg.pre_grasp - cfg.grasp_depth), plat_p=(0.5, 0.0, -0.26))
        o2["teacher"][:, 7:10] = torch.tensor([0.2, -0.1, 0.0])
        labels.append(ex(o2)[0, 0:2])
    # the goal starts at the EE; the pre-grasp point is the grasp point raised by pre_grasp, led sideways, the fixed
    # jaw kept clear along the closing axis (y)
    lead = cfg.lead_s * torch.tensor([0.2, -0.1]) - torch.tensor([0.0, cfg.jaw_clearance])
    torch.testing.assert_close(labels[0], lead, atol=2e-3, rtol=0)
    assert (labels[1] - labels[0]).abs().max() > 0.005  # the platform's jump of 5 cm leads the other way
    with pytest.raises(ValueError, match="lead_velocity"):
        ExpertConfig(lead_velocity="ee")


def _at_lift(cfg):
    """An expert in the lift phase on a top-down grasp, the EE on it."""
    ex = ScriptedExpert(1, 1, cfg)
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, Y)]]
    q = _ee_quat_for(DOWN, Y)
    ex(_obs(g, ee_p=(p[0], p[1], p[2] + cfg.pre_grasp), ee_q=q))
    for _ in range(cfg.close_steps + 2):
        ex(_obs(g, ee_p=p, ee_q=q))
    assert ex.phase.tolist() == [4]
    return ex, g, p, q


def test_jaws_closed_on_nothing_retry_from_the_pre_grasp():
    cfg = ExpertConfig(settle_steps=0, jaw_clearance=0.0)
    ex, g, p, q = _at_lift(cfg)
    a = ex(_obs(g, ee_p=p, ee_q=q, gripper=-0.3))  # holding: keeps lifting
    assert ex.phase.tolist() == [4] and a[0, 6] < 0
    a = ex(_obs(g, ee_p=p, ee_q=q, gripper=-0.005))  # closed on nothing
    assert ex.phase.tolist() == [1] and ex.retries.tolist() == [1] and a[0, 6] > 0  # open again


def test_turned_away_on_the_way_in_retry():
    cfg = ExpertConfig(stall_steps=1000, settle_steps=0)
    ex = ScriptedExpert(1, 1, cfg)
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, Y)]]
    q = _ee_quat_for(DOWN, Y)
    pre = (p[0], p[1], p[2] + cfg.pre_grasp)
    ex(_obs(g, ee_p=pre, ee_q=q))
    assert ex.phase.tolist() == [2]
    ex(_obs(g, ee_p=(p[0], p[1], p[2] + 0.05), ee_q=(0.0, 0.0, 0.0, 1.0)))  # the wrist twisted by 90 deg
    assert ex.phase.tolist() == [1] and ex.retries.tolist() == [1]


def _rpy_matrix(rpy):
    r, p, y = rpy.unbind(-1)
    one, zero = torch.ones_like(r), torch.zeros_like(r)

    def rot(axis, a):
        c, s = torch.cos(a), torch.sin(a)
        if axis == 0:
            m = [one, zero, zero, zero, c, -s, zero, s, c]
        elif axis == 1:
            m = [c, zero, s, zero, one, zero, -s, zero, c]
        else:
            m = [c, -s, zero, s, c, zero, zero, zero, one]
        return torch.stack(m, -1).view(*a.shape, 3, 3)

    return rot(2, y) @ rot(1, p) @ rot(0, r)


def test_nearest_rpy_is_the_same_rotation_and_no_farther_from_the_reference():
    g = torch.Generator().manual_seed(0)
    n = 512
    rpy = (torch.rand(n, 3, generator=g) * 2 - 1) * torch.tensor([math.pi, math.pi / 2, math.pi])
    rpy[: n // 4, 1] = math.pi / 2  # top-down grasps: exactly at the gimbal lock
    rpy[n // 4 : n // 2, 1] = -math.pi / 2 + 0.005
    ref = (torch.rand(n, 3, generator=g) * 2 - 1) * math.pi
    out = _nearest_rpy(rpy, ref)
    torch.testing.assert_close(_rpy_matrix(out), _rpy_matrix(rpy), atol=0.02, rtol=0)
    far = lambda a: ((((a - ref) + math.pi) % (2 * math.pi) - math.pi) ** 2).sum(-1)  # noqa: E731
    assert (far(out) <= far(rpy) + 1e-5).all()
    # at the lock the roll/yaw split moves to the reference: a top-down goal reached from roll pi/2, yaw 0
    top = _nearest_rpy(torch.tensor([[2.5, math.pi / 2, 2.2]]), torch.tensor([[math.pi / 2, 0.1, 0.0]]))
    d = 0.5 * (0.3 - math.pi / 2)  # r - y = 0.3 kept, split evenly between roll and yaw
    torch.testing.assert_close(top, torch.tensor([[math.pi / 2 + d, math.pi / 2, -d]]), atol=1e-5, rtol=0)


def test_close_lasts_until_the_jaw_settles():
    cfg = ExpertConfig(settle_steps=0, jaw_clearance=0.0)
    ex = ScriptedExpert(1, 1, cfg)
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, Y)]]
    q = _ee_quat_for(DOWN, Y)
    ex(_obs(g, ee_p=(p[0], p[1], p[2] + cfg.pre_grasp), ee_q=q))
    ex(_obs(g, ee_p=p, ee_q=q))
    assert ex.phase.tolist() == [3]
    jaw = -1.5
    for _ in range(cfg.close_steps + 4):  # the jaw still swings: keep closing
        jaw += 0.1
        ex(_obs(g, ee_p=p, ee_q=q, gripper=jaw))
        assert ex.phase.tolist() == [3]
    ex(_obs(g, ee_p=p, ee_q=q, gripper=jaw + 0.005))  # settled on the object: lift
    assert ex.phase.tolist() == [4]
    # a jaw that never settles is lifted after close_max_steps
    ex2 = ScriptedExpert(1, 1, cfg)
    ex2(_obs(g, ee_p=(p[0], p[1], p[2] + cfg.pre_grasp), ee_q=q))
    ex2(_obs(g, ee_p=p, ee_q=q))
    for i in range(cfg.close_max_steps + 1):
        ex2(_obs(g, ee_p=p, ee_q=q, gripper=-1.5 + 0.05 * (i % 2)))
    assert ex2.phase.tolist() == [4]


def test_base_keeps_still_while_reaching_unless_the_object_is_out_of_its_band():
    """Without ``rechoose``, from the pre-grasp on (with it, the pre-grasp phase is the way there, base included:
    ``test_rechoose_picks_the_grasp_again_on_the_way_to_the_pre_grasp``)."""
    cfg = ExpertConfig(settle_steps=0, rechoose=False)
    g = [[_grasp((0.45, 0.0, -0.2), DOWN, Y)]]
    # approaching (far): the base walks, its command rising by at most vx_step per step
    ex = ScriptedExpert(1, 1, cfg)
    fwd = [ex(_obs(g, obj_p=(1.5, 0.0, -0.2)))[0, 7].item() for _ in range(6)]
    assert ex.phase.tolist() == [0] and fwd[-1] > 0.5
    assert max(abs(b - a) for a, b in zip([0.0, *fwd], fwd, strict=False)) <= cfg.vx_step + 1e-6
    # reaching, the object a little off the stand-off distance and bearing: no base command
    ex = ScriptedExpert(1, 1, cfg)
    off = (cfg.stand_off + 0.5 * cfg.reach_band, 0.1, -0.2)
    a = ex(_obs(g, obj_p=off))
    a = ex(_obs(g, obj_p=off))
    assert ex.phase.tolist() == [1] and a[0, 7:9].abs().max() == 0
    # reaching, the object beyond the band: the base corrects
    far = (cfg.stand_off + 2.0 * cfg.reach_band, 0.0, -0.2)
    ex = ScriptedExpert(1, 1, ExpertConfig(reach_start=2.0, settle_steps=0, rechoose=False))
    for _ in range(4):
        a = ex(_obs(g, obj_p=far))
    assert ex.phase.tolist() == [1] and a[0, 7] > 0.2


def test_rechoose_picks_the_grasp_again_on_the_way_to_the_pre_grasp():
    cfg = ExpertConfig(settle_steps=0, down_weight=0.0)
    side, down = _grasp((0.45, 0.0, -0.2), FWD, Y), _grasp((0.45, 0.0, -0.2), DOWN, Y)
    ex = ScriptedExpert(1, 2, cfg)
    ex(_obs([[side, down]]))
    assert ex.phase.tolist() == [1] and ex.choice.tolist() == [0] and ex.target_grasp.tolist() == [0]
    ex(_obs([[down, side]]))  # the candidates swapped places: the choice follows the grasp, not its index
    assert ex.phase.tolist() == [1] and ex.choice.tolist() == [1] and ex.target_grasp.tolist() == [1]
    kept = ScriptedExpert(1, 2, ExpertConfig(settle_steps=0, down_weight=0.0, rechoose=False))
    kept(_obs([[side, down]]))
    kept(_obs([[down, side]]))
    assert kept.choice.tolist() == [0]  # chosen once for the episode
    # with the object beyond the band the base of the re-choosing expert walks in the pre-grasp phase
    far = (cfg.stand_off + 2.0 * cfg.reach_band, 0.0, -0.2)
    ex = ScriptedExpert(1, 2, ExpertConfig(reach_start=2.0, settle_steps=0))
    for _ in range(4):
        a = ex(_obs([[side, down]], obj_p=far))
    assert ex.phase.tolist() == [1] and a[0, 7] > 0.2


def test_down_weight_prefers_the_top_down_grasp():
    p = (0.45, 0.0, -0.2)
    side, down = _grasp(p, FWD, Y), _grasp(p, DOWN, Y)
    picks = {}
    for w in (0.0, 2.0):
        ex = ScriptedExpert(1, 2, ExpertConfig(settle_steps=0, down_weight=w))
        ex(_obs([[side, down]]))
        picks[w] = ex.choice.item()
    assert picks == {0.0: 0, 2.0: 1}  # the forward grasp is nearer the goal's orientation; top-down wins at 2


def test_arm_stays_tucked_while_the_robot_settles_after_a_reset():
    cfg = ExpertConfig(settle_steps=3)
    ex = ScriptedExpert(1, 1, cfg)
    g = [[_grasp((0.45, 0.0, -0.2), DOWN, Y)]]
    for _ in range(cfg.settle_steps):
        a = ex(_obs(g))
        assert ex.phase.tolist() == [0] and a[0, 0:6].abs().max() == 0
    ex(_obs(g))
    assert ex.phase.tolist() == [1]
    ex.reset(torch.tensor([True]))
    ex(_obs(g))
    assert ex.phase.tolist() == [0]


def test_on_the_way_it_turns_before_walking_and_never_commands_a_standing_speed():
    """Commands the task would zero (|vx| <= 0.2 and |yaw| <= 0.5) become the slowest walking ones."""
    cfg = ExpertConfig(settle_steps=0, reach_start=0.1, vx_step=10.0, yaw_step=10.0)
    g = [[_grasp((0.45, 0.0, -0.2), DOWN, Y)]]
    # 0.15 m too far, straight ahead: a slow walk, not a zeroed command
    a = ScriptedExpert(1, 1, cfg)(_obs(g, obj_p=(cfg.stand_off + 0.15, 0.0, -0.2)))
    assert a[0, 7] == cfg.min_vx and a[0, 8] == 0
    # 0.15 rad to the right, at the stand-off distance: a turn in place at the slowest turning rate
    d = cfg.stand_off + 0.01
    a = ScriptedExpert(1, 1, cfg)(_obs(g, obj_p=(d * math.cos(-0.15), d * math.sin(-0.15), -0.2)))
    assert a[0, 8] == -cfg.min_yaw
    # far and 0.6 rad to the side: turn first, no forward walk
    a = ScriptedExpert(1, 1, cfg)(_obs(g, obj_p=(1.5 * math.cos(0.6), 1.5 * math.sin(0.6), -0.2)))
    assert a[0, 7] == 0 and a[0, 8] > 0.5
    # at the stand-off, facing it: stand
    a = ScriptedExpert(1, 1, cfg)(_obs(g, obj_p=(cfg.stand_off, 0.0, -0.2)))
    assert a[0, 7:9].abs().max() == 0


def test_a_grasp_without_progress_is_given_up_and_another_chosen():
    cfg = ExpertConfig(settle_steps=0, give_up_steps=4)
    # two grasps; the EE never moves (an unreachable pre-grasp): the first choice is banned, the second taken
    g = [[_grasp((0.45, 0.0, -0.2), DOWN, Y), _grasp((0.45, 0.0, -0.18), DOWN, Y)]]
    ex = ScriptedExpert(1, 2, cfg)
    ex(_obs(g))
    first = ex.choice.item()
    assert ex.phase.tolist() == [1]
    for _ in range(cfg.give_up_steps + 1):
        ex(_obs(g))
    assert ex.banned[0, first] and ex.given_up.tolist() == [1]
    ex(_obs(g))
    assert ex.choice.item() == 1 - first and ex.phase.tolist() == [1]
    ex.reset(torch.tensor([True]))
    assert not ex.banned.any() and ex.given_up.tolist() == [0]


def test_a_grasp_whose_orientation_the_arm_does_not_reach_is_given_up():
    """Goal turned to the grasp's orientation, EE still 90 deg off: banned after orn_give_up_steps; while the goal
    is still turning, no."""
    cfg = ExpertConfig(settle_steps=0, jaw_clearance=0.0, give_up_steps=1000)
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, Y)]]
    pre = (p[0], p[1], p[2] + cfg.pre_grasp - cfg.grasp_depth)
    for turned in (True, False):
        ex = ScriptedExpert(1, 1, cfg)
        o = _obs(g, ee_p=pre)  # the EE points forward: 90 deg from the grasp's approach
        if turned:
            o["teacher"][:, 29:32] = _rpy_from_axes(torch.tensor([DOWN]), torch.tensor([Y]))
        for _ in range(cfg.orn_give_up_steps - 1):
            ex(o)
            assert ex.phase.tolist() == [1] and ex.choice.tolist() == [0]
        ex(o)
        assert ex.choice.tolist() == ([-1] if turned else [0])
        assert bool(ex.banned[0, 0]) == turned


def test_an_arm_still_turning_toward_the_grasp_is_not_given_up():
    """Goal at the grasp's orientation, EE 1.4 rad off but turning 0.1 rad closer every step: kept."""
    cfg = ExpertConfig(settle_steps=0, jaw_clearance=0.0, give_up_steps=1000)
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, FWD)]]
    pre = (p[0], p[1], p[2] + cfg.pre_grasp - cfg.grasp_depth)
    ex = ScriptedExpert(1, 1, cfg)
    for k in range(2 * cfg.orn_give_up_steps):
        phi = 0.15 + 0.1 * k  # EE pitched down by phi: both axes pi/2 - phi from the grasp's
        q = _ee_quat_for((math.cos(phi), 0.0, -math.sin(phi)), (math.sin(phi), 0.0, math.cos(phi)))
        o = _obs(g, ee_p=pre, ee_q=q)
        o["teacher"][:, 29:32] = _rpy_from_axes(torch.tensor([DOWN]), torch.tensor([FWD]))
        ex(o)
        if math.pi / 2 - phi > 2 * cfg.orn_tol:
            assert ex.choice.tolist() == [0] and ex.phase.tolist() == [1], k


@pytest.mark.parametrize("jaw_clearance", [0.015, ExpertConfig.jaw_clearance])
def test_the_descent_holds_its_depth_while_the_fixed_jaw_is_off_toward_the_object(jaw_clearance):
    """Phase 2: with the EE more than the clearance less the margin (at least the margin: the default clearance)
    toward the object along the closing axis the goal moves sideways only, by the whole offset (only the descent is
    rate-limited); on the grasp's line, or off it away from the object, it descends."""
    from dqwarp.policies.scripted import MAX_OPENING_M

    cfg = ExpertConfig(settle_steps=0, stall_steps=1000, jaw_clearance=jaw_clearance)
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, Y, width=0.03)]]
    clear = min(0.5 * (MAX_OPENING_M - 0.03), cfg.jaw_clearance)
    down, y = torch.tensor(DOWN), torch.tensor(Y)
    pre = torch.tensor(p) + (cfg.grasp_depth - cfg.pre_grasp) * down - clear * y
    q = _ee_quat_for(DOWN, Y)
    edge = max(clear - cfg.descent_gate, cfg.descent_gate)  # the gate's threshold
    cases = ((0.0, True), (edge - 0.001, True), (edge + 0.001, False), (0.04, False), (-0.02, True))
    for offset, descends in cases:
        ex = ScriptedExpert(1, 1, cfg)
        ex(_obs(g, ee_p=tuple(pre.tolist()), ee_q=q))
        assert ex.phase.tolist() == [2]
        ee = pre + offset * y
        a = ex(_obs(g, ee_p=tuple(ee.tolist()), ee_q=q))
        assert ex.phase.tolist() == [2]
        deeper = float(a[0, 0:3] @ down)
        assert (deeper > 0.01) if descends else abs(deeper) < 1e-6, offset
        # the diagnostics say the same: held or not, and the offset the gate tested (at rest: no lead)
        assert bool(ex.info["gate_blocked"][0]) == (not descends)
        assert float(ex.info["gate_toward_m"][0]) == pytest.approx(offset, abs=1e-5)
        assert float(ex.info["lead_along_closing_m"][0]) == 0.0
        if not descends:  # back onto the grasp's line sideways in one step: only the descent is rate-limited
            assert float(a[0, 0:3] @ y) == pytest.approx(-offset, abs=1e-5)


def test_the_base_does_not_turn_while_descending_and_closing():
    """An object beyond the bearing band turns the base while pre-grasping; descending the turn winds down to 0,
    and closing it stays 0."""
    cfg = ExpertConfig(settle_steps=0, stall_steps=1000, jaw_clearance=0.0)
    p = (0.3, 0.28, -0.2)
    g = [[_grasp(p, DOWN, Y)]]
    pre = (p[0], p[1], p[2] + cfg.pre_grasp - cfg.grasp_depth)
    ex = ScriptedExpert(1, 1, cfg)
    a = ex(_obs(g, obj_p=p))
    assert ex.phase.tolist() == [1] and a[0, 8] > 0
    q = _ee_quat_for(DOWN, Y)
    yaw = []
    for _ in range(4):
        a = ex(_obs(g, obj_p=p, ee_p=pre, ee_q=q))
        assert ex.phase.tolist() == [2]
        yaw.append(float(a[0, 8]))
    assert yaw[-1] == 0.0 and all(b <= a for a, b in zip(yaw, yaw[1:], strict=False))
    target = (p[0], p[1], p[2] - cfg.grasp_depth)
    a = ex(_obs(g, obj_p=p, ee_p=target, ee_q=q))
    assert ex.phase.tolist() == [3] and float(a[0, 8]) == 0.0


def test_on_the_way_the_goal_turns_toward_the_grasp_it_will_pick():
    """Phase 0, object 1.5 m ahead (out of reach): the rotation increments turn the goal toward the top-down
    grasp's orientation, the position ones stay 0; with pre_turn off nothing turns."""
    obj = (1.5, 0.0, -0.2)
    g = [[_grasp(obj, DOWN, Y)]]
    for pre_turn in (True, False):
        ex = ScriptedExpert(1, 1, ExpertConfig(settle_steps=0, pre_turn=pre_turn))
        o = _obs(g, obj_p=obj)
        o["teacher"][:, 29:32] = torch.tensor([math.pi / 2, 0.0, 0.0])  # the task's initial goal orientation
        a = ex(o)
        assert ex.phase.tolist() == [0] and a[0, 0:3].abs().max() == 0
        want = _nearest_rpy(_rpy_from_axes(torch.tensor([DOWN]), torch.tensor([Y])), o["teacher"][:, 29:32])
        expect = (want - o["teacher"][:, 29:32])[0] if pre_turn else torch.zeros(3)
        assert torch.allclose(a[0, 3:6], expect, atol=1e-5)
        if pre_turn:
            assert a[0, 3:6].abs().max() > 1.0


def test_the_turn_on_the_way_is_toward_the_grasp_as_seen_once_facing_the_object():
    """Object 1.5 m away at a bearing of 0.64 rad: the grasp's closing axis is taken in the frame the robot will
    have once it faces the object (rotated by -bearing), not in today's."""
    obj = (1.2, 0.9, -0.2)
    b = math.atan2(obj[1], obj[0])
    ex = ScriptedExpert(1, 1, ExpertConfig(settle_steps=0))
    o = _obs([[_grasp(obj, DOWN, Y)]], obj_p=obj)
    ref = torch.tensor([[math.pi / 2, 0.0, 0.0]])
    o["teacher"][:, 29:32] = ref
    a = ex(o)
    az = torch.tensor([[math.sin(b), math.cos(b), 0.0]])  # Rz(-b) y
    want = _nearest_rpy(_rpy_from_axes(torch.tensor([DOWN]), az), ref)
    assert torch.allclose(a[0, 3:6], (want - ref)[0], atol=1e-5)
    unrotated = _nearest_rpy(_rpy_from_axes(torch.tensor([DOWN]), torch.tensor([Y])), ref)
    assert not torch.allclose(a[0, 3:6], (unrotated - ref)[0], atol=1e-2)


@pytest.mark.parametrize("tube", [True, False])
def test_tube_phases_give_the_same_label_whatever_the_history(tube):
    """With ``tube_phases`` the descent is decided by where the EE is: an expert that came down the tube and one
    that finds the EE there label the same observation alike; with the phase as memory they do not."""
    cfg = ExpertConfig(settle_steps=0, jaw_clearance=0.0, tube_phases=tube, stall_steps=1000)
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, Y)]]
    q = _ee_quat_for(DOWN, Y)
    mid = (p[0], p[1], p[2] - cfg.grasp_depth + 0.06)  # in the tube, 4 cm past the pre-grasp point
    came = ScriptedExpert(1, 1, cfg)
    came(_obs(g, ee_p=(p[0], p[1], p[2] - cfg.grasp_depth + cfg.pre_grasp), ee_q=q))  # the pre-grasp point
    assert came.phase.tolist() == [2]
    fresh = ScriptedExpert(1, 1, cfg)
    fresh(_obs(g, ee_p=(p[0] + 0.3, p[1], p[2] + 0.3), ee_q=q))  # chooses the grasp, far from it
    assert fresh.phase.tolist() == [1]
    a, b = came(_obs(g, ee_p=mid, ee_q=q)), fresh(_obs(g, ee_p=mid, ee_q=q))
    assert a[0, 2] < 0  # the descent
    assert torch.allclose(a, b) == tube


def test_tube_phases_leave_the_descent_out_of_the_tube_and_end_the_close_on_an_open_gripper():
    cfg = ExpertConfig(settle_steps=0, jaw_clearance=0.0, tube_phases=True)
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, DOWN, Y)]]
    q = _ee_quat_for(DOWN, Y)
    ex = ScriptedExpert(1, 1, cfg)
    ex(_obs(g, ee_p=(p[0], p[1], p[2] + 0.08), ee_q=q))
    assert ex.phase.tolist() == [2]
    ex(_obs(g, ee_p=(p[0], p[1] + 1.5 * cfg.tube_radius, p[2] + 0.08), ee_q=q))  # swept aside
    assert ex.phase.tolist() == [1]
    ex(_obs(g, ee_p=(p[0], p[1], p[2] - cfg.grasp_depth), ee_q=q))  # at the target: close
    assert ex.phase.tolist() == [3]
    held = _obs(g, ee_p=p, ee_q=q)
    held["teacher"][:, kb.T_GRIPPER_CLOSED] = 1.0
    ex(held)
    assert ex.phase.tolist() == [3]
    a = ex(_obs(g, ee_p=(p[0], p[1], p[2] + 0.08), ee_q=q))  # the gripper flag open: the close did not happen
    assert ex.phase.tolist() == [2] and a[0, 6] > 0


def _random_turns(seed: int, n: int):
    """Random grasp frames (half within 0.05 of top-down: x axis ``ax``, z axis ``az``, matrix ``frame``) and goal
    orientations (rpy, pitch up to and past the gimbal lock)."""
    g = torch.Generator().manual_seed(seed)
    ax = torch.randn(n, 3, generator=g)
    ax[: n // 2] = torch.tensor(DOWN) + 0.05 * torch.randn(n // 2, 3, generator=g)
    ax = torch.nn.functional.normalize(ax, dim=-1)
    az = torch.nn.functional.normalize(torch.cross(ax, torch.randn(n, 3, generator=g), dim=-1), dim=-1)
    goal = torch.stack([math.pi / 2 + torch.randn(n, generator=g), 1.6 * (2 * torch.rand(n, generator=g) - 1),
                        torch.randn(n, generator=g)], -1)
    return ax, az, torch.stack([ax, torch.cross(az, ax, dim=-1), az], -1), goal


def test_smooth_turn_steps_reach_the_grasp_orientation_within_the_clip():
    """From random goal orientations (pitch up to and past the gimbal lock) to random grasp frames (most top-down),
    the damped steps stay within the clip and reach the frame; the rotation vector matches the matrix."""
    n = 500
    ax, az, frame, goal = _random_turns(5, n)
    start = _rotation_vector(frame @ _rpy_matrix(goal).transpose(-1, -2)).norm(dim=-1)
    for _ in range(120):  # 12 rad of the largest component at the clip
        step = _turn_step(ax, az, goal, 0.1)
        assert step.abs().max() <= 0.1 + 1e-6
        goal = goal + step
    err = _rotation_vector(frame @ _rpy_matrix(goal).transpose(-1, -2)).norm(dim=-1)
    assert start.median() > 1.0 and err.max() < 0.01
    # a rotation of 0.3 rad about an axis gives that axis times 0.3
    axis = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8]), dim=0)
    k = torch.tensor([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rot = torch.linalg.matrix_exp(0.3 * k)
    assert torch.allclose(_rotation_vector(rot), 0.3 * axis, atol=1e-5)


def test_own_frame_steps_reach_the_grasp_orientation_within_the_clip():
    """rot_frame="goal": turning the goal by each step in its own frame (R <- R exp(w), as the task does) reaches
    the grasp frame from random goals (past the gimbal lock, most grasps top-down), within the clip; the step is
    the rotation vector to the frame, scaled as a whole (its direction kept)."""
    from dqwarp.models.gfm import matrix_to_rpy, rpy_to_matrix

    n = 500
    ax, az, frame, goal = _random_turns(6, n)
    rot = rpy_to_matrix(goal)
    first = _own_frame_step(ax, az, goal, 0.1)
    w0 = _rotation_vector(rot.transpose(-1, -2) @ frame)
    cos = torch.nn.functional.cosine_similarity(first, w0, dim=-1)
    assert cos.min() > 0.999 and first.abs().amax(-1).max() <= 0.1 + 1e-6
    for _ in range(60):  # pi rad along the largest component at 0.1 per step: 32 steps
        step = _own_frame_step(ax, az, matrix_to_rpy(rot, lock_tol=1e-4), 0.1)
        assert step.abs().max() <= 0.1 + 1e-6
        rot = rot @ torch.linalg.matrix_exp(torch.stack([
            torch.stack([torch.zeros(n), -step[:, 2], step[:, 1]], -1),
            torch.stack([step[:, 2], torch.zeros(n), -step[:, 0]], -1),
            torch.stack([-step[:, 1], step[:, 0], torch.zeros(n)], -1)], -2))
    err = _rotation_vector(rot.transpose(-1, -2) @ frame).norm(dim=-1)
    assert w0.norm(dim=-1).median() > 1.0 and err.max() < 1e-3
    assert expert_config_for(type("C", (), {"rot_frame": "goal", "rot_clip": 0.2})(), hover=0.1).rot_clip == 0.2
    with pytest.raises(ValueError, match="rot_frame"):
        ExpertConfig(rot_frame="quat")


def test_hover_blend_makes_the_pre_grasp_label_continuous_across_the_hover_radius():
    """hover_blend: moving the EE up through the hover radius changes the pre-grasp step by millimetres per
    millimetre (without the blend it jumps by centimetres); inside ``hover_radius - hover_blend`` no hover."""
    p = (0.45, 0.0, -0.2)
    g = [[_grasp(p, FWD, Y, width=0.085)]]  # a side grasp: the pre-grasp point 10 cm behind it, no jaw clearance

    def label(cfg, ee):
        o = _obs(g, ee_p=ee)
        o["teacher"][:, kb.T_GOAL_POS] = torch.tensor([p[0] - cfg.pre_grasp, 0.0, p[2]])
        return ScriptedExpert(1, 1, cfg)(o)[0, 0:3]

    base = dict(settle_steps=0, grasp_depth=0.0, tube_phases=True)
    blend, plain = ExpertConfig(**base, hover_blend=0.08), ExpertConfig(**base)
    path = [(p[0] - blend.pre_grasp, 0.0, p[2] + h) for h in torch.linspace(0.0, 0.2, 201).tolist()]
    jumps = {}
    for name, cfg in (("blend", blend), ("plain", plain)):
        steps = torch.stack([label(cfg, ee) for ee in path])
        jumps[name] = float((steps[1:] - steps[:-1]).norm(dim=-1).max())
    assert jumps["blend"] < 0.002 and jumps["plain"] > 0.04, jumps
    near = label(blend, (p[0] - blend.pre_grasp, 0.0, p[2] + 0.03))  # the goal at the pre-grasp point
    torch.testing.assert_close(near, torch.zeros(3), atol=1e-6, rtol=0)
