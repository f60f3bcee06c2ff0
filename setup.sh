#!/usr/bin/env bash
# One command on a fresh machine: installs everything unimem and its tests need, builds it, and
# runs the main job on the bundled data-samples.
#   ./setup.sh                 install + build + main job
#   ./setup.sh --install-only  install + build (what CI uses before the tests)
set -euo pipefail
cd "$(dirname "$0")"
install_only=0
[[ "${1:-}" == "--install-only" ]] && install_only=1

# Debian packages: FFmpeg dev libraries (video decoding), clang for bindgen, ffmpeg CLI for test videos,
# chromium for the browser test of the `unimem mark` page (playwright drives it; its own browser download is not used).
pkgs=(pkg-config clang libclang-dev libavcodec-dev libavformat-dev libswscale-dev libavutil-dev ffmpeg libegl1 libegl-mesa0 chromium)
missing=()
for p in "${pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if ((${#missing[@]})); then
  echo "==> apt-get install ${missing[*]}"
  SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# Python peers used by the tests (pyarrow + PyAV read what unimem writes, as lerobot does; playwright drives chromium).
if [[ ! -x .venv/bin/python ]]; then
  echo "==> python venv .venv"
  python3 -m venv .venv
fi
if ! .venv/bin/python -c "import numpy, pyarrow, av, playwright" 2>/dev/null || [[ tests/py/requirements.txt -nt .venv/.installed ]]; then
  .venv/bin/pip install -q --disable-pip-version-check -r tests/py/requirements.txt
  touch .venv/.installed
fi
# rerun-sdk prints an analytics banner on first use; the verify tests run its CLI.
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true

# The robosuite tasks (sim/): their own venv, because robosuite's pins clash with the test peers'.
# --no-deps: robosuite 1.5.2 pulls mink, which declares numpy<2 but is only used by an optional IK.
if [[ ! -x sim/.venv/bin/python ]]; then
  echo "==> python venv sim/.venv (robosuite 1.5.2, mujoco 3.3.7)"
  python3 -m venv sim/.venv
fi
if ! sim/.venv/bin/python -c "import robosuite, mujoco, unimem_sim" 2>/dev/null || [[ sim/requirements.lock -nt sim/.venv/.installed ]]; then
  sim/.venv/bin/pip install -q --disable-pip-version-check --no-deps -r sim/requirements.lock
  sim/.venv/bin/pip install -q --disable-pip-version-check --no-deps -e sim
  touch sim/.venv/.installed
fi

# The official openpi-client (the `unimem serve` tests): its own venv, because it needs numpy<2.
if [[ ! -x .venv-openpi/bin/python ]]; then
  echo "==> python venv .venv-openpi (openpi-client 0.1.2)"
  python3 -m venv .venv-openpi
fi
if ! .venv-openpi/bin/python -c "import openpi_client" 2>/dev/null || [[ tests/py/openpi-requirements.txt -nt .venv-openpi/.installed ]]; then
  .venv-openpi/bin/pip install -q --disable-pip-version-check --no-deps -r tests/py/openpi-requirements.txt
  touch .venv-openpi/.installed
fi

# rust-toolchain.toml pins 1.95.0. Where rustup has no toolchain of that name but its default one is
# 1.95.0 (the machines here: no toolchain can be downloaded), register the default under that name.
if command -v rustup >/dev/null 2>&1 && ! (cd / && rustup run 1.95.0 rustc --version >/dev/null 2>&1); then
  if [[ "$(cd / && rustc --version)" == "rustc 1.95.0 "* ]]; then
    echo "==> rustup toolchain link 1.95.0 (the default toolchain is that version)"
    rustup toolchain link 1.95.0 "$(cd / && rustc --print sysroot)"
  fi
fi

# A cargo target folder outside the clone is reused when present (cold builds take ~15 min on 2 cores).
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${UNIMEM_TARGET_DIR:-$HOME/.cache/unimem/target}}"
mkdir -p "$CARGO_TARGET_DIR"
echo "==> cargo build (target: $CARGO_TARGET_DIR)"
cargo build --locked --bins --tests -q

((install_only)) && exit 0
bin="$CARGO_TARGET_DIR/debug/unimem"
echo "==> main job on data-samples/: label both bundled datasets, score them against their true events"
"$bin" info
"$bin" label --task TapScoopPour --overwrite
"$bin" label --task TapScoopPour --truth data-samples/xarm_tapscooppour_v21/true_events.json -q
"$bin" label --task UpDown --dataset data-samples/panda_sim_v30 --overwrite
"$bin" label --task UpDown --dataset data-samples/panda_sim_v30 --truth data-samples/panda_sim_v30/true_events.json -q
for ds in data-samples/*/; do
  "$bin" stats --dataset "$ds" --out "out/stats/$(basename "$ds")" -q
done
"$bin" verify -q
"$bin" verify --dataset out/labeled/panda_sim_v30 --task UpDown -q
echo "==> train the tiny model on the labeled xArm sample (about a minute on 2 cores), export its bundle"
"$bin" train --config configs/tiny-cpu.yaml --overwrite -q
"$bin" export --checkpoint out/train/tiny-cpu --out out/bundles/tiny-cpu --overwrite
"$bin" train --config configs/tiny-cpu-updown.yaml --overwrite -q
"$bin" export --checkpoint out/train/tiny-cpu-updown --out out/bundles/tiny-cpu-updown --overwrite
echo "==> labeled datasets are in out/labeled/; stats in out/stats/; Rerun recordings of the labels in out/verify/;"
echo "    training runs (metrics.jsonl, curves.png, eval/, checkpoints/) in out/train/; bundles in out/bundles/"
echo "    (serve one: $bin serve --bundle out/bundles/tiny-cpu; deploy: docs/deploy.md)"
