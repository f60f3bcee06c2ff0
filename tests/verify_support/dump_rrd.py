"""Dump an .rrd as JSON for the verify tests: per entity the components, row count, whether
static, and the (frame_index, text) of TextLog rows. Usage: dump_rrd.py FILE.rrd"""
import json
import sys

from rerun.experimental import RrdReader

reader = RrdReader(sys.argv[1])
ents = {}
for chunk in reader.stream():
    rb = chunk.to_record_batch()
    e = ents.setdefault(chunk.entity_path, {"components": [], "rows": 0, "static": False, "texts": [], "frames": [], "video_ts": [], "names": []})
    e["rows"] += rb.num_rows
    e["static"] = e["static"] or chunk.is_static
    for name in rb.schema.names:
        if ":" in name and name not in e["components"]:
            e["components"].append(name)
    frames = rb.column("frame_index").to_pylist() if "frame_index" in rb.schema.names else [None] * rb.num_rows
    e["frames"].extend(frames)
    if "VideoFrameReference:timestamp" in rb.schema.names:
        for v in rb.column("VideoFrameReference:timestamp").to_pylist():
            e["video_ts"].extend(v or [])
    if "SeriesLines:names" in rb.schema.names:
        for v in rb.column("SeriesLines:names").to_pylist():
            e["names"].extend(v or [])
    if "TextLog:text" in rb.schema.names:
        texts = rb.column("TextLog:text").to_pylist()
        for f, t in zip(frames, texts):
            for s in t or []:
                e["texts"].append([f, s])
bps = 0
try:
    bps = len(list(reader.blueprints()))
except Exception:
    pass
json.dump({"entities": ents, "blueprints": bps}, sys.stdout)
