"""Reproduce Huang, Summers & Hara (2005) Figs. 4 and 5: patch curvature on the "unit sphere".

The paper's "unit sphere" is read as a sphere of radius 10 mm (curvature 1 cm^-1): its plots span
0.4-1.4 and its PGD sample at r = 5 mm has 93 vertices, which fits a marching-cubes mesh at
~1 mm vertex spacing on a 10 mm sphere (our mesh: 61-100 vertices within 5 mm, median ~86).
The mesh is marching cubes (skimage) of the implicit sphere 10 - |x| on 1 mm voxels. Normals
point outward (into the "air", so H = -1/R): either the exact radial normals at the vertices, or
area-weighted face normals of the mesh (about 2 degrees off; the paper's normals were estimated
too, from a kernel gradient).

Fig. 4: min and max curvature magnitude (cm^-1) vs sample size m, the first m PGD neighbours
(BFS order) at r = 5 mm; spline from 16 to 93 samples, quadratic and paraboloid from 9; with
mesh normals (fig4_sample_size.png) and exact normals (fig4_sample_size_exact_normals.png).
Fig. 5: the same at the full 5 mm sample vs the angular error of the normal (the exact normal
tilted by the angle in a random tangent direction per vertex), 0-50 degrees.

Writes docs/figures/fig4_sample_size{,_exact_normals}.{csv,png} and
docs/figures/fig5_normal_error.{csv,png}.

    python benchmarks/paper_fig4_fig5.py [--out docs/figures] [--speed]

``--speed`` also times ``two_stage_curvature`` end to end (neighbourhoods included) on a
marching-cubes sphere of >= 500k vertices, on one core.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
from skimage.measure import marching_cubes

from ctc_cad.tasks.adaptive import oriented_mesh_normals
from ctc_cad.tasks.neighbourhood import mesh_adjacency, pseudo_geodesic_neighbourhood
from ctc_cad.tasks.patch import fit_patches, two_stage_curvature

R_MM = 10.0
RADIUS_MM = 5.0
MODELS = ("spline", "quadratic", "paraboloid")
MIN_M = {"spline": 16, "quadratic": 9, "paraboloid": 9}
M_MAX = 93
ANGLES = np.arange(0.0, 50.01, 2.5)


def sphere_mesh(R=R_MM, h=1.0, centre=(0.0, 0.0, 0.0)):
    """Marching-cubes mesh of the implicit sphere ``R - |x - c|`` at voxel size ``h`` (mm)."""
    n = int(np.ceil(R / h)) + 3
    g = np.arange(-n, n + 1) * h
    Z, Y, X = np.meshgrid(g, g, g, indexing="ij")
    verts, faces, _, _ = marching_cubes(R - np.sqrt(X**2 + Y**2 + Z**2), 0.0, spacing=(h, h, h))
    verts = verts + g[0]
    normals = verts / np.linalg.norm(verts, axis=1, keepdims=True)
    return verts + np.asarray(centre), faces, normals


def tilt(normals, angle_deg, rng):
    """Rotate each unit normal by ``angle_deg`` toward a random tangent direction."""
    t = rng.normal(size=normals.shape)
    t -= np.sum(t * normals, axis=1, keepdims=True) * normals
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    a = np.deg2rad(angle_deg)
    return np.cos(a) * normals + np.sin(a) * t


def magnitudes_cm(res):
    """(min |k|, max |k|) in cm^-1."""
    a, b = np.abs(res["k1"]) * 10.0, np.abs(res["k2"]) * 10.0
    return np.minimum(a, b), np.maximum(a, b)


def stats(x):
    x = x[np.isfinite(x)]
    return (
        float(np.mean(x)),
        float(np.std(x)),
        float(np.percentile(x, 10)),
        float(np.percentile(x, 90)),
        len(x),
    )


def fig4_rows(verts, normals, nbhd, m_values=None):
    """Rows (model, m, which, mean, sd, p10, p90, n_vertices) of Fig. 4."""
    sizes = np.diff(nbhd.indptr)
    rows = []
    m_values = range(9, M_MAX + 1) if m_values is None else m_values
    for model in MODELS:
        for m in m_values:
            if m < MIN_M[model]:
                continue
            seeds = nbhd.seeds[sizes >= m]  # only vertices whose 5 mm sample has m vertices
            if len(seeds) < 20:
                continue
            res = fit_patches(verts, normals, nbhd, model=model, seeds=seeds, max_samples=m)
            for which, val in zip(("min", "max"), magnitudes_cm(res), strict=True):
                rows.append((model, m, which, *stats(val)))
    return rows


def fig5_rows(verts, normals, nbhd, angles=ANGLES, seed=0):
    """Rows (model, angle, which, mean, sd, p10, p90, n_vertices) of Fig. 5."""
    rng = np.random.default_rng(seed)
    rows = []
    for ang in angles:
        sn = tilt(normals[nbhd.seeds], ang, rng)
        for model in MODELS:
            res = fit_patches(verts, normals, nbhd, model=model, seed_normals=sn)
            for which, val in zip(("min", "max"), magnitudes_cm(res), strict=True):
                rows.append((model, float(ang), which, *stats(val)))
    return rows


def _write_csv(path, xname, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", xname, "curvature", "mean_cm-1", "sd", "p10", "p90", "n_vertices"])
        for r in rows:
            w.writerow([r[0], r[1], r[2]] + [f"{v:.6g}" for v in r[3:7]] + [r[7]])


def _plot(path, xname, xlabel, title, rows, ylim):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"spline": "tab:blue", "quadratic": "tab:green", "paraboloid": "tab:red"}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for model in MODELS:
        for which, ls in (("min", "--"), ("max", "-")):
            sel = [r for r in rows if r[0] == model and r[2] == which]
            x = np.array([r[1] for r in sel])
            mean = np.array([r[3] for r in sel])
            ax.plot(x, mean, ls, color=colours[model], label=f"{which} curvature ({model})")
            ax.fill_between(x, [r[5] for r in sel], [r[6] for r in sel], color=colours[model], alpha=0.08)
    ax.axhline(1.0, color="k", lw=0.6)
    ax.set_ylim(*ylim)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("curvature magnitude (cm$^{-1}$); truth 1")
    ax.set_title(title + "\nmean over vertices, band = 10-90th percentile")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def speed(n_target=500_000):
    """Two-stage vertices per second on one core, neighbourhoods included.

    Reports wall and process CPU time (the CPU figure is the per-core rate when the machine is
    shared). ``tau=1e-9`` sends every vertex to stage 2: the worst case.
    """
    R = np.sqrt(n_target / 1.45 / (4 * np.pi))  # ~1.45 MC vertices per mm^2 at 1 mm voxels
    verts, faces, normals = sphere_mesh(R=R)
    indptr, indices = mesh_adjacency(faces, len(verts))
    V = len(verts)
    two_stage_curvature(verts, normals, indptr, indices, seeds=np.arange(200))  # JIT warm-up
    blk = np.arange(min(V, 16384))

    def timed(fn):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        return out, time.perf_counter() - w, time.process_time() - c

    nb, w, c = timed(lambda: pseudo_geodesic_neighbourhood(verts, indptr, indices, 5.0, seeds=blk))
    print(f"sphere R={R:.1f} mm: {V} vertices, mean PGD size {nb.sizes.mean():.1f} at 5 mm")
    print(f"  PGD 5 mm ({len(blk)} seeds): {c / len(blk) * 1e6:.2f} us/vertex CPU")
    for model in ("spline", "quadratic", "paraboloid"):
        _, w, c = timed(lambda model=model: fit_patches(verts, normals, nb, model=model, radius_mm=5.0))
        print(f"  {model} fit at 5 mm: {c / len(blk) * 1e6:.2f} us/vertex CPU")
    for tau, what in ((None, "tau=TAU"), (1e-9, "all to stage 2")):
        kw = {} if tau is None else {"tau": tau}
        out, w, c = timed(lambda kw=kw: two_stage_curvature(verts, normals, indptr, indices, **kw))
        print(
            f"  two-stage end to end ({what}, stage 2 at {np.mean(out['stage'] == 2):.0%}): "
            f"wall {w:.2f} s = {V / w:,.0f} v/s; CPU {c:.2f} s = {V / c:,.0f} v/s"
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "figures"))
    ap.add_argument("--speed", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    verts, faces, normals = sphere_mesh()
    indptr, indices = mesh_adjacency(faces, len(verts))
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, RADIUS_MM)
    sizes = nb.sizes
    print(
        f"sphere R={R_MM} mm, 1 mm voxels: {len(verts)} vertices; PGD sample at "
        f"{RADIUS_MM} mm: min {sizes.min()}, median {np.median(sizes):.0f}, max {sizes.max()}; "
        f"{np.mean(sizes >= M_MAX):.0%} of vertices have >= {M_MAX}"
    )
    t0 = time.perf_counter()
    mn = oriented_mesh_normals(verts, faces, normals)
    err = np.degrees(np.arccos(np.clip(np.sum(mn * normals, axis=1), -1, 1)))
    print(f"mesh normals: angular error mean {err.mean():.2f}, max {err.max():.2f} degrees")
    for tag, nrm, what in (("", mn, "mesh normals"), ("_exact_normals", normals, "exact normals")):
        rows = fig4_rows(verts, nrm, nb)
        _write_csv(out / f"fig4_sample_size{tag}.csv", "m", rows)
        _plot(
            out / f"fig4_sample_size{tag}.png",
            "m",
            "sample size m (first m PGD vertices, r = 5 mm)",
            f"Fig. 4: sphere R = 10 mm, accuracy vs sample size ({what})",
            rows,
            (0.4, 1.4),
        )
        if not tag:
            rows4 = rows
    rows5 = fig5_rows(verts, normals, nb)
    _write_csv(out / "fig5_normal_error.csv", "angle_deg", rows5)
    _plot(
        out / "fig5_normal_error.png",
        "angle",
        "normal angular error (degrees)",
        "Fig. 5: sphere R = 10 mm, accuracy vs normal error (r = 5 mm)",
        rows5,
        (0.0, 3.0),
    )
    print(f"figures written to {out} in {time.perf_counter() - t0:.1f} s")
    for rows, x in ((rows4, (9, 16, 30, 60, 93)), (rows5, (0.0, 10.0, 20.0, 30.0, 40.0, 50.0))):
        for model in MODELS:
            line = []
            for xv in x:
                sel = {r[2]: r for r in rows if r[0] == model and r[1] == xv}
                if sel:
                    line.append(f"{xv:g}: {sel['min'][3]:.3f}/{sel['max'][3]:.3f}")
            print(f"  {model:10s} " + "  ".join(line))
    if args.speed:
        speed()


if __name__ == "__main__":
    main()
