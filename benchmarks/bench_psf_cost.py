"""What ``adaptive-psf`` costs beyond ``adaptive`` in ``ctc-cad run``: the sigma task and the
correction's work in the curvature chunks, CPU seconds, one process, one thread.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        python benchmarks/bench_psf_cost.py STORE.zarr [--repeats 3] [--chunks 16]

STORE is a paper-scale dataset. The wall mesh is made once by the workflow's own mesh task
(``workflows.dataset._mesh_surface``, not timed) and cut into ``--chunks`` chunks with the halo
``adaptive-psf`` needs (``_split_surface``). Then, ``--repeats`` times after one warm-up:

- the split task (``_split_surface``) with the halo of ``adaptive-psf`` and with that of
  ``kernel``;
- the sigma task as the workflow runs it (``_psf_sigma``: the store read band by band, cleansed,
  the edge profiles, the fit);
- every chunk's own vertices by ``adaptive`` and by ``adaptive-psf`` (with the sigma just
  measured), the second split into its two shape passes (the chunk's own vertices; the halo
  vertices the Hessian discs reach) and the rest of the correction (the Hessian fits and
  applying sigma, which the workflow does in its merge task);
- for comparison, every chunk by ``kernel`` as the workflow runs it (``_curvature_chunk``: each
  chunk's region of the store read and cleansed, then the filter), on the chunks of its own halo.

Medians of the CPU seconds (``time.process_time``, the zarr reader's threads included) are
printed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ctc_cad.tasks import psf as psf_module
from ctc_cad.tasks.methods import parse_estimator
from ctc_cad.tasks.pipeline import estimate
from ctc_cad.workflows import dataset as wd


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=16)
    args = ap.parse_args(argv)
    surf = wd._mesh_surface(args.store)
    raw, psf = parse_estimator("adaptive"), parse_estimator("adaptive-psf")
    parts = wd._split_surface(surf, args.chunks, psf.radius_mm + wd.HALO_MARGIN_MM)
    passes: list = []
    plain = psf_module.blur_terms

    def timed_correction(verts, normals, graph, seeds, shape_at, **kw):
        def timed_shape_at(ids):
            t = time.process_time()
            out = shape_at(ids)
            passes.append(("pass", time.process_time() - t))
            return out

        t = time.process_time()
        out = plain(verts, normals, graph, seeds, timed_shape_at, **kw)
        passes.append(("total", time.process_time() - t))
        return out

    psf_module.blur_terms = timed_correction  # adaptive_blur_terms imports it per call
    keys = ("split", "split_kernel", "sigma", "adaptive", "adaptive-psf", "own", "halo", "rest", "kernel")
    rows: dict[str, list] = {k: [] for k in keys}
    kernel = parse_estimator("kernel")
    kernel_halo = kernel.radius_mm + wd.HALO_MARGIN_MM
    for rep in range(args.repeats + 1):
        t = time.process_time()
        wd._split_surface(surf, args.chunks, psf.radius_mm + wd.HALO_MARGIN_MM)
        t_split = time.process_time() - t
        t = time.process_time()
        kernel_parts = wd._split_surface(surf, args.chunks, kernel_halo)
        t_split_kernel = time.process_time() - t
        t = time.process_time()
        for p in kernel_parts:
            wd._curvature_chunk(p, kernel, args.store)
        t_kernel = time.process_time() - t
        t = time.process_time()
        sigma = wd._psf_sigma(args.store, surf)
        sigma = sigma["sigma_mm"] if isinstance(sigma, dict) else sigma  # (a float before 0.4.1)
        t_sigma = time.process_time() - t
        t = time.process_time()
        for p in parts:
            estimate(p["mesh"], raw, seeds=p["own"])
        t_raw = time.process_time() - t
        passes.clear()
        t = time.process_time()
        for p in parts:
            estimate(p["mesh"], psf, seeds=p["own"], psf_sigma_mm=sigma)
        t_psf = time.process_time() - t
        # per chunk: the shape pass on its own vertices, then (if any is reached) on the halo
        # vertices, then the whole correction
        own = halo = total = 0.0
        seen = 0
        for kind, dt in passes:
            if kind == "total":
                total += dt
                seen = 0
            else:
                own, halo = (own + dt, halo) if seen == 0 else (own, halo + dt)
                seen += 1
        if rep == 0:
            continue  # warm-up: numba's cache, the page cache
        vals = (t_split, t_split_kernel, t_sigma, t_raw, t_psf, own, halo, total - own - halo, t_kernel)
        for key, val in zip(rows, vals, strict=True):
            rows[key].append(val)
    med = {k: float(np.median(v)) for k, v in rows.items()}
    print(f"{len(surf['verts'])} vertices, {args.chunks} chunks, sigma {sigma:.4f} mm")
    print(
        f"split task {med['split']:.2f} CPU s with the adaptive-psf halo, {med['split_kernel']:.2f} with kernel's"
    )
    print(f"sigma task {med['sigma']:.2f} CPU s (runs: {', '.join(f'{x:.2f}' for x in rows['sigma'])})")
    print(
        f"adaptive chunks {med['adaptive']:.2f} CPU s, adaptive-psf chunks {med['adaptive-psf']:.2f}, "
        f"kernel chunks {med['kernel']:.2f}"
    )
    print(
        f"  adaptive-psf: shape pass on the own vertices {med['own']:.2f}, on the halo vertices "
        f"the Hessian discs reach {med['halo']:.2f}, the rest of the correction {med['rest']:.2f}"
    )


if __name__ == "__main__":
    main()
