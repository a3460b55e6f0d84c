"""Smoke tests of tools/profile_steps.py, tools/probe_expert.py and tools/llp_speed.py (tools/bench_throughput.py:
tests/test_bench_throughput.py): run each at a tiny size as a subprocess (with a time limit) and check that the JSON
has the documented keys and positive numbers. No figure is checked against a speed: the machine may be busy."""

from __future__ import annotations

import ast
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dqwarp.policies.llp import DEFAULT_LLP_CHECKPOINT

REPO = Path(__file__).resolve().parents[1]
REPORT_HEADER = ("benchmark", "command", "date", "machine", "load_avg_before", "load_avg_after", "versions", "settings")
"""Keys every benchmark tool's JSON report starts with."""
TIMEOUT_S = float(os.environ.get("DQWARP_BENCH_TOOLS_TIMEOUT_S", "600"))  # generous: kernels may compile first

pytestmark = pytest.mark.skipif(not DEFAULT_LLP_CHECKPOINT.is_file(), reason="no committed LLP checkpoint")


def _run(tool: str, *args: str) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools" / tool), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert proc.returncode == 0, f"{tool} failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}"
    return proc


def _docstring(tool: str) -> str:
    return ast.get_docstring(ast.parse((REPO / "tools" / tool).read_text())) or ""


def _keys(obj, skip=()) -> set[str]:
    """All dict keys of a JSON object, recursively (not below the keys in ``skip``)."""
    out = set()
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.add(k)
            if k not in skip:
                out |= _keys(v, skip)
    elif isinstance(obj, list):
        for v in obj:
            out |= _keys(v, skip)
    return out


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_profile_steps_json(tmp_path):
    out, md = tmp_path / "profile.json", tmp_path / "profile.md"
    proc = _run(
        "profile_steps.py",
        *("--worlds", "4", "--steps", "3", "--warmup", "1", "--hl-steps", "1", "--hl-warmup", "0"),
        *("--torch-threads", "1", "--json", str(out), "--md", str(md)),
    )
    rep = json.loads(out.read_text())
    assert proc.stdout.rstrip().splitlines()[-1].startswith("profile_steps [")
    for key in (*REPORT_HEADER, "instrumentation", "low_level", "high_level"):
        assert key in rep
    for level in ("low_level", "high_level"):
        r = rep[level]
        assert _positive(r["ms_per_step"]) and _positive(r["ms_per_step_uninstrumented"])
        parts = {p["part"]: p for p in r["parts"]}
        for name in ("physics (incl. IK, platform)", "LLP policy inference (torch)", "Python overhead (remainder)"):
            assert name in parts, (level, name)
        for name in ("physics (incl. IK, platform)", "LLP policy inference (torch)"):
            assert _positive(parts[name]["ms_per_step"]), (level, name)
        assert any(p.startswith("kernels: ") for p in parts), level
        assert math.isclose(sum(p["ms_per_step"] for p in r["parts"]), r["ms_per_step"], rel_tol=1e-3, abs_tol=0.01)
        assert r["kernels"] and all(_positive(k["ms_per_step"]) for k in r["kernels"].values())
    assert rep["high_level"]["ll_steps_per_hl_step"] in (7.0, 8.0)
    text = md.read_text()
    assert "| physics (incl. IK, platform) |" in text and rep["command"] in text
    doc = _docstring("profile_steps.py")
    undocumented = {k for k in _keys(rep, skip=("kernels",)) if f"``{k}``" not in doc}
    assert not undocumented, f"JSON keys missing from the module docstring: {sorted(undocumented)}"


def test_probe_expert_smoke(tmp_path):
    out = tmp_path / "probe.json"
    _run("probe_expert.py", "--worlds", "2", "--steps", "3", "--hold-base", "--contacts", "--trace", "--json", str(out))
    rep = json.loads(out.read_text())
    s = rep["summary"]
    assert set(s["outcomes"]) == {"success", "dropped", "fell_off", "robot_fell", "time_out"}
    assert sum(s["max_phase_histogram"].values()) == s["finished_episodes"] == len(rep["episodes"])
    assert math.isfinite(s["sway_median_m"]) and 0.0 <= s["sway_median_m"] <= s["sway_p90_m"]
    assert rep["config"]["hold_base"] is True and rep["llp_checkpoint"]
    strips = rep["phase_strips"]  # one character per world and step (no episode ends in 3 steps)
    assert len(strips) == 2 and all(len(x.replace("|", "")) == 3 for x in strips)
    assert all(set(x) <= set("01234abcdeABCDE|") for x in strips)
    assert rep["episodes"] == [] and s["phase_share"] is None  # nothing finishes in 3 steps
    trace = rep["trace"]  # per step: per-world lists
    assert [r["step"] for r in trace] == [0, 1, 2]
    keys = ("phase", "ee_m", "short_m", "gate_blocked", "gate_toward_m", "lead_along_closing_m", "touching")
    assert all(len(r[k]) == 2 for r in trace for k in keys)
    # the strips and the trace agree on the phases
    assert all(strips[w][i] == str(trace[i]["phase"][w]) or strips[w][i].isalpha() for w in range(2) for i in range(3))


def test_probe_phase_share_sums_steps_over_episodes():
    sys.path.insert(0, str(REPO / "tools"))
    from probe_expert import phase_share

    eps = [{"phase_steps": [10, 0, 0, 0, 0]}, {"phase_steps": [10, 20, 5, 5, 10]}]
    assert phase_share(eps) == [0.333, 0.333, 0.083, 0.083, 0.167]
    assert phase_share([]) is None and phase_share([{"phase_steps": [0] * 5}]) is None


def test_probe_agreement_compares_the_teacher_with_the_labels_per_phase():
    import torch

    sys.path.insert(0, str(REPO / "tools"))
    from probe_expert import Agreement

    ag = Agreement(grasp_tol=0.02)
    label = torch.zeros(4, 9)
    label[:, 0] = 0.03  # 3 cm forward
    label[:, 3] = 0.1
    label[:, 6] = torch.tensor([1.0, 1.0, -1.0, -1.0])
    act = label.clone()
    act[2:, 0:3] = torch.tensor([0.0, 0.04, 0.0])  # phase 2: sideways, 5 cm off the label
    act[2:, 3] = 0.0
    act[3, 6] = 1.0
    ag.add(torch.tensor([1, 1, 2, 2]), label, act, torch.tensor([0.05, 0.05, 0.01, 0.03]))
    out = ag.summary()
    assert set(out) == {"1", "2"} and out["1"]["share"] == 0.5
    assert out["1"]["ee_rmse_m"] == 0.0 and out["1"]["ee_cos"] == pytest.approx(1.0) and out["1"]["gripper_agree"] == 1
    p2 = out["2"]
    assert p2["ee_rmse_m"] == pytest.approx(0.05) and p2["ee_cos"] == pytest.approx(0.0, abs=1e-6)
    assert p2["ee_label_m"] == pytest.approx(0.03) and p2["ee_act_m"] == pytest.approx(0.04)
    assert p2["rpy_rmse_rad"] == pytest.approx(0.1 / math.sqrt(3)) and p2["gripper_agree"] == 0.5
    assert p2["ee_at_target"] == 0.5


def test_object_contacts_name_the_robot_shape_that_touches_the_object():
    """An object placed inside the trunk touches trunk shapes; resting on the platform it touches no robot shape
    (mujoco_warp: the tool reads its contact list)."""
    sys.path.insert(0, str(REPO / "tools"))
    import numpy as np
    import warp as wp
    from probe_expert import ObjectContacts

    from dqwarp.world import World, make_world_cfg

    w = World(make_world_cfg(num_worlds=2, objects=("025_mug",), seed=0, capture=False, physics="mujoco_warp"))
    c = ObjectContacts(w)
    w.step()
    c()
    assert c.touching == [set(), set()]
    spawn = w.spawn_object.numpy()
    spawn[1, :3] = w.spawn_root.numpy()[1, :3]  # world 1: the mug inside the trunk
    w.spawn_object.assign(spawn)
    w.reset(wp.array(np.array([False, True]), dtype=wp.bool, device=w.device))
    w.step()
    c.clear()
    c()
    assert c.touching[0] == set() and c.touching[1] and all(s.startswith("trunk#") for s in c.touching[1])


def test_llp_speed_smoke(tmp_path):
    out = tmp_path / "speed.json"
    _run("llp_speed.py", "--worlds", "2", "--speeds", "0.5", "--seconds", "0.1", "--settle-s", "0", "--json", str(out))
    rep = json.loads(out.read_text())
    (row,) = rep["rows"]
    assert row["command_mps"] == 0.5 and math.isfinite(row["mean_speed_mps"]) and row["world_std_mps"] >= 0
    assert 0 <= row["falls"] <= 2 * 5


def test_llp_speed_zero_policy_with_yaw_and_overrides(tmp_path):
    out = tmp_path / "speed.json"
    _run(
        "llp_speed.py",
        *("--worlds", "2", "--speeds", "0.5", "--yaw", "0.8", "--seconds", "0.1", "--settle-s", "0"),
        *("--zero-policy", "--set", "gait_prior_lift=0.2", "--json", str(out)),
    )
    rep = json.loads(out.read_text())
    (row,) = rep["rows"]
    assert row["yaw_command_rad_s"] == 0.8 and math.isfinite(row["mean_yaw_rate_rad_s"])
    assert rep["config"]["zero_policy"] == "True" and "gait_prior_lift=0.2" in rep["config"]["set"]


def test_bench_ppo_update_tiny(tmp_path):
    out = tmp_path / "ppo.json"
    proc = _run("bench_ppo_update.py", "--batch", "64", "--threads", "1", "--repeats", "1", "--json", str(out))
    rep = json.loads(out.read_text())
    assert proc.stdout.rstrip().splitlines()[-1].startswith("bench_ppo_update:")
    assert rep["parameters"] == 2 * (512 * 256 + 256 + 256 * 128 + 128) + 737 * 512 + 512 + 758 * 512 + 512 + (
        128 * 12 + 12) + (128 + 1)
    assert all(v > 0 for v in [*rep["fwd_bwd_ms"].values(), *rep["adam_step_ms"].values()])


def test_plot_dagger_draws_the_rounds_of_a_teacher_run(tmp_path):
    import json

    import pytest

    sys.path.insert(0, str(REPO / "tools"))
    from plot_training import plot_dagger

    with pytest.raises(FileNotFoundError, match="dagger.json"):
        plot_dagger(tmp_path, tmp_path / "d.png")
    rounds = [{"round": r, "beta": 0.5**r, "successes": 10 - r, "episodes": 20, "phase_accuracy": 0.9,
               "attention_match": 0.6} for r in range(3)]
    rounds.append({"round": 3, "beta": 0.0, "successes": 0, "episodes": 0})  # no episode finished
    (tmp_path / "dagger.json").write_text(json.dumps({"rounds": rounds}))
    out = plot_dagger(tmp_path, tmp_path / "plots" / "d.png")
    assert out.is_file() and out.stat().st_size > 10_000
