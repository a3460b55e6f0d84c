"""``python -m dqwarp.train``: the staged DQ-Net pipeline (LLP -> teacher -> student) with rsl-rl.

Stages: ``llp`` (low-level whole-body policy, PPO on :class:`~dqwarp.tasks.locomotion.LocomotionTask`),
``teacher`` (the privileged high-level teacher, :class:`~dqwarp.models.teacher.GFMTeacher`, PPO on
:class:`~dqwarp.tasks.dqbench.BenchTask` at level 4 with the high-level rewards of ``docs/teacher.md``),
``student`` (not built yet: announced and skipped), ``all`` (every stage that exists, in order; with ``--run-dir
DIR`` each stage runs in ``DIR/<stage>``). Presets: ``smoke`` (seconds to a minute, what the tests use), ``cpu``
(this machine, hours), ``paper`` (GPU scale, thousands of worlds); each stage has its own (:data:`PRESETS`,
:data:`TEACHER_PRESETS`). A run folder holds the resolved config (``config.json``), TensorBoard logs and
checkpoints ``model_<it>.pt``; ``--resume`` continues from the newest checkpoint in ``--run-dir``.
per start; checkpoints ``model_<it>.pt`` are written to a temporary name and renamed, and the newest
``--keep-last`` and those of every ``--keep-every`` iterations are kept (:mod:`dqwarp.run_folder`); ``--resume``
continues from the newest intact checkpoint (a torn newest one is skipped with a warning).

Arguments are checked before anything is started (:mod:`dqwarp.cli`): a refusal is one line
``dqwarp.train: error: ...`` with exit status 2, and leaves the run folder as it was.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path

from dqwarp.cli import (
    ArgumentParser,
    UsageError,
    at_least,
    checked_physics,
    cli_main,
    device_name,
    json_file,
    require_device,
    warn,
)
from dqwarp.physics import add_physics_argument
from dqwarp.policies.llp import SYMMETRY, llp_train_cfg
from dqwarp.run_folder import (
    RetentionConfig,
    close_writer,
    config_fields,
    list_checkpoints,
    manage_checkpoints,
    newest_intact_checkpoint,
    saved_task_fields,
)
from dqwarp.solver_warnings import VERBOSE_HELP, solver_warnings

__all__ = [
    "PRESETS",
    "TEACHER_PRESETS",
    "main",
    "parse_overrides",
    "reweighted",
    "teacher_run_cfg",
]

PRESETS = {
    "smoke": {"num_envs": 8, "iterations": 3, "num_steps_per_env": 8, "save_interval": 2},
    "cpu": {"num_envs": 128, "iterations": 20000, "num_steps_per_env": 24, "save_interval": 25},
    "paper": {"num_envs": 4096, "iterations": 45000, "num_steps_per_env": 24, "save_interval": 500},
}
"""Presets of the LLP stage."""
TEACHER_PRESETS = {
    "smoke": {
        "num_envs": 2, "iterations": 2, "num_steps_per_env": 4, "save_interval": 1,
        "dagger_rounds": 2, "dagger_steps": 3, "critic_warmup": 1,
    },
    "cpu": {
        "num_envs": 128, "iterations": 1000, "num_steps_per_env": 24, "save_interval": 25,
        "dagger_rounds": 8, "dagger_steps": 100, "critic_warmup": 20,
    },
    # the paper's 6,000 worlds x 24 steps x 3,334 updates (its 80,000 vectorised steps, 4.8e8 samples)
    "paper": {
        "num_envs": 6000, "iterations": 3334, "num_steps_per_env": 24, "save_interval": 200,
        "dagger_rounds": 4, "dagger_steps": 100, "critic_warmup": 20,
    },
}
"""Presets of the teacher stage. ``smoke``: 37 s for the whole command on this project's two cores under a load of
4.5 (imports, 4.5 s to build the task, 4-14 s per iteration). ``dagger_rounds`` x ``dagger_steps``: the DAgger
warm start from the scripted expert (:mod:`dqwarp.imitation`, ``--warm-start scripted``); ``critic_warmup``: the
first PPO iterations after it train the critic only (the actor frozen), so that a random critic's advantages do
not undo the clone. Both count within ``iterations`` only for the critic warm-up."""
MODEL_KEYS = (
    "grasp_frame", "pose_repr", "gfm_out_dim", "hidden_dims", "scaled_attention", "use_own_actions",
    "obs_normalization", "ee_offset", "phase_heads", "output_scale",
)
"""The teacher's model settings a resumed run keeps from its ``config.json`` (its variant gives the others)."""
ACTOR_ONLY_KEYS = ("phase_heads", "output_scale")
"""Model settings of the actor alone (``--model`` gives the others to actor and critic)."""
TEACHER_LEVELS = (4,)
"""Platform levels the teacher trains on (the paper: level 4 only; ``--set levels=[1,2,3,4]`` mixes them)."""
TEACHER_YAW_LIMIT_DEG = 70.0
"""The teacher's episodes end at a trunk turn beyond this [deg] (the paper's training)."""
TEACHER_INIT_STD = 0.1
"""Initial action std of the teacher's actor. The authors' 1.0 is 20 times the task's EE-goal step clip (0.05 m;
theirs was 0.02), so early exploration saturates the clips; 0.1 lies between the EE increments' clips (0.05 m,
0.1 rad) and the base commands' (0.45 m/s, 0.6 rad/s), and leaves a warm-started policy recognisable."""
STAGES = ("llp", "teacher", "student", "all")


def parse_overrides(items: list[str] | None, cfg_cls, flag: str = "--set") -> dict:
    """``["key=value", ...]`` -> keyword overrides of the frozen config dataclass ``cfg_cls``.

    Values are read as JSON (``leg_kp=150``, ``vx_range=[0,0.8]``, ``capture=false``); lists become tuples.
    ``flag`` names the command-line option in the error message.

    Raises:
        SystemExit: on a malformed item or a field that ``cfg_cls`` does not have (the message lists the fields).
    """
    fields = {f.name for f in dataclasses.fields(cfg_cls)} - {"num_envs", "device", "seed", "terrain", "low"}
    out = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        if not sep or key not in fields:
            raise SystemExit(f"{flag} {item!r}: expected key=value with key one of {sorted(fields)}")
        try:
            val = json.loads(raw)
        except json.JSONDecodeError:
            val = raw
        out[key] = tuple(val) if isinstance(val, list) else val
    return out


def _resumed_settings(
    args: argparse.Namespace, run_dir: Path, cfg_cls=None, terms=None
) -> tuple[argparse.Namespace, dict, dict]:
    """On ``--resume``, what the command line leaves unsaid comes from the run's ``config.json``: the preset, the
    number of worlds, the terrain, the seed, the PPO changes and every task field (``--set`` still overrides a
    field, ``--weight`` a reward weight).

    Args:
        args: the parsed command line.
        run_dir: the run folder.
        cfg_cls: the task's config class (default :class:`~dqwarp.tasks.locomotion.LocomotionConfig`).
        terms: its reward terms with their default weights (default
            :data:`~dqwarp.tasks.locomotion.LOCO_REWARD_TERMS`).

    Returns:
        ``(args completed, task field overrides, the saved config.json or {} when not resuming)``.
    """
    from dqwarp.tasks.locomotion import LOCO_REWARD_TERMS, LocomotionConfig

    cfg_cls = cfg_cls or LocomotionConfig
    terms = terms or LOCO_REWARD_TERMS
    path = run_dir / "config.json"
    saved = json.loads(path.read_text()) if args.resume and path.is_file() else {}
    task = saved.get("task", {})
    args = argparse.Namespace(**vars(args))
    args.preset = args.preset or saved.get("preset", "smoke")
    args.num_envs = args.num_envs or task.get("num_envs")
    args.terrain = args.terrain or task.get("terrain", task.get("low", {}).get("terrain", {})).get("mode", "rough")
    args.seed = task.get("seed", 0) if args.seed is None else args.seed
    args.symmetry = args.symmetry or saved.get("symmetry", "off")
    args.ppo_given = ppo_overrides(args.ppo)
    args.ppo_all = {**saved.get("ppo", {}), **args.ppo_given}
    exclude = ("num_envs", "device", "seed", "world_offset")
    fields = saved_task_fields(path, exclude=exclude, cfg_cls=cfg_cls) if saved else {}
    given = parse_overrides(args.set, cfg_cls)
    if args.weight:
        base = given.get("reward_terms", fields.get("reward_terms", terms))
        given["reward_terms"] = reweighted(base, args.weight, terms)
    if saved:
        print(
            f"[dqwarp.train] resuming with {path}'s task config ({len(fields)} fields); "
            f"overridden on the command line: {sorted(given) or 'none'}",
            flush=True,
        )
    return args, {**fields, **given}, saved


def reweighted(terms, items: list[str], known_terms=None) -> tuple[tuple[str, float], ...]:
    """``terms`` (``((name, weight), ...)``) with the weights that ``["name=weight", ...]`` give changed (a term
    of ``known_terms`` that ``terms`` lacks, e.g. one added after the run was configured, is added).

    Args:
        terms: the current weights.
        items: the changes.
        known_terms: the task's reward terms (default :data:`~dqwarp.tasks.locomotion.LOCO_REWARD_TERMS`; the
            teacher's :data:`~dqwarp.tasks.dqbench.HL_REWARD_TERMS`).

    Raises:
        SystemExit: on a malformed item, a weight that is not a number, or a name that is not a reward term.
    """
    from dqwarp.tasks.locomotion import LOCO_REWARD_TERMS

    out = {str(n): float(w) for n, w in terms}
    known = [n for n, _ in known_terms or LOCO_REWARD_TERMS]
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep or name not in known:
            raise SystemExit(f"--weight {item!r}: expected name=weight with name one of {known}")
        try:
            out[name] = float(raw)
        except ValueError:
            raise SystemExit(f"--weight {item!r}: {raw!r} is not a number") from None
    return tuple(out.items())


PPO_KEYS = (
    "learning_rate",
    "schedule",
    "desired_kl",
    "num_learning_epochs",
    "num_mini_batches",
    "clip_param",
    "entropy_coef",
    "max_grad_norm",
    "value_loss_coef",
    "gamma",
    "lam",
)
"""PPO settings that ``--ppo KEY=VALUE`` may change (keys of the runner config's ``"algorithm"``)."""


def ppo_overrides(items: list[str] | None) -> dict:
    """``["key=value", ...]`` -> overrides of the PPO settings of :func:`llp_train_cfg` (keys :data:`PPO_KEYS`).

    ``schedule`` is ``adaptive`` (the rate follows the KL divergence toward ``desired_kl``) or ``fixed``; every other
    key takes a positive number (``gamma`` and ``lam`` at most 1; ``entropy_coef`` may be 0; the two counts are
    integers).

    Raises:
        SystemExit: on a malformed item, an unknown key or a value out of its range (the message says which).
    """
    out = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        if not sep or key not in PPO_KEYS:
            raise SystemExit(f"--ppo {item!r}: expected key=value with key one of {list(PPO_KEYS)}")
        if key == "schedule":
            if raw not in ("adaptive", "fixed"):
                raise SystemExit(f"--ppo {item!r}: schedule is 'adaptive' or 'fixed'")
            out[key] = raw
            continue
        try:
            val = float(raw)
        except ValueError:
            raise SystemExit(f"--ppo {item!r}: {raw!r} is not a number") from None
        if not math.isfinite(val):
            raise SystemExit(f"--ppo {item!r}: not a finite number")
        if key in ("num_learning_epochs", "num_mini_batches"):
            if val != int(val) or val < 1:
                raise SystemExit(f"--ppo {item!r}: {key} is a whole number >= 1")
            val = int(val)
        elif val < 0 or (val == 0 and key != "entropy_coef") or (key in ("gamma", "lam") and val > 1):
            raise SystemExit(f"--ppo {item!r}: out of range")
        out[key] = val
    return out


def _latest_checkpoint(run_dir: Path) -> Path | None:
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def _run_dir(args: argparse.Namespace, stage: str) -> Path:
    """The stage's run folder; refuses one that holds checkpoints unless ``--resume``."""
    # without --run-dir every run gets a fresh folder, so that the quickstart can be run again
    run_dir = Path(args.run_dir or f"runs/{stage}_{args.preset or 'smoke'}_{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    if run_dir.exists() and any(run_dir.glob("model_*.pt")) and not args.resume:
        raise SystemExit(f"{run_dir} already holds checkpoints: pass --resume to continue, or another --run-dir")
    return run_dir


def _preset(args: argparse.Namespace, presets: dict) -> dict:
    """The preset's scale with ``--num-envs`` and ``--iterations`` applied."""
    preset = dict(presets[args.preset])
    if args.num_envs:
        preset["num_envs"] = args.num_envs
    if args.iterations:
        preset["iterations"] = args.iterations
    return preset


def _write_config(run_dir: Path, previous: dict, resolved: dict) -> None:
    """Write the run's ``config.json``: ``resolved`` plus this start's command and every earlier one."""
    resolved = {
        **resolved,
        "command": " ".join(sys.argv),
        # every start of this run, oldest first (a resume rewrites the rest of this file)
        "commands": [
            *previous.get("commands", [previous["command"]] if "command" in previous else []),
            " ".join(sys.argv),
        ],
    }
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(resolved, indent=1, default=str))


def _learn(
    args: argparse.Namespace,
    stage: str,
    env,
    train_cfg: dict,
    run_dir: Path,
    preset: dict,
    t0: float,
    previous: dict,
    resolved: dict,
    warm_start=None,
    runner_cls=None,
    preload=None,
) -> Path:
    """Run (or resume) rsl-rl's ``OnPolicyRunner`` on ``env`` up to ``preset["iterations"]``, checkpointing every
    ``save_interval`` iterations (kept by ``--keep-last`` / ``--keep-every``, saved atomically); returns the last
    checkpoint. The run folder and its ``config.json`` (``resolved``, :func:`_write_config`) are written once the
    checkpoint to resume from has loaded: a failed start leaves no empty folder and adds no command to the config.
    ``warm_start(runner) -> iterations`` runs on a fresh start (not on a resume) before PPO, and returns the PPO
    iterations it already ran; ``preload(runner)`` on a fresh start before the folder is written (a clone that
    does not load leaves none). ``runner_cls``: rsl-rl's runner class (default ``OnPolicyRunner``; the student's
    ``DistillationRunner``)."""
    from rsl_rl.runners import OnPolicyRunner
    from tqdm import tqdm

    device = "cpu" if args.device == "cpu" else args.device
    runner = (runner_cls or OnPolicyRunner)(env, train_cfg, log_dir=str(run_dir), device=device)
    manage_checkpoints(runner, RetentionConfig(keep_last=args.keep_last, keep_every=args.keep_every))
    start = 0
    ckpt = getattr(args, "resume_from", None)
    if args.resume and (ckpt is None or Path(ckpt).parent.resolve() != run_dir):  # a stage's own folder (--stage all)
        ckpt = newest_intact_checkpoint(run_dir)[0]
    if args.resume and ckpt is not None:
        try:
            runner.load(str(ckpt))
        except Exception as e:  # a complete archive that is not this policy's checkpoint
            raise UsageError(f"cannot load the checkpoint {ckpt}: {type(e).__name__}: {e}") from None
        if "learning_rate" in args.ppo_given:  # the checkpoint's optimizer carries the rate it had reached
            runner.alg.learning_rate = args.ppo_given["learning_rate"]
            for group in runner.alg.optimizer.param_groups:
                group["lr"] = args.ppo_given["learning_rate"]
        start = runner.current_learning_iteration + 1
        runner.current_learning_iteration = start
        print(f"[dqwarp.train] resumed from {ckpt} (iteration {start})", flush=True)
    if preload is not None and not args.resume:
        preload(runner)
    _write_config(run_dir, previous, resolved)
    first = True
    if warm_start is not None and not args.resume:
        start = warm_start(runner)
        runner.current_learning_iteration = start
        first = False  # the warm start's episodes have already spread the worlds apart
    total = preset["iterations"]
    it_start = start
    chunk = max(1, preset["save_interval"])
    bar = tqdm(total=total, initial=min(start, total), desc=stage, unit="it", disable=args.no_progress)
    it = start
    t_learn = time.time()
    while it < total:
        n = min(chunk, total - it)
        # every start, resumes too: the task's worlds all begin their episodes at once, and without random
        # episode lengths every resumed run's worlds stayed in step (time-outs and base-command changes in every
        # world on the same steps: each PPO batch held a command's transient in all worlds or in none; until v27's
        # iteration 8350). The command timers still start together; they part at each world's first time-out
        runner.learn(n, init_at_random_ep_len=first)
        first = False
        it += n
        runner.current_learning_iteration = it
        bar.update(n)
    bar.close()
    close_writer(runner)
    last = _latest_checkpoint(run_dir)
    steps = (total - it_start) * preset["num_steps_per_env"] * preset["num_envs"]
    learn_s = time.time() - t_learn
    wall = time.time() - t0
    print(
        f"[dqwarp.train] {stage} done: {total - it_start} iterations, {steps} env-steps in {learn_s:.0f} s "
        f"({steps / max(learn_s, 1e-9):.0f} env-steps/s; {wall:.0f} s with set-up and warm start), "
        f"last checkpoint {last}",
        flush=True,
    )
    if last is not None:
        print(f"[dqwarp.train] next: {next_command(stage, last)}", flush=True)
    return last


def next_command(stage: str, checkpoint: Path) -> str:
    """The command a user runs after a stage finished: evaluate the checkpoint (the LLP on its protocol, the
    teacher and the student on the benchmark's reporting seeds)."""
    if stage == "llp":
        return f"python -m dqwarp.eval --stage llp --checkpoint {checkpoint} --episodes 256"
    policy = "teacher" if stage == "teacher" else "student"
    return (
        f"python -m dqwarp.eval --policy {policy} --checkpoint {checkpoint} --levels 1 2 3 4 --objects all "
        f"--episodes-per-object 8 --out results/{policy}"
    )


def _check_run_folder(args: argparse.Namespace) -> None:
    """Refuse a run folder that the command cannot use, before anything starts; on ``--resume`` pick the
    checkpoint (``args.resume_from``: the newest intact one, a torn newer one skipped with a one-line warning) and
    check that the run's ``config.json`` is readable. With ``--stage all`` every stage runs in ``DIR/<stage>``,
    and each existing stage folder is checked the same way; a resume continues the stages that have checkpoints
    and starts the others.

    Raises:
        UsageError: ``--resume`` without ``--run-dir`` or without an intact checkpoint there, a ``config.json``
            that is not valid JSON (named), or checkpoints in the folder of a run that is not resumed.
    """
    args.resume_from = None
    if args.stage == "all" and args.run_dir:
        if args.resume and not Path(args.run_dir).is_dir():
            raise UsageError(f"--resume: the run folder {args.run_dir} does not exist")
        for stage in ("llp", "teacher", "student"):
            folder = Path(args.run_dir) / stage
            if folder.is_dir() and (list_checkpoints(folder) or not args.resume):
                _check_run_folder(argparse.Namespace(**{**vars(args), "stage": stage, "run_dir": str(folder)}))
        return
    run_dir = Path(args.run_dir) if args.run_dir else None
    if not args.resume:
        if run_dir is not None and list_checkpoints(run_dir):
            raise UsageError(f"{run_dir} already holds checkpoints: pass --resume to continue, or another --run-dir")
        return
    if run_dir is None:
        raise UsageError("--resume needs --run-dir, the run folder to continue")
    if not run_dir.is_dir():
        raise UsageError(f"--resume: the run folder {run_dir} does not exist")
    if (run_dir / "config.json").exists():
        json_file(run_dir / "config.json", "the run's config")
    found, torn = newest_intact_checkpoint(run_dir)
    if found is None:
        if not torn:
            raise UsageError(f"--resume: {run_dir} holds no checkpoint (model_<iteration>.pt) to continue from")
        listed = "; ".join(f"{p.name}: {why}" for p, why in torn)
        raise UsageError(f"--resume: no intact checkpoint in {run_dir} ({listed})")
    if torn:
        listed = "; ".join(f"{p.name} ({why})" for p, why in torn)
        warn("train", f"skipping the torn checkpoint {listed}; resuming from {found.name}")
    args.resume_from = found


def train_llp(args: argparse.Namespace) -> Path:
    """Train (or resume) the low-level policy; returns the last checkpoint."""
    import torch

    from dqwarp.sharded import resolve_workers
    from dqwarp.tasks.locomotion import LocomotionTask, make_locomotion_cfg
    from dqwarp.terrain import make_terrain_cfg

    workers = resolve_workers(args.workers)
    run_dir = _run_dir(args, "llp")
    args, task_fields, previous = _resumed_settings(args, run_dir)
    preset = _preset(args, PRESETS)
    torch.manual_seed(args.seed)
    task_fields = {k: v for k, v in task_fields.items() if k not in ("physics", "physics_threads")}
    task_cfg = make_locomotion_cfg(
        num_envs=preset["num_envs"],
        device=args.device,
        physics=args.physics,
        physics_threads=args.physics_threads,
        seed=args.seed,
        terrain=make_terrain_cfg(mode=args.terrain),
        **task_fields,
    )
    train_cfg = llp_train_cfg(preset["num_steps_per_env"], preset["save_interval"], args.symmetry)
    train_cfg["algorithm"].update(args.ppo_all)
    resolved = {
        "stage": "llp",
        "preset": args.preset,
        "iterations": preset["iterations"],
        "workers": workers,
        "symmetry": args.symmetry,
        # the PPO settings changed with --ppo in this run (a resume keeps them; "train" holds the result)
        "ppo": args.ppo_all,
        "task": dataclasses.asdict(task_cfg),
        "train": train_cfg,
    }
    print(
        f"[dqwarp.train] llp: {preset['num_envs']} envs on {args.device} ({args.physics}, {workers} worker(s), "
        f"{args.physics_threads} physics thread(s)), run dir {run_dir}",
        flush=True,
    )
    t0 = time.time()
    if workers > 1:
        from dqwarp.sharded import ShardedTask

        env = ShardedTask(task_cfg, workers=workers)
        print(f"[dqwarp.train] worlds sharded over {workers} worker processes: {env.shards}", flush=True)
    else:
        env = LocomotionTask(task_cfg)
    print(f"[dqwarp.train] task ready in {time.time() - t0:.1f} s", flush=True)
    last = _learn(args, "llp", env, train_cfg, run_dir, preset, t0, previous, resolved)
    if workers > 1:
        env.close()  # (on an error the task's finalizer stops the workers at exit)
    return last


def teacher_run_cfg(
    variant: str, preset: dict, ppo: dict | None = None, rot_frame: str = "rpy", model: dict | None = None
) -> dict:
    """The teacher stage's rsl-rl ``OnPolicyRunner`` config: the authors' PPO settings
    (:func:`~dqwarp.models.teacher.teacher_train_cfg`) at the preset's rollout length and checkpoint interval,
    ``ppo`` changes, TensorBoard, and the actor's initial std :data:`TEACHER_INIT_STD`. With the task's
    ``rot_frame="goal"`` (its rotation actions in the EE goal's frame) actor and critic read the grasps in that
    frame too (``grasp_frame="goal"``) unless ``model`` (:class:`~dqwarp.models.teacher.TeacherModelConfig` fields
    for both) says otherwise."""
    from dqwarp.models.teacher import make_teacher_model_cfg, teacher_train_cfg

    cfg = teacher_train_cfg(variant, **(ppo or {}))
    cfg["num_steps_per_env"] = preset["num_steps_per_env"]
    cfg["save_interval"] = preset["save_interval"]
    cfg["logger"] = "tensorboard"
    fields = {**({"grasp_frame": "goal"} if rot_frame == "goal" else {}), **(model or {})}
    actor = make_teacher_model_cfg("actor", variant, **fields)
    actor["distribution_cfg"] = {**actor["distribution_cfg"], "init_std": TEACHER_INIT_STD}
    cfg["actor"] = actor
    critic_fields = {k: v for k, v in fields.items() if k not in ACTOR_ONLY_KEYS}
    cfg["critic"] = make_teacher_model_cfg("critic", variant, **critic_fields)
    return cfg


def train_teacher(args: argparse.Namespace) -> Path:
    """Train (or resume) the privileged teacher with PPO on the benchmark task; returns the last checkpoint."""
    import torch

    from dqwarp.evaluation import file_sha256
    from dqwarp.imitation import DaggerConfig, action_scale
    from dqwarp.models.teacher import TEACHER_VARIANTS, TeacherModelConfig
    from dqwarp.policies.scripted import ExpertConfig, expert_config_for
    from dqwarp.tasks.dqbench import HL_REWARD_TERMS, BenchConfig, BenchTask, make_bench_cfg
    from dqwarp.terrain import make_terrain_cfg

    # options of the llp stage: refused here, ignored under --stage all
    if args.stage == "teacher" and args.workers != 1:
        raise SystemExit(
            "--workers: the teacher stage runs its worlds in one process (the benchmark task is not sharded)"
        )
    if args.stage == "teacher" and args.symmetry not in (None, "off"):
        raise SystemExit("--symmetry is an option of the llp stage")
    args = argparse.Namespace(**{**vars(args), "symmetry": None, "workers": 1})
    run_dir = _run_dir(args, "teacher")
    args, task_fields, previous = _resumed_settings(args, run_dir, BenchConfig, HL_REWARD_TERMS)
    variant = args.variant or previous.get("variant", "dq")
    if variant not in TEACHER_VARIANTS:
        raise SystemExit(f"--variant {variant!r}: expected one of {list(TEACHER_VARIANTS)}")
    preset = _preset(args, TEACHER_PRESETS)
    torch.manual_seed(args.seed)
    low = dataclasses.replace(BenchConfig().low, terrain=make_terrain_cfg(mode=args.terrain), physics=args.physics,
                              physics_threads=args.physics_threads)
    fields = {"levels": TEACHER_LEVELS, "yaw_limit_deg": TEACHER_YAW_LIMIT_DEG, **task_fields}
    try:
        task_cfg = make_bench_cfg(num_envs=preset["num_envs"], device=args.device, seed=args.seed, low=low, **fields)
    except ValueError as e:
        raise SystemExit(f"--set: {e}") from None
    saved_model = config_fields(previous.get("train", {}).get("actor", {}), TeacherModelConfig)
    model = {k: v for k, v in saved_model.items() if k in MODEL_KEYS}
    model.update(parse_overrides(args.model, TeacherModelConfig, flag="--model"))
    if model.get("output_scale") == "task":  # the task's action ranges
        model["output_scale"] = tuple(round(f, 6) for f in action_scale(task_cfg).tolist())
    try:
        train_cfg = teacher_run_cfg(variant, preset, args.ppo_all, task_cfg.rot_frame, model)
    except ValueError as e:
        raise SystemExit(f"--model: {e}") from None
    warm_start = args.warm_start or previous.get("warm_start", {}).get("policy", "scripted")
    clone = None
    # "clone" only as a resumed run's record; given on the command line, a path names the clone to start PPO from
    if warm_start not in ("scripted", "none", "clone") or args.warm_start == "clone":
        clone = Path(warm_start)
        if not clone.is_file():
            raise SystemExit(f"--warm-start {warm_start!r}: expected scripted, none or the path of a clone (dagger.pt)")
        warm_start = "clone"
    expert = config_fields(previous.get("warm_start", {}).get("dagger", {}).get("expert", {}), ExpertConfig)
    expert.update(parse_overrides(args.expert, ExpertConfig, flag="--expert"))
    dagger = {"rounds": preset["dagger_rounds"], "steps": preset["dagger_steps"]}
    saved_dagger = previous.get("warm_start", {}).get("dagger", {})
    dagger.update(config_fields(saved_dagger, DaggerConfig, exclude=("expert",)))
    dagger.update(parse_overrides(args.dagger, DaggerConfig, flag="--dagger"))
    if "expert" in dagger:
        raise SystemExit("--dagger expert=...: set the expert's fields with --expert KEY=VALUE")
    try:
        dagger_cfg = DaggerConfig(**dagger, expert=expert_config_for(task_cfg, **expert))
    except ValueError as e:
        raise SystemExit(f"--dagger: {e}") from None
    if dagger_cfg.ppo_epochs > 0:  # PPO keeps fitting the expert's labels
        train_cfg["algorithm"] = {**train_cfg["algorithm"], "class_name": "dqwarp.imitation:DaggerPPO",
                                  "dagger": dataclasses.asdict(dagger_cfg)}
    resolved = {
        "stage": "teacher",
        "preset": args.preset,
        "iterations": preset["iterations"],
        "variant": variant,
        "warm_start": {
            "policy": warm_start,
            **({"clone": str(clone), "clone_sha256": file_sha256(clone)} if clone else
               {k: v for k, v in previous.get("warm_start", {}).items() if k in ("clone", "clone_sha256")}),
            "dagger": dataclasses.asdict(dagger_cfg),
            "critic_warmup": preset["critic_warmup"],
        },
        "ppo": args.ppo_all,
        "task": dataclasses.asdict(task_cfg),
        "train": train_cfg,
    }
    print(
        f"[dqwarp.train] teacher ({variant}): {preset['num_envs']} envs on {args.device}, run dir {run_dir}", flush=True
    )
    t0 = time.time()
    env = BenchTask(task_cfg)
    print(f"[dqwarp.train] task ready in {time.time() - t0:.1f} s", flush=True)
    warm = preload = None
    if warm_start in ("scripted", "clone"):
        warm = functools.partial(_teacher_warm_start, args, env, run_dir, preset, dagger_cfg, clone=clone)
    if clone is not None:
        preload = functools.partial(_load_clone, clone, dagger_cfg, env)
    return _learn(args, "teacher", env, train_cfg, run_dir, preset, t0, previous, resolved, warm_start=warm,
                  preload=preload)


def _load_clone(clone: Path, dagger_cfg, env, runner) -> None:
    """Copy the actor of ``clone`` (a ``dagger.pt``, or any checkpoint with an ``actor_state_dict`` of the same
    model) into the runner's actor, with the std ``dagger_cfg.std_fraction`` of each action's range."""
    import torch

    from dqwarp.imitation import action_scale, set_action_std

    state = torch.load(clone, map_location="cpu", weights_only=False)
    try:
        runner.alg.actor.load_state_dict(state["actor_state_dict"])
    except (KeyError, RuntimeError, TypeError) as e:
        raise UsageError(
            f"--warm-start {clone}: not an actor of this run's model (give the clone's --model, --set and "
            f"--variant settings; its config.json): {type(e).__name__}: {str(e)[:300]}"
        ) from None
    std = dagger_cfg.std_fraction * action_scale(env.cfg)
    set_action_std(runner.alg.actor, std)
    print(f"[dqwarp.train] warm start from the clone {clone}, action std {[round(x, 4) for x in std.tolist()]}",
          flush=True)


def _teacher_warm_start(args, env, run_dir: Path, preset: dict, dagger_cfg, runner, clone: Path | None = None) -> int:
    """The teacher's warm start: DAgger from the scripted expert (:func:`dqwarp.imitation.dagger_warm_start`; the
    clone saved as ``dagger.pt`` with its summary ``dagger.json``), or, with ``clone`` (loaded by
    :func:`_load_clone`), the clone and its ``dagger.json`` copied into the run; then ``critic_warmup`` PPO
    iterations with the actor frozen. Returns the PPO iterations run."""
    import shutil

    import torch

    from dqwarp.imitation import dagger_warm_start

    actor = runner.alg.actor
    if clone is None:
        summary = dagger_warm_start(env, actor, dagger_cfg, progress=not args.no_progress)
        torch.save({"actor_state_dict": actor.state_dict(), "iter": -1, "dagger": summary}, run_dir / "dagger.pt")
        (run_dir / "dagger.json").write_text(json.dumps(summary, indent=1) + "\n")
    elif clone.resolve() != (run_dir / "dagger.pt").resolve():  # loaded by _load_clone: kept with the run
        shutil.copyfile(clone, run_dir / "dagger.pt")
        if (clone.parent / "dagger.json").is_file():
            shutil.copyfile(clone.parent / "dagger.json", run_dir / "dagger.json")
    warmup = min(preset["critic_warmup"], preset["iterations"])
    if warmup <= 0:
        return 0
    params = list(actor.parameters())
    grads = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    lr = runner.alg.learning_rate
    print(f"[dqwarp.train] critic warm-up: {warmup} PPO iterations with the actor frozen", flush=True)
    runner.learn(warmup, init_at_random_ep_len=False)
    for p, g in zip(params, grads, strict=True):
        p.requires_grad_(g)
    runner.alg.learning_rate = lr  # the adaptive schedule saw no KL while the actor was frozen
    for group in runner.alg.optimizer.param_groups:
        group["lr"] = lr
    return warmup


def train_student(args: argparse.Namespace) -> Path:
    """Distil (or resume distilling) the teacher ``--teacher`` into a vision student on rsl-rl's
    ``DistillationRunner`` (:mod:`dqwarp.distill`), rendering the cameras in the loop; returns the last checkpoint."""
    import torch
    from rsl_rl.runners import DistillationRunner

    from dqwarp.distill import (
        DISTILL_ALGORITHM_KEYS,
        STUDENT_MODEL_KEYS,
        STUDENT_MODELS,
        STUDENT_PRESETS,
        distill_overrides,
        student_train_cfg,
    )
    from dqwarp.evaluation import file_sha256
    from dqwarp.imitation import action_scale
    from dqwarp.policies.teacher import teacher_run_config
    from dqwarp.tasks.dqbench import HL_REWARD_TERMS, BenchConfig, BenchTask, make_bench_cfg
    from dqwarp.terrain import make_terrain_cfg

    if args.stage == "student":  # options of the other stages: refused here, ignored under --stage all
        for flag, value in (("--workers", args.workers != 1), ("--symmetry", args.symmetry not in (None, "off")),
                            ("--ppo", bool(args.ppo)), ("--weight", bool(args.weight)),
                            ("--warm-start", args.warm_start is not None), ("--variant", args.variant is not None)):
            if value:
                raise UsageError(f"{flag} is not an option of the student stage")
    args = argparse.Namespace(**{**vars(args), "symmetry": None, "workers": 1, "ppo": None, "weight": None})
    run_dir = _run_dir(args, "student")
    args, task_fields, previous = _resumed_settings(args, run_dir, BenchConfig, HL_REWARD_TERMS)
    teacher = args.teacher or previous.get("teacher_checkpoint")
    if teacher is None:
        raise UsageError("--teacher CHECKPOINT: the student stage distils a trained teacher (its run's model_*.pt)")
    try:
        teacher_cfg = teacher_run_config(teacher)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(f"--teacher: {e}") from None
    student = args.student or previous.get("student", "dsm")
    if student not in STUDENT_MODELS:
        raise UsageError(f"--student {student!r}: expected one of {list(STUDENT_MODELS)}")
    try:
        algorithm, handover, model = distill_overrides(args.distill)
    except ValueError as e:
        raise UsageError(str(e)) from None
    preset = {**_preset(args, STUDENT_PRESETS), **handover}
    torch.manual_seed(args.seed)
    exclude = ("num_envs", "device", "seed", "world_offset", "render")
    teacher_task = saved_task_fields(Path(teacher).parent / "config.json", exclude=exclude, cfg_cls=BenchConfig)
    low = dataclasses.replace(BenchConfig().low, terrain=make_terrain_cfg(mode=args.terrain), physics=args.physics,
                              physics_threads=args.physics_threads)
    fields = {**teacher_task, **task_fields, "render": True}
    try:
        task_cfg = make_bench_cfg(num_envs=preset["num_envs"], device=args.device, seed=args.seed, low=low, **fields)
    except ValueError as e:
        raise UsageError(f"--set: {e}") from None
    # a resumed run keeps its loss (a run without the record predates the option: raw)
    saved_algorithm = previous.get("train", {}).get("algorithm")
    saved_loss = None if saved_algorithm is None else "range" if "action_scale" in saved_algorithm else "raw"
    if saved_loss and args.student_loss not in (None, saved_loss):
        raise UsageError(f"--student-loss {args.student_loss}: the resumed run was trained with {saved_loss}")
    student_loss = saved_loss or args.student_loss or "range"
    scale = [round(f, 6) for f in action_scale(task_cfg).tolist()] if student_loss == "range" else None
    if saved_algorithm is not None:
        if args.distill:
            raise UsageError("--distill: a resumed run keeps its distillation settings")
        # the run's settings (a run without mix_steps predates it: a hard switch)
        algorithm = {k: saved_algorithm[k] for k in (*DISTILL_ALGORITHM_KEYS, "warmup_steps") if k in saved_algorithm}
        algorithm["mix_steps"] = saved_algorithm.get("mix_steps", 0)
        algorithm["encoder_steps"] = saved_algorithm.get("encoder_steps", 0)
        saved_model = previous["train"].get("student", {})
        model = {k: saved_model[k] for k in STUDENT_MODEL_KEYS if k in saved_model}
    image_encoder = None
    if args.image_encoder is not None:
        if saved_algorithm is not None:
            raise UsageError("--image-encoder: a resumed run keeps its encoder (its checkpoint holds it)")
        from dqwarp.encoder_pretrain import load_image_encoder

        try:
            image_encoder = load_image_encoder(args.image_encoder, student)
        except (FileNotFoundError, ValueError) as e:
            raise UsageError(f"--image-encoder: {e}") from None
        if "encoder_iterations" not in preset:  # frozen from the first update
            algorithm["encoder_steps"] = 1
    try:
        train_cfg = student_train_cfg(student, teacher_cfg["train"], preset, algorithm, action_scale=scale,
                                      model=model)
    except ValueError as e:
        raise UsageError(f"--distill: {e}") from None
    resolved = {
        "stage": "student",
        "preset": args.preset,
        "iterations": preset["iterations"],
        "student": student,
        "student_loss": student_loss,
        "teacher_checkpoint": str(Path(teacher).resolve()),
        **({"image_encoder": {"path": str(Path(args.image_encoder).resolve()),
                              "sha256": file_sha256(args.image_encoder)}} if image_encoder is not None else {}),
        "task": dataclasses.asdict(task_cfg),
        "train": train_cfg,
    }
    print(
        f"[dqwarp.train] student ({student}) from {teacher}: {preset['num_envs']} envs on {args.device}, "
        f"run dir {run_dir}",
        flush=True,
    )
    t0 = time.time()
    env = BenchTask(task_cfg)
    print(f"[dqwarp.train] task ready in {time.time() - t0:.1f} s (rendering the cameras)", flush=True)

    def load_teacher(runner) -> int:
        # a PPO checkpoint or a DAgger clone (``dagger.pt``, without the runner's ``infos``): the distillation
        # algorithm loads the teacher from ``actor_state_dict`` only
        runner.alg.load(torch.load(teacher, map_location="cpu", weights_only=False), None, True)
        if image_encoder is not None:
            runner.alg._raw_student.image_encoder.load_state_dict(image_encoder)
        return 0

    return _learn(args, "student", env, train_cfg, run_dir, preset, t0, previous, resolved,
                  warm_start=load_teacher, runner_cls=DistillationRunner)


def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser("train", description=__doc__.splitlines()[0])
    ap.add_argument("--stage", choices=STAGES, default="all", help="stage to train")
    ap.add_argument(
        "--preset", choices=tuple(PRESETS), default=None, help="scale of the run (default: smoke, or the resumed run's)"
    )
    ap.add_argument("--device", type=device_name, default="cpu", help="'cpu' or a CUDA device such as 'cuda:0'")
    ap.add_argument("--run-dir", default=None, help="run folder (default: a new runs/<stage>_<preset>_<time>)")
    ap.add_argument(
        "--resume",
        action="store_true",
        help="continue from the newest intact checkpoint in --run-dir (a torn newer one is skipped with a warning)",
    )
    ap.add_argument(
        "--num-envs",
        type=at_least(1),
        default=None,
        help="override the preset's number of worlds (or the resumed run's)",
    )
    ap.add_argument("--iterations", type=at_least(1), default=None, help="override the preset's PPO iterations")
    ap.add_argument(
        "--terrain",
        choices=("rough", "flat"),
        default=None,
        help="terrain of the LLP task (default: rough, or the resumed run's)",
    )
    ap.add_argument("--seed", type=int, default=None, help="random seed (default: 0, or the resumed run's)")
    ap.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a field of the stage's task config (JSON value; llp: LocomotionConfig, e.g. --set leg_kp=150; "
        "teacher: BenchConfig, e.g. --set levels=[1,2,3,4]); repeatable. With --resume the run's config.json gives "
        "every field not set here",
    )
    ap.add_argument(
        "--symmetry",
        choices=SYMMETRY,
        default=None,
        help="left-right mirror in PPO (dqwarp.symmetry): 'augment' adds the mirrored samples to every mini-batch, "
        "'loss' adds a mirror loss, 'both' does both (default: off, or the resumed run's)",
    )
    ap.add_argument(
        "--weight",
        action="append",
        metavar="TERM=WEIGHT",
        help="change one reward term's weight, e.g. --weight track_yaw=1.0 (llp) or --weight base_orn=0.1 "
        "(teacher); repeatable; the other terms keep theirs, from the resumed run's config.json or the defaults",
    )
    ap.add_argument(
        "--variant",
        default=None,
        help="teacher: the model variant (dqwarp.models.teacher.TEACHER_VARIANTS: dq, no_gfm, no_vel, vbc_d; "
        "default dq, or the resumed run's)",
    )
    ap.add_argument(
        "--teacher",
        default=None,
        help="student: the teacher checkpoint to distil (a teacher run's model_<it>.pt beside its config.json; "
        "default: the resumed run's, or under --stage all the teacher just trained)",
    )
    ap.add_argument(
        "--student",
        default=None,
        help="student: the vision student (dqwarp.distill.STUDENT_MODELS: dsm, dsm_keypoints, cnn_gru; default dsm, "
        "or the resumed run's)",
    )
    ap.add_argument(
        "--distill",
        action="append",
        metavar="KEY=VALUE",
        help="student: change one distillation setting, e.g. --distill learning_rate=3e-4 (repeatable; keys "
        "dqwarp.distill.DISTILL_KEYS: learning_rate, gradient_length, num_learning_epochs, warmup_iterations, "
        "mix_iterations, aux_weight, replay_samples, replay_ratio, replay_batch_size, warmup_replay_ratio, "
        "phase_weight, encoder_iterations, feature_replay_samples, latent_weight; and the "
        "student model's dqwarp.distill.STUDENT_MODEL_KEYS, true or false: obs_normalization, use_own_actions, "
        "teacher_head). A "
        "resume keeps the run's",
    )
    ap.add_argument(
        "--image-encoder",
        metavar="FILE",
        default=None,
        help="student: start the student's image encoder from FILE (python -m dqwarp.encoder_pretrain fit, for the "
        "same --student) and freeze it from the first update, or after --distill encoder_iterations=K; not on a "
        "resume",
    )
    ap.add_argument(
        "--student-loss",
        choices=("range", "raw"),
        default=None,
        help="student: 'range' fits the teacher's actions in units of each action's range, clip-aware, with the "
        "student's outputs scaled to those ranges (dqwarp.distill.WarmupDistillation); 'raw' is rsl-rl's MSE on the "
        "raw actions, the original's (default: range, or the resumed run's)",
    )
    ap.add_argument(
        "--warm-start",
        metavar="scripted|none|CLONE",
        default=None,
        help="teacher: 'scripted' clones the scripted expert by DAgger before PPO (dqwarp.imitation; the preset's "
        "rounds and critic warm-up), 'none' starts PPO from a random actor as the paper, a path (an earlier run's "
        "dagger.pt, with that run's --model and --set settings) starts PPO from that clone with the std of "
        "--dagger std_fraction=F and the critic warm-up (default: scripted, or the resumed run's)",
    )
    ap.add_argument(
        "--model",
        action="append",
        metavar="KEY=VALUE",
        help="teacher: change a model setting of actor and critic (dqwarp.models.teacher.TeacherModelConfig, e.g. "
        "--model grasp_frame=mixed); repeatable; a resume keeps the run's",
    )
    ap.add_argument(
        "--expert",
        action="append",
        metavar="KEY=VALUE",
        help="teacher: change a field of the scripted expert the DAgger warm start clones "
        "(dqwarp.policies.scripted.ExpertConfig, e.g. --expert tube_phases=true); repeatable; a resume keeps the run's",
    )
    ap.add_argument(
        "--dagger",
        action="append",
        metavar="KEY=VALUE",
        help="teacher: change a setting of the DAgger warm start (dqwarp.imitation.DaggerConfig, e.g. --dagger "
        "epochs=20; rounds and steps default to the preset's); repeatable; a resume keeps the run's",
    )
    ap.add_argument(
        "--ppo",
        action="append",
        metavar="KEY=VALUE",
        help=f"change one PPO setting, e.g. --ppo desired_kl=0.02 (repeatable; keys {', '.join(PPO_KEYS)}). A resume "
        "keeps the run's; a learning_rate given with --resume replaces the rate the checkpoint's optimizer reached "
        "(schedule=fixed on a resume without one keeps that rate)",
    )
    ap.add_argument(
        "--workers",
        type=at_least(0),
        default=1,
        help="processes that step the worlds (0: one per CPU core); more than 1 shards them (dqwarp.sharded)",
    )
    ap.add_argument(
        "--keep-last",
        type=at_least(1),
        default=RetentionConfig.keep_last,
        help="newest checkpoints the run folder keeps",
    )
    ap.add_argument(
        "--keep-every",
        type=at_least(0),
        default=RetentionConfig.keep_every,
        help="also keep the checkpoint of every N-th iteration (0: none)",
    )
    add_physics_argument(ap)
    ap.add_argument(
        "--physics-threads",
        type=at_least(1),
        default=1,
        help="threads of each process's MuJoCo C batch (mujoco_c); with --workers 1, 2 uses both cores of a 2-core CPU",
    )
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)
    return ap


@cli_main("train")
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    args.physics = checked_physics(args.physics, args.device)
    require_device(args.device)
    _check_run_folder(args)
    from dqwarp.warp_setup import init_warp

    init_warp(verbose=args.verbose)
    with solver_warnings("train", verbose=args.verbose):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    """The stages of ``main`` (after its checks)."""
    stages = ("llp", "teacher", "student") if args.stage == "all" else (args.stage,)
    trainers = {"llp": train_llp, "teacher": train_teacher, "student": train_student}
    main_job = args.stage == "all"
    root = Path(args.run_dir or f"runs/all_{args.preset or 'smoke'}_{time.strftime('%Y%m%d-%H%M%S')}")
    last = {}
    for stage in stages:
        stage_args = args
        if main_job:  # one folder per stage
            stage_args = argparse.Namespace(**{**vars(args), "run_dir": str(root / stage)})
        if stage == "student" and main_job and not args.teacher:  # the teacher just trained
            stage_args = argparse.Namespace(**{**vars(stage_args), "teacher": str(last["teacher"])})
        if main_job:  # the main job shows the pipeline: rsl-rl's per-iteration log goes to DIR/<stage>.log
            with _StageLog(root / f"{stage}.log"):
                last[stage] = trainers[stage](stage_args)
        else:
            last[stage] = trainers[stage](stage_args)
    if main_job:
        _main_job_bench(args, root, last)
    return 0


class _StageLog:
    """Within the block, stdout goes to ``path``; the lines of dqwarp's own CLIs (``[dqwarp...``) also reach the
    terminal. Progress bars (stderr) stay on the terminal."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = self.path.open("a")
        self.stdout = sys.stdout
        self.buffer = ""
        sys.stdout = self
        return self

    def write(self, text: str) -> int:
        self.file.write(text)
        self.buffer += text
        *lines, self.buffer = self.buffer.split("\n")
        for line in lines:
            if line.startswith("[dqwarp"):
                self.stdout.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        self.file.flush()
        self.stdout.flush()

    def __exit__(self, *exc):
        sys.stdout = self.stdout
        self.file.close()
        return False


MAIN_JOB_BENCH = {"levels": (1,), "objects": ("003_cracker_box", "077_rubiks_cube", "006_mustard_bottle", "065-b_cups"),
                  "episodes_per_object": 1, "seeds": (100,)}
"""The main job's small benchmark: level 1, four seen objects, one episode each, reporting seed 100."""
COMMITTED_TEACHER = ("checkpoints", "teacher", "dagger_ee", "dagger.pt")
"""The committed teacher the main job benchmarks, relative to the repository (``checkpoints/teacher/dagger_ee``:
the best so far, a DAgger clone; its ``REPORT.md``)."""


def _main_job_bench(args: argparse.Namespace, root: Path, last: dict) -> None:
    """The main job's end: the scripted oracle and the committed teacher (:data:`COMMITTED_TEACHER`) on a small
    benchmark (:data:`MAIN_JOB_BENCH`), results under ``DIR/bench/<row>/``, and a table of the run."""
    from dqwarp.b1z1_constants import REPO_DIR
    from dqwarp.evaluation import evaluate_bench, source_commit
    from dqwarp.metrics import summarize, write_reports

    rows = [("scripted oracle", "scripted", None)]
    committed = REPO_DIR.joinpath(*COMMITTED_TEACHER)
    if committed.is_file():
        rows.append(("committed teacher", "teacher", committed))
    commit = source_commit()
    lines = ["", "| row | checkpoint | GSR, level 1 | files |", "|---|---|---|---|"]
    for stage in ("llp", "teacher", "student"):
        if last.get(stage) is not None:
            folder = Path(last[stage]).parent
            lines.append(f"| trained {stage} ({args.preset or 'smoke'}) | {last[stage]} | | {folder} |")
    for name, policy, ckpt in rows:
        print(f"[dqwarp.train] main job: {name} on the small benchmark", flush=True)
        with _StageLog(root / "bench.log"):
            records = evaluate_bench(
                policy, num_envs=4, physics=args.physics, policy_checkpoint=ckpt, progress=False,
                **{k: (list(v) if k == "objects" else v) for k, v in MAIN_JOB_BENCH.items()},
            )
        out = root / "bench" / policy
        meta = {
            "command": "python -m dqwarp.train " + " ".join(sys.argv[1:]),
            "commit": commit,
            "policy": policy,
            "policy_checkpoint": str(ckpt) if ckpt else None,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            **MAIN_JOB_BENCH,
        }
        write_reports(summarize(records), out, title=f"main job, {name}", meta=meta, records=records)
        k = sum(r.success for r in records)
        lines.append(f"| {name} | {ckpt or '-'} | {k}/{len(records)} | {out} |")
    print("\n".join(lines), flush=True)
    print(
        f"[dqwarp.train] main job done: logs in {root}/<stage>.log; the benchmark in full: "
        "python -m dqwarp.eval --policy scripted --levels 1 2 3 4 --objects all --episodes-per-object 8 --out DIR",
        flush=True,
    )


if __name__ == "__main__":
    sys.exit(main())
