"""The physics backends a :class:`~dqwarp.world.World` can step with, and their validation (no heavy imports, so
that every CLI can check ``--physics`` before it starts Warp or Newton)."""

from __future__ import annotations

__all__ = ["PHYSICS_BACKENDS", "add_physics_argument", "default_physics", "resolve_physics", "validate_physics"]

PHYSICS_BACKENDS = ("mujoco_warp", "mujoco_c")
"""Valid values of ``WorldConfig.physics``: mujoco_warp (a captured Warp graph; CPU or CUDA, the GPU path) or
MuJoCo C batches (``mujoco.batch``; CPU only, :mod:`dqwarp.physics_c`), both stepping the model Newton builds."""


def default_physics(device: str) -> str:
    """The default physics backend on ``device``: MuJoCo C on the CPU, mujoco_warp on CUDA."""
    return "mujoco_warp" if str(device).startswith("cuda") else "mujoco_c"


def add_physics_argument(parser) -> None:
    """Add ``--physics`` (default: :func:`default_physics` of the command's device) to an argparse parser."""
    parser.add_argument(
        "--physics",
        choices=PHYSICS_BACKENDS,
        default=None,
        help="physics backend (default: mujoco_c on the CPU, mujoco_warp on CUDA)",
    )


def resolve_physics(physics: str | None, device: str = "cpu") -> str:
    """``physics``, or the default on ``device`` when ``None``; validated (``ValueError``)."""
    physics = default_physics(device) if physics is None else physics
    validate_physics(physics, device)
    return physics


def validate_physics(physics: str, device: str) -> None:
    """Refuse an unknown backend or ``mujoco_c`` on a CUDA device.

    Raises:
        ValueError: naming the valid choices.
    """
    if physics not in PHYSICS_BACKENDS:
        raise ValueError(f"unknown physics {physics!r}: valid are {', '.join(PHYSICS_BACKENDS)}")
    if physics == "mujoco_c" and str(device).startswith("cuda"):
        raise ValueError(f"physics 'mujoco_c' runs on the CPU only, not on {device!r}: use 'mujoco_warp' on CUDA")
