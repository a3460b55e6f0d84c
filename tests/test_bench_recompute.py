"""tools/bench_recompute.py: the table recomputed from a results file's per-episode records, checked against the
stored table, and the table of a subset of records."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from dqwarp.metrics import EpisodeRecord, load_records, summarize, write_reports

TOOL = Path(__file__).resolve().parents[1] / "tools" / "bench_recompute.py"
META = {"command": "python -m dqwarp.eval", "commit": "0123abc", "policy": "scripted", "date": "d"}
OBJECTS = (("055_baseball", "ball"), ("011_banana", "fruit_other"), ("003_cracker_box", "long_box"))


def _records(n: int = 60) -> list[EpisodeRecord]:
    rng = np.random.default_rng(5)
    out = []
    for i in range(n):
        ob, cat = OBJECTS[i % 3]
        success = bool(rng.random() < 0.4)
        first = int(rng.integers(10, 60))
        out.append(
            EpisodeRecord(
                level=1 + i % 2,
                split="seen",
                object_id=ob,
                category=cat,
                seed=100 + i % 2,
                world=i % 7,
                episode_index=i // 6,
                success=success,
                one_shot=success and bool(rng.random() < 0.5),
                steps_to_success=first if success else -1,
                steps_to_hold_end=first + 4 if success else -1,
                first_lift_step=first - 2 if success else -1,
                attempts=int(success),
                dropped=False,
                fell_off=not success and i % 5 == 0,
                robot_fell=False,
                time_out=not success and i % 5 != 0,
                steps=first + 4 if success else 100,
            )
        )
    return out


def _tool(*args):
    return subprocess.run([sys.executable, str(TOOL), *map(str, args)], capture_output=True, text=True)


def test_recomputes_and_checks_the_stored_table(tmp_path):
    recs = _records()
    paths = write_reports(summarize(recs), tmp_path, title="t", meta=META, records=recs)
    assert load_records(paths["json"]) == recs  # the records round-trip through the file
    r = _tool(paths["json"], "--check")
    assert r.returncode == 0, r.stderr
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert last["episodes"] == 60 and last["matches_stored"] is True
    k = sum(x.success for x in recs if x.level == 1)
    assert last["gsr_pooled"]["L1/seen"] == round(k / 30, 4)
    # a table that is not its records' fails the check and names the cell
    data = json.loads(paths["json"].read_text())
    data["levels"]["2"]["seen"]["gsr"]["mean"] += 0.01
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    r = _tool(bad, "--check")
    assert r.returncode == 1 and "/levels/2/seen/gsr/mean" in r.stderr


def test_subset_table_and_bad_input(tmp_path):
    recs = _records()
    paths = write_reports(summarize(recs), tmp_path, title="t", meta=META, records=recs)
    out = tmp_path / "banana"
    r = _tool(paths["json"], "--where", "object=011_banana", "--where", "level=1", "--out", out)
    assert r.returncode == 0, r.stderr
    sub = [x for x in recs if x.object_id == "011_banana" and x.level == 1]
    stored = json.loads((out / "results.json").read_text())
    assert stored["levels"] == summarize(sub)["levels"] and stored["episode_count"] == len(sub)
    assert _tool(paths["json"], "--where", "colour=red").returncode == 2
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps({"levels": {}, "episodes": []}))
    r = _tool(empty)
    assert r.returncode == 2 and "no per-episode records" in r.stderr
