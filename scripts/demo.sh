#!/usr/bin/env bash
# The main job: installs what is needed, builds, starts polarigd on the embedded
# simulated rig and captures one expression through the socket, so you watch
# the shots being taken and find the take on disk, then reconstructs its maps.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/install-deps.sh
./scripts/build.sh

BIN=build/release/bin
DATA=${POLARIG_DEMO_DATA:-$PWD/polarig-data}
RUN=$(mktemp -d /tmp/polarig-demo.XXXXXX)
export POLARIG_SOCKET=$RUN/polarigd.sock

"$BIN/polarigd" --storage "$DATA" --socket "$POLARIG_SOCKET" 2>"$RUN/polarigd.log" &
DAEMON=$!
stop() {
  kill -TERM "$DAEMON" 2>/dev/null && wait "$DAEMON" 2>/dev/null || true
}
trap stop EXIT

for _ in $(seq 100); do [ -S "$POLARIG_SOCKET" ] && break; sleep 0.05; done
if [ ! -S "$POLARIG_SOCKET" ]; then
  echo "demo: polarigd did not start:" >&2
  cat "$RUN/polarigd.log" >&2
  exit 1
fi

echo "== the rig"
"$BIN/polarig" rig info
"$BIN/polarig" devices list
echo
echo "== a session for subject 'emily', one expression, 15 shots"
"$BIN/polarig" session open emily --operator demo
"$BIN/polarig" capture start neutral --wait
echo
TAKE_DIR=$("$BIN/polarig" --json session get | python3 -c 'import json,sys; print(json.load(sys.stdin)["takes"][-1]["path"])')
"$BIN/polarig" session close
echo
echo "== the take on disk: $TAKE_DIR"
ls "$TAKE_DIR" "$TAKE_DIR/frames/"*
echo
echo "== reconstruction (offline, from the take on disk)"
"$BIN/polarig" reconstruct "$TAKE_DIR"
echo "normal and albedo maps: $TAKE_DIR/recon/cam0/ and $TAKE_DIR/recon/cam1/"
ls "$TAKE_DIR/recon/cam0"
echo
echo "daemon log: $RUN/polarigd.log"
