"""Decodes concatenated VLP-16 data packets with the velodyne-decoder package, for comparison.

    python tests/reference/vlp16_decode.py ../shared/data/vlp16/recording.bin OUT.bin

OUT.bin: u32 revolution count, then per revolution u32 point count and that many points of five
little-endian f32 (x, y, z, intensity, ring). Packets are fed as one stream, 1 ms apart; the last,
unfinished revolution comes from finish(). Run by formats/src/velodyne_reference.rs (cargo test).
"""
import struct
import sys

import velodyne_decoder as vd

PACKET = 1206


def main(recording, output):
    data = open(recording, "rb").read()
    decoder = vd.StreamDecoder(vd.Config(model=vd.Model.VLP16))
    scans = []
    for i in range(len(data) // PACKET):
        result = decoder.decode(i * 0.001, data[i * PACKET:(i + 1) * PACKET])
        if result is not None:
            scans.append(result[1])
    result = decoder.finish()
    if result is not None:
        scans.append(result[1])
    with open(output, "wb") as out:
        out.write(struct.pack("<I", len(scans)))
        for points in scans:
            out.write(struct.pack("<I", len(points)))
            out.write(points[:, [0, 1, 2, 3, 6]].astype("<f4").tobytes())


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
