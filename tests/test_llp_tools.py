"""tools/plot_llp_evals.py: the evaluation history's plot from its CSV, and its refusal of a CSV without the
columns it needs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

TOOL = Path(__file__).resolve().parents[1] / "tools" / "plot_llp_evals.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True, timeout=120)


def test_plot_of_the_evaluation_history(tmp_path):
    csv = tmp_path / "evals.csv"
    csv.write_text(
        "iteration,run,vx_rms_error,vx_rms_error_se,vx_rms_error_settled,yaw_rate_rms_error,fall_rate,episodes,source\n"
        "100,a,0.20,,0.10,0.2,0.0,256,x\n200,a,0.18,0.003,0.09,,0.0,256,y\n150,b,0.19,0.004,0.095,0.2,0.01,256,z\n"
    )
    out = tmp_path / "evals.png"
    r = _run("--csv", str(csv), "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    csv.write_text("iteration,run,vx_rms_error\n100,a,0.2\n")
    r = _run("--csv", str(csv), "--out", str(out))
    assert r.returncode != 0 and "missing column(s) ['vx_rms_error_se', 'vx_rms_error_settled']" in r.stderr


def test_committed_history_reads():
    """The committed history has the columns and one number per evaluated checkpoint."""
    sys.path.insert(0, str(TOOL.parent))
    from plot_llp_evals import read_rows

    rows = read_rows(TOOL.parents[1] / "checkpoints" / "llp" / "history" / "evals.csv")
    assert rows and all(r["iteration"] > 0 and 0.0 < r["vx_rms_error"] < 1.0 for r in rows)
