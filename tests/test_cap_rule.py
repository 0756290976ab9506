"""The cap rule (tasks.candidates.find_cap_candidates) on analytic height fields, and how its rows
flow through candidates.csv, the classifier and the detected rows beside the paper's filter."""

import numpy as np
import pytest
from hand_cohort import logistic_model

from ctc_cad.tasks.candidates import (
    candidate_rows,
    detected_rows,
    find_candidates,
    find_cap_candidates,
    is_paper_rule,
)
from ctc_cad.tasks.classifier import score_marks, scores_row, validate_model

STEP = 0.25
EXTENT = 16.0


def graph_mesh(height):
    """The surface y = -h(z, x) on a square grid, lumen (air) towards -y, with its exact
    curvature in the lumen convention (a bump into the air: H < 0, k2 <= k1 < 0)."""
    g = np.arange(-EXTENT, EXTENT + STEP / 2, STEP)
    zz, xx = np.meshgrid(g, g, indexing="ij")
    z, x = zz.ravel(), xx.ravel()
    verts = np.stack([z, -height(z, x), x], axis=1)
    n = len(g)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + n], 1), np.stack([i + 1, i + n + 1, i + n], 1)])
    # derivatives of the closed form by central differences at 1e-4 mm (errors ~1e-7 mm^-1)
    e = 1e-4
    hz = (height(z + e, x) - height(z - e, x)) / (2 * e)
    hx = (height(z, x + e) - height(z, x - e)) / (2 * e)
    h0 = height(z, x)
    hzz = (height(z + e, x) - 2 * h0 + height(z - e, x)) / e**2
    hxx = (height(z, x + e) - 2 * h0 + height(z, x - e)) / e**2
    hzx = (height(z + e, x + e) - height(z + e, x - e) - height(z - e, x + e) + height(z - e, x - e)) / (
        4 * e * e
    )
    w = 1 + hz**2 + hx**2
    H = ((1 + hx**2) * hzz - 2 * hz * hx * hzx + (1 + hz**2) * hxx) / (2 * w**1.5)
    K = (hzz * hxx - hzx**2) / w**2
    root = np.sqrt(np.maximum(H * H - K, 0.0))
    return verts, faces, H, H + root, H - root


def dome(D, h):
    """A flat lesion: a spherical dome of height h over a footprint of diameter D on the wall
    (sphere radius (D²/4 + h²) / 2h, so H = -2h / (D²/4 + h²) over the whole dome)."""
    R = (D * D / 4 + h * h) / (2 * h)
    return lambda z, x: np.maximum(np.sqrt(np.maximum(R * R - z * z - x * x, 0.0)) - (R - h), 0.0)


def near(table, point, r):
    c = np.stack([table["z"], table["y"], table["x"]], axis=1)
    return np.flatnonzero(np.linalg.norm(c - np.asarray(point), axis=1) <= r)


@pytest.mark.parametrize("D, h", [(14.0, 2.0), (10.0, 1.0), (15.0, 2.5)])
def test_a_flat_lesion_is_a_cap_the_papers_window_misses(D, h):
    verts, faces, H, k1, k2 = graph_mesh(dome(D, h))
    apex = (0.0, -h, 0.0)
    on = np.hypot(verts[:, 0], verts[:, 2]) < D / 2 - 0.5
    np.testing.assert_allclose(H[on], -2 * h / (D * D / 4 + h * h), rtol=1e-4)  # outside the paper's window
    paper = find_candidates(verts, faces, H, k1, k2)
    assert len(near(paper, apex, D / 2 + 3)) == 0
    cap = find_cap_candidates(verts, faces, H, k1, k2)
    hit = near(cap, (0.0, -h / 2, 0.0), 1.5)
    assert cap.n_vertices.size == 1 and len(hit) == 1  # one cluster, centred on the lesion
    # the flat wall (H = 0) and the rim (a concave junction) are not caps: the cluster's area
    # is the part of the lesion with H <= -0.03, a disc of most of its footprint
    inside = on & (H <= -0.03)
    assert cap["n_vertices"][0] >= 0.9 * inside.sum()
    assert cap["area_mm2"][0] <= np.pi * (D / 2) ** 2 * 1.1
    # a lower bound the lesion does not reach finds nothing
    assert find_cap_candidates(verts, faces, H, k1, k2, h_window_cm=(-8, -1)).n_vertices.size == 0


def test_a_polyp_on_a_fold_is_its_own_cap_not_part_of_the_crest():
    r_fold, r_polyp, c_polyp = 3.0, 3.0, 1.5

    def fold_and_polyp(z, x):
        ridge = np.sqrt(np.maximum(r_fold**2 - x * x, 0.0))
        ball = c_polyp + np.sqrt(np.maximum(r_polyp**2 - z * z - x * x, 0.0))
        return np.maximum(ridge, np.where(z * z + x * x < r_polyp**2, ball, 0.0))

    verts, faces, H, k1, k2 = graph_mesh(fold_and_polyp)
    apex = (0.0, -(c_polyp + r_polyp), 0.0)
    paper = find_candidates(verts, faces, H, k1, k2)
    # the paper's filter: crest and polyp are one cluster, whose mean SI is the crest's
    merged = find_candidates(verts, faces, H, k1, k2, si_max=1e9)
    k = near(merged, apex, 16.0)
    assert len(k) == 1 and merged["mean_SI"][k[0]] > 1.2 and merged["n_vertices"][k[0]] > 5 * 120
    assert len(near(paper, apex, 10.0)) == 0
    cap = find_cap_candidates(verts, faces, H, k1, k2)
    assert cap.n_vertices.size == 1
    c = np.array([cap["z"][0], cap["y"][0], cap["x"][0]])
    assert np.linalg.norm(c[[0, 2]]) < 0.5 and c[1] < -(c_polyp + 1.0)  # on the polyp's dome
    assert cap["mean_SI"][0] < 0.5  # a sphere's cap
    # no cap anywhere along the crest itself (SI = 2 there)
    crest = (np.abs(verts[:, 0]) > r_polyp + 1) & (np.abs(verts[:, 2]) < r_fold - 0.5)
    assert np.all(cap["labels"][crest] < 0)


def test_cap_rule_bad_input():
    verts, faces, H, k1, k2 = graph_mesh(dome(10.0, 2.0))
    with pytest.raises(ValueError, match="si_vertex_max"):
        find_cap_candidates(verts, faces, H, k1, k2, si_vertex_max=3.0)
    with pytest.raises(ValueError, match="exclude"):
        find_cap_candidates(verts, faces, H, k1, k2, exclude=np.zeros(3, bool))
    with pytest.raises(ValueError, match="rule"):
        candidate_rows(
            find_cap_candidates(verts, faces, H, k1, k2),
            dataset_id="d",
            method="kernel",
            rule="flat",
            spacing=(1, 1, 1),
            origin=(0, 0, 0),
        )


def _rows():
    """Rows of a dataset: a paper cluster (30 vertices) and a cap cluster on one polyp 1 mm
    apart (z = 30, 31), and a cap cluster on a flat lesion the paper's filter has no row for."""
    verts, faces, H, k1, k2 = graph_mesh(dome(12.0, 2.0))
    cap = find_cap_candidates(verts, faces, H, k1, k2)
    common = {"dataset_id": "d", "method": "kernel", "spacing": (1, 1, 1), "origin": (0, 0, 0)}
    flat = candidate_rows(cap, rule="cap", **common)[0]
    paper = {k: np.asarray(v)[:1] for k, v in cap.items() if k != "labels"}
    paper["z"] = paper["z"] + 30.0
    paper["n_vertices"] = np.array([30])
    paper_row = candidate_rows(paper, **common)[0]
    twin = dict(flat, z=31.0, n_vertices=25, candidate_id="d-kernel-cap-001")
    return [paper_row, twin, flat]


def test_rule_column_ids_and_detected_rows_without_a_model():
    rows = _rows()
    assert [r["rule"] for r in rows] == ["paper", "cap", "cap"]
    assert rows[0]["candidate_id"] == "d-kernel-000" and rows[2]["candidate_id"] == "d-kernel-cap-000"
    assert [is_paper_rule(r) for r in rows] == [True, False, False]
    assert is_paper_rule({"method": "kernel"})  # a results folder from before the column
    # no classifier: the paper's filter decides, and a cap-rule row is never detected
    assert [r["candidate_id"] for r in detected_rows(rows)] == ["d-kernel-000"]
    scored = [dict(r, detected=1) for r in rows]
    assert len(detected_rows(scored)) == 3  # a classifier's verdict holds for every rule


def _model(rules):
    extra = {"rules": rules} if rules is not None else {}
    return validate_model(
        logistic_model(
            ["n_vertices", "rule=cap"],
            [0.1, 1.0],
            intercept=-2.0,
            threshold=0.0,
            methods=["kernel"],
            merge_mm=5.0,
            **extra,
        )
    )


def test_models_score_the_rules_they_were_trained_on_and_merge_them_into_marks():
    rows = _rows()
    table = {k: [r[k] for r in rows] for k in ("method", "rule", "n_vertices", "z", "y", "x")}
    old = _model(None)  # a model from before the cap rule: the paper's rows only
    assert old["rules"] == ["paper"]
    s, det, mark = score_marks(table, old)
    assert np.isfinite(s).tolist() == [True, False, False] and mark.tolist() == [0, -1, -1]
    both = _model(["paper", "cap"])
    s, det, mark = score_marks(table, both)
    z = np.array([0.1 * rows[k]["n_vertices"] + (k > 0) - 2.0 for k in range(3)])
    np.testing.assert_allclose(s, 1 / (1 + np.exp(-z)))
    # the paper's and the cap rule's rows of one spot are one mark, at the better (the cap
    # row: 25 vertices and the rule's weight against 30); the flat lesion is a mark of its own
    assert s[1] > s[0] and mark.tolist() == [1, 1, 2] and det.tolist() == [False, True, True]
    assert scores_row("kernel", "cap", both) and not scores_row("kernel", "cap", old)
    assert scores_row("kernel", "", old) and not scores_row("two-stage", "paper", both)
    with pytest.raises(ValueError, match="rules"):
        _model(["paper", "flat"])


def _two_rule_tables(n_patients, seed):
    """Kernel candidates of both rules: every false positive found by both (1 mm apart), the
    polyp only by the paper's filter in even patients and only by the cap rule (a flat lesion)
    in odd ones."""
    from test_classifier import two_source_tables

    return two_source_tables(n_patients, seed, column="rule", first="paper", second="cap", method="kernel")


def test_a_model_of_both_rules_finds_what_either_finds():
    from ctc_cad.tasks.training import fit_model

    tables, truths = _two_rule_tables(12, seed=5)
    both = fit_model(
        tables, truths, fp_target=2.0, methods=["kernel"], rules=("paper", "cap"), ablation=False
    )
    assert both["rules"] == ["paper", "cap"] and both["features"][-1] == "rule=cap"
    assert both["training"]["rules"] == ["paper", "cap"]
    op = both["training"]["cv"]["operating_point"]
    assert op["sensitivity_all"] > 0.9 and op["fp_per_dataset"] <= 2.0
    # the paper's rows alone (the cap rows dropped from the same tables) reach half the polyps
    paper = fit_model(tables, truths, fp_target=2.0, ablation=False)
    assert paper["rules"] == ["paper"] and "rule=cap" not in paper["features"]
    assert paper["training"]["n_candidates"] < both["training"]["n_candidates"]
    assert paper["training"]["cv"]["operating_point"]["sensitivity_all"] <= 0.5
    with pytest.raises(ValueError, match="needs methods"):
        fit_model(tables, truths, rules=("paper", "cap"), ablation=False)
    with pytest.raises(ValueError, match="rules"):
        fit_model(tables, truths, methods=["kernel"], rules=("paper", "paper"), ablation=False)
