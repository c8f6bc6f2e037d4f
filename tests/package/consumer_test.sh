#!/usr/bin/env bash
# Installs the build's dev component into a scratch DESTDIR with the Debian
# prefix (/usr) and builds a small project against it, once through
# find_package(polarig) and once through pkg-config; both programs run.
# Usage: consumer_test.sh BUILD_DIR CONSUMER_SOURCE_DIR
set -euo pipefail
build=$1
src=$2
tmp=$(mktemp -d /tmp/polarig-consumer.XXXXXX)
trap 'rm -rf "$tmp"' EXIT
root=$tmp/root

DESTDIR=$root cmake --install "$build" --prefix /usr --component dev >"$tmp/install.log"
echo "installed: $(find "$root" -type f | wc -l) files"
find "$root" -name 'polarigConfig.cmake' | grep -q . || { echo "no polarigConfig.cmake installed"; exit 1; }

# The consumer sees the installed tree only: the source tree's headers are not
# on any path it is given.
cmake -S "$src" -B "$tmp/cmake-build" -DCMAKE_PREFIX_PATH="$root/usr" -DCMAKE_BUILD_TYPE=Release \
  >"$tmp/configure.log" 2>&1 || { cat "$tmp/configure.log"; exit 1; }
cmake --build "$tmp/cmake-build" -j2 >"$tmp/build.log" 2>&1 || { cat "$tmp/build.log"; exit 1; }
"$tmp/cmake-build/recon_consumer"
if [ -x "$tmp/cmake-build/kit_consumer" ]; then "$tmp/cmake-build/kit_consumer"; fi
if grep -rq "$(cd "$src/../../.." && pwd)/\(common\|reconstruction\|drivers\)/include" "$tmp/cmake-build/CMakeFiles" ; then
  echo "the consumer build reached into the source tree"; exit 1
fi

pc_dir=$(dirname "$(find "$root" -name polarig-reconstruction.pc | head -1)")
export PKG_CONFIG_PATH=$pc_dir
flags=$(pkg-config --cflags --libs polarig-reconstruction)
echo "pkg-config: $flags"
# (OpenCV's headers warn under C++20; only a failure is shown.)
g++ -std=c++20 -O1 "$src/recon_consumer.cpp" -o "$tmp/recon_consumer_pc" $flags >"$tmp/pc-build.log" 2>&1 \
  || { cat "$tmp/pc-build.log"; exit 1; }
"$tmp/recon_consumer_pc"
echo "consumer: ok"
