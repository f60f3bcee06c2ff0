#!/usr/bin/env bash
# The whole test suite: Rust unit + integration tests (which also run the Python peer checks).
set -euo pipefail
cd "$(dirname "$0")"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${UNIMEM_TARGET_DIR:-$HOME/.cache/unimem/target}}"
export UNIMEM_PYTHON="${UNIMEM_PYTHON:-$PWD/.venv/bin/python}"
export UNIMEM_XARM_PYTHON="${UNIMEM_XARM_PYTHON:-$UNIMEM_PYTHON}"
cargo test --locked -q -- --test-threads 2 "$@"
# The Python tools (the writer client of `unimem import`, data-samples generator, lerobot-style checker) have their own suite.
"$UNIMEM_PYTHON" tests/py/test_py_tools.py
# The `unimem mark` page in headless chromium, driven by playwright (skipped, saying so, where chromium is absent).
"$UNIMEM_PYTHON" tests/py/test_mark_page.py
# The robosuite tasks, demonstrators, scoring and harness (headless MuJoCo on EGL).
(cd sim && MUJOCO_GL="${MUJOCO_GL:-egl}" .venv/bin/python -m pytest -q -p no:cacheprovider tests)
