"""CT volume stores: one zarr v3 group per dataset, OME-Zarr 0.5 metadata.

Layout of ``NAME.zarr``::

    zarr.json        group; attributes {"ome": {...OME-Zarr 0.5...}, "ctc_cad": {...}}
    0/               int16 CT in HU, dimension_names ("z", "y", "x")
    1/, 2/, ...      the multiscale pyramid (pyramid_factors): 2x cell means in y, x (and z
                     while it stays within the in-plane spacing) until y, x <= 256
    labels/          optional OME-Zarr labels group {"ome": {"labels": ["structures"]}}
      structures/    label image: multiscales + "image-label" (source ../../, properties)
        0/, 1/, ...  uint8 structure labels (synthetic data); level 0 same shape/chunks as
                     the CT, further levels the first voxel of each cell (values never mixed)

Stores written before the labels group have a bare uint8 ``labels`` array; :func:`open_labels`
and :func:`read_region` read both. Every reader uses level 0.

``attributes["ome"]`` holds one ``multiscales`` entry with axes z, y, x (type
``space``, unit ``millimeter``) and one dataset per level; level ``"0"``'s
coordinateTransformations are ``scale = spacing`` then ``translation = origin``,
so NGFF viewers place voxel ``i`` at ``origin + i * spacing`` mm, the same rule
as ``docs/internal-api.md``; level k with factor f has ``scale = f * spacing`` and
``translation = origin + (f - 1) / 2 * spacing`` (the centre of the cell it averages).

``attributes["ctc_cad"]`` holds ``dataset_id``, ``patient_id`` (pseudonymous),
``position`` (supine/prone/unknown), ``source_format``, ``ingest_version``,
``spacing``, ``origin``, ``ground_truth`` (JSON dict or null), any extra
JSON-able keys the writer was given (ingest's are in docs/ingest.md: ``lps_affine``,
``acquisition``, the DICOM UIDs, ...), and ``complete: true``.

Completion: a store is written under a hidden temporary sibling name (see
:mod:`.atomic`) and renamed when every slice has been written; ``complete`` is
set just before the rename.  :func:`open_volume` refuses a temporary name and a
store whose ``complete`` flag is missing, so neither a crashed writer's leftover
nor a copy interrupted half-way is taken for a dataset.

Integrity: each chunk ends with a CRC-32C of its bytes (zarr v3's ``crc32c`` codec, last in
the codec chain), so zarr refuses a damaged chunk on read; and ``attributes["ctc_cad"]["integrity"]``,
written at commit, holds a digest of the dataset attributes and of every array's metadata plus a
manifest of the stored chunk files with a BLAKE2b hash of each (:func:`verify_store` checks all of it;
:func:`read_region` checks the digest and that the chunks it reads are present, and names a
damaged chunk).  Stores written before this (no ``integrity`` record, no ``crc32c`` codec) still
open and read; for them a missing chunk still reads as air.

Compression: Blosc zstd level 1 with byte shuffle (4x on CT-like data, ~100 MiB/s
writing on one busy core); HU fill value -1024, so all-air chunks are not stored.

Default chunks (:func:`default_chunks`): ``y`` and ``x`` are ``min(n, 256)``;
``z`` is the number of such slices that makes about 4 MiB of int16, kept
within 32..64 slices, then clipped to the shape.  A 512 x 512 slice series
gets (32, 256, 256) = 4 MiB chunks; small test volumes get one or a few chunks.
"""

from __future__ import annotations

import hashlib
import json
import math
import posixpath
import re
from collections.abc import Mapping
from importlib import metadata as _metadata
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .atomic import atomic_directory, is_temporary_name, mark_temporary
from .location import RemotePath, location, relpath, zarr_store
from .paths import check_dataset_id

__all__ = [
    "POSITIONS",
    "HU_FILL",
    "default_chunks",
    "to_int16_hu",
    "ome_metadata",
    "validate_ome",
    "write_volume",
    "VolumeWriter",
    "open_volume",
    "open_labels",
    "read_attrs",
    "read_region",
    "RegionReader",
    "store_fingerprint",
    "verify_store",
    "is_volume_store",
    "publish_store",
    "DEFAULT_MAX_VOXELS",
    "pyramid_factors",
]

POSITIONS = ("supine", "prone", "unknown")
HU_FILL = -1024  # zarr fill value: all-air chunks beyond the body are not stored
_CHUNK_TARGET_BYTES = 4 * 2**20
_CHUNK_Z_RANGE = (32, 64)
_CHUNK_YX = 256
_HU_ARRAY = "0"
_LABELS_ARRAY = "labels"  # the labels group (OME-Zarr's reserved name); a bare array in old stores
_LABEL_IMAGE = "structures"  # the one label image in it
_LABELS_PATH = f"{_LABELS_ARRAY}/{_LABEL_IMAGE}/0"  # its level 0
# multiscale pyramid: halve y and x (and z while its spacing stays within the new in-plane
# spacing) until y and x are at most this many voxels; level 0 is the full-resolution volume
_PYRAMID_TARGET = 256
_AXES = ("z", "y", "x")
_INTEGRITY_VERSION = 1
# a paper-scale CT is ~1.2e8 voxels; 2**30 (2 GiB of int16) leaves 9x headroom and keeps the
# mesh task's working set (docs/robustness.md, "Memory budget") within a 32 GB machine
DEFAULT_MAX_VOXELS = 2**30
_MAX_CHUNKS = 10**6

_SPACE_UNITS = frozenset(
    "angstrom attometer centimeter decimeter exameter femtometer foot gigameter "
    "hectometer inch kilometer megameter meter micrometer mile millimeter nanometer "
    "parsec petameter picometer terameter yard yoctometer yottameter zeptometer "
    "zettameter".split()
)
_TIME_UNITS = frozenset(
    "attosecond centisecond day decisecond exasecond femtosecond gigasecond "
    "hectosecond hour kilosecond megasecond microsecond millisecond minute "
    "nanosecond petasecond picosecond second terasecond yoctosecond yottasecond "
    "zeptosecond zettasecond".split()
)


def _package_version() -> str:
    try:
        return _metadata.version("ctc-cad")
    except _metadata.PackageNotFoundError:  # running from a bare checkout
        return "unknown"


# ---------------------------------------------------------------- helpers


def default_chunks(shape: tuple[int, int, int], *, itemsize: int = 2) -> tuple[int, int, int]:
    """Chunk shape for a (z, y, x) volume: ~4 MiB, 32..64 slices of <= 256 x 256.

    Parameters
    ----------
    shape : (3,) tuple of int
        Volume shape (nz, ny, nx).
    itemsize : int, keyword-only
        Bytes per voxel (2 for int16 HU).

    Returns
    -------
    chunks : (3,) tuple of int
        Each entry >= 1 and <= the matching shape entry.
    """
    nz, ny, nx = (int(s) for s in shape)
    cy, cx = min(ny, _CHUNK_YX), min(nx, _CHUNK_YX)
    per_slice = max(1, cy * cx * itemsize)
    cz = int(np.clip(_CHUNK_TARGET_BYTES // per_slice, *_CHUNK_Z_RANGE))
    return (max(1, min(nz, cz)), max(1, cy), max(1, cx))


def _check_vector(name: str, value: Any, *, positive: bool) -> tuple[float, float, float]:
    try:
        vec = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers (dz, dy, dx) in mm, got {value!r}") from None
    if len(vec) != 3:
        raise ValueError(f"{name} must have 3 entries (z, y, x), got {len(vec)}")
    if not all(math.isfinite(v) for v in vec):
        raise ValueError(f"{name} must be finite, got {vec}")
    if positive and not all(v > 0 for v in vec):
        raise ValueError(f"non-positive spacing {vec}: every spacing must be > 0 mm")
    return vec


def _check_shape(shape: Any) -> tuple[int, int, int]:
    try:
        shp = tuple(int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be 3 integers (nz, ny, nx), got {shape!r}") from None
    if len(shp) != 3 or any(s < 1 for s in shp):
        raise ValueError(f"shape must be 3 positive integers (nz, ny, nx), got {shp}")
    return shp


def _check_chunks(chunks: Any, shape: tuple[int, int, int]) -> tuple[int, int, int]:
    if chunks is None:
        return default_chunks(shape)
    try:
        ch = tuple(int(c) for c in chunks)
    except (TypeError, ValueError):
        raise ValueError(f"chunks must be 3 integers, got {chunks!r}") from None
    if len(ch) != 3 or any(c < 1 for c in ch):
        raise ValueError(f"chunks must be 3 positive integers, got {ch}")
    return (min(ch[0], shape[0]), min(ch[1], shape[1]), min(ch[2], shape[2]))


def to_int16_hu(values: Any, *, what: str = "HU values") -> np.ndarray:
    """Convert CT values to int16 HU, refusing anything lossy or non-numeric.

    Floats are rounded to the nearest integer (rescaled DICOM/NIfTI values can
    carry fractions of a HU).

    Parameters
    ----------
    values : array_like
        Integer or floating-point values of any shape.
    what : str, keyword-only
        Name used in error messages.

    Returns
    -------
    hu : ndarray of int16
        Same shape as ``values``.

    Raises
    ------
    ValueError
        Non-numeric dtype (bool, complex, object, string, ...), NaN/inf, or
        values outside the int16 range [-32768, 32767].
    """
    arr = np.asarray(values)
    kind = arr.dtype.kind
    if kind not in "iuf":
        raise ValueError(f"{what} have non-numeric dtype {arr.dtype} (need integer or float)")
    if arr.dtype == np.int16:
        return arr
    if kind == "f":
        if not np.isfinite(arr).all():
            raise ValueError(f"{what} contain NaN or inf")
        arr = np.rint(arr)
    if arr.size:
        lo, hi = arr.min(), arr.max()
        info = np.iinfo(np.int16)
        if lo < info.min or hi > info.max:
            raise ValueError(
                f"{what} out of int16 range: min {lo:g}, max {hi:g} (allowed {info.min}..{info.max})"
            )
    return arr.astype(np.int16)


def _to_uint8_labels(values: Any) -> np.ndarray:
    arr = np.asarray(values)
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype.kind not in "iu":
        raise ValueError(f"labels must have an integer dtype, got {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() > 255):
        raise ValueError("labels out of uint8 range 0..255")
    return arr.astype(np.uint8)


def _jsonable(obj: Any, what: str) -> Any:
    try:
        return json.loads(json.dumps(obj, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not JSON-serialisable: {exc}") from None


# ---------------------------------------------------------------- OME-Zarr


def ome_metadata(name: str, spacing, origin) -> dict:
    """OME-Zarr 0.5 ``attributes["ome"]`` for one (z, y, x) level in millimetres.

    Parameters
    ----------
    name : str
        Multiscale image name (the dataset id).
    spacing : (3,) float
        (dz, dy, dx) in mm.
    origin : (3,) float
        (oz, oy, ox) in mm: position of voxel (0, 0, 0).

    Returns
    -------
    ome : dict
        ``{"version": "0.5", "multiscales": [...]}``.
    """
    spacing = _check_vector("spacing", spacing, positive=True)
    origin = _check_vector("origin", origin, positive=False)
    return {
        "version": "0.5",
        "multiscales": [
            {
                "name": str(name),
                "axes": [{"name": a, "type": "space", "unit": "millimeter"} for a in _AXES],
                "datasets": [
                    {
                        "path": _HU_ARRAY,
                        "coordinateTransformations": [
                            {"type": "scale", "scale": list(spacing)},
                            {"type": "translation", "translation": list(origin)},
                        ],
                    }
                ],
            }
        ],
    }


def _check_transforms(trafos: Any, n_axes: int, where: str) -> None:
    if not isinstance(trafos, list) or not trafos:
        raise ValueError(f"{where}: coordinateTransformations must be a non-empty list")
    if len(trafos) > 2:
        raise ValueError(f"{where}: at most a scale and a translation are allowed, got {len(trafos)}")
    expected = ("scale", "translation")
    for i, t in enumerate(trafos):
        if not isinstance(t, Mapping) or t.get("type") != expected[i]:
            got = t.get("type") if isinstance(t, Mapping) else t
            raise ValueError(f"{where}: transformation {i} must be {expected[i]!r}, got {got!r}")
        vec = t.get(expected[i])
        if not isinstance(vec, list) or len(vec) != n_axes:
            raise ValueError(f"{where}: {expected[i]} must be a list of {n_axes} numbers, got {vec!r}")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vec):
            raise ValueError(f"{where}: {expected[i]} entries must be finite numbers, got {vec!r}")
        if expected[i] == "scale" and not all(v > 0 for v in vec):
            raise ValueError(f"{where}: scale entries must be > 0, got {vec!r}")


def validate_ome(attrs: Mapping, *, ndim: int | None = None) -> None:
    """Check OME-Zarr 0.5 image metadata; raise ValueError naming the first problem.

    Checks: ``attrs["ome"]["version"] == "0.5"``; a non-empty ``multiscales``
    list; per image 2..5 axes with unique names, types in space/time/channel
    (2 or 3 space axes, at most one time and one channel axis, ordered time,
    channel, space), units valid for the axis type; a non-empty ``datasets``
    list with unique string paths, each with exactly one ``scale`` (positive)
    optionally followed by one ``translation``, each as long as ``axes``; the
    same rule for an optional image-level ``coordinateTransformations``.

    Parameters
    ----------
    attrs : mapping
        Group attributes (the dict holding the ``"ome"`` key).
    ndim : int, optional, keyword-only
        If given, the number of axes must equal it (the arrays' ndim).

    Raises
    ------
    ValueError
        The layout does not conform.
    """
    if not isinstance(attrs, Mapping) or not isinstance(attrs.get("ome"), Mapping):
        raise ValueError("OME-Zarr metadata missing: attributes have no 'ome' object")
    ome = attrs["ome"]
    if ome.get("version") != "0.5":
        raise ValueError(f"OME-Zarr version must be '0.5', got {ome.get('version')!r}")
    ms = ome.get("multiscales")
    if not isinstance(ms, list) or not ms:
        raise ValueError("OME-Zarr 'multiscales' must be a non-empty list")
    order = {"time": 0, "channel": 1, "space": 2}
    for m, image in enumerate(ms):
        where = f"multiscales[{m}]"
        if not isinstance(image, Mapping):
            raise ValueError(f"{where} must be an object")
        axes = image.get("axes")
        if not isinstance(axes, list) or not 2 <= len(axes) <= 5:
            raise ValueError(f"{where}: 'axes' must be a list of 2 to 5 axes")
        if ndim is not None and len(axes) != ndim:
            raise ValueError(f"{where}: {len(axes)} axes but the array has {ndim} dimensions")
        names, types = [], []
        for a in axes:
            if not isinstance(a, Mapping) or not isinstance(a.get("name"), str) or not a["name"]:
                raise ValueError(f"{where}: every axis needs a non-empty string 'name'")
            typ = a.get("type")
            if typ not in order:
                raise ValueError(
                    f"{where}: axis {a['name']!r} has type {typ!r} (need space, time or channel)"
                )
            unit = a.get("unit")
            if unit is not None:
                valid = {"space": _SPACE_UNITS, "time": _TIME_UNITS}.get(typ, frozenset())
                if unit not in valid:
                    raise ValueError(f"{where}: axis {a['name']!r} has invalid {typ} unit {unit!r}")
            names.append(a["name"])
            types.append(typ)
        if len(set(names)) != len(names):
            raise ValueError(f"{where}: axis names must be unique, got {names}")
        n_space = types.count("space")
        if n_space not in (2, 3) or types.count("time") > 1 or types.count("channel") > 1:
            raise ValueError(
                f"{where}: need 2 or 3 space axes and at most one time/channel axis, got {types}"
            )
        if [order[t] for t in types] != sorted(order[t] for t in types):
            raise ValueError(f"{where}: axes must be ordered time, channel, space; got {types}")
        datasets = image.get("datasets")
        if not isinstance(datasets, list) or not datasets:
            raise ValueError(f"{where}: 'datasets' must be a non-empty list")
        paths = []
        for d, ds in enumerate(datasets):
            dwhere = f"{where}.datasets[{d}]"
            if not isinstance(ds, Mapping) or not isinstance(ds.get("path"), str) or not ds["path"]:
                raise ValueError(f"{dwhere}: needs a non-empty string 'path'")
            paths.append(ds["path"])
            _check_transforms(ds.get("coordinateTransformations"), len(axes), dwhere)
        if len(set(paths)) != len(paths):
            raise ValueError(f"{where}: dataset paths must be unique, got {paths}")
        if "coordinateTransformations" in image:
            _check_transforms(image["coordinateTransformations"], len(axes), where)


# ---------------------------------------------------------------- writing


def _dataset_attrs(path: Path, spacing, origin, attrs: Mapping | None) -> dict:
    given = dict(attrs or {})
    out = {
        "dataset_id": given.pop("dataset_id", None) or path.name.removesuffix(".zarr"),
        "patient_id": given.pop("patient_id", None),
        "position": given.pop("position", "unknown") or "unknown",
        "source_format": given.pop("source_format", "array"),
        "ingest_version": given.pop("ingest_version", _package_version()),
        "ground_truth": given.pop("ground_truth", None),
    }
    if out["position"] not in POSITIONS:
        raise ValueError(f"position must be one of {', '.join(POSITIONS)}; got {out['position']!r}")
    check_dataset_id(out["dataset_id"])  # the one rule for ids (storage/paths.py)
    if out["patient_id"] is not None and not isinstance(out["patient_id"], str):
        raise ValueError(f"patient_id must be a string, got {type(out['patient_id']).__name__}")
    if out["ground_truth"] is not None and not isinstance(out["ground_truth"], Mapping):
        raise ValueError("ground_truth must be a dict (JSON object) or None")
    for reserved in ("spacing", "origin", "complete", "integrity"):
        given.pop(reserved, None)  # ours, derived from the arguments
    out.update(given)
    out["spacing"] = list(spacing)
    out["origin"] = list(origin)
    out["complete"] = False
    return _jsonable(out, "attrs")


class VolumeWriter:
    """Write a volume store slab by slab; commit atomically on a clean exit.

    Parameters
    ----------
    path : str or path-like
        Store to create (conventionally ``NAME.zarr``).
    shape : (3,) tuple of int
        (nz, ny, nx) of the whole volume.
    spacing : (3,) float, keyword-only
        (dz, dy, dx) in mm, all > 0.
    origin : (3,) float, keyword-only
        (oz, oy, ox) in mm.
    attrs : dict, optional, keyword-only
        Dataset attributes (``dataset_id``, ``patient_id``, ``position``,
        ``source_format``, ``ingest_version``, ``ground_truth``, extra
        JSON-able keys). ``dataset_id`` defaults to the store name without
        ``.zarr``.
    with_labels : bool, keyword-only
        Also create the uint8 ``labels`` array; every ``write`` must then pass
        ``labels_slab``.
    chunks : (3,) int, optional, keyword-only
        Chunk shape; default :func:`default_chunks`. Slabs aligned to
        ``self.chunks[0]`` avoid read-modify-write of chunks.
    overwrite : bool, keyword-only
        Replace an existing store (only once the new one is complete).
    label_names : mapping of str to int, optional, keyword-only
        Structure name of each label value, written as the label image's ``properties``.

    Notes
    -----
    Use as a context manager. On leaving the block without an exception every
    slice must have been written, else ValueError and nothing is kept. On an
    exception the temporary store is removed and the exception propagates.
    ``write`` may be called from several threads at once if their slabs cover
    whole chunks along z (disjoint chunks never share a read-modify-write).

    Examples
    --------
    >>> import pathlib, tempfile
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "ct.zarr"
    >>> nz, ny, nx = 40, 16, 16
    >>> with VolumeWriter(path, (nz, ny, nx), spacing=(1.5, 0.7, 0.7)) as w:
    ...     for z0 in range(0, nz, w.chunks[0]):
    ...         k = min(nz, z0 + w.chunks[0]) - z0
    ...         w.write(z0, np.full((k, ny, nx), 40, dtype=np.int16))
    >>> open_volume(path).shape
    (40, 16, 16)
    """

    def __init__(
        self,
        path,
        shape,
        *,
        spacing,
        origin=(0.0, 0.0, 0.0),
        attrs=None,
        with_labels=False,
        chunks=None,
        overwrite=False,
        label_names=None,
    ):
        self.path = Path(path)
        self.shape = _check_shape(shape)
        self.spacing = _check_vector("spacing", spacing, positive=True)
        self.origin = _check_vector("origin", origin, positive=False)
        self.chunks = _check_chunks(chunks, self.shape)
        self.with_labels = bool(with_labels)
        self._label_names = _check_label_names(label_names)
        self.overwrite = bool(overwrite)
        self._attrs = _dataset_attrs(self.path, self.spacing, self.origin, attrs)
        self._cm = None
        self._group = None
        self._written = np.zeros(self.shape[0], dtype=bool)
        self._tmp: Path | None = None

    def __enter__(self) -> VolumeWriter:
        import zarr
        from zarr.codecs import BloscCodec, Crc32cCodec

        self._cm = atomic_directory(self.path, overwrite=self.overwrite)
        tmp = self._cm.__enter__()
        self._tmp = tmp
        try:
            group = zarr.open_group(store=str(tmp), mode="w", zarr_format=3)
            mark_temporary(tmp)  # mode="w" emptied the folder, our marker with it
            group.attrs.update(
                {
                    "ome": ome_metadata(self._attrs["dataset_id"], self.spacing, self.origin),
                    "ctc_cad": self._attrs,
                }
            )
            # zstd level 1: ~2x faster writes than level 5 on CT for ~4 % larger chunks
            # the CRC-32C comes last: it covers the compressed bytes as stored
            codec = (BloscCodec(cname="zstd", clevel=1, shuffle="shuffle"), Crc32cCodec())
            self._hu = group.create_array(
                _HU_ARRAY,
                shape=self.shape,
                dtype="int16",
                chunks=self.chunks,
                compressors=codec,
                fill_value=HU_FILL,
                dimension_names=_AXES,
            )
            self._labels = None
            if self.with_labels:
                _create_labels_groups(
                    group, self._attrs["dataset_id"], self._label_names, self.spacing, self.origin
                )
                self._labels = group.create_array(
                    _LABELS_PATH,
                    shape=self.shape,
                    dtype="uint8",
                    chunks=self.chunks,
                    compressors=codec,
                    fill_value=0,
                    dimension_names=_AXES,
                )
            self._group = group
        except BaseException as exc:
            self._cm.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    def write(self, z0: int, hu_slab, labels_slab=None) -> None:
        """Write slices ``z0 .. z0 + len(hu_slab) - 1``.

        Parameters
        ----------
        z0 : int
            First slice index.
        hu_slab : (k, ny, nx) array_like
            CT values in HU (integer, or float rounded to int16).
        labels_slab : (k, ny, nx) array_like of uint8, optional
            Required if and only if the writer was created ``with_labels``.
        """
        if self._group is None:
            raise ValueError("VolumeWriter.write called outside its 'with' block")
        z0 = int(z0)
        hu = to_int16_hu(hu_slab)
        if hu.ndim != 3 or hu.shape[1:] != self.shape[1:]:
            raise ValueError(f"hu_slab must have shape (k, {self.shape[1]}, {self.shape[2]}), got {hu.shape}")
        z1 = z0 + hu.shape[0]
        if z0 < 0 or z1 > self.shape[0]:
            raise ValueError(f"slab z range {z0}..{z1} outside 0..{self.shape[0]}")
        if self.with_labels:
            if labels_slab is None:
                raise ValueError("labels_slab is required: the writer was created with_labels")
            lab = _to_uint8_labels(labels_slab)
            if lab.shape != hu.shape:
                raise ValueError(f"labels_slab shape {lab.shape} differs from hu_slab shape {hu.shape}")
            assert self._labels is not None  # created with_labels
            self._labels[z0:z1] = lab
        elif labels_slab is not None:
            raise ValueError("labels_slab given but the writer was created without labels")
        self._hu[z0:z1] = hu
        self._written[z0:z1] = True

    def __exit__(self, exc_type, exc, tb) -> Literal[False]:
        cm, self._cm = self._cm, None
        self._group, group = None, self._group
        if exc_type is not None:
            cm.__exit__(exc_type, exc, tb)
            return False
        try:
            missing = np.flatnonzero(~self._written)
            if missing.size:
                raise ValueError(
                    f"volume incomplete: {missing.size} of {self.shape[0]} slices never written "
                    f"(first missing z={missing[0]})"
                )
            _write_pyramids(group, self._attrs["dataset_id"], self.spacing, self.origin, self.with_labels)
            attrs = dict(group.attrs["ctc_cad"])
            attrs["complete"] = True
            arrays = [_HU_ARRAY] + ([_LABELS_PATH] if self.with_labels else [])
            assert self._tmp is not None  # set by __enter__
            attrs["integrity"] = _integrity_record(self._tmp, attrs, arrays)
            group.attrs["ctc_cad"] = attrs  # last write before the rename
        except BaseException as err:
            cm.__exit__(type(err), err, err.__traceback__)
            raise
        cm.__exit__(None, None, None)
        return False


def write_volume(
    path, hu, *, spacing, origin=(0.0, 0.0, 0.0), attrs=None, labels=None, chunks=None, overwrite=False
) -> Path:
    """Write a whole in-memory volume as a store (atomically).

    Parameters
    ----------
    path : str or path-like
        Store to create.
    hu : (nz, ny, nx) array_like
        CT in HU; integer, or float (rounded). Must fit int16.
    spacing : (3,) float, keyword-only
        (dz, dy, dx) in mm.
    origin : (3,) float, keyword-only
        (oz, oy, ox) in mm.
    attrs : dict, optional, keyword-only
        See :class:`VolumeWriter`.
    labels : (nz, ny, nx) array_like of uint8, optional, keyword-only
        Structure labels (synthetic data).
    chunks : (3,) int, optional, keyword-only
        Default :func:`default_chunks`.
    overwrite : bool, keyword-only
        Replace an existing store.

    Returns
    -------
    path : pathlib.Path
        The committed store.
    """
    hu = to_int16_hu(hu)
    if hu.ndim != 3:
        raise ValueError(f"hu must be a 3-D (z, y, x) array, got shape {hu.shape}")
    if labels is not None:
        labels = _to_uint8_labels(labels)
        if labels.shape != hu.shape:
            raise ValueError(f"labels shape {labels.shape} differs from hu shape {hu.shape}")
    with VolumeWriter(
        path,
        hu.shape,
        spacing=spacing,
        origin=origin,
        attrs=attrs,
        with_labels=labels is not None,
        chunks=chunks,
        overwrite=overwrite,
    ) as w:
        step = w.chunks[0]
        for z0 in range(0, hu.shape[0], step):
            w.write(z0, hu[z0 : z0 + step], None if labels is None else labels[z0 : z0 + step])
    return Path(path)


# ---------------------------------------------------------------- integrity

_CHUNK_KEY_RE = re.compile(r"c(/[0-9]{1,9}){1,8}")
_MAX_METADATA_BYTES = 16 * 2**20  # a zarr.json beyond this is not ours (and not read into memory)


def _chunk_files(array_dir: Path | RemotePath) -> dict[str, Any]:
    """Stored chunk files of one array: key (path under the array folder, '/'-separated) -> path."""
    out = {}
    for p in array_dir.rglob("*"):
        if p.parent == array_dir and p.name == "zarr.json":
            continue
        if p.is_file() or p.is_symlink():
            out[relpath(p, array_dir)] = p
    return out


def _chunk_hash(path: Path | RemotePath) -> str:
    # not the file's CRC-32C: over data followed by its own CRC that is a constant (the CRC residue)
    h = hashlib.blake2b(digest_size=8)
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_metadata(path: Path | RemotePath) -> dict:
    if path.stat().st_size > _MAX_METADATA_BYTES:
        raise ValueError(f"{path} is larger than {_MAX_METADATA_BYTES >> 20} MiB; not a ctc-cad store")
    with path.open("r") as f:
        meta = json.load(f)
    if not isinstance(meta, dict):
        raise ValueError(f"{path} does not hold a JSON object")
    return meta


def _metadata_digest(root: Path | RemotePath, ctc: Mapping, arrays) -> str:
    """Digest of the dataset attributes (less the integrity record) and each array's metadata."""
    doc: dict[str, Any] = {"ctc_cad": {k: v for k, v in ctc.items() if k != "integrity"}, "arrays": {}}
    for name in arrays:
        meta = _read_metadata(root / name / "zarr.json")
        meta.pop("attributes", None)
        doc["arrays"][name] = meta
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def _integrity_record(root: Path | RemotePath, ctc: Mapping, arrays) -> dict:
    return {
        "version": _INTEGRITY_VERSION,
        "metadata": _metadata_digest(root, ctc, arrays),
        "chunks": {
            name: {key: _chunk_hash(p) for key, p in sorted(_chunk_files(root / name).items())}
            for name in arrays
        },
    }


def _check_integrity_record(path: Path | RemotePath, ctc: Mapping) -> dict | None:
    """The store's integrity record after checking its form and the metadata digest.

    None for a store written before integrity records (it is read unverified). Raises a
    one-line ValueError when the record is malformed or the metadata changed since writing.
    """
    integ = ctc.get("integrity")
    if integ is None:
        return None
    chunks = integ.get("chunks") if isinstance(integ, Mapping) else None
    if (
        not isinstance(integ, Mapping)
        or integ.get("version") != _INTEGRITY_VERSION
        or not isinstance(integ.get("metadata"), str)
        or not isinstance(chunks, Mapping)
        or _HU_ARRAY not in chunks
        or not set(chunks) <= {_HU_ARRAY, _LABELS_ARRAY, _LABELS_PATH}
        or not all(
            isinstance(m, Mapping)
            and all(
                isinstance(k, str) and _CHUNK_KEY_RE.fullmatch(k) and isinstance(v, str) for k, v in m.items()
            )
            for m in chunks.values()
        )
    ):
        raise ValueError(f"{path}: malformed integrity record in its metadata")
    present = {n for n in (_HU_ARRAY, _label_array_name(path)) if n and (path / n / "zarr.json").exists()}
    if present != set(chunks):
        raise ValueError(f"{path}: arrays {sorted(present)} differ from those written {sorted(chunks)}")
    if _metadata_digest(path, ctc, sorted(chunks)) != integ["metadata"]:
        raise ValueError(f"{path}: metadata changed since the store was written (integrity digest mismatch)")
    return dict(integ)


def is_volume_store(path) -> bool:
    """True if ``path`` is a ctc-cad volume store (a real folder whose zarr.json carries ``ctc_cad``
    attributes), finished or not: what ``ingest --overwrite`` may replace. Reads only zarr.json."""
    path = location(path)
    if path.is_symlink() or not path.is_dir() or not (path / "zarr.json").is_file():
        return False
    try:
        meta = _read_metadata(path / "zarr.json")
    except (OSError, ValueError):
        return False
    attrs = meta.get("attributes")
    return isinstance(attrs, dict) and isinstance(attrs.get("ctc_cad"), dict)


def publish_store(local: str | Path, target: RemotePath | str, *, overwrite: bool = False) -> RemotePath:
    """Upload a committed local store to an object store (or any fsspec URL), root ``zarr.json`` last.

    Until the root ``zarr.json`` (which carries ``complete: true``) is in place there is no group
    to open, so a reader never takes a half-uploaded store for a dataset. With ``overwrite`` an
    existing ctc-cad store there (:func:`is_volume_store`) is replaced: its root ``zarr.json`` goes
    first, then the rest; anything else there raises FileExistsError untouched.

    Parameters
    ----------
    local : path
        A committed local store (checked with :func:`read_attrs`).
    target : RemotePath or str
        Where the store goes (``s3://bucket/cohort/P001_supine.zarr``).
    overwrite : bool, keyword-only

    Returns
    -------
    target : RemotePath
    """
    local = Path(local)
    read_attrs(local)  # a committed, readable store only
    dest = location(target)
    if not isinstance(dest, RemotePath):
        raise ValueError(f"publish_store uploads to a URL, got the local path {dest}")
    if dest.exists():
        if not overwrite:
            raise FileExistsError(f"{dest} already exists (pass --overwrite / overwrite=True to replace it)")
        if not is_volume_store(dest):
            raise FileExistsError(f"{dest} already exists and is not a ctc-cad store; refusing to replace it")
        (dest / "zarr.json").unlink(missing_ok=True)  # no store there from now on
        dest.rmtree()
    files = {p.relative_to(local).as_posix(): p for p in sorted(local.rglob("*")) if p.is_file()}
    rest = [k for k in files if k != "zarr.json"]
    if not dest.is_object_store:
        for parent in sorted({posixpath.dirname((dest / k).path) for k in files}):
            dest.fs.makedirs(parent, exist_ok=True)
    if rest:
        dest.fs.put([str(files[k]) for k in rest], [(dest / k).path for k in rest])
    (dest / "zarr.json").put(files["zarr.json"])  # the commit point
    return dest


def verify_store(path, *, max_voxels: int | None = DEFAULT_MAX_VOXELS, fingerprint: bool = False) -> dict:
    """Check a store before it is used: declared size, metadata digest, every chunk present and intact.

    Parameters
    ----------
    path : str or path-like
        A committed volume store.
    max_voxels : int or None, keyword-only
        Refuse arrays declaring more voxels than this (checked from the metadata, before anything
        is allocated). None: no cap.
    fingerprint : bool, keyword-only
        Also give the store's :func:`store_fingerprint`, from the same read of the files (a
        cohort run needs both: the chunks are then read and hashed once, not twice).

    Returns
    -------
    report : dict
        ``{"verified": bool, "chunks": int}`` (and ``"fingerprint": str`` when asked);
        ``verified`` is False for a store written before integrity records (only its size is
        checked).

    Raises
    ------
    ValueError
        One line naming the problem: a link in the store, too many voxels or chunks, changed
        metadata, a missing, unexpected or damaged chunk (named by its array and key, e.g.
        ``0/c/1/0/0``).
    """
    path = location(path)
    # A store written by ctc-cad holds no links; one (a chunk, an array folder, any other file)
    # could point anywhere (another store, a device, /proc), so none is followed, not even to
    # read the metadata
    linked = sorted(relpath(p, path) for p in path.rglob("*") if p.is_symlink())
    if linked:
        raise ValueError(f"{path}: {linked[0]} is a symbolic link (a store holds none)")
    group, ctc = _open_group(path)
    integ = ctc.get("integrity")
    for name in (_HU_ARRAY, _label_array_name(path)):
        if name is None:
            continue
        try:
            arr = group[name]
        except KeyError:
            continue
        n_vox = math.prod(int(v) for v in arr.shape)
        if max_voxels is not None and n_vox > max_voxels:
            raise ValueError(
                f"{path}: array {name} declares {' x '.join(str(v) for v in arr.shape)} = {n_vox:.3g} voxels, "
                f"more than the cap of {max_voxels:.3g} (ctc_cad.max-voxels)"
            )
        n_chunks = math.prod(math.ceil(int(s) / int(c)) for s, c in zip(arr.shape, arr.chunks, strict=True))
        if n_chunks > _MAX_CHUNKS:
            raise ValueError(
                f"{path}: array {name} has a grid of {n_chunks:.3g} chunks (at most {_MAX_CHUNKS:.0e})"
            )
    arrays = [] if integ is None else sorted(integ["chunks"].items())
    # what the listing alone shows first: no chunk is read before the set is right
    for name, manifest in arrays:
        files = _chunk_files(path / name)
        missing = sorted(set(manifest) - set(files))
        if missing:
            raise ValueError(
                f"{path}: chunk {name}/{missing[0]} is missing ({len(missing)} of {len(manifest)} chunks)"
            )
        extra = sorted(set(files) - set(manifest))
        if extra:
            raise ValueError(f"{path}: unexpected file {name}/{extra[0]} (not written with the store)")
    wanted = {f"{name}/{key}" for name, manifest in arrays for key in manifest}
    digest, hashes = _hash_store(path, wanted, fingerprint=fingerprint)
    n = 0
    for name, manifest in arrays:
        for key in sorted(manifest):
            if hashes.get(f"{name}/{key}") != manifest[key]:
                raise ValueError(f"{path}: chunk {name}/{key} is damaged (checksum mismatch)")
            n += 1
    report: dict[str, Any] = {"verified": integ is not None, "chunks": n}
    if fingerprint:
        report["fingerprint"] = digest
    return report


def store_fingerprint(store) -> str:
    """Content hash of a dataset store: every file's relative path and its bytes, or, for a
    chunk file of the store's integrity manifest, the BLAKE2b-64 of its bytes (the hash
    :func:`verify_store` takes anyway, so a cohort's planning hashes each chunk once). Either
    way it is a hash of what the files hold, never of what the manifest says they should: any
    change to the voxels or the metadata changes the fingerprint."""
    root = location(store)
    digest = _hash_store(root, _manifest_files(root), fingerprint=True)[0]
    assert digest is not None  # (asked for)
    return digest


def _manifest_files(root) -> set[str]:
    # the chunk files the integrity record lists (relative paths); none for an older store
    try:
        integ = _read_metadata(root / "zarr.json")["attributes"]["ctc_cad"]["integrity"]
        return {f"{name}/{key}" for name, manifest in integ["chunks"].items() for key in manifest}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return set()


def _hash_store(root, wanted: set, *, fingerprint: bool) -> tuple[str | None, dict[str, str]]:
    """One read of a store's files: the :func:`store_fingerprint` (every file, in path order;
    None unless ``fingerprint``) and the :func:`_chunk_hash` of each file in ``wanted``
    (relative paths; only those are read when no fingerprint is asked for)."""
    if fingerprint:
        paths = sorted(p for p in root.rglob("*") if p.is_file())
    else:
        paths = [root / key for key in sorted(wanted)]
    whole = hashlib.blake2b(digest_size=16)
    hashes = {}
    for path in paths:
        rel = relpath(path, root)
        if rel in wanted:  # a listed chunk enters the fingerprint by its own hash
            hashes[rel] = _chunk_hash(path)
            if fingerprint:
                whole.update(rel.encode() + b"\0h" + hashes[rel].encode())
            continue
        whole.update(rel.encode() + b"\0b")
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                whole.update(block)
    return (whole.hexdigest() if fingerprint else None), hashes


def _chunks_in_box(manifest: Mapping, chunk_shape, lo, hi) -> list[str]:
    """Manifest keys of the chunks overlapping the index box [lo, hi)."""
    first = [int(a) // int(c) for a, c in zip(lo, chunk_shape, strict=True)]
    last = [(max(int(b), 1) - 1) // int(c) for b, c in zip(hi, chunk_shape, strict=True)]
    keys = []
    for key in manifest:
        idx = [int(v) for v in key.split("/")[1:]]
        if len(idx) == len(first) and all(f <= i <= la for i, f, la in zip(idx, first, last, strict=True)):
            keys.append(key)
    return sorted(keys)


# ---------------------------------------------------------------- reading


def _open_group(path):
    """Open a committed store read-only, or raise a one-line error."""
    import zarr

    path = location(path)  # a local path or an fsspec URL (storage/location.py)
    if not path.exists():
        raise FileNotFoundError(f"volume store {path} does not exist")
    if is_temporary_name(path):
        raise ValueError(f"{path} is an unfinished temporary store, not a dataset")
    if not path.is_dir() or not (path / "zarr.json").is_file():
        raise ValueError(f"{path} is not a zarr v3 volume store (no zarr.json)")
    metas = (_HU_ARRAY, _LABELS_ARRAY, f"{_LABELS_ARRAY}/{_LABEL_IMAGE}", _LABELS_PATH)
    for meta in [path / "zarr.json"] + [path / m / "zarr.json" for m in metas]:
        if meta.is_file() and meta.stat().st_size > _MAX_METADATA_BYTES:
            raise ValueError(f"{meta} is larger than {_MAX_METADATA_BYTES >> 20} MiB; not a ctc-cad store")
    try:
        group = zarr.open_group(store=zarr_store(path), mode="r", zarr_format=3)
    except Exception as exc:  # zarr raises several types for a broken store
        raise ValueError(f"{path} is not a readable zarr v3 group: {type(exc).__name__}") from None
    attrs = group.attrs.asdict()
    ctc = attrs.get("ctc_cad")
    if not isinstance(ctc, Mapping):
        raise ValueError(f"{path} is not a ctc-cad volume store (no 'ctc_cad' attributes)")
    if ctc.get("complete") is not True:
        raise ValueError(f"{path} is incomplete (its writer never finished)")
    validate_ome(attrs, ndim=3)
    axes = attrs["ome"]["multiscales"][0]["axes"]
    if [(a["name"], a.get("unit")) for a in axes] != [(a, "millimeter") for a in _AXES]:
        raise ValueError(f"{path}: expected axes z, y, x in millimeter")
    try:
        arr = group[_HU_ARRAY]
    except KeyError:
        raise ValueError(f"{path} has no HU array '{_HU_ARRAY}'") from None
    if arr.ndim != 3 or arr.dtype != np.int16:
        raise ValueError(f"{path}: HU array must be 3-D int16, got {arr.ndim}-D {arr.dtype}")
    _check_integrity_record(path, ctc)
    return group, ctc


def _as_dataarray(arr, ctc: Mapping, name: str, chunks):
    import dask.array as da
    import xarray as xr

    spacing = tuple(float(v) for v in ctc["spacing"])
    origin = tuple(float(v) for v in ctc["origin"])
    data = da.from_zarr(arr, chunks=chunks if chunks is not None else arr.chunks)
    coords = {
        ax: xr.Variable(ax, origin[i] + np.arange(arr.shape[i]) * spacing[i], attrs={"units": "mm"})
        for i, ax in enumerate(_AXES)
    }
    attrs = {k: v for k, v in ctc.items() if k not in ("spacing", "origin")}
    attrs["spacing"] = spacing
    attrs["origin"] = origin
    attrs.setdefault("ground_truth", None)
    return xr.DataArray(data, dims=_AXES, coords=coords, name=name, attrs=attrs)


def open_volume(path, *, chunks=None):
    """Open a store's CT as a lazy xarray.DataArray.

    Parameters
    ----------
    path : str or path-like
        A committed volume store.
    chunks : (3,) int, optional, keyword-only
        Dask chunks; default the stored zarr chunks.

    Returns
    -------
    hu : xarray.DataArray, (z, y, x) int16, dask-backed
        Coordinates ``z``, ``y``, ``x`` in mm (``origin + index * spacing``);
        ``attrs`` holds ``spacing`` and ``origin`` (tuples, mm),
        ``dataset_id``, ``patient_id``, ``position``, ``source_format``,
        ``ingest_version``, ``ground_truth`` and any extra keys.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        ``path`` is not a store, a temporary or incomplete store, or its
        metadata is invalid.
    """
    group, ctc = _open_group(path)
    hu = _as_dataarray(group[_HU_ARRAY], ctc, "hu", chunks)
    hu.attrs["units"] = "HU"
    return hu


def open_labels(path, *, chunks=None):
    """Open a store's uint8 structure labels, or None if it has none.

    Parameters
    ----------
    path : str or path-like
        A committed volume store.
    chunks : (3,) int, optional, keyword-only
        Dask chunks; default the stored zarr chunks.

    Returns
    -------
    labels : xarray.DataArray, (z, y, x) uint8, dask-backed, or None
        Same coordinates and attrs as :func:`open_volume`.
    """
    group, ctc = _open_group(path)
    arr = _labels_level0(group)
    if arr is None:
        return None
    return _as_dataarray(arr, ctc, "labels", chunks)


def read_attrs(path) -> dict:
    """The dataset attributes (``attributes["ctc_cad"]``) of a committed store.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    attrs : dict
        JSON values: ``spacing`` and ``origin`` are lists of 3 floats; plus
        ``shape`` (list of 3 ints) of the HU array.
    """
    return RegionReader(path).attrs


def read_region(path, lo=None, hi=None, *, labels=False):
    """A box of a store's HU (or labels) as a numpy array, read with zarr directly.

    Parameters
    ----------
    path : str or path-like
        A committed volume store.
    lo, hi : (3,) int, optional
        Index box [lo, hi) in (z, y, x); default the whole volume.
    labels : bool, keyword-only
        Read the uint8 labels instead of the HU (None if the store has none).

    Notes
    -----
    Tasks running on a Dask worker use this rather than ``open_volume(...).values``: a dask
    compute inside a task would be scheduled on the same, busy cluster and wait for it. A task
    that reads several boxes opens the store once with :class:`RegionReader`.
    """
    return RegionReader(path).read(lo, hi, labels=labels)


class RegionReader:
    """A committed store opened once (its metadata and integrity record checked), for a task
    that reads several boxes of it: :meth:`read` is :func:`read_region` without checking the
    metadata again (a few milliseconds per box), and ``attrs`` is :func:`read_attrs`.

    The chunks each box needs are still checked for presence, and damaged ones named, on
    every read.
    """

    def __init__(self, path):
        self.path = location(path)
        self._group, self._ctc = _open_group(self.path)
        self._arrays: dict = {}
        self.attrs = dict(self._ctc)
        self.attrs["shape"] = list(self._array(_HU_ARRAY).shape)

    @classmethod
    def of(cls, store) -> RegionReader:
        """``store`` itself if it is already a reader (one call running several tasks' steps),
        else the store at that path opened."""
        return store if isinstance(store, cls) else cls(store)

    def _array(self, name):
        if name not in self._arrays:
            self._arrays[name] = self._group[name]
        return self._arrays[name]

    def read(self, lo=None, hi=None, *, labels=False):
        """The box [lo, hi) of the HU (or labels; None if the store has none), as read_region."""
        path, ctc = self.path, self._ctc
        name = _label_array_name(path) if labels else _HU_ARRAY
        if name is None:
            return None
        arr = self._array(name)
        lo = [0, 0, 0] if lo is None else [int(v) for v in lo]
        hi = list(arr.shape) if hi is None else [int(v) for v in hi]
        integ = ctc.get("integrity")
        keys: list[str] = []
        if integ is not None:
            # zarr reads an absent chunk as the fill value: check the ones this box needs exist
            manifest = integ["chunks"][name]
            keys = _chunks_in_box(manifest, arr.chunks, lo, hi)
            for key in keys:
                if not (path / name / key).is_file():
                    raise ValueError(f"{path}: chunk {name}/{key} is missing")
        try:
            return arr[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        except Exception as exc:
            # zarr's checksum error does not say which chunk: find it
            if integ is not None:
                for key in keys:
                    if _chunk_hash(path / name / key) != manifest[key]:
                        raise ValueError(
                            f"{path}: chunk {name}/{key} is damaged (checksum mismatch)"
                        ) from None
            if "checksum" in str(exc).lower():
                raise ValueError(f"{path}: a chunk of array {name} is damaged ({str(exc)[:80]})") from None
            raise


# ---------------------------------------------------------------- labels group and pyramid


def _label_array_name(path: Path | RemotePath) -> str | None:
    """Path of the labels' level-0 array in a store: ``labels/structures/0``, or ``labels`` in
    stores written before the labels group (a bare array there); None if the store has none."""
    meta = path / _LABELS_ARRAY / "zarr.json"
    if not meta.is_file():
        return None
    if _read_metadata(meta).get("node_type") == "array":
        return _LABELS_ARRAY
    return _LABELS_PATH if (path / _LABELS_PATH / "zarr.json").is_file() else None


def _labels_level0(group):
    """Level 0 of the structure labels: ``labels/structures/0`` (OME-Zarr labels group), or
    the bare ``labels`` array of stores written before the labels group; None if absent."""
    import zarr

    try:
        node = group[_LABELS_ARRAY]
    except KeyError:
        return None
    if isinstance(node, zarr.Array):
        return node  # an old store
    try:
        return group[_LABELS_PATH]
    except KeyError:
        return None


def _check_label_names(names) -> dict[str, int] | None:
    if names is None:
        return None
    if not isinstance(names, Mapping):
        raise ValueError("label_names must map structure names to label values")
    out = {}
    for k, v in names.items():
        if (
            not isinstance(k, str)
            or isinstance(v, bool)
            or not isinstance(v, (int, np.integer))
            or not 0 <= v <= 255
        ):
            raise ValueError(f"label_names: {k!r} -> {v!r} is not a name and a uint8 value")
        out[k] = int(v)
    return out


def _create_labels_groups(group, name: str, label_names: Mapping[str, int] | None, spacing, origin) -> None:
    """The OME-Zarr 0.5 labels group and its one label image (metadata for level 0; the
    pyramid's levels are added by :func:`_write_pyramids`)."""
    labels = group.create_group(_LABELS_ARRAY)
    labels.attrs["ome"] = {"version": "0.5", "labels": [_LABEL_IMAGE]}
    image = labels.create_group(_LABEL_IMAGE)
    image_label: dict[str, Any] = {"source": {"image": "../../"}}
    if label_names:
        image_label["properties"] = [
            {"label-value": v, "name": k} for k, v in sorted(label_names.items(), key=lambda kv: kv[1])
        ]
    ome = ome_metadata(f"{name} {_LABEL_IMAGE}", spacing, origin)
    ome["image-label"] = image_label
    image.attrs["ome"] = ome


def pyramid_factors(shape, spacing, *, target: int | None = None) -> list[tuple[int, int, int]]:
    """Downsampling factor of each pyramid level relative to level 0, (z, y, x).

    Parameters
    ----------
    shape : (3,) int
        Level-0 shape (nz, ny, nx).
    spacing : (3,) float
        Level-0 spacing (dz, dy, dx), mm.
    target : int, optional, keyword-only
        Stop once y and x are at most this many voxels (default 256).

    Returns
    -------
    factors : list of (fz, fy, fx)
        ``[(1, 1, 1), ...]``; each further level halves y and x, and z too while twice its
        spacing stays within the new in-plane spacing (so thick slices are never thinned
        further, thin ones are kept near isotropic). A volume already within ``target`` has
        level 0 only.

    Examples
    --------
    >>> pyramid_factors((437, 512, 512), (1.5, 0.7, 0.7))
    [(1, 1, 1), (1, 2, 2)]
    >>> pyramid_factors((600, 1024, 1024), (0.6, 0.7, 0.7))
    [(1, 1, 1), (2, 2, 2), (4, 4, 4)]
    """
    target = _PYRAMID_TARGET if target is None else int(target)
    shp = np.asarray(_check_shape(shape), dtype=np.int64)
    sp = np.asarray(_check_vector("spacing", spacing, positive=True))
    f = np.ones(3, dtype=np.int64)
    out = [(1, 1, 1)]
    while max(-(-shp[1] // f[1]), -(-shp[2] // f[2])) > target:
        f[1:] *= 2
        if -(-shp[0] // f[0]) > 1 and 2 * f[0] * sp[0] <= f[1:].min() * sp[1:].min() + 1e-9:
            f[0] *= 2
        out.append((int(f[0]), int(f[1]), int(f[2])))
    return out


def _downsample(block: np.ndarray, step: tuple[int, int, int], *, mean: bool) -> np.ndarray:
    """One pyramid step of a (z, y, x) block: the mean of each step-sized cell (odd edges
    repeat the last voxel), or its first voxel (labels: values are never mixed)."""
    if not mean:
        return block[:: step[0], :: step[1], :: step[2]]
    pad = [(0, (-n) % s) for n, s in zip(block.shape, step, strict=True)]
    b = np.pad(block, pad, mode="edge") if any(p[1] for p in pad) else block
    nz, ny, nx = (n // s for n, s in zip(b.shape, step, strict=True))
    # integer sums are exact (at most 8 int16 values) and faster than a float mean
    total = b.reshape(nz, step[0], ny, step[1], nx, step[2]).sum(axis=(1, 3, 5), dtype=np.int32)
    return np.rint(total / float(np.prod(step))).astype(block.dtype)


def _write_levels(parent, level0, factors, *, mean: bool) -> None:
    """Arrays "1", "2", ... of ``parent`` from ``level0``, each from the one before, slab by slab."""
    prev, prev_f = level0, factors[0]
    for i, f in enumerate(factors[1:], start=1):
        step = tuple(a // b for a, b in zip(f, prev_f, strict=True))
        shape = tuple(-(-n // s) for n, s in zip(prev.shape, step, strict=True))
        arr = parent.create_array(
            str(i),
            shape=shape,
            dtype=prev.dtype,
            chunks=default_chunks(shape, itemsize=prev.dtype.itemsize),
            filters=prev.filters,
            serializer=prev.serializer,
            compressors=prev.compressors,
            fill_value=prev.fill_value,
            dimension_names=_AXES,
        )
        slab = arr.chunks[0]
        for z0 in range(0, shape[0], slab):
            z1 = min(shape[0], z0 + slab)
            arr[z0:z1] = _downsample(prev[z0 * step[0] : z1 * step[0]], step, mean=mean)
        prev, prev_f = arr, f


def _level_datasets(factors, spacing, origin, *, centred: bool) -> list[dict]:
    """``datasets`` entries: level i's voxel j is at origin + (j * f + (f - 1) / 2) * spacing
    (a cell mean, ``centred``) or origin + j * f * spacing (a cell's first voxel)."""
    out = []
    for i, f in enumerate(factors):
        scale = [s * k for s, k in zip(spacing, f, strict=True)]
        shift = [
            o + ((k - 1) / 2 * s if centred else 0.0) for o, s, k in zip(origin, spacing, f, strict=True)
        ]
        out.append(
            {
                "path": str(i),
                "coordinateTransformations": [
                    {"type": "scale", "scale": scale},
                    {"type": "translation", "translation": shift},
                ],
            }
        )
    return out


def _write_pyramids(group, name: str, spacing, origin, with_labels: bool) -> None:
    """The pyramid levels of the CT (cell means) and of the labels (cell's first voxel), and
    their multiscales metadata; level 0 is left as written."""
    hu = group[_HU_ARRAY]
    factors = pyramid_factors(hu.shape, spacing)
    if len(factors) > 1:
        _write_levels(group, hu, factors, mean=True)
    ome = dict(group.attrs["ome"])
    ms = dict(ome["multiscales"][0])
    ms["datasets"] = _level_datasets(factors, spacing, origin, centred=True)
    if len(factors) > 1:
        ms["type"] = "local mean"
    ome["multiscales"] = [ms]
    group.attrs["ome"] = ome
    if with_labels:
        image = group[f"{_LABELS_ARRAY}/{_LABEL_IMAGE}"]
        if len(factors) > 1:
            _write_levels(image, image["0"], factors, mean=False)
        ome = dict(image.attrs["ome"])
        ms = dict(ome["multiscales"][0])
        ms["datasets"] = _level_datasets(factors, spacing, origin, centred=False)
        if len(factors) > 1:
            ms["type"] = "nearest"
        ms["name"] = f"{name} {_LABEL_IMAGE}"
        ome["multiscales"] = [ms]
        image.attrs["ome"] = ome
