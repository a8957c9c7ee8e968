import pytest
from synthetic import centred_at, make_capture

from facefind_common.grid import ptz_grid


@pytest.fixture(scope="session")
def small_ptz_capture(tmp_path_factory):
    """A synthetic capture on the real ptz grid (26 x 46): services can load it without rendering."""
    g = ptz_grid()
    return make_capture(tmp_path_factory.mktemp("ptzcap") / "ptz-p0.mcap", g, centred_at((13, 20), scale=0.05))
