#!/usr/bin/env bash
# Installs what building and testing lidarfleet needs on a Debian machine:
#   libclang-dev  bindgen (iceoryx2's POSIX layer) needs libclang
#   clang, lld    lld is the linker .cargo/config.toml selects (links zenoh binaries much faster)
#   python3-venv  for the reference tools below
# Safe to run again: it installs only what is missing.
set -euo pipefail

packages=(libclang-dev clang lld python3-venv)
missing=()
for package in "${packages[@]}"; do
  dpkg -s "$package" >/dev/null 2>&1 || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  sudo_cmd=()
  [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
  "${sudo_cmd[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq "${missing[@]}" >/dev/null
fi
command -v cargo >/dev/null || { echo "setup: cargo is missing (install Rust with rustup)" >&2; exit 1; }

# Reference tools the tests and benchmarks compare against, in a virtual environment:
#   velodyne-decoder  VLP-16 decoding reference and speed peer
#   mcap              reads lidarfleet's MCAP recordings as any standard reader would
venv="${LIDARFLEET_VENV:-$HOME/.cache/lidarfleet/venv}"
if ! "$venv/bin/python" -c "import velodyne_decoder, mcap, numpy" >/dev/null 2>&1; then
  echo "setup: making the reference Python environment in $venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check "velodyne-decoder==3.1.0" "mcap==1.6.0" numpy
fi
# The speed peers of `lidarfleet bench preprocess` (not needed by the tests), on request:
#   LIDARFLEET_BENCH_PEERS=1 bash scripts/setup.sh
if [ "${LIDARFLEET_BENCH_PEERS:-0}" = 1 ] && ! "$venv/bin/python" -c "import open3d, pypatchworkpp" >/dev/null 2>&1; then
  echo "setup: installing Open3D and Patchwork++ into $venv"
  sudo_cmd=()
  [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
  "$venv/bin/pip" install --quiet --disable-pip-version-check "open3d==0.20.0" "pypatchworkpp==1.4.1"
fi
echo "setup: ok"
