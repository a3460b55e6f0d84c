"""The arguments of ``python -m dqwarp.render`` and their checks, without Warp: :mod:`dqwarp.render` runs
:func:`checked_render_args` before it imports Warp (whose import alone takes 0.5 s on an idle two-core machine and
3.5 s on a busy one), so that a bad argument is refused at once."""

from __future__ import annotations

import argparse
from pathlib import Path

from dqwarp.cli import (
    ArgumentParser,
    UsageError,
    at_least,
    checked_physics,
    cli_main,
    device_name,
    object_ids,
    require_device,
)
from dqwarp.physics import add_physics_argument
from dqwarp.solver_warnings import VERBOSE_HELP

__all__ = ["LEVELS", "OBJECT_GEOMETRIES", "check_level", "checked_render_args"]

OBJECT_GEOMETRIES = {"visual": "/Object/visual", "collision": "/Object/collision"}
"""Object geometry choices and the prim of the object USD whose meshes are rendered."""

LEVELS = {
    0: "static platform",
    1: "slow fixed line or arc",
    2: "fast fixed line or arc",
    3: "random 2-D",
    4: "random 3-D",
}
"""Platform-motion levels the CLI can simulate (``dqwarp.platform``)."""

DESCRIPTION = "Depth and object-mask images from the base and wrist cameras of every world (Warp ray casting)."


def check_level(level: int) -> None:
    """Refuse a platform level that :data:`LEVELS` lacks (``ValueError`` naming the valid ones)."""
    if level not in LEVELS:
        raise ValueError(f"level {level} does not exist; valid: " + ", ".join(f"{k} ({v})" for k, v in LEVELS.items()))


@cli_main("render")
def checked_render_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse and check the render CLI's arguments; a refusal is one line ``dqwarp.render: error: ...`` and exit
    status 2 (:func:`dqwarp.cli.cli_main`).

    Returns:
        The arguments, ``physics`` resolved for the device and ``objects`` a split or a tuple of YCB ids.
    """
    parser = ArgumentParser("render", description=DESCRIPTION)
    parser.add_argument("--worlds", type=at_least(1), default=2, help="number of worlds")
    parser.add_argument("--seed", type=int, default=0, help="seed of objects and terrain")
    parser.add_argument("--level", type=int, default=0, help="platform-motion level (0 static, 1-4 DQ-Bench's)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument(
        "--steps", type=at_least(0), default=25, help="control steps (20 ms) simulated before rendering"
    )
    parser.add_argument("--objects", default="seen", help="split (seen, unseen, all) or comma-separated YCB ids")
    parser.add_argument("--terrain", default="rough", choices=("rough", "flat"), help="terrain mode")
    parser.add_argument("--object-geometry", default="visual", choices=tuple(OBJECT_GEOMETRIES), help="object mesh")
    parser.add_argument("--device", type=device_name, default="cpu", help="Warp device")
    parser.add_argument("--preview", type=Path, default=None, help="also write both views of world 0 into this PNG")
    parser.add_argument("--no-previews", action="store_true", help="skip the per-image PNG previews")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)
    add_physics_argument(parser)
    args = parser.parse_args(argv)
    args.physics = checked_physics(args.physics, args.device)
    try:
        check_level(args.level)
    except ValueError as e:
        raise UsageError(str(e)) from None
    require_device(args.device)
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out} is a file, not a folder")
    if args.objects not in ("seen", "unseen", "all"):
        args.objects = object_ids(args.objects.split(","))
    return args
