"""openpi's policy wire format: WebSocket binary frames of msgpack maps, numpy arrays as tagged maps.

Arrays: {b"__ndarray__": True, b"data": raw bytes, b"dtype": "<f4" etc., b"shape": [...]};
numpy scalars: {b"__npgeneric__": True, b"data": raw bytes, b"dtype": ...}. The server sends a
metadata map first; an error is a text frame. The same codec is used by the env server (envserver.py).
"""

from __future__ import annotations

import msgpack
import numpy as np


def _default(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "OV":
            raise TypeError(f"cannot send array of dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj).__name__}")


def _get(obj, key):
    if key in obj:
        return obj[key]
    return obj.get(key.decode())


def _hook(obj):
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        dtype = _get(obj, b"dtype")
        return np.frombuffer(_get(obj, b"data"), dtype=np.dtype(dtype)).reshape(_get(obj, b"shape")).copy()
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        dtype = _get(obj, b"dtype")
        return np.frombuffer(_get(obj, b"data"), dtype=np.dtype(dtype))[0]
    return obj


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpackb(data: bytes):
    return msgpack.unpackb(data, object_hook=_hook, raw=False, strict_map_key=False)


class PolicyClient:
    """Minimal synchronous openpi-protocol client (what openpi_client.WebsocketClientPolicy does)."""

    def __init__(self, uri: str, open_timeout: float = 30.0):
        from websockets.sync.client import connect

        if not uri.startswith(("ws://", "wss://")):
            uri = "ws://" + uri
        self.uri = uri
        self._conn = connect(uri, compression=None, max_size=None, open_timeout=open_timeout)
        self.ws = self._conn.__enter__()
        self.metadata = unpackb(self.ws.recv())

    def infer(self, obs: dict) -> dict:
        self.ws.send(packb(obs))
        reply = self.ws.recv()
        if isinstance(reply, str):
            raise RuntimeError(f"policy server error from {self.uri}:\n{reply}")
        return unpackb(reply)

    def close(self):
        self._conn.__exit__(None, None, None)


def serve(handler_factory, host: str, port: int, metadata: dict, ping_interval=20.0, ping_timeout=20.0):
    """Run an openpi-protocol server. `handler_factory()` gives a per-connection callable obs -> reply.

    `ping_interval`/`ping_timeout` are websockets' keepalive (its defaults); None turns it off.
    """
    import http
    import traceback

    from websockets.sync.server import serve as ws_serve

    def process_request(conn, request):
        if request.path == "/healthz":
            return conn.respond(http.HTTPStatus.OK, "OK\n")
        return None

    def on_conn(ws):
        infer = handler_factory()
        try:
            ws.send(packb(metadata))
            for msg in ws:
                try:
                    if isinstance(msg, str):
                        raise ValueError("expected a binary msgpack frame")
                    req = unpackb(msg)
                    ws.send(packb(infer(req)))
                except Exception:
                    ws.send(traceback.format_exc())
                    ws.close()
                    return
                if isinstance(req, dict) and req.get("cmd") == "close":
                    ws.close()
                    return
        finally:
            if hasattr(infer, "close"):
                infer.close()

    return ws_serve(
        on_conn,
        host,
        port,
        compression=None,
        max_size=None,
        process_request=process_request,
        ping_interval=ping_interval,
        ping_timeout=ping_timeout,
    )
