"""Readers for CT input: a DICOM series folder, NIfTI, or a .npy array.

Every reader returns int16 HU in (z, y, x) order with spacing and origin in mm
and refuses bad input with a one-line ``ValueError`` (or ``FileNotFoundError``).
Identifying DICOM fields are never returned: the reader hands back only a
salted hash of PatientID (:func:`pseudonym`), never PatientName.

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
    ``nibabel.as_closest_canonical`` makes the voxel axes (i, j, k) point to
    RAS+ (right, anterior, superior); the array is transposed (i, j, k) ->
    (k, j, i) = (z, y, x). Spacing = header zooms (k, j, i); origin = world
    (RAS) position of voxel (0, 0, 0) projected on the voxel axes. Note the
    frame: NIfTI y, x increase toward anterior and right, DICOM's toward
    posterior and left. Both are right-handed, so curvature signs agree.
.npy
    Taken as already (z, y, x); spacing must be given; origin (0, 0, 0).

The 3 x 3 matrix ``axes_patient`` (rows: unit vectors of z, y, x in the
patient frame named by ``patient_frame``) is returned with each reader's info
and stored with the dataset, so the original geometry can be recovered.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .volume import _check_vector, to_int16_hu

__all__ = [
    "INGEST_VERSION",
    "DEFAULT_SALT",
    "pseudonym",
    "detect_format",
    "DicomSeries",
    "scan_dicom_series",
    "read_nifti",
    "read_npy",
]

INGEST_VERSION = "1"
# Sites set CTC_CAD_ID_SALT so their pseudonyms cannot be recomputed elsewhere;
# the default keeps supine and prone of one patient linked within a cohort.
DEFAULT_SALT = "ctc-cad-pseudonym-v1"
_POSITION_MAP = {"HFS": "supine", "FFS": "supine", "HFP": "prone", "FFP": "prone"}
_REQUIRED = (
    "Modality",
    "SeriesInstanceUID",
    "ImagePositionPatient",
    "ImageOrientationPatient",
    "PixelSpacing",
    "Rows",
    "Columns",
)


def pseudonym(value: str, *, salt: str | None = None) -> str:
    """Salted SHA-256 of ``value``, first 16 hex characters.

    Parameters
    ----------
    value : str
        Identifier to hide (e.g. DICOM PatientID).
    salt : str, optional, keyword-only
        Default: environment variable ``CTC_CAD_ID_SALT``, else
        :data:`DEFAULT_SALT`.
    """
    if salt is None:
        salt = os.environ.get("CTC_CAD_ID_SALT", DEFAULT_SALT)
    return hashlib.sha256(f"{salt}\x00{value}".encode()).hexdigest()[:16]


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
    axes_patient : (3, 3) list
        Rows: unit vectors of z, y, x in the DICOM patient frame (LPS).
    position : str
        supine / prone / unknown from PatientPosition.
    patient_hash : str or None
        :func:`pseudonym` of PatientID, None if absent.
    series_hash : str
        :func:`pseudonym` of SeriesInstanceUID.
    """

    files: list
    shape: tuple
    spacing: tuple
    origin: tuple
    axes_patient: list
    position: str
    patient_hash: str | None
    series_hash: str
    _rescale: list = field(default_factory=list, repr=False)

    def read_slab(self, z0: int, z1: int) -> np.ndarray:
        """Slices ``z0 .. z1-1`` as int16 HU, shape ``(z1 - z0, ny, nx)``."""
        import pydicom

        ny, nx = self.shape[1:]
        out = np.empty((z1 - z0, ny, nx), dtype=np.int16)
        for k, f in enumerate(self.files[z0:z1]):
            try:
                ds = pydicom.dcmread(f)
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


def scan_dicom_series(folder, *, spacing=None) -> DicomSeries:
    """Read and validate the headers of the single CT series in ``folder``.

    Parameters
    ----------
    folder : str or path-like
        Folder holding exactly one DICOM CT series (one file per slice).
    spacing : (3,) float, optional, keyword-only
        Override (dz, dy, dx) in mm; also allows a single-slice series.

    Returns
    -------
    series : DicomSeries

    Raises
    ------
    ValueError
        Empty folder, a non-DICOM or unreadable file, Modality not CT, several
        SeriesInstanceUIDs, missing geometry attributes, multi-frame or colour
        (non-2-D) pixel data, differing orientation/size/pixel spacing, slices
        shifted within their plane (gantry tilt),
        duplicate slice positions, missing slices (a gap) or non-uniform slice
        spacing.
    """
    import pydicom
    from pydicom.errors import InvalidDicomError

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"DICOM folder {folder} does not exist")
    files = _series_files(folder)
    if not files:
        raise ValueError(f"empty DICOM folder {folder}: no files")

    headers = []
    for f in files:
        try:
            # defer_size: parse past the pixel data without loading it, so a file cut
            # short before its pixels shows up here as a missing PixelData element
            ds = pydicom.dcmread(f, defer_size=4096)
        except InvalidDicomError:
            raise ValueError(f"{f.name} is not a DICOM file") from None
        except Exception as exc:
            raise ValueError(f"unreadable or truncated DICOM file {f.name}: {type(exc).__name__}") from None
        if "PixelData" not in ds:
            raise ValueError(f"{f.name} has no pixel data (truncated, or not an image)")
        headers.append(ds)

    for f, ds in zip(files, headers, strict=True):
        modality = str(ds.get("Modality", "") or "")
        if modality != "CT":
            raise ValueError(f"{f.name} has Modality {modality or 'missing'!r}, not CT")
    uids = {str(ds.get("SeriesInstanceUID", "")) for ds in headers}
    if len(uids) > 1:
        raise ValueError(
            f"{len(uids)} series (SeriesInstanceUID) in {folder.name}; put one series per folder"
        )
    for f, ds in zip(files, headers, strict=True):
        for key in _REQUIRED:
            if key not in ds or ds.get(key) in (None, ""):
                raise ValueError(f"{f.name} lacks {key}")
        frames = int(ds.get("NumberOfFrames", 1) or 1)
        samples = int(ds.get("SamplesPerPixel", 1) or 1)
        if frames != 1 or samples != 1:
            raise ValueError(
                f"{f.name}: non-2-D pixel data ({frames} frames, {samples} samples per pixel); "
                "expected one grey-level slice per file"
            )

    iop0 = np.asarray(headers[0].ImageOrientationPatient, dtype=float)
    ps0 = np.asarray(headers[0].PixelSpacing, dtype=float)
    size0 = (int(headers[0].Rows), int(headers[0].Columns))
    if iop0.shape != (6,) or ps0.shape != (2,):
        raise ValueError(f"{files[0].name}: malformed ImageOrientationPatient or PixelSpacing")
    for f, ds in zip(files[1:], headers[1:], strict=True):
        if not np.allclose(np.asarray(ds.ImageOrientationPatient, dtype=float), iop0, atol=1e-4):
            raise ValueError(f"{f.name}: ImageOrientationPatient differs from the other slices")
        if not np.allclose(np.asarray(ds.PixelSpacing, dtype=float), ps0, rtol=1e-4):
            raise ValueError(f"{f.name}: PixelSpacing differs from the other slices")
        if (int(ds.Rows), int(ds.Columns)) != size0:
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

    ipp = np.array([np.asarray(ds.ImagePositionPatient, dtype=float) for ds in headers])
    if ipp.shape != (len(files), 3) or not np.isfinite(ipp).all():
        raise ValueError("malformed ImagePositionPatient")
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
    along = along[order]

    if spacing is not None:
        sp = _check_vector("spacing", spacing, positive=True)
    else:
        sp = (_slice_spacing(along, [files[i].name for i in order]), float(ps0[0]), float(ps0[1]))
        _check_vector("spacing", sp, positive=True)

    sorted_headers = [headers[i] for i in order]
    first = sorted_headers[0]
    rescale = []
    for ds in sorted_headers:
        slope = float(ds.get("RescaleSlope", 1) or 1)
        intercept = float(ds.get("RescaleIntercept", 0) or 0)
        if not (np.isfinite(slope) and np.isfinite(intercept)):
            raise ValueError("RescaleSlope/RescaleIntercept is NaN or inf")
        rescale.append((slope, intercept))
    patient_id = str(first.get("PatientID", "") or "").strip()
    return DicomSeries(
        files=[files[i] for i in order],
        shape=(len(files), *size0),
        spacing=tuple(float(v) for v in sp),
        origin=(float(ipp[order[0]] @ normal), float(ipp[order[0]] @ col), float(ipp[order[0]] @ row)),
        axes_patient=[normal.tolist(), col.tolist(), row.tolist()],
        position=_POSITION_MAP.get(str(first.get("PatientPosition", "") or "").strip().upper(), "unknown"),
        patient_hash=pseudonym(patient_id) if patient_id else None,
        series_hash=pseudonym(str(first.SeriesInstanceUID)),
        _rescale=rescale,
    )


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


def read_nifti(path, *, spacing=None):
    """Read a 3-D NIfTI file reoriented to canonical RAS, as (z, y, x) int16 HU.

    Parameters
    ----------
    path : str or path-like
        ``.nii`` or ``.nii.gz``.
    spacing : (3,) float, optional, keyword-only
        Override the header zooms, (dz, dy, dx) in mm.

    Returns
    -------
    hu : (nz, ny, nx) ndarray of int16
    spacing : (3,) tuple of float
    origin : (3,) tuple of float
    info : dict
        ``source_format``, ``patient_frame`` ("RAS"), ``axes_patient``.

    Raises
    ------
    ValueError
        Unreadable file, data not 3-D, non-numeric dtype, NaN/inf, values
        outside int16, non-positive spacing.
    """
    import nibabel as nib

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"NIfTI file {path} does not exist")
    try:
        img = nib.load(str(path))
    except Exception as exc:
        raise ValueError(f"cannot read NIfTI file {path.name}: {type(exc).__name__}") from None
    if len(img.shape) != 3:
        raise ValueError(f"NIfTI data must be 3-D, got shape {tuple(img.shape)}")
    try:
        can = nib.as_closest_canonical(img)
        data = np.asanyarray(can.dataobj)
    except Exception as exc:
        raise ValueError(f"cannot read NIfTI data of {path.name}: {type(exc).__name__}") from None
    hu = np.ascontiguousarray(to_int16_hu(data, what=f"values of {path.name}").transpose(2, 1, 0))
    zi, zj, zk = (float(v) for v in can.header.get_zooms()[:3])
    sp = _check_vector("spacing", spacing if spacing is not None else (zk, zj, zi), positive=True)
    lin = np.asarray(can.affine[:3, :3], dtype=float)
    norms = np.linalg.norm(lin, axis=0)
    if not np.all(norms > 0) or not np.isfinite(can.affine).all():
        raise ValueError(f"NIfTI file {path.name} has a degenerate affine")
    dirs = lin / norms  # columns: unit vectors of i, j, k in RAS
    world0 = np.asarray(can.affine[:3, 3], dtype=float)
    origin = (float(world0 @ dirs[:, 2]), float(world0 @ dirs[:, 1]), float(world0 @ dirs[:, 0]))
    info = {
        "source_format": "nifti",
        "patient_frame": "RAS",
        "axes_patient": [dirs[:, 2].tolist(), dirs[:, 1].tolist(), dirs[:, 0].tolist()],
    }
    return hu, sp, origin, info


def read_npy(path, *, spacing):
    """Read a 3-D (z, y, x) ``.npy`` array as int16 HU.

    Parameters
    ----------
    path : str or path-like
    spacing : (3,) float, keyword-only
        Required: (dz, dy, dx) in mm.

    Returns
    -------
    hu : (nz, ny, nx) ndarray of int16
    spacing : (3,) tuple of float
    origin : (3,) tuple of float
        Always (0, 0, 0).
    info : dict
        ``source_format`` ("npy"), ``patient_frame`` (None).

    Raises
    ------
    ValueError
        Missing or non-positive spacing, unreadable file, non-3-D array,
        non-numeric dtype (including pickled objects), NaN/inf, values outside
        int16.
    """
    path = Path(path)
    if spacing is None:
        raise ValueError("--spacing DZ DY DX is required for .npy input")
    sp = _check_vector("spacing", spacing, positive=True)
    if not path.is_file():
        raise FileNotFoundError(f".npy file {path} does not exist")
    try:
        arr = np.load(path, allow_pickle=False, mmap_mode="r")
    except ValueError as exc:
        if "allow_pickle" in str(exc) or "Python objects" in str(exc):
            raise ValueError(f"{path.name} holds a non-numeric (object) array") from None
        raise ValueError(f"cannot read .npy file {path.name}: {exc}") from None
    except Exception as exc:
        raise ValueError(f"cannot read .npy file {path.name}: {type(exc).__name__}") from None
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"{path.name} is not a single .npy array")
    if arr.ndim != 3:
        raise ValueError(f".npy array must be 3-D (z, y, x), got shape {arr.shape}")
    hu = np.ascontiguousarray(to_int16_hu(arr, what=f"values of {path.name}"))
    return hu, sp, (0.0, 0.0, 0.0), {"source_format": "npy", "patient_frame": None}
