"""DICOM SR (storage/dicom_sr.py): written with highdicom, read back with pydicom and highdicom."""

import highdicom as hd
import numpy as np
import pydicom
import pytest

from ctc_cad.storage.dicom_sr import sr_inputs_missing, structured_report, write_structured_report


def _frame(n=5):
    return {
        "dataset_id": "abc-supine",
        "patient_id": "0123456789abcdef",
        "study_instance_uid": "1.2.3.4.5",
        "series_instance_uid": "1.2.3.4.5.6",
        "frame_of_reference_uid": "1.2.3.4.5.7",
        "sop_instance_uids": [f"1.2.3.4.5.6.{k + 1}" for k in range(n)],
    }


def _rows():
    return [
        {
            "candidate_id": f"abc-supine-{m}-{k:03d}",
            "method": m,
            "lps_x": -12.3456789 + k,
            "lps_y": 45.5 - 2 * k,
            "lps_z": -123.375 + 0.1 * k,
            "equivalent_diameter_mm": 3.25 + k,
            "area_mm2": 16.6 + k,
        }
        for m in ("kernel", "two-stage")
        for k in range(2)
    ]


def test_sr_round_trip(tmp_path):
    frame, rows = _frame(), _rows()
    write_structured_report(tmp_path / "sr.dcm", frame, rows, version="9.9")
    ds = pydicom.dcmread(tmp_path / "sr.dcm")
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.88.34"  # Comprehensive 3D SR
    assert ds.file_meta.MediaStorageSOPClassUID == ds.SOPClassUID
    # the source study and series, and every slice, are referenced
    assert ds.StudyInstanceUID == frame["study_instance_uid"]
    (ev,) = ds.CurrentRequestedProcedureEvidenceSequence
    assert ev.StudyInstanceUID == frame["study_instance_uid"]
    (series,) = ev.ReferencedSeriesSequence
    assert series.SeriesInstanceUID == frame["series_instance_uid"]
    assert [s.ReferencedSOPInstanceUID for s in series.ReferencedSOPSequence] == frame["sop_instance_uids"]
    assert {s.ReferencedSOPClassUID for s in series.ReferencedSOPSequence} == {"1.2.840.10008.5.1.4.1.1.2"}
    assert ds.SeriesInstanceUID != frame["series_instance_uid"]  # a new series of its own
    # nothing identifying: the pseudonym only, names and patient/study dates empty
    assert ds.PatientID == frame["patient_id"]
    assert str(ds.PatientName) == "" and ds.PatientBirthDate == "" and ds.PatientSex == ""
    assert ds.get("StudyDate", "") == "" and ds.get("AccessionNumber", "") == ""
    assert str(ds.get("ReferringPhysicianName", "")) == ""
    # TID 1500 content, parsed back by highdicom: one group per candidate, a 3-D point in the
    # series' frame of reference at its LPS position, its diameter and area
    sr = hd.sr.srread(tmp_path / "sr.dcm")
    assert isinstance(sr.content, hd.sr.MeasurementReport)
    (title,) = ds.ConceptNameCodeSequence
    assert (title.CodeValue, title.CodingSchemeDesignator) == ("126000", "DCM")  # Imaging Measurement Report
    assert ds.ContentTemplateSequence[0].TemplateIdentifier == "1500"
    groups = sr.content.get_planar_roi_measurement_groups()
    assert [g.tracking_identifier for g in groups] == [r["candidate_id"] for r in rows]
    for g, r in zip(groups, rows, strict=True):
        assert g.roi.frame_of_reference_uid == frame["frame_of_reference_uid"]
        assert str(g.roi.graphic_type.value) == "POINT"
        # SCOORD3D GraphicData is 32-bit float (FL): 1e-5 mm at these magnitudes
        np.testing.assert_allclose(g.roi.value, [[r["lps_x"], r["lps_y"], r["lps_z"]]], atol=1e-4)
        meas = {m.name.meaning: (m.value, m.unit.value) for m in g.get_measurements()}
        assert meas["Diameter"] == (pytest.approx(r["equivalent_diameter_mm"]), "mm")
        assert meas["Area"] == (pytest.approx(r["area_mm2"]), "mm2")
        assert g.finding_type.value == "68496003"


def test_sr_needs_a_detection(tmp_path):
    # TID 1500 needs at least one measurement group: nothing detected, no SR (the write step
    # records why in complete.json)
    with pytest.raises(ValueError, match="no detected candidate"):
        write_structured_report(tmp_path / "sr.dcm", _frame(), [], version="1")
    assert not (tmp_path / "sr.dcm").exists()


def test_sr_inputs_missing():
    assert sr_inputs_missing(_frame()) is None
    assert sr_inputs_missing({"dataset_id": "x", "spacing": [1, 1, 1]}) == "not a DICOM input"
    assert "frame_of_reference_uid" in sr_inputs_missing(dict(_frame(), frame_of_reference_uid=None))
    assert "SOP Instance UID" in sr_inputs_missing(dict(_frame(), sop_instance_uids=["1.2", None]))
    assert "study_instance_uid" in sr_inputs_missing(dict(_frame(), study_instance_uid="free text"))
    with pytest.raises(ValueError, match="cannot write a DICOM SR: not a DICOM input"):
        structured_report({}, [], version="1")
    with pytest.raises(ValueError, match="no finite lps_x"):
        structured_report(_frame(), [dict(_rows()[0], lps_x="")], version="1")


def test_dcmtk_reads_the_sr_without_complaint(tmp_path):
    """DCMTK's dsrdump (an independent SR implementation; Debian package dcmtk) parses the
    document as a Comprehensive 3D SR with no warning. Skipped where DCMTK is not installed."""
    import shutil
    import subprocess

    exe = shutil.which("dsrdump")
    if exe is None:
        pytest.skip("DCMTK's dsrdump is not installed (apt-get install dcmtk)")
    write_structured_report(tmp_path / "sr.dcm", _frame(), _rows(), version="9.9")
    out = subprocess.run([exe, "-v", str(tmp_path / "sr.dcm")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "W:" not in out.stderr and "E:" not in out.stderr, out.stderr
    assert out.stdout.startswith("Comprehensive 3D SR Document")
    assert out.stdout.count("SCOORD3D") == len(_rows()) and out.stdout.count("(POINT,") == len(_rows())
    for r in _rows():
        assert f'"{r["candidate_id"]}"' in out.stdout
