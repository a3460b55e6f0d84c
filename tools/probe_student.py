"""What a distilled student reads: its action errors against its teacher with the images as rendered and with them
set to zero, and (with an auxiliary target) how well its latent locates the object, by what the cameras see.

``python tools/probe_student.py CHECKPOINT [--steps 30] [--num-envs 32] [--seed 7] [--driver teacher|student]
[--json OUT]``

``CHECKPOINT`` is a student run's ``model_<it>.pt`` beside its ``config.json``; its teacher is the run's
``teacher_checkpoint``. The task is the run's, rendered, with ``--num-envs`` worlds and ``--seed`` (a tuning seed:
not one of the benchmark's reporting seeds). For ``--steps`` high-level steps the ``--driver`` steps the worlds, and
on every state:

* ``errors``: the mean absolute error of the student's action against the teacher's, per action dimension, in
  units of the dimension's range and clip-aware (:func:`dqwarp.imitation.action_errors`, the student's loss);
  ``errors_zeroed``: the same with the image group set to zero. Nearly equal rows mean the student acts on its
  proprioception alone. ``errors_copy``: the same for the action applied at the previous step in the same episode
  (the last action the student's ``proprio`` holds) as the prediction: how far a copycat gets without images.
  ``loss``: for each of the three, the mean squared error over the dimensions, the student's training loss (the
  absolute errors above weigh the copycat's rare large misses, at a phase change, less than the loss does).
* ``aux`` (a student trained with ``--distill aux_weight``): the mean distance [m] of its auxiliary head's position
  to the object's (the ``teacher`` group's first 3 columns, robot frame) with the images, with them zeroed, and of
  the batch's mean position (the predictor that knows nothing); and split by what the cameras see (the object's
  mask in the newest base frame; only in the newest wrist frame; in an older frame only; in no frame): the share
  of the samples, the head's error and the object's distance; and by the object's distance (``DISTANCE_BANDS``).
* ``estimate`` (a student with a teacher head, ``--distill teacher_head=true``): per part of the estimated teacher
  latent (``dqwarp.models.dsm.STATE_PARTS``, the encoded object feature, the GFM's output), the root mean squared
  error of the student's estimate against the teacher's latent on the same state, the spread of the teacher's (its
  root mean squared deviation from the batch's mean: a constant predictor's error), and the loss of the teacher head's
  action when that part alone is given the teacher's value (``all``: every part; 0 up to rounding, as the head is
  the teacher's): which part's error costs the action most.

Not a benchmark: the figures are for finding why a student fails (``docs/log/student.md``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ACTION_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper", "vx", "yaw_rate")
DISTANCE_BANDS = (0.0, 0.5, 1.0, float("inf"))
"""Edges [m] of the object's distance from the robot-frame origin by which the auxiliary error is also split."""
VIEWS = {
    "base": "the object's mask in the newest base frame",
    "wrist_only": "not in the newest base frame, in the newest wrist frame",
    "older_only": "in no newest frame, in an older one",
    "none": "in no frame of either view",
}


def probe(checkpoint: Path, *, steps: int, num_envs: int, seed: int, driver: str) -> dict:
    """Run the probe (see the module docstring) and return its summary."""
    import torch

    from dqwarp.export_policy import _task
    from dqwarp.imitation import action_errors, action_scale
    from dqwarp.models.dsm import FRAMES, MODALITIES
    from dqwarp.models.dsm import VIEWS as VIEW_COUNT
    from dqwarp.policies.teacher import load_run_model

    config = checkpoint.parent / "config.json"
    run = json.loads(config.read_text())
    if run.get("stage") != "student":
        raise ValueError(f"{checkpoint}: not a student run's checkpoint (its run's stage: {run.get('stage')!r})")
    torch.manual_seed(0)
    task = _task("student", config, num_envs, seed)
    obs = task.get_observations()
    student = load_run_model(checkpoint, obs, "student")
    teacher = load_run_model(run["teacher_checkpoint"], obs, "teacher")
    scale = action_scale(task.cfg)
    has_aux = getattr(student, "aux_head", None) is not None
    head = getattr(student, "teacher_head", None)
    parts = head.parts if head is not None else {}
    estimates, targets, proprios, labels = [], [], [], []
    errors, zeroed, copies, rows = [], [], [], []
    last = fresh = None  # the action applied at the previous step, and which worlds reset after it
    images = student.student_groups.image_group

    def keeping_state(fn, *a):
        """``fn(*a)`` with a recurrent student's hidden state left as it was."""
        hidden = student.get_hidden_state() if student.is_recurrent else None
        hidden = hidden.clone() if hidden is not None else None
        out = fn(*a)
        if student.is_recurrent:
            student.reset(hidden_state=hidden)
        return out

    with torch.inference_mode():
        for _ in range(steps):
            label = teacher(obs)
            blank = obs.clone()
            blank[images] = torch.zeros_like(blank[images])
            if has_aux:
                target = obs[student.aux_group][:, slice(*student.aux_columns)]
                # (B, view, frame, modality, H, W) as the DSM reads it: whether each view's frame shows the mask
                img = obs[images]
                seen = img.view(img.shape[0], VIEW_COUNT, FRAMES, MODALITIES, -1)[:, :, :, 0].sum(-1) > 0
                base, wrist, anything = seen[:, 0, -1], seen[:, 1, -1], seen.flatten(1).any(1)
                view = torch.where(base, 0, torch.where(wrist, 1, torch.where(anything, 2, 3)))
                dist = [(keeping_state(lambda o: student.aux_head(student.get_latent(o)), o) - target).norm(dim=-1)
                        for o in (obs, blank)]
                mean = (target - target.mean(0)).norm(dim=-1)
                rows.append(torch.stack([dist[0], dist[1], mean, target.norm(dim=-1), view.float()], 1))
            if head is not None:
                estimates.append(keeping_state(lambda o: student.mlp(student.get_latent(o)), obs))
                targets.append(head.target(teacher.get_latent(obs)))
                proprios.append(obs["proprio"].clone())
                labels.append(label)
            action = student(obs)
            errors.append(action_errors(action, label, scale, clip_aware=True).abs())
            zeroed.append(action_errors(keeping_state(student, blank), label, scale, clip_aware=True).abs())
            if last is not None and not fresh.all():
                copies.append(action_errors(last[~fresh], label[~fresh], scale, clip_aware=True).abs())
            last = (label if driver == "teacher" else action).clone()
            obs, _, dones, _ = task.step(last)
            fresh = dones.bool()
            student.reset(fresh)
    err = torch.cat(errors).mean(0).tolist()
    err0 = torch.cat(zeroed).mean(0).tolist()
    loss = {k: float(torch.cat(v).square().mean()) if v else None
            for k, v in (("errors", errors), ("errors_zeroed", zeroed), ("errors_copy", copies))}
    out = {
        "checkpoint": str(checkpoint),
        "teacher": run["teacher_checkpoint"],
        "steps": steps,
        "num_envs": num_envs,
        "seed": seed,
        "driver": driver,
        "errors": dict(zip(ACTION_NAMES, err, strict=True)),
        "errors_zeroed": dict(zip(ACTION_NAMES, err0, strict=True)),
        "errors_copy": dict(zip(ACTION_NAMES, torch.cat(copies).mean(0).tolist(), strict=True)) if copies else None,
        "loss": loss,
    }
    if has_aux:
        r = torch.cat(rows).numpy()
        aux = {"images_m": float(r[:, 0].mean()), "zeroed_m": float(r[:, 1].mean()),
               "batch_mean_m": float(r[:, 2].mean())}
        for k, name in enumerate(VIEWS):
            m = r[:, 4] == k
            aux[name] = {"share": float(m.mean()), "error_m": float(r[m, 0].mean()) if m.any() else float("nan"),
                         "distance_m": float(r[m, 3].mean()) if m.any() else float("nan")}
        aux["by_distance"] = []
        for lo, hi in zip(DISTANCE_BANDS[:-1], DISTANCE_BANDS[1:], strict=True):
            m = (r[:, 3] >= lo) & (r[:, 3] < hi)
            aux["by_distance"].append({"from_m": lo, "to_m": hi, "share": float(m.mean()),
                                       "error_m": float(r[m, 0].mean()) if m.any() else float("nan")})
        out["aux"] = aux
    if head is not None:
        est, tgt, pro, lab = (torch.cat(v) for v in (estimates, targets, proprios, labels))
        estimate = {}
        for name, idx in {**parts, "all": list(range(est.shape[-1]))}.items():
            given = est.clone()
            given[:, idx] = tgt[:, idx]
            with torch.inference_mode():
                loss_given = float(action_errors(head(given, pro), lab, scale, clip_aware=True).square().mean())
            estimate[name] = {
                "rmse": float((est[:, idx] - tgt[:, idx]).square().mean().sqrt()) if name != "all" else None,
                "spread": float((tgt[:, idx] - tgt[:, idx].mean(0)).square().mean().sqrt()) if name != "all" else None,
                "loss_given": loss_given,
            }
        out["estimate"] = estimate
    return out


def _print(out: dict) -> None:
    print(f"{out['checkpoint']}: {out['steps']} steps x {out['num_envs']} worlds, seed {out['seed']}, "
          f"{out['driver']} driving; mean |error| to the teacher in units of each range")
    print(f"{'':>16}" + "".join(f"{n:>10}" for n in ACTION_NAMES) + f"{'loss':>10}")
    for key, label in (("errors", "images"), ("errors_zeroed", "images zeroed"), ("errors_copy", "last action")):
        if out[key] is not None:
            print(f"{label:>16}" + "".join(f"{out[key][n]:>10.3f}" for n in ACTION_NAMES)
                  + f"{out['loss'][key]:>10.4f}")
    est = out.get("estimate")
    if est:
        print(f"teacher-latent estimate (normalised units): rmse / the teacher's spread; the action loss with that "
              f"part given (none given: {out['loss']['errors']:.4f})")
        for name, v in est.items():
            if v["rmse"] is None:
                print(f"  {name:>18}: loss {v['loss_given']:.4f}")
            else:
                print(f"  {name:>18}: {v['rmse']:.3f} / {v['spread']:.3f}, loss {v['loss_given']:.4f}")
    aux = out.get("aux")
    if aux:
        print(f"auxiliary position error [m]: images {aux['images_m']:.3f}, zeroed {aux['zeroed_m']:.3f}, "
              f"the batch's mean {aux['batch_mean_m']:.3f}")
        for name, what in VIEWS.items():
            v = aux[name]
            print(f"  {what}: {v['share']:.3f} of the samples, error {v['error_m']:.3f} m, "
                  f"object at {v['distance_m']:.2f} m")
        for v in aux["by_distance"]:
            print(f"  object {v['from_m']:.1f}-{v['to_m']:.1f} m away: {v['share']:.3f} of the samples, "
                  f"error {v['error_m']:.3f} m")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="a student run's model_<it>.pt (beside its config.json)")
    ap.add_argument("--steps", type=int, default=30, help="high-level steps")
    ap.add_argument("--num-envs", type=int, default=32, help="worlds")
    ap.add_argument("--seed", type=int, default=7, help="task seed (a tuning seed, not a reporting one)")
    ap.add_argument("--driver", choices=("teacher", "student"), default="teacher", help="whose action steps the worlds")
    ap.add_argument("--json", type=Path, default=None, help="write the summary here")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.num_envs < 1:
        ap.error("--steps and --num-envs must be at least 1")
    if not args.checkpoint.is_file() or not (args.checkpoint.parent / "config.json").is_file():
        ap.error(f"{args.checkpoint}: expected a student run's checkpoint beside its config.json")
    try:
        out = probe(args.checkpoint, steps=args.steps, num_envs=args.num_envs, seed=args.seed, driver=args.driver)
    except ValueError as e:
        ap.error(str(e))
    _print(out)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
