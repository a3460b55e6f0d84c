"""tools/results_table.py: rows recomputed from their records, paired differences on matched episodes, --check."""

import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import results_table  # noqa: E402

ORACLE = REPO / "docs" / "bench_scripted" / "results.json"


def _variant(tmp_path: Path, flip_level: int, flips: int) -> Path:
    """The oracle's results with the first ``flips`` failed seen episodes of one level turned into successes."""
    data = json.loads(ORACLE.read_text())
    done = 0
    for e in data["episodes"]:
        if e["level"] == flip_level and e["split"] == "seen" and not e["success"] and not e["fell_off"]:
            if done == flips:
                break
            e.update(success=True, one_shot=False, steps_to_success=min(40, e["steps"]))
            done += 1
    assert done == flips
    data["meta"]["command"] = "a | pipe"
    path = tmp_path / "results.json"
    path.write_text(json.dumps(data))
    return path


def test_paired_difference_counts_matched_episodes_only(tmp_path):
    from dqwarp.metrics import load_records

    base = load_records(ORACLE)
    better = load_records(_variant(tmp_path, 1, 12))
    seen1 = [r for r in better if r.level == 1 and r.split == "seen"]
    base1 = [r for r in base if r.level == 1 and r.split == "seen"]
    mean, se, n = results_table.paired_difference(seen1, base1)
    assert n == 240 and mean == pytest.approx(12 / 240)
    assert se == pytest.approx((12 / 240 * (1 - 12 / 240) * 240 / 239 / 240) ** 0.5)
    assert results_table.paired_difference(seen1, [r for r in base if r.level == 2]) is None  # nothing matches


def test_page_has_every_row_the_paper_and_the_differences(tmp_path):
    path = _variant(tmp_path, 3, 24)
    rows = [
        {"name": "oracle", "kind": "oracle", "results": str(ORACLE)},
        {"name": "better", "kind": "teacher", "results": str(path)},
    ]
    page = results_table.build_page(rows)
    assert "| oracle | 48.8 ± 3.2 (240, 30) |" in page.replace(" | 43.8 | 49.7", "")
    assert "| better | " in page and "a \\| pipe" in page  # a pipe in a command does not break the table
    assert "| DQ-Net | 80.8 | 55.8 | 53.2 | 35.5 |" in page
    diff = [line for line in page.splitlines() if line.startswith("| better | +")]
    assert len(diff) == 1 and "+10.0 ± 1.9 (n=240)" in diff[0] and diff[0].startswith("| better | +0.0 ± 0.0")
    out = tmp_path / "RESULTS.md"
    argv = ["--row", f"oracle={ORACLE}", "--row", f"better={path}", "--out", str(out)]
    assert results_table.main(argv) == 0 and results_table.main([*argv, "--check"]) == 0
    out.write_text(out.read_text() + "edited\n")
    assert results_table.main([*argv, "--check"]) == 1
    assert results_table.main(["--row", "noequals", "--out", str(out)]) == 2


def test_committed_page_is_up_to_date():
    assert results_table.main(["--check"]) == 0


def test_versus_pairs_give_both_splits_and_bad_names_are_refused(tmp_path, monkeypatch):
    path = _variant(tmp_path, 1, 12)
    rows = [
        {"name": "oracle", "kind": "oracle", "results": str(ORACLE)},
        {"name": "better", "kind": "student", "results": str(path), "versus": ["oracle"]},
    ]
    page = results_table.build_page(rows)
    pair = [line for line in page.splitlines() if line.startswith("| better | oracle | ")]
    assert [line.split(" | ")[2] for line in pair] == ["seen", "unseen"]
    assert pair[0].split(" | ")[3] == "+5.0 ± 1.4 (n=240)" and pair[1].split(" | ")[3] == "+0.0 ± 0.0 (n=104)"
    registry = tmp_path / "rows.json"
    monkeypatch.setattr(results_table, "REGISTRY", registry)
    registry.write_text(json.dumps(rows))
    assert results_table.load_rows(None) == rows
    for versus in (["nobody"], ["better"], "oracle"):
        registry.write_text(json.dumps([rows[0], {**rows[1], "versus": versus}]))
        with pytest.raises(ValueError, match="versus"):
            results_table.load_rows(None)
