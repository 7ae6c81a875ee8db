"""Open3D's point-to-point ICP on the same localisation problem as `lidarfleet eval localise`:
reads the JSON that command writes (the map's occupied cell centres, and each test scan's
points, initial pose and reference pose), aligns each scan to the map from its initial pose with
`registration_icp` (point-to-point, 0.5 m correspondence distance, 30 iterations, one thread),
and prints one JSON line with the same figures.

    OMP_NUM_THREADS=1 python tests/reference/localise_peer.py PROBLEM.json
"""
import json
import math
import statistics
import sys
import time

import numpy as np
import open3d as o3d


def pose_matrix(x, y, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[0, 0], m[0, 1], m[1, 0], m[1, 1] = c, -s, s, c
    m[0, 3], m[1, 3] = x, y
    return m


def main(path):
    with open(path) as f:
        problem = json.load(f)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.array([[p[0], p[1], 0.0] for p in problem["map_points"]])))
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPoint()
    errors_m, errors_deg, times, failures = [], [], [], 0
    for scan in problem["scans"]:
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            np.array([[p[0], p[1], 0.0] for p in scan["points"]])))
        init = pose_matrix(*scan["initial"])
        started = time.perf_counter()
        result = o3d.pipelines.registration.registration_icp(source, target, 0.5, init, estimation, criteria)
        times.append((time.perf_counter() - started) * 1e3)
        t = result.transformation
        x, y, yaw = t[0, 3], t[1, 3], math.atan2(t[1, 0], t[0, 0])
        tx, ty, tyaw = scan["truth"]
        e_m = math.hypot(x - tx, y - ty)
        e_deg = abs(math.degrees((yaw - tyaw + math.pi) % (2 * math.pi) - math.pi))
        failures += e_m > 0.3 or e_deg > 5.0
        errors_m.append(e_m)
        errors_deg.append(e_deg)
    errors_m.sort()
    print(json.dumps({
        "open3d_median_m": statistics.median(errors_m),
        "open3d_p95_m": errors_m[int(0.95 * (len(errors_m) - 1))],
        "open3d_median_deg": statistics.median(errors_deg),
        "open3d_fail_rate": failures / max(len(errors_m), 1),
        "open3d_ms_per_scan_median": statistics.median(times),
    }))


if __name__ == "__main__":
    main(sys.argv[1])
