"""Real scanner data at ingest: the patient (LPS) frame, UIDs, acquisition record, series
selection, compressed transfer syntaxes and content-based NIfTI ids."""

import json
import logging
import shutil

import nibabel as nib
import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, RLELossless, generate_uid
from test_ingest import (  # noqa: F401  (site_key_dir: autouse fixture, a temporary site key)
    AXIAL,
    PATIENT_ID,
    _refused,
    site_key_dir,
    write_series,
    write_slice,
)

from ctc_cad.storage.ingest import acquisition_warnings, index_to_lps, pseudonym, zyx_mm_to_lps
from ctc_cad.storage.volume import open_volume, read_attrs
from ctc_cad.workflows.cli import main
from ctc_cad.workflows.ingest import ingest

SHAPE = (9, 14, 11)


def _unique_hu(shape=SHAPE, seed=1):
    """Every voxel a different value, so a voxel's content names it (an asymmetric phantom)."""
    n = int(np.prod(shape))
    return (np.random.default_rng(seed).permutation(n) - 1024).astype(np.int16).reshape(shape)


def _rotation(ax, ay, az):
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


_R = _rotation(0.2, -0.15, 0.5)
ORIENTATIONS = {
    "axial-supine": (AXIAL, "HFS"),
    "prone": ((-1.0, 0.0, 0.0, 0.0, -1.0, 0.0), "HFP"),
    "row-flipped": ((-1.0, 0.0, 0.0, 0.0, 1.0, 0.0), "FFS"),
    "oblique": (tuple(np.round(np.concatenate([_R[:, 0], _R[:, 1]]), 6)), "HFS"),
}


def _pydicom_lps(ds):
    """LPS of every pixel (r, c) of one file, as the DICOM standard defines it: (rows, cols, 3)."""
    ipp = np.asarray(ds.ImagePositionPatient, dtype=float)
    iop = np.asarray(ds.ImageOrientationPatient, dtype=float)
    dr, dc = (float(v) for v in ds.PixelSpacing)  # between rows, between columns
    r, c = np.meshgrid(np.arange(ds.Rows), np.arange(ds.Columns), indexing="ij")
    return ipp + c[..., None] * dc * iop[:3] + r[..., None] * dr * iop[3:]


@pytest.mark.parametrize("name", list(ORIENTATIONS))
def test_lps_affine_lands_on_the_pydicom_voxel(tmp_path, name):
    iop, position = ORIENTATIONS[name]
    hu = _unique_hu()
    paths = write_series(tmp_path / "s", hu, iop=iop, position=position, spacing=(1.25, 0.7, 0.8))
    store = ingest(tmp_path / "s", tmp_path / "s.zarr")
    attrs = read_attrs(store)
    values = open_volume(store).values
    aff = np.asarray(attrs["lps_affine"])
    assert aff.shape == (4, 4) and np.allclose(aff[3], [0, 0, 0, 1])
    by_sop = {str(pydicom.dcmread(p).SOPInstanceUID): p for p in paths.values()}
    assert sorted(by_sop) == sorted(attrs["sop_instance_uids"])
    for kz, sop in enumerate(attrs["sop_instance_uids"]):
        ds = pydicom.dcmread(by_sop[sop])
        # content: store slice kz is that file's pixels
        expected = np.rint(ds.pixel_array * float(ds.RescaleSlope) + float(ds.RescaleIntercept))
        np.testing.assert_array_equal(values[kz], expected)
        # geometry: lps_affine @ (k, j, i, 1) is the standard's position of pixel (j, i) in that file
        r, c = np.meshgrid(np.arange(SHAPE[1]), np.arange(SHAPE[2]), indexing="ij")
        idx = np.stack([np.full(r.shape, kz), r, c, np.ones(r.shape)], axis=-1).astype(float)
        lps = idx @ aff.T
        np.testing.assert_allclose(lps[..., :3], _pydicom_lps(ds), atol=2e-3)
        np.testing.assert_allclose(index_to_lps(attrs, idx[..., :3]), _pydicom_lps(ds), atol=2e-3)
    # the internal (z, y, x) mm frame maps to the same LPS points
    mm = np.asarray(attrs["origin"]) + np.array([3, 5, 7]) * np.asarray(attrs["spacing"])
    np.testing.assert_allclose(zyx_mm_to_lps(attrs, mm), index_to_lps(attrs, [3, 5, 7]), atol=1e-9)


def _nifti_like(hu, *, iop, spacing, origin_lps):
    """The same phantom as write_series makes it, as NIfTI: voxel (i, j, k) = (column, row, slice)."""
    row, col = np.array(iop[:3]), np.array(iop[3:])
    normal = np.cross(row, col)
    dz, dy, dx = spacing
    lps = np.eye(4)
    lps[:3, 0], lps[:3, 1], lps[:3, 2], lps[:3, 3] = row * dx, col * dy, normal * dz, origin_lps
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps
    return nib.Nifti1Image(np.ascontiguousarray(hu.transpose(2, 1, 0)), ras)


@pytest.mark.parametrize("name", ["axial-supine", "prone", "oblique"])
def test_nifti_of_the_same_data_gives_the_same_lps(tmp_path, name):
    iop, _ = ORIENTATIONS[name]
    hu = _unique_hu(seed=4)
    geo = {"iop": iop, "spacing": (1.25, 0.7, 0.8), "origin_lps": (-20.0, 35.5, 100.0)}
    write_series(tmp_path / "s", hu, **geo)
    nib.save(_nifti_like(hu, **geo), tmp_path / "same.nii.gz")
    stores = [
        ingest(tmp_path / "s", tmp_path / "d.zarr"),
        ingest(tmp_path / "same.nii.gz", tmp_path / "n.zarr"),
    ]
    where = []
    for store in stores:
        values = open_volume(store).values
        flat = np.argsort(values.ravel())  # voxel index of each value, by value
        idx = np.stack(np.unravel_index(flat, values.shape), axis=-1)
        where.append(index_to_lps(read_attrs(store), idx))
    assert read_attrs(stores[1])["patient_frame"] == "RAS"
    np.testing.assert_allclose(where[0], where[1], atol=2e-3)


def test_uids_kept_in_z_order(tmp_path):
    hu = _unique_hu((5, 4, 3))
    paths = write_series(tmp_path / "s", hu)
    attrs = read_attrs(ingest(tmp_path / "s", tmp_path / "s.zarr"))
    first = pydicom.dcmread(paths[0])
    assert attrs["frame_of_reference_uid"] == "1.2.826.0.1.3680043.8.498.2"
    assert attrs["study_instance_uid"] == "1.2.826.0.1.3680043.8.498.1"
    assert attrs["series_instance_uid"] == str(first.SeriesInstanceUID)
    assert attrs["sop_instance_uids"] == [str(pydicom.dcmread(paths[k]).SOPInstanceUID) for k in range(5)]
    assert attrs["uids_remapped"] is False


def test_remapped_uids_are_consistent_and_replace_the_originals(tmp_path, monkeypatch):
    hu = _unique_hu((5, 4, 3))
    paths = write_series(tmp_path / "a", hu)
    write_series(tmp_path / "b", hu + 1, origin_lps=(0.0, 0.0, 300.0))  # same study, other series
    a = ingest(tmp_path / "a", tmp_path / "a.zarr", remap_uids=True)
    a2 = ingest(tmp_path / "a", tmp_path / "a2.zarr", remap_uids=True)
    b = ingest(tmp_path / "b", tmp_path / "b.zarr", remap_uids=True)
    ta, ta2, tb = read_attrs(a), read_attrs(a2), read_attrs(b)
    keys = ("frame_of_reference_uid", "study_instance_uid", "series_instance_uid")
    for key in keys:
        assert ta[key].startswith("2.25.") and len(ta[key]) <= 64 and ta[key] == ta2[key]
    assert ta["study_instance_uid"] == tb["study_instance_uid"]
    assert ta["frame_of_reference_uid"] == tb["frame_of_reference_uid"]
    assert ta["series_instance_uid"] != tb["series_instance_uid"]
    assert ta["sop_instance_uids"] == ta2["sop_instance_uids"] and len(set(ta["sop_instance_uids"])) == 5
    assert ta["uids_remapped"] is True
    originals = [str(pydicom.dcmread(p).SOPInstanceUID) for p in paths.values()]
    originals += ["1.2.826.0.1.3680043.8.498.1", "1.2.826.0.1.3680043.8.498.2"]
    for f in a.rglob("*"):
        if f.is_file():
            for uid in originals:
                assert uid.encode() not in f.read_bytes()
    monkeypatch.setenv("CTC_CAD_PSEUDONYM_KEY", "another-site-key-0123")
    tc = read_attrs(ingest(tmp_path / "a", tmp_path / "c.zarr", remap_uids=True))
    assert tc["study_instance_uid"] != ta["study_instance_uid"]


def test_malformed_uid_is_dropped_not_stored(tmp_path, caplog, recwarn):
    folder = tmp_path / "s"
    folder.mkdir()
    uid = generate_uid()
    for k in range(3):
        write_slice(
            folder / f"{k}.dcm",
            np.zeros((4, 5)),
            ipp=(0, 0, 2.0 * k),
            series_uid=uid,
            study_uid="SMITH^JOHN 1",
        )
    recwarn.clear()  # writing warned about the value; reading must not quote it anywhere
    caplog.clear()
    caplog.set_level(logging.DEBUG)
    attrs = read_attrs(ingest(folder, tmp_path / "o.zarr"))
    assert attrs["study_instance_uid"] is None
    assert b"SMITH" not in (tmp_path / "o.zarr" / "zarr.json").read_bytes()
    assert "SMITH" not in caplog.text and not [w for w in recwarn if "SMITH" in str(w.message)]
    assert "dropped a malformed StudyInstanceUID" in caplog.text


# ---------------------------------------------------------------- acquisition record


def test_acquisition_record_and_warnings(tmp_path, capsys):
    hu = _unique_hu((5, 4, 3))
    extra = {"SliceThickness": "3.0", "KVP": "120", "ConvolutionKernel": ["FC18", "AIDR3D"]}
    write_series(tmp_path / "s", hu, spacing=(2.5, 1.2, 0.9), extra=extra)
    attrs = read_attrs(ingest(tmp_path / "s", tmp_path / "s.zarr"))
    acq = attrs["acquisition"]
    assert acq == {
        "slice_thickness_mm": 3.0,
        "reconstruction_interval_mm": pytest.approx(2.5),
        "pixel_size_mm": [pytest.approx(1.2), pytest.approx(0.9)],
        "convolution_kernel": "FC18\\AIDR3D",
        "kvp": 120.0,
        "coverage_mm": pytest.approx(10.0),
        "n_slices": 5,
    }
    expected = [
        "slice thickness 3 mm > 2.5 mm (CTC guidance: at most 2.5 mm)",
        "pixel size 1.2 x 0.9 mm > 1 mm",
        "coverage 10 mm along z < 250 mm: too short for a whole colon",
    ]
    assert acquisition_warnings(attrs) == expected
    # the command line prints them, and still succeeds
    assert main(["ingest", str(tmp_path / "s"), str(tmp_path / "cli.zarr")]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("ingest 1/1 cli.zarr ")  # the progress line, then the warnings
    assert err[1:] == [f"ctc-cad: warning: {w}" for w in expected]


def _acq(**kw):
    base = {
        "slice_thickness_mm": 1.25,
        "reconstruction_interval_mm": 1.0,
        "pixel_size_mm": [0.7, 0.7],
        "convolution_kernel": "B30f",
        "kvp": 120.0,
        "coverage_mm": 450.0,
    }
    return {"acquisition": {**base, **kw}}


@pytest.mark.parametrize(
    "attrs, expected",
    [
        (_acq(), []),
        (_acq(slice_thickness_mm=2.5), []),
        (_acq(slice_thickness_mm=2.6, reconstruction_interval_mm=2.0), ["slice thickness 2.6 mm > 2.5 mm"]),
        (_acq(reconstruction_interval_mm=1.5), ["reconstruction interval 1.5 mm > slice thickness 1.25 mm"]),
        (_acq(pixel_size_mm=[0.98, 1.05]), ["pixel size 0.98 x 1.05 mm > 1 mm"]),
        (_acq(coverage_mm=249.0), ["coverage 249 mm along z < 250 mm"]),
        (
            _acq(slice_thickness_mm=None, reconstruction_interval_mm=3.0),
            ["slice spacing 3 mm > 2.5 mm (slice thickness not recorded)"],
        ),
        ({"spacing": [3.0, 0.7, 0.7], "shape": [20, 512, 512]}, ["slice spacing 3 mm", "coverage 57 mm"]),
        ({"spacing": [1.0, 0.7, 0.7], "shape": [400, 512, 512]}, []),
        (_acq(slice_thickness_mm="thick", pixel_size_mm="big", coverage_mm=float("nan")), []),
        ({"acquisition": None, "spacing": "x"}, []),
        ({}, []),
    ],
)
def test_acquisition_warnings_thresholds(attrs, expected):
    got = acquisition_warnings(attrs)
    assert len(got) == len(expected), got
    for line, start in zip(got, expected, strict=True):
        assert line.startswith(start), (line, start)


# ---------------------------------------------------------------- what scanners and anonymisers write


def test_blank_series_uid_with_consistent_geometry_is_one_series(tmp_path):
    hu = _unique_hu((5, 4, 3))
    write_series(tmp_path / "s", hu, series_uid=None)
    store = ingest(tmp_path / "s", tmp_path / "s.zarr")
    np.testing.assert_array_equal(open_volume(store).values, hu)
    attrs = read_attrs(store)
    assert attrs["series_instance_uid"] is None and len(attrs["sop_instance_uids"]) == 5
    assert attrs["patient_id"] == pseudonym(PATIENT_ID)


def test_several_series_listed_and_one_picked(tmp_path, capsys):
    hu1, hu2 = _unique_hu((5, 4, 3), seed=1), _unique_hu((3, 4, 3), seed=2)
    p1 = write_series(tmp_path / "s", hu1)
    p2 = write_series(tmp_path / "tmp", hu2, origin_lps=(0.0, 0.0, 400.0))
    for n, p in p2.items():
        shutil.move(p, tmp_path / "s" / f"other{n}.dcm")
    write_series(tmp_path / "blank", hu2[:2], series_uid=None, origin_lps=(0.0, 0.0, 600.0))
    for p in (tmp_path / "blank").iterdir():
        shutil.move(p, tmp_path / "s" / f"blank-{p.name}")
    uid1 = str(pydicom.dcmread(p1[0]).SeriesInstanceUID)
    uid2 = str(pydicom.dcmread(tmp_path / "s" / "other0.dcm").SeriesInstanceUID)
    _refused(
        tmp_path,
        tmp_path / "s",
        rf"^3 series in s: {uid1} \(5 files\); {uid2} \(3 files\); <blank SeriesInstanceUID> \(2 files\); "
        "choose one with --series UID$",
    )
    blank = ingest(tmp_path / "s", tmp_path / "blank.zarr", series="")  # --series '' : the blank-UID files
    np.testing.assert_array_equal(open_volume(blank).values, hu2[:2])
    store = ingest(tmp_path / "s", tmp_path / "two.zarr", series=uid2)
    np.testing.assert_array_equal(open_volume(store).values, hu2)
    assert read_attrs(store)["series_instance_uid"] == uid2
    with pytest.raises(ValueError, match=f"^series 1.2.3 is not in s; it holds {uid1} "):
        ingest(tmp_path / "s", tmp_path / "none.zarr", series="1.2.3")
    assert not (tmp_path / "none.zarr").exists()
    # the command line: one line and exit 2 for the listing; --series picks
    assert main(["ingest", str(tmp_path / "s"), str(tmp_path / "cli.zarr")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "choose one with --series UID" in err
    assert main(["ingest", str(tmp_path / "s"), str(tmp_path / "cli.zarr"), "--series", uid1]) == 0
    np.testing.assert_array_equal(open_volume(tmp_path / "cli.zarr").values, hu1)
    with pytest.raises(ValueError, match="--series selects a series in a DICOM folder"):
        np.save(tmp_path / "v.npy", hu1)
        ingest(tmp_path / "v.npy", tmp_path / "v.zarr", spacing=(1, 1, 1), series=uid1)


def test_non_image_dicom_objects_are_skipped(tmp_path):
    # a structured report (e.g. the dose report) beside the slices: no pixels, not an image
    hu = _unique_hu((4, 4, 3))
    write_series(tmp_path / "s", hu)
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.88.67"  # X-Ray Radiation Dose SR
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    sr = Dataset()
    sr.file_meta = meta
    sr.SOPClassUID = meta.MediaStorageSOPClassUID
    sr.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    sr.Modality = "SR"
    sr.SeriesInstanceUID = generate_uid()
    sr.save_as(tmp_path / "s" / "dose.dcm", enforce_file_format=True)
    store = ingest(tmp_path / "s", tmp_path / "s.zarr")
    np.testing.assert_array_equal(open_volume(store).values, hu)
    assert read_attrs(store)["skipped_files"] == 1


def _compress_series(paths, syntax, **kw):
    for p in paths.values():
        ds = pydicom.dcmread(p)
        ds.compress(syntax, **kw)
        ds.save_as(p, enforce_file_format=True)


def test_rle_series(tmp_path):
    hu = _unique_hu()
    paths = write_series(tmp_path / "s", hu)
    _compress_series(paths, RLELossless)
    assert pydicom.dcmread(paths[0]).file_meta.TransferSyntaxUID == RLELossless
    np.testing.assert_array_equal(open_volume(ingest(tmp_path / "s", tmp_path / "s.zarr")).values, hu)


def test_jpeg2000_lossless_series(tmp_path):
    pytest.importorskip("openjpeg", reason="the dicom-codecs extra (pylibjpeg-openjpeg) is not installed")
    from pydicom.uid import JPEG2000Lossless

    hu = _unique_hu((3, 64, 48))  # JPEG 2000's default 6 resolution levels need >= 32 pixels
    paths = write_series(tmp_path / "s", hu)
    _compress_series(paths, JPEG2000Lossless)
    np.testing.assert_array_equal(open_volume(ingest(tmp_path / "s", tmp_path / "s.zarr")).values, hu)


def _series_from_stream(folder, name):
    """3 CT slices carrying the compressed pixel stream of one of pydicom's test files."""
    from pydicom.data import get_testdata_file

    try:
        src = pydicom.dcmread(get_testdata_file(name))
    except Exception:  # pragma: no cover - pydicom without its bundled test files
        pytest.skip("pydicom's test files are not installed")
    folder.mkdir()
    uid = generate_uid()
    for k in range(3):
        ds = write_slice(
            folder / f"{k}.dcm",
            np.zeros((src.Rows, src.Columns)),
            ipp=(0, 0, 2.0 * k),
            series_uid=uid,
            intercept=0.0,
        )
        ds.file_meta.TransferSyntaxUID = src.file_meta.TransferSyntaxUID
        for key in ("BitsAllocated", "BitsStored", "HighBit", "PixelRepresentation", "Rows", "Columns"):
            setattr(ds, key, getattr(src, key))
        ds.PixelData = src.PixelData
        ds["PixelData"].VR = "OB"
        ds.save_as(folder / f"{k}.dcm", enforce_file_format=True)
    return src


@pytest.mark.parametrize(
    "module, name", [("libjpeg", "MR_small_jpeg_ls_lossless.dcm"), ("openjpeg", "MR_small_jp2klossless.dcm")]
)
def test_lossless_streams_from_another_encoder(tmp_path, module, name):
    # JPEG-LS and JPEG 2000 streams written by other toolkits (pydicom's test files) decode exactly
    pytest.importorskip(module, reason="the dicom-codecs extra is not installed")
    from pydicom.data import get_testdata_file

    _series_from_stream(tmp_path / "s", name)
    ref = pydicom.dcmread(get_testdata_file("MR_small.dcm")).pixel_array  # the same image, uncompressed
    values = open_volume(ingest(tmp_path / "s", tmp_path / "s.zarr")).values
    for k in range(3):
        np.testing.assert_array_equal(values[k], ref)


def test_jpeg_baseline_stream_matches_an_independent_decoder(tmp_path):
    # JPEG baseline (8-bit, lossy): written by Pillow, decoded by ingest (pylibjpeg-libjpeg),
    # compared with Pillow's own decoder (libjpeg-turbo): two implementations, at most 1 grey level apart
    pytest.importorskip("libjpeg", reason="the dicom-codecs extra is not installed")
    import io

    from PIL import Image
    from pydicom.encaps import encapsulate
    from pydicom.uid import JPEGBaseline8Bit

    rng = np.random.default_rng(3)
    img = (np.add.outer(np.arange(48) * 4, np.arange(40) * 3) % 256).astype(np.uint8)
    img = np.clip(img.astype(int) + rng.integers(-5, 6, img.shape), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img, mode="L").save(buf, format="JPEG", quality=90)
    reference = np.asarray(Image.open(io.BytesIO(buf.getvalue())))
    folder = tmp_path / "s"
    folder.mkdir()
    uid = generate_uid()
    for k in range(3):
        ds = write_slice(
            folder / f"{k}.dcm", np.zeros(img.shape), ipp=(0, 0, 2.0 * k), series_uid=uid, intercept=-1024.0
        )
        ds.file_meta.TransferSyntaxUID = JPEGBaseline8Bit
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
        ds.PixelData = encapsulate([buf.getvalue()])
        ds["PixelData"].VR = "OB"
        ds.save_as(folder / f"{k}.dcm", enforce_file_format=True)
    values = open_volume(ingest(folder, tmp_path / "s.zarr")).values
    for k in range(3):
        assert np.abs(values[k].astype(int) - (reference.astype(int) - 1024)).max() <= 1


@pytest.mark.parametrize("codec", ["RLE", "JPEG 2000"])
def test_missing_decoder_names_the_package(tmp_path, monkeypatch, codec):
    from pydicom.pixels.decoders.base import Decoder
    from pydicom.uid import JPEG2000Lossless

    if codec == "JPEG 2000":
        pytest.importorskip("openjpeg", reason="needs pylibjpeg-openjpeg to write the test files")
    hu = _unique_hu((3, 64, 48))
    paths = write_series(tmp_path / "s", hu)
    _compress_series(paths, RLELossless if codec == "RLE" else JPEG2000Lossless)
    # as on a machine without the decoder packages: pydicom reports no decoder available
    monkeypatch.setattr(Decoder, "is_available", property(lambda self: False))
    _refused(
        tmp_path,
        tmp_path / "s",
        rf"^{codec} pixel data needs a decoder: pip install 'ctc-cad\[dicom-codecs\]'$",
    )


# ---------------------------------------------------------------- NIfTI ids from the content


def test_nifti_ids_come_from_the_content_not_the_name(tmp_path):
    aff = np.diag([0.7, 0.7, 1.5, 1.0])
    for d, seed in (("a", 1), ("b", 2)):
        (tmp_path / d).mkdir()
        nib.save(nib.Nifti1Image(_unique_hu((4, 5, 6), seed=seed), aff), tmp_path / d / "scan.nii.gz")
    shutil.copy(tmp_path / "a" / "scan.nii.gz", tmp_path / "renamed.nii.gz")
    nib.save(
        nib.Nifti1Image(_unique_hu((4, 5, 6), seed=1), np.diag([0.7, 0.7, 2.0, 1.0])), tmp_path / "hdr.nii.gz"
    )
    ids = {
        name: read_attrs(ingest(tmp_path / name, tmp_path / f"{n}.zarr"))["patient_id"]
        for n, name in enumerate(["a/scan.nii.gz", "b/scan.nii.gz", "renamed.nii.gz", "hdr.nii.gz"])
    }
    assert ids["a/scan.nii.gz"] != ids["b/scan.nii.gz"]  # same name, different scans
    assert ids["a/scan.nii.gz"] == ids["renamed.nii.gz"]  # same scan, another name
    assert ids["a/scan.nii.gz"] != ids["hdr.nii.gz"]  # same voxels, other geometry
    assert all(len(v) == 16 for v in ids.values())
    meta = json.loads((tmp_path / "0.zarr" / "zarr.json").read_text())
    assert "scan" not in json.dumps(meta["attributes"]["ctc_cad"])
