"""The rollout harness against a real openpi-protocol server (the scripted oracle) on loopback."""

import json
import threading

import numpy as np
import pytest
from websockets.sync.client import connect

from unimem_sim.harness import run_rollouts, table
from unimem_sim.oracle import serve_oracle
from unimem_sim.envserver import serve_env
from unimem_sim.protocol import packb, unpackb


def test_oracle_rollout_scores_full_marks_and_saves_video(oracle, tmp_path):
    rs = run_rollouts("UpDown", oracle, 1, seed=5, mode="text_keyframe", out=str(tmp_path), replan=10,
                      max_steps=170, num_frames=3, image_size=64, camera_size=64, oracle_info=True)
    r = rs[0]
    assert r.success and r.metric == 1.0, r.details
    # the oracle's event_id one-hots went through the client memory (threshold, de-dup)
    assert [e["event"] for e in r.detected] == ["grabbed box", "retracted", "placed box"]
    assert (tmp_path / "videos/UpDown/text_keyframe/episode_000.mp4").stat().st_size > 1000
    lines = (tmp_path / "rollouts_UpDown_text_keyframe.jsonl").read_text().splitlines()
    assert json.loads(lines[0])["success"] is True
    assert "| UpDown | 100 (n=1) |" in table(rs)


def test_policy_without_oracle_keys_is_an_error(oracle):
    with pytest.raises(RuntimeError, match="oracle-info"):
        run_rollouts("UpDown", oracle, 1, max_steps=3, image_size=32, camera_size=32, render=False)


def test_env_server_protocol(free_port):
    srv = serve_env("127.0.0.1", free_port)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        with connect(f"ws://127.0.0.1:{free_port}", compression=None, max_size=None) as ws:
            meta = unpackb(ws.recv())
            assert meta["protocol"] == "unimem-sim-env/1" and "PlateRecall" in meta["tasks"]
            ws.send(packb({"cmd": "reset", "task": "PlateRecall", "seed": 4, "camera_size": 32}))
            rep = unpackb(ws.recv())
            assert rep["obs"]["observation/image"].shape == (32, 32, 3)
            assert rep["obs"]["observation/state"].dtype == np.float32
            z0 = rep["obs"]["observation/state"][2]
            for _ in range(3):
                ws.send(packb({"cmd": "step", "action": np.array([0, 0, -0.5, 0, 0, 0, -1], np.float32)}))
                rep = unpackb(ws.recv())
            assert rep["step"] == 3 and rep["obs"]["observation/state"][2] < z0 - 0.01
            ws.send(packb({"cmd": "score"}))
            sc = unpackb(ws.recv())
            assert sc["success"] is False and json.loads(sc["details"])["reason"] == "no plate tapped"
            ws.send(packb({"cmd": "step", "action": np.zeros(3, np.float32)}))
            err = ws.recv()
            assert isinstance(err, str) and "7 finite floats" in err
    finally:
        srv.shutdown()
