"""Evaluation: matching, cohort sensitivity / FP counting and FP sources on hand examples."""

import json
import math

import numpy as np
import pytest
from hand_cohort import hand_cohort, polyp, table

from ctc_cad.tasks.evaluation import (
    FP_CATEGORIES,
    cohort_metrics,
    count_fp_sources,
    fp_at_matched_sensitivity,
    fp_sources,
    jsonable,
    match_candidates,
    metrics_to_rows,
    operating_point,
    size_class,
)

# --- matching --------------------------------------------------------------------------------


def test_match_hand_placed_polyp_radius_plus_margin_inclusive():
    gt = [polyp("p1", (20.0, 30.0, 40.0), 8.0)]  # radius 4, + 3 margin = 7 mm
    cands = [
        [20.0, 30.0, 44.0],  # on the surface
        [20.0, 37.0, 40.0],  # exactly 7 mm: inclusive
        [27.01, 30.0, 40.0],  # just outside
        [0.0, 0.0, 0.0],
    ]
    assert match_candidates(cands, gt).tolist() == ["p1", "p1", "", ""]
    assert match_candidates(cands, gt, margin_mm=0.0).tolist() == ["p1", "", "", ""]


def test_match_nearest_centre_wins_and_empty_cases():
    gt = [polyp("big", (0.0, 0.0, 0.0), 30.0), polyp("small", (0.0, 0.0, 14.0), 4.0)]
    # 12 mm from big's centre (inside 15 + 3), 2 mm from small's: small is nearer
    assert match_candidates([[0.0, 0.0, 12.0], [0.0, 0.0, -12.0]], gt).tolist() == ["small", "big"]
    assert match_candidates([[1.0, 2.0, 3.0]], []).tolist() == [""]
    assert match_candidates(np.empty((0, 3)), gt).shape == (0,)


def test_match_bad_input():
    gt = [polyp("p1", (0, 0, 0), 5)]
    with pytest.raises(ValueError, match=r"\(C, 3\)"):
        match_candidates([[1.0, 2.0]], gt)
    with pytest.raises(ValueError, match="diameter_mm"):
        match_candidates([[1.0, 2.0, 3.0]], [{"polyp_id": "a", "centre_mm": (0, 0, 0)}])
    with pytest.raises(ValueError, match="not unique"):
        match_candidates([[1.0, 2.0, 3.0]], [gt[0], gt[0]])
    with pytest.raises(ValueError, match="margin_mm"):
        match_candidates([[1.0, 2.0, 3.0]], gt, margin_mm=-1)


def test_size_classes_paper_bounds():
    assert [size_class(d) for d in (1, 5, 5.9, 6, 9, 9.9, 10, 19, 20, 45)] == [
        "small",
        "small",
        "small",
        "medium",
        "medium",
        "medium",
        "large",
        "large",
        "mass",
        "mass",
    ]
    with pytest.raises(ValueError, match="diameter"):
        size_class(0)


# --- cohort metrics on a hand example -----------------------------------------------------------


def test_cohort_sensitivity_either_position_and_per_patient_identity():
    tables, gts = hand_cohort()
    m = cohort_metrics(tables, gts)
    np.testing.assert_array_equal(m["n"], np.arange(9, 17))
    assert (m["total"], m["n_datasets"], m["n_patients"]) == (4, 4, 2)
    # P1/p1 is found in supine up to N=10 and in prone up to N=12: found up to 12
    np.testing.assert_array_equal(m["found"], [3, 3, 3, 2, 1, 1, 1, 0])
    np.testing.assert_allclose(m["sensitivity"], np.array([3, 3, 3, 2, 1, 1, 1, 0]) / 4)
    bs = m["by_size"]
    assert {k: v["total"] for k, v in bs.items()} == {"small": 1, "medium": 1, "large": 1, "mass": 1}
    np.testing.assert_array_equal(bs["small"]["found"], [1, 1, 1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(bs["medium"]["found"], [1, 1, 1, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(bs["large"]["found"], [0] * 8)  # P2's own 'p1'
    np.testing.assert_array_equal(bs["mass"]["found"], [1, 1, 1, 0, 0, 0, 0, 0])
    assert m["best_n"] == {
        "P1/p1": {"supine": 10, "prone": 12},
        "P1/p2": {"supine": 0, "prone": 15},
        "P2/p1": {"supine": 0, "prone": 0},
        "P2/q1": {"supine": 11, "prone": 0},
    }
    assert m["missed"][0] == ["P2/p1"]
    assert m["missed"][-1] == ["P1/p1", "P1/p2", "P2/p1", "P2/q1"]


def test_cohort_false_positives_per_dataset_and_patient():
    tables, gts = hand_cohort()
    m = cohort_metrics(tables, gts)
    # N=9: A has 2 FPs (20, 9), B 1, C 1, D 0; N>=10: A loses its 9-vertex FP
    np.testing.assert_array_equal(m["fp_total"], [4, 3, 3, 3, 3, 3, 3, 3])
    np.testing.assert_allclose(m["fp_per_dataset"], [1.0] + [0.75] * 7)
    # per patient: P1 = A + B = 3 then 2, P2 = 1 -> mean 2.0 then 1.5
    np.testing.assert_allclose(m["fp_per_patient"], [2.0] + [1.5] * 7)
    # a second hit on a found polyp is not a false positive
    np.testing.assert_array_equal(m["tp_candidates"][:2], [4, 4])


def test_cohort_counts_fp_sources_of_kept_false_positives():
    tables, gts = hand_cohort()
    assert "fp_sources" not in cohort_metrics(tables, gts)
    tables["A"]["fp_source"] = ["", "fold", "stool"]  # TP, FP n=20, FP n=9
    tables["B"]["fp_source"] = ["", "", ""]  # its FP (n=30) has no source
    m = cohort_metrics(tables, gts, n_range=[9, 10])
    src = m["fp_sources"]
    np.testing.assert_array_equal(src["fold"], [1, 1])
    np.testing.assert_array_equal(src["stool"], [1, 0])
    np.testing.assert_array_equal(src["unlabelled"], [2, 2])  # B's and C's (no column)
    assert sum(v[0] for v in src.values()) == m["fp_total"][0]


def test_given_size_class_wins_over_diameter():
    tables, gts = hand_cohort()
    for ds in ("C", "D"):
        gts[ds] = dict(
            gts[ds],
            polyps=[dict(p, size_class="medium") if p["polyp_id"] == "q1" else p for p in gts[ds]["polyps"]],
        )
    bs = cohort_metrics(tables, gts, n_range=[9])["by_size"]
    assert (bs["mass"]["total"], bs["medium"]["total"], bs["medium"]["found"][0]) == (0, 2, 2)


def test_polyp_found_only_in_prone_counts():
    tables, gts = hand_cohort()
    tables["A"] = table([])  # nothing in supine at all
    m = cohort_metrics(tables, gts, n_range=[12, 13])
    np.testing.assert_array_equal(m["by_size"]["small"]["found"], [1, 0])


def test_cohort_matches_centroids_when_no_polyp_id():
    tables, gts = hand_cohort()
    tables = {k: {"n_vertices": v["n_vertices"]} for k, v in tables.items()}
    # place centroids: A's first candidate on p1's surface, the rest far away
    far = [200.0, 200.0, 200.0]
    tables["A"].update(z=[0.0, far[0], far[0]], y=[2.0, far[1], far[1]], x=[0.0, far[2], far[2]])
    tables["B"].update(z=[50.0, 0.0, 200.0], y=[4.0, 2.5, 200.0], x=[0.0, 0.0, 200.0])
    tables["C"].update(z=[0.0, 200.0], y=[12.0, 200.0], x=[0.0, 200.0])
    tables["D"].update(z=[], y=[], x=[])
    m = cohort_metrics(tables, gts)
    ref = cohort_metrics(*hand_cohort())
    for key in ("found", "fp_per_dataset", "fp_per_patient"):
        np.testing.assert_array_equal(m[key], ref[key])


def test_cohort_bad_input():
    tables, gts = hand_cohort()
    with pytest.raises(ValueError, match="without candidates"):
        cohort_metrics({k: tables[k] for k in "ABC"}, gts)
    tables["A"] = table([(10, "zz")])
    with pytest.raises(ValueError, match="not in its ground truth"):
        cohort_metrics(tables, gts)
    with pytest.raises(ValueError, match="n_range"):
        cohort_metrics(*hand_cohort(), n_range=[])


# --- operating points ------------------------------------------------------------------------


def test_operating_point_largest_n_reaching_target():
    m = cohort_metrics(*hand_cohort())
    op = operating_point(m, target_sensitivity=0.75)
    assert op == {
        "n": 11,
        "sensitivity": 0.75,
        "found": 3,
        "total": 4,
        "fp_per_dataset": 0.75,
        "fp_per_patient": 1.5,
    }
    assert operating_point(m, target_sensitivity=0.5)["n"] == 12
    assert operating_point(m, target_sensitivity=1.0) is None


def test_paper_reduction_at_matched_sensitivity():
    # the paper's two operating points, 47/53 each: kernel N=13, two-stage N=16
    def fake(n_at, fp):
        n = np.arange(9, 17)
        found = np.where(n <= n_at, 47, 46)
        return {
            "n": n,
            "total": 53,
            "found": found,
            "sensitivity": found / 53,
            "fp_per_dataset": np.where(n == n_at, fp, np.nan),
            "fp_per_patient": 2 * np.full(8, fp),
        }

    c = fp_at_matched_sensitivity(fake(13, 33.5), fake(16, 18.6))
    assert c["target_sensitivity"] == pytest.approx(47 / 53)
    assert round(100 * c["target_sensitivity"], 1) == 88.7
    assert (c["a"]["n"], c["b"]["n"]) == (13, 16)
    assert round(100 * c["fp_reduction"], 1) == 44.5


def test_matched_sensitivity_default_target_is_common_maximum():
    tables, gts = hand_cohort()
    a = cohort_metrics(tables, gts)
    # method b: no false positives in A, and misses P2/q1 entirely
    tables_b = dict(tables, A=table([(10, "p1")]), C=table([(16, "")]))
    b = cohort_metrics(tables_b, gts)
    c = fp_at_matched_sensitivity(a, b)
    assert c["target_sensitivity"] == 0.5  # b finds at most 2 of 4
    assert (c["a"]["n"], c["b"]["n"]) == (12, 12)
    # FP/dataset at N=12: a = 0.75, b = (0 + 1 + 1 + 0)/4 = 0.5
    assert c["fp_reduction"] == pytest.approx(1 - 0.5 / 0.75)


# --- FP sources ------------------------------------------------------------------------------


def test_fp_sources_by_label_share_and_priority():
    samples = [
        [9, 9, 9, 4, 4, 4, 3],  # fold crest
        [9, 9, 6, 6, 3, 3, 3, 3],  # stool on the wall (stool share 1/3 beats wall)
        [9, 8, 8, 3, 3, 3, 3, 3, 3, 3],  # tagged fluid 2/9 >= 0.2
        [9, 9, 3, 3, 1, 2],  # plain wall
        [9, 9, 9, 0],  # air only
        [9, 4, 3, 3, 3, 3, 3, 3, 3, 3, 3],  # fold share 1/10 < 0.2: wall
        [9, 5, 5, 3, 3],  # polyp tissue nearby
    ]
    cands = np.zeros((len(samples), 3))
    cats = fp_sources(cands, samples).tolist()
    assert fp_sources(samples).tolist() == cats  # samples-only call
    assert cats == ["fold", "stool", "fluid", "wall", "other", "wall", "polyp-adjacent"]
    counts = count_fp_sources(cats)
    assert list(counts) == list(FP_CATEGORIES)
    assert counts == {
        **dict.fromkeys(FP_CATEGORIES, 0),
        **{"polyp-adjacent": 1, "stool": 1, "fluid": 1, "fold": 1, "wall": 2, "other": 1},
    }


def test_fp_sources_bone_metal_and_extracolonic_come_first():
    samples = [
        [9, 11, 11, 4, 4, 4, 3],  # bone near a fold: the surface is wrong, bone wins
        [12, 12, 1, 1, 1, 1, 1, 1],  # metal (a prosthesis meshed as wall)
        [18, 3, 3, 3],  # calcified plaque
        [13, 13, 13, 3, 3, 1],  # contrast-filled bladder
        [17, 17, 1, 1, 2, 2, 2],  # small-bowel gas is not colonic air
        [15, 15, 0, 9, 4, 4],  # field-of-view padding counts as air
        [9, 11, 3, 3, 3, 3, 3, 3, 3, 3, 3],  # one bone sample in ten: wall
    ]
    assert fp_sources(samples).tolist() == [
        "bone-metal",
        "bone-metal",
        "bone-metal",
        "extracolonic",
        "extracolonic",
        "fold",
        "wall",
    ]


def test_fp_sources_geometric_adjacency_and_callable_lookup():
    gt = [polyp("p1", (0.0, 0.0, 0.0), 10.0)]  # radius 5 + 5 mm adjacency
    cands = np.array([[0.0, 0.0, 9.5], [0.0, 0.0, 10.5]])

    def lookup(zyx):
        return np.array([9, 4, 4], dtype=np.uint8)

    assert fp_sources(cands, lookup, polyps=gt).tolist() == ["polyp-adjacent", "fold"]
    assert fp_sources(cands, lookup).tolist() == ["fold", "fold"]
    with pytest.raises(ValueError, match="centroids"):
        fp_sources([[9, 4]], polyps=gt)
    with pytest.raises(ValueError, match="samples for"):
        fp_sources(cands, [[9]])
    with pytest.raises(ValueError, match="unknown"):
        count_fp_sources(["fold", "bone"])


# --- rows and JSON ---------------------------------------------------------------------------


def test_rows_and_json():
    m = cohort_metrics(*hand_cohort(), n_range=[9, 16])
    rows = metrics_to_rows(m, method="kernel")
    assert [r["n"] for r in rows] == [9, 16]
    assert rows[0]["method"] == "kernel" and rows[0]["found"] == 3 and rows[0]["total_mass"] == 1
    assert rows[1]["fp_per_patient"] == 1.5
    empty = cohort_metrics({"X": table([])}, {"X": {"patient_id": "P", "polyps": []}})
    assert math.isnan(empty["sensitivity"][0])
    text = json.dumps(jsonable(empty))  # NaN -> null, arrays -> lists
    assert json.loads(text)["sensitivity"][0] is None
