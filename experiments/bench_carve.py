"""Benchmark: visual hull + surface voxels + descriptor per frame, vs dense NumPy carving.

Scene: the analytic body in a skirt (`jaxvh.analytic.body_scene`), silhouettes
ray-cast at the rig's resolution; the default studio rig (8 cameras, and its
4-camera subset) and grid (2 x 2 x 2 m at 10 mm, 8M voxels). The baseline
carves the same grid the obvious way in NumPy: every voxel centre projected into
every camera and looked up in its silhouette.

    python experiments/bench_carve.py [--repeats 30] [--json]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import median_seconds, report

from jaxvh import analytic, cameras, carve, descriptor


def numpy_dense_carve(K, R, t, sil, centres):
    """(C,3,3), (C,3,3), (C,3), (C,H,W) bool, (N,3) -> (N,) bool occupancy."""
    occ = np.ones(len(centres), bool)
    _, H, W = sil.shape
    for c in range(len(K)):
        cam = centres @ R[c].T + t[c]
        uv = cam[:, :2] / cam[:, 2:] * K[c, [0, 1], [0, 1]] + K[c, :2, 2]
        col, row = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
        ok = (cam[:, 2] > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        hit = np.zeros(len(centres), bool)
        hit[ok] = sil[c, row[ok], col[ok]]
        occ &= hit
    return occ


def bench_rig(rig, grid, sil, body_height, repeats):
    p = carve.plan(rig, grid)
    step = jax.jit(lambda pl, s: descriptor.hull_descriptors(pl, s, body_height, jnp.zeros(1)))
    sil_j = jnp.asarray(sil)
    t0 = time.perf_counter()
    _desc, hull, _ = jax.block_until_ready(step(p, sil_j))
    compile_s = time.perf_counter() - t0
    carve.check_overflow(p, hull)
    # Stages timed one by one on the previous stage's output (surface_descriptor
    # includes the surface pass, as in the per-frame step).
    axis = carve.occupied_median_xy(p, hull)
    stages = {
        "carve": (jax.jit(carve.carve), (p, sil_j)),
        "median": (jax.jit(carve.occupied_median_xy), (p, hull)),
        "surface": (jax.jit(carve.packed_surface), (p, hull)),
        "surface_descriptor": (jax.jit(descriptor.surface_descriptors),
                               (p, hull, axis, body_height, jnp.zeros(1))),
    }
    stage_ms = {}
    for name, (fn, args) in stages.items():
        jax.block_until_ready(fn(*args))
        stage_ms[name] = 1e3 * median_seconds(fn, *args, repeats=repeats)
    total = 1e3 * median_seconds(step, p, sil_j, repeats=repeats)
    return {"ms": total, "compile_s": compile_s, "stage_ms": stage_ms,
            "partial_cells": int(hull.n_partial), "boundary_cells": int(hull.n_boundary),
            "occupied": int(np.asarray(carve.to_dense(p, hull)).sum()), "plan": p, "hull": hull}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--numpy-repeats", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="end with one JSON line")
    args = ap.parse_args()

    rig8 = cameras.studio_rig(8)
    grid = carve.studio_grid()
    body_height = 1.7
    sil8 = analytic.silhouettes(rig8, analytic.body_scene(skirt=True, height=body_height))
    idx4 = list(cameras.FOUR_OF_EIGHT)
    r8 = bench_rig(rig8, grid, sil8, body_height, args.repeats)
    r4 = bench_rig(rig8.subset(idx4), grid, sil8[idx4], body_height, args.repeats)

    centres = grid.centres().reshape(-1, 3).astype(np.float32)
    K, R, t = (np.asarray(a) for a in (rig8.K, rig8.R, rig8.t))
    times = []
    for _ in range(args.numpy_repeats):
        t0 = time.perf_counter()
        occ = numpy_dense_carve(K, R, t, sil8, centres)
        times.append(time.perf_counter() - t0)
    numpy_ms = 1e3 * float(np.median(times))
    assert occ.sum() == r8["occupied"], "NumPy and jaxvh hulls differ"

    result = {
        "device": str(jax.devices()[0]),
        "image": f"{rig8.width}x{rig8.height}",
        "grid_voxels": grid.n_voxels,
        "voxel_mm": grid.voxel_size * 1e3,
        "ms_per_frame_8cam": r8["ms"],
        "ms_per_frame_4cam": r4["ms"],
        "compile_s": r8["compile_s"],
        "compile_s_4cam": r4["compile_s"],
        "stage_ms_8cam": r8["stage_ms"],
        "stage_ms_4cam": r4["stage_ms"],
        "numpy_ms_per_frame_8cam": numpy_ms,
        "speedup_vs_numpy": numpy_ms / r8["ms"],
        "occupied_voxels_8cam": r8["occupied"],
        "occupied_voxels_4cam": r4["occupied"],
        "partial_cells_8cam": r8["partial_cells"],
        "partial_cells_4cam": r4["partial_cells"],
    }
    rows = [("per frame, 8 cameras (ms, median)", r8["ms"]),
            ("per frame, 4 cameras (ms, median)", r4["ms"]),
            ("compile, 8 cameras (s)", r8["compile_s"]),
            ("dense NumPy, 8 cameras (ms)", numpy_ms),
            ("speed-up vs NumPy", result["speedup_vs_numpy"])]
    rows += [(f"  8 cam stage {k} (ms)", v) for k, v in r8["stage_ms"].items()]
    rows += [(f"  4 cam stage {k} (ms)", v) for k, v in r4["stage_ms"].items()]
    report(f"bench_carve on {result['device']}: {result['image']}, "
           f"{grid.n_voxels} voxels of {grid.voxel_size * 1e3:.0f} mm", rows, result, args.json)

if __name__ == "__main__":
    main()
