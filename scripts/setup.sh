#!/usr/bin/env bash
# Installs what building and testing lidarfleet needs on a Debian machine:
#   libclang-dev  bindgen (iceoryx2's POSIX layer) needs libclang
#   clang, lld    lld is the linker .cargo/config.toml selects (links zenoh binaries much faster)
# Safe to run again: it installs only what is missing.
set -euo pipefail

packages=(libclang-dev clang lld)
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
echo "setup: ok"
