"""``python -m dqwarp.eval --policy teacher --checkpoint PATH``: a teacher checkpoint as the benchmark's policy."""

import hashlib
import json

import pytest
import torch
from tensordict import TensorDict

from dqwarp.kernels import dqbench as kb
from dqwarp.models.teacher import GFMTeacher
from dqwarp.policies.teacher import TeacherPolicy
from dqwarp.train import TEACHER_PRESETS, teacher_run_cfg


def _refused(main, argv, pattern, capsys):
    """``main(argv)`` refuses: exit status 2 and one ``dqwarp.<cli>: error:`` line matching ``pattern``."""
    import re

    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err and re.search(pattern, err[-1]), (e.value.code, err)

def _obs(n: int) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    state = torch.randn(n, kb.TEACHER_DIM, generator=g)
    grasps = torch.randn(n, 30, kb.GRASP_FEATURES, generator=g)
    grasps[..., 9] = 1.0
    groups = {"teacher": state, "grasps": grasps.view(n, -1), "object_feature": torch.rand(n, 1024, generator=g)}
    return TensorDict(groups, batch_size=[n])


@pytest.fixture()
def teacher_run(tmp_path):
    """A run folder as ``--stage teacher`` writes it, with an untrained actor (random weights, seed 0)."""
    torch.manual_seed(0)
    cfg = teacher_run_cfg("dq", TEACHER_PRESETS["smoke"])
    kwargs = {k: v for k, v in cfg["actor"].items() if k != "class_name"}
    actor = GFMTeacher(_obs(4), cfg["obs_groups"], "actor", kb.N_HL_ACTIONS, **kwargs)
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"actor_state_dict": actor.state_dict(), "iter": 0}, run / "model_0.pt")
    config = {"stage": "teacher", "train": cfg, "task": {"llp_checkpoint": None}}
    (run / "config.json").write_text(json.dumps(config))
    return run / "model_0.pt", actor


def test_teacher_policy_gives_the_actors_mean_action(teacher_run):
    ckpt, actor = teacher_run
    obs = _obs(5)
    policy = TeacherPolicy(ckpt, obs)
    with torch.no_grad():
        torch.testing.assert_close(policy(obs), actor(obs))
    assert not torch.equal(policy(obs), policy(_obs(5)[torch.tensor([1, 0, 2, 3, 4])]))  # it reads the observations


def test_teacher_policy_refuses_a_run_of_another_stage(teacher_run):
    ckpt, _ = teacher_run
    (ckpt.parent / "config.json").write_text(json.dumps({"stage": "llp"}))
    with pytest.raises(ValueError, match="not a teacher run"):
        TeacherPolicy(ckpt, _obs(1))


def test_bench_eval_of_a_teacher_writes_the_results_files(teacher_run, tmp_path, capsys):
    from dqwarp.eval import main

    ckpt, _ = teacher_run
    out = tmp_path / "out"
    args = ["--policy", "teacher", "--checkpoint", str(ckpt), "--levels", "1", "--objects", "055_baseball"]
    args += ["--episodes-per-object", "1", "--seeds", "0", "--num-envs", "1", "--task", "max_steps=6"]
    assert main([*args, "--out", str(out), "--no-progress"]) == 0
    for name in ("results.json", "results.md", "results.csv", "episodes.csv"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "results.json").read_text())
    meta = rep["meta"]
    assert meta["policy"] == "teacher" and meta["policy_checkpoint"] == str(ckpt)
    assert meta["policy_checkpoint_sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    (ep,) = rep["episodes"]
    assert ep["object"] == "055_baseball" and ep["level"] == 1 and 1 <= ep["steps"] <= 6
    fresh = str(tmp_path / "fresh")  # an empty --out: the refusals below are about the policy's options
    _refused(main, ["--policy", "teacher", "--levels", "1", "--out", fresh], "needs --checkpoint", capsys)
    _refused(main, [*args, "--expert", "lead_s=0.1", "--out", fresh], "does not apply to --policy teacher", capsys)
