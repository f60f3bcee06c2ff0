#!/usr/bin/env bash
# PNG of what a person sees when opening a `unimem verify` recording, without a display: the
# Rerun web viewer of the crate's version served locally, rendered by headless Chromium.
# Needs: apt-get install chromium; node + npm (playwright-core is installed into ~/.cache).
# Usage: tools/verify_screenshot.sh FILE.rrd OUT.png [WAIT_MS]
set -euo pipefail
rrd=$1; out=$2; wait_ms=${3:-90000}
here=$(cd "$(dirname "$0")/.." && pwd)
rerun=${UNIMEM_RERUN:-$here/.venv/bin/rerun}
pw=${HOME}/.cache/unimem/playwright
[ -d "$pw/node_modules/playwright-core" ] || (mkdir -p "$pw" && cd "$pw" && npm install --silent playwright-core@1)
# Own process group: the pip `rerun` is a Python wrapper whose viewer child would outlive it.
setsid "$rerun" --serve-web --web-viewer-port 9090 --port 9877 "$rrd" > /dev/null 2>&1 &
server=$!
trap 'kill -- -$server 2>/dev/null || true' EXIT
for _ in $(seq 50); do curl -sf http://127.0.0.1:9090 > /dev/null && break; sleep 0.2; done
NODE_PATH=$pw/node_modules node "$here/tools/verify_screenshot.js" \
  "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9877%2Fproxy" "$out" "$wait_ms"
echo "wrote $out"
