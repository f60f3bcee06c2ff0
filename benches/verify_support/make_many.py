"""Build a v2.1 dataset of N episodes by cycling the bundled xArm sample's episodes (data rows
re-indexed, mp4 files copied), for timing `unimem verify` on many episodes.
Usage: make_many.py SRC DST N   (needs pyarrow, e.g. the rerun-sdk venv)"""
import json
import shutil
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

src, dst, n = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
if dst.exists():
    shutil.rmtree(dst)
(dst / "meta").mkdir(parents=True)
info = json.loads((src / "meta/info.json").read_text())
eps = [json.loads(l) for l in (src / "meta/episodes.jsonl").read_text().splitlines() if l.strip()]
stats = [json.loads(l) for l in (src / "meta/episodes_stats.jsonl").read_text().splitlines() if l.strip()]
cams = [k for k, v in info["features"].items() if v["dtype"] == "video"]
out_eps, out_stats, index = [], [], 0
for e in range(n):
    s = e % len(eps)
    t = pq.read_table(src / f"data/chunk-000/episode_{s:06d}.parquet")
    rows = t.num_rows
    t = t.set_column(t.schema.get_field_index("episode_index"), "episode_index", pa.array([e] * rows, pa.int64()))
    t = t.set_column(t.schema.get_field_index("index"), "index", pa.array(range(index, index + rows), pa.int64()))
    p = dst / f"data/chunk-{e // 1000:03d}/episode_{e:06d}.parquet"
    p.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(t, p)
    for c in cams:
        v = dst / f"videos/chunk-{e // 1000:03d}/{c}/episode_{e:06d}.mp4"
        v.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / f"videos/chunk-000/{c}/episode_{s:06d}.mp4", v)
    out_eps.append(dict(eps[s], episode_index=e))
    st = json.loads(json.dumps(stats[s]))
    st["episode_index"] = e
    for k in ("episode_index", "index"):
        if k in st["stats"]:
            lo, hi = (e, e) if k == "episode_index" else (index, index + rows - 1)
            st["stats"][k].update(min=[lo], max=[hi], mean=[(lo + hi) / 2])
    out_stats.append(st)
    index += rows
info.update(total_episodes=n, total_frames=index, total_videos=n * len(cams), splits={"train": f"0:{n}"})
(dst / "meta/info.json").write_text(json.dumps(info, indent=4))
(dst / "meta/episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in out_eps))
(dst / "meta/episodes_stats.jsonl").write_text("".join(json.dumps(x) + "\n" for x in out_stats))
shutil.copyfile(src / "meta/tasks.jsonl", dst / "meta/tasks.jsonl")
print(f"wrote {dst}: {n} episodes, {index} frames")
