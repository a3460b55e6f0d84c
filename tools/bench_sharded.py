"""Env-steps/s of the low-level task in one process (``LocomotionTask``) against P worker processes (``ShardedTask``).

Both variants are built side by side for each world count and timed in alternation (single, sharded, single, ...)
with the same random actions, so that a change of the machine's load hits both alike; each number is the median
of ``--repeats`` timed runs of ``--steps`` control steps after ``--warmup`` steps. Prints a JSON report and a
one-line summary; writes the report to ``--out`` only when asked. The load average before and after is part of
the report: another busy process on the machine distorts the numbers (the sharded variant most).

    python tools/bench_sharded.py                       # 64 and 128 worlds, 2 workers
    python tools/bench_sharded.py --out docs/bench_sharded.json
    python tools/bench_sharded.py --test                # a few seconds of checks, tiny sizes
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path


def _time_steps(task, actions, steps: int) -> float:
    """Seconds for ``steps`` control steps."""
    t0 = time.perf_counter()
    for i in range(steps):
        task.step(actions[i % len(actions)])
    return time.perf_counter() - t0


def bench(num_envs: int, workers: int, steps: int, warmup: int, repeats: int, seed: int, terrain: str) -> dict:
    import torch

    from dqwarp.sharded import ShardedTask
    from dqwarp.tasks.locomotion import LocomotionTask, make_locomotion_cfg
    from dqwarp.terrain import make_terrain_cfg

    cfg = make_locomotion_cfg(num_envs=num_envs, seed=seed, terrain=make_terrain_cfg(mode=terrain))
    gen = torch.Generator().manual_seed(seed)
    actions = [torch.rand(num_envs, 12, generator=gen) * 2 - 1 for _ in range(16)]
    t0 = time.perf_counter()
    single = LocomotionTask(cfg)
    build_single = time.perf_counter() - t0
    t0 = time.perf_counter()
    sharded = ShardedTask(cfg, workers=workers)
    build_sharded = time.perf_counter() - t0
    try:
        _time_steps(single, actions, warmup)
        _time_steps(sharded, actions, warmup)
        runs = {"single": [], "sharded": []}
        for _ in range(repeats):
            runs["single"].append(num_envs * steps / _time_steps(single, actions, steps))
            runs["sharded"].append(num_envs * steps / _time_steps(sharded, actions, steps))
    finally:
        sharded.close()
        del single
    med = {k: statistics.median(v) for k, v in runs.items()}
    return {
        "num_envs": num_envs,
        "workers": workers,
        "single_env_steps_per_s": round(med["single"], 1),
        "sharded_env_steps_per_s": round(med["sharded"], 1),
        "ratio": round(med["sharded"] / med["single"], 3),
        "single_runs": [round(x, 1) for x in runs["single"]],
        "sharded_runs": [round(x, 1) for x in runs["sharded"]],
        "build_s": {"single": round(build_single, 1), "sharded": round(build_sharded, 1)},
    }


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--num-envs", type=int, nargs="+", default=[64, 128], help="world counts to measure")
    ap.add_argument("--workers", type=int, default=2, help="worker processes of the sharded variant (0: one per core)")
    ap.add_argument("--steps", type=int, default=30, help="control steps per timed run")
    ap.add_argument("--warmup", type=int, default=5, help="untimed control steps before the timed runs")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per variant (the median is reported)")
    ap.add_argument("--seed", type=int, default=0, help="task seed")
    ap.add_argument("--terrain", choices=("rough", "flat"), default="rough", help="terrain of the task")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON report here")
    ap.add_argument("--test", action="store_true", help="tiny sizes and behavioural checks only (seconds)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from dqwarp.sharded import resolve_workers

    workers = resolve_workers(args.workers)
    if args.test:
        args.num_envs, args.steps, args.warmup, args.repeats = [2 * workers], 3, 1, 1
    load_before = os.getloadavg()
    t0 = time.time()
    results = [
        bench(n, workers, args.steps, args.warmup, args.repeats, args.seed, args.terrain) for n in args.num_envs
    ]
    report = {
        "benchmark": "bench_sharded",
        "what": "control steps x worlds per second, LocomotionTask (1 process) vs ShardedTask (worker processes), "
        "random actions, median of repeats",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "python": sys.version.split()[0]},
        "load_avg_1_5_15_before": [round(x, 2) for x in load_before],
        "load_avg_1_5_15_after": [round(x, 2) for x in os.getloadavg()],
        "settings": {"steps": args.steps, "warmup": args.warmup, "repeats": args.repeats, "seed": args.seed,
                     "terrain": args.terrain},
        "wall_s": round(time.time() - t0, 1),
        "results": results,
    }
    print(json.dumps(report, indent=1))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    parts = [
        f"N={r['num_envs']}: 1 process {r['single_env_steps_per_s']:.0f}, {r['workers']} workers "
        f"{r['sharded_env_steps_per_s']:.0f} env-steps/s ({r['ratio']:.2f}x)"
        for r in results
    ]
    load = report["load_avg_1_5_15_before"][0]
    print(f"bench_sharded: {'; '.join(parts)} [load avg {load:.2f} on {os.cpu_count()} cores]")
    if args.test:
        assert all(r["single_env_steps_per_s"] > 0 and r["sharded_env_steps_per_s"] > 0 for r in results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
