"""The contact grasp rule on physics scenes: the gripper and a Rubik's cube in a small World (trunk held by a PD
wrench, joint targets and poses written directly), the outcome kernel evaluated every 8 control steps (one
high-level step) on the world's state and its contacts (dqwarp.contacts.ObjectContacts)."""

import math

import numpy as np
import pytest
import torch
import warp as wp

from dqwarp import b1z1_constants as rc
from dqwarp.contacts import CONTACT_ROLES, ObjectContacts
from dqwarp.kernels import dqbench as kb
from dqwarp.kernels import world as kw
from dqwarp.models.gfm import _quat_multiply
from dqwarp.tasks.dqbench import BenchConfig

CUBE = "077_rubiks_cube"
HALF = 0.0285  # the cube's half edge [m]
HL = 8  # control steps per high-level step


def run_scene(physics: str, object_id: str, layout, rest: list[float], n: int = 2, steps: int = 16) -> list[dict]:
    """Two worlds with the trunk held by a PD wrench and the wrist turned so that the jaws lie one above the other;
    ``layout(l6)`` (link06's world position once the arm settled) gives each world's platform position (n, 3),
    object position (n, 3) and quaternion (n, 4, x y z w); the gripper closes at high-level step 4; the outcome
    kernel runs after every high-level step (``rest``: each object's origin height above its platform's top at
    rest). Returns one dict per high-level step."""
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.world import World, make_world_cfg

    ref = (wp.array([[0.0, 0.0, 0.55]] * n, dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3))
    ref_q = wp.array([[0.0, 0.0, 0.0, 1.0]] * n, dtype=wp.quat)
    holder = {}

    def harness(state):
        w = holder.get("w")
        if w is not None:
            wp.launch(
                kw.apply_platform_wrench_kernel,
                dim=n,
                inputs=[state.body_q, state.body_qd, w.body_index["trunk"], w.bodies_per_world, ref[0], ref[1]]
                + [ref_q, 0.0, 9.81, 20000.0, 2000.0, 3000.0, 300.0, 3000.0],
                outputs=[state.body_f],
            )

    low = BenchConfig().low
    cfg = make_world_cfg(
        num_worlds=n,
        objects=(object_id,) * n,
        terrain=make_terrain_cfg(mode="flat"),
        capture=False,
        gripper_kp=low.gripper_kp,
        gripper_kd=low.gripper_kd,
        contact_cone=low.contact_cone,
        contact_impratio=low.contact_impratio,
        njmax=256,
        physics=physics,
    )
    w = World(cfg, substep_hook=harness)
    holder["w"] = w
    w.capture()
    gi = w.joint_index[rc.GRIPPER_JOINT]
    w.joint_target[:, w.joint_index["z1_wrist_rotate"]] = 0.0  # the jaws one above the other
    w.joint_target[:, gi] = -1.2
    for _ in range(40):
        w.step()
    l6 = w.body_q[0, w.body_index["link06"]].numpy()
    plat, obj, obj_q = layout(l6[:3])
    q = wp.to_torch(w.state_0.joint_q).view(n, w.coords_per_world)
    qd = wp.to_torch(w.state_0.joint_qd).view(n, w.dofs_per_world)
    rc0 = w.robot_coords
    for i in range(n):
        q[i, rc0 : rc0 + 3] = wp.to_torch(wp.array(plat[i], dtype=float))
        q[i, rc0 + 3 : rc0 + 7] = wp.to_torch(wp.array([0.0, 0.0, 0.0, 1.0], dtype=float))
        q[i, rc0 + 7 : rc0 + 10] = wp.to_torch(wp.array(obj[i], dtype=float))
        q[i, rc0 + 10 : rc0 + 14] = wp.to_torch(wp.array(obj_q[i], dtype=float))
    qd[:, w.robot_dofs :] = 0.0
    w.platform_ref_pos.assign(plat.astype(np.float32))
    w.platform_ref_vel.zero_()
    import newton

    newton.eval_fk(w.model, w.state_0.joint_q, w.state_0.joint_qd, w.state_0)
    contacts = ObjectContacts(w)
    c = BenchConfig()
    rest = wp.array(rest, dtype=float)
    flags = wp.zeros((n, kb.N_FLAGS), dtype=wp.int32)
    counts = wp.zeros((n, kb.N_COUNTS), dtype=wp.int32)
    min_dist = wp.zeros(n, dtype=float)
    done = wp.zeros(n, dtype=wp.bool)
    g = wp.zeros(n, dtype=wp.vec3)
    wp.launch(
        kb.reset_bench_episode_kernel,
        dim=n,
        inputs=[wp.array([True] * n, dtype=wp.bool), wp.vec3(), wp.vec3()],
        outputs=[g, g, wp.zeros((n, kb.N_HL_ACTIONS), dtype=float), flags, counts, min_dist],
    )
    log = []
    for step in range(steps):
        close = step >= 4
        w.joint_target[:, gi] = 0.0 if close else -1.2
        for _ in range(HL):
            w.step()
        contacts.update()
        f = flags.numpy()
        f[:, kb.F_CLOSED] = int(close)
        flags.assign(f)
        wp.launch(
            kb.compute_outcomes_kernel,
            dim=n,
            inputs=[w._object_pose, w._platform_pose, w._ee_pose, w._dof_pos, w._dof_vel, gi, 0.0]
            + [contacts.flags, rest, 0.05, wp.zeros(n, dtype=wp.bool), c.lift_margin, c.closed_eps]
            + [c.grip_settle_speed, c.hold_steps, c.attempt_radius, c.near_radius, c.far_radius]
            + [c.retreat_distance, c.fall_margin, 1000],
            outputs=[flags, counts, min_dist, done],
        )
        log.append(
            dict(
                contacts=contacts.flags.numpy().copy(),
                held_steps=counts.numpy()[:, kb.C_HELD].copy(),
                success=flags.numpy()[:, kb.F_SUCCESS].copy(),
                grip_q=w.dof_pos[:, gi].numpy().copy(),
                grip_v=w.dof_vel[:, gi].numpy().copy(),
                obj_z=w.object_pose[:, 2].numpy().copy(),
                tsc=counts.numpy()[:, kb.C_SUCCESS_STEP].copy(),
                plat_z=w.platform_pose[:, 2].numpy().copy(),
                obj_pose=w.object_pose.numpy().copy(),
            )
        )
    return log


def _cube_layout(l6):
    # the fixed jaw's top face is 1.8 cm below link06's axis; the cube 1 cm in from its tip
    on_jaw = l6 + np.array([0.15, 0.0, -0.018 + HALF + 0.001])
    beside = on_jaw + np.array([0.0, -0.16, 0.0])
    plat = np.array([on_jaw - [0.0, 0.0, 0.6], beside - [0.0, 0.0, HALF + 0.001 + 0.05]])
    return plat, np.array([on_jaw, beside]), np.array([[0.0, 0.0, 0.0, 1.0]] * 2)


@pytest.fixture(scope="module", params=["mujoco_warp", "mujoco_c"])
def scenes(request):
    """World 0: the cube resting on the open fixed jaw, lifted far above the platform; the gripper closes at
    high-level step 4. World 1: an empty close next to the cube, which rests on its platform beside the jaws."""
    return run_scene(request.param, CUBE, _cube_layout, [HALF + 0.001] * 2)


def test_cube_on_the_open_fixed_jaw_is_not_held_until_both_jaws_clamp_it(scenes):
    """Lifted 0.5 m above its platform, resting on the fixed jaw (the open upper jaw leaning on it too): not held
    while the gripper is open; after the close the jaws clamp it (both jaws, joint settled apart) and the hold
    succeeds."""
    fixed, moving = CONTACT_ROLES.index("fixed_jaw"), CONTACT_ROLES.index("moving_jaw")
    platform = CONTACT_ROLES.index("platform")
    for e in scenes[:4]:
        assert e["contacts"][0, fixed] == 1 and e["contacts"][0, platform] == 0
        assert e["held_steps"][0] == 0
    assert scenes[-1]["success"][0] == 1
    first = scenes[-1]["tsc"][0]
    e = scenes[first - 1]
    assert e["contacts"][0, fixed] == 1 and e["contacts"][0, moving] == 1 and abs(e["grip_v"][0]) < 0.3
    assert e["grip_q"][0] < -0.02  # held apart by the cube


def test_an_empty_close_next_to_the_cube_is_never_held(scenes):
    """The jaws close on nothing beside the cube: no jaw contact, never held; the soft drive takes several
    high-level steps to close (the old rule counted a lifted object near the EE as held meanwhile)."""
    assert all(e["held_steps"][1] == 0 and e["contacts"][1, :2].sum() == 0 for e in scenes)
    assert scenes[-1]["success"][1] == 0
    apart = [i for i, e in enumerate(scenes[4:]) if abs(e["grip_q"][1]) > 0.02]
    assert len(apart) >= 2, [round(float(e["grip_q"][1]), 3) for e in scenes]


def test_a_real_grasp_from_above_passes():
    """The whole stack (LLP standing, IK, soft gripper, MuJoCo C contacts, the outcome kernel): the scripted expert
    reaches down onto a Rubik's cube on the static platform 0.75 m ahead (level 0, flat ground, seed 0) and lifts
    it. Measured (2026-12-20): success at high-level step 26 with the chosen grasp's approach axis 61 deg below the
    horizontal (z -0.88); at the first held step both jaws touch the cube and neither the platform nor the ground
    does."""
    import dataclasses

    from dqwarp.policies.scripted import ScriptedExpert
    from dqwarp.tasks.dqbench import BenchTask, make_bench_cfg
    from dqwarp.terrain import make_terrain_cfg

    low = dataclasses.replace(BenchConfig().low, terrain=make_terrain_cfg(mode="flat"), physics="mujoco_c")
    cfg = make_bench_cfg(num_envs=1, seed=0, levels=(0,), objects=(CUBE,), platform_distance=0.75, low=low)
    task = BenchTask(cfg)
    expert = ScriptedExpert(1, task.num_grasps)
    obs = task.get_observations()
    steps = []
    for _ in range(60):
        with torch.inference_mode():
            actions = expert(obs)
        g = obs["grasps"].view(1, task.num_grasps, kb.GRASP_FEATURES)[0, max(int(expert.choice[0]), 0)]
        obs, _, dones, _ = task.step(actions)
        steps.append(dict(approach=g[3:6].clone(), contacts=task.contacts.flags.numpy()[0].copy()))
        if bool(dones[0]):
            break
    result = dict(zip(("success", "one_shot"), task.last_episode[0, :2].tolist(), strict=True))
    assert result["success"] == 1, task.last_episode[0].tolist()
    first = int(task.last_episode[0, 7])  # C_SUCCESS_STEP: the first step of the successful hold
    e = steps[first - 1]  # the list is 0-based, the step counter 1-based (as the cube scene above)
    roles = dict(zip(CONTACT_ROLES, e["contacts"].tolist(), strict=True))
    assert roles["fixed_jaw"] == 1 and roles["moving_jaw"] == 1 and roles["platform"] == 0 and roles["ground"] == 0
    assert e["approach"][2] < -0.8, e["approach"]  # from above: within 37 deg of straight down


KNIFE, KNIFE_L, KNIFE_T = "032_knife", 0.215, 0.012  # length and thickness [m] (ycb_objects.json)


def _knife_layout(l6, pitch_deg=55.0, inset=0.03):
    """World 0: the knife's near end 3 cm deep on the open fixed jaw, the knife pitched 55 deg down so that its far
    end rests on the platform (its origin 9 cm above its resting height). World 1: the same knife level on the
    jaw, its platform far below."""
    pitch = math.radians(pitch_deg)
    qz = [0.0, 0.0, math.sin(-math.pi / 4), math.cos(-math.pi / 4)]  # the knife's long axis (y) along world x
    qy = [0.0, math.sin(pitch / 2), 0.0, math.cos(pitch / 2)]
    u = np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
    jaw = l6 + np.array([0.15 - inset, 0.0, -0.018 + KNIFE_T / 2 + 0.001])
    center = jaw + (KNIFE_L / 2 - inset) * u
    far = center + (KNIFE_L / 2) * u
    plat0 = far - np.array([0.0, 0.0, 0.05 + KNIFE_T / 2 * math.cos(pitch) + 0.002])
    level = jaw + np.array([KNIFE_L / 2 - inset, 0.0, 0.0])
    plat = np.array([plat0, level - [0.0, 0.0, 0.6]])
    pitched = _quat_multiply(torch.tensor(qy), torch.tensor(qz)).tolist()
    return plat, np.array([center, level]), np.array([pitched, qz])


@pytest.fixture(scope="module")
def knife_scenes():
    return run_scene("mujoco_c", KNIFE, _knife_layout, [KNIFE_T / 2 + 0.001] * 2)


def test_a_long_object_pivoted_on_the_platform_is_not_held(knife_scenes):
    """The jaws clamp the knife's near end while its far end rests on the platform: both jaws touch it, the joint
    is held apart and settles, and its origin is more than the lift margin above its resting height (the old rule,
    origin 8 cm up, counted it as lifted), but it touches the platform: never held, no success. Measured
    (2026-12-20, MuJoCo C): jaws and platform in contact from the step after the close on, origin 9.8 cm above the
    platform's top."""
    fixed, moving, platform = (CONTACT_ROLES.index(r) for r in ("fixed_jaw", "moving_jaw", "platform"))
    margin = BenchConfig().lift_margin
    clamped = knife_scenes[6:]
    for e in clamped:
        assert e["contacts"][0, fixed] == 1 and e["contacts"][0, moving] == 1 and e["contacts"][0, platform] == 1
        assert e["obj_z"][0] - (e["plat_z"][0] + 0.05) > KNIFE_T / 2 + 0.001 + margin  # "lifted" by the old rule
        assert e["grip_q"][0] < -0.02  # the jaws held apart by the knife
    assert abs(clamped[-1]["grip_v"][0]) < BenchConfig().grip_settle_speed
    assert all(e["held_steps"][0] == 0 for e in knife_scenes) and knife_scenes[-1]["success"][0] == 0
    # world 1, level, is squeezed out of the closing jaws and falls (measured): never held either
    assert all(e["held_steps"][1] == 0 for e in knife_scenes) and knife_scenes[-1]["success"][1] == 0
