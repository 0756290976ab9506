"""``ingest``: turn a DICOM series folder, NIfTI file or .npy array into a volume store.

The CLI's ``ctc-cad ingest INPUT STORE.zarr [--spacing DZ DY DX] [--id ID]
[--position supine|prone] [--series UID] [--max-gib GIB] [--remap-uids]
[--overwrite]`` calls :func:`ingest`. Geometry conventions are in
:mod:`ctc_cad.storage.ingest`; the store layout in :mod:`ctc_cad.storage.volume`;
the attributes kept, the caps and the pseudonym key in docs/ingest.md.

Identifiers: the stored ``patient_id`` is the given ``patient_id``, else the
keyed hash of DICOM PatientID, else the given ``dataset_id``, else the keyed
hash of the input's content (NIfTI header and data, .npy data). ``dataset_id``
is the given one, else (DICOM with PatientID) ``<patient hash>-<position>``
(plus a series hash when the position is unknown, so two unlabelled series of
one patient do not collide), else the store name without ``.zarr``; every id is
checked by :func:`ctc_cad.storage.ingest.validate_dataset_id`. No other DICOM
field that could identify a patient is stored or logged.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

from ctc_cad.storage.ingest import (
    INGEST_VERSION,
    ArrayVolume,
    DicomSeries,
    detect_format,
    is_ctc_cad_store,
    max_input_bytes,
    open_nifti,
    open_npy,
    pseudonym,
    scan_dicom_series,
    validate_dataset_id,
)
from ctc_cad.storage.volume import POSITIONS, VolumeWriter, _check_vector

__all__ = ["ingest"]

log = logging.getLogger(__name__)


def _check_target(input_path: Path, store_path: Path, overwrite: bool) -> None:
    """Refuse a store path that is, holds or would replace anything but a ctc-cad store."""
    src, dst = input_path.resolve(), store_path.resolve()
    if src == dst or dst in src.parents:
        raise ValueError(f"the store {store_path} would replace the input {input_path.name}")
    if not (store_path.exists() or store_path.is_symlink()):
        return
    if not overwrite:
        raise FileExistsError(
            f"{store_path} already exists (pass --overwrite / overwrite=True to replace it)"
        )
    if not is_ctc_cad_store(store_path):
        raise ValueError(
            f"{store_path} is not a ctc-cad store; --overwrite only replaces a store that ctc-cad wrote"
        )


# long only by its numpydoc docstring (under 70 lines of code)
def ingest(
    input_path,
    store_path,
    *,
    spacing=None,
    dataset_id=None,
    patient_id=None,
    position="unknown",
    overwrite=False,
    series=None,
    max_gib=None,
    remap_uids=False,
    progress: Callable[[int, int, Path, float], None] | None = None,
) -> Path:
    """Ingest one CT dataset into a zarr v3 / OME-Zarr 0.5 volume store.

    Parameters
    ----------
    input_path : str or path-like
        A folder with a DICOM CT series, a ``.nii``/``.nii.gz`` file, or a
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
        Replace an existing ctc-cad store once the new one is complete
        (anything else at ``store_path`` is refused).
    series : str, optional, keyword-only
        SeriesInstanceUID to take from a DICOM folder holding several series.
    max_gib : float, optional, keyword-only
        Cap on the decompressed pixel data, GiB (default ``$CTC_CAD_MAX_GIB``, else 2).
    remap_uids : bool, keyword-only
        Store keyed replacements of the DICOM UIDs instead of the UIDs themselves.
    progress : callable, optional, keyword-only
        Called as ``progress(1, 1, store, seconds)`` once the store is committed (the CLI's
        progress line, as for ``synth``).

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
    t0 = time.perf_counter()
    input_path, store_path = Path(input_path), Path(store_path)
    spacing, fmt = _check_arguments(
        input_path, store_path, position, dataset_id, patient_id, spacing, series, overwrite
    )
    source, dataset_id, patient_id, position = _open_source(
        input_path,
        store_path,
        fmt,
        spacing=spacing,
        series=series,
        max_bytes=max_input_bytes(max_gib),
        remap_uids=remap_uids,
        dataset_id=dataset_id,
        patient_id=patient_id,
        position=position,
    )
    for note in source.notes:
        log.warning("%s: %s", input_path.name, note)
    attrs = {"source_format": fmt, "ingest_version": INGEST_VERSION, **source.info}
    attrs.update(dataset_id=dataset_id, patient_id=patient_id, position=position)
    with VolumeWriter(
        store_path,
        source.shape,
        spacing=source.spacing,
        origin=source.origin,
        attrs=attrs,
        overwrite=overwrite,
    ) as w:
        step = w.chunks[0]
        for z0 in range(0, source.shape[0], step):
            z1 = min(source.shape[0], z0 + step)
            w.write(z0, source.read_slab(z0, z1))
    log.info(
        "ingested %s volume %s at spacing %s mm into %s (dataset %s)",
        fmt,
        tuple(source.shape),
        tuple(source.spacing),
        store_path.name,
        dataset_id,
    )
    if progress is not None:
        progress(1, 1, store_path, time.perf_counter() - t0)
    return store_path


def _check_arguments(input_path, store_path, position, dataset_id, patient_id, spacing, series, overwrite):
    """Every check that needs no pixel data, before anything is read: (spacing, format)."""
    if position not in POSITIONS:
        raise ValueError(f"position must be one of {', '.join(POSITIONS)}; got {position!r}")
    if dataset_id is not None:
        validate_dataset_id(dataset_id)
    if patient_id is not None:
        validate_dataset_id(patient_id, what="patient id")
    if spacing is not None:
        spacing = _check_vector("spacing", spacing, positive=True)
    fmt = detect_format(input_path)
    if series is not None and fmt != "dicom":
        raise ValueError("--series selects a series in a DICOM folder; the input is not one")
    _check_target(input_path, store_path, overwrite)
    if not store_path.parent.is_dir():
        raise FileNotFoundError(f"parent directory of {store_path} does not exist")
    if dataset_id is None and fmt != "dicom":
        _id_from_store_name(store_path)  # before reading: a bad name fails fast
    return spacing, fmt


def _open_source(
    input_path, store_path, fmt, *, spacing, series, max_bytes, remap_uids, dataset_id, patient_id, position
):
    """The reader for ``fmt`` and the ids and position to store: (source, dataset_id,
    patient_id, position). DICOM ids are pseudonyms of the patient; NIfTI and .npy patient ids
    come from the pixel content, never from the file name."""
    source: DicomSeries | ArrayVolume
    if fmt == "dicom":
        source = scan_dicom_series(
            input_path, spacing=spacing, series=series, max_bytes=max_bytes, remap_uids=remap_uids
        )
        if position == "unknown":
            position = source.position
        if dataset_id is None and source.patient_hash is not None:
            dataset_id = f"{source.patient_hash}-{position}"
            if position == "unknown":
                dataset_id += f"-{source.series_hash[:8]}"
        dataset_id = dataset_id or _id_from_store_name(store_path)
        patient_id = patient_id or source.patient_hash or dataset_id
        return source, dataset_id, patient_id, position
    if fmt == "nifti":
        source = open_nifti(input_path, spacing=spacing, max_bytes=max_bytes)
    else:
        source = open_npy(input_path, spacing=spacing, max_bytes=max_bytes)
    given = dataset_id
    dataset_id = dataset_id or _id_from_store_name(store_path)
    patient_id = patient_id or given or pseudonym(f"{fmt}-content\x00{source.content_hash}")
    return source, dataset_id, patient_id, position


def _id_from_store_name(store_path: Path) -> str:
    name = store_path.name.removesuffix(".zarr")
    try:
        return validate_dataset_id(name)
    except ValueError:
        raise ValueError(
            f"store name {store_path.name!r} does not give a valid dataset id; "
            "rename it or pass --id (letters, digits, '.', '_', '-', starting with a letter or digit)"
        ) from None
