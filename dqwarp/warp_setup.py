"""Warp's start-up for the commands: quiet unless asked otherwise.

By default Warp prints a banner and one line per module it loads (59 of them in a benchmark run), and its native
library prints "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver" on every machine without one,
where a CPU run expects no GPU. :func:`init_warp` keeps Warp's log at warnings and drops exactly that line.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile

__all__ = ["CUDA_DRIVER_WARNING", "init_warp"]

CUDA_DRIVER_WARNING = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"
"""Start of the line Warp's native library prints at start-up where there is no NVIDIA driver."""


@contextlib.contextmanager
def _stderr_without(prefix: str):
    """Capture what is written to file descriptor 2 (native code included) and pass it on to ``sys.stderr``
    afterwards, without the lines that start with ``prefix``."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace")
            kept = [line for line in text.splitlines(keepends=True) if not line.startswith(prefix)]
            if kept:
                sys.stderr.write("".join(kept))
                sys.stderr.flush()


def init_warp(*, verbose: bool = False) -> None:
    """Initialise Warp (``wp.init()``; nothing when it already is).

    Args:
        verbose: Keep Warp's default log (banner, module loads) and its CUDA-driver warning; otherwise the log
            shows warnings and errors only, and the warning about a missing NVIDIA driver is dropped (the
            command then refuses a CUDA device itself, :func:`dqwarp.cli.require_device`).
    """
    import warp as wp

    if verbose:
        wp.init()
        return
    wp.config.log_level = wp.LOG_WARNING
    with _stderr_without(CUDA_DRIVER_WARNING):
        wp.init()
