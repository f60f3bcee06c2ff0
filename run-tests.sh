#!/usr/bin/env bash
# The whole test suite: Rust unit + integration tests (which also run the Python peer checks).
set -euo pipefail
cd "$(dirname "$0")"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${UNIMEM_TARGET_DIR:-$HOME/.cache/unimem/target}}"
export UNIMEM_PYTHON="${UNIMEM_PYTHON:-$PWD/.venv/bin/python}"
cargo test --locked -q -- --test-threads 2 "$@"
