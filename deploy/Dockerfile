# The one lidarfleet image: the release binary and the shared libraries it links, nothing else.
# No base image is pulled: deploy/build-image.sh lays out rootfs/ and builds this.
FROM scratch
COPY rootfs/ /
ENV LIDARFLEET_LOG=info,zenoh=warn
ENTRYPOINT ["/bin/lidarfleet"]
