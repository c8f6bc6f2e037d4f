#!/usr/bin/env bash
# A session of N sim takes (default 10) reprocessed twice, in one run: with
# `polarig reconstruct --session --runner local` (this process, 2 threads) and
# through polarigd's slurm runner on a one-node cluster started here (one task
# per camera, 1 CPU each, as many at once as the node has CPUs). Prints both
# wall times, the scheduler's overhead per job, and whether the maps are the
# same bit for bit (cmp of every EXR). Needs root (slurmd) and slurm-wlm/munge.
# Usage: bench/slurm_vs_local.sh [BUILD_DIR] (docs/benchmarks.md "Slurm")
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${1:-build/release}/bin
takes=${TAKES:-10}
tmp=$(mktemp -d /tmp/polarig-slurm-bench.XXXXXX)
daemon=
cleanup() {
  if [ -n "$daemon" ]; then kill -TERM "$daemon" 2>/dev/null || true; wait "$daemon" 2>/dev/null || true; fi
  packaging/slurm/one-node-cluster.sh stop "$tmp/cluster" >/dev/null 2>&1 || true
  rm -rf "$tmp"
}
trap cleanup EXIT
now() { date +%s.%N; }
export POLARIG_SOCKET=$tmp/polarigd.sock

start_daemon() {  # CONFIG STORAGE
  "$bin/polarigd" --config "$1" --storage "$2" 2>>"$tmp/polarigd.log" &
  daemon=$!
  for _ in $(seq 1200); do "$bin/polarig" rig status >/dev/null 2>&1 && return 0; sleep 0.05; done
  echo "polarigd did not start"; tail "$tmp/polarigd.log"; exit 1
}
stop_daemon() { kill -TERM "$daemon"; wait "$daemon" || true; daemon=; }

# 1. Capture: the embedded rig without reconstruction after each take.
python3 - config/rig.sim.json "$tmp/capture.json" "$tmp/slurm.json" "$bin/polarig" <<'PY'
import json, sys
rig = json.load(open(sys.argv[1]))
rig["reconstruction"] = {"after_take": False}
json.dump(rig, open(sys.argv[2], "w"))
rig["reconstruction"] = {"runner": "slurm", "slurm": {"partition": "polarig", "cpus_per_task": 1,
    "poll_interval_s": 0.2, "polarig_command": sys.argv[4]}}
json.dump(rig, open(sys.argv[3], "w"))
PY
start_daemon "$tmp/capture.json" "$tmp/data"
"$bin/polarig" session open bench >/dev/null
for i in $(seq "$takes"); do "$bin/polarig" capture start "take$i" --wait >/dev/null; done
session=$("$bin/polarig" --json session get | python3 -c 'import json,sys; print(json.load(sys.stdin)["path"])')
"$bin/polarig" session close >/dev/null
stop_daemon
rel=${session#"$tmp/data/"}
cp -a "$tmp/data" "$tmp/slurm-data"
echo "captured $takes takes: $session"

# 2. Local.
t0=$(now)
"$bin/polarig" reconstruct --session "$session" --runner local --threads 2 >/dev/null 2>"$tmp/local.log"
local_s=$(python3 -c "print($(now) - $t0)")

# 3. Slurm, through polarigd.
conf=$(packaging/slurm/one-node-cluster.sh start "$tmp/cluster")
export SLURM_CONF=$conf
start_daemon "$tmp/slurm.json" "$tmp/slurm-data"
for _ in $(seq 600); do
  "$bin/polarig" --json rig status | grep -q '"slurm_storage_shared":true' && break; sleep 0.1
done
t0=$(now)
"$bin/polarig" reconstruct --session "$tmp/slurm-data/$rel" --runner slurm >/dev/null 2>"$tmp/slurm.log"
slurm_s=$(python3 -c "print($(now) - $t0)")
stop_daemon

# 4. Same maps?
differ=0 compared=0
while IFS= read -r f; do
  compared=$((compared + 1))
  cmp -s "$f" "$tmp/slurm-data/${f#"$tmp/data/"}" || { differ=$((differ + 1)); echo "differs: ${f#"$tmp/data/"}"; }
done < <(find "$tmp/data" -path '*/recon/*' -name '*.exr' | sort)
cameras=$(python3 -c "import json; print(len(json.load(open('$(ls -d "$session"/takes/*/ | head -1)take.json'))['cameras']))")
jobs=$((takes * cameras))
cpus=$(nproc)
python3 - "$local_s" "$slurm_s" "$jobs" "$cpus" "$compared" "$differ" <<'PY'
import sys
local, slurm, jobs, cpus, compared, differ = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
print(f"local (2 threads):           {local:6.1f} s for {jobs} camera reconstructions")
print(f"slurm ({cpus} tasks at a time):  {slurm:6.1f} s for {jobs} jobs (array tasks)")
print(f"ratio slurm/local:           {slurm / local:6.2f}")
# Same CPUs in both: what slurm takes beyond local, spread over its jobs
# and multiplied back by the tasks that ran side by side.
print(f"scheduler overhead per job:  {(slurm - local) * cpus / jobs:6.2f} s")
print(f"maps compared: {compared} EXR files, {differ} differ")
PY
