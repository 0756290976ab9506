"""Volume in, per-vertex curvature out: the whole per-dataset computation on numpy arrays.

This is the unchunked reference. The Dask workflow (``ctc_cad.workflows.dataset``) computes the
same thing on mesh chunks with halos and must agree with it to float rounding.

Example
-------
An air-filled ball of radius 10 mm in soft tissue, seen from inside, has H = 1/R = 0.1 mm^-1:

>>> import numpy as np
>>> from scipy import ndimage
>>> from ctc_cad.tasks.pipeline import surface_curvature
>>> z, y, x = np.mgrid[:40, :64, :64]
>>> r = np.sqrt(((z - 20) * 1.0) ** 2 + ((y - 32) * 0.7) ** 2 + ((x - 32) * 0.7) ** 2)
>>> hu = ndimage.gaussian_filter(np.where(r < 10.0, -1000.0, 40.0), 1.0)
>>> out = surface_curvature(hu, spacing=(1.0, 0.7, 0.7), methods="kernel,two-stage")
>>> H = out["two-stage"]["H"]  # (V,) mean curvature, mm^-1, lumen convention
>>> round(float(np.nanmedian(H)), 1), round(float(np.nanmedian(out["kernel"]["H"])), 1)
(0.1, 0.1)
"""

from __future__ import annotations

import warnings
from typing import overload

import numpy as np

from . import validate
from .methods import DEFAULT_METHODS, Estimator, parse_estimator, parse_methods
from .types import CURVATURE_FIELDS, CurvatureTable, SurfaceMesh

__all__ = [
    "prepare_surface",
    "estimate",
    "blur_terms",
    "with_sigma",
    "surface_curvature",
    "warm_up",
    "CURVATURE_FIELDS",
]


def prepare_surface(hu, *, spacing, origin=(0.0, 0.0, 0.0), level=None, block_shape=None) -> SurfaceMesh:
    """Cleansed CT, lumen mask, colon-wall mesh and vertex normals into the lumen.

    The lumen is anatomy-aware (:func:`ctc_cad.tasks.lumen.colonic_lumen`): only tagged
    content in contact with colonic gas is cleansed; bone, metal and contrast-filled organs
    are never turned into air.

    Parameters
    ----------
    hu : (Z, Y, X) array
        CT in Hounsfield units.
    spacing, origin : 3 floats
        Voxel spacing and position of voxel (0, 0, 0), mm, (z, y, x).

    Returns
    -------
    mesh : SurfaceMesh
        ``verts`` (V, 3) mm, ``faces`` (F, 3), ``normals`` (V, 3), ``clean`` (the cleansed
        volume the mesh and the kernel derivatives are taken from), ``lumen_report`` (JSON-able
        record of every gas component kept or dropped, with ``summary``) and
        ``colonic_tagged`` ((R, 4) int32 run-length code of the colonic tagged voxels,
        :func:`ctc_cad.tasks.lumen.mask_to_runs`: a region of the volume cleanses exactly like
        the whole with ``cleanse_tagged(region, colonic=runs_to_mask(runs, lo, hi))``).

    Raises
    ------
    ctc_cad.tasks.lumen.NoColonicGasError
        (a ValueError) when the volume has no colonic gas.
    """
    from . import lumen as lumen_mod
    from . import surface

    hu = validate.volume3d(hu, name="hu")
    seg = lumen_mod.colonic_lumen(hu, spacing=spacing, origin=origin)
    clean, lumen = seg["clean"], seg["lumen"]
    kwargs = {} if level is None else {"level": level}
    verts, faces = surface.wall_mesh(
        clean, spacing=spacing, origin=origin, lumen=lumen, block_shape=block_shape, **kwargs
    )
    normals = surface.surface_normals(clean, verts, faces, spacing=spacing, origin=origin)
    return SurfaceMesh(
        verts=verts,
        faces=faces,
        normals=normals,
        clean=clean,
        lumen_report=seg["report"],
        colonic_tagged=lumen_mod.mask_to_runs(seg["colonic_tagged"]),
    )


@overload
def estimate(
    mesh: SurfaceMesh,
    estimator: Estimator | str,
    /,
    *,
    seeds=None,
    volume=None,
    spacing=None,
    origin=(0.0, 0.0, 0.0),
    tau=None,
    psf_sigma_mm=None,
    cells=None,
) -> CurvatureTable: ...


@overload
def estimate(
    verts,
    normals,
    faces,
    estimator: Estimator | str,
    /,
    *,
    seeds=None,
    volume=None,
    spacing=None,
    origin=(0.0, 0.0, 0.0),
    tau=None,
    psf_sigma_mm=None,
    cells=None,
) -> CurvatureTable: ...


def estimate(
    *args,
    seeds=None,
    volume=None,
    spacing=None,
    origin=(0.0, 0.0, 0.0),
    tau=None,
    psf_sigma_mm=None,
    cells=None,
) -> CurvatureTable:
    """Curvature at ``seeds`` (default: every vertex) by one estimator.

    Called as ``estimate(mesh, estimator, ...)`` with a :class:`~ctc_cad.tasks.types.SurfaceMesh`
    (its adjacency is built once and reused by every estimator on it), or as
    ``estimate(verts, normals, faces, estimator, ...)`` on plain arrays (a mesh is made for
    the one call).

    Parameters
    ----------
    mesh : SurfaceMesh
        Or ``verts, normals`` (V, 3) float (mm; unit normals into the lumen), ``faces`` (F, 3) int.
    estimator : Estimator or str
        For example ``"kernel"``, ``"spline@3"``, ``"two-stage@5/3"``.
    seeds : (S,) int, optional, keyword-only
    volume : (Z, Y, X) array, optional, keyword-only
        The (cleansed) CT for the kernel method; ``origin`` is the position of its voxel 0.
    psf_sigma_mm : float, optional, keyword-only
        The dataset's PSF sigma for ``adaptive-psf``; measured from ``volume`` around the
        vertices ``tasks.psf.profile_picks`` picks (spread over the mesh; a third of its 40 mm
        bands of z on a long colon) when omitted; a measurement that fails or lies outside
        ``tasks.psf.SIGMA_RANGE_MM`` is not applied (a UserWarning; the uncorrected values). A
        given sigma is applied as given (0: uncorrected). Returned as the extra ``psf_sigma``.
    cells : tasks.adaptive.CoarseCells, optional, keyword-only
        ``adaptive`` estimators only: the coarse cells of the whole mesh ``mesh`` is a chunk of
        (``CoarseCells.of``), so that the chunk's halo need only cover
        ``estimator.vertex_radius_mm``.

    Returns
    -------
    table : CurvatureTable
        (S,) arrays k1, k2, H, K (mm^-1, lumen convention) and estimator extras; as a mapping,
        the dict of those arrays.
    """
    if len(args) == 2 and isinstance(args[0], SurfaceMesh):
        mesh, estimator = args
    elif len(args) == 4:
        verts, normals, faces, estimator = args
        mesh = SurfaceMesh(verts=verts, faces=faces, normals=normals)
    else:
        raise TypeError("estimate takes (mesh, estimator) or (verts, normals, faces, estimator)")
    if isinstance(estimator, str):
        estimator = parse_estimator(estimator)
    if cells is not None and estimator.kind != "adaptive":
        raise ValueError(f"coarse cells are for adaptive estimators, not {estimator.name!r}")
    verts, normals, faces = mesh.verts, mesh.normals, mesh.faces
    seeds = np.arange(len(verts)) if seeds is None else np.asarray(seeds, dtype=np.int64)
    if len(seeds) == 0:
        return CurvatureTable(estimator.name, {k: np.zeros(0) for k in CURVATURE_FIELDS})
    if estimator.kind == "kernel":
        from .isosurface import kernel_curvature

        if volume is None or spacing is None:
            raise ValueError("the kernel method needs the volume and its spacing")
        out = kernel_curvature(volume, verts[seeds], spacing=spacing, origin=origin)
    else:
        from . import patch
        from .neighbourhood import pseudo_geodesic_neighbourhood

        indptr, indices = mesh.adjacency
        if estimator.kind == "adaptive":
            from .adaptive import adaptive_curvature

            sigma = _psf_sigma(mesh, volume, spacing, origin, psf_sigma_mm) if estimator.psf else None
            out = adaptive_curvature(
                verts,
                normals,
                indptr,
                indices,
                seeds=seeds,
                faces=faces,
                r_max=estimator.r1,
                psf_sigma=sigma,
                cells=cells,
            )
            if sigma is not None:
                out["psf_sigma"] = np.full(len(seeds), sigma)
        elif estimator.kind == "normal-fit":
            from .adaptive import normal_fit_curvature

            nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, estimator.r1, seeds=seeds)
            out = normal_fit_curvature(verts, normals, nb, radius_mm=estimator.r1)
        elif estimator.kind == "patch":
            nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, estimator.r1, seeds=seeds)
            out = patch.fit_patches(
                verts, normals, nb, model=estimator.model, seeds=seeds, radius_mm=estimator.r1
            )
        else:
            kw = {} if tau is None else {"tau": tau}
            out = patch.two_stage_curvature(
                verts,
                normals,
                indptr,
                indices,
                r1=estimator.r1,
                r2=estimator.r2,
                second=estimator.model,
                seeds=seeds,
                **kw,
            )
    return CurvatureTable(estimator.name, {k: np.asarray(v) for k, v in out.items()})


def blur_terms(mesh: SurfaceMesh, estimator: Estimator | str, *, seeds=None, cells=None) -> dict:
    """An ``adaptive-psf`` estimator at ``seeds`` before the dataset's PSF sigma is known: the
    (S,) columns of ``tasks.adaptive.adaptive_blur_terms`` (chunk-local ``seeds`` among them).
    ``with_sigma(estimator, terms, sigma)`` is ``estimate(mesh, estimator, seeds=seeds,
    psf_sigma_mm=sigma)`` bit for bit, also on the terms of mesh chunks merged per vertex: the
    distributed workflow's chunks do not wait for the sigma task. ``cells``: the coarse cells
    of the whole mesh (``tasks.adaptive.CoarseCells``, seen from ``mesh``), so that a chunk's
    halo need only cover ``estimator.vertex_radius_mm``."""
    from .adaptive import adaptive_blur_terms

    if isinstance(estimator, str):
        estimator = parse_estimator(estimator)
    if not (estimator.kind == "adaptive" and estimator.psf):
        raise ValueError(f"blur terms are adaptive-psf's, not {estimator.name!r}'s")
    indptr, indices = mesh.adjacency
    return adaptive_blur_terms(
        mesh.verts,
        mesh.normals,
        indptr,
        indices,
        seeds=seeds,
        faces=mesh.faces,
        r_max=estimator.r1,
        cells=cells,
    )


def with_sigma(estimator: Estimator | str, terms, sigma: float) -> CurvatureTable:
    """The curvature table of :func:`blur_terms` (``terms``: its columns, or theirs merged
    from chunks) corrected for the PSF sigma (mm; 0: the uncorrected estimator)."""
    from .adaptive import corrected_curvature

    if isinstance(estimator, str):
        estimator = parse_estimator(estimator)
    out = corrected_curvature(terms, float(sigma))
    out["psf_sigma"] = np.full(len(out["H"]), float(sigma))
    return CurvatureTable(estimator.name, {k: np.asarray(v) for k, v in out.items()})


def _psf_sigma(mesh, volume, spacing, origin, given):
    # adaptive-psf: the dataset's PSF sigma, given or measured once on the whole mesh
    from .psf import applied_sigma, edge_profile, psf_sigma

    if given is not None:
        return float(given)
    if volume is None or spacing is None:
        raise ValueError("adaptive-psf needs psf_sigma_mm, or the volume and its spacing to measure it")
    prof = edge_profile(volume, mesh.verts, mesh.normals, spacing=spacing, origin=origin, faces=mesh.faces)
    sigma, note = applied_sigma(psf_sigma(prof)["sigma_mm"])
    if note is not None:  # the uncorrected estimator, said once (the workflow records it)
        warnings.warn(f"adaptive-psf: {note}", stacklevel=3)
    return sigma


def surface_curvature(hu, *, spacing, origin=(0.0, 0.0, 0.0), methods=DEFAULT_METHODS) -> dict:
    """Colon-wall mesh of a CT volume and per-vertex curvature by each estimator.

    Returns
    -------
    dict with ``mesh`` (:class:`~ctc_cad.tasks.types.SurfaceMesh`, without the cleansed
    volume), its ``verts``, ``faces``, ``normals``, and one
    :class:`~ctc_cad.tasks.types.CurvatureTable` of (V,) arrays per estimator name (``k1``,
    ``k2``, ``H``, ``K`` in mm^-1, lumen convention, plus extras). The estimators share the
    mesh's adjacency, built once.
    """
    estimators = parse_methods(methods) if isinstance(methods, str) else list(methods)
    surf = prepare_surface(hu, spacing=spacing, origin=origin)
    out: dict = {
        "mesh": surf.replace(clean=None),
        "verts": surf.verts,
        "faces": surf.faces,
        "normals": surf.normals,
    }
    for est in estimators:
        out[est.name] = estimate(surf, est, volume=surf.clean, spacing=spacing, origin=origin)
    return out


def warm_up(estimators, *, volume_dtype=np.float32) -> float:
    """Run each estimator once on a small analytic surface (a tube of radius 4 mm with a 2.5 mm
    bump, about 3 000 vertices), as the workflow's chunks, sigma task and merge call them:
    the process then has loaded the compiled functions they call (numba's cache) before its
    first chunk starts. In a run, after the mesh stage has loaded its own, that took 0.16-0.24 s
    for ``adaptive-psf`` and 1.0-1.1 s for ``kernel`` (BENCHMARKS.md); in a fresh process,
    imports included, more. ``volume_dtype``: the cleansed CT's (the compiled kernel method
    is specialised on it). Returns the seconds it took.

    The workflow runs it as a task with no inputs, which a scheduler thread picks up while
    the serial mesh steps leave it idle (docs/workflow.md); results do not depend on it.
    """
    import time

    from scipy import ndimage
    from skimage.measure import marching_cubes

    from .adaptive import coarse_cells
    from .psf import edge_profile, profile_picks

    t0 = time.perf_counter()
    sp = np.array([1.0, 0.7, 0.7])
    z, y, x = np.meshgrid(*(np.arange(n) * d for n, d in zip((24, 32, 32), sp, strict=True)), indexing="ij")
    r = np.hypot(y - 11.0, x - 11.0)
    bump = np.sqrt((z - 12.0) ** 2 + (y - 11.0) ** 2 + (x - 15.5) ** 2)
    air = (r < 4.0) & (bump > 2.5)
    hu = ndimage.gaussian_filter(np.where(air, -1000.0, 40.0), 0.7 / sp).astype(volume_dtype)
    v_idx, faces, _, _ = marching_cubes(hu, -480.0)
    verts = np.ascontiguousarray(v_idx * sp, dtype=np.float64)
    g = np.stack(np.gradient(hu.astype(np.float64), *sp), axis=-1)
    normals = g[tuple(np.rint(v_idx).astype(int).T)]  # up the gradient: into the tissue ...
    normals = -normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)  # ... so flip
    mesh = SurfaceMesh(verts=verts, faces=faces.astype(np.int64), normals=normals)
    seeds = np.arange(len(verts))
    # the adaptive chunks get the whole mesh's coarse cells from their own task, as here
    cells = (
        coarse_cells(verts, normals, mesh.faces) if any(e.kind == "adaptive" for e in estimators) else None
    )
    for est in estimators:
        if est.kind == "kernel":
            estimate(mesh, est, seeds=seeds, volume=hu, spacing=tuple(sp))
        elif getattr(est, "psf", False):
            with_sigma(est, blur_terms(mesh, est, seeds=seeds, cells=cells), 0.7)
            pick = profile_picks(verts, mesh.faces)[0][:16]  # (the profile's compiled steps; no fit)
            edge_profile(hu, verts, normals, spacing=tuple(sp), faces=mesh.faces, pick=pick)
        else:
            estimate(mesh, est, seeds=seeds, cells=cells if est.kind == "adaptive" else None)
    if cells is not None:  # (this surface has no crest the adaptive estimators' crest ball measures)
        from .adaptive import warm_crest_ball

        warm_crest_ball(verts, normals, mesh.faces, *mesh.adjacency)
    return time.perf_counter() - t0
