"""Old against new compiled kernels in one process, alternating: the fits' kernels, the
pseudo-geodesic search and the mesh merge's two changed steps.

    NUMBA_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        python benchmarks/kernels_ab.py STORE.zarr [--rev ee2460a] [--pairs 6]

``--rev``: the git revision whose ``tasks/adaptive.py``, ``tasks/neighbourhood.py`` and
``tasks/surface.py`` are the "old" (read with ``git show``, loaded as separate modules beside
the installed ones). The mesh stage runs once (``workflows.dataset`` steps); the fit kernels'
arguments are captured from the first four ``adaptive-psf`` chunks, and every pair runs the
old and the new kernel on the same arguments; the outputs are compared (the searches' and the
merge's must be identical, the fits' within 1e-12). Medians of each side and of the per-pair
ratios (new / old) are printed; the first pair is a warm-up (BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def old_module(rev: str, path: str, name: str, tmp: Path):
    """``path`` at ``rev`` as a module named ``name`` (its relative imports made absolute)."""
    text = subprocess.run(
        ["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, text=True, check=True
    )
    src = re.sub(
        r"from \.(\w*) import",
        lambda m: f"from ctc_cad.tasks{'.' + m[1] if m[1] else ''} import",
        text.stdout,
    )
    file = tmp / f"{name}.py"
    file.write_text(src)
    spec = importlib.util.spec_from_file_location(name, file)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def pairs(n, old, new, compare):
    """``n`` alternating (old, new) timings after one warm-up pair: medians and ratio."""
    t_old, t_new = [], []
    for k in range(n + 1):
        a = time.perf_counter()
        ra = old()
        b = time.perf_counter()
        rb = new()
        c = time.perf_counter()
        compare(ra, rb)
        if k:
            t_old.append(b - a)
            t_new.append(c - b)
    o, w = np.array(t_old), np.array(t_new)
    r = w / o
    return f"old {np.median(o):.3f} s, new {np.median(w):.3f} s, ratio {np.median(r):.3f} ({r.min():.3f}-{r.max():.3f})"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("store")
    ap.add_argument("--rev", default="ee2460a")
    ap.add_argument("--pairs", type=int, default=6)
    args = ap.parse_args(argv)

    from ctc_cad.storage.volume import RegionReader
    from ctc_cad.tasks import adaptive, blockmesh, neighbourhood, surface
    from ctc_cad.tasks.methods import parse_methods
    from ctc_cad.workflows import dataset as wd

    tmp = Path(tempfile.mkdtemp())
    old_ad = old_module(args.rev, "tasks/adaptive.py", "old_adaptive", tmp)
    old_nb = old_module(args.rev, "tasks/neighbourhood.py", "old_neighbourhood", tmp)
    old_sf = old_module(args.rev, "tasks/surface.py", "old_surface", tmp)

    store = args.store
    shape = RegionReader(store).attrs["shape"]
    plan = blockmesh.slab_plan(shape)
    seg = wd._mesh_lumen(store, [wd._mesh_statistics(store, z0, z1) for z0, z1 in plan])
    slabs = [wd._mesh_slab(store, seg, z0, z1)["block"] for z0, z1 in plan]
    surf = wd._mesh_merge(store, seg, [{"block": b, "seconds": 0.0} for b in slabs])
    est = parse_methods("adaptive-psf")[0]
    parts = wd._split_surface(surf, wd.chunks_for(store), est.radius_mm + wd.HALO_MARGIN_MM)
    print(f"{len(surf['verts'])} vertices, {len(parts)} chunks; old = {args.rev}")

    captured: dict = {"cell": [], "normal": []}
    real = {"cell": adaptive._cell_fit_kernel, "normal": adaptive._normal_fit_kernel}

    def recorder(kind):
        def run(*a):
            captured[kind].append([x.copy() if isinstance(x, np.ndarray) else x for x in a])
            return real[kind](*a)

        return run

    adaptive._cell_fit_kernel, adaptive._normal_fit_kernel = recorder("cell"), recorder("normal")
    for p in parts[:4]:
        wd._curvature_chunk(p, est, store)
    adaptive._cell_fit_kernel, adaptive._normal_fit_kernel = real["cell"], real["normal"]

    def fits(kernel, kind, n_out):
        outs = []
        for a in captured[kind]:
            a = list(a)
            for k in range(1, n_out + 1):
                a[-k] = np.empty_like(a[-k])
            kernel(*a)
            outs.append(a[-n_out])
        return outs

    def close(ra, rb):
        for x, y in zip(ra, rb, strict=True):
            assert np.array_equal(np.isnan(x), np.isnan(y)) and np.nanmax(np.abs(x - y), initial=0.0) < 1e-12

    for kind, n_out, name in (("cell", 1, "_cell_fit_kernel"), ("normal", 2, "_normal_fit_kernel")):
        old_k, new_k = getattr(old_ad, name), getattr(adaptive, name)
        res = pairs(
            args.pairs,
            lambda k=old_k, c=kind, n=n_out: fits(k, c, n),
            lambda k=new_k, c=kind, n=n_out: fits(k, c, n),
            close,
        )
        print(f"{name}, {len(captured[kind])} calls: {res}")

    jobs = [(p["mesh"].verts, *p["mesh"].adjacency, p["own"]) for p in parts[:6]]

    def searches(mod):
        out = []
        for v, ip, ix, own in jobs:
            g = mod.prepare_graph(v, ip, ix)
            out += [
                mod.pseudo_geodesic_neighbourhood(v, None, None, r, seeds=own, graph=g) for r in (3.0, 5.0)
            ]
        return out

    def same_nb(ra, rb):
        for a, b in zip(ra, rb, strict=True):
            assert all(
                np.array_equal(getattr(a, f), getattr(b, f)) for f in ("indptr", "indices", "distance")
            )

    print(
        f"pseudo-geodesic searches, {len(jobs)} chunks at 3 and 5 mm: {pairs(args.pairs, lambda: searches(old_nb), lambda: searches(neighbourhood), same_nb)}"
    )

    sp = tuple(float(v) for v in RegionReader(store).attrs["spacing"])
    new_steps = (surface._canonical_faces, surface.mesh_vertex_normals)

    def merge(steps):
        surface._canonical_faces, surface.mesh_vertex_normals = steps
        try:
            return blockmesh.merge_slab_meshes(slabs, spacing=sp)
        finally:
            surface._canonical_faces, surface.mesh_vertex_normals = new_steps

    def same_mesh(ra, rb):
        assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(ra, rb, strict=True))

    old_steps = (old_sf._canonical_faces, old_sf.mesh_vertex_normals)
    print(
        f"merge_slab_meshes, {len(slabs)} slabs: {pairs(args.pairs, lambda: merge(old_steps), lambda: merge(new_steps), same_mesh)}"
    )


if __name__ == "__main__":
    main()
