"""Plot the training curves of an rsl-rl run folder (TensorBoard event files) into one PNG.

``python tools/plot_training.py RUN_DIR --out curves.png``: mean reward, mean episode length, and every
``reward/<term>`` scalar (per-step mean of the weighted term) against the iteration.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, help="rsl-rl run folder")
    ap.add_argument("--out", type=Path, default=None, help="PNG to write (default RUN_DIR/curves.png)")
    args = ap.parse_args()
    print(plot(args.run_dir, args.out or args.run_dir / "curves.png"))


if __name__ == "__main__":
    main()
