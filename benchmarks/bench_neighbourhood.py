"""Speed and memory of the mesh neighbourhood searches (tasks/neighbourhood.py).

Colon-like test mesh: marching cubes (0.7 mm voxels) of an implicit torus,
major radius 250 mm, tube radius 20 mm modulated by haustra-like ripples
(±2 mm every ~30 mm), about 0.6 million vertices. Each measurement runs in a
fresh subprocess, one thread, so ru_maxrss is that measurement's peak.

Usage::

    python benchmarks/bench_neighbourhood.py [--mesh /tmp/ctc_torus_mesh.npz]
        [--radii 5 3] [--batch 20000] [--methods pgd,ball,geodesic] [--geodesic-seeds 100000]
        [--repeat 3] [--jobs 1]

Prints one line per measurement and a Markdown table at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

VOXEL_MM = 0.7
R_MAJOR = 250.0
R_TUBE = 20.0


def make_mesh(path: Path) -> None:
    from skimage.measure import marching_cubes

    from ctc_cad.tasks.neighbourhood import mesh_adjacency

    h = R_MAJOR + R_TUBE + 5.0
    zs = np.arange(-R_TUBE - 5.0, R_TUBE + 5.0, VOXEL_MM, dtype=np.float32)
    ys = np.arange(-h, h, VOXEL_MM, dtype=np.float32)
    xs = ys
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    q = np.hypot(yy, xx) - R_MAJOR
    n_folds = round(2 * np.pi * R_MAJOR / 30.0)
    rho = R_TUBE + 2.0 * np.cos(n_folds * np.arctan2(yy, xx))
    # signed distance-like field, negative inside the tube (the lumen)
    field = np.empty((zs.size, ys.size, xs.size), np.float32)
    for k, z in enumerate(zs):
        field[k] = np.sqrt(q * q + z * z) - rho
    t = time.perf_counter()
    verts, faces, _, _ = marching_cubes(field, 0.0, spacing=(VOXEL_MM,) * 3)
    t_mc = time.perf_counter() - t
    verts = verts.astype(np.float64)
    faces = faces.astype(np.int64)
    t = time.perf_counter()
    indptr, indices = mesh_adjacency(faces, verts.shape[0])
    t_adj = time.perf_counter() - t
    t = time.perf_counter()
    mesh_adjacency(faces, verts.shape[0])
    t_adj2 = time.perf_counter() - t
    np.savez(path, verts=verts, faces=faces, indptr=indptr, indices=indices)
    print(
        f"mesh: {verts.shape[0]} vertices, {faces.shape[0]} faces, marching cubes {t_mc:.1f} s, "
        f"mesh_adjacency {t_adj:.2f} s (first call, incl. numba cache load) / {t_adj2:.2f} s; "
        f"mean edge {edge_mean(verts, indptr, indices):.3f} mm",
        flush=True,
    )


def edge_mean(verts, indptr, indices):
    rows = np.repeat(np.arange(verts.shape[0]), np.diff(indptr))
    return float(np.linalg.norm(verts[rows] - verts[indices], axis=1).mean())


def measure(
    mesh: Path, method: str, radius: float, batch: int, n_seeds: int | None, repeat: int, n_jobs: int
) -> dict:
    from ctc_cad.tasks.neighbourhood import iter_neighbourhoods

    data = np.load(mesh)
    # the CSR is stored with the mesh, so the peak below is the searches' own
    verts, indptr, indices = data["verts"], data["indptr"], data["indices"]
    seeds = np.arange(verts.shape[0] if n_seeds is None else min(n_seeds, verts.shape[0]))
    # compile / load the numba cache outside the timing
    next(iter_neighbourhoods(verts, indptr, indices, radius, seeds=seeds[:10], method=method))
    base_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    walls, cpus = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        c = time.process_time()
        total = 0
        max_size = 0
        for nb in iter_neighbourhoods(
            verts, indptr, indices, radius, seeds=seeds, method=method, batch_size=batch, n_jobs=n_jobs
        ):
            sizes = nb.sizes
            total += int(sizes.sum())
            max_size = max(max_size, int(sizes.max()))
            del nb
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    dc, dt = min(cpus), min(walls)
    return {
        "method": method,
        "radius_mm": radius,
        "n_vertices": int(verts.shape[0]),
        "n_seeds": int(seeds.size),
        "batch": batch,
        "n_jobs": n_jobs,
        "repeat": repeat,
        "seconds": dt,
        "cpu_seconds": dc,
        # best of `repeat` passes; CPU time because the 2-core machine is shared,
        # so wall time includes waiting for the CPU
        "vertices_per_s": seeds.size / dc,
        "vertices_per_wall_s": seeds.size / dt,
        "mean_size": total / seeds.size,
        "max_size": max_size,
        "peak_rss_mb": peak_kb / 1024,
        "peak_above_mesh_mb": (peak_kb - base_kb) / 1024,
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mesh", type=Path, default=Path("/tmp/ctc_torus_mesh.npz"))
    p.add_argument("--radii", type=float, nargs="+", default=[5.0, 3.0])
    p.add_argument("--batch", type=int, default=20000)
    p.add_argument("--methods", default="pgd,ball,geodesic")
    p.add_argument("--geodesic-seeds", type=int, default=100000)
    p.add_argument("--repeat", type=int, default=3, help="passes; the best one is reported")
    p.add_argument("--jobs", type=int, default=1, help="n_jobs threads (vertices/s is per thread)")
    p.add_argument("--one", nargs=3, metavar=("METHOD", "RADIUS", "NSEEDS"), help=argparse.SUPPRESS)
    p.add_argument("--make-mesh", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.make_mesh:
        make_mesh(a.mesh)
        return
    if a.one:
        method, radius, n = a.one
        print(
            json.dumps(
                measure(
                    a.mesh, method, float(radius), a.batch, None if n == "all" else int(n), a.repeat, a.jobs
                )
            )
        )
        return
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    # children inherit ru_maxrss across exec, so this parent process stays small
    if not a.mesh.exists():
        subprocess.run([sys.executable, __file__, "--mesh", str(a.mesh), "--make-mesh"], env=env, check=True)
    rows = []
    for method in a.methods.split(","):
        for r in a.radii:
            n = str(a.geodesic_seeds) if method == "geodesic" else "all"
            out = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--mesh",
                    str(a.mesh),
                    "--batch",
                    str(a.batch),
                    "--repeat",
                    str(a.repeat),
                    "--jobs",
                    str(a.jobs),
                    "--one",
                    method,
                    str(r),
                    n,
                ],
                env=env,
                check=True,
                capture_output=True,
                text=True,
            )
            row = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(
        "\n| method | r (mm) | seeds | mean size | max size | vertices/CPU-s (per core) "
        "| CPU s | vertices/wall-s | peak RSS (MB) | peak above mesh (MB) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for w in rows:
        print(
            f"| {w['method']} | {w['radius_mm']:g} | {w['n_seeds']} | {w['mean_size']:.1f} "
            f"| {w['max_size']} | {w['vertices_per_s']:,.0f} | {w['cpu_seconds']:.2f} "
            f"| {w['vertices_per_wall_s']:,.0f} | {w['peak_rss_mb']:.0f} "
            f"| {w['peak_above_mesh_mb']:.0f} |"
        )


if __name__ == "__main__":
    main()
