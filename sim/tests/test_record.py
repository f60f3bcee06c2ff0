"""Recording through unimem's LeRobot writer: a real v3.0 dataset plus true_events.json."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from unimem_sim.record import record


@pytest.mark.parametrize("columns", ["lerobot"])
def test_record_updown_v30(tmp_path, columns):
    out = tmp_path / "ds"
    info = record("UpDown", 1, str(out), seed=2, camera_size=32, layout=columns, video_codec="libx264",
                  log=lambda *_: None)
    assert info["episodes"] == 1 and info["failures"] == 0
    meta = json.loads((out / "meta/info.json").read_text())
    assert meta["codebase_version"] == "v3.0" and meta["fps"] == 10 and meta["robot_type"] == "panda"
    assert meta["total_episodes"] == 1 and meta["total_frames"] == info["frames"]
    for key in ("observation.images.image", "observation.images.wrist_image"):
        assert meta["features"][key]["dtype"] == "video"
        assert (out / f"videos/{key}/chunk-000/file-000.mp4").stat().st_size > 0
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert table.num_rows == info["frames"]
    state = np.array(table.column("observation.state").to_pylist(), dtype=np.float32)
    action = np.array(table.column("action").to_pylist(), dtype=np.float32)
    assert state.shape == (info["frames"], 8) and action.shape == (info["frames"], 7)
    truth = json.loads((out / "true_events.json").read_text())
    assert truth["task"] == "UpDown" and list(truth["episodes"]) == ["0"]
    evs = truth["episodes"]["0"]
    assert [e["event"] for e in evs] == ["grabbed box", "retracted", "placed box"]
    grip = action[:, 6]
    grab = evs[0]["frame"]
    assert grip[grab - 1] < 0 < grip[grab], "the recorded action column shows the close at the true frame"
    place = evs[2]["frame"]
    assert grip[place - 1] > 0 > grip[place]
    sims = [json.loads(line) for line in (out / "sim_episodes.jsonl").read_text().splitlines()]
    assert sims[0]["score"]["success"] and sims[0]["length"] == info["frames"]


def test_score_cli_reads_a_recorded_dataset(tmp_path, capsys):
    from unimem_sim.__main__ import main

    out = tmp_path / "ds"
    record("OccludedTap", 1, str(out), seed=1, camera_size=32, video_codec="libx264", log=lambda *_: None)
    assert main(["score", str(out)]) == 0
    assert "| OccludedTap | 100 (n=1) |" in capsys.readouterr().out


def test_record_images_stores_png_frames(tmp_path):
    """`record --images`: the cameras are PNG images inside the data parquet, no mp4 at all."""
    from unimem_sim.__main__ import main

    out = tmp_path / "ds"
    assert main(["record", "--task", "UpDown", "--episodes", "1", "--seed", "2", "--camera-size", "32",
                 "--images", "--out", str(out)]) == 0
    meta = json.loads((out / "meta/info.json").read_text())
    for key in ("observation.images.image", "observation.images.wrist_image"):
        assert meta["features"][key]["dtype"] == "image"
    assert not (out / "videos").exists()
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    png = table.column("observation.images.image")[0].as_py()["bytes"]
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
