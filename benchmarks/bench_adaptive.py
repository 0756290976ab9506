"""CPU time of the ``adaptive`` estimator end to end against the kernel method, one process, one thread.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        python benchmarks/bench_adaptive.py STORE.zarr [--repeats 3] [--baseline OLD_ADAPTIVE.py] [--psf]

STORE is a paper-scale dataset (``ctc-cad synth DIR --scale paper --patients 1``). The wall mesh
is made once (``prepare_surface``, not timed); then, ``--repeats`` times in turn, every contender
computes every vertex: ``adaptive`` as ``tasks.pipeline.estimate`` runs it (mesh adjacency,
mesh normals, both passes, the coarse cells), the kernel method (``kernel_curvature`` on the
cleansed volume) and, with ``--baseline``, an older ``tasks/adaptive.py`` loaded from a file
(for example ``git show 308d289:tasks/adaptive.py > adaptive_308d289.py``; its relative
imports are rewritten to the installed package). Alternating the contenders keeps the ratios
meaningful on a shared machine; the medians of the per-round CPU seconds and ratios are printed.
With ``--psf`` the PSF-corrected ``adaptive-psf`` runs too (``adaptive_curvature(...,
psf_sigma=...)``), with the sigma measured once from the CT (``tasks.psf``; that measurement is
timed on its own and printed with the sigma and, for a synthetic store, the PSF it was made
with).
Numba kernels are compiled (or loaded from the cache) by a warm-up first.
Like ``ctc-cad`` itself, it runs without numpy's huge-page advice (set ``NUMPY_MADVISE_HUGEPAGE=1``
to time with it; docs/workflow.md, "Memory pages").
"""

from __future__ import annotations

import argparse
import importlib.util
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ctc_cad.storage.volume import open_volume
from ctc_cad.tasks import adaptive
from ctc_cad.tasks.isosurface import kernel_curvature
from ctc_cad.tasks.neighbourhood import mesh_adjacency
from ctc_cad.tasks.pipeline import prepare_surface
from ctc_cad.workflows.schedulers import no_numpy_hugepages


def _load_baseline(path):
    src = Path(path).read_text()
    src = src.replace("from .patch import", "from ctc_cad.tasks.patch import")
    src = src.replace("from .neighbourhood import", "from ctc_cad.tasks.neighbourhood import")
    tmp = Path(tempfile.mkdtemp()) / "adaptive_baseline.py"
    tmp.write_text(src)
    spec = importlib.util.spec_from_file_location("adaptive_baseline", tmp)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", help="an older tasks/adaptive.py to time beside this one")
    ap.add_argument("--psf", action="store_true", help="time adaptive-psf too")
    args = ap.parse_args(argv)
    no_numpy_hugepages()  # as ctc-cad itself runs (workflows.schedulers)
    vol = open_volume(args.store)
    spacing, origin = tuple(vol.attrs["spacing"]), tuple(vol.attrs["origin"])
    surf = prepare_surface(vol.values, spacing=spacing, origin=origin)
    v, f, n, clean = surf["verts"], surf["faces"], surf["normals"], surf["clean"]
    V = len(v)
    print(f"mesh: {V:,} vertices, {len(f):,} faces")

    def with_module(mod, **kw):
        def run(seeds=None):
            ip, ix = mesh_adjacency(f, V)  # as estimate() does
            return mod.adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, **kw)

        return run

    contenders = {"adaptive": with_module(adaptive)}
    if args.psf:
        from ctc_cad.tasks.psf import edge_profile, psf_sigma

        c0 = time.process_time()
        sigma = psf_sigma(edge_profile(clean, v, n, spacing=spacing, origin=origin, faces=f))["sigma_mm"]
        gt = vol.attrs.get("ground_truth") or {}
        made = (gt.get("acquisition") or {}).get("psf_mm") if isinstance(gt, dict) else None
        print(
            f"PSF sigma {sigma:.3f} mm (made with {made}), measured in {time.process_time() - c0:.2f} CPU s"
        )
        contenders["adaptive-psf"] = with_module(adaptive, psf_sigma=sigma)
    if args.baseline:
        contenders["adaptive (baseline)"] = with_module(_load_baseline(args.baseline))
    contenders["kernel"] = lambda seeds=None: kernel_curvature(
        clean, v if seeds is None else v[seeds], spacing=spacing, origin=origin
    )
    warm = np.arange(min(V, 3000))
    for fn in contenders.values():
        fn(warm)
    cpu: dict = {k: [] for k in contenders}
    usr: dict = {k: [] for k in contenders}
    for _ in range(args.repeats):
        for name, fn in contenders.items():
            c0 = resource.getrusage(resource.RUSAGE_SELF)
            out = fn()
            c1 = resource.getrusage(resource.RUSAGE_SELF)
            usr[name].append(c1.ru_utime - c0.ru_utime)
            cpu[name].append(usr[name][-1] + c1.ru_stime - c0.ru_stime)
            if name == "adaptive":
                coarse = float(np.mean(out["radius"] > adaptive.ADAPTIVE_DEFAULTS["r_fine"]))
    # system time (page faults of fresh memory) moves by up to 0.6 s from round to round on
    # these virtual machines, more than the code does: user time is printed beside it
    print(
        "| contender | CPU s per round | median CPU s | median user s | vertices/s per core (user) |"
        "\n|---|---|---|---|---|"
    )
    for name, t in cpu.items():
        runs = ", ".join(f"{x:.2f}" for x in t)
        u = np.median(usr[name])
        print(f"| {name} | {runs} | {np.median(t):.2f} | {u:.2f} | {V / np.median(t):,.0f} ({V / u:,.0f}) |")
    for name in cpu:
        if name != "adaptive":
            r_cpu = np.median(np.array(cpu["adaptive"]) / np.array(cpu[name]))
            r_usr = np.median(np.array(usr["adaptive"]) / np.array(usr[name]))
            print(f"adaptive / {name}: CPU {r_cpu:.2f}, user {r_usr:.2f} (medians of the rounds)")
    print(f"adaptive: {coarse:.1%} of the vertices on the coarse cells")


if __name__ == "__main__":
    sys.exit(main())
