"""Compare two LLP evaluations of the same episodes: each tracking error, their difference and its paired error.

``python tools/llp_compare.py A.json B.json`` reads two reports of ``python -m dqwarp.eval --stage llp --json``
written with the same seed, episodes, worlds and terrain (so episode ``i`` is the same commands, terrain and
randomisation in both) and prints, for the forward speed and the yaw rate, ``A``, ``B``, ``A - B`` and the standard
error of the difference paired world by world (:func:`dqwarp.evaluation.rms_difference_standard_error`; a world's
episodes share its randomised mass, COM offset and friction), next to each figure's own standard error. A
difference of two or more paired standard errors is unlikely to be sampling. The pairing is exact until a robot
falls: the reset after a fall draws from that world's random stream, so its later episodes differ between the two
evaluations (noise in the difference, not a bias). ``--json OUT`` also writes the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dqwarp.evaluation import rms_difference_standard_error  # noqa: E402

METRICS = (("vx_rms_error", "vx_sq_sum", "m/s"), ("yaw_rate_rms_error", "yaw_rate_sq_sum", "rad/s"))
"""(report key, per-episode key, unit) of the compared errors."""
SAME = ("seed", "episodes", "terrain", "episode_s", "overrides")
"""Report fields that must agree for the episodes to be the same."""
SAME_TASK = (
    "num_envs",
    "world_offset",
    "cmd_period_s",
    "vx_range",
    "yaw_range",
    "stand_prob",
    "ee_center",
    "ee_l_range",
    "ee_pitch_range",
    "ee_yaw_range",
    "ee_traj_time_s",
    "ee_hold_time_s",
    "ee_rpy_noise",
    "motor_strength",
    "added_mass_kg",
    "com_offset_m",
    "friction_range",
    "spawn_xy",
    "spawn_yaw",
    "base_height",
    "push_interval_s",
    "push_vel",
)
"""Task fields (the report's ``"task"``) that shape the episodes' commands, randomisation and spawns; the
dynamics a checkpoint was trained with (gains, action scale, gait prior) may differ."""
BACKEND_OVERRIDES = ("physics", "physics_threads")
"""Overrides that choose how the same episodes are simulated, not which: two reports may differ in them (a
comparison of the physics backends on the same episodes)."""


def _episode_overrides(rep: dict) -> dict:
    return {k: v for k, v in (rep.get("overrides") or {}).items() if k not in BACKEND_OVERRIDES}


def _load(path: Path) -> dict:
    try:
        rep = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{path}: not a readable JSON report ({e})") from e
    if "per_episode" not in rep:
        raise SystemExit(f"{path}: no per-episode sums (written before they were added: evaluate it again)")
    return rep


def compare(a: dict, b: dict) -> list[dict]:
    """Rows ``{"metric", "unit", "a", "b", "diff", "diff_se", "a_se", "b_se"}`` of two reports of the same episodes.

    Raises:
        SystemExit: If the reports are not of the same episodes (:data:`SAME`, :data:`SAME_TASK`).
    """
    bad = [k for k in SAME if k != "overrides" and a.get(k) != b.get(k)]
    bad += ["overrides"] if _episode_overrides(a) != _episode_overrides(b) else []
    bad += [k for k in SAME_TASK if a.get("task", {}).get(k) != b.get("task", {}).get(k)]
    if bad:
        raise SystemExit(f"the reports are not of the same episodes: they differ in {bad}")
    rows = []
    n_a, n_b = a["per_episode"]["walking_steps"], b["per_episode"]["walking_steps"]
    world = a["per_episode"].get("world")  # the same in both (same worlds and episodes); None: per episode
    for key, per, unit in METRICS:
        se = rms_difference_standard_error(a["per_episode"][per], n_a, b["per_episode"][per], n_b, world)
        rows.append(
            {
                "metric": key,
                "unit": unit,
                "a": a[key],
                "b": b[key],
                "diff": a[key] - b[key],
                "diff_se": se,
                "a_se": a.get(key + "_se"),
                "b_se": b.get(key + "_se"),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="first report (dqwarp.eval --stage llp --json)")
    ap.add_argument("b", type=Path, help="second report, of the same episodes")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args(argv)
    a, b = _load(args.a), _load(args.b)
    rows = compare(a, b)
    print(f"A: {a['checkpoint']}\nB: {b['checkpoint']}\n{a['episodes']} episodes, seed {a['seed']}")
    print(f"{'metric':<20} {'A':>16} {'B':>16} {'A - B':>18}")
    for r in rows:
        print(
            f"{r['metric']:<20} {r['a']:8.4f} +-{r['a_se']:.4f} {r['b']:8.4f} +-{r['b_se']:.4f} "
            f"{r['diff']:+9.4f} +-{r['diff_se']:.4f} {r['unit']}"
        )
    if args.json:
        args.json.write_text(json.dumps({"a": str(args.a), "b": str(args.b), "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
