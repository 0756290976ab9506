"""The per-dataset Dask graph: volume -> wall mesh -> mesh chunks with halos -> curvature per
estimator on the workers -> merged per-vertex table -> candidates -> results folder.

Tasks receive zarr paths and small arrays: the mesh task and the kernel-method chunk tasks read
the volume (or a region of it with the filter's halo) from the store themselves, so no volume
travels through the scheduler.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from dask import delayed
from dask.base import tokenize

from ctc_cad import __version__
from ctc_cad.storage import results as rs
from ctc_cad.storage.ingest import acquisition_warnings
from ctc_cad.storage.volume import RegionReader, read_attrs
from ctc_cad.tasks import blockmesh, meshchunks
from ctc_cad.tasks.methods import Estimator
from ctc_cad.tasks.types import CurvatureTable, SurfaceMesh

from .guard import Failure, Guarded, find_failure, guarded

log = logging.getLogger("ctc_cad")

__all__ = ["Failure", "guarded", "find_failure", "dataset_graph", "CODE_VERSION", "CANDIDATE_COLUMNS"]

# the package version decides when cached results are reused (complete.json fingerprints)
CODE_VERSION = __version__
# --chunk-mm: the number of mesh chunks is the number of cells of a grid of this edge over the
# volume, at most meshchunks.MAX_CHUNKS; the chunks themselves are balanced by vertex count
DEFAULT_CHUNK_MM = 100.0
HALO_MARGIN_MM = 1.0
# vertices this close to an open mesh boundary never form candidates (at least the paper's
# 5 mm patch radius, more if an estimator reads further)
BOUNDARY_MIN_MM = 5.0
CANDIDATE_COLUMNS = rs.CANDIDATE_COLUMNS
# store attributes the write step needs for the patient-frame files (storage/viewers.py, the SR)
_FRAME_ATTRS = (
    "dataset_id",
    "patient_id",
    "spacing",
    "origin",
    "lps_affine",
    "frame_of_reference_uid",
    "study_instance_uid",
    "series_instance_uid",
    "sop_instance_uids",
)


# ---- tasks run on the workers ------------------------------------------------------------
# Each task is a private function wrapped by Guarded under its public name, so a worker
# unpickles it by reference and an exception becomes a Failure naming the stage.


def _mesh_surface(store: str, slab_slices: int | None = None) -> dict:
    """Cleanse, segment the lumen, mesh the wall and compute normals, slab by slab, in one call.

    The graph runs the same four steps as tasks (:func:`_mesh_statistics` and
    :func:`_mesh_slab` per slab, in parallel; :func:`_mesh_lumen` and :func:`_mesh_merge` once),
    which is what this function calls in turn; the result equals the unblocked
    ``tasks.pipeline.prepare_surface`` bitwise either way.
    """
    reader = RegionReader(store)
    plan = blockmesh.slab_plan(reader.attrs["shape"], slab_slices)
    stats = [_mesh_statistics(reader, z0, z1) for z0, z1 in plan]
    seg = _mesh_lumen(reader, stats)
    return _mesh_merge(reader, seg, [_mesh_slab(reader, seg, z0, z1) for z0, z1 in plan])


# The mesh stage as tasks (tasks.blockmesh, steps 1-4): every task reads what it needs from the
# store itself (``store``: a path, or a RegionReader when one call runs them all) and returns
# its time, which the merge adds up as the dataset's mesh time.


def _mesh_statistics(store, z0: int, z1: int) -> dict:
    """Step 1, one slab: the gas and tagged-content statistics of slices [z0, z1)."""
    t0 = time.perf_counter()
    reader = RegionReader.of(store)
    stats = blockmesh.slab_stats(reader.read, reader.attrs["shape"], z0, z1)
    return {"stats": stats, "seconds": time.perf_counter() - t0}


def _mesh_lumen(store, slabs: list) -> dict:
    """Step 2: the slabs' statistics merged and the lumen rules applied (the lumen report, the
    kept gas and colonic content as run-length code)."""
    t0 = time.perf_counter()
    reader = RegionReader.of(store)
    attrs = reader.attrs
    seg = blockmesh.segment(
        [s["stats"] for s in slabs],
        read=reader.read,
        shape=attrs["shape"],
        spacing=tuple(float(v) for v in attrs["spacing"]),
        origin=tuple(float(v) for v in attrs["origin"]),
    )
    seg["seconds"] = float(sum(s["seconds"] for s in slabs)) + time.perf_counter() - t0
    return seg


def _mesh_slab(store, seg: dict, z0: int, z1: int) -> dict:
    """Step 3, one slab: cleansing, the lumen, marching cubes and the gradient at the vertices."""
    t0 = time.perf_counter()
    reader = RegionReader.of(store)
    attrs = reader.attrs
    block = blockmesh.slab_mesh(
        reader.read,
        attrs["shape"],
        z0,
        z1,
        seg,
        spacing=tuple(float(v) for v in attrs["spacing"]),
        origin=tuple(float(v) for v in attrs["origin"]),
    )
    return {"block": block, "slab": (int(z0), int(z1)), "seconds": time.perf_counter() - t0}


def _mesh_merge(store, seg: dict, slabs: list) -> dict:
    """Step 4: the slabs' meshes as one canonical mesh with its normals; ``seconds`` is the time
    of every step of the stage, summed."""
    t0 = time.perf_counter()
    attrs = RegionReader.of(store).attrs
    verts, faces, normals = blockmesh.merge_slab_meshes(
        [s["block"] for s in slabs],
        spacing=tuple(float(v) for v in attrs["spacing"]),
        origin=tuple(float(v) for v in attrs["origin"]),
    )
    if len(verts) == 0:
        raise ValueError("no colon wall found (empty lumen mesh)")
    return {
        "verts": verts,
        "faces": faces,
        "normals": normals,
        "lumen": seg["report"],  # every gas component kept or dropped (JSON-able)
        "colonic_tagged": seg["colonic_runs"],  # run-length code, for the kernel regions
        "seconds": seg["seconds"] + float(sum(s["seconds"] for s in slabs)) + time.perf_counter() - t0,
    }


def _split_surface(surf: dict, n_chunks: int, halo_mm: float, warm=None) -> list:
    """``n_chunks`` mesh chunks balanced by vertex count, with halos, each carrying its own
    :class:`SurfaceMesh` (``part["mesh"]``: its adjacency is built once and shared by every
    estimator of the chunk that runs where the part is). Ownership is one chunk index per vertex.
    ``warm``: the :func:`_warm_up` task's result, unused (the chunks come after it)."""
    owner = meshchunks.balanced_owner(surf["verts"], n_chunks)
    parts = meshchunks.split_mesh(surf["verts"], surf["faces"], owner, n_chunks=n_chunks, halo_mm=halo_mm)
    for p in parts:
        p["mesh"] = SurfaceMesh(
            verts=surf["verts"][p["vertex_ids"]],
            faces=p["faces"],
            normals=surf["normals"][p["vertex_ids"]],
            colonic_tagged=surf["colonic_tagged"],
        )
    return parts


def _warm_up(estimators, timeout: float | None = None) -> None:
    """The run's warm-up task: ``tasks.pipeline.warm_up``, so that the chunks find their
    compiled functions loaded (in the process that runs it: one worker of a cluster). It has
    no inputs, so a scheduler thread runs it while the serial mesh steps leave that thread
    idle, and it is shared by every dataset of a run (one key). It never fails a dataset nor
    holds one up past ``timeout`` (the run's task timeout): its Failure is logged and dropped;
    the chunks meet the same error and report it."""
    from ctc_cad.tasks.pipeline import warm_up

    outcome = _bounded(Guarded(warm_up, "warm-up"), timeout)(estimators)
    if isinstance(outcome, Failure):
        log.debug("warm-up: %s", outcome.error)


def _select(parts, i):
    return parts if isinstance(parts, Failure) else parts[i]


def _coarse_cells(surf: dict, warm=None):
    """The whole mesh's coarse cells (``tasks.adaptive.coarse_cells``), made once per dataset
    for every ``adaptive`` estimator's chunks: with them a chunk's halo covers only what the
    vertex level reads (``Estimator.vertex_radius_mm``: 10 mm for ``adaptive-psf``, against
    the cells' reach of 24.9 mm), and the chunks hold and set up about a third fewer vertices
    (16 chunks of a paper-scale mesh: 1.63 instead of 2.56 times its vertex count).
    Returns ``cells`` (a ``CoarseCells``) and ``seconds``. ``warm``: the :func:`_warm_up` task's
    result, unused (this task comes after it, as the split does, and finds its compiled
    functions loaded)."""
    from ctc_cad.tasks.adaptive import coarse_cells

    t0 = time.perf_counter()
    cells = coarse_cells(surf["verts"], surf["normals"], surf["faces"])  # (the estimator's cell size)
    return {"cells": cells, "seconds": time.perf_counter() - t0}


def _curvature_chunk(part: dict, estimator: Estimator, store: str, cells: dict | None = None) -> dict:
    """Curvature of one chunk's own vertices by one estimator; for ``adaptive-psf`` what it
    computes before the dataset's PSF sigma is known (``tasks.pipeline.blur_terms``: the merge
    task corrects the merged terms, so the chunks need not wait for the sigma task).
    ``cells``: the :func:`_coarse_cells` task's result, for ``adaptive`` estimators."""
    from ctc_cad.tasks.pipeline import blur_terms, estimate

    t0 = time.perf_counter()
    if len(part["own"]) == 0:
        return {"own_ids": part["own_ids"], "values": {}, "seconds": 0.0}
    mesh = part["mesh"]
    if cells is not None:
        cells = cells["cells"].of(part["vertex_ids"])
    if estimator.kind == "kernel":
        volume, spacing, origin = _volume_region(store, mesh.verts[part["own"]], mesh.colonic_tagged)
        vals = estimate(mesh, estimator, seeds=part["own"], volume=volume, spacing=spacing, origin=origin)
    elif estimator.psf:
        vals = blur_terms(mesh, estimator, seeds=part["own"], cells=cells)
    else:
        vals = estimate(mesh, estimator, seeds=part["own"], cells=cells)
    vals = {k: v for k, v in vals.items() if k != "seeds"}  # chunk-local indices: meaningless once merged
    return {"own_ids": part["own_ids"], "values": vals, "seconds": time.perf_counter() - t0}


def _volume_region(store, pts_mm, colonic_runs):
    """The cleansed volume around some vertices, with the kernel filter's and cleansing's halo
    (``store``: a path, or a :class:`RegionReader` of a task reading several regions)."""
    from ctc_cad.tasks.deriche import filter_halo
    from ctc_cad.tasks.lumen import runs_to_mask
    from ctc_cad.tasks.surface import cleanse_halo, cleanse_tagged

    reader = RegionReader.of(store)
    attrs = reader.attrs
    spacing = np.array(attrs["spacing"], dtype=np.float64)
    origin = np.array(attrs["origin"], dtype=np.float64)
    shape = np.array(attrs["shape"])
    # cleansing is local (a small opening and dilation): with its halo the region's cleansed
    # voxels equal the whole volume's where the filter reads them
    halo = (
        np.asarray(filter_halo(tuple(spacing)), dtype=int)
        + 1
        + np.asarray(cleanse_halo(tuple(spacing)), dtype=int)
    )
    idx = (pts_mm - origin) / spacing
    lo = np.maximum(np.floor(idx.min(axis=0)).astype(int) - halo, 0)
    hi = np.minimum(np.ceil(idx.max(axis=0)).astype(int) + halo + 1, shape)
    region = reader.read(lo, hi)
    # cleansing near the region's faces may differ from the whole volume's; those voxels lie
    # in the halo, beyond what the filter reads for the owned vertices
    colonic = runs_to_mask(colonic_runs, lo, hi)  # the mesh task's global decision, this region
    clean = cleanse_tagged(region, spacing=tuple(spacing), colonic=colonic)
    return clean, tuple(spacing), tuple(origin + lo * spacing)


def _psf_sigma(store: str, surf: dict) -> dict:
    """The dataset's PSF sigma for ``adaptive-psf``: the CT's edge profile around the vertices
    ``tasks.psf.profile_picks`` picks, read one band of z at a time, only the bands it samples
    (the unchunked ``tasks.pipeline`` measures the same voxels at once). ``sigma_mm`` is what
    the chunks correct for (``tasks.psf.applied_sigma``: 0 when unmeasurable), ``measured_mm``
    the fit (None when it failed), ``note`` why it was not applied (or None), ``seconds``."""
    t0 = time.perf_counter()
    return _sigma_of(store, surf["verts"], surf["faces"], surf["normals"], surf["colonic_tagged"], t0)


def _psf_sigma_slabs(store: str, seg: dict, slabs: list) -> dict:
    """:func:`_psf_sigma` from the mesh stage's slab meshes (``tasks.blockmesh.
    slab_surface_points``: the merged mesh's vertices and normals in another numbering, which
    the measurement, by position only, does not see), so that it runs beside the merge task on
    the thread the merge leaves idle instead of after it: the same result bit for bit."""
    t0 = time.perf_counter()
    reader = RegionReader.of(store)
    attrs = reader.attrs
    verts, faces, normals = blockmesh.slab_surface_points(
        [s["block"] for s in slabs],
        [s["slab"] for s in slabs],  # the slabs the mesh tasks made
        spacing=tuple(float(v) for v in attrs["spacing"]),
        origin=tuple(float(v) for v in attrs["origin"]),
    )
    return _sigma_of(reader, verts, faces, normals, seg["colonic_runs"], t0)


def _sigma_of(store, verts, faces, normals, colonic_runs, t0: float) -> dict:
    """The sigma tasks' measurement on a mesh (any numbering), ``seconds`` counted from ``t0``."""
    from ctc_cad.tasks.psf import add_profiles, applied_sigma, edge_profile, profile_picks, psf_sigma

    reader = RegionReader.of(store)  # opened once for every band
    attrs = reader.attrs
    org0, sp0 = np.asarray(attrs["origin"], float), np.asarray(attrs["spacing"], float)
    pick, band = profile_picks(verts, faces)
    prof = None
    for b in np.unique(band):
        group = pick[band == b]
        pad = np.concatenate([verts[group] - 3.5, verts[group] + 3.5])  # the profile's reach
        clean, _, origin = _volume_region(reader, pad, colonic_runs)
        lo = np.rint((np.asarray(origin) - org0) / sp0).astype(int)  # the region's first voxel
        p = edge_profile(clean, verts, normals, spacing=sp0, origin=org0, pick=group, index_offset=lo)
        prof = p if prof is None else add_profiles(prof, p)
    measured = psf_sigma(prof)["sigma_mm"] if prof is not None else float("nan")
    # an unmeasurable blur leaves adaptive-psf uncorrected (sigma 0) and says so; the dataset
    # goes on
    sigma, note = applied_sigma(measured)
    return {
        "sigma_mm": sigma,
        "measured_mm": float(measured) if np.isfinite(measured) else None,
        "note": note,
        "seconds": time.perf_counter() - t0,
    }


def _merge_curvature(
    surf: dict, chunk_results: list, estimator: Estimator, psf: dict | None = None, extra_seconds: float = 0.0
) -> dict:
    """One estimator's chunks as one :class:`CurvatureTable` over every vertex (``values``);
    an ``adaptive-psf`` estimator's merged terms corrected for the sigma task's ``psf``.
    ``extra_seconds``: shared work counted in this estimator's time (the coarse cells')."""
    from ctc_cad.tasks.pipeline import with_sigma

    t0 = time.perf_counter()
    values = meshchunks.merge_chunk_values(
        len(surf["verts"]), [c["own_ids"] for c in chunk_results], [c["values"] for c in chunk_results]
    )
    if estimator.psf:
        if psf is None:
            raise ValueError(f"{estimator.name} needs the dataset's PSF sigma task")
        table = with_sigma(estimator, values, psf["sigma_mm"])
    else:
        table = CurvatureTable(estimator.name, values)
    return {
        "values": table,
        "seconds": float(sum(c["seconds"] for c in chunk_results))
        + float(extra_seconds)
        + time.perf_counter()
        - t0,
    }


def _seconds_of(result: dict) -> float:
    """A task result's ``seconds`` alone (what a merge needs of the cells task: the cells
    stay on the workers that hold them)."""
    return float(result["seconds"])


def _dataset_candidates(
    store: str,
    surf: dict,
    merged: dict,
    estimators,
    *,
    dataset_id: str,
    boundary_mm: float,
    model: dict | None = None,
) -> dict:
    """Candidates of every estimator, matched to the ground truth, as candidates.csv rows."""
    from ctc_cad.tasks.candidates import (
        candidate_rows,
        find_candidates,
        find_cap_candidates,
        near_boundary,
        vertex_areas,
    )
    from ctc_cad.tasks.evaluation import fp_source_of, match_candidates

    from .classify import centreline_of, dataset_context, feature_rows

    t0 = time.perf_counter()
    reader = RegionReader(store)  # opened once: attributes, the HU volume, the labels
    attrs = reader.attrs
    gt = attrs.get("ground_truth") or {}
    polyps = gt.get("polyps", []) if isinstance(gt, dict) else []
    verts, faces = surf["verts"], surf["faces"]
    edge = near_boundary(verts, faces, radius_mm=boundary_mm)
    areas = vertex_areas(verts, faces)  # once: every rule and estimator reads the same mesh
    labels = None
    rows = []
    vertex_labels = {}  # per estimator, the candidate row of each vertex (-1: none), for mesh.ply
    cap_labels = {}  # the same for the cap rule's candidates
    context = dataset_context(reader, attrs)  # the HU volume, gravity, air-fluid levels
    for est in estimators:
        v = merged[est.name]["values"]
        # the paper's filter, then the project's cap rule (flat lesions, polyps on folds)
        paper = find_candidates(
            verts, faces, v["H"], v["k1"], v["k2"], min_vertices=1, exclude=edge, areas=areas
        )
        cap = find_cap_candidates(verts, faces, v["H"], v["k1"], v["k2"], exclude=edge, areas=areas)
        vertex_labels[est.name], cap_labels[est.name] = paper["labels"], cap["labels"]
        for rule, cand in (("paper", paper), ("cap", cap)):
            # features, score, detected
            extra = feature_rows(surf, cand, v, context, model=model, areas=areas)
            zyx = cand.centroids
            pid = match_candidates(zyx, polyps) if polyps else [""] * len(zyx)
            if labels is None and not all(pid):
                labels = reader.read(labels=True)
            src = fp_source_of(zyx, pid, labels, spacing=attrs["spacing"], origin=attrs["origin"])
            rows += candidate_rows(
                cand,
                dataset_id=dataset_id,
                method=est.name,
                rule=rule,
                spacing=attrs["spacing"],
                origin=attrs["origin"],
                lps_affine=attrs.get("lps_affine"),
                polyp_id=pid,
                fp_source=src,
            )
            for row, more in zip(rows[len(rows) - len(extra) :], extra, strict=True):
                row.update(more)
    frame = {k: attrs.get(k) for k in _FRAME_ATTRS}  # the patient frame and UIDs the viewer files need
    return {
        "rows": rows,
        "centreline": centreline_of(surf),  # for the supine-prone match (match task)
        "patient_id": attrs.get("patient_id"),
        "position": attrs.get("position"),
        "near_boundary": edge,
        "labels": vertex_labels,
        "cap_labels": cap_labels,
        "frame": frame,
        "seconds": time.perf_counter() - t0,
    }


def partner_inputs(cands) -> dict | None:
    """What a dataset's match task needs of the other position's candidates task: None when
    that failed (a failed partner leaves this dataset unmatched, not failed). Not guarded: it
    must see the Failure."""
    from .classify import match_inputs

    if isinstance(cands, Failure) or not isinstance(cands, dict):
        return None
    return match_inputs(cands["rows"], cands.get("centreline"))


def _match_candidates(cands: dict, partner: dict | None, model: dict | None) -> dict:
    """The supine-prone columns against the patient's other position, then the model's scores."""
    from .classify import match_columns, match_inputs, score_rows

    t0 = time.perf_counter()
    rows = [dict(r) for r in cands["rows"]]
    own = match_inputs(rows, cands.get("centreline"))
    for r, m in zip(rows, match_columns(rows, own, partner), strict=True):
        r.update(m)
    score_rows(rows, model)
    return {**cands, "rows": rows, "seconds": cands["seconds"] + time.perf_counter() - t0}


def _write_results(
    out_dir: str, surf: dict, merged: dict, cands: dict, estimators, record: dict, psf: dict | None = None
) -> dict:
    """The atomic write of the dataset's results folder; returns its completion record
    (``psf``: the :func:`_psf_sigma` task's result, with ``adaptive-psf``)."""
    names = [e.name for e in estimators]
    verts, faces = surf["verts"], surf["faces"]
    curvature = rs.curvature_dataset(
        estimators=names,
        verts=verts,
        normals=surf["normals"],
        values={n: merged[n]["values"] for n in names},
        near_boundary=cands["near_boundary"],
        attrs={"dataset_id": record.get("dataset_id", ""), "ctc_cad_version": CODE_VERSION},
    )
    record = dict(record)
    record["timing"] = {
        "mesh": surf["seconds"],
        **{f"curvature:{n}": merged[n]["seconds"] for n in names},
        "candidates": cands["seconds"],
    }
    if psf is not None:  # the blur measurement every adaptive-psf estimator of the run shares
        record["timing"]["psf"] = psf["seconds"]
        note = psf.get("note")
        record["psf_sigma_mm"] = None if note else psf["sigma_mm"]
        if note:
            record["psf_measured_mm"] = psf.get("measured_mm")
            record["psf_note"] = note
    record["n_vertices"] = int(len(verts))
    record["n_faces"] = int(len(faces))
    record["n_near_boundary"] = int(np.count_nonzero(cands["near_boundary"]))
    record["lumen"] = surf.get("lumen")  # every gas component kept or dropped, with its reason
    record["centreline"] = cands.get("centreline")  # the other position's match reads it from here
    record["status"] = "complete"
    record["completed_at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    rs.write_dataset_results(
        out_dir,  # a path or an fsspec URL: storage picks the atomic rename or the upload protocol
        curvature=curvature,
        mesh={"verts": verts, "faces": faces, "normals": surf["normals"]},
        candidates=cands["rows"],
        candidate_columns=CANDIDATE_COLUMNS,
        record=record,
        viewers=_viewer_inputs(names, merged, cands),
    )
    return record


def _viewer_inputs(names, merged: dict, cands: dict) -> dict:
    """What storage.viewers writes: per-vertex H, K, SI and candidate label per estimator, the
    detected candidates (tasks.candidates.detected_rows) and the store's patient frame."""
    from ctc_cad.tasks.candidates import detected_rows, sphericity_index

    per_vertex = {}
    for n in names:
        v = merged[n]["values"]
        si = sphericity_index(v["k1"], v["k2"])
        per_vertex[n] = {"H": v["H"], "K": v["K"], "SI": si, "label": cands["labels"][n]}
        per_vertex[n]["cap_label"] = cands["cap_labels"][n]
    return {
        "frame": cands["frame"],
        "per_vertex": per_vertex,
        "detected": detected_rows(cands["rows"]),
        "version": CODE_VERSION,
    }


mesh_surface = Guarded(_mesh_surface, "mesh")
mesh_statistics = Guarded(_mesh_statistics, "mesh")
mesh_lumen = Guarded(_mesh_lumen, "mesh")
mesh_slab = Guarded(_mesh_slab, "mesh")
mesh_merge = Guarded(_mesh_merge, "mesh")
split_surface = Guarded(_split_surface, "split")
curvature_chunk = Guarded(_curvature_chunk, "curvature")
coarse_cells_of = Guarded(_coarse_cells, "curvature")
seconds_of = Guarded(_seconds_of, "curvature")
psf_sigma_of = Guarded(_psf_sigma, "psf")
psf_sigma_slabs_of = Guarded(_psf_sigma_slabs, "psf")
merge_curvature = Guarded(_merge_curvature, "merge")
dataset_candidates = Guarded(_dataset_candidates, "candidates")
match_candidates = Guarded(_match_candidates, "match")
write_results = Guarded(_write_results, "write")


# ---- graph construction ------------------------------------------------------------------


def _at(task, where: str):
    # the task labelled for its Failure (a test may put a plain function here)
    return task.at(where) if isinstance(task, Guarded) else task


def _bounded(task, timeout):
    # a task with --task-timeout; without one, the task itself (a test may put a plain function here)
    return task if timeout is None else task.within(timeout)


def _largest_patch_mm(estimators) -> float:
    # the largest patch any estimator fits, which is what sees a cut; adaptive's radius_mm is
    # the halo its coarse cells need (19.9 mm), its largest patch is r1 (10 mm by default)
    return max([e.r1 if e.kind == "adaptive" else e.radius_mm for e in estimators] + [0.0])


def candidate_boundary_mm(estimators) -> float:
    """Radius (mm) around an open mesh boundary whose vertices never enter a candidate."""
    return max(_largest_patch_mm(estimators), BOUNDARY_MIN_MM)


def chunks_for(store, *, chunk_mm: float | None = None) -> int:
    """Mesh chunks of a dataset: the cells of a ``chunk_mm`` grid over the volume's extent
    (default :data:`DEFAULT_CHUNK_MM`), at most ``meshchunks.MAX_CHUNKS``."""
    chunk_mm = DEFAULT_CHUNK_MM if chunk_mm is None else float(chunk_mm)
    attrs = read_attrs(store)
    shape = np.asarray(attrs["shape"], dtype=np.float64)
    spacing = np.asarray(attrs["spacing"], dtype=np.float64)
    return meshchunks.chunk_count(np.maximum(shape - 1, 0) * spacing, chunk_mm=chunk_mm)


# long only by its numpydoc docstring (under 70 lines of code)
def dataset_graph(
    store,
    out_dir,
    estimators,
    *,
    chunk_mm=None,
    n_chunks=None,
    record=None,
    model=None,
    task_timeout=None,
    partner=None,
    finish=True,
    slab_tasks=True,
):
    """Delayed object computing one dataset's results; it returns its completion record, or a
    :class:`Failure` (it never raises, so one bad dataset cannot stop the cohort).

    ``model`` (a JSON model dict, ``tasks.classifier``) scores the candidates: the ``score``
    and ``detected`` columns of candidates.csv (empty without a model).

    ``partner``: the patient's other position, for the ``matched`` and ``match_distance_mm``
    columns: its candidates task (``candidates_of(graph)`` of its own graph, built with
    ``finish=False``) or its :func:`classify.match_inputs` read from its finished results;
    None leaves both columns empty. With ``finish=False`` the unfinished graph is returned
    (pass it to :func:`finish_graph` once the partners are known).

    ``task_timeout`` (seconds, default none): a task that has not finished by then returns a
    Failure ("did not finish within ..."), so a hung stage fails its dataset, not the run.

    The number of mesh chunks (``n_chunks``, default :func:`chunks_for` of ``chunk_mm``) is
    fixed here, before the mesh exists; the split task then cuts the mesh into that many
    chunks of equal vertex count. Results do not depend on it.

    ``slab_tasks``: the mesh stage as parallel slab tasks (:func:`_mesh_tasks`), or as one task
    (False: where the datasets themselves keep every worker busy and the slabs' intermediate
    results would only travel between worker processes). The same surface either way.
    """
    store = str(store)
    timeout = None if task_timeout is None else float(task_timeout)
    record = dict(record or {})
    n = chunks_for(store, chunk_mm=chunk_mm) if n_chunks is None else int(n_chunks)
    if n < 1:
        raise ValueError(f"n_chunks must be at least 1, got {n_chunks}")
    # adaptive estimators read the whole mesh's coarse cells (one task below), so the halo
    # covers only what each estimator reads of the vertices
    radius = max([e.vertex_radius_mm for e in estimators] + [0.0])
    halo = radius + HALO_MARGIN_MM
    tag = Path(str(out_dir)).name  # the last component of a path or an fsspec URL
    dataset_id = str(record.get("dataset_id") or tag)
    record.setdefault("dataset_id", dataset_id)
    record["n_chunks"] = n
    # outside CTC acquisition guidance (thick slices, coarse pixels, short coverage): the run
    # goes on, but the dataset says so in complete.json, summary.json and the report
    attrs = read_attrs(store)
    record["warnings"] = acquisition_warnings(attrs)
    # explicit keys named as in docs/workflow.md, so the dashboard and the performance report
    # show the stages; the token keeps two runs on one shared cluster from sharing keys
    tag = f"{tag}-{tokenize(store, str(out_dir), [e.name for e in estimators], n, record)[:8]}"
    seg = slabs = None
    if slab_tasks:
        surf, seg, slabs = _mesh_tasks(store, attrs["shape"], tag, timeout)
    else:
        surf = delayed(_bounded(mesh_surface, timeout), pure=True)(store, dask_key_name=f"mesh-{tag}")
    # one warm-up per run and estimator set (its key does not name the dataset)
    names = [e.name for e in estimators]
    warm = delayed(_warm_up, pure=True)(
        estimators, timeout, dask_key_name=f"warm-{tokenize(names, timeout)[:8]}"
    )
    parts = delayed(_bounded(split_surface, timeout), pure=True)(
        surf, n, halo, warm, dask_key_name=f"split-{tag}"
    )
    selected = [delayed(_select, pure=True)(parts, i, dask_key_name=f"part-{tag}-{i}") for i in range(n)]
    merged = {}
    # adaptive-psf: one PSF sigma per dataset, measured once from the CT; from the slab meshes
    # where there are slab tasks, so that it runs beside the serial mesh merge, not after it
    sigma = None
    if any(getattr(e, "psf", False) for e in estimators):
        if slabs is not None:
            sigma = delayed(_bounded(psf_sigma_slabs_of, timeout), pure=True)(
                store, seg, slabs, dask_key_name=f"psf-{tag}"
            )
        else:
            sigma = delayed(_bounded(psf_sigma_of, timeout), pure=True)(
                store, surf, dask_key_name=f"psf-{tag}"
            )
    # adaptive estimators: the whole mesh's coarse cells, one task for all their chunks
    cells, cells_seconds = None, None
    first_adaptive = next((e for e in estimators if e.kind == "adaptive"), None)
    if first_adaptive is not None:
        cells = delayed(_bounded(coarse_cells_of.at("coarse cells"), timeout), pure=True)(
            surf, warm, dask_key_name=f"cells-{tag}"
        )
        cells_seconds = delayed(seconds_of.at("coarse cells"), pure=True)(
            cells, dask_key_name=f"cells-seconds-{tag}"
        )
    for est in estimators:
        own_cells = cells if est.kind == "adaptive" else None
        chunk_tasks = [
            delayed(_bounded(curvature_chunk.at(f"{est.name}, chunk {i + 1} of {n}"), timeout), pure=True)(
                selected[i], est, store, own_cells, dask_key_name=f"curvature-{est.name}-{tag}-{i}"
            )
            for i in range(n)
        ]
        # the sigma goes to the merge: the chunks run while it is measured
        psf = sigma if getattr(est, "psf", False) else None
        # the shared cells' seconds go to the first adaptive estimator's stage (timing.csv)
        extra = cells_seconds if est is first_adaptive else 0.0
        merged[est.name] = delayed(_bounded(merge_curvature.at(est.name), timeout), pure=True)(
            surf, chunk_tasks, est, psf, extra, dask_key_name=f"merge-{est.name}-{tag}"
        )
    cands = delayed(_bounded(dataset_candidates, timeout), pure=True)(
        store,
        surf,
        merged,
        estimators,
        dataset_id=dataset_id,
        boundary_mm=candidate_boundary_mm(estimators),
        model=model,
        dask_key_name=f"candidates-{tag}",
    )
    graph = {
        "out_dir": str(out_dir),
        "surf": surf,
        "psf": sigma,
        "merged": merged,
        "cands": cands,
        "estimators": estimators,
        "record": record,
        "model": model,
        "timeout": timeout,
        "tag": tag,
    }
    return finish_graph(graph, partner=partner) if finish else graph


def _mesh_tasks(store: str, shape, tag: str, timeout):
    """The mesh stage's tasks (tasks.blockmesh's four steps): the last, ``mesh-<tag>``, gives
    the surface the rest of the graph reads; with the lumen task and the slab tasks (for what
    runs beside the merge)."""
    plan = blockmesh.slab_plan(shape)
    n = len(plan)
    stats = [
        delayed(_bounded(_at(mesh_statistics, f"statistics, slab {i + 1} of {n}"), timeout), pure=True)(
            store, z0, z1, dask_key_name=f"mesh-stats-{tag}-{i}"
        )
        for i, (z0, z1) in enumerate(plan)
    ]
    seg = delayed(_bounded(_at(mesh_lumen, "lumen"), timeout), pure=True)(
        store, stats, dask_key_name=f"mesh-lumen-{tag}"
    )
    slabs = [
        delayed(_bounded(_at(mesh_slab, f"slab {i + 1} of {n}"), timeout), pure=True)(
            store, seg, z0, z1, dask_key_name=f"mesh-slab-{tag}-{i}"
        )
        for i, (z0, z1) in enumerate(plan)
    ]
    surf = delayed(_bounded(mesh_merge, timeout), pure=True)(store, seg, slabs, dask_key_name=f"mesh-{tag}")
    return surf, seg, slabs


def candidates_of(graph: dict):
    """The candidates task of an unfinished graph (a partner for the other position)."""
    return graph["cands"]


def finish_graph(graph: dict, *, partner=None):
    """The match, score and write tasks of a graph from ``dataset_graph(..., finish=False)``."""
    timeout, tag = graph["timeout"], graph["tag"]
    if partner is not None and not isinstance(partner, dict):  # the other position's task
        partner = delayed(partner_inputs, pure=True)(partner, dask_key_name=f"partner-{tag}")
    matched = delayed(_bounded(match_candidates, timeout), pure=True)(
        graph["cands"], partner, graph["model"], dask_key_name=f"match-{tag}"
    )
    return delayed(_bounded(write_results, timeout), pure=True)(
        graph["out_dir"],
        graph["surf"],
        graph["merged"],
        matched,
        graph["estimators"],
        graph["record"],
        graph["psf"],
        dask_key_name=f"finish-{tag}",
    )
