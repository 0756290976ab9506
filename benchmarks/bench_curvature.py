"""Speed of every curvature stage on a paper-scale colon phantom mesh, one thread.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \
        python benchmarks/bench_curvature.py STORE.zarr

STORE is a paper-scale synthetic dataset (``ctc-cad synth DIR --scale paper --patients 1``).
Prints one markdown table row per stage: wall and CPU seconds, vertices/s (CPU), and the
process's peak RSS. Numba functions are compiled (and cached) by a warm-up on a small slice
first, so compile time is not counted.
"""

from __future__ import annotations

import resource
import sys
import time

import numpy as np

from ctc_cad.storage.volume import open_volume
from ctc_cad.tasks import patch
from ctc_cad.tasks.isosurface import kernel_curvature
from ctc_cad.tasks.neighbourhood import mesh_adjacency, pseudo_geodesic_neighbourhood
from ctc_cad.tasks.pipeline import estimate, prepare_surface


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(label, fn, n, rows):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rows.append((label, wall, cpu, n / cpu if n else float("nan"), _rss_mb()))
    print(f"| {label} | {wall:.2f} | {cpu:.2f} | {n / cpu:,.0f} | {_rss_mb():,.0f} |", flush=True)
    return out


def main(store):
    vol = open_volume(store)
    spacing, origin = vol.attrs["spacing"], vol.attrs["origin"]
    hu = vol.values
    # warm-up: compile every numba kernel on a small sub-volume
    w = prepare_surface(hu[:40, 150:350, 150:350], spacing=spacing, origin=origin)
    if len(w["verts"]):
        ip, ix = mesh_adjacency(w["faces"], len(w["verts"]))
        patch.two_stage_curvature(w["verts"], w["normals"], ip, ix)
        for m in ("paraboloid", "quadratic", "spline"):
            patch.fit_patches(
                w["verts"], w["normals"], pseudo_geodesic_neighbourhood(w["verts"], ip, ix, 5.0), model=m
            )
        kernel_curvature(w["clean"], w["verts"], spacing=spacing, origin=origin)
        estimate(w["verts"], w["normals"], w["faces"], "adaptive")
    rows = []
    print(f"volume {hu.shape}, spacing {tuple(round(s, 3) for s in spacing)} mm")
    print("| stage | wall s | CPU s | vertices/s (CPU) | peak RSS MB |\n|---|---|---|---|---|")
    surf = timed(
        "surface: cleanse + lumen + mesh + normals",
        lambda: prepare_surface(hu, spacing=spacing, origin=origin),
        0,
        rows,
    )
    v, f, n = surf["verts"], surf["faces"], surf["normals"]
    V = len(v)
    print(f"mesh: {V:,} vertices, {len(f):,} faces")
    ip, ix = timed("mesh adjacency", lambda: mesh_adjacency(f, V), V, rows)
    nb5 = timed("PGD neighbourhoods r = 5 mm", lambda: pseudo_geodesic_neighbourhood(v, ip, ix, 5.0), V, rows)
    timed("PGD neighbourhoods r = 3 mm", lambda: pseudo_geodesic_neighbourhood(v, ip, ix, 3.0), V, rows)
    for m in ("paraboloid", "quadratic", "spline"):
        timed(
            f"fit {m} (r = 5 mm, neighbourhoods given)",
            lambda m=m, nb=nb5: patch.fit_patches(v, n, nb, model=m, radius_mm=5.0),
            V,
            rows,
        )
    del nb5
    ts = timed(
        "two-stage 5/3 end to end (neighbourhoods + fits)",
        lambda: patch.two_stage_curvature(v, n, ip, ix),
        V,
        rows,
    )
    print(f"two-stage: {np.mean(ts['stage'] == 2):.1%} of vertices refitted at stage 2 (tau = {patch.TAU})")
    timed(
        "kernel method (derivatives at vertices + curvature)",
        lambda: kernel_curvature(surf["clean"], v, spacing=spacing, origin=origin),
        V,
        rows,
    )
    ad = timed(
        "adaptive end to end (estimate: adjacency + mesh normals + both passes)",
        lambda: estimate(v, n, f, "adaptive"),
        V,
        rows,
    )
    print(
        f"adaptive: {np.mean(ad['radius'] > 5.0):.1%} of vertices on the coarse cells, "
        f"median radius {np.median(ad['radius']):.1f} mm"
    )
    two = [r for r in rows if r[0].startswith("two-stage")][0]
    ker = [r for r in rows if r[0].startswith("kernel")][0]
    ada = [r for r in rows if r[0].startswith("adaptive")][0]
    print(f"two-stage / kernel CPU time: {two[2] / ker[2]:.2f}")
    print(f"adaptive / kernel CPU time: {ada[2] / ker[2]:.2f}")


if __name__ == "__main__":
    main(sys.argv[1])
