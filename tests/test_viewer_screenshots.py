"""The pure helpers of benchmarks/viewer_screenshots.py (the script's viewers, napari and PyVista,
are not installed in CI; these parts need only the project's own dependencies)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ctc_cad.storage.dicom_sr import write_structured_report
from ctc_cad.storage.viewers import write_napari_points, zyx_to_lps_linear

_BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
_spec = importlib.util.spec_from_file_location("viewer_screenshots", _BENCH / "viewer_screenshots.py")
vs = importlib.util.module_from_spec(_spec)
sys.modules["viewer_screenshots"] = vs
_spec.loader.exec_module(vs)


def _row(k, method, n, polyp=None):
    return {
        "candidate_id": f"D-{method}-{k:03d}",
        "method": method,
        "z": 10.0 + k,
        "y": -2.5 * k,
        "x": 3.0,
        "n_vertices": n,
        "area_mm2": 1.5 * n,
        "equivalent_diameter_mm": 2.0,
        "mean_H": -0.1,
        "mean_SI": 0.2,
        "polyp_id": polyp,
    }


def test_pick_candidate_prefers_a_true_polyp_then_size(tmp_path):
    rows = [
        _row(0, "kernel", 500),
        _row(1, "two-stage", 90),
        _row(2, "two-stage", 40, "P-01"),
        _row(3, "two-stage", 60, "P-02"),
    ]
    write_napari_points(tmp_path / "points.csv", rows)
    pts = vs.read_points(tmp_path / "points.csv")
    assert vs.pick_candidate(pts, "two-stage")["candidate_id"] == "D-two-stage-003"  # truth, most vertices
    assert vs.pick_candidate(pts, "kernel")["candidate_id"] == "D-kernel-000"  # no truth: the biggest
    assert float(vs.pick_candidate(pts, "two-stage")["axis-0"]) == 13.0  # z of the volume frame
    with pytest.raises(ValueError, match="method: no detected candidate of 'patch'"):
        vs.pick_candidate(pts, "patch")


def test_slice_index_rounds_and_clips():
    assert vs.slice_index(38.0, origin=-18.0, spacing=1.25, n=93) == 45  # 44.8 -> 45
    assert vs.slice_index(-100.0, origin=-18.0, spacing=1.25, n=93) == 0
    assert vs.slice_index(1e6, origin=-18.0, spacing=1.25, n=93) == 92
    with pytest.raises(ValueError, match="spacing"):
        vs.slice_index(0.0, origin=0.0, spacing=0.0, n=3)


@pytest.mark.parametrize("affine", [None, "oblique"])
def test_lps_to_zyx_inverts_the_viewer_files_map(affine):
    attrs = {"spacing": [1.25, 0.7, 0.8], "origin": [-123.4, 5.0, -7.5]}
    if affine == "oblique":
        c, s = np.cos(0.3), np.sin(0.3)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, -1.0]])  # rotation and a reflection
        A = np.eye(4)
        A[:3, :3] = R * np.array(attrs["spacing"])
        A[:3, 3] = [10.0, -20.0, 30.0]
        attrs["lps_affine"] = A.ravel().tolist()
    zyx = np.random.default_rng(0).uniform(-50, 50, size=(7, 3))
    M, t = zyx_to_lps_linear(attrs)
    np.testing.assert_allclose(vs.lps_to_zyx(attrs, zyx @ M.T + t), zyx, atol=1e-9)
    if affine is None:  # no affine: (x, y, z) LPS is (x, y, z) of the volume frame
        np.testing.assert_array_equal(vs.lps_to_zyx(attrs, [[1.0, 2.0, 3.0]]), [[3.0, 2.0, 1.0]])


def test_replace_block_keeps_the_markers_and_the_rest():
    page = "a\n<!-- sr-tree -->\nold\nlines\n<!-- /sr-tree -->\nb\n"
    out = vs.replace_block(page, "sr-tree", "new\n")
    assert out == "a\n<!-- sr-tree -->\nnew\n<!-- /sr-tree -->\nb\n"
    assert vs.replace_block(out, "sr-tree", "new") == out  # idempotent
    with pytest.raises(ValueError, match="no <!-- other -->"):
        vs.replace_block(page, "other", "x")
    with pytest.raises(ValueError):
        vs.replace_block("<!-- /sr-tree --> <!-- sr-tree -->", "sr-tree", "x")


def test_sr_text_lists_every_candidate_of_a_written_report(tmp_path):
    frame = {
        "dataset_id": "abc-supine",
        "patient_id": "0123456789abcdef",
        "study_instance_uid": "1.2.3.4.5",
        "series_instance_uid": "1.2.3.4.5.6",
        "frame_of_reference_uid": "1.2.3.4.5.7",
        "sop_instance_uids": [f"1.2.3.4.5.6.{k + 1}" for k in range(3)],
    }
    rows = [
        {
            "candidate_id": f"abc-supine-{m}-{k:03d}",
            "method": m,
            "lps_x": -12.5 + k,
            "lps_y": 45.25,
            "lps_z": -123.375,
            "equivalent_diameter_mm": 3.25 + k,
            "area_mm2": 16.5 + k,
        }
        for m in ("kernel", "two-stage")
        for k in range(2)
    ]
    write_structured_report(tmp_path / "sr.dcm", frame, rows, version="9.9")
    text = vs.sr_text(tmp_path / "sr.dcm")
    lines = text.splitlines()
    assert lines[0].startswith("Comprehensive 3D SR Storage, series 900")
    assert lines[1] == "CONTAINER (Imaging Measurement Report)"
    assert text.count("CONTAINER (Measurement Group)") == 4
    for r in rows:
        assert f"(Tracking Identifier) = '{r['candidate_id']}'" in text
        assert f"(Diameter) = {r['equivalent_diameter_mm']:g} mm" in text
        assert f"POINT ({r['lps_x']:.2f}, 45.25, -123.38) in 1.2.3.4.5.7" in text
    assert "(Algorithm Name) = 'ctc-cad two-stage'" in text
    # children are indented below their container
    i = lines.index("    CONTAINS CONTAINER (Measurement Group)")
    assert lines[i + 1].startswith("      HAS OBS CONTEXT TEXT (Tracking Identifier)")
    short = vs.sr_text(tmp_path / "sr.dcm", max_groups=1)
    assert short.count("CONTAINER (Measurement Group)") == 1
    assert "... 3 more Measurement Group(s), 4 in all" in short
    assert "abc-supine-kernel-000" in short and "abc-supine-two-stage-001" not in short


def test_save_small_png_limits_width_and_uses_a_palette(tmp_path):
    rgb = np.zeros((300, 1600, 4), np.uint8)
    rgb[:, :800, 0] = 255
    path = vs.save_small_png(rgb, tmp_path / "a.png")
    img = Image.open(path)
    assert img.size == (1000, 188) and img.mode == "P"
    back = np.asarray(img.convert("RGB"))
    assert back[0, 0, 0] == 255 and back[0, -1, 0] == 0
    small = vs.save_small_png(rgb[:50, :400], tmp_path / "b.png")
    assert Image.open(small).size == (400, 50)  # never enlarged
