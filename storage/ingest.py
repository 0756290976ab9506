"""Readers for CT input: a DICOM series folder, NIfTI, or a .npy array.

Every reader checks the declared image size against the bytes present and a
size cap (:func:`max_input_bytes`) before allocating anything, then hands back a
*source* (:class:`DicomSeries`, :class:`ArrayVolume`) with ``shape``,
``spacing``, ``origin``, ``info`` (attributes for the store) and
``read_slab(z0, z1)`` giving int16 HU in (z, y, x) order. Bad input is refused
with a one-line ``ValueError`` (or ``FileNotFoundError``). Identifying DICOM
fields are never returned: only a keyed hash of PatientID (:func:`pseudonym`),
never PatientName, dates, institutions or other ids (docs/ingest.md,
"De-identification").

Axis conventions
----------------
DICOM
    ``x`` runs along the row direction cosine (ImageOrientationPatient[0:3],
    i.e. along a pixel row, the column index), ``y`` along the column
    direction cosine (IOP[3:6], the row index), ``z`` along their cross
    product (the slice normal); slices are sorted by ImagePositionPatient
    projected on that normal, ascending. Positions are in the DICOM patient
    frame (LPS) projected on those three axes, so for the usual axial
    IOP = (1,0,0, 0,1,0): x = patient left, y = posterior, z = superior, and
    ``origin = (IPP_z, IPP_y, IPP_x)`` of the first (lowest) slice.
    Spacing: dy, dx = PixelSpacing[0], PixelSpacing[1]; dz from the positions.
NIfTI
    The voxel axes are reoriented as ``nibabel.as_closest_canonical`` does,
    so (i, j, k) point to RAS+ (right, anterior, superior); the array is
    transposed (i, j, k) -> (k, j, i) = (z, y, x). Spacing = the affine's
    column lengths (k, j, i); origin = world (RAS) position of voxel
    (0, 0, 0) projected on the voxel axes. Note the frame: NIfTI y, x
    increase toward anterior and right, DICOM's toward posterior and left.
    Both are right-handed, so curvature signs agree.
.npy
    Taken as already (z, y, x); spacing must be given; origin (0, 0, 0).

Patient frame
-------------
``info["axes_patient"]`` (rows: unit vectors of z, y, x in the frame named by
``info["patient_frame"]``) and ``info["lps_affine"]``: a 4 x 4 row-major list
mapping the homogeneous voxel index (k, j, i, 1) of the store's (z, y, x)
array to DICOM patient coordinates (x, y, z, 1) in mm, LPS, for DICOM and
NIfTI alike (NIfTI's RAS is turned into LPS by negating x and y). See
:func:`index_to_lps` and :func:`zyx_mm_to_lps`.
"""

from __future__ import annotations

import gzip
import hashlib
import hmac
import json
import logging
import math
import os
import re
import secrets
import uuid
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import is_temporary_name
from .paths import check_dataset_id
from .volume import _check_vector, to_int16_hu

__all__ = [
    "INGEST_VERSION",
    "KEY_ENV",
    "KEY_FILE_ENV",
    "MAX_GIB_ENV",
    "DEFAULT_MAX_GIB",
    "CTC_GUIDANCE",
    "pseudonym",
    "pseudonym_key_path",
    "site_key",
    "remap_uid",
    "validate_dataset_id",
    "max_input_bytes",
    "is_ctc_cad_store",
    "detect_format",
    "DicomSeries",
    "ArrayVolume",
    "scan_dicom_series",
    "open_nifti",
    "open_npy",
    "index_to_lps",
    "zyx_mm_to_lps",
    "acquisition_warnings",
]

log = logging.getLogger(__name__)

# "2": keyed pseudonyms (per-site key), patient-frame and acquisition attributes
INGEST_VERSION = "2"
KEY_ENV = "CTC_CAD_PSEUDONYM_KEY"
KEY_FILE_ENV = "CTC_CAD_PSEUDONYM_KEY_FILE"
_LEGACY_SALT_ENV = "CTC_CAD_ID_SALT"  # the name used before per-site keys; still honoured
MAX_GIB_ENV = "CTC_CAD_MAX_GIB"
# 2 GiB of decompressed pixels: 4x the largest usual CTC series (512 x 512 x 1000 int16)
DEFAULT_MAX_GIB = 2.0
_POSITION_MAP = {"HFS": "supine", "FFS": "supine", "HFP": "prone", "FFP": "prone"}
_GEOMETRY = ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns")
_UID_RE = re.compile(r"[0-9]+(\.[0-9]+)*")
_UNDEFINED_LENGTH = 0xFFFFFFFF
# acquisition guidance for CT colonography (docs/ingest.md, "Acquisition record and checks")
CTC_GUIDANCE = {"slice_thickness_mm": 2.5, "pixel_size_mm": 1.0, "coverage_mm": 250.0}


# ---------------------------------------------------------------- ids, keys, caps


def validate_dataset_id(value: Any, *, what: str = "dataset id") -> str:
    """Return ``value`` if it is a safe dataset id, else raise a one-line ValueError.

    A dataset id names a folder under ``--out``: 1-128 characters of letters,
    digits, ``.``, ``_``, ``-``, starting with a letter or digit. That rules out
    ``.``, ``..``, path separators, newlines, hidden names and so our temporary
    names (:func:`ctc_cad.storage.atomic.is_temporary_name`).

    Parameters
    ----------
    value : str
    what : str, keyword-only
        Name used in the message (``"dataset id"``, ``"patient id"``).
    """
    # one rule for ids wherever they come from (storage/paths.py); temporary names are excluded
    # there too, and again here in case that pattern is ever widened
    check_dataset_id(value, what=what)
    if is_temporary_name(value):
        raise ValueError(f"{what} {value!r} looks like a ctc-cad temporary name")
    return value


def pseudonym_key_path() -> Path:
    """Where the site's pseudonym key file lives.

    ``$CTC_CAD_PSEUDONYM_KEY_FILE`` if set, else
    ``$XDG_CONFIG_HOME/ctc-cad/pseudonym.key`` (``~/.config`` when
    ``XDG_CONFIG_HOME`` is unset).
    """
    explicit = os.environ.get(KEY_FILE_ENV, "").strip()
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CONFIG_HOME", "").strip() or str(Path.home() / ".config")
    return Path(base) / "ctc-cad" / "pseudonym.key"


def _read_key(path: Path) -> str:
    key = path.read_text(encoding="ascii", errors="replace").strip()
    if len(key) < 16:
        raise ValueError(f"pseudonym key file {path} is empty or shorter than 16 characters")
    if os.name == "posix" and path.stat().st_mode & 0o077:
        log.warning("pseudonym key file %s is readable by other users; chmod 600 it", path)
    return key


def site_key() -> str:
    """The site's secret pseudonym key.

    ``$CTC_CAD_PSEUDONYM_KEY`` (or the older ``$CTC_CAD_ID_SALT``) if set,
    else the key file at :func:`pseudonym_key_path`, created at first use with
    256 random bits and mode 0600. The key is never written to any output.
    """
    for env in (KEY_ENV, _LEGACY_SALT_ENV):
        value = os.environ.get(env, "").strip()
        if value:
            return value
    path = pseudonym_key_path()
    if path.exists():
        return _read_key(path)
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            fh.write(secrets.token_hex(32) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        try:
            # a hard link never replaces a key that a concurrent first use made
            os.link(tmp, path)
            log.warning("created a new pseudonym key at %s; keep it to reproduce patient ids", path)
        except FileExistsError:
            pass
    finally:
        tmp.unlink(missing_ok=True)
    return _read_key(path)


def pseudonym(value: str, *, key: str | None = None) -> str:
    """Keyed hash (HMAC-SHA256) of ``value``, first 16 hex characters.

    Parameters
    ----------
    value : str
        Identifier to hide (e.g. DICOM PatientID).
    key : str, optional, keyword-only
        Default :func:`site_key`.
    """
    if key is None:
        key = site_key()
    return hmac.new(key.encode(), value.encode(), hashlib.sha256).hexdigest()[:16]


def remap_uid(uid: str, *, key: str | None = None) -> str:
    """A replacement DICOM UID for ``uid``: the same ``uid`` and key always give the same one.

    ``2.25.`` followed by 128 bits of HMAC-SHA256(key, uid) as a decimal
    integer (the UUID-derived root of PS3.5 B.2, as ``pydicom.uid.generate_uid``
    makes it), so at most 44 characters.
    """
    if key is None:
        key = site_key()
    digest = hmac.new(key.encode(), f"uid\x00{uid}".encode(), hashlib.sha256).digest()
    return f"2.25.{int.from_bytes(digest[:16], 'big')}"


def max_input_bytes(max_gib: float | None = None) -> int:
    """The cap on decompressed pixel bytes, from ``max_gib``, ``$CTC_CAD_MAX_GIB`` or the default.

    Raises
    ------
    ValueError
        The value is not a positive finite number.
    """
    source: str = "max_gib"
    value: Any = max_gib
    if value is None:
        env = os.environ.get(MAX_GIB_ENV, "").strip()
        source, value = (MAX_GIB_ENV, env) if env else ("default", DEFAULT_MAX_GIB)
    try:
        gib = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{source} must be a number of GiB, got {value!r}") from None
    if not (math.isfinite(gib) and gib > 0):
        raise ValueError(f"{source} must be a positive number of GiB, got {value!r}")
    return int(gib * 2**30)


def _gib(n: float) -> str:
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} bytes"


def _check_cap(what: str, n_bytes: int, max_bytes: int) -> None:
    if n_bytes > max_bytes:
        raise ValueError(
            f"{what} declares {_gib(n_bytes)} of pixel data, above the {_gib(max_bytes)} cap "
            f"(raise it with --max-gib or {MAX_GIB_ENV})"
        )


def is_ctc_cad_store(path: str | os.PathLike) -> bool:
    """True if ``path`` is a directory holding a zarr group with our ``ctc_cad`` attributes.

    Used before ``ingest --overwrite`` replaces anything: only a store that
    ctc-cad wrote may be replaced, never a DICOM folder or any other folder.
    """
    path = Path(path)
    meta = path / "zarr.json"
    if path.is_symlink() or not path.is_dir() or not meta.is_file() or meta.stat().st_size > 2**26:
        return False
    try:
        attrs = json.loads(meta.read_text(encoding="utf-8")).get("attributes", {})
    except (OSError, ValueError, AttributeError):
        return False
    return (
        isinstance(attrs, dict)
        and isinstance(attrs.get("ctc_cad"), dict)
        and "dataset_id" in attrs["ctc_cad"]
    )


def detect_format(path: str | os.PathLike) -> str:
    """``"dicom"`` (a folder), ``"nifti"`` (.nii, .nii.gz) or ``"npy"``.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        Anything else.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"input {path} does not exist")
    if path.is_dir():
        return "dicom"
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        return "nifti"
    if name.endswith(".npy"):
        return "npy"
    raise ValueError(f"unsupported input {path.name}: expected a DICOM folder, .nii, .nii.gz or .npy")


# ---------------------------------------------------------------- patient frame


def _lps_affine(axes_lps: np.ndarray, spacing, origin) -> list:
    """4 x 4 (k, j, i, 1) -> LPS (x, y, z, 1); ``axes_lps`` rows: unit z, y, x axes in LPS."""
    r = np.asarray(axes_lps, dtype=float).T  # columns: z, y, x axes
    aff = np.eye(4)
    aff[:3, :3] = r * np.asarray(spacing, dtype=float)
    aff[:3, 3] = r @ np.asarray(origin, dtype=float)
    return aff.tolist()


def index_to_lps(attrs: Mapping, index) -> np.ndarray:
    """LPS mm of voxel indices (k, j, i) of a store, through its ``lps_affine``.

    Parameters
    ----------
    attrs : mapping
        A store's attributes (``read_attrs``, ``open_volume(...).attrs``).
    index : (N, 3) or (3,) array_like
        Voxel indices in (z, y, x) order; fractional indices allowed.

    Returns
    -------
    lps : (N, 3) or (3,) ndarray of float64
        (x, y, z) in the DICOM patient frame.
    """
    aff = attrs.get("lps_affine")
    if aff is None:
        raise ValueError("the store has no lps_affine (ingested from .npy, or synthetic)")
    aff = np.asarray(aff, dtype=float)
    if aff.shape != (4, 4) or not np.isfinite(aff).all():
        raise ValueError("lps_affine must be a finite 4 x 4 matrix")
    idx = np.asarray(index, dtype=float)
    if idx.shape[-1:] != (3,):
        raise ValueError(f"index must have shape (N, 3) or (3,), got {idx.shape}")
    return idx @ aff[:3, :3].T + aff[:3, 3]


def zyx_mm_to_lps(attrs: Mapping, points) -> np.ndarray:
    """LPS mm of points given in a store's internal (z, y, x) mm frame (mesh vertices, candidates).

    The internal position of voxel ``idx`` is ``origin + idx * spacing``; this inverts that and
    applies :func:`index_to_lps`.

    Parameters
    ----------
    attrs : mapping
        With ``spacing``, ``origin`` and ``lps_affine``.
    points : (N, 3) or (3,) array_like
        (z, y, x) mm.

    Returns
    -------
    lps : (N, 3) or (3,) ndarray of float64
    """
    spacing = np.asarray(attrs["spacing"], dtype=float)
    origin = np.asarray(attrs["origin"], dtype=float)
    return index_to_lps(attrs, (np.asarray(points, dtype=float) - origin) / spacing)


# ---------------------------------------------------------------- DICOM


@dataclass
class DicomSeries:
    """A validated, sorted DICOM CT series (headers only; pixels read on demand).

    Attributes
    ----------
    files : list of Path
        One file per slice, sorted by position along the slice normal.
    shape : (3,) tuple of int
        (nz, ny, nx).
    spacing, origin : (3,) tuple of float
        mm, (z, y, x); see the module notes for the frame.
    position : str
        supine / prone / unknown from PatientPosition.
    patient_hash : str or None
        :func:`pseudonym` of PatientID, None if absent.
    series_hash : str
        :func:`pseudonym` of SeriesInstanceUID (of the SOP Instance UIDs when it is blank).
    info : dict
        Attributes for the store: ``patient_frame`` ("LPS"), ``axes_patient``,
        ``lps_affine``, ``frame_of_reference_uid``, ``study_instance_uid``,
        ``series_instance_uid``, ``sop_instance_uids`` (z order), ``acquisition``.
    notes : list of str
        What was skipped or dropped (non-DICOM files, malformed UIDs), for the log.
    """

    files: list
    shape: tuple
    spacing: tuple
    origin: tuple
    position: str
    patient_hash: str | None
    series_hash: str
    info: dict
    notes: list = field(default_factory=list)
    _rescale: list = field(default_factory=list, repr=False)

    @property
    def axes_patient(self) -> list:
        return self.info["axes_patient"]

    def read_slab(self, z0: int, z1: int) -> np.ndarray:
        """Slices ``z0 .. z1-1`` as int16 HU, shape ``(z1 - z0, ny, nx)``."""
        import pydicom

        ny, nx = self.shape[1:]
        out = np.empty((z1 - z0, ny, nx), dtype=np.int16)
        for k, f in enumerate(self.files[z0:z1]):
            try:
                with _quiet_pydicom():
                    # force: validated at scan time; bare data sets without preamble are allowed
                    ds = pydicom.dcmread(f, force=True)
                    _default_transfer_syntax(ds)
                    pix = ds.pixel_array
            except Exception as exc:  # truncated/corrupt pixel data raise many types
                raise ValueError(
                    f"unreadable or truncated pixel data in {f.name}: {type(exc).__name__}"
                ) from None
            if pix.ndim != 2:
                raise ValueError(f"{f.name}: pixel data is {pix.ndim}-D, expected a 2-D slice")
            if pix.shape != (ny, nx):
                raise ValueError(
                    f"{f.name}: pixel data shape {pix.shape} differs from Rows x Columns {(ny, nx)}"
                )
            slope, intercept = self._rescale[z0 + k]
            out[k] = to_int16_hu(pix.astype(np.float64) * slope + intercept, what=f"HU values of {f.name}")
        return out


def _series_files(folder: Path) -> list:
    # Hidden files (.DS_Store, editor swap files) and a DICOMDIR index are not slices.
    return sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.name.upper() != "DICOMDIR"
    )


def _has_dicom_magic(path: Path) -> bool:
    with open(path, "rb") as fh:
        fh.seek(128)
        return fh.read(4) == b"DICM"


def _read_without_preamble(path: Path):
    """A DICOM data set written without preamble and file meta (older scanners), else None."""
    import pydicom

    try:
        ds = pydicom.dcmread(path, force=True, defer_size=4096)
    except Exception:
        return None
    # forced parsing turns any file into some data set: accept only a recognisable CT slice
    return ds if all(k in ds for k in ("PixelData", "ImagePositionPatient", "Rows", "Columns")) else None


def _default_transfer_syntax(ds) -> None:
    """A bare data set (no file meta) is implicit VR little endian, the DICOM default."""
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian

    meta = getattr(ds, "file_meta", None)
    if meta is None or "TransferSyntaxUID" not in meta:
        if meta is None:
            ds.file_meta = meta = FileMetaDataset()
        enc = getattr(ds, "original_encoding", None)  # pydicom 3; is_implicit_VR before
        implicit = enc[0] if enc else getattr(ds, "is_implicit_VR", True)
        meta.TransferSyntaxUID = (
            ImplicitVRLittleEndian if implicit in (True, None) else ExplicitVRLittleEndian
        )


def _is_non_image_object(ds) -> bool:
    """A complete DICOM object that carries no image (report, dose summary, presentation state)."""
    try:
        sop = ds.get("SOPClassUID") or getattr(ds.get("file_meta", None), "MediaStorageSOPClassUID", None)
    except Exception:  # a damaged element: treat the file as a damaged image, not as a report
        return False
    name = getattr(sop, "name", "") or ""
    # an unknown or image SOP class without pixels, or image attributes without them: cut short
    known = bool(name) and name != str(sop)
    return known and "Image Storage" not in name and "Rows" not in ds and "ImagePositionPatient" not in ds


@contextmanager
def _quiet_pydicom() -> Iterator[None]:
    """pydicom warns about invalid values by quoting them; a quoted value may be a name."""
    from pydicom import config

    mode = config.settings.reading_validation_mode
    config.settings.reading_validation_mode = config.IGNORE
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        config.settings.reading_validation_mode = mode


def _read_headers(folder: Path) -> tuple[list, list, list, int]:
    """(files, headers, notes, n_skipped): DICOM image headers; other files skipped with a note."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    files = _series_files(folder)
    if not files:
        raise ValueError(f"empty DICOM folder {folder}: no files")
    kept, headers, skipped = [], [], []
    for f in files:
        try:
            # defer_size: parse past the pixel data without loading it, so a file cut
            # short before its pixels shows up here as a missing PixelData element
            ds = pydicom.dcmread(f, defer_size=4096)
        except InvalidDicomError:
            if _has_dicom_magic(f):
                raise ValueError(f"unreadable or truncated DICOM file {f.name}: InvalidDicomError") from None
            ds = _read_without_preamble(f)
            if ds is None:
                skipped.append(f.name)  # a stray README, checksum list, viewer file ...
                continue
        except Exception as exc:
            raise ValueError(f"unreadable or truncated DICOM file {f.name}: {type(exc).__name__}") from None
        if "PixelData" not in ds:
            if not _is_non_image_object(ds):
                raise ValueError(f"{f.name} has no pixel data (truncated, or not an image)")
            skipped.append(f.name)
            continue
        kept.append(f)
        headers.append(ds)
    notes = []
    if skipped:
        listed = ", ".join(skipped[:5]) + (", ..." if len(skipped) > 5 else "")
        notes.append(f"skipped {len(skipped)} file(s) that are not DICOM images: {listed}")
    if not kept:
        raise ValueError(f"no DICOM image files in {folder.name} ({len(skipped)} other file(s))")
    return kept, headers, notes, len(skipped)


def _series_uid(ds, f: Path | None = None) -> str:
    if f is None:
        return str(ds.get("SeriesInstanceUID", "") or "").strip()
    return str(_get(ds, "SeriesInstanceUID", f, "") or "").strip()


def _optional(ds, key: str):
    """An element we can do without (UIDs, acquisition details): None when absent or damaged."""
    try:
        return ds.get(key)
    except Exception:
        return None


def _shown_uid(uid: str) -> str:
    # a malformed UID may be free text (even a name) or control characters: never echo it
    if not uid:
        return "<blank SeriesInstanceUID>"
    return uid if len(uid) <= 64 and _UID_RE.fullmatch(uid) else "<malformed SeriesInstanceUID>"


def _select_series(files: list, headers: list, folder: Path, series: str | None) -> tuple[list, list]:
    """The files of one series: the only one, or the one named by ``series``."""
    groups: dict[str, list[int]] = {}
    for n, (f, ds) in enumerate(zip(files, headers, strict=True)):
        groups.setdefault(_series_uid(ds, f), []).append(n)

    def listing() -> str:
        items = sorted(groups.items(), key=lambda kv: -len(kv[1]))
        text = "; ".join(f"{_shown_uid(uid)} ({len(ix)} files)" for uid, ix in items[:10])
        return text + ("; ..." if len(items) > 10 else "")

    if series is not None:
        series = series.strip()
        if series not in groups:
            raise ValueError(f"series {_shown_uid(series)} is not in {folder.name}; it holds {listing()}")
        pick = groups[series]
    elif len(groups) > 1:
        raise ValueError(f"{len(groups)} series in {folder.name}: {listing()}; choose one with --series UID")
    else:
        pick = next(iter(groups.values()))
    return [files[n] for n in pick], [headers[n] for n in pick]


def _codec_family(ts) -> str:
    name = getattr(ts, "name", str(ts))
    for key, family in (("2000", "JPEG 2000"), ("JPEG-LS", "JPEG-LS"), ("RLE", "RLE"), ("JPEG", "JPEG")):
        if key in name:
            return family
    return name


def _check_transfer_syntax(ts, fname: str) -> None:
    """Refuse compressed pixel data that no installed decoder can read, naming what to install."""
    if ts is None or not ts.is_compressed:
        return
    from pydicom.pixels import get_decoder

    try:
        decoder = get_decoder(ts)
    except NotImplementedError:
        raise ValueError(
            f"{fname}: transfer syntax {ts.name or ts} is not supported for pixel data"
        ) from None
    if not decoder.is_available:
        raise ValueError(
            f"{_codec_family(ts)} pixel data needs a decoder: pip install 'ctc-cad[dicom-codecs]'"
        )


def _get(ds, key: str, f: Path, default=None):
    """``ds.get(key)``; a damaged element (bad VR, bad length) becomes a one-line ValueError."""
    try:
        value = ds.get(key, default)
    except Exception as exc:  # pydicom converts lazily and raises many types on damage
        raise ValueError(f"{f.name}: malformed {key} element ({type(exc).__name__})") from None
    return default if value is None or value == "" else value


def _numbers(ds, key: str, f: Path, *, n: int = 1, default=None) -> np.ndarray:
    """``n`` finite numbers from a header element, or a ValueError naming file and element."""
    value = _get(ds, key, f, default)
    if value is None:
        raise ValueError(f"{f.name} lacks {key}")
    items = (
        list(value) if isinstance(value, (list, tuple)) or type(value).__name__ == "MultiValue" else [value]
    )
    try:
        out = np.array([float(v) for v in items], dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{f.name}: malformed {key}") from None
    if out.size != n:
        raise ValueError(f"{f.name}: {key} has {out.size} values, expected {n}")
    if not np.isfinite(out).all():
        raise ValueError(f"{f.name}: {key} is NaN or inf")
    return out


def _integer(ds, key: str, f: Path, *, default=None) -> int:
    value = float(_numbers(ds, key, f, default=default)[0])
    if value != int(value) or abs(value) > 2**31:
        raise ValueError(f"{f.name}: malformed {key}")
    return int(value)


def _parse_header(ds, f: Path) -> dict:
    """The numbers we use from one slice's header, each checked (order: the messages' priority)."""
    modality = str(_get(ds, "Modality", f, "") or "")
    if modality != "CT":
        raise ValueError(f"{f.name} has Modality {modality or 'missing'!r}, not CT")
    for key in _GEOMETRY:
        if _get(ds, key, f) is None:
            raise ValueError(f"{f.name} lacks {key}")
    frames = _integer(ds, "NumberOfFrames", f, default=1)
    samples = _integer(ds, "SamplesPerPixel", f, default=1)
    if frames != 1 or samples != 1:
        raise ValueError(
            f"{f.name}: non-2-D pixel data ({frames} frames, {samples} samples per pixel); "
            "expected one grey-level slice per file"
        )
    slope = float(_numbers(ds, "RescaleSlope", f, default=1)[0]) or 1.0
    return {
        "rows": _integer(ds, "Rows", f),
        "cols": _integer(ds, "Columns", f),
        "bits": _integer(ds, "BitsAllocated", f, default=16),
        "iop": _numbers(ds, "ImageOrientationPatient", f, n=6),
        "ps": _numbers(ds, "PixelSpacing", f, n=2),
        "ipp": _numbers(ds, "ImagePositionPatient", f, n=3),
        "rescale": (slope, float(_numbers(ds, "RescaleIntercept", f, default=0)[0])),
    }


def _check_pixel_bytes(ds, h: dict, f: Path, ts) -> int:
    """Declared bytes of one slice; refuse if the file holds fewer (before any allocation)."""
    rows, cols, bits = h["rows"], h["cols"], h["bits"]
    if rows < 1 or cols < 1 or bits not in (8, 16, 32):
        raise ValueError(
            f"{f.name}: Rows x Columns {rows} x {cols} at {bits} bits allocated is not a CT slice"
        )
    expected = rows * cols * bits // 8
    if ts is not None and ts.is_encapsulated:
        return expected  # compressed: only the cap bounds it; the decoder checks the stream
    elem = ds.get_item("PixelData")
    length = getattr(elem, "length", None)
    if length is None:  # already read (small file): the value is in memory
        length = len(ds.PixelData)
    if length == _UNDEFINED_LENGTH:
        raise ValueError(f"{f.name}: native pixel data with undefined length")
    if length < expected:
        raise ValueError(
            f"{f.name}: Rows x Columns {rows} x {cols} at {bits} bits need {_gib(expected)} of pixel "
            f"data, the file holds {_gib(length)}"
        )
    tell = getattr(elem, "value_tell", None)
    if tell is not None and not (ts is not None and ts.is_deflated):
        present = f.stat().st_size - int(tell)
        if present < length:
            raise ValueError(f"truncated pixel data in {f.name}: {max(present, 0)} of {length} bytes present")
    return expected


def _clean_uid(value, notes: list, what: str, *, key: str | None) -> str | None:
    """A UID worth keeping (UI VR: digits and dots, <= 64 characters), optionally remapped."""
    text = str(value or "").strip()
    if not text:
        return None
    if len(text) > 64 or not _UID_RE.fullmatch(text):
        # a malformed UID may be free text an anonymiser left behind: never store it
        notes.append(f"dropped a malformed {what}")
        return None
    return remap_uid(text, key=key) if key is not None else text


def _float_or_none(value) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def _kernel(value) -> str | None:
    if value is None or value == "":
        return None
    if isinstance(value, (list, tuple)) or type(value).__name__ == "MultiValue":
        return "\\".join(str(v) for v in value)
    return str(value)


def scan_dicom_series(
    folder,
    *,
    spacing=None,
    series: str | None = None,
    max_bytes: int | None = None,
    remap_uids: bool = False,
) -> DicomSeries:
    """Read and validate the headers of one CT series in ``folder``.

    Parameters
    ----------
    folder : str or path-like
        Folder holding a DICOM CT series (one file per slice). Files that are
        not DICOM, and DICOM objects without an image (reports, dose
        summaries), are skipped with a note.
    spacing : (3,) float, optional, keyword-only
        Override (dz, dy, dx) in mm; also allows a single-slice series.
    series : str, optional, keyword-only
        SeriesInstanceUID to take when the folder holds several series.
    max_bytes : int, optional, keyword-only
        Cap on the series' decompressed pixel bytes (default :func:`max_input_bytes`).
    remap_uids : bool, keyword-only
        Replace every UID kept by :func:`remap_uid` of it.

    Returns
    -------
    series : DicomSeries

    Raises
    ------
    ValueError
        Empty folder, an unreadable or truncated DICOM file, several series
        and no ``series`` (the message lists them), Modality not CT, missing
        geometry attributes, multi-frame or colour (non-2-D) pixel data,
        Rows x Columns larger than the pixel data present or the cap, a
        compressed transfer syntax without an installed decoder, differing
        orientation/size/pixel spacing, slices shifted within their plane
        (gantry tilt), duplicate slice positions, missing slices (a gap) or
        non-uniform slice spacing.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"DICOM folder {folder} does not exist")
    max_bytes = max_input_bytes() if max_bytes is None else int(max_bytes)
    try:
        with _quiet_pydicom():
            return _scan(folder, spacing=spacing, series=series, max_bytes=max_bytes, remap_uids=remap_uids)
    except (ValueError, FileNotFoundError):
        raise
    except Exception as exc:  # a damaged header we did not foresee: still one line, never a traceback
        raise ValueError(f"malformed DICOM data in {folder.name}: {type(exc).__name__}") from None


def _scan(folder: Path, *, spacing, series, max_bytes: int, remap_uids: bool) -> DicomSeries:
    files, headers, notes, n_skipped = _read_headers(folder)
    files, headers = _select_series(files, headers, folder, series)

    per_slice = 0
    checked_ts = set()
    parsed = []
    for f, ds in zip(files, headers, strict=True):
        h = _parse_header(ds, f)
        parsed.append(h)
        ts = getattr(ds.get("file_meta", None), "TransferSyntaxUID", None)
        if ts is not None and ts not in checked_ts:
            _check_transfer_syntax(ts, f.name)
            checked_ts.add(ts)
        per_slice = max(per_slice, _check_pixel_bytes(ds, h, f, ts))
        _check_cap(f"{f.name} (Rows x Columns {h['rows']} x {h['cols']})", per_slice, max_bytes)
    n_vox = len(files) * parsed[0]["rows"] * parsed[0]["cols"]
    _check_cap(f"series of {len(files)} slices", max(per_slice * len(files), 2 * n_vox), max_bytes)
    series_ = _series_geometry(files, headers, parsed, notes, spacing=spacing, remap_uids=remap_uids)
    series_.info["skipped_files"] = n_skipped  # a count only: file names may say anything
    return series_


def _series_geometry(
    files: list, headers: list, parsed: list, notes: list, *, spacing, remap_uids: bool
) -> DicomSeries:
    """Sort the slices and derive spacing, origin, patient frame, UIDs and acquisition record.

    The geometry is checked in this order: equal orientation/size, orthogonal axes
    (:func:`_slice_axes`), no in-plane shift (tilt, :func:`_slice_order`), then the slice spacing.
    """
    row, col, normal = _slice_axes(files, parsed)
    ps0 = parsed[0]["ps"]
    ipp, order, along = _slice_order(parsed, normal, ps0)
    if spacing is not None:
        sp = _check_vector("spacing", spacing, positive=True)
    else:
        sp = (_slice_spacing(along, [files[i].name for i in order]), float(ps0[0]), float(ps0[1]))
        _check_vector("spacing", sp, positive=True)

    sorted_headers = [headers[i] for i in order]
    first = sorted_headers[0]
    key = site_key()
    origin = (float(ipp[order[0]] @ normal), float(ipp[order[0]] @ col), float(ipp[order[0]] @ row))
    info = _series_info(
        first,
        sorted_headers,
        notes,
        np.stack([normal, col, row]),
        sp,
        origin,
        len(files),
        key=key,
        remap_uids=remap_uids,
    )
    notes = list(dict.fromkeys(notes))  # one note per kind of dropped UID
    patient_id = str(_get(first, "PatientID", files[order[0]], "") or "").strip()
    raw_series = _series_uid(first) or "\x00".join(
        str(_optional(ds, "SOPInstanceUID")) for ds in sorted_headers
    )
    return DicomSeries(
        files=[files[i] for i in order],
        shape=(len(files), parsed[0]["rows"], parsed[0]["cols"]),
        spacing=tuple(float(v) for v in sp),
        origin=origin,
        position=_POSITION_MAP.get(str(_optional(first, "PatientPosition") or "").strip().upper(), "unknown"),
        patient_hash=pseudonym(patient_id, key=key) if patient_id else None,
        series_hash=pseudonym(raw_series, key=key),
        info=info,
        notes=notes,
        _rescale=[parsed[i]["rescale"] for i in order],
    )


def _slice_axes(files: list, parsed: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row, column and slice-normal unit vectors (LPS) shared by every slice, or a ValueError."""
    iop0, ps0 = parsed[0]["iop"], parsed[0]["ps"]
    size0 = (parsed[0]["rows"], parsed[0]["cols"])
    for f, h in zip(files[1:], parsed[1:], strict=True):
        if not np.allclose(h["iop"], iop0, atol=1e-4):
            raise ValueError(f"{f.name}: ImageOrientationPatient differs from the other slices")
        if not np.allclose(h["ps"], ps0, rtol=1e-4):
            raise ValueError(f"{f.name}: PixelSpacing differs from the other slices")
        if (h["rows"], h["cols"]) != size0:
            raise ValueError(f"{f.name}: Rows x Columns differ from the other slices")
    row, col = iop0[:3], iop0[3:]
    if not (
        np.isclose(np.linalg.norm(row), 1, atol=1e-3)
        and np.isclose(np.linalg.norm(col), 1, atol=1e-3)
        and abs(row @ col) < 1e-3
    ):
        raise ValueError("ImageOrientationPatient is not two orthogonal unit vectors")
    row, col = row / np.linalg.norm(row), col / np.linalg.norm(col)
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    return row, col, normal


def _slice_order(parsed: list, normal: np.ndarray, ps0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, 3) slice positions, their order along the normal and the sorted positions along it."""
    ipp = np.array([h["ipp"] for h in parsed])
    along = ipp @ normal
    # a gantry tilt shifts slices within their plane: a (z, y, x) grid would misplace them
    offset = ipp - ipp[:1]
    sideways = np.linalg.norm(offset - np.outer(offset @ normal, normal), axis=1)
    if sideways.max() > max(0.02, 0.05 * float(ps0.min())):
        raise ValueError(
            f"slices are not stacked along the slice normal (in-plane shift up to {sideways.max():.2f} mm; "
            "gantry tilt or sheared series)"
        )
    order = np.argsort(along, kind="stable")
    return ipp, order, along[order]


def _series_info(
    first, sorted_headers: list, notes: list, axes, sp, origin, n_slices: int, *, key, remap_uids: bool
) -> dict:
    """The store attributes of a series: patient frame, UIDs (remapped if asked) and acquisition."""
    uid_key = key if remap_uids else None
    # in the order their notes are collected (series, slices, frame of reference, study)
    series_uid = _clean_uid(_optional(first, "SeriesInstanceUID"), notes, "SeriesInstanceUID", key=uid_key)
    sops = [
        _clean_uid(_optional(ds, "SOPInstanceUID"), notes, "SOPInstanceUID", key=uid_key)
        for ds in sorted_headers
    ]
    return {
        "patient_frame": "LPS",
        "axes_patient": axes.tolist(),
        "lps_affine": _lps_affine(axes, sp, origin),
        "frame_of_reference_uid": _clean_uid(
            _optional(first, "FrameOfReferenceUID"), notes, "FrameOfReferenceUID", key=uid_key
        ),
        "study_instance_uid": _clean_uid(
            _optional(first, "StudyInstanceUID"), notes, "StudyInstanceUID", key=uid_key
        ),
        "series_instance_uid": series_uid,
        "sop_instance_uids": sops,
        "uids_remapped": bool(remap_uids),
        "acquisition": {
            "slice_thickness_mm": _float_or_none(_optional(first, "SliceThickness")),
            "reconstruction_interval_mm": float(sp[0]),
            "pixel_size_mm": [float(sp[1]), float(sp[2])],
            "convolution_kernel": _kernel(_optional(first, "ConvolutionKernel")),
            "kvp": _float_or_none(_optional(first, "KVP")),
            "coverage_mm": float((n_slices - 1) * sp[0]),
            "n_slices": n_slices,
        },
    }


def _slice_spacing(along: np.ndarray, names: list) -> float:
    """Uniform slice spacing from sorted positions, or a ValueError naming the defect."""
    if along.size < 2:
        raise ValueError("a single DICOM slice has no slice spacing; give --spacing DZ DY DX")
    diffs = np.diff(along)
    dup = np.flatnonzero(diffs < 1e-3)
    if dup.size:
        i = dup[0]
        raise ValueError(
            f"duplicate slices: {names[i]} and {names[i + 1]} share position {along[i]:.3f} mm along the normal"
        )
    ref = diffs.min()
    tol = max(0.02, 0.02 * ref)  # positions are often written with 2 decimals
    bad = np.flatnonzero(np.abs(diffs - ref) > tol)
    if bad.size:
        i = bad[0]
        steps = diffs[i] / ref
        if round(steps) >= 2 and abs(diffs[i] - round(steps) * ref) <= tol * round(steps):
            raise ValueError(
                f"missing slices: gap of {diffs[i]:.3f} mm after position {along[i]:.3f} mm "
                f"where the spacing is {ref:.3f} mm ({round(steps) - 1} slice(s) missing)"
            )
        raise ValueError(
            f"non-uniform slice spacing: {diffs.min():.3f} to {diffs.max():.3f} mm between slices"
        )
    return float((along[-1] - along[0]) / (along.size - 1))


# ---------------------------------------------------------------- NIfTI, .npy


@dataclass
class ArrayVolume:
    """A NIfTI or .npy volume as a (z, y, x) view of its stored values, converted slab by slab.

    Attributes
    ----------
    raw : (nz, ny, nx) ndarray
        Stored (unscaled) values, possibly a strided view or a memory map.
    slope, inter : float
        HU = raw * slope + inter.
    shape, spacing, origin : (3,) tuple
    info : dict
        Attributes for the store (see :func:`open_nifti`, :func:`open_npy`).
    content_hash : str
        SHA-256 hex of the header and stored data: the basis of pseudonymous ids.
    """

    raw: np.ndarray
    slope: float
    inter: float
    spacing: tuple
    origin: tuple
    info: dict
    content_hash: str
    name: str
    notes: list = field(default_factory=list)

    @property
    def shape(self) -> tuple:
        return tuple(int(s) for s in self.raw.shape)

    def read_slab(self, z0: int, z1: int) -> np.ndarray:
        """Slices ``z0 .. z1-1`` as int16 HU, shape ``(z1 - z0, ny, nx)``."""
        block = np.asarray(self.raw[z0:z1])
        if block.dtype.kind in "iuf" and (self.slope != 1.0 or self.inter != 0.0):
            block = block.astype(np.float64) * self.slope + self.inter
        return np.ascontiguousarray(to_int16_hu(block, what=f"values of {self.name}"))


def _content_hash(header_bytes: bytes, raw: np.ndarray) -> str:
    h = hashlib.sha256(header_bytes)
    for z in range(raw.shape[0]):  # slab by slab: no second copy of the volume
        h.update(np.ascontiguousarray(raw[z]).tobytes())
    return h.hexdigest()


def _gzip_holds(path: Path, needed: int) -> int:
    """Bytes (up to ``needed``) that the gzip file really decompresses to, without keeping them."""
    with open(path, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        if size >= 18:
            fh.seek(-4, os.SEEK_END)
            # ISIZE trailer (length mod 2**32): a matching one spares a full decompression pass
            if int.from_bytes(fh.read(4), "little") == needed % 2**32:
                return needed
    got = 0
    try:
        with gzip.open(path, "rb") as gz:
            while got < needed:
                block = gz.read(min(2**24, needed - got))
                if not block:
                    break
                got += len(block)
    except (OSError, EOFError, gzip.BadGzipFile):
        pass
    return got


def open_nifti(path, *, spacing=None, max_bytes: int | None = None) -> ArrayVolume:
    """Open a 3-D NIfTI file, reoriented to canonical RAS, as a (z, y, x) source.

    Parameters
    ----------
    path : str or path-like
        ``.nii`` or ``.nii.gz``.
    spacing : (3,) float, optional, keyword-only
        Override the spacing, (dz, dy, dx) in mm.
    max_bytes : int, optional, keyword-only
        Cap on the decompressed data (default :func:`max_input_bytes`).

    Returns
    -------
    volume : ArrayVolume
        ``info``: ``patient_frame`` ("RAS"), ``axes_patient``, ``lps_affine``,
        ``acquisition`` (interval, pixel size, coverage; thickness, kernel and
        kVp are not in NIfTI headers).

    Raises
    ------
    ValueError
        Unreadable file, data not 3-D, a declared size above the cap or above
        the bytes present, a sheared or degenerate affine, non-numeric dtype,
        NaN/inf or values outside int16 (found while converting), non-positive
        spacing.
    """
    import nibabel as nib
    from nibabel.orientations import apply_orientation, inv_ornt_aff, io_orientation

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"NIfTI file {path} does not exist")
    max_bytes = max_input_bytes() if max_bytes is None else int(max_bytes)
    try:
        img: Any = nib.load(str(path))  # header only; the data stay on disk
        shape = tuple(int(s) for s in img.shape)
        dtype = np.dtype(img.get_data_dtype())
    except Exception as exc:
        raise ValueError(f"cannot read NIfTI file {path.name}: {type(exc).__name__}") from None
    if len(shape) != 3:
        raise ValueError(f"NIfTI data must be 3-D, got shape {shape}")
    if min(shape) < 1:
        raise ValueError(f"NIfTI file {path.name} declares an empty volume, shape {shape}")
    if dtype.kind not in "iuf":
        raise ValueError(f"values of {path.name} have non-numeric dtype {dtype} (need integer or float)")
    _check_nifti_bytes(path, img, shape, dtype, max_bytes)
    aff = np.asarray(img.affine, dtype=np.float64)
    _check_orthogonal(aff, path.name)
    try:
        raw = np.asanyarray(img.dataobj.get_unscaled())
        slope = float(getattr(img.dataobj, "slope", 1.0))
        inter = float(getattr(img.dataobj, "inter", 0.0))
    except Exception as exc:
        raise ValueError(f"cannot read NIfTI data of {path.name}: {type(exc).__name__}") from None
    if not (math.isfinite(slope) and math.isfinite(inter)):
        raise ValueError(f"NIfTI file {path.name} has a NaN or inf scl_slope/scl_inter")
    if raw.shape != shape:
        raise ValueError(f"NIfTI data of {path.name} have shape {raw.shape}, the header declares {shape}")
    content = _content_hash(img.header.binaryblock, raw)

    ornt = io_orientation(aff)  # as nibabel.as_closest_canonical: flips and a permutation, views only
    can = apply_orientation(raw, ornt)
    can_aff = aff @ inv_ornt_aff(ornt, shape)
    lin = can_aff[:3, :3]
    zi, zj, zk = (float(v) for v in np.linalg.norm(lin, axis=0))
    sp = _check_vector("spacing", spacing if spacing is not None else (zk, zj, zi), positive=True)
    dirs = lin / np.linalg.norm(lin, axis=0)  # columns: unit vectors of i, j, k in RAS
    world0 = can_aff[:3, 3]
    origin = (float(world0 @ dirs[:, 2]), float(world0 @ dirs[:, 1]), float(world0 @ dirs[:, 0]))
    axes_ras = np.stack([dirs[:, 2], dirs[:, 1], dirs[:, 0]])
    axes_lps = axes_ras * np.array([-1.0, -1.0, 1.0])  # RAS -> LPS: negate x and y
    zyx = can.transpose(2, 1, 0)
    info = {
        "patient_frame": "RAS",
        "axes_patient": axes_ras.tolist(),
        "lps_affine": _lps_affine(axes_lps, sp, origin),
        "acquisition": _array_acquisition(zyx.shape, sp),
    }
    return ArrayVolume(zyx, slope, inter, sp, origin, info, content, path.name)


def _check_nifti_bytes(path: Path, img: Any, shape: tuple, dtype: np.dtype, max_bytes: int) -> None:
    """Declared size under the cap and present in the file, checked before reading any data."""
    n_vox = math.prod(shape)
    declared = n_vox * dtype.itemsize
    _check_cap(
        f"NIfTI file {path.name} ({shape[0]} x {shape[1]} x {shape[2]} {dtype})",
        max(declared, 2 * n_vox),
        max_bytes,
    )
    offset = int(getattr(img.dataobj, "offset", 0) or 0)
    if path.name.lower().endswith(".gz"):
        present = _gzip_holds(path, offset + declared) - offset
    else:
        present = path.stat().st_size - offset
    if present < declared:
        raise ValueError(
            f"NIfTI file {path.name} is truncated: its header declares {_gib(declared)} of data, "
            f"{_gib(max(present, 0))} are present"
        )


def _check_orthogonal(aff: np.ndarray, name: str) -> None:
    """Refuse a degenerate or sheared affine: a (z, y, x) grid would misplace its voxels."""
    lin = aff[:3, :3]
    norms = np.linalg.norm(lin, axis=0)
    if not np.isfinite(aff).all() or not np.all(norms > 0):
        raise ValueError(f"NIfTI file {name} has a degenerate affine")
    dirs = lin / norms
    gram = dirs.T @ dirs
    off = np.abs(gram - np.eye(3))
    if off.max() > 1e-3:  # 0.06 degrees: far above float32 rounding of a stored affine
        a, b = np.unravel_index(np.argmax(off), off.shape)
        angle = math.degrees(math.acos(float(np.clip(gram[a, b], -1, 1))))
        raise ValueError(
            f"NIfTI affine of {name} is sheared (voxel axes {'ijk'[a]} and {'ijk'[b]} at {angle:.2f} "
            "degrees, not 90); resample it to an orthogonal grid first"
        )


def open_npy(path, *, spacing, max_bytes: int | None = None) -> ArrayVolume:
    """Open a 3-D (z, y, x) ``.npy`` array (memory-mapped) as a source.

    Parameters
    ----------
    path : str or path-like
    spacing : (3,) float, keyword-only
        Required: (dz, dy, dx) in mm.
    max_bytes : int, optional, keyword-only
        Cap on the array's size (default :func:`max_input_bytes`).

    Returns
    -------
    volume : ArrayVolume
        Origin (0, 0, 0); ``info`` has ``patient_frame`` None and no ``lps_affine``.

    Raises
    ------
    ValueError
        Missing or non-positive spacing, unreadable or truncated file,
        non-3-D array, non-numeric dtype (including pickled objects), a size
        above the cap; NaN/inf or values outside int16 (found while converting).
    """
    path = Path(path)
    if spacing is None:
        raise ValueError("--spacing DZ DY DX is required for .npy input")
    sp = _check_vector("spacing", spacing, positive=True)
    if not path.is_file():
        raise FileNotFoundError(f".npy file {path} does not exist")
    max_bytes = max_input_bytes() if max_bytes is None else int(max_bytes)
    try:
        # the memory map checks that the file holds the declared bytes and reads nothing yet
        arr = np.load(path, allow_pickle=False, mmap_mode="r")
    except ValueError as exc:
        if "allow_pickle" in str(exc) or "Python objects" in str(exc):
            raise ValueError(f"{path.name} holds a non-numeric (object) array") from None
        raise ValueError(f"cannot read .npy file {path.name}: {str(exc).splitlines()[0]}") from None
    except Exception as exc:
        raise ValueError(f"cannot read .npy file {path.name}: {type(exc).__name__}") from None
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"{path.name} is not a single .npy array")
    if arr.ndim != 3:
        raise ValueError(f".npy array must be 3-D (z, y, x), got shape {arr.shape}")
    _check_cap(f".npy file {path.name} {arr.shape}", max(arr.nbytes, 2 * arr.size), max_bytes)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"values of {path.name} have non-numeric dtype {arr.dtype} (need integer or float)")
    header = f"npy {arr.dtype.str} {arr.shape}".encode()
    info = {"patient_frame": None, "acquisition": _array_acquisition(arr.shape, sp)}
    return ArrayVolume(arr, 1.0, 0.0, sp, (0.0, 0.0, 0.0), info, _content_hash(header, arr), path.name)


def _array_acquisition(shape, sp) -> dict:
    return {
        "slice_thickness_mm": None,
        "reconstruction_interval_mm": float(sp[0]),
        "pixel_size_mm": [float(sp[1]), float(sp[2])],
        "convolution_kernel": None,
        "kvp": None,
        "coverage_mm": float((shape[0] - 1) * sp[0]),
        "n_slices": int(shape[0]),
    }


# ---------------------------------------------------------------- acquisition checks


def acquisition_warnings(attrs: Mapping) -> list[str]:
    """Ways a dataset falls outside CT colonography acquisition guidance, one sentence each.

    Checks (thresholds in :data:`CTC_GUIDANCE`, reasons in docs/ingest.md): slice
    thickness above 2.5 mm (the reconstruction interval stands in when the
    thickness is not recorded, as for NIfTI), a reconstruction interval larger
    than the slice thickness (gaps between slices), pixels above 1 mm, and
    coverage along z below 250 mm (too short for a whole colon). Pure: no I/O.

    Parameters
    ----------
    attrs : mapping
        A store's attributes (``read_attrs``). Uses ``attrs["acquisition"]``
        when present, else derives interval, pixel size and coverage from
        ``spacing`` and ``shape``. Malformed values are ignored, never raised on.

    Returns
    -------
    warnings : list of str
        Empty when the dataset meets the guidance (or nothing is known).
    """
    acq = attrs.get("acquisition") if isinstance(attrs, Mapping) else None
    if not isinstance(acq, Mapping):
        acq = {}
        sp, shape = attrs.get("spacing"), attrs.get("shape")
        if isinstance(sp, (list, tuple)) and len(sp) == 3:
            acq = {"reconstruction_interval_mm": sp[0], "pixel_size_mm": list(sp[1:])}
            if isinstance(shape, (list, tuple)) and len(shape) == 3:
                z = _float_or_none(sp[0])
                n = _float_or_none(shape[0])
                acq["coverage_mm"] = None if z is None or n is None else (n - 1) * z
    thick = _float_or_none(acq.get("slice_thickness_mm"))
    interval = _float_or_none(acq.get("reconstruction_interval_mm"))
    limit = CTC_GUIDANCE["slice_thickness_mm"]
    out = []
    if thick is not None and thick > limit:
        out.append(f"slice thickness {thick:g} mm > {limit:g} mm (CTC guidance: at most {limit:g} mm)")
    elif thick is None and interval is not None and interval > limit:
        out.append(f"slice spacing {interval:g} mm > {limit:g} mm (slice thickness not recorded)")
    if thick is not None and interval is not None and interval > thick + 0.01:
        out.append(
            f"reconstruction interval {interval:g} mm > slice thickness {thick:g} mm: gaps between slices"
        )
    pix = acq.get("pixel_size_mm")
    given = [_float_or_none(v) for v in pix] if isinstance(pix, (list, tuple)) else []
    sizes = [v for v in given if v is not None]
    if sizes and max(sizes) > CTC_GUIDANCE["pixel_size_mm"]:
        shown = " x ".join(f"{v:g}" for v in sizes)
        out.append(f"pixel size {shown} mm > {CTC_GUIDANCE['pixel_size_mm']:g} mm")
    cov = _float_or_none(acq.get("coverage_mm"))
    if cov is not None and cov < CTC_GUIDANCE["coverage_mm"]:
        out.append(
            f"coverage {cov:.0f} mm along z < {CTC_GUIDANCE['coverage_mm']:.0f} mm: too short for a whole colon"
        )
    return out
