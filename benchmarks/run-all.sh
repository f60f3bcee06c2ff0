#!/usr/bin/env bash
# Every headline figure as a release-build ratio against the real peer, in one command (issue #21).
#   benchmarks/run-all.sh                  all benchmarks, then docs/benchmarks.md + docs/benchmarks.json
#   ONLY="stats loader" benchmarks/run-all.sh    a subset (the table is rebuilt from every result on hand)
# Builds unimem --release once, makes the benchmark datasets under out/bench/ when missing, and runs each
# benchmark script with its baseline in the same command, the two sides interleaved RUNS times (default 5):
#   label       unimem label vs the UniMem authors' labeler (their CLI)     benchmarks/label_vs_authors.sh
#   stats       unimem stats vs lerobot 0.6.1 recompute_stats, and a scan   benchmarks/stats_vs_lerobot.py
#   loader      unimem samples vs LeRobotDataset + DataLoader               benchmarks/loader_vs_lerobot.py
#   pi05_cpu    pi0.5 inference, Burn vs lerobot's PI05Pytorch             benchmarks/pi05_cpu_vs_torch.sh
#   train_step  LoRA training step, Burn vs PI05Pytorch + LoRA             benchmarks/train_step_vs_torch.sh
#   runtime     cached keyframes vs uncached and single frame               benchmarks/runtime_cached_vs_uncached.sh
# Results go to out/bench/results/<name>.json, logs beside them; benchmarks/report.py turns them into the
# table, marking figures that regressed against the committed docs/benchmarks.json.
# Env: RUNS (5), ONLY (all), UNIMEM_AUTHORS_REPO (a clone of github.com/losterberg3/unimem-vla-openpi;
# without it the label benchmark is recorded as skipped), PY312 (a Python 3.12 for the peers' venv).
# Run it on an otherwise idle machine: the load average before and after goes into the table.
# Not part of CI (it takes ~30-40 min on 2 cores, most of it the peers).
set -uo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-5}
ONLY=${ONLY:-label stats loader pi05_cpu train_step runtime}
export RUNS
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${UNIMEM_TARGET_DIR:-$HOME/.cache/unimem/target}}"
R=out/bench/results
mkdir -p "$R"
die() { echo "run-all: $*" >&2; exit 1; }
load() { cut -d' ' -f1-3 /proc/loadavg; }
LOAD_BEFORE=$(load)

echo "==> cargo build --release (unimem and the measuring examples)"
cargo build --release --locked -q --bins --example pi05_latency --example train_step || die "release build failed"
export BIN=$CARGO_TARGET_DIR/release/unimem
export BIN_DIR=$CARGO_TARGET_DIR/release/examples

# The peers: lerobot 0.6.1 + torch (Python >= 3.12) and the authors' labeler's imports, pinned.
VENV=.venv-parity312
if ! "$VENV/bin/python" -c "import lerobot, torch, datasets, cv2, imageio, pandas" 2>/dev/null \
   || [[ benchmarks/peers-requirements.txt -nt $VENV/.bench-installed ]]; then
  if [[ -z ${PY312:-} ]]; then
    # The first that runs: a pyenv shim is on PATH even where no global version selects 3.12.
    for c in $(command -v python3.12) "$HOME"/.pyenv/versions/3.12*/bin/python3.12; do
      "$c" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { PY312=$c; break; }
    done
  fi
  [[ -n ${PY312:-} && -x $PY312 ]] || die "the peers need Python 3.12 (lerobot 0.6 uses PEP 695): set PY312"
  [[ -x $VENV/bin/python ]] || { echo "==> $PY312 -m venv $VENV"; "$PY312" -m venv "$VENV" || die "venv failed"; }
  echo "==> pip install -r benchmarks/peers-requirements.txt (lerobot 0.6.1, torch 2.11: several GB once)"
  "$VENV/bin/pip" install -q --disable-pip-version-check -r benchmarks/peers-requirements.txt || die "pip install failed"
  touch "$VENV/.bench-installed"
fi
export PY=$VENV/bin/python
[[ -x .venv/bin/python ]] || die "no .venv (run ./setup.sh --install-only first)"

# Datasets, made once (tools/gen_samples.py is seeded: the same bytes every time).
gen() {  # name, extra gen_samples flags...
  local name=$1; shift
  [[ -f out/bench/$name/meta/info.json ]] && return 0
  echo "==> out/bench/$name"
  UNIMEM_BIN=$BIN .venv/bin/python tools/gen_samples.py --only xarm --out out/bench --name "$name" "$@" \
    || die "gen_samples $name failed"
}
for b in $ONLY; do
  case $b in
    stats) gen xarm_1000_v30 --episodes 1000 --frames 1200 --no-video --version v3.0 ;;
    loader)
      gen xarm_tapscooppour_v30 --version v3.0
      [[ -f out/labeled/xarm_tapscooppour_v30/meta/info.json ]] \
        || "$BIN" label --task TapScoopPour --dataset out/bench/xarm_tapscooppour_v30 \
             --out out/labeled/xarm_tapscooppour_v30 --overwrite -q || die "label for the loader dataset failed" ;;
  esac
done

failed=()
for b in $ONLY; do
  out=$R/$b.json log=$R/$b.log
  echo "==> $b ($(date +%H:%M:%S), load $(load)); log: $log"
  t0=$(date +%s)
  case $b in
    label) benchmarks/label_vs_authors.sh --out "$out" ;;
    stats) "$PY" benchmarks/stats_vs_lerobot.py --dataset out/bench/xarm_1000_v30 --cli --out "$out" ;;
    loader) "$PY" benchmarks/loader_vs_lerobot.py --dataset out/labeled/xarm_tapscooppour_v30 --out "$out" ;;
    pi05_cpu) THREADS=${THREADS:-1 2} ROUNDS=$RUNS OUT=$out benchmarks/pi05_cpu_vs_torch.sh tiny mid ;;
    train_step) benchmarks/train_step_vs_torch.sh --out "$out" ;;
    runtime) PY=.venv/bin/python benchmarks/runtime_cached_vs_uncached.sh --out "$out" ;;
    *) die "unknown benchmark '$b' (one of: label stats loader pi05_cpu train_step runtime)" ;;
  esac > "$log" 2>&1
  rc=$?
  tail -n 8 "$log"
  if ((rc != 0)); then
    failed+=("$b")
    .venv/bin/python - "$out" "$b" "$rc" "$log" <<'EOF'
import json, sys
out, name, rc, log = sys.argv[1:]
json.dump({"name": name, "failed": f"exit {rc}; see {log}"}, open(out, "w"))
EOF
  fi
  echo "    $b: $(( $(date +%s) - t0 )) s, rc $rc"
  # when and at which commit this benchmark ran: the table may carry it into later subset runs
  mkdir -p out/bench/meta
  .venv/bin/python - "out/bench/meta/$b.json" "$LOAD_BEFORE" <<'EOF'
import json, subprocess, sys, time
out, before = sys.argv[1:]
git = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True).stdout.strip()
# "dirty": uncommitted changes but this script's own outputs (a rerun right after a run is clean)
json.dump({"commit": git("rev-parse", "--short", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!docs/benchmarks.md", ":!docs/benchmarks.json")),
           "date": time.strftime("%Y-%m-%d %H:%M %Z"), "load_before": before}, open(out, "w"), indent=1)
EOF
done

.venv/bin/python - "$R/run.json" "$RUNS" "$LOAD_BEFORE" "$(load)" "$ONLY" <<'EOF'
import json, os, platform, subprocess, sys, time
out, runs, before, after, only = sys.argv[1:]
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
mem = next((int(l.split()[1]) for l in open("/proc/meminfo") if l.startswith("MemTotal")), 0) / 2**20
git = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True).stdout.strip()
json.dump({"machine": f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, {platform.system()} {platform.release()}",
           "commit": git("rev-parse", "--short", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!docs/benchmarks.md", ":!docs/benchmarks.json")),
           "date": time.strftime("%Y-%m-%d %H:%M %Z"), "runs": int(runs),
           "load_before": before, "load_after": after, "only": only.split()}, open(out, "w"), indent=1)
EOF
mkdir -p out/bench/meta && mv "$R/run.json" out/bench/meta/run.json
.venv/bin/python benchmarks/report.py "$R" --meta out/bench/meta/run.json || die "report failed"
((${#failed[@]} == 0)) || die "failed: ${failed[*]} (their logs are in $R/)"
