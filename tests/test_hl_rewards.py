"""The high-level reward kernel (kernels/hl_rewards.py) against a numpy reference on random states."""

import math

import numpy as np
import pytest
import warp as wp

from dqwarp.kernels import dqbench as kb
from dqwarp.kernels import hl_rewards as kh
from dqwarp.tasks.dqbench import HL_REWARD_TERMS

N = 512
NJ = 19
HALF_H = 0.05
ARM_BASE = np.array([0.3, 0.0, 0.09])
P = dict(
    closed_q=0.0,
    closed_eps=0.02,
    lift_margin=0.08,
    command_radius=0.6,
    base_distance=0.6,
    base_height_target=0.55,
    yaw_penalty=math.radians(60.0),
    yaw_limit=math.radians(70.0),
)


def _rotate(q, v):
    """Rotate v (3,) by the quaternion q = (x, y, z, w)."""
    u, w = np.asarray(q[:3]), q[3]
    return v * (2 * w * w - 1) + np.cross(u, v) * 2 * w + u * 2 * np.dot(u, v)


def _yaw(q):
    x, y, z, w = q
    return math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def _quats(rng, n, tilt):
    """Random unit quaternions: any heading, tilted by up to ``tilt`` [rad] about a random horizontal axis."""
    yaw = rng.uniform(-math.pi, math.pi, n)
    qz = np.stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)], 1)
    a = rng.uniform(0, 2 * math.pi, n)
    t = rng.uniform(0, tilt, n)
    qt = np.stack([np.cos(a) * np.sin(t / 2), np.sin(a) * np.sin(t / 2), np.zeros(n), np.cos(t / 2)], 1)
    x1, y1, z1, w1 = qt.T  # qt * qz (Hamilton product, x y z w)
    x2, y2, z2, w2 = qz.T
    q = np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        1,
    )
    return q.astype(np.float32)


def random_state(seed=0, n=N):
    """Random worlds covering every stage and gate: held, gripping, neither; near and far; small and large turns."""
    rng = np.random.default_rng(seed)
    s = {}
    s["root"] = np.zeros((n, 7), np.float32)
    s["root"][:, :2] = rng.uniform(-1, 1, (n, 2))
    s["ground"] = rng.uniform(0.0, 0.1, n).astype(np.float32)
    s["root"][:, 2] = s["ground"] + rng.uniform(0.3, 0.7, n)
    s["root"][:, 3:] = _quats(rng, n, 0.3)
    s["p2n"] = rng.permutation(NJ).astype(np.int32)
    s["grip_col"] = int(s["p2n"][18])
    s["dof_pos"] = rng.normal(0, 0.5, (n, NJ)).astype(np.float32)
    s["dof_pos"][:, s["grip_col"]] = np.where(rng.random(n) < 0.5, rng.uniform(-0.01, 0.01, n), -0.3)
    s["dof_vel"] = rng.normal(0, 1.0, (n, NJ)).astype(np.float32)
    s["platform"] = np.zeros((n, 7), np.float32)
    s["platform"][:, :3] = s["root"][:, :3] + rng.uniform(-1.2, 1.2, (n, 3)) * [1, 1, 0.3]
    s["platform"][:, 6] = 1
    s["rest"] = rng.uniform(0.02, 0.1, n).astype(np.float32)
    lift = rng.uniform(-0.02, 0.2, n)
    s["object"] = np.zeros((n, 7), np.float32)
    s["object"][:, :2] = s["platform"][:, :2] + rng.normal(0, 0.02, (n, 2))
    s["object"][:, 2] = s["platform"][:, 2] + HALF_H + s["rest"] + lift
    s["object"][:, 3:] = _quats(rng, n, 3.0)
    s["ee"] = np.zeros((n, 7), np.float32)
    s["ee"][:, :3] = s["object"][:, :3] + rng.normal(0, 0.2, (n, 3))
    s["ee"][: n // 16, :3] = s["object"][: n // 16, :3] + 0.003  # inside the EE-orientation term's 1 cm
    s["ee"][:, 3:] = _quats(rng, n, 3.0)
    s["contacts"] = (rng.random((n, 4)) < 0.6).astype(np.int32)
    s["counts"] = np.zeros((n, kb.N_COUNTS), np.int32)
    s["counts"][:, kb.C_HELD] = np.where(rng.random(n) < 0.25, rng.integers(1, 5, n), 0)
    s["flags"] = np.zeros((n, kb.N_FLAGS), np.int32)
    s["flags"][:, kb.F_CLOSED] = rng.random(n) < 0.7
    s["flags"][:, kb.F_SUCCESS] = rng.random(n) < 0.1
    s["commands"] = rng.uniform(-0.45, 0.45, (n, 2)).astype(np.float32)
    s["actions"] = rng.normal(0, 0.3, (n, kb.N_HL_ACTIONS)).astype(np.float32)
    s["heights"] = np.repeat(s["ground"][:, None, None], 9, 1).reshape(n, 3, 3)  # flat per world
    s["weights"] = rng.uniform(0.5, 2.0, kh.N_HL_TERMS).astype(np.float32)
    st = np.zeros((n, kh.N_STATE), np.float32)
    st[:, kh.S_MIN_DIST] = rng.uniform(0.0, 0.8, n)
    st[:, kh.S_MAX_HEIGHT] = rng.uniform(-0.02, 0.2, n)
    st[:, kh.S_YAW0] = rng.uniform(-math.pi, math.pi, n)
    st[:, kh.S_ARM_VEL : kh.S_ARM_VEL + 6] = rng.normal(0, 1.0, (n, 6))
    st[:, kh.S_ACTION : kh.S_ACTION + kb.N_HL_ACTIONS] = rng.normal(0, 0.3, (n, kb.N_HL_ACTIONS))
    s["state"] = st
    s["done"] = rng.random(n) < 0.1
    return s


def run_kernel(s, yaw_limit=P["yaw_limit"]):
    """Launch compute_hl_rewards_kernel on CPU; returns (state, flags, terms, reward, done) as numpy."""
    f = lambda a, dt=float: wp.array(a, dtype=dt, device="cpu")  # noqa: E731
    out = dict(
        state=f(s["state"]),
        flags=f(s["flags"], wp.int32),
        terms=wp.zeros((len(s["root"]), kh.N_HL_TERMS), dtype=float, device="cpu"),
        reward=wp.zeros(len(s["root"]), dtype=float, device="cpu"),
        done=f(s["done"], wp.bool),
    )
    wp.launch(
        kh.compute_hl_rewards_kernel,
        dim=len(s["root"]),
        inputs=[
            f(s["root"]),
            f(s["dof_pos"]),
            f(s["dof_vel"]),
            f(s["p2n"], int),
            s["grip_col"],
            P["closed_q"],
            P["closed_eps"],
            f(s["ee"]),
            f(s["object"]),
            f(s["platform"]),
            HALF_H,
            f(s["rest"]),
            f(s["contacts"], wp.int32),
            f(s["counts"], wp.int32),
            f(s["commands"]),
            f(s["actions"]),
            f(s["heights"]),
            5.0,
            5.0,
            wp.vec3(*ARM_BASE),
            f(s["weights"]),
            P["lift_margin"],
            P["command_radius"],
            P["base_distance"],
            P["base_height_target"],
            P["yaw_penalty"],
            yaw_limit,
        ],
        outputs=[out["state"], out["flags"], out["terms"], out["reward"], out["done"]],
        device="cpu",
    )
    return {k: v.numpy() for k, v in out.items()}


def reference(s, i, yaw_limit=P["yaw_limit"]):
    """numpy reference of world i: (unweighted terms (N_HL_TERMS,), new state row, yaw-limit hit)."""
    st = s["state"][i].astype(np.float64)
    bp, bq = s["root"][i, :3].astype(np.float64), s["root"][i, 3:].astype(np.float64)
    po, pe = s["object"][i, :3].astype(np.float64), s["ee"][i, :3].astype(np.float64)
    d = np.linalg.norm(po - pe)
    h = po[2] - s["platform"][i, 2] - HALF_H - s["rest"][i]
    g = s["grip_col"]
    grip = (
        s["flags"][i, kb.F_CLOSED] == 1
        and abs(s["dof_pos"][i, g] - P["closed_q"]) > P["closed_eps"]
        and s["contacts"][i, 0] == 1
        and s["contacts"][i, 1] == 1
    )
    held = s["counts"][i, kb.C_HELD] > 0
    r = np.zeros(kh.N_HL_TERMS)
    if held:
        r[kh.COMPLETION] = 1.0
    elif grip:
        r[kh.LIFT] = math.tanh(10 * max(h - st[kh.S_MAX_HEIGHT], 0.0))
    else:
        r[kh.APPROACH] = math.tanh(10 * max(st[kh.S_MIN_DIST] - d, 0.0))
    arm = s["dof_vel"][i, s["p2n"][12:18]]
    r[kh.ACC] = 1 - math.exp(-np.linalg.norm(arm - st[kh.S_ARM_VEL : kh.S_ARM_VEL + 6]))
    act = s["actions"][i]
    r[kh.ACTION_RATE] = 1 - math.exp(-np.linalg.norm(act - st[kh.S_ACTION : kh.S_ACTION + kb.N_HL_ACTIONS]))
    pa = bp + _rotate(bq, ARM_BASE)
    if np.linalg.norm((po - pa)[:2]) < P["command_radius"]:
        vx = abs(s["commands"][i, 0])
        r[kh.COMMAND] = -vx + 0.25 * math.exp(-vx)
    if d > 0.01:
        r[kh.EE_ORN] = np.dot(_rotate(s["ee"][i, 3:].astype(np.float64), np.array([1.0, 0, 0])), (po - pe) / d)
    fwd = _rotate(bq, np.array([1.0, 0, 0]))[:2]
    o2 = (po - bp)[:2]
    r[kh.BASE_ORN] = np.dot(fwd / np.linalg.norm(fwd), o2 / np.linalg.norm(o2))
    r[kh.BASE_APPROACH] = 1 + math.tanh(-10 * abs(np.linalg.norm(o2) - P["base_distance"]))
    if grip and h > P["lift_margin"]:
        r[kh.BASE_HEIGHT] = math.exp(-abs(bp[2] - s["ground"][i] - P["base_height_target"]))
    dy = _yaw(bq) - st[kh.S_YAW0]
    turn = abs(math.atan2(math.sin(dy), math.cos(dy)))
    if turn > P["yaw_penalty"]:
        r[kh.YAW] = math.tanh(turn)
    new = st.copy()
    new[kh.S_MIN_DIST] = min(st[kh.S_MIN_DIST], d)
    new[kh.S_MAX_HEIGHT] = max(st[kh.S_MAX_HEIGHT], h)
    new[kh.S_ARM_VEL : kh.S_ARM_VEL + 6] = arm
    new[kh.S_ACTION : kh.S_ACTION + kb.N_HL_ACTIONS] = act
    hit = yaw_limit > 0 and turn > yaw_limit and s["flags"][i, kb.F_SUCCESS] == 0
    return r, new, hit


def test_term_columns_match_the_task_table():
    assert kh.N_HL_TERMS == len(HL_REWARD_TERMS)
    names = [n for n, _ in HL_REWARD_TERMS]
    for k, name in enumerate(names):
        assert getattr(kh, name.upper()) == k, name


def test_every_term_matches_numpy_on_random_states():
    s = random_state(0)
    out = run_kernel(s)
    stages = np.zeros(3, int)
    gates = dict(command=0, ee_close=0, base_height=0, yaw=0, yaw_hit=0)
    for i in range(N):
        r, new, hit = reference(s, i)
        np.testing.assert_allclose(out["terms"][i], r * s["weights"], rtol=1e-4, atol=1e-5, err_msg=f"world {i}")
        np.testing.assert_allclose(out["reward"][i], (r * s["weights"]).sum(), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(out["state"][i], new, rtol=1e-5, atol=1e-5)
        assert out["flags"][i, kb.F_YAW_LIMIT] == int(hit)
        assert out["done"][i] == (s["done"][i] or hit)  # the kernel only ever sets done
        stages += [r[kh.APPROACH] > 0, r[kh.LIFT] > 0, s["counts"][i, kb.C_HELD] > 0]
        assert (out["terms"][i, [kh.APPROACH, kh.LIFT, kh.COMPLETION]] != 0).sum() <= 1  # one stage at a time
        gates["command"] += r[kh.COMMAND] != 0
        gates["ee_close"] += r[kh.EE_ORN] == 0
        gates["base_height"] += r[kh.BASE_HEIGHT] != 0
        gates["yaw"] += r[kh.YAW] != 0
        gates["yaw_hit"] += hit
    # the random states reach every branch (so that the comparison above covers them)
    assert (stages >= 20).all(), stages
    assert all(v >= 10 for v in gates.values()), gates
    assert 10 <= gates["command"] <= N - 10 and gates["yaw"] < N - 10


def test_the_yaw_limit_off_never_ends_an_episode():
    s = random_state(1)
    s["done"][:] = False
    out = run_kernel(s, yaw_limit=0.0)
    assert not out["done"].any() and not out["flags"][:, kb.F_YAW_LIMIT].any()
    for i in range(0, N, 7):
        r, _, _ = reference(s, i, yaw_limit=0.0)
        np.testing.assert_allclose(out["terms"][i], r * s["weights"], rtol=1e-4, atol=1e-5)


def test_a_non_finite_state_gives_zero_reward():
    s = random_state(2, n=4)
    s["dof_vel"][1, s["p2n"][12]] = np.nan
    out = run_kernel(s)
    assert out["reward"][1] == 0.0 and np.isfinite(out["reward"]).all()


@pytest.mark.parametrize("masked", [True, False])
def test_reset_starts_from_the_current_distance_lift_heading_and_velocity(masked):
    s = random_state(3, n=8)
    f = lambda a, dt=float: wp.array(a, dtype=dt, device="cpu")  # noqa: E731
    mask = np.zeros(8, bool)
    mask[::2] = masked
    state = f(s["state"])
    wp.launch(
        kh.reset_hl_rewards_kernel,
        dim=8,
        inputs=[
            f(mask, wp.bool),
            f(s["root"]),
            f(s["dof_vel"]),
            f(s["p2n"], int),
            f(s["ee"]),
            f(s["object"]),
            f(s["platform"]),
            HALF_H,
            f(s["rest"]),
        ],
        outputs=[state],
        device="cpu",
    )
    got = state.numpy()
    for i in range(8):
        if not mask[i]:
            np.testing.assert_array_equal(got[i], s["state"][i])
            continue
        d = np.linalg.norm(s["object"][i, :3] - s["ee"][i, :3])
        h = s["object"][i, 2] - s["platform"][i, 2] - HALF_H - s["rest"][i]
        np.testing.assert_allclose(got[i, kh.S_MIN_DIST], d, rtol=1e-5)
        np.testing.assert_allclose(got[i, kh.S_MAX_HEIGHT], h, atol=1e-6)
        np.testing.assert_allclose(got[i, kh.S_YAW0], _yaw(s["root"][i, 3:]), atol=1e-5)
        np.testing.assert_allclose(got[i, kh.S_ARM_VEL : kh.S_ARM_VEL + 6], s["dof_vel"][i, s["p2n"][12:18]])
        assert (got[i, kh.S_ACTION :] == 0).all()
