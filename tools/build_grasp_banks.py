"""Build (or check) the grasp banks ``assets_usd/grasps/<ycb_id>.json`` of the benchmark objects.

For each object of ``assets_usd/objects/manifest.json`` this samples antipodal grasps for the Z1 gripper on the
object's collision pieces (``dqwarp.grasps.build_object_grasps``: collision-checked against the object and the
platform, scored, the best K = 30 kept in the object frame) and writes one JSON file. Each object's random stream is
seeded by (seed, object id), so any subset rebuilds the same files. Objects with fewer than K grasps keep what exists
(``count``); an object without any grasp is an error.

Run ``python tools/build_grasp_banks.py [--objects ID ... | all] [--check] [--table]``. ``--check`` rebuilds in
memory and compares with the committed files (exit status 1 on a difference); ``--table`` prints the Markdown summary
table of ``docs/grasps.md``; ``--plot PNG`` draws a few objects with their best grasps. Prints a JSON summary and a
one-line summary.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dqwarp.grasps import (
    GRASPS_DIR,
    GraspSet,
    bank_path,
    bank_to_json,
    build_object_grasps,
    make_grasp_sampler_cfg,
    quat_xyzw_to_matrix,
    save_grasp_bank,
)
from dqwarp.objects import load_manifest

CHECK_ATOL = 2e-6  # stored values have 6 decimals


def compare_bank(object_id: str, grasps: GraspSet, cfg, grasps_dir: Path) -> list[str]:
    """Differences between a freshly built bank and the stored file (empty when they agree)."""
    path = bank_path(object_id, grasps_dir)
    if not path.is_file():
        return [f"{path} is missing"]
    stored = json.loads(path.read_text())
    fresh = json.loads(json.dumps(bank_to_json(object_id, grasps, cfg)))
    problems = []
    for key in ("format", "count", "k", "config"):
        if stored.get(key) != fresh[key]:
            problems.append(f"{key}: stored {stored.get(key)!r} != built {fresh[key]!r}")
    if not problems:
        for key, value in fresh.items():
            if key.endswith(("_m", "_xyzw", "_rad")) or key in ("scores", "score_terms"):
                a, b = np.asarray(stored.get(key, []), dtype=np.float64), np.asarray(value, dtype=np.float64)
                if a.shape != b.shape or not np.allclose(a, b, atol=CHECK_ATOL, rtol=0.0):
                    problems.append(f"{key} differs")
    return [f"{object_id}: {p}" for p in problems]


def summary_row(object_id: str, grasps: GraspSet) -> dict:
    """One row of the summary: count, best score, width range [m], share of top approaches."""
    approach_z = grasps.approach[:, 2] if len(grasps) else np.zeros(0)
    return {
        "object_id": object_id,
        "count": len(grasps),
        "best_score": round(float(grasps.scores.max()), 4) if len(grasps) else None,
        "mean_score": round(float(grasps.scores.mean()), 4) if len(grasps) else None,
        "width_min_m": round(float(grasps.widths.min()), 4) if len(grasps) else None,
        "width_max_m": round(float(grasps.widths.max()), 4) if len(grasps) else None,
        "from_above": int((approach_z < -0.7).sum()),
        "stats": grasps.stats,
    }


def markdown_table(rows: list[dict]) -> str:
    """The summary table of docs/grasps.md."""
    lines = [
        "| object | count | best score | mean score | width range [mm] | from above | pairs | candidates | valid |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s = r["stats"]
        if r["count"]:
            widths = f"{1000 * r['width_min_m']:.1f} - {1000 * r['width_max_m']:.1f}"
            scores = f"{r['best_score']:.3f} | {r['mean_score']:.3f}"
        else:
            widths, scores = "-", "- | -"
        lines.append(
            f"| {r['object_id']} | {r['count']} | {scores} | {widths} | {r['from_above']} | "
            f"{s.get('antipodal_pairs', 0)} | {s.get('candidates', 0)} | {s.get('collision_free', 0)} |"
        )
    return "\n".join(lines)


def plot_banks(object_ids: list[str], path: Path, grasps_dir: Path, n_show: int = 10) -> None:
    """Draw the collision pieces of a few objects with their best grasps (EE frame triads, jaw contacts), as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from dqwarp.grasps import load_grasp_bank
    from dqwarp.objects import get_object, load_object_geometry

    fig = plt.figure(figsize=(4.2 * len(object_ids), 4.6))
    for i, object_id in enumerate(object_ids):
        ax = fig.add_subplot(1, len(object_ids), i + 1, projection="3d")
        geometry = load_object_geometry(get_object(object_id))
        for vertices, faces in geometry.collision_parts:
            ax.add_collection3d(
                Poly3DCollection(vertices[faces], facecolor=(0.7, 0.7, 0.75, 0.25), edgecolor=(0.4, 0.4, 0.45, 0.15))
            )
        bank = load_grasp_bank(object_id, grasps_dir)
        rot = quat_xyzw_to_matrix(bank.quaternions[:n_show])
        for j in range(min(n_show, bank.count)):
            c = bank.contacts[j]
            ax.plot(*c.T, color="tab:red", lw=2)  # jaw contacts (stator -> mover)
            start = c.mean(axis=0) - 0.06 * rot[j, :, 0]
            ax.plot(*np.stack([start, c.mean(axis=0)]).T, color="tab:blue", lw=1)  # approach
            ax.scatter(*bank.positions[j], color="tab:green", s=6)  # EE target origin
        lo = geometry.render_vertices.min(axis=0) - 0.06
        hi = geometry.render_vertices.max(axis=0) + 0.06
        span = (hi - lo).max() / 2
        mid = (hi + lo) / 2
        ax.set(xlim=(mid[0] - span, mid[0] + span), ylim=(mid[1] - span, mid[1] + span))
        ax.set(zlim=(mid[2] - span, mid[2] + span), title=f"{object_id}: best {min(n_show, bank.count)}")
        ax.set_box_aspect((1, 1, 1))
        ax.tick_params(labelsize=6)
    fig.text(0.01, 0.01, "red: jaw contacts, blue: approach (6 cm), green: EE target; object frame [m]", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--objects", nargs="+", default=["all"], metavar="ID", help="object ids, or 'all'")
    parser.add_argument("--check", action="store_true", help="compare with the stored banks instead of writing")
    parser.add_argument("--out-dir", type=Path, default=GRASPS_DIR, help="folder of the banks")
    parser.add_argument("--seed", type=int, default=make_grasp_sampler_cfg().seed, help="sampler seed")
    parser.add_argument("--table", action="store_true", help="print the Markdown summary table")
    parser.add_argument("--plot", type=Path, metavar="PNG", help="after building, draw --plot-objects to this PNG")
    parser.add_argument(
        "--plot-objects", nargs="+", default=["004_sugar_box", "025_mug", "011_banana"], metavar="ID", help="for --plot"
    )
    args = parser.parse_args(argv)

    specs = load_manifest()
    known = [s.ycb_id for s in specs]
    ids = known if args.objects == ["all"] else args.objects
    unknown = [i for i in ids if i not in known]
    if unknown:
        parser.error(f"unknown object ids {unknown}; valid: {', '.join(known)}")
    cfg = make_grasp_sampler_cfg(seed=args.seed)

    rows, problems, empty = [], [], []
    start = time.perf_counter()
    for object_id in tqdm(ids, desc="grasp banks", unit="object"):
        grasps = build_object_grasps(object_id, cfg)
        rows.append(summary_row(object_id, grasps))
        if len(grasps) == 0:
            empty.append(object_id)
            continue
        if args.check:
            problems += compare_bank(object_id, grasps, cfg, args.out_dir)
        else:
            save_grasp_bank(object_id, grasps, cfg, args.out_dir)
    wall = time.perf_counter() - start

    short = [r["object_id"] for r in rows if 0 < r["count"] < cfg.k]
    print(json.dumps({"objects": rows, "wall_s": round(wall, 1), "mismatches": problems}, indent=1))
    if args.table:
        print(markdown_table(rows))
    for line in problems:
        print(f"MISMATCH {line}", file=sys.stderr)
    if empty:
        print(f"ERROR: no valid grasp for {', '.join(empty)}", file=sys.stderr)
    verb = "checked" if args.check else f"wrote to {args.out_dir}"
    print(
        f"grasp banks: {len(ids)} objects {verb} in {wall:.0f} s; "
        f"{sum(r['count'] for r in rows)} grasps; fewer than K={cfg.k}: {short or 'none'}; "
        f"without grasps: {empty or 'none'}; mismatches: {len(problems)}"
    )
    if args.plot is not None:
        plot_banks(args.plot_objects, args.plot, args.out_dir)
        print(f"plot: {args.plot}")
    return 1 if (problems or empty) else 0


if __name__ == "__main__":
    sys.exit(main())
