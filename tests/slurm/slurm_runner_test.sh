#!/usr/bin/env bash
# A take through the slurm runner on a one-node cluster started here:
#  1. polarigd's storage probe job passes (slurm_storage_shared);
#  2. a take is reconstructed by a job array, one task per camera, and its qc
#     says done with the job ids; the maps are those `polarig reconstruct`
#     makes on this host, byte for byte;
#  3. a camera task that fails (a fault in the command, once) is resubmitted
#     and the take still completes, with two job ids and the failed log kept;
#  4. a polarigd stopped while a take's jobs run finds them again from
#     take.json after a restart and records their outcome;
#  5. a camera that fails every time ends the take "failed" with its log's last lines.
# Usage: slurm_runner_test.sh POLARIGD POLARIG SOURCE_DIR
set -euo pipefail
polarigd=$1
polarig=$2
src=$3
tmp=$(mktemp -d /tmp/polarig-slurm.XXXXXX)
daemon=
cleanup() {
  if [ -n "$daemon" ]; then kill -TERM "$daemon" 2>/dev/null || true; wait "$daemon" 2>/dev/null || true; fi
  "$src/packaging/slurm/one-node-cluster.sh" stop "$tmp/cluster" || true
  rm -rf "$tmp"
}
trap cleanup EXIT
fail() { echo "FAIL: $*"; [ -f "$tmp/polarigd.log" ] && tail -n 40 "$tmp/polarigd.log"; exit 1; }

set +e
conf=$("$src/packaging/slurm/one-node-cluster.sh" start "$tmp/cluster")
rc=$?
set -e
[ "$rc" -eq 0 ] || exit "$rc"
export SLURM_CONF=$conf
echo "cluster up: $SLURM_CONF"

# The command the tasks run: polarig, except that a camera named in
# $tmp/fail-<camera> fails (once, or always with "always" in the file).
cat >"$tmp/polarig-on-node" <<WRAP
#!/bin/sh
marker=$tmp/fail-\$4
if [ -e "\$marker" ]; then
  if ! grep -q always "\$marker"; then rm -f "\$marker"; fi
  echo "injected failure for \$4" >&2
  exit 3
fi
[ -e $tmp/slow ] && sleep 3
exec $polarig "\$@"
WRAP
chmod +x "$tmp/polarig-on-node"

python3 - "$src/config/rig.sim.json" "$tmp/rig.json" "$tmp/polarig-on-node" <<'PY'
import json, sys
rig = json.load(open(sys.argv[1]))
rig["name"] = "slurm-test-rig"
rig["reconstruction"] = {"runner": "slurm", "slurm": {
    "partition": "polarig", "cpus_per_task": 1, "time_limit": "00:10:00", "max_retries": 1,
    "poll_interval_s": 0.25, "polarig_command": sys.argv[3], "probe_timeout_s": 60}}
json.dump(rig, open(sys.argv[2], "w"), indent=2)
PY
export POLARIG_SOCKET=$tmp/polarigd.sock
start_daemon() {
  "$polarigd" --config "$tmp/rig.json" --storage "$tmp/data" --log-level debug 2>>"$tmp/polarigd.log" &
  daemon=$!
  for _ in $(seq 1200); do [ -S "$POLARIG_SOCKET" ] && "$polarig" rig status >/dev/null 2>&1 && return 0; sleep 0.05; done
  fail "polarigd did not start"
}
stop_daemon() {
  kill -TERM "$daemon"
  wait "$daemon" || fail "polarigd did not stop cleanly"
  daemon=
}
counter() { "$polarig" --json rig status | python3 -c "import json,sys; print(json.load(sys.stdin)['counters'].get('$1'))"; }
qc() { python3 -c "import json,sys; q=json.load(open('$1/take.json'))['qc']; print(q$2)"; }
wait_qc_final() {  # TAKE_DIR SECONDS
  for _ in $(seq $(( $2 * 10 ))); do
    state=$(qc "$1" ".get('state')")
    [ "$state" != pending ] && return 0
    sleep 0.1
  done
  fail "qc of $1 still pending after $2 s: $(qc "$1" "")"
}

start_daemon
for _ in $(seq 600); do [ "$(counter slurm_storage_shared)" = True ] && break; sleep 0.1; done
[ "$(counter slurm_storage_shared)" = True ] || fail "the storage probe did not pass: $(counter slurm_storage_shared)"
echo "1. storage probe passed"

"$polarig" session open slurm-test >/dev/null
take_path() { "$polarig" --json session get | python3 -c 'import json,sys; print(json.load(sys.stdin)["takes"][-1]["path"])'; }

# 2. A take through the cluster.
t0=$(date +%s.%N)
"$polarig" capture start first --wait --recon-wait 120 >"$tmp/first.out" || fail "take 1: $(cat "$tmp/first.out")"
take1=$(take_path)
wait_qc_final "$take1" 120
[ "$(qc "$take1" "['state']")" = done ] || fail "take 1 qc: $(qc "$take1" "")"
[ "$(qc "$take1" "['runner']")" = slurm ] || fail "take 1 qc has no runner slurm"
[ "$(qc "$take1" "['job_ids'].__len__()")" = 1 ] || fail "take 1: $(qc "$take1" "['job_ids']")"
ls "$take1/recon-jobs/"*_0.log "$take1/recon-jobs/"*_1.log >/dev/null || fail "no task logs"
echo "2. take 1 reconstructed by job $(qc "$take1" "['job_ids'][0]") in $(qc "$take1" "['seconds']") s (capture+recon $(python3 -c "print(round($(date +%s.%N) - $t0, 1))") s)"
cp -r "$take1" "$tmp/local-copy"
rm -rf "$tmp/local-copy/recon"
"$polarig" reconstruct "$tmp/local-copy" --threads 1 >/dev/null
for cam in cam0 cam1; do
  for f in normal_diffuse.exr normal_specular.exr albedo_diffuse.exr albedo_specular.exr; do
    [ -e "$take1/recon/$cam/$f" ] || continue
    cmp -s "$take1/recon/$cam/$f" "$tmp/local-copy/recon/$cam/$f" || fail "$cam/$f differs between slurm and local"
  done
done
echo "   maps identical to a local polarig reconstruct, byte for byte"

# 3. cam1's task fails once: resubmitted, the take completes.
echo once >"$tmp/fail-cam1"
"$polarig" capture start second --wait --recon-wait 120 >"$tmp/second.out" || fail "take 2: $(cat "$tmp/second.out")"
take2=$(take_path)
wait_qc_final "$take2" 120
[ "$(qc "$take2" "['state']")" = done ] || fail "take 2 qc: $(qc "$take2" "")"
[ "$(qc "$take2" "['job_ids'].__len__()")" = 2 ] || fail "take 2 was not resubmitted: $(qc "$take2" "")"
grep -q "injected failure for cam1" "$take2"/recon-jobs/*_1.log || fail "the failed task's log is gone"
[ "$(counter slurm_retries)" = 1 ] || fail "slurm_retries $(counter slurm_retries)"
echo "3. take 2: cam1 failed once, resubmitted (jobs $(qc "$take2" "['job_ids']")), done"

# 4. polarigd stopped while the jobs run; the restarted one follows them.
touch "$tmp/slow"
"$polarig" capture start third --wait --recon-wait 0 >/dev/null || fail "take 3"
take3=$(take_path)
for _ in $(seq 100); do [ -n "$(qc "$take3" ".get('job_id') or ''")" ] && break; sleep 0.1; done
job3=$(qc "$take3" "['job_id']")
[ -n "$job3" ] || fail "take 3 was not submitted: $(qc "$take3" "")"
stop_daemon
[ "$(qc "$take3" "['state']")" = pending ] || fail "take 3 is not pending at the stop: $(qc "$take3" "")"
start_daemon
rm -f "$tmp/slow"
wait_qc_final "$take3" 120
[ "$(qc "$take3" "['state']")" = done ] || fail "take 3 qc after the restart: $(qc "$take3" "")"
[ "$(qc "$take3" "['job_ids'][0]")" = "$job3" ] || fail "take 3 was submitted again instead of followed"
[ "$(counter slurm_takes_resumed)" = 1 ] || fail "slurm_takes_resumed $(counter slurm_takes_resumed)"
echo "4. take 3: job $job3 followed again after a restart, done"
"$polarig" session open slurm-test >/dev/null  # sessions do not outlive a daemon

# 5. cam0 fails every time: after max_retries the take fails with the log tail.
echo always >"$tmp/fail-cam0"
"$polarig" capture start fourth --wait --recon-wait 120 >/dev/null 2>&1 || true
take4=$(take_path)
wait_qc_final "$take4" 120
rm -f "$tmp/fail-cam0"
[ "$(qc "$take4" "['state']")" = failed ] || fail "take 4 qc: $(qc "$take4" "")"
[ "$(qc "$take4" "['reason']")" = job_failed ] || fail "take 4 reason: $(qc "$take4" "")"
message4=$(qc "$take4" "['message']")
grep -q "injected failure for cam0" <<<"$message4" || fail "take 4 message lacks the log tail: $message4"
echo "5. take 4 failed after 2 attempts: $(tr '\n' ' ' <<<"$message4")"

"$polarig" session close >/dev/null
stop_daemon
echo "slurm runner: ok"
