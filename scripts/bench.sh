#!/usr/bin/env bash
# Builds the release preset and prints the benchmark figures (docs/benchmarks.md).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/build.sh
echo "== sequencer timing"
build/release/bin/sequencer_bench --takes "${TAKES:-20}"
echo
echo "== frame path"
build/release/bin/frame_path_bench --gib "${GIB:-2}" --rounds "${ROUNDS:-3}"
echo
echo "== polarigd under 64 clients, and with 8 WebSocket viewers (issue 12)"
build/release/bin/load_bench --takes "${LOAD_TAKES:-10}" --ws-viewers "${LOAD_VIEWERS:-8}"
echo
echo "== sim rendering, ellipsoid vs face"
build/release/bin/sim_render_bench --rounds "${SIM_ROUNDS:-3}" --frames "${SIM_FRAMES:-30}"
echo
echo "== geometry (refinement of 1 MP; a 2 x 12 MP take's geometry)"
build/release/bin/geometry_bench --runs "${GEOMETRY_RUNS:-3}"
