"""Recompute a DQ-Bench table from the per-episode records of a results file.

``python tools/bench_recompute.py RESULTS.json`` reads the ``episodes`` list that ``python -m dqwarp.eval`` writes
into ``results.json``, validates every record again (:func:`dqwarp.metrics.load_records`), recomputes the summary
(:func:`dqwarp.metrics.summarize`) and prints the Markdown table. Options:

* ``--check``: compare the recomputed summary with the table stored in the file; exit 1 and name the first
  differing cell if they differ (a table edited by hand, or records that are not the table's).
* ``--where KEY=VALUE`` (repeatable): keep only the records whose field ``KEY`` equals ``VALUE`` (e.g.
  ``--where object=055_baseball``, ``--where world=3``, ``--where level=1``): the table of a subset.
* ``--out DIR``: write the recomputed reports there (``results.{json,md,csv}``, ``episodes.csv``, plots).

Prints a one-line JSON summary last: episodes, recomputed pooled GSR per (level, split), and whether it matches.
Exit codes: 0 ok, 1 mismatch under ``--check``, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dqwarp.metrics import RECORD_FIELDS, load_records, markdown_report, summarize, write_reports  # noqa: E402


def _first_difference(a, b, path: str = "") -> str | None:
    """Path of the first difference between two JSON-like values (floats compared to 1e-12), or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{path}/{k}"
            d = _first_difference(a[k], b[k], f"{path}/{k}")
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = _first_difference(x, y, f"{path}[{i}]")
            if d:
                return d
        return None
    if isinstance(a, float) and isinstance(b, float | int) or isinstance(b, float) and isinstance(a, int):
        return None if abs(a - b) <= 1e-12 else path
    return None if a == b else path


def _parse_where(ap: argparse.ArgumentParser, items: list[str] | None) -> list[tuple[str, str]]:
    out = []
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or key not in RECORD_FIELDS:
            ap.error(f"--where {item!r}: expected KEY=VALUE, KEY one of {RECORD_FIELDS}")
        out.append((key, value))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="bench_recompute",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("results", type=Path, help="a results.json written by python -m dqwarp.eval")
    ap.add_argument("--check", action="store_true", help="exit 1 if the stored table differs from the records'")
    ap.add_argument("--where", action="append", metavar="KEY=VALUE", help="keep only matching records")
    ap.add_argument("--out", type=Path, default=None, help="write the recomputed reports to this folder")
    args = ap.parse_args(argv)
    where = _parse_where(ap, args.where)
    try:
        data = json.loads(args.results.read_text())
        records = load_records(data)
    except (OSError, json.JSONDecodeError, ValueError) as e:
        print(f"bench_recompute: error: {args.results}: {e}", file=sys.stderr)
        return 2
    if where:
        if args.check:
            print("bench_recompute: error: --check compares the whole table; drop --where", file=sys.stderr)
            return 2
        records = [
            r for r in records if all(str(getattr(r, "object_id" if k == "object" else k)) == v for k, v in where)
        ]
        if not records:
            print(f"bench_recompute: error: no record matches {args.where}", file=sys.stderr)
            return 2
    summary = summarize(records)
    meta = dict(data.get("meta") or {})
    title = str(data.get("title", "DQ-Bench"))
    print(markdown_report({str(meta.get("policy", "policy")): summary}, title=title, meta=meta or None))
    match = None
    if args.check:
        stored = {k: data.get(k) for k in ("levels", "seeds", "episode_count")}
        diff = _first_difference(summary, stored)
        match = diff is None
        if diff:
            print(f"bench_recompute: the stored table differs from its records at {diff}", file=sys.stderr)
    if args.out is not None:
        write_reports(
            summary, args.out, title=title, meta={**meta, "recomputed_from": str(args.results)}, records=records
        )
    gsr = {
        f"L{lv}/{sp}": round(cell["gsr_pooled"], 4)
        for lv, cells in summary["levels"].items()
        for sp, cell in cells.items()
    }
    print(json.dumps({"episodes": len(records), "gsr_pooled": gsr, "matches_stored": match}))
    return 1 if match is False else 0


if __name__ == "__main__":
    sys.exit(main())
