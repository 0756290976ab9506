"""Results layout of a cohort run (README.md, "Results"): per-dataset folders, completion records, summary.

RESULTS_DIR/<dataset_id>/curvature.zarr   xarray Dataset, dims (estimator, vertex): write_curvature /
                                          read_curvature own its schema (CURVATURE_VARIABLES)
RESULTS_DIR/<dataset_id>/candidates.csv   one row per candidate, columns CANDIDATE_COLUMNS
RESULTS_DIR/<dataset_id>/complete.json    completion record: fingerprint of input and parameters
RESULTS_DIR/summary.json                  cohort figures per method
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
import uuid
import warnings
from pathlib import Path

import numpy as np

from .atomic import atomic_directory, is_temporary_name

COMPLETE = "complete.json"
CURVATURE = "curvature.zarr"
CANDIDATES = "candidates.csv"
MESH = "mesh.npz"
# version of the layout below; part of the run parameters, so results written under another
# layout are recomputed rather than reused (2: candidate ids, sizes, LPS, near_boundary;
# 3: candidate features, score and detected)
RESULTS_SCHEMA = 3

# candidates.csv, in column order (rows are made by tasks.candidates.candidate_rows; the
# volume frame is (z, y, x) mm, lps_* the DICOM patient frame, voxel_* the centroid's voxel)
CANDIDATE_COLUMNS = [
    "candidate_id",
    "method",
    "z",
    "y",
    "x",
    "n_vertices",
    "mean_H",
    "mean_SI",
    "polyp_id",
    "fp_source",
    "area_mm2",
    "equivalent_diameter_mm",
    "voxel_z",
    "voxel_y",
    "voxel_x",
    "lps_x",
    "lps_y",
    "lps_z",
]
# candidate features after those (tasks.features.FEATURES less the columns above: names and
# units there), then the classifier's score (higher: more polyp-like; empty without a model)
# and detected (1 at the model's operating point, 0 below it, empty without a model)
FEATURE_COLUMNS = [
    "sd_H",
    "mean_K",
    "sd_K",
    "mean_shape_index",
    "sd_shape_index",
    "mean_curvedness",
    "sd_curvedness",
    "height_mm",
    "elongation",
    "hu_mean",
    "hu_sd",
    "air_fraction",
    "tagged_fraction",
    "texture_hu_per_mm",
    "normal_gravity_cos",
    "dependent",
    "fluid_distance_mm",
]
SCORE_COLUMNS = ["score", "detected"]
CANDIDATE_COLUMNS += FEATURE_COLUMNS + SCORE_COLUMNS

# curvature.zarr variables: name -> (units, long_name). Per-estimator ones have dims
# (estimator, vertex), the rest (vertex,). Estimator extras not listed here are stored with
# their name as long_name and no units.
CURVATURE_VARIABLES = {
    "k1": ("mm^-1", "larger principal curvature (lumen convention)"),
    "k2": ("mm^-1", "smaller principal curvature (lumen convention)"),
    "H": ("mm^-1", "mean curvature (lumen convention: polyp H < 0)"),
    "K": ("mm^-2", "Gaussian curvature"),
    "grad_norm": ("HU mm^-1", "CT gradient magnitude at the vertex (kernel method)"),
    "fit_error": ("mm", "RMS residual of the patch fit"),
    "fit_error_stage1": ("mm", "RMS residual of the stage-1 patch fit (two-stage)"),
    "n_samples": ("1", "vertices in the patch fit"),
    "flag": ("1", "patch-fit flag bits (tasks.patch FLAG_*; 0 ok)"),
    "stage": ("1", "two-stage: stage whose fit gave the curvature (1 or 2)"),
    "model_used": ("1", "patch model code fitted (tasks.patch; 0 none)"),
    "z": ("mm", "vertex position z (volume frame)"),
    "y": ("mm", "vertex position y (volume frame)"),
    "x": ("mm", "vertex position x (volume frame)"),
    "nz": ("1", "unit normal into the lumen, z"),
    "ny": ("1", "unit normal into the lumen, y"),
    "nx": ("1", "unit normal into the lumen, x"),
    "near_boundary": ("1", "1 if within the largest patch radius of an open mesh boundary"),
}
# estimator outputs that are chunk-local bookkeeping, never written
_NOT_WRITTEN = ("seeds",)
NOT_APPLICABLE = -1  # integer extras of an estimator that does not produce them


def store_fingerprint(store: str | os.PathLike) -> str:
    """Content hash of a dataset store: every file's relative path and bytes.

    Chunks are compressed, so hashing them reads a fraction of the volume's size; any change to
    the voxels or the metadata changes the fingerprint.
    """
    store = Path(store)
    h = hashlib.blake2b(digest_size=16)
    for path in sorted(p for p in store.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(store)).encode())
        h.update(b"\0")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def params_fingerprint(params: dict) -> str:
    """Hash of the run parameters that change a dataset's results."""
    text = json.dumps(params, sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def read_completion(dataset_dir: str | os.PathLike) -> dict | None:
    """The completion record of a dataset's results, or None if absent or unreadable."""
    path = Path(dataset_dir) / COMPLETE
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _clean(value):
    """JSON-safe copy: numpy scalars to Python, NaN/inf to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_clean(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | os.PathLike, obj) -> None:
    """Write JSON atomically (temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    with open(tmp, "w") as f:
        json.dump(_clean(obj), f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def write_csv(path: str | os.PathLike, columns: list[str], rows: list[dict]) -> None:
    """Write a CSV with the given columns (NaN written as empty)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow(
                {
                    k: ("" if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in _clean(row).items()
                }
            )


def read_csv(path: str | os.PathLike) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def curvature_dataset(
    *,
    estimators: list[str],
    verts: np.ndarray,
    normals: np.ndarray,
    values: dict[str, dict[str, np.ndarray]],
    near_boundary: np.ndarray | None = None,
    attrs: dict | None = None,
):
    """The curvature.zarr dataset of one mesh (see :data:`CURVATURE_VARIABLES`).

    Parameters
    ----------
    estimators : list of str
        Estimator names, the ``estimator`` coordinate (variable-length strings).
    verts, normals : (V, 3) float
        Vertex positions (mm) and unit normals, (z, y, x); stored as ``z, y, x, nz, ny, nx``.
    values : dict
        ``values[name][key]`` (V,) per estimator: ``k1, k2, H, K`` and extras. Float extras an
        estimator lacks are NaN; integer ones are stored as int32 with
        :data:`NOT_APPLICABLE` (-1) there.
    near_boundary : (V,) bool, optional
        Stored as int8 0/1.
    attrs : dict, optional
        Dataset attributes (e.g. ``dataset_id``, ``ctc_cad_version``).

    Returns
    -------
    xarray.Dataset with dims (estimator, vertex).
    """
    import xarray as xr

    verts = np.asarray(verts, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    nv = len(verts)
    if verts.shape != (nv, 3) or normals.shape != (nv, 3):
        raise ValueError(f"verts and normals must both be (V, 3), got {verts.shape}, {normals.shape}")
    missing = [n for n in estimators if n not in values]
    if missing:
        raise ValueError(f"no curvature values for estimators {missing}")
    keys: list[str] = []
    for n in estimators:
        keys += [k for k in values[n] if k not in keys and k not in _NOT_WRITTEN]
    for k in ("k1", "k2", "H", "K"):
        if k not in keys:
            raise ValueError(f"curvature values lack {k!r}")
    data_vars: dict[str, tuple] = {}
    for key in keys:
        present = [np.asarray(values[n][key]) for n in estimators if key in values[n]]
        integer = all(np.issubdtype(a.dtype, np.integer) or a.dtype == bool for a in present)
        stack = []
        for n in estimators:
            a = values[n].get(key)
            if a is None:
                a = np.full(nv, NOT_APPLICABLE if integer else np.nan)
            a = np.asarray(a)
            if a.shape != (nv,):
                raise ValueError(f"{n} {key} has shape {a.shape}, expected ({nv},)")
            stack.append(a.astype(np.int32 if integer else np.float64))
        var_attrs = _var_attrs(key)
        if integer and len(present) < len(estimators):
            var_attrs["not_applicable"] = NOT_APPLICABLE
        data_vars[key] = (("estimator", "vertex"), np.stack(stack), var_attrs)
    for i, c in enumerate("zyx"):
        data_vars[c] = (("vertex",), verts[:, i], _var_attrs(c))
        data_vars[f"n{c}"] = (("vertex",), normals[:, i], _var_attrs(f"n{c}"))
    if near_boundary is not None:
        nb = np.asarray(near_boundary)
        if nb.shape != (nv,):
            raise ValueError(f"near_boundary has shape {nb.shape}, expected ({nv},)")
        data_vars["near_boundary"] = (("vertex",), nb.astype(np.int8), _var_attrs("near_boundary"))
    return xr.Dataset(
        data_vars,
        coords={
            "estimator": ("estimator", np.array(list(estimators), dtype=object)),
            "vertex": ("vertex", np.arange(nv, dtype=np.int64)),
        },
        attrs={
            "units": "mm^-1",
            "convention": "lumen: polyp H<0, K>0; colon tube H>0",
            "frame": "volume frame (z, y, x) mm: origin + index * spacing",
            **(attrs or {}),
        },
    )


def _var_attrs(key: str) -> dict:
    units, long_name = CURVATURE_VARIABLES.get(key, ("", key))
    out = {"long_name": long_name}
    if units:
        out["units"] = units
    return out


def write_curvature(path: str | os.PathLike, curvature) -> None:
    """Write a :func:`curvature_dataset` as a zarr v3 store (consolidated metadata)."""
    with warnings.catch_warnings():
        # zarr warns that consolidated metadata is not in the v3 spec yet; xarray reads it
        warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
        curvature.to_zarr(Path(path), mode="w", consolidated=True)


def read_curvature(dataset_dir: str | os.PathLike):
    """The curvature table of a dataset's results (loaded into memory).

    Parameters
    ----------
    dataset_dir : path
        ``RESULTS_DIR/<dataset_id>`` (or the curvature.zarr store itself).

    Returns
    -------
    xarray.Dataset as written by :func:`write_curvature`; ``ds["H"].sel(estimator=name)``.
    """
    import xarray as xr

    path = Path(dataset_dir)
    if not (path / "zarr.json").exists():
        path = path / CURVATURE
    with xr.open_zarr(path) as ds:
        return ds.load()


def read_candidates(dataset_dir: str | os.PathLike) -> list[dict]:
    """The rows of a dataset's candidates.csv (strings, as in the file)."""
    return read_csv(Path(dataset_dir) / CANDIDATES)


def write_dataset_results(
    dataset_dir: str | os.PathLike,
    *,
    curvature,
    mesh: dict,
    candidates: list[dict],
    candidate_columns: list[str] | None = None,
    record: dict,
) -> Path:
    """Write one dataset's results atomically; the completion record is written last.

    The folder is assembled under a temporary sibling name and renamed into place, so an
    interrupted write never leaves a folder that looks complete. An older result is replaced
    only once the new one is whole.
    """
    dataset_dir = Path(dataset_dir)
    dataset_dir.parent.mkdir(parents=True, exist_ok=True)
    with atomic_directory(dataset_dir, overwrite=True) as tmp:
        write_curvature(tmp / CURVATURE, curvature)
        np.savez_compressed(tmp / MESH, **mesh)
        write_csv(tmp / CANDIDATES, candidate_columns or CANDIDATE_COLUMNS, candidates)
        write_json(tmp / COMPLETE, record)
    return dataset_dir


def remove_incomplete(dataset_dir: str | os.PathLike) -> None:
    """Remove a dataset folder that has no completion record (a failed or older layout)."""
    dataset_dir = Path(dataset_dir)
    if dataset_dir.exists() and read_completion(dataset_dir) is None:
        shutil.rmtree(dataset_dir, ignore_errors=True)


def clean_temporaries(results_dir: str | os.PathLike) -> None:
    """Remove temporary folders left by an interrupted run."""
    results_dir = Path(results_dir)
    if results_dir.exists():
        for p in results_dir.iterdir():
            if is_temporary_name(p):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def load_mesh(dataset_dir: str | os.PathLike) -> dict:
    with np.load(Path(dataset_dir) / MESH) as z:
        return {k: z[k] for k in z.files}


def find_stores(inputs) -> list[Path]:
    """Dataset stores named on the command line: stores themselves, or folders holding them."""
    stores: list[Path] = []
    for item in inputs:
        item = Path(item)
        if not item.exists():
            raise FileNotFoundError(f"input {item} does not exist")
        if (item / "zarr.json").exists():
            stores.append(item)
        elif item.is_dir():
            found = sorted(
                p
                for p in item.iterdir()
                if p.is_dir() and not p.name.startswith(".") and (p / "zarr.json").exists()
            )
            if not found:
                raise ValueError(f"input {item} is neither a zarr store nor a folder of stores")
            stores.extend(found)
        else:
            raise ValueError(f"input {item} is neither a zarr store nor a folder of stores")
    seen = set()
    unique = []
    for s in stores:
        key = s.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(s)
    return unique
