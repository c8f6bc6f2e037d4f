#!/usr/bin/env bash
# A take through the slurm runner on a one-node cluster started here:
#  1. polarigd's storage probe job passes (slurm_storage_shared);
#  2. a take (of a rig with a calibration) is reconstructed by a job array, one
#     task per camera, then a geometry job; its qc says done with the job ids,
#     reconstruction.completed carries the geometry's outputs, metrics and
#     seconds; the maps are those `polarig reconstruct` makes on this host,
#     byte for byte;
#  3. a camera task that fails (a fault in the command, once) is resubmitted
#     and the take still completes, with two job ids and the failed log kept;
#     its geometry job fails every time: retried, then the take is done with
#     its maps and the event's geometry says job_failed with the log's tail;
#  4. a polarigd stopped while a take's camera jobs run, and again while its
#     geometry job runs, finds them again from take.json after each restart
#     and records their outcome;
#  5. a camera that fails every time ends the take "failed" with its log's
#     last lines, and no geometry job is submitted.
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

# The command the jobs run: polarig, except that a camera task (the value of
# --camera) or the geometry job (--geometry-only) named in $tmp/fail-<what>
# fails (once, or always with "always" in the file), and $tmp/slow-<what>
# (maps or geometry) makes it wait 3 s first.
cat >"$tmp/polarig-on-node" <<WRAP
#!/bin/sh
what=; phase=maps; prev=
for a in "\$@"; do
  [ "\$prev" = --camera ] && what=\$a
  [ "\$a" = --geometry-only ] && what=geometry && phase=geometry
  prev=\$a
done
marker=$tmp/fail-\$what
if [ -e "\$marker" ]; then
  if ! grep -q always "\$marker"; then rm -f "\$marker"; fi
  echo "injected failure for \$what" >&2
  exit 3
fi
[ -e $tmp/slow-\$phase ] && sleep 3
exec $polarig "\$@"
WRAP
chmod +x "$tmp/polarig-on-node"

# A calibration file of the sim rig's own cameras (as a `polarig calibrate`
# would give), so every take has geometry to make.
python3 - "$src/config/rig.sim.json" "$tmp/rig.json" "$tmp/polarig-on-node" <<'PY'
import json, os, sys
rig = json.load(open(sys.argv[1]))
cams = []
for d in rig["devices"]:
    if d.get("kind") == "camera":
        k = d["calibration"]
        cams.append({"id": d["id"], "width": k["width"], "height": k["height"],
                     "intrinsics": {key: k[key] for key in ("fx", "fy", "cx", "cy")},
                     "distortion": k.get("distortion", [0, 0, 0, 0, 0]), "rotation": k["rotation"],
                     "translation": k["translation"], "rms_px": 0.0, "views": 0})
json.dump({"format": "polarig.calibration/1", "id": "fnv1a64:00000000000005ca", "cameras": cams},
          open(os.path.join(os.path.dirname(sys.argv[2]), "calibration.json"), "w"))
rig["calibration"] = "calibration.json"
rig["name"] = "slurm-test-rig"
rig["reconstruction"] = {"runner": "slurm", "slurm": {
    "partition": "polarig", "cpus_per_task": 1, "time_limit": "00:10:00", "max_retries": 1,
    "poll_interval_s": 0.25, "polarig_command": sys.argv[3], "probe_timeout_s": 60}}
json.dump(rig, open(sys.argv[2], "w"), indent=2)
PY
export POLARIG_SOCKET=$tmp/polarigd.sock
# Every reconstruction.* event of every polarigd run, one JSON line each
# (the follower ends when its polarigd does).
start_daemon() {
  "$polarigd" --config "$tmp/rig.json" --storage "$tmp/data" --log-level debug 2>>"$tmp/polarigd.log" &
  daemon=$!
  for _ in $(seq 1200); do
    if [ -S "$POLARIG_SOCKET" ] && "$polarig" rig status >/dev/null 2>&1; then
      "$polarig" --json events --topic reconstruction. >>"$tmp/events.jsonl" 2>/dev/null &
      return 0
    fi
    sleep 0.05
  done
  fail "polarigd did not start"
}
# The take's reconstruction.completed event, as Python: event(TAKE_DIR, EXPR).
completed() {
  python3 - "$tmp/events.jsonl" "$1" "$2" <<'PY'
import json, sys
for line in open(sys.argv[1]):
    e = json.loads(line)
    if e.get("type") == "reconstruction.completed" and e.get("path") == sys.argv[2]:
        print(eval(sys.argv[3], {"e": e}))
        break
else:
    print("no reconstruction.completed for " + sys.argv[2])
PY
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
"$polarig" capture start first --wait --recon-wait 120 >"$tmp/first.out" 2>&1 || fail "take 1: $(cat "$tmp/first.out")"
take1=$(take_path)
wait_qc_final "$take1" 120
[ "$(qc "$take1" "['state']")" = done ] || fail "take 1 qc: $(qc "$take1" "")"
[ "$(qc "$take1" "['runner']")" = slurm ] || fail "take 1 qc has no runner slurm"
[ "$(qc "$take1" "['job_ids'].__len__()")" = 1 ] || fail "take 1: $(qc "$take1" "['job_ids']")"
ls "$take1/recon-jobs/"*_0.log "$take1/recon-jobs/"*_1.log >/dev/null || fail "no task logs"
[ "$(qc "$take1" "['geometry_job_ids'].__len__()")" = 1 ] || fail "take 1 has no geometry job: $(qc "$take1" "")"
gjob1=$(qc "$take1" "['geometry_job_ids'][0]")
[ -e "$take1/recon-jobs/${gjob1}_geometry.log" ] || fail "no geometry job log"
[ -s "$take1/recon/geometry/cam0/mesh.ply" ] || fail "take 1: no mesh from the geometry job"
[ "$(completed "$take1" "e['geometry']['outputs']['cam0']['mesh']")" = "$take1/recon/geometry/cam0/mesh.ply" ] ||
  fail "take 1 event's geometry: $(completed "$take1" "e.get('geometry')")"
[ "$(completed "$take1" "e['geometry']['metrics']['cam0']['coverage'] > 0 and e['geometry']['seconds'] > 0")" = True ] ||
  fail "take 1 event's geometry metrics: $(completed "$take1" "e.get('geometry')")"
grep -q "polarig: mesh of cam0: $take1/recon/geometry/cam0/mesh.ply" "$tmp/first.out" || fail "capture start did not say the mesh"
echo "2. take 1 reconstructed by job $(qc "$take1" "['job_ids'][0]") in $(qc "$take1" "['seconds']") s, geometry by job $gjob1 in $(completed "$take1" "round(e['geometry']['seconds'], 2)") s (capture+recon $(python3 -c "print(round($(date +%s.%N) - $t0, 1))") s)"
cp -r "$take1" "$tmp/local-copy"
rm -rf "$tmp/local-copy/recon"
"$polarig" reconstruct "$tmp/local-copy" --threads 1 --no-geometry >/dev/null
for cam in cam0 cam1; do
  for f in normal_diffuse.exr normal_specular.exr albedo_diffuse.exr albedo_specular.exr; do
    [ -e "$take1/recon/$cam/$f" ] || continue
    cmp -s "$take1/recon/$cam/$f" "$tmp/local-copy/recon/$cam/$f" || fail "$cam/$f differs between slurm and local"
  done
done
echo "   maps identical to a local polarig reconstruct, byte for byte"

# 3. cam1's task fails once: resubmitted, the take completes; its geometry
#    job fails every time: the maps are done, the geometry says why.
echo once >"$tmp/fail-cam1"
echo always >"$tmp/fail-geometry"
"$polarig" capture start second --wait --recon-wait 120 >"$tmp/second.out" 2>&1 || fail "take 2: $(cat "$tmp/second.out")"
take2=$(take_path)
wait_qc_final "$take2" 120
[ "$(qc "$take2" "['state']")" = done ] || fail "take 2 qc: $(qc "$take2" "")"
[ "$(qc "$take2" "['job_ids'].__len__()")" = 2 ] || fail "take 2 was not resubmitted: $(qc "$take2" "")"
rm -f "$tmp/fail-geometry"
grep -q "injected failure for cam1" "$take2"/recon-jobs/*_1.log || fail "the failed task's log is gone"
[ "$(qc "$take2" "['geometry_job_ids'].__len__()")" = 2 ] || fail "take 2's geometry was not retried: $(qc "$take2" "")"
[ "$(completed "$take2" "e['geometry']['reason']")" = job_failed ] ||
  fail "take 2 event's geometry: $(completed "$take2" "e.get('geometry')")"
grep -q "injected failure for geometry" <<<"$(completed "$take2" "e['geometry']['log']")" || fail "take 2: no log tail in the geometry error"
grep -q "polarig: geometry failed: " "$tmp/second.out" || fail "capture start did not say the geometry failed"
[ -e "$take2/recon/geometry" ] && fail "take 2 has geometry although its job failed"
[ "$(counter slurm_retries)" = 2 ] || fail "slurm_retries $(counter slurm_retries)"
[ "$(counter slurm_geometry_failed)" = 1 ] || fail "slurm_geometry_failed $(counter slurm_geometry_failed)"
echo "3. take 2: cam1 failed once, resubmitted (jobs $(qc "$take2" "['job_ids']")), done; geometry failed twice (jobs $(qc "$take2" "['geometry_job_ids']")): $(completed "$take2" "e['geometry']['error']")"

# 4. polarigd stopped while the camera jobs run, then while the geometry job
#    runs; each restarted one follows them.
touch "$tmp/slow-maps"
"$polarig" capture start third --wait --recon-wait 0 >/dev/null || fail "take 3"
take3=$(take_path)
for _ in $(seq 100); do [ -n "$(qc "$take3" ".get('job_id') or ''")" ] && break; sleep 0.1; done
job3=$(qc "$take3" "['job_id']")
[ -n "$job3" ] || fail "take 3 was not submitted: $(qc "$take3" "")"
stop_daemon
[ "$(qc "$take3" "['state']")" = pending ] || fail "take 3 is not pending at the stop: $(qc "$take3" "")"
touch "$tmp/slow-geometry"
start_daemon
rm -f "$tmp/slow-maps"
for _ in $(seq 600); do [ -n "$(qc "$take3" ".get('geometry_job_id') or ''")" ] && break; sleep 0.1; done
gjob3=$(qc "$take3" "['geometry_job_id']")
[ -n "$gjob3" ] || fail "take 3's geometry job was not submitted: $(qc "$take3" "")"
[ "$(counter slurm_takes_resumed)" = 1 ] || fail "slurm_takes_resumed $(counter slurm_takes_resumed)"
[ "$(qc "$take3" "['job_ids']")" = "['$job3']" ] || fail "take 3 was submitted again instead of followed: $(qc "$take3" "")"
stop_daemon
[ "$(qc "$take3" "['state']") $(qc "$take3" "['phase']")" = "pending geometry" ] ||
  fail "take 3 is not pending in its geometry phase at the stop: $(qc "$take3" "")"
start_daemon
rm -f "$tmp/slow-geometry"
wait_qc_final "$take3" 120
[ "$(qc "$take3" "['state']")" = done ] || fail "take 3 qc after the restarts: $(qc "$take3" "")"
[ "$(qc "$take3" "['job_ids']") $(qc "$take3" "['geometry_job_ids']")" = "['$job3'] ['$gjob3']" ] ||
  fail "take 3's jobs were submitted again instead of followed: $(qc "$take3" "")"
[ "$(counter slurm_takes_resumed) $(counter slurm_takes_already_followed)" = "1 1" ] ||
  fail "resumed $(counter slurm_takes_resumed), already followed $(counter slurm_takes_already_followed)"
[ -s "$take3/recon/geometry/cam0/mesh.ply" ] || fail "take 3: no mesh"
[ "$(completed "$take3" "e['geometry_job_ids']")" = "['$gjob3']" ] || fail "take 3's event: $(completed "$take3" "e")"
echo "4. take 3: job $job3 and then geometry job $gjob3 followed again after a restart each, done"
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
ls "$take4"/recon-jobs/*_geometry.log >/dev/null 2>&1 && fail "take 4 failed, yet a geometry job was submitted"
echo "5. take 4 failed after 2 attempts: $(tr '\n' ' ' <<<"$message4")"

"$polarig" session close >/dev/null
stop_daemon
echo "slurm runner: ok"
