"""The sim as a robot, for the Rust runtime (`unimem deploy --robot robosuite`): protocol unimem-sim-env/1.

Transport and codec are openpi's (WebSocket binary frames, msgpack with numpy arrays as tagged maps;
see protocol.py). On connect the server sends {"protocol": "unimem-sim-env/1", "tasks": [...],
"fps": 10, "cameras": [...]}. Each request is a map with "cmd":
  reset {task, seed, camera_size?=128}  -> {obs, prompt, layout (JSON str), max_steps, step: 0}
  step  {action: float32 (7,)}          -> {obs, step, events: [{event, frame, ...}]}
  score {}                              -> {success, metric, details (JSON str), events}
  close {}                              -> {} and the server closes the connection
obs = {"observation/image", "observation/wrist_image": uint8 (S,S,3), "observation/state": float32 (8,)},
the same keys (and image convention) as the policy request, so a runtime can forward them unchanged.
Any error is answered with a text frame carrying the message, then a close (as openpi servers do).
One env per connection; actions are clipped to [-1, 1] and executed as one 10 Hz step.
"""

from __future__ import annotations

import json

import numpy as np

from .envs import CAMERAS, TASKS, camera_frame, make_env, state8
from .harness import MAX_STEPS
from .scoring import score_env

PROTOCOL = "unimem-sim-env/1"


def _obs(o):
    return {
        "observation/image": camera_frame(o, CAMERAS[0]),
        "observation/wrist_image": camera_frame(o, CAMERAS[1]),
        "observation/state": state8(o),
    }


class EnvSession:
    def __init__(self):
        self.env = None
        self.key = None

    def close(self):
        if self.env is not None:
            self.env.close()
            self.env = None

    def __call__(self, req: dict) -> dict:
        cmd = req.get("cmd")
        if cmd == "reset":
            task = req.get("task")
            if task not in TASKS:
                raise ValueError(f"unknown task {task!r}; expected one of {sorted(TASKS)}")
            size = int(req.get("camera_size", 128))
            if self.key != (task, size):
                if self.env is not None:
                    self.env.close()
                self.env = make_env(task, seed=0, camera_size=size)
                self.key = (task, size)
            o = self.env.reset_seeded(int(req["seed"]))
            return {
                "obs": _obs(o),
                "prompt": self.env.language(),
                "layout": json.dumps(self.env.layout, sort_keys=True),
                "max_steps": MAX_STEPS[task],
                "step": 0,
            }
        if self.env is None:
            raise ValueError(f"command {cmd!r} before reset")
        if cmd == "step":
            a = np.asarray(req["action"], dtype=np.float64).reshape(-1)
            if a.shape != (7,) or not np.all(np.isfinite(a)):
                raise ValueError(f"action must be 7 finite floats, got shape {a.shape}")
            o, _, _, _ = self.env.step(np.clip(a, -1, 1))
            return {"obs": _obs(o), "step": int(self.env.timestep), "events": self.env.progress.events}
        if cmd == "score":
            sc = score_env(self.env)
            return {
                "success": bool(sc.success),
                "metric": float(sc.metric),
                "details": json.dumps(sc.details, sort_keys=True),
                "events": self.env.progress.events,
            }
        if cmd == "close":
            return {}
        raise ValueError(f"unknown cmd {cmd!r}; expected reset, step, score or close")


def serve_env(host: str = "127.0.0.1", port: int = 8100):
    from .protocol import serve

    meta = {"protocol": PROTOCOL, "tasks": sorted(TASKS), "fps": 10, "cameras": list(CAMERAS)}
    # The env client is one local process that blocks in its own policy step between calls; a
    # keepalive would only add a way to drop it (the Rust client answers pings anyway).
    return serve(EnvSession, host, port, meta, ping_interval=None)
