"""FROC analysis: exact points on a hand cohort, agreement with the N sweep, bootstrap intervals."""

import numpy as np
import pytest
from hand_cohort import hand_cohort, polyp

from ctc_cad.tasks.evaluation import (
    cohort_metrics,
    froc,
    froc_bootstrap,
    froc_inputs,
    sensitivity_at_fp,
)


def test_froc_exact_points_either_position():
    tables, gts = hand_cohort()
    inp = froc_inputs(tables, gts)  # score = n_vertices, the paper's filter
    # P1/p1 is hit at 10 (supine) and 12 (prone): its best score is 12
    assert inp["polyps"][0] == [("p1", "small", 12.0), ("p2", "medium", 15.0)]
    assert inp["polyps"][1][0][2] == -np.inf  # P2's own p1: never hit
    c = froc(inp)
    np.testing.assert_array_equal(c["threshold"], [30, 20, 16, 15, 12, 11, 9])
    np.testing.assert_array_equal(c["found"], [0, 0, 0, 1, 2, 3, 3])
    np.testing.assert_allclose(c["sensitivity"], np.array([0, 0, 0, 1, 2, 3, 3]) / 4)
    np.testing.assert_array_equal(c["fp_total"], [1, 2, 3, 3, 3, 3, 4])
    np.testing.assert_allclose(c["fp_per_dataset"], np.array([1, 2, 3, 3, 3, 3, 4]) / 4)
    np.testing.assert_allclose(c["fp_per_patient"], np.array([1, 2, 3, 3, 3, 3, 4]) / 2)
    np.testing.assert_array_equal(c["by_size"]["mass"]["found"], [0, 0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(c["by_size"]["large"]["found"], [0] * 7)
    assert (c["total"], c["n_patients"], c["n_datasets"]) == (4, 2, 4)


def test_froc_of_vertex_count_is_the_paper_n_sweep():
    tables, gts = hand_cohort()
    m = cohort_metrics(tables, gts, n_range=range(9, 17))
    c = froc(froc_inputs(tables, gts), thresholds=np.arange(9, 17))
    np.testing.assert_array_equal(c["found"], m["found"])
    np.testing.assert_allclose(c["fp_per_dataset"], m["fp_per_dataset"])
    np.testing.assert_allclose(c["fp_per_patient"], m["fp_per_patient"])
    for cls in m["by_size"]:
        np.testing.assert_array_equal(c["by_size"][cls]["found"], m["by_size"][cls]["found"])


def test_sensitivity_at_fp_levels():
    c = froc(froc_inputs(*hand_cohort()))
    p = sensitivity_at_fp(c, [0.1, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(p["sensitivity"], [0.0, 0.0, 0.75, 0.75])
    np.testing.assert_array_equal(p["threshold"], [np.inf, 20, 11, 9])
    # polyps >= 6 mm: P1/p2 (found from 15), P2/q1 (from 11), P2/p1 (never) -> 2/3 at 0.75
    g = sensitivity_at_fp(c, [0.75], size=("medium", "large", "mass"))
    np.testing.assert_allclose(g["sensitivity"], [2 / 3])
    pp = sensitivity_at_fp(c, [1.0], per="patient")  # 1 FP per patient = t 20
    np.testing.assert_allclose(pp["sensitivity"], [0.0])
    with pytest.raises(ValueError, match="per"):
        sensitivity_at_fp(c, [1.0], per="scan")
    with pytest.raises(ValueError, match="size classes"):
        sensitivity_at_fp(c, [1.0], size="huge")


def test_froc_any_score_column_and_nan_never_kept():
    tables, gts = hand_cohort()
    for t in tables.values():
        t["score"] = -t["n_vertices"].astype(float)  # reversed ranking
    tables["B"]["score"][1] = np.nan
    c = froc(froc_inputs(tables, gts, score="score"))
    # P1/p1 now best at -10 (supine), B's hit is NaN
    inp = froc_inputs(tables, gts, score="score")
    assert inp["polyps"][0][0][2] == -10.0
    assert c["threshold"][0] == -9.0 and c["fp_total"][0] == 1
    with pytest.raises(ValueError, match="no score column"):
        froc_inputs(tables, gts, score="prob")


def random_cohort(n_patients, seed):
    """Patients with two datasets, 1-2 polyps and a few FPs each; scores drawn at random."""
    rng = np.random.default_rng(seed)
    tables, gts = {}, {}
    for i in range(n_patients):
        polyps = [polyp(f"p{k}", (0, 0, 0), float(rng.uniform(3, 15))) for k in range(rng.integers(1, 3))]
        for pos in ("supine", "prone"):
            ds = f"P{i}_{pos}"
            gts[ds] = {"patient_id": f"P{i}", "position": pos, "polyps": polyps}
            pid = [p["polyp_id"] for p in polyps if rng.random() < 0.7] + [""] * int(rng.integers(0, 6))
            score = [rng.normal(1.0) if x else rng.normal(0.0) for x in pid]
            tables[ds] = {"score": np.array(score), "polyp_id": np.array(pid, dtype="<U4")}
    return tables, gts


def test_bootstrap_ci_contains_estimate_and_shrinks_with_patients():
    widths = []
    for n in (10, 160):
        inp = froc_inputs(*random_cohort(n, seed=5), score="score")
        thr = np.linspace(2.0, -2.0, 9)
        r = froc_bootstrap(inp, thresholds=thr, fp_levels=[1.0, 2.0], n_boot=400, seed=3)
        c = r["curve"]
        for key in ("sensitivity", "fp_per_dataset", "fp_per_patient"):
            lo, hi = c[f"{key}_ci"].T
            assert np.all(lo <= c[key] + 1e-12) and np.all(c[key] <= hi + 1e-12), key
        a = r["at_fp"]["all"]
        assert np.all(a["sensitivity_ci"][:, 0] <= a["sensitivity"] + 1e-12)
        assert np.all(a["sensitivity"] <= a["sensitivity_ci"][:, 1] + 1e-12)
        widths.append(np.mean(np.diff(c["sensitivity_ci"], axis=1)))
    # the width falls about as 1/sqrt(patients): 16 x the patients, ~4 x narrower
    assert widths[1] < widths[0] / 2.5


def test_bootstrap_is_seeded_and_identical_patients_give_zero_width():
    inp = froc_inputs(*random_cohort(12, seed=8), score="score")
    a = froc_bootstrap(inp, n_boot=200, seed=1)
    b = froc_bootstrap(inp, n_boot=200, seed=1)
    np.testing.assert_array_equal(a["curve"]["sensitivity_ci"], b["curve"]["sensitivity_ci"])
    # every patient the same: every resample is the cohort itself
    tables, gts = {}, {}
    for i in range(6):
        for pos in ("supine", "prone"):
            gts[f"{i}{pos}"] = {"patient_id": str(i), "polyps": [polyp("a", (0, 0, 0), 8.0)]}
            tables[f"{i}{pos}"] = {"score": np.array([2.0, 1.0]), "polyp_id": np.array(["a", ""])}
    r = froc_bootstrap(froc_inputs(tables, gts, score="score"), n_boot=50)
    c = r["curve"]
    np.testing.assert_allclose(c["sensitivity_ci"], np.c_[c["sensitivity"], c["sensitivity"]])
    np.testing.assert_allclose(c["fp_per_dataset_ci"], np.c_[c["fp_per_dataset"], c["fp_per_dataset"]])
    with pytest.raises(ValueError, match="n_boot"):
        froc_bootstrap(inp, n_boot=0)


def test_short_threshold_list_keeps_sensitivity_at_fp_exact():
    from ctc_cad.tasks.evaluation import froc_summary, froc_thresholds

    inp = froc_inputs(*random_cohort(40, seed=2), score="score")
    levels = [0.5, 1.0, 2.0, 3.0]
    full = sensitivity_at_fp(froc(inp), levels)["sensitivity"]
    t = froc_thresholds(inp, max_points=5)
    assert len(t) < len(froc(inp)["threshold"])
    np.testing.assert_array_equal(sensitivity_at_fp(froc(inp, thresholds=t), levels)["sensitivity"], full)
    s = froc_summary(*random_cohort(6, seed=2), score="score", n_boot=20)
    assert set(s["at_fp"]) == {"all", "ge6mm"} and len(s["curve"]["sensitivity_ci"][0]) == 2


def test_sensitivity_at_fp_of_an_empty_curve():
    # a cohort whose datasets have no candidate at all gives a curve with no threshold
    from ctc_cad.tasks.evaluation import sensitivity_at_fp

    curve = {"threshold": [], "fp_per_dataset": [], "fp_per_patient": [], "found": [], "total": 2}
    point = sensitivity_at_fp(curve, [1, 3])
    assert list(point["sensitivity"]) == [0.0, 0.0] and list(point["fp"]) == [0.0, 0.0]


def test_size_class_bootstrap_equals_explicit_resampling():
    """Reference: draw the patients with the same seeded stream, rebuild each resampled cohort
    and compute its FROC from scratch; the weighted counts must give the same intervals."""
    from ctc_cad.tasks.evaluation import SIZE_CLASSES, size_class_bootstrap

    inp = froc_inputs(*random_cohort(9, seed=4), score="score")
    t = np.linspace(2.0, -2.0, 7)
    n_boot, seed = 60, 7
    got = size_class_bootstrap(inp, thresholds=t, n_boot=n_boot, seed=seed)
    P = len(inp["patients"])
    rng = np.random.default_rng(seed)
    ref = {c: [] for c, _, _ in SIZE_CLASSES}
    for _ in range(n_boot):
        idx = rng.integers(0, P, P)
        res = {
            "score": inp["score"],
            "patients": [f"{i}-{k}" for k, i in enumerate(idx)],
            "n_datasets": inp["n_datasets"][idx],
            "fp_scores": [inp["fp_scores"][i] for i in idx],
            "polyps": [inp["polyps"][i] for i in idx],
        }
        c = froc(res, thresholds=t)
        for cls in ref:
            ref[cls].append(c["by_size"][cls]["sensitivity"])
    whole = froc(inp, thresholds=t)
    assert sum(got[c]["total"] > 0 for c in got) >= 2  # the check below is not vacuous
    for cls, b in ref.items():
        b = np.array(b)
        np.testing.assert_array_equal(got[cls]["found"], whole["by_size"][cls]["found"])
        assert got[cls]["total"] == whole["by_size"][cls]["total"]
        if got[cls]["total"] == 0:
            assert np.isnan(got[cls]["sensitivity_ci"]).all()
            continue
        keep = ~np.isnan(b)
        want = np.array([np.percentile(b[keep[:, j], j], [2.5, 97.5]) for j in range(t.size)])
        np.testing.assert_allclose(got[cls]["sensitivity_ci"], want, rtol=0, atol=1e-12)
        lo, hi = got[cls]["sensitivity_ci"].T
        s = got[cls]["sensitivity"]
        assert np.all(lo <= s + 1e-12) and np.all(s <= hi + 1e-12)


def test_size_class_ci_of_a_class_in_one_patient():
    """The hand cohort's mass q1 is P2's only hit: every resample holding P2 finds it at N <= 11,
    one without P2 has no mass at all, so the interval is [1, 1] there and [0, 0] above 11."""
    from ctc_cad.tasks.evaluation import froc_summary

    s = froc_summary(*hand_cohort(), n_boot=200)
    c = s["curve"]
    mass = c["by_size"]["mass"]
    for t, sens, ci in zip(c["threshold"], mass["sensitivity"], mass["sensitivity_ci"], strict=True):
        want = 1.0 if t <= 11 else 0.0
        assert sens == want and ci == [want, want], (t, sens, ci)
    assert mass["total"] == 1 and c["by_size"]["small"]["total"] == 1
