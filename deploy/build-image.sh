#!/usr/bin/env bash
# Builds the `lidarfleet:latest` image from this checkout's release binary, FROM scratch: the
# binary, the shared libraries `ldd` says it needs, and an empty /tmp (iceoryx2 keeps its node
# files there). Every role (router, simulator, monitor, ...) runs from this one image.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/lidarfleet/target}"
cargo build --release --locked
binary="$CARGO_TARGET_DIR/release/lidarfleet"
build=deploy/build
rm -rf "$build"
mkdir -p "$build/rootfs/bin" "$build/rootfs/tmp" "$build/rootfs/dev/shm"
chmod 1777 "$build/rootfs/tmp"
# Without debug information: the image carries what runs, not what debugs.
strip --strip-debug -o "$build/rootfs/bin/lidarfleet" "$binary"
# The dynamic loader and every library, at the paths the binary looks for them.
for library in $(ldd "$binary" | awk '$2 == "=>" && $3 ~ /^\// { print $3 } $1 ~ /^\// { print $1 }' | sort -u); do
  cp --parents -L "$library" "$build/rootfs/"
done
# The built-in world's walls as a ROS map, for the robots' localisers (/maps/office.yaml).
mkdir -p "$build/rootfs/maps"
"$binary" sim --write-map "$build/rootfs/maps/office.yaml" > /dev/null
# The fleet's certificates (deploy/certs, not in git): made once, kept across builds.
"$binary" certs --out deploy/certs --robots r1,r2 --base base > /dev/null
cp deploy/Dockerfile "$build/Dockerfile"
docker build --quiet -t lidarfleet:latest "$build"
echo "built lidarfleet:latest ($(du -sh "$build/rootfs" | cut -f1) root file system)"

# Prometheus (`lidarfleet-prometheus:latest`): the binary from Debian's `prometheus` package
# (downloaded once into the cache, not installed), the libraries it links, the scrape config.
cache="$HOME/.cache/lidarfleet/debs"
mkdir -p "$cache"
if ! ls "$cache"/prometheus_*.deb > /dev/null 2>&1; then
  (cd "$cache" && apt-get download prometheus > /dev/null)
fi
prometheus="$build/prometheus"
mkdir -p "$prometheus/rootfs/bin" "$prometheus/rootfs/etc/prometheus" "$prometheus/rootfs/prometheus" "$prometheus/rootfs/tmp"
chmod 1777 "$prometheus/rootfs/tmp" "$prometheus/rootfs/prometheus"
dpkg-deb -x "$(ls "$cache"/prometheus_*.deb | head -1)" "$prometheus/deb"
cp "$prometheus/deb/usr/bin/prometheus" "$prometheus/rootfs/bin/prometheus"
for library in $(ldd "$prometheus/rootfs/bin/prometheus" | awk '$2 == "=>" && $3 ~ /^\// { print $3 } $1 ~ /^\// { print $1 }' | sort -u); do
  cp --parents -L "$library" "$prometheus/rootfs/"
done
cp deploy/prometheus.yml "$prometheus/rootfs/etc/prometheus/prometheus.yml"
cp deploy/Dockerfile.prometheus "$prometheus/Dockerfile"
rm -rf "$prometheus/deb"
docker build --quiet -t lidarfleet-prometheus:latest "$prometheus"
echo "built lidarfleet-prometheus:latest ($(du -sh "$prometheus/rootfs" | cut -f1) root file system)"
