"""``ingest``: turn a DICOM series folder, NIfTI file or .npy array into a volume store.

The CLI's ``ctc-cad ingest INPUT STORE.zarr [--spacing DZ DY DX] [--id ID]
[--position supine|prone]`` calls :func:`ingest`. Geometry conventions are in
:mod:`ctc_cad.storage.ingest`; the store layout in :mod:`ctc_cad.storage.volume`.

Identifiers: the stored ``patient_id`` is the given ``patient_id``, else the
salted hash of DICOM PatientID, else the given ``dataset_id``, else the salted
hash of the input's file name. ``dataset_id`` is the given one, else (DICOM
with PatientID) ``<patient hash>-<position>`` (plus a series hash when the
position is unknown, so two unlabelled series of one patient do not collide),
else the store name without ``.zarr``. No other DICOM field is stored or logged.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

from ctc_cad.storage.ingest import (
    INGEST_VERSION,
    detect_format,
    pseudonym,
    read_nifti,
    read_npy,
    scan_dicom_series,
)
from ctc_cad.storage.volume import POSITIONS, VolumeWriter, _check_vector, write_volume

__all__ = ["ingest"]

log = logging.getLogger(__name__)
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def _check_id(name: str, value) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or not _ID_RE.match(value):
        raise ValueError(
            f"{name} {value!r} must be 1-128 characters of letters, digits, '.', '_' or '-', "
            "not starting with '.', '_' or '-'"
        )
    return value


def ingest(
    input_path,
    store_path,
    *,
    spacing=None,
    dataset_id=None,
    patient_id=None,
    position="unknown",
    overwrite=False,
) -> Path:
    """Ingest one CT dataset into a zarr v3 / OME-Zarr 0.5 volume store.

    Parameters
    ----------
    input_path : str or path-like
        A folder with one DICOM CT series, a ``.nii``/``.nii.gz`` file, or a
        ``.npy`` (z, y, x) array.
    store_path : str or path-like
        Store to create, conventionally ``NAME.zarr``; its parent must exist.
    spacing : (3,) float, optional, keyword-only
        (dz, dy, dx) in mm. Required for ``.npy``; for DICOM and NIfTI it
        overrides the file's spacing.
    dataset_id : str, optional, keyword-only
        The CLI's ``--id``. Letters, digits, ``.``, ``_``, ``-``.
    patient_id : str, optional, keyword-only
        Pseudonymous patient id to store (default: derived, see module notes).
    position : {"supine", "prone", "unknown"}, keyword-only
        ``"unknown"`` (the default) takes DICOM PatientPosition when present
        (HFS/FFS -> supine, HFP/FFP -> prone).
    overwrite : bool, keyword-only
        Replace an existing store once the new one is complete.

    Returns
    -------
    store : pathlib.Path

    Raises
    ------
    FileNotFoundError
        The input, or the store's parent folder, does not exist.
    FileExistsError
        The store exists and ``overwrite`` is false.
    ValueError
        Any bad input (see the readers); nothing is left at ``store_path``.
    """
    input_path, store_path = Path(input_path), Path(store_path)
    if position not in POSITIONS:
        raise ValueError(f"position must be one of {', '.join(POSITIONS)}; got {position!r}")
    dataset_id = _check_id("dataset id", dataset_id)
    patient_id = _check_id("patient id", patient_id)
    if spacing is not None:
        spacing = _check_vector("spacing", spacing, positive=True)
    fmt = detect_format(input_path)
    if (store_path.exists() or store_path.is_symlink()) and not overwrite:
        raise FileExistsError(
            f"{store_path} already exists (pass --overwrite / overwrite=True to replace it)"
        )
    if not store_path.parent.is_dir():
        raise FileNotFoundError(f"parent directory of {store_path} does not exist")

    attrs = {"source_format": fmt, "ingest_version": INGEST_VERSION}
    if fmt == "dicom":
        series = scan_dicom_series(input_path, spacing=spacing)
        if position == "unknown":
            position = series.position
        if dataset_id is None and series.patient_hash is not None:
            dataset_id = f"{series.patient_hash}-{position}"
            if position == "unknown":
                dataset_id += f"-{series.series_hash[:8]}"
        patient_id = patient_id or series.patient_hash or dataset_id
        attrs.update(patient_frame="LPS", axes_patient=series.axes_patient)
    else:
        if fmt == "nifti":
            hu, sp, origin, info = read_nifti(input_path, spacing=spacing)
        else:
            hu, sp, origin, info = read_npy(input_path, spacing=spacing)
        info.pop("source_format", None)
        attrs.update(info)
        patient_id = patient_id or dataset_id or pseudonym(input_path.name)

    attrs.update(
        dataset_id=dataset_id or store_path.name.removesuffix(".zarr"),
        patient_id=patient_id,
        position=position,
    )
    if fmt == "dicom":
        with VolumeWriter(
            store_path,
            series.shape,
            spacing=series.spacing,
            origin=series.origin,
            attrs=attrs,
            overwrite=overwrite,
        ) as w:
            step = w.chunks[0]
            for z0 in range(0, series.shape[0], step):
                z1 = min(series.shape[0], z0 + step)
                w.write(z0, series.read_slab(z0, z1))
        shape, sp = series.shape, series.spacing
    else:
        write_volume(store_path, hu, spacing=sp, origin=origin, attrs=attrs, overwrite=overwrite)
        shape = hu.shape
    log.info(
        "ingested %s volume %s at spacing %s mm into %s (dataset %s)",
        fmt,
        tuple(shape),
        tuple(sp),
        store_path.name,
        attrs["dataset_id"],
    )
    return store_path
