"""Where the time of one low-level and one high-level step goes (CPU, timed from the outside).

The tool builds the low-level task (``LocomotionTask`` with the LLP's trained task settings, as
``tools/bench_throughput.py``) and the high-level task (``BenchTask``, levels 1-4 cycled, zero or scripted actions)
at ``--worlds`` N, runs ``--warmup`` steps, times ``--steps`` (``--hl-steps``) steps uninstrumented, then the same
number instrumented, and splits the instrumented step into:

* ``physics (incl. IK, platform)``: the captured Warp graph (``world.step()``: per physics step the arm IK kernel,
  the platform's reference and PD-wrench kernels in the high-level task, the mujoco_warp step; then the state
  gather);
* ``LLP policy inference (torch)``: the frozen rsl-rl MLP (one call per low-level step);
* ``kernels: <group>``: every other ``wp.launch`` (eager: launch overhead + kernel), grouped by kernel name into
  actions, rewards/termination, observations, reset (including the masked resets launched every step, Newton's
  forward kinematics and the state gather of ``World.reset``), commands/goal, platform, other;
* ``step log (torch)``: ``dqwarp.tasks.locomotion.step_log`` (per-term reward means for the logger);
* ``Python overhead (remainder)``: the step's wall time minus the parts above (argument packing outside
  ``wp.launch``, torch bookkeeping in the tasks, the instrumentation itself: ``instrumentation`` estimates it).

No library code is changed: ``warp.launch`` (the module attribute the tasks and Newton call), the world's ``step``
and the policy are wrapped for the instrumented run with ``time.perf_counter``; Warp CPU launches are synchronous,
so a launch's wall time includes its kernel. The high-level policy (the scripted expert) runs outside
``BenchTask.step`` and is reported apart (``hl_policy_ms_per_step``), not in the step.

Run ``python tools/profile_steps.py [--worlds 64] [--steps 50] [--hl-steps 10] [--json docs/profile_steps.json]
[--md docs/profile_steps.md]``.

JSON keys:

* ``benchmark``: ``"profile_steps"``; ``command``; ``date`` (UTC); ``machine`` (``platform``, ``cpu_count``,
  ``python``); ``load_avg_before`` / ``load_avg_after`` (``os.getloadavg()``); ``versions`` (``warp``,
  ``newton``, ``mujoco``, ``torch``).
* ``settings``: ``worlds``, ``steps``, ``hl_steps``, ``warmup``, ``hl_warmup``, ``terrain``, ``seed``, ``physics``,
  ``physics_threads`` (the backend, ``--physics``, and its MuJoCo C batch threads),
  ``hl_policy``, ``checkpoint``, ``torch_threads``.
* ``instrumentation``: ``us_per_call`` (measured cost of one timing wrapper around an empty call).
* ``low_level`` and ``high_level`` (the latter ``null`` with ``--skip-hl``), each with

  * ``ms_per_step_uninstrumented``: wall ms of one step of all N worlds without the wrappers (the low level:
    policy + ``LocomotionTask.step``; the high level: ``BenchTask.step``);
  * ``ms_per_step``: the same, instrumented; the ``parts`` add up to it;
  * ``parts``: list of objects with ``part`` (the name above), ``ms_per_step`` and ``share`` (of the step's
    ``ms_per_step``), in the order above;
  * ``kernels``: kernel name -> object with ``group``, ``ms_per_step``, ``calls_per_step`` (launches per step);
  * ``timed_calls_per_step`` and ``instrumentation_ms_per_step`` (= calls x ``us_per_call``, inside the
    remainder);
  * ``steps``: the steps averaged over;
  * high level only: ``ll_steps_per_hl_step`` and ``hl_policy_ms_per_step``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for _p in (REPO, REPO / "tools"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from bench_throughput import DEFAULT_CHECKPOINT, Variant, bench_task_cfg, low_level_cfg, quiet  # noqa: E402

PHYSICS = "physics (incl. IK, platform)"
POLICY = "LLP policy inference (torch)"
STEP_LOG = "step log (torch)"
REMAINDER = "Python overhead (remainder)"
KERNEL_GROUPS = (  # (group, substrings of kernel names), first match wins
    ("actions", ("apply_leg_actions", "decode_hl_actions")),
    ("rewards/termination", ("compute_locomotion_step", "compute_outcomes", "update_terrain_level")),
    ("observations", ("compute_locomotion_obs", "compute_bench_obs")),
    ("commands/goal", ("update_commands", "goal_to_world")),
    ("platform", ("platform",)),
    ("reset", ("reset", "fk", "gather", "terrain", "resample")),
)


def kernel_group(name: str) -> str:
    for group, keys in KERNEL_GROUPS:
        if any(k in name for k in keys):
            return group
    return "other"


class Profiler:
    """Accumulates wall seconds per label; :meth:`wrap` and :meth:`patch_launch` install the timers."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.kernel_seconds: dict[str, float] = defaultdict(float)
        self.kernel_calls: dict[str, int] = defaultdict(int)
        self._saved_launch = None

    def clear(self) -> None:
        for d in (self.seconds, self.calls, self.kernel_seconds, self.kernel_calls):
            d.clear()

    def wrap(self, label: str, fn):
        seconds, calls, clock = self.seconds, self.calls, time.perf_counter

        def timed(*a, **k):
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                seconds[label] += clock() - t0
                calls[label] += 1

        return timed

    def patch_launch(self) -> None:
        import warp

        launch = self._saved_launch = warp.launch
        ks, kc, clock = self.kernel_seconds, self.kernel_calls, time.perf_counter

        def timed_launch(kernel, *a, **k):
            t0 = clock()
            try:
                return launch(kernel, *a, **k)
            finally:
                name = getattr(kernel, "key", None) or getattr(kernel, "__name__", str(kernel))
                ks[name] += clock() - t0
                kc[name] += 1

        warp.launch = timed_launch

    def unpatch_launch(self) -> None:
        import warp

        if self._saved_launch is not None:
            warp.launch = self._saved_launch
            self._saved_launch = None

    def report(self, total_s: float, steps: int, us_per_call: float) -> dict:
        ms = lambda s: round(1e3 * s / steps, 3)  # noqa: E731
        total_ms = 1e3 * total_s / steps
        parts: list[tuple[str, float]] = [(PHYSICS, self.seconds.get(PHYSICS, 0.0)),
                                          (POLICY, self.seconds.get(POLICY, 0.0))]
        groups: dict[str, float] = defaultdict(float)
        kernels = {}
        for name in sorted(self.kernel_seconds, key=self.kernel_seconds.get, reverse=True):
            g = kernel_group(name)
            groups[g] += self.kernel_seconds[name]
            kernels[name] = {"group": g, "ms_per_step": ms(self.kernel_seconds[name]),
                             "calls_per_step": round(self.kernel_calls[name] / steps, 2)}
        for g, _ in (*KERNEL_GROUPS, ("other", ())):
            if g in groups:
                parts.append((f"kernels: {g}", groups[g]))
        parts.append((STEP_LOG, self.seconds.get(STEP_LOG, 0.0)))
        accounted = sum(s for _, s in parts)
        parts.append((REMAINDER, total_s - accounted))
        calls = sum(self.calls.values()) + sum(self.kernel_calls.values())
        return {
            "ms_per_step": round(total_ms, 3),
            "parts": [{"part": p, "ms_per_step": ms(s), "share": round(s / total_s, 4) if total_s > 0 else None}
                      for p, s in parts],
            "kernels": kernels,
            "timed_calls_per_step": round(calls / steps, 2),
            "instrumentation_ms_per_step": round(calls / steps * us_per_call * 1e-3, 3),
            "steps": steps,
        }


def calibrate(n: int = 20000) -> float:
    """Microseconds one :meth:`Profiler.wrap` adds to a call (median of 5 runs of n calls)."""
    import statistics

    def f():
        return None

    g = Profiler().wrap("x", f)
    out = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        t1 = time.perf_counter()
        for _ in range(n):
            g()
        t2 = time.perf_counter()
        out.append(((t2 - t1) - (t1 - t0)) / n * 1e6)
    return round(max(0.0, statistics.median(out)), 3)


# ----------------------------------------------------------------------------------------------- profiles
def profile_low_level(args, us_per_call: float) -> dict:
    import torch

    import dqwarp.tasks.locomotion as loco
    from dqwarp.policies.llp import load_llp_policy

    task = loco.LocomotionTask(low_level_cfg(args.worlds, args.checkpoint, args.terrain, args.seed, _variant(args)))
    with quiet():
        policy = load_llp_policy(task, args.checkpoint)
    obs = task.get_observations()

    def run(steps: int, pol) -> float:
        nonlocal obs
        t0 = time.perf_counter()
        for _ in range(steps):
            with torch.inference_mode():
                a = pol(obs)
            obs, _, _, _ = task.step(a)
        return time.perf_counter() - t0

    run(args.warmup, policy)
    plain = run(args.steps, policy)
    prof = Profiler()
    world = task.world
    world.step = prof.wrap(PHYSICS, world.step)
    saved_log = loco.step_log
    loco.step_log = prof.wrap(STEP_LOG, saved_log)
    prof.patch_launch()
    try:
        total = run(args.steps, prof.wrap(POLICY, policy))
    finally:
        prof.unpatch_launch()
        loco.step_log = saved_log
        del world.step
    rep = {"ms_per_step_uninstrumented": round(1e3 * plain / args.steps, 3)}
    rep.update(prof.report(total, args.steps, us_per_call))
    return rep


def profile_high_level(args, us_per_call: float) -> dict:
    import torch

    import dqwarp.tasks.locomotion as loco
    from dqwarp.tasks.dqbench import BenchTask

    cfg = bench_task_cfg(args.worlds, args.checkpoint, args.terrain, args.seed, _variant(args))
    with quiet():
        task = BenchTask(cfg)
    expert = None
    if args.hl_policy == "scripted":
        from dqwarp.policies.scripted import ScriptedExpert

        expert = ScriptedExpert(task.num_envs, task.num_grasps)
    zeros = torch.zeros(task.num_envs, task.num_actions)
    obs = task.get_observations()

    def run(steps: int) -> tuple[float, float, int]:
        """(seconds in BenchTask.step, seconds in the expert, low-level steps)."""
        nonlocal obs
        spent = hl_pol = 0.0
        ll = 0
        for _ in range(steps):
            t0 = time.perf_counter()
            if expert is not None:
                with torch.inference_mode():
                    actions = expert(obs)
            else:
                actions = zeros
            t1 = time.perf_counter()
            ll += cfg.ll_steps[task._hl_step % len(cfg.ll_steps)]
            obs, _, dones, _ = task.step(actions)
            t2 = time.perf_counter()
            if expert is not None:
                expert.reset(dones)
            spent += t2 - t1
            hl_pol += t1 - t0
        return spent, hl_pol, ll

    run(args.hl_warmup)
    plain, _, _ = run(args.hl_steps)
    prof = Profiler()
    world = task.world
    world.step = prof.wrap(PHYSICS, world.step)
    saved_llp = task.llp
    task.llp = prof.wrap(POLICY, saved_llp)
    saved_log = loco.step_log
    loco.step_log = prof.wrap(STEP_LOG, saved_log)
    prof.patch_launch()
    try:
        total, hl_pol, ll = run(args.hl_steps)
    finally:
        prof.unpatch_launch()
        loco.step_log = saved_log
        task.llp = saved_llp
        del world.step
    rep = {"ms_per_step_uninstrumented": round(1e3 * plain / args.hl_steps, 3)}
    rep.update(prof.report(total, args.hl_steps, us_per_call))
    rep["ll_steps_per_hl_step"] = round(ll / args.hl_steps, 3)
    rep["hl_policy_ms_per_step"] = round(1e3 * hl_pol / args.hl_steps, 3) if expert is not None else 0.0
    return rep


# ----------------------------------------------------------------------------------------------- output
def write_markdown(result: dict, path: Path) -> None:
    s = result["settings"]
    lo, hi = result["low_level"], result["high_level"]
    m = result["machine"]
    lines = [
        "# Where the time of one step goes (CPU)",
        "",
        f"Command: `{result['command']}`",
        "",
        f"{result['date']}, {m['platform']}, {m['cpu_count']} CPUs, load average before/after "
        f"{result['load_avg_before']} / {result['load_avg_after']}; Warp {result['versions']['warp']}, Newton "
        f"{result['versions']['newton']}, torch {result['versions']['torch']} ({s['torch_threads']} threads). "
        f"{s['worlds']} worlds, {s['terrain']} terrain, averaged over {s['steps']} low-level and {s['hl_steps']} "
        f"high-level steps ({s['hl_policy']} high-level actions). Times are wall ms per step of all worlds, "
        "measured from outside the library (`tools/profile_steps.py`): the physics is the captured Warp graph "
        "(arm IK and platform kernels are inside it), kernels are the eager `wp.launch` calls (launch overhead "
        "included), the remainder is Python and torch bookkeeping in the tasks plus the timers "
        f"({result['instrumentation']['us_per_call']} us per timed call).",
        "",
    ]
    head = "| part | low-level step [ms] | share |"
    sep = "|---|---|---|"
    if hi:
        head += " high-level step [ms] | share |"
        sep += "---|---|"
    lines += [head, sep]
    present = {p["part"] for p in lo["parts"]} | ({p["part"] for p in hi["parts"]} if hi else set())
    order = [PHYSICS, POLICY, *(f"kernels: {g}" for g, _ in (*KERNEL_GROUPS, ("other", ()))), STEP_LOG, REMAINDER]
    names = [p for p in order if p in present]
    by = lambda rep: {p["part"]: p for p in rep["parts"]}  # noqa: E731
    lo_by, hi_by = by(lo), (by(hi) if hi else {})

    def cell(d, name):
        p = d.get(name)
        return f" {p['ms_per_step']:.2f} | {100 * p['share']:.1f} % |" if p else " - | - |"

    for name in names:
        lines.append(f"| {name} |" + cell(lo_by, name) + (cell(hi_by, name) if hi else ""))
    total = f"| **total (instrumented)** | **{lo['ms_per_step']:.2f}** | 100 % |"
    plain = f"| uninstrumented step | {lo['ms_per_step_uninstrumented']:.2f} | |"
    if hi:
        total += f" **{hi['ms_per_step']:.2f}** | 100 % |"
        plain += f" {hi['ms_per_step_uninstrumented']:.2f} | |"
    lines += [total, plain, ""]
    if hi:
        lines += [
            f"One high-level step ran {hi['ll_steps_per_hl_step']} low-level steps on average; the high-level "
            f"policy ({s['hl_policy']}) took {hi['hl_policy_ms_per_step']:.2f} ms per step outside the step.",
            "",
        ]
    lines += ["Kernels (eager launches), ms per step and launches per step:", "",
              "| kernel | group | low level ms | calls | high level ms | calls |", "|---|---|---|---|---|---|"]
    knames = list(lo["kernels"])
    if hi:
        knames += [k for k in hi["kernels"] if k not in knames]
    for k in knames:
        a = lo["kernels"].get(k)
        b = hi["kernels"].get(k) if hi else None
        g = (a or b)["group"]
        fa = f"{a['ms_per_step']:.3f} | {a['calls_per_step']}" if a else "- | -"
        fb = f"{b['ms_per_step']:.3f} | {b['calls_per_step']}" if b else "- | -"
        lines.append(f"| `{k}` | {g} | {fa} | {fb} |")
    lines.append("")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


def _variant(args) -> Variant:
    return Variant(name=args.physics, physics=args.physics, threads=args.physics_threads)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--worlds", type=int, default=64, help="worlds of both tasks")
    ap.add_argument("--steps", type=int, default=50, help="low-level steps averaged over")
    ap.add_argument("--hl-steps", type=int, default=10, help="high-level steps averaged over")
    ap.add_argument("--warmup", type=int, default=5, help="untimed low-level steps first")
    ap.add_argument("--hl-warmup", type=int, default=1, help="untimed high-level steps first")
    ap.add_argument("--hl-policy", choices=("scripted", "zero"), default="scripted", help="high-level actions")
    ap.add_argument("--skip-hl", action="store_true", help="profile the low-level step only")
    ap.add_argument("--terrain", choices=("rough", "flat"), default="rough")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--torch-threads", type=int, default=0, help="torch threads (0: torch default)")
    ap.add_argument("--physics", choices=("mujoco_warp", "mujoco_c"), default="mujoco_c", help="physics backend")
    ap.add_argument("--physics-threads", type=int, default=1, help="threads of the MuJoCo C batch")
    ap.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT, help="LLP checkpoint")
    ap.add_argument("--json", type=Path, default=None, help="write the JSON here")
    ap.add_argument("--md", type=Path, default=None, help="write the Markdown table here")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.worlds < 1 or args.steps < 1 or args.hl_steps < 1 or args.warmup < 0 or args.hl_warmup < 0:
        ap.error("--worlds, --steps and --hl-steps must be positive")
    if not args.checkpoint.is_file():
        ap.error(f"LLP checkpoint not found: {args.checkpoint}")
    import mujoco
    import newton
    import torch
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    load_before = [round(x, 2) for x in os.getloadavg()]
    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    us = calibrate()
    low = profile_low_level(args, us)
    high = None if args.skip_hl else profile_high_level(args, us)
    result = {
        "benchmark": "profile_steps",
        "command": " ".join(["python tools/profile_steps.py", *(sys.argv[1:] if argv is None else argv)]),
        "date": date,
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "python": sys.version.split()[0]},
        "load_avg_before": load_before,
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
        "versions": {"warp": wp.__version__, "newton": getattr(newton, "__version__", "?"),
                     "mujoco": mujoco.__version__, "torch": torch.__version__},
        "settings": {"worlds": args.worlds, "steps": args.steps, "hl_steps": args.hl_steps, "warmup": args.warmup,
                     "hl_warmup": args.hl_warmup, "terrain": args.terrain, "seed": args.seed, "physics": args.physics,
                     "physics_threads": args.physics_threads,
                     "hl_policy": None if args.skip_hl else args.hl_policy, "checkpoint": str(args.checkpoint),
                     "torch_threads": torch.get_num_threads()},
        "instrumentation": {"us_per_call": us},
        "low_level": low,
        "high_level": high,
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    if args.md is not None:
        write_markdown(result, args.md)

    def top(rep):
        best = max(rep["parts"], key=lambda p: p["ms_per_step"])
        return f"{rep['ms_per_step']:.1f} ms/step ({best['part']} {100 * best['share']:.0f} %)"

    msg = f"profile_steps [N={args.worlds}, load {load_before[0]}]: low level {top(low)}"
    if high:
        msg += f"; high level {top(high)}"
    print(msg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
