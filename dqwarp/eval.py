"""``python -m dqwarp.eval``: evaluation CLIs.

``--stage bench`` (default) runs DQ-Bench episodes of a high-level policy (``--policy scripted``, or ``--policy
teacher --checkpoint PATH``) at the given levels, splits and seeds and writes ``results.json``, ``results.md``,
``results.csv`` and plots (``dqwarp.metrics``). ``--stage llp`` evaluates the low-level policy's tracking on fixed
seeds: base forward velocity and yaw rate against their commands, the end-effector against its goal (standing and
walking), falls. Writes a JSON report. ``--set KEY=VALUE`` evaluates under changed task fields (a diagnostic,
e.g. the domain randomisation fixed; the report lists them under ``"overrides"``).

The evaluations themselves, and the definitions of the LLP metrics the report holds, are in
:mod:`dqwarp.evaluation`; the benchmark's metrics in :mod:`dqwarp.metrics` (docs/metrics.md). This module parses
and checks the arguments (refusing before anything heavy is imported), calls them and writes the files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dqwarp.cli import (
    ArgumentParser,
    UsageError,
    at_least,
    checked_physics,
    checkpoint_file,
    cli_main,
    empty_folder,
    json_file,
    object_ids,
)
from dqwarp.evaluation import REPORTING_SEEDS, evaluate_bench, evaluate_llp, file_sha256, source_commit
from dqwarp.physics import add_physics_argument
from dqwarp.policies.llp import BENCH_LLP_CHECKPOINT, DEFAULT_LLP_CHECKPOINT
from dqwarp.solver_warnings import VERBOSE_HELP, solver_warnings

__all__ = ["main"]


def _check_args(args: argparse.Namespace) -> None:
    """Refuse what the parser's types and choices cannot see, before anything is imported or built: the physics on
    the device, the LLP checkpoint (missing, truncated, not a checkpoint; the ``config.json`` beside it unreadable),
    the benchmark's objects, levels and ``--out`` folder (it must be empty unless ``--overwrite``). Sets
    ``args.physics`` (resolved) and ``args.objects_arg`` (a split or a tuple of YCB ids).

    Raises:
        UsageError: naming the argument or file.
    """
    args.physics = checked_physics(args.physics, "cpu")
    bench = args.stage == "bench"
    if not bench and (args.expert or args.task):
        raise UsageError("--expert and --task are options of the benchmark (--stage bench)")
    if bench and args.episodes is not None:
        raise UsageError(
            "--episodes is the LLP evaluation's; the benchmark runs --episodes-per-object episodes of every "
            "(level, object) pair"
        )
    ckpt = args.checkpoint or (BENCH_LLP_CHECKPOINT if bench else DEFAULT_LLP_CHECKPOINT)
    checkpoint_file(ckpt)
    if ckpt.with_name("config.json").exists():
        json_file(ckpt.with_name("config.json"), "the checkpoint's training config")
    if not bench:
        return
    bad = [lv for lv in args.levels if lv not in (0, 1, 2, 3, 4)]
    if bad:
        raise UsageError(f"--levels: unknown level(s) {bad}; valid are 0 (static), 1, 2, 3, 4")
    if args.platform_distance < 0.5:
        raise UsageError(
            f"--platform-distance must be >= 0.5 m (the robot's half length), got {args.platform_distance}"
        )
    if len(args.objects) == 1 and args.objects[0] in ("seen", "unseen", "all"):
        args.objects_arg = args.objects[0]
    else:
        from dqwarp.objects import get_object

        args.objects_arg = object_ids(args.objects)
        splits = sorted({get_object(o).split for o in args.objects_arg})
        if len(splits) > 1:
            raise UsageError(f"--objects {' '.join(args.objects_arg)} mix the splits {splits}: pass ids of one split")
    if args.out is None:
        raise UsageError("--out DIR is required for the benchmark")
    empty_folder(args.out, "--out", overwrite=args.overwrite)


@cli_main("eval")
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser("eval", description=__doc__.splitlines()[0])
    ap.add_argument("--stage", choices=("llp", "bench"), default="bench", help="what to evaluate")
    ap.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help=f"llp: the LLP checkpoint (default {DEFAULT_LLP_CHECKPOINT}); bench with --policy scripted: the LLP "
        f"(default the pinned {BENCH_LLP_CHECKPOINT}); bench with --policy teacher or student: its model_<it>.pt (the "
        "LLP is the one its run trained on, named in its config.json)",
    )
    ap.add_argument(
        "--episodes",
        type=at_least(1),
        default=None,
        help="llp: episodes of 10 s (default 256); bench: use --episodes-per-object",
    )
    ap.add_argument(
        "--episodes-per-object",
        type=at_least(1),
        default=1,
        help="bench: episodes per (level, object) pair, per split and seed (the schedule's unit)",
    )
    ap.add_argument("--num-envs", type=at_least(1), default=None, help="parallel worlds (default: llp 64, bench 32)")
    ap.add_argument("--seed", type=int, default=0, help="llp: seed of terrain, commands and resets")
    ap.add_argument(
        "--policy",
        choices=("scripted", "teacher", "student"),
        default="scripted",
        help="bench: 'scripted' (the privileged expert), 'teacher' (a trained teacher, --checkpoint PATH) or "
        "'student' (a distilled vision student, --checkpoint PATH; the cameras are rendered)",
    )
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3, 4], help="bench: platform levels (0-4)")
    ap.add_argument(
        "--objects",
        nargs="+",
        default=["seen"],
        help="bench: object split (seen, unseen, all) or YCB ids of one split (a diagnostic subset)",
    )
    ap.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=list(REPORTING_SEEDS),
        help="bench: seeds (mean and std over them); tables use reporting seeds >= 100, tuning seeds 0-99",
    )
    ap.add_argument("--out", type=Path, default=None, help="bench: output folder for results.{json,md,csv} and plots")
    ap.add_argument(
        "--overwrite", action="store_true", help="bench: write into an --out folder that already holds files"
    )
    ap.add_argument("--terrain", choices=("flat", "rough"), default="rough", help="terrain")
    ap.add_argument(
        "--platform-distance",
        type=float,
        default=2.0,
        help="bench: platform start ahead of the robot [m]; the benchmark's 2, closer isolates grasping (diagnostic)",
    )
    ap.add_argument(
        "--harness",
        action="store_true",
        help="bench: hold the trunk still with a PD wrench, leaving only the grasp (diagnostic, not the benchmark)",
    )
    ap.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a field of the low-level task (LocomotionConfig; JSON value; a diagnostic: llp, on top of the "
        "checkpoint's trained fields, e.g. --set motor_strength=[1.3,1.3]; bench, of the benchmark's low-level task)",
    )
    ap.add_argument(
        "--expert",
        action="append",
        metavar="KEY=VALUE",
        help="bench: override a scripted-expert field (dqwarp.policies.scripted.ExpertConfig; JSON value)",
    )
    ap.add_argument(
        "--task",
        action="append",
        metavar="KEY=VALUE",
        help="bench: override a field of the benchmark task (dqwarp.tasks.dqbench.BenchConfig; JSON value), e.g. "
        "--task gripper_open=-1.0",
    )
    ap.add_argument("--json", type=Path, default=None, help="write the report here")
    add_physics_argument(ap)
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)
    args = ap.parse_args(argv)
    _check_args(args)
    from dqwarp.warp_setup import init_warp

    init_warp(verbose=args.verbose)
    with solver_warnings("eval", verbose=args.verbose):
        return _main_bench(args) if args.stage == "bench" else _main_llp(args)


def _main_llp(args: argparse.Namespace) -> int:
    from dqwarp.tasks.locomotion import LocomotionConfig
    from dqwarp.train import parse_overrides

    overrides = parse_overrides(args.set, LocomotionConfig)
    episodes = 256 if args.episodes is None else args.episodes
    report = evaluate_llp(
        args.checkpoint or DEFAULT_LLP_CHECKPOINT,
        episodes=episodes,
        num_envs=args.num_envs or 64,
        seed=args.seed,
        terrain=args.terrain,
        overrides=overrides,
        physics=args.physics,
        progress=not args.no_progress,
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1, default=str) + "\n")
    # the per-episode sums (768 numbers for 256 episodes) only in the file
    print(json.dumps({k: v for k, v in report.items() if k != "per_episode"}, indent=1, default=str))
    return 0


def _main_bench(args) -> int:
    import time

    from dqwarp.metrics import summarize, write_reports

    objects = args.objects_arg  # checked by _check_args
    from dqwarp.policies.scripted import ExpertConfig
    from dqwarp.tasks.dqbench import BenchConfig
    from dqwarp.tasks.locomotion import LocomotionConfig
    from dqwarp.train import parse_overrides

    expert_overrides = parse_overrides(args.expert, ExpertConfig, flag="--expert")
    low_overrides = parse_overrides(args.set, LocomotionConfig)
    bench_overrides = parse_overrides(args.task, BenchConfig, flag="--task")
    t0 = time.time()
    commit = source_commit()  # provenance taken before the run
    policy_checkpoint = None
    llp_arg = args.checkpoint
    if args.policy in ("teacher", "student"):
        from dqwarp.policies.teacher import run_config

        if args.checkpoint is None:
            raise SystemExit(f"--policy {args.policy} needs --checkpoint PATH (a model_<it>.pt of a {args.policy} run)")
        if expert_overrides:
            raise SystemExit(f"--expert changes the scripted expert; it does not apply to --policy {args.policy}")
        try:
            run_cfg = run_config(args.checkpoint, args.policy)
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(f"--checkpoint: {e}") from None
        policy_checkpoint = args.checkpoint
        trained_llp = run_cfg["task"].get("llp_checkpoint")
        llp_arg = Path(trained_llp) if trained_llp else None
    llp = Path(llp_arg or BENCH_LLP_CHECKPOINT)
    llp_sha = file_sha256(llp) if llp.is_file() else None
    records = evaluate_bench(
        args.policy,
        levels=tuple(args.levels),
        objects=objects,
        episodes_per_object=args.episodes_per_object,
        seeds=tuple(args.seeds),
        num_envs=args.num_envs or 32,
        llp_checkpoint=llp_arg,
        platform_distance=args.platform_distance,
        terrain=args.terrain,
        harness=args.harness,
        low_overrides=low_overrides,
        expert_overrides=expert_overrides,
        bench_overrides=bench_overrides,
        physics=args.physics,
        policy_checkpoint=policy_checkpoint,
        progress=not args.no_progress,
    )
    summary = summarize(records)
    meta = {
        "command": "python -m dqwarp.eval " + " ".join(sys.argv[1:]),
        "commit": commit,
        "policy": args.policy,
        "policy_checkpoint": str(policy_checkpoint) if policy_checkpoint else None,
        "policy_checkpoint_sha256": file_sha256(Path(policy_checkpoint)) if policy_checkpoint else None,
        "llp_checkpoint": str(llp),
        "llp_checkpoint_sha256": llp_sha,
        "platform_distance_m": args.platform_distance,
        "terrain": args.terrain,
        "harness": args.harness,
        "episodes_per_object": args.episodes_per_object,
        "num_envs": args.num_envs or 32,
        "tuning_seeds_used": sorted(sd for sd in args.seeds if sd < min(REPORTING_SEEDS)),
        "low_overrides": low_overrides,
        "physics": args.physics,
        "expert_overrides": expert_overrides,
        "bench_overrides": bench_overrides,
        "wall_s": round(time.time() - t0, 1),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    paths = write_reports(summary, args.out, title=f"DQ-Bench, policy {args.policy}", meta=meta, records=records)
    print(json.dumps({k: str(v) for k, v in paths.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
