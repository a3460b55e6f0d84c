"""The committed robot USD matches its builder and loads into Newton as the spec says."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def test_committed_usd_is_what_the_tool_writes():
    r = subprocess.run([sys.executable, str(REPO / "tools" / "build_robot_usd.py"), "--check"], capture_output=True)
    assert r.returncode == 0, r.stdout.decode() + r.stderr.decode()


def test_spec_is_derived_from_the_facts(tmp_path):
    facts = REPO.parent / "shared" / "reference" / "b1_z1_model.json"
    if not facts.is_file():
        pytest.skip("facts table not available")
    out = tmp_path / "spec.json"
    subprocess.run([sys.executable, str(REPO / "tools" / "derive_robot_spec.py"), "--out", str(out)], check=True)
    assert json.loads(out.read_text()) == json.loads((REPO / "dqwarp" / "data" / "b1z1_spec.json").read_text())


@pytest.fixture(scope="module")
def robot_builder():
    import newton

    from dqwarp import b1z1_constants as rc

    b = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(b)
    b.add_usd(str(rc.ROBOT_USD), enable_self_collisions=False)
    return b


def test_robot_loads_with_named_joints_limits_and_mass(robot_builder):
    from dqwarp import b1z1_constants as rc

    b = robot_builder
    spec = rc.robot_spec()
    names = [lbl.rsplit("/", 1)[-1] for lbl in b.joint_label[1:]]
    assert sorted(names) == sorted(rc.ROBOT_JOINTS)
    assert len(rc.LEG_JOINTS) == 12 and len(rc.ARM_JOINTS) == 6
    for j in spec["joints"]:
        i = names.index(j["name"]) + 1
        d = b.joint_qd_start[i]
        np.testing.assert_allclose(b.joint_limit_lower[d], j["lower_rad"], atol=1e-5)
        np.testing.assert_allclose(b.joint_limit_upper[d], j["upper_rad"], atol=1e-5)
        np.testing.assert_allclose(b.joint_effort_limit[d], j["effort_Nm"], rtol=1e-6)
        np.testing.assert_allclose(b.joint_target_ke[d], j["kp_Nm_per_rad"], rtol=1e-4)
        np.testing.assert_allclose(b.joint_armature[d], j["armature_kgm2"], rtol=1e-5)
    total = sum(b.body_mass)
    assert abs(total - 57.987) / 57.987 < 0.01, total


def test_cameras_and_ee_frame_exist():
    from pxr import Usd, UsdGeom

    from dqwarp import b1z1_constants as rc

    stage = Usd.Stage.Open(str(rc.ROBOT_USD))
    for path in ("/b1z1/trunk/base_camera", "/b1z1/link06/wrist_camera"):
        cam = UsdGeom.Camera(stage.GetPrimAtPath(path))
        assert cam, path
        # 69 deg horizontal field of view
        fov = 2 * np.degrees(np.arctan(cam.GetHorizontalApertureAttr().Get() / (2 * cam.GetFocalLengthAttr().Get())))
        assert abs(fov - 69.0) < 0.01
    assert stage.GetPrimAtPath("/b1z1/link06/ee").IsValid()
