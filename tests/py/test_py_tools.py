#!/usr/bin/env python3
"""Tests of the Python tools: LeRobotWriter (unimem import, the Rust writer) vs the lerobot-written fixtures, check_lerobot.py on good and
broken datasets, the data-samples' events and determinism, the stats baseline.

    tests/py/.venv/bin/python tests/py/test_py_tools.py [-k substring]

Prints one line per test and a final "N passed, M failed" line; exit 1 on any failure.
The fixtures are tests/fixtures/lerobot (or $UNIMEM_FIXTURES/lerobot).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc  # noqa: F401  (pa.compute)
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sim"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from unimem_sim.frame_pattern import draw_unimem_bits  # noqa: E402
from unimem_sim.lerobot_writer import LeRobotWriter, LeRobotWriterError  # noqa: E402
import reference_rules as rr  # noqa: E402

PY = sys.executable
CHECK = REPO / "tests" / "py" / "check_lerobot.py"


def fixtures_dir() -> Path:
    root = Path(os.environ["UNIMEM_FIXTURES"]) if os.environ.get("UNIMEM_FIXTURES") else REPO / "tests" / "fixtures"
    c = root / "lerobot"
    if not (c / "v21_xarm" / "meta" / "info.json").is_file():
        raise RuntimeError(f"lerobot fixtures not found at {c}")
    return c


FX = None
TMP = Path(tempfile.mkdtemp(prefix="unimem_pytest_"))


def check(path, *extra) -> tuple[int, str]:
    p = subprocess.run([PY, str(CHECK), str(path), *extra], capture_output=True, text=True)
    return p.returncode, p.stdout + p.stderr


# ------------------------------------------------------------------ fixture re-creation
def fixture_frame(h, w, frame_index, episode_index, cam):
    """The fixtures' frame pattern, written here from their README's description."""
    img = np.zeros((h, w, 3), np.uint8)
    cw = w // 8
    for c in range(8):
        if (frame_index >> (7 - c)) & 1:
            img[0:16, c * cw:(c + 1) * cw] = 255
        if (episode_index >> (7 - c)) & 1:
            img[16:32, c * cw:(c + 1) * cw] = 255
    cols = w // 16
    r, c = divmod(frame_index % (2 * cols), cols)
    img[32 + 16 * r:48 + 16 * r, 16 * c:16 * (c + 1)] = [(255, 255, 0), (0, 255, 255)][cam]
    return img


def remake_v21(root):
    H, W = 64, 80
    task = "tap a cup, scoop beans into it, place the spoon back"
    he = {0: [30], 1: [15, 30], 2: [50]}
    feats = {
        "observation.state": {"dtype": "float32", "shape": (6,), "names": ["x", "y", "z", "roll", "pitch", "yaw"]},
        "observation.gripper_position": {"dtype": "float32", "shape": (1,), "names": ["gripper_position"]},
        "action": {"dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]},
        "human_event": {"dtype": "float32", "shape": (1,), "names": None},
        "observation.images.exterior": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    }
    st = lambda e, f: [400.0 + 10 * e + 2 * f, -20.0 + 0.5 * f, 250.0 - f, 180.0 - 0.25 * f, 0.125 * f, -90.0 + 0.5 * f]
    gr = lambda f: min(f, 64) / 128.0
    w = LeRobotWriter(root, "v2.1", 20, "xarm6", feats)
    for e, n in enumerate([60, 45, 80]):
        nx = [min(f + 1, n - 1) for f in range(n)]
        w.add_episode(task, {
            "observation.state": np.array([st(e, f) for f in range(n)], np.float32),
            "observation.gripper_position": np.array([gr(f) for f in range(n)], np.float32),
            "action": np.array([st(e, g) + [gr(g)] for g in nx], np.float32),
            "human_event": np.array([1.0 if f in he[e] else 0.0 for f in range(n)], np.float32)},
            {"observation.images.exterior": np.stack([fixture_frame(H, W, f, e, 0) for f in range(n)]),
             "observation.images.wrist": np.stack([fixture_frame(H, W, f, e, 1) for f in range(n)])})
    return w.finalize()


def remake_v30(root, mode, codec="libsvtav1"):
    H = W = 64
    ta, tb = "pick up the box and put it back down", "pick up the box and put it back down three times"
    eps = [(50, ta), (40, tb), (70, ta)] if mode == "video" else [(20, ta)]
    feats = {
        "observation.state": {"dtype": "float32", "shape": (8,), "names": [
            "eef_pos_x", "eef_pos_y", "eef_pos_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
            "gripper_qpos_0", "gripper_qpos_1"]},
        "action": {"dtype": "float32", "shape": (7,), "names": ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]},
        "observation.images.agentview": {"dtype": mode, "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.images.eye_in_hand": {"dtype": mode, "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    }
    w = LeRobotWriter(root, "v3.0", 10, "panda", feats, video_codec=codec)
    for e, (n, t) in enumerate(eps):
        q = lambda f: 0.03125 - f / 4096.0
        w.add_episode(t, {
            "observation.state": np.array([[0.5 - f / 256.0, e / 8.0, 1.0 + f / 512.0, 3.0, -0.5, f / 1024.0, q(f), -q(f)]
                                           for f in range(n)], np.float32),
            "action": np.array([[-1 / 256.0, 0.0, 1 / 512.0, 0.0, 0.0, 1 / 1024.0, -1.0 if f < n // 2 else 1.0]
                                for f in range(n)], np.float32)},
            {"observation.images.agentview": np.stack([fixture_frame(H, W, f, e, 0) for f in range(n)]),
             "observation.images.eye_in_hand": np.stack([fixture_frame(H, W, f, e, 1) for f in range(n)])})
    return w.finalize()


def same_json(a, b, path="", rel=0.0):
    """Structural equality; floats equal within `rel` relative (0 = exact)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{path}: keys {sorted(a)} vs {sorted(b)}"
        for k in a:
            same_json(a[k], b[k], f"{path}/{k}", rel)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{path}: {a} vs {b}"
        for i, (x, y) in enumerate(zip(a, b)):
            same_json(x, y, f"{path}[{i}]", rel)
    elif isinstance(a, float) or isinstance(b, float):
        assert abs(a - b) <= rel * max(abs(a), abs(b)), f"{path}: {a!r} vs {b!r}"
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def _drop(v, drop):
    """Nested dicts (and lists of them) without the keys `drop` selects."""
    if isinstance(v, dict):
        return {k: _drop(x, drop) for k, x in v.items() if not drop(k)}
    if isinstance(v, list) and v and isinstance(v[0], dict):
        return [_drop(x, drop) for x in v]
    return v


def _is_q(k):
    return k[:1] == "q" and k[1:].isdigit()


def _same_stats(a, b, path, rel):
    same_json(_drop(a, lambda k: _is_q(k) or k == "std"), _drop(b, lambda k: _is_q(k) or k == "std"), path, rel)
    # lerobot's float32 E[x^2] - E[x]^2 makes its std the least exact value: 1e-3 relative
    other = lambda k: _is_q(k) or k in ("min", "max", "mean", "count")  # noqa: E731
    same_json(_drop(a, other), _drop(b, other), path + " std", max(rel, 1e-3))


def compare_with_fixture(fx: Path, mine: Path, stats_rel=1e-6):
    """Layout, types, metadata and values as lerobot writes them. Stats: same keys and shapes, min/max/
    mean/std/count within `stats_rel` (unimem sums in float64; lerobot partly in float32); quantiles are
    exact in unimem (lerobot: 5000-bin histogram), so only their presence and shape are compared."""
    for rel in ["meta/info.json", "meta/episodes.jsonl", "meta/tasks.jsonl"]:
        if (fx / rel).exists():
            assert (fx / rel).read_bytes() == (mine / rel).read_bytes(), f"{rel} differs from lerobot's"
    for rel in ["meta/episodes_stats.jsonl", "meta/stats.json"]:
        assert (fx / rel).exists() == (mine / rel).exists(), rel
    if (fx / "meta/episodes_stats.jsonl").exists():
        la = [json.loads(x) for x in (fx / "meta/episodes_stats.jsonl").read_text().splitlines()]
        lb = [json.loads(x) for x in (mine / "meta/episodes_stats.jsonl").read_text().splitlines()]
        _same_stats(la, lb, "episodes_stats.jsonl", stats_rel)
    if (fx / "meta/stats.json").exists():
        a, b = json.loads((fx / "meta/stats.json").read_text()), json.loads((mine / "meta/stats.json").read_text())
        assert {k: sorted(v) for k, v in a.items()} == {k: sorted(v) for k, v in b.items()}, "stats.json keys"
        _same_stats(a, b, "stats.json", stats_rel)
    for p in sorted(fx.rglob("*.parquet")):
        rel = p.relative_to(fx)
        a, b = pq.ParquetFile(p), pq.ParquetFile(mine / rel)
        assert a.schema_arrow.equals(b.schema_arrow, check_metadata=False), f"{rel}: schema differs"
        rga = [a.metadata.row_group(i).num_rows for i in range(a.num_row_groups)]
        rgb = [b.metadata.row_group(i).num_rows for i in range(b.num_row_groups)]
        assert rga == rgb, f"{rel}: row groups {rga} vs {rgb}"
        for key in (b"huggingface", b"pandas"):
            ma, mb = (a.schema_arrow.metadata or {}).get(key), (b.schema_arrow.metadata or {}).get(key)
            assert (ma is None) == (mb is None), f"{rel}: {key} metadata presence differs"
            if ma is not None:
                ja, jb = json.loads(ma), json.loads(mb)
                for j in (ja, jb):
                    j.pop("fingerprint", None)
                    j.pop("creator", None)
                assert ja == jb, f"{rel}: {key} metadata differs: {ja} vs {jb}"
        ta, tb = a.read(), b.read()
        for c in ta.column_names:
            if c.startswith("observation.images."):
                assert [x["path"] for x in ta[c].to_pylist()] == [x["path"] for x in tb[c].to_pylist()], f"{rel}: {c} paths"
                continue
            if c.startswith("stats/"):
                assert ta[c].type == tb[c].type, f"{rel}: {c} type {ta[c].type} vs {tb[c].type}"
                stat = c.rsplit("/", 1)[1]
                if stat[:1] != "q":
                    same_json(ta[c].to_pylist(), tb[c].to_pylist(), f"{rel}:{c}", max(stats_rel, 1e-3) if stat == "std" else stats_rel)
            else:
                assert ta[c].to_pylist() == tb[c].to_pylist(), f"{rel}: column {c} differs"


def test_bench_report_speedups_goals_and_regressions():
    """benchmarks/report.py: speedup = median peer / median ours, goals, skipped/failed entries,
    and a regression only when the speedup fell > 10 % and its whole range moved below the old one."""
    res = TMP / "bench_results"
    res.mkdir()
    rows = [{"metric": "fast", "ours": "u", "peer": "p", "ours_s": [1.0, 2.0, 1.0], "peer_s": [10.0, 12.0, 11.0],
             "goal_speedup": 5.0},
            {"metric": "slow", "ours": "u", "peer": "p", "ours_s": [2.0, 2.0, 2.0], "peer_s": [1.0, 1.0, 1.0],
             "goal_speedup": 0.667},
            {"metric": "info", "ours": "u", "peer": "p", "ours_s": [1.0], "peer_s": [1.0], "goal_speedup": None}]
    (res / "a.json").write_text(json.dumps({"name": "a", "title": "A", "runs": 3, "rows": rows}))
    (res / "b.json").write_text(json.dumps({"name": "b", "skipped": "no checkout"}))
    prev = TMP / "bench_prev.json"
    prev.write_text(json.dumps({"benchmarks": [{"name": "a", "rows": [
        {"metric": "fast", "speedup": 11.5}, {"metric": "slow", "speedup": 2.0}, {"metric": "info", "speedup": 1.05}]}]}))
    out_json, out_md = TMP / "bench.json", TMP / "bench.md"
    p = subprocess.run([PY, str(REPO / "benchmarks" / "report.py"), str(res), "--json", str(out_json), "--md", str(out_md),
                        "--previous", str(prev)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    doc = json.loads(out_json.read_text())
    a = {r["metric"]: r for r in doc["benchmarks"][0]["rows"]}
    assert a["fast"]["speedup"] == 11.0 and a["fast"]["goal_met"] is True
    assert not a["fast"]["regressed"], "11.0 vs 11.5 is within 10 %"
    assert a["slow"]["speedup"] == 0.5 and a["slow"]["goal_met"] is False
    assert a["slow"]["regressed"], "0.5 vs 2.0, whole range below"
    assert a["info"]["goal_met"] is None and not a["info"]["regressed"]
    assert doc["regressed"] == ["a: slow: 2.00× → 0.50×"]
    md = out_md.read_text()
    assert "Goals met: 1 of 2" in md and "skipped: no checkout" in md and "⚠ regressed" in md
    # a malformed row is an error naming the file and row, and writes nothing
    (res / "c.json").write_text(json.dumps({"name": "c", "rows": [{"metric": "m", "ours_s": [], "peer_s": [1.0]}]}))
    out_json.unlink()
    p = subprocess.run([PY, str(REPO / "benchmarks" / "report.py"), str(res), "--json", str(out_json), "--md", str(out_md)],
                       capture_output=True, text=True)
    assert p.returncode != 0 and "c.json: rows[0] (m)" in p.stderr, p.stderr
    assert not out_json.exists()


def test_writer_v21_matches_lerobot_fixture():
    mine = remake_v21(TMP / "v21")
    compare_with_fixture(FX / "v21_xarm", mine)
    rc, out = check(mine, "--pattern", "fixture")
    assert rc == 0 and "370 video frames checked (pattern: fixture)" in out, out


def test_writer_v30_video_matches_lerobot_fixture():
    mine = remake_v30(TMP / "v30v", "video")
    # lerobot >= 0.4 computes E[x^2] - E[x]^2 in float32 (cameras: ~1e-5 relative off the exact std)
    compare_with_fixture(FX / "v30_panda", mine, stats_rel=1e-4)
    rc, out = check(mine, "--pattern", "fixture")
    assert rc == 0 and "320 video frames checked (pattern: fixture)" in out, out


def test_writer_v30_images_matches_lerobot_fixture():
    mine = remake_v30(TMP / "v30i", "image")
    compare_with_fixture(FX / "v30_images", mine, stats_rel=1e-4)
    rc, out = check(mine, "--pattern", "fixture")
    assert rc == 0, out


def test_writer_h264_and_image_variants():
    mine = remake_v30(TMP / "v30h264", "video", codec="libx264")
    rc, out = check(mine, "--pattern", "fixture")
    assert rc == 0 and "320 video frames" in out, out
    info = json.loads((mine / "meta/info.json").read_text())
    assert info["features"]["observation.images.agentview"]["info"]["video.codec"] == "h264"
    feats = {"s": {"dtype": "float32", "shape": [2], "names": None},
             "cam": {"dtype": "video", "shape": [48, 64, 3], "names": None}}
    for ver in ("v2.1", "v3.0"):
        w = LeRobotWriter(TMP / f"img_{ver}", ver, 15, None, feats, use_videos=False)
        for e in range(2):
            n = 5 + e
            imgs = np.zeros((n, 48, 64, 3), np.uint8)
            for f in range(n):
                draw_unimem_bits(imgs[f], f, e, 0)
            w.add_episode("t", {"s": np.ones((n, 2))}, {"cam": imgs})
        root = w.finalize()
        info = json.loads((root / "meta/info.json").read_text())
        assert info["features"]["cam"]["dtype"] == "image" and info["video_path"] is None
        t = pq.read_table(next((root / "data").rglob("*.parquet")))
        sep = "_" if ver == "v2.1" else "-"
        assert t["cam"][0].as_py()["path"] == f"frame{sep}000000.png"
        rc, out = check(root, "--pattern", "unimem")
        assert rc == 0, out


def test_writer_string_and_int_columns():
    feats = {"s": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
             "labels": {"dtype": "int64", "shape": [1], "names": None},
             "phase_history": {"dtype": "string", "shape": [1], "names": None}}
    for ver in ("v2.1", "v3.0"):
        w = LeRobotWriter(TMP / f"str_{ver}", ver, 10, None, feats)
        for e in range(2):
            n = 4
            w.add_episode("t", {"s": np.zeros((n, 2)), "labels": np.array([-1, 0, 0, -1]),
                                "phase_history": np.array(["History: none"] * 2 + ["History: grabbed box"] * 2)})
        root = w.finalize()
        t = pq.read_table(next((root / "data").rglob("*.parquet")))
        assert t.schema.field("labels").type == pa.int64() and t.schema.field("phase_history").type == pa.string()
        assert t["phase_history"].to_pylist()[-1] == "History: grabbed box"
        hf = json.loads(t.schema.metadata[b"huggingface"])["info"]["features"]
        assert hf["phase_history"] == {"dtype": "string", "_type": "Value"}
        rc, out = check(root, "--expect-columns", "labels,phase_history")
        assert rc == 0, out


def test_writer_rotates_v30_files():
    feats = {"s": {"dtype": "float32", "shape": [3], "names": None},
             "cam": {"dtype": "video", "shape": [64, 64, 3], "names": None}}
    rng = np.random.default_rng(1)
    w = LeRobotWriter(TMP / "rot", "v3.0", 10, None, feats, data_files_size_in_mb=0.001, video_files_size_in_mb=0)
    for e in range(4):
        n = 12 + e
        imgs = np.zeros((n, 64, 64, 3), np.uint8)
        for f in range(n):
            draw_unimem_bits(imgs[f], f, e, 0)
        w.add_episode("t", {"s": rng.normal(size=(n, 3))}, {"cam": imgs})
    root = w.finalize()
    assert len(list((root / "data").rglob("*.parquet"))) >= 2
    assert len(list((root / "videos").rglob("*.mp4"))) == 4
    ep = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert ep["videos/cam/from_timestamp"] == [0.0] * 4 and ep["videos/cam/file_index"] == [0, 1, 2, 3]
    rc, out = check(root, "--pattern", "unimem")
    assert rc == 0 and "54 video frames" in out, out


def test_writer_refuses_bad_input_and_leaves_nothing():
    feats = {"s": {"dtype": "float32", "shape": [2], "names": None}}
    root = TMP / "refuse"
    before = set(TMP.iterdir())
    for cols, why in (({"s": np.array([[1.0, np.nan]])}, "NaN"), ({"s": np.ones((3, 3))}, "shape"),
                      ({}, "missing"), ({"s": np.ones((2, 2)), "x": np.ones(2)}, "undeclared")):
        try:
            with LeRobotWriter(root, "v3.0", 10, None, feats) as w:
                w.add_episode("t", cols)
                w.finalize()
        except LeRobotWriterError as e:
            assert why in str(e) and "episode 0" in str(e), e
        else:
            raise AssertionError(f"{why}: accepted")
    assert set(TMP.iterdir()) == before, "temp folders left behind"
    root.mkdir()
    try:
        LeRobotWriter(root, "v2.1", 10, None, feats)
    except LeRobotWriterError as e:
        assert "already exists" in str(e)
    else:
        raise AssertionError("existing root accepted")
    tiny = {"c": {"dtype": "video", "shape": [40, 64, 3], "names": None}}
    for bad in (dict(version="v2.0"), dict(video_codec="mpeg4"), dict(fps=0), dict(features=tiny)):
        kw = dict(root=TMP / "x", version="v3.0", fps=10, robot_type=None, features=feats)
        kw.update(bad)
        try:
            LeRobotWriter(**kw)
        except LeRobotWriterError:
            pass
        else:
            raise AssertionError(f"{bad} accepted")


# ------------------------------------------------------------------ checker on good and broken data
def test_checker_accepts_fixtures_and_samples():
    for d, pat in ((FX / "v21_xarm", "fixture"), (FX / "v30_panda", "fixture"), (FX / "v30_images", None),
                   (REPO / "data-samples/xarm_tapscooppour_v21", "unimem"), (REPO / "data-samples/panda_sim_v30", "unimem")):
        rc, out = check(d)
        assert rc == 0, out
        if pat:
            assert f"(pattern: {pat})" in out, out


def _copy(src, name):
    dst = TMP / name
    shutil.copytree(src, dst)
    return dst


def _rewrite_parquet(path: Path, fn):
    t = pq.read_table(path)
    md = t.schema.metadata
    t = fn(t)
    if md is not None and t.schema.metadata is None:
        t = t.replace_schema_metadata(md)
    pq.write_table(t, path)


def test_checker_rejects_broken_datasets():
    v21, v30 = FX / "v21_xarm", FX / "v30_panda"
    cases = []

    d = _copy(v21, "b_noinfo"); (d / "meta/info.json").unlink()
    cases.append((d, ["info.json", "missing"]))

    d = _copy(v30, "b_version"); i = json.loads((d / "meta/info.json").read_text()); i["codebase_version"] = "v9.9"
    (d / "meta/info.json").write_text(json.dumps(i)); cases.append((d, ["unknown codebase_version", "v9.9"]))

    d = _copy(v21, "b_trunc_pq"); p = d / "data/chunk-000/episode_000001.parquet"; p.write_bytes(p.read_bytes()[:300])
    cases.append((d, ["episode_000001.parquet", "unreadable"]))

    d = _copy(v21, "b_trunc_mp4"); p = d / "videos/chunk-000/observation.images.wrist/episode_000002.mp4"
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])
    cases.append((d, ["episode_000002.mp4"]))

    d = _copy(v21, "b_missing_mp4"); (d / "videos/chunk-000/observation.images.wrist/episode_000001.mp4").unlink()
    cases.append((d, ["episode_000001.mp4", "missing video", "episodes [1]"]))

    d = _copy(v21, "b_absent_feature")
    for p in (d / "data/chunk-000").glob("*.parquet"):
        _rewrite_parquet(p, lambda t: t.drop(["human_event"]))
    cases.append((d, ["declared features missing from the data", "human_event"]))

    d = _copy(v21, "b_undeclared")
    i = json.loads((d / "meta/info.json").read_text()); del i["features"]["human_event"]
    (d / "meta/info.json").write_text(json.dumps(i)); cases.append((d, ["not declared in info.json", "human_event"]))

    d = _copy(v21, "b_length")
    lines = (d / "meta/episodes.jsonl").read_text().splitlines()
    e1 = json.loads(lines[1]); e1["length"] = 44; lines[1] = json.dumps(e1)
    (d / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    cases.append((d, ["episode 1", "45 rows, metadata length 44"]))

    d = _copy(v30, "b_length30")
    p = d / "meta/episodes/chunk-000/file-000.parquet"
    _rewrite_parquet(p, lambda t: t.set_column(t.schema.get_field_index("length"), "length", pa.array([50, 41, 70], pa.int64())))
    cases.append((d, ["episode 1"]))

    d = _copy(v21, "b_nan")
    def add_nan(t):
        s = t["observation.state"].to_pylist(); s[7][2] = float("nan")
        return t.set_column(0, "observation.state", pa.array(s, t.schema.field("observation.state").type))
    _rewrite_parquet(d / "data/chunk-000/episode_000000.parquet", add_nan)
    cases.append((d, ["episode 0", "observation.state", "NaN", "frame 7"]))

    d = _copy(v21, "b_swapped_video")
    a = d / "videos/chunk-000/observation.images.exterior/episode_000000.mp4"
    b = d / "videos/chunk-000/observation.images.exterior/episode_000002.mp4"
    tmp = a.read_bytes(); a.write_bytes(b.read_bytes()); b.write_bytes(tmp)
    cases.append((d, ["frame pattern", "episode 0"]))

    d = _copy(v30, "b_from_ts")  # a reader ignoring from_timestamp shows episode 0's frames: catch it
    p = d / "meta/episodes/chunk-000/file-000.parquet"
    for k in ("observation.images.agentview",):
        def zero_from(t, k=k):
            i = t.schema.get_field_index(f"videos/{k}/from_timestamp")
            j = t.schema.get_field_index(f"videos/{k}/to_timestamp")
            t = t.set_column(i, f"videos/{k}/from_timestamp", pa.array([0.0, 0.0, 0.0]))
            return t.set_column(j, f"videos/{k}/to_timestamp", pa.array([5.0, 4.0, 7.0]))
        _rewrite_parquet(p, zero_from)
    cases.append((d, ["frame pattern", "episode 1"]))

    d = _copy(v30, "b_tasks_pandas")
    t = pq.read_table(d / "meta/tasks.parquet").replace_schema_metadata(None)
    pq.write_table(t, d / "meta/tasks.parquet"); cases.append((d, ["tasks.parquet", "pandas"]))

    d = _copy(v21, "b_list_spelling")
    for p in (d / "data/chunk-000").glob("*.parquet"):
        def relabel(t):
            md = dict(t.schema.metadata)
            md[b"huggingface"] = md[b"huggingface"].replace(b'"Sequence"', b'"List"')
            return t.replace_schema_metadata(md)
        _rewrite_parquet(p, relabel)
    cases.append((d, ["'List'", "Sequence"]))

    d = _copy(v21, "b_index")
    def shift(t):
        i = t.schema.get_field_index("index")
        return t.set_column(i, "index", pa.array((t["index"].to_numpy() + 1).tolist(), pa.int64()))
    _rewrite_parquet(d / "data/chunk-000/episode_000001.parquet", shift)
    cases.append((d, ["episode_000001.parquet", "index 61 != row position 60"]))

    d = _copy(v30, "b_no_stats"); (d / "meta/stats.json").unlink()
    cases.append((d, ["stats.json", "missing"]))

    for d, needles in cases:
        rc, out = check(d)
        assert rc == 1, f"{d.name}: accepted (rc {rc}): {out}"
        for n in needles:
            assert n in out, f"{d.name}: message lacks {n!r}: {out}"


def test_checker_expect_columns():
    rc, out = check(FX / "v21_xarm", "--expect-columns", "human_event,action")
    assert rc == 0, out
    rc, out = check(FX / "v21_xarm", "--expect-columns", "labels")
    assert rc == 1 and "'labels'" in out, out


# ------------------------------------------------------------------ data-samples
def _episodes(root: Path):
    for p in sorted((root / "data").rglob("*.parquet")):
        t = pq.read_table(p)
        epi = t["episode_index"].to_numpy()
        for e in np.unique(epi):
            yield int(e), t.filter(pa.compute.equal(t["episode_index"], e))


def test_samples_events_detectable_by_reference_rules():
    worst = {}
    for name, fn in (("xarm_tapscooppour_v21", "x"), ("panda_sim_v30", "p")):
        root = REPO / "data-samples" / name
        truth = json.loads((root / "true_events.json").read_text())
        n_eps = 0
        for e, t in _episodes(root):
            n_eps += 1
            if fn == "x":
                st = np.array(t["observation.state"].to_pylist(), np.float64)
                got = rr.xarm10(st, t["observation.gripper_position"].to_numpy().astype(np.float64),
                                t["observation.human_event"].to_numpy())
            else:
                got = rr.kitchen1(np.array(t["action"].to_pylist(), np.float64))
            want = {x["event"]: x["frame"] for x in truth["episodes"][str(e)]}
            assert list(want) == list(got), (want, got)
            for k, v in want.items():
                assert got[k] is not None, f"{name} episode {e}: {k} not detected"
                worst[k] = max(worst.get(k, 0), abs(got[k] - v))
        assert n_eps == len(truth["episodes"]) >= 6
    assert max(worst.values()) <= 2, worst
    # tap markers: one episode carries two
    root = REPO / "data-samples/xarm_tapscooppour_v21"
    counts = [int((t["observation.human_event"].to_numpy() == 1.0).sum()) for _, t in _episodes(root)]
    assert counts.count(2) == 1 and counts.count(1) == len(counts) - 1, counts


def test_samples_size_and_layout():
    for name, ver, fps in (("xarm_tapscooppour_v21", "v2.1", 20), ("panda_sim_v30", "v3.0", 10)):
        root = REPO / "data-samples" / name
        size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
        assert size < 5_000_000, f"{name}: {size} bytes"
        info = json.loads((root / "meta/info.json").read_text())
        assert info["codebase_version"] == ver and info["fps"] == fps
        assert len([k for k, f in info["features"].items() if f["dtype"] == "video"]) == 2
        assert 6 <= info["total_episodes"] <= 8


def test_generator_is_deterministic_and_matches_samples():
    outs = []
    for k in range(2):
        d = TMP / f"gen{k}"
        subprocess.run([PY, str(REPO / "tools/gen_samples.py"), "--only", "panda", "--out", str(d), "--episodes", "8"],
                       check=True, capture_output=True)
        outs.append(d / "panda_sim_v30")
    files = sorted(p.relative_to(outs[0]) for p in outs[0].rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(outs[1]) for p in outs[1].rglob("*") if p.is_file())
    for f in files:
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes(), f"{f} differs between runs"
        # the committed sample was made by the same generator and seed
        assert (outs[0] / f).read_bytes() == (REPO / "data-samples/panda_sim_v30" / f).read_bytes(), f"{f} != data-samples"


def test_generator_benchmark_mode():
    d = TMP / "bench"
    subprocess.run([PY, str(REPO / "tools/gen_samples.py"), "--only", "xarm", "--out", str(d), "--name", "b",
                    "--episodes", "3", "--frames", "1200", "--no-video", "--version", "v3.0"], check=True, capture_output=True)
    root = d / "b"
    info = json.loads((root / "meta/info.json").read_text())
    assert info["total_episodes"] == 3 and info["video_path"] is None
    assert 3 * 1100 <= info["total_frames"] <= 3 * 1300, info["total_frames"]
    rc, out = check(root)
    assert rc == 0, out


# ------------------------------------------------------------------ stats baseline
def test_stats_baseline_matches_lerobot_stats():
    out = TMP / "baseline.json"
    p = subprocess.run([PY, str(REPO / "benchmarks/stats_lerobot_baseline.py"), str(FX / "v30_panda"), "--quantile-agg",
                        "weighted", "--out", str(out), "--numpy-out", str(TMP / "np.json")], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "rows_per_s=" in p.stdout
    mine, fx = json.loads(out.read_text()), json.loads((FX / "v30_panda/meta/stats.json").read_text())
    assert sorted(mine) == ["action", "observation.state"]
    for k in mine:
        same_json({s: fx[k][s] for s in mine[k]}, mine[k], k, rel=1e-12)
    ex = json.loads((TMP / "np.json").read_text())
    st = np.array(pq.read_table(FX / "v30_panda/data/chunk-000/file-000.parquet")["observation.state"].to_pylist())
    assert np.allclose(ex["observation.state"]["mean"], st.mean(0), rtol=1e-12)
    assert np.allclose(ex["observation.state"]["q50"], np.quantile(st, 0.5, axis=0), rtol=1e-12)


def main(argv) -> int:
    global FX
    FX = fixtures_dir()
    sel = argv[argv.index("-k") + 1] if "-k" in argv else ""
    tests = [(n, f) for n, f in sorted(globals().items()) if n.startswith("test_") and callable(f) and sel in n]
    passed = failed = 0
    try:
        for n, f in tests:
            t0 = time.time()
            try:
                f()
                passed += 1
                print(f"PASS {n} ({time.time() - t0:.1f}s)")
            except Exception:
                failed += 1
                print(f"FAIL {n}\n{traceback.format_exc()}")
    finally:
        shutil.rmtree(TMP, ignore_errors=True)
    print(f"{passed} passed, {failed} failed")
    return 1 if failed or not tests else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
