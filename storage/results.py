"""Results layout of a cohort run (README.md, "Results"): per-dataset folders, completion records, summary.

RESULTS_DIR/<dataset_id>/curvature.zarr   xarray Dataset, dims (estimator, vertex)
RESULTS_DIR/<dataset_id>/candidates.csv   one row per candidate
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


def write_dataset_results(
    dataset_dir: str | os.PathLike,
    *,
    curvature,
    mesh: dict,
    candidates: list[dict],
    candidate_columns: list[str],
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
        with warnings.catch_warnings():
            # zarr warns that consolidated metadata and fixed-width strings (the estimator
            # names) are not in the v3 spec yet; xarray reads both
            warnings.simplefilter("ignore")
            curvature.to_zarr(tmp / CURVATURE, mode="w", consolidated=True)
        np.savez_compressed(tmp / MESH, **mesh)
        write_csv(tmp / CANDIDATES, candidate_columns, candidates)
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
