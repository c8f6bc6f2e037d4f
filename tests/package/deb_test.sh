#!/usr/bin/env bash
# Builds the Debian packages with CPack, checks their control data (declared
# dependencies, conffiles, maintainer scripts), unpacks them into a scratch
# root (dpkg -x: no root filesystem is touched) and runs from there: polarig
# --version, polarigd --check-config on the shipped config, a polarigd on the
# shipped (simulated) rig capturing one take, and polarig reconstruct on it.
# Prints the packages' sizes. Usage: deb_test.sh BUILD_DIR
set -euo pipefail
build=$1
for tool in cpack dpkg-deb dpkg-shlibdeps python3; do
  command -v "$tool" >/dev/null || { echo "SKIP: $tool not installed (scripts/install-deps.sh)"; exit 77; }
done
tmp=$(mktemp -d /tmp/polarig-deb.XXXXXX)
daemon=
cleanup() {
  if [ -n "$daemon" ]; then kill -TERM "$daemon" 2>/dev/null || true; wait "$daemon" 2>/dev/null || true; fi
  rm -rf "$tmp"
}
trap cleanup EXIT

start=$(date +%s.%N)
cpack --config "$build/CPackConfig.cmake" -B "$tmp/pkg" >"$tmp/cpack.log" 2>&1 || { cat "$tmp/cpack.log"; exit 1; }
echo "cpack: $(python3 -c "print(f'{$(date +%s.%N) - $start:.1f}')") s"
deb=$(ls "$tmp"/pkg/polarig_*.deb)
dev=$(ls "$tmp"/pkg/polarig-dev_*.deb)

fail() { echo "FAIL: $*"; exit 1; }
depends=$(dpkg-deb -f "$deb" Depends)
echo "polarig Depends: $depends"
for lib in libopencv-core libspdlog libc6 libstdc++6 systemd; do
  grep -q "$lib" <<<"$depends" || fail "polarig does not declare $lib"
done
grep -q libopencv-dev <<<"$(dpkg-deb -f "$dev" Depends)" || fail "polarig-dev does not declare libopencv-dev"
dpkg-deb -I "$deb" conffiles | grep -qx /etc/polarig/rig.json || fail "/etc/polarig/rig.json is not a conffile"
dpkg-deb -I "$deb" postinst | grep -q systemd-sysusers || fail "postinst does not create the polarig user"
for f in ./usr/bin/polarigd ./usr/bin/polarig ./usr/lib/systemd/system/polarigd.service \
    ./usr/lib/sysusers.d/polarig.conf ./usr/lib/udev/rules.d/60-polarig.rules ./etc/polarig/rig.json \
    ./usr/share/polarig/protocols/polarized-gradient-15.json ./usr/share/doc/polarig/deploy.md; do
  dpkg-deb -c "$deb" | awk '{print $6}' | grep -qx "$f" || fail "polarig lacks $f"
done
for f in ./usr/include/polarig/reconstruction/reconstruct.h ./usr/lib/cmake/polarig/polarigConfig.cmake; do
  dpkg-deb -c "$dev" | awk '{print $6}' | grep -qx "$f" || fail "polarig-dev lacks $f"
done
echo "polarig: $(stat -c %s "$deb") bytes, Installed-Size $(dpkg-deb -f "$deb" Installed-Size) KiB"
echo "polarig-dev: $(stat -c %s "$dev") bytes, Installed-Size $(dpkg-deb -f "$dev" Installed-Size) KiB"

root=$tmp/root
dpkg -x "$deb" "$root"
dpkg -x "$dev" "$root"
unit=$root/usr/lib/systemd/system/polarigd.service
grep -qx 'ExecStart=/usr/bin/polarigd --config /etc/polarig/rig.json --socket ${RUNTIME_DIRECTORY}/polarigd.sock' "$unit" \
  || fail "the unit's ExecStart is not the packaged paths: $(grep ExecStart= "$unit")"
grep -qx 'Type=notify' "$unit" || fail "the unit is not Type=notify"

"$root/usr/bin/polarig" --version | grep -qx "polarig [0-9.]*" || fail "polarig --version"
"$root/usr/bin/polarigd" --version | grep -qx "polarigd [0-9.]*" || fail "polarigd --version"
"$root/usr/bin/polarigd" --check-config "$root/etc/polarig/rig.json" || fail "the shipped rig.json does not check"
echo '{"format": "polarig.rig/1", "devices": "none"}' >"$tmp/bad.json"
set +e
"$root/usr/bin/polarigd" --check-config "$tmp/bad.json" 2>"$tmp/bad.err"
rc=$?
set -e
[ "$rc" -eq 2 ] || fail "--check-config of a bad file exited $rc, not 2"
echo "bad config: $(cat "$tmp/bad.err")"

# The packaged daemon on the packaged rig (storage and socket moved into the
# scratch directory), one take, stopped; then the packaged reconstruct.
export POLARIG_SOCKET=$tmp/polarigd.sock
"$root/usr/bin/polarigd" --config "$root/etc/polarig/rig.json" --storage "$tmp/data" 2>"$tmp/polarigd.log" &
daemon=$!
for _ in $(seq 1200); do [ -S "$POLARIG_SOCKET" ] && break; sleep 0.05; done
[ -S "$POLARIG_SOCKET" ] || { cat "$tmp/polarigd.log"; fail "the packaged polarigd did not start"; }
pg=$root/usr/bin/polarig
"$pg" session open package-test >/dev/null
"$pg" capture start neutral --wait --timeout 120 >/dev/null || { cat "$tmp/polarigd.log"; fail "capture"; }
take=$("$pg" --json session get | python3 -c 'import json,sys; print(json.load(sys.stdin)["takes"][-1]["path"])')
"$pg" session close >/dev/null
kill -TERM "$daemon"
wait "$daemon" || fail "polarigd did not stop cleanly"
daemon=
rm -rf "$take/recon"
"$pg" reconstruct "$take" --threads 2
for cam in cam0 cam1; do
  [ -s "$take/recon/$cam/normal_diffuse.exr" ] || fail "no $take/recon/$cam/normal_diffuse.exr"
done
echo "deb: ok"
