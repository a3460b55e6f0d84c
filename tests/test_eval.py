"""The LLP evaluation CLI on the committed default checkpoint: the report's fields, ranges and provenance."""

import csv
import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from dqwarp.policies.llp import BENCH_LLP_CHECKPOINT, DEFAULT_LLP_CHECKPOINT

REPO = Path(__file__).resolve().parents[1]

KEYS = (
    "vx_rms_error",
    "vx_rms_error_se",
    "vx_rms_error_settled",
    "vx_rms_error_by_time",
    "yaw_rate_rms_error_settled",
    "yaw_rate_rms_error",
    "yaw_rate_mean_error",
    "vy_rms",
    "ee_pos_error_median_stand",
    "ee_pos_error_median_walk",
    "ee_orn_error_median",
    "fall_rate",
    "edge_falls",
    "edge_distance_min_m",
    "episodes",
    "checkpoint",
    "checkpoint_sha256",
)


def _eval_cli(*args: str) -> subprocess.CompletedProcess:
    """``python -m dqwarp.eval ARGS --no-progress`` in a subprocess (text output captured, 10 min limit)."""
    cmd = [sys.executable, "-m", "dqwarp.eval", *args, "--no-progress"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


def _refusal(capsys, argv: list[str]) -> str:
    """``dqwarp.eval.main(argv)`` in this process: it must exit with status 2; returns what it wrote to stderr."""
    from dqwarp.eval import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


@pytest.mark.skipif(not DEFAULT_LLP_CHECKPOINT.is_file(), reason="no committed LLP checkpoint")
def test_llp_eval_of_the_default_checkpoint(tmp_path):
    out = tmp_path / "eval.json"
    r = _eval_cli("--stage", "llp", "--episodes", "4", "--num-envs", "2", "--json", str(out))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rep = json.loads(out.read_text())
    assert all(k in rep for k in KEYS)
    assert rep["episodes"] == 4 and 0.0 <= rep["fall_rate"] <= 1.0
    # two rounds of two worlds: one entry per episode, labelled with its world, pooling to the reported RMS
    pe = rep["per_episode"]
    assert pe["world"] == [0, 1, 0, 1] and len(pe["vx_sq_sum"]) == len(pe["walking_steps"]) == 4
    steps = sum(pe["walking_steps"])
    assert (sum(pe["vx_sq_sum"]) / steps) ** 0.5 == pytest.approx(rep["vx_rms_error"], rel=1e-5)
    assert (sum(pe["yaw_rate_sq_sum"]) / steps) ** 0.5 == pytest.approx(rep["yaw_rate_rms_error"], rel=1e-5)
    assert rep["vx_rms_error_se"] >= 0.0 and rep["yaw_rate_rms_error_se"] >= 0.0
    # two robots spawned within 0.5 m of the centre of the 16 m terrain stay far from its edge for 10 s
    assert rep["edge_falls"] == 0 and rep["edge_distance_min_m"] > 0.5
    # the step-response bins tile the time since a command change and split the walking steps' squared error
    bins = rep["vx_rms_error_by_time"]
    assert bins[0]["from_s"] == 0.0 and bins[-1]["to_s"] is None
    assert all(a["to_s"] == b["from_s"] for a, b in zip(bins[:-1], bins[1:], strict=True))
    n = sum(b["steps"] for b in bins)
    mse = sum(b["rms"] ** 2 * b["steps"] for b in bins if b["steps"]) / n
    assert n > 0 and mse == pytest.approx(rep["vx_rms_error"] ** 2, rel=1e-4)
    assert rep["checkpoint_sha256"] == hashlib.sha256(DEFAULT_LLP_CHECKPOINT.read_bytes()).hexdigest()


@pytest.mark.skipif(not DEFAULT_LLP_CHECKPOINT.is_file(), reason="no committed LLP checkpoint")
def test_llp_eval_set_changes_the_task_and_is_reported(tmp_path, capsys):
    """``--set`` evaluates under other conditions (a diagnostic): the task the report lists has the value, and the
    report names the override; an unknown field is refused with the list of fields."""
    out = tmp_path / "eval.json"
    args = ("--stage", "llp", "--episodes", "1", "--num-envs", "1", "--json", str(out))
    r = _eval_cli(*args, "--set", "motor_strength=[1.3,1.3]", "--set", "added_mass_kg=[0,0]")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rep = json.loads(out.read_text())
    assert rep["overrides"] == {"motor_strength": [1.3, 1.3], "added_mass_kg": [0, 0]}
    assert rep["task"]["motor_strength"] == [1.3, 1.3] and rep["task"]["added_mass_kg"] == [0, 0]
    err = _refusal(capsys, ["--stage", "llp", "--set", "strength=1"])
    assert err.startswith("dqwarp.eval: error: --set 'strength=1': expected key=value with key one of")


def test_rms_standard_error_over_episodes():
    """Equal sample counts: the delta-method error of the pooled RMS is that of the mean of the per-episode mean
    squares, sd / sqrt(k), through the square root (1 / (2 RMS)); counts that go with the errors: a bootstrap's
    (an error that ignored the counts is 14 % off); clusters: the error of the clusters' totals."""
    import numpy as np

    from dqwarp.evaluation import rms_standard_error

    rng = np.random.default_rng(0)
    m = rng.uniform(0.01, 0.05, 40)  # per-episode mean squares
    n = np.full(40, 300)
    want = m.std(ddof=1) / np.sqrt(40) / (2 * np.sqrt(m.mean()))
    assert rms_standard_error(m * n, n) == pytest.approx(want, rel=1e-9)
    k = 300
    n = rng.integers(20, 500, k)
    m = 0.002 + 0.0001 * n * rng.uniform(0.5, 1.5, k)  # longer episodes err more
    s = m * n
    boot = np.std([np.sqrt(s[i].sum() / n[i].sum()) for i in rng.integers(0, k, (8000, k))])
    got = rms_standard_error(s, n)
    assert got == pytest.approx(boot, rel=0.05)
    ignoring_counts = m.std(ddof=1) / np.sqrt(k) / (2 * np.sqrt(m.mean()))
    assert abs(ignoring_counts / boot - 1) > 0.1  # so the tolerance above would catch it
    world = np.arange(k) % 50
    totals_s, totals_n = np.bincount(world, weights=s), np.bincount(world, weights=n)
    assert rms_standard_error(s, n, world) == pytest.approx(rms_standard_error(totals_s, totals_n), rel=1e-12)
    assert rms_standard_error(s, n, np.arange(k)) == pytest.approx(got, rel=1e-12)
    assert np.isnan(rms_standard_error([1.0], [3])) and rms_standard_error([0.0, 0.0], [2, 2]) == 0.0
    with pytest.raises(ValueError, match="differ in length"):
        rms_standard_error(s, n[:-1])


def test_paired_difference_error_and_the_compare_tool(tmp_path):
    """Two evaluations of the same episodes: the paired error of their RMS difference matches a paired bootstrap's,
    is far below the unpaired one when the episodes dominate the spread, and is 0 for identical reports; the tool
    prints the difference and refuses reports of other episodes."""
    import numpy as np

    from dqwarp.evaluation import rms_difference_standard_error, rms_standard_error

    rng = np.random.default_rng(1)
    k = 256
    n = rng.integers(100, 400, k)
    hard = rng.uniform(0.005, 0.06, k)  # the episode's difficulty, shared by both checkpoints
    a, b = hard * n, (hard * 0.9 + rng.uniform(0, 0.004, k)) * n
    se = rms_difference_standard_error(a, n, b, n)
    world = np.arange(k) % 64
    assert rms_difference_standard_error(a, n, b, n, world) == pytest.approx(
        rms_difference_standard_error(*(np.bincount(world, weights=x) for x in (a, n, b, n))), rel=1e-12
    )
    assert rms_difference_standard_error(a, n, np.zeros(k), n) == pytest.approx(rms_standard_error(a, n), rel=1e-12)
    rms = lambda s, c: np.sqrt(s.sum() / c.sum())  # noqa: E731
    boot = [rms(a[i], n[i]) - rms(b[i], n[i]) for i in rng.integers(0, k, (4000, k))]
    assert se == pytest.approx(np.std(boot), rel=0.1)
    assert se < 0.5 * np.hypot(rms_standard_error(a, n), rms_standard_error(b, n))
    assert rms_difference_standard_error(a, n, a, n) == 0.0
    with pytest.raises(ValueError, match="same episodes"):
        rms_difference_standard_error(a, n, b[:-1], n[:-1])

    def report(path, sums, seed=0, overrides=None):
        rep = {
            "checkpoint": str(path),
            "seed": seed,
            "episodes": k,
            "terrain": "rough",
            "episode_s": 10.0,
            "overrides": overrides or {},
            "task": {"num_envs": 64},
            "vx_rms_error": float(rms(sums, n)),
            "vx_rms_error_se": rms_standard_error(sums, n),
            "yaw_rate_rms_error": float(rms(sums, n)),
            "yaw_rate_rms_error_se": rms_standard_error(sums, n),
            "per_episode": {
                "vx_sq_sum": sums.tolist(),
                "yaw_rate_sq_sum": sums.tolist(),
                "walking_steps": n.tolist(),
                "world": world.tolist(),
            },
        }
        path.write_text(json.dumps(rep))
        return path

    tool = [sys.executable, str(Path(__file__).resolve().parents[1] / "tools" / "llp_compare.py")]
    pa, pb, out = report(tmp_path / "a.json", a), report(tmp_path / "b.json", b), tmp_path / "cmp.json"
    r = subprocess.run([*tool, str(pa), str(pb), "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    row = json.loads(out.read_text())["rows"][0]
    assert row["metric"] == "vx_rms_error" and row["diff"] == pytest.approx(rms(a, n) - rms(b, n))
    assert row["diff_se"] == pytest.approx(rms_difference_standard_error(a, n, b, n, world))
    assert f"{row['diff']:+9.4f}" in r.stdout
    other = report(tmp_path / "c.json", b, seed=1)
    r = subprocess.run([*tool, str(pa), str(other)], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "differ in ['seed']" in r.stderr
    # the same episodes on the other physics backend are comparable; another task override is not
    c_backend = report(tmp_path / "d.json", b, overrides={"physics": "mujoco_c"})
    r = subprocess.run([*tool, str(pa), str(c_backend)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    pushed = report(tmp_path / "e.json", b, overrides={"physics": "mujoco_c", "spawn_xy": 1.0})
    r = subprocess.run([*tool, str(pa), str(pushed)], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "differ in ['overrides']" in r.stderr


def test_missing_checkpoint_is_named(tmp_path):
    missing = tmp_path / "nope.pt"
    r = _eval_cli("--stage", "llp", "--checkpoint", str(missing), "--episodes", "1", "--num-envs", "1")
    assert r.returncode != 0 and str(missing) in r.stderr


def test_trained_overrides_keep_the_dynamics_not_the_protocol(tmp_path):
    """A checkpoint's config.json sets the task's dynamics (gains, scales); the evaluation keeps its own worlds,
    seed, terrain and command ranges (a forward-only command curriculum is still evaluated over [-0.8, 0.8])."""
    from dqwarp.policies.llp import trained_task_overrides

    ckpt = tmp_path / "model_7.pt"
    ckpt.write_bytes(b"")
    cfg = {
        "task": {
            "leg_kp": 300.0,
            "action_scale": [0.4, 0.45, 0.45],
            "vx_range": [0.0, 0.8],
            "stand_prob": 0.3,
            "num_envs": 999,
            "seed": 5,
            "not_a_field": 1,
        }
    }
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    out = trained_task_overrides(ckpt)
    assert out == {"leg_kp": 300.0, "action_scale": (0.4, 0.45, 0.45)}
    (tmp_path / "config.json").unlink()
    assert trained_task_overrides(ckpt) == {}


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--expert", "no_such_field=1"], "--expert 'no_such_field=1': expected key=value with key one of"),
        (["--set", "friction=1"], "--set 'friction=1': expected key=value with key one of"),
        (["--task", "seed=1"], "--task 'seed=1': expected key=value with key one of"),
        (["--task", "levels=[1]"], r"--task \['levels'\]: set by the evaluator's own options"),
    ],
)
def test_bench_diagnostic_options_refuse_bad_values(tmp_path, capsys, extra, message):
    argv = ["--levels", "0", "--episodes-per-object", "1", "--num-envs", "1", "--out", str(tmp_path), *extra]
    err = _refusal(capsys, argv)
    assert re.match("dqwarp.eval: error: " + message, err), err
    assert list(tmp_path.iterdir()) == []  # the --out folder stays empty


@pytest.mark.skipif(not DEFAULT_LLP_CHECKPOINT.is_file(), reason="no committed LLP checkpoint")
def test_bench_eval_end_to_end_writes_the_reports_with_their_provenance(tmp_path):
    """Two objects x one level-0 episode of the scripted expert through the CLI, 8 steps each: the report files,
    the per-episode records in schedule order, the table recomputed from them by tools/bench_recompute.py, and
    the LLP checkpoint's hash in the provenance."""
    r = _eval_cli(
        "--policy",
        "scripted",
        "--levels",
        "0",
        "--objects",
        "055_baseball",
        "011_banana",
        "--episodes-per-object",
        "1",
        "--seeds",
        "100",
        "--num-envs",
        "2",
        "--task",
        "max_steps=8",
        "--out",
        str(tmp_path),
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    for name in ("results.json", "results.md", "results.csv", "episodes.csv"):
        assert (tmp_path / name).is_file(), name
    assert list(tmp_path.glob("*.png"))
    rep = json.loads((tmp_path / "results.json").read_text())
    cell = rep["levels"]["0"]["seen"]
    assert cell["episodes"] == 2 and cell["successes"] in (0, 1, 2) and cell["objects"] == 2
    assert cell["gsr"]["mean"] == cell["successes"] / 2 and 0.0 <= cell["ossr"]["mean"] <= cell["gsr"]["mean"]
    eps = rep["episodes"]
    assert [(e["object"], e["level"], e["seed"], e["episode_index"]) for e in eps] == [
        ("055_baseball", 0, 100, 0),
        ("011_banana", 0, 100, 0),
    ]
    assert sorted(e["world"] for e in eps) == [0, 1] and all(e["steps"] <= 8 for e in eps)
    with (tmp_path / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [row["object"] for row in rows] == ["055_baseball", "011_banana"]
    assert [int(row["steps"]) for row in rows] == [e["steps"] for e in eps]
    check = subprocess.run(
        [sys.executable, str(REPO / "tools" / "bench_recompute.py"), str(tmp_path / "results.json"), "--check"],
        capture_output=True,
        text=True,
    )
    assert check.returncode == 0, check.stdout + check.stderr
    meta = rep["meta"]
    # the benchmark runs on its pinned LLP, not on the LLP stage's default
    assert meta["llp_checkpoint_sha256"] == hashlib.sha256(BENCH_LLP_CHECKPOINT.read_bytes()).hexdigest()
    assert meta["policy"] == "scripted" and meta["episodes_per_object"] == 1 and meta["tuning_seeds_used"] == []
    assert re.fullmatch(r"[0-9a-f]{7,40}( \(modified\))?", meta["commit"]), meta["commit"]
