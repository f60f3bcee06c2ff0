"""Small LeRobot dataset writer (codebase v2.1 and v3.0), in lerobot's own on-disk format.

Stable API (a robosuite demo helper imports this module; keep it):

    from unimem_sim.lerobot_writer import LeRobotWriter

    w = LeRobotWriter(
        root,                      # output folder; must not exist (unless overwrite=True)
        version,                   # "v2.1" (lerobot 0.3.3 layout) or "v3.0" (lerobot 0.6.1 layout)
        fps,                       # int frames per second
        robot_type,                # str or None
        features,                  # user features, lerobot style, e.g.
                                   #  {"observation.state": {"dtype": "float32", "shape": [6], "names": [...]},
                                   #   "observation.images.front": {"dtype": "video", "shape": [H, W, 3],
                                   #                               "names": ["height", "width", "channels"]}}
                                   # camera dtype "video" -> mp4 per camera; "image" -> PNG bytes in parquet.
                                   # timestamp/frame_index/episode_index/index/task_index are added for you.
        video_codec="libsvtav1",   # "libsvtav1" (lerobot default, AV1) or "libx264" (H.264); yuv420p
        use_videos=True,           # False turns every "video" feature into "image" (lerobot use_videos=False)
        overwrite=False,
    )
    w.add_episode(task="pick the cube",
                  columns={"observation.state": np.ndarray (T, 6) float32, ...},   # every non-camera feature
                  images={"observation.images.front": np.ndarray (T, H, W, 3) uint8})
    w.finalize()   # writes meta, closes videos, renames the temp folder to `root`

Everything is written into a temp folder beside `root` and renamed at `finalize()`; `abort()` (or an
exception inside a `with LeRobotWriter(...) as w:` block) removes it, so `root` is never half-written.

What is reproduced (see /work/shared/specs/lerobot-format.md and the lerobot-written fixtures):
- data parquet: snappy, dictionary on, vectors as fixed_size_list<float>[N], shape-[1] features as
  plain scalars, one row group per episode; `huggingface` schema metadata with "_type": "Sequence"
  (v2.1, datasets 3.x) or "List" + "fingerprint" (v3.0, datasets 4.x); images as
  struct<bytes: binary, path: string> typed {"_type": "Image"} (PNG, compress_level 6).
- v2.1: data/chunk-XXX/episode_XXXXXX.parquet, videos/chunk-XXX/<key>/episode_XXXXXX.mp4,
  meta/info.json, episodes.jsonl, episodes_stats.jsonl, tasks.jsonl (no stats.json, like 0.3.3).
- v3.0: data/chunk-XXX/file-XXX.parquet (rotating at data_files_size_in_mb),
  videos/<key>/chunk-XXX/file-XXX.mp4 (one continuous CFR stream per camera and file, rotating at
  video_files_size_in_mb), meta/episodes/chunk-000/file-000.parquet (with stats/* columns),
  meta/tasks.parquet (with the pandas index metadata), meta/stats.json, meta/info.json.
- stats: lerobot's per-episode math and aggregation (unimem_sim.lerobot_stats); camera stats from the
  raw frames with lerobot's frame sampling.
- video: the ffmpeg CLI encodes rgb24 frames to yuv420p, GOP 2, crf 30, CFR (pts k/fps); libsvtav1
  uses preset 8 (lerobot 0.6.1's default 12 corrupts frames at tiny sizes, see fixtures README).
  Encoder threads are pinned so the output bytes do not depend on the machine's core count.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import lerobot_stats as ls

DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
CODECS = {"libsvtav1": "av1", "libx264": "h264"}
CAMERA_DTYPES = ("video", "image")
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V30_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
PANDAS_VERSION = "2.3.3"  # what the lerobot-written fixtures record


class LeRobotWriterError(Exception):
    pass


def _write_json(obj, path: Path) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=4, ensure_ascii=False)


def _jsonl_line(obj) -> str:
    return json.dumps(obj, ensure_ascii=False) + "\n"


def _arrow_type(dtype: str) -> pa.DataType:
    if dtype == "string":
        return pa.string()
    try:
        return pa.from_numpy_dtype(np.dtype(dtype))
    except TypeError as e:
        raise LeRobotWriterError(f"unsupported feature dtype {dtype!r}") from e


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    file += 1
    if file == chunks_size:
        return chunk + 1, 0
    return chunk, file


def encode_png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame, mode="RGB").save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


class _VideoStream:
    """One ffmpeg process per (camera, file): raw rgb24 in, CFR mp4 out."""

    def __init__(self, path: Path, width: int, height: int, fps: int, vcodec: str, crf: int, g: int, preset):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.frames = 0
        self.shape = (height, width, 3)
        cmd = ["ffmpeg", "-nostdin", "-hide_banner", "-loglevel", "error", "-y",
               "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}", "-r", str(fps), "-i", "pipe:0",
               "-an", "-c:v", vcodec, "-g", str(g), "-crf", str(crf), "-pix_fmt", "yuv420p"]
        if vcodec == "libsvtav1":
            cmd += ["-preset", str(preset), "-svtav1-params", "fast-decode=0:lp=1"]
        elif vcodec == "libx264":
            if preset is not None:
                cmd += ["-preset", str(preset)]
            cmd += ["-threads", "1"]
        cmd += ["-fflags", "+bitexact", "-flags:v", "+bitexact", "-map_metadata", "-1",
                "-movflags", "+faststart", "-f", "mp4", str(path)]
        self._log = tempfile.TemporaryFile()
        try:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self._log)
        except FileNotFoundError as e:
            raise LeRobotWriterError("ffmpeg CLI not found (apt-get install ffmpeg)") from e

    def write(self, frames: np.ndarray) -> None:
        if frames.shape[1:] != self.shape:
            raise LeRobotWriterError(f"{self.path}: frames {frames.shape[1:]} != declared {self.shape}")
        try:
            self.proc.stdin.write(np.ascontiguousarray(frames, dtype=np.uint8).tobytes())
        except BrokenPipeError:
            self.close()
        self.frames += len(frames)

    def close(self) -> None:
        if self.proc.stdin and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
        rc = self.proc.wait()
        self._log.seek(0)
        log = self._log.read().decode(errors="replace")
        self._log.close()
        if rc != 0:
            raise LeRobotWriterError(f"ffmpeg failed ({rc}) writing {self.path}: {log[-2000:]}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


class LeRobotWriter:
    def __init__(self, root, version: str, fps: int, robot_type, features: dict, video_codec: str = "libsvtav1",
                 use_videos: bool = True, overwrite: bool = False, crf: int = 30, g: int = 2, preset=None,
                 chunks_size: int = 1000, data_files_size_in_mb: int = 100, video_files_size_in_mb: int = 200,
                 quantile_agg: str = "weighted"):
        if version not in ("v2.1", "v3.0"):
            raise LeRobotWriterError(f"unknown codebase_version {version!r} (v2.1 or v3.0)")
        if video_codec not in CODECS:
            raise LeRobotWriterError(f"unknown video_codec {video_codec!r} ({', '.join(CODECS)})")
        if not isinstance(fps, int) or fps <= 0:
            raise LeRobotWriterError(f"fps must be a positive int, got {fps!r}")
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise LeRobotWriterError(f"{self.root} already exists (pass overwrite=True)")
        self.version, self.fps, self.robot_type = version, fps, robot_type
        self.vcodec, self.crf, self.g = video_codec, crf, g
        self.preset = preset if preset is not None else (8 if video_codec == "libsvtav1" else None)
        self.chunks_size = chunks_size
        self.data_mb, self.video_mb = data_files_size_in_mb, video_files_size_in_mb
        self.quantile_agg = quantile_agg
        self.overwrite = overwrite

        self.features: dict = {}
        for name, ft in features.items():
            if "/" in name:
                raise LeRobotWriterError(f"feature name {name!r} must not contain '/'")
            if name in DEFAULT_FEATURES:
                raise LeRobotWriterError(f"feature {name!r} is added by the writer; do not declare it")
            ft = {"dtype": ft["dtype"], "shape": list(ft["shape"]), "names": ft.get("names"),
                  **{k: v for k, v in ft.items() if k not in ("dtype", "shape", "names")}}
            if ft["dtype"] == "video" and not use_videos:
                ft["dtype"] = "image"
            if ft["dtype"] in CAMERA_DTYPES:
                if len(ft["shape"]) != 3 or ft["shape"][2] != 3:
                    raise LeRobotWriterError(f"camera {name!r}: shape must be [H, W, 3], got {ft['shape']}")
                h, w = ft["shape"][:2]
                if ft["dtype"] == "video" and (h % 2 or w % 2):
                    raise LeRobotWriterError(f"camera {name!r}: yuv420p video needs even H and W, got {h}x{w}")
                if ft["dtype"] == "video" and video_codec == "libsvtav1" and min(h, w) < 64:
                    raise LeRobotWriterError(f"camera {name!r}: libsvtav1 needs H, W >= 64, got {h}x{w} "
                                             "(use video_codec='libx264' or image dtype)")
                if ft["names"] is None:
                    ft["names"] = ["height", "width", "channels"]
            elif ft["dtype"] != "string":
                _arrow_type(ft["dtype"])
                if len(ft["shape"]) != 1:
                    raise LeRobotWriterError(f"feature {name!r}: only 1-D shapes are supported, got {ft['shape']}")
            self.features[name] = ft
        for name, ft in DEFAULT_FEATURES.items():
            self.features[name] = dict(ft)
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.image_keys = [k for k, f in self.features.items() if f["dtype"] == "image"]
        self.data_keys = [k for k, f in self.features.items() if f["dtype"] != "video"]
        if self.video_keys:
            for k in self.video_keys:
                self.features[k]["info"] = self._video_info(k)

        self.root.parent.mkdir(parents=True, exist_ok=True)
        # same filesystem as root, so finalize() is a rename
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.root.name}.tmp-", dir=self.root.parent))
        self.schema = self._schema()
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.ep_stats: list[dict] = []
        self.total_frames = 0
        self._finished = False
        # v3.0 rotating files
        self._data_writer = None
        self._data_loc = (0, 0)
        self._data_path = None
        self._videos: dict[str, _VideoStream] = {}
        self._video_loc = {k: (0, 0) for k in self.video_keys}
        self._video_bytes_est = {k: 0 for k in self.video_keys}

    # ---------------------------------------------------------------- schema / metadata
    def _video_info(self, key: str) -> dict:
        h, w, c = self.features[key]["shape"]
        info = {"video.height": h, "video.width": w, "video.codec": CODECS[self.vcodec], "video.pix_fmt": "yuv420p"}
        if self.version == "v2.1":
            info.update({"video.is_depth_map": False, "video.fps": self.fps, "video.channels": c, "has_audio": False})
        else:
            info.update({"video.fps": self.fps, "video.channels": c, "has_audio": False, "video.g": self.g,
                         "video.crf": self.crf, "video.preset": self.preset, "video.fast_decode": 0,
                         "video.video_backend": "pyav", "video.extra_options": {}, "is_depth_map": False})
        return info

    def _schema(self) -> pa.Schema:
        fields, hf = [], {}
        seq = "Sequence" if self.version == "v2.1" else "List"
        for k in self.data_keys:
            ft = self.features[k]
            if ft["dtype"] == "image":
                fields.append(pa.field(k, pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
                hf[k] = {"_type": "Image"}
            elif ft["shape"] == [1]:
                fields.append(pa.field(k, _arrow_type(ft["dtype"])))
                hf[k] = {"dtype": ft["dtype"], "_type": "Value"}
            else:
                fields.append(pa.field(k, pa.list_(_arrow_type(ft["dtype"]), ft["shape"][0])))
                hf[k] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0], "_type": seq}
        self._hf_features = hf
        return pa.schema(fields)

    def _schema_with_meta(self, tag: str) -> pa.Schema:
        meta = {"info": {"features": self._hf_features}}
        if self.version == "v3.0":
            # datasets 4.x adds a fingerprint; ours is derived from content so output is deterministic
            meta["fingerprint"] = hashlib.sha256((json.dumps(self._hf_features) + tag).encode()).hexdigest()[:16]
        return self.schema.with_metadata({"huggingface": json.dumps(meta)})

    # ---------------------------------------------------------------- episodes
    def add_episode(self, task: str, columns: dict, images: dict | None = None) -> int:
        """Append one episode; returns its episode_index. Arrays are validated against the features."""
        if self._finished:
            raise LeRobotWriterError("writer already finalized")
        images = images or {}
        ep = len(self.episodes)
        cams = self.video_keys + self.image_keys
        user_cols = [k for k in self.data_keys if k not in DEFAULT_FEATURES and k not in self.image_keys]
        missing = [k for k in user_cols if k not in columns] + [k for k in cams if k not in images]
        extra = [k for k in columns if k not in user_cols] + [k for k in images if k not in cams]
        if missing or extra:
            raise LeRobotWriterError(f"episode {ep}: missing {missing}, undeclared {extra}")
        lengths = {k: len(v) for k, v in list(columns.items()) + list(images.items())}
        if len(set(lengths.values())) != 1:
            raise LeRobotWriterError(f"episode {ep}: columns differ in length {lengths}")
        n = next(iter(lengths.values())) if lengths else 0
        if n < 1:
            raise LeRobotWriterError(f"episode {ep}: empty episode")

        data: dict[str, np.ndarray] = {}
        for k in user_cols:
            ft = self.features[k]
            arr = np.asarray(columns[k])
            if ft["dtype"] == "string":
                data[k] = arr
                continue
            arr = arr.astype(ft["dtype"], copy=False)
            if ft["shape"] == [1]:
                arr = arr.reshape(n)
            elif arr.shape != (n, ft["shape"][0]):
                raise LeRobotWriterError(f"episode {ep}: column {k!r} shape {arr.shape} != ({n}, {ft['shape'][0]})")
            if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                raise LeRobotWriterError(f"episode {ep}: column {k!r} has NaN or inf")
            data[k] = arr
        for k in cams:
            im = np.asarray(images[k])
            h, w, c = self.features[k]["shape"]
            if im.dtype != np.uint8 or im.shape != (n, h, w, c):
                raise LeRobotWriterError(f"episode {ep}: camera {k!r} must be uint8 ({n},{h},{w},{c}), got {im.dtype} {im.shape}")

        if task not in self.tasks:
            self.tasks[task] = len(self.tasks)
        fi = np.arange(n, dtype=np.int64)
        data["timestamp"] = (fi / self.fps).astype(np.float32)
        data["frame_index"] = fi
        data["episode_index"] = np.full(n, ep, dtype=np.int64)
        data["index"] = np.arange(self.total_frames, self.total_frames + n, dtype=np.int64)
        data["task_index"] = np.full(n, self.tasks[task], dtype=np.int64)

        # stats, in lerobot's feature order; lerobot's recorder takes timestamp stats from the
        # float64 frame_index / fps values of its episode buffer, not from the float32 column
        stats = {}
        for k, ft in self.features.items():
            if ft["dtype"] == "string":
                continue
            col = fi / self.fps if k == "timestamp" else data.get(k)
            if ft["dtype"] in CAMERA_DTYPES:
                stats[k] = ls.image_stats(images[k], self.version)
            elif self.version == "v2.1":
                stats[k] = ls.vector_stats_v21(col)
            else:
                stats[k] = ls.vector_stats_v30(col)
        self.ep_stats.append(stats)

        arrays = []
        for k in self.data_keys:
            ft = self.features[k]
            if ft["dtype"] == "image":
                sep = "_" if self.version == "v2.1" else "-"
                pngs = [encode_png(f) for f in images[k]]
                names = [f"frame{sep}{i:06d}.png" for i in range(n)]
                arrays.append(pa.StructArray.from_arrays([pa.array(pngs, pa.binary()), pa.array(names, pa.string())],
                                                         names=["bytes", "path"]))
            elif ft["shape"] == [1] or ft["dtype"] == "string":
                arrays.append(pa.array(data[k], type=self.schema.field(k).type))
            else:
                flat = pa.array(data[k].reshape(-1), type=_arrow_type(ft["dtype"]))
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, ft["shape"][0]))
        table = pa.Table.from_arrays(arrays, schema=self.schema)

        record = {"episode_index": ep, "tasks": [task], "length": n,
                  "dataset_from_index": self.total_frames, "dataset_to_index": self.total_frames + n}
        if self.version == "v2.1":
            self._write_v21_episode(ep, n, table, images)
        else:
            self._write_v30_episode(ep, n, table, images, record)
        self.episodes.append(record)
        self.total_frames += n
        return ep

    def _write_v21_episode(self, ep, n, table, images):
        chunk = ep // self.chunks_size
        path = self.tmp / V21_DATA_PATH.format(episode_chunk=chunk, episode_index=ep)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table.replace_schema_metadata(self._schema_with_meta("").metadata), path,
                       compression="snappy", use_dictionary=True, row_group_size=max(n, 1))
        for k in self.video_keys:
            vp = self.tmp / V21_VIDEO_PATH.format(episode_chunk=chunk, video_key=k, episode_index=ep)
            h, w, _ = self.features[k]["shape"]
            vs = _VideoStream(vp, w, h, self.fps, self.vcodec, self.crf, self.g, self.preset)
            try:
                vs.write(images[k])
            finally:
                vs.close()

    def _write_v30_episode(self, ep, n, table, images, record):
        # data file rotation, as lerobot: size on disk + estimated episode size >= limit -> new file
        if self._data_writer is not None:
            self._data_writer_sink.flush()
            cur = os.path.getsize(self._data_path)
            per_frame = cur / max(1, self._data_rows)
            if cur + per_frame * n >= self.data_mb * 1024 * 1024:
                self._close_data()
                self._data_loc = _next_file(*self._data_loc, self.chunks_size)
        if self._data_writer is None:
            c, f = self._data_loc
            self._data_path = self.tmp / V30_DATA_PATH.format(chunk_index=c, file_index=f)
            self._data_path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer_sink = pa.OSFile(str(self._data_path), "wb")
            self._data_writer = pq.ParquetWriter(self._data_writer_sink, self._schema_with_meta(f"{c}/{f}"),
                                                 compression="snappy", use_dictionary=True)
            self._data_rows = 0
        self._data_writer.write_table(table, row_group_size=n)
        self._data_rows += n
        record["data/chunk_index"], record["data/file_index"] = self._data_loc
        for k in self.video_keys:
            vs = self._videos.get(k)
            if vs is not None and self._video_bytes_est[k] + self._video_bytes_est[k] / max(1, vs.frames) * n >= self.video_mb * 1024 * 1024:
                vs.close()
                del self._videos[k]
                self._video_loc[k] = _next_file(*self._video_loc[k], self.chunks_size)
                vs = None
            if vs is None:
                c, f = self._video_loc[k]
                h, w, _ = self.features[k]["shape"]
                vs = _VideoStream(self.tmp / V30_VIDEO_PATH.format(video_key=k, chunk_index=c, file_index=f),
                                  w, h, self.fps, self.vcodec, self.crf, self.g, self.preset)
                self._videos[k] = vs
                self._video_bytes_est[k] = 0
            start = vs.frames
            vs.write(images[k])
            # the mp4 grows only when ffmpeg flushes; a rough size estimate drives rotation
            self._video_bytes_est[k] = max(self._video_bytes_est[k], os.path.getsize(vs.path) if vs.path.exists() else 0)
            c, f = self._video_loc[k]
            record[f"videos/{k}/chunk_index"] = c
            record[f"videos/{k}/file_index"] = f
            record[f"videos/{k}/from_timestamp"] = start / self.fps
            record[f"videos/{k}/to_timestamp"] = (start + n) / self.fps

    def _close_data(self):
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer_sink.close()
            self._data_writer = None

    # ---------------------------------------------------------------- finalize
    def finalize(self) -> Path:
        if self._finished:
            raise LeRobotWriterError("writer already finalized")
        if not self.episodes:
            self.abort()
            raise LeRobotWriterError("no episodes were added")
        try:
            if self.version == "v3.0":
                self._close_data()
                for vs in self._videos.values():
                    vs.close()
                self._videos.clear()
                self._finalize_v30()
            else:
                self._finalize_v21()
            self._install()
        except BaseException:
            self.abort()
            raise
        self._finished = True
        return self.root

    def _install(self):
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self.tmp, 0o777 & ~umask)  # mkdtemp made it 0700
        if self.root.exists():
            if not self.overwrite:
                raise LeRobotWriterError(f"{self.root} appeared while writing; not replacing it")
            old = self.root.with_name(f".{self.root.name}.old-{os.getpid()}")
            os.rename(self.root, old)
            os.rename(self.tmp, self.root)
            shutil.rmtree(old)
        else:
            os.rename(self.tmp, self.root)

    def abort(self):
        for vs in self._videos.values():
            vs.kill()
        self._videos.clear()
        try:
            self._close_data()
        except Exception:
            pass
        shutil.rmtree(self.tmp, ignore_errors=True)
        self._finished = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None and not self._finished:
            self.abort()
        return False

    def _info(self) -> dict:
        n_eps = len(self.episodes)
        if self.version == "v2.1":
            return {
                "codebase_version": "v2.1", "robot_type": self.robot_type,
                "total_episodes": n_eps, "total_frames": self.total_frames, "total_tasks": len(self.tasks),
                "total_videos": n_eps * len(self.video_keys),
                "total_chunks": (n_eps - 1) // self.chunks_size + 1,
                "chunks_size": self.chunks_size, "fps": self.fps, "splits": {"train": f"0:{n_eps}"},
                "data_path": V21_DATA_PATH, "video_path": V21_VIDEO_PATH if self.video_keys else None,
                "features": self.features,
            }
        return {
            "codebase_version": "v3.0", "fps": self.fps, "features": self.features,
            "total_episodes": n_eps, "total_frames": self.total_frames, "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size, "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb, "data_path": V30_DATA_PATH,
            "video_path": V30_VIDEO_PATH if self.video_keys else None,
            "robot_type": self.robot_type, "splits": {"train": f"0:{n_eps}"},
        }

    def _finalize_v21(self):
        meta = self.tmp / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        _write_json(self._info(), meta / "info.json")
        with open(meta / "tasks.jsonl", "w", encoding="utf-8") as f:
            for t, i in self.tasks.items():
                f.write(_jsonl_line({"task_index": i, "task": t}))
        with open(meta / "episodes.jsonl", "w", encoding="utf-8") as f:
            for e in self.episodes:
                f.write(_jsonl_line({"episode_index": e["episode_index"], "tasks": e["tasks"], "length": e["length"]}))
        with open(meta / "episodes_stats.jsonl", "w", encoding="utf-8") as f:
            for e, st in zip(self.episodes, self.ep_stats):
                f.write(_jsonl_line({"episode_index": e["episode_index"], "stats": ls.to_jsonable(st)}))

    def _finalize_v30(self):
        meta = self.tmp / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        _write_json(self._info(), meta / "info.json")
        # the recorder folds each episode into the running stats: aggregate([stats, ep]) after the first
        total = None
        for st in self.ep_stats:
            total = st if total is None else ls.aggregate([total, st], self.quantile_agg)
        _write_json(ls.to_jsonable(total), meta / "stats.json")
        write_tasks_parquet(self.tasks, meta / "tasks.parquet")
        self._write_episodes_parquet(self.tmp / V30_EPISODES_PATH.format(chunk_index=0, file_index=0))

    def _write_episodes_parquet(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        cols: dict[str, list] = {}
        types: dict[str, pa.DataType] = {}

        def put(name, value, typ):
            cols.setdefault(name, []).append(value)
            types[name] = typ

        for e, st in zip(self.episodes, self.ep_stats):
            put("episode_index", e["episode_index"], pa.int64())
            put("tasks", e["tasks"], pa.list_(pa.string()))
            put("length", e["length"], pa.int64())
            put("data/chunk_index", e["data/chunk_index"], pa.int64())
            put("data/file_index", e["data/file_index"], pa.int64())
            put("dataset_from_index", e["dataset_from_index"], pa.int64())
            put("dataset_to_index", e["dataset_to_index"], pa.int64())
            for k in self.video_keys:
                for s in ("chunk_index", "file_index"):
                    put(f"videos/{k}/{s}", e[f"videos/{k}/{s}"], pa.int64())
                for s in ("from_timestamp", "to_timestamp"):
                    put(f"videos/{k}/{s}", e[f"videos/{k}/{s}"], pa.float64())
            for k, fst in st.items():
                for s, v in fst.items():
                    v = np.asarray(v)
                    if s == "count":
                        put(f"stats/{k}/{s}", v.astype(np.int64).tolist(), pa.list_(pa.int64()))
                    else:
                        t = pa.float64()
                        for _ in range(v.ndim):
                            t = pa.list_(t)
                        put(f"stats/{k}/{s}", v.astype(np.float64).tolist(), t)
            put("meta/episodes/chunk_index", 0, pa.int64())
            put("meta/episodes/file_index", 0, pa.int64())
        table = pa.Table.from_arrays([pa.array(v, type=types[k]) for k, v in cols.items()], names=list(cols))
        pq.write_table(table, path, compression="snappy", use_dictionary=True, row_group_size=10)


def write_tasks_parquet(tasks: dict[str, int], path: Path) -> None:
    """meta/tasks.parquet with the pandas index metadata lerobot's loader depends on."""
    items = sorted(tasks.items(), key=lambda kv: kv[1])
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": PANDAS_VERSION,
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())], metadata={"pandas": json.dumps(pandas_meta)})
    table = pa.Table.from_arrays([pa.array([i for _, i in items], pa.int64()), pa.array([t for t, _ in items], pa.string())],
                                 schema=schema)
    pq.write_table(table, path, compression="snappy", use_dictionary=True)
