"""mujoco_warp's solver warnings, counted and summarised once per run instead of printed as they happen.

mujoco_warp prints a line from inside its kernels whenever a world's step overflows a limit, e.g. "linesearch
iterations limit reached - please increase ls_iterations beyond 10" (hundreds of them in a 4-episode benchmark).
The printing is compiled into its kernels from the model's ``opt.warn_overflow`` bitmask (``mujoco_warp.
OverflowType``); the per-world bitmask ``Data.overflow`` of the step is set either way, and Newton's ``SolverMuJoCo``
clears it before every step. So a :class:`~dqwarp.world.World` on mujoco_warp compiles the kernels without the
prints (unless :func:`print_each` says otherwise) and counts, per overflow kind, the (world, physics step) pairs
that hit it, in a device array (one kernel launch per physics step, captured with the step: no host sync).

A command wraps its run in :func:`solver_warnings`: every World built inside adds its counts, and at the end one
line goes to stderr::

    dqwarp.eval: mujoco_warp warnings: linesearch iterations limit reached x378 (world physics steps)

``--verbose`` (``verbose=True``) keeps mujoco_warp's own lines as they happen too. Worker processes started inside
inherit the choice through the environment variable :data:`ENV_VAR`. Only the standard library is imported here
(the CLIs import this before Warp).
"""

from __future__ import annotations

import contextlib
import os
import sys

__all__ = [
    "ENV_VAR",
    "MESSAGES",
    "NUM_BITS",
    "VERBOSE_HELP",
    "SolverWarningTally",
    "active_tally",
    "print_each",
    "solver_warnings",
]

ENV_VAR = "DQWARP_SOLVER_WARNINGS"
"""``"print"``: mujoco_warp prints its warnings as they happen; anything else (or unset): counted only."""

NUM_BITS = 32
"""Length of a World's counts array: one counter per bit of the overflow bitmask."""

MESSAGES = {
    0: "nefc overflow",
    1: "njmax_nnz overflow",
    2: "broadphase overflow",
    3: "narrowphase overflow",
    4: "CCD overflow",
    5: "height field collision overflow",
    6: "contact match overflow",
    7: "nvmax overflow",
    8: "EPA horizon overflow",
    9: "solver iterations limit reached",
    10: "linesearch iterations limit reached",
    11: "tactile sensor collision pair overflow",
    16: "newton contact pipeline overflow",
    17: "newton contacts beyond nconmax",
}
"""What each bit of the overflow bitmask means: bits 0-15 ``mujoco_warp.OverflowType`` (its printed wording),
16-17 Newton's ``SolverMuJoCo.OverflowBits``."""

VERBOSE_HELP = "Warp's start-up and module-load log, and mujoco_warp's solver warnings as they happen"
"""Help of the commands' ``--verbose`` (without it, the warnings are summarised in one line at the end)."""

_ACTIVE: list[SolverWarningTally] = []


class SolverWarningTally:
    """The counts of the Worlds built while it is active (see :func:`solver_warnings`).

    Args:
        print_each: whether mujoco_warp prints each warning as it happens too (its kernels are compiled so).
    """

    def __init__(self, *, print_each: bool = False):
        self.print_each = print_each
        self._counters: list = []

    def add(self, counts) -> None:
        """Count the warnings of ``counts``: a (:data:`NUM_BITS`,) integer ``wp.array`` a World writes (read only
        by :meth:`totals`)."""
        self._counters.append(counts)

    def totals(self) -> dict[int, int]:
        """Occurrences per overflow bit over every added counter, nonzero ones only (one host read each)."""
        out: dict[int, int] = {}
        for counts in self._counters:
            for bit, n in enumerate(counts.numpy().tolist()):
                if n:
                    out[bit] = out.get(bit, 0) + int(n)
        return out

    def summary(self, prog: str) -> str | None:
        """The one line of the run, ``dqwarp.<prog>: mujoco_warp warnings: <what> x<count>, ...``; ``None`` when
        there was none."""
        totals = self.totals()
        if not totals:
            return None
        parts = ", ".join(f"{MESSAGES.get(bit, f'overflow bit {bit}')} x{n}" for bit, n in sorted(totals.items()))
        return f"dqwarp.{prog}: mujoco_warp warnings: {parts} (world physics steps)"


def active_tally() -> SolverWarningTally | None:
    """The innermost active tally, or ``None`` outside :func:`solver_warnings`."""
    return _ACTIVE[-1] if _ACTIVE else None


def print_each() -> bool:
    """Whether a World built now lets mujoco_warp print its warnings as they happen: the active tally's choice,
    else :data:`ENV_VAR` (``"print"``); by default they are counted only."""
    tally = active_tally()
    if tally is not None:
        return tally.print_each
    return os.environ.get(ENV_VAR) == "print"


@contextlib.contextmanager
def solver_warnings(prog: str, *, verbose: bool = False, file=None):
    """Count the solver warnings of the Worlds built inside; at the end, print their one-line summary.

    Nothing is printed when there was none, nor when the body raises (the traceback is what matters then).

    Args:
        prog: the command's name in the line (``"eval"``: ``dqwarp.eval: ...``).
        verbose: mujoco_warp also prints each warning as it happens (the command's ``--verbose``).
        file: where the line goes (default ``sys.stderr``).

    Yields:
        The :class:`SolverWarningTally`.
    """
    tally = SolverWarningTally(print_each=verbose)
    saved = os.environ.get(ENV_VAR)
    os.environ[ENV_VAR] = "print" if verbose else "count"
    _ACTIVE.append(tally)
    try:
        yield tally
    finally:
        _ACTIVE.remove(tally)
        if saved is None:
            os.environ.pop(ENV_VAR, None)
        else:
            os.environ[ENV_VAR] = saved
    line = tally.summary(prog)
    if line is not None:
        print(line, file=file if file is not None else sys.stderr, flush=True)
