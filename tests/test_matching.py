"""Supine–prone correspondence: centreline from a wall mesh, registration, candidate matching."""

import numpy as np
import pytest
from hand_cohort import logistic_model
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from ctc_cad.tasks import matching as m
from ctc_cad.workflows.classify import match_columns, match_inputs, pair_datasets, score_rows


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _u_curve(step=0.25):
    """An inverted U in (z, x): two 80 mm legs joined by a half circle of radius 30 mm, y = 0."""
    leg = np.arange(0.0, 80.0, step)
    th = np.arange(0.0, np.pi, step / 30.0)
    left = np.stack([10 + leg, 0 * leg, -30 + 0 * leg], axis=1)
    arc = np.stack([90 + 30 * np.sin(th), 0 * th, -30 * np.cos(th)], axis=1)
    right = np.stack([90 - leg, 0 * leg, 30 + 0 * leg], axis=1)
    return np.concatenate([left, arc, right]), 2 * 80 + np.pi * 30


def _tube_mesh(curve, radius, *, h=1.0, pad=12.0):
    """Wall mesh of the tube of ``radius`` around ``curve`` (capped), normals into the lumen."""
    lo = curve.min(axis=0) - radius - pad
    hi = curve.max(axis=0) + radius + pad
    axes = [np.arange(a, b, h) for a, b in zip(lo, hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    d, _ = cKDTree(curve).query(grid)
    sdf = d.reshape([len(a) for a in axes]) - radius
    verts, faces, normals, _ = marching_cubes(sdf, 0.0, spacing=(h, h, h))
    # marching_cubes' normals point down the field: towards the curve, into the lumen
    _, i = cKDTree(curve).query(verts + lo)
    assert np.all(np.einsum("ij,ij->i", curve[i] - verts - lo, normals) > 0)
    return verts + lo, faces, normals


def test_kabsch_recovers_a_rigid_transform():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(40, 3)) * 30
    R = _rotation([0.3, -1.0, 0.5], 2.7)
    t = np.array([5.0, -12.0, 40.0])
    R2, t2 = m.kabsch(src, src @ R.T + t)
    assert np.allclose(R2, R, atol=1e-10) and np.allclose(t2, t, atol=1e-9)
    assert np.isclose(np.linalg.det(R2), 1.0)
    with pytest.raises(ValueError, match="src and dst"):
        m.kabsch(src[:2], src[:2])


def test_centreline_of_a_u_tube_follows_the_curve_from_its_lowest_end():
    curve, length = _u_curve()
    curve = curve + [0.0, 3.0, 0.0]
    verts, _, normals = _tube_mesh(curve, 9.0)
    cl = m.lumen_centreline(verts, normals)
    pts, s = cl["points"], cl["s_mm"]
    assert np.all(np.diff(s) > 0)
    # on the curve (the capped ends run on up to a radius past it), and covering all of it
    d_out, _ = cKDTree(curve).query(pts)
    d_back, _ = cKDTree(pts).query(curve)
    inner = (s > 12) & (s < s[-1] - 12)
    assert np.median(d_out[inner]) < 1.0 and d_out[inner].max() < 3.0 and d_out.max() < 9.5
    assert d_back.max() < 3.0
    assert length - 5 < s[-1] < length + 2 * 9.0
    # from the lowest-z end: both legs start at z = 10; the path starts at one of them
    assert pts[0, 0] < 15 and pts[-1, 0] < 15
    assert pts[len(pts) // 2, 0] > 100  # the half circle's top in the middle


def test_centreline_chains_two_pieces_of_a_split_colon():
    z = np.arange(0.0, 240.0, 0.25)
    line = np.stack([z, 0 * z, 0 * z], axis=1)
    v1, _, n1 = _tube_mesh(line[z < 100], 10.0, pad=4)
    v2, _, n2 = _tube_mesh(line[z > 140], 10.0, pad=4)
    cl = m.lumen_centreline(np.concatenate([v2, v1]), np.concatenate([n2, n1]))
    pts, s = cl["points"], cl["s_mm"]
    assert np.all(np.diff(s) > 0)
    assert pts[0, 0] < 0 and pts[-1, 0] > 239  # from the bottom of the lower piece to the top
    assert np.all(np.diff(pts[:, 0]) > -0.5)  # never runs back
    assert s[-1] == pytest.approx(240 + 2 * 10, abs=10)  # the gap counts its straight length


def _space_curve(n=700, step=2.0):
    """A long non-planar curve (mm): a wandering 3-D path with several loops."""
    t = np.linspace(0, 1, 4000)
    c = np.stack(
        [
            300 * t + 40 * np.sin(9 * t),
            120 * np.sin(2 * np.pi * 1.5 * t) + 20 * np.cos(11 * t),
            140 * np.cos(2 * np.pi * 1.1 * t) + 25 * np.sin(7 * t),
        ],
        axis=1,
    )
    pts, s = m._resample(c, step)
    return pts, s


def _move(p, R, t, amp=2.5, lam=180.0):
    """A rigid move and a smooth bend (displacement of ``amp`` mm, wavelength ``lam``)."""
    q = p @ R.T + t
    w = 2 * np.pi / lam
    return q + amp * np.stack([np.sin(w * q[:, 1]), np.sin(w * q[:, 2] + 1), np.sin(w * q[:, 0] + 2)], axis=1)


def test_registration_carries_wall_points_across_a_turn_and_a_bend():
    pts, s = _space_curve()
    R = _rotation([1.0, 0.05, -0.04], np.pi + 0.1)  # about the long (z) axis, tilted
    t = np.array([8.0, -5.0, 4.0])
    b_pts = _move(pts, R, t)
    # B's centreline is resampled and its first 20 mm are missing (lumen ends differ)
    b_res, b_s = m._resample(b_pts[10:], 1.5)
    rng = np.random.default_rng(1)
    # wall points of A at 15 mm from the curve, every ~120 mm: "polyps", fixed to the wall
    idx = np.arange(40, len(pts) - 40, 60)
    tang = np.gradient(pts, axis=0)[idx]
    side = np.cross(tang, rng.normal(size=(len(idx), 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    polyps_a = pts[idx] + 15 * side
    polyps_b = _move(polyps_a, R, t)
    # "stool" in B: wall points far along the colon from every polyp
    far = np.arange(70, len(pts) - 40, 60)
    stool_b = _move(pts[far] + 15 * np.roll(side, 1, axis=0)[: len(far)], R, t)
    cands_b = np.concatenate([polyps_b, stool_b])
    out = m.match_positions({"points": pts, "s_mm": s}, {"points": b_res, "s_mm": b_s}, polyps_a, cands_b)
    assert np.array_equal(out["a"]["partner"], np.arange(len(idx)))
    assert out["a"]["matched"].all() and out["a"]["distance_mm"].max() < 4.0
    # the local fits take up part of the bend (3-4 mm here) that no single rigid move can
    bend = np.linalg.norm(polyps_b - (polyps_a @ R.T + t), axis=1)
    assert np.median(out["a"]["distance_mm"]) < 0.8 * np.median(bend)
    # the other way: B's polyps find A's, B's stool finds nothing within the tolerance
    assert np.array_equal(out["b"]["partner"][: len(idx)], np.arange(len(idx)))
    assert out["b"]["distance_mm"][: len(idx)].max() < 4.0
    assert not out["b"]["matched"][len(idx) :].any()
    # the arclength map: A's sample i is B's moved sample i, at B's own arclength (its first
    # 20 mm missing, and the bend stretches it)
    reg = m.register_centrelines(pts, s, b_res, b_s)
    true_sb = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(b_pts, axis=0), axis=1))])
    true_sb -= true_sb[10]
    mid = (s > 60) & (s < s[-1] - 60)
    err = np.abs(reg["s_b"][mid] - true_sb[mid])
    assert np.median(err) < 2.0 and err.max() < 6.0
    assert np.median(reg["residual_mm"]) < 1.5


def test_registration_rejects_bad_input():
    pts, s = _space_curve()
    with pytest.raises(ValueError, match="a_s must increase"):
        m.register_centrelines(pts, s[::-1], pts, s)
    with pytest.raises(ValueError, match="b_points"):
        m.register_centrelines(pts, s, pts[:2], s[:2])
    with pytest.raises(ValueError, match="tolerance_mm"):
        m.match_positions(
            {"points": pts, "s_mm": s}, {"points": pts, "s_mm": s}, pts[:1], pts[:1], tolerance_mm=0
        )
    with pytest.raises(ValueError, match="verts"):
        m.lumen_grid(np.zeros((0, 3)), np.zeros((0, 3)))


@pytest.fixture(scope="module")
def phantom_patient():
    from ctc_cad.tasks import phantom as ph

    plan = ph.cohort_plan(4, seed=3)
    pat = ph.patient_spec(plan[1], scale="paper")  # three polyps
    out = {}
    for pos in ("supine", "prone"):
        spec = ph.dataset_spec(pat, pos)
        gt = ph.ground_truth(spec)
        c = ph.to_dataset_frame(spec, pat["centreline"]["c"][::4])
        pts, s = m._resample(c, 2.0)
        out[pos] = {"centreline": {"points": pts, "s_mm": s}, "polyps": gt["polyps"]}
    return out


def test_phantom_polyps_are_paired_across_positions(phantom_patient):
    sup, pro = phantom_patient["supine"], phantom_patient["prone"]
    ids = [p["polyp_id"] for p in sup["polyps"]]
    assert len(ids) >= 2 and ids == [p["polyp_id"] for p in pro["polyps"]]
    for key, tol in (("base_mm", 5.0), ("centre_mm", m.MATCH_TOLERANCE_MM)):
        a = np.array([p[key] for p in sup["polyps"]])
        b = np.array([p[key] for p in pro["polyps"]])
        # prone is turned ~180 degrees: without the registration the polyps are far apart
        assert np.linalg.norm(a - b, axis=1).min() > 50
        out = m.match_positions(sup["centreline"], pro["centreline"], a, b)
        assert np.array_equal(out["a"]["partner"], np.arange(len(a)))
        assert np.array_equal(out["b"]["partner"], np.arange(len(b)))
        assert out["a"]["distance_mm"].max() < tol and out["b"]["distance_mm"].max() < tol


def _rows(points, method="kernel", n_vertices=20):
    return [
        {"method": method, "n_vertices": str(n_vertices), "z": p[0], "y": p[1], "x": p[2]} for p in points
    ]


def test_match_columns_of_candidate_rows(phantom_patient):
    sup, pro = phantom_patient["supine"], phantom_patient["prone"]
    a = np.array([p["centre_mm"] for p in sup["polyps"]])
    b = np.array([p["centre_mm"] for p in pro["polyps"]])
    rows_a = _rows(a) + _rows(a[:1], method="two-stage")
    rows_b = _rows(b[1:]) + _rows(b[:1], n_vertices=3)  # the first polyp is too small in B
    own = match_inputs(rows_a, {k: v.tolist() for k, v in sup["centreline"].items()})
    partner = match_inputs(rows_b, {k: v.tolist() for k, v in pro["centreline"].items()})
    assert len(partner["zyx"]["kernel"]) == len(b) - 1
    cols = match_columns(rows_a, own, partner)
    assert [c["matched"] for c in cols] == [0] + [1] * (len(a) - 1) + [0]
    assert cols[0]["match_distance_mm"] > m.MATCH_TOLERANCE_MM
    assert cols[-1]["match_distance_mm"] == m.MATCH_CAP_MM  # B has no two-stage candidate
    assert all(0 <= c["match_distance_mm"] <= m.MATCH_CAP_MM for c in cols)
    # no partner, or no centreline: empty
    assert all(c == {"matched": "", "match_distance_mm": ""} for c in match_columns(rows_a, own, None))
    assert match_columns(rows_a, dict(own, centreline=None), partner)[0]["matched"] == ""


def test_pair_datasets_needs_one_supine_and_one_prone():
    pairs = pair_datasets(
        {
            "a_s": ("A", "supine"),
            "a_p": ("A", "Prone"),
            "b_s": ("B", "supine"),
            "c_s": ("C", "supine"),
            "c_s2": ("C", "supine"),
            "c_p": ("C", "prone"),
            "d": ("D", None),
        }
    )
    assert pairs == {"a_s": "a_p", "a_p": "a_s"}


def test_score_rows_uses_the_match_columns():
    model = logistic_model(["matched", "match_distance_mm"], [2.0, -0.1], fill=[0.0, 50.0])
    from ctc_cad.tasks.classifier import validate_model

    rows = [
        {"n_vertices": "20", "matched": "1", "match_distance_mm": "3.0"},
        {"n_vertices": "20", "matched": "0", "match_distance_mm": "40.0"},
        {"n_vertices": "5", "matched": "1", "match_distance_mm": "3.0"},
        {"n_vertices": "20", "matched": "", "match_distance_mm": ""},  # no partner: the fill
    ]
    for r in rows:
        r.update(method="kernel", score="", detected="")
    other = {"method": "two-stage", "n_vertices": "20", "matched": "1", "match_distance_mm": "3.0"}
    other.update(score="", detected="")
    rows.append(other)
    score_rows(rows, validate_model(dict(model, method="kernel")))
    assert other["score"] == "" and other["detected"] == ""  # another estimator's: not scored
    rows.pop()
    expit = lambda z: 1 / (1 + np.exp(-z))  # noqa: E731
    assert rows[0]["score"] == pytest.approx(expit(2.0 - 0.3)) and rows[0]["detected"] == 1
    assert rows[1]["score"] == pytest.approx(expit(-4.0)) and rows[1]["detected"] == 0
    assert rows[2]["score"] == "" and rows[2]["detected"] == 0
    assert rows[3]["score"] == pytest.approx(expit(-5.0))
