"""Loading a trained teacher (``python -m dqwarp.train --stage teacher``) as a benchmark policy.

A teacher checkpoint is rsl-rl's ``model_<it>.pt`` (``actor_state_dict`` among others) in a run folder whose
``config.json`` holds the runner config it was trained with (``"train"``: the actor's ``class_name`` and keyword
arguments, the observation groups) and its task (``"task"``: the LLP it was trained on). The policy is the actor's
deterministic output (its mean action), as rsl-rl's inference policy.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["TeacherPolicy", "run_config", "teacher_run_config"]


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


class TeacherPolicy:
    """A frozen teacher actor: ``policy(obs) -> actions (N, 9)`` from the benchmark task's observation groups.

    Args:
        checkpoint: the run's ``model_<it>.pt``.
        obs: observations of the task it will run on (the groups' widths size the model).
    """

    def __init__(self, checkpoint: str | Path, obs):
        import torch
        from rsl_rl.utils import resolve_callable

        from dqwarp.kernels.dqbench import N_HL_ACTIONS

        cfg = teacher_run_config(checkpoint)["train"]
        actor_cfg = dict(cfg["actor"])
        cls = resolve_callable(actor_cfg.pop("class_name"))
        self.actor = cls(obs, cfg["obs_groups"], "actor", N_HL_ACTIONS, **actor_cfg)
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)["actor_state_dict"]
        self.actor.load_state_dict(state)
        self.actor.eval()
        self.checkpoint = str(checkpoint)

    def __call__(self, obs):
        """Mean actions (N, 9) for the groups of ``obs`` (a TensorDict)."""
        import torch

        with torch.inference_mode():
            return self.actor(obs)

    def reset(self, mask) -> None:
        """No episode state (the benchmark's loop calls it with the dones, as for the scripted expert)."""

