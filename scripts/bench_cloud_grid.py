"""The cloud SDF grid's build time, exact against banded, measured alternately in one run.

A grasp request's refine step builds the grid of the sensed cloud before it optimises
(``ObjectModel.from_point_cloud``). This takes each object's camera cloud as the in-process
robot world renders it (on the table, after settling, the trials' perception), then builds its
grid three ways in turn for ``--rounds`` rounds: as before the banded grid (every sample exact,
scipy's default compacted KD-tree), every sample exact with today's tree, and today's banded
grid (``CLOUD_COARSE_STRIDE``). It reports per-object medians, their ratios, and how far the
banded grid is off the exact one near the surface and farther out.

    .venv/bin/python scripts/bench_cloud_grid.py --json results/bench_cloud_grid.json
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from scipy.spatial import cKDTree

from bidex.provenance import provenance, write_json


def camera_cloud(object_id: str) -> tuple[np.ndarray, np.ndarray, float]:
    """The perception cloud (points, normals) of the object resting on the table, and the
    table height the refine node gives the grid as its support plane."""
    from bidex_common.arm import SIDES
    from bidex_common.objects import load_object
    from bidex_perception.cloud import object_cloud
    from bidex_sim_bridge.robot_sim import RobotSim

    with RobotSim(load_object(object_id)) as sim:
        sim.step(int(0.3 / sim.dt))
        rgb, depth = sim.render_rgbd()
        pts, nrm = object_cloud(rgb, depth, sim.camera_info(), sim.camera_extrinsic(), seed=0,
                                arm_q={s: sim.arm_q(s) for s in SIDES})  # fmt: skip
        return pts, nrm, float(sim.scene.table_top_z)


def main() -> None:
    from bidex_refine import object_model as om

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", nargs="+", default=["bucket/000", "box/000", "kettle/000"])
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args()
    stride = om.CLOUD_COARSE_STRIDE
    rows = []
    for oid in args.objects:
        pts, nrm, table_z = camera_cloud(oid)
        geo = om.CloudGeometry.build(pts, nrm, object_id=oid, support_z=table_z)
        lo = geo.bounds[0] - 0.05
        hi, counts = om.grid_box(lo, geo.bounds[1] + 0.05, args.resolution)
        # the build before the banded grid: every sample exact, scipy's default (compacted)
        # tree; the same geometry with the tree swapped
        before = om.CloudGeometry.build(pts, nrm, object_id=oid, support_z=table_z)
        before.__dict__["_tree"] = cKDTree(before.points)
        variants = {"before": (before, 1), "exact": (geo, 1), "banded": (geo, stride)}
        times: dict[str, list[float]] = {v: [] for v in variants}
        grids = {}
        for _ in range(args.rounds):
            for name, (g, k) in variants.items():
                t0 = time.perf_counter()
                grids[name] = om._sample_grid(g, lo, hi, args.resolution, coarse_stride=k)
                times[name].append(time.perf_counter() - t0)
        assert np.array_equal(grids["before"][0], grids["exact"][0]), "the tree changed values"
        exact, banded = grids["exact"][0], grids["banded"][0]
        err = np.abs(banded - exact)
        near = np.abs(exact) < om.EXACT_BAND_M
        row = {"object": oid, "cloud_points": len(pts), "grid_samples": int(np.prod(counts)),
               **{f"{v}_s": round(statistics.median(t), 3) for v, t in times.items()},
               **{f"{v}_rounds_s": [round(x, 3) for x in t] for v, t in times.items()},
               "near_surface_max_error_m": float(err[near].max()),
               "far_median_error_m": float(np.median(err[~near])),
               "far_p99_error_m": float(np.percentile(err[~near], 99))}  # fmt: skip
        row["speedup"] = round(row["before_s"] / row["banded_s"], 2)
        row["speedup_tree"] = round(row["before_s"] / row["exact_s"], 2)
        rows.append(row)
        print(f"{oid}: {row['grid_samples']} samples, before {row['before_s']} s, exact with the "
              f"new tree {row['exact_s']} s ({row['speedup_tree']}x), banded {row['banded_s']} s "
              f"({row['speedup']}x); error within "
              f"{1000 * om.EXACT_BAND_M:.0f} mm of the surface at most "
              f"{1000 * row['near_surface_max_error_m']:.3f} mm, farther median "
              f"{1000 * row['far_median_error_m']:.3f} mm, p99 "
              f"{1000 * row['far_p99_error_m']:.2f} mm")  # fmt: skip
    write_json(args.json, {"resolution": args.resolution, "coarse_stride": stride,
                           "exact_band_m": om.EXACT_BAND_M, "rounds": args.rounds,
                           "rows": rows, "provenance": provenance()})  # fmt: skip


if __name__ == "__main__":
    main()
