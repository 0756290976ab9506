"""The per-dataset Dask graph: volume -> wall mesh -> mesh chunks with halos -> curvature per
estimator on the workers -> merged per-vertex table -> candidates -> results folder.

Tasks receive zarr paths and small arrays: the mesh task and the kernel-method chunk tasks read
the volume (or a region of it with the filter's halo) from the store themselves, so no volume
travels through the scheduler.
"""

from __future__ import annotations

import functools
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from dask import delayed

from ctc_cad import __version__
from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import read_attrs, read_region
from ctc_cad.tasks import meshchunks
from ctc_cad.tasks.methods import Estimator

# the package version decides when cached results are reused (complete.json fingerprints)
CODE_VERSION = __version__
DEFAULT_CHUNK_MM = 100.0  # ~30-40k vertices a chunk at paper scale; fewer, fuller tasks
HALO_MARGIN_MM = 1.0
CANDIDATE_COLUMNS = ["method", "z", "y", "x", "n_vertices", "mean_H", "mean_SI", "polyp_id", "fp_source"]


@dataclass
class Failure:
    """A failed stage of one dataset; it flows through the rest of that dataset's graph."""

    stage: str
    error: str
    detail: str = ""


def guarded(stage):
    """Run a task so that an exception becomes a Failure instead of stopping the cohort."""

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            for a in list(args) + list(kwargs.values()):
                f = _find_failure(a)
                if f is not None:
                    return f
            try:
                return fn(*args, **kwargs)
            except Exception as exc:  # noqa: BLE001 - isolate the dataset, record the error
                msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                return Failure(stage, f"{type(exc).__name__}: {msg}", traceback.format_exc(limit=8))

        return wrapper

    return deco


def _find_failure(obj):
    if isinstance(obj, Failure):
        return obj
    if isinstance(obj, (list, tuple)):
        for o in obj:
            f = _find_failure(o)
            if f is not None:
                return f
    return None


# ---- tasks run on the workers ------------------------------------------------------------


@guarded("mesh")
def mesh_surface(store: str) -> dict:
    """Read the volume, cleanse, segment the lumen, mesh the wall, compute normals."""
    from ctc_cad.tasks.pipeline import prepare_surface

    t0 = time.perf_counter()
    attrs = read_attrs(store)
    spacing = tuple(float(s) for s in attrs["spacing"])
    origin = tuple(float(o) for o in attrs["origin"])
    surf = prepare_surface(read_region(store), spacing=spacing, origin=origin)
    if len(surf["verts"]) == 0:
        raise ValueError("no colon wall found (empty lumen mesh)")
    return {
        "verts": surf["verts"],
        "faces": surf["faces"],
        "normals": surf["normals"],
        "lumen": surf["lumen_report"],  # every gas component kept or dropped (JSON-able)
        "colonic_tagged": surf["colonic_tagged"],  # run-length code, for the kernel regions
        "seconds": time.perf_counter() - t0,
    }


@guarded("split")
def split_surface(surf: dict, boxes, halo_mm: float) -> list:
    """Mesh chunks with halos, carrying their own slices of vertices and normals."""
    parts = meshchunks.split_mesh(surf["verts"], surf["faces"], boxes, halo_mm=halo_mm)
    for p in parts:
        p["verts"] = surf["verts"][p["vertex_ids"]]
        p["normals"] = surf["normals"][p["vertex_ids"]]
        p["colonic_tagged"] = surf["colonic_tagged"]
    return parts


def _select(parts, i):
    return parts if isinstance(parts, Failure) else parts[i]


@guarded("curvature")
def curvature_chunk(part: dict, estimator: Estimator, store: str) -> dict:
    """Curvature of one chunk's own vertices by one estimator."""
    from ctc_cad.tasks.pipeline import estimate

    t0 = time.perf_counter()
    if len(part["own"]) == 0:
        return {"own_ids": part["own_ids"], "values": {}, "seconds": 0.0}
    if estimator.kind == "kernel":
        volume, spacing, origin = _volume_region(store, part["verts"][part["own"]], part["colonic_tagged"])
        vals = estimate(
            part["verts"],
            part["normals"],
            part["faces"],
            estimator,
            seeds=part["own"],
            volume=volume,
            spacing=spacing,
            origin=origin,
        )
    else:
        vals = estimate(part["verts"], part["normals"], part["faces"], estimator, seeds=part["own"])
    return {"own_ids": part["own_ids"], "values": vals, "seconds": time.perf_counter() - t0}


def _volume_region(store, pts_mm, colonic_runs):
    """The cleansed volume around some vertices, with the kernel filter's and cleansing's halo."""
    from ctc_cad.tasks.deriche import filter_halo
    from ctc_cad.tasks.lumen import runs_to_mask
    from ctc_cad.tasks.surface import cleanse_halo, cleanse_tagged

    attrs = read_attrs(store)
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
    region = read_region(store, lo, hi)
    # cleansing near the region's faces may differ from the whole volume's; those voxels lie
    # in the halo, beyond what the filter reads for the owned vertices
    colonic = runs_to_mask(colonic_runs, lo, hi)  # the mesh task's global decision, this region
    clean = cleanse_tagged(region, spacing=tuple(spacing), colonic=colonic)
    return clean, tuple(spacing), tuple(origin + lo * spacing)


@guarded("merge")
def merge_curvature(surf: dict, chunk_results: list) -> dict:
    values = meshchunks.merge_chunk_values(
        len(surf["verts"]), [c["own_ids"] for c in chunk_results], [c["values"] for c in chunk_results]
    )
    return {"values": values, "seconds": float(sum(c["seconds"] for c in chunk_results))}


@guarded("candidates")
def finish_dataset(store: str, out_dir: str, surf: dict, merged: dict, estimators, record: dict) -> dict:
    """Candidates, ground-truth matching, and the atomic write of the dataset's results."""
    import xarray as xr

    from ctc_cad.tasks.candidates import find_candidates
    from ctc_cad.tasks.evaluation import match_candidates

    t0 = time.perf_counter()
    attrs = read_attrs(store)
    gt = attrs.get("ground_truth") or {}
    polyps = gt.get("polyps", []) if isinstance(gt, dict) else []
    verts, faces = surf["verts"], surf["faces"]
    names = [e.name for e in estimators]
    per_vertex = {}
    for key in ("k1", "k2", "H", "K"):
        per_vertex[key] = np.stack([merged[n]["values"][key] for n in names])
    extras: dict[str, dict[str, np.ndarray]] = {}
    for n in names:
        for key, arr in merged[n]["values"].items():
            if key not in per_vertex:
                extras.setdefault(key, {})[n] = arr
    data_vars: dict[str, tuple] = {k: (("estimator", "vertex"), v) for k, v in per_vertex.items()}
    for key, by_name in extras.items():
        stack = []
        for n in names:
            arr = by_name.get(n)
            if arr is None:
                arr = np.full(len(verts), np.nan)
            stack.append(np.asarray(arr, dtype=np.float64))
        data_vars[key] = (("estimator", "vertex"), np.stack(stack))
    for i, c in enumerate("zyx"):
        data_vars[c] = (("vertex",), verts[:, i])
        data_vars[f"n{c}"] = (("vertex",), surf["normals"][:, i])
    ds = xr.Dataset(
        data_vars,
        coords={"estimator": names, "vertex": np.arange(len(verts))},
        attrs={
            "units": "mm^-1",
            "convention": "lumen: polyp H<0, K>0; colon tube H>0",
            "dataset_id": record["dataset_id"],
            "ctc_cad_version": CODE_VERSION,
        },
    )

    rows = []
    for n in names:
        v = merged[n]["values"]
        cand = find_candidates(verts, faces, v["H"], v["k1"], v["k2"], min_vertices=1)
        zyx = np.stack([cand["z"], cand["y"], cand["x"]], axis=1) if len(cand["z"]) else np.zeros((0, 3))
        pid = match_candidates(zyx, polyps) if polyps else [""] * len(zyx)
        src = _fp_source_of(zyx, pid, store, attrs)
        for i in range(len(zyx)):
            rows.append(
                {
                    "method": n,
                    "z": float(zyx[i, 0]),
                    "y": float(zyx[i, 1]),
                    "x": float(zyx[i, 2]),
                    "n_vertices": int(cand["n_vertices"][i]),
                    "mean_H": float(cand["mean_H"][i]),
                    "mean_SI": float(cand["mean_SI"][i]),
                    "polyp_id": pid[i] or "",
                    "fp_source": src[i],
                }
            )
    record = dict(record)
    record["timing"] = {
        "mesh": surf["seconds"],
        **{f"curvature:{n}": merged[n]["seconds"] for n in names},
        "candidates": time.perf_counter() - t0,
    }
    record["n_vertices"] = int(len(verts))
    record["n_faces"] = int(len(faces))
    record["status"] = "complete"
    record["completed_at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    rs.write_dataset_results(
        Path(out_dir),
        curvature=ds,
        mesh={"verts": verts, "faces": faces, "normals": surf["normals"]},
        candidates=rows,
        candidate_columns=CANDIDATE_COLUMNS,
        record=record,
    )
    return record


def _fp_source_of(zyx, polyp_ids, store, attrs):
    """Where each false positive lands, from the synthetic labels around its centroid."""
    from ctc_cad.tasks.evaluation import fp_sources

    out = [""] * len(zyx)
    fp = [i for i in range(len(zyx)) if not polyp_ids[i]]
    if not fp:
        return out
    labels = read_region(store, labels=True)
    if labels is None:
        return out
    spacing = np.array(attrs["spacing"], dtype=np.float64)
    origin = np.array(attrs["origin"], dtype=np.float64)
    shape = np.array(labels.shape)
    rad = np.maximum(np.round(3.0 / spacing).astype(int), 1)  # look 3 mm around the centroid
    samples = []
    for i in fp:
        c = np.round((zyx[i] - origin) / spacing).astype(int)
        lo = np.clip(c - rad, 0, shape)
        hi = np.clip(c + rad + 1, 0, shape)
        samples.append(np.asarray(labels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]).ravel())
    cats = fp_sources(samples)
    for i, c in zip(fp, cats, strict=True):
        out[i] = c
    return out


# ---- graph construction ------------------------------------------------------------------


def dataset_graph(store, out_dir, estimators, *, chunk_mm=None, record=None):
    """Delayed object computing one dataset's results; it returns its completion record, or a
    :class:`Failure` (it never raises, so one bad dataset cannot stop the cohort)."""
    store = str(store)
    chunk_mm = DEFAULT_CHUNK_MM if chunk_mm is None else float(chunk_mm)
    attrs = read_attrs(store)
    shape = np.asarray(attrs["shape"], dtype=np.float64)
    spacing = np.asarray(attrs["spacing"], dtype=np.float64)
    origin = np.asarray(attrs["origin"], dtype=np.float64)
    boxes = meshchunks.chunk_grid(origin, origin + (shape - 1) * spacing, chunk_mm=chunk_mm)
    halo = max([e.radius_mm for e in estimators] + [0.0]) + HALO_MARGIN_MM
    tag = Path(out_dir).name
    surf = delayed(mesh_surface, pure=True, name=f"mesh-{tag}")(store)
    parts = delayed(split_surface, pure=True, name=f"split-{tag}")(surf, boxes, halo)
    merged = {}
    for est in estimators:
        chunk_tasks = []
        for i in range(len(boxes)):
            part = delayed(_select, pure=True, name=f"part-{tag}-{i}")(parts, i)
            chunk_tasks.append(
                delayed(curvature_chunk, pure=True, name=f"curvature-{est.name}-{tag}-{i}")(part, est, store)
            )
        merged[est.name] = delayed(merge_curvature, pure=True, name=f"merge-{est.name}-{tag}")(
            surf, chunk_tasks
        )
    return delayed(finish_dataset, pure=True, name=f"finish-{tag}")(
        store, str(out_dir), surf, merged, estimators, record or {}
    )
