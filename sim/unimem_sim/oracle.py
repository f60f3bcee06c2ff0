"""A scripted oracle policy behind the openpi protocol, for testing the harness and the runtime.

It reads the privileged `oracle/*` keys the harness sends with --oracle-info and runs the same
scripted demonstrator as the data generator, one action per query (closed loop on the sent state).
It also returns `event_id`: a one-hot over the 12 event classes when its plan passes an event, the
null class otherwise. With forget=True it is the "ignores memory" baseline: the tap target (plate or
bin) is drawn at random instead of remembered.
"""

from __future__ import annotations

import json

import numpy as np
import robosuite.utils.transform_utils as T

from .envs import EVENT_IDS
from .expert import ScriptedDemo
from .harness import NULL_CLASS


class OraclePolicy:
    def __init__(self, forget: bool = False, seed: int = 0):
        self.forget = forget
        self.seed = seed
        self.episode = None
        self.demo = None

    def __call__(self, obs: dict) -> dict:
        try:
            task = obs["oracle/task"]
            episode = int(obs["oracle/episode"])
            layout = json.loads(obs["oracle/layout"])
            box = np.asarray(obs["oracle/box_start"], dtype=float)
        except KeyError as e:
            raise ValueError(f"oracle policy needs the harness's --oracle-info keys; missing {e}") from None
        if self.demo is None or episode != self.episode or int(obs.get("oracle/step", 1)) == 0:
            rng = np.random.default_rng([self.seed, episode, 11])
            self.demo = ScriptedDemo(task, layout, box, rng, forget=self.forget)
            self.episode = episode
        state = np.asarray(obs["observation/state"], dtype=float)
        fake_obs = {"robot0_eef_pos": state[:3], "robot0_eef_quat": T.axisangle2quat(state[3:6])}
        action, event = self.demo.act(fake_obs)
        probs = np.zeros(NULL_CLASS + 1, dtype=np.float32)
        probs[EVENT_IDS[event] if event is not None else NULL_CLASS] = 1.0
        return {"actions": action[None, :].astype(np.float32), "event_id": probs}


def serve_oracle(host: str = "127.0.0.1", port: int = 8000, forget: bool = False, seed: int = 0):
    from .protocol import serve

    meta = {"policy": "unimem_sim scripted oracle", "forget": forget}
    return serve(lambda: OraclePolicy(forget=forget, seed=seed), host, port, meta)
