"""LeRobot datasets through unimem's one writer: episodes go to a raw folder, `unimem import` writes the dataset.

    from unimem_sim.unimem_writer import UnimemWriter

    w = UnimemWriter(root, "v3.0", fps, robot_type, features,      # features lerobot style, index columns left out
                     video_codec="libsvtav1", use_videos=True, overwrite=False)
    w.add_episode(task, {"observation.state": (T, 8) float32, ...}, {"observation.images.front": (T, H, W, 3) uint8})
    w.add_extra_file("true_events.json", b"...")                    # copied into the dataset root
    w.finalize()                                                    # runs `unimem import`; returns root

The raw folder (docs/import.md: manifest.json + episode_NNNNNN.safetensors + extra/) lives beside `root`
and is removed at the end, whatever happens; `root` appears complete or not at all (the Rust writer
stages it). With stream=True (the default) `unimem import --follow` runs alongside: each episode is
announced on its stdin as soon as it is stored, written into the dataset (videos encode while the next
episode is recorded) and deleted from the raw folder, which never holds more than `max_pending` + 1
episodes; stream=False stores every episode first and imports them at finalize(). The unimem binary: $UNIMEM_BIN, else target/{release,debug}/unimem of this checkout, else
`unimem` on PATH. numpy only: the safetensors files are written here (8-byte header length, JSON header,
little-endian data).
"""
from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

RAW_FORMAT = "unimem-raw/1"
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_ST_DTYPES = {np.dtype(np.float32): "F32", np.dtype(np.int64): "I64", np.dtype(np.uint8): "U8"}
REPO = Path(__file__).resolve().parents[2]


class UnimemWriterError(Exception):
    pass


def unimem_bin() -> str:
    env = os.environ.get("UNIMEM_BIN")
    if env:
        return env
    target = Path(os.environ.get("CARGO_TARGET_DIR") or REPO / "target")
    found = [p for p in (target / "release" / "unimem", target / "debug" / "unimem") if p.is_file()]
    if found:
        return str(max(found, key=lambda p: p.stat().st_mtime))  # the newest build
    exe = shutil.which("unimem")
    if exe:
        return exe
    raise UnimemWriterError("unimem binary not found: build it (cargo build), put it on PATH, or set UNIMEM_BIN")


def write_safetensors(path: Path, tensors: dict[str, np.ndarray], metadata: dict[str, str]) -> None:
    """Tensors in insertion order, contiguous; written to a temp file and renamed."""
    header: dict = {"__metadata__": metadata}
    blobs, off = [], 0
    for name, arr in tensors.items():
        arr = np.ascontiguousarray(arr)
        dt = _ST_DTYPES.get(arr.dtype)
        if dt is None:
            raise UnimemWriterError(f"tensor {name!r}: dtype {arr.dtype} not supported (float32, int64, uint8)")
        b = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {"dtype": dt, "shape": list(arr.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header, ensure_ascii=False).encode()
    h += b" " * (-len(h) % 8)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)
    os.replace(tmp, path)


class UnimemWriter:
    def __init__(self, root, version: str, fps: int, robot_type, features: dict, video_codec: str = "libsvtav1",
                 use_videos: bool = True, overwrite: bool = False, crf: int = 30, g: int = 2, preset=None,
                 chunks_size: int = 1000, data_files_size_in_mb: float = 100, video_files_size_in_mb: float = 200,
                 quiet: bool = True, stream: bool = True, max_pending: int = 2):
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise UnimemWriterError(f"{self.root} already exists (pass overwrite=True)")
        if not isinstance(fps, int) or fps <= 0:
            raise UnimemWriterError(f"fps must be a positive int, got {fps!r}")
        self.features = {}
        for name, ft in features.items():
            if name in INDEX_FEATURES:
                raise UnimemWriterError(f"feature {name!r} is added by the writer; do not declare it")
            self.features[name] = {"dtype": ft["dtype"], "shape": list(ft["shape"]), "names": ft.get("names"),
                                   **{k: v for k, v in ft.items() if k not in ("dtype", "shape", "names")}}
        self.cams = [k for k, f in self.features.items() if f["dtype"] in ("video", "image")]
        self.cols = [k for k in self.features if k not in self.cams]
        self.overwrite, self.quiet = overwrite, quiet
        self.bin = unimem_bin()
        self.root.parent.mkdir(parents=True, exist_ok=True)
        self.raw = Path(tempfile.mkdtemp(prefix=f".{self.root.name}.raw-", dir=self.root.parent))
        manifest = {
            "format": RAW_FORMAT, "codebase_version": version, "fps": fps, "robot_type": robot_type,
            "features": self.features,
            "options": {"video_codec": video_codec, "crf": crf, "g": g, "preset": preset, "use_videos": use_videos,
                        "chunks_size": chunks_size, "data_files_size_in_mb": data_files_size_in_mb,
                        "video_files_size_in_mb": video_files_size_in_mb},
        }
        (self.raw / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        self.episodes = 0
        self._done = False
        self.max_pending = max_pending
        self._proc = None
        if stream:
            self._log = tempfile.TemporaryFile()
            try:
                self._proc = subprocess.Popen(self._cmd() + ["--follow"], stdin=subprocess.PIPE,
                                              stdout=subprocess.PIPE, stderr=self._log)
            except OSError as e:
                self.abort()
                raise UnimemWriterError(f"cannot run {self.bin}: {e}") from e
            # the importer checks the manifest (version, features, codec, ffmpeg) before "ready"
            if self._proc.stdout.readline().strip() != b"ready":
                err = self._failure()
                self.abort()
                raise err

    def _cmd(self) -> list[str]:
        cmd = [self.bin, "import", "--raw", str(self.raw), "--out", str(self.root)]
        if self.overwrite:
            cmd.append("--overwrite")
        if self.quiet:
            cmd.append("--quiet")
        return cmd

    def _failure(self) -> UnimemWriterError:
        rc = self._proc.wait()
        self._log.seek(0)
        err = self._log.read().decode(errors="replace").strip()
        return UnimemWriterError(f"unimem import failed ({rc}): {err[-3000:]}")

    def _announce(self, line: str) -> None:
        try:
            self._proc.stdin.write((line + "\n").encode())
            self._proc.stdin.flush()
        except BrokenPipeError:
            raise self._failure() from None

    def _wait_pending(self, ep: int) -> None:
        """Back-pressure: at most max_pending episodes waiting for the importer."""
        old = self.raw / f"episode_{ep - self.max_pending - 1:06d}.safetensors"
        while ep > self.max_pending and old.exists():
            if self._proc.poll() is not None:
                raise self._failure()
            time.sleep(0.01)

    def add_episode(self, task: str, columns: dict, images: dict | None = None) -> int:
        """Stores one episode; the Rust writer validates everything again at finalize()."""
        if self._done:
            raise UnimemWriterError("writer already finalized")
        images = images or {}
        ep = self.episodes
        missing = [k for k in self.cols if k not in columns] + [k for k in self.cams if k not in images]
        extra = [k for k in columns if k not in self.cols] + [k for k in images if k not in self.cams]
        if missing or extra:
            raise UnimemWriterError(f"episode {ep}: missing {missing}, undeclared {extra}")
        tensors, meta, strings = {}, {"task": task}, {}
        for k in self.cols:
            ft = self.features[k]
            if ft["dtype"] == "string":  # not a tensor: a JSON list in the metadata
                strings[k] = [str(x) for x in np.asarray(columns[k]).reshape(-1)]
                meta[f"string:{k}"] = json.dumps(strings[k], ensure_ascii=False)
                continue
            if ft["dtype"] == "float32":
                arr = np.asarray(columns[k], dtype=np.float32)
            elif ft["dtype"] in ("int64", "int32"):
                arr = np.asarray(columns[k], dtype=np.int64)
            else:
                raise UnimemWriterError(f"feature {k!r}: dtype {ft['dtype']!r} not supported by unimem import")
            d = ft["shape"][0]
            arr = arr.reshape(len(arr), -1) if arr.ndim == 1 else arr
            if arr.ndim != 2 or arr.shape[1] != d:
                raise UnimemWriterError(f"episode {ep}: column {k!r} shape {arr.shape} != (T, {d})")
            tensors[k] = arr
        for k in self.cams:
            im = np.asarray(images[k])
            h, w, c = self.features[k]["shape"]
            if im.dtype != np.uint8 or im.ndim != 4 or im.shape[1:] != (h, w, c):
                raise UnimemWriterError(f"episode {ep}: camera {k!r} must be uint8 (T,{h},{w},{c}), got {im.dtype} {im.shape}")
            tensors[k] = im
        lengths = {k: len(v) for k, v in {**tensors, **strings}.items()}
        if len(set(lengths.values())) > 1:
            raise UnimemWriterError(f"episode {ep}: frame counts differ: {lengths}")
        if self._proc is not None:
            self._wait_pending(ep)
        name = f"episode_{ep:06d}.safetensors"
        write_safetensors(self.raw / name, tensors, meta)
        self.episodes += 1
        if self._proc is not None:
            self._announce(name)
        return ep

    def add_extra_file(self, rel: str, data: bytes) -> None:
        p = self.raw / "extra" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)

    def finalize(self) -> Path:
        if self._done:
            raise UnimemWriterError("writer already finalized")
        try:
            if not self.episodes:
                raise UnimemWriterError("no episodes were added")
            if self._proc is not None:
                self._announce("done")
                self._proc.stdin.close()
                if self._proc.wait() != 0:
                    raise self._failure()
            else:
                p = subprocess.run(self._cmd(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                if p.returncode != 0:
                    raise UnimemWriterError(f"unimem import failed ({p.returncode}): {p.stderr.strip()[-3000:]}")
        finally:
            self.abort()
        return self.root

    def abort(self) -> None:
        """Stops the importer without "done" (it writes nothing) and removes the raw folder."""
        if self._proc is not None:
            try:
                self._proc.stdin.close()
            except (BrokenPipeError, OSError):
                pass
            self._proc.wait()
            self._log.close()
            self._proc = None
        shutil.rmtree(self.raw, ignore_errors=True)
        self._done = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None and not self._done:
            self.abort()
        return False
