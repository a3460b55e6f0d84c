"""A perception warm-up for the vision students: fit the image encoder to the object's position before distilling.

``python -m dqwarp.encoder_pretrain collect --teacher CHECKPOINT --seeds 7 9 10 --out DIR`` drives the benchmark
task (as the teacher trained on it, cameras rendered) with the teacher, or with ``--driver STUDENT_CHECKPOINT`` a
student, and writes one ``seed<S>.pt`` per seed: every world's rendered ``images`` (float16, (N, 12, 54, 96)),
``proprio`` (N, 67) and ``target``, the object's position in the robot frame (N, 3) [m] (the ``teacher`` group's
first columns, the students' auxiliary target) and ``latent_target``, the part of the teacher's latent a student
with a teacher head estimates (N, E) (:class:`~dqwarp.models.dsm.TeacherHead`: the object's pose and velocity, the
platform's position, the base's velocity in the teacher's normalised units, its encoded object feature, its GFM's
output), for ``--steps`` high-level steps after 3 (the first frames hold no history).

``python -m dqwarp.encoder_pretrain fit --student dsm_keypoints --data DIR/seed7.pt ... --val DIR/seed8.pt --out
FILE`` fits the student's image encoder (``ImageStudentModel.image_encoder``: the DSM's frame encoder, the CNN +
GRU's CNN) and a head ``[features, normalised proprio] -> 256 -> 3`` (ELU) to ``target`` by mean squared error
(Adam), or with ``--target latent`` a head ``-> 256 -> E`` to ``latent_target`` (the teacher head's estimate, whose
object feature the position alone does not teach the encoder), on the samples that show the object in the newest
frame of either view (:func:`in_view`), and keeps the encoder of the lowest mean validation error. The DSM's
features are its frame encoder's tokens of the newest base and the newest wrist frame (its encoder is shared by all
frames, so the fit needs only those); the CNN + GRU's its feature of the whole stack. ``FILE`` holds the encoder's
``state_dict`` (``"image_encoder"``), the head's (``"head"``) with its input normalisation, the student, the
validation errors per evaluation (mean, median, and the mean within :data:`NEAR_M` of the robot) and the data (a
``.json`` beside it without the weights); ``python -m dqwarp.train --stage student --image-encoder FILE`` starts the
student from it (:mod:`dqwarp.train`).

The DAgger students learn the object's place only through the action loss and the auxiliary loss, on data the
replay holds; on their own states they located it no better than the batch's mean (``docs/log/student.md``).
Here the encoder learns it from tens of thousands of labelled frames first (not the paper's).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from dqwarp.cli import ArgumentParser, UsageError, at_least, cli_main

__all__ = ["TARGETS", "collect", "fit", "image_encoder_features", "in_view", "load_image_encoder", "main"]

TARGETS = {"position": "target", "latent": "latent_target"}
"""``fit``'s targets and their keys in a collection: the object's position [m] (the default) or the teacher head's
estimate (``latent_target``, the teacher's normalised units)."""

FIRST_STEP = 3
"""Steps skipped at the start of a collection: the frame history is filled by then."""
NEAR_M = 0.8
"""Distance [m] of the object from the robot's base frame origin below which a validation sample counts as near
(the reach of a grasp), reported apart: far samples dominate the mean."""


def collect(teacher: str | Path, seeds: list[int], out: str | Path, *, steps: int = 120, num_envs: int = 32,
            driver: str | Path | None = None, progress: bool = True) -> list[Path]:
    """Drive the task with the teacher (or the student checkpoint ``driver``) and save its samples, one file per
    seed (see the module docstring); returns the files.

    Raises:
        FileNotFoundError, ValueError: a checkpoint that is missing or not of its stage.
    """
    import torch
    from tqdm import tqdm

    from dqwarp.export_policy import _task
    from dqwarp.models.dsm import TeacherHead
    from dqwarp.policies.teacher import load_run_model, teacher_run_config

    head = TeacherHead(teacher_run_config(teacher)["train"]["actor"], 9)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for seed in seeds:
        task = _task("student", Path(teacher).parent / "config.json", num_envs, seed)
        obs = task.get_observations()
        expert = load_run_model(teacher, obs, "teacher")
        policy = load_run_model(driver, obs, "student") if driver else expert
        images, proprio, target, latent = [], [], [], []
        with torch.inference_mode():
            for t in tqdm(range(steps + FIRST_STEP), desc=f"seed {seed}", disable=not progress):
                actions = policy(obs)
                if t >= FIRST_STEP:
                    images.append(obs["images"].half().clone())
                    proprio.append(obs["proprio"].clone())
                    target.append(obs["teacher"][:, :3].clone())
                    latent.append(head.target(expert.get_latent(obs)))
                obs, _, _, _ = task.step(actions)
        path = out / f"seed{seed}.pt"
        torch.save({"images": torch.cat(images), "proprio": torch.cat(proprio), "target": torch.cat(target),
                    "latent_target": torch.cat(latent), "latent_parts": head.parts, "driver": str(driver or teacher),
                    "seed": seed}, path)
        files.append(path)
        print(f"[encoder_pretrain] {path}: {len(target) * num_envs} samples", flush=True)
    return files


def image_encoder_features(model, images):
    """What the fit's head reads of a student's image encoder: for a DSM its frame encoder's tokens of the newest
    frame of each view, (B, 2 * token) (channels ``(view * 3 + 2) * 2 + k``); else ``encode_images`` flattened."""
    import torch

    from dqwarp.models.dsm import FRAMES, MODALITIES, VIEWS, DSMStudent

    if isinstance(model, DSMStudent):
        b, h, w = images.shape[0], images.shape[-2], images.shape[-1]
        newest = images.reshape(b, VIEWS, FRAMES, MODALITIES, h, w)[:, :, -1].reshape(b * VIEWS, MODALITIES, h, w)
        if model.encoder.channels_last:
            newest = newest.contiguous(memory_format=torch.channels_last)
        return model.image_encoder(newest).reshape(b, -1)
    return model.encode_images(images).flatten(1)


def _load(files: list[str | Path], target: str = "position") -> dict:
    """The collections' samples in view, with ``target`` the position's (N, 3) or the latent's (N, E)."""
    import torch

    key = TARGETS[target]
    parts = [torch.load(f, map_location="cpu", weights_only=False) for f in files]
    for f, p in zip(files, parts, strict=True):
        if not isinstance(p, dict) or not {"images", "proprio", key} <= set(p):
            raise ValueError(f"{f}: not a collection of dqwarp.encoder_pretrain with images, proprio and {key}")
        if p["images"].shape[1:] != parts[0]["images"].shape[1:]:
            raise ValueError(f"{f}: images of {tuple(p['images'].shape[1:])}, {files[0]}: "
                             f"{tuple(parts[0]['images'].shape[1:])}")
    keep = torch.cat([in_view(p["images"]) for p in parts])
    data = {k: torch.cat([p[key if k == "target" else k] for p in parts]) for k in ("images", "proprio", "target")}
    data["parts"] = parts[0].get("latent_parts", {}) if target == "latent" else {}
    del parts
    return {k: v[keep] if k != "parts" else v for k, v in data.items()}


def in_view(images):
    """Which samples (N,) show the object in the newest frame of either view (a mask pixel in channel 4 or 10 of
    (N, 12, H, W)): in the others the images say nothing of where it is, and their errors (the object out of view
    can be metres away) would dominate the fit."""
    from dqwarp.models.dsm import FRAMES, MODALITIES

    newest = [(view * FRAMES + FRAMES - 1) * MODALITIES for view in (0, 1)]
    return images[:, newest].flatten(1).amax(dim=1) > 0


def fit(student: str, data: list[str | Path], val: list[str | Path], out: str | Path, *, steps: int = 10000,
        batch_size: int = 64, learning_rate: float = 1e-3, eval_every: int = 500, seed: int = 0,
        target: str = "position", init: str | Path | None = None, progress: bool = True) -> dict:
    """Fit ``student``'s image encoder to the object's position (or with ``target="latent"`` to the teacher head's
    estimate) on ``data``, choose it on ``val`` and save it to ``out`` (see the module docstring); returns the
    record written beside the encoder (without its weights). ``init``: a :func:`fit` file of the same student whose
    encoder the fit starts from (None: a fresh one). With ``"latent"`` the errors are root mean squared
    (normalised units), overall and per part, beside the spread of the validation targets; the position's are
    distances [m].

    Raises:
        ValueError: an unknown student or target, a file that is not a collection (of that target), or a
            collection of another image size.
    """
    import torch
    from rsl_rl.utils import resolve_callable
    from tensordict import TensorDict
    from torch import nn
    from tqdm import tqdm

    from dqwarp.distill import STUDENT_MODELS, STUDENT_OPTIONS

    if student not in STUDENT_MODELS:
        raise ValueError(f"unknown student {student!r}; valid: {', '.join(STUDENT_MODELS)}")
    if target not in TARGETS:
        raise ValueError(f"unknown target {target!r}; valid: {', '.join(TARGETS)}")
    torch.manual_seed(seed)
    train, valid = _load(data, target), _load(val, target)
    parts = train.pop("parts")
    valid.pop("parts")
    if not len(train["target"]) or not len(valid["target"]):
        raise ValueError("no sample of the training or the validation data shows the object")
    if valid["images"].shape[1:] != train["images"].shape[1:]:
        raise ValueError(f"validation images of {tuple(valid['images'].shape[1:])}, training images of "
                         f"{tuple(train['images'].shape[1:])}")
    obs = TensorDict({"proprio": train["proprio"][:1], "images": train["images"][:1].float()}, batch_size=[1])
    model = resolve_callable(STUDENT_MODELS[student])(obs, {"student": ["proprio", "images"]}, "student", 9,
                                                      channels_last=True, **STUDENT_OPTIONS.get(student, {}))
    encoder = model.image_encoder
    if init is not None:
        encoder.load_state_dict(load_image_encoder(init, student))
    width = image_encoder_features(model, obs["images"]).shape[-1]
    mu, sd = train["proprio"].mean(0), train["proprio"].std(0) + 1e-3
    centre = train["target"].mean(0)  # the head predicts the offset from the training mean
    dim = train["target"].shape[-1]
    head = nn.Sequential(nn.Linear(width + mu.numel(), 256), nn.ELU(), nn.Linear(256, dim))
    optimizer = torch.optim.Adam([*encoder.parameters(), *head.parameters()], lr=learning_rate)

    def predict(images, proprio):
        return centre + head(torch.cat([image_encoder_features(model, images.float()), (proprio - mu) / sd], dim=-1))

    def residuals(d, chunk=256):
        encoder.eval()
        with torch.no_grad():
            r = torch.cat([predict(d["images"][i:i + chunk], d["proprio"][i:i + chunk]) - d["target"][i:i + chunk]
                           for i in range(0, len(d["target"]), chunk)])
        encoder.train()
        return r

    def errors(d):
        """Per sample: the distance [m] of the predicted position."""
        return residuals(d).norm(dim=-1)

    rms = target == "latent"
    spread = valid["target"] - (valid["target"].mean(0) if rms else centre)
    baseline = (spread.square().mean().sqrt() if rms else spread.norm(dim=-1).mean()).item()
    unit = "" if rms else " m"
    near = None if rms else valid["target"].norm(dim=-1) < NEAR_M  # the object's distance: a position's only
    history, best, best_state = [], float("inf"), None
    t0 = time.time()
    bar = tqdm(range(1, steps + 1), desc="encoder fit", disable=not progress)
    for step in bar:
        i = torch.randint(len(train["target"]), (batch_size,))
        sq = (predict(train["images"][i], train["proprio"][i]) - train["target"][i]).square()
        loss = sq.mean() if rms else sq.sum(-1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % eval_every == 0 or step == steps:
            if rms:
                r = residuals(valid)
                score = r.square().mean().sqrt().item()
                per_part = {name: [round(r[:, idx].square().mean().sqrt().item(), 4),
                                   round(spread[:, idx].square().mean().sqrt().item(), 4)]
                            for name, idx in parts.items()}
                history.append({"step": step, "val_rmse": round(score, 4), "val_parts_rmse_spread": per_part,
                                "wall_s": round(time.time() - t0, 1)})
                detail = ", ".join(f"{name} {v[0]:.3f} / {v[1]:.3f}" for name, v in per_part.items())
                print(f"[encoder_pretrain] step {step}: validation rmse {score:.3f} (the spread {baseline:.3f}); "
                      f"per part rmse / spread: {detail}", flush=True)
            else:
                e = errors(valid)
                score = e.mean().item()
                near_mean = e[near].mean().item() if near.any() else float("nan")
                history.append({"step": step, "val_mean_m": round(score, 4),
                                "val_median_m": round(e.median().item(), 4), "val_near_mean_m": round(near_mean, 4),
                                "wall_s": round(time.time() - t0, 1)})
                print(f"[encoder_pretrain] step {step}: validation error mean {score:.3f} m, median "
                      f"{e.median().item():.3f} m, within {NEAR_M} m {near_mean:.3f} m (the training mean predicts "
                      f"{baseline:.3f} m)", flush=True)
            bar.set_postfix(val=f"{score:.3f}{unit}")
            if score < best:
                best = score
                best_state = {"image_encoder": {k: v.detach().clone() for k, v in encoder.state_dict().items()},
                              "head": {k: v.detach().clone() for k, v in head.state_dict().items()}}
    record = {
        "student": student,
        "target": target,
        "train_samples": len(train["target"]),  # in view
        "val_samples": len(valid["target"]),
        "data": [str(f) for f in data],
        "val": [str(f) for f in val],
        "steps": steps,
        "batch_size": batch_size,
        "learning_rate": learning_rate,
        "seed": seed,
        "init": str(init) if init is not None else None,
        # position: the training mean's mean distance [m] and the best mean distance; latent: the validation
        # targets' spread and the best rmse (normalised units)
        "val_mean_predictor_m" if not rms else "val_spread": round(baseline, 4),
        **({} if rms else {"val_near_samples": int(near.sum())}),
        "best_val_mean_m" if not rms else "best_val_rmse": round(best, 4),
        "history": history,
        "wall_s": round(time.time() - t0, 1),
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # the head and its input normalisation too, to read the encoder's positions back (not needed to distil)
    torch.save({**record, **best_state, "proprio_mean": mu, "proprio_std": sd, "target_centre": centre}, out)
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    return record


def load_image_encoder(path: str | Path, student: str) -> dict:
    """The encoder ``state_dict`` of a :func:`fit` file for ``student``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a :func:`fit` file, or one of another student.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image encoder file")
    saved = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(saved, dict) or "image_encoder" not in saved:
        raise ValueError(f"{path}: not an image encoder of dqwarp.encoder_pretrain fit")
    if saved.get("student") != student:
        raise ValueError(f"{path}: an encoder of the {saved.get('student')!r} student, not of {student!r}")
    return saved["image_encoder"]


class _CommandParser(ArgumentParser):
    """A sub-command's parser: its refusals are one line too."""

    def __init__(self, prog: str = "", **kwargs):
        super().__init__("encoder_pretrain", **kwargs)
        self.prog = prog or self.prog


def _parser() -> ArgumentParser:
    ap = ArgumentParser("encoder_pretrain", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_CommandParser)
    c = sub.add_parser("collect", help="drive the task and save images, proprio and the object's position")
    c.add_argument("--teacher", required=True, help="the teacher checkpoint (beside its run's config.json)")
    c.add_argument("--driver", default=None, help="a student checkpoint that drives instead of the teacher")
    c.add_argument("--seeds", type=int, nargs="+", required=True, help="task seeds, one file each (tuning seeds)")
    c.add_argument("--steps", type=at_least(1), default=120, help="high-level steps kept per seed, after the first 3")
    c.add_argument("--num-envs", type=at_least(1), default=32, help="worlds (default 32)")
    c.add_argument("--out", required=True, help="folder of the seed<S>.pt files")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    f = sub.add_parser("fit", help="fit a student's image encoder to the object's position")
    f.add_argument("--student", default="dsm", help="the student (dqwarp.distill.STUDENT_MODELS; default dsm)")
    f.add_argument("--target", choices=tuple(TARGETS), default="position",
                   help="the object's position (default) or the teacher head's estimate of the teacher's latent")
    f.add_argument("--data", nargs="+", required=True, help="collections to fit")
    f.add_argument("--val", nargs="+", required=True, help="collections to choose the encoder on")
    f.add_argument("--init", default=None, help="a fit file of the same student to start the encoder from")
    f.add_argument("--steps", type=at_least(1), default=10000, help="optimizer steps (default 10000)")
    f.add_argument("--batch-size", type=at_least(1), default=64, help="samples per step (default 64)")
    f.add_argument("--learning-rate", type=float, default=1e-3, help="Adam's rate (default 1e-3)")
    f.add_argument("--eval-every", type=at_least(1), default=500, help="steps between validations (default 500)")
    f.add_argument("--threads", type=at_least(1), default=None, help="torch threads (default torch's)")
    f.add_argument("--out", required=True, help="the encoder file (a .json record beside it)")
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


@cli_main("encoder_pretrain")
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "collect":
            from dqwarp.warp_setup import init_warp

            init_warp()
            collect(args.teacher, args.seeds, args.out, steps=args.steps, num_envs=args.num_envs, driver=args.driver,
                    progress=not args.no_progress)
        else:
            if args.threads:
                import torch

                torch.set_num_threads(args.threads)
            record = fit(args.student, args.data, args.val, args.out, steps=args.steps, batch_size=args.batch_size,
                         learning_rate=args.learning_rate, eval_every=args.eval_every, target=args.target,
                         init=args.init, progress=not args.no_progress)
            if args.target == "latent":
                print(f"[encoder_pretrain] {args.out}: best validation rmse {record['best_val_rmse']:.3f} (the "
                      f"spread {record['val_spread']:.3f})", flush=True)
            else:
                print(f"[encoder_pretrain] {args.out}: best validation error {record['best_val_mean_m']:.3f} m "
                      f"(mean predictor {record['val_mean_predictor_m']:.3f} m)", flush=True)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(str(e)) from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
