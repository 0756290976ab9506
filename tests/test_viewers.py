"""Viewer files (storage/viewers.py) on analytic meshes, read back by their own libraries: the PLY
by meshio, the markups as Slicer's schema lays them out, the napari CSV by napari's column rule."""

import csv
import json

import meshio
import numpy as np
import pytest
import trimesh

from ctc_cad.storage import viewers as vw
from ctc_cad.storage.ingest import zyx_mm_to_lps
from ctc_cad.tasks.candidates import DETECTION_MIN_VERTICES, detected_rows

SPACING = [1.25, 0.7, 0.8]
ORIGIN = [-120.0, 10.0, -30.0]


def _affine(axes_lps, spacing, origin_lps):
    """lps_affine as ingest builds it: column k = unit axis k (rows of axes_lps) * spacing[k]."""
    A = np.eye(4)
    A[:3, :3] = (np.asarray(axes_lps, float) * np.asarray(spacing, float)[:, None]).T
    A[:3, 3] = origin_lps
    return A.tolist()


def _rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


# supine axial (z = slice normal = +S, y = +P (columns), x = +L (rows)), prone (y, x flipped),
# an oblique proper rotation and an oblique reflection, and no affine at all (synthetic)
FRAMES = {
    "synthetic": None,
    "axial": _affine([[0, 0, 1], [0, 1, 0], [1, 0, 0]], SPACING, [5.0, -3.0, 7.0]),
    "prone": _affine([[0, 0, 1], [0, -1, 0], [-1, 0, 0]], SPACING, [5.0, -3.0, 7.0]),
    "oblique": _affine(_rotation(1), SPACING, [1.0, 2.0, 3.0]),
    "oblique-reflected": _affine(_rotation(2) * [[1], [1], [-1]], SPACING, [1.0, 2.0, 3.0]),
}


def _air_ball(radius=6.0, centre=(-100.0, 20.0, -20.0)):
    """An air ball in tissue as the pipeline stores it: (z, y, x) mm, faces wound so that
    cross(v1 - v0, v2 - v0) points into the lumen (toward the centre), normals likewise."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    verts = np.asarray(s.vertices) + centre
    faces = np.asarray(s.faces)[:, ::-1]  # icosphere faces face outward; the lumen is inside
    normals = -np.asarray(s.vertices) / radius
    return verts, faces, normals


def _frame(name):
    out = {"dataset_id": "case", "spacing": SPACING, "origin": ORIGIN}
    if FRAMES[name] is not None:
        out["lps_affine"] = FRAMES[name]
    return out


def _face_normals(v, f):
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


@pytest.mark.parametrize("name", list(FRAMES))
def test_ply_positions_winding_and_properties(tmp_path, name):
    verts, faces, normals = _air_ball()
    assert (np.einsum("ij,ij->i", _face_normals(verts, faces), normals[faces].mean(axis=1)) > 0).all()
    frame = _frame(name)
    nv = len(verts)
    rng = np.random.default_rng(0)
    label = np.full(nv, -1)
    label[:40] = 0
    label[40:60] = 1
    per_vertex = {
        "kernel": {"H": rng.normal(size=nv), "K": rng.normal(size=nv), "SI": rng.random(nv), "label": label},
        "two-stage@4/3": {"H": np.full(nv, np.nan), "K": np.zeros(nv), "SI": np.ones(nv), "label": -label},
    }
    written = vw.write_viewer_files(
        tmp_path,
        frame=frame,
        mesh={"verts": verts, "faces": faces, "normals": normals},
        per_vertex=per_vertex,
        detected=[],
        near_boundary=np.arange(nv) % 2 == 0,
    )
    assert set(written["files"]) == {
        "mesh.ply",
        "mesh.vtk",
        "points.csv",
        "case.kernel.mrk.json",
        "case.two_stage_4_3.mrk.json",
    }
    assert written["sr"] == "not a DICOM input" and not (tmp_path / "sr.dcm").exists()
    head = (tmp_path / "mesh.ply").read_bytes()[:2000]
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\ncomment SPACE=LPS\n")  # as Slicer reads it
    assert b"comment estimator two_stage_4_3 = two-stage@4/3\n" in head and b"meshio" not in head
    m = meshio.read(tmp_path / "mesh.ply")
    f = m.cells_dict["triangle"]
    # positions: the store's affine on the fractional voxel index (or x, y, z without one)
    expect = verts[:, ::-1] if FRAMES[name] is None else zyx_mm_to_lps(frame, verts)
    np.testing.assert_allclose(m.points, expect, rtol=0, atol=1e-9)
    # same triangles (as vertex sets), wound so the right-hand normal still points into the lumen
    assert sorted(map(sorted, f.tolist())) == sorted(map(sorted, faces.tolist()))
    n_lps = np.stack([m.point_data[k] for k in ("nx", "ny", "nz")], axis=1).astype(float)
    M, _ = vw.zyx_to_lps_linear(frame)
    mapped = normals @ np.linalg.inv(M)
    mapped /= np.linalg.norm(mapped, axis=1, keepdims=True)
    np.testing.assert_allclose(n_lps, mapped, atol=1e-6)
    fn = _face_normals(m.points, f)
    assert (np.einsum("ij,ij->i", fn, mapped[f].mean(axis=1)) > 0).all()
    # and the lumen normals point at the ball's centre in LPS too
    centre = m.points.mean(axis=0)
    assert (np.einsum("ij,ij->i", n_lps, centre - m.points) > 0).all()
    pd = m.point_data
    np.testing.assert_allclose(pd["H_kernel"], per_vertex["kernel"]["H"].astype(np.float32))
    np.testing.assert_array_equal(pd["candidate_kernel"], label)
    assert pd["candidate_kernel"].dtype == np.int32 and pd["SI_two_stage_4_3"].dtype == np.float32
    assert np.isnan(pd["H_two_stage_4_3"]).all()
    np.testing.assert_array_equal(pd["near_boundary"], (np.arange(nv) % 2 == 0).astype(np.uint8))
    # mesh.vtk: the same mesh and arrays (meshio reads it back), titled SPACE=LPS for Slicer
    assert (tmp_path / "mesh.vtk").read_bytes().split(b"\n")[1].startswith(b"SPACE=LPS ")
    v = meshio.read(tmp_path / "mesh.vtk")
    np.testing.assert_array_equal(v.points, m.points)
    np.testing.assert_array_equal(v.cells_dict["triangle"], f)
    np.testing.assert_allclose(v.point_data["Normals"], n_lps)
    for key in pd:
        if key not in ("nx", "ny", "nz"):
            np.testing.assert_array_equal(v.point_data[key], pd[key])


def test_vtk_reads_what_paraview_and_slicer_get(tmp_path):
    """VTK itself (ParaView's and Slicer's reader) on both files: the PLY gives positions and
    normals only, the legacy VTK file every per-vertex array."""
    vtk = pytest.importorskip("vtk")  # the 'peers' extra
    from vtk.util.numpy_support import vtk_to_numpy

    verts, faces, normals = _air_ball()
    nv = len(verts)
    label = np.arange(nv) % 3 - 1
    per_vertex = {
        "kernel": {"H": np.linspace(-1, 1, nv), "K": np.zeros(nv), "SI": np.ones(nv), "label": label}
    }
    mesh = {"verts": verts, "faces": faces, "normals": normals}
    vw.write_viewer_files(tmp_path, frame=_frame("axial"), mesh=mesh, per_vertex=per_vertex, detected=[])
    r = vtk.vtkDataSetReader()
    r.SetFileName(str(tmp_path / "mesh.vtk"))
    r.Update()
    out = r.GetOutput()
    assert out.GetNumberOfPoints() == nv and out.GetNumberOfCells() == len(faces)
    got = out.GetPointData()
    np.testing.assert_allclose(vtk_to_numpy(got.GetArray("H_kernel")), per_vertex["kernel"]["H"], rtol=1e-6)
    np.testing.assert_array_equal(vtk_to_numpy(got.GetArray("candidate_kernel")), label)
    ply = vtk.vtkPLYReader()
    ply.SetFileName(str(tmp_path / "mesh.ply"))
    ply.Update()
    lps = zyx_mm_to_lps(_frame("axial"), verts)
    np.testing.assert_allclose(vtk_to_numpy(ply.GetOutput().GetPoints().GetData()), lps, atol=1e-4)
    assert ply.GetOutput().GetPointData().GetArray("H_kernel") is None  # why mesh.vtk exists


def test_naive_swap_would_reverse_the_winding():
    verts, faces, normals = _air_ball()
    fn = _face_normals(verts[:, ::-1], faces)  # x, y, z without flipping
    assert (np.einsum("ij,ij->i", fn, normals[:, ::-1][faces].mean(axis=1)) < 0).all()


def _rows():
    return [
        {
            "candidate_id": f"case-kernel-{k:03d}",
            "method": "kernel",
            "z": 1.5 * k,
            "y": 2.0,
            "x": -3.0,
            "n_vertices": n,
            "mean_H": -0.2,
            "mean_SI": 0.4,
            "polyp_id": "P1" if k == 0 else "",
            "area_mm2": 12.5,
            "equivalent_diameter_mm": 2.8,
            "lps_x": -3.0 + k,
            "lps_y": 2.0,
            "lps_z": 1.5 * k,
        }
        for k, n in enumerate([30, 8, 9])
    ]


def test_detected_rows_is_the_paper_filter_or_a_classifier_verdict():
    rows = _rows()
    assert DETECTION_MIN_VERTICES == 9
    assert [r["candidate_id"][-3:] for r in detected_rows(rows)] == ["000", "002"]
    as_read = [{k: str(v) for k, v in r.items()} for r in rows]  # candidates.csv read back: strings
    assert [r["n_vertices"] for r in detected_rows(as_read, min_vertices=10)] == ["30"]
    verdict = [dict(r, detected=d) for r, d in zip(rows, ["false", "1", ""], strict=True)]
    assert [r["candidate_id"][-3:] for r in detected_rows(verdict)] == ["001", "002"]
    with pytest.raises(ValueError, match="min_vertices"):
        detected_rows(rows, min_vertices=0)


def test_slicer_markups_structure(tmp_path):
    rows = detected_rows(_rows())
    vw.write_slicer_markups(tmp_path / "a.mrk.json", rows, name="case kernel")
    doc = json.loads((tmp_path / "a.mrk.json").read_text())
    # the structure of Slicer's markups-schema-v1.0.3.json
    assert doc["@schema"].endswith("markups-schema-v1.0.3.json#")
    (mk,) = doc["markups"]
    assert mk["type"] == "Fiducial" and mk["coordinateSystem"] == "LPS" and mk["coordinateUnits"] == "mm"
    assert isinstance(mk["locked"], bool) and isinstance(mk["controlPoints"], list)
    cps = mk["controlPoints"]
    assert [c["label"] for c in cps] == [r["candidate_id"] for r in rows]
    assert len({c["id"] for c in cps}) == len(cps)
    for c, r in zip(cps, rows, strict=True):
        assert c["position"] == [r["lps_x"], r["lps_y"], r["lps_z"]]
        assert len(c["orientation"]) == 9 and c["positionStatus"] in ("undefined", "preview", "defined")
        assert isinstance(c["description"], str) and "12.5 mm2" in c["description"]
        assert "equivalent diameter 2.8 mm" in c["description"]
    assert "truth P1" in cps[0]["description"] and "truth" not in cps[1]["description"]
    bad = [dict(rows[0], lps_x="")]
    with pytest.raises(ValueError, match="LPS"):
        vw.slicer_markups(bad, name="x")


def test_napari_points_csv_follows_napari_column_rule(tmp_path):
    rows = detected_rows(_rows())
    vw.write_napari_points(tmp_path / "points.csv", rows)
    # napari_builtins.io.csv_to_layer_data: the header decides the layer type ('axis-0' and
    # 'axis-1' present and no shape columns: points), 'axis-*' columns are the coordinates in
    # order, a leading 'index' column is dropped, every other column is a property
    with open(tmp_path / "points.csv", newline="") as f:
        table = list(csv.reader(f))
    header, body = table[0], np.array(table[1:])
    assert {"axis-0", "axis-1"} <= set(header) and "shape-type" not in header
    assert header[0] == "index"
    axes = [c for c in header if c.startswith("axis-")]
    assert axes == ["axis-0", "axis-1", "axis-2"]
    data = body[:, [header.index(c) for c in axes]].astype(float)
    np.testing.assert_array_equal(data, [[r["z"], r["y"], r["x"]] for r in rows])
    props = {c: body[:, i] for i, c in enumerate(header) if not c.startswith("axis-") and i > 0}
    assert list(props["candidate_id"]) == [r["candidate_id"] for r in rows]
    assert props["n_vertices"].astype(int).tolist() == [30, 9]


def test_napari_own_reader_makes_a_points_layer(tmp_path):
    """napari's built-in CSV reader itself, where napari is installed (it is not a test
    dependency: Qt and vispy are heavy)."""
    io = pytest.importorskip("napari_builtins.io")
    rows = detected_rows(_rows())
    vw.write_napari_points(tmp_path / "points.csv", rows)
    data, meta, kind = io.csv_to_layer_data(str(tmp_path / "points.csv"), require_type="points")
    assert kind == "points"
    np.testing.assert_array_equal(data, [[r["z"], r["y"], r["x"]] for r in rows])
    assert list(meta["properties"]["candidate_id"]) == [r["candidate_id"] for r in rows]
    assert meta["properties"]["n_vertices"].tolist() == [30, 9]
    assert "index" not in meta["properties"]
