"""``python -m dqwarp.train --stage teacher``: a smoke training through rsl-rl's runner on the benchmark task, and
its resume."""

import json

import pytest
import torch

from dqwarp import train
from dqwarp.tasks.dqbench import HL_REWARD_TERMS


def _refused(main, argv, pattern, capsys):
    """``main(argv)`` refuses: exit status 2 and one ``dqwarp.<cli>: error:`` line matching ``pattern``."""
    import re

    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err and re.search(pattern, err[-1]), (e.value.code, err)

def test_teacher_smoke_training_through_the_runner_and_resume(tmp_path, capsys):
    run = tmp_path / "teacher"
    cmd = ["--stage", "teacher", "--preset", "smoke", "--run-dir", str(run), "--no-progress"]
    first = [*cmd, "--iterations", "1", "--seed", "2", "--weight", "base_orn=0.1", "--ppo", "desired_kl=0.02",
             "--set", "rot_frame=goal", "--expert", "tube_phases=true", "--model", "grasp_frame=mixed",
             "--model", "phase_heads=5", "--model", "output_scale=task", "--dagger", "clip_aware=true",
             "--dagger", "epochs=2"]
    assert train.main(first) == 0
    out = capsys.readouterr().out
    assert (run / "config.json").is_file() and (run / "model_0.pt").is_file()
    assert list(run.glob("events.out.tfevents.*"))  # TensorBoard
    for name, _ in HL_REWARD_TERMS:  # every term reaches rsl-rl's log
        assert f"reward/{name}:" in out, name
    saved = json.loads((run / "config.json").read_text())
    assert saved["stage"] == "teacher" and saved["variant"] == "dq"
    assert saved["task"]["levels"] == [4] and saved["task"]["yaw_limit_deg"] == 70.0
    assert saved["train"]["actor"]["class_name"] == "dqwarp.models.teacher:GFMTeacher"
    assert saved["train"]["actor"]["distribution_cfg"]["init_std"] == train.TEACHER_INIT_STD
    # the rotation actions in the goal's frame: the expert turns in it; the models read the grasps as --model says
    assert saved["task"]["rot_frame"] == "goal"
    assert saved["train"]["actor"]["grasp_frame"] == saved["train"]["critic"]["grasp_frame"] == "mixed"
    expert = saved["warm_start"]["dagger"]["expert"]
    assert expert["rot_frame"] == "goal" and expert["tube_phases"] is True
    # the actor-only settings: output_scale=task is the task's action ranges
    actor, critic = saved["train"]["actor"], saved["train"]["critic"]
    assert actor["phase_heads"] == 5 and critic["phase_heads"] == 0 and critic["output_scale"] == []
    assert actor["output_scale"] == pytest.approx([0.05] * 3 + [0.1] * 3 + [1.0, 0.45, 0.6])
    assert saved["warm_start"]["dagger"]["clip_aware"] is True and saved["warm_start"]["dagger"]["epochs"] == 2
    ckpt = torch.load(run / "model_0.pt", weights_only=False)
    std = ckpt["actor_state_dict"]["distribution.log_std_param"].exp()
    # the DAgger warm start ran, and set the std per action dimension (the critic warm-up left it alone)
    dagger = json.loads((run / "dagger.json").read_text())
    assert saved["warm_start"]["policy"] == "scripted" and len(dagger["rounds"]) == 2
    assert dagger["rounds"][-1]["samples"] == 2 * 3 * train.TEACHER_PRESETS["smoke"]["num_envs"]
    torch.testing.assert_close(std, torch.tensor(dagger["std"]))
    assert "critic warm-up" in out
    clone = torch.load(run / "dagger.pt", weights_only=False)["actor_state_dict"]
    for key in clone:  # the actor's weights frozen (its normalisers' statistics go on updating)
        if "normalizer" not in key:
            torch.testing.assert_close(clone[key], ckpt["actor_state_dict"][key])
    # PPO from that clone in a new run: its actor copied in (frozen through the critic warm-up), the std given
    from_clone = [a if a != str(run) else str(tmp_path / "from_clone") for a in first if a != "--dagger"]
    from_clone = [a for a in from_clone if a not in ("clip_aware=true", "epochs=2")]
    # (and PPO with the DAgger term: DaggerPPO, whose loss rsl-rl logs after the warm-up)
    from_clone = [a if a != "1" else "2" for a in from_clone]  # --iterations 2: the warm-up, then PPO
    assert train.main([*from_clone, "--warm-start", str(run / "dagger.pt"), "--dagger", "std_fraction=0.05",
                       "--dagger", "ppo_epochs=1"]) == 0
    out = capsys.readouterr().out
    assert "warm start from the clone" in out and "Mean dagger loss:" in out
    assert (tmp_path / "from_clone" / "model_1.pt").is_file()
    tuned = torch.load(tmp_path / "from_clone" / "model_0.pt", weights_only=False)["actor_state_dict"]
    for key in clone:
        if "normalizer" not in key and "std" not in key:
            torch.testing.assert_close(clone[key], tuned[key])
    scale = torch.tensor(saved["train"]["actor"]["output_scale"])
    torch.testing.assert_close(tuned["distribution.log_std_param"].exp(), 0.05 * scale)
    algorithm = json.loads((tmp_path / "from_clone" / "config.json").read_text())["train"]["algorithm"]
    assert algorithm["class_name"] == "dqwarp.imitation:DaggerPPO" and algorithm["dagger"]["ppo_epochs"] == 1
    resumed = json.loads((tmp_path / "from_clone" / "config.json").read_text())["warm_start"]
    assert resumed["policy"] == "clone" and resumed["clone"] == str(run / "dagger.pt")
    assert len(resumed["clone_sha256"]) == 64
    assert (tmp_path / "from_clone" / "dagger.pt").read_bytes() == (run / "dagger.pt").read_bytes()
    # a clone of another model is refused with the reason
    other = [*cmd[:5], str(tmp_path / "other"), "--no-progress", "--iterations", "1",
             "--warm-start", str(run / "dagger.pt")]
    _refused(train.main, other, "not an actor of this run's model", capsys)
    assert not (tmp_path / "other").exists()  # nothing written
    _refused(train.main, cmd, "--resume", capsys)
    # a bare --resume continues with the run's own task config, weights, seed and PPO changes
    assert train.main([*cmd, "--resume"]) == 0  # to the smoke preset's 2 iterations
    out = capsys.readouterr().out
    assert "resumed from" in out and (run / "model_1.pt").is_file()
    assert f"next: python -m dqwarp.eval --policy teacher --checkpoint {run / 'model_1.pt'}" in out
    assert torch.load(run / "model_1.pt", weights_only=False)["iter"] == 1
    saved = json.loads((run / "config.json").read_text())
    assert dict(saved["task"]["reward_terms"])["base_orn"] == 0.1 and saved["task"]["seed"] == 2
    assert saved["task"]["num_envs"] == train.TEACHER_PRESETS["smoke"]["num_envs"]
    assert saved["train"]["algorithm"]["desired_kl"] == 0.02
    assert saved["task"]["rot_frame"] == "goal" and saved["warm_start"]["dagger"]["expert"]["tube_phases"] is True
    assert saved["train"]["actor"]["grasp_frame"] == "mixed" and saved["train"]["actor"]["phase_heads"] == 5
    assert saved["warm_start"]["dagger"]["clip_aware"] is True
    assert len(saved["commands"]) == 2


def test_teacher_stage_refuses_options_it_cannot_honour(tmp_path, capsys):
    base = ["--stage", "teacher", "--run-dir", str(tmp_path / "t"), "--no-progress"]
    _refused(train.main, [*base, "--workers", "2"], "--workers", capsys)
    _refused(train.main, [*base, "--variant", "nope"], "--variant", capsys)
    _refused(train.main, [*base, "--weight", "track_yaw=1"], "expected name=weight", capsys)  # an LLP term
    _refused(train.main, [*base, "--set", "levels=[7]"], "levels", capsys)
    _refused(train.main, [*base, "--expert", "nope=1"], "--expert", capsys)
    _refused(train.main, [*base, "--model", "nope=1"], "--model", capsys)
    _refused(train.main, [*base, "--dagger", "nope=1"], "--dagger", capsys)
    _refused(train.main, [*base, "--dagger", "lr_decay=2"], "--dagger", capsys)
    _refused(train.main, [*base, "--dagger", "expert=x"], "--expert KEY=VALUE", capsys)
    _refused(train.main, [*base, "--warm-start", str(tmp_path / "missing.pt")], "path of a clone", capsys)
    _refused(train.main, [*base, "--warm-start", "clone"], "path of a clone", capsys)  # the record, not a path
    _refused(train.main, [*base, "--model", "grasp_frame=world"], "grasp_frame", capsys)
    _refused(train.main, [*base, "--set", "rot_frame=quat"], "rot_frame", capsys)
