"""UnimemWriter: raw episodes -> `unimem import` (streaming and batch), errors, nothing left behind."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from unimem_sim.unimem_writer import UnimemWriter, UnimemWriterError

FEATS = {
    "observation.state": {"dtype": "float32", "shape": [3], "names": ["a", "b", "c"]},
    "phase": {"dtype": "int64", "shape": [1], "names": None},
    "observation.images.front": {"dtype": "video", "shape": [32, 48, 3], "names": ["height", "width", "channels"]},
}


def episode(e, n):
    cols = {"observation.state": np.arange(3 * n, dtype=np.float32).reshape(n, 3) + e,
            "phase": np.arange(n) // 3}
    imgs = {"observation.images.front": np.full((n, 32, 48, 3), 40 * e + 10, np.uint8)}
    return cols, imgs


@pytest.mark.parametrize("stream", [True, False])
def test_writes_a_dataset(tmp_path, stream):
    root = tmp_path / "ds"
    w = UnimemWriter(root, "v3.0", 10, "panda", FEATS, video_codec="libx264", stream=stream)
    for e, n in enumerate([7, 5, 6]):
        assert w.add_episode(f"task {e % 2}", *episode(e, n)) == e
    w.add_extra_file("true_events.json", b'{"task": "t", "episodes": {}}\n')
    assert w.finalize() == root
    info = json.loads((root / "meta/info.json").read_text())
    assert info["total_episodes"] == 3 and info["total_frames"] == 18 and info["total_tasks"] == 2
    t = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert t["observation.state"].to_pylist()[7] == [0.0 + 1, 1.0 + 1, 2.0 + 1]
    assert t["phase"].to_pylist()[:7] == [0, 0, 0, 1, 1, 1, 2]
    assert (root / "videos/observation.images.front/chunk-000/file-000.mp4").stat().st_size > 0
    assert json.loads((root / "true_events.json").read_text())["task"] == "t"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"], "the raw folder is removed"


def test_bad_episode_fails_and_leaves_nothing(tmp_path):
    root = tmp_path / "ds"
    w = UnimemWriter(root, "v3.0", 10, None, FEATS, video_codec="libx264")
    cols, imgs = episode(0, 4)
    cols["observation.state"][2, 1] = np.nan  # only the Rust writer checks values
    w.add_episode("t", cols, imgs)
    with pytest.raises(UnimemWriterError, match=r"episode 0.*observation.state.*frame 2, dim 1"):
        w.add_episode("t", *episode(1, 4))
        w.finalize()
    w.abort()
    assert list(tmp_path.iterdir()) == []
    w = UnimemWriter(root, "v3.0", 10, None, FEATS, video_codec="libx264")
    with pytest.raises(UnimemWriterError, match="camera 'observation.images.front' must be uint8"):
        w.add_episode("t", episode(0, 4)[0], {"observation.images.front": np.zeros((4, 32, 32, 3), np.uint8)})
    w.abort()
    assert list(tmp_path.iterdir()) == []
    root.mkdir()
    with pytest.raises(UnimemWriterError, match="already exists"):
        UnimemWriter(root, "v3.0", 10, None, FEATS)


def test_bad_declarations_fail_at_construction(tmp_path):
    tiny = {"c": {"dtype": "video", "shape": [40, 64, 3], "names": None}}
    for kw, why in ((dict(version="v2.0"), "codebase_version"), (dict(video_codec="mpeg4"), "video codec"),
                    (dict(features=tiny), "libsvtav1 needs H, W >= 64")):
        args = dict(root=tmp_path / "x", version="v3.0", fps=10, robot_type=None, features=FEATS)
        args.update(kw)
        with pytest.raises(UnimemWriterError, match=why):
            UnimemWriter(**args)
    assert list(tmp_path.iterdir()) == []
