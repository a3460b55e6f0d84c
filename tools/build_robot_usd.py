"""Write ``assets_usd/b1z1.usda`` (Unitree B1 + Z1 with gripper) from ``dqwarp/data/b1z1_spec.json``.

The stage is authored with ``pxr.UsdPhysics`` only (plus ``newton:`` joint/articulation attributes):

* ``/b1z1`` holds one ``Xform`` per rigid body (flat, world-space pose of the zero joint configuration with the
  trunk at the spec's initial height), each with ``RigidBodyAPI`` and ``MassAPI`` (mass, centre of mass, principal
  inertia and axes) and child collision primitives (``Cube`` scaled, ``Sphere``, ``Capsule``);
* ``/b1z1/joints/<name>``: ``RevoluteJoint`` with limits in **degrees**, an angular ``DriveAPI`` whose stiffness and
  damping are per degree (USD convention: Newton multiplies them back by 180/pi), ``maxForce`` = effort limit [N m],
  target = default angle [deg], and ``newton:armature``;
* ``mjc:gravcomp = 1`` on the arm bodies (gravity compensation of the Z1 controller);
* ``ArticulationRootAPI`` on the trunk (no joint to the world: Newton adds the free base), self-collision off;
* frames: ``/b1z1/link06/ee`` (end-effector point) and two ``Camera`` prims (``/b1z1/trunk/base_camera``,
  ``/b1z1/link06/wrist_camera``) that look along their local -Z with +Y up (USD camera convention), converted from
  the facts' forward-+x convention.

Run ``python tools/build_robot_usd.py [--spec PATH] [--out PATH] [--check]``. ``--check`` exits 1 if the committed
file differs from what the tool writes now.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

from derive_robot_spec import matrix_to_quat_wxyz, rpy_to_matrix  # noqa: E402

DEFAULT_SPEC = REPO / "dqwarp" / "data" / "b1z1_spec.json"
DEFAULT_OUT = REPO / "assets_usd" / "b1z1.usda"

# Bodies whose weight the Z1's joint controller compensates (its SDK runs gravity compensation); without it the
# IK's position-only targets sag by about 2 cm under the arm's own weight at Kp 400. MuJoCo applies it as
# ``body_gravcomp`` (``mjc:gravcomp``).
_GRAVCOMP_BODIES = ("link01", "link02", "link03", "link04", "link05", "link06", "gripperMover")

# USD camera axes (right, up, back) expressed in the facts' camera frame (forward +x, left +y, up +z).
_CAM_USD_FROM_FORWARD_X = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _quat_to_matrix(q: list[float]) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def zero_pose_transforms(spec: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World (rotation, position) of every body at the zero joint configuration."""
    out = {"trunk": (np.eye(3), np.array([0.0, 0.0, spec["init_base_height_m"]]))}
    pending = list(spec["joints"])
    while pending:
        for j in list(pending):
            if j["parent"] in out:
                rp, pp = out[j["parent"]]
                rj = _quat_to_matrix(j["quat_wxyz"])
                out[j["child"]] = (rp @ rj, rp @ np.array(j["pos"]) + pp)
                pending.remove(j)
    return out


def _r(v, nd: int = 9) -> list[float]:
    return [round(float(x), nd) for x in v]


def build_stage(spec: dict, out_path: Path) -> None:
    """Author the robot stage at ``out_path``."""
    import newton_usd_schemas  # noqa: F401  registers the newton: API schemas
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics

    stage = Usd.Stage.CreateNew(str(out_path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/b1z1")
    stage.SetDefaultPrim(root.GetPrim())
    root.GetPrim().SetDocumentation("Unitree B1 + Z1 (dqwarp). " + spec["source"])

    poses = zero_pose_transforms(spec)
    for body in spec["bodies"]:
        name = body["name"]
        rot, pos = poses[name]
        xf = UsdGeom.Xform.Define(stage, f"/b1z1/{name}")
        q = matrix_to_quat_wxyz(rot)
        xf.AddTranslateOp().Set(Gf.Vec3d(*_r(pos)))
        xf.AddOrientOp().Set(Gf.Quatf(q[0], q[1], q[2], q[3]))
        prim = xf.GetPrim()
        UsdPhysics.RigidBodyAPI.Apply(prim)
        mass = UsdPhysics.MassAPI.Apply(prim)
        mass.CreateMassAttr(float(body["mass_kg"]))
        mass.CreateCenterOfMassAttr(Gf.Vec3f(*_r(body["com_m"], 7)))
        evals, evecs = np.linalg.eigh(np.array(body["inertia_kgm2"]))
        if np.linalg.det(evecs) < 0:
            evecs[:, 2] = -evecs[:, 2]
        pq = matrix_to_quat_wxyz(evecs)
        mass.CreateDiagonalInertiaAttr(Gf.Vec3f(*[max(float(e), 1e-7) for e in _r(evals, 10)]))
        mass.CreatePrincipalAxesAttr(Gf.Quatf(pq[0], pq[1], pq[2], pq[3]))
        if name in _GRAVCOMP_BODIES:
            prim.CreateAttribute("mjc:gravcomp", Sdf.ValueTypeNames.Float, custom=True).Set(1.0)
        if name == "trunk":
            UsdPhysics.ArticulationRootAPI.Apply(prim)
            prim.ApplyAPI("NewtonArticulationRootAPI")
            prim.CreateAttribute("newton:selfCollisionEnabled", Sdf.ValueTypeNames.Bool).Set(False)
        for i, s in enumerate(body["shapes"]):
            path = f"/b1z1/{name}/collision_{i}"
            if s["type"] == "box":
                g = UsdGeom.Cube.Define(stage, path)
                g.CreateSizeAttr(1.0)
            elif s["type"] == "sphere":
                g = UsdGeom.Sphere.Define(stage, path)
                g.CreateRadiusAttr(float(s["radius"]))
            else:
                g = UsdGeom.Capsule.Define(stage, path)
                g.CreateRadiusAttr(float(s["radius"]))
                g.CreateHeightAttr(float(s["length"]))
                g.CreateAxisAttr(UsdGeom.Tokens.z)
            g.AddTranslateOp().Set(Gf.Vec3d(*_r(s["pos"])))
            sq = s["quat_wxyz"]
            g.AddOrientOp().Set(Gf.Quatf(sq[0], sq[1], sq[2], sq[3]))
            if s["type"] == "box":
                g.AddScaleOp().Set(Gf.Vec3f(*[float(v) for v in s["size"]]))
            g.CreatePurposeAttr(UsdGeom.Tokens.guide)
            UsdPhysics.CollisionAPI.Apply(g.GetPrim())

    # frames on bodies: end effector and cameras
    ee = spec["frames"]["ee"]
    ee_xf = UsdGeom.Xform.Define(stage, f"/b1z1/{ee['body']}/ee")
    ee_xf.AddTranslateOp().Set(Gf.Vec3d(*_r(ee["pos"])))
    for view, cam in spec["cameras"].items():
        prim_name = "base_camera" if view == "base" else "wrist_camera"
        c = UsdGeom.Camera.Define(stage, f"/b1z1/{cam['body']}/{prim_name}")
        r_cam = rpy_to_matrix(cam["rpy_forward_x"]) @ _CAM_USD_FROM_FORWARD_X
        cq = matrix_to_quat_wxyz(r_cam)
        c.AddTranslateOp().Set(Gf.Vec3d(*_r(cam["pos"])))
        c.AddOrientOp().Set(Gf.Quatf(cq[0], cq[1], cq[2], cq[3]))
        # pinhole: horizontal aperture / focal length = 2 tan(hfov / 2); 20.955 mm aperture (USD default)
        aperture = 20.955
        c.CreateHorizontalApertureAttr(aperture)
        c.CreateVerticalApertureAttr(aperture * cam["height"] / cam["width"])
        c.CreateFocalLengthAttr(round(aperture / (2.0 * math.tan(math.radians(cam["hfov_deg"]) / 2.0)), 6))
        c.CreateClippingRangeAttr(Gf.Vec2f(0.05, 10.0))
        c.GetPrim().CreateAttribute("dqwarp:resolution", Sdf.ValueTypeNames.Int2).Set(
            Gf.Vec2i(cam["width"], cam["height"])
        )

    UsdGeom.Scope.Define(stage, "/b1z1/joints")
    for j in spec["joints"]:
        jp = UsdPhysics.RevoluteJoint.Define(stage, f"/b1z1/joints/{j['name']}")
        jp.CreateBody0Rel().SetTargets([Sdf.Path(f"/b1z1/{j['parent']}")])
        jp.CreateBody1Rel().SetTargets([Sdf.Path(f"/b1z1/{j['child']}")])
        jp.CreateLocalPos0Attr(Gf.Vec3f(*_r(j["pos"], 7)))
        q = j["quat_wxyz"]
        jp.CreateLocalRot0Attr(Gf.Quatf(q[0], q[1], q[2], q[3]))
        jp.CreateLocalPos1Attr(Gf.Vec3f(0.0, 0.0, 0.0))
        jp.CreateLocalRot1Attr(Gf.Quatf(1.0, 0.0, 0.0, 0.0))
        jp.CreateAxisAttr(j["axis"])
        jp.CreateLowerLimitAttr(round(math.degrees(j["lower_rad"]), 6))
        jp.CreateUpperLimitAttr(round(math.degrees(j["upper_rad"]), 6))
        drive = UsdPhysics.DriveAPI.Apply(jp.GetPrim(), "angular")
        drive.CreateTypeAttr("force")
        drive.CreateStiffnessAttr(round(j["kp_Nm_per_rad"] * math.pi / 180.0, 9))
        drive.CreateDampingAttr(round(j["kd_Nms_per_rad"] * math.pi / 180.0, 9))
        drive.CreateMaxForceAttr(float(j["effort_Nm"]))
        drive.CreateTargetPositionAttr(round(math.degrees(j["default_rad"]), 6))
        jp.GetPrim().ApplyAPI("NewtonJointAPI")
        jp.GetPrim().CreateAttribute("newton:armature", Sdf.ValueTypeNames.Float).Set(float(j["armature_kgm2"]))
    stage.GetRootLayer().Save()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", type=Path, default=DEFAULT_SPEC, help="robot spec (JSON)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="USD file to write")
    ap.add_argument("--check", action="store_true", help="only compare the committed file with a fresh build")
    args = ap.parse_args()
    spec = json.loads(args.spec.read_text())
    if args.check:
        with tempfile.TemporaryDirectory() as d:
            fresh = Path(d) / "b1z1.usda"
            build_stage(spec, fresh)
            same = fresh.read_text() == args.out.read_text()
        print("up to date" if same else f"{args.out} differs from a fresh build")
        raise SystemExit(0 if same else 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.out.exists():
        args.out.unlink()
    build_stage(spec, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
