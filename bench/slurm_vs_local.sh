#!/usr/bin/env bash
# A session of N sim takes (default 10) reprocessed twice, in one run: with
# `polarig reconstruct --session --runner local` (this process, 2 threads) and
# through polarigd's slurm runner on a one-node cluster started here (one task
# per camera, 1 CPU each, as many at once as the node has CPUs). Prints both
# wall times, the scheduler's overhead per job (two ways, below), whether the
# maps are the same (map_diff: bytes, else within 1e-6), the load average
# before and after, and the niceness the jobs ran at.
# Needs root (slurmd) and slurm-wlm/munge. Run it niced on a shared machine:
#   sudo nice -n 10 bench/slurm_vs_local.sh [BUILD_DIR]   (docs/benchmarks.md "Slurm")
set -euo pipefail
cd "$(dirname "$0")/.."
bin=$(cd "${1:-build/release}/bin" && pwd)
takes=${TAKES:-10}
tmp=$(mktemp -d /tmp/polarig-slurm-bench.XXXXXX)
daemon=
cleanup() {
  if [ -n "$daemon" ]; then kill -TERM "$daemon" 2>/dev/null || true; wait "$daemon" 2>/dev/null || true; fi
  packaging/slurm/one-node-cluster.sh stop "$tmp/cluster" >/dev/null 2>&1 || true
  rm -rf "$tmp"
}
trap cleanup EXIT
trap 'echo "slurm_vs_local.sh: failed at line $LINENO" >&2; tail -n 5 "$tmp"/*.log >&2' ERR
now() { date +%s.%N; }
export POLARIG_SOCKET=$tmp/polarigd.sock
load_before=$(cut -d' ' -f1-3 /proc/loadavg)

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
# queue: a whole session is handed in at once (reconstruction.queue bounds
# the takes waiting for sbatch; beyond it they fail backlog_full).
rig["reconstruction"] = {"runner": "slurm", "queue": 100, "slurm": {"partition": "polarig", "cpus_per_task": 1,
    "poll_interval_s": 0.2, "polarig_command": sys.argv[4]}}
json.dump(rig, open(sys.argv[3], "w"))
PY
start_daemon "$tmp/capture.json" "$tmp/data"
"$bin/polarig" session open bench >/dev/null
# A take that does not end complete (a loaded machine can fail one) is shot again.
for i in $(seq "$takes"); do
  for attempt in 1 2 3; do
    if "$bin/polarig" --json capture start "take$i" --wait >"$tmp/take.json" 2>"$tmp/take.err" &&
      grep -q '"status":"complete"' "$tmp/take.json"; then
      break
    fi
    echo "take$i attempt $attempt did not complete: $(tail -n 2 "$tmp/take.err")" >&2
    [ "$attempt" = 3 ] && exit 1
  done
done
session=$("$bin/polarig" --json session get | python3 -c 'import json,sys; print(json.load(sys.stdin)["path"])')
"$bin/polarig" session close >/dev/null
stop_daemon
rel=${session#"$tmp/data/"}
cp -a "$tmp/data" "$tmp/slurm-data"
echo "captured $takes takes: $session" >&2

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

# 4. An empty job, five times one after the other, followed as polarigd
#    follows its jobs (scontrol every 0.05 s): submission to COMPLETED is what
#    a job costs the scheduler with no work in it. (`sbatch --wait` would add
#    its own 2 s polling.) And the niceness the jobs run at.
empty=()
for _ in 1 2 3 4 5; do
  t0=$(now)
  id=$(sbatch --parsable --partition=polarig --ntasks=1 --cpus-per-task=1 --output=/dev/null --wrap=true)
  for _ in $(seq 1200); do
    scontrol show job -o "$id" | grep -q "JobState=COMPLETED" && break
    sleep 0.05
  done
  empty+=("$(python3 -c "print($(now) - $t0)")")
done
sbatch --wait --parsable --partition=polarig --ntasks=1 --output="$tmp/nice.out" --wrap=nice >/dev/null
job_nice=$(cat "$tmp/nice.out")
packaging/slurm/one-node-cluster.sh stop "$tmp/cluster" >/dev/null

# 5. Same maps?
"$bin/map_diff" "$tmp/data" "$tmp/slurm-data" >"$tmp/diff.txt" && same=yes || same=no
grep -v "^within" "$tmp/diff.txt" | head -n 20

# Each camera task's own reconstruction time, from its log ("done in X s").
task_s=$(cat "$tmp"/slurm-data/"$rel"/takes/*/recon-jobs/*.log | awk '/^done in/ {s += $3; n++} END {print s, n}')
cameras=$(python3 -c "import json; print(len(json.load(open('$(ls -d "$session"/takes/*/ | head -1)take.json'))['cameras']))")
jobs=$((takes * cameras))
cpus=$(nproc)
load_after=$(cut -d' ' -f1-3 /proc/loadavg)
python3 - "$local_s" "$slurm_s" "$jobs" "$cpus" "$task_s" "$same" "$load_before" "$load_after" "$job_nice" \
  "$(nice)" "${empty[@]}" <<'PY'
import statistics, sys
a = sys.argv[1:]
local, slurm, jobs, cpus = float(a[0]), float(a[1]), int(a[2]), int(a[3])
task_sum, task_n = (float(x) for x in a[4].split())
same, load_before, load_after, job_nice, my_nice = a[5], a[6], a[7], a[8], a[9]
empty = [float(x) for x in a[10:]]
print(f"load average before {load_before}, after {load_after}; this script at nice {my_nice}, the jobs at nice {job_nice}")
print(f"local (one process, 2 threads):       {local:6.1f} s for {jobs} camera reconstructions")
print(f"slurm ({cpus} tasks at a time, 1 CPU each): {slurm:6.1f} s for {jobs} array tasks")
print(f"ratio slurm/local:                     {slurm / local:6.2f}")
# The node's task slots over the run, less the time the tasks spent in
# reconstructTake: the slot time each job cost beyond its work (process
# start, scheduling, polling), as this run spent it.
print(f"tasks' own reconstruction: {task_sum:.1f} s over {int(task_n)} tasks (mean {task_sum / task_n:.2f} s)")
print(f"overhead per job in this run: ({slurm:.1f} s x {cpus} slots - {task_sum:.1f} s) / {jobs} = "
      f"{(slurm * cpus - task_sum) / jobs:.2f} s")
print(f"empty job, submission to COMPLETED: median {statistics.median(empty):.2f} s "
      f"(of {', '.join(f'{x:.2f}' for x in empty)})")
print(f"maps the same (bytes, or within 1e-6): {same}")
PY
