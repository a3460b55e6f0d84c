"""Simulation throughput of the tasks on the CPU, against plain MuJoCo C on the same physics, in one run.

For each world count N of ``--worlds`` the tool builds the low-level task (``LocomotionTask``, with the trained
LLP's task settings from the ``config.json`` beside ``--checkpoint``) and measures, every rate the median over
``--repeats`` timed runs after ``--warmup`` untimed steps:

* **low level, with policy, 1 process**: control steps of ``LocomotionTask.step`` (20 ms = 4 physics steps of
  5 ms, arm IK per physics step, reward / termination / reset / observation kernels) each preceded by one
  inference of the committed LLP (``dqwarp.eval.load_llp_policy``, an rsl-rl MLP in torch);
* **physics only**: the task's captured Warp graph (``task.world.step()``: 4 x (IK kernel + mujoco_warp step) +
  state gather) replayed alone, from the reset state at rest with the default joint targets: the like-for-like
  counterpart of the MuJoCo C rollout. The same graph's share inside the with-policy loop is also reported
  (``physics_in_loop``);
* **low level, with policy, sharded** over ``--workers`` P processes (``dqwarp.sharded.ShardedTask``; the policy
  runs in the parent on all N worlds, as in training), when P > 1; timed in alternation with the single-process
  runs so that a change of the machine's load hits both alike;
* **high level**: ``BenchTask.step`` (platform + object worlds; one step = 7 or 8 low-level steps with the frozen
  LLP inside) at the same N, with zero actions or the scripted expert (``--hl-policy``; the expert's own time is
  not counted), 1 process;
* **MuJoCo C**: the MjModel Newton builds for the low-level task's world (``world.solver.mj_model``, world 0's
  terrain copied in) rolled out by ``mujoco.rollout`` on ``--mujoco-threads`` threads for N trajectories from
  the reset state with ctrl = the default targets; ``tools/bench_world.py``'s :func:`bench_mujoco_c` (imported).
  One env-step = 4 physics steps. The per-world domain randomisation (added mass, friction) lives in the Warp
  model only, so MuJoCo C steps world 0's nominal robot.

env-steps/s = N x control steps / wall seconds. ``cpu_env_steps_per_s`` divides by this process's CPU time
instead (all its threads; it is less sensitive to other processes but counts torch's threads too).

Run ``python tools/bench_throughput.py [--worlds 64 256] [--repeats 3] [--steps 50] [--hl-steps 10] [--workers 2]
[--json docs/bench_throughput.json]``; it prints the JSON and a one-line summary at the end.

JSON keys (top level):

* ``benchmark``: ``"bench_throughput"``; ``command``: the command line; ``date``: UTC time of the start.
* ``machine``: ``platform``, ``cpu_count`` (``os.cpu_count()``), ``cpus_available`` (this process's affinity),
  ``python``; ``load_avg_before`` / ``load_avg_after``: ``os.getloadavg()`` (1, 5, 15 min) around the whole run.
* ``versions``: ``warp``, ``newton``, ``mujoco``, ``torch``, ``rsl_rl``.
* ``settings``: ``worlds``, ``repeats``, ``steps`` (control steps per timed run), ``hl_steps`` (high-level steps
  per timed run), ``warmup``, ``workers``, ``mujoco_threads``, ``torch_threads`` (of this process), ``terrain``,
  ``seed``, ``hl_policy``, ``checkpoint``, ``dt``, ``substeps``.
* ``total_s``: wall seconds of the run.
* ``results``: one object per world count, with

  * ``worlds``: N; ``build_s``: seconds to build ``low_level`` (single), ``sharded``, ``high_level`` tasks.
  * ``low_level``: the single-process task with policy: ``env_steps_per_s``, ``cpu_env_steps_per_s``,
    ``ms_per_step`` (wall ms per control step of all N worlds), ``policy_ms_per_step`` (the LLP inference's share),
    ``repeats_env_steps_per_s`` (every timed run).
  * ``physics_only``: the graph replay alone from rest: ``env_steps_per_s``, ``cpu_env_steps_per_s``,
    ``ms_per_step``, ``repeats_env_steps_per_s``, ``standing`` (``base_z_mean``, ``up_z_min``,
    ``nonfinite_worlds`` after the timed steps, a sanity check).
  * ``physics_in_loop``: the graph replay inside the with-policy runs: ``env_steps_per_s``, ``ms_per_step``,
    ``share_of_step`` (its fraction of the with-policy wall time).
  * ``sharded``: ``workers``, ``shards`` (worlds per worker), ``env_steps_per_s``, ``ms_per_step``,
    ``repeats_env_steps_per_s``; ``null`` when ``--workers`` is 1 or N < P.
  * ``high_level``: ``hl_steps_per_s`` (N x high-level steps / s), ``ll_env_steps_per_s`` (the same in low-level
    control steps: x the mean of ``ll_steps``), ``ms_per_hl_step``, ``ll_steps_per_hl_step``,
    ``repeats_hl_steps_per_s``, ``episodes_finished`` (during the timed runs); ``null`` with ``--skip-hl``.
  * ``mujoco_c``: ``bench_world.bench_mujoco_c``'s object: ``nthread``, ``physics_steps``, ``physics_steps_per_s``,
    ``env_steps_per_s``, ``cpu_physics_steps_per_s``, ``base_z_mean``, ``up_z_min``, ``finite``,
    ``terrain_from_world_0``.
  * ``ratios``: ``physics_only_over_mujoco_c``, ``with_policy_over_mujoco_c`` (single process),
    ``sharded_with_policy_over_mujoco_c``, ``sharded_over_single`` (``null`` without sharding),
    ``hl_ll_env_steps_over_low_level`` (high-level task in low-level steps over the low-level task, both with
    policy).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for _p in (REPO, REPO / "tools"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from bench_world import _standing, bench_mujoco_c  # noqa: E402  (tools/bench_world.py)

DEFAULT_CHECKPOINT = REPO / "checkpoints" / "llp" / "model.pt"


# ----------------------------------------------------------------------------------------------- helpers
def median(xs) -> float:
    return float(statistics.median(xs))


def rnd(x: float, nd: int = 1) -> float:
    return round(float(x), nd)


@contextlib.contextmanager
def quiet():
    """Send stdout to stderr, Python's and file descriptor 1 (rsl-rl prints the policy network when loading it,
    MuJoCo-Warp's kernels print solver warnings with the C library's printf; stdout is the JSON)."""
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        libc.fflush(None)  # what the kernels printed goes to stderr before fd 1 is restored
        os.dup2(saved, 1)
        os.close(saved)


def sync() -> None:
    import warp as wp

    wp.synchronize()


def low_level_cfg(n: int, checkpoint: Path, terrain: str, seed: int):
    """The low-level task at N worlds with the checkpoint's trained task settings (as ``evaluate_llp``)."""
    from dqwarp.eval import trained_task_overrides
    from dqwarp.tasks.locomotion import make_locomotion_cfg
    from dqwarp.terrain import make_terrain_cfg

    return make_locomotion_cfg(
        **trained_task_overrides(checkpoint), num_envs=n, seed=seed, terrain=make_terrain_cfg(mode=terrain)
    )


def bench_task_cfg(n: int, checkpoint: Path, terrain: str, seed: int):
    """The high-level task at N worlds, levels 1-4 cycled over the worlds, on ``terrain``."""
    import dataclasses

    from dqwarp.tasks.dqbench import BenchConfig, make_bench_cfg
    from dqwarp.terrain import make_terrain_cfg

    low = dataclasses.replace(BenchConfig().low, terrain=make_terrain_cfg(mode=terrain))
    return make_bench_cfg(num_envs=n, seed=seed, levels=(1, 2, 3, 4), llp_checkpoint=str(checkpoint), low=low)


class StepTimer:
    """Wraps a callable; accumulates its wall seconds in ``.total`` (synchronising Warp before and after)."""

    def __init__(self, fn):
        self.fn, self.total, self.calls = fn, 0.0, 0

    def __call__(self, *a, **k):
        sync()
        t0 = time.perf_counter()
        out = self.fn(*a, **k)
        sync()
        self.total += time.perf_counter() - t0
        self.calls += 1
        return out


def run_with_policy(task, policy, steps: int, physics: StepTimer | None = None, pol: StepTimer | None = None):
    """``steps`` control steps of ``task`` with one policy inference each; returns (wall s, CPU s)."""
    import torch

    obs = task.get_observations()
    sync()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        with torch.inference_mode():
            actions = policy(obs) if pol is None else pol(obs)
        obs, _, _, _ = task.step(actions)
    sync()
    return time.perf_counter() - t0, time.process_time() - c0


def rate(n: int, steps: int, seconds: float) -> float:
    return n * steps / seconds if seconds > 0 else float("nan")


# ----------------------------------------------------------------------------------------------- one N
def bench_low_level(n: int, args, row: dict) -> None:
    import numpy as np
    import warp as wp

    from dqwarp.eval import load_llp_policy
    from dqwarp.sharded import ShardedTask
    from dqwarp.tasks.locomotion import LocomotionTask

    cfg = low_level_cfg(n, args.checkpoint, args.terrain, args.seed)
    t0 = time.perf_counter()
    task = LocomotionTask(cfg)
    row["build_s"]["low_level"] = rnd(time.perf_counter() - t0)
    policy = load_llp_policy(task, args.checkpoint)
    sharded = None
    if args.workers > 1 and n >= args.workers:
        t0 = time.perf_counter()
        sharded = ShardedTask(cfg, workers=args.workers)
        row["build_s"]["sharded"] = rnd(time.perf_counter() - t0)
    try:
        world = task.world
        physics = StepTimer(world.step)
        pol = StepTimer(policy)
        world.step = physics  # instance attribute: LocomotionTask.step's ``w.step()`` now goes through the timer
        run_with_policy(task, policy, args.warmup)
        if sharded is not None:
            run_with_policy(sharded, policy, args.warmup)
        walls, cpus, phys, pols, sh_walls = [], [], [], [], []
        for _ in range(args.repeats):
            physics.total = pol.total = 0.0
            w, c = run_with_policy(task, policy, args.steps, physics, pol)
            walls.append(w)
            cpus.append(c)
            phys.append(physics.total)
            pols.append(pol.total)
            if sharded is not None:
                sh_walls.append(run_with_policy(sharded, policy, args.steps)[0])
        del world.step  # back to the class's method
        s = args.steps
        row["low_level"] = {
            "env_steps_per_s": rnd(rate(n, s, median(walls))),
            "cpu_env_steps_per_s": rnd(rate(n, s, median(cpus))),
            "ms_per_step": rnd(1e3 * median(walls) / s, 3),
            "policy_ms_per_step": rnd(1e3 * median(pols) / s, 3),
            "repeats_env_steps_per_s": [rnd(rate(n, s, w)) for w in walls],
        }
        row["physics_in_loop"] = {
            "env_steps_per_s": rnd(rate(n, s, median(phys))),
            "ms_per_step": rnd(1e3 * median(phys) / s, 3),
            "share_of_step": rnd(median(p / w for p, w in zip(phys, walls, strict=True)), 3),
        }
        if sharded is not None:
            row["sharded"] = {
                "workers": sharded.workers,
                "shards": [c for _, c in sharded.shards],
                "env_steps_per_s": rnd(rate(n, s, median(sh_walls))),
                "ms_per_step": rnd(1e3 * median(sh_walls) / s, 3),
                "repeats_env_steps_per_s": [rnd(rate(n, s, w)) for w in sh_walls],
            }
        else:
            row["sharded"] = None
    finally:
        if sharded is not None:
            sharded.close()

    # physics only and MuJoCo C, both from the reset state at rest (as tools/bench_world.py)
    all_mask = wp.array(np.ones(n, dtype=bool), dtype=wp.bool, device=world.device)
    world.joint_target[:] = world.default_dof_pos  # default targets (the arm's are rewritten by the IK in the graph)
    world.reset(all_mask, resample_terrain=False)
    world.step()  # the solver's ctrl, which the MuJoCo C rollout copies, now holds these targets
    world.reset(all_mask, resample_terrain=False)
    row["mujoco_c"] = bench_mujoco_c(world, args.steps, args.repeats, args.mujoco_threads, args.terrain)
    walls, cpus = [], []
    for _ in range(args.repeats):
        world.reset(all_mask, resample_terrain=False)
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(args.steps):
            world.step()
        sync()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    row["physics_only"] = {
        "env_steps_per_s": rnd(rate(n, args.steps, median(walls))),
        "cpu_env_steps_per_s": rnd(rate(n, args.steps, median(cpus))),
        "ms_per_step": rnd(1e3 * median(walls) / args.steps, 3),
        "repeats_env_steps_per_s": [rnd(rate(n, args.steps, w)) for w in walls],
        "standing": _standing(world),
    }
    row["_dt"] = (world.cfg.dt, world.cfg.substeps)


def bench_high_level(n: int, args, row: dict) -> None:
    import torch

    from dqwarp.tasks.dqbench import BenchTask

    cfg = bench_task_cfg(n, args.checkpoint, args.terrain, args.seed)
    t0 = time.perf_counter()
    task = BenchTask(cfg)
    row["build_s"]["high_level"] = rnd(time.perf_counter() - t0)
    if args.hl_policy == "scripted":
        from dqwarp.policies.scripted import ScriptedExpert

        expert = ScriptedExpert(task.num_envs, task.num_grasps)
    else:
        expert = None
    zeros = torch.zeros(n, task.num_actions)
    obs = task.get_observations()

    def run(steps: int) -> tuple[float, int, int]:
        """Seconds inside ``task.step`` only, low-level steps done, episodes finished."""
        nonlocal obs
        spent, ll, eps = 0.0, 0, 0
        for _ in range(steps):
            if expert is not None:
                with torch.inference_mode():
                    actions = expert(obs)
            else:
                actions = zeros
            ll += cfg.ll_steps[task._hl_step % len(cfg.ll_steps)]
            sync()
            t0 = time.perf_counter()
            obs, _, dones, _ = task.step(actions)
            sync()
            spent += time.perf_counter() - t0
            if expert is not None:
                expert.reset(dones)
            eps += int(dones.sum())
        return spent, ll, eps

    run(args.hl_warmup)
    walls, lls, eps = [], [], 0
    for _ in range(args.repeats):
        w, ll, e = run(args.hl_steps)
        walls.append(w)
        lls.append(ll)
        eps += e
    s = args.hl_steps
    ll_per_hl = sum(lls) / (s * len(lls))
    row["high_level"] = {
        "hl_steps_per_s": rnd(rate(n, s, median(walls)), 2),
        "ll_env_steps_per_s": rnd(rate(n, s, median(walls)) * ll_per_hl),
        "ms_per_hl_step": rnd(1e3 * median(walls) / s, 2),
        "ll_steps_per_hl_step": rnd(ll_per_hl, 3),
        "repeats_hl_steps_per_s": [rnd(rate(n, s, w), 2) for w in walls],
        "episodes_finished": eps,
    }


def ratios(row: dict) -> dict:
    def q(a, b):
        return round(a / b, 3) if a is not None and b else None

    mj = row["mujoco_c"]["env_steps_per_s"]
    ll = row["low_level"]["env_steps_per_s"]
    sh = row["sharded"]["env_steps_per_s"] if row["sharded"] else None
    hl = row["high_level"]["ll_env_steps_per_s"] if row["high_level"] else None
    return {
        "physics_only_over_mujoco_c": q(row["physics_only"]["env_steps_per_s"], mj),
        "with_policy_over_mujoco_c": q(ll, mj),
        "sharded_with_policy_over_mujoco_c": q(sh, mj),
        "sharded_over_single": q(sh, ll),
        "hl_ll_env_steps_over_low_level": q(hl, ll),
    }


# ----------------------------------------------------------------------------------------------- main
def _versions() -> dict:
    import mujoco
    import newton
    import torch
    import warp as wp

    try:
        from importlib.metadata import version

        rsl = version("rsl-rl-lib")
    except Exception:
        rsl = "?"
    return {
        "warp": wp.__version__,
        "newton": getattr(newton, "__version__", "?"),
        "mujoco": mujoco.__version__,
        "torch": torch.__version__,
        "rsl_rl": rsl,
    }


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--worlds", type=int, nargs="+", default=[64, 256], help="world counts to measure")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per figure (medians are reported)")
    ap.add_argument("--steps", type=int, default=50, help="control steps per timed run (low level, physics, C)")
    ap.add_argument("--warmup", type=int, default=5, help="untimed control steps before the timed runs")
    ap.add_argument("--hl-steps", type=int, default=10, help="high-level steps per timed run")
    ap.add_argument("--hl-warmup", type=int, default=1, help="untimed high-level steps before the timed runs")
    ap.add_argument("--hl-policy", choices=("scripted", "zero"), default="scripted", help="high-level actions")
    ap.add_argument("--skip-hl", action="store_true", help="leave out the high-level task")
    ap.add_argument("--workers", type=int, default=2, help="processes of the sharded variant (1: none; 0: per core)")
    ap.add_argument("--mujoco-threads", type=int, default=2, help="threads of the mujoco.rollout reference")
    ap.add_argument("--torch-threads", type=int, default=0, help="torch threads of this process (0: torch default)")
    ap.add_argument("--terrain", choices=("rough", "flat"), default="rough", help="terrain of both tasks")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT, help="LLP checkpoint")
    ap.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if min(args.worlds) < 1 or args.repeats < 1 or args.steps < 1 or args.hl_steps < 1 or args.warmup < 0:
        ap.error("--worlds, --repeats, --steps and --hl-steps must be positive")
    if not args.checkpoint.is_file():
        ap.error(f"LLP checkpoint not found: {args.checkpoint}")
    import torch
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    from dqwarp.sharded import resolve_workers

    args.workers = resolve_workers(args.workers)
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)

    load_before = [round(x, 2) for x in os.getloadavg()]
    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    t_start = time.perf_counter()
    rows = []
    dt = substeps = None
    with quiet():
        for n in args.worlds:
            row = {"worlds": n, "build_s": {}}
            bench_low_level(n, args, row)
            dt, substeps = row.pop("_dt")
            row["high_level"] = None
            if not args.skip_hl:
                bench_high_level(n, args, row)
            row["ratios"] = ratios(row)
            rows.append(row)
            print(f"[bench_throughput] {n} worlds done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr,
                  flush=True)
    try:
        cpus_available = len(os.sched_getaffinity(0))
    except AttributeError:
        cpus_available = os.cpu_count()
    result = {
        "benchmark": "bench_throughput",
        "command": " ".join(["python tools/bench_throughput.py", *(sys.argv[1:] if argv is None else argv)]),
        "date": date,
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "cpus_available": cpus_available,
            "python": sys.version.split()[0],
        },
        "load_avg_before": load_before,
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
        "versions": _versions(),
        "settings": {
            "worlds": args.worlds,
            "repeats": args.repeats,
            "steps": args.steps,
            "hl_steps": args.hl_steps,
            "warmup": args.warmup,
            "workers": args.workers,
            "mujoco_threads": args.mujoco_threads,
            "torch_threads": torch.get_num_threads(),
            "terrain": args.terrain,
            "seed": args.seed,
            "hl_policy": None if args.skip_hl else args.hl_policy,
            "checkpoint": str(args.checkpoint),
            "dt": dt,
            "substeps": substeps,
        },
        "total_s": round(time.perf_counter() - t_start, 1),
        "results": rows,
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")

    def part(r):
        s = f"N={r['worlds']}: LL+policy {r['low_level']['env_steps_per_s']:.0f}"
        if r["sharded"]:
            s += f" ({r['sharded']['workers']} procs {r['sharded']['env_steps_per_s']:.0f})"
        s += f", physics {r['physics_only']['env_steps_per_s']:.0f}, MuJoCo-C {r['mujoco_c']['env_steps_per_s']:.0f}"
        s += f" env-steps/s (physics x{r['ratios']['physics_only_over_mujoco_c']}"
        s += f", with policy x{r['ratios']['with_policy_over_mujoco_c']})"
        if r["high_level"]:
            s += f", HL {r['high_level']['hl_steps_per_s']:.1f} steps/s"
        return s

    print(f"bench_throughput [{args.terrain}, load {load_before[0]} on {os.cpu_count()} cpus]: "
          + "; ".join(part(r) for r in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
