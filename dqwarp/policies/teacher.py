"""Loading a trained teacher (``python -m dqwarp.train --stage teacher``) as a benchmark policy.

A teacher checkpoint is rsl-rl's ``model_<it>.pt`` (``actor_state_dict`` among others) in a run folder whose
``config.json`` holds the runner config it was trained with (``"train"``: the actor's ``class_name`` and keyword
arguments, the observation groups) and its task (``"task"``: the LLP it was trained on). The policy is the actor's
deterministic output (its mean action), as rsl-rl's inference policy.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = [
    "ACTION_TASK_FIELDS",
    "TeacherPolicy",
    "action_task_fields",
    "load_run_model",
    "run_config",
    "teacher_run_config",
]


def run_config(checkpoint: str | Path, stage: str) -> dict:
    """The ``config.json`` of a ``stage`` (``"teacher"`` or ``"student"``) checkpoint's run folder.

    Raises:
        FileNotFoundError: if the checkpoint or the config is missing.
        ValueError: if the run is not a run of that stage.
    """
    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"{stage} checkpoint not found: {checkpoint}")
    path = checkpoint.parent / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: a {stage} checkpoint sits in its run folder, beside config.json")
    cfg = json.loads(path.read_text())
    if cfg.get("stage") != stage:
        raise ValueError(f"{path} is a {cfg.get('stage')!r} run, not a {stage} run")
    return cfg


def teacher_run_config(checkpoint: str | Path) -> dict:
    """The ``config.json`` of a teacher checkpoint's run folder (:func:`run_config` of stage ``teacher``)."""
    return run_config(checkpoint, "teacher")


ACTION_TASK_FIELDS = ("pos_clip", "rot_clip", "rot_frame", "vx_max", "yaw_max")
"""The task fields (:class:`~dqwarp.tasks.dqbench.BenchConfig`) that define what a high-level action does: a
trained policy is evaluated with its training run's values."""


def action_task_fields(checkpoint: str | Path, stage: str) -> dict:
    """The :data:`ACTION_TASK_FIELDS` a ``stage`` checkpoint's run was trained with (those its ``config.json``
    records; a field it lacks keeps the task's default)."""
    task = run_config(checkpoint, stage).get("task", {})
    return {k: task[k] for k in ACTION_TASK_FIELDS if k in task}


RUN_MODELS = {"teacher": ("actor", "actor_state_dict"), "student": ("student", "student_state_dict")}
"""Per stage: the model's key in the run's runner config (also its observation set) and in the checkpoint."""


def load_run_model(checkpoint: str | Path, obs, stage: str):
    """The policy model of a ``stage`` run's checkpoint (the teacher's PPO actor, or the distilled student), built
    from the run's ``config.json`` on ``obs`` (a TensorDict of the task's groups, which size it), in eval mode.

    Raises:
        FileNotFoundError, ValueError: as :func:`run_config`.
    """
    import torch
    from rsl_rl.utils import resolve_callable

    from dqwarp.kernels.dqbench import N_HL_ACTIONS

    key, state_key = RUN_MODELS[stage]
    cfg = run_config(checkpoint, stage)["train"]
    model_cfg = dict(cfg[key])
    cls = resolve_callable(model_cfg.pop("class_name"))
    model = cls(obs, cfg["obs_groups"], key, N_HL_ACTIONS, **model_cfg)
    model.load_state_dict(torch.load(checkpoint, map_location="cpu", weights_only=False)[state_key])
    return model.eval()


class TeacherPolicy:
    """A frozen teacher actor: ``policy(obs) -> actions (N, 9)`` from the benchmark task's observation groups.

    Args:
        checkpoint: the run's ``model_<it>.pt``.
        obs: observations of the task it will run on (the groups' widths size the model).
    """

    def __init__(self, checkpoint: str | Path, obs):
        self.actor = load_run_model(checkpoint, obs, "teacher")
        self.checkpoint = str(checkpoint)

    def __call__(self, obs):
        """Mean actions (N, 9) for the groups of ``obs`` (a TensorDict)."""
        import torch

        with torch.inference_mode():
            return self.actor(obs)

    def reset(self, mask) -> None:
        """No episode state (the benchmark's loop calls it with the dones, as for the scripted expert)."""

