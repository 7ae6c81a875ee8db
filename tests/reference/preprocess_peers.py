"""Times Open3D's voxel grid and Patchwork++'s ground segmentation on a KITTI scan; prints one
JSON line with the times (median of repeated runs, ms) and Patchwork++'s ground point indices.

    python tests/reference/preprocess_peers.py ../shared/data/kitti/000000.bin RUNS VOXEL_M

Run by `lidarfleet bench preprocess`, which times its own pipeline in the same run and computes
the intersection over union of the two ground segmentations.
"""
import json
import statistics
import sys
import time

import numpy as np
import open3d as o3d
import pypatchworkpp


def median_ms(run, runs):
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        run()
        times.append((time.perf_counter() - started) * 1e3)
    return statistics.median(times)


def main(path, runs, voxel):
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    open3d_ms = median_ms(lambda: cloud.voxel_down_sample(voxel), runs)
    params = pypatchworkpp.Parameters()
    params.verbose = False
    params.sensor_height = 1.723
    patchwork = pypatchworkpp.patchworkpp(params)
    patchwork_ms = median_ms(lambda: patchwork.estimateGround(points), runs)
    patchwork.estimateGround(points)
    ground = patchwork.getGroundIndices()
    print(json.dumps({"open3d_voxel_ms": open3d_ms, "patchwork_ms": patchwork_ms, "patchwork_ground": [int(i) for i in ground]}))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]))
