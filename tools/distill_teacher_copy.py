"""A check of the student stage's DAgger loop without images: distil the teacher into a fresh copy of its own
network (the GFM teacher's architecture, initialised at random) on the teacher's own observation groups.

``python tools/distill_teacher_copy.py ARGS`` takes the arguments of ``python -m dqwarp.train --stage student``
(``--student`` is ignored: the student is the teacher's network) and runs that stage with two changes to the
runner's config (:func:`dqwarp.distill.student_train_cfg`): the student reads the teacher's groups (``teacher``,
``grasps``, ``object_feature``) and is :class:`TeacherCopyStudent`, the teacher's actor settings with the students'
fixed output std. Everything else is the stage's: the warm-up, the mixture, the range loss, the replay, the phase
fit (``--distill phase_weight``), checkpoints, resume (this tool again).

Why: its function class holds the teacher exactly and its fit costs about 0.1 ms a sample, so the replay's ratio
can be high. If this copy grasps once it drives and the image students do not, what limits them is their images or
their fit's budget, not the loop (``docs/log/student.md``, 2026-12-21, 44680af). Not a student of the benchmark: it
reads privileged state. Its checkpoints load only through this tool (their ``class_name`` is this module's).
"""

from __future__ import annotations

import sys

import dqwarp.distill as distill
from dqwarp.models.dsm import FIXED_STD_DISTRIBUTION
from dqwarp.models.teacher import GFMTeacher, select_phase


class TeacherCopyStudent(GFMTeacher):
    """The GFM teacher's network as a student: the teacher's settings, a fixed output std, and the students'
    :meth:`phase_forward` for the phase fit."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.phase_heads = getattr(self.mlp, "phases", 0)

    def phase_forward(self, obs, phase):
        """The deterministic action (B, 9) of each sample's ``phase`` (B,) output layer, and the phase logits (B, P)."""
        outs, logits, _ = self.phase_outputs(obs)
        return self.distribution.deterministic_output(select_phase(outs, phase)), logits


def _copy_cfg(student_train_cfg):
    def cfg(student, teacher_train, *args, **kwargs):
        out = student_train_cfg(student, teacher_train, *args, **kwargs)
        out["obs_groups"]["student"] = list(teacher_train["obs_groups"]["actor"])
        out["student"] = {**dict(teacher_train["actor"]), "class_name": f"{__name__}:TeacherCopyStudent",
                          "distribution_cfg": dict(FIXED_STD_DISTRIBUTION)}
        return out

    return cfg


if __name__ == "__main__":
    distill.student_train_cfg = _copy_cfg(distill.student_train_cfg)
    from dqwarp import train

    sys.exit(train.main(sys.argv[1:]))
