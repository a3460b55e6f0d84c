"""Plot the training curves of an rsl-rl run folder (TensorBoard event files) into one PNG.

``python tools/plot_training.py RUN_DIR --out curves.png``: mean reward, mean episode length, and every
``reward/<term>`` scalar (per-step mean of the weighted term) against the iteration.

``python tools/plot_training.py RUN_DIR --dagger --out dagger.png``: the teacher's DAgger warm start from its
``dagger.json``: per round the success rate of the episodes finished in it (± binomial standard error) beside the
expert's share of the actions, and the fit's phase accuracy and attention match.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def load_scalars(run_dir: Path) -> dict[str, tuple[list[int], list[float]]]:
    """All scalars of the event files in ``run_dir`` as {tag: (steps, values)}, merged over files."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted(run_dir.glob("events.out.tfevents.*"))
    if not files:
        raise FileNotFoundError(f"no TensorBoard event files in {run_dir}")
    out: dict[str, dict[int, float]] = {}
    for f in files:
        ea = EventAccumulator(str(f), size_guidance={"scalars": 0})
        ea.Reload()
        for tag in ea.Tags()["scalars"]:
            for e in ea.Scalars(tag):
                out.setdefault(tag, {})[e.step] = e.value
    return {t: (sorted(v), [v[k] for k in sorted(v)]) for t, v in out.items()}


def plot(run_dir: Path, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = load_scalars(run_dir)
    terms = sorted(t for t in s if t.startswith("reward/"))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    for ax, tag, title in ((axes[0], "Train/mean_reward", "mean episode reward"),
                           (axes[1], "Train/mean_episode_length", "mean episode length [steps]")):
        if tag in s:
            ax.plot(*s[tag])
        ax.set_title(title)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    for t in terms:
        axes[2].plot(*s[t], label=t.split("/", 1)[1], lw=1)
    axes[2].set_title("reward terms (weighted, per step)")
    axes[2].set_xlabel("iteration")
    axes[2].legend(fontsize=6, ncol=2)
    axes[2].grid(alpha=0.3)
    config = run_dir / "config.json"
    stage = json.loads(config.read_text()).get("stage", "") if config.is_file() else ""
    fig.suptitle(f"{stage.upper() if stage == 'llp' else stage.capitalize() or 'Run'} training: {run_dir.name}")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


def plot_dagger(run_dir: Path, out: Path) -> Path:
    """The DAgger rounds of a teacher run (its ``dagger.json``) into one PNG."""
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = run_dir / "dagger.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: a teacher run with a DAgger warm start writes it")
    rounds = json.loads(path.read_text())["rounds"]
    r = [x["round"] + 1 for x in rounds]
    rate = [x["successes"] / x["episodes"] if x["episodes"] else math.nan for x in rounds]
    se = [math.sqrt(p * (1 - p) / x["episodes"]) if x["episodes"] else math.nan
          for p, x in zip(rate, rounds, strict=True)]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].errorbar(r, [100 * p for p in rate], yerr=[100 * e for e in se], marker="o", capsize=3,
                     label="successes / episodes finished in the round")
    axes[0].plot(r, [100 * x["beta"] for x in rounds], "--", color="gray", label="expert's share of the actions")
    axes[0].set_ylabel("%")
    axes[0].set_title("DAgger rounds (the last: the clone alone)")
    for key, label in (("phase_accuracy", "phase accuracy"), ("attention_match", "attention on the expert's grasp")):
        vals = [x.get(key, math.nan) for x in rounds]
        if any(not math.isnan(v) for v in vals):
            axes[1].plot(r, vals, marker="o", label=label)
    axes[1].set_title("fit (last epoch of each round)")
    for ax in axes:
        ax.set_xlabel("round")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Teacher DAgger warm start: {run_dir.name}")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, help="rsl-rl run folder")
    ap.add_argument("--out", type=Path, default=None,
                    help="PNG to write (default RUN_DIR/curves.png, with --dagger RUN_DIR/dagger.png)")
    ap.add_argument("--dagger", action="store_true", help="plot the DAgger warm start's rounds (dagger.json)")
    args = ap.parse_args()
    if args.dagger:
        print(plot_dagger(args.run_dir, args.out or args.run_dir / "dagger.png"))
    else:
        print(plot(args.run_dir, args.out or args.run_dir / "curves.png"))


if __name__ == "__main__":
    main()
