"""Classifier: JSON models scored in numpy reproduce scikit-learn; training with patient CV."""

import json

import numpy as np
import pytest

from ctc_cad.tasks.classifier import feature_matrix, load_model, predict_proba, score_table, validate_model
from ctc_cad.tasks.training import MODEL_FEATURES, _estimator, export_model, fit_model

sklearn = pytest.importorskip("sklearn")


def data(n=400, f=5, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, f)) * [1, 10, 0.1, 1, 100][:f]
    y = (X[:, 0] + X[:, 1] / 10 + rng.normal(size=n) > 0.5).astype(int)
    return X, y


@pytest.mark.parametrize("kind", ["logistic", "gradient-boosting"])
def test_json_model_reproduces_sklearn_predict_proba(kind):
    X, y = data()
    est = _estimator(kind, 3).fit(X, y)
    feats = [f"f{i}" for i in range(X.shape[1])]
    model = export_model(
        est, kind=kind, features=feats, transform=["none"] * 5, fill=[0.0] * 5, threshold=0.5, min_vertices=1
    )
    m = load_model(json.dumps(model))  # through JSON text: no pickle anywhere
    Xt, _ = data(n=300, seed=9)
    np.testing.assert_allclose(predict_proba(m, Xt), est.predict_proba(Xt)[:, 1], rtol=0, atol=1e-12)


def test_feature_matrix_transform_fill_and_min_vertices():
    model = validate_model(
        {
            "format": "ctc-cad-classifier",
            "version": 1,
            "kind": "logistic",
            "features": ["n_vertices", "hu_mean"],
            "transform": ["log1p", "none"],
            "fill": [0.0, 40.0],
            "mean": [0.0, 0.0],
            "scale": [1.0, 100.0],
            "coef": [1.0, -1.0],
            "intercept": -2.0,
            "threshold": 0.5,
            "min_vertices": 9,
        }
    )
    t = {"n_vertices": ["4", "20", "30"], "hu_mean": ["", "100", "-50"]}  # CSV strings, '' = NaN
    X = feature_matrix(t, model)
    np.testing.assert_allclose(X, [[np.log(5), 40.0], [np.log(21), 100.0], [np.log(31), -50.0]])
    s, det = score_table(t, model)
    z = np.log(21) - 1.0 - 2.0, np.log(31) + 0.5 - 2.0
    np.testing.assert_allclose(s, [np.nan, 1 / (1 + np.exp(-z[0])), 1 / (1 + np.exp(-z[1]))])
    assert det.tolist() == [False, s[1] >= 0.5, s[2] >= 0.5]
    with pytest.raises(ValueError, match="no feature"):
        feature_matrix({"n_vertices": [1]}, model)


def test_bad_models_are_refused():
    with pytest.raises(ValueError, match="JSON"):
        load_model("{not json")
    with pytest.raises(ValueError, match="version 1"):
        load_model(json.dumps({"format": "pickle"}))
    base = {"format": "ctc-cad-classifier", "version": 1, "kind": "logistic", "features": ["a"]}
    with pytest.raises(ValueError, match="transform"):
        validate_model(dict(base, fill=[0]))
    with pytest.raises(ValueError, match="scale"):
        validate_model(dict(base, transform=["none"], fill=[0], mean=[0], scale=[0], coef=[1], intercept=0))
    with pytest.raises(ValueError, match="kind"):
        validate_model(dict(base, kind="svm"))


def synthetic_tables(n_patients, seed):
    """Candidates whose polyps are higher and less tagged than the false positives."""
    rng = np.random.default_rng(seed)
    tables, truths = {}, {}
    for p in range(n_patients):
        polyps = [{"polyp_id": "a", "centre_mm": (0, 0, 0), "diameter_mm": 8.0}]
        for pos in ("supine", "prone"):
            n_fp = 12
            pid = ["a"] + [""] * n_fp
            t = {f: rng.normal(size=n_fp + 1) for f in MODEL_FEATURES}
            t["n_vertices"] = rng.integers(9, 60, n_fp + 1).astype(float)
            t["height_mm"] = np.r_[4.0, rng.normal(1.5, 1.0, n_fp)] + rng.normal(0, 0.5, n_fp + 1)
            t["tagged_fraction"] = np.r_[0.0, rng.uniform(0, 1, n_fp)]
            t["polyp_id"] = np.array(pid)
            tables[f"P{p}_{pos}"] = t
            truths[f"P{p}_{pos}"] = {"patient_id": f"P{p}", "position": pos, "polyps": polyps}
    return tables, truths


def test_fit_model_cross_validates_by_patient_and_picks_the_operating_point_on_training():
    tables, truths = synthetic_tables(12, seed=4)
    model = fit_model(tables, truths, fp_target=2.0, ablation=True)
    tr = model["training"]
    assert tr["n_patients"] == 12 and tr["n_positive"] == 24 and tr["cv"]["folds"] == 5
    op = tr["cv"]["operating_point"]
    assert op["fp_per_dataset"] <= 2.0 and op["sensitivity_all"] > 0.8
    top = {w["feature"] for w in tr["feature_weights"][:2]}
    assert top == {"height_mm", "tagged_fraction"}
    assert tr["ablation_without_group"]["geometry"]["sensitivity_all_at_target"] <= op["sensitivity_all"]
    # the shipped scorer applied to a fresh cohort from the same generator
    m = validate_model(json.loads(json.dumps(model)))
    test, _ = synthetic_tables(6, seed=99)
    hits = fps = 0
    for t in test.values():
        s, det = score_table(t, m)
        hits += int(det[0])
        fps += int(det[1:].sum())
    assert hits >= 10 and fps / len(test) <= 3.0
    with pytest.raises(ValueError, match="two patients"):
        fit_model(
            {k: tables[k] for k in ("P0_supine", "P0_prone")},
            {k: truths[k] for k in ("P0_supine", "P0_prone")},
        )


def test_shipped_default_model_loads_without_unpickling_and_scores():
    from importlib import resources

    from ctc_cad.workflows.classify import read_model

    text = (resources.files("ctc_cad") / "models" / "default_classifier.json").read_text()
    assert json.loads(text)["format"] == "ctc-cad-classifier"  # plain JSON
    m = read_model("default")
    assert m["features"] == list(MODEL_FEATURES) and m["kind"] in ("logistic", "gradient-boosting")
    assert m["method"] == m["training"]["method"] == "kernel" and m["min_vertices"] == 9
    row = {f: [0.0] for f in MODEL_FEATURES}
    row["n_vertices"] = [20.0]
    s, det = score_table(row, m)
    assert 0.0 <= s[0] <= 1.0 and det[0] == (s[0] >= m["threshold"])
    assert read_model("none") is None
