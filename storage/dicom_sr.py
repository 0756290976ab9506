"""The detected candidates as a DICOM Structured Report (TID 1500 Measurement Report), via highdicom.

RESULTS_DIR/<dataset_id>/sr.dcm is written when the input was a DICOM series, i.e. when the
store kept its Study, Series and Frame of Reference UIDs and one SOP Instance UID per slice
(docs/ingest.md). The document is a Comprehensive 3D SR holding one Imaging Measurement Report:

- one Planar ROI measurement group (TID 1410) per detected candidate, all estimators: tracking
  identifier = candidate_id (a fresh UID as the tracking UID), the candidate's centroid as a
  SCOORD3D POINT in the series' Frame of Reference (LPS mm, candidates.csv ``lps_*``), finding
  type "Polyp of colon" (SCT 68496003: what the CAD looks for, not a diagnosis), geometric
  purpose "Center", algorithm "ctc-cad <method>" with the package version, and two
  measurements: Diameter (SCT 81827009, mm; the equivalent diameter sqrt(2A/pi)) and Area
  (SCT 42798000, mm2; the cluster's surface area);
- the observer is a device (ctc-cad); the procedure reported is "CT unspecified body region"
  (LOINC 25045-6);
- the evidence (Current Requested Procedure Evidence Sequence) lists the source series: its
  Study and Series Instance UIDs and every slice's SOP Instance UID (CT Image Storage).

With no detected candidate there is no sr.dcm (TID 1500 needs at least one measurement group);
complete.json's ``viewer_files.sr`` then says so, as it says why a store had no SR inputs.

Identifying data: the patient module carries only the store's pseudonymous ``patient_id``;
patient name, birth date, sex, the study date/time, accession number and physician are present
but empty (type 2: required, may be empty). The only dates are the SR's own content and
instance creation date and time, which the standard requires.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = ["SR_FILE", "NO_DETECTION", "sr_inputs_missing", "structured_report", "write_structured_report"]

SR_FILE = "sr.dcm"
SR_SERIES_NUMBER = 900  # a series number of our own, away from the scanner's usual 1..20
NO_DETECTION = "no detected candidate (a TID 1500 report needs one measurement group)"
_UID = re.compile(r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$")
_CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"


def _valid_uid(v) -> bool:
    return isinstance(v, str) and 0 < len(v) <= 64 and bool(_UID.match(v))


def sr_inputs_missing(frame: Mapping) -> str | None:
    """Why a store cannot be reported as DICOM SR, or None if it can.

    Parameters
    ----------
    frame : mapping
        Store attributes (``read_attrs``): ``study_instance_uid``, ``series_instance_uid``,
        ``frame_of_reference_uid``, ``sop_instance_uids``.

    Returns
    -------
    str or None
        ``"not a DICOM input"`` when the store has no series UID (NIfTI, .npy, synthetic);
        the first missing or malformed UID otherwise.
    """
    if frame.get("series_instance_uid") is None and frame.get("sop_instance_uids") is None:
        return "not a DICOM input"
    for key in ("study_instance_uid", "series_instance_uid", "frame_of_reference_uid"):
        if not _valid_uid(frame.get(key)):
            return f"the store has no valid {key}"
    sops = frame.get("sop_instance_uids")
    if not isinstance(sops, list) or not sops or not all(_valid_uid(s) for s in sops):
        return "the store lacks a valid SOP Instance UID for every slice"
    return None


def _evidence(frame: Mapping) -> list:
    """Stand-ins for the source slices: only their UIDs, the modality and the pseudonymous
    patient id (highdicom copies the patient and study modules from the first one)."""
    from pydicom.dataset import Dataset

    out = []
    for sop in frame["sop_instance_uids"]:
        ds = Dataset()
        ds.SOPClassUID = _CT_IMAGE_STORAGE
        ds.SOPInstanceUID = sop
        ds.StudyInstanceUID = frame["study_instance_uid"]
        ds.SeriesInstanceUID = frame["series_instance_uid"]
        ds.FrameOfReferenceUID = frame["frame_of_reference_uid"]
        ds.Modality = "CT"
        ds.PatientID = str(frame.get("patient_id") or "")
        for empty in (
            "PatientName",
            "PatientBirthDate",
            "PatientSex",
            "StudyID",
            "AccessionNumber",
            "StudyDate",
            "StudyTime",
            "ReferringPhysicianName",
        ):
            setattr(ds, empty, "")
        out.append(ds)
    return out


def _number(row: Mapping, key: str) -> float:
    try:
        v = float(row[key])
    except (KeyError, TypeError, ValueError):
        v = math.nan
    if not math.isfinite(v):
        raise ValueError(f"candidate {row.get('candidate_id')!r} has no finite {key}")
    return v


def structured_report(frame: Mapping, detected: Sequence[Mapping], *, version: str):
    """The TID 1500 measurement report of a dataset's detected candidates (module docstring).

    Parameters
    ----------
    frame : mapping
        Store attributes; :func:`sr_inputs_missing` must be None for them.
    detected : sequence of mapping
        candidates.csv rows (``candidate_id``, ``method``, ``lps_x``, ``lps_y``, ``lps_z``,
        ``equivalent_diameter_mm``, ``area_mm2``).
    version : str
        Software version recorded as the algorithm version and device model.

    Returns
    -------
    highdicom.sr.Comprehensive3DSR (a pydicom Dataset).
    """
    import highdicom as hd
    import numpy as np
    from pydicom.sr.codedict import codes

    why = sr_inputs_missing(frame)
    if why is not None:
        raise ValueError(f"cannot write a DICOM SR: {why}")
    if not detected:
        raise ValueError(f"cannot write a DICOM SR: {NO_DETECTION}")
    device = hd.sr.DeviceObserverIdentifyingAttributes(
        uid=hd.UID(), name="ctc-cad", manufacturer_name="ctc-cad", model_name=str(version)
    )
    context = hd.sr.ObservationContext(
        observer_device_context=hd.sr.ObserverContext(
            observer_type=codes.DCM.Device, observer_identifying_attributes=device
        )
    )
    groups = []
    for row in detected:
        point = np.array([[_number(row, k) for k in ("lps_x", "lps_y", "lps_z")]])
        groups.append(
            hd.sr.PlanarROIMeasurementsAndQualitativeEvaluations(
                tracking_identifier=hd.sr.TrackingIdentifier(
                    uid=hd.UID(), identifier=str(row["candidate_id"])
                ),
                referenced_region=hd.sr.ImageRegion3D(
                    graphic_type=hd.sr.GraphicTypeValues3D.POINT,
                    graphic_data=point,
                    frame_of_reference_uid=frame["frame_of_reference_uid"],
                ),
                finding_type=codes.SCT.PolypOfColon,
                geometric_purpose=codes.DCM.Center,
                algorithm_id=hd.sr.AlgorithmIdentification(
                    name=f"ctc-cad {row['method']}", version=str(version)
                ),
                measurements=[
                    hd.sr.Measurement(
                        name=codes.SCT.Diameter,
                        value=_number(row, "equivalent_diameter_mm"),
                        unit=codes.UCUM.Millimeter,
                    ),
                    hd.sr.Measurement(
                        name=codes.SCT.Area, value=_number(row, "area_mm2"), unit=codes.UCUM.SquareMillimeter
                    ),
                ],
            )
        )
    report = hd.sr.MeasurementReport(
        observation_context=context,
        procedure_reported=codes.LN.CTUnspecifiedBodyRegion,
        imaging_measurements=groups,
    )
    return hd.sr.Comprehensive3DSR(
        evidence=_evidence(frame),
        content=report[0],
        series_instance_uid=hd.UID(),
        series_number=SR_SERIES_NUMBER,
        sop_instance_uid=hd.UID(),
        instance_number=1,
        manufacturer="ctc-cad",
        is_complete=True,
    )


def write_structured_report(
    path: str | os.PathLike, frame: Mapping, detected: Sequence[Mapping], *, version: str
) -> None:
    """Write :func:`structured_report` as a DICOM file (``sr.dcm``)."""
    structured_report(frame, detected, version=version).save_as(Path(path), enforce_file_format=True)
