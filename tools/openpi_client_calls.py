"""Make N policy calls to a running `unimem serve` with the official openpi client and print each
call's round-trip and server time: the load for memory/latency measurements of a served bundle.

    .venv-openpi/bin/python tools/openpi_client_calls.py --port 8000 --calls 3 --state-dim 6

Random uint8 frames (HxW, resized by the server), a constant state and a fixed prompt; the first
call resets the memory. Needs openpi-client (./setup.sh makes .venv-openpi).
"""

import argparse
import time

import numpy as np
from openpi_client import websocket_client_policy as wcp


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--state-dim", type=int, required=True)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--wait-s", type=float, default=600.0, help="how long to wait for the server")
    a = ap.parse_args()
    deadline = time.time() + a.wait_s
    while True:
        try:
            c = wcp.WebsocketClientPolicy(host=a.host, port=a.port)
            break
        except Exception:  # the server is still loading
            if time.time() > deadline:
                raise
            time.sleep(1.0)
    meta = c.get_server_metadata()
    print("server", {k: meta[k] for k in ("action_horizon", "action_dim") if k in meta}, flush=True)
    rng = np.random.default_rng(0)
    for i in range(a.calls):
        o = {
            "observation/image": rng.integers(0, 255, (a.height, a.width, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 255, (a.height, a.width, 3), dtype=np.uint8),
            "observation/state": np.ones(a.state_dim, dtype=np.float32),
            "prompt": "tap a cup, then scoop",
        }
        if i == 0:
            o["reset_cache"] = True
        t0 = time.time()
        r = c.infer(o)
        dt = (time.time() - t0) * 1e3
        assert np.isfinite(r["actions"]).all()
        print(f"call {i}: {dt:.0f} ms round trip, server {r.get('server_timing')}, actions {r['actions'].shape}", flush=True)


if __name__ == "__main__":
    main()
