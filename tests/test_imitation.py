"""The DAgger warm start (dqwarp.imitation): its schedule, its labels, and that it fits an expert it can fit."""

import math

import pytest
import torch
from tensordict import TensorDict
from test_models_teacher import random_obs

from dqwarp.imitation import (
    DaggerConfig,
    DaggerPPO,
    action_errors,
    action_scale,
    applied_actions,
    dagger_warm_start,
    phase_class_weights,
    set_action_std,
)
from dqwarp.models.teacher import GFMTeacher, make_teacher_model_cfg, teacher_obs_groups
from dqwarp.tasks.dqbench import BenchConfig


def test_beta_schedule_starts_with_the_expert_and_ends_with_the_actor():
    cfg = DaggerConfig(rounds=4, beta_decay=0.5)
    assert [cfg.beta(r) for r in range(4)] == [1.0, 0.5, 0.25, 0.0]
    assert DaggerConfig(rounds=1).beta(0) == 1.0  # one round: behaviour cloning only
    for bad in ({"rounds": 0}, {"steps": 0}, {"beta_decay": 1.5}, {"std_fraction": 0.0}, {"learning_rate": -1.0},
                {"attention_weight": -0.1}, {"phase_weight": -1.0}, {"lr_decay": 0.0}, {"lr_decay": 1.5}):
        with pytest.raises(ValueError):
            DaggerConfig(**bad)


def test_labels_are_the_actions_as_the_task_applies_them():
    scale = action_scale(BenchConfig())
    assert scale.tolist() == pytest.approx([0.05] * 3 + [0.1] * 3 + [1.0, 0.45, 0.6])
    a = torch.tensor([[0.2, -0.01, -0.3, 0.05, 0.5, -0.5, -0.3, 1.0, -0.1], [0.0] * 6 + [0.7, -2.0, 2.0]])
    out = applied_actions(a, scale)
    assert out[0].tolist() == pytest.approx([0.05, -0.01, -0.05, 0.05, 0.1, -0.1, -1.0, 0.45, -0.1])
    assert out[1].tolist() == pytest.approx([0.0] * 6 + [1.0, -0.45, 0.6])


def test_clip_aware_errors_accept_any_output_beyond_a_clipped_label():
    scale = action_scale(BenchConfig())
    raw = torch.tensor([[0.2, -0.3, 0.01, 0.0, 0.0, 0.0, -0.2, 0.0, 0.0]])
    pred = torch.tensor([[0.5, -0.01, 0.03, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0]])
    plain = action_errors(pred, raw, scale, clip_aware=False) * scale
    aware = action_errors(pred, raw, scale, clip_aware=True) * scale
    assert plain[0, :3].tolist() == pytest.approx([0.45, 0.04, 0.02])
    # x: label +0.2 beyond the 0.05 clip, output 0.5 beyond it too: no error; y: label beyond -0.05, the output
    # -0.01 falls 0.04 short of the clip; z: inside the clip, the plain error
    assert aware[0, :3].tolist() == pytest.approx([0.0, 0.04, 0.02])
    assert aware[0, 6] == plain[0, 6] == 0.0  # the gripper against its applied -1


def test_phase_class_weights_make_every_phase_weigh_alike():
    phases = torch.tensor([0] * 6 + [1] * 3 + [3] * 1)
    w = phase_class_weights(phases, 4)
    assert w.tolist() == pytest.approx([10 / 24, 10 / 12, 0.0, 10 / 4])
    totals = torch.bincount(phases, minlength=4).float() * w
    assert totals[[0, 1, 3]].tolist() == pytest.approx([2.5] * 3)


class LinearExpertTask:
    """A stand-in task whose observations are random and whose expert is a fixed function of them, so that the
    actor can fit it: what DAgger is tested on here is the loop and the fit, not the physics (the real task runs in
    tests/test_train_teacher.py)."""

    def __init__(self, n: int = 16):
        self.num_envs, self.num_grasps, self.cfg = n, 30, BenchConfig(seed=3)
        self.t = 0
        self.last_episode = torch.zeros(n, 11)
        self.obs = random_obs(n, seed=0)

    def get_observations(self) -> TensorDict:
        return self.obs

    def step(self, actions):
        assert actions.shape == (self.num_envs, 9) and torch.isfinite(actions).all()
        self.t += 1
        fresh = random_obs(self.num_envs, seed=self.t)
        fresh["object_feature"] = self.obs["object_feature"]  # a world keeps its object
        self.obs = fresh
        dones = torch.zeros(self.num_envs, dtype=torch.bool)
        dones[self.t % self.num_envs] = True
        self.last_episode[dones, 0] = 1.0
        return self.obs, torch.zeros(self.num_envs), dones, {}


class Expert:
    def __init__(self):
        self.resets = 0

    def __call__(self, obs):
        t = obs["teacher"]
        a = torch.zeros(t.shape[0], 9)
        a[:, 0:3] = 0.04 * torch.tanh(t[:, 0:3])
        a[:, 6] = torch.where(t[:, 40] > 0, 1.0, -1.0)
        a[:, 7] = 0.3 * torch.tanh(t[:, 16])
        return a

    def reset(self, mask):
        self.resets += int(mask.sum())


def test_dagger_fits_an_expert_and_sets_the_std_per_dimension():
    torch.manual_seed(0)
    task, expert = LinearExpertTask(), Expert()
    groups = teacher_obs_groups("dq")
    cfg = make_teacher_model_cfg("actor", "dq")
    cfg.pop("class_name")
    actor = GFMTeacher(task.get_observations(), groups, "actor", 9, **cfg)
    dagger = DaggerConfig(rounds=3, steps=20, epochs=15, batch_size=64, std_fraction=0.25)
    scale = action_scale(task.cfg)
    test = random_obs(64, seed=999)  # observations the loop never visits
    test["object_feature"] = task.obs["object_feature"][torch.arange(64) % 16]

    def error():
        with torch.no_grad():
            return ((actor(test) - applied_actions(expert(test), scale)) / scale)[:, [0, 1, 2, 7]].pow(2).mean()

    before = error()
    summary = dagger_warm_start(task, actor, dagger, expert=expert, progress=False, log=lambda _: None)
    rounds = summary["rounds"]
    assert [r["beta"] for r in rounds] == [1.0, 0.5, 0.0]
    assert [r["samples"] for r in rounds] == [320, 640, 960]  # aggregated
    assert expert.resets == 60 and sum(r["episodes"] for r in rounds) == 60
    assert int(actor.input.state_normalizer.count) == 960  # the normalisers saw every round's data
    expected = 0.25 * action_scale(task.cfg)
    torch.testing.assert_close(actor.distribution.log_std_param.exp(), expected)
    assert summary["std"] == pytest.approx(expected.tolist())
    # the fitted actor follows the expert on observations it has not seen
    assert error() < 0.3 * before, (float(error()), float(before))
    with torch.no_grad():
        grip_ok = (actor(test)[:, 6] < 0) == (expert(test)[:, 6] < 0)
    assert grip_ok.float().mean() > 0.75 and math.isfinite(summary["final_success_rate"])


def test_set_action_std_for_both_parameterisations():
    obs = random_obs(4)
    for std_type in ("log", "scalar"):
        cfg = make_teacher_model_cfg("actor", "dq")
        cfg.pop("class_name")
        cfg["distribution_cfg"] = {**cfg["distribution_cfg"], "std_type": std_type}
        actor = GFMTeacher(obs, teacher_obs_groups("dq"), "actor", 9, **cfg)
        std = torch.linspace(0.01, 0.5, 9)
        set_action_std(actor, std)
        actor(obs, stochastic_output=True)
        torch.testing.assert_close(actor.output_std[0], std)


class AimingExpert(Expert):
    """Aims at the valid grasp placed highest (position z), a function of the candidates alone."""

    def __call__(self, obs):
        g = obs["grasps"].view(obs["grasps"].shape[0], 30, 11)
        z = torch.where(g[..., 9] > 0.5, g[..., 2], torch.full_like(g[..., 2], -1e9))
        self.target_grasp = z.argmax(1)
        self.target_grasp[::4] = -1  # some steps aim at no grasp
        return super().__call__(obs)


@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_dagger_attention_target_moves_the_gfm_onto_the_experts_grasp(weight):
    torch.manual_seed(0)
    task, expert = LinearExpertTask(), AimingExpert()
    cfg = make_teacher_model_cfg("actor", "dq")
    cfg.pop("class_name")
    actor = GFMTeacher(task.get_observations(), teacher_obs_groups("dq"), "actor", 9, **cfg)
    dagger = DaggerConfig(rounds=2, steps=40, epochs=20, batch_size=64, attention_weight=weight)
    summary = dagger_warm_start(task, actor, dagger, expert=expert, progress=False, log=lambda _: None)
    test = random_obs(256, seed=999)
    test["object_feature"] = task.obs["object_feature"][torch.arange(256) % 16]
    expert(test)
    aimed = expert.target_grasp >= 0
    with torch.no_grad():
        hit = (actor.attention_weights(test).argmax(1) == expert.target_grasp)[aimed].float().mean()
    last = summary["rounds"][-1]
    if weight == 0.0:
        assert math.isnan(last["attention_match"]) and hit < 0.4, float(hit)
    else:
        assert last["attention_match"] > 0.6 and hit > 0.6, (last["attention_match"], float(hit))


def test_dagger_without_gfm_ignores_the_attention_target():
    task, expert = LinearExpertTask(), AimingExpert()
    cfg = make_teacher_model_cfg("actor", "no_gfm")
    cfg.pop("class_name")
    actor = GFMTeacher(task.get_observations(), teacher_obs_groups("no_gfm"), "actor", 9, **cfg)
    summary = dagger_warm_start(
        task, actor, DaggerConfig(rounds=1, steps=4), expert=expert, progress=False, log=lambda _: None
    )
    assert math.isnan(summary["rounds"][0]["attention_ce"])


class PhasedExpert(Expert):
    """Two phases told apart by an observation column, with opposite EE steps: one output layer must average them
    where the column is near its threshold, the phase heads need not."""

    def __call__(self, obs):
        t = obs["teacher"]
        self.phase = (t[:, 50] > 0).long()
        a = torch.zeros(t.shape[0], 9)
        a[:, 0] = torch.where(self.phase == 1, 0.04, -0.04)
        a[:, 6] = torch.where(self.phase == 1, -1.0, 1.0)
        return a


@pytest.mark.parametrize("balance", [False, True])
def test_dagger_fits_phase_heads_to_the_experts_phases(balance):
    torch.manual_seed(0)
    task, expert = LinearExpertTask(), PhasedExpert()
    cfg = make_teacher_model_cfg("actor", "dq", phase_heads=2)
    cfg.pop("class_name")
    actor = GFMTeacher(task.get_observations(), teacher_obs_groups("dq"), "actor", 9, **cfg)
    dagger = DaggerConfig(rounds=2, steps=40, epochs=20, batch_size=64, phase_balance=balance)
    summary = dagger_warm_start(task, actor, dagger, expert=expert, progress=False, log=lambda _: None)
    assert summary["rounds"][-1]["phase_accuracy"] > 0.9
    test = random_obs(256, seed=999)
    test["object_feature"] = task.obs["object_feature"][torch.arange(256) % 16]
    label = expert(test)
    with torch.no_grad():
        _, logits, _ = actor.phase_outputs(test)
        pred = actor(test)
    assert (logits.argmax(1) == expert.phase).float().mean() > 0.85
    # the EE step's sign follows the phase on unseen observations
    assert ((pred[:, 0] > 0) == (label[:, 0] > 0)).float().mean() > 0.85


def test_dagger_ppo_keeps_fitting_the_expert_on_the_states_ppo_visits():
    """PPO at a negligible rate with the DAgger term: the actor's error to the expert falls over PPO iterations;
    the labels stored are the expert's on the visited states."""
    from dataclasses import asdict

    from rsl_rl.storage import RolloutStorage

    torch.manual_seed(0)
    task, expert = LinearExpertTask(), Expert()
    obs = task.get_observations()
    groups = {"actor": teacher_obs_groups("dq")["actor"], "critic": teacher_obs_groups("dq")["critic"]}
    models = []
    for name, dim in (("actor", 9), ("critic", 1)):
        cfg = make_teacher_model_cfg(name, "dq")
        cfg.pop("class_name")
        if name == "actor":
            cfg["distribution_cfg"] = {**cfg["distribution_cfg"], "init_std": 0.01}
        models.append(GFMTeacher(obs, groups, name, dim, **cfg))
    steps = 8
    storage = RolloutStorage("rl", task.num_envs, steps, obs, [9], "cpu")
    dagger = DaggerConfig(ppo_epochs=4, ppo_mini_batches=2, ppo_learning_rate=1e-3)
    alg = DaggerPPO(*models, storage, dagger=asdict(dagger), learning_rate=1e-9, schedule="fixed")
    alg.attach(task, steps, expert=expert)
    scale = action_scale(task.cfg)
    test = random_obs(64, seed=999)
    test["object_feature"] = task.obs["object_feature"][torch.arange(64) % 16]

    def error():
        with torch.no_grad():
            return ((models[0](test) - applied_actions(expert(test), scale)) / scale)[:, [0, 1, 2, 7]].pow(2).mean()

    before = error()
    for _ in range(6):
        seen = []
        for _ in range(steps):
            with torch.inference_mode():
                seen.append(expert(obs))
                actions = alg.act(obs)
                obs, rewards, dones, extras = task.step(actions)
                alg.process_env_step(obs, rewards, dones, extras)
        torch.testing.assert_close(alg.labels, torch.stack(seen))
        alg.compute_returns(obs)
        losses = alg.update()
    assert math.isfinite(losses["dagger"]) and expert.resets == 6 * steps
    assert error() < 0.5 * before, (float(error()), float(before))
    # the fit's optimiser goes with the checkpoint
    state = alg.save()
    assert "dagger_optimizer_state_dict" in state
    alg.load(state, None, strict=True)
