"""Plot the LLP's evaluated tracking errors against the training iteration: where training stands against the bar.

``python tools/plot_llp_evals.py [--csv checkpoints/llp/history/evals.csv] [--out
checkpoints/llp/history/evals.png]`` reads one row per evaluated checkpoint (``iteration``, ``run``,
``vx_rms_error``, ``vx_rms_error_se`` (may be empty), ``vx_rms_error_settled``, ``yaw_rate_rms_error``,
``fall_rate``, ``episodes``, ``source``; each row a ``python -m dqwarp.eval --stage llp --episodes 256`` of that
checkpoint) and draws the forward-speed error (with its standard error where known) and its settled part per
run, with the issue's bar (0.15 m/s).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VX_BAR = 0.15
"""The issue's bar on ``vx_rms_error`` [m/s]."""


def read_rows(path: Path) -> list[dict]:
    """Rows of the CSV with the numeric columns as floats (empty cells ``None``).

    Raises:
        SystemExit: If the file lacks one of the columns the plot needs.
    """
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    need = {"iteration", "run", "vx_rms_error", "vx_rms_error_se", "vx_rms_error_settled"}
    missing = need - set(rows[0] if rows else ())
    if missing:
        raise SystemExit(f"{path}: missing column(s) {sorted(missing)}")
    num = ("iteration", "vx_rms_error", "vx_rms_error_se", "vx_rms_error_settled", "yaw_rate_rms_error", "fall_rate")
    for r in rows:
        for k in num:
            if k in r:
                r[k] = float(r[k]) if r[k] not in ("", None) else None
    return rows


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", type=Path, default=REPO / "checkpoints" / "llp" / "history" / "evals.csv")
    ap.add_argument("--out", type=Path, default=REPO / "checkpoints" / "llp" / "history" / "evals.png")
    args = ap.parse_args(argv)
    rows = read_rows(args.csv)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for run in dict.fromkeys(r["run"] for r in rows):
        rs = [r for r in rows if r["run"] == run]
        x = [r["iteration"] for r in rs]
        (line,) = ax.plot(x, [r["vx_rms_error"] for r in rs], marker="o", label=f"{run}")
        known = [r for r in rs if r["vx_rms_error_se"] is not None]  # error bars only where the SE was measured
        if known:
            ax.errorbar(
                [r["iteration"] for r in known],
                [r["vx_rms_error"] for r in known],
                yerr=[r["vx_rms_error_se"] for r in known],
                ls="none",
                capsize=3,
                color=line.get_color(),
            )
        ax.plot(x, [r["vx_rms_error_settled"] for r in rs], marker=".", ls=":", color=line.get_color())
    ax.axhline(VX_BAR, color="k", ls="--", lw=1, label=f"bar {VX_BAR} m/s")
    ax.set_xlabel("training iteration")
    ax.set_ylabel("forward-speed RMS error [m/s]")
    ax.set_title("LLP evaluations (solid: vx_rms_error, +- SE where measured; dotted: settled, >= 1 s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
