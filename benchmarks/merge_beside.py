"""How much the σ task slows the mesh merge it runs beside (two threads of one process).

    python benchmarks/merge_beside.py STORE.zarr [--repeats 3]

The mesh stage's statistics, lumen and slab steps are run once (the workflow's own task
functions, ``workflows.dataset``). Then, ``--repeats`` times: the merge task
(``_mesh_merge``) alone, then beside, on a second thread, the whole σ task from the slab
meshes (``_psf_sigma_slabs``) and each of its parts: the slab meshes joined
(``tasks.blockmesh.slab_surface_points``), the store's bands read and cleansed
(``_volume_region``, as the task reads them), and the edge profile and fit on regions read
before. Wall seconds of each, alone and together, are printed per repeat; compare within a
row (the machine's speed drifts between rows).

Then two checks of the machine and the merge's parts: the mesh's small components
(``tasks.surface.large_component_vertices``, a compiled union-find) against scipy's sparse
graph and ``connected_components`` (what it replaced) on the merged mesh, the same mask; and
two compiled loops (no GIL), compute-bound and memory-bound, alone and on two threads at
once (separate cores slow neither of the first; a shared memory path slows the second).
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np

from ctc_cad.storage.volume import RegionReader
from ctc_cad.tasks import blockmesh, surface
from ctc_cad.tasks.methods import parse_estimator
from ctc_cad.tasks.pipeline import warm_up
from ctc_cad.tasks.psf import add_profiles, edge_profile, profile_picks, psf_sigma
from ctc_cad.workflows import dataset as wd


def _timed(fn, out, key):
    t0 = time.perf_counter()
    fn()
    out[key] = time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    store = args.store
    attrs = RegionReader(store).attrs
    sp, org = tuple(attrs["spacing"]), tuple(attrs["origin"])
    plan = blockmesh.slab_plan(attrs["shape"])
    seg = wd._mesh_lumen(store, [wd._mesh_statistics(store, z0, z1) for z0, z1 in plan])
    slabs = [wd._mesh_slab(store, seg, z0, z1) for z0, z1 in plan]
    warm_up([parse_estimator("adaptive-psf")])
    blocks = [s["block"] for s in slabs]
    verts, faces, normals = blockmesh.slab_surface_points(blocks, plan, spacing=sp, origin=org)
    pick, band = profile_picks(verts, faces)
    groups = [pick[band == b] for b in np.unique(band)]

    def read_bands():
        reader = RegionReader(store)
        return [
            wd._volume_region(reader, np.concatenate([verts[g] - 3.5, verts[g] + 3.5]), seg["colonic_runs"])
            for g in groups
        ]

    regions = read_bands()
    org0, sp0 = np.asarray(org, float), np.asarray(sp, float)

    def profile():
        prof = None
        for g, (clean, _, origin) in zip(groups, regions, strict=True):
            lo = np.rint((np.asarray(origin) - org0) / sp0).astype(int)
            p = edge_profile(clean, verts, normals, spacing=sp0, origin=org0, pick=g, index_offset=lo)
            prof = p if prof is None else add_profiles(prof, p)
        return psf_sigma(prof)

    parts = {
        "the whole sigma task": lambda: wd._psf_sigma_slabs(store, seg, slabs),
        "slab_surface_points": lambda: blockmesh.slab_surface_points(blocks, plan, spacing=sp, origin=org),
        "the bands read": read_bands,
        "profile and fit": profile,
    }

    def merge():
        return wd._mesh_merge(store, seg, slabs)

    merge()
    print(f"{len(verts)} vertices, {len(plan)} slabs, {len(groups)} bands read; wall s")
    print("| beside the merge | merge alone | it alone | merge beside it | it beside the merge |")
    print("|---|---|---|---|---|")
    for name, fn in parts.items():
        fn()
        for _ in range(args.repeats):
            alone, both = {}, {}
            _timed(merge, alone, "m")
            _timed(fn, alone, "x")
            threads = [
                threading.Thread(target=_timed, args=(merge, both, "m")),
                threading.Thread(target=_timed, args=(fn, both, "x")),
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            print(f"| {name} | {alone['m']:.3f} | {alone['x']:.3f} | {both['m']:.3f} | {both['x']:.3f} |")
    _components(merge())
    _two_loops()


def _scipy_components(faces, nv, min_vertices=100):
    from scipy import sparse
    from scipy.sparse import csgraph

    rows, cols = np.r_[faces[:, 0], faces[:, 1]], np.r_[faces[:, 1], faces[:, 2]]
    g = sparse.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(nv, nv))
    _, comp = csgraph.connected_components(g, directed=False)
    used = np.zeros(nv, dtype=bool)
    used[faces.ravel()] = True
    return used & (np.bincount(comp[used], minlength=nv)[comp] >= min_vertices)


def _components(surf):
    verts, faces = surf["verts"], surf["faces"]
    got = surface.large_component_vertices(verts, faces)
    want = _scipy_components(faces, len(verts))
    t = {}
    for name, fn in (
        ("union-find", lambda: surface.large_component_vertices(verts, faces)),
        ("scipy", lambda: _scipy_components(faces, len(verts))),
    ):
        runs = []
        for _ in range(5):
            t0 = time.perf_counter()
            fn()
            runs.append(time.perf_counter() - t0)
        t[name] = float(np.median(runs))
    print(
        f"small components of the merged mesh: union-find {t['union-find']:.4f} s, scipy {t['scipy']:.4f} s "
        f"(median of 5), the same mask: {bool(np.array_equal(got, want))}"
    )


def _two_loops():
    from numba import njit

    @njit(nogil=True)
    def compute(n):
        s = 0.0
        for i in range(n):
            s += (i % 7) * 0.5 / (1.0 + (i % 13))
        return s

    @njit(nogil=True)
    def memory(a, reps):
        s = 0.0
        for _ in range(reps):
            for i in range(0, a.shape[0], 8):
                s += a[i]
        return s

    a = np.random.default_rng(0).random(8_000_000)
    compute(10)
    memory(a[:80], 1)
    for name, fn in (
        ("compute-bound", lambda: compute(200_000_000)),
        ("memory-bound", lambda: memory(a, 60)),
    ):
        one, two = {}, {}
        _timed(fn, one, 0)
        threads = [threading.Thread(target=_timed, args=(fn, two, k)) for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        print(f"{name} loop: one thread {one[0]:.3f} s, two at once {two[0]:.3f} and {two[1]:.3f} s")


if __name__ == "__main__":
    main()
