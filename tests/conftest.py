import pytest
import torch
from synthetic import centred_at, make_capture

from facefind_common.grid import ptz_grid


@pytest.fixture(scope="session")
def small_ptz_capture(tmp_path_factory):
    """A synthetic capture on the real ptz grid (26 x 46): services can load it without rendering."""
    g = ptz_grid()
    return make_capture(tmp_path_factory.mktemp("ptzcap") / "ptz-p0.mcap", g, centred_at((13, 20), scale=0.05))


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    # 2 threads collapse when the 2-core machine is shared (bench/learner.py), and subprocess tests run
    # beside this one.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
