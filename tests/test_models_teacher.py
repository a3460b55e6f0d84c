"""The GFM teacher as rsl-rl models: sizes, variants, invariances, PPO through rsl-rl's classes, TorchScript export."""

import copy

import onnx
import pytest
import torch
from onnx.reference import ReferenceEvaluator
from rsl_rl.algorithms import PPO
from rsl_rl.env import VecEnv
from rsl_rl.runners import DistillationRunner, OnPolicyRunner
from tensordict import TensorDict

from dqwarp.models.gfm import GRASP_FEATURES
from dqwarp.models.teacher import (
    CLASS_NAME,
    OBJECT_VELOCITY,
    OWN_ACTIONS,
    PLATFORM_POSITION,
    TEACHER_STATE_DIM,
    TEACHER_VARIANTS,
    GFMTeacher,
    TeacherModelConfig,
    make_teacher_model_cfg,
    teacher_obs_groups,
    teacher_train_cfg,
)

K, FEAT, ACTIONS = 30, 1024, 9


def random_obs(n: int, seed: int = 0) -> TensorDict:
    """Random observations shaped like the DQ-Bench task's groups (unit quaternion and axes, a valid mask)."""
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(n, TEACHER_STATE_DIM, generator=g)
    state[:, 3:7] = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    grasps = torch.randn(n, K, GRASP_FEATURES, generator=g)
    ax = torch.nn.functional.normalize(torch.randn(n, K, 3, generator=g), dim=-1)
    az = torch.nn.functional.normalize(torch.cross(ax, torch.randn(n, K, 3, generator=g), dim=-1), dim=-1)
    grasps[..., 3:6], grasps[..., 6:9] = ax, az
    grasps[..., 9] = (torch.rand(n, K, generator=g) > 0.3).float()
    grasps[:, 0, 9] = 1.0
    feature = torch.rand(n, FEAT, generator=g)
    groups = {"teacher": state, "grasps": grasps.view(n, -1), "object_feature": feature, "proprio": state[:, 19:]}
    return TensorDict(groups, batch_size=[n])


def build(variant: str, role: str, obs: TensorDict | None = None, **overrides) -> GFMTeacher:
    obs = obs if obs is not None else random_obs(4)
    cfg = make_teacher_model_cfg(role, variant, **overrides)
    assert cfg.pop("class_name") == CLASS_NAME
    return GFMTeacher(obs, teacher_obs_groups(variant), role, ACTIONS if role == "actor" else 1, **cfg)


def uses_gfm(variant: str) -> bool:
    return TEACHER_VARIANTS[variant].get("use_gfm", True)


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def linear(n_in: int, n_out: int) -> int:
    return n_in * n_out + n_out


ENCODER = linear(1024, 512) + linear(512, 128)
GFM = linear(128 + 6, 64) + 2 * linear(6, 64) + linear(64, 6)


def head(n_in: int, n_out: int) -> int:
    return linear(n_in, 512) + linear(512, 256) + linear(256, 128) + linear(128, n_out)


@pytest.mark.parametrize(
    ("variant", "mlp_in", "gfm"),
    [
        ("dq", 86 + 128 + 6, GFM),
        ("no_gfm", 86 + 128, 0),
        ("no_vel", 86 - 6 + 128 + 6, GFM),
        ("vbc_d", 86 - 6 - 3 + 128, 0),
    ],
)
def test_parameter_counts_against_hand_counts(variant, mlp_in, gfm):
    actor, critic = build(variant, "actor"), build(variant, "critic")
    assert actor.input.latent_dim == critic.input.latent_dim == mlp_in
    assert count(actor) == ENCODER + gfm + head(mlp_in, ACTIONS) + ACTIONS  # + the log-std parameter
    assert count(critic) == ENCODER + gfm + head(mlp_in, 1)
    assert ENCODER == 590_464 and GFM == 9_926  # the authors' figures (TEACHER_STUDENT.md 2.6)
    if variant == "dq":
        assert count(actor) == 878_936 and count(critic) == 877_895
        # without the policy's own previous outputs: 12 state columns fewer
        assert build(variant, "actor", use_own_actions=False).input.latent_dim == mlp_in - 12
    # actor and critic have their own encoder and GFM
    assert not set(map(id, actor.parameters())) & set(map(id, critic.parameters()))


def test_actions_and_values_shapes():
    obs = random_obs(6)
    actor, critic = build("dq", "actor", obs), build("dq", "critic", obs)
    assert actor(obs).shape == (6, ACTIONS) and critic(obs).shape == (6, 1)
    sample = actor(obs, stochastic_output=True)
    assert sample.shape == (6, ACTIONS) and not torch.equal(sample, actor(obs))
    torch.testing.assert_close(actor.output_std, torch.ones(6, ACTIONS))  # log-std 0 at start, as the authors'
    assert actor.get_output_log_prob(sample).shape == (6,)


def test_configuration_is_checked():
    obs = random_obs(2)
    with pytest.raises(ValueError, match="exactly"):  # w/o GFM must not silently read a grasps group
        GFMTeacher(obs, teacher_obs_groups("dq"), "actor", ACTIONS, **_kw("actor", "no_gfm"))
    with pytest.raises(ValueError, match="exactly"):
        GFMTeacher(obs, {"actor": ["teacher", "grasps"]}, "actor", ACTIONS, **_kw("actor", "dq"))
    with pytest.raises(TypeError):
        make_teacher_model_cfg("actor", use_velocity=False)
    with pytest.raises(ValueError, match="variant"):
        make_teacher_model_cfg("actor", "vbc")
    bad = obs.clone()
    bad["grasps"] = bad["grasps"][:, :-1]
    with pytest.raises(ValueError, match="multiple"):
        build("dq", "actor", bad)
    with pytest.raises(TypeError):
        TeacherModelConfig(use_gfm=False, hidden=1)


def _update_norm(model: GFMTeacher, n: int = 64, seed: int = 1) -> None:
    model.train()
    model.update_normalization(random_obs(n, seed))
    model.eval()


def test_no_vel_ignores_the_object_velocity_and_dq_does_not():
    obs = random_obs(5)
    moved = obs.clone()
    moved["teacher"][:, OBJECT_VELOCITY] += 3.0
    for variant, same in (("no_vel", True), ("dq", False)):
        actor = build(variant, "actor", obs)
        _update_norm(actor)
        assert torch.allclose(actor(moved), actor(obs)) is same
    assert build("no_vel", "actor").input.state_columns.tolist() == [c for c in range(86) if not 7 <= c < 13]


def test_use_own_actions_false_ignores_the_policys_previous_outputs():
    obs = random_obs(5)
    moved = obs.clone()
    moved["teacher"][:, list(OWN_ACTIONS)] += 2.0  # gripper and base commands, last action
    assert OWN_ACTIONS == (33, 34, 35, *range(77, 86))
    for variant in TEACHER_VARIANTS:
        groups = teacher_obs_groups(variant)
        o, m = (obs, moved) if "grasps" in groups["actor"] else (obs.exclude("grasps"), moved.exclude("grasps"))
        actor = GFMTeacher(o, groups, "actor", ACTIONS, **{**_kw("actor", variant), "use_own_actions": False})
        _update_norm(actor)
        torch.testing.assert_close(actor(m), actor(o))
    authors = build("dq", "actor", obs)
    _update_norm(authors)
    assert not torch.allclose(authors(moved), authors(obs))


def test_vbc_d_ignores_grasps_object_velocity_and_platform_position():
    obs = random_obs(5)
    groups = teacher_obs_groups("vbc_d")
    assert groups["actor"] == ["teacher", "object_feature"]
    actor = GFMTeacher(obs.exclude("grasps"), groups, "actor", ACTIONS, **_kw("actor", "vbc_d"))
    _update_norm(actor)
    moved = obs.clone()
    moved["teacher"][:, OBJECT_VELOCITY] += 3.0
    moved["teacher"][:, PLATFORM_POSITION] -= 2.0
    torch.testing.assert_close(actor(moved), actor(obs))
    moved["teacher"][:, 0:3] += 0.5  # the object position is VBC's too
    assert not torch.allclose(actor(moved), actor(obs))
    assert actor.input.state_columns.tolist() == [c for c in range(86) if not 7 <= c < 16]


def test_no_gfm_ignores_grasps_and_dq_does_not():
    obs = random_obs(5)
    dq = build("dq", "actor", obs)
    no_gfm = GFMTeacher(obs.exclude("grasps"), teacher_obs_groups("no_gfm"), "actor", ACTIONS, **_kw("actor", "no_gfm"))
    moved = obs.clone()
    moved["grasps"] = random_obs(5, seed=9)["grasps"]
    assert not torch.allclose(dq(moved), dq(obs))
    torch.testing.assert_close(no_gfm(moved), no_gfm(obs))


def _kw(role: str, variant: str) -> dict:
    cfg = make_teacher_model_cfg(role, variant)
    cfg.pop("class_name")
    return cfg


def test_goal_frame_poses_are_relative_to_the_ee_goal():
    """grasp_frame="goal": a candidate at the goal's pose reads zero, and the GFM's poses follow the goal."""
    from dqwarp.models.gfm import grasp_pose6, rpy_to_matrix

    obs = random_obs(6, seed=2)
    actor = build("dq", "actor", obs, grasp_frame="goal")
    g = obs["grasps"].view(6, K, GRASP_FEATURES)
    # put each world's goal at its candidate 0's pose (position and orientation)
    state = obs["teacher"].clone()
    state[:, 26:29] = g[:, 0, 0:3]
    state[:, 29:32] = grasp_pose6(g)[0][:, 0, 3:6]
    pose, g6, valid = actor.input._poses(state, obs["grasps"])
    assert g6.shape == (6, K, 6) and pose.shape == (6, 6) and valid.shape == (6, K)
    torch.testing.assert_close(g6[:, 0], torch.zeros(6, 6), atol=1e-4, rtol=0)
    # another candidate: its offset from the goal and the goal-frame rotation vector of R_goal^T R
    ax, az = g[:, 1, 3:6], g[:, 1, 6:9]
    rot = torch.stack([ax, torch.cross(az, ax, dim=-1), az], -1)
    rel = rpy_to_matrix(state[:, 29:32]).transpose(-1, -2) @ rot
    w = g6[:, 1, 3:6]
    angle = w.norm(dim=-1, keepdim=True)
    k = w / angle.clamp(min=1e-9)
    kx = torch.zeros(6, 3, 3)
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx = kx - kx.transpose(-1, -2)
    exp = torch.eye(3) + angle[..., None].sin() * kx + (1 - angle[..., None].cos()) * kx @ kx
    torch.testing.assert_close(exp, rel, atol=1e-4, rtol=0)
    torch.testing.assert_close(g6[:, 1, :3], g[:, 1, :3] - state[:, 26:29])


@pytest.mark.parametrize(("frame", "dim", "ee"), [("robot", 9, False), ("goal", 12, False), ("goal", 15, True)])
def test_axes_poses_hold_the_axes_and_the_turn(frame, dim, ee, tmp_path):
    """pose_repr="axes": the candidates' poses are [position or offset from the goal, approach and closing axes
    (robot frame), the turn from the goal (goal frame)], with ee_offset also the offset from the EE;
    order-invariant and exported as the module."""
    from dqwarp.models.gfm import rotation_vector, rpy_to_matrix

    obs = random_obs(6, seed=7)
    actor = build("dq", "actor", obs, grasp_frame=frame, pose_repr="axes", gfm_out_dim=12, ee_offset=ee)
    pose, cand, valid = actor.input._poses(obs["teacher"], obs["grasps"])
    g = obs["grasps"].view(6, K, GRASP_FEATURES)
    assert pose.shape == (6, dim) and cand.shape == (6, K, dim)
    if ee:
        torch.testing.assert_close(cand[..., 12:15], g[..., 0:3] - obs["teacher"][:, None, 19:22])
        torch.testing.assert_close(pose[:, 12:15], obs["teacher"][:, 0:3] - obs["teacher"][:, 19:22])
    torch.testing.assert_close(cand[..., 3:9], g[..., 3:9])
    if frame == "goal":
        torch.testing.assert_close(cand[..., 0:3], g[..., 0:3] - obs["teacher"][:, None, 26:29])
        ax, az = g[:, 2, 3:6], g[:, 2, 6:9]
        rot = torch.stack([ax, torch.cross(az, ax, dim=-1), az], -1)
        turn = rotation_vector(rpy_to_matrix(obs["teacher"][:, 29:32]).transpose(-1, -2) @ rot)
        torch.testing.assert_close(cand[:, 2, 9:12], turn)
    else:
        torch.testing.assert_close(cand[..., 0:3], g[..., 0:3])
    _update_norm(actor)
    perm = torch.randperm(K, generator=torch.Generator().manual_seed(2))
    permuted = obs.clone()
    permuted["grasps"] = g[:, perm].reshape(6, -1)
    torch.testing.assert_close(actor(permuted), actor(obs), rtol=1e-5, atol=1e-6)
    scripted = torch.jit.script(actor.as_jit())
    with torch.no_grad():
        out = scripted(obs["teacher"], obs["grasps"], obs["object_feature"])
    assert (out - actor(obs)).abs().max() < 1e-5
    with pytest.raises(ValueError, match="axes"):
        TeacherModelConfig(grasp_frame="mixed", pose_repr="axes")
    with pytest.raises(ValueError, match="ee_offset"):
        TeacherModelConfig(ee_offset=True)


def test_mixed_frame_attends_as_the_robot_frame_and_fuses_goal_frame_values():
    """grasp_frame="mixed": with the same weights as a robot-frame model the attention is the same (query and keys
    read robot-frame poses) and the output is not (the values read goal-frame ones)."""
    obs = random_obs(6, seed=4)
    robot = build("dq", "actor", obs)
    mixed = build("dq", "actor", obs, grasp_frame="mixed")
    missing = mixed.load_state_dict(robot.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("input.value_normalizer") for k in missing)
    torch.testing.assert_close(mixed.attention_weights(obs), robot.attention_weights(obs))
    assert (mixed(obs) - robot(obs)).abs().max() > 1e-4


@pytest.mark.parametrize("frame", ["robot", "goal", "mixed"])
def test_teacher_is_invariant_to_the_order_of_the_candidates(frame):
    obs = random_obs(7)
    actor = build("dq", "actor", obs, grasp_frame=frame)
    _update_norm(actor)
    perm = torch.randperm(K, generator=torch.Generator().manual_seed(3))
    permuted = obs.clone()
    permuted["grasps"] = obs["grasps"].view(7, K, GRASP_FEATURES)[:, perm].reshape(7, -1)
    torch.testing.assert_close(actor(permuted), actor(obs), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(actor.attention_weights(permuted), actor.attention_weights(obs)[:, perm])


@pytest.mark.parametrize("frame", ["robot", "goal", "mixed"])
def test_invalid_candidates_take_no_weight_in_the_teacher(frame):
    obs = random_obs(7)
    actor = build("dq", "actor", obs, grasp_frame=frame)
    _update_norm(actor)
    g = obs["grasps"].view(7, K, GRASP_FEATURES)
    valid = g[..., 9] > 0.5
    w = actor.attention_weights(obs)
    assert (w[~valid] == 0).all() and torch.allclose(w.sum(-1), torch.ones(7))
    changed = obs.clone()
    junk = random_obs(7, seed=5)["grasps"].view(7, K, GRASP_FEATURES).clone()
    junk[..., 9] = 0.0
    changed["grasps"] = torch.where(valid[..., None], g, junk).reshape(7, -1)
    torch.testing.assert_close(actor(changed), actor(obs))


def test_mean_and_attention_is_the_forward_and_the_weights_in_one_pass():
    obs = random_obs(5)
    actor = build("dq", "actor", obs)
    _update_norm(actor)
    mean, weights = actor.mean_and_attention(obs)
    torch.testing.assert_close(mean, actor(obs))
    torch.testing.assert_close(weights, actor.input.latent_and_attention(*actor.export_inputs(obs))[1])
    assert weights.shape == (5, K) and torch.allclose(weights.sum(-1), torch.ones(5))
    no_gfm = GFMTeacher(obs.exclude("grasps"), teacher_obs_groups("no_gfm"), "actor", ACTIONS, **_kw("actor", "no_gfm"))
    with pytest.raises(RuntimeError, match="no GFM"):
        no_gfm.mean_and_attention(obs)


def test_normalisers_update_and_shift_the_output():
    obs = random_obs(8)
    actor = build("dq", "actor", obs)
    before = actor(obs).detach()
    _update_norm(actor, n=32)
    inp = actor.input
    assert int(inp.state_normalizer.count) == 32 and int(inp.feature_normalizer.count) == 32
    assert int(inp.pose_normalizer.count) == 32
    valid = random_obs(32, 1)["grasps"].view(32, K, GRASP_FEATURES)[..., 9] > 0.5
    assert int(inp.grasp_normalizer.count) == int(valid.sum())  # only valid candidates
    assert not torch.allclose(actor(obs), before)
    plain = build("dq", "actor", obs, obs_normalization=False)
    plain.update_normalization(obs)  # no-op
    assert not any("normalizer._mean" in k for k in plain.state_dict())


class DummyEnv(VecEnv):
    """A VecEnv with the task's teacher groups, random observations and rewards, and episode ends."""

    def __init__(self, num_envs: int = 8, groups: tuple[str, ...] = ("teacher", "grasps", "object_feature")):
        self.num_envs, self.num_actions, self.max_episode_length = num_envs, ACTIONS, 10
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long)
        self.device, self.cfg = "cpu", {}
        self.groups, self.t = groups, 0

    def _obs(self) -> TensorDict:
        obs = random_obs(self.num_envs, seed=100 + self.t)
        return obs.select(*self.groups)

    def get_observations(self) -> TensorDict:
        return self._obs()

    def step(self, actions):
        assert actions.shape == (self.num_envs, ACTIONS)
        self.t += 1
        self.episode_length_buf += 1
        dones = self.episode_length_buf >= self.max_episode_length
        self.episode_length_buf[dones] = 0
        rewards = torch.randn(self.num_envs, generator=torch.Generator().manual_seed(self.t))
        return self._obs(), rewards, dones, {"time_outs": dones.clone(), "log": {}}


@pytest.mark.parametrize("variant", list(TEACHER_VARIANTS))
def test_ppo_construction_and_one_update(variant):
    torch.manual_seed(0)
    groups = tuple(teacher_obs_groups(variant)["actor"])
    env = DummyEnv(groups=groups)
    cfg = teacher_train_cfg(variant, num_mini_batches=2, num_learning_epochs=1)
    cfg["num_steps_per_env"] = 4
    cfg["multi_gpu"] = None
    alg = PPO.construct_algorithm(env.get_observations(), env, cfg, "cpu")
    assert isinstance(alg.actor, GFMTeacher) and isinstance(alg.critic, GFMTeacher)
    before = copy.deepcopy(alg.actor.state_dict())
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(cfg["num_steps_per_env"]):
            actions = alg.act(obs)
            obs, rewards, dones, extras = env.step(actions)
            alg.process_env_step(obs, rewards, dones, extras)
        alg.compute_returns(obs)
    losses = alg.update()
    assert all(torch.isfinite(torch.tensor(v)) for v in losses.values()), losses
    after = alg.actor.state_dict()
    assert not torch.equal(before["mlp.0.weight"], after["mlp.0.weight"])
    assert not torch.equal(before["input.feature_encoder.0.weight"], after["input.feature_encoder.0.weight"])
    if uses_gfm(variant):
        assert not torch.equal(before["input.gfm.query.weight"], after["input.gfm.query.weight"])
        assert not torch.equal(before["input.gfm.key.weight"], after["input.gfm.key.weight"])
    assert int(alg.actor.input.state_normalizer.count) == 4 * env.num_envs  # PPO updated the normalisers


def test_runner_learns_saves_loads_and_exports(tmp_path):
    torch.manual_seed(0)
    env = DummyEnv()
    cfg = teacher_train_cfg("dq", num_mini_batches=2, num_learning_epochs=1)
    cfg["num_steps_per_env"] = 3
    runner = OnPolicyRunner(env, cfg, log_dir=str(tmp_path / "run"), device="cpu")
    runner.learn(2)
    ckpt = tmp_path / "run" / "model_1.pt"
    assert ckpt.is_file()
    other = OnPolicyRunner(DummyEnv(), teacher_train_cfg("dq", num_mini_batches=2, num_learning_epochs=1), None, "cpu")
    other.load(str(ckpt))
    obs = random_obs(5, seed=42)
    policy = runner.get_inference_policy()
    torch.testing.assert_close(other.get_inference_policy()(obs), policy(obs))
    runner.export_policy_to_jit(str(tmp_path / "export"), "policy.pt")
    loaded = torch.jit.load(str(tmp_path / "export" / "policy.pt"))
    diff = (loaded(obs["teacher"], obs["grasps"], obs["object_feature"]) - policy(obs)).abs().max()
    assert diff < 1e-5
    # ONNX (batch 1, as rsl-rl's own export), evaluated by onnx's reference interpreter
    runner.export_policy_to_onnx(str(tmp_path / "export"), "policy.onnx")
    model = onnx.load(str(tmp_path / "export" / "policy.onnx"))
    assert [i.name for i in model.graph.input] == ["teacher", "grasps", "object_feature"]
    feeds = {name: obs[name][:1].numpy() for name in ("teacher", "grasps", "object_feature")}
    (actions,) = ReferenceEvaluator(model).run(None, feeds)
    assert abs(actions - policy(obs)[:1].detach().numpy()).max() < 1e-5


@pytest.mark.parametrize(
    ("variant", "role", "frame"),
    [(v, r, "robot") for v in TEACHER_VARIANTS for r in ("actor", "critic")]
    + [("dq", "actor", "goal"), ("dq", "critic", "mixed"), ("dq", "actor", "phases")],
)
def test_torchscript_export_gives_the_same_outputs(variant, role, frame, tmp_path):
    obs = random_obs(16, seed=3)
    extra = {"phase_heads": 5} if frame == "phases" else {"grasp_frame": frame}
    model = build(variant, role, obs, **extra)
    _update_norm(model, n=128, seed=4)  # non-trivial normaliser statistics
    with torch.no_grad():  # and weights away from their initialisation
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    scripted = torch.jit.script(model.as_jit())
    scripted.save(str(tmp_path / "m.pt"))
    loaded = torch.jit.load(str(tmp_path / "m.pt"))
    grasps = obs["grasps"] if uses_gfm(variant) else torch.zeros(16, 0)
    with torch.no_grad():
        ref = model(obs)
        for exported in (scripted, loaded):
            out = exported(obs["teacher"], grasps, obs["object_feature"])
            assert out.shape == ref.shape and (out - ref).abs().max() < 1e-5
    loaded.reset()


def test_a_ppo_checkpoint_loads_as_the_distillation_teacher(tmp_path):
    torch.manual_seed(0)
    cfg = teacher_train_cfg("dq", num_mini_batches=2, num_learning_epochs=1)
    cfg["num_steps_per_env"] = 2
    ppo = OnPolicyRunner(DummyEnv(), cfg, log_dir=str(tmp_path / "ppo"), device="cpu")
    ppo.learn(1)
    groups = ("teacher", "grasps", "object_feature", "proprio")
    dcfg = {
        "num_steps_per_env": 2,
        "save_interval": 10,
        "obs_groups": {"student": ["proprio"], "teacher": teacher_obs_groups("dq")["actor"]},
        "student": {
            "class_name": "MLPModel",
            "hidden_dims": [32],
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.01, "learn_std": False},
        },
        "teacher": make_teacher_model_cfg("actor", "dq"),  # exactly the PPO actor's config
        "algorithm": {"class_name": "Distillation", "num_learning_epochs": 1, "gradient_length": 2},
    }
    runner = DistillationRunner(DummyEnv(groups=groups), dcfg, log_dir=None, device="cpu")
    runner.load(str(tmp_path / "ppo" / "model_0.pt"))
    assert runner.alg.teacher_loaded
    obs = random_obs(5, seed=8)
    torch.testing.assert_close(runner.alg.teacher(obs), ppo.get_inference_policy()(obs))
    runner.learn(1)  # the teacher labels a rollout and the student takes its steps


@pytest.mark.slow
def test_teacher_runs_on_the_bench_task():
    """The real task's groups: every variant builds and acts; the GFM's weights are a distribution over valid
    candidates (about 15 s: the task's world and its frozen LLP)."""
    from dqwarp.models.pointnet import load_object_features
    from dqwarp.tasks.dqbench import BenchTask, make_bench_cfg

    task = BenchTask(make_bench_cfg(num_envs=2, levels=(1,), seed=3))
    obs = task.get_observations()
    _, features = load_object_features(task.object_ids)
    torch.testing.assert_close(obs["object_feature"], torch.from_numpy(features))  # the task fills the group
    for variant in TEACHER_VARIANTS:
        actor = GFMTeacher(obs, teacher_obs_groups(variant), "actor", task.num_actions, **_kw("actor", variant))
        actions = actor(obs, stochastic_output=True)
        assert actions.shape == (2, task.num_actions) and torch.isfinite(actions).all()
    actor = GFMTeacher(obs, teacher_obs_groups("dq"), "actor", task.num_actions, **_kw("actor", "dq"))
    weights = actor.attention_weights(obs)
    valid = obs["grasps"].view(2, K, GRASP_FEATURES)[..., 9] > 0.5
    torch.testing.assert_close(weights.sum(-1), torch.ones(2))
    assert (weights[~valid] == 0).all()
    with torch.no_grad():
        obs, rewards, dones, _ = task.step(actor(obs))
    assert torch.isfinite(obs["teacher"]).all()


def test_phase_heads_output_the_layer_of_the_most_likely_phase():
    obs = random_obs(32, seed=5)
    actor = build("dq", "actor", obs, phase_heads=5)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
        outs, logits, alpha = actor.phase_outputs(obs)
        assert outs.shape == (32, 5, ACTIONS) and logits.shape == (32, 5) and alpha.shape == (32, 30)
        mean = actor(obs)
        pick = logits.argmax(1)
        assert len(set(pick.tolist())) > 1  # the check below compares different layers
        torch.testing.assert_close(mean, outs[torch.arange(32), pick])
        # one more output layer's width per phase, and the logits
        plain = build("dq", "actor", obs)
        last = [m for m in actor.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
        last_plain = [m for m in plain.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
        assert last.out_features == 5 * last_plain.out_features + 5
    with pytest.raises(RuntimeError, match="one output layer"):
        build("dq", "actor", obs).phase_outputs(obs)
    for bad in (1, -2):
        with pytest.raises(ValueError, match="phase_heads"):
            TeacherModelConfig(phase_heads=bad, distribution_cfg={"class_name": "GaussianDistribution"})
    with pytest.raises(ValueError, match="actor option"):
        TeacherModelConfig(phase_heads=5)


def test_output_scale_multiplies_the_heads_outputs():
    obs = random_obs(8, seed=6)
    factors = tuple(float(f) for f in torch.linspace(0.05, 0.6, ACTIONS))
    for extra in ({}, {"phase_heads": 3}):
        torch.manual_seed(0)
        plain = build("dq", "actor", obs, **extra)
        torch.manual_seed(0)
        scaled = build("dq", "actor", obs, output_scale=factors, **extra)
        with torch.no_grad():
            torch.testing.assert_close(scaled(obs), plain(obs) * torch.tensor(factors))
        assert torch.jit.script(scaled.as_jit())(obs["teacher"], obs["grasps"], obs["object_feature"]).shape == (8, 9)
    with pytest.raises(ValueError, match="factors"):
        build("dq", "actor", obs, output_scale=(1.0, 2.0))
    with pytest.raises(ValueError, match="positive"):
        TeacherModelConfig(output_scale=(0.0,))
