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
)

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
if [ ${#missing[@]} -eq 0 ]; then
  echo "install-deps: all ${#PACKAGES[@]} packages present"
  exit 0
fi
echo "install-deps: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
"${SUDO[@]}" apt-get update -qq
"${SUDO[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
