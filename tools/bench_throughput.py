"""Simulation and training throughput of the tasks on the CPU, on both physics backends, in one run.

For each world count N of ``--worlds`` the tool measures every **variant** of the physics: ``mujoco_warp`` (the
captured mujoco_warp graph) and ``mujoco_c`` (MuJoCo C batches, :mod:`dqwarp.physics_c`) at every thread count of
``--c-threads``. A variant's name is its backend, with the batch's thread count appended when it is not the
backend's default of 1 thread (``LocomotionConfig.physics_threads``): ``mujoco_warp``, ``mujoco_c``,
``mujoco_c_2threads``. Each variant carries ``physics`` and ``physics_threads``. ``--physics`` picks the backends.

Per variant (the low-level tasks are built with the trained LLP's task settings from the ``config.json`` beside
``--checkpoint``; every rate is the median over ``--repeats`` timed runs after ``--warmup`` untimed steps):

* **low level, with policy, 1 process**: control steps of ``LocomotionTask.step`` (20 ms = 4 physics steps of
  5 ms, arm IK per physics step, reward / termination / reset / observation kernels) each preceded by one
  inference of the committed LLP (``dqwarp.policies.llp.load_llp_policy``, an rsl-rl MLP in torch). The share of
  ``task.world.step()`` inside these runs is ``physics_in_loop``;
* **physics only**: ``task.world.step()`` alone (mujoco_warp: the captured Warp graph; mujoco_c: the graphs split
  at every ``mj_step`` with the batch's steps between them), from the reset state at rest with the default joint
  targets;
* **low level, with policy, sharded** over ``--workers`` P processes (``dqwarp.sharded.ShardedTask``; the policy
  runs in the parent on all N worlds, as in training), when P > 1, for the 1-thread variants only;
* **high level**: ``BenchTask.step`` (platform + object worlds, levels 1-4 cycled over the worlds; one step = 7 or
  8 low-level steps with the frozen LLP inside) at the same N with the scripted expert (``--hl-policy``; the
  expert's own time is not counted), 1 process. The benchmark's low-level config is ``BenchConfig().low`` with
  the variant's ``physics`` and ``physics_threads``;
* **LLP training**, for the 1-thread variants of ``--train-physics`` (default: all backends; ``dqwarp.train`` has
  no thread option): ``python -m dqwarp.train
  --stage llp --preset P --iterations K --num-envs N --physics NAME --workers W --run-dir TMP --no-progress`` as a
  subprocess (``--train-preset``, ``--train-iterations``, ``--train-workers``), PPO updates included. rsl-rl
  prints every iteration's collection and learning seconds; the first ``--train-warmup`` iterations are dropped,
  and the rate is N x ``num_steps_per_env`` x (timed iterations) / (their collection + learning seconds). The
  start-up (imports, task build, runner) is reported apart. ``--train-repeats`` runs per backend, alternated.

**Plain MuJoCo C** (``mujoco_c_plain``): a ``mujoco.batch.Batch`` over the first mujoco_c variant's own per-world
models (``world.physics.base_model``, ``batch.set_models(world.physics.models)``: the same per-world
randomisation and terrain), on each thread count of ``--plain-threads``, its state rows copied from the world's
batch at rest (ctrl = the default targets, held constant), stepped ``batch.step(nstep=substeps)`` per control
step, no Warp kernel. One env-step = ``substeps`` physics steps. It is timed in alternation with the physics-only
runs.

Timed runs alternate between the variants (A/B/C/A/B/C...; physics only and plain MuJoCo C in one rotation), so
that a change of the machine's load hits all alike. env-steps/s = N x control steps / wall seconds;
``cpu_env_steps_per_s`` divides by this process's CPU time instead (all its threads; it counts torch's and the
batch's threads too).

Run ``python tools/bench_throughput.py [--worlds 64 256] [--repeats 3] [--steps 50] [--hl-steps 10] [--workers 2]
[--c-threads 1 2] [--train-iterations 4] [--json docs/bench_throughput.json] [--markdown docs/bench_throughput.md]``.
It prints the JSON, then a Markdown table of the results (:func:`markdown_table`, also written to ``--markdown``),
then a one-line summary.

JSON keys (top level):

* ``benchmark``: ``"bench_throughput"``; ``command``: the command line; ``date``: UTC time of the start;
  ``commit``: the repository's short commit, with `` (modified)`` when tracked files differ from it.
* ``machine``: ``platform``, ``cpu_count`` (``os.cpu_count()``), ``cpus_available`` (this process's affinity),
  ``python``; ``load_avg_before`` / ``load_avg_after``: ``os.getloadavg()`` (1, 5, 15 min) around the whole run.
* ``versions``: ``warp``, ``newton``, ``mujoco``, ``torch``, ``rsl_rl``.
* ``settings``: ``worlds``, ``repeats``, ``steps`` (control steps per timed run), ``hl_steps`` (high-level steps
  per timed run), ``warmup``, ``hl_warmup``, ``workers``, ``physics`` (the backends), ``c_threads``,
  ``plain_threads``, ``variants`` (the variants' names), ``torch_threads`` (of this process), ``terrain``,
  ``seed``, ``hl_policy``, ``checkpoint``, ``dt``, ``substeps``, ``train`` (``preset``, ``iterations``,
  ``warmup``, ``repeats``, ``workers``, ``physics``, ``num_steps_per_env``; ``null`` with ``--skip-train``).
* ``total_s``: wall seconds of the run.
* ``results``: one object per world count, with

  * ``worlds``: N; ``build_s``: seconds to build each variant's tasks, ``{variant: {"low_level", "sharded",
    "high_level"}}``.
  * ``backends``: ``{variant: {...}}`` with

    * ``physics``, ``physics_threads``;
    * ``low_level``: the single-process task with policy: ``env_steps_per_s``, ``cpu_env_steps_per_s``,
      ``ms_per_step`` (wall ms per control step of all N worlds), ``policy_ms_per_step`` (the LLP inference's
      share), ``repeats_env_steps_per_s`` (every timed run);
    * ``physics_in_loop``: ``task.world.step()`` inside the with-policy runs: ``env_steps_per_s``,
      ``ms_per_step``, ``share_of_step`` (its fraction of the with-policy wall time);
    * ``physics_only``: ``env_steps_per_s``, ``cpu_env_steps_per_s``, ``ms_per_step``,
      ``repeats_env_steps_per_s``, ``standing`` (``base_z_mean``, ``up_z_min``, ``nonfinite_worlds`` after the
      timed steps, a sanity check);
    * ``sharded``: ``workers``, ``shards`` (worlds per worker), ``env_steps_per_s``, ``ms_per_step``,
      ``repeats_env_steps_per_s``; ``null`` when ``--workers`` is 1, N < P, or for a multi-thread variant;
    * ``high_level``: ``hl_steps_per_s`` (N x high-level steps / s), ``env_steps_per_s`` (the same in low-level
      control steps: x the mean of ``ll_steps_per_hl_step``), ``ms_per_hl_step``, ``ll_steps_per_hl_step``,
      ``repeats_hl_steps_per_s``, ``episodes_finished`` (during the timed runs); ``null`` with ``--skip-hl``.

  * ``mujoco_c_plain``: ``{"threads_T": {...}}`` for each T of ``--plain-threads``: ``nthread``,
    ``physics_steps`` (per timed run), ``physics_steps_per_s``, ``env_steps_per_s``, ``cpu_env_steps_per_s``,
    ``ms_per_step``, ``repeats_env_steps_per_s``, ``standing`` (as above, from the batch's ``qpos``;
    ``nonfinite_worlds`` counts rows with a non-finite state); the key is absent without a mujoco_c variant.
  * ``training``: ``{variant: {...}}``: ``env_steps_per_s`` (PPO included), ``collection_env_steps_per_s``
    (collection alone), ``collection_s_per_iteration``, ``learning_s_per_iteration`` (medians),
    ``learning_share`` (learning over collection + learning), ``iterations_timed``, ``env_steps_per_iteration``,
    ``startup_s`` (wall of the subprocess less all its iterations), ``wall_s``, ``repeats_env_steps_per_s``;
    ``null`` with ``--skip-train``.
  * ``ratios``: ``{name: value or null}``: ``hl_mujoco_c_over_mujoco_warp`` (high-level steps/s; issue target
    >= 4), ``physics_mujoco_c_over_plain_threads_2`` (physics only of ``mujoco_c`` over plain MuJoCo C on 2
    threads; target >= 0.8), ``physics_mujoco_c_2threads_over_plain_threads_2``,
    ``low_level_mujoco_c_over_mujoco_warp``, ``physics_mujoco_c_over_mujoco_warp``,
    ``training_mujoco_c_over_mujoco_warp``, ``hl_mujoco_c_2threads_over_mujoco_c``,
    ``physics_mujoco_c_2threads_over_mujoco_c``, ``plain_threads_2_over_threads_1``,
    ``hl_over_low_level_mujoco_warp`` / ``hl_over_low_level_mujoco_c`` (the high-level task in low-level steps
    over the low-level task, both with policy), ``sharded_over_single_mujoco_warp`` /
    ``sharded_over_single_mujoco_c``. A ratio whose parts were not measured is ``null``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import gc
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for _p in (REPO, REPO / "tools"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from bench_world import _standing  # noqa: E402  (tools/bench_world.py: base height, up-vector, non-finite worlds)

DEFAULT_CHECKPOINT = REPO / "checkpoints" / "llp" / "model.pt"
BACKENDS = ("mujoco_warp", "mujoco_c")
DEFAULT_THREADS = 1
"""The batch's default thread count (``LocomotionConfig.physics_threads``): a variant at it carries the bare name."""


# ----------------------------------------------------------------------------------------------- helpers
def median(xs) -> float:
    """Median of ``xs`` as a float."""
    return float(statistics.median(xs))


def rnd(x: float, nd: int = 1) -> float:
    """``x`` rounded to ``nd`` decimals, as a float."""
    return round(float(x), nd)


def rate(n: int, steps: float, seconds: float) -> float:
    """Env-steps per second: ``n`` worlds x ``steps`` steps in ``seconds`` (NaN for no time)."""
    return n * steps / seconds if seconds > 0 else float("nan")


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
    """Wait for Warp's queued work."""
    import warp as wp

    wp.synchronize()


@dataclasses.dataclass(frozen=True)
class Variant:
    """One physics configuration measured: a backend at a batch thread count."""

    name: str
    physics: str
    threads: int


def variants(physics: list[str], c_threads: list[int]) -> list[Variant]:
    """The variants of ``--physics`` and ``--c-threads``: mujoco_warp once, mujoco_c at every thread count.

    Args:
        physics: Backends, each one of :data:`BACKENDS`.
        c_threads: Thread counts of the MuJoCo C batch.

    Returns:
        ``mujoco_warp`` first (when asked for), then ``mujoco_c`` (at :data:`DEFAULT_THREADS`) and
        ``mujoco_c_{T}threads`` for the other thread counts.
    """
    out = []
    if "mujoco_warp" in physics:
        out.append(Variant("mujoco_warp", "mujoco_warp", 1))
    if "mujoco_c" in physics:
        for t in dict.fromkeys(c_threads):
            out.append(Variant("mujoco_c" if t == DEFAULT_THREADS else f"mujoco_c_{t}threads", "mujoco_c", t))
    return out


def low_level_cfg(n: int, checkpoint: Path, terrain: str, seed: int, v: Variant):
    """The low-level task at N worlds with the checkpoint's trained task settings (as ``evaluate_llp``)."""
    from dqwarp.policies.llp import trained_task_overrides
    from dqwarp.tasks.locomotion import make_locomotion_cfg
    from dqwarp.terrain import make_terrain_cfg

    fields = {k: x for k, x in trained_task_overrides(checkpoint).items() if k not in ("physics", "physics_threads")}
    return make_locomotion_cfg(**fields, num_envs=n, seed=seed, terrain=make_terrain_cfg(mode=terrain),
                               physics=v.physics, physics_threads=v.threads)


def bench_task_cfg(n: int, checkpoint: Path, terrain: str, seed: int, v: Variant):
    """The high-level task at N worlds, levels 1-4 cycled over the worlds, on ``terrain``, on ``v``'s physics."""
    from dqwarp.tasks.dqbench import BenchConfig, make_bench_cfg
    from dqwarp.terrain import make_terrain_cfg

    low = dataclasses.replace(BenchConfig().low, terrain=make_terrain_cfg(mode=terrain), physics=v.physics,
                              physics_threads=v.threads)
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


def run_with_policy(task, policy, steps: int, pol: StepTimer | None = None) -> tuple[float, float]:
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


def _rest(world) -> None:
    """All worlds to their reset state at rest with the default joint targets (the arm's are rewritten by the IK)."""
    import numpy as np
    import warp as wp

    mask = wp.array(np.ones(world.num_worlds, dtype=bool), dtype=wp.bool, device=world.device)
    world.joint_target[:] = world.default_dof_pos
    world.reset(mask, resample_terrain=False)


# ----------------------------------------------------------------------------------------------- plain MuJoCo C
class PlainBatch:
    """Plain MuJoCo C on a MuJoCo C world's own models: a ``mujoco.batch.Batch`` stepped with constant controls.

    Args:
        world: A :class:`~dqwarp.world.World` on ``physics="mujoco_c"``, at rest (its batch's state rows, ctrl
            included, are the initial state of every timed run).
        nthread: Threads of the batch's pool.
    """

    def __init__(self, world, nthread: int):
        import mujoco
        import mujoco.batch
        import numpy as np

        phys = world.physics
        self.num_worlds = world.num_worlds
        self.substeps = world.cfg.substeps
        self.nthread = nthread
        self.batch = mujoco.batch.Batch(phys.base_model, nsim=self.num_worlds, nthread=max(1, nthread))
        self.batch.set_models(phys.models)
        self.initial = np.array(phys.batch.state, copy=True)
        m = phys.base_model
        free = np.flatnonzero(m.jnt_type == int(mujoco.mjtJoint.mjJNT_FREE))
        self._trunk_q = int(m.jnt_qposadr[free[0]]) if free.size else None
        self._qpos = self.batch.bind("qpos")
        self.load()

    def load(self) -> None:
        """Every row back to the world's state at rest."""
        self.batch.state[:] = self.initial

    def step(self) -> None:
        """One control step: ``substeps`` ``mj_step`` of every world, ctrl unchanged."""
        self.batch.step(nstep=self.substeps)

    def standing(self) -> dict:
        """As ``bench_world._standing``, from the batch's ``qpos`` (MuJoCo quaternion w, x, y, z)."""
        import numpy as np

        state = np.asarray(self.batch.state)
        out = {"nonfinite_worlds": int((~np.isfinite(state).all(axis=1)).sum())}
        if self._trunk_q is not None:
            q = np.asarray(self._qpos)[:, self._trunk_q : self._trunk_q + 7]
            out = {
                "base_z_mean": round(float(q[:, 2].mean()), 4),
                "up_z_min": round(float((1.0 - 2.0 * (q[:, 4] ** 2 + q[:, 5] ** 2)).min()), 4),
                **out,
            }
        return out


# ----------------------------------------------------------------------------------------------- low level
def bench_low_level(n: int, vs: list[Variant], args, row: dict) -> None:
    """Low level with policy (single and sharded), physics only and plain MuJoCo C of every variant at N worlds.

    Writes ``row["backends"][name]`` (``physics``, ``physics_threads``, ``low_level``, ``physics_in_loop``,
    ``sharded``, ``physics_only``), ``row["mujoco_c_plain"]`` and the tasks' build seconds into ``row``.
    """
    from dqwarp.policies.llp import load_llp_policy
    from dqwarp.sharded import ShardedTask
    from dqwarp.tasks.locomotion import LocomotionTask

    tasks, policies, phys_timers, pol_timers, sharded = {}, {}, {}, {}, {}
    try:
        for v in vs:
            cfg = low_level_cfg(n, args.checkpoint, args.terrain, args.seed, v)
            t0 = time.perf_counter()
            task = LocomotionTask(cfg)
            row["build_s"].setdefault(v.name, {})["low_level"] = rnd(time.perf_counter() - t0)
            tasks[v.name] = task
            policies[v.name] = load_llp_policy(task, args.checkpoint)
            if args.workers > 1 and n >= args.workers and v.threads == DEFAULT_THREADS:
                t0 = time.perf_counter()
                sharded[v.name] = ShardedTask(cfg, workers=args.workers)
                row["build_s"][v.name]["sharded"] = rnd(time.perf_counter() - t0)
            world = task.world
            phys_timers[v.name] = StepTimer(world.step)
            pol_timers[v.name] = StepTimer(policies[v.name])
            world.step = phys_timers[v.name]  # instance attribute: the task's ``w.step()`` goes through the timer
        for v in vs:
            run_with_policy(tasks[v.name], policies[v.name], args.warmup)
            if v.name in sharded:
                run_with_policy(sharded[v.name], policies[v.name], args.warmup)
        walls = {v.name: [] for v in vs}
        cpus, phys, pols, sh_walls = ({v.name: [] for v in vs} for _ in range(4))
        for _ in range(args.repeats):
            for v in vs:  # alternation: one timed run of every variant per round
                pt, qt = phys_timers[v.name], pol_timers[v.name]
                pt.total = qt.total = 0.0
                w, c = run_with_policy(tasks[v.name], policies[v.name], args.steps, qt)
                walls[v.name].append(w)
                cpus[v.name].append(c)
                phys[v.name].append(pt.total)
                pols[v.name].append(qt.total)
                if v.name in sharded:
                    sh_walls[v.name].append(run_with_policy(sharded[v.name], policies[v.name], args.steps)[0])
        s = args.steps
        for v in vs:
            del tasks[v.name].world.step  # back to the class's method
            wl, ph = walls[v.name], phys[v.name]
            b = row["backends"].setdefault(v.name, {"physics": v.physics, "physics_threads": v.threads})
            b["low_level"] = {
                "env_steps_per_s": rnd(rate(n, s, median(wl))),
                "cpu_env_steps_per_s": rnd(rate(n, s, median(cpus[v.name]))),
                "ms_per_step": rnd(1e3 * median(wl) / s, 3),
                "policy_ms_per_step": rnd(1e3 * median(pols[v.name]) / s, 3),
                "repeats_env_steps_per_s": [rnd(rate(n, s, w)) for w in wl],
            }
            b["physics_in_loop"] = {
                "env_steps_per_s": rnd(rate(n, s, median(ph))),
                "ms_per_step": rnd(1e3 * median(ph) / s, 3),
                "share_of_step": rnd(median(p / w for p, w in zip(ph, wl, strict=True)), 3),
            }
            if v.name in sharded:
                sw = sh_walls[v.name]
                b["sharded"] = {
                    "workers": sharded[v.name].workers,
                    "shards": [c for _, c in sharded[v.name].shards],
                    "env_steps_per_s": rnd(rate(n, s, median(sw))),
                    "ms_per_step": rnd(1e3 * median(sw) / s, 3),
                    "repeats_env_steps_per_s": [rnd(rate(n, s, w)) for w in sw],
                }
            else:
                b["sharded"] = None
    finally:
        for st in sharded.values():
            st.close()

    # physics only and plain MuJoCo C, from the reset state at rest, alternated in one rotation
    for v in vs:
        world = tasks[v.name].world
        _rest(world)
        world.step()  # the backend's ctrl (and the batch's state rows) now hold these targets
        _rest(world)
    c_first = next((v for v in vs if v.physics == "mujoco_c"), None)
    plains = {}
    if c_first is not None:
        plains = {t: PlainBatch(tasks[c_first.name].world, t) for t in dict.fromkeys(args.plain_threads)}
        for p in plains.values():
            for _ in range(min(2, args.steps)):  # warm-up (thread pool start)
                p.step()
    walls = {v.name: [] for v in vs} | {t: [] for t in plains}
    cpus = {k: [] for k in walls}
    for _ in range(args.repeats):
        for v in vs:
            world = tasks[v.name].world
            _rest(world)
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(args.steps):
                world.step()
            sync()
            walls[v.name].append(time.perf_counter() - t0)
            cpus[v.name].append(time.process_time() - c0)
        for t, p in plains.items():
            p.load()
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(args.steps):
                p.step()
            walls[t].append(time.perf_counter() - t0)
            cpus[t].append(time.process_time() - c0)
    s = args.steps
    for v in vs:
        wl = walls[v.name]
        row["backends"][v.name]["physics_only"] = {
            "env_steps_per_s": rnd(rate(n, s, median(wl))),
            "cpu_env_steps_per_s": rnd(rate(n, s, median(cpus[v.name]))),
            "ms_per_step": rnd(1e3 * median(wl) / s, 3),
            "repeats_env_steps_per_s": [rnd(rate(n, s, w)) for w in wl],
            "standing": _standing(tasks[v.name].world),
        }
    if plains:
        row["mujoco_c_plain"] = {}
        for t, p in plains.items():
            wl = walls[t]
            row["mujoco_c_plain"][f"threads_{t}"] = {
                "nthread": t,
                "physics_steps": n * s * p.substeps,
                "physics_steps_per_s": rnd(rate(n, s * p.substeps, median(wl))),
                "env_steps_per_s": rnd(rate(n, s, median(wl))),
                "cpu_env_steps_per_s": rnd(rate(n, s, median(cpus[t]))),
                "ms_per_step": rnd(1e3 * median(wl) / s, 3),
                "repeats_env_steps_per_s": [rnd(rate(n, s, w)) for w in wl],
                "standing": p.standing(),
            }
    any_world = next(iter(tasks.values())).world
    row["_dt"] = (any_world.cfg.dt, any_world.cfg.substeps)


# ----------------------------------------------------------------------------------------------- high level
def bench_high_level(n: int, vs: list[Variant], args, row: dict) -> None:
    """``BenchTask.step`` of every variant at N worlds, timed runs alternated; writes each variant's
    ``high_level``."""
    import torch

    from dqwarp.tasks.dqbench import BenchTask

    runs = {}
    for v in vs:
        cfg = bench_task_cfg(n, args.checkpoint, args.terrain, args.seed, v)
        t0 = time.perf_counter()
        task = BenchTask(cfg)
        row["build_s"].setdefault(v.name, {})["high_level"] = rnd(time.perf_counter() - t0)
        if args.hl_policy == "scripted":
            from dqwarp.policies.scripted import ScriptedExpert

            expert = ScriptedExpert(task.num_envs, task.num_grasps)
        else:
            expert = None
        runs[v.name] = {"task": task, "cfg": cfg, "expert": expert, "obs": task.get_observations(),
                        "zeros": torch.zeros(n, task.num_actions)}

    def run(r: dict, steps: int) -> tuple[float, int, int]:
        """Seconds inside ``task.step`` only, low-level steps done, episodes finished."""
        task, cfg, expert = r["task"], r["cfg"], r["expert"]
        spent, ll, eps = 0.0, 0, 0
        for _ in range(steps):
            if expert is not None:
                with torch.inference_mode():
                    actions = expert(r["obs"])
            else:
                actions = r["zeros"]
            ll += cfg.ll_steps[task._hl_step % len(cfg.ll_steps)]
            sync()
            t0 = time.perf_counter()
            r["obs"], _, dones, _ = task.step(actions)
            sync()
            spent += time.perf_counter() - t0
            if expert is not None:
                expert.reset(dones)
            eps += int(dones.sum())
        return spent, ll, eps

    for r in runs.values():
        run(r, args.hl_warmup)
    walls, lls, eps = ({v.name: [] for v in vs} for _ in range(3))
    for _ in range(args.repeats):
        for v in vs:
            w, ll, e = run(runs[v.name], args.hl_steps)
            walls[v.name].append(w)
            lls[v.name].append(ll)
            eps[v.name].append(e)
    s = args.hl_steps
    for v in vs:
        wl = walls[v.name]
        ll_per_hl = sum(lls[v.name]) / (s * len(lls[v.name]))
        row["backends"][v.name]["high_level"] = {
            "hl_steps_per_s": rnd(rate(n, s, median(wl)), 2),
            "env_steps_per_s": rnd(rate(n, s, median(wl)) * ll_per_hl),
            "ms_per_hl_step": rnd(1e3 * median(wl) / s, 2),
            "ll_steps_per_hl_step": rnd(ll_per_hl, 3),
            "repeats_hl_steps_per_s": [rnd(rate(n, s, w), 2) for w in wl],
            "episodes_finished": sum(eps[v.name]),
        }


# ----------------------------------------------------------------------------------------------- training
_ITER_RE = re.compile(r"Learning iteration\s+(\d+)/(\d+)")
_COLLECT_RE = re.compile(r"Collection time:\s+([0-9.]+)s")
_LEARN_RE = re.compile(r"Learning time:\s+([0-9.]+)s")


def parse_rsl_iterations(text: str) -> list[tuple[int, float, float]]:
    """Every iteration rsl-rl's logger printed: ``(iteration, collection s, learning s)``, in order.

    Args:
        text: The training run's stdout (rsl-rl prints one block per iteration, with ANSI codes).

    Returns:
        One tuple per block that holds an iteration number and both times.
    """
    out = []
    for block in re.split(r"(?=Learning iteration\s+\d+/\d+)", text):
        it, collect, learn = _ITER_RE.search(block), _COLLECT_RE.search(block), _LEARN_RE.search(block)
        if it and collect and learn:
            out.append((int(it.group(1)), float(collect.group(1)), float(learn.group(1))))
    return out


def train_once(n: int, v: Variant, args) -> dict:
    """One ``dqwarp.train --stage llp`` subprocess at N worlds on ``v``'s backend; its timed iterations.

    Raises:
        RuntimeError: When the run fails or prints fewer iterations than ``--train-warmup`` + 1.
    """
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        cmd = [sys.executable, "-m", "dqwarp.train", "--stage", "llp", "--preset", args.train_preset,
               "--iterations", str(args.train_iterations), "--num-envs", str(n), "--physics", v.physics,
               "--workers", str(args.train_workers), "--terrain", args.terrain, "--seed", str(args.seed),
               "--run-dir", str(Path(tmp) / "run"), "--no-progress"]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    its = parse_rsl_iterations(proc.stdout)
    timed = its[args.train_warmup :]
    if not timed:
        raise RuntimeError(f"training printed {len(its)} iterations, {args.train_warmup} are warm-up:\n"
                           f"{proc.stdout[-2000:]}")
    return {"all": its, "timed": timed, "wall_s": wall}


def bench_training(n: int, vs: list[Variant], args, row: dict, steps_per_env: int) -> None:
    """LLP training env-steps/s (PPO included) of every 1-thread variant, runs alternated; ``row["training"]``."""
    tv = [v for v in vs if v.threads == DEFAULT_THREADS and v.physics in args.train_physics]
    runs = {v.name: [] for v in tv}
    for _ in range(args.train_repeats):
        for v in tv:
            runs[v.name].append(train_once(n, v, args))
            print(f"[bench_throughput] {n} worlds: training on {v.name} done", file=sys.stderr, flush=True)
    per_it = n * steps_per_env
    row["training"] = {}
    for v in tv:
        rates, coll, learn, startup, walls = [], [], [], [], []
        for r in runs[v.name]:
            t = r["timed"]
            rates.append(rate(per_it, len(t), sum(c + lr for _, c, lr in t)))
            coll += [c for _, c, _ in t]
            learn += [lr for _, _, lr in t]
            startup.append(r["wall_s"] - sum(c + lr for _, c, lr in r["all"]))
            walls.append(r["wall_s"])
        c, lr = median(coll), median(learn)
        row["training"][v.name] = {
            "env_steps_per_s": rnd(median(rates)),
            "collection_env_steps_per_s": rnd(rate(per_it, 1, c)),
            "collection_s_per_iteration": rnd(c, 3),
            "learning_s_per_iteration": rnd(lr, 3),
            "learning_share": rnd(lr / (c + lr), 3) if c + lr > 0 else None,
            "iterations_timed": len(coll),
            "env_steps_per_iteration": per_it,
            "startup_s": rnd(median(startup)),
            "wall_s": rnd(median(walls)),
            "repeats_env_steps_per_s": [rnd(x) for x in rates],
        }


# ----------------------------------------------------------------------------------------------- ratios, table
def _get(d, *keys):
    """``d[k0][k1]...`` or ``None`` where a level is missing or ``None``."""
    for k in keys:
        if not isinstance(d, dict) or d.get(k) is None:
            return None
        d = d[k]
    return d


def ratios(row: dict) -> dict:
    """The ratios of one world count's results (``null`` where a part is missing); see the module docstring."""

    def q(a, b):
        return round(a / b, 3) if a is not None and b else None

    be, plain, tr = row["backends"], row.get("mujoco_c_plain", {}), row.get("training") or {}

    def b(name, *keys):
        return _get(be, name, *keys)

    p2, p1 = _get(plain, "threads_2", "env_steps_per_s"), _get(plain, "threads_1", "env_steps_per_s")
    return {
        "hl_mujoco_c_over_mujoco_warp": q(b("mujoco_c", "high_level", "hl_steps_per_s"),
                                          b("mujoco_warp", "high_level", "hl_steps_per_s")),
        "physics_mujoco_c_over_plain_threads_2": q(b("mujoco_c", "physics_only", "env_steps_per_s"), p2),
        "physics_mujoco_c_2threads_over_plain_threads_2": q(b("mujoco_c_2threads", "physics_only", "env_steps_per_s"),
                                                            p2),
        "low_level_mujoco_c_over_mujoco_warp": q(b("mujoco_c", "low_level", "env_steps_per_s"),
                                                 b("mujoco_warp", "low_level", "env_steps_per_s")),
        "physics_mujoco_c_over_mujoco_warp": q(b("mujoco_c", "physics_only", "env_steps_per_s"),
                                               b("mujoco_warp", "physics_only", "env_steps_per_s")),
        "training_mujoco_c_over_mujoco_warp": q(_get(tr, "mujoco_c", "env_steps_per_s"),
                                                _get(tr, "mujoco_warp", "env_steps_per_s")),
        "hl_mujoco_c_2threads_over_mujoco_c": q(b("mujoco_c_2threads", "high_level", "hl_steps_per_s"),
                                                b("mujoco_c", "high_level", "hl_steps_per_s")),
        "physics_mujoco_c_2threads_over_mujoco_c": q(b("mujoco_c_2threads", "physics_only", "env_steps_per_s"),
                                                     b("mujoco_c", "physics_only", "env_steps_per_s")),
        "plain_threads_2_over_threads_1": q(p2, p1),
        "hl_over_low_level_mujoco_warp": q(b("mujoco_warp", "high_level", "env_steps_per_s"),
                                           b("mujoco_warp", "low_level", "env_steps_per_s")),
        "hl_over_low_level_mujoco_c": q(b("mujoco_c", "high_level", "env_steps_per_s"),
                                        b("mujoco_c", "low_level", "env_steps_per_s")),
        "sharded_over_single_mujoco_warp": q(b("mujoco_warp", "sharded", "env_steps_per_s"),
                                             b("mujoco_warp", "low_level", "env_steps_per_s")),
        "sharded_over_single_mujoco_c": q(b("mujoco_c", "sharded", "env_steps_per_s"),
                                          b("mujoco_c", "low_level", "env_steps_per_s")),
    }


def _fmt(x, nd: int = 0) -> str:
    """A table cell: ``x`` with ``nd`` decimals, or an en dash for ``None``."""
    return "–" if x is None else f"{x:.{nd}f}"


def markdown_table(result: dict) -> str:
    """A Markdown table of a ``bench_throughput`` JSON report (for the README), with its command and conditions.

    One row per world count and variant (env-steps/s unless stated; the high-level task also in high-level steps/s
    of all worlds), one row per plain MuJoCo C thread count, then the issue's ratios per world count.

    Args:
        result: The JSON report :func:`main` writes.

    Returns:
        The Markdown text (ends with a newline).
    """
    st = result["settings"]
    lines = [
        f"`{result['command']}` ({result['date']}, {result['machine']['cpus_available']} CPUs, load "
        f"{result['load_avg_before'][0]} before / {result['load_avg_after'][0]} after; {st['terrain']} terrain, "
        f"medians of {st['repeats']}; env-steps/s of 20 ms control steps):",
        "",
        "| worlds | physics | threads | LLP task + policy | 2 processes | physics only | DQ-Bench HL steps/s "
        "| DQ-Bench in LL env-steps/s | LLP training (PPO incl.) | training collection / learning s per it |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["results"]:
        n = r["worlds"]
        for name, b in r["backends"].items():
            tr = (r.get("training") or {}).get(name)
            split = f"{tr['collection_s_per_iteration']:.2f} / {tr['learning_s_per_iteration']:.2f}" if tr else "–"
            lines.append(
                f"| {n} | {b['physics']} | {b['physics_threads']} | {_fmt(_get(b, 'low_level', 'env_steps_per_s'))} "
                f"| {_fmt(_get(b, 'sharded', 'env_steps_per_s'))} | {_fmt(_get(b, 'physics_only', 'env_steps_per_s'))} "
                f"| {_fmt(_get(b, 'high_level', 'hl_steps_per_s'), 1)} "
                f"| {_fmt(_get(b, 'high_level', 'env_steps_per_s'))} | {_fmt(_get(tr, 'env_steps_per_s'))} | {split} |"
            )
        for p in (r.get("mujoco_c_plain") or {}).values():
            lines.append(f"| {n} | plain MuJoCo C (`mujoco.batch`) | {p['nthread']} | – | – "
                         f"| {_fmt(p['env_steps_per_s'])} | – | – | – | – |")
    lines += ["", "| worlds | HL mujoco_c / mujoco_warp (target ≥ 4) | physics mujoco_c / plain 2 threads "
              "(target ≥ 0.8) | physics mujoco_c 2 threads / plain 2 threads | LLP task mujoco_c / mujoco_warp "
              "| training mujoco_c / mujoco_warp |", "|---|---|---|---|---|---|"]
    for r in result["results"]:
        q = r["ratios"]
        lines.append(
            f"| {r['worlds']} | {_fmt(q['hl_mujoco_c_over_mujoco_warp'], 2)} "
            f"| {_fmt(q['physics_mujoco_c_over_plain_threads_2'], 2)} "
            f"| {_fmt(q['physics_mujoco_c_2threads_over_plain_threads_2'], 2)} "
            f"| {_fmt(q['low_level_mujoco_c_over_mujoco_warp'], 2)} "
            f"| {_fmt(q['training_mujoco_c_over_mujoco_warp'], 2)} |"
        )
    return "\n".join(lines) + "\n"


def summary(result: dict) -> str:
    """The one-line summary of a report: per world count, every variant's rates and the issue's two ratios."""

    def part(r):
        bits = []
        for name, b in r["backends"].items():
            s = (f"{name} LL+policy {_fmt(_get(b, 'low_level', 'env_steps_per_s'))}, "
                 f"physics {_fmt(_get(b, 'physics_only', 'env_steps_per_s'))}")
            if b.get("high_level"):
                s += f", HL {b['high_level']['hl_steps_per_s']:.1f}/s"
            tr = _get(r, "training", name, "env_steps_per_s")
            if tr is not None:
                s += f", train {tr:.0f}"
            bits.append(s)
        for key, p in (r.get("mujoco_c_plain") or {}).items():
            bits.append(f"plain C {key} {p['env_steps_per_s']:.0f}")
        q = r["ratios"]
        bits.append(f"HL C/warp x{q['hl_mujoco_c_over_mujoco_warp']}, physics C/plain-2 "
                    f"x{q['physics_mujoco_c_over_plain_threads_2']}")
        return f"N={r['worlds']}: " + "; ".join(bits)

    m = result["machine"]
    return (f"bench_throughput [{result['settings']['terrain']}, load {result['load_avg_before'][0]} on "
            f"{m['cpu_count']} cpus]: " + " | ".join(part(r) for r in result["results"]))


# ----------------------------------------------------------------------------------------------- main
def _commit() -> str:
    """The short commit of the repository, `` (modified)`` appended when tracked files differ from it."""
    import subprocess

    def git(*a):
        return subprocess.run(["git", *a], capture_output=True, text=True, cwd=REPO).stdout.strip()

    return (git("rev-parse", "--short", "HEAD") or "unknown") + (
        " (modified)" if git("status", "--porcelain", "--untracked-files=no") else ""
    )


def _versions() -> dict:
    """Versions of the libraries the figures depend on."""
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
    ap.add_argument("--physics", nargs="+", choices=BACKENDS, default=list(BACKENDS), help="backends to measure")
    ap.add_argument("--c-threads", type=int, nargs="+", default=[1, 2], help="thread counts of the mujoco_c batch")
    ap.add_argument("--plain-threads", type=int, nargs="+", default=[1, 2],
                    help="thread counts of the plain MuJoCo C reference (needs mujoco_c)")
    ap.add_argument("--workers", type=int, default=2, help="processes of the sharded variant (1: none; 0: per core)")
    ap.add_argument("--torch-threads", type=int, default=0, help="torch threads of this process (0: torch default)")
    ap.add_argument("--terrain", choices=("rough", "flat"), default="rough", help="terrain of all tasks")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT, help="LLP checkpoint")
    ap.add_argument("--skip-train", action="store_true", help="leave out the LLP training runs")
    ap.add_argument("--train-preset", choices=("smoke", "cpu"), default="cpu",
                    help="dqwarp.train preset of the training runs (its num_steps_per_env; cpu is the project's)")
    ap.add_argument("--train-iterations", type=int, default=4, help="PPO iterations per training run")
    ap.add_argument("--train-warmup", type=int, default=1, help="first iterations of a training run left untimed")
    ap.add_argument("--train-repeats", type=int, default=1, help="training runs per backend (alternated)")
    ap.add_argument("--train-workers", type=int, default=1, help="dqwarp.train --workers of the training runs")
    ap.add_argument("--train-physics", nargs="+", choices=BACKENDS, default=None,
                    help="backends of the training runs (default: those of --physics)")
    ap.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the Markdown table here")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print the JSON, the Markdown table and the summary (see the module docstring)."""
    ap = _parser()
    args = ap.parse_args(argv)
    if min(args.worlds) < 1 or args.repeats < 1 or args.steps < 1 or args.hl_steps < 1 or args.warmup < 0:
        ap.error("--worlds, --repeats, --steps and --hl-steps must be positive")
    if min(args.c_threads) < 1 or min(args.plain_threads) < 1:
        ap.error("--c-threads and --plain-threads must be positive")
    if args.train_iterations <= args.train_warmup or args.train_warmup < 0 or args.train_repeats < 1:
        ap.error("--train-iterations must exceed --train-warmup (>= 0); --train-repeats must be positive")
    if not args.checkpoint.is_file():
        ap.error(f"LLP checkpoint not found: {args.checkpoint}")
    import torch
    import warp as wp

    from dqwarp.sharded import resolve_workers
    from dqwarp.train import PRESETS

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    args.workers = resolve_workers(args.workers)
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    vs = variants(args.physics, args.c_threads)
    args.train_physics = [p for p in (args.train_physics or args.physics) if p in args.physics]
    steps_per_env = PRESETS[args.train_preset]["num_steps_per_env"]

    load_before = [round(x, 2) for x in os.getloadavg()]
    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    t_start = time.perf_counter()
    rows = []
    dt = substeps = None
    with quiet():
        for n in args.worlds:
            row = {"worlds": n, "build_s": {}, "backends": {}}
            bench_low_level(n, vs, args, row)
            dt, substeps = row.pop("_dt")
            gc.collect()  # the low-level tasks are gone
            for b in row["backends"].values():
                b["high_level"] = None
            if not args.skip_hl:
                bench_high_level(n, vs, args, row)
                gc.collect()
            row["training"] = None
            if not args.skip_train:
                bench_training(n, vs, args, row, steps_per_env)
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
        "commit": _commit(),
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
            "hl_warmup": args.hl_warmup,
            "workers": args.workers,
            "physics": list(dict.fromkeys(args.physics)),
            "c_threads": list(dict.fromkeys(args.c_threads)),
            "plain_threads": list(dict.fromkeys(args.plain_threads)),
            "variants": [v.name for v in vs],
            "torch_threads": torch.get_num_threads(),
            "terrain": args.terrain,
            "seed": args.seed,
            "hl_policy": None if args.skip_hl else args.hl_policy,
            "checkpoint": str(args.checkpoint),
            "dt": dt,
            "substeps": substeps,
            "train": None if args.skip_train else {
                "preset": args.train_preset,
                "iterations": args.train_iterations,
                "warmup": args.train_warmup,
                "repeats": args.train_repeats,
                "workers": args.train_workers,
                "physics": args.train_physics,
                "num_steps_per_env": steps_per_env,
            },
        },
        "total_s": round(time.perf_counter() - t_start, 1),
        "results": rows,
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    table = markdown_table(result)
    print()
    print(table)
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(table)
    print(summary(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
