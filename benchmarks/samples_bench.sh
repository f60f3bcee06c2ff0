#!/usr/bin/env bash
# Loader benchmark (issue 5): unimem samples vs the PyAV baseline on the same samples, in one command.
#   benchmarks/samples_bench.sh [DATASET] [BATCHES] [THREADS]
# DATASET defaults to out/labeled/xarm_tapscooppour_v21 (make it with `unimem label --task TapScoopPour`).
# Uses $UNIMEM (default target/release/unimem, else target/debug/unimem) and $PYTHON (default .venv/bin/python).
set -euo pipefail
DS=${1:-out/labeled/xarm_tapscooppour_v21}
BATCHES=${2:-10}
THREADS=${3:-2}
UNIMEM=${UNIMEM:-$( [ -x target/release/unimem ] && echo target/release/unimem || echo target/debug/unimem )}
PYTHON=${PYTHON:-.venv/bin/python}
PLANS=$(mktemp /tmp/unimem_plans.XXXXXX.jsonl)
trap 'rm -f "$PLANS"' EXIT
echo "== unimem ($UNIMEM, $THREADS threads): 224x224, 2 cameras, K=4, batch 44"
"$UNIMEM" samples --dataset "$DS" --task TapScoopPour --draws 0 --bench "$BATCHES" --threads "$THREADS" --plans-out "$PLANS" | grep '^bench'
echo "== PyAV baseline, same $(wc -l < "$PLANS") samples, 1 process"
"$PYTHON" benchmarks/samples_pyav_baseline.py "$DS" "$PLANS" --batch 44 --workers 1
echo "== PyAV baseline, $THREADS worker processes"
"$PYTHON" benchmarks/samples_pyav_baseline.py "$DS" "$PLANS" --batch 44 --workers "$THREADS"
