"""Build ``docs/RESULTS.md``: every committed DQ-Bench row beside the paper's Table 1 and Table 3.

``python tools/results_table.py`` reads the rows listed in ``docs/results_rows.json`` (each ``{"name", "kind",
"results"}``: a display name, ``oracle`` / ``teacher`` / ``student``, and the ``results.json`` that
``python -m dqwarp.eval`` wrote, relative to the repository; optionally ``"versus"``: the names of other rows to
compare it with), recomputes each row's table from its per-episode records (:func:`dqwarp.metrics.summarize`,
never from a stored table), and writes the Markdown page. Options:

* ``--row NAME=PATH`` (repeatable): rows to use instead of the registry (kind ``teacher``).
* ``--out FILE``: where to write (default ``docs/RESULTS.md``; ``-`` prints it).
* ``--check``: exit 1 if the page on disk differs from what the rows give (a row changed without the page).

Tables: per split (seen, unseen) and level, GSR as pooled successes / episodes with its binomial standard error
and the episode and object counts, OSSR and TSC (high-level steps to the first step of the successful hold); then
each row's GSR difference to the first row (the scripted oracle) on the **same** episodes (matched by seed, split,
level, object and episode index), with the paired standard error ``std(d) / sqrt(n)``, and the same for each
``versus`` pair (seen and unseen objects; a student less its teacher, the DSM less the CNN + GRU, a model less its
ablation). The paper's numbers come
from its Table 1 (GSR-T: teacher, GSR-S: student, OSSR) and Table 3 (TSC); it reports no unseen numbers (figures
only) and trains every method at level 4.

Exit codes: 0 ok, 1 ``--check`` found a difference, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dqwarp.metrics import load_records, summarize  # noqa: E402

REGISTRY = REPO / "docs" / "results_rows.json"
LEVELS = ("1", "2", "3", "4")
PAPER_TABLE1 = {
    # method: per level (GSR-T, GSR-S, OSSR) [%], the paper's Table 1 (trained at level 4)
    "VBC": [(0.0, 0.0, 0.0)] * 4,
    "VBC-D": [(57.5, 28.6, 27.4), (57.4, 29.0, 27.6), (48.7, 19.1, 17.8), (42.7, 16.0, 15.2)],
    "DQ-Net w/o GFM": [(65.2, 49.8, 44.7), (65.2, 49.7, 44.8), (60.0, 36.0, 31.3), (55.0, 33.3, 28.9)],
    "DQ-Net w/o vel": [(78.5, 47.4, 46.9), (78.6, 46.9, 46.4), (74.0, 38.4, 37.6), (70.3, 34.8, 34.0)],
    "DQ-Net": [(80.8, 55.8, 53.2), (80.8, 55.6, 53.2), (77.9, 44.8, 41.8), (74.3, 41.0, 38.5)],
}
PAPER_TSC = {
    "VBC-D": (43.71, 43.86, 41.20, 41.56),
    "DQ-Net w/o GFM": (36.20, 35.35, 36.91, 35.43),
    "DQ-Net w/o vel": (37.01, 37.13, 35.22, 35.10),
    "DQ-Net": (35.45, 35.24, 35.27, 34.32),
}
KINDS = ("oracle", "teacher", "student")


def load_rows(items: list[str] | None) -> list[dict]:
    """The rows: ``--row NAME=PATH`` items, or the registry's. Raises ValueError on a bad item or file."""
    if items:
        rows = []
        for item in items:
            name, sep, path = item.partition("=")
            if not sep or not name or not path:
                raise ValueError(f"--row {item!r}: expected NAME=PATH")
            rows.append({"name": name, "kind": "teacher", "results": path})
        return rows
    rows = json.loads(REGISTRY.read_text())
    names = {row.get("name") for row in rows}
    for row in rows:
        keys = set(row) - {"versus"}
        if keys != {"name", "kind", "results"} or row["kind"] not in KINDS:
            raise ValueError(
                f"{REGISTRY}: each row is {{name, kind ({'/'.join(KINDS)}), results[, versus]}}, got {row}"
            )
        versus = row.get("versus", [])
        if not isinstance(versus, list) or any(v not in names or v == row["name"] for v in versus):
            raise ValueError(f"{REGISTRY}: row {row['name']!r}: versus must list names of other rows, got {versus!r}")
    return rows


def _key(r) -> tuple:
    return (r.seed, r.split, r.level, r.object_id, r.episode_index)


def paired_difference(a, b) -> tuple[float, float, int] | None:
    """Mean and standard error of ``success(a) - success(b)`` over the episodes both hold (matched by seed, split,
    level, object and episode index), and their count; None without any."""
    by_key = {_key(r): r for r in b}
    d = [float(r.success) - float(by_key[_key(r)].success) for r in a if _key(r) in by_key]
    n = len(d)
    if n == 0:
        return None
    mean = sum(d) / n
    var = sum((x - mean) ** 2 for x in d) / (n - 1) if n > 1 else 0.0
    return mean, math.sqrt(var / n), n


def _pct(x: float | None, digits: int = 1) -> str:
    return "–" if x is None else f"{100 * x:.{digits}f}"


def _cell(summary: dict, level: str, split: str) -> dict | None:
    return summary["levels"].get(level, {}).get(split)


def _difference_cells(records, base_records, split: str) -> list[str]:
    """Per level, ``records`` less ``base_records`` on the matched episodes of ``split``, in percentage points."""
    cells = []
    for lv in LEVELS:
        a = [r for r in records if str(r.level) == lv and r.split == split]
        b = [r for r in base_records if str(r.level) == lv and r.split == split]
        d = paired_difference(a, b)
        cells.append("–" if d is None else f"{100 * d[0]:+.1f} ± {100 * d[1]:.1f} (n={d[2]})")
    return cells


def build_page(rows: list[dict]) -> str:
    """The Markdown page for ``rows`` (each with its ``results`` path)."""
    loaded = []
    for row in rows:
        path = Path(row["results"])
        path = path if path.is_absolute() else REPO / path
        data = json.loads(path.read_text())
        records = load_records(data)
        meta = data.get("meta", {})
        loaded.append((row, records, summarize(records), meta))
    out = [
        "# DQ-Bench results",
        "",
        "Generated by `python tools/results_table.py` from the per-episode records of each row's `results.json`",
        "(listed in `docs/results_rows.json`); do not edit by hand. GSR: successes / episodes ± binomial standard",
        "error, with (episodes, objects); OSSR: one-shot successes / episodes; TSC: mean high-level steps (0.15 s)",
        "to the first step of the successful hold. Rules and schedule: `docs/dqbench.md`.",
        "",
        "## Rows",
        "",
        "| row | kind | results | command | commit |",
        "|---|---|---|---|---|",
    ]
    for row, _, _, meta in loaded:
        cmd = meta.get("command", "").replace("|", "\\|")
        out.append(f"| {row['name']} | {row['kind']} | `{row['results']}` | `{cmd}` | {meta.get('commit', '?')} |")
    for split in ("seen", "unseen"):
        out += ["", f"## {split.capitalize()} objects", ""]
        header = "| row | " + " | ".join(f"L{lv} GSR | L{lv} OSSR | L{lv} TSC" for lv in LEVELS) + " |"
        out += [header, "|---|" + "---|---|---|" * len(LEVELS)]
        for row, _, summary, _ in loaded:
            cells = []
            for lv in LEVELS:
                c = _cell(summary, lv, split)
                if c is None:
                    cells += ["–", "–", "–"]
                    continue
                tsc = c["tsc"]["mean"]
                cells += [
                    f"{_pct(c['gsr_pooled'])} ± {_pct(c['gsr_se'])} ({c['episodes']}, {c['objects']})",
                    _pct(c["ossr"]["mean"]),
                    "–" if tsc is None else f"{tsc:.1f}",
                ]
            out.append(f"| {row['name']} | " + " | ".join(cells) + " |")
        if split == "seen":
            out += [
                "",
                "The paper (Table 1 and Table 3; 5,000 steps per level; no standard errors in Table 1):",
                "",
                "| method | "
                + " | ".join(f"L{lv} GSR-T | L{lv} GSR-S | L{lv} OSSR | L{lv} TSC" for lv in LEVELS)
                + " |",
                "|---|" + "---|---|---|---|" * len(LEVELS),
            ]
            for method, per_level in PAPER_TABLE1.items():
                tsc = PAPER_TSC.get(method)
                cells = []
                for i, (t, s, o) in enumerate(per_level):
                    cells += [f"{t:.1f}", f"{s:.1f}", f"{o:.1f}", "–" if tsc is None else f"{tsc[i]:.1f}"]
                out.append(f"| {method} | " + " | ".join(cells) + " |")
    if len(loaded) > 1:
        base_row, base_records, _, _ = loaded[0]
        out += [
            "",
            f"## GSR difference to {base_row['name']} on the same episodes (seen objects)",
            "",
            "Percentage points ± paired standard error (matched episodes); a row beats the base by two standard",
            "errors where the difference exceeds twice its error.",
            "",
            "| row | " + " | ".join(f"L{lv}" for lv in LEVELS) + " |",
            "|---|" + "---|" * len(LEVELS),
        ]
        for row, records, _, _ in loaded[1:]:
            out.append(f"| {row['name']} | " + " | ".join(_difference_cells(records, base_records, "seen")) + " |")
    pairs = [(row, other) for row, *_ in loaded for other in row.get("versus", [])]
    if pairs:
        by_name = {row["name"]: records for row, records, _, _ in loaded}
        out += [
            "",
            "## Paired GSR differences",
            "",
            "Percentage points ± paired standard error, the first row less the second on the episodes both hold",
            "(matched by seed, split, level, object and episode index).",
            "",
            "| row | less | split | " + " | ".join(f"L{lv}" for lv in LEVELS) + " |",
            "|---|---|---|" + "---|" * len(LEVELS),
        ]
        for row, other in pairs:
            for split in ("seen", "unseen"):
                cells = _difference_cells(by_name[row["name"]], by_name[other], split)
                out.append(f"| {row['name']} | {other} | {split} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tools/results_table.py", description=__doc__.splitlines()[0])
    ap.add_argument("--row", action="append", metavar="NAME=PATH", help="a row (repeatable; default: the registry)")
    ap.add_argument("--out", default=str(REPO / "docs" / "RESULTS.md"), help="page to write ('-': print it)")
    ap.add_argument("--check", action="store_true", help="exit 1 if the page on disk differs from the rows'")
    args = ap.parse_args(argv)
    try:
        page = build_page(load_rows(args.row))
    except (OSError, ValueError, KeyError) as e:
        print(f"tools/results_table.py: error: {e}", file=sys.stderr)
        return 2
    if args.check:
        same = Path(args.out).is_file() and Path(args.out).read_text() == page
        print("up to date" if same else f"{args.out} differs from its rows: run python tools/results_table.py")
        return 0 if same else 1
    if args.out == "-":
        sys.stdout.write(page)
    else:
        Path(args.out).write_text(page)
        print(f"wrote {args.out} ({page.count(chr(10))} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
