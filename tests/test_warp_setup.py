"""Warp's start-up is quiet unless asked (dqwarp.warp_setup), in a fresh process: conftest has started Warp here."""

import subprocess
import sys

import pytest


def _start(verbose: bool) -> subprocess.CompletedProcess:
    code = (
        "import sys; from dqwarp.warp_setup import init_warp; "
        f"init_warp(verbose={verbose}); print('after', file=sys.stderr)"
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("verbose", [False, True])
def test_init_warp_is_quiet_unless_verbose(verbose):
    r = _start(verbose)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout + r.stderr
    assert r.stderr.endswith("after\n")  # what is written to stderr after the start still arrives
    if verbose:
        assert "Warp " in out and "initialized" in out
    else:
        assert "initialized" not in out and "Warp CUDA warning" not in out, out
        assert r.stdout == "" and r.stderr == "after\n"
