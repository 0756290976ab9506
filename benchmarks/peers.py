"""The phantom meshes of ``phantom_accuracy.py`` through the peer libraries (issue 3, item 9).

Peers (the ``peers`` extra: ``pip install trimesh vtk libigl``, plus ``rtree``, which
trimesh's mean-curvature measure imports, and ``pymeshlab``):

- libigl ``igl.principal_curvature(V, F, radius=k)`` (quadric fit on a k-ring; ``radius`` in
  units of the mean edge length), radii 2, 5 (its default) and 8;
- trimesh ``discrete_mean_curvature_measure`` / ``discrete_gaussian_curvature_measure``
  (Cohen-Steiner & Morvan normal-cycle measures in a ball), ball radius 1.5 and 3 mm, divided
  by the mesh area inside the ball (faces whose centroid is inside) to give H and K;
  k1, k2 = H +- sqrt(max(H^2 - K, 0));
- VTK ``vtkCurvatures`` mean and Gaussian (1-ring, no scale parameter); k1, k2 as for trimesh;
- MeshLab (``pymeshlab``) ``compute_curvature_principal_directions_per_vertex``: its quadric
  fit, and its scale-dependent quadric fit at 1.5 and 3 mm; k1, k2 as for trimesh.

Every peer gets exactly the project's mesh (``prepare_surface``: the same ``verts`` and
``faces`` arrays, in (z, y, x) rows; axis order does not matter to them) and is scored on the
same vertices against the same truth as ``phantom_accuracy.py``.

Orientation: all three report H > 0 on a sphere whose face winding points outward (checked by
:func:`check_conventions` on an analytic sphere at start-up), i.e. they measure bending *away*
from the winding normal. The lumen convention measures bending *toward* the normal into the
lumen, so per vertex ``H_L = -s * H_peer`` with ``s = sign(n_wind . n_ours)``, ``n_wind`` the
area-weighted face normal of the winding and ``n_ours`` the project's normal; K is unchanged;
principal values are negated the same way and re-sorted (k1 >= k2).

The project's ``two-stage``, ``kernel``, ``adaptive`` and ``adaptive-psf`` are run in the same process on the same
meshes.
Speed is points per second of wall time for the curvature call alone (libigl and VTK always
compute every mesh vertex; trimesh and ours only the scored ones; on the torus all vertices
are scored, so its line compares like with like).

    python benchmarks/peers.py [--out docs/figures] [--quick] [--ours-only]

Writes ``accuracy_peers.{csv,png}`` and prints the tables of docs/curvature.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
import phantom_accuracy as pa  # noqa: E402

from ctc_cad.tasks.pipeline import estimate  # noqa: E402
from ctc_cad.tasks.surface import mesh_vertex_normals  # noqa: E402

IGL_RADII = (2, 5, 8)
# MeshLab (pymeshlab) principal-curvature filters: its 1-ring quadric fit, and its
# scale-dependent quadric fit at these absolute scales (mm)
MESHLAB = (
    ("Quadric Fitting", None),
    ("Scale Dependent Quadric Fitting", 1.5),
    ("Scale Dependent Quadric Fitting", 3.0),
)
TRIMESH_RADII = (1.5, 3.0)
OURS = ("two-stage", "kernel", "adaptive", "adaptive-psf")


def _k_from_hk(H, K):
    d = np.sqrt(np.maximum(H * H - K, 0.0))
    return H + d, H - d


def igl_curvature(verts, faces, *, radius):
    """libigl quadric-fit principal curvatures, as reported (sign: winding-outward convex > 0)."""
    import igl

    V = np.ascontiguousarray(verts, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    _, _, pv1, pv2, _ = igl.principal_curvature(V, F, radius=int(radius))
    return {"H": 0.5 * (pv1 + pv2), "K": pv1 * pv2, "ka": pv1, "kb": pv2}


def trimesh_curvature(verts, faces, points_idx, *, radius):
    """trimesh ball measures at ``verts[points_idx]`` divided by the mesh area in the ball."""
    import trimesh
    from trimesh.curvature import discrete_gaussian_curvature_measure, discrete_mean_curvature_measure

    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False, validate=False)
    pts = np.asarray(verts)[points_idx]
    hm = discrete_mean_curvature_measure(mesh, pts, radius)
    km = discrete_gaussian_curvature_measure(mesh, pts, radius)
    tri = np.asarray(verts)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    hits = cKDTree(tri.mean(axis=1)).query_ball_point(pts, radius)
    ball_area = np.array([area[h].sum() for h in hits])
    H, K = hm / ball_area, km / ball_area
    ka, kb = _k_from_hk(H, K)
    return {"H": H, "K": K, "ka": ka, "kb": kb}


def meshlab_curvature(verts, faces, *, method, scale=None):
    """pymeshlab ``compute_curvature_principal_directions_per_vertex`` mean and Gaussian
    curvature (one call each; the vertex order is kept, ``autoclean=False``)."""
    import pymeshlab

    out = {}
    for kind in ("Mean", "Gaussian"):
        ms = pymeshlab.MeshSet()
        ms.add_mesh(
            pymeshlab.Mesh(
                vertex_matrix=np.ascontiguousarray(verts, dtype=np.float64),
                face_matrix=np.ascontiguousarray(faces, dtype=np.int32),
            )
        )
        kw = {} if scale is None else {"scale": pymeshlab.PureValue(float(scale))}
        ms.compute_curvature_principal_directions_per_vertex(
            method=method, curvcolormethod=f"{kind} Curvature", autoclean=False, **kw
        )
        m = ms.current_mesh()
        if m.vertex_number() != len(verts):
            raise RuntimeError("meshlab changed the vertex count")
        out[kind] = np.asarray(m.vertex_scalar_array(), dtype=np.float64)
    ka, kb = _k_from_hk(out["Mean"], out["Gaussian"])
    return {"H": out["Mean"], "K": out["Gaussian"], "ka": ka, "kb": kb}


def _meshlab_child(conn, verts, faces, method, scale):
    try:
        conn.send(meshlab_curvature(verts, faces, method=method, scale=scale))
    except Exception as e:  # reported by the parent
        conn.send(repr(e))
    conn.close()


def meshlab_curvature_isolated(verts, faces, *, method, scale=None):
    """:func:`meshlab_curvature` in a child process: pymeshlab's scale-dependent fit aborts the
    process on some small meshes (glibc "double free"); then every value is NaN."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_meshlab_child, args=(child, verts, faces, method, scale))
    proc.start()
    child.close()
    try:
        res = parent.recv() if parent.poll(600) else "timeout"
    except EOFError:  # the child died
        res = None
    proc.join()
    if isinstance(res, dict):
        return res
    print(f"meshlab {method} {scale}: failed ({res if isinstance(res, str) else proc.exitcode})")
    nan = np.full(len(verts), np.nan)
    return {"H": nan, "K": nan, "ka": nan, "kb": nan}


def vtk_curvature(verts, faces):
    """VTK vtkCurvatures mean and Gaussian curvature at every vertex."""
    import vtk
    from vtk.util import numpy_support as ns

    pts = vtk.vtkPoints()
    pts.SetData(ns.numpy_to_vtk(np.ascontiguousarray(verts, dtype=np.float64), deep=1))
    f = np.ascontiguousarray(faces, dtype=np.int64)
    cells = vtk.vtkCellArray()
    cells.SetData(
        ns.numpy_to_vtkIdTypeArray(np.arange(0, 3 * len(f) + 1, 3, dtype=np.int64), deep=1),
        ns.numpy_to_vtkIdTypeArray(f.ravel(), deep=1),
    )
    poly = vtk.vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)
    out = {}
    for kind, arr in (("Mean", "Mean_Curvature"), ("Gaussian", "Gauss_Curvature")):
        cv = vtk.vtkCurvatures()
        cv.SetInputData(poly)
        getattr(cv, f"SetCurvatureTypeTo{kind}")()
        cv.Update()
        out[kind] = ns.vtk_to_numpy(cv.GetOutput().GetPointData().GetArray(arr)).astype(float)
    ka, kb = _k_from_hk(out["Mean"], out["Gaussian"])
    return {"H": out["Mean"], "K": out["Gaussian"], "ka": ka, "kb": kb}


def to_lumen(res, sign):
    """Peer output (convex w.r.t. the winding normal > 0) -> lumen convention, k1 >= k2."""
    ka, kb = -sign * res["ka"], -sign * res["kb"]
    return {"H": -sign * res["H"], "K": res["K"], "k1": np.maximum(ka, kb), "k2": np.minimum(ka, kb)}


def check_conventions(R=5.03):
    """All peers must give H ~ +1/R on a sphere wound outward; returns the measured values."""
    from skimage.measure import marching_cubes

    h = 0.5
    g = np.arange(-8, 8.01, h)
    Z, Y, X = np.meshgrid(g, g, g, indexing="ij")
    v, f, _, _ = marching_cubes(np.sqrt(X**2 + Y**2 + Z**2) - R, 0.0, spacing=(h, h, h))
    v = np.ascontiguousarray(v + g[0], dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int64)
    n = mesh_vertex_normals(v, f)
    if np.mean(np.sum(n * v, axis=1) > 0) < 0.5:
        f = np.ascontiguousarray(f[:, ::-1])
    idx = np.arange(0, len(v), 7)
    got = {
        "igl": np.median(igl_curvature(v, f, radius=5)["H"][idx]),
        "trimesh": np.median(trimesh_curvature(v, f, idx, radius=2.0)["H"]),
        "vtk": np.median(vtk_curvature(v, f)["H"][idx]),
        "meshlab": np.median(meshlab_curvature(v, f, method="Quadric Fitting")["H"][idx]),
    }
    for name, H in got.items():
        if not 0.5 < H * R < 1.5:  # a sign check: VTK's 1-ring H reads ~17 % high here
            raise RuntimeError(
                f"{name}: H = {H:.4f} on an outward sphere of R = {R}, "
                "expected about +1/R: its sign convention changed"
            )
    return got


def run_case(name, grid, noise, seed=0, *, peers=True):
    """Rows of one phantom/grid/noise case: ours, then (``peers``) every peer library."""
    ph = pa.make_phantom(name, grid, noise, seed)
    surf, seeds, truth = pa.surface_and_targets(ph)
    verts, faces, normals = surf["verts"], surf["faces"], surf["normals"]
    sign = np.sign(np.sum(mesh_vertex_normals(verts, faces) * normals, axis=1))
    base = {"phantom": name, "grid": grid, "noise_hu": noise, "n_verts_mesh": len(verts)}
    rows = []

    def add(library, param, res_seeds, seconds, n_points):
        rows.append(
            {
                **base,
                "library": library,
                "param": param,
                **pa.score(res_seeds, truth, iso_H=ph.iso_H),
                "seconds": seconds,
                "points_per_s": n_points / seconds,
                "wrong_orientation": float(np.mean(sign[seeds] <= 0)),
            }
        )

    for m in OURS:
        t0 = time.perf_counter()
        est = estimate(
            verts, normals, faces, m, seeds=seeds, volume=surf["clean"], spacing=ph.spacing, origin=ph.origin
        )
        add("ctc-cad", m, est, time.perf_counter() - t0, len(seeds))
    if not peers:
        return rows
    for r in IGL_RADII:
        t0 = time.perf_counter()
        res = igl_curvature(verts, faces, radius=r)
        dt = time.perf_counter() - t0
        add(
            "libigl",
            f"radius={r}",
            to_lumen({k: v[seeds] for k, v in res.items()}, sign[seeds]),
            dt,
            len(verts),
        )
    for r in TRIMESH_RADII:
        t0 = time.perf_counter()
        res = trimesh_curvature(verts, faces, seeds, radius=r)
        add("trimesh", f"ball={r:g}mm", to_lumen(res, sign[seeds]), time.perf_counter() - t0, len(seeds))
    t0 = time.perf_counter()
    res = vtk_curvature(verts, faces)
    dt = time.perf_counter() - t0
    add("vtk", "1-ring", to_lumen({k: v[seeds] for k, v in res.items()}, sign[seeds]), dt, len(verts))
    for method, scale in MESHLAB:
        t0 = time.perf_counter()
        res = meshlab_curvature_isolated(verts, faces, method=method, scale=scale)
        dt = time.perf_counter() - t0
        param = "quadric 1-ring" if scale is None else f"scale-dependent {scale:g}mm"
        add("meshlab", param, to_lumen({k: v[seeds] for k, v in res.items()}, sign[seeds]), dt, len(verts))
    return rows


COLUMNS = (
    "phantom",
    "grid",
    "noise_hu",
    "library",
    "param",
    "n",
    "n_verts_mesh",
    "nan_frac",
    "stage2_frac",
    "med_dH",
    "p95_dH",
    "med_dk1",
    "p95_dk1",
    "med_dk2",
    "p95_dk2",
    "med_rel_H",
    "bias_rel_H",
    "med_rel_H_iso",
    "sign_ok",
    "si_gt_1.2",
    "ridge_like",
    "polyp_like",
    "seconds",
    "points_per_s",
    "wrong_orientation",
)


def write_csv(rows, path):
    pa.write_csv(rows, path, COLUMNS)


def read_csv(path):
    rows = pa.read_csv(path, COLUMNS, first_numeric=5)
    for r in rows:
        r["noise_hu"] = float(r["noise_hu"])
    return rows


def _no_worse(ours: float, peer: float) -> bool:
    """ours <= peer, a relative difference under 1e-4 counting as equal: on the coarsely
    sampled fold crests ctc-cad's crest ball is the normal-cycle measure trimesh's ball
    computes, in another order and with the dihedral angles by atan2 where trimesh takes
    arccos (which loses ~1e-8 rad on a nearly flat edge); they differ by 1e-14 to 1e-8 mm^-1.
    The peers' rows of an ``--ours-only`` run are read back from the CSV's five significant
    digits, so no comparison can be finer than that."""
    return ours <= peer * (1.0 + 1e-4)


def best_peer_table(rows):
    """Per phantom/grid/noise: ours (two-stage, kernel, adaptive, adaptive-psf where the CSV has
    it), each peer at its best parameter; verdicts (adaptive, adaptive-psf) per case."""
    keys = []
    for r in rows:
        k = (r["phantom"], r["grid"], float(r["noise_hu"]))
        if k not in keys:
            keys.append(k)
    lines = [
        "| phantom | grid | noise | two-stage | kernel | **adaptive** | **adaptive-psf** | libigl (best k) "
        "| trimesh (best ball) | VTK | meshlab (best) | best peer | adaptive ≤ best peer? "
        "| adaptive-psf ≤ best peer? |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    verdicts = []
    for k in keys:
        sel = [r for r in rows if (r["phantom"], r["grid"], float(r["noise_hu"])) == k]
        ours = {r["param"]: r for r in sel if r["library"] == "ctc-cad"}
        best = {}
        for lib in ("libigl", "trimesh", "vtk", "meshlab"):
            cand = [r for r in sel if r["library"] == lib and np.isfinite(r["med_dH"])]
            if cand:
                best[lib] = min(cand, key=lambda r: r["med_dH"])
        top = min(best.values(), key=lambda r: r["med_dH"])
        ok = _no_worse(ours["adaptive"]["med_dH"], top["med_dH"])
        psf = ours.get("adaptive-psf")
        ok_psf = psf is not None and _no_worse(psf["med_dH"], top["med_dH"])
        verdicts.append((ok, ok_psf))

        def cell(r, param=False):
            s = f"{r['med_dH']:.4f}"
            return s + (f" ({r['param'].split('=')[-1]})" if param else "")

        ml = cell(best["meshlab"], True) if "meshlab" in best else "–"
        lines.append(
            f"| {k[0]} | {k[1]} | {k[2]:g} | {cell(ours['two-stage'])} "
            f"| {cell(ours['kernel'])} | **{cell(ours['adaptive'])}** "
            f"| **{cell(psf) if psf else '–'}** | {cell(best['libigl'], True)} "
            f"| {cell(best['trimesh'], True)} | {cell(best['vtk'])} | {ml} "
            f"| {top['library']} | {'yes' if ok else '**no**'} | {'yes' if ok_psf else '**no**'} |"
        )
    return "\n".join(lines), verdicts


def detail_table(rows, *, grid="aniso", noise=20.0):
    """Every library and parameter at one grid / noise level."""
    lines = [
        "| phantom | library | parameter | med / p95 \\|ΔH\\| | med / p95 \\|Δk2\\| "
        "| med rel. H | sign ok | SI > 1.2 | polyp-like |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["grid"] != grid or float(r["noise_hu"]) != noise:
            continue
        si = f"{100 * r['si_gt_1.2']:.0f} %" if r["phantom"].startswith("fold") else ""
        lines.append(
            f"| {r['phantom']} | {r['library']} | {r['param']} "
            f"| {r['med_dH']:.4f} / {r['p95_dH']:.4f} | {r['med_dk2']:.4f} / {r['p95_dk2']:.4f} "
            f"| {100 * r['med_rel_H']:.1f} % | {100 * r['sign_ok']:.1f} % "
            f"| {si} "
            f"| {100 * r['polyp_like']:.0f} % |"
        )
    return "\n".join(lines)


def speed_table(rows, phantom="torus"):
    lines = [
        "| grid | noise | library | parameter | points | s | points/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["phantom"] != phantom:
            continue
        n = r["points_per_s"] * r["seconds"]
        lines.append(
            f"| {r['grid']} | {r['noise_hu']:g} | {r['library']} | {r['param']} "
            f"| {n:.0f} | {r['seconds']:.2f} | {r['points_per_s']:.3g} |"
        )
    return "\n".join(lines)


def plot(rows, path):
    """Median |dH| per phantom: ours and each peer at its best parameter, 20 HU noise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = (
        ("ctc-cad", "two-stage"),
        ("ctc-cad", "kernel"),
        ("ctc-cad", "adaptive"),
        ("ctc-cad", "adaptive-psf"),
        ("libigl", None),
        ("trimesh", None),
        ("vtk", None),
    )
    phantoms = list(dict.fromkeys(r["phantom"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(15, 4.5), sharey=True)
    for ax, grid in zip(axes, ("aniso", "iso"), strict=True):
        w = 0.8 / len(series)
        for j, (lib, param) in enumerate(series):
            vals = []
            for p in phantoms:
                c = [
                    r["med_dH"]
                    for r in rows
                    if r["phantom"] == p
                    and r["grid"] == grid
                    and float(r["noise_hu"]) == pa.NOISE_HU
                    and r["library"] == lib
                    and (param is None or r["param"] == param)
                ]
                vals.append(min(c) if c else np.nan)
            label = {"ctc-cad": param, "vtk": "vtk (1-ring)"}.get(lib, f"{lib} (best parameter)")
            ax.bar(np.arange(len(phantoms)) + (j - len(series) / 2 + 0.5) * w, vals, w, label=label)
        ax.set_xticks(np.arange(len(phantoms)), phantoms)
        ax.set_yscale("log")
        ax.set_title(f"median |ΔH| (mm$^{{-1}}$), {grid} grid, noise {pa.NOISE_HU:g} HU", fontsize=9)
    axes[0].set_ylabel("median |ΔH| (mm$^{-1}$)")
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/figures")
    ap.add_argument("--quick", action="store_true", help="aniso grid with noise only")
    ap.add_argument("--phantoms", default=",".join(pa.PHANTOMS))
    ap.add_argument("--from-csv", action="store_true")
    ap.add_argument(
        "--ours-only",
        action="store_true",
        help="recompute only ctc-cad's rows; keep the peers' rows of the existing CSV (the same "
        "seeded meshes, so the same peer results; their timings are then from that earlier run)",
    )
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "accuracy_peers.csv"
    if args.from_csv:
        rows = read_csv(path)
    else:
        kept = [r for r in read_csv(path) if r["library"] != "ctc-cad"] if args.ours_only else []
        if not args.ours_only:
            print("conventions (H on an outward sphere, R = 5.03 mm):", check_conventions())
        rows = []
        grids = ("aniso",) if args.quick else ("aniso", "iso")
        noises = (pa.NOISE_HU,) if args.quick else (pa.NOISE_HU, 0.0)
        for name in args.phantoms.split(","):
            for grid in grids:
                for noise in noises:
                    t0 = time.perf_counter()
                    rows += run_case(name, grid, noise, peers=not args.ours_only)
                    key = (name, grid, float(noise))
                    rows += [r for r in kept if (r["phantom"], r["grid"], r["noise_hu"]) == key]
                    print(f"{name} {grid} noise={noise:g}: {time.perf_counter() - t0:.1f} s", flush=True)
        write_csv(rows, path)
    plot(rows, out / "accuracy_peers.png")
    table, verdicts = best_peer_table(rows)
    print("\n### median |ΔH| (mm^-1)\n")
    print(table)
    for j, m in enumerate(("adaptive", "adaptive-psf")):
        print(f"\n{m} no worse than the best peer in {sum(v[j] for v in verdicts)} of {len(verdicts)} cases")
    for grid in ("aniso", "iso"):
        print(f"\n### all peers, {grid}, noise {pa.NOISE_HU:g} HU\n")
        print(detail_table(rows, grid=grid, noise=pa.NOISE_HU))
    print("\n### speed on the torus\n")
    print(speed_table(rows))


if __name__ == "__main__":
    main()
