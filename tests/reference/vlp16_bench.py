"""Times velodyne-decoder on concatenated VLP-16 packets; prints one JSON line.

    python tests/reference/vlp16_bench.py ../shared/data/vlp16/recording.bin SECONDS

Two ways of using it are timed, and both reported: StreamDecoder fed packet by packet (as a live
driver would), and ScanDecoder given each revolution's packets at once (its batch path, with the
packets already wrapped). Run by `lidarfleet bench vlp16`, which compares with its own decoder.
"""
import json
import sys
import time

import velodyne_decoder as vd

PACKET = 1206


def main(recording, seconds):
    data = open(recording, "rb").read()
    packets = [data[i * PACKET:(i + 1) * PACKET] for i in range(len(data) // PACKET)]
    config = vd.Config(model=vd.Model.VLP16)

    def stream():
        decoder = vd.StreamDecoder(config)
        for i, packet in enumerate(packets):
            decoder.decode(i * 0.001, packet)
        decoder.finish()

    # Revolutions as StreamDecoder splits them, wrapped once, outside the timing.
    batches, current, splitter = [], vd.PacketVector(), vd.StreamDecoder(config)
    for i, packet in enumerate(packets):
        current.append(vd.VelodynePacket(i * 0.001, packet))
        if splitter.decode(i * 0.001, packet) is not None:
            batches.append(current)
            current = vd.PacketVector()
    scan_decoder = vd.ScanDecoder(config)

    def batch():
        for b in batches:
            scan_decoder.decode(b)

    results = {}
    batched = sum(len(b) for b in batches)
    for name, run, count in [("stream", stream, len(packets)), ("scan", batch, batched)]:
        run()
        runs, started = 0, time.perf_counter()
        while time.perf_counter() - started < seconds:
            run()
            runs += 1
        elapsed = time.perf_counter() - started
        results[name + "_packets_per_s"] = runs * count / elapsed
    print(json.dumps(results))


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]))
