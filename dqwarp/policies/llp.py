"""The low-level policy (LLP): the committed checkpoints and loading one as a frozen policy.

An LLP checkpoint is rsl-rl's ``model_<it>.pt`` of a ``python -m dqwarp.train --stage llp`` run; the run folder's
``config.json`` beside it holds the task fields it was trained with (leg gains, action scale, ...), which a task
that runs the checkpoint must reproduce (:func:`trained_task_overrides`). Users: the LLP evaluation
(:func:`dqwarp.evaluation.evaluate_llp`) and the benchmark task, whose low level is a frozen LLP
(:class:`dqwarp.tasks.dqbench.BenchTask`).

Standard library only at import (the CLIs name these paths before they import torch).
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "BENCH_LLP_CHECKPOINT",
    "DEFAULT_LLP_CHECKPOINT",
    "load_llp_policy",
    "trained_task_overrides",
]

REPO = Path(__file__).resolve().parents[2]
DEFAULT_LLP_CHECKPOINT = REPO / "checkpoints" / "llp" / "model.pt"
"""The default low-level policy (``--stage llp``): the best evaluated checkpoint (checkpoints/llp/REPORT.md)."""
BENCH_LLP_CHECKPOINT = REPO / "checkpoints" / "llp" / "bench" / "model.pt"
"""The low-level policy the benchmark runs on by default (``--stage bench``, :class:`~dqwarp.tasks.dqbench.BenchTask`):
pinned, so that a retrained LLP does not change the benchmark's figures; the scripted expert's settings were chosen
and its table measured on it (iteration 6925 of run v25, sha256 7647e393...; docs/dqbench.md). ``--checkpoint``
runs the benchmark on another."""

_PER_EVAL_FIELDS = (
    "num_envs",
    "device",
    "physics",
    "physics_threads",
    "seed",
    "world_offset",
    "terrain",
    "push_interval_s",
    "terrain_curriculum",
    "vx_range",
    "yaw_range",
    "stand_prob",
)
"""Task fields set by the evaluation protocol, not taken from the checkpoint's training config (a run trained on a
command curriculum, e.g. forward speeds only, is still evaluated over the issue's full command ranges)."""


def trained_task_overrides(checkpoint: str | Path) -> dict:
    """Task fields a checkpoint was trained with (leg gains, action scale, ...), from the ``config.json`` beside it.

    Fields that belong to the evaluation (:data:`_PER_EVAL_FIELDS`: worlds, seed, terrain, pushes, curriculum,
    command ranges) are left out.

    Args:
        checkpoint: An LLP checkpoint (``model_<it>.pt``) in its run folder.

    Returns:
        ``{field: value}`` keyword overrides of :class:`~dqwarp.tasks.locomotion.LocomotionConfig` (lists as
        tuples); empty for a checkpoint without a ``config.json`` (it then runs with the defaults).
    """
    from dqwarp.train import saved_task_fields

    return saved_task_fields(Path(checkpoint).with_name("config.json"), exclude=_PER_EVAL_FIELDS)


def load_llp_policy(task, checkpoint: str | Path):
    """Inference policy of an LLP checkpoint, built with the LLP's training config, on the CPU.

    Args:
        task: The low-level task it will run on (a :class:`~dqwarp.tasks.locomotion.LocomotionTask`, or a task
            with its observation groups): rsl-rl sizes the networks from its observations.
        checkpoint: The checkpoint file (``model_<it>.pt``).

    Returns:
        ``policy(obs) -> actions``: ``obs`` a TensorDict of the task's groups (the actor reads ``"policy"``,
        (N, 67), and ``"history"``, (N, H * 67)); ``actions`` (N, 12), the leg joints' actions (the task
        scales them by its ``action_scale`` into joint-position offsets [rad]), the actor's mean (deterministic).

    Raises:
        FileNotFoundError: If the checkpoint does not exist.
        ValueError: If it does not load (a corrupt or foreign file).
    """
    from rsl_rl.runners import OnPolicyRunner

    from dqwarp.train import llp_train_cfg

    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"checkpoint not found: {checkpoint}")
    runner = OnPolicyRunner(task, llp_train_cfg(24, 50), log_dir=None, device="cpu")
    try:
        runner.load(str(checkpoint), map_location="cpu")
    except Exception as e:  # a corrupt or foreign file
        raise ValueError(f"cannot load LLP checkpoint {checkpoint}: {e}") from e
    return runner.get_inference_policy(device="cpu")
