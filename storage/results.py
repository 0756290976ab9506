"""Results layout of a cohort run (README.md, "Results"): per-dataset folders, completion records, summary.

RESULTS_DIR/<dataset_id>/curvature.zarr   xarray Dataset, dims (estimator, vertex): write_curvature /
                                          read_curvature own its schema (CURVATURE_VARIABLES)
RESULTS_DIR/<dataset_id>/candidates.csv   one row per candidate, columns CANDIDATE_COLUMNS
RESULTS_DIR/<dataset_id>/complete.json    completion record: fingerprints of input, parameters, results
RESULTS_DIR/<dataset_id>/mesh.vtk, mesh.ply, *.mrk.json, points.csv, sr.dcm
                                          viewer files in the patient frame (storage/viewers.py)
RESULTS_DIR/summary.json                  cohort figures per method
RESULTS_DIR/.ctc-cad.lock                 held (flock) by the run using the folder; on an object store
                                          a lock object (owner, heartbeat), see results_lock

A folder ``RESULTS_DIR/<dataset_id>`` is ours (may be replaced by a rerun) only if it holds a
completion record naming that dataset (:func:`is_result_dir`); anything else of that name is a
user's and is never replaced or deleted. Dataset ids are checked with
:func:`ctc_cad.storage.paths.check_dataset_id` and every dataset folder with
:func:`ctc_cad.storage.paths.inside` before anything is written.

RESULTS_DIR may be a local path or an fsspec URL (storage/location.py). Locally a dataset folder is
built under a temporary name and renamed into place (storage/atomic.py). An object store has no
rename, so there the folder is built on local disk and published by :func:`publish_dataset_dir`:
our marker object first, the old completion record deleted, the files uploaded, ``complete.json``
LAST (the commit point), the marker removed. A folder without its completion record is incomplete:
the next run computes it again and overwrites it (docs/storage.md).
"""

from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import json
import math
import os
import posixpath
import shutil
import socket
import tempfile
import threading
import time
import uuid
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .atomic import MARKER, atomic_directory, is_our_temporary, is_temporary_name
from .location import RemotePath, Where, location, relpath, zarr_store
from .paths import UnsafePathError, check_dataset_id, inside
from .volume import store_fingerprint as store_fingerprint  # re-exported: results record it

COMPLETE = "complete.json"
CURVATURE = "curvature.zarr"
CANDIDATES = "candidates.csv"
MESH = "mesh.npz"
# version of the layout below; part of the run parameters, so results written under another
# layout are recomputed rather than reused (2: candidate ids, sizes, LPS, near_boundary;
# 3: viewer files and the DICOM SR, storage/viewers.py; candidate features, score and detected;
# 4: curvature.zarr positions as coordinates, no dataset-wide units; 5: candidates.csv
# ``rule``, the cap rule's candidates beside the paper's filter)
RESULTS_SCHEMA = 5

# candidates.csv, in column order (rows are made by tasks.candidates.candidate_rows; the
# volume frame is (z, y, x) mm, lps_* the DICOM patient frame, voxel_* the centroid's voxel)
CANDIDATE_COLUMNS = [
    "candidate_id",
    "method",
    "rule",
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
SCORE_COLUMNS = ["score", "detected", "mark"]
CANDIDATE_COLUMNS += FEATURE_COLUMNS + SCORE_COLUMNS

# curvature.zarr variables and coordinates: name -> (units, long_name). Per-estimator ones have
# dims (estimator, vertex), the rest (vertex,); z, y, x are coordinates along vertex. Estimator extras not listed here are stored with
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
    "psf_sigma": ("mm", "scanner blur sigma the curvature was corrected for (adaptive-psf)"),
    "estimator": ("", "curvature estimator (ctc-cad run --methods)"),
    "vertex": ("", "vertex index into mesh.npz verts"),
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
# a remote lock object whose heartbeat is older than this (s) belongs to a run that died; the
# holder rewrites it every LOCK_STALE_SECONDS / 4 (dask.config ctc_cad.lock-stale overrides)
LOCK_STALE_SECONDS = 120.0


class ResultsBusyError(RuntimeError):
    """Another ctc-cad run holds the results folder's lock."""


def results_fingerprint(dataset_dir: Where) -> str:
    """Content hash of a dataset's result files (every file but the completion record).

    Stored in ``complete.json`` as ``results_fingerprint``; a rerun recomputes it, so a deleted or
    altered result file makes the dataset be computed again.
    """
    root = location(dataset_dir)
    h = hashlib.blake2b(digest_size=16)
    for path in sorted(p for p in root.rglob("*") if p.is_file() and not p.is_symlink()):
        rel = relpath(path, root)
        if rel in (COMPLETE, MARKER):  # the marker exists only while the folder is a temporary
            continue
        h.update(rel.encode())
        h.update(b"\0")
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def is_result_dir(path: Where, dataset_id: str | None = None) -> bool:
    """True if ``path`` is a results folder written by ctc-cad (for ``dataset_id``, if given).

    The test is the completion record: a real folder (not a link) holding a ``complete.json``
    whose ``dataset_id`` matches and which carries the input and parameter fingerprints.
    """
    folder = location(path)
    if folder.is_symlink() or not folder.is_dir():
        return False
    rec = read_completion(folder)
    if not isinstance(rec, dict) or not {"fingerprint", "params_fingerprint"} <= set(rec):
        return False
    return dataset_id is None or rec.get("dataset_id") == dataset_id


def dataset_results_dir(out: Where, dataset_id: str) -> Path | RemotePath:
    """``out / dataset_id``, after checking the id and that the folder lies inside ``out``.

    Raises
    ------
    ValueError
        Unsafe id, or the folder would resolve outside ``out`` (a symbolic link, say), or a
        folder of that name exists and is not a ctc-cad result folder for this dataset.
    """
    check_dataset_id(dataset_id)
    ddir = location(out) / dataset_id
    # messages name the folder relative to --out: outputs carry no absolute paths
    try:
        inside(out, ddir)
    except ValueError:
        raise UnsafePathError(
            f"results folder {dataset_id} would lie outside --out (a symbolic link?); refusing to write there"
        ) from None
    if (ddir.exists() or ddir.is_symlink()) and not (
        is_result_dir(ddir, dataset_id) or _is_our_partial(ddir, dataset_id)
    ):
        raise UnsafePathError(
            f"--out already holds {dataset_id}, which is not a ctc-cad result folder; move it out of the way"
        )
    return ddir


def _is_our_partial(ddir: Path | RemotePath, dataset_id: str) -> bool:
    """An object-store dataset folder without a completion record that ctc-cad wrote: an interrupted
    upload (it holds our marker object, written before anything else and removed after
    complete.json), or a folder holding only names ctc-cad writes there (its record deleted).
    Such a folder is incomplete, computed again and overwritten. Locally never: there an
    interrupted write is a temporary folder, cleaned up by :func:`clean_temporaries`."""
    if not isinstance(ddir, RemotePath):
        return False
    if (ddir / MARKER).is_file():
        return True
    from .viewers import MESH_PLY, MESH_VTK, NAPARI_POINTS

    ours = {CURVATURE, MESH, CANDIDATES, COMPLETE, MESH_PLY, MESH_VTK, NAPARI_POINTS, "sr.dcm"}
    for f in ddir.rglob("*"):
        top = relpath(f, ddir).split("/", 1)[0]
        if not (top in ours or (top.startswith(f"{dataset_id}.") and top.endswith(".mrk.json"))):
            return False  # a file ctc-cad never writes: the folder is a user's
    return True


def results_current(ddir: Where, *, fingerprint: str, params_fp: str) -> dict | None:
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
def results_lock(results_dir: Where) -> Iterator[Path]:
    """Hold the results folder's lock file for the duration of a run.

    An advisory ``flock`` on ``RESULTS_DIR/.ctc-cad.lock``: released by the kernel when the process
    ends however it ends (kill -9 included), so a lock is never stale. The file is left in place.

    Raises
    ------
    ResultsBusyError
        Another process holds the lock (a second run into the same folder).
    """
    target = location(results_dir)
    if isinstance(target, RemotePath):
        with _remote_lock(target) as lock:
            yield lock  # type: ignore[misc]
        return
    path = target / LOCK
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


def _read_lock(path: RemotePath) -> dict | None:
    try:
        rec = json.loads(path.read_bytes())
    except FileNotFoundError:
        return None
    except ValueError:
        return {}  # damaged: treated as held by nobody known, hence stale
    return rec if isinstance(rec, dict) else {}


@contextmanager
def _remote_lock(results_dir: RemotePath, *, stale: float | None = None) -> Iterator[RemotePath]:
    """Best-effort lock on a results folder in an object store (no flock there).

    A lock object ``RESULTS_DIR/.ctc-cad.lock`` holds ``{"owner", "host", "pid", "acquired",
    "heartbeat"}``; a thread rewrites ``heartbeat`` every ``stale / 4`` seconds. A lock whose
    heartbeat is fresher than ``stale`` (default :data:`LOCK_STALE_SECONDS`, dask.config
    ``ctc_cad.lock-stale``) refuses the run; an older one is a dead run's and is taken over. After
    writing its lock the run reads it back and gives way if another run's write replaced it. Two
    runs starting within the same fraction of a second can still both pass: this relies on no
    compare-and-swap from the store (docs/storage.md). The object is deleted at the end if still ours.
    """
    import dask

    stale = float(dask.config.get("ctc_cad.lock-stale", LOCK_STALE_SECONDS) if stale is None else stale)
    path = results_dir / LOCK
    held = _read_lock(path)
    now = time.time()
    if held is not None and now - float(held.get("heartbeat") or 0) < stale:
        raise ResultsBusyError(
            f"another ctc-cad run (pid {held.get('pid', '?')} on {held.get('host', '?')}, seen "
            f"{now - float(held['heartbeat']):.0f} s ago) is using {results_dir}; wait for it or use another --out"
        )
    owner = uuid.uuid4().hex
    rec = {"owner": owner, "host": socket.gethostname(), "pid": os.getpid(), "acquired": now}

    def beat() -> None:
        path.write_bytes(json.dumps({**rec, "heartbeat": time.time()}).encode())

    beat()
    time.sleep(0.2)  # a run that wrote just after us wins; its write is what we read back
    if (_read_lock(path) or {}).get("owner") != owner:
        raise ResultsBusyError(f"another ctc-cad run took {results_dir} at the same time; use another --out")
    done = threading.Event()

    def heartbeat() -> None:
        while not done.wait(stale / 4):
            try:
                if (_read_lock(path) or {}).get("owner") == owner:
                    beat()
            except Exception:  # noqa: BLE001 - a missed beat; the next one may get through
                pass

    thread = threading.Thread(target=heartbeat, name="ctc-cad-lock", daemon=True)
    thread.start()
    try:
        yield path
    finally:
        done.set()
        thread.join(timeout=5)
        try:
            if (_read_lock(path) or {}).get("owner") == owner:
                path.unlink(missing_ok=True)
        except Exception:  # noqa: BLE001 - a lock left behind goes stale by itself
            pass


def params_fingerprint(params: dict) -> str:
    """Hash of the run parameters that change a dataset's results."""
    text = json.dumps(params, sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def read_completion(dataset_dir: Where) -> dict | None:
    """The completion record of a dataset's results, or None if absent or unreadable."""
    path = location(dataset_dir) / COMPLETE
    try:
        with path.open("r") as f:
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


def write_json(path: Where, obj) -> None:
    """Write JSON atomically (temporary file, then rename; on an object store one put)."""
    target = location(path)
    if isinstance(target, RemotePath):
        target.write_text(json.dumps(_clean(obj), indent=2, sort_keys=True))
        return
    tmp = target.with_name(f".{target.name}.tmp-{uuid.uuid4().hex}")
    with open(tmp, "w") as f:
        json.dump(_clean(obj), f, indent=2, sort_keys=True)
    os.replace(tmp, target)


def write_csv(path: Where, columns: list[str], rows: list[dict]) -> None:
    """Write a CSV with the given columns (NaN written as empty)."""
    with location(path).open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow(
                {
                    k: ("" if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in _clean(row).items()
                }
            )


def read_csv(path: Where) -> list[dict]:
    with location(path).open("r", newline="") as f:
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
        Vertex positions (mm) and unit normals, (z, y, x); stored as the coordinates
        ``z, y, x`` along ``vertex`` and the variables ``nz, ny, nx``.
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
    xarray.Dataset with dims (estimator, vertex); every variable and coordinate has
    ``long_name`` and, where it has a unit, ``units``.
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
    data_vars = _estimator_variables(estimators, values, nv)
    # positions are coordinates along the vertex dim (a viewer or xarray plot finds them there);
    # the normals and the boundary mask are per-vertex data
    coords: dict[str, tuple] = {
        "estimator": ("estimator", np.array(list(estimators), dtype=object), _var_attrs("estimator")),
        "vertex": ("vertex", np.arange(nv, dtype=np.int64), _var_attrs("vertex")),
    }
    for i, c in enumerate("zyx"):
        coords[c] = (("vertex",), verts[:, i], _var_attrs(c))
        data_vars[f"n{c}"] = (("vertex",), normals[:, i], _var_attrs(f"n{c}"))
    if near_boundary is not None:
        nb = np.asarray(near_boundary)
        if nb.shape != (nv,):
            raise ValueError(f"near_boundary has shape {nb.shape}, expected ({nv},)")
        data_vars["near_boundary"] = (("vertex",), nb.astype(np.int8), _var_attrs("near_boundary"))
    # no dataset-wide units: every variable and coordinate carries its own
    return xr.Dataset(
        data_vars,
        coords=coords,
        attrs={
            "convention": "lumen: polyp H<0, K>0; colon tube H>0",
            "frame": "volume frame (z, y, x) mm: origin + index * spacing",
            **(attrs or {}),
        },
    )


def _estimator_variables(estimators: list[str], values: dict, nv: int) -> dict[str, tuple]:
    """(estimator, vertex) variables: every key any estimator gives, int32 where all are integers."""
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
    return data_vars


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


def read_curvature(dataset_dir: Where):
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

    path = location(dataset_dir)
    if not (path / "zarr.json").exists():
        path = path / CURVATURE
    with xr.open_zarr(zarr_store(path), chunks=None) as ds:  # numpy reads, no dask graph
        return ds.load()


def read_candidates(dataset_dir: Where) -> list[dict]:
    """The rows of a dataset's candidates.csv (strings, as in the file)."""
    return read_csv(location(dataset_dir) / CANDIDATES)


def write_dataset_results(
    dataset_dir: Where,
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

    ``dataset_dir`` may be a :class:`~ctc_cad.storage.location.RemotePath` (or its URL): the folder
    is then built in a local temporary folder and published by :func:`publish_dataset_dir`.
    """
    fill = dict(
        curvature=curvature,
        mesh=mesh,
        candidates=candidates,
        candidate_columns=candidate_columns,
        record=record,
        viewers=viewers,
    )
    target = location(dataset_dir)
    dataset_id = record.get("dataset_id", target.name)
    if isinstance(target, RemotePath):
        with tempfile.TemporaryDirectory(prefix="ctc-cad-") as stage:
            staged = Path(stage) / target.name
            staged.mkdir()
            _fill_dataset_dir(staged, **fill)
            publish_dataset_dir(staged, target, dataset_id=dataset_id)
        return target  # type: ignore[return-value]  # a Path locally, the RemotePath otherwise
    dataset_dir = target
    dataset_dir.parent.mkdir(parents=True, exist_ok=True)
    # the folder the cohort run chose; re-checked here, where it is written
    inside(dataset_dir.parent, dataset_dir, what="results folder")
    with atomic_directory(
        dataset_dir, overwrite=True, may_replace=lambda p: is_result_dir(p, dataset_id)
    ) as tmp:
        _fill_dataset_dir(tmp, **fill)
    return dataset_dir


def _save_npz(path: Path, arrays: dict) -> None:
    """``np.savez_compressed`` at zlib level 1: 3x faster on a paper-scale mesh, 3 % larger;
    any ``np.load`` reads it."""
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, value in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)


def _fill_dataset_dir(tmp: Path, *, curvature, mesh, candidates, candidate_columns, record, viewers) -> None:
    """Write a dataset's result files into the (empty, local) folder ``tmp``, complete.json last."""
    write_curvature(tmp / CURVATURE, curvature)
    _save_npz(tmp / MESH, mesh)
    write_csv(tmp / CANDIDATES, candidate_columns or CANDIDATE_COLUMNS, candidates)
    record = dict(record)
    if viewers is not None:
        from .viewers import write_viewer_files

        record["viewer_files"] = write_viewer_files(
            tmp, mesh=mesh, near_boundary=curvature.get("near_boundary"), **viewers
        )
    record["results_fingerprint"] = results_fingerprint(tmp)  # viewer files included
    write_json(tmp / COMPLETE, record)


def _local_files(folder: Path) -> dict[str, Path]:
    return {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*")) if p.is_file()}


def publish_dataset_dir(staged: str | os.PathLike, target: RemotePath, *, dataset_id: str) -> None:
    """Upload a finished local dataset folder to an object store, ``complete.json`` last.

    The commit protocol where nothing can be renamed: (1) ``target`` must be ours (empty, a
    result folder of ``dataset_id``, an interrupted upload holding our marker, or only files
    ctc-cad writes there), else
    FileExistsError and nothing is touched; (2) the marker object goes first; (3) the old
    completion record is deleted, so from here a reader sees an incomplete dataset; (4) old files
    the new folder lacks are deleted and the new ones uploaded; (5) ``complete.json`` is uploaded,
    the commit point; (6) the marker is deleted. An interruption anywhere before (5) leaves a folder
    without a completion record: incomplete, computed again and overwritten by the next run.
    """
    staged = Path(staged)
    files = _local_files(staged)
    if COMPLETE not in files:
        raise ValueError(f"{staged.name}: no {COMPLETE} to publish")
    if target.exists() and not (is_result_dir(target, dataset_id) or _is_our_partial(target, dataset_id)):
        raise FileExistsError(f"{target} already exists and was not made by ctc-cad; refusing to replace it")
    (target / MARKER).write_text("ctc-cad upload in progress: this folder is incomplete\n")
    (target / COMPLETE).unlink(missing_ok=True)
    for old in list(target.rglob("*")):
        rel = old.relative_to(target).as_posix()
        if rel not in files and rel != MARKER:
            old.unlink(missing_ok=True)
    names = [n for n in files if n != COMPLETE]
    lpaths = [str(files[n]) for n in names]
    rpaths = [(target / n).path for n in names]
    if not target.is_object_store:
        for parent in sorted({posixpath.dirname(r) for r in rpaths}):
            target.fs.makedirs(parent, exist_ok=True)
    if names:
        target.fs.put(lpaths, rpaths)  # concurrent on async file systems (s3fs)
    (target / COMPLETE).put(files[COMPLETE])  # the commit point
    (target / MARKER).unlink(missing_ok=True)


# what the report reads of a dataset's results (workflows/report.py); the viewer files it does not
REPORT_INPUTS = (COMPLETE, CANDIDATES, MESH, CURVATURE)


def fetch_for_report(ddir: RemotePath, local: str | os.PathLike) -> None:
    """Download the files of a remote dataset folder the report reads into ``local``."""
    local = Path(local)
    remote, dest = [], []
    for name in REPORT_INPUTS:
        src = ddir / name
        found = list(src.rglob("*")) if name == CURVATURE else ([src] if src.is_file() else [])
        for f in found:
            target = local / f.relative_to(ddir)
            target.parent.mkdir(parents=True, exist_ok=True)
            remote.append(f.path)
            dest.append(str(target))
    if remote:
        ddir.fs.get(remote, dest)


def publish_report(stage: str | os.PathLike, out: RemotePath, *, skip: set[str]) -> None:
    """Upload the report written in the local folder ``stage`` to ``out`` (top-level entries named
    in ``skip``, the dataset folders, are not uploaded); remote dataset pages that the new report
    no longer has are deleted, as the local report does."""
    stage = Path(stage)
    files = {rel: p for rel, p in _local_files(stage).items() if rel.split("/", 1)[0] not in skip}
    if files:
        if not out.is_object_store:
            for parent in sorted({posixpath.dirname(r) for r in files}):
                out.fs.makedirs((out / parent).path, exist_ok=True)
        out.fs.put([str(p) for p in files.values()], [(out / rel).path for rel in files])
    for old in (out / "datasets").rglob("*"):
        rel = old.relative_to(out).as_posix()
        if rel.endswith(".html") and rel not in files:
            old.unlink(missing_ok=True)


def clean_temporaries(results_dir: Where) -> list[Path]:
    """Remove temporaries left by an interrupted run; return what was removed.

    Only what we made: folders of the temporary-name pattern holding our marker
    (:func:`ctc_cad.storage.atomic.is_our_temporary`), and regular files of that pattern (the
    atomic JSON writes). Call it with the results lock held, so another run's live temporaries
    are never touched.
    """
    root = location(results_dir)
    if isinstance(root, RemotePath):
        return []  # nothing is renamed there: an interrupted upload is an incomplete dataset folder
    removed = []
    if root.exists():
        for p in root.iterdir():
            if is_our_temporary(p):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
            elif is_temporary_name(p) and p.is_file() and not p.is_symlink():
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def load_mesh(dataset_dir: Where) -> dict:
    with (location(dataset_dir) / MESH).open("rb") as f, np.load(f) as z:
        return {k: z[k] for k in z.files}


def find_stores(inputs) -> list[Path | RemotePath]:
    """Dataset stores named on the command line: stores themselves, or folders holding them."""
    return [s for s, _ in find_stores_named(inputs)]


def _shown(name: str) -> str:
    # a name with a newline or control character would break one-line messages
    return name if name.isprintable() else ascii(name)


def find_stores_named(inputs) -> list[tuple[Path | RemotePath, str]]:
    """Like :func:`find_stores`, each store with its path relative to the input that named it.

    The relative name (``X.zarr`` for a store given directly or found in a given folder) is what
    outputs record: an absolute path can carry a patient's name in a folder name. Inputs may be
    fsspec URLs (``s3://bucket/cohort/``); a folder of stores there is listed through fsspec.
    """
    stores: list[tuple[Path | RemotePath, str]] = []
    for given in inputs:
        item = location(given)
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
