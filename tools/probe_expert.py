"""Trace the scripted expert on DQ-Bench: where each episode ends, which phase it reached, how the grasp looked when
the gripper closed, and how much the trunk sways. The debugging companion of the benchmark table.

``python tools/probe_expert.py [--level 0] [--worlds 16] [--steps 60] [--platform-distance 0.75] [--hold-base]
[--harness] [--objects seen|ID,ID...] [--expert KEY=VALUE ...] [--seed 0] [--terrain rough] [--checkpoint LLP.pt]
[--contacts] [--phases] [--trace] [--verbose] [--json OUT] [--teacher CHECKPOINT]``

* Per finished episode: world, object, the highest expert phase reached (0 approach, 1 pre-grasp, 2 grasp, 3 close,
  4 lift) and its outcome flags (``BenchTask.last_episode``).
* At every close (the step a world enters phase 3): the object's origin and the chosen grasp point in the EE frame
  [m] (x approach, z closing), the alignment (cosine) of the EE's approach and closing axes with the grasp's, and
  the gripper joint [rad] (closed 0, open -1.57).
* Sway: the platform's displacement in the robot frame per high-level step [m] (median and 90th percentile over
  all worlds and steps with no reset); at level 0 the platform is static, so this is the trunk's motion.

``--contacts`` also records, per episode, the first robot shape that touched the object (body name and shape index
within the body, e.g. ``link06#2``, the fixed jaw's tip pad), the high-level step and the expert phase then, read
from MuJoCo's contact list after every low-level step (slow: one host copy per low-level step).

Time budget: the share of the robot-steps of finished episodes spent in each phase, over all of them and over the
failed ones (where the 15 s of an episode go), and per episode its steps per phase. ``--phases`` prints, per world,
one character per high-level step: the phase digit, ``|`` at an episode's end, and with ``--contacts`` a letter while
a robot shape touches the object (lowercase when the fixed jaw's ``link06`` is among them, uppercase otherwise:
``a``/``A`` in phase 0 ... ``e``/``E`` in phase 4).

``--teacher CHECKPOINT``: a teacher (a teacher run's ``model_*.pt`` or its DAgger clone ``dagger.pt``) drives, and
the expert runs beside it on the states the teacher visits, its actions the labels (DAgger's view); per expert phase
the summary's ``teacher_agreement`` and a printed table give the share of the steps, the EE step's RMS error against
the label, the mean lengths of both steps and their cosine, the rpy step's RMS error against the label's RMS, the
gripper's sign agreement and how often the EE is within the expert's ``grasp_tol`` of its grasp target.

``--trace`` adds a per-step record to the JSON (``trace``: per high-level step, per world, the phase, the object's,
EE's and EE goal's positions [m] (robot frame), the base commands, the expert's diagnostics
(``ScriptedExpert.info``: distances to the pre-grasp and grasp goals, the shortfall along the approach, the
orientation error, the descent gate and what it tests, the lead along the closing axis) and, with ``--contacts``,
the robot shapes touching the object).

``--hold-base`` zeroes the expert's base commands (reach-only: with ``--platform-distance 0.75`` the object starts
within the arm's reach); ``--harness`` also holds the trunk still with a PD wrench (``BenchConfig.harness``), which
leaves only the grasp. Not a benchmark: the figures are for finding what fails.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


class ObjectContacts:
    """The robot shapes touching each world's object, read from MuJoCo-Warp's contacts after a low-level step."""

    def __init__(self, world, max_dist: float = 0.002):
        if world.physics is not None:
            raise ValueError("ObjectContacts reads mujoco_warp's contact list: build its world on mujoco_warp")
        self.solver, self.max_dist = world.solver, max_dist
        self.geom_shape = world.solver.mjc_geom_to_newton_shape.numpy()
        body = world.model.shape_body.numpy()
        labels = list(world.model.body_label)
        first: dict[int, int] = {}  # body -> its first shape; a shape is named by its offset from it
        self.shape_name = {}
        for shape, b in enumerate(body):
            if b < 0:
                continue
            index = shape - first.setdefault(int(b), shape)
            name = labels[b].rsplit("/", 1)[-1]
            self.shape_name[shape] = name if name.startswith(("object", "platform")) else f"{name}#{index}"
        self.touching = [set() for _ in range(world.num_worlds)]

    def clear(self) -> None:
        for t in self.touching:
            t.clear()

    def __call__(self) -> None:
        data = self.solver.mjw_data
        n = int(data.nacon.numpy()[0])
        if n == 0:
            return
        geom, world, dist = (
            data.contact.geom.numpy()[:n],
            data.contact.worldid.numpy()[:n],
            data.contact.dist.numpy()[:n],
        )
        for (g0, g1), w, d in zip(geom, world, dist, strict=True):
            if d > self.max_dist:
                continue
            a = self.shape_name.get(int(self.geom_shape[w, g0]), "world")
            b = self.shape_name.get(int(self.geom_shape[w, g1]), "world")
            if a.startswith("object") != b.startswith("object"):
                other = b if a.startswith("object") else a
                if other not in ("platform", "world"):
                    self.touching[w].add(other)


def phase_share(episodes: list[dict]) -> list[float] | None:
    """Share of the high-level steps of ``episodes`` (each with ``phase_steps``, its steps per phase 0-4) spent in
    each phase, summed over the episodes (5 values, rounded to 0.001); ``None`` without steps."""
    total = np.sum([e["phase_steps"] for e in episodes], 0) if episodes else np.zeros(5)
    return (total / total.sum()).round(3).tolist() if total.sum() else None


class Agreement:
    """Per expert phase, how a driving teacher's actions compare with the expert's labels on the states it visits:
    EE position steps [m] and rpy steps [rad] as the task applies them (:func:`dqwarp.imitation.applied_actions`),
    the gripper's sign, and how often the EE is within ``grasp_tol`` [m] (the expert's) of its grasp target."""

    def __init__(self, grasp_tol: float):
        self.grasp_tol = grasp_tol
        self.rows = []

    def add(self, phase, label, act, err_grasp_m) -> None:
        self.rows.append((phase.clone(), label.clone(), act.clone(), err_grasp_m.clone()))

    def summary(self) -> dict:
        """{phase: share of the steps, ``ee_rmse_m`` (RMS of the 3-D error), ``ee_label_m`` and ``ee_act_m`` (mean
        step lengths), ``ee_cos`` (mean cosine of the two steps), ``rpy_rmse_rad`` and ``rpy_label_rad`` (per
        component RMS), ``gripper_agree`` (share of the same sign), ``ee_at_target`` (share within ``grasp_tol``)}."""
        import torch

        if not self.rows:
            return {}
        ph, lab, act, eg = (torch.cat([r[i] for r in self.rows]) for i in range(4))
        out = {}
        for p in range(5):
            m = ph == p
            if not bool(m.any()):
                continue
            dl, da = lab[m, 0:3], act[m, 0:3]
            out[str(p)] = {
                "share": float(m.float().mean()),
                "ee_rmse_m": float((da - dl).square().sum(-1).mean().sqrt()),
                "ee_label_m": float(dl.norm(dim=-1).mean()),
                "ee_act_m": float(da.norm(dim=-1).mean()),
                "ee_cos": float(torch.nn.functional.cosine_similarity(da, dl, dim=-1).mean()),
                "rpy_rmse_rad": float((act[m, 3:6] - lab[m, 3:6]).square().mean().sqrt()),
                "rpy_label_rad": float(lab[m, 3:6].square().mean().sqrt()),
                "gripper_agree": float(((act[m, 6] < 0) == (lab[m, 6] < 0)).float().mean()),
                "ee_at_target": float((eg[m] < self.grasp_tol).float().mean()),
            }
        return out


def probe(args: argparse.Namespace) -> dict:
    import dataclasses

    import torch

    from dqwarp.grasps import quat_xyzw_to_matrix
    from dqwarp.imitation import action_scale, applied_actions
    from dqwarp.kernels import dqbench as kb
    from dqwarp.policies.scripted import ExpertConfig, ScriptedExpert, expert_config_for
    from dqwarp.policies.teacher import action_task_fields
    from dqwarp.tasks.dqbench import EPISODE_FIELDS, BenchConfig, BenchTask, make_bench_cfg
    from dqwarp.terrain import make_terrain_cfg

    torch.set_num_threads(1)
    # the first robot shape to touch the object comes from mujoco_warp's contact list (MuJoCo C's batch has none)
    physics = "mujoco_warp" if args.contacts else args.physics
    low = dataclasses.replace(BenchConfig().low, terrain=make_terrain_cfg(mode=args.terrain), physics=physics)
    cfg = make_bench_cfg(
        num_envs=args.worlds,
        levels=(args.level,),
        objects=args.objects,
        seed=args.seed,
        platform_distance=args.platform_distance,
        llp_checkpoint=str(args.checkpoint) if args.checkpoint else None,
        low=low,
        harness=args.harness,
        **(action_task_fields(args.teacher, "teacher") if args.teacher is not None else {}),
    )
    task = BenchTask(cfg)
    n, k = task.num_envs, task.num_grasps
    contacts = ObjectContacts(task.world) if args.contacts else None
    if contacts is not None:
        task.on_low_step = contacts
    first_touch: list[dict | None] = [None] * n
    labeller = {}  # a teacher's run labels with the expert its DAgger warm start cloned
    if args.teacher is not None:
        from dqwarp.policies.teacher import teacher_run_config
        from dqwarp.run_folder import config_fields

        saved = teacher_run_config(args.teacher).get("warm_start", {}).get("dagger", {}).get("expert", {})
        labeller = config_fields(saved, ExpertConfig)
    expert = ScriptedExpert(n, k, expert_config_for(cfg, **{**labeller, **args.expert_overrides}))
    obs = task.get_observations()
    teacher, scale = None, action_scale(task.cfg)
    if args.teacher is not None:
        from dqwarp.policies.teacher import TeacherPolicy

        teacher = TeacherPolicy(args.teacher, obs)
    agree = Agreement(expert.cfg.grasp_tol)
    w = task.world
    max_phase = np.zeros(n, int)
    phase_steps = np.zeros((n, 5), int)  # this episode's high-level steps per expert phase
    strips = [""] * n
    trace = []
    episodes, closes, sway = [], [], []
    prev_plat = obs["teacher"][:, kb.T_PLATFORM_POS].clone()
    for step in range(args.steps):
        phase_before = expert.phase.clone()
        with torch.inference_mode():
            act = expert(obs)
            if teacher is not None:  # the teacher drives; the expert's action is the label it is compared with
                label, act = applied_actions(act, scale), applied_actions(teacher(obs), scale)
                agree.add(expert.phase, label, act, expert.info["err_grasp_m"])
            if args.hold_base:
                act[:, 7:9] = 0.0
        acting = expert.phase.numpy()  # the phase this step's action was made in
        phase_steps[np.arange(n), acting] += 1
        if args.trace:
            t0 = obs["teacher"]
            row = {
                "step": step,
                "phase": acting.tolist(),
                "object_m": t0[:, kb.T_OBJ_POS].tolist(),
                "ee_m": t0[:, kb.T_EE_POS].tolist(),
                "goal_m": t0[:, kb.T_GOAL_POS].tolist(),
                "base_cmd": act[:, 7:9].tolist(),
                **{k: v.tolist() for k, v in expert.info.items()},
            }
            trace.append(row)
        if contacts is not None:
            contacts.clear()
        obs, _, dones, _ = task.step(act)
        if args.trace and contacts is not None:
            trace[-1]["touching"] = [sorted(x) for x in contacts.touching]
        for i in range(n):
            c = str(acting[i])
            if contacts is not None and contacts.touching[i]:
                jaw = any(s.startswith("link06") for s in contacts.touching[i])
                c = "abcde"[acting[i]] if jaw else "ABCDE"[acting[i]]
            strips[i] += c + ("|" if dones[i] else "")
        if contacts is not None:
            for i in range(n):
                if first_touch[i] is None and contacts.touching[i] and not dones[i]:
                    first_touch[i] = {
                        "step": step,
                        "phase": int(expert.phase[i]),
                        "shapes": sorted(contacts.touching[i]),
                    }
        t = obs["teacher"]
        plat = t[:, kb.T_PLATFORM_POS]
        moved = (plat - prev_plat).norm(dim=1)
        sway.extend(moved[~dones].tolist())
        prev_plat = plat.clone()
        max_phase = np.maximum(max_phase, expert.phase.numpy())
        entered = (expert.phase == 3) & (phase_before != 3) & ~dones
        if entered.any():
            tn = t.numpy()
            R = quat_xyzw_to_matrix(tn[:, kb.T_EE_QUAT])
            ee, obj = tn[:, kb.T_EE_POS], tn[:, kb.T_OBJ_POS]
            g = obs["grasps"].view(n, k, kb.GRASP_FEATURES)[torch.arange(n), expert.choice.clamp(min=0)].numpy()
            for i in torch.nonzero(entered).flatten().tolist():
                closes.append(
                    {
                        "step": step,
                        "world": i,
                        "object": task.object_ids[i],
                        "object_in_ee_m": (R[i].T @ (obj[i] - ee[i])).tolist(),
                        "grasp_in_ee_m": (R[i].T @ (g[i, 0:3] - ee[i])).tolist(),
                        "approach_cos": float(g[i, 3:6] @ R[i][:, 0]),
                        "closing_cos": float(g[i, 6:9] @ R[i][:, 2]),
                        "gripper_rad": float(w.dof_pos[i, task._gripper_col]),
                    }
                )
        if args.verbose:
            print(f"{step:3d} phases {expert.phase.tolist()}", flush=True)
        for i in torch.nonzero(dones).flatten().tolist():
            rec = dict(zip(EPISODE_FIELDS, task.last_episode[i].tolist(), strict=True))
            ep = {
                "world": i,
                "object": task.object_ids[i],
                "max_phase": int(max_phase[i]),
                "phase_steps": phase_steps[i].tolist(),
                **rec,
            }
            if contacts is not None:
                ep["first_touch"] = first_touch[i]
                first_touch[i] = None
            episodes.append(ep)
            max_phase[i] = 0
            phase_steps[i] = 0
        expert.reset(dones)
    outcomes = ("success", "dropped", "fell_off", "robot_fell", "time_out")
    sway_a = np.asarray(sway) if sway else np.zeros(1)

    return {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "llp_checkpoint": task.llp_checkpoint,
        "episodes": episodes,
        "closes": closes,
        "phase_strips": strips,
        **({"trace": trace} if args.trace else {}),
        "summary": {
            "finished_episodes": len(episodes),
            "outcomes": {o: int(sum(e[o] for e in episodes)) for o in outcomes},
            "max_phase_histogram": {p: int(sum(e["max_phase"] == p for e in episodes)) for p in range(5)},
            "phase_share": phase_share(episodes),
            "phase_share_failed": phase_share([e for e in episodes if not e["success"]]),
            "closes": len(closes),
            "median_abs_grasp_in_ee_m": np.median(np.abs([c["grasp_in_ee_m"] for c in closes]), 0).tolist()
            if closes
            else None,
            **({"teacher_agreement": agree.summary()} if teacher is not None else {}),
            "sway_median_m": float(np.median(sway_a)),
            "sway_p90_m": float(np.percentile(sway_a, 90)),
        },
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", type=int, default=0, choices=(0, 1, 2, 3, 4), help="platform level")
    ap.add_argument("--worlds", type=int, default=16)
    ap.add_argument("--steps", type=int, default=60, help="high-level steps")
    ap.add_argument("--platform-distance", type=float, default=0.75, help="platform start ahead of the robot [m]")
    ap.add_argument("--hold-base", action="store_true", help="zero the expert's base commands (reach only)")
    ap.add_argument(
        "--harness", action="store_true", help="hold the trunk with a PD wrench (BenchConfig.harness): grasping only"
    )
    ap.add_argument("--objects", default="seen", help="seen, unseen, all or YCB ids separated by commas")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--terrain", choices=("rough", "flat"), default="rough")
    ap.add_argument("--checkpoint", type=Path, default=None, help="LLP checkpoint (default: the committed one)")
    ap.add_argument(
        "--contacts", action="store_true", help="record the first robot shape to touch each object (on mujoco_warp)"
    )
    ap.add_argument("--physics", choices=("mujoco_warp", "mujoco_c"), default=None, help="physics (default: CPU's)")
    ap.add_argument(
        "--teacher", type=Path, default=None,
        help="a teacher checkpoint (its run folder's model_*.pt or dagger.pt) drives; the expert labels its states "
        "(with the settings of the expert its run's DAgger warm start cloned; --expert changes them)",
    )
    ap.add_argument("--trace", action="store_true", help="record every step's state and diagnostics in the JSON")
    ap.add_argument("--phases", action="store_true", help="print each world's phase per step (one character each)")
    ap.add_argument("--verbose", action="store_true", help="print the phases every step")
    ap.add_argument("--json", type=Path, default=None, help="write the full trace here")
    ap.add_argument(
        "--expert",
        action="append",
        metavar="KEY=VALUE",
        help="override a scripted-expert field (dqwarp.policies.scripted.ExpertConfig; JSON value); repeatable",
    )
    args = ap.parse_args(argv)
    from dqwarp.policies.scripted import ExpertConfig
    from dqwarp.train import parse_overrides

    args.expert_overrides = parse_overrides(args.expert, ExpertConfig, flag="--expert")
    if args.worlds < 1 or args.steps < 1:
        raise SystemExit("--worlds and --steps must be >= 1")
    if args.objects not in ("seen", "unseen", "all"):
        args.objects = tuple(x.strip() for x in args.objects.split(",") if x.strip())
    out = probe(args)
    for e in out["episodes"]:
        flags = [k for k in ("success", "dropped", "fell_off", "robot_fell", "time_out") if e[k]]
        touch = f" first touch {e['first_touch']}" if "first_touch" in e else ""
        print(
            f"world {e['world']:3d} {e['object']:24s} max phase {e['max_phase']} steps {e['steps']:3d} {flags}{touch}"
        )
    for c in out["closes"]:
        print(
            f"close: world {c['world']} {c['object']} grasp in EE {np.round(c['grasp_in_ee_m'], 3).tolist()} "
            f"object in EE {np.round(c['object_in_ee_m'], 3).tolist()} approach cos {c['approach_cos']:.2f} "
            f"closing cos {c['closing_cos']:.2f} gripper {c['gripper_rad']:+.2f}"
        )
    agreement = out["summary"].get("teacher_agreement")
    if agreement:
        print(
            "phase | share | EE error [cm] | EE label / teacher [cm] | cos | rpy error / label [rad] | gripper | "
            "at target"
        )
        for p, a in agreement.items():
            print(
                f"{p} | {a['share']:.3f} | {100 * a['ee_rmse_m']:.2f} | {100 * a['ee_label_m']:.2f} / "
                f"{100 * a['ee_act_m']:.2f} | {a['ee_cos']:.2f} | {a['rpy_rmse_rad']:.3f} / {a['rpy_label_rad']:.3f} | "
                f"{a['gripper_agree']:.3f} | {a['ee_at_target']:.3f}"
            )
    if args.phases:
        for i, strip in enumerate(out["phase_strips"]):
            print(f"{i:3d} {strip}")
        print("digit: phase (0 approach, 1 pre-grasp, 2 grasp, 3 close, 4 lift); letter: touching the object")
        print("(lowercase: the fixed jaw's link06 among the shapes); |: episode end")
    print(json.dumps(out["summary"]))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
