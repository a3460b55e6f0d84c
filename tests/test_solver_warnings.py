"""mujoco_warp's solver warnings counted per run and summarised once (dqwarp.solver_warnings, World on mujoco_warp,
kernels/world.py::count_overflow_kernel)."""

import ctypes
import io
import os

import numpy as np
import pytest
import warp as wp

from dqwarp import solver_warnings as sw
from dqwarp.kernels import world as kw

LS = 10  # mujoco_warp.OverflowType.LS_ITERATIONS == 1 << 10


def _counts(values: dict[int, int]) -> wp.array:
    c = np.zeros(sw.NUM_BITS, np.int64)
    for bit, n in values.items():
        c[bit] = n
    return wp.array(c, dtype=wp.int64, device="cpu")


def test_messages_follow_mujoco_warp_bits():
    import mujoco_warp as mjw

    assert 1 << LS == int(mjw.OverflowType.LS_ITERATIONS)
    assert 1 << 9 == int(mjw.OverflowType.ITERATIONS)
    for flag in mjw.OverflowType:
        if flag.value and flag.value & (flag.value - 1) == 0:  # one bit
            assert flag.value.bit_length() - 1 in sw.MESSAGES, flag


@pytest.mark.parametrize(
    "masks",
    [
        [0, 0, 0],
        [1 << LS, 0, 1 << LS],
        [(1 << LS) | (1 << 9), 1 << 9, 1],
        [-(2**31), 0x7FFFFFFF, 0],  # bit 31 and every other bit
    ],
)
def test_count_overflow_kernel_matches_numpy(masks):
    overflow = wp.array(np.array(masks, np.int32), dtype=wp.int32, device="cpu")
    counts = wp.zeros(sw.NUM_BITS, dtype=wp.int64, device="cpu")
    for _ in range(2):  # counts accumulate over steps
        wp.launch(kw.count_overflow_kernel, dim=len(masks), inputs=[overflow], outputs=[counts], device="cpu")
    bits = np.array(masks, np.int64) & 0xFFFFFFFF
    want = 2 * np.array([int(((bits >> b) & 1).sum()) for b in range(sw.NUM_BITS)])
    np.testing.assert_array_equal(counts.numpy(), want)


def test_summary_line_and_scope():
    out = io.StringIO()
    saved = os.environ.get(sw.ENV_VAR)
    assert sw.active_tally() is None
    with sw.solver_warnings("eval", file=out) as tally:
        assert sw.active_tally() is tally and not sw.print_each()
        assert os.environ[sw.ENV_VAR] == "count"
        tally.add(_counts({LS: 300, 9: 2}))
        tally.add(_counts({LS: 78}))
    assert out.getvalue() == (
        "dqwarp.eval: mujoco_warp warnings: solver iterations limit reached x2, linesearch iterations limit reached "
        "x378 (world physics steps)\n"
    )
    assert sw.active_tally() is None and os.environ.get(sw.ENV_VAR) == saved
    # verbose: the choice reaches Worlds (and worker processes) built inside; nothing counted, nothing printed
    out = io.StringIO()
    with sw.solver_warnings("train", verbose=True, file=out):
        assert sw.print_each() and os.environ[sw.ENV_VAR] == "print"
    assert out.getvalue() == ""
    # a run that fails prints no summary
    out = io.StringIO()
    with pytest.raises(RuntimeError), sw.solver_warnings("render", file=out) as tally:
        tally.add(_counts({LS: 1}))
        raise RuntimeError("boom")
    assert out.getvalue() == "" and sw.active_tally() is None


def _world(verbose: bool, out: io.StringIO):
    """2 worlds on mujoco_warp (CPU), one line-search iteration: the limit is reached within 20 steps."""
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.world import World, make_world_cfg

    cfg = make_world_cfg(
        physics="mujoco_warp",
        num_worlds=2,
        terrain=make_terrain_cfg(mode="flat"),
        ls_iterations=1,
        solver_iterations=2,
        seed=0,
    )
    with sw.solver_warnings("eval", verbose=verbose, file=out):
        w = World(cfg)
        for _ in range(20):
            w.step()
    return w


@pytest.mark.slow
def test_world_counts_mujoco_warp_warnings_instead_of_printing(capfd):
    libc = ctypes.CDLL(None)
    out = io.StringIO()
    w = _world(False, out)
    libc.fflush(None)  # mujoco_warp's CPU kernels print through the C library's stdout
    assert w.solver.mjw_model.opt.warn_overflow == 0
    counts = w.solver_warning_counts.numpy()
    assert counts[LS] > 0
    line = out.getvalue()
    assert line.startswith("dqwarp.eval: mujoco_warp warnings: ") and line.count("\n") == 1
    assert f"linesearch iterations limit reached x{counts[LS]}" in line
    assert "linesearch iterations limit reached" not in capfd.readouterr().out
    # --verbose: mujoco_warp prints them as they happen, and they are still counted
    w = _world(True, io.StringIO())
    libc.fflush(None)
    assert w.solver.mjw_model.opt.warn_overflow != 0
    assert w.solver_warning_counts.numpy()[LS] > 0
    assert "linesearch iterations limit reached" in capfd.readouterr().out
