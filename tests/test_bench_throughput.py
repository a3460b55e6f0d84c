"""Smoke test of tools/bench_throughput.py: its ``main()`` at a tiny size (4 worlds, one timed run of each figure,
a two-iteration training run on the MuJoCo C backend), checking that the JSON has the documented keys and positive
numbers, and that the Markdown table holds every variant. No figure is checked against a speed: the machine may be
busy. The parser of rsl-rl's iteration log is tested on a block in the logger's format."""

from __future__ import annotations

import ast
import json
import math
import sys
from pathlib import Path

import pytest

from dqwarp.policies.llp import DEFAULT_LLP_CHECKPOINT

REPO = Path(__file__).resolve().parents[1]
TOOLS = REPO / "tools"
if str(TOOLS) not in sys.path:
    sys.path.insert(0, str(TOOLS))

import bench_throughput  # noqa: E402  (tools/bench_throughput.py)

REPORT_HEADER = ("benchmark", "command", "date", "machine", "load_avg_before", "load_avg_after", "versions", "settings")


def _keys(obj) -> set[str]:
    """All dict keys of a JSON object, recursively."""
    out = set()
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.add(k)
            out |= _keys(v)
    elif isinstance(obj, list):
        for v in obj:
            out |= _keys(v)
    return out


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.mark.skipif(not DEFAULT_LLP_CHECKPOINT.is_file(), reason="no committed LLP checkpoint")
def test_bench_throughput_both_backends_tiny(tmp_path, capfd):
    out, md = tmp_path / "bench.json", tmp_path / "bench.md"
    argv = [
        *("--worlds", "4", "--repeats", "1", "--steps", "3", "--warmup", "1", "--hl-steps", "1", "--hl-warmup", "0"),
        *("--workers", "1", "--torch-threads", "1", "--c-threads", "1", "2", "--plain-threads", "1", "2"),
        *("--train-preset", "smoke", "--train-iterations", "2", "--train-warmup", "1", "--train-physics", "mujoco_c"),
        *("--json", str(out), "--markdown", str(md)),
    ]
    assert bench_throughput.main(argv) == 0
    stdout = capfd.readouterr().out
    rep = json.loads(out.read_text())
    assert json.loads(stdout[: stdout.index("\n}\n") + 2]) == rep  # stdout: the JSON, the table, the summary
    assert stdout.rstrip().splitlines()[-1].startswith("bench_throughput [")
    assert rep["commit"] and rep["commit"] != "unknown"
    for key in (*REPORT_HEADER, "total_s", "results"):
        assert key in rep
    st = rep["settings"]
    assert st["variants"] == ["mujoco_warp", "mujoco_c", "mujoco_c_2threads"]
    assert st["train"]["physics"] == ["mujoco_c"] and st["train"]["num_steps_per_env"] == 8
    (row,) = rep["results"]
    assert row["worlds"] == 4
    for name, threads in (("mujoco_warp", 1), ("mujoco_c", 1), ("mujoco_c_2threads", 2)):
        b = row["backends"][name]
        assert b["physics"] == name.split("_2threads")[0] and b["physics_threads"] == threads
        for part in ("low_level", "high_level", "physics_only", "physics_in_loop"):
            assert _positive(b[part]["env_steps_per_s"]), (name, part)
        assert _positive(b["high_level"]["hl_steps_per_s"]) and b["high_level"]["ll_steps_per_hl_step"] in (7.0, 8.0)
        assert b["physics_only"]["standing"]["nonfinite_worlds"] == 0
        assert b["sharded"] is None  # --workers 1
    for key in ("threads_1", "threads_2"):
        p = row["mujoco_c_plain"][key]
        assert _positive(p["env_steps_per_s"]) and p["physics_steps"] == 4 * 3 * 4
        assert p["standing"]["nonfinite_worlds"] == 0 and p["standing"]["base_z_mean"] > 0.3
    tr = row["training"]
    assert set(tr) == {"mujoco_c"}
    for key in ("env_steps_per_s", "collection_env_steps_per_s", "collection_s_per_iteration",
                "learning_s_per_iteration", "startup_s", "wall_s"):
        assert _positive(tr["mujoco_c"][key]), key
    assert tr["mujoco_c"]["iterations_timed"] == 1 and tr["mujoco_c"]["env_steps_per_iteration"] == 4 * 8
    q = row["ratios"]
    for key in ("hl_mujoco_c_over_mujoco_warp", "physics_mujoco_c_over_plain_threads_2",
                "physics_mujoco_c_2threads_over_plain_threads_2", "low_level_mujoco_c_over_mujoco_warp",
                "plain_threads_2_over_threads_1", "hl_over_low_level_mujoco_c"):
        assert _positive(q[key]), key
    assert q["training_mujoco_c_over_mujoco_warp"] is None and q["sharded_over_single_mujoco_c"] is None
    table = md.read_text()
    assert table in stdout and rep["command"] in table
    assert table.count("\n| 4 | ") == 3 + 2 + 1  # three variants, two plain thread counts, one row of ratios
    doc = ast.get_docstring(ast.parse((TOOLS / "bench_throughput.py").read_text())) or ""
    undocumented = {k for k in _keys(rep) if f"``{k}``" not in doc and not k.startswith(("threads_", "mujoco_"))}
    undocumented |= {k for k in q if f"``{k}``" not in doc}
    assert not undocumented, f"JSON keys missing from the module docstring: {sorted(undocumented)}"


RSL_BLOCK = """################################################################################
\x1b[1m                        Learning iteration {it}/3                         \x1b[0m

                       Total steps: 64
                 Steps per second: 20
                  Collection time: {c}s
                    Learning time: {lr}s
                 Mean action std: 0.80
--------------------------------------------------------------------------------
"""


def test_parse_rsl_iterations_reads_every_block():
    text = "[dqwarp.train] llp: 4 envs\n" + "".join(
        RSL_BLOCK.format(it=i, c=c, lr=lr) for i, c, lr in ((0, "1.250", "3.000"), (1, "0.500", "0.250"))
    )
    assert bench_throughput.parse_rsl_iterations(text) == [(0, 1.25, 3.0), (1, 0.5, 0.25)]
    assert bench_throughput.parse_rsl_iterations("no iterations here") == []


def test_variant_names():
    names = [(v.name, v.physics, v.threads) for v in bench_throughput.variants(["mujoco_warp", "mujoco_c"], [1, 2, 1])]
    assert names == [("mujoco_warp", "mujoco_warp", 1), ("mujoco_c", "mujoco_c", 1),
                     ("mujoco_c_2threads", "mujoco_c", 2)]
    assert [v.name for v in bench_throughput.variants(["mujoco_c"], [4])] == ["mujoco_c_4threads"]
