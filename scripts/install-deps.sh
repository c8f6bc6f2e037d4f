#!/usr/bin/env bash
# Installs every build and test dependency of polarig from Debian 12 packages.
# Works as root or through sudo; safe to run again (already-installed packages
# are left as they are).
set -euo pipefail

PACKAGES=(
  build-essential cmake pkg-config git
  nlohmann-json3-dev libspdlog-dev libfmt-dev libcli11-dev libboost-dev libeigen3-dev
  libopencv-dev libopencv-contrib-dev libopenexr-dev
  libaravis-dev aravis-tools libmodbus-dev libgpiod-dev libusb-1.0-0-dev libv4l-dev
  libgtest-dev libgmock-dev libbenchmark-dev
  clang libclang-rt-14-dev
  socat python3 python3-pymodbus python3-serial python3-serial-asyncio mbpoll iproute2
  libsystemd-dev dpkg-dev slurm-wlm munge
  chromium
)
# The console's browser tests: node and npm, from Debian (nodejs npm) unless a
# node with npm is already installed (a NodeSource nodejs bundles its own npm
# and conflicts with Debian's npm package).
NODE_PACKAGES=(nodejs npm)

if [ "$(id -u)" -eq 0 ]; then
  SUDO=()
elif command -v sudo >/dev/null 2>&1; then
  SUDO=(sudo)
else
  echo "install-deps: run as root or install sudo" >&2
  exit 1
fi

missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ! command -v node >/dev/null 2>&1 || ! command -v npm >/dev/null 2>&1; then
  missing+=("${NODE_PACKAGES[@]}")
fi
if [ ${#missing[@]} -eq 0 ]; then
  echo "install-deps: all ${#PACKAGES[@]} packages present"
else
  echo "install-deps: installing ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  "${SUDO[@]}" apt-get update -qq
  "${SUDO[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# npm packages of the browser tests (playwright-core; no browser download:
# the tests drive Debian's /usr/bin/chromium), exactly as package-lock.json
# pins them. Skipped when node_modules already matches the lock file.
browser_tests="$(cd "$(dirname "$0")/.." && pwd)/tests/browser"
if [ -f "$browser_tests/package-lock.json" ]; then
  if [ ! -f "$browser_tests/node_modules/.package-lock.json" ] ||
     [ "$browser_tests/package-lock.json" -nt "$browser_tests/node_modules/.package-lock.json" ]; then
    echo "install-deps: npm ci in tests/browser"
    (cd "$browser_tests" && PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm ci --no-audit --no-fund --loglevel=error)
  else
    echo "install-deps: tests/browser/node_modules matches package-lock.json"
  fi
fi
