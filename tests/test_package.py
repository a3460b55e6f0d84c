"""The package layout: ``kernels/`` ships only as ``dqwarp.kernels``."""

from pathlib import Path

import tomllib

REPO = Path(__file__).resolve().parents[1]


def test_kernels_is_the_repository_subpackage():
    import dqwarp.kernels

    assert Path(dqwarp.kernels.__file__).resolve().parent == REPO / "kernels"


def test_no_top_level_kernels_package_is_declared():
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "kernels" not in cfg["packages"]
    assert cfg["package-dir"]["dqwarp.kernels"] == "kernels"
