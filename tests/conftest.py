import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from netutil import free_port
from synthetic import centred_at, make_capture

from facefind_common.core.grid import ptz_grid

REPO = Path(__file__).resolve().parents[1]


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


@pytest.fixture
def router() -> Iterator[str]:
    """A plain (unauthenticated) Python router in its own process, as services meet it; modules that need
    another kind (authenticated, in-process) define their own `router`."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1", "FACEFIND_SECRETS": ""}
    proc = subprocess.Popen([sys.executable, "-m", "services.router", "--listen", endpoint],
                            stdout=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        assert "router listening" in proc.stdout.readline()
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stdout.close()
