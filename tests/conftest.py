import os

import pytest
import warp as wp

wp.config.quiet = True
os.environ.setdefault("PYTHONHASHSEED", "0")


@pytest.fixture(scope="session", autouse=True)
def _warp_init():
    wp.init()
