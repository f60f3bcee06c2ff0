import os
import socket
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pytest  # noqa: E402


@pytest.fixture
def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def oracle(free_port):
    """The scripted oracle served over openpi's protocol on a free port, in a daemon thread."""
    import threading

    from unimem_sim.oracle import serve_oracle

    srv = serve_oracle("127.0.0.1", free_port)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield f"ws://127.0.0.1:{free_port}"
    srv.shutdown()
