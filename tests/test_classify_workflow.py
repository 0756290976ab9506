"""Features, scores and FROC in the cohort workflow; ``ctc-cad train`` end to end (test scale)."""

import json
import math

import numpy as np
import pytest

from ctc_cad.storage import results as rs
from ctc_cad.workflows.classify import read_model
from ctc_cad.workflows.cli import main
from ctc_cad.workflows.cohort import run_cohort
from ctc_cad.workflows.synth import synth_cohort

pytest.importorskip("sklearn")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("classify")
    synth_cohort(root / "data", patients=3, seed=11, scale="test")
    model = root / "model.json"
    rc = main(
        ["train", str(root / "data"), "--out", str(model), "--method", "kernel", "--scheduler", "synchronous"]
    )
    assert rc == 0
    return root, model


def test_training_run_writes_features_and_no_score(trained):
    root, _ = trained
    res = root / "model.results"
    summary = json.loads((res / "summary.json").read_text())
    rows = [r for d in summary["datasets"] for r in rs.read_csv(res / d / "candidates.csv")]
    assert rows and list(rows[0]) == rs.CANDIDATE_COLUMNS
    for r in rows:
        assert r["score"] == "" and r["detected"] == ""
        assert r["dependent"] in ("0.0", "1.0")  # synthetic stores know their position
        assert -1.0 <= float(r["normal_gravity_cos"]) <= 1.0
        assert 0.0 <= float(r["tagged_fraction"]) <= 1.0 and math.isfinite(float(r["hu_mean"]))
        assert float(r["elongation"]) >= 1.0
        # every dataset has its patient's other position: the match columns are filled
        assert r["matched"] in ("0", "1") and 0.0 <= float(r["match_distance_mm"]) <= 50.0
    for d in summary["datasets"]:
        cl = json.loads((res / d / "complete.json").read_text())["centreline"]
        assert len(cl["points"]) == len(cl["s_mm"]) > 10 and all(np.diff(cl["s_mm"]) > 0)
    # polyps stay where they are between the positions, stool and fluid do not
    big = [r for r in rows if int(r["n_vertices"]) >= 9]
    on_polyp = [int(r["matched"]) for r in big if r["polyp_id"]]
    off_polyp = [int(r["matched"]) for r in big if not r["polyp_id"] and r["fp_source"] in ("stool", "fluid")]
    # (test scale, seed 11: 9 of 12 polyp candidates, 0 of 5 stool and fluid ones; a polyp's
    # cluster may be below 9 vertices in the other position)
    assert on_polyp and np.mean(on_polyp) > 0.6
    assert off_polyp and np.mean(off_polyp) < np.mean(on_polyp) - 0.3
    # the FROC of the paper's filter is in summary.json, with intervals
    f = summary["froc"]["kernel"]["n_vertices"]
    assert f["score"] == "n_vertices" and f["n_boot"] == 2000
    c = f["curve"]
    assert len(c["threshold"]) == len(c["sensitivity"]) == len(c["sensitivity_ci"])
    assert "score" not in summary["froc"]["kernel"]


def test_trained_model_scores_a_run(trained):
    root, model_path = trained
    model = json.loads(model_path.read_text())
    assert model["format"] == "ctc-cad-classifier" and model["training"]["method"] == "kernel"
    assert model["training"]["n_patients"] == 3
    assert model["method"] == "kernel" and "match_distance_mm" in model["features"]
    # the default rules: the paper's filter and the cap rule, merged into marks
    assert model["rules"] == ["paper", "cap"] and model["features"][-1] == "rule=cap"
    m = read_model(model_path)
    out = root / "scored"
    summary = run_cohort(
        [root / "data"], out, methods="kernel,two-stage", scheduler="synchronous", model=m, progress=False
    )
    n_scored = {"paper": 0, "cap": 0}
    for d in summary["datasets"]:
        rows = rs.read_csv(out / d / "candidates.csv")
        by_id = {r["candidate_id"]: r for r in rows}
        for r in rows:
            if r["method"] != "kernel":  # a kernel model scores only the kernel's candidates
                assert r["score"] == "" and r["detected"] == ""
                continue
            if float(r["n_vertices"]) < m["min_vertices"]:
                assert r["score"] == "" and r["detected"] == "0"  # too small to be scored
                continue
            s = float(r["score"])
            assert 0.0 <= s <= 1.0
            first = by_id[r["mark"]]  # its mark's best row, of either rule, within 5 mm
            assert float(first["score"]) >= s and first["mark"] == first["candidate_id"]
            assert int(r["detected"]) == int(r is first and s >= m["threshold"])
            n_scored[r["rule"]] += 1
    assert n_scored["paper"] and n_scored["cap"]
    assert summary["froc"]["kernel"]["score"]["score"] == "score"
    assert "score" not in summary["froc"]["two-stage"]
    assert summary["froc"]["detector"]["score"]["score"] == "score"  # the marks' FROC
    # the cohort page's FROC draws the classifier's curve (dashed) beside the size filter's
    assert "dashed: the classifier" in (out / "report.html").read_text()
    # another model means other results: the model is part of the run parameters
    assert summary["params"]["model"] is not None
    again = run_cohort(
        [root / "data"], out, methods="kernel,two-stage", scheduler="synchronous", progress=False
    )
    assert all(s["status"] == "complete" for s in again["datasets"].values())
    assert again["params"]["model"] != summary["params"]["model"]


def test_default_run_scores_kernel_and_two_stage_marks(trained):
    """``run`` with no --model: the shipped model scores both estimators' candidates, merges them
    into marks, and the marks' FROC is in summary.json and the report."""
    root, _ = trained
    out = root / "scored"  # test_trained_model_scores_a_run's second run used the default model
    if not (out / "summary.json").is_file():
        run_cohort([root / "data"], out, methods="kernel,two-stage", scheduler="synchronous", progress=False)
    summary = json.loads((out / "summary.json").read_text())
    m = read_model("default")
    n_marks = n_joined = n_rules = 0
    for d in summary["datasets"]:
        rows = rs.read_csv(out / d / "candidates.csv")
        by_id = {r["candidate_id"]: r for r in rows}
        for r in rows:
            if int(r["n_vertices"]) < m["min_vertices"]:
                assert r["score"] == "" and r["mark"] == "" and r["detected"] == "0"
                continue
            assert r["method"] in ("kernel", "two-stage") and 0.0 <= float(r["score"]) <= 1.0
            first = by_id[r["mark"]]  # every scored row belongs to a mark ...
            assert first["mark"] == first["candidate_id"]  # ... that its best row opened
            assert float(first["score"]) >= float(r["score"])
            zyx = np.array([[float(x[c]) for c in "zyx"] for x in (r, first)])
            assert np.linalg.norm(zyx[0] - zyx[1]) <= m["merge_mm"] + 1e-6
            is_first = r["mark"] == r["candidate_id"]
            assert int(r["detected"]) == int(is_first and float(r["score"]) >= m["threshold"])
            n_marks += is_first
            n_joined += first["method"] != r["method"]
            n_rules += first["rule"] != r["rule"]
    assert n_marks and n_joined  # some spots are found by both estimators: one mark each
    assert n_rules  # and by both rules
    det = summary["froc"]["detector"]["score"]
    assert det["score"] == "score" and det["n_datasets"] == len(summary["datasets"])
    assert "score" in summary["froc"]["kernel"] and "score" in summary["froc"]["two-stage"]
    assert ">detector (classifier)<" in (out / "report.html").read_text()  # sensitivity-at-FP rows


def test_train_accepts_a_file_url(trained, tmp_path):
    root, model_path = trained
    model = tmp_path / "url_model.json"
    url = (root / "data").resolve().as_uri()  # file:///...
    rc = main(
        [
            "train",
            url,
            "--out",
            str(model),
            "--method",
            "kernel",
            "--results",
            str(root / "model.results"),
            "--kind",
            "logistic",
            "--scheduler",
            "synchronous",
        ]
    )
    assert rc == 0
    a, b = json.loads(model.read_text()), json.loads(model_path.read_text())
    assert a["training"]["n_candidates"] == b["training"]["n_candidates"] > 0


def test_bad_model_and_truth_csv_are_one_line_errors(tmp_path, capsys):
    bad = tmp_path / "m.json"
    bad.write_text('{"format": "pickle"}')
    assert main(["run", str(tmp_path), "--out", str(tmp_path / "o"), "--model", str(bad)]) == 2
    assert "version 1 model" in capsys.readouterr().err
    from ctc_cad.workflows.train import read_truth_csv

    t = tmp_path / "t.csv"
    t.write_text("dataset_id,patient_id,polyp_id,z,y,x,diameter_mm\nd1,p1,A,1,2,3,8\nd2,p1,A,1,2,x,8\n")
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "m2.json"), "--fp-confidence", "0.4"]) == 2
    assert "--fp-confidence" in capsys.readouterr().err
    assert not (tmp_path / "m2.results").exists()  # refused before any run
    with pytest.raises(ValueError, match="line 3"):
        read_truth_csv(t)
    t.write_text("dataset_id,patient_id,polyp_id,z,y,x,diameter_mm\nd1,p1,A,1,2,3,8\n")
    assert read_truth_csv(t)["d1"]["polyps"][0]["centre_mm"] == [1.0, 2.0, 3.0]
