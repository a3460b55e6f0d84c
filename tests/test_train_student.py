"""The student stage: the teacher-driven warm-up hands over at its step, and a smoke distillation through rsl-rl's
DistillationRunner on the rendered benchmark task, with its resume."""

import json

import pytest
import torch
from tensordict import TensorDict

from dqwarp import train
from dqwarp.distill import STUDENT_PRESETS, WarmupDistillation, student_train_cfg


class _Const(torch.nn.Module):
    """A stand-in model whose action is a constant, so that who drives is visible in the returned action."""

    def __init__(self, value: float):
        super().__init__()
        self.value = value
        self.weight = torch.nn.Parameter(torch.zeros(1))

    def forward(self, obs, stochastic_output: bool = False, **_):
        return torch.full((obs.batch_size[0], 9), self.value) + 0.0 * self.weight

    def reset(self, *_, **__):
        pass


class _Storage:
    num_transitions_per_env = 4


def test_warmup_hands_over_from_teacher_to_student_at_its_step():
    alg = WarmupDistillation(_Const(1.0), _Const(-1.0), _Storage(), gradient_length=4, warmup_steps=3)
    obs = TensorDict({"x": torch.zeros(2, 1)}, batch_size=[2])
    driven = []
    for _ in range(5):
        driven.append(float(alg.act(obs)[0, 0]))
        assert torch.equal(alg.transition.actions, torch.full((2, 9), 1.0))  # the student's output is stored
        assert torch.equal(alg.transition.privileged_actions, torch.full((2, 9), -1.0))
        alg.transition.clear()
    assert driven == [-1.0, -1.0, -1.0, 1.0, 1.0]
    saved = alg.save()
    assert saved["act_steps"] == 5
    other = WarmupDistillation(_Const(1.0), _Const(-1.0), _Storage(), gradient_length=4, warmup_steps=3)
    other.load(saved, None, strict=True)
    assert other.act_steps == 5 and not other.teacher_drives
    with pytest.raises(ValueError, match="warmup_steps"):
        WarmupDistillation(_Const(1.0), _Const(-1.0), _Storage(), gradient_length=4, warmup_steps=-1)


def test_mixture_hands_over_gradually():
    """With ``mix_steps`` the teacher's share falls linearly after the warm-up, each world drawn on its own."""
    torch.manual_seed(0)
    alg = WarmupDistillation(_Const(1.0), _Const(-1.0), _Storage(), gradient_length=4, warmup_steps=2, mix_steps=4)
    obs = TensorDict({"x": torch.zeros(4000, 1)}, batch_size=[4000])
    shares, teacher = [], []
    for _ in range(8):
        shares.append(alg.teacher_share)
        teacher.append(float((alg.act(obs)[:, 0] < 0).float().mean()))
        alg.transition.clear()
    assert shares == [1.0, 1.0, 1.0, 0.75, 0.5, 0.25, 0.0, 0.0]
    assert teacher[:3] == [1.0, 1.0, 1.0] and teacher[6:] == [0.0, 0.0]
    assert teacher[3:6] == pytest.approx([0.75, 0.5, 0.25], abs=0.03)
    with pytest.raises(ValueError, match="mix_steps"):
        WarmupDistillation(_Const(1.0), _Const(-1.0), _Storage(), gradient_length=4, mix_steps=-1)


def test_range_loss_against_numpy():
    """With ``action_scale`` the loss is the mean squared error in units of each range, against the teacher's action
    as the task applies it (clipped, the gripper's sign), an output beyond a clip the teacher's action exceeds
    counting as right."""
    import numpy as np

    scale = np.array([0.05, 0.05, 0.05, 0.1, 0.1, 0.1, 1.0, 0.45, 0.6])
    rng = np.random.default_rng(0)
    pred = rng.normal(0.0, 1.5, (64, 9)) * scale
    label = rng.normal(0.0, 1.5, (64, 9)) * scale
    err = (pred - np.clip(label, -scale, scale)) / scale
    beyond = np.abs(label) >= scale
    short = np.where(label > 0, np.maximum(scale - pred, 0.0), np.maximum(pred + scale, 0.0)) / scale
    err = np.where(beyond, short, err)
    err[:, 6] = pred[:, 6] - np.where(label[:, 6] < 0, -1.0, 1.0)
    alg = WarmupDistillation(_Const(1.0), _Const(-1.0), _Storage(), gradient_length=4, action_scale=scale.tolist())
    got = alg.loss_fn(torch.tensor(pred, dtype=torch.float32), torch.tensor(label, dtype=torch.float32))
    assert got.item() == pytest.approx(float((err**2).mean()), rel=1e-5)
    assert 0 < beyond[:, [0, 1, 2, 3, 4, 5, 7, 8]].mean() < 1  # both sides of the clips are exercised
    # (T, B, 9) batches as a recurrent student gives them
    got3 = alg.loss_fn(torch.tensor(pred, dtype=torch.float32).view(4, 16, 9),
                       torch.tensor(label, dtype=torch.float32).view(4, 16, 9))
    assert got3.item() == pytest.approx(got.item(), rel=1e-6)
    for bad in (scale[:8].tolist(), [0.0, *scale[1:]]):
        with pytest.raises(ValueError, match="action_scale"):
            WarmupDistillation(_Const(1.0), _Const(-1.0), _Storage(), gradient_length=4, action_scale=bad)


def test_distill_overrides():
    from dqwarp.distill import distill_overrides

    algorithm, preset, model = distill_overrides(["learning_rate=3e-4", "gradient_length=1", "mix_iterations=0",
                                                  "aux_weight=0.5", "obs_normalization=true", "use_own_actions=0"])
    assert algorithm == {"learning_rate": 3e-4, "gradient_length": 1, "aux_weight": 0.5}
    assert preset == {"mix_iterations": 0}
    assert model == {"obs_normalization": True, "use_own_actions": False}
    algorithm, _, model = distill_overrides(["replay_samples=38400", "replay_ratio=2", "replay_batch_size=64"])
    assert algorithm == {"replay_samples": 38400, "replay_ratio": 2.0, "replay_batch_size": 64}
    assert model == {}
    algorithm, preset, _ = distill_overrides(["encoder_iterations=20", "feature_replay_samples=230400"])
    assert algorithm == {"feature_replay_samples": 230400} and preset == {"encoder_iterations": 20}
    teacher = {"obs_groups": {"actor": ["teacher"]}, "actor": {"class_name": "x"}}
    with pytest.raises(ValueError, match="needs the replay"):  # the features live in the replay
        student_train_cfg("dsm", teacher, {**STUDENT_PRESETS["cpu"], **preset}, algorithm)
    steps = student_train_cfg("dsm", teacher, {**STUDENT_PRESETS["cpu"], **preset},
                              {**algorithm, "replay_samples": 768})["algorithm"]
    assert steps["encoder_steps"] == 20 * 24 and steps["feature_replay_samples"] == 230400
    for bad in ("encoder_iterations=0", "feature_replay_samples=-1",
                "learning_rate=0", "gradient_length=1.5", "gradient_length=0", "mix_iterations=-1", "lr=1",
                "learning_rate", "warmup_iterations=x", "aux_weight=-1", "replay_samples=-1", "replay_ratio=0",
                "replay_batch_size=0", "obs_normalization=yes", "use_own_actions=2"):
        with pytest.raises(ValueError, match="--distill"):
            distill_overrides([bad])


def test_phase_weight_gives_the_student_the_teachers_phase_heads():
    teacher = {"obs_groups": {"actor": ["teacher"]}, "actor": {"class_name": "x", "phase_heads": 5}}
    algorithm = {"phase_weight": 0.5, "replay_samples": 768}
    cfg = student_train_cfg("dsm", teacher, STUDENT_PRESETS["cpu"], algorithm)
    assert cfg["student"]["phase_heads"] == 5 and cfg["algorithm"]["phase_weight"] == 0.5
    assert "phase_heads" not in student_train_cfg("dsm", teacher, STUDENT_PRESETS["cpu"])["student"]
    with pytest.raises(ValueError, match="replay"):
        student_train_cfg("dsm", teacher, STUDENT_PRESETS["cpu"], {"phase_weight": 0.5})
    with pytest.raises(ValueError, match="phase_heads"):
        student_train_cfg("dsm", {**teacher, "actor": {"class_name": "x"}}, STUDENT_PRESETS["cpu"], algorithm)


def test_teacher_head_takes_the_teachers_actor_config():
    teacher = {"obs_groups": {"actor": ["teacher"]}, "actor": {"class_name": "x", "phase_heads": 5}}
    algorithm = {"phase_weight": 0.5, "replay_samples": 768, "latent_weight": 1.0}
    cfg = student_train_cfg("dsm", teacher, STUDENT_PRESETS["cpu"], algorithm, model={"teacher_head": True})
    # the teacher's own phase heads and head, the DSM's residual MLP off
    assert cfg["student"]["teacher_head"] == teacher["actor"] and cfg["student"]["residual_dims"] == []
    assert "phase_heads" not in cfg["student"] and cfg["algorithm"]["latent_weight"] == 1.0
    gru = student_train_cfg("cnn_gru", teacher, STUDENT_PRESETS["cpu"], model={"teacher_head": True})["student"]
    assert gru["teacher_head"] == teacher["actor"] and "residual_dims" not in gru
    off = student_train_cfg("dsm", teacher, STUDENT_PRESETS["cpu"], model={"teacher_head": False})["student"]
    assert "teacher_head" not in off and "residual_dims" not in off
    for model, alg in (({}, {"latent_weight": 1.0, "replay_samples": 768}),
                       ({"teacher_head": True}, {"latent_weight": 1.0})):
        with pytest.raises(ValueError, match="latent_weight"):
            student_train_cfg("dsm", teacher, STUDENT_PRESETS["cpu"], alg, model=model)


def test_student_cfg_copies_the_teacher_actor():
    teacher = {"obs_groups": {"actor": ["teacher", "object_feature"]}, "actor": {"class_name": "x", "a": 1}}
    cfg = student_train_cfg("cnn_gru", teacher, STUDENT_PRESETS["cpu"])
    assert cfg["teacher"] == teacher["actor"] and cfg["obs_groups"]["teacher"] == ["teacher", "object_feature"]
    assert cfg["obs_groups"]["student"] == ["proprio", "images"]
    assert cfg["student"]["class_name"] == "dqwarp.models.cnn_gru:CNNGRUStudent"
    assert cfg["algorithm"]["warmup_steps"] == 15 * 24 and cfg["algorithm"]["gradient_length"] == 6
    assert cfg["algorithm"]["mix_steps"] == 135 * 24 and cfg["algorithm"]["encoder_steps"] == 0
    smoke = student_train_cfg("dsm", teacher, STUDENT_PRESETS["smoke"])  # 4 steps per rollout
    assert smoke["algorithm"]["gradient_length"] == 4
    with pytest.raises(ValueError, match="student"):
        student_train_cfg("vit", teacher, STUDENT_PRESETS["cpu"])
    assert "output_scale" not in cfg["student"] and "action_scale" not in cfg["algorithm"]
    with pytest.raises(ValueError, match="divide"):
        student_train_cfg("dsm", teacher, STUDENT_PRESETS["cpu"], {"gradient_length": 5})
    aux = student_train_cfg("dsm", teacher, STUDENT_PRESETS["cpu"], {"aux_weight": 1.0})
    assert aux["student"]["aux_group"] == "teacher" and aux["student"]["aux_columns"] == [0, 3]
    keypoints = student_train_cfg("dsm_keypoints", teacher, STUDENT_PRESETS["cpu"])
    assert keypoints["student"]["class_name"] == "dqwarp.models.dsm:DSMStudent"
    assert keypoints["student"]["frame_encoder"] == "keypoints" and "frame_encoder" not in cfg["student"]
    ranged = student_train_cfg("dsm", teacher, STUDENT_PRESETS["cpu"], action_scale=[0.1] * 9)
    assert ranged["student"]["output_scale"] == ranged["algorithm"]["action_scale"] == [0.1] * 9


def test_student_smoke_distillation_through_the_runner_and_resume(tmp_path, capsys):
    teacher_run = tmp_path / "teacher"
    base = ["--preset", "smoke", "--no-progress"]
    teacher_argv = ["--stage", "teacher", "--run-dir", str(teacher_run), "--iterations", "1", "--warm-start", "none"]
    assert train.main([*teacher_argv, *base]) == 0
    teacher = teacher_run / "model_0.pt"
    # without the warm start PPO starts at once, from the scalar initial std
    assert not (teacher_run / "dagger.json").exists()
    assert json.loads((teacher_run / "config.json").read_text())["warm_start"]["policy"] == "none"
    std = torch.load(teacher, weights_only=False)["actor_state_dict"]["distribution.log_std_param"].exp()
    assert (std - train.TEACHER_INIT_STD).abs().max() < 0.05  # one PPO update away
    run = tmp_path / "student"
    cmd = ["--stage", "student", "--run-dir", str(run), *base]
    assert train.main([*cmd, "--teacher", str(teacher), "--iterations", "1", "--distill", "gradient_length=2",
                       "--distill", "aux_weight=1", "--distill", "obs_normalization=true",
                       "--distill", "use_own_actions=false"]) == 0
    out = capsys.readouterr().out
    assert "Mean behavior loss" in out and (run / "model_0.pt").is_file()
    saved = json.loads((run / "config.json").read_text())
    assert saved["stage"] == "student" and saved["student"] == "dsm" and saved["task"]["render"] is True
    assert saved["teacher_checkpoint"] == str(teacher.resolve())
    assert saved["task"]["levels"] == [4]  # the teacher's task
    assert saved["student_loss"] == "range"  # the default: the loss in the action ranges, outputs scaled to them
    assert saved["train"]["algorithm"]["gradient_length"] == 2 and saved["train"]["algorithm"]["aux_weight"] == 1
    assert saved["train"]["student"]["aux_group"] == "teacher"
    assert saved["train"]["student"]["obs_normalization"] is True
    assert saved["train"]["student"]["use_own_actions"] is False
    assert saved["train"]["student"]["output_scale"] == saved["train"]["algorithm"]["action_scale"]
    assert saved["train"]["algorithm"]["action_scale"][:3] == [saved["task"]["pos_clip"]] * 3
    ckpt = torch.load(run / "model_0.pt", weights_only=False)
    warm = STUDENT_PRESETS["smoke"]["warmup_iterations"] * STUDENT_PRESETS["smoke"]["num_steps_per_env"]
    assert ckpt["act_steps"] == warm  # iteration 0 was the teacher-driven warm-up
    actor = torch.load(teacher, weights_only=False)["actor_state_dict"]
    torch.testing.assert_close(ckpt["teacher_state_dict"]["mlp.0.weight"], actor["mlp.0.weight"])
    for flags in (["--student-loss", "raw"], ["--distill", "learning_rate=1e-3"]):  # a resume keeps the run's
        with pytest.raises(SystemExit) as e:
            train.main([*cmd, "--resume", *flags])
        assert e.value.code == 2
    # a bare --resume continues the student (the teacher from the checkpoint), to the preset's 2 iterations
    assert train.main([*cmd, "--resume"]) == 0
    out = capsys.readouterr().out
    assert "resumed from" in out and (run / "model_1.pt").is_file()
    first = ckpt
    ckpt = torch.load(run / "model_1.pt", weights_only=False)
    assert ckpt["act_steps"] == 2 * STUDENT_PRESETS["smoke"]["num_steps_per_env"]
    resumed = json.loads((run / "config.json").read_text())["train"]
    assert resumed["algorithm"]["gradient_length"] == 2
    assert resumed["student"]["obs_normalization"] is True and resumed["student"]["use_own_actions"] is False
    assert ckpt["student_state_dict"]["obs_normalizer._mean"].shape[-1] == 55  # the kept state columns
    moved = [k for k, v in ckpt["student_state_dict"].items() if not torch.equal(v, first["student_state_dict"][k])]
    assert any(k.startswith("mlp.") for k in moved)  # the iteration took an optimizer step
    # the student as a benchmark policy: the cameras rendered in the loop, the same results files
    from dqwarp import eval as dq_eval

    out = tmp_path / "bench"
    argv = ["--policy", "student", "--checkpoint", str(run / "model_1.pt"), "--levels", "1", "--objects",
            "003_cracker_box", "--episodes-per-object", "1", "--num-envs", "1", "--task", "max_steps=6", "--out",
            str(out), "--no-progress"]
    assert dq_eval.main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["meta"]["policy"] == "student" and results["episode_count"] == 1
    assert results["episodes"][0]["steps"] <= 6
    # what the student reads (tools/probe_student.py): its errors with and without the images, its auxiliary head
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import probe_student

    probe_json = tmp_path / "probe.json"
    assert probe_student.main([str(run / "model_1.pt"), "--steps", "2", "--num-envs", "2", "--json",
                               str(probe_json)]) == 0
    probe = json.loads(probe_json.read_text())
    assert set(probe["errors"]) == set(probe["errors_zeroed"]) == set(probe_student.ACTION_NAMES)
    assert all(v >= 0.0 for v in probe["errors"].values()) and probe["errors"] != probe["errors_zeroed"]
    assert set(probe["errors_copy"]) == set(probe_student.ACTION_NAMES)  # the second step's, against the first's
    # the loss is the mean of the squared errors, so at least the square of their mean
    mean_abs = sum(probe["errors"].values()) / len(probe["errors"])
    assert probe["loss"]["errors"] >= mean_abs**2 - 1e-9 and probe["loss"]["errors_copy"] >= 0.0
    assert abs(sum(probe["aux"][k]["share"] for k in probe_student.VIEWS) - 1.0) < 1e-6
    assert abs(sum(b["share"] for b in probe["aux"]["by_distance"]) - 1.0) < 1e-6
    with pytest.raises(SystemExit) as e:  # a teacher's checkpoint is not a student's
        probe_student.main([str(teacher), "--steps", "1"])
    assert e.value.code == 2
    # both checkpoints export to TorchScript and ONNX with the module's actions on recorded observations
    from dqwarp import export_policy

    for stage, ckpt_path in (("teacher", teacher), ("student", run / "model_1.pt")):
        out_dir = tmp_path / f"export_{stage}"
        argv = ["--stage", stage, "--checkpoint", str(ckpt_path), "--out", str(out_dir), "--record-steps", "2",
                "--num-envs", "2"]
        assert export_policy.main(argv) == 0, stage
        report = json.loads((out_dir / "export.json").read_text())
        assert report["check"]["passed"] and max(report["check"]["max_abs_diff"].values()) < 1e-5
        assert (out_dir / "policy.pt").is_file() and (out_dir / "policy.onnx").is_file()
    names = [i["name"] for i in report["inputs"]]
    assert names == ["proprio", "images"] and report["inputs"][1]["shape"] == [12, 54, 96]
    with pytest.raises(SystemExit) as e:  # a student checkpoint is not a teacher's
        export_policy.main(["--stage", "teacher", "--checkpoint", str(run / "model_1.pt"), "--out", str(tmp_path)])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        train.main(["--stage", "student", "--run-dir", str(tmp_path / "s2"), *base])  # no --teacher
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        train.main(["--stage", "student", "--run-dir", str(tmp_path / "s3"), "--teacher", str(teacher), "--ppo",
                    "desired_kl=0.1", *base])
    assert e.value.code == 2


def test_a_dagger_clone_is_a_teacher_to_distil(tmp_path):
    """The committed teacher is a DAgger clone (``dagger.pt``: the actor's weights and the DAgger summary, not a
    PPO checkpoint with the runner's ``infos``); the student stage loads it as its teacher."""
    from dqwarp.b1z1_constants import REPO_DIR

    teacher = REPO_DIR.joinpath(*train.COMMITTED_TEACHER)
    run = tmp_path / "student"
    argv = ["--stage", "student", "--teacher", str(teacher), "--preset", "smoke", "--run-dir", str(run),
            "--iterations", "1", "--no-progress"]
    assert train.main(argv) == 0
    ckpt = torch.load(run / "model_0.pt", weights_only=False)
    clone = torch.load(teacher, weights_only=False)["actor_state_dict"]
    for key, value in clone.items():
        torch.testing.assert_close(ckpt["teacher_state_dict"][key], value)


def test_a_copy_of_the_teacher_distils_through_the_runner(tmp_path, monkeypatch):
    """``tools/distill_teacher_copy.py``: the student is a fresh GFM teacher network on the teacher's groups; the
    phase fit and the replay run through the real runner, and its weights are not the teacher's."""
    import sys

    import dqwarp.distill as distill
    from dqwarp.b1z1_constants import REPO_DIR

    monkeypatch.syspath_prepend(str(REPO_DIR / "tools"))
    import distill_teacher_copy as tool

    monkeypatch.setattr(distill, "student_train_cfg", tool._copy_cfg(distill.student_train_cfg))
    run = tmp_path / "copy"
    argv = ["--stage", "student", "--teacher", str(REPO_DIR.joinpath(*train.COMMITTED_TEACHER)), "--preset", "smoke",
            "--run-dir", str(run), "--no-progress", "--distill", "replay_samples=16", "--distill", "phase_weight=0.5"]
    assert train.main(argv) == 0 and "distill_teacher_copy" in sys.modules
    cfg = json.loads((run / "config.json").read_text())["train"]
    assert cfg["student"]["class_name"] == "distill_teacher_copy:TeacherCopyStudent"
    assert cfg["obs_groups"]["student"] == cfg["obs_groups"]["teacher"]
    ckpt = torch.load(run / "model_1.pt", weights_only=False)
    student, teacher = ckpt["student_state_dict"], ckpt["teacher_state_dict"]
    net = {k for k in teacher if not k.startswith("distribution.")}  # the std differs: the students' is fixed
    assert net <= set(student) and any(not torch.equal(student[k], teacher[k]) for k in net)


def test_the_main_job_runs_every_stage_and_prints_its_table(tmp_path, capsys):
    """``python -m dqwarp.train --device cpu``: LLP, teacher and student at smoke scale into one folder (rsl-rl's
    per-iteration log in ``<stage>.log``), then the oracle and the committed teacher on a small benchmark, a table,
    one screen, no warnings."""
    root = tmp_path / "main"
    assert train.main(["--device", "cpu", "--run-dir", str(root), "--no-progress"]) == 0
    out = capsys.readouterr()
    lines = out.out.strip().splitlines()
    assert len(lines) <= 40 and "arning" not in out.out + out.err, out.out
    for stage in ("llp", "teacher", "student"):
        assert (root / f"{stage}.log").is_file() and list((root / stage).glob("model_*.pt"))
        assert f"| trained {stage} (smoke) |" in out.out
    assert "Learning iteration" in (root / "teacher.log").read_text()  # rsl-rl's log went to the file
    results = json.loads((root / "bench" / "scripted" / "results.json").read_text())
    assert results["episode_count"] == len(train.MAIN_JOB_BENCH["objects"])
    assert any(line.startswith("| scripted oracle | - | ") for line in lines)
    assert lines[-1].startswith("[dqwarp.train] main job done")
