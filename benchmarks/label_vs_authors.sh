#!/usr/bin/env bash
# `unimem label` against the UniMem authors' own labeler (examples/xarm/label_dataset_xarm.py, task
# xarm10), both run as whole processes from their command lines on the same dataset (issue #21).
#
#   UNIMEM_AUTHORS_REPO=<clone of github.com/losterberg3/unimem-vla-openpi> \
#     benchmarks/label_vs_authors.sh [--out out/bench/label_authors.json]
#
# env: BIN  unimem binary (default $CARGO_TARGET_DIR or ~/.cache/unimem/target, release/unimem)
#      PY   Python with pandas, pyarrow, cv2, imageio, PIL (default .venv-parity312/bin/python)
#      RUNS timed runs of each side, interleaved (default 5)
#      EPISODES episodes of 1,200 frames (default 300)
#      YAW_OFFSET degrees added to the synthetic yaw before the recorder's mod 360 (default 180; see
#           benchmarks/to_authors_layout.py)
#
# Datasets are cached under out/bench/ (delete them to rebuild): xarm_<N>_v21 from tools/gen_samples.py
# and authors_xarm_<N>_v21[_yaw<deg>] converted to the authors' layout. The authors' script runs from a
# copy under out/bench/label_authors/ with one line added: `continue` before main()'s overlay-video part
# (the issue allows skipping the video); everything else runs as shipped. Without UNIMEM_AUTHORS_REPO
# the benchmark is skipped (exit 0, a JSON with "skipped").
set -euo pipefail
cd "$(dirname "$0")/.."
export LC_ALL=C   # EPOCHREALTIME with a '.' decimal point

die() { echo "label_vs_authors: $*" >&2; exit 2; }
usage() { sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; }

OUT=out/bench/label_authors.json
while (($#)); do
  case $1 in
    --out) [[ $# -ge 2 ]] || die "--out needs a path"; OUT=$2; shift 2 ;;
    --out=*) OUT=${1#--out=}; shift ;;
    -h|--help) usage; exit 0 ;;
    *) die "unknown argument '$1' (see --help)" ;;
  esac
done
BIN=${BIN:-${CARGO_TARGET_DIR:-$HOME/.cache/unimem/target}/release/unimem}
PY=${PY:-.venv-parity312/bin/python}
RUNS=${RUNS:-5}
EPISODES=${EPISODES:-300}
YAW_OFFSET=${YAW_OFFSET:-180}
[[ $RUNS =~ ^[1-9][0-9]*$ ]] || die "RUNS must be a positive integer, got '$RUNS'"
[[ $EPISODES =~ ^[1-9][0-9]*$ ]] || die "EPISODES must be a positive integer, got '$EPISODES'"
((EPISODES <= 1000)) || die "EPISODES must be at most 1000: the authors' CLI reads one chunk folder (1,000 episodes)"
[[ $YAW_OFFSET =~ ^-?[0-9]+([.][0-9]+)?$ ]] || die "YAW_OFFSET must be a number of degrees, got '$YAW_OFFSET'"
TITLE="unimem label vs the authors' labeler (xarm10, TapScoopPour)"
mkdir -p "$(dirname "$OUT")"

if [[ -z ${UNIMEM_AUTHORS_REPO:-} ]]; then
  reason="UNIMEM_AUTHORS_REPO is not set; get the authors' code with 'git clone https://github.com/losterberg3/unimem-vla-openpi' and export UNIMEM_AUTHORS_REPO=<that folder>"
  echo "label_vs_authors: skipped: $reason"
  printf '{"name": "label", "title": "%s", "skipped": "%s"}\n' "$TITLE" "$reason" > "$OUT"
  exit 0
fi
SCRIPT=$UNIMEM_AUTHORS_REPO/examples/xarm/label_dataset_xarm.py
[[ -f $SCRIPT ]] || die "UNIMEM_AUTHORS_REPO=$UNIMEM_AUTHORS_REPO has no examples/xarm/label_dataset_xarm.py (a clone of github.com/losterberg3/unimem-vla-openpi?)"
[[ -x $BIN ]] || die "no unimem binary at $BIN (cargo build --release, or set BIN)"
[[ -x $PY ]] || die "no Python at $PY (set PY to one with pandas, pyarrow, cv2, imageio, PIL)"
"$PY" -c "import cv2, imageio, PIL, pandas, pyarrow" 2>/dev/null \
  || die "$PY lacks one of cv2, imageio, PIL, pandas, pyarrow (the authors' script imports them all)"

D=out/bench
W=$D/label_authors
SRC=$D/xarm_${EPISODES}_v21
yaw_tag=$([[ $YAW_OFFSET == 180 ]] && echo "" || echo "_yaw${YAW_OFFSET}")
AUTH=$D/authors_xarm_${EPISODES}_v21$yaw_tag
mkdir -p "$W"

# 1. datasets (cached)
if [[ ! -f $SRC/meta/info.json ]]; then
  echo "making $SRC (tools/gen_samples.py)"
  UNIMEM_BIN="$BIN" "$PY" tools/gen_samples.py --only xarm --out "$D" --name "$(basename "$SRC")" \
    --episodes "$EPISODES" --frames 1200 --no-video --version v2.1 --overwrite >/dev/null
fi
if [[ ! -f $AUTH/meta/info.json ]]; then
  echo "making $AUTH (authors' layout)"
  "$PY" benchmarks/to_authors_layout.py "$SRC" "$AUTH" --episodes "$EPISODES" --yaw-offset "$YAW_OFFSET" --overwrite >/dev/null
fi

# The one patch: skip the overlay video. Anchored on main()'s 8-space-indented `grip = gripper(df)`,
# the first line of the per-episode overlay block; a changed script must fail here, not silently
# time something else.
PATCHED=$W/label_dataset_xarm_novideo.py
ANCHOR='        grip = gripper(df)'
hits=$(grep -n -x -F "$ANCHOR" "$SCRIPT" | cut -d: -f1 || true)
main_at=$(grep -n -E '^def main\(' "$SCRIPT" | cut -d: -f1 || true)
[[ -n $hits && $(wc -l <<<"$hits") -eq 1 ]] \
  || die "patch anchor '$ANCHOR' found $(grep -c -x -F "$ANCHOR" "$SCRIPT" || true) times in $SCRIPT (expected once); the script changed, update the patch"
[[ -n $main_at && $hits -gt $main_at ]] || die "patch anchor at line $hits of $SCRIPT is not inside main(); update the patch"
awk -v a="$ANCHOR" '$0 == a { print "        continue  # benchmark patch: overlay video skipped" } { print }' "$SCRIPT" > "$PATCHED"
AUTHORS_COMMIT=$(git -C "$UNIMEM_AUTHORS_REPO" rev-parse HEAD 2>/dev/null || echo unknown)

# 2. timed runs, interleaved so that drift on a shared machine hits both sides alike
: > "$W/times.tsv"
LOAD_BEFORE=$(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null || echo unknown)
for ((r = 1; r <= RUNS; r++)); do
  rm -rf "$W/authors_run" "$W/unimem_out" "$W/videos"
  cp -r "$AUTH" "$W/authors_run"   # the authors' script rewrites its input; the copy is not timed
  t0=$EPOCHREALTIME
  "$PY" "$PATCHED" --dataset-root "$W/authors_run/data/chunk-000" --task-name xarm10 \
    --episode-start 0 --episode-end "$EPISODES" --write-parquet --output-dir "$W/videos" > "$W/authors.log" 2>&1 \
    || die "the authors' script failed (run $r); see $W/authors.log"
  t1=$EPOCHREALTIME
  "$BIN" label --task TapScoopPour --labeler xarm_authors --dataset "$AUTH" --out "$W/unimem_out" -q \
    > "$W/unimem.log" 2>&1 || die "unimem label failed (run $r); see $W/unimem.log"
  t2=$EPOCHREALTIME
  "$BIN" bench label --dataset "$AUTH" --task TapScoopPour --repeat 1 --json > "$W/bench_$r.json" \
    || die "unimem bench label failed (run $r)"
  printf '%s\t%s\t%s\t%s\n' "$r" "$t0" "$t1" "$t2" >> "$W/times.tsv"
  echo "run $r/$RUNS done"
done

LOAD_AFTER=$(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null || echo unknown)
HOST="$(nproc) cores, load average $LOAD_BEFORE before the runs, $LOAD_AFTER after; $("$BIN" --version 2>/dev/null || echo unimem)"

# 3-5. agreement, JSON, summary
"$PY" - "$W" "$AUTH" "$OUT" "$EPISODES" "$RUNS" "$TITLE" "$AUTHORS_COMMIT" "$YAW_OFFSET" "${BIN/#$HOME/\~}" "$HOST" <<'PY'
import json, re, statistics, sys
from pathlib import Path
import numpy as np
import pyarrow.parquet as pq

W, AUTH, OUT = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
episodes, runs, title, commit, yaw_offset, bin_, host = (int(sys.argv[4]), int(sys.argv[5]), *sys.argv[6:11])
EVENTS = ["tap", "grab", "scoop", "pour", "place"]   # TapScoopPour's names; the authors' log uses the same

peer_s, ours_s = [], []
for line in (W / "times.tsv").read_text().splitlines():
    _, t0, t1, t2 = line.split("\t")
    peer_s.append(float(t1) - float(t0))
    ours_s.append(float(t2) - float(t1))
benches = [json.loads((W / f"bench_{r}.json").read_text()) for r in range(1, runs + 1)]
scan_s = [b["bare_scan_signal_columns_s"] for b in benches]
write_s = [b["label_and_write_s"] for b in benches]
nowrite_s = [b["label_s"] for b in benches]
signal_cols = benches[0]["signal_columns"]

def parquet_of(root: Path, ep: int) -> Path:
    info = json.loads((root / "meta" / "info.json").read_text())
    chunk = ep // int(info.get("chunks_size", 1000))
    return root / info["data_path"].format(episode_chunk=chunk, episode_index=ep)

# Per-frame agreement: the authors' rewritten parquet (last run) against unimem's output dataset.
frames = eq_lab = eq_hist = 0
first_lab = first_hist = None
for ep in range(episodes):
    a = pq.read_table(parquet_of(W / "authors_run", ep), columns=["labels", "phase_history"])
    u = pq.read_table(parquet_of(W / "unimem_out", ep), columns=["labels", "phase_history"])
    if a.num_rows != u.num_rows:
        sys.exit(f"episode {ep}: the authors wrote {a.num_rows} rows, unimem {u.num_rows}")
    al, ul = np.asarray(a["labels"].to_pylist()), np.asarray(u["labels"].to_pylist())
    ah, uh = a["phase_history"].to_pylist(), u["phase_history"].to_pylist()
    ml = al == ul
    mh = np.fromiter((x == y for x, y in zip(ah, uh)), bool, len(ah))
    frames += len(al); eq_lab += int(ml.sum()); eq_hist += int(mh.sum())
    if first_lab is None and not ml.all():
        f = int(np.argmin(ml)); first_lab = {"episode": ep, "frame": f, "authors": int(al[f]), "unimem": int(ul[f])}
    if first_hist is None and not mh.all():
        f = int(np.argmin(mh)); first_hist = {"episode": ep, "frame": f, "authors": ah[f], "unimem": uh[f]}

# Event triggers: the authors print them per episode, unimem writes meta/events.jsonl.
authors_ev, ep = {}, None
for line in (W / "authors.log").read_text().splitlines():
    m = re.match(r"\[ep (\d+)\]", line)
    if m:
        ep = int(m.group(1)); continue
    m = re.match(r"\s+events: (.*) \(n=\d+\)", line)
    if m and ep is not None:
        authors_ev[ep] = {k: (None if v == "None" else int(v)) for k, v in re.findall(r"(\w+)=(\w+)", m.group(1))}
unimem_ev = {e: dict.fromkeys(EVENTS) for e in range(episodes)}
for line in (W / "unimem_out" / "meta" / "events.jsonl").read_text().splitlines():
    r = json.loads(line)
    unimem_ev[r["episode_index"]].setdefault(r["event"], None)
    if unimem_ev[r["episode_index"]][r["event"]] is None:
        unimem_ev[r["episode_index"]][r["event"]] = r["trigger"]
if len(authors_ev) != episodes:
    sys.exit(f"the authors' log reports events for {len(authors_ev)} of {episodes} episodes; see {W / 'authors.log'}")
ev_equal = {k: sum(authors_ev[e].get(k) == unimem_ev[e].get(k) for e in range(episodes)) / episodes for k in EVENTS}
found_a = {k: sum(authors_ev[e].get(k) is not None for e in range(episodes)) for k in EVENTS}
found_u = {k: sum(unimem_ev[e].get(k) is not None for e in range(episodes)) for k in EVENTS}
first_ev = next(({"episode": e, "event": k, "authors": authors_ev[e].get(k), "unimem": unimem_ev[e].get(k)}
                 for e in range(episodes) for k in EVENTS if authors_ev[e].get(k) != unimem_ev[e].get(k)), None)

med = statistics.median
r = lambda xs: [round(x, 4) for x in xs]
info = json.loads((AUTH / "meta" / "info.json").read_text())
scan_name = f"bare parquet scan ({', '.join(signal_cols)}; arrow-rs, unimem bench label, same process)"
rows = [
    {"metric": "whole process", "ours": "unimem label (release)",
     "peer": "authors' label_dataset_xarm.py xarm10 --write-parquet (overlay video skipped)",
     "ours_s": r(ours_s), "peer_s": r(peer_s), "goal_speedup": 50.0},
    {"metric": "vs bare scan of the columns read", "ours": "unimem label, no write, in process (unimem bench label)",
     "peer": scan_name, "ours_s": r(nowrite_s), "peer_s": r(scan_s), "goal_speedup": 0.5},
    # Writing copies every column of the dataset, so a scan of the three signal columns is no bound for
    # it; the row shows what the write costs, with no goal of its own.
    {"metric": "label + write vs bare scan of the columns read",
     "ours": "unimem label + write, in process (unimem bench label)",
     "peer": scan_name, "ours_s": r(write_s), "peer_s": r(scan_s), "goal_speedup": None},
]
checks = {
    "frames_equal_labels": eq_lab / frames, "frames_equal_history": eq_hist / frames,
    "first_label_difference": first_lab, "first_history_difference": first_hist,
    "episodes_events_equal": ev_equal, "first_event_difference": first_ev,
    "events_found_authors": found_a, "events_found_unimem": found_u,
}
notes = [
    "patch: the authors' script runs from a copy with one added line, `continue` before main()'s "
    "`grip = gripper(df)`, so it skips rendering the per-episode overlay video; labeling, the parquet "
    "rewrite and the meta/info.json + episodes_stats.jsonl patch run as shipped",
    f"authors' repository commit {commit}; unimem binary {bin_}",
    "dataset: tools/gen_samples.py --only xarm --frames 1200 --no-video --version v2.1, converted by "
    "benchmarks/to_authors_layout.py to the authors' recorder layout (state xyz mm + rpy rad with roll, yaw "
    f"mod 360; gripper_position; actions; human_event); synthetic yaw turned by {yaw_offset} deg first",
    "each authors' run works on a fresh untimed copy of the dataset (it rewrites parquet in place); "
    "unimem label reads the same dataset and writes a new one to a fresh folder each run",
    f"unimem label whole process: median {med(ours_s):.3f} s = {med(ours_s) / med(scan_s):.2f}x the bare scan",
    f"agreement compares the last run's outputs; unimem threads: {benches[0].get('threads')}",
    f"host: {host}",
]
res = {"name": "label", "title": title, "dataset": str(AUTH), "episodes": episodes,
       "frames": int(info["total_frames"]), "runs": runs, "rows": rows, "checks": checks, "notes": notes}
OUT.write_text(json.dumps(res, indent=2) + "\n")

print(f"{title}: {episodes} episodes, {info['total_frames']} frames, {runs} runs")
for row in rows:
    o, p = row["ours_s"], row["peer_s"]
    sp = med(p) / med(o)
    print(f"  {row['metric']}:")
    print(f"    ours  {row['ours']:<58} median {med(o):8.3f} s  min {min(o):8.3f}  max {max(o):8.3f}")
    print(f"    peer  {row['peer'][:58]:<58} median {med(p):8.3f} s  min {min(p):8.3f}  max {max(p):8.3f}")
    g = row["goal_speedup"]
    print(f"    speedup {sp:.2f}x" + ("" if g is None else f" (goal {g}x: {'met' if sp >= g else 'NOT met'})"))
print(f"  agreement: labels {eq_lab / frames:.6f}, phase_history {eq_hist / frames:.6f} of {frames} frames")
if first_lab: print(f"    first label difference: {first_lab}")
if first_hist: print(f"    first history difference: {first_hist}")
print("  event triggers equal per episode: " + ", ".join(f"{k} {v:.3f}" for k, v in ev_equal.items()))
print(f"  wrote {OUT}")
PY
