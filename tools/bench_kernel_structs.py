"""Time kernels in two checkouts, to compare a kernel refactor's speed (same machine, same work).

Each checkout (``--tree DIR``: a git worktree of this repository) runs in its own child processes, which import
``dqwarp`` and ``dqwarp.kernels`` from that folder (not from wherever the installed package points). Children of
the trees alternate (A B A B ...), ``--repeats`` each; the summary gives each tree's median over its repeats.
Every child also hashes what it computed: the trees must agree (same work), or the tool exits 1. Reported: wall
ms and process CPU ms (Warp's CPU kernels run on the calling thread, so CPU time leaves out the waits for a core
on a loaded machine). Suites (``--suite``):

* ``render``: one :class:`dqwarp.world.World` (``--worlds`` worlds on ``--terrain``, objects ``seen``, 10 control
  steps) with the objects placed ``spawn`` (on the platform 2 m ahead) and ``near`` (0.10 m beyond the end
  effector, large in the wrist view); per placement, after one warm-up call each, ``update``
  (:meth:`DepthMaskRenderer.update`, the policy path: poses, projection, culling, object rays, ring buffer,
  stacking; ``--update-frames`` calls) and ``render_full`` (:meth:`DepthMaskRenderer.render_full`, every pixel;
  ``--full-frames`` calls), per call. Hash: the images.
* ``tasks``: the DQ-Bench task (``--worlds`` worlds, level 1, seed 0, the pinned LLP) stepped ``--steps`` times
  with zero actions after one warm-up step; every eager ``wp.launch`` of the task kernels named in
  :data:`TASK_KERNELS` is timed (a CPU launch runs the kernel before it returns), per launch, Python argument
  packing included. Hash: the observations.

Usage::

    python tools/bench_kernel_structs.py --tree /path/to/base --tree . --repeats 5 --json out.json
    python tools/bench_kernel_structs.py --suite tasks --worlds 32 --tree /path/to/base --tree . --repeats 5
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

_PLACEMENTS = ("spawn", "near")

TASK_KERNELS = (
    "compute_locomotion_obs_kernel",
    "compute_locomotion_step_kernel",
    "compute_bench_obs_kernel",
    "compute_outcomes_kernel",
    "compute_hl_rewards_kernel",
)
"""The kernels the ``tasks`` suite times."""


def _import_from(tree: Path) -> None:
    """Import ``dqwarp`` from ``tree/dqwarp`` and ``dqwarp.kernels`` from ``tree/kernels``."""
    import importlib.abc
    import importlib.util

    kernels = str(tree / "kernels")

    class _KernelsFinder(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path=None, target=None):
            if fullname == "dqwarp.kernels":
                return importlib.util.spec_from_file_location(
                    fullname, os.path.join(kernels, "__init__.py"), submodule_search_locations=[kernels]
                )
            return None

    sys.path.insert(0, str(tree))
    sys.meta_path.insert(0, _KernelsFinder())


def _child(args: argparse.Namespace) -> dict:
    """One child's measurements (see the module docstring)."""
    _import_from(args.child)
    from dqwarp.warp_setup import init_warp

    init_warp()
    return _child_tasks(args) if args.suite == "tasks" else _child_render(args)


def _child_tasks(args: argparse.Namespace) -> dict:
    import torch
    import warp as wp

    import dqwarp.kernels.dqbench as kb
    from dqwarp.tasks.dqbench import BenchTask, make_bench_cfg

    task = BenchTask(make_bench_cfg(num_envs=args.worlds, levels=(1,), seed=0))
    actions = torch.zeros(args.worlds, task.num_actions)
    task.step(actions)  # warm-up: loads the modules
    times = {name: [0.0, 0.0, 0] for name in TASK_KERNELS}
    launch = wp.launch

    def timed_launch(kernel, *a, **kw):
        entry = times.get(kernel.key)
        if entry is None:
            return launch(kernel, *a, **kw)
        t0, c0 = time.perf_counter(), time.process_time()
        out = launch(kernel, *a, **kw)
        entry[0] += time.perf_counter() - t0
        entry[1] += time.process_time() - c0
        entry[2] += 1
        return out

    wp.launch = timed_launch
    try:
        digest = hashlib.sha256()
        for _ in range(args.steps):
            obs, rew, _, _ = task.step(actions)
            for k in sorted(obs.keys()):
                digest.update(obs[k].numpy().tobytes())
            digest.update(rew.numpy().tobytes())
    finally:
        wp.launch = launch
    results = {
        name: {"wall_ms": t[0] / t[2] * 1e3, "cpu_ms": t[1] / t[2] * 1e3, "launches": t[2]}
        for name, t in times.items()
        if t[2]
    }
    return {"tree": str(args.child), "kernels": kb.__file__, "results": results, "hash": digest.hexdigest()}


def _child_render(args: argparse.Namespace) -> dict:
    import numpy as np
    import warp as wp

    import dqwarp.kernels.render as kr
    from dqwarp import render as rd
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.world import World, make_world_cfg

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_render import _place_near_gripper

    world = World(
        make_world_cfg(num_worlds=args.worlds, objects="seen", terrain=make_terrain_cfg(mode=args.terrain), seed=0)
    )
    for _ in range(10):
        world.step()
    saved = world.body_q.clone()
    out = {"tree": str(args.child), "kernels": kr.__file__, "results": {}}
    digest = hashlib.sha256()
    for placement in _PLACEMENTS:
        world.body_q.copy_(saved)
        if placement == "near":
            _place_near_gripper(world)
        r = rd.DepthMaskRenderer(world, rd.make_depth_mask_cfg())
        for method, frames in (("update", args.update_frames), ("render_full", args.full_frames)):
            fn = getattr(r, method)
            fn()  # warm-up: loads the module
            wp.synchronize()
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(frames):
                fn()
            wp.synchronize()
            out["results"][f"{placement}/{method}"] = {
                "wall_ms": (time.perf_counter() - t0) / frames * 1e3,
                "cpu_ms": (time.process_time() - c0) / frames * 1e3,
                "frames": frames,
            }
        for a in (r.images, r.depth, r.label, r.frame):
            digest.update(np.ascontiguousarray(a.numpy()).tobytes())
    out["hash"] = digest.hexdigest()
    return out


def _commit(tree: Path) -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=tree, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=tree, capture_output=True, text=True)
    except OSError:
        return ""
    return rev.stdout.strip() + ("+modified" if dirty.stdout.strip() else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--tree", type=Path, action="append", help="a checkout to time (give two or more)")
    parser.add_argument("--suite", choices=("render", "tasks"), default="render", help="what to time")
    parser.add_argument("--steps", type=int, default=10, help="tasks: timed task steps per child")
    parser.add_argument("--repeats", type=int, default=5, help="child processes per tree")
    parser.add_argument("--worlds", type=int, default=64, help="worlds")
    parser.add_argument("--terrain", choices=("flat", "rough"), default="rough", help="terrain")
    parser.add_argument("--update-frames", type=int, default=20, help="timed update() calls per child")
    parser.add_argument("--full-frames", type=int, default=3, help="timed render_full() calls per child")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        print(json.dumps(_child(args)))
        return 0
    trees = [t.resolve() for t in args.tree or []]
    if len(trees) < 2:
        parser.error("give two or more --tree")
    runs = {str(t): [] for t in trees}
    common = [
        f"--suite={args.suite}",
        f"--steps={args.steps}",
        f"--worlds={args.worlds}",
        f"--terrain={args.terrain}",
        f"--update-frames={args.update_frames}",
        f"--full-frames={args.full_frames}",
    ]
    for k in range(args.repeats):
        for t in trees:
            proc = subprocess.run(
                [sys.executable, __file__, "--child", str(t), *common],
                capture_output=True,
                text=True,
                cwd=t,
            )
            if proc.returncode != 0:
                sys.stderr.write(proc.stderr)
                return proc.returncode
            res = json.loads(proc.stdout.strip().splitlines()[-1])
            runs[str(t)].append(res)
            print(f"repeat {k} {t}: " + json.dumps(res["results"]), flush=True)
    summary = {}
    for t in trees:
        rs = runs[str(t)]
        summary[str(t)] = {
            "commit": _commit(t),
            "hash": sorted({r["hash"] for r in rs}),
            "median": {
                key: {unit: statistics.median(r["results"][key][unit] for r in rs) for unit in ("wall_ms", "cpu_ms")}
                for key in rs[0]["results"]
            },
        }
    doc = {
        "command": "python tools/bench_kernel_structs.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at the end",
        "summary": summary,
        "runs": runs,
    }
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
    base = str(trees[0])
    for t in trees:
        s = summary[str(t)]
        cells = ", ".join(
            f"{key} {v['cpu_ms']:.2f} ms cpu ({v['cpu_ms'] / summary[base]['median'][key]['cpu_ms']:.3f}x) "
            f"{v['wall_ms']:.2f} ms wall"
            for key, v in s["median"].items()
        )
        print(f"{t} ({s['commit']}): {cells}")
    hashes = {h for s in summary.values() for h in s["hash"]}
    if len(hashes) != 1:
        print(f"the trees' results differ: {sorted(hashes)}", file=sys.stderr)
        return 1
    print(f"results identical across trees and repeats (sha256 {hashes.pop()[:12]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
