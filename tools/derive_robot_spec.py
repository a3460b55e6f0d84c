"""Derive dqwarp's own robot spec (``dqwarp/data/b1z1_spec.json``) from the facts table.

The facts table (``../shared/reference/b1_z1_model.json``) lists the B1 + Z1 links and joints as the original
URDF does. This tool re-derives the model dqwarp simulates from it:

* fixed joints are merged into their parent body (mass, centre of mass and inertia combined with the parallel-axis
  theorem): ``imu_link`` and the arm base ``link00`` into ``trunk``, each foot into its calf, ``gripperStator`` into
  ``link06`` (as Isaac Gym's ``collapse_fixed_joints`` did);
* Z1 inertias are taken in the link frame (``inertia_in_link_frame_kgm2``, the rotated tensor the original simulated);
* collision primitives are those of the facts (URDF primitives; the high-level box jaws for the gripper; cylinders
  become capsules of the same radius and cylinder length); links without a URDF collision get none;
* the end-effector frame (``ee_gripper_link``) and the two cameras become frames on their bodies.

Run ``python tools/derive_robot_spec.py [--facts PATH] [--out PATH]``. The output is committed; a test checks that
the USD built from it matches ``assets_usd/b1z1.usda``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_FACTS = REPO.parent / "shared" / "reference" / "b1_z1_model.json"
DEFAULT_OUT = REPO / "dqwarp" / "data" / "b1z1_spec.json"

# Fixed links merged into a parent: child -> (parent, transform parent<-child as (xyz, rpy)) is read from the joints.
_MERGE = {"imu_link": "trunk", "link00": "trunk", "gripperStator": "link06"}
_FEET = {f"{leg}_foot": f"{leg}_calf" for leg in ("FR", "FL", "RR", "RL")}

# Joint armature [kg m^2]: reflected rotor inertia. The facts give 0 (Isaac Gym); the light Z1 links with the stiff
# IK drive (Kp 400) are unstable at dt = 5 ms without it. Values are typical of geared quadruped/arm actuators.
_ARMATURE = {"leg": 0.01, "arm": 0.02, "gripper": 0.005}


def rpy_to_matrix(rpy: list[float]) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed-axis XYZ) to a rotation matrix R = Rz(y) Ry(p) Rx(r)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_quat_wxyz(m: np.ndarray) -> list[float]:
    """Rotation matrix to a unit quaternion (w, x, y, z) with w >= 0."""
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.array(q)
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return [round(float(v), 9) for v in q]


def _inertia(d: dict) -> np.ndarray:
    return np.array([[d["ixx"], d["ixy"], d["ixz"]], [d["ixy"], d["iyy"], d["iyz"]], [d["ixz"], d["iyz"], d["izz"]]])


def _link_inertia(link: dict) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass, com, inertia about com in the link frame)."""
    m = float(link.get("mass_kg") or 0.0)
    com = np.array(link.get("com_xyz_m", [0.0, 0.0, 0.0]), dtype=float)
    if "inertia_in_link_frame_kgm2" in link:
        inertia = _inertia(link["inertia_in_link_frame_kgm2"])
    elif "inertia_kgm2" in link:
        rot = rpy_to_matrix(link.get("inertial_frame_rpy_rad", [0, 0, 0]))
        inertia = rot @ _inertia(link["inertia_kgm2"]) @ rot.T
    else:
        inertia = np.zeros((3, 3))
    return m, com, inertia


def _combine(parts: list[tuple[float, np.ndarray, np.ndarray]]) -> tuple[float, np.ndarray, np.ndarray]:
    """Combine (mass, com, inertia-about-com) parts expressed in one frame (parallel-axis theorem)."""
    mass = sum(p[0] for p in parts)
    com = sum(p[0] * p[1] for p in parts) / mass
    inertia = np.zeros((3, 3))
    for m, c, i in parts:
        d = c - com
        inertia += i + m * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
    return mass, com, inertia


def _shape(c: dict, rot: np.ndarray, pos: np.ndarray) -> dict | None:
    """Collision primitive of the facts, moved by (rot, pos) into the owning body frame."""
    r_local = rpy_to_matrix(c.get("origin_rpy_rad", [0, 0, 0]))
    p = rot @ np.array(c.get("origin_xyz_m", [0, 0, 0]), dtype=float) + pos
    q = matrix_to_quat_wxyz(rot @ r_local)
    base = {"pos": [round(float(v), 9) for v in p], "quat_wxyz": q}
    if c["type"] == "box":
        return {"type": "box", "size": c["size_m"], **base}
    if c["type"] == "sphere":
        return {"type": "sphere", "radius": c["radius_m"], **base}
    if c["type"] == "cylinder":
        # capsule along local z, same radius, cylinder part = URDF cylinder length
        return {"type": "capsule", "radius": c["radius_m"], "length": c["length_m"], **base}
    return None


def derive(facts: dict) -> dict:
    links = {lk["name"]: lk for lk in facts["links"]}
    by_child = {j["child"]: j for j in facts["joints"]}

    merged_into = dict(_MERGE)
    merged_into.update(_FEET)
    body_names = ["trunk"] + [
        n for n in links if n not in ("base", "trunk", "ee_gripper_link") and n not in merged_into
    ]

    def offset(child: str) -> tuple[np.ndarray, np.ndarray]:
        """Transform parent-body <- merged child (rotation, translation)."""
        j = by_child[child]
        rot, pos = rpy_to_matrix(j["origin_rpy_rad"]), np.array(j["origin_xyz_m"], dtype=float)
        if j["parent"] == "base":  # base == trunk frame (identity floating_base joint)
            return rot, pos
        return rot, pos

    bodies = []
    for name in body_names:
        parts = [_link_inertia(links[name])]
        shapes = []
        for c in _collisions(links[name]):
            s = _shape(c, np.eye(3), np.zeros(3))
            if s:
                shapes.append(s)
        for child, parent in merged_into.items():
            if parent != name:
                continue
            rot, pos = offset(child)
            m, com, inertia = _link_inertia(links[child])
            if m > 0:
                parts.append((m, rot @ com + pos, rot @ inertia @ rot.T))
            for c in _collisions(links[child]):
                s = _shape(c, rot, pos)
                if s:
                    shapes.append(s)
        mass, com, inertia = _combine([p for p in parts if p[0] > 0])
        bodies.append(
            {
                "name": name,
                "mass_kg": round(float(mass), 9),
                "com_m": [round(float(v), 9) for v in com],
                "inertia_kgm2": [[round(float(v), 12) for v in row] for row in inertia],
                "shapes": shapes,
            }
        )

    out_joints = []
    for j in facts["joints"]:
        if j["type"] != "revolute":
            continue
        parent = merged_into.get(j["parent"], j["parent"])
        if parent == "base":
            parent = "trunk"
        rot, pos = rpy_to_matrix(j["origin_rpy_rad"]), np.array(j["origin_xyz_m"], dtype=float)
        if j["parent"] in merged_into:  # joint on a merged link: compose with the merge offset
            r0, p0 = offset(j["parent"])
            rot, pos = r0 @ rot, r0 @ pos + p0
        group = "leg" if j["name"][:2] in ("FR", "FL", "RR", "RL") else ("gripper" if "Gripper" in j["name"] else "arm")
        act = facts["actuation"]["legs" if group == "leg" else group]
        if group == "leg":
            kp, kd = act["kp"], act["kd"]
        elif group == "arm":
            kp, kd = act["kp"], act["kd"]
        else:
            kp, kd = act["low_level_kp_kd"]
        out_joints.append(
            {
                "name": j["name"],
                "group": group,
                "parent": parent,
                "child": j["child"],
                "pos": [round(float(v), 9) for v in pos],
                "quat_wxyz": matrix_to_quat_wxyz(rot),
                "axis": "XYZ"[int(np.argmax(np.abs(j["axis"])))],
                "axis_sign": float(np.sign(j["axis"][int(np.argmax(np.abs(j["axis"])))])),
                "lower_rad": j["limit"]["lower_rad"],
                "upper_rad": j["limit"]["upper_rad"],
                "effort_Nm": j["limit"]["effort_Nm"],
                "velocity_rad_s": j["limit"]["velocity_rad_s"],
                "kp_Nm_per_rad": float(kp),
                "kd_Nms_per_rad": float(kd),
                "armature_kgm2": _ARMATURE[group],
                "default_rad": facts["default_joint_angles_rad"]["low_level"][j["name"]],
            }
        )
    for j in out_joints:
        assert j["axis_sign"] > 0, f"negative joint axis not supported: {j['name']}"

    # frames: end effector and cameras, in their body's frame
    rot_s, pos_s = offset("gripperStator")
    ee = rot_s @ np.array(facts["mounts"]["ee_point"]["xyz_m"], dtype=float) + pos_s
    cams = facts["cameras"]
    res = cams["common"]["resolution_wh_px"]
    frames = {
        "ee": {"body": "link06", "pos": [round(float(v), 9) for v in ee], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]},
    }
    cameras = {
        "base": {
            "body": "trunk",
            "pos": cams["front_onboard"]["position_m"],
            "rpy_forward_x": cams["front_onboard"]["rotation_rpy_rad"],
            "hfov_deg": float(cams["front_onboard"]["horizontal_fov_deg"]),
            "width": res[0],
            "height": res[1],
        },
        "wrist": {
            "body": "link06",
            "pos": cams["wrist"]["position_m"],
            "rpy_forward_x": cams["wrist"]["rotation_rpy_rad"],
            "hfov_deg": float(cams["wrist"]["horizontal_fov_deg"]["vbc"]),
            "width": res[0],
            "height": res[1],
        },
    }
    return {
        "source": "derived by tools/derive_robot_spec.py from shared/reference/b1_z1_model.json",
        "units": {"length": "m", "angle": "rad", "mass": "kg", "inertia": "kg m^2", "effort": "N m"},
        "init_base_height_m": facts["init_base_height_m"]["low_level"],
        "bodies": bodies,
        "joints": out_joints,
        "frames": frames,
        "cameras": cameras,
        "total_mass_kg": round(sum(b["mass_kg"] for b in bodies), 6),
    }


def _collisions(link: dict) -> list[dict]:
    """Collision primitives: URDF ones, or the high-level box jaws; no estimated bounding boxes."""
    if "collision_high_level_variant" in link:
        return [c for c in link["collision_high_level_variant"]["collision"] if c["type"] == "box"]
    if not link.get("urdf_collision_present", False):
        return []
    return [c for c in link.get("collision_simple", []) if c["type"] in ("box", "sphere", "cylinder")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--facts", type=Path, default=DEFAULT_FACTS, help="facts table (b1_z1_model.json)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="spec to write")
    args = ap.parse_args()
    if not args.facts.is_file():
        raise SystemExit(f"facts table not found: {args.facts}")
    spec = derive(json.loads(args.facts.read_text()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(spec, indent=1) + "\n")
    print(f"wrote {args.out}: {len(spec['bodies'])} bodies, {len(spec['joints'])} joints, {spec['total_mass_kg']} kg")


if __name__ == "__main__":
    main()
