"""Names and paths of the B1 + Z1 robot, pointing into ``assets_usd/`` and ``dqwarp/data/``."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

__all__ = [
    "ARM_JOINTS",
    "ASSETS_DIR",
    "GRIPPER_JOINT",
    "LEG_JOINTS",
    "ROBOT_JOINTS",
    "ROBOT_USD",
    "SPEC_PATH",
    "robot_spec",
]

PACKAGE_DIR = Path(__file__).resolve().parent
REPO_DIR = PACKAGE_DIR.parent
ASSETS_DIR = REPO_DIR / "assets_usd"
ROBOT_USD = ASSETS_DIR / "b1z1.usda"
SPEC_PATH = PACKAGE_DIR / "data" / "b1z1_spec.json"

# Policy-facing joint order (the original's re-indexed order: FR, FL, RR, RL legs, then the arm, then the gripper).
LEG_JOINTS = tuple(f"{leg}_{part}_joint" for leg in ("FR", "FL", "RR", "RL") for part in ("hip", "thigh", "calf"))
ARM_JOINTS = ("z1_waist", "z1_shoulder", "z1_elbow", "z1_wrist_angle", "z1_forearm_roll", "z1_wrist_rotate")
GRIPPER_JOINT = "z1_jointGripper"
ROBOT_JOINTS = (*LEG_JOINTS, *ARM_JOINTS, GRIPPER_JOINT)
FEET_BODIES = tuple(f"{leg}_calf" for leg in ("FR", "FL", "RR", "RL"))
EE_BODY = "link06"


@cache
def robot_spec() -> dict:
    """The robot spec (bodies, joints, frames, cameras) derived from the facts table.

    Raises:
        FileNotFoundError: if the spec file is missing.
        ValueError: if it is not valid JSON.
    """
    if not SPEC_PATH.is_file():
        raise FileNotFoundError(f"robot spec not found: {SPEC_PATH} (regenerate with tools/derive_robot_spec.py)")
    try:
        return json.loads(SPEC_PATH.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"robot spec {SPEC_PATH} is corrupt: {e}") from e
