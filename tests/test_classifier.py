"""Classifier: JSON models scored in numpy reproduce scikit-learn; training with patient CV."""

import json

import numpy as np
import pytest
from hand_cohort import logistic_model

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
        logistic_model(
            ["n_vertices", "hu_mean"],
            [1.0, -1.0],
            transform=["log1p", "none"],
            fill=[0.0, 40.0],
            scale=[1.0, 100.0],
            intercept=-2.0,
        )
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
    assert (
        m["features"] == [*MODEL_FEATURES, "method=two-stage", "rule=cap"]
        and m["kind"] == "gradient-boosting"
    )
    # the kernel's and two-stage's candidates of both rules together, merged into marks
    assert m["methods"] == ["kernel", "two-stage"] and m["method"] is None and m["min_vertices"] == 9
    assert m["rules"] == ["paper", "cap"] and m["training"]["rules"] == ["paper", "cap"]
    assert m["training"]["method"] == "kernel,two-stage" and 0 < m["merge_mm"] <= 10
    row = {f: [0.0] for f in MODEL_FEATURES}
    row.update(n_vertices=[20.0, 20.0], method=["two-stage"] * 2, rule=["paper", "cap"], z=[0.0] * 2)
    row.update({f: v * 2 for f, v in row.items() if len(v) == 1})
    s, det = score_table(row, m)
    assert np.all((0.0 <= s) & (s <= 1.0)) and det.tolist() == (s >= m["threshold"]).tolist()
    assert read_model("none") is None


def test_merge_marks_is_greedy_by_score_and_does_not_chain():
    from ctc_cad.tasks.classifier import merge_marks

    zyx = [[0, 0, 0], [4, 0, 0], [8, 0, 0], [0, 40, 0], [0, 42, 0], [0, 0, 90]]
    score = [0.7, 0.9, 0.8, 0.1, 0.2, np.nan]
    # 1 (0.9) opens a mark and takes 0 (4 mm) and 2 (4 mm); 4 (0.2) takes 3 (2 mm); 5 unscored
    assert merge_marks(zyx, score, radius_mm=5.0).tolist() == [1, 1, 1, 4, 4, -1]
    # with 0 the highest, 1 joins 0, and 2 (8 mm from 0, 4 mm from 1) opens its own mark:
    # a mark is a radius around its best candidate, not a chain of neighbours
    score = [0.9, 0.8, 0.7, 0.1, 0.2, 0.3]
    assert merge_marks(zyx, score, radius_mm=5.0).tolist() == [0, 0, 2, 4, 4, 5]
    assert merge_marks(zyx, score, radius_mm=0.0).tolist() == [0, 1, 2, 3, 4, 5]
    with pytest.raises(ValueError, match="score"):
        merge_marks(zyx, score[:2], radius_mm=5.0)


def _union_model(threshold=0.5):
    """A logistic model of kernel and two-stage candidates: score = expit(hu_mean / 10)."""
    return validate_model(
        logistic_model(
            ["hu_mean", "method=two-stage"],
            [1.0, 0.0],
            scale=[10.0, 1.0],
            threshold=threshold,
            methods=["kernel", "two-stage"],
            merge_mm=5.0,
        )
    )


def _hand_union_table():
    # a polyp both estimators find (rows 0, 1), a stool ball both find (2, 3), a polyp only
    # two-stage finds (4), a small kernel cluster (5), an adaptive candidate on the stool (6)
    return {
        "method": ["kernel", "two-stage", "kernel", "two-stage", "two-stage", "kernel", "adaptive"],
        "z": [0.0, 1.5, 30.0, 32.0, 60.0, 61.0, 30.5],
        "y": [0.0] * 7,
        "x": [0.0] * 7,
        "n_vertices": [40, 35, 25, 30, 20, 5, 30],
        "hu_mean": [30.0, 20.0, 10.0, 15.0, 5.0, 50.0, 90.0],
        "polyp_id": np.array(["a", "a", "", "", "b", "", ""]),
    }


def test_score_marks_merges_the_estimators_candidates_into_marks():
    from ctc_cad.tasks.classifier import score_marks
    from ctc_cad.tasks.evaluation import froc, froc_inputs

    t = _hand_union_table()
    s, det, mark = score_marks(t, _union_model())
    expit = lambda z: 1 / (1 + np.exp(-z))  # noqa: E731
    np.testing.assert_allclose(s[:5], expit(np.array([3.0, 2.0, 1.0, 1.5, 0.5])))
    assert np.isnan(s[5]) and np.isnan(s[6])  # too small; another estimator's
    assert mark.tolist() == [0, 0, 3, 3, 4, -1, -1]  # each spot one mark, at its best row
    assert det.tolist() == [True, False, False, True, True, False, False]
    # the FROC of the marks: both polyps found, the stool ball one false positive (not two)
    first = mark == np.arange(len(s))
    inp = froc_inputs(
        {"d": {"score": np.where(first, s, np.nan), "polyp_id": t["polyp_id"]}},
        {
            "d": {
                "patient_id": "p",
                "polyps": [{"polyp_id": i, "centre_mm": (0, 0, 0), "diameter_mm": 8} for i in "ab"],
            }
        },
        score="score",
    )
    c = froc(inp, thresholds=np.array([0.5]))
    assert c["sensitivity"][0] == 1.0 and c["fp_per_dataset"][0] == 1.0
    # the paper's name of the same estimator (the demo's methods) is scored alike; 4/3 is not it
    for name, same in (("two-stage@5/3", True), ("two-stage@4/3", False)):
        renamed = dict(t, method=[name if m == "two-stage" else m for m in t["method"]])
        s2, _, mark2 = score_marks(renamed, _union_model())
        if same:
            np.testing.assert_array_equal(s2, s)
            assert mark2.tolist() == mark.tolist()
        else:
            assert np.isfinite(s2).tolist() == [True, False, True, False, False, False, False]
    # a model of the kernel alone scores its rows only, each its own mark, and misses polyp b
    kernel = dict(_union_model(), method="kernel")
    del kernel["methods"]
    s, det, mark = score_marks(t, kernel)
    assert np.isfinite(s).tolist() == [True, False, True, False, False, False, False]
    assert mark.tolist() == [0, -1, 2, -1, -1, -1, -1]


def two_source_tables(n_patients, seed, *, column, first, second, **constant):
    """synthetic_tables' candidates found by two sources (``column`` = ``first`` / ``second``,
    a second copy 1 mm away), except the polyp: in even patients only ``first`` finds it, in
    odd ones only ``second``. ``constant`` columns are added to every row."""
    base, truths = synthetic_tables(n_patients, seed)
    tables = {}
    for name, t in base.items():
        odd = int(name.split("_")[0][1:]) % 2
        n = len(t["polyp_id"])
        z = np.arange(n) * 20.0
        keep_a = np.ones(n, bool)
        keep_b = np.ones(n, bool)
        (keep_a if odd else keep_b)[0] = False  # the polyp is row 0
        rows = {k: np.concatenate([np.asarray(v)[keep_a], np.asarray(v)[keep_b]]) for k, v in t.items()}
        rows[column] = np.array([first] * int(keep_a.sum()) + [second] * int(keep_b.sum()))
        for k, v in constant.items():
            rows[k] = np.array([v] * len(rows[column]))
        rows["z"] = np.concatenate([z[keep_a], z[keep_b] + 1.0])
        rows["y"] = rows["x"] = np.zeros(len(rows["z"]))
        tables[name] = rows
    return tables, truths


def _two_estimator_tables(n_patients, seed):
    """Kernel and two-stage copies of every candidate; each polyp found by one of them only."""
    return two_source_tables(n_patients, seed, column="method", first="kernel", second="two-stage")


def test_fit_model_of_two_estimators_finds_what_either_finds_and_counts_marks():
    from ctc_cad.tasks.classifier import score_marks

    tables, truths = _two_estimator_tables(12, seed=4)
    union = fit_model(tables, truths, fp_target=2.0, methods=["kernel", "two-stage"], ablation=False)
    assert union["methods"] == ["kernel", "two-stage"] and union["merge_mm"] == 5.0
    assert union["features"][-1] == "method=two-stage" and "method" not in union
    op = union["training"]["cv"]["operating_point"]
    assert op["sensitivity_all"] > 0.9 and op["fp_per_dataset"] <= 2.0
    kernel_tables = {
        d: {k: np.asarray(v)[t["method"] == "kernel"] for k, v in t.items()} for d, t in tables.items()
    }
    alone = fit_model(kernel_tables, truths, fp_target=2.0, ablation=False)
    assert alone["training"]["cv"]["operating_point"]["sensitivity_all"] <= 0.5  # half the polyps
    # held out, each false-positive spot (a kernel and a two-stage row 1 mm apart) is one mark
    m = validate_model(json.loads(json.dumps(union)))
    test, _ = _two_estimator_tables(6, seed=99)
    hits = marks = 0
    for t in test.values():
        s, det, mark = score_marks(t, m)
        assert len(set(mark[mark >= 0])) == 13  # 12 false-positive spots and the polyp
        hits += int(det[t["polyp_id"] != ""].sum())
        marks += int(det.sum())
    assert hits >= 10 and (marks - hits) / len(test) <= 3.0


def test_operating_point_with_confidence_leaves_a_margin():
    tables, truths = synthetic_tables(12, seed=5)
    plain = fit_model(tables, truths, fp_target=2.0, ablation=False)
    margin = fit_model(tables, truths, fp_target=2.0, ablation=False, fp_confidence=0.9)
    assert margin["threshold"] >= plain["threshold"]
    op = margin["training"]["cv"]["operating_point"]
    assert op["fp_per_dataset"] <= plain["training"]["cv"]["operating_point"]["fp_per_dataset"] <= 2.0
    assert margin["training"]["cv"]["fp_confidence"] == 0.9
    with pytest.raises(ValueError, match="fp_confidence"):
        fit_model(tables, truths, fp_confidence=0.3)
