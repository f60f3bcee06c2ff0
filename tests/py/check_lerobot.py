#!/usr/bin/env python3
"""Check a LeRobot dataset (v2.1 or v3.0) the way lerobot reads it, with pyarrow and PyAV only.

    python tests/py/check_lerobot.py DIR [--expect-columns a,b] [--pattern auto|fixture|unimem|none]
                                         [--video-rows all|N] [--tolerance-s 1e-4] [--quiet]

Exit 0 and a one-line "OK ..." summary when the dataset is consistent; exit 1 with one "ERROR: ..."
line per problem otherwise (exit 2 for bad usage). What is checked:

- meta/info.json: codebase_version v2.1/v3.0, fps, features (dtype, shape), totals, path templates;
- v2.1: tasks.jsonl, episodes.jsonl, episodes_stats.jsonl (one line per episode, stats per feature);
  v3.0: tasks.parquet (+ pandas index metadata), meta/episodes/*/*.parquet (dense, sorted, from/to
  indices, data and video file locations), stats.json;
- data parquet: the columns are exactly the declared non-video features, with lerobot's Arrow types
  (fixed-size or variable lists of the declared length, scalars for shape [1], struct<bytes,path> for
  images); the `huggingface` schema metadata, when present, names the same features and uses the
  spelling the version's loader accepts ("Sequence" for v2.1, "List"/"Sequence" for v3.0; v2.1 with
  image columns must have it); index == row position over the sorted files, per-episode frame_index
  0..n-1, timestamp == frame_index/fps, contiguous episode_index, valid task_index, finite floats;
- stats: every numeric and camera feature has min/max/mean/std/count of the right shapes (v3.0
  q01..q99 when present), and per-episode counts equal the episode length for numeric features;
- image columns: every PNG decodes to the declared H x W x 3;
- videos: every mp4 opens with PyAV; for each checked row the frame at the query time
  (v3.0: from_timestamp + timestamp) exists within tolerance_s, and when the frames carry a known
  pattern (tests/fixtures/lerobot's or unimem's data-samples'), the decoded frame_index /
  episode_index / camera match the row.
"""
from __future__ import annotations

import argparse
import glob
import io
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "sim"))
from unimem_sim import frame_pattern as fp  # noqa: E402

DEFAULT_KEYS = ["timestamp", "frame_index", "episode_index", "index", "task_index"]
BASE_STATS = ["min", "max", "mean", "std", "count"]
QSTATS = ["q01", "q10", "q50", "q90", "q99"]


class Checker:
    def __init__(self, root: Path, args):
        self.root = root
        self.args = args
        self.errors: list[str] = []
        self.warnings: list[str] = []
        self.notes: list[str] = []

    def err(self, msg: str):
        self.errors.append(msg)

    def warn(self, msg: str):
        self.warnings.append(msg)

    # ------------------------------------------------------------ entry
    def run(self) -> int:
        info_p = self.root / "meta" / "info.json"
        if not info_p.is_file():
            self.err(f"{info_p}: missing meta/info.json")
            return self.finish()
        try:
            self.info = json.loads(info_p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            self.err(f"{info_p}: not valid JSON ({e})")
            return self.finish()
        ver = self.info.get("codebase_version")
        if ver not in ("v2.1", "v3.0"):
            self.err(f"{info_p}: unknown codebase_version {ver!r} (this checker reads v2.1 and v3.0)")
            return self.finish()
        self.version = ver
        if not self.check_info(info_p):
            return self.finish()
        ok = self.load_meta_v21() if ver == "v2.1" else self.load_meta_v30()
        if ok:
            for stage in (self.check_data, self.check_stats, self.check_videos, self.check_expect_columns):
                try:
                    stage()
                except Exception as e:  # a malformed dataset must give a message, not a traceback
                    self.err(f"{self.root}: {stage.__name__} stopped on malformed data: {type(e).__name__}: {e}")
                    break
        return self.finish()

    def finish(self) -> int:
        if not self.args.quiet:
            for w in self.warnings:
                print(f"warning: {w}")
        for e in self.errors:
            print(f"ERROR: {e}")
        if self.errors:
            print(f"FAILED: {self.root}: {len(self.errors)} problem(s)")
            return 1
        print(f"OK {self.root}: " + "; ".join(self.notes))
        return 0

    # ------------------------------------------------------------ info.json
    def check_info(self, p) -> bool:
        info = self.info
        for k in ("fps", "features", "total_episodes", "total_frames", "data_path"):
            if k not in info:
                self.err(f"{p}: missing key {k!r}")
        if self.errors:
            return False
        if not isinstance(info["fps"], int) or info["fps"] <= 0:
            self.err(f"{p}: fps must be a positive int, got {info['fps']!r}")
            return False
        self.fps = info["fps"]
        self.features = info["features"]
        for k, ft in self.features.items():
            if "/" in k:
                self.err(f"{p}: feature name {k!r} contains '/'")
            if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
                self.err(f"{p}: feature {k!r} needs dtype and shape")
        for k in DEFAULT_KEYS:
            if k not in self.features:
                self.err(f"{p}: default feature {k!r} not declared")
        if self.errors:
            return False
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.image_keys = [k for k, f in self.features.items() if f["dtype"] == "image"]
        self.camera_keys = self.video_keys + self.image_keys
        self.data_cols = [k for k, f in self.features.items() if f["dtype"] != "video"]
        for k in self.camera_keys:
            sh = self.features[k]["shape"]
            if len(sh) != 3 or sh[2] != 3:
                self.err(f"{p}: camera {k!r} shape {sh} is not [H, W, 3]")
        if self.video_keys and not info.get("video_path"):
            self.err(f"{p}: video features {self.video_keys} but no video_path")
        self.chunks_size = info.get("chunks_size", 1000)
        self.notes.append(f"{self.version}, fps {self.fps}, {info['total_episodes']} episodes, "
                          f"{info['total_frames']} frames, cameras {len(self.camera_keys)}")
        return not self.errors

    # ------------------------------------------------------------ metadata
    def _jsonl(self, p: Path) -> list[dict] | None:
        if not p.is_file():
            self.err(f"{p}: missing")
            return None
        out = []
        for i, line in enumerate(p.read_text(encoding="utf-8").splitlines()):
            if not line.strip():
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                self.err(f"{p}: line {i + 1}: bad JSON ({e})")
        return out

    def load_meta_v21(self) -> bool:
        meta = self.root / "meta"
        tasks = self._jsonl(meta / "tasks.jsonl")
        eps = self._jsonl(meta / "episodes.jsonl")
        epst = self._jsonl(meta / "episodes_stats.jsonl")
        if tasks is None or eps is None or epst is None:
            return False
        tasks.sort(key=lambda t: t.get("task_index", -1))
        self.tasks = {t["task_index"]: t["task"] for t in tasks}
        if sorted(self.tasks) != list(range(len(self.tasks))):
            self.err(f"{meta / 'tasks.jsonl'}: task_index values {sorted(self.tasks)} are not 0..{len(self.tasks) - 1}")
        eps.sort(key=lambda e: e.get("episode_index", -1))
        self.episodes = []
        start = 0
        for i, e in enumerate(eps):
            if e.get("episode_index") != i:
                self.err(f"{meta / 'episodes.jsonl'}: episode_index {e.get('episode_index')} where {i} expected (not dense)")
                return False
            n = e.get("length")
            if not isinstance(n, int) or n < 1:
                self.err(f"{meta / 'episodes.jsonl'}: episode {i}: bad length {n!r}")
                return False
            for t in e.get("tasks", []):
                if t not in self.tasks.values():
                    self.err(f"{meta / 'episodes.jsonl'}: episode {i}: task {t!r} not in tasks.jsonl")
            chunk = i // self.chunks_size
            rec = {"episode_index": i, "length": n, "from": start, "to": start + n, "tasks": e.get("tasks", []),
                   "data_file": self.root / self.info["data_path"].format(episode_chunk=chunk, episode_index=i),
                   "videos": {}}
            for k in self.video_keys:
                rec["videos"][k] = (self.root / self.info["video_path"].format(episode_chunk=chunk, video_key=k, episode_index=i), 0.0)
            self.episodes.append(rec)
            start += n
        self.check_totals(start)
        self.ep_stats = {}
        for e in epst:
            self.ep_stats[e.get("episode_index")] = e.get("stats", {})
        if sorted(k for k in self.ep_stats if isinstance(k, int)) != list(range(len(self.episodes))):
            self.err(f"{meta / 'episodes_stats.jsonl'}: episodes {sorted(self.ep_stats, key=str)} != 0..{len(self.episodes) - 1}")
        self.global_stats = None
        return True

    def load_meta_v30(self) -> bool:
        meta = self.root / "meta"
        tp = meta / "tasks.parquet"
        if not tp.is_file():
            self.err(f"{tp}: missing")
            return False
        try:
            tt = pq.read_table(tp)
        except Exception as e:  # pyarrow raises several types for broken files
            self.err(f"{tp}: unreadable parquet ({e})")
            return False
        pm = (tt.schema.metadata or {}).get(b"pandas")
        if "task_index" not in tt.column_names or "task" not in tt.column_names:
            self.err(f"{tp}: needs columns task_index and task, has {tt.column_names}")
            return False
        if pm is None:
            self.err(f"{tp}: no pandas schema metadata (lerobot would read integer tasks instead of strings)")
        elif json.loads(pm).get("index_columns") != ["task"]:
            self.err(f"{tp}: pandas index_columns {json.loads(pm).get('index_columns')} != ['task']")
        ti = tt["task_index"].to_pylist()
        if ti != list(range(len(ti))):
            self.err(f"{tp}: task_index {ti} is not dense and sorted")
        self.tasks = dict(zip(ti, tt["task"].to_pylist()))
        files = sorted(glob.glob(str(meta / "episodes" / "*" / "*.parquet")))
        if not files:
            self.err(f"{meta / 'episodes'}: no episode metadata parquet")
            return False
        tabs = []
        for f in files:
            try:
                tabs.append(pq.read_table(f))
            except Exception as e:
                self.err(f"{f}: unreadable parquet ({e})")
                return False
        ep = pa.concat_tables(tabs, promote_options="default").to_pydict()
        need = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index"]
        for k in self.video_keys:
            need += [f"videos/{k}/{s}" for s in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        miss = [k for k in need if k not in ep]
        if miss:
            self.err(f"{meta / 'episodes'}: missing columns {miss}")
            return False
        self.episodes = []
        start = 0
        nrow = len(ep["episode_index"])
        for i in range(nrow):
            if ep["episode_index"][i] != i:
                self.err(f"{meta / 'episodes'}: row {i} has episode_index {ep['episode_index'][i]} (must be sorted and dense)")
                return False
            n = ep["length"][i]
            a, b = ep["dataset_from_index"][i], ep["dataset_to_index"][i]
            if a != start or b - a != n:
                self.err(f"{meta / 'episodes'}: episode {i}: dataset_from/to_index [{a}, {b}) but length {n} "
                         f"and previous end {start}")
            for t in ep["tasks"][i] or []:
                if t not in self.tasks.values():
                    self.err(f"{meta / 'episodes'}: episode {i}: task {t!r} not in tasks.parquet")
            dfile = self.root / self.info["data_path"].format(chunk_index=ep["data/chunk_index"][i],
                                                               file_index=ep["data/file_index"][i])
            rec = {"episode_index": i, "length": n, "from": a, "to": b, "tasks": ep["tasks"][i], "data_file": dfile,
                   "videos": {}}
            for k in self.video_keys:
                vf = self.root / self.info["video_path"].format(video_key=k, chunk_index=ep[f"videos/{k}/chunk_index"][i],
                                                                 file_index=ep[f"videos/{k}/file_index"][i])
                fr, to = ep[f"videos/{k}/from_timestamp"][i], ep[f"videos/{k}/to_timestamp"][i]
                if abs((to - fr) - n / self.fps) > self.args.tolerance_s * max(1, n):
                    self.err(f"{meta / 'episodes'}: episode {i}: {k} from/to {fr}..{to} spans {to - fr:.6f}s, "
                             f"episode lasts {n / self.fps:.6f}s")
                rec["videos"][k] = (vf, fr)
            self.episodes.append(rec)
            start = b
        self.check_totals(start)
        self.ep_stats = {}
        for i in range(nrow):
            st = {}
            for col in ep:
                if col.startswith("stats/"):
                    _, feat, s = col.split("/", 2) if col.count("/") >= 2 else (None, None, None)
                    if feat is None:
                        continue
                    # feature names contain dots, never '/'; the stat name is the last part
                    feat, s = col[len("stats/"):].rsplit("/", 1)
                    st.setdefault(feat, {})[s] = ep[col][i]
            self.ep_stats[i] = st
        sp = meta / "stats.json"
        if not sp.is_file():
            self.err(f"{sp}: missing (lerobot >= 0.4 would load stats=None)")
            self.global_stats = None
        else:
            try:
                self.global_stats = json.loads(sp.read_text(encoding="utf-8"))
            except json.JSONDecodeError as e:
                self.err(f"{sp}: bad JSON ({e})")
                self.global_stats = None
        return True

    def check_totals(self, frames):
        p = self.root / "meta" / "info.json"
        if self.info["total_episodes"] != len(self.episodes):
            self.err(f"{p}: total_episodes {self.info['total_episodes']} but {len(self.episodes)} episodes in metadata")
        if self.info["total_frames"] != frames:
            self.err(f"{p}: total_frames {self.info['total_frames']} but episode lengths sum to {frames}")
        if "total_tasks" in self.info and self.info["total_tasks"] != len(self.tasks):
            self.err(f"{p}: total_tasks {self.info['total_tasks']} but {len(self.tasks)} tasks")

    # ------------------------------------------------------------ data parquet
    def _expected_type_ok(self, name, typ: pa.DataType) -> str | None:
        ft = self.features[name]
        dt, sh = ft["dtype"], ft["shape"]
        if dt == "image":
            if not (pa.types.is_struct(typ) and {typ.field(i).name for i in range(typ.num_fields)} >= {"bytes", "path"}):
                return f"image column must be struct<bytes, path>, is {typ}"
            return None
        if dt == "string":
            return None if (pa.types.is_string(typ) or pa.types.is_large_string(typ)) else f"string feature stored as {typ}"
        try:
            want = pa.from_numpy_dtype(np.dtype(dt))
        except TypeError:
            return f"unknown dtype {dt!r}"
        if sh == [1] or sh == 1:
            if pa.types.is_list(typ) or pa.types.is_fixed_size_list(typ):
                return f"shape [1] must be a plain scalar column, is {typ}"
            if typ != want and not (dt == "int64" and pa.types.is_integer(typ)):
                return f"declared {dt}, stored as {typ}"
            return None
        if pa.types.is_fixed_size_list(typ):
            if typ.list_size != sh[0]:
                return f"fixed_size_list of {typ.list_size}, declared shape {sh}"
        elif not (pa.types.is_list(typ) or pa.types.is_large_list(typ)):
            return f"shape {sh} must be a list column, is {typ}"
        if len(sh) == 1 and typ.value_type != want:
            return f"declared {dt}, list of {typ.value_type}"
        return None

    def _check_hf_meta(self, path, schema: pa.Schema):
        md = schema.metadata or {}
        hf = md.get(b"huggingface")
        if hf is None:
            if self.version == "v2.1" and self.image_keys:
                self.err(f"{path}: no `huggingface` schema metadata; lerobot 0.3.3 cannot load image columns without it")
            elif b"pandas" not in md:
                self.warn(f"{path}: neither huggingface nor pandas schema metadata")
            return
        try:
            feats = json.loads(hf)["info"]["features"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            self.err(f"{path}: bad `huggingface` metadata ({e})")
            return
        if set(feats) != set(schema.names):
            self.err(f"{path}: `huggingface` metadata features {sorted(feats)} != columns {sorted(schema.names)}")
        for k, v in feats.items():
            ft = self.features.get(k)
            if ft is None or not isinstance(v, dict):
                continue
            t = v.get("_type")
            if ft["dtype"] == "image":
                if t != "Image":
                    self.err(f"{path}: `huggingface` type of image column {k!r} is {t!r}, not 'Image'")
            elif ft["shape"] in ([1], 1) or ft["dtype"] == "string":
                if t != "Value" or v.get("dtype") != ft["dtype"]:
                    self.err(f"{path}: `huggingface` entry for {k!r} is {v}, expected Value({ft['dtype']})")
            else:
                if self.version == "v2.1" and t != "Sequence":
                    self.err(f"{path}: `huggingface` type {t!r} for {k!r}; lerobot 0.3.3 (datasets 3.x) needs 'Sequence'")
                elif self.version == "v3.0" and t not in ("List", "Sequence"):
                    self.err(f"{path}: `huggingface` type {t!r} for {k!r}, expected 'List'")
                if v.get("length", -1) not in (-1, ft["shape"][0]):
                    self.err(f"{path}: `huggingface` length {v.get('length')} for {k!r}, declared {ft['shape']}")
                inner = v.get("feature", {})
                if isinstance(inner, dict) and inner.get("dtype") not in (None, ft["dtype"]):
                    self.err(f"{path}: `huggingface` element dtype {inner.get('dtype')} for {k!r}, declared {ft['dtype']}")

    def check_data(self):
        if self.version == "v2.1":
            files = [e["data_file"] for e in self.episodes]
        else:
            files = sorted({e["data_file"] for e in self.episodes})
            on_disk = sorted(Path(p) for p in glob.glob(str(self.root / "data" / "*" / "*.parquet")))
            extra = [str(p) for p in on_disk if p not in files]
            if extra:
                self.err(f"{self.root / 'data'}: parquet files not referenced by any episode: {extra}")
        self.rows = {}  # episode -> dict of numpy columns we need later
        self.image_patterns = set()
        pos = 0
        ep_seen = []
        nan_reported = set()
        for f in files:
            if not f.is_file():
                eps = [e["episode_index"] for e in self.episodes if e["data_file"] == f]
                self.err(f"{f}: missing data file (episodes {eps})")
                return
            try:
                pf = pq.ParquetFile(f)
                schema = pf.schema_arrow
            except Exception as e:
                self.err(f"{f}: unreadable parquet ({e})")
                return
            cols = schema.names
            missing = [c for c in self.data_cols if c not in cols]
            extra = [c for c in cols if c not in self.features]
            vid_cols = [c for c in cols if c in self.video_keys]
            if missing:
                self.err(f"{f}: declared features missing from the data: {missing}")
            if extra:
                self.err(f"{f}: columns not declared in info.json: {extra}")
            if vid_cols:
                self.err(f"{f}: video features stored as parquet columns: {vid_cols}")
            for c in cols:
                if c in self.features and c not in self.video_keys:
                    why = self._expected_type_ok(c, schema.field(c).type)
                    if why:
                        self.err(f"{f}: column {c!r}: {why}")
            self._check_hf_meta(f, schema)
            if missing:
                return
            try:
                tab = pf.read()
            except Exception as e:
                self.err(f"{f}: cannot read rows ({e})")
                return
            epi = tab["episode_index"].to_numpy()
            idx = tab["index"].to_numpy()
            if len(idx) and not np.array_equal(idx, np.arange(pos, pos + len(idx))):
                bad = int(np.argmax(idx != np.arange(pos, pos + len(idx))))
                self.err(f"{f}: row {bad}: index {idx[bad]} != row position {pos + bad} (files sorted, concatenated)")
            pos += len(idx)
            # episodes in this file, in order
            change = np.flatnonzero(np.diff(epi)) + 1
            bounds = np.r_[0, change, len(epi)]
            for a, b in zip(bounds[:-1], bounds[1:]):
                if a == b:
                    continue
                e = int(epi[a])
                ep_seen.append(e)
                if e >= len(self.episodes) or e < 0:
                    self.err(f"{f}: rows {a}..{b - 1}: episode_index {e} not in the episode metadata")
                    continue
                meta = self.episodes[e]
                if meta["data_file"] != f:
                    self.err(f"{f}: episode {e} found here, metadata says {meta['data_file']}")
                n = b - a
                if n != meta["length"]:
                    self.err(f"{f}: episode {e}: {n} rows, metadata length {meta['length']}")
                sub = tab.slice(a, n)
                fi = sub["frame_index"].to_numpy()
                if not np.array_equal(fi, np.arange(n)):
                    self.err(f"{f}: episode {e}: frame_index is not 0..{n - 1}")
                ts = sub["timestamp"].to_numpy().astype(np.float64)
                dev = np.abs(ts - fi / self.fps)
                if dev.max(initial=0) > self.args.tolerance_s:
                    k = int(np.argmax(dev))
                    self.err(f"{f}: episode {e}: frame {k}: timestamp {ts[k]} != frame_index/fps {fi[k] / self.fps}")
                if len(idx) and (sub["index"].to_numpy()[0] != meta["from"]):
                    self.err(f"{f}: episode {e}: first index {sub['index'].to_numpy()[0]} != dataset_from_index {meta['from']}")
                tix = np.unique(sub["task_index"].to_numpy())
                for t in tix:
                    if int(t) not in self.tasks:
                        self.err(f"{f}: episode {e}: task_index {t} not in tasks")
                names = [self.tasks.get(int(t)) for t in tix]
                if meta["tasks"] is not None and set(names) - set(meta["tasks"]):
                    self.err(f"{f}: episode {e}: rows use tasks {names}, metadata lists {meta['tasks']}")
                keep = {"timestamp": ts, "frame_index": fi}
                for c in self.data_cols:
                    ftd = self.features[c]
                    if ftd["dtype"] in ("image", "string"):
                        continue
                    col = sub[c]
                    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
                        lens = pc_list_lengths(col)
                        if lens is not None and np.any(lens != ftd["shape"][0]):
                            self.err(f"{f}: episode {e}: {c!r}: list lengths {sorted(set(lens.tolist()))} != {ftd['shape'][0]}")
                            continue
                        vals = np.asarray(col.combine_chunks().flatten().to_numpy(zero_copy_only=False)).reshape(n, -1)
                    else:
                        if col.null_count:
                            self.err(f"{f}: episode {e}: {c!r} has {col.null_count} nulls")
                            continue
                        vals = col.to_numpy()
                    if vals.dtype.kind == "f" and not np.all(np.isfinite(vals)) and c not in nan_reported:
                        r = int(np.argwhere(~np.isfinite(vals.reshape(n, -1)))[0][0])
                        self.err(f"{f}: episode {e}: {c!r} has NaN/inf (frame {r})")
                        nan_reported.add(c)
                    keep[c] = vals
                for c in self.image_keys:
                    self.check_images(f, e, c, sub[c], keep["frame_index"])
                self.rows[e] = keep
        expected = list(range(len(self.episodes)))
        if ep_seen != expected:
            missing = sorted(set(expected) - set(ep_seen))
            if missing:
                self.err(f"{self.root}: episodes without data rows: {missing[:20]}")
            elif sorted(ep_seen) != ep_seen or len(set(ep_seen)) != len(ep_seen):
                self.err(f"{self.root}: episode rows are not contiguous and sorted")
        if pos != self.info["total_frames"]:
            self.err(f"{self.root}: {pos} data rows, info.json total_frames {self.info['total_frames']}")
        self.notes.append(f"{pos} rows in {len(files)} data file(s)")
        if self.image_keys:
            self.notes.append(f"image columns decoded (pattern: {', '.join(sorted(self.image_patterns)) or 'none recognised'})")

    def check_images(self, f, e, c, col, frame_index):
        from PIL import Image

        h, w, _ = self.features[c]["shape"]
        pat = None
        cells = col.to_pylist()
        decoded = []
        for r, cell in enumerate(cells):
            if cell is None or cell.get("bytes") is None:
                self.err(f"{f}: episode {e}: {c!r} frame {r}: no PNG bytes")
                return
            try:
                img = np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))
            except Exception as ex:
                self.err(f"{f}: episode {e}: {c!r} frame {r}: PNG does not decode ({ex})")
                return
            if img.shape != (h, w, 3):
                self.err(f"{f}: episode {e}: {c!r} frame {r}: image {img.shape} != declared {(h, w, 3)}")
                return
            decoded.append(img)
        if len(decoded) != len(cells):
            return
        pat = self.detect_pattern(decoded[:3])
        if pat:
            self.image_patterns.add(pat)
            for r, img in enumerate(decoded):
                bad = self.pattern_mismatch(img, pat, int(frame_index[r]), e, c)
                if bad:
                    self.err(f"{f}: episode {e}: {c!r} frame {r}: {bad}")
                    return

    # ------------------------------------------------------------ stats
    def check_stats(self):
        numeric = [k for k, f in self.features.items() if f["dtype"] not in ("string", "language")]
        where = self.root / "meta" / ("episodes_stats.jsonl" if self.version == "v2.1" else "episodes")
        for e, st in sorted(self.ep_stats.items(), key=lambda kv: str(kv[0])):
            for k in numeric:
                if k not in st:
                    # lerobot's add_features leaves new columns without stats; only flag the v2.1 loader's needs
                    (self.err if self.version == "v2.1" else self.warn)(f"{where}: episode {e}: no stats for {k!r}")
                    continue
                self._check_stat_block(f"{where}: episode {e}", k, st[k], per_episode=e)
        if self.version == "v3.0" and self.global_stats is not None:
            for k in numeric:
                if k not in self.global_stats:
                    self.warn(f"{self.root / 'meta/stats.json'}: no stats for {k!r}")
                    continue
                self._check_stat_block(str(self.root / "meta/stats.json"), k, self.global_stats[k], per_episode=None)
            extra = [k for k in self.global_stats if k not in self.features]
            if extra:
                self.err(f"{self.root / 'meta/stats.json'}: stats for undeclared features {extra}")

    def _check_stat_block(self, where, k, block, per_episode):
        ft = self.features[k]
        if not isinstance(block, dict):
            self.err(f"{where}: stats of {k!r} is not a dict")
            return
        miss = [s for s in BASE_STATS if s not in block]
        if miss:
            self.err(f"{where}: stats of {k!r} lack {miss}")
            return
        have_q = [s for s in QSTATS if s in block]
        if have_q and len(have_q) != len(QSTATS):
            self.warn(f"{where}: stats of {k!r} have only some quantiles {have_q}")
        if ft["dtype"] in ("image", "video"):
            want = (3, 1, 1)
        else:
            want = (ft["shape"][0],) if isinstance(ft["shape"], list) and len(ft["shape"]) == 1 else tuple(ft["shape"])
        for s in [x for x in BASE_STATS + QSTATS if x in block and x != "count"]:
            try:
                a = np.asarray(block[s], dtype=np.float64)
            except (ValueError, TypeError):
                self.err(f"{where}: stats {k!r}/{s} is not numeric")
                continue
            if a.shape != want and not (ft["dtype"] in ("image", "video") and a.shape == (1, 1, 1)):
                self.err(f"{where}: stats {k!r}/{s} shape {a.shape}, expected {want}")
        cnt = block["count"]
        cnt = cnt[0] if isinstance(cnt, list) and len(cnt) == 1 else cnt
        if not isinstance(cnt, (int, float)) or cnt < 0:
            self.err(f"{where}: stats {k!r}/count is {block['count']!r}")
            return
        if ft["dtype"] not in ("image", "video"):
            try:
                mn, mx, mean = (np.asarray(block[s], dtype=np.float64) for s in ("min", "max", "mean"))
                if np.any(mn > mean + 1e-6 * np.maximum(1, np.abs(mean))) or np.any(mean > mx + 1e-6 * np.maximum(1, np.abs(mean))):
                    self.err(f"{where}: stats {k!r}: mean outside [min, max]")
            except (ValueError, TypeError):
                pass
            n_expected = self.episodes[per_episode]["length"] if per_episode is not None else self.info["total_frames"]
            if int(cnt) != n_expected:
                self.err(f"{where}: stats {k!r}/count {int(cnt)} != {n_expected} frames")
            if per_episode is not None and per_episode in self.rows and k in self.rows[per_episode] \
                    and len(self.rows[per_episode][k]) == n_expected:
                v = self.rows[per_episode][k].astype(np.float64).reshape(n_expected, -1)
                for s, fn in (("min", np.min), ("max", np.max)):
                    got = np.asarray(block[s], dtype=np.float64).reshape(-1)
                    real = fn(v, axis=0)
                    if got.shape == real.shape and not np.allclose(got, real, rtol=1e-6, atol=1e-6):
                        self.err(f"{where}: stats {k!r}/{s} {got.tolist()[:4]} != data {real.tolist()[:4]}")

    # ------------------------------------------------------------ video
    def detect_pattern(self, imgs: list) -> str | None:
        """The frame pattern these consecutive frames carry: forced by --pattern, or (auto) the one whose
        bits are crisp and whose decoded frame_index counts up by one from frame to frame."""
        mode = self.args.pattern
        if mode != "auto":
            return None if mode == "none" else mode
        if len(imgs) < 2:
            return None
        h, w, _ = imgs[0].shape
        for p in ("fixture", "unimem"):
            if not fp.pattern_fits(p, h, w):
                continue
            ds = [fp.decode(im, p) for im in imgs]
            if all(d["margin"] > 40 for d in ds) and all(b["frame_index"] == a["frame_index"] + 1 for a, b in zip(ds, ds[1:])) \
                    and (p != "fixture" or all(d["square_ok"] for d in ds)):
                return p
        return None

    def pattern_mismatch(self, img, pat, frame_index, episode_index, cam_key):
        d = fp.decode(img, pat)
        cam = self.camera_keys.index(cam_key)
        if d["frame_index"] != frame_index or d["episode_index"] != episode_index:
            return (f"frame pattern ({pat}) says frame {d['frame_index']} of episode {d['episode_index']}, "
                    f"row is frame {frame_index} of episode {episode_index}")
        if cam < 2 and d["camera"] != cam:
            return f"frame pattern ({pat}) says camera {d['camera']}, column is camera {cam}"
        if pat == "fixture" and not d["square_ok"]:
            return f"fixture square at cell {d['square']}, expected {frame_index % (2 * img.shape[1] // 16)}"
        return None

    def check_videos(self):
        if not self.video_keys:
            return
        import av

        by_file: dict[Path, list] = {}
        for e in self.episodes:
            for k, (vf, fr) in e["videos"].items():
                by_file.setdefault(vf, []).append((e["episode_index"], k, fr))
        on_disk = {Path(p) for p in glob.glob(str(self.root / "videos" / "**" / "*.mp4"), recursive=True)}
        extra = sorted(str(p) for p in on_disk - set(by_file))
        if extra:
            self.warn(f"{self.root / 'videos'}: mp4 files not referenced by any episode: {extra[:5]}")
        tol = self.args.tolerance_s
        frames_checked = 0
        patterns_used = set()
        for vf, uses in sorted(by_file.items()):
            if not vf.is_file():
                self.err(f"{vf}: missing video (episodes {[u[0] for u in uses]}, {uses[0][1]})")
                continue
            key = uses[0][1]
            h, w, _ = self.features[key]["shape"]
            # the query times of every row that lives in this file
            queries = []
            for e, k, fr in uses:
                ts = self.rows.get(e, {}).get("timestamp")
                fi = self.rows.get(e, {}).get("frame_index")
                if ts is None:
                    continue
                sel = self.select_rows(len(ts))
                for r in sel:
                    queries.append((fr + float(ts[r]), e, int(fi[r]), k))
            queries.sort()
            try:
                cont = av.open(str(vf))
            except Exception as ex:
                self.err(f"{vf}: PyAV cannot open it ({ex})")
                continue
            try:
                st = cont.streams.video[0]
            except IndexError:
                self.err(f"{vf}: no video stream")
                cont.close()
                continue
            info = self.features[key].get("info") or {}
            cname = st.codec_context.name
            canon = {"libdav1d": "av1", "libaom-av1": "av1", "av1": "av1", "h264": "h264", "hevc": "hevc"}.get(cname, cname)
            if info.get("video.codec") and info["video.codec"] != canon:
                self.err(f"{vf}: stream codec {canon}, info.json says {info['video.codec']}")
            if (st.codec_context.width, st.codec_context.height) != (w, h):
                self.err(f"{vf}: {st.codec_context.width}x{st.codec_context.height}, declared {w}x{h} for {key}")
            tb = st.time_base
            qi = 0
            pat = self.detect_pattern(first_frames(vf, 3))
            last_t = None
            fail = None
            try:
                for frame in cont.decode(st):
                    if frame.pts is None:
                        continue
                    t = float(frame.pts * tb)
                    if last_t is not None and t <= last_t:
                        fail = f"pts not increasing at {t:.6f}s"
                        break
                    last_t = t
                    # rows whose query time this frame is nearest to
                    while qi < len(queries) and queries[qi][0] < t - tol:
                        q = queries[qi]
                        self.err(f"{vf}: episode {q[1]} frame {q[2]}: no video frame within {tol}s of {q[0]:.6f}s "
                                 f"(next frame at {t:.6f}s)")
                        qi += 1
                        if len(self.errors) > 50:
                            break
                    img = None
                    while qi < len(queries) and abs(queries[qi][0] - t) <= tol:
                        q = queries[qi]
                        if img is None and pat:
                            img = frame.to_ndarray(format="rgb24")
                        if pat:
                            patterns_used.add(pat)
                            bad = self.pattern_mismatch(img, pat, q[2], q[1], q[3])
                            if bad:
                                self.err(f"{vf}: episode {q[1]} frame {q[2]} (t={q[0]:.6f}s): {bad}")
                        frames_checked += 1
                        qi += 1
                    if qi >= len(queries) or len(self.errors) > 50:
                        break
            except Exception as ex:  # truncated / corrupt files
                fail = f"decode failed ({type(ex).__name__}: {ex})"
            cont.close()
            if fail:
                self.err(f"{vf}: {fail}")
            for q in queries[qi:]:
                self.err(f"{vf}: episode {q[1]} frame {q[2]}: no video frame at {q[0]:.6f}s (video ends at "
                         f"{last_t if last_t is not None else 'no frames'})")
                if len(self.errors) > 50:
                    break
        pats = ", ".join(sorted(patterns_used)) or "none recognised"
        self.notes.append(f"{frames_checked} video frames checked (pattern: {pats})")

    def select_rows(self, n):
        if self.args.video_rows == "all":
            return range(n)
        k = int(self.args.video_rows)
        if k >= n:
            return range(n)
        return sorted(set(np.linspace(0, n - 1, k).round().astype(int).tolist()))

    def check_expect_columns(self):
        for c in self.args.expect_columns:
            if c not in self.features:
                self.err(f"{self.root / 'meta/info.json'}: expected column {c!r} is not declared")
            elif self.features[c]["dtype"] != "video" and self.rows and not any(c in r for r in self.rows.values()) \
                    and self.features[c]["dtype"] not in ("image", "string"):
                self.err(f"{self.root}: expected column {c!r} has no data")


def first_frames(path, k) -> list:
    import av

    out = []
    try:
        with av.open(str(path)) as c:
            for fr in c.decode(video=0):
                out.append(fr.to_ndarray(format="rgb24"))
                if len(out) >= k:
                    break
    except Exception:  # reported by the main pass
        pass
    return out


def pc_list_lengths(col) -> np.ndarray | None:
    import pyarrow.compute as pc

    try:
        return pc.list_value_length(col).to_numpy(zero_copy_only=False)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Check a LeRobot v2.1/v3.0 dataset the way lerobot reads it.")
    ap.add_argument("dir")
    ap.add_argument("--expect-columns", default="", help="comma-separated features that must be present")
    ap.add_argument("--pattern", default="auto", choices=["auto", "fixture", "unimem", "none"],
                    help="frame pattern to verify video/row alignment with (auto: use one if recognised)")
    ap.add_argument("--video-rows", default="all", help="rows per episode to check in videos: all or a number")
    ap.add_argument("--tolerance-s", type=float, default=1e-4, help="lerobot's tolerance_s (default 1e-4)")
    ap.add_argument("--quiet", action="store_true", help="do not print warnings")
    a = ap.parse_args(argv)
    a.expect_columns = [c for c in a.expect_columns.split(",") if c]
    if a.video_rows != "all" and not a.video_rows.isdigit():
        ap.error("--video-rows must be 'all' or a number")
    root = Path(a.dir)
    if not root.is_dir():
        print(f"ERROR: {root}: not a directory")
        return 1
    return Checker(root, a).run()


if __name__ == "__main__":
    sys.exit(main())
