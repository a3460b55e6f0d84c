"""The low-level policy (LLP): its rsl-rl runner config, the committed checkpoints and loading one as a frozen
policy.

:func:`llp_train_cfg` is the actor, the critic and the PPO settings ``python -m dqwarp.train --stage llp`` trains
with, and what :func:`load_llp_policy` builds a checkpoint's networks from. An LLP checkpoint is rsl-rl's
``model_<it>.pt`` of such a run; the run folder's ``config.json`` beside it holds the task fields it was trained
with (leg gains, action scale, ...), which a task that runs the checkpoint must reproduce
(:func:`trained_task_overrides`). Users: the LLP evaluation (:func:`dqwarp.evaluation.evaluate_llp`) and the
benchmark task, whose low level is a frozen LLP (:class:`dqwarp.tasks.dqbench.BenchTask`).

Standard library only at import (the CLIs name these paths before they import torch).
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "BENCH_LLP_CHECKPOINT",
    "DEFAULT_LLP_CHECKPOINT",
    "MIRROR_LOSS_COEFF",
    "SYMMETRY",
    "llp_train_cfg",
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

SYMMETRY = ("off", "augment", "loss", "both")
"""Modes of the LLP's left-right symmetry in training (``python -m dqwarp.train --symmetry``), see
:func:`llp_train_cfg`."""
MIRROR_LOSS_COEFF = 1.0
"""Weight of rsl-rl's mirror loss under ``--symmetry loss`` or ``both``."""


def llp_train_cfg(num_steps_per_env: int, save_interval: int, symmetry: str = "off") -> dict:
    """rsl-rl ``OnPolicyRunner`` config of the LLP (PPO numbers from the original, ANCHORS.md section 2.6).

    One change: the learning rate adapts to the KL divergence (rsl-rl's ``adaptive`` schedule, target 0.01) instead
    of staying fixed at 2e-4. The original's batch was 6144 worlds x 24 steps; at 128 worlds the fixed rate moved the
    policy too far per update and the episode length collapsed in two CPU runs (runs v1-v3). Those runs, and every
    run up to v16, trained on observations shifted by one step (fixed in :mod:`dqwarp.tasks.obs_buffers`); under the
    adaptive schedule that mismatch held the rate at its 1e-5 floor.

    ``symmetry`` (one of :data:`SYMMETRY`) turns on rsl-rl's symmetry extension with the left-right mirror of
    :mod:`dqwarp.symmetry`: ``augment`` appends the mirrored samples to every mini-batch, ``loss`` adds the mirror
    loss (coefficient :data:`MIRROR_LOSS_COEFF`) instead, ``both`` does both. The augmentation alone does not make
    an asymmetric policy symmetric: the mirrored samples reuse the originals' old log-probabilities, so their PPO
    ratios are clipped while the policy disagrees with its mirror (resumed from iteration 4450 with ``augment``,
    the logged mirror loss grew from 0.12 to 0.24 within 60 iterations, run v19; docs/log/llp.md, 2026-12-14).

    Args:
        num_steps_per_env: Control steps per world per PPO iteration (the rollout's length).
        save_interval: Iterations between checkpoints.
        symmetry: One of :data:`SYMMETRY`.

    Returns:
        The runner config (a dict of plain values, as ``config.json`` records it under ``"train"``): the actor and
        the critic (MLPs 512-256-128, ELU, normalised observations), the observation groups each reads, PPO.

    Raises:
        ValueError: On an unknown ``symmetry``.
    """
    if symmetry not in SYMMETRY:
        raise ValueError(f"symmetry {symmetry!r}: expected one of {SYMMETRY}")
    sym = None
    if symmetry != "off":
        loss = symmetry in ("loss", "both")
        sym = {
            "data_augmentation_func": "dqwarp.symmetry:mirror_llp",
            "use_data_augmentation": symmetry in ("augment", "both"),
            "use_mirror_loss": loss,
            "mirror_loss_coeff": MIRROR_LOSS_COEFF if loss else 0.0,
        }
    return {
        "num_steps_per_env": num_steps_per_env,
        "save_interval": save_interval,
        "obs_groups": {"actor": ["policy", "history"], "critic": ["policy", "history", "privileged"]},
        "logger": "tensorboard",
        "algorithm": {
            "class_name": "PPO",
            "learning_rate": 2.0e-4,
            "num_learning_epochs": 5,
            "num_mini_batches": 4,
            "clip_param": 0.2,
            "gamma": 0.99,
            "lam": 0.95,
            "entropy_coef": 0.0,
            "desired_kl": 0.01,
            "schedule": "adaptive",
            "max_grad_norm": 1.0,
            "value_loss_coef": 1.0,
            "use_clipped_value_loss": True,
            "symmetry_cfg": sym,
        },
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": [512, 256, 128],
            "activation": "elu",
            "obs_normalization": True,
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.8},
        },
        "critic": {
            "class_name": "MLPModel",
            "hidden_dims": [512, 256, 128],
            "activation": "elu",
            "obs_normalization": True,
        },
    }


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
    from dqwarp.run_folder import saved_task_fields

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

    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"checkpoint not found: {checkpoint}")
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the observation sets and both networks
        runner = OnPolicyRunner(task, llp_train_cfg(24, 50), log_dir=None, device="cpu")
    try:
        runner.load(str(checkpoint), map_location="cpu")
    except Exception as e:  # a corrupt or foreign file
        raise ValueError(f"cannot load LLP checkpoint {checkpoint}: {e}") from e
    return runner.get_inference_policy(device="cpu")
