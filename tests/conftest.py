import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no per-module load lines in the test output


@pytest.fixture(scope="session", autouse=True)
def _warp_init():
    wp.init()
