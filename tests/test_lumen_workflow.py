"""The anatomy-aware lumen through the workflow: a gas-free pelvic crop fails at the mesh stage
with a clear message (no bone "colon", non-zero exit); the mesh task carries the lumen record."""

import json

import numpy as np

from ctc_cad.storage.volume import write_volume
from ctc_cad.tasks import phantom as ph
from ctc_cad.workflows.cli import main as cli_main
from ctc_cad.workflows.dataset import Failure, mesh_surface


def _prosthesis_dataset():
    pats = (ph.patient_spec(e, scale="test") for s in range(20) for e in ph.cohort_plan(3, seed=s))
    pat = next(p for p in pats if p["extras"]["prosthesis"] is not None)
    spec = ph.dataset_spec(pat, "supine")
    hu, lab = ph.render(spec)
    return spec, hu, lab


def test_gas_free_crop_fails_at_mesh_with_the_reason_and_the_record_reaches_the_mesh_result(tmp_path):
    spec, hu, lab = _prosthesis_dataset()
    colon = np.isin(lab, (ph.LABELS["lumen"], ph.LABELS["fluid"], ph.LABELS["tagged_fluid"]))
    z_colon = int(np.flatnonzero(colon.any(axis=(1, 2))).min())
    data = tmp_path / "data"
    data.mkdir()
    attrs = {"patient_id": "PX", "position": "supine"}
    crop = write_volume(
        data / "PCROP_supine.zarr",
        hu[: z_colon - 2],
        spacing=spec["spacing"],
        origin=spec["origin"],
        attrs={**attrs, "dataset_id": "PCROP_supine"},
    )
    full = write_volume(
        data / "PFULL_supine.zarr",
        hu,
        spacing=spec["spacing"],
        origin=spec["origin"],
        attrs={**attrs, "dataset_id": "PFULL_supine"},
    )
    # the mesh task: a failure naming the cause for the crop, the lumen record for the scan
    f = mesh_surface(str(crop))
    assert isinstance(f, Failure) and f.stage == "mesh" and "no colonic gas found" in f.error
    surf = mesh_surface(str(full))
    assert not isinstance(surf, Failure)
    rec = json.loads(json.dumps(surf["lumen"]))
    assert len(rec["kept"]) == 1 and rec["summary"].startswith("lumen: 1 piece")
    # the command line: the crop fails (non-zero exit, the reason in summary.json), the scan runs
    out = tmp_path / "out"
    rc = cli_main(
        ["run", str(data), "--out", str(out), "--methods", "two-stage", "--scheduler", "synchronous"]
    )
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    bad = summary["datasets"]["PCROP_supine"]
    assert bad["status"] == "failed" and "no colonic gas found" in bad["error"]
    assert summary["datasets"]["PFULL_supine"]["status"] == "complete"
    assert not (out / "PCROP_supine" / "complete.json").exists()
