"""Results layout of a cohort run (README.md, "Results"): per-dataset folders, completion records, summary.

RESULTS_DIR/<dataset_id>/curvature.zarr   xarray Dataset, dims (estimator, vertex): write_curvature /
                                          read_curvature own its schema (CURVATURE_VARIABLES)
RESULTS_DIR/<dataset_id>/candidates.csv   one row per candidate, columns CANDIDATE_COLUMNS
RESULTS_DIR/<dataset_id>/complete.json    completion record: fingerprints of input, parameters, results
RESULTS_DIR/<dataset_id>/mesh.vtk, mesh.ply, *.mrk.json, points.csv, sr.dcm
                                          viewer files in the patient frame (storage/viewers.py)
RESULTS_DIR/summary.json                  cohort figures per method
RESULTS_DIR/.ctc-cad.lock                 held (flock) by the run using the folder

A folder ``RESULTS_DIR/<dataset_id>`` is ours (may be replaced by a rerun) only if it holds a
completion record naming that dataset (:func:`is_result_dir`); anything else of that name is a
user's and is never replaced or deleted. Dataset ids are checked with
:func:`ctc_cad.storage.paths.check_dataset_id` and every dataset folder with
:func:`ctc_cad.storage.paths.inside` before anything is written.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import json
import math
import os
import shutil
import uuid
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .atomic import MARKER, atomic_directory, is_our_temporary, is_temporary_name
from .paths import UnsafePathError, check_dataset_id, inside

COMPLETE = "complete.json"
CURVATURE = "curvature.zarr"
CANDIDATES = "candidates.csv"
MESH = "mesh.npz"
# version of the layout below; part of the run parameters, so results written under another
# layout are recomputed rather than reused (2: candidate ids, sizes, LPS, near_boundary;
# 3: viewer files and the DICOM SR, storage/viewers.py; candidate features, score and detected)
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
# units there; then the supine-prone correspondence, tasks.matching.MATCH_FEATURES), then the classifier's score (higher: more polyp-like; empty without a model)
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
    "matched",
    "match_distance_mm",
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

LOCK = ".ctc-cad.lock"


class ResultsBusyError(RuntimeError):
    """Another ctc-cad run holds the results folder's lock."""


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


def results_fingerprint(dataset_dir: str | os.PathLike) -> str:
    """Content hash of a dataset's result files (every file but the completion record).

    Stored in ``complete.json`` as ``results_fingerprint``; a rerun recomputes it, so a deleted or
    altered result file makes the dataset be computed again.
    """
    dataset_dir = Path(dataset_dir)
    h = hashlib.blake2b(digest_size=16)
    for path in sorted(p for p in dataset_dir.rglob("*") if p.is_file() and not p.is_symlink()):
        rel = path.relative_to(dataset_dir)
        if str(rel) in (COMPLETE, MARKER):  # the marker exists only while the folder is a temporary
            continue
        h.update(str(rel).encode())
        h.update(b"\0")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def is_result_dir(path: str | os.PathLike, dataset_id: str | None = None) -> bool:
    """True if ``path`` is a results folder written by ctc-cad (for ``dataset_id``, if given).

    The test is the completion record: a real folder (not a link) holding a ``complete.json``
    whose ``dataset_id`` matches and which carries the input and parameter fingerprints.
    """
    path = Path(path)
    if path.is_symlink() or not path.is_dir():
        return False
    rec = read_completion(path)
    if not isinstance(rec, dict) or not {"fingerprint", "params_fingerprint"} <= set(rec):
        return False
    return dataset_id is None or rec.get("dataset_id") == dataset_id


def dataset_results_dir(out: str | os.PathLike, dataset_id: str) -> Path:
    """``out / dataset_id``, after checking the id and that the folder lies inside ``out``.

    Raises
    ------
    ValueError
        Unsafe id, or the folder would resolve outside ``out`` (a symbolic link, say), or a
        folder of that name exists and is not a ctc-cad result folder for this dataset.
    """
    check_dataset_id(dataset_id)
    ddir = Path(out) / dataset_id
    # messages name the folder relative to --out: outputs carry no absolute paths
    try:
        inside(out, ddir)
    except ValueError:
        raise UnsafePathError(
            f"results folder {dataset_id} would lie outside --out (a symbolic link?); refusing to write there"
        ) from None
    if (ddir.exists() or ddir.is_symlink()) and not is_result_dir(ddir, dataset_id):
        raise UnsafePathError(
            f"--out already holds {dataset_id}, which is not a ctc-cad result folder; move it out of the way"
        )
    return ddir


def results_current(ddir: str | os.PathLike, *, fingerprint: str, params_fp: str) -> dict | None:
    """The completion record if the folder's results are current (same input, parameters and
    untouched result files), else None."""
    done = read_completion(ddir)
    if (
        not isinstance(done, dict)
        or done.get("fingerprint") != fingerprint
        or done.get("params_fingerprint") != params_fp
    ):
        return None
    # records without a results fingerprint (older runs) are recomputed once
    if done.get("results_fingerprint") != results_fingerprint(ddir):
        return None
    return done


@contextmanager
def results_lock(results_dir: str | os.PathLike) -> Iterator[Path]:
    """Hold the results folder's lock file for the duration of a run.

    An advisory ``flock`` on ``RESULTS_DIR/.ctc-cad.lock``: released by the kernel when the process
    ends however it ends (kill -9 included), so a lock is never stale. The file is left in place.

    Raises
    ------
    ResultsBusyError
        Another process holds the lock (a second run into the same folder).
    """
    results_dir = Path(results_dir)
    path = results_dir / LOCK
    if path.is_symlink():
        raise ValueError(f"{path} is a symbolic link; refusing to use it as the lock")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            try:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            except OSError:
                holder = "?"
            raise ResultsBusyError(
                f"another ctc-cad run (pid {holder}) is using {results_dir}; wait for it or use another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        os.close(fd)  # releases the lock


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
    viewers: dict | None = None,
) -> Path:
    """Write one dataset's results atomically; the completion record is written last.

    The folder is assembled under a temporary sibling name and renamed into place, so an
    interrupted write never leaves a folder that looks complete. An older result is replaced
    only once the new one is whole, and only if it is a ctc-cad result folder of the same dataset
    (:func:`is_result_dir`); a user's folder of that name raises FileExistsError untouched.
    The record gains ``results_fingerprint`` (:func:`results_fingerprint` of the files written).
    ``viewers`` (keys ``frame``, ``per_vertex``, ``detected``:
    :func:`ctc_cad.storage.viewers.write_viewer_files`) adds the patient-frame files; the record
    then gains ``viewer_files``.
    """
    dataset_dir = Path(dataset_dir)
    dataset_id = record.get("dataset_id", dataset_dir.name)
    dataset_dir.parent.mkdir(parents=True, exist_ok=True)
    # the folder the cohort run chose; re-checked here, where it is written
    inside(dataset_dir.parent, dataset_dir, what="results folder")
    with atomic_directory(
        dataset_dir, overwrite=True, may_replace=lambda p: is_result_dir(p, dataset_id)
    ) as tmp:
        write_curvature(tmp / CURVATURE, curvature)
        np.savez_compressed(tmp / MESH, **mesh)
        write_csv(tmp / CANDIDATES, candidate_columns or CANDIDATE_COLUMNS, candidates)
        record = dict(record)
        if viewers is not None:
            from .viewers import write_viewer_files

            record["viewer_files"] = write_viewer_files(
                tmp, mesh=mesh, near_boundary=curvature.get("near_boundary"), **viewers
            )
        record["results_fingerprint"] = results_fingerprint(tmp)  # viewer files included
        write_json(tmp / COMPLETE, record)
    return dataset_dir


def clean_temporaries(results_dir: str | os.PathLike) -> list[Path]:
    """Remove temporaries left by an interrupted run; return what was removed.

    Only what we made: folders of the temporary-name pattern holding our marker
    (:func:`ctc_cad.storage.atomic.is_our_temporary`), and regular files of that pattern (the
    atomic JSON writes). Call it with the results lock held, so another run's live temporaries
    are never touched.
    """
    results_dir = Path(results_dir)
    removed = []
    if results_dir.exists():
        for p in results_dir.iterdir():
            if is_our_temporary(p):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
            elif is_temporary_name(p) and p.is_file() and not p.is_symlink():
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def load_mesh(dataset_dir: str | os.PathLike) -> dict:
    with np.load(Path(dataset_dir) / MESH) as z:
        return {k: z[k] for k in z.files}


def find_stores(inputs) -> list[Path]:
    """Dataset stores named on the command line: stores themselves, or folders holding them."""
    return [s for s, _ in find_stores_named(inputs)]


def _shown(name: str) -> str:
    # a name with a newline or control character would break one-line messages
    return name if name.isprintable() else ascii(name)


def find_stores_named(inputs) -> list[tuple[Path, str]]:
    """Like :func:`find_stores`, each store with its path relative to the input that named it.

    The relative name (``X.zarr`` for a store given directly or found in a given folder) is what
    outputs record: an absolute path can carry a patient's name in a folder name.
    """
    stores: list[tuple[Path, str]] = []
    for item in inputs:
        item = Path(item)
        if not item.exists():
            raise FileNotFoundError(f"input {item} does not exist")
        if (item / "zarr.json").exists():
            stores.append((item, _shown(item.resolve().name)))
        elif item.is_dir():
            found = sorted(
                p
                for p in item.iterdir()
                if p.is_dir() and not p.name.startswith(".") and (p / "zarr.json").exists()
            )
            if not found:
                raise ValueError(f"input {item} is neither a zarr store nor a folder of stores")
            stores.extend((p, _shown(p.name)) for p in found)
        else:
            raise ValueError(f"input {item} is neither a zarr store nor a folder of stores")
    seen = set()
    unique = []
    for s, name in stores:
        key = s.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((s, name))
    return unique
