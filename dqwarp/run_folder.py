"""A training run's folder: which checkpoints it keeps, how they are written, which one a resume takes.

Checkpoints are ``model_<iteration>.pt`` (rsl-rl's names). :func:`manage_checkpoints` makes a runner write each one
to ``model_<iteration>.pt.tmp`` and rename it into place (a kill during a save leaves the previous checkpoints
whole), then delete the ones that :class:`RetentionConfig` does not keep, and makes the runner open one TensorBoard
event file per process (rsl-rl opens a new writer at every ``learn()`` call). :func:`newest_intact_checkpoint` is
what ``--resume`` takes: the newest checkpoint that is a complete archive (:func:`checkpoint_problem`), skipping a
torn one. :func:`saved_task_fields` reads back the task fields a run recorded in its ``config.json``.

Standard library only at import (the CLIs check a checkpoint before they import torch).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "RetentionConfig",
    "checkpoint_iteration",
    "checkpoint_problem",
    "close_writer",
    "list_checkpoints",
    "manage_checkpoints",
    "newest_intact_checkpoint",
    "prune_checkpoints",
    "retained_iterations",
    "config_fields",
    "saved_task_fields",
]

_NAME = re.compile(r"model_(\d+)\.pt")


@dataclass(frozen=True, kw_only=True)
class RetentionConfig:
    """Which checkpoints a run folder keeps.

    Each checkpoint of the LLP's PPO holds the actor, the critic and the optimizer's moments (13 MB), and rsl-rl
    writes one every ``save_interval`` iterations and at the end of every ``learn()`` call: without pruning, a
    20,000-iteration run wrote about 10 GB. With the defaults a run folder holds at most ``keep_last`` checkpoints
    plus one per ``keep_every`` iterations (cpu preset, 20,000 iterations: 23 checkpoints, about 300 MB).
    """

    keep_last: int = 3
    """The newest checkpoints kept (at least 1: the one a resume takes)."""
    keep_every: int = 1000
    """Also keep the checkpoints of iterations ``keep_every``, ``2 * keep_every``, ... (0: none): the history that
    later evaluations of a run's progress read."""

    def __post_init__(self):
        if self.keep_last < 1 or self.keep_every < 0:
            raise ValueError(f"need keep_last >= 1 and keep_every >= 0, got {self.keep_last}, {self.keep_every}")


def checkpoint_iteration(path: Path) -> int | None:
    """The iteration of a ``model_<iteration>.pt`` file, ``None`` for another name."""
    m = _NAME.fullmatch(Path(path).name)
    return int(m.group(1)) if m else None


def list_checkpoints(run_dir: Path) -> list[Path]:
    """The ``model_<iteration>.pt`` files of ``run_dir``, oldest iteration first (empty without the folder)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    found = [p for p in run_dir.iterdir() if checkpoint_iteration(p) is not None and p.is_file()]
    return sorted(found, key=checkpoint_iteration)


def retained_iterations(iterations, retention: RetentionConfig) -> set[int]:
    """The iterations of ``iterations`` whose checkpoints ``retention`` keeps: the ``keep_last`` newest and every
    positive multiple of ``keep_every``."""
    its = sorted(set(iterations))
    keep = set(its[-retention.keep_last :])
    if retention.keep_every > 0:
        keep |= {it for it in its if it > 0 and it % retention.keep_every == 0}
    return keep


def prune_checkpoints(run_dir: Path, retention: RetentionConfig, newest: int | None = None) -> list[Path]:
    """Delete the checkpoints of ``run_dir`` that ``retention`` does not keep, and temporary files that a save
    killed midway left (``model_*.pt.tmp``).

    Args:
        run_dir: The run folder.
        retention: What it keeps.
        newest: The iteration just saved: checkpoints of later iterations (torn ones that a resume skipped) are
            neither counted nor deleted; the run replaces each when it saves that iteration again.

    Returns:
        The deleted files.
    """
    ckpts = [p for p in list_checkpoints(run_dir) if newest is None or checkpoint_iteration(p) <= newest]
    keep = retained_iterations([checkpoint_iteration(p) for p in ckpts], retention)
    gone = [p for p in ckpts if checkpoint_iteration(p) not in keep]
    gone += [p for p in Path(run_dir).glob("model_*.pt.tmp") if p.is_file()]
    for p in gone:
        p.unlink(missing_ok=True)
    return gone


def checkpoint_problem(path: Path) -> str | None:
    """What keeps ``path`` from being a complete PyTorch checkpoint, or ``None`` when it is one.

    A checkpoint of ``torch.save`` is a zip archive with a ``data.pkl``: a truncated file has lost the archive's
    directory at its end, and every member's CRC is checked (a 13 MB checkpoint in about 20 ms). A foreign but
    complete PyTorch file passes; loading it then fails.

    Returns:
        ``"no such file"``, ``"empty file"``, ``"truncated, or not a PyTorch checkpoint"``, ... or ``None``.
    """
    path = Path(path)
    if not path.exists():
        return "no such file"
    if not path.is_file():
        return "not a file"
    try:
        with path.open("rb") as fh:
            head = fh.read(64)
        if not head:
            return "empty file"
        if head.startswith(b"version https://git-lfs"):
            return "a Git LFS pointer, not the checkpoint itself (fetch it with git lfs pull)"
        with zipfile.ZipFile(path) as zf:
            if not any(n == "data.pkl" or n.endswith("/data.pkl") for n in zf.namelist()):
                return "a zip archive without data.pkl, not a PyTorch checkpoint"
            bad = zf.testzip()
    except zipfile.BadZipFile:
        return "truncated, or not a PyTorch checkpoint (not a complete zip archive)"
    except OSError as e:
        return f"cannot be read ({e.strerror or e})"
    if bad is not None:
        return f"corrupt (its member {bad} fails the CRC check)"
    return None


def newest_intact_checkpoint(run_dir: Path) -> tuple[Path | None, list[tuple[Path, str]]]:
    """The checkpoint that a resume of ``run_dir`` takes: the newest without a :func:`checkpoint_problem`.

    Returns:
        ``(checkpoint or None, [(newer torn checkpoint, its problem), ...])``, the skipped ones newest first.
    """
    skipped = []
    for ckpt in reversed(list_checkpoints(run_dir)):
        problem = checkpoint_problem(ckpt)
        if problem is None:
            return ckpt, skipped
        skipped.append((ckpt, problem))
    return None, skipped


def manage_checkpoints(runner, retention: RetentionConfig) -> None:
    """Make an rsl-rl runner save atomically and prune its run folder, and keep one TensorBoard writer.

    ``runner.save(path)`` then writes ``path + ".tmp"``, flushes it to disk and renames it to ``path``, then calls
    :func:`prune_checkpoints` on the folder; ``runner.logger.init_logging_writer()`` (called by every ``learn()``)
    opens the writer only the first time.

    Args:
        runner: An ``OnPolicyRunner`` (or any runner with ``save(path, infos)`` and a ``logger`` of rsl-rl's).
        retention: What the run folder keeps.
    """
    save = runner.save

    def atomic_save(path, infos=None):
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        save(str(tmp), infos)
        with tmp.open("rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        prune_checkpoints(path.parent, retention, newest=checkpoint_iteration(path))

    runner.save = atomic_save
    logger = runner.logger
    init = logger.init_logging_writer

    def init_once():
        if logger.writer is None:
            init()

    logger.init_logging_writer = init_once


def close_writer(runner) -> None:
    """Flush and close the runner's TensorBoard writer (rsl-rl leaves it open)."""
    writer = getattr(runner.logger, "writer", None)
    if writer is not None and hasattr(writer, "close"):
        writer.close()
    runner.logger.writer = None


def saved_task_fields(config_json: Path, exclude=(), cfg_cls=None) -> dict:
    """Task fields recorded in a run folder's ``config.json`` (its ``"task"``), as config keyword overrides.

    Args:
        config_json: the file ``dqwarp.train`` wrote into the run folder.
        exclude: field names to leave out (the nested ``terrain`` and ``low`` are always left out: they are built
            from the command line).
        cfg_cls: the task's config class (default :class:`~dqwarp.tasks.locomotion.LocomotionConfig`; the
            teacher's :class:`~dqwarp.tasks.dqbench.BenchConfig`).

    Returns:
        ``{field: value}`` for the fields of ``cfg_cls`` the file holds, lists as tuples; empty when the file does
        not exist.
    """
    from dqwarp.tasks.locomotion import LocomotionConfig

    path = Path(config_json)
    if not path.is_file():
        return {}
    task = json.loads(path.read_text()).get("task", {})
    return config_fields(task, cfg_cls or LocomotionConfig, exclude=("terrain", "low", *exclude))


def config_fields(section: dict, cfg_cls, exclude=()) -> dict:
    """The entries of a ``config.json`` section (a dict) that are fields of the dataclass ``cfg_cls``, less
    ``exclude``, as its keyword arguments: JSON lists as tuples (two levels deep)."""
    known = {f.name for f in dataclasses.fields(cfg_cls)} - set(exclude)
    out = {}
    for key, val in section.items():
        if key in known:
            if isinstance(val, list):
                val = tuple(tuple(v) if isinstance(v, list) else v for v in val)
            out[key] = val
    return out
