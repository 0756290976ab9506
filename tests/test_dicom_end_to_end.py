"""A DICOM series with 1.25 mm slices from a fractional table position, longer than three
100 mm chunks, ingested and run end to end: a curvature row for every mesh vertex, the chunked
kernel curvature equal to the unchunked one, and candidates that land on the right voxel in the
patient frame as pydicom computes it."""

import numpy as np
import pydicom
import pytest
from scipy import ndimage
from test_ingest import write_series

from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import open_volume, read_attrs
from ctc_cad.tasks.pipeline import surface_curvature
from ctc_cad.workflows.cohort import run_cohort
from ctc_cad.workflows.ingest import ingest

SPACING = (1.25, 0.9, 0.9)
ORIGIN_LPS = (-25.0, -30.5, -123.375)  # IPP of the first slice: a fractional table position


def _capsule_phantom(n_slices=260, n_xy=56):
    """Soft tissue with an air capsule along z (radius 7 mm) and a 3 mm polyp on its wall."""
    dz, dy, dx = SPACING
    z, y, x = np.meshgrid(np.arange(n_slices) * dz, np.arange(n_xy) * dy, np.arange(n_xy) * dx, indexing="ij")
    cy = cx = (n_xy - 1) * dy / 2
    r = np.hypot(y - cy, x - cx)
    z0, z1 = 12.0, (n_slices - 1) * dz - 12.0
    zc = np.clip(z, z0, z1)
    inside = np.sqrt(r**2 + (z - zc) ** 2) < 7.0
    polyp = np.sqrt((z - 170.0) ** 2 + (y - cy) ** 2 + (x - (cx + 7.0)) ** 2) < 3.0
    hu = np.where(inside & ~polyp, -1000.0, 40.0)
    hu = ndimage.gaussian_filter(hu, sigma=(0.6, 0.8, 0.8))
    return np.round(hu).astype(np.int16)


@pytest.fixture(scope="module")
def dicom_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("dicom")
    hu = _capsule_phantom()
    paths = write_series(root / "series", hu, spacing=SPACING, origin_lps=ORIGIN_LPS)
    (root / "data").mkdir()
    store = ingest(root / "series", root / "data" / "case_supine.zarr", dataset_id="case_supine")
    out = root / "out"
    # the paper's filter decides what is detected: these tests check the viewer files and the
    # SR against candidates.csv, whatever decides (the shipped model may detect nothing in this
    # small crop)
    summary = run_cohort([root / "data"], out, methods="kernel,two-stage", progress=False, model=None)
    return store, paths, out, summary


def test_every_vertex_has_a_curvature_row(dicom_run):
    store, paths, out, summary = dicom_run
    assert summary["n_failed"] == 0, summary["datasets"]
    attrs = read_attrs(store)
    assert attrs["spacing"][0] == pytest.approx(1.25) and attrs["origin"][0] == pytest.approx(-123.375)
    assert (attrs["shape"][0] - 1) * attrs["spacing"][0] > 300.0  # longer than three 100 mm chunks
    record = rs.read_completion(out / "case_supine")
    assert record["n_chunks"] >= 4
    ds = rs.read_curvature(out / "case_supine")
    mesh = rs.load_mesh(out / "case_supine")
    assert ds.sizes["vertex"] == len(mesh["verts"]) == record["n_vertices"] > 1000
    # whole planes of vertices sit exactly on slice planes z = origin + k * 1.25
    k = (mesh["verts"][:, 0] - attrs["origin"][0]) / attrs["spacing"][0]
    assert np.count_nonzero(k == np.round(k)) > 0.3 * len(k)
    for est in ("kernel", "two-stage"):
        assert np.isfinite(ds["H"].sel(estimator=est).values).mean() > 0.95
    # chunked == unchunked (kernel: cheap to recompute on the whole volume)
    vol = open_volume(store)
    ref = surface_curvature(vol.values, spacing=attrs["spacing"], origin=attrs["origin"], methods="kernel")
    np.testing.assert_array_equal(np.stack([ds["z"], ds["y"], ds["x"]], axis=1), ref["verts"])
    for key in ("k1", "k2", "H", "K"):
        np.testing.assert_allclose(
            ds[key].sel(estimator="kernel").values, ref["kernel"][key], rtol=1e-9, atol=1e-12, equal_nan=True
        )
    # the closed capsule has no open boundary
    assert int(ds["near_boundary"].sum()) == 0


def test_candidates_land_on_their_voxel_in_the_patient_frame(dicom_run):
    store, paths, out, _ = dicom_run
    rows = rs.read_candidates(out / "case_supine")
    assert rows, "the 3 mm polyp gave no candidate"
    assert len({r["candidate_id"] for r in rows}) == len(rows)
    polyp = np.array([ORIGIN_LPS[0] + 27.5 * 0.9 + 7.0, ORIGIN_LPS[1] + 27.5 * 0.9, ORIGIN_LPS[2] + 170.0])
    near_polyp = 0
    for r in rows:
        k, j, i = int(r["voxel_z"]), int(r["voxel_y"]), int(r["voxel_x"])
        ds = pydicom.dcmread(paths[k])
        ipp = np.array([float(v) for v in ds.ImagePositionPatient])
        iop = np.array([float(v) for v in ds.ImageOrientationPatient])
        dy, dx = (float(v) for v in ds.PixelSpacing)
        voxel_lps = ipp + i * dx * iop[:3] + j * dy * iop[3:]  # pixel (row j, column i)
        lps = np.array([float(r["lps_x"]), float(r["lps_y"]), float(r["lps_z"])])
        assert np.all(np.abs(lps - voxel_lps) <= np.array([dx, dy, 1.25]) / 2 + 1e-6)
        near_polyp += np.linalg.norm(lps - polyp) < 4.0
    assert near_polyp >= 1


def test_viewer_files_agree_with_candidates_in_the_patient_frame(dicom_run):
    """mesh.ply's candidate labels sit where candidates.csv's LPS says (the map is affine, so a
    cluster's LPS centroid is the LPS of its centroid); the markups hold the detected ones."""
    import json

    import meshio

    from ctc_cad.tasks.candidates import detected_rows, is_paper_rule

    store, _, out, _ = dicom_run
    folder = out / "case_supine"
    rows = rs.read_candidates(folder)
    m = meshio.read(folder / "mesh.ply")
    assert len(m.points) == rs.read_completion(folder)["n_vertices"]
    n_caps = 0
    for est, token in (("kernel", "kernel"), ("two-stage", "two_stage")):
        mine = [r for r in rows if r["method"] == est and is_paper_rule(r)]
        caps = [r for r in rows if r["method"] == est and not is_paper_rule(r)]
        # candidate_<est> labels the paper's clusters, cap_candidate_<est> the cap rule's
        for key, group in ((f"candidate_{token}", mine), (f"cap_candidate_{token}", caps)):
            label = m.point_data[key]
            assert label.max() == len(group) - 1
            for r in group:
                k = int(r["candidate_id"].rsplit("-", 1)[1])
                assert np.count_nonzero(label == k) == int(r["n_vertices"])
                centroid = m.points[label == k].mean(axis=0)
                np.testing.assert_allclose(
                    centroid, [float(r[c]) for c in ("lps_x", "lps_y", "lps_z")], atol=1e-6
                )
        n_caps += len(caps)
        doc = json.loads((folder / f"case_supine.{token}.mrk.json").read_text())
        cps = doc["markups"][0]["controlPoints"]
        assert [c["label"] for c in cps] == [r["candidate_id"] for r in detected_rows(mine)]
        for c, r in zip(cps, detected_rows(mine), strict=True):
            np.testing.assert_allclose(c["position"], [float(r[k]) for k in ("lps_x", "lps_y", "lps_z")])
    assert any(int(r["n_vertices"]) >= 9 for r in rows), "nothing detected: the test would be vacuous"
    assert n_caps, "no cap-rule candidate: the cap labels would go untested"


def test_dicom_sr_points_are_the_detected_candidates(dicom_run):
    """sr.dcm of a DICOM input: read back by highdicom, one SCOORD3D point per detected
    candidate at candidates.csv's LPS, in the series' frame of reference, citing its slices."""
    import highdicom as hd

    from ctc_cad.tasks.candidates import detected_rows

    store, paths, out, _ = dicom_run
    folder = out / "case_supine"
    attrs = read_attrs(store)
    detected = detected_rows(rs.read_candidates(folder))
    assert detected and rs.read_completion(folder)["viewer_files"]["sr"] == "written"
    ds = pydicom.dcmread(folder / "sr.dcm")
    src = pydicom.dcmread(paths[0])
    assert ds.StudyInstanceUID == src.StudyInstanceUID == attrs["study_instance_uid"]
    assert ds.PatientID == attrs["patient_id"] != src.PatientID and str(ds.PatientName) == ""
    series = ds.CurrentRequestedProcedureEvidenceSequence[0].ReferencedSeriesSequence[0]
    assert series.SeriesInstanceUID == src.SeriesInstanceUID
    cited = [s.ReferencedSOPInstanceUID for s in series.ReferencedSOPSequence]
    assert sorted(cited) == sorted(
        str(pydicom.dcmread(p, stop_before_pixels=True).SOPInstanceUID) for p in paths.values()
    )
    groups = hd.sr.srread(folder / "sr.dcm").content.get_planar_roi_measurement_groups()
    assert [g.tracking_identifier for g in groups] == [r["candidate_id"] for r in detected]
    for g, r in zip(groups, detected, strict=True):
        assert g.roi.frame_of_reference_uid == src.FrameOfReferenceUID
        np.testing.assert_allclose(
            g.roi.value[0], [float(r[k]) for k in ("lps_x", "lps_y", "lps_z")], atol=1e-4
        )
