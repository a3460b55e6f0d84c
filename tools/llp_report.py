"""Publish an LLP training run as the default checkpoint in ``checkpoints/llp/`` (model, report, curves, eval).

``python tools/llp_report.py --run-dir runs/llp_cpu [--episodes 256] [--skip-eval]`` copies the newest checkpoint,
plots the curves, evaluates it with ``dqwarp.eval --stage llp`` (unless skipped) and writes the report: command,
commit, machine, wall time, iterations, env-steps, eval figures. Commit the folder afterwards.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

from plot_training import load_scalars, plot  # noqa: E402


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", type=Path, required=True, help="rsl-rl run folder")
    ap.add_argument("--out-dir", type=Path, default=REPO / "checkpoints" / "llp", help="where to publish")
    ap.add_argument("--episodes", type=int, default=256, help="evaluation episodes")
    ap.add_argument("--skip-eval", action="store_true", help="do not evaluate")
    ap.add_argument("--notes", default="", help="free text added to the report")
    ap.add_argument(
        "--env-steps",
        type=int,
        default=None,
        help="total env-steps of a run resumed across folders with other world counts (default: iterations x "
        "this folder's worlds x steps)",
    )
    args = ap.parse_args()

    from dqwarp.train import _latest_checkpoint

    ckpt = _latest_checkpoint(args.run_dir)
    if ckpt is None:
        raise SystemExit(f"no checkpoint in {args.run_dir}")
    cfg = json.loads((args.run_dir / "config.json").read_text())
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy2(ckpt, out / "model.pt")
    shutil.copy2(args.run_dir / "config.json", out / "config.json")
    plot(args.run_dir, out / "curves.png")
    s = load_scalars(args.run_dir)
    iters = len(s.get("Train/mean_reward", ([], []))[0])
    import torch

    it = int(torch.load(ckpt, weights_only=False)["iter"])
    steps_per_it = cfg["train"]["num_steps_per_env"] * cfg["task"]["num_envs"]
    wall = s.get("Train/mean_reward/time", ([0], [0]))[0]
    env_steps = f"{args.env_steps:,}" if args.env_steps else f"about {(it + 1) * steps_per_it:,}"
    eval_block = "not evaluated"
    if not args.skip_eval:
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "dqwarp.eval",
                "--stage",
                "llp",
                "--checkpoint",
                str(out / "model.pt"),
                "--episodes",
                str(args.episodes),
                "--json",
                str(out / "eval.json"),
                "--no-progress",
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            raise SystemExit(r.stdout[-3000:] + r.stderr[-3000:])
        ev = json.loads((out / "eval.json").read_text())
        keys = (
            "vx_rms_error",
            "vx_rms_error_forward",
            "vx_rms_error_backward",
            "yaw_rate_rms_error",
            "ee_pos_error_median_stand",
            "ee_pos_error_median_walk",
            "ee_orn_error_median",
            "ee_pos_error_median_all",
            "ee_reachable_fraction",
            "fall_rate",
            "episodes",
        )
        eval_block = "\n".join(
            f"| {k} | {ev[k]:.4g} |" if isinstance(ev[k], float) else f"| {k} | {ev[k]} |" for k in keys
        )
        eval_block = "| metric | value |\n|---|---|\n" + eval_block
    text = f"""# LLP checkpoint report

* checkpoint: `checkpoints/llp/model.pt` (iteration {it}, from `{ckpt.name}` of `{args.run_dir}`)
* command: `{cfg.get("command", "?")}`
* commit of the code at publication: `{_git("rev-parse", "--short", "HEAD")}`
* machine: {platform.machine()}, {platform.processor() or "cpu"}, 2 cores, no GPU ({platform.platform()})
* iterations logged in this run folder: {iters}; env-steps: {env_steps}
  ({cfg["task"]["num_envs"]} worlds x {cfg["train"]["num_steps_per_env"]} steps per iteration in this folder)
* wall time of the logged iterations: {max(wall) if wall else 0:.0f} s

Curves: ![curves](curves.png)

Evaluation (`python -m dqwarp.eval --stage llp --checkpoint checkpoints/llp/model.pt --episodes {args.episodes}`,
rough terrain 0-0.1 m, seed 0):

{eval_block}

{args.notes}
"""
    (out / "REPORT.md").write_text(text)
    print(out / "REPORT.md")


if __name__ == "__main__":
    main()
