"""Compare two LLP evaluations of the same episodes: each tracking error, their difference and its paired error.

``python tools/llp_compare.py A.json B.json`` reads two reports of ``python -m dqwarp.eval --stage llp --json``
written with the same seed, episodes, worlds and terrain (so episode ``i`` is the same commands, terrain and
randomisation in both) and prints, for the forward speed and the yaw rate, ``A``, ``B``, ``A - B`` and the standard
error of the difference paired episode by episode (:func:`dqwarp.eval.rms_difference_standard_error`), next to
each figure's own standard error. A difference of two or more paired standard errors is unlikely to be sampling.
``--json OUT`` also writes the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dqwarp.eval import rms_difference_standard_error  # noqa: E402

METRICS = (("vx_rms_error", "vx_sq_sum", "m/s"), ("yaw_rate_rms_error", "yaw_rate_sq_sum", "rad/s"))
"""(report key, per-episode key, unit) of the compared errors."""
SAME = ("seed", "episodes", "terrain", "episode_s", "overrides")
"""Report fields that must agree for the episodes to be the same."""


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
        SystemExit: If the reports are not of the same episodes (seed, episodes, terrain, worlds, overrides).
    """
    bad = [k for k in SAME if a.get(k) != b.get(k)]
    if a.get("task", {}).get("num_envs") != b.get("task", {}).get("num_envs"):
        bad.append("num_envs")
    if bad:
        raise SystemExit(f"the reports are not of the same episodes: they differ in {bad}")
    rows = []
    n_a, n_b = a["per_episode"]["walking_steps"], b["per_episode"]["walking_steps"]
    for key, per, unit in METRICS:
        se = rms_difference_standard_error(a["per_episode"][per], n_a, b["per_episode"][per], n_b)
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
