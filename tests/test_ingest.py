"""Ingest of DICOM series, NIfTI and .npy into volume stores: round trips and refusals."""

import logging
import os
import random

import nibabel as nib
import numpy as np
import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

from ctc_cad.storage.ingest import pseudonym, pseudonym_key_path
from ctc_cad.storage.volume import open_volume, validate_ome
from ctc_cad.workflows.ingest import ingest

PATIENT_NAME = "Quixotefrobisher^Wilhelmina"
PATIENT_ID = "MRN-4711-SECRET"
AXIAL = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
_ENV = ("CTC_CAD_PSEUDONYM_KEY", "CTC_CAD_PSEUDONYM_KEY_FILE", "CTC_CAD_ID_SALT", "CTC_CAD_MAX_GIB")


@pytest.fixture(autouse=True)
def site_key_dir(tmp_path_factory, monkeypatch):
    """Every test gets its own config folder, so the site pseudonym key is a fresh temporary one."""
    cfg = tmp_path_factory.mktemp("config")
    monkeypatch.setenv("XDG_CONFIG_HOME", str(cfg))
    for env in _ENV:
        monkeypatch.delenv(env, raising=False)
    return cfg


def _hu_volume(shape=(9, 14, 11), seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(-1024, 2500, size=shape).astype(np.int16)


def _ds(value):
    return f"{value:.6g}"


def write_slice(
    path,
    stored,
    *,
    ipp,
    iop=AXIAL,
    pixel_spacing=(0.7, 0.8),
    slope=1.0,
    intercept=-1024.0,
    series_uid,
    modality="CT",
    position="HFS",
    instance=1,
    frames=None,
    samples=1,
    study_uid="1.2.826.0.1.3680043.8.498.1",
    frame_uid="1.2.826.0.1.3680043.8.498.2",
    extra=None,
):
    """One CT Image Storage file; ``stored`` holds the raw (pre-rescale) pixel values.

    ``extra``: further attributes (keyword -> value) set on the dataset before saving.
    """
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID = study_uid
    ds.FrameOfReferenceUID = frame_uid
    if series_uid is not None:
        ds.SeriesInstanceUID = series_uid
    ds.Modality = modality
    ds.PatientName = PATIENT_NAME
    ds.PatientID = PATIENT_ID
    ds.PatientBirthDate = "19510203"
    if position is not None:
        ds.PatientPosition = position
    ds.InstanceNumber = instance
    ds.ImagePositionPatient = [_ds(v) for v in ipp]
    ds.ImageOrientationPatient = [_ds(v) for v in iop]
    ds.PixelSpacing = [_ds(v) for v in pixel_spacing]
    ds.RescaleSlope = _ds(slope)
    ds.RescaleIntercept = _ds(intercept)
    ds.SamplesPerPixel = samples
    ds.PhotometricInterpretation = "MONOCHROME2" if samples == 1 else "RGB"
    if samples > 1:
        ds.PlanarConfiguration = 0
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 1
    arr = np.asarray(stored, dtype="<i2")
    ds.Rows, ds.Columns = arr.shape[-2:] if samples == 1 else arr.shape[-3:-1]
    if frames is not None:
        ds.NumberOfFrames = frames
    ds.PixelData = arr.tobytes()
    for name, value in (extra or {}).items():
        setattr(ds, name, value)
    ds.save_as(path, enforce_file_format=True)
    return ds


def write_series(
    folder,
    hu,
    *,
    spacing=(1.25, 0.7, 0.8),
    origin_lps=(-20.0, 35.5, 100.0),
    iop=AXIAL,
    slope=1.0,
    intercept=-1024.0,
    skip=(),
    positions=None,
    seed=3,
    series_uid="new",
    **kw,
):
    """Write ``hu`` (z, y, x) as a DICOM series, files in shuffled order.

    Slice k sits at origin_lps + k * dz * normal; pixel (i, j) of a slice at
    IPP + i * dy * col + j * dx * row. Returns the file paths by slice index.
    """
    folder.mkdir(parents=True, exist_ok=True)
    row, col = np.array(iop[:3]), np.array(iop[3:])
    normal = np.cross(row, col)
    dz, dy, dx = spacing
    if series_uid == "new":
        series_uid = generate_uid()
    order = list(range(hu.shape[0]))
    random.Random(seed).shuffle(order)
    paths = {}
    for n, k in enumerate(order):
        if k in skip:
            continue
        along = positions[k] if positions is not None else k * dz
        ipp = np.asarray(origin_lps) + along * normal
        stored = np.round((hu[k].astype(np.float64) - intercept) / slope)
        # files named by shuffled order so the directory listing is not the slice order
        path = folder / f"IM{n:04d}.dcm"
        write_slice(
            path,
            stored,
            ipp=ipp,
            iop=iop,
            pixel_spacing=(dy, dx),
            slope=slope,
            intercept=intercept,
            series_uid=series_uid,
            instance=k + 1,
            **kw,
        )
        paths[k] = path
    return paths


def _no_leftovers(folder):
    return [p for p in os.listdir(folder) if p.startswith(".") or p.endswith(".zarr")] == []


# ---------------------------------------------------------------- DICOM round trips


def test_dicom_axial_round_trip(tmp_path, caplog):
    hu = _hu_volume()
    write_series(tmp_path / "ser", hu)
    caplog.set_level(logging.DEBUG)
    out = ingest(tmp_path / "ser", tmp_path / "s.zarr")
    v = open_volume(out)
    np.testing.assert_array_equal(v.values, hu)
    assert v.attrs["spacing"] == pytest.approx((1.25, 0.7, 0.8))
    # LPS (x, y, z) = (-20, 35.5, 100) -> origin (z, y, x)
    assert v.attrs["origin"] == pytest.approx((100.0, 35.5, -20.0))
    np.testing.assert_allclose(v.z.values, 100.0 + 1.25 * np.arange(9))
    assert v.attrs["source_format"] == "dicom"
    assert v.attrs["position"] == "supine"  # from PatientPosition HFS
    h = pseudonym(PATIENT_ID)
    assert len(h) == 16 and v.attrs["patient_id"] == h
    assert v.attrs["dataset_id"] == f"{h}-supine"
    assert v.attrs["patient_frame"] == "LPS"
    np.testing.assert_allclose(v.attrs["axes_patient"], [[0, 0, 1], [0, 1, 0], [1, 0, 0]])
    validate_ome(dict(__import__("json").loads((out / "zarr.json").read_text())["attributes"]))
    # identifying fields never reach the store or the log
    for f in out.rglob("*"):
        if f.is_file():
            data = f.read_bytes()
            key = pseudonym_key_path().read_bytes().strip()
            for secret in (b"Quixotefrobisher", b"Wilhelmina", PATIENT_ID.encode(), b"19510203", key):
                assert secret not in data, (f, secret)
    assert "Quixotefrobisher" not in caplog.text and PATIENT_ID not in caplog.text
    assert "ingested dicom" in caplog.text


def test_dicom_oblique_reversed_rescaled(tmp_path):
    # coronal-ish orientation, slices stacked along -normal in file order, slope 0.5
    iop = (1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
    row, col = np.array(iop[:3]), np.array(iop[3:])
    normal = np.cross(row, col)  # (0, 1, 0)
    rng = np.random.default_rng(5)
    stored = rng.integers(0, 4000, size=(7, 10, 13))
    hu_true = np.rint(stored * 0.5 - 1000.0)  # half-HU values round to even
    # positions given explicitly: slice k at -k*1.5 mm, so sorting reverses them
    p0 = np.array([5.0, -7.0, 40.0])
    folder = tmp_path / "cor"
    folder.mkdir()
    uid = generate_uid()
    for k in range(7):
        write_slice(
            folder / f"{(k * 5) % 7}.dcm",
            stored[k],
            ipp=p0 - 1.5 * k * normal,
            iop=iop,
            pixel_spacing=(0.9, 0.6),
            slope=0.5,
            intercept=-1000.0,
            series_uid=uid,
            position="FFP",
        )
    v = open_volume(ingest(folder, tmp_path / "c.zarr", dataset_id="cor-1"))
    np.testing.assert_array_equal(v.values, hu_true[::-1])
    assert v.attrs["spacing"] == pytest.approx((1.5, 0.9, 0.6))
    first = p0 - 1.5 * 6 * normal  # lowest along the normal
    assert v.attrs["origin"] == pytest.approx((first @ normal, first @ col, first @ row))
    assert v.attrs["position"] == "prone"
    assert v.attrs["dataset_id"] == "cor-1"
    assert v.attrs["patient_id"] == pseudonym(PATIENT_ID)


def test_dicom_position_override_and_unknown(tmp_path):
    hu = _hu_volume((4, 6, 5))
    write_series(tmp_path / "a", hu, position=None)
    v = open_volume(ingest(tmp_path / "a", tmp_path / "a.zarr"))
    assert v.attrs["position"] == "unknown"
    assert v.attrs["dataset_id"].startswith(pseudonym(PATIENT_ID) + "-unknown-")
    v = open_volume(ingest(tmp_path / "a", tmp_path / "b.zarr", position="prone", patient_id="P7"))
    assert v.attrs["position"] == "prone" and v.attrs["patient_id"] == "P7"


def test_dicom_ignores_hidden_files(tmp_path):
    hu = _hu_volume((3, 4, 5))
    write_series(tmp_path / "s", hu)
    (tmp_path / "s" / ".DS_Store").write_bytes(b"\x00junk")
    np.testing.assert_array_equal(open_volume(ingest(tmp_path / "s", tmp_path / "o.zarr")).values, hu)


# ---------------------------------------------------------------- DICOM refusals


def _refused(tmp_path, folder, match, **kw):
    store = tmp_path / "out.zarr"
    with pytest.raises(ValueError, match=match) as err:
        ingest(folder, store, **kw)
    assert "\n" not in str(err.value)
    assert PATIENT_ID not in str(err.value) and "Quixotefrobisher" not in str(err.value)
    assert not store.exists()
    assert _no_leftovers(tmp_path)


def test_dicom_missing_slice(tmp_path):
    write_series(tmp_path / "s", _hu_volume(), skip=(4,))
    _refused(tmp_path, tmp_path / "s", "missing slices.*1 slice")


def test_dicom_duplicate_slice(tmp_path):
    hu = _hu_volume()
    paths = write_series(tmp_path / "s", hu)
    uid = __import__("pydicom").dcmread(paths[0]).SeriesInstanceUID
    write_slice(
        tmp_path / "s" / "dup.dcm",
        hu[3] + 1024,
        ipp=(-20.0, 35.5, 100.0 + 3 * 1.25),
        series_uid=uid,
        instance=99,
    )
    _refused(tmp_path, tmp_path / "s", "duplicate slices")


def test_dicom_non_uniform_spacing(tmp_path):
    pos = [0, 1.25, 2.5, 3.75, 5.4, 6.25, 7.5, 8.75, 10.0]
    write_series(tmp_path / "s", _hu_volume(), positions=pos)
    _refused(tmp_path, tmp_path / "s", "non-uniform slice spacing")


def test_dicom_small_position_jitter_accepted(tmp_path):
    # positions rounded to 0.01 mm, as scanners write them
    pos = np.round(np.arange(9) * 0.625 + 0.004 * (-1) ** np.arange(9), 2)
    hu = _hu_volume()
    write_series(tmp_path / "s", hu, positions=pos, spacing=(0.625, 0.7, 0.8))
    v = open_volume(ingest(tmp_path / "s", tmp_path / "o.zarr"))
    np.testing.assert_array_equal(v.values, hu)
    assert v.attrs["spacing"][0] == pytest.approx((pos[-1] - pos[0]) / 8)


def test_dicom_gantry_tilt(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    uid = generate_uid()
    for k in range(4):
        # each slice 1 mm higher and 0.3 mm further posterior: a tilted stack
        write_slice(folder / f"{k}.dcm", np.zeros((6, 5)), ipp=(0, 0.3 * k, 1.0 * k), series_uid=uid)
    _refused(tmp_path, folder, "not stacked along the slice normal")


def test_dicom_per_slice_rescale(tmp_path):
    # scanners may change RescaleIntercept/Slope from slice to slice
    folder = tmp_path / "s"
    folder.mkdir()
    uid = generate_uid()
    raw = np.arange(4 * 6 * 5).reshape(4, 6, 5) * 3
    params = [(1.0, -1024.0), (2.0, -1000.0), (0.25, 0.0), (1.0, -2048.0)]
    for k, (slope, intercept) in enumerate(params):
        write_slice(
            folder / f"{k}.dcm", raw[k], ipp=(0, 0, 2.0 * k), series_uid=uid, slope=slope, intercept=intercept
        )
    v = open_volume(ingest(folder, tmp_path / "o.zarr"))
    expected = np.stack([np.rint(raw[k] * s + i) for k, (s, i) in enumerate(params)])
    np.testing.assert_array_equal(v.values, expected)


def test_dicom_several_series(tmp_path):
    write_series(tmp_path / "s", _hu_volume())
    write_slice(
        tmp_path / "s" / "other.dcm", np.zeros((14, 11)), ipp=(0, 0, 500.0), series_uid=generate_uid()
    )
    _refused(
        tmp_path,
        tmp_path / "s",
        r"2 series in s: .* \(9 files\); .* \(1 files\); choose one with --series UID",
    )


def test_dicom_not_ct(tmp_path):
    write_series(tmp_path / "s", _hu_volume(), modality="MR")
    _refused(tmp_path, tmp_path / "s", "Modality 'MR', not CT")


def test_dicom_stray_file_skipped_with_a_note(tmp_path, caplog):
    hu = _hu_volume()
    write_series(tmp_path / "s", hu)
    (tmp_path / "s" / "notes.txt").write_text("scan notes\n" * 20)
    (tmp_path / "s" / "VERSION").write_bytes(b"\x00\x01")
    caplog.set_level(logging.WARNING)
    v = open_volume(ingest(tmp_path / "s", tmp_path / "o.zarr"))
    np.testing.assert_array_equal(v.values, hu)
    assert v.attrs["skipped_files"] == 2
    assert "skipped 2 file(s) that are not DICOM images: VERSION, notes.txt" in caplog.text


def test_dicom_without_preamble_and_file_meta(tmp_path):
    # older scanners write bare implicit-VR data sets: no 128-byte preamble, no 'DICM', no meta
    import pydicom

    hu = _hu_volume((4, 6, 5))
    paths = write_series(tmp_path / "s", hu)
    for p in paths.values():
        ds = pydicom.dcmread(p)
        ds.preamble = None
        del ds.file_meta
        pydicom.dcmwrite(p, ds, implicit_vr=True, little_endian=True, enforce_file_format=False)
        assert p.read_bytes()[128:132] != b"DICM"
    (tmp_path / "s" / "notes.txt").write_text("scan notes\n" * 20)
    v = open_volume(ingest(tmp_path / "s", tmp_path / "o.zarr"))
    np.testing.assert_array_equal(v.values, hu)
    assert v.attrs["skipped_files"] == 1


def test_dicom_only_stray_files(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "notes.txt").write_text("scan notes\n" * 20)
    _refused(tmp_path, tmp_path / "s", "no DICOM image files in s")


def test_dicom_truncated_pixel_data(tmp_path):
    paths = write_series(tmp_path / "s", _hu_volume())
    data = paths[5].read_bytes()
    paths[5].write_bytes(data[:-60])
    _refused(tmp_path, tmp_path / "s", f"truncated pixel data in {paths[5].name}")


@pytest.mark.parametrize("keep", [140, 300, 600])
def test_dicom_truncated_header(tmp_path, keep):
    paths = write_series(tmp_path / "s", _hu_volume())
    paths[2].write_bytes(paths[2].read_bytes()[:keep])
    _refused(
        tmp_path, tmp_path / "s", f"(truncated DICOM file|{paths[2].name} has no pixel data \\(truncated)"
    )


def test_dicom_multiframe(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    uid = generate_uid()
    for k in range(3):
        write_slice(folder / f"{k}.dcm", np.zeros((2, 6, 5)), ipp=(0, 0, k * 1.0), series_uid=uid, frames=2)
    _refused(tmp_path, folder, "non-2-D pixel data")


def test_dicom_colour(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    uid = generate_uid()
    for k in range(3):
        write_slice(folder / f"{k}.dcm", np.zeros((6, 5, 3)), ipp=(0, 0, k * 1.0), series_uid=uid, samples=3)
    _refused(tmp_path, folder, "non-2-D pixel data")


def test_dicom_empty_folder(tmp_path):
    (tmp_path / "s").mkdir()
    _refused(tmp_path, tmp_path / "s", "empty DICOM folder")


def test_dicom_out_of_int16_range(tmp_path):
    # raw 30000 x slope 2 = 60000 HU does not fit int16
    folder = tmp_path / "t"
    folder.mkdir()
    uid = generate_uid()
    for k in range(3):
        write_slice(
            folder / f"{k}.dcm",
            np.full((4, 5), 30000),
            ipp=(0, 0, k * 1.0),
            series_uid=uid,
            slope=2.0,
            intercept=0.0,
        )
    _refused(tmp_path, folder, "out of int16 range")


def test_dicom_single_slice_needs_spacing(tmp_path):
    hu = _hu_volume((1, 4, 5))
    write_series(tmp_path / "s", hu)
    _refused(tmp_path, tmp_path / "s", "single DICOM slice")
    v = open_volume(ingest(tmp_path / "s", tmp_path / "one.zarr", spacing=(2.0, 0.7, 0.8)))
    np.testing.assert_array_equal(v.values, hu)
    assert v.attrs["spacing"] == (2.0, 0.7, 0.8)


# ---------------------------------------------------------------- NIfTI


def test_nifti_lps_reoriented(tmp_path):
    # file axes i -> L (-R), j -> P (-A), k -> S; zooms (dx, dy, dz) = (0.7, 0.8, 1.5)
    rng = np.random.default_rng(11)
    data = rng.integers(-1000, 1500, size=(6, 5, 4)).astype(np.int16)  # (i, j, k)
    x0, y0, z0 = 30.0, 20.0, -50.0
    aff = np.array([[-0.7, 0, 0, x0], [0, -0.8, 0, y0], [0, 0, 1.5, z0], [0, 0, 0, 1]])
    nib.save(nib.Nifti1Image(data, aff), tmp_path / "lps.nii.gz")
    v = open_volume(ingest(tmp_path / "lps.nii.gz", tmp_path / "n.zarr", position="supine"))
    # canonical RAS flips i and j; then (i, j, k) -> (z, y, x) = (k, j, i)
    expected = data[::-1, ::-1, :].transpose(2, 1, 0)
    np.testing.assert_array_equal(v.values, expected)
    assert v.attrs["spacing"] == pytest.approx((1.5, 0.8, 0.7))
    # canonical voxel 0 is file voxel (5, 4, 0): RAS (x0 - 0.7*5, y0 - 0.8*4, z0)
    assert v.attrs["origin"] == pytest.approx((z0, y0 - 3.2, x0 - 3.5))
    assert v.attrs["source_format"] == "nifti" and v.attrs["patient_frame"] == "RAS"
    assert v.attrs["position"] == "supine"
    assert v.attrs["dataset_id"] == "n"
    assert len(v.attrs["patient_id"]) == 16  # keyed hash of the content (tests/test_ingest_frames.py)
    # world position of a voxel from the file's affine equals the store's coordinates
    i, j, k = 2, 1, 3
    world = aff @ np.array([i, j, k, 1.0])
    zi, yi, xi = k, 4 - j, 5 - i
    assert v.values[zi, yi, xi] == data[i, j, k]
    assert (v.z[zi].item(), v.y[yi].item(), v.x[xi].item()) == pytest.approx((world[2], world[1], world[0]))


def test_nifti_permuted_axes_and_scaling(tmp_path):
    # file axes i -> S, j -> R, k -> A, stored with scl_slope 2 / inter -1024
    rng = np.random.default_rng(12)
    data = rng.integers(0, 1500, size=(3, 5, 4)).astype(np.int16)
    aff = np.array([[0, 0.6, 0, 1.0], [0, 0, 0.9, 2.0], [2.0, 0, 0, 3.0], [0, 0, 0, 1]])
    img = nib.Nifti1Image(data, aff)
    img.header.set_slope_inter(2.0, -1024.0)
    nib.save(img, tmp_path / "perm.nii")
    v = open_volume(ingest(tmp_path / "perm.nii", tmp_path / "p.zarr"))
    # z = S = file i, y = A = file k, x = R = file j
    np.testing.assert_array_equal(v.values, data.transpose(0, 2, 1).astype(np.int32) * 2 - 1024)
    assert v.attrs["spacing"] == pytest.approx((2.0, 0.9, 0.6))
    assert v.attrs["origin"] == pytest.approx((3.0, 2.0, 1.0))


def test_nifti_refusals(tmp_path):
    aff = np.eye(4)
    nib.save(nib.Nifti1Image(np.zeros((4, 5, 6, 2), np.int16), aff), tmp_path / "4d.nii")
    _refused(tmp_path, tmp_path / "4d.nii", r"NIfTI data must be 3-D, got shape \(4, 5, 6, 2\)")
    d = np.zeros((4, 5, 6), np.float32)
    d[1, 2, 3] = np.nan
    nib.save(nib.Nifti1Image(d, aff), tmp_path / "nan.nii")
    _refused(tmp_path, tmp_path / "nan.nii", "NaN or inf")
    d[1, 2, 3] = np.inf
    nib.save(nib.Nifti1Image(d, aff), tmp_path / "inf.nii")
    _refused(tmp_path, tmp_path / "inf.nii", "NaN or inf")
    (tmp_path / "junk.nii.gz").write_bytes(b"not a nifti at all")
    _refused(tmp_path, tmp_path / "junk.nii.gz", "cannot read NIfTI")
    nib.save(nib.Nifti1Image(np.zeros((4, 5, 6), np.int16), aff), tmp_path / "ok.nii")
    _refused(tmp_path, tmp_path / "ok.nii", "non-positive spacing", spacing=(1.0, 0.0, 1.0))


# ---------------------------------------------------------------- .npy


def test_npy_round_trip(tmp_path):
    hu = _hu_volume((5, 7, 6))
    np.save(tmp_path / "v.npy", hu.astype(np.float64))
    v = open_volume(
        ingest(
            tmp_path / "v.npy",
            tmp_path / "v.zarr",
            spacing=(1.0, 0.5, 0.6),
            dataset_id="case-3",
            position="prone",
        )
    )
    np.testing.assert_array_equal(v.values, hu)
    assert v.attrs["spacing"] == (1.0, 0.5, 0.6) and v.attrs["origin"] == (0.0, 0.0, 0.0)
    assert v.attrs["dataset_id"] == "case-3" and v.attrs["position"] == "prone"
    assert v.attrs["patient_id"] == "case-3" and v.attrs["source_format"] == "npy"


@pytest.mark.parametrize(
    "name, array, kw, match",
    [
        ("2d", np.zeros((4, 5), np.int16), {}, r"3-D \(z, y, x\), got shape \(4, 5\)"),
        ("4d", np.zeros((2, 3, 4, 5), np.int16), {}, "3-D"),
        ("nan", np.array([[[0.0, np.nan]]]), {}, "NaN or inf"),
        ("inf", np.array([[[0.0, -np.inf]]]), {}, "NaN or inf"),
        ("big", np.array([[[0, 40000]]], np.int32), {}, "out of int16 range"),
        ("small", np.array([[[-40000, 0]]], np.int64), {}, "out of int16 range"),
        ("bool", np.zeros((2, 2, 2), bool), {}, "non-numeric dtype bool"),
        ("complex", np.zeros((2, 2, 2), complex), {}, "non-numeric dtype complex"),
        ("str", np.full((2, 2, 2), "a"), {}, "non-numeric dtype"),
        ("object", np.empty((2, 2, 2), object), {}, "non-numeric"),
        ("nospacing", np.zeros((2, 2, 2), np.int16), {"spacing": None}, "--spacing DZ DY DX is required"),
        ("zerospacing", np.zeros((2, 2, 2), np.int16), {"spacing": (1, 0, 1)}, "non-positive spacing"),
        ("negspacing", np.zeros((2, 2, 2), np.int16), {"spacing": (1, 1, -0.5)}, "non-positive spacing"),
        ("nanspacing", np.zeros((2, 2, 2), np.int16), {"spacing": (1, np.nan, 1)}, "finite"),
    ],
)
def test_npy_refusals(tmp_path, name, array, kw, match):
    np.save(tmp_path / f"{name}.npy", array, allow_pickle=True)
    kw = {"spacing": (1.0, 1.0, 1.0), **kw}
    _refused(tmp_path, tmp_path / f"{name}.npy", match, **kw)


# ---------------------------------------------------------------- common rules


def test_existing_output_needs_overwrite(tmp_path):
    hu = _hu_volume((3, 4, 5))
    np.save(tmp_path / "v.npy", hu)
    store = ingest(tmp_path / "v.npy", tmp_path / "v.zarr", spacing=(1, 1, 1))
    with pytest.raises(FileExistsError, match="already exists"):
        ingest(tmp_path / "v.npy", store, spacing=(2, 2, 2))
    assert open_volume(store).attrs["spacing"] == (1.0, 1.0, 1.0)
    # a failed overwrite keeps the old store
    np.save(tmp_path / "bad.npy", np.full((3, 4, 5), np.nan))
    with pytest.raises(ValueError):
        ingest(tmp_path / "bad.npy", store, spacing=(2, 2, 2), overwrite=True)
    np.testing.assert_array_equal(open_volume(store).values, hu)
    ingest(tmp_path / "v.npy", store, spacing=(2, 2, 2), overwrite=True)
    assert open_volume(store).attrs["spacing"] == (2.0, 2.0, 2.0)
    assert sorted(os.listdir(tmp_path)) == ["bad.npy", "v.npy", "v.zarr"]


def test_missing_input_and_bad_arguments(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ingest(tmp_path / "nothing.npy", tmp_path / "o.zarr", spacing=(1, 1, 1))
    (tmp_path / "scan.mha").write_bytes(b"x")
    _refused(tmp_path, tmp_path / "scan.mha", "unsupported input")
    np.save(tmp_path / "v.npy", np.zeros((2, 2, 2), np.int16))
    _refused(tmp_path, tmp_path / "v.npy", "position must be one of", spacing=(1, 1, 1), position="left")
    _refused(tmp_path, tmp_path / "v.npy", "dataset id", spacing=(1, 1, 1), dataset_id="../evil")
    with pytest.raises(FileNotFoundError, match="parent directory"):
        ingest(tmp_path / "v.npy", tmp_path / "no" / "o.zarr", spacing=(1, 1, 1))


def test_pseudonym_key(monkeypatch, site_key_dir):
    import hashlib
    import hmac
    import stat

    assert not (site_key_dir / "ctc-cad" / "pseudonym.key").exists()
    a = pseudonym("X123")  # first use creates the site key, readable by its owner only
    key_file = site_key_dir / "ctc-cad" / "pseudonym.key"
    assert pseudonym_key_path() == key_file and stat.S_IMODE(key_file.stat().st_mode) == 0o600
    key = key_file.read_text().strip()
    assert len(key) == 64 and int(key, 16) >= 0
    assert a == hmac.new(key.encode(), b"X123", hashlib.sha256).hexdigest()[:16]
    assert a == pseudonym("X123") and key_file.read_text().strip() == key  # reused, not replaced
    assert a != pseudonym("X124") and len(a) == 16
    # the environment variable wins; the older CTC_CAD_ID_SALT name is still honoured
    monkeypatch.setenv("CTC_CAD_ID_SALT", "old-site-salt")
    assert pseudonym("X123") == hmac.new(b"old-site-salt", b"X123", hashlib.sha256).hexdigest()[:16]
    monkeypatch.setenv("CTC_CAD_PSEUDONYM_KEY", "site-secret-0123456789")
    b = pseudonym("X123")
    assert b != a and b == hmac.new(b"site-secret-0123456789", b"X123", hashlib.sha256).hexdigest()[:16]
    # a key file shared between machines, named by CTC_CAD_PSEUDONYM_KEY_FILE
    monkeypatch.delenv("CTC_CAD_PSEUDONYM_KEY")
    monkeypatch.delenv("CTC_CAD_ID_SALT")
    shared = site_key_dir / "shared.key"
    shared.write_text("short\n")
    monkeypatch.setenv("CTC_CAD_PSEUDONYM_KEY_FILE", str(shared))
    with pytest.raises(ValueError, match="empty or shorter than 16"):
        pseudonym("X123")
    shared.write_text(key + "\n")
    assert pseudonym("X123") == a


def test_pseudonym_key_first_use_is_race_free(site_key_dir):
    # several workers creating the site key at once must all end up with the one key on disk
    from concurrent.futures import ThreadPoolExecutor

    from ctc_cad.storage.ingest import site_key

    with ThreadPoolExecutor(8) as pool:
        keys = list(pool.map(lambda _: site_key(), range(32)))
    on_disk = (site_key_dir / "ctc-cad" / "pseudonym.key").read_text().strip()
    assert set(keys) == {on_disk}
    assert [p.name for p in (site_key_dir / "ctc-cad").iterdir()] == ["pseudonym.key"]
