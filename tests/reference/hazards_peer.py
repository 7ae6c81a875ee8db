"""Times Open3D's hazard pipeline on a KITTI scan: a voxel grid, a RANSAC ground plane
(`segment_plane`) and DBSCAN (`cluster_dbscan`) on what is not ground, one thread
(OMP_NUM_THREADS=1). Prints one JSON line: the median time in ms and the number of clusters.

    OMP_NUM_THREADS=1 python tests/reference/hazards_peer.py FILE.bin RUNS VOXEL_M EPS_M MIN_POINTS

Run by `lidarfleet bench hazards`, which times its own pipeline on the same frame in the same run.
"""
import json
import statistics
import sys
import time

import numpy as np
import open3d as o3d


def main(path, runs, voxel, eps, min_points):
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    o3d.utility.random.seed(1)
    clusters = 0
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        down = cloud.voxel_down_sample(voxel)
        _, inliers = down.segment_plane(distance_threshold=0.2, ransac_n=3, num_iterations=100)
        rest = down.select_by_index(inliers, invert=True)
        labels = np.asarray(rest.cluster_dbscan(eps=eps, min_points=min_points))
        times.append((time.perf_counter() - started) * 1e3)
        clusters = int(labels.max() + 1) if labels.size else 0
    print(json.dumps({"open3d_ms": statistics.median(times), "open3d_clusters": clusters}))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5]))
