"""DQ-Bench metric aggregation and reports (dqwarp.metrics) on hand-built episode records."""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest

from dqwarp.metrics import OUTCOMES, EpisodeRecord, episode_metrics, records_from_arrays, summarize, write_reports

META = {"command": "python -m dqwarp.eval --policy scripted", "commit": "0123abc", "policy": "scripted", "date": "d"}


def rec(
    *,
    level=1,
    split="seen",
    object_id="055_baseball",
    category="ball",
    seed=0,
    success=False,
    one_shot=False,
    tts=None,
    attempts=1,
    dropped=False,
    fell_off=False,
    robot_fell=False,
    time_out=None,
    steps=100,
):
    """An episode: success with ``tts`` steps to success, otherwise a time-out unless stated."""
    return EpisodeRecord(
        level=level,
        split=split,
        object_id=object_id,
        category=category,
        seed=seed,
        success=success,
        one_shot=one_shot,
        steps_to_success=tts if success else -1,
        attempts=attempts,
        dropped=dropped,
        fell_off=fell_off,
        robot_fell=robot_fell,
        time_out=(not success and not fell_off) if time_out is None else time_out,
        steps=(tts if success else steps),
    )


def random_records(rng: np.random.Generator, n: int) -> list[EpisodeRecord]:
    out = []
    for _ in range(n):
        success = bool(rng.random() < 0.5)
        out.append(
            rec(
                level=int(rng.integers(1, 5)),
                split=str(rng.choice(["seen", "unseen"])),
                category=str(rng.choice(["ball", "cup", "bottle"])),
                seed=int(rng.integers(0, 4)),
                success=success,
                one_shot=success and bool(rng.random() < 0.5),
                tts=int(rng.integers(1, 100)),
                fell_off=(not success) and bool(rng.random() < 0.3),
            )
        )
    return out


def test_episode_metrics_by_hand():
    records = [
        rec(success=True, one_shot=True, tts=30),
        rec(success=True, one_shot=False, tts=50, attempts=2),
        rec(success=False),
        rec(success=False, fell_off=True),
    ]
    m = episode_metrics(records)
    assert m["gsr"] == pytest.approx(2 / 4)
    assert m["ossr"] == pytest.approx(1 / 4)
    assert m["tsc"] == pytest.approx(40.0)
    assert math.isnan(episode_metrics([rec(success=False)])["tsc"])
    with pytest.raises(ValueError, match="no episodes"):
        episode_metrics([])


def test_summary_mean_std_over_seeds_and_tsc_nan_seed():
    # seed 0: 2/4 successes (1 one-shot), TSC (20 + 40) / 2 = 30
    # seed 1: 0/2 successes -> GSR 0, OSSR 0, TSC undefined (skipped in the TSC mean)
    # seed 2: 1/2 successes (one-shot), TSC 60
    records = [
        rec(seed=0, success=True, one_shot=True, tts=20),
        rec(seed=0, success=True, tts=40),
        rec(seed=0),
        rec(seed=0, fell_off=True),
        rec(seed=1),
        rec(seed=1, robot_fell=True, time_out=False),
        rec(seed=2, success=True, one_shot=True, tts=60),
        rec(seed=2, dropped=True),
    ]
    s = summarize(records)
    cell = s["levels"]["1"]["seen"]
    gsr = np.array([0.5, 0.0, 0.5])
    ossr = np.array([0.25, 0.0, 0.5])
    tsc = np.array([30.0, 60.0])  # seeds 0 and 2; seed 1 has no success
    assert cell["gsr"] == pytest.approx({"mean": gsr.mean(), "std": gsr.std()})
    assert cell["ossr"] == pytest.approx({"mean": ossr.mean(), "std": ossr.std()})
    assert cell["tsc"] == pytest.approx({"mean": tsc.mean(), "std": tsc.std()})
    assert cell["tsc"] == pytest.approx({"mean": 45.0, "std": 15.0})  # population std (ddof=0) of (30, 60)
    assert cell["episodes"] == 8 and cell["successes"] == 3
    assert cell["outcomes"] == pytest.approx(
        {"dropped": 1 / 8, "fell_off": 1 / 8, "robot_fell": 1 / 8, "time_out": 3 / 8}
    )
    assert s["seeds"] == [0, 1, 2] and s["episode_count"] == 8
    # The pooled TSC would be (20 + 40 + 60) / 3 = 40: the summary averages seeds, not episodes.
    assert cell["tsc"]["mean"] != pytest.approx(40.0)


def test_tsc_undefined_everywhere_is_none_and_json_null(tmp_path):
    s = summarize([rec(seed=0), rec(seed=1)])
    cell = s["levels"]["1"]["seen"]
    assert cell["tsc"] == {"mean": None, "std": None}
    assert cell["gsr"] == {"mean": 0.0, "std": 0.0}
    paths = write_reports(s, tmp_path, title="t", meta=META)
    assert json.loads(paths["json"].read_text())["levels"]["1"]["seen"]["tsc"] == {"mean": None, "std": None}
    md = paths["md"].read_text()
    assert "| scripted | 0.0 ± 0.0 | 0.0 ± 0.0 | - |" in md


def test_per_category_gsr_skips_seeds_without_the_category():
    records = [
        rec(seed=0, category="ball", success=True, tts=10),
        rec(seed=0, category="ball"),
        rec(seed=0, category="cup", object_id="025_mug", success=True, tts=10),
        rec(seed=1, category="ball"),  # seed 1 has no cup episode
    ]
    cats = summarize(records)["levels"]["1"]["seen"]["per_category"]
    assert list(cats) == ["ball", "cup"]
    assert cats["ball"] == pytest.approx({"mean": 0.25, "std": 0.25})  # seeds: 1/2, 0/1
    assert cats["cup"] == pytest.approx({"mean": 1.0, "std": 0.0})  # seed 0 only


def test_ossr_never_exceeds_gsr_on_random_records():
    rng = np.random.default_rng(7)
    for _ in range(20):
        records = random_records(rng, int(rng.integers(1, 60)))
        for cells in summarize(records)["levels"].values():
            for cell in cells.values():
                assert cell["ossr"]["mean"] <= cell["gsr"]["mean"] + 1e-12
                assert 0.0 <= cell["gsr"]["mean"] <= 1.0
                assert cell["successes"] <= cell["episodes"]
        by_seed = {}
        for r in records:
            by_seed.setdefault(r.seed, []).append(r)
        for group in by_seed.values():
            m = episode_metrics(group)
            assert m["ossr"] <= m["gsr"]


def test_all_split_pools_both_and_only_when_both_present():
    records = [
        rec(level=2, split="seen", success=True, tts=10),
        rec(level=2, split="unseen", object_id="010_potted_meat_can", category="square_box"),
        rec(level=3, split="unseen"),
    ]
    s = summarize(records)
    assert list(s["levels"]) == ["2", "3"]
    assert list(s["levels"]["2"]) == ["seen", "unseen", "all"]
    assert list(s["levels"]["3"]) == ["unseen"]
    assert s["levels"]["2"]["all"]["gsr"]["mean"] == pytest.approx(0.5)
    assert s["levels"]["2"]["all"]["episodes"] == 2


def test_levels_sorted_numerically():
    s = summarize([rec(level=10), rec(level=2), rec(level=1)])
    assert list(s["levels"]) == ["1", "2", "10"]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"one_shot": True}, "one_shot without success"),
        ({"steps_to_success": 5}, "no success but steps_to_success=5"),
        ({"success": True, "steps_to_success": -1}, "success with steps_to_success=-1"),
        ({"success": True, "steps_to_success": 5, "fell_off": True}, "success and fell_off"),
        ({"success": True, "steps_to_success": 200}, "steps_to_success=200 > steps=100"),
        ({"split": "train"}, "split must be one of"),
        ({"level": -1}, "level must be >= 0"),
        ({"success": 1}, "success must be a bool"),
        ({"steps": 100.0}, "steps must be an integer"),
    ],
)
def test_invalid_records_raise_naming_the_episode(changes, message):
    base = dict(rec(seed=3).__dict__)
    base.update(changes)
    with pytest.raises(ValueError, match=message) as err:
        EpisodeRecord(**base)
    assert "055_baseball" in str(err.value) and "seed 3" in str(err.value)


def test_summarize_rejects_empty_and_foreign_records():
    with pytest.raises(ValueError, match="no episode records"):
        summarize([])
    with pytest.raises(ValueError, match="episode 1 is a dict"):
        summarize([rec(), {"success": True}])


def arrays(n=4):
    return {
        "level": 4,
        "split": "unseen",
        "seed": np.array([0, 0, 1, 1]),
        "object_id": np.array(["055_baseball", "025_mug", "055_baseball", "025_mug"]),
        "success": np.array([True, False, True, False]),
        "one_shot": np.array([1, 0, 0, 0], dtype=np.int32),
        "steps_to_success": np.array([12, -1, 30, -1], dtype=np.int32),
        "attempts": np.array([1, 2, 2, 0]),
        "dropped": np.zeros(n, bool),
        "fell_off": np.array([False, True, False, False]),
        "robot_fell": np.zeros(n, bool),
        "time_out": np.array([False, False, False, True]),
        "steps": np.array([12, 40, 30, 100]),
    }


def test_records_from_arrays_builds_plain_records():
    records = records_from_arrays(**arrays())
    assert len(records) == 4
    r = records[0]
    assert (r.level, r.split, r.seed, r.object_id, r.category) == (4, "unseen", 0, "055_baseball", "ball")
    assert records[1].category == "cup"  # from the manifest
    assert type(r.success) is bool and type(r.steps_to_success) is int and type(r.level) is int
    cell = summarize(records)["levels"]["4"]["unseen"]
    assert cell["gsr"] == pytest.approx({"mean": 0.5, "std": 0.0})
    assert cell["ossr"] == pytest.approx({"mean": 0.25, "std": 0.25})
    assert cell["tsc"] == pytest.approx({"mean": 21.0, "std": 9.0})
    explicit = records_from_arrays(**arrays(), category=np.array(["a", "b", "a", "b"]))
    assert [x.category for x in explicit] == ["a", "b", "a", "b"]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"steps": np.zeros(3, np.int64)}, r"steps has shape \(3,\), expected \(4,\)"),
        ({"success": np.zeros((2, 2), bool)}, "success must be a 1-D array"),
        ({"dropped": np.zeros(4, np.float32)}, "dropped must be bool"),
        ({"dropped": np.array([0, 2, 0, 0])}, "dropped must be bool"),
        ({"attempts": np.zeros(4, np.float64)}, "attempts must have an integer dtype"),
        ({"object_id": np.array([1, 2, 3, 4])}, "object_id must hold strings"),
        ({"object_id": "not_an_object"}, "not in the manifest"),
        ({"one_shot": np.array([0, 1, 0, 0])}, "episode 1: .*one_shot without success"),
        ({"steps_to_success": np.array([12, -1, -1, -1])}, "episode 2: .*success with steps_to_success=-1"),
    ],
)
def test_records_from_arrays_validation(changes, message):
    kwargs = arrays()
    kwargs.update(changes)
    with pytest.raises(ValueError, match=message):
        records_from_arrays(**kwargs)


def full_summary():
    return summarize(random_records(np.random.default_rng(3), 200))


def test_json_layout(tmp_path):
    s = full_summary()
    assert set(s) == {"levels", "seeds", "episode_count"}
    for cells in s["levels"].values():
        assert list(cells) == ["seen", "unseen", "all"]
        for cell in cells.values():
            assert set(cell) == {
                "gsr_pooled",
                "gsr_se",
                "objects",
                "gsr",
                "ossr",
                "tsc",
                "episodes",
                "successes",
                "per_category",
                "outcomes",
            }
            for metric in ("gsr", "ossr", "tsc"):
                assert set(cell[metric]) == {"mean", "std"}
            assert set(cell["outcomes"]) == set(OUTCOMES)
            assert all(set(v) == {"mean", "std"} for v in cell["per_category"].values())
            assert isinstance(cell["episodes"], int) and isinstance(cell["successes"], int)
    paths = write_reports(s, tmp_path, title="DQ-Bench", meta=META)
    loaded = json.loads(paths["json"].read_text())
    assert set(loaded) == {"title", "meta", "levels", "seeds", "episode_count", "episodes"}
    assert loaded["episodes"] == []
    assert loaded["meta"] == META and loaded["title"] == "DQ-Bench"
    assert {k: loaded[k] for k in s} == s  # the summary is plain JSON data: it round-trips exactly


def test_csv_rows(tmp_path):
    s = full_summary()
    paths = write_reports(s, tmp_path, title="DQ-Bench", meta=META)
    with paths["csv"].open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["level", "split", "metric", "mean", "std", "episodes"]
    expected = sum(3 + len(c["per_category"]) + len(OUTCOMES) for cells in s["levels"].values() for c in cells.values())
    assert len(rows) == expected
    first = s["levels"]["1"]["seen"]
    row = next(r for r in rows if (r["level"], r["split"], r["metric"]) == ("1", "seen", "gsr"))
    assert float(row["mean"]) == first["gsr"]["mean"] and int(row["episodes"]) == first["episodes"]


def test_markdown_tables_and_plots(tmp_path):
    s = full_summary()
    paths = write_reports(s, tmp_path, title="DQ-Bench: scripted", meta=META)
    md = paths["md"].read_text()
    assert md.startswith("# DQ-Bench: scripted\n")
    assert f"{s['episode_count']} episodes over {len(s['seeds'])} seeds" in md
    for heading in ("## Seen objects", "## Unseen objects", "## All objects", "## GSR per category", "## Episodes"):
        assert heading in md
    header = "| Method | " + " | ".join(f"L{lv} GSR (%) | L{lv} OSSR (%) | L{lv} TSC" for lv in (1, 2, 3, 4)) + " |"
    assert header in md
    gsr = s["levels"]["2"]["unseen"]["gsr"]
    assert f"{100 * gsr['mean']:.1f} ± {100 * gsr['std']:.1f}" in md
    for key in ("gsr_ossr", "tsc", "category_gsr"):
        assert paths[key].suffix == ".png" and paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Deterministic: writing again gives the same text files.
    again = write_reports(s, tmp_path / "again", title="DQ-Bench: scripted", meta=META)
    for key in ("json", "md", "csv"):
        assert again[key].read_bytes() == paths[key].read_bytes()


def test_report_of_one_level_one_split(tmp_path):
    s = summarize([rec(level=3, split="unseen", success=True, one_shot=True, tts=25), rec(level=3, split="unseen")])
    assert list(s["levels"]) == ["3"] and list(s["levels"]["3"]) == ["unseen"]
    paths = write_reports(s, tmp_path, title="L3 unseen", meta=META)
    md = paths["md"].read_text()
    assert "## Unseen objects" in md and "## Seen objects" not in md
    assert "| Method | L3 GSR (%) | L3 OSSR (%) | L3 TSC |" in md
    assert "| scripted | 50.0 ± 0.0 | 50.0 ± 0.0 | 25.00 ± 0.00 |" in md
    with paths["csv"].open() as fh:
        assert len(list(csv.DictReader(fh))) == 3 + 1 + len(OUTCOMES)
    assert all(paths[k].is_file() for k in ("gsr_ossr", "tsc", "category_gsr"))


def test_write_reports_requires_meta(tmp_path):
    s = summarize([rec()])
    meta = dict(META)
    del meta["commit"]
    with pytest.raises(ValueError, match="meta lacks \\['commit'\\]"):
        write_reports(s, tmp_path, title="t", meta=meta)
    with pytest.raises(ValueError, match="summary lacks"):
        write_reports({"levels": {}}, tmp_path, title="t", meta=META)


def test_records_are_frozen():
    r = rec()
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.success = True
