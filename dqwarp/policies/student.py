"""Loading a distilled vision student (``python -m dqwarp.train --stage student``) as a benchmark policy.

A student checkpoint is rsl-rl's distillation ``model_<it>.pt`` (``student_state_dict``, ``teacher_state_dict``,
``optimizer_state_dict``) in a run folder whose ``config.json`` holds the runner config (``"train"``: the student's
``class_name`` and keyword arguments, the observation groups) and its task (``"task"``, rendered cameras). The
policy is the student's deterministic output; a recurrent student (VBC's CNN + GRU) keeps its hidden state per
world, reset at episode starts.
"""

from __future__ import annotations

from pathlib import Path

from dqwarp.policies.teacher import load_run_model

__all__ = ["StudentPolicy"]


class StudentPolicy:
    """A frozen student: ``policy(obs) -> actions (N, 9)`` from the task's ``proprio`` and ``images`` groups.

    Args:
        checkpoint: the run's ``model_<it>.pt``.
        obs: observations of the task it will run on (rendered: the ``images`` group).
    """

    def __init__(self, checkpoint: str | Path, obs):
        self.model = load_run_model(checkpoint, obs, "student")
        self.checkpoint = str(checkpoint)

    def __call__(self, obs):
        """Deterministic actions (N, 9) for the groups of ``obs`` (a TensorDict)."""
        import torch

        with torch.inference_mode():
            return self.model(obs)

    def reset(self, mask) -> None:
        """Episode starts: a recurrent student's hidden state is zeroed for the worlds in ``mask`` (N,) bool."""
        import torch

        with torch.inference_mode():  # the hidden state was made in inference mode by __call__
            self.model.reset(mask)
