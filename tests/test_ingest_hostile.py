"""Hostile and damaged inputs at ingest: what --overwrite may replace, sizes that lie, sheared
grids, ids that would escape --out. Each bad input: one line, exit 2, no store, no temporary."""

import gzip
import os
import tracemalloc

import nibabel as nib
import numpy as np
import pytest
from pydicom.uid import generate_uid
from test_ingest import (  # noqa: F401  (site_key_dir: autouse fixture, a temporary site key)
    _hu_volume,
    _no_leftovers,
    _refused,
    site_key_dir,
    write_series,
    write_slice,
)

from ctc_cad.storage.ingest import is_ctc_cad_store, max_input_bytes, validate_dataset_id
from ctc_cad.storage.volume import open_volume
from ctc_cad.workflows.cli import main
from ctc_cad.workflows.ingest import ingest


def _cli_refuses(capsys, argv, match):
    assert main(["ingest", *map(str, argv)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ctc-cad: error: "), err
    assert match in err, err


def _tree(folder):
    return sorted(
        (str(p.relative_to(folder)), p.read_bytes() if p.is_file() else b"") for p in folder.rglob("*")
    )


# ---------------------------------------------------------------- --overwrite


def test_overwrite_never_replaces_the_input_or_a_foreign_folder(tmp_path, capsys):
    hu = _hu_volume((3, 4, 5))
    write_series(tmp_path / "dicom", hu)
    before = _tree(tmp_path / "dicom")
    with pytest.raises(ValueError, match="would replace the input"):
        ingest(tmp_path / "dicom", tmp_path / "dicom", overwrite=True)
    _cli_refuses(capsys, [tmp_path / "dicom", tmp_path / "dicom", "--overwrite"], "would replace the input")
    # another DICOM folder, a user's folder, a plain file: none is a ctc-cad store
    write_series(tmp_path / "other_dicom", hu)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("years of work")
    (tmp_path / "file.zarr").write_text("not a store")
    (tmp_path / "fake.zarr").mkdir()
    (tmp_path / "fake.zarr" / "zarr.json").write_text(
        '{"zarr_format": 3, "node_type": "group", "attributes": {}}'
    )
    for target in ("other_dicom", "mine", "file.zarr", "fake.zarr"):
        snapshot = _tree(tmp_path / target) if (tmp_path / target).is_dir() else None
        with pytest.raises(ValueError, match="is not a ctc-cad store; --overwrite only replaces"):
            ingest(tmp_path / "dicom", tmp_path / target, overwrite=True)
        if snapshot is not None:
            assert _tree(tmp_path / target) == snapshot
    assert (tmp_path / "file.zarr").read_text() == "not a store"
    _cli_refuses(capsys, [tmp_path / "dicom", tmp_path / "mine", "--overwrite"], "is not a ctc-cad store")
    assert _tree(tmp_path / "dicom") == before
    # a symlink to a real store is not replaced either (the link could point anywhere)
    store = ingest(tmp_path / "dicom", tmp_path / "s.zarr")
    (tmp_path / "link.zarr").symlink_to(store)
    with pytest.raises(ValueError, match="is not a ctc-cad store"):
        ingest(tmp_path / "dicom", tmp_path / "link.zarr", overwrite=True)
    # a ctc-cad store is replaced
    assert is_ctc_cad_store(store) and not is_ctc_cad_store(tmp_path / "dicom")
    np.save(tmp_path / "v.npy", hu + 7)
    ingest(tmp_path / "v.npy", store, spacing=(1, 1, 1), overwrite=True)
    np.testing.assert_array_equal(open_volume(store).values, hu + 7)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]


def test_input_inside_the_store_is_never_replaced(tmp_path):
    store = tmp_path / "s.zarr"
    write_series(store / "dicom", _hu_volume((3, 4, 5)))
    (store / "zarr.json").write_text(
        '{"zarr_format": 3, "node_type": "group", "attributes": {"ctc_cad": {"dataset_id": "s"}}}'
    )
    with pytest.raises(ValueError, match="would replace the input"):
        ingest(store / "dicom", store, overwrite=True)
    assert len(list((store / "dicom").iterdir())) == 3


# ---------------------------------------------------------------- sizes that lie


def test_dicom_rows_columns_beyond_the_pixel_data(tmp_path, capsys):
    folder = tmp_path / "s"
    folder.mkdir()
    uid = generate_uid()
    for k in range(3):
        write_slice(
            folder / f"{k}.dcm",
            np.zeros((4, 5)),
            ipp=(0, 0, k),
            series_uid=uid,
            extra={"Rows": 65535, "Columns": 65535},
        )
    tracemalloc.start()
    try:
        _refused(
            tmp_path,
            folder,
            r"^0.dcm: Rows x Columns 65535 x 65535 at 16 bits need 8 GiB of pixel data, the file holds 40 bytes$",
        )
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20  # refused from the header, nothing of the declared size allocated
    _cli_refuses(capsys, [folder, tmp_path / "o.zarr"], "Rows x Columns 65535 x 65535")
    assert _no_leftovers(tmp_path)


def test_dicom_series_above_the_cap(tmp_path, monkeypatch, capsys):
    write_series(tmp_path / "s", _hu_volume((4, 64, 64)))  # 32 KiB of pixels
    _refused(
        tmp_path,
        tmp_path / "s",
        r"^series of 4 slices declares 32 KiB of pixel data, above the 16 KiB cap",
        max_gib=2**-16,
    )
    monkeypatch.setenv("CTC_CAD_MAX_GIB", str(2**-16))
    _cli_refuses(
        capsys, [tmp_path / "s", tmp_path / "o.zarr"], "cap (raise it with --max-gib or CTC_CAD_MAX_GIB)"
    )
    monkeypatch.delenv("CTC_CAD_MAX_GIB")
    _cli_refuses(capsys, [tmp_path / "s", tmp_path / "o.zarr", "--max-gib", str(2**-16)], "above the")
    assert main(["ingest", str(tmp_path / "s"), str(tmp_path / "o.zarr"), "--max-gib", "0.001"]) == 0


def test_max_input_bytes(monkeypatch):
    assert max_input_bytes() == 2 * 2**30
    assert max_input_bytes(0.5) == 2**29
    monkeypatch.setenv("CTC_CAD_MAX_GIB", "3")
    assert max_input_bytes() == 3 * 2**30 and max_input_bytes(1) == 2**30
    for bad in ("lots", "-1", "0", "nan", "inf"):
        monkeypatch.setenv("CTC_CAD_MAX_GIB", bad)
        with pytest.raises(ValueError, match="CTC_CAD_MAX_GIB must be a"):
            max_input_bytes()
    with pytest.raises(ValueError, match="max_gib must be a positive"):
        max_input_bytes(-2)


def test_nifti_decompression_bomb_refused_before_allocation(tmp_path, monkeypatch, capsys):
    # a valid .nii.gz: 256 MiB of int16 zeros gzip to about 250 KiB
    hdr = nib.Nifti1Header()
    hdr.set_data_dtype(np.int16)
    hdr.set_data_shape((512, 512, 512))
    hdr["vox_offset"] = 352
    with gzip.open(tmp_path / "bomb.nii.gz", "wb", compresslevel=9) as gz:
        gz.write(hdr.binaryblock + b"\x00" * 4)
        zeros = bytes(2**24)
        for _ in range(16):
            gz.write(zeros)
    del zeros
    assert (tmp_path / "bomb.nii.gz").stat().st_size < 2**20
    assert nib.load(tmp_path / "bomb.nii.gz").shape == (512, 512, 512)
    tracemalloc.start()
    try:
        _refused(
            tmp_path,
            tmp_path / "bomb.nii.gz",
            r"declares 256 MiB of pixel data, above the 128 MiB cap",
            max_gib=0.125,
        )
        monkeypatch.setenv("CTC_CAD_MAX_GIB", "0.125")
        _refused(
            tmp_path,
            tmp_path / "bomb.nii.gz",
            r"above the 128 MiB cap \(raise it with --max-gib or CTC_CAD_MAX_GIB\)$",
        )
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20
    _cli_refuses(capsys, [tmp_path / "bomb.nii.gz", tmp_path / "o.zarr"], "above the 128 MiB cap")


def _nifti_header_only(path, shape, body=b"", *, gz=False):
    hdr = nib.Nifti1Header()
    hdr.set_data_dtype(np.int16)
    hdr.set_data_shape(shape)
    hdr["vox_offset"] = 352
    data = hdr.binaryblock + b"\x00" * 4 + body
    path.write_bytes(gzip.compress(data) if gz else data)


def test_nifti_sizes_that_lie(tmp_path):
    # a header declaring 27000^3 voxels (39 TiB): refused by the cap from the header alone
    _nifti_header_only(tmp_path / "huge.nii", (30000, 30000, 30000))
    _refused(
        tmp_path,
        tmp_path / "huge.nii",
        r"huge.nii \(30000 x 30000 x 30000 int16\) declares .* above the 2 GiB cap",
    )
    # 2 GiB declared (within the default cap) but only 1000 bytes present
    _nifti_header_only(tmp_path / "short.nii.gz", (1024, 1024, 1024), b"\x00" * 1000, gz=True)
    _refused(
        tmp_path,
        tmp_path / "short.nii.gz",
        r"short.nii.gz is truncated: its header declares 2 GiB of data, 1000 bytes are present",
    )
    _nifti_header_only(tmp_path / "short.nii", (64, 64, 64), b"\x01" * 5000)
    _refused(
        tmp_path,
        tmp_path / "short.nii",
        r"short.nii is truncated: its header declares 512 KiB of data, 4.88 KiB are present",
    )
    # a gzip cut short in the middle of its stream
    nib.save(nib.Nifti1Image(_hu_volume((16, 16, 16)), np.eye(4)), tmp_path / "cut.nii.gz")
    blob = (tmp_path / "cut.nii.gz").read_bytes()
    (tmp_path / "cut.nii.gz").write_bytes(blob[: len(blob) // 2])
    _refused(tmp_path, tmp_path / "cut.nii.gz", "cut.nii.gz is truncated")


def test_sheared_nifti_refused_like_gantry_tilt(tmp_path):
    aff = np.array([[0.7, 0, 0, 0], [0, 0.7, 0.3, 0], [0, 0, 1.5, 0], [0, 0, 0, 1.0]])  # k leans along y
    nib.save(nib.Nifti1Image(_hu_volume((6, 5, 4)), aff), tmp_path / "tilt.nii.gz")
    _refused(
        tmp_path,
        tmp_path / "tilt.nii.gz",
        r"NIfTI affine of tilt.nii.gz is sheared \(voxel axes j and k at 78.\d\d degrees",
    )
    # rounding noise in an orthogonal affine is not a shear
    aff = np.diag([0.7, 0.7, 1.5, 1.0])
    aff[1, 2] = 1e-6
    nib.save(nib.Nifti1Image(_hu_volume((6, 5, 4)), aff), tmp_path / "ok.nii.gz")
    assert open_volume(ingest(tmp_path / "ok.nii.gz", tmp_path / "ok.zarr")).shape == (4, 5, 6)


def test_npy_above_the_cap(tmp_path):
    np.save(tmp_path / "v.npy", np.zeros((8, 64, 64), np.float64))  # 256 KiB
    _refused(
        tmp_path,
        tmp_path / "v.npy",
        r"v.npy \(8, 64, 64\) declares 256 KiB",
        spacing=(1, 1, 1),
        max_gib=2**-14,
    )
    data = (tmp_path / "v.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(data[: len(data) // 2])
    _refused(tmp_path, tmp_path / "cut.npy", "cannot read .npy file cut.npy", spacing=(1, 1, 1))


# ---------------------------------------------------------------- ids that would escape --out


@pytest.mark.parametrize(
    "value",
    [
        ".",
        "..",
        "",
        "a/b",
        "../victim",
        "/abs",
        "a\nb",
        "abc\n",
        ".hidden",
        "-x",
        "_x",
        "x" * 129,
        ".s.tmp-" + "0" * 32,
        ".s.old-" + "a" * 32,
        None,
        5,
        "dé",
    ],
)
def test_bad_dataset_ids(value):
    with pytest.raises(ValueError, match="must be 1-128 characters"):
        validate_dataset_id(value)


def test_good_dataset_ids():
    for value in ("case-01", "A.b_c", "3f9b4d1962b236b8-supine", "x" * 128, "a..b"):
        assert validate_dataset_id(value) == value


@pytest.mark.parametrize("name", ["..zarr", ".zarr", ".hidden.zarr", "bad name.zarr", "x\ny.zarr"])
def test_store_names_that_give_no_valid_id(tmp_path, name, capsys):
    np.save(tmp_path / "v.npy", _hu_volume((3, 4, 5)))
    with pytest.raises(ValueError, match="does not give a valid dataset id; rename it or pass --id"):
        ingest(tmp_path / "v.npy", tmp_path / name, spacing=(1, 1, 1))
    assert sorted(os.listdir(tmp_path)) == ["v.npy"]
    # --id makes the same store name usable
    store = ingest(tmp_path / "v.npy", tmp_path / name, spacing=(1, 1, 1), dataset_id="case-1")
    assert open_volume(store).attrs["dataset_id"] == "case-1"


def test_bad_ids_on_the_command_line(tmp_path, capsys):
    np.save(tmp_path / "v.npy", _hu_volume((3, 4, 5)))
    for bad in ("..", "a\nb", ".v.tmp-" + "f" * 32):
        _cli_refuses(
            capsys, [tmp_path / "v.npy", tmp_path / "v.zarr", "--spacing", 1, 1, 1, "--id", bad], "dataset id"
        )
        _cli_refuses(
            capsys,
            [tmp_path / "v.npy", tmp_path / "v.zarr", "--spacing", 1, 1, 1, "--patient-id", bad],
            "patient id",
        )
    assert sorted(os.listdir(tmp_path)) == ["v.npy"]


# ---------------------------------------------------------------- fuzz: damaged DICOM headers

_FUZZ_ATTRS = {
    "Rows": [0, 1, 65535, -3, "abc", None],
    "Columns": [0, 7, 65535, "x", None],
    "BitsAllocated": [0, 1, 12, 64, "q", None],
    "PixelSpacing": [["0", "0"], ["-1", "0.7"], ["nan", "1"], ["1"], "inf\\1", None, ["1e308", "1e308"]],
    "ImageOrientationPatient": [
        ["1", "0", "0"],
        ["0"] * 6,
        ["nan"] * 6,
        ["1", "0", "0", "1", "0", "0"],
        None,
    ],
    "ImagePositionPatient": [["0", "0"], ["nan", "0", "0"], ["1e308", "0", "0"], None, "abc"],
    "RescaleSlope": ["0", "nan", "inf", "-1e30", "abc", None],
    "RescaleIntercept": ["nan", "1e30", "abc", None],
    "NumberOfFrames": ["0", "2", "-1", "abc"],
    "SamplesPerPixel": [0, 3, None],
    "SeriesInstanceUID": ["", "A" * 80, "1.2.3\n4", None],
    "Modality": ["", "ct", None],
    "PatientPosition": ["", "XYZ", None],
    "SliceThickness": ["nan", "-2", "abc", None],
}


def _set_raw(ds, keyword, value):
    from pydicom.datadict import dictionary_VR, tag_for_keyword

    tag = tag_for_keyword(keyword)
    if value is None:
        if keyword in ds:
            del ds[keyword]
        return
    from pydicom.dataelem import DataElement

    if isinstance(value, list):
        value = "\\".join(value)
    # bypass pydicom's value validation: write exactly what a broken file would hold
    raw = str(value).encode("latin-1")
    if len(raw) % 2:
        raw += b" "
    vr = dictionary_VR(tag)
    if vr in ("US", "SS", "UL"):
        try:
            ds[tag] = DataElement(tag, vr, int(value) & 0xFFFF if vr == "US" else int(value))
        except (ValueError, OverflowError):
            ds[tag] = DataElement(tag, "UN", raw)
    else:
        ds[tag] = DataElement(tag, vr, raw)


def _fuzz_case(data):
    import tempfile

    import pydicom
    from hypothesis import strategies as st

    with tempfile.TemporaryDirectory() as tmp:
        root = __import__("pathlib").Path(tmp)
        paths = write_series(root / "s", _hu_volume((3, 6, 5)), seed=1)
        k = data.draw(st.integers(0, 2), label="slice")
        if data.draw(st.booleans(), label="semantic"):
            ds = pydicom.dcmread(paths[k])
            keyword = data.draw(st.sampled_from(sorted(_FUZZ_ATTRS)), label="attribute")
            value = data.draw(st.sampled_from(_FUZZ_ATTRS[keyword]), label="value")
            try:
                _set_raw(ds, keyword, value)
                ds.save_as(paths[k], enforce_file_format=False)
            except Exception:
                return  # pydicom cannot even write it: not a file a scanner could hand us
        else:
            blob = bytearray(paths[k].read_bytes())
            # as a fraction: generated UIDs make the file length vary from run to run
            at = int(data.draw(st.floats(0, 1, exclude_max=True), label="offset") * len(blob))
            patch = data.draw(st.binary(min_size=1, max_size=8), label="bytes")
            blob[at : at + len(patch)] = patch
            paths[k].write_bytes(bytes(blob))
        store = root / "o.zarr"
        try:
            ingest(root / "s", store)
        except (ValueError, FileNotFoundError) as exc:
            msg = str(exc)
            assert msg.strip() and msg.isprintable(), repr(exc)
            assert not msg.startswith(("invalid literal", "could not convert")), repr(
                exc
            )  # ours, not Python's
            assert "AAAA" not in msg, msg  # a malformed value is never echoed
            assert not store.exists()
        else:
            assert open_volume(store).shape[1:] == (6, 5)
        assert not [p for p in os.listdir(root) if p.startswith(".")]


@pytest.mark.filterwarnings("ignore::UserWarning")  # pydicom warns while the test writes bad values
def test_fuzz_damaged_dicom_headers():
    """Any single damaged header value or byte run: ingest succeeds, or fails with one line, never a crash."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    # CI: 60 fixed examples (about 10 s); by hand: CTC_CAD_FUZZ_EXAMPLES=2000 for a longer, random run
    n = int(os.environ.get("CTC_CAD_FUZZ_EXAMPLES", "0"))
    fixed = n == 0

    @settings(
        max_examples=60 if fixed else n,
        derandomize=fixed,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        database=None,
    )
    @given(st.data())
    def run(data):
        _fuzz_case(data)

    run()


def _fuzz_nifti_case(data, *, gz: bool):
    import tempfile

    from hypothesis import strategies as st

    with tempfile.TemporaryDirectory() as tmp:
        root = __import__("pathlib").Path(tmp)
        path = root / ("v.nii.gz" if gz else "v.nii")
        img = nib.Nifti1Image(_hu_volume((5, 6, 4)), np.diag([0.7, 0.8, 1.5, 1.0]))
        img.header.set_slope_inter(1.0, -10.0)
        nib.save(img, root / "plain.nii")
        blob = bytearray((root / "plain.nii").read_bytes())
        (root / "plain.nii").unlink()
        # the 348-byte header is where lies live: dims, datatype, pixdim, vox_offset, scaling, affines
        at = int(data.draw(st.floats(0, 1, exclude_max=True), label="offset") * 352)
        patch = data.draw(st.binary(min_size=1, max_size=8), label="bytes")
        blob[at : at + len(patch)] = patch
        path.write_bytes(gzip.compress(bytes(blob)) if gz else bytes(blob))
        store = root / "o.zarr"
        try:
            ingest(path, store)
        except (ValueError, FileNotFoundError) as exc:
            msg = str(exc)
            assert msg.strip() and msg.isprintable(), repr(exc)
            assert not msg.startswith(("invalid literal", "could not convert")), repr(exc)
            assert not store.exists()
        else:
            assert len(open_volume(store).shape) == 3
        assert not [p for p in os.listdir(root) if p.startswith(".")]


@pytest.mark.parametrize("gz", [False, True])
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_fuzz_damaged_nifti_headers(gz):
    """Any overwritten byte run in a NIfTI header: ingest succeeds or fails with one line, bounded."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    n = int(os.environ.get("CTC_CAD_FUZZ_EXAMPLES", "0"))

    @settings(
        max_examples=40 if n == 0 else n,
        derandomize=n == 0,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        database=None,
    )
    @given(st.data())
    def run(data):
        _fuzz_nifti_case(data, gz=gz)

    run()
