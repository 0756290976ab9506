"""Candidates: sphericity index and the paper's §3.1 filter on hand-built meshes."""

import numpy as np
import pytest

from ctc_cad.tasks.candidates import (
    CANDIDATE_COLUMNS,
    candidates_to_rows,
    find_candidates,
    find_cap_candidates,
    select_min_vertices,
    sphericity_index,
    vertex_areas,
)


def grid_strip(n_rows, n_cols, spacing=1.0):
    """Vertices on a flat grid (z = 0, y = row, x = col) and two triangles per cell."""
    r, c = np.meshgrid(np.arange(n_rows), np.arange(n_cols), indexing="ij")
    verts = np.stack([np.zeros(r.size), r.ravel() * spacing, c.ravel() * spacing], axis=1)
    faces = []
    for i in range(n_rows - 1):
        for j in range(n_cols - 1):
            a, b = i * n_cols + j, i * n_cols + j + 1
            d, e = (i + 1) * n_cols + j, (i + 1) * n_cols + j + 1
            faces += [(a, b, d), (b, e, d)]
    return verts, np.array(faces, dtype=np.int64)


# --- sphericity index ------------------------------------------------------------------------


def test_si_sphere_zero_cylinder_two():
    assert sphericity_index(-0.2, -0.2) == 0.0
    assert sphericity_index(0.0, -0.5) == 2.0
    # k1 = -0.1, k2 = -0.3: 2 * (-0.2) / (-0.4) = 1
    assert sphericity_index(-0.1, -0.3) == pytest.approx(1.0, abs=1e-15)


def test_si_equals_ratio_form_on_elliptic_caps():
    rng = np.random.default_rng(0)
    k2 = -rng.uniform(0.05, 1.0, 200)
    k1 = k2 * rng.uniform(0.0, 1.0, 200)  # k2 <= k1 <= 0
    H = (k1 + k2) / 2
    np.testing.assert_allclose(sphericity_index(k1, k2), (k1 - k2) / np.abs(H), rtol=1e-12)
    si = sphericity_index(k1, k2)
    assert np.all((si >= 0) & (si <= 2))


def test_si_undefined_outside_domain():
    k1 = np.array([0.1, 0.0, 0.2, np.nan, -0.1])
    k2 = np.array([-0.5, 0.0, 0.1, -0.2, np.nan])
    assert np.all(np.isnan(sphericity_index(k1, k2)))


def test_si_argument_order_irrelevant_and_shape_checked():
    assert sphericity_index(-0.3, -0.1) == sphericity_index(-0.1, -0.3)
    with pytest.raises(ValueError, match="same shape"):
        sphericity_index(np.zeros(3), np.zeros(2))


# --- find_candidates on a hand-built strip ------------------------------------------------


def strip_case():
    """2 x 8 strip; columns: 0-1 sphere cap, 2 out of window, 3-5 elliptic, 6 NaN,
    7 on the window's two boundaries."""
    verts, faces = grid_strip(2, 8)
    n_cols = 8
    H = np.full(16, -0.05)
    k1 = np.full(16, -0.05)
    k2 = np.full(16, -0.05)

    def setv(col, h, a, b):
        for row in (0, 1):
            v = row * n_cols + col
            H[v], k1[v], k2[v] = h, a, b

    for col in (0, 1):
        setv(col, -0.3, -0.3, -0.3)  # SI 0
    for col in (3, 4, 5):
        setv(col, -0.2, -0.1, -0.3)  # SI 1
    setv(6, np.nan, np.nan, np.nan)
    H[7], k1[7], k2[7] = -0.1, -0.1, -0.1  # upper boundary, -1 cm^-1
    H[15], k1[15], k2[15] = -0.8, -0.8, -0.8  # lower boundary, -8 cm^-1
    return verts, faces, H, k1, k2


def test_given_vertex_areas_are_used_and_checked():
    """``areas=`` (the workflow makes them once per mesh) gives the table computed without it;
    other areas change only the area columns; a wrong shape is refused."""
    verts, faces, H, k1, k2 = strip_case()
    plain = find_candidates(verts, faces, H, k1, k2)
    given = find_candidates(verts, faces, H, k1, k2, areas=vertex_areas(verts, faces))
    for col in (*CANDIDATE_COLUMNS, "labels"):
        np.testing.assert_array_equal(np.asarray(given[col]), np.asarray(plain[col]))
    doubled = find_candidates(verts, faces, H, k1, k2, areas=2.0 * vertex_areas(verts, faces))
    np.testing.assert_allclose(doubled["area_mm2"], 2.0 * np.asarray(plain["area_mm2"]))
    np.testing.assert_allclose(
        doubled["equivalent_diameter_mm"], np.sqrt(2.0) * plain["equivalent_diameter_mm"]
    )
    for col in ("z", "y", "x", "n_vertices", "mean_H", "mean_SI", "n_si_defined", "labels"):
        np.testing.assert_array_equal(np.asarray(doubled[col]), np.asarray(plain[col]))
    cap = find_cap_candidates(
        verts, faces, H, k1, k2, min_area_mm2=0.0, areas=2.0 * vertex_areas(verts, faces)
    )
    np.testing.assert_allclose(
        cap["area_mm2"],
        2.0 * np.asarray(find_cap_candidates(verts, faces, H, k1, k2, min_area_mm2=0.0)["area_mm2"]),
    )
    with pytest.raises(ValueError, match="areas must have shape"):
        find_candidates(verts, faces, H, k1, k2, areas=np.ones(3))
    nothing = np.full_like(H, np.nan)  # no passing vertex: the areas are still checked
    with pytest.raises(ValueError, match="areas must have shape"):
        find_candidates(verts, faces, nothing, k1, k2, areas=np.ones(3))
    for bad in (np.nan, -1.0):
        wrong = vertex_areas(verts, faces)
        wrong[0] = bad
        with pytest.raises(ValueError, match="areas must be finite and non-negative"):
            find_candidates(verts, faces, H, k1, k2, areas=wrong)


def test_strip_clusters_exact():
    verts, faces, H, k1, k2 = strip_case()
    t = find_candidates(verts, faces, H, k1, k2)
    # sorted by (z, y, x): all z = 0, centroids y = 0.5; x = 0.5, 4, 7
    np.testing.assert_array_equal(t["n_vertices"], [4, 6, 2])
    np.testing.assert_allclose(t["x"], [0.5, 4.0, 7.0])
    np.testing.assert_allclose(t["y"], [0.5, 0.5, 0.5])
    np.testing.assert_allclose(t["z"], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(t["mean_H"], [-0.3, -0.2, -0.45])
    np.testing.assert_allclose(t["mean_SI"], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_array_equal(t["n_si_defined"], [4, 6, 2])
    expected = np.full(16, -1)
    for row, cols in ((0, (0, 1)), (1, (3, 4, 5)), (2, (7,))):
        for c in cols:
            expected[[c, 8 + c]] = row
    np.testing.assert_array_equal(t["labels"], expected)


def test_window_boundaries_inclusive_and_exclusive():
    verts, faces, H, k1, k2 = strip_case()
    H2, k12, k22 = H.copy(), k1.copy(), k2.copy()
    H2[7] = k12[7] = k22[7] = -0.0999
    H2[15] = k12[15] = k22[15] = -0.8001
    t = find_candidates(verts, faces, H2, k12, k22)
    np.testing.assert_array_equal(t["n_vertices"], [4, 6])
    assert np.all(t["labels"][[7, 15]] == -1)


def test_window_order_and_custom_window():
    verts, faces, H, k1, k2 = strip_case()
    a = find_candidates(verts, faces, H, k1, k2, h_window_cm=(-1.0, -8.0))
    b = find_candidates(verts, faces, H, k1, k2)
    for key in b:
        np.testing.assert_array_equal(a[key], b[key])
    # a window of -2.5..-1.5 cm^-1 keeps only the SI-1 block (H = -0.2 mm^-1)
    c = find_candidates(verts, faces, H, k1, k2, h_window_cm=(-2.5, -1.5))
    np.testing.assert_array_equal(c["n_vertices"], [6])


def test_nan_curvature_never_passes():
    verts, faces, H, k1, k2 = strip_case()
    # finite H but a NaN principal curvature: still excluded
    H[0] = -0.3
    k1[0] = np.nan
    t = find_candidates(verts, faces, H, k1, k2)
    assert t["labels"][0] == -1
    # cluster 0..1 lost vertex 0: centroid moves to y = x = 2/3 and so sorts last
    np.testing.assert_array_equal(t["n_vertices"], [6, 2, 3])
    np.testing.assert_allclose(t["y"][2], 2 / 3)


def test_si_threshold_drops_cylinders():
    verts, faces, H, k1, k2 = strip_case()
    for v in (3, 4, 5, 11, 12, 13):
        k1[v], k2[v] = 0.0, -0.4  # cylinder, H = -0.2, SI = 2
    t = find_candidates(verts, faces, H, k1, k2)
    np.testing.assert_array_equal(t["n_vertices"], [4, 2])
    t = find_candidates(verts, faces, H, k1, k2, si_max=2.0)
    np.testing.assert_array_equal(t["n_vertices"], [4, 6, 2])


def test_undefined_si_rules():
    verts, faces = grid_strip(2, 2)  # 4 vertices, 2 triangles
    H = np.full(4, -0.2)
    k1 = np.array([-0.2, -0.2, -0.2, 0.1])  # vertex 3 is a saddle: SI undefined
    k2 = np.array([-0.2, -0.2, -0.2, -0.5])
    cyl = find_candidates(verts, faces, H, k1, k2, si_max=10)
    assert cyl["mean_SI"][0] == pytest.approx(0.5)  # (0 + 0 + 0 + 2) / 4
    assert cyl["n_si_defined"][0] == 3
    exc = find_candidates(verts, faces, H, k1, k2, si_max=10, nan_si="exclude")
    assert exc["mean_SI"][0] == 0.0
    assert find_candidates(verts, faces, H, k1, k2, si_max=0.4)["n_vertices"].size == 0
    assert find_candidates(verts, faces, H, k1, k2, si_max=0.4, nan_si="exclude")["n_vertices"].tolist() == [
        4
    ]
    # all-undefined cluster under "exclude": mean SI NaN, dropped
    k1[:] = 0.1
    assert find_candidates(verts, faces, H, k1, k2, nan_si="exclude")["n_vertices"].size == 0


def test_min_vertices_sweep_equals_recomputation():
    verts, faces, H, k1, k2 = strip_case()
    full = find_candidates(verts, faces, H, k1, k2)
    for n in range(1, 8):
        direct = find_candidates(verts, faces, H, k1, k2, min_vertices=n)
        swept = select_min_vertices(full, n)
        assert set(direct) == set(swept)
        for key in direct:
            np.testing.assert_array_equal(direct[key], swept[key])
    np.testing.assert_array_equal(select_min_vertices(full, 5)["n_vertices"], [6])
    np.testing.assert_array_equal(select_min_vertices(full, 4)["n_vertices"], [4, 6])
    assert select_min_vertices(full, 7)["n_vertices"].size == 0


def union_find_clusters(n, faces, passing):
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for f in faces:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            if passing[a] and passing[b]:
                parent[find(a)] = find(b)
    groups = {}
    for v in range(n):
        if passing[v]:
            groups.setdefault(find(v), []).append(v)
    return sorted(tuple(sorted(g)) for g in groups.values())


def test_clusters_match_union_find_reference_on_random_field():
    rng = np.random.default_rng(3)
    verts, faces = grid_strip(12, 15)
    verts = verts + rng.normal(0, 0.1, verts.shape)
    n = len(verts)
    k2 = -rng.uniform(0.0, 0.9, n)
    k1 = k2 * rng.uniform(0, 1, n)
    H = (k1 + k2) / 2
    t = find_candidates(verts, faces, H, k1, k2, si_max=2.0)
    passing = (H >= -0.8) & (H <= -0.1)
    ref = union_find_clusters(n, faces, passing)
    got = sorted(tuple(np.flatnonzero(t["labels"] == r)) for r in range(len(t["z"])))
    assert got == ref
    si = sphericity_index(k1, k2)
    for r in range(len(t["z"])):
        members = t["labels"] == r
        np.testing.assert_allclose(t["mean_SI"][r], si[members].mean(), rtol=1e-12)
        np.testing.assert_allclose([t["z"][r], t["y"][r], t["x"][r]], verts[members].mean(0))
    # deterministic (z, y, x) order
    keys = list(zip(t["z"], t["y"], t["x"], strict=True))
    assert keys == sorted(keys)


def test_empty_results_and_rows():
    verts, faces = grid_strip(2, 3)
    zero = np.zeros(6)
    t = find_candidates(verts, faces, zero, zero, zero)
    assert t["n_vertices"].shape == (0,) and np.all(t["labels"] == -1)
    verts, faces, H, k1, k2 = strip_case()
    rows = candidates_to_rows(find_candidates(verts, faces, H, k1, k2), method="kernel")
    assert len(rows) == 3
    assert rows[1]["method"] == "kernel" and rows[1]["n_vertices"] == 6
    assert isinstance(rows[1]["n_vertices"], int) and "labels" not in rows[1]


def test_bad_input():
    verts, faces, H, k1, k2 = strip_case()
    with pytest.raises(ValueError, match="verts"):
        find_candidates(verts[:, :2], faces, H, k1, k2)
    with pytest.raises(ValueError, match="H must have shape"):
        find_candidates(verts, faces, H[:-1], k1, k2)
    with pytest.raises(ValueError, match="faces"):
        find_candidates(verts, faces + 100, H, k1, k2)
    with pytest.raises(ValueError, match="min_vertices"):
        find_candidates(verts, faces, H, k1, k2, min_vertices=0)
    with pytest.raises(ValueError, match="nan_si"):
        find_candidates(verts, faces, H, k1, k2, nan_si="drop")
    with pytest.raises(ValueError, match="h_window_cm"):
        find_candidates(verts, faces, H, k1, k2, h_window_cm=(-8.0,))


def test_hemisphere_on_plane_one_cluster_matched_to_its_polyp():
    # marching-cubes mesh of a 4 mm hemispherical polyp on a flat wall, analytic curvature
    from skimage.measure import marching_cubes

    from ctc_cad.tasks.evaluation import match_candidates

    sp = (1.0, 0.7, 0.7)
    z, y, x = np.meshgrid(np.arange(20) * sp[0], np.arange(30) * sp[1], np.arange(30) * sp[2], indexing="ij")
    c, R = np.array([6.0, 10.0, 10.0]), 4.0
    f = np.minimum(z - c[0], np.sqrt((z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2) - R)
    verts, faces, _, _ = marching_cubes(f, 0.0, spacing=sp)
    r = np.linalg.norm(verts - c, axis=1)
    on_cap = (np.abs(r - R) < 0.05) & (verts[:, 0] > c[0] + 0.05)
    k = np.where(on_cap, -1 / R, 0.0)
    t = find_candidates(verts, faces, k, k, k)
    assert t["n_vertices"].tolist() == [int(on_cap.sum())]
    assert t["mean_SI"][0] == 0.0 and t["mean_H"][0] == pytest.approx(-0.25)
    centroid = np.array([t["z"][0], t["y"][0], t["x"][0]])
    np.testing.assert_allclose(centroid, verts[on_cap].mean(0))
    assert 0.3 * R < np.linalg.norm(centroid - c) < R  # between centre and apex
    gt = [{"polyp_id": "p", "centre_mm": c, "diameter_mm": 2 * R}]
    assert match_candidates(centroid[None], gt, margin_mm=0.0).tolist() == ["p"]


# --- sizes in mm², open-boundary exclusion and the rows of candidates.csv --------------------


def _sphere_mesh(R=6.0, sp=(1.0, 0.7, 0.7)):
    from skimage.measure import marching_cubes

    n = [int(2 * (R + 3) / s) for s in sp]
    z, y, x = np.meshgrid(*[np.arange(k) * s for k, s in zip(n, sp, strict=True)], indexing="ij")
    c = np.array([R + 3.37, R + 3.0, R + 3.0])  # the equator off the grid planes
    f = np.sqrt((z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2) - R
    verts, faces, _, _ = marching_cubes(f, 0.0, spacing=sp)
    return verts, faces.astype(np.int64), c


def test_vertex_areas_sum_to_the_sphere_area_and_cap_diameter():
    from ctc_cad.tasks.candidates import equivalent_diameter, vertex_areas

    R = 6.0
    verts, faces, c = _sphere_mesh(R)
    a = vertex_areas(verts, faces)
    assert a.shape == (len(verts),) and np.all(a > 0)
    assert a.sum() == pytest.approx(4 * np.pi * R**2, rel=0.02)
    # the upper hemisphere as one cluster: its equivalent (hemisphere) diameter is 2R
    cap = verts[:, 0] > c[0]
    H = np.where(cap, -1 / R, 0.0)
    t = find_candidates(verts, faces, H, H, H)
    assert t["n_vertices"].tolist() == [int(cap.sum())]
    assert t["area_mm2"][0] == pytest.approx(a[cap].sum(), rel=1e-12)
    assert t["area_mm2"][0] == pytest.approx(2 * np.pi * R**2, rel=0.05)
    assert t["equivalent_diameter_mm"][0] == pytest.approx(2 * R, rel=0.03)
    assert equivalent_diameter(np.pi * 8.0**2 / 2) == pytest.approx(8.0)


def test_surface_area_and_vertex_areas_match_the_vectorised_formula():
    """The compiled triangle areas are bitwise numpy's half cross-product lengths computed by
    components (and numpy's cross and norm to rounding); surface_area is their sum (the vertex
    areas' up to rounding), 4 pi R^2 on a sphere."""
    from ctc_cad.tasks.candidates import surface_area, vertex_areas

    R = 6.0
    verts, faces, _ = _sphere_mesh(R)
    a, b = verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]]
    c0 = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    c1 = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    c2 = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    tri = 0.5 * np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    want = np.bincount(faces.ravel(), weights=np.repeat(tri / 3.0, 3), minlength=len(verts))
    np.testing.assert_array_equal(vertex_areas(verts, faces), want)
    other = 0.5 * np.linalg.norm(np.cross(a, b), axis=1)
    np.testing.assert_allclose(tri, other, rtol=1e-14)
    assert surface_area(verts, faces) == pytest.approx(vertex_areas(verts, faces).sum(), rel=1e-12)
    assert surface_area(verts, faces) == pytest.approx(4 * np.pi * R**2, rel=0.02)
    with pytest.raises(ValueError, match="faces"):
        surface_area(verts, faces + len(verts))


def test_select_min_area_and_min_area_filter_agree():
    from ctc_cad.tasks.candidates import select_min_area

    verts, faces, H, k1, k2 = strip_case()
    t = find_candidates(verts, faces, H, k1, k2)
    cut = float(np.median(t["area_mm2"]))
    sel = select_min_area(t, cut)
    direct = find_candidates(verts, faces, H, k1, k2, min_area_mm2=cut)
    assert sel["area_mm2"].tolist() == direct["area_mm2"].tolist() and len(sel["area_mm2"]) >= 1
    assert np.all(sel["area_mm2"] >= cut) and len(sel["area_mm2"]) <= len(t["area_mm2"])
    assert np.array_equal(sel["labels"] >= 0, direct["labels"] >= 0)
    with pytest.raises(ValueError, match="min_area_mm2"):
        select_min_area(t, -1.0)


def _cut_tube(R=8.0, length=40.0, sp=(1.0, 0.8, 0.8)):
    """A cylinder along z meshed on a finite grid: open at both ends (the volume's faces)."""
    from skimage.measure import marching_cubes

    n = [int(length / sp[0]) + 1, int(2 * (R + 3) / sp[1]), int(2 * (R + 3) / sp[2])]
    z, y, x = np.meshgrid(*[np.arange(k) * s for k, s in zip(n, sp, strict=True)], indexing="ij")
    f = np.sqrt((y - R - 3) ** 2 + (x - R - 3) ** 2) - R
    verts, faces, _, _ = marching_cubes(f, 0.0, spacing=sp)
    return verts, faces.astype(np.int64), (n[0] - 1) * sp[0]


def test_near_boundary_on_a_cut_tube_and_no_candidates_there():
    from ctc_cad.tasks.candidates import boundary_vertices, near_boundary

    verts, faces, zmax = _cut_tube()
    edge = boundary_vertices(faces, len(verts))
    z = verts[:, 0]
    assert edge.any() and np.all((z[edge] < 1e-9) | (z[edge] > zmax - 1e-9))
    r = 5.0
    nb = near_boundary(verts, faces, radius_mm=r)
    dist = np.minimum(z, zmax - z)  # to the nearer cut
    assert np.all(nb[dist <= r - 0.5])  # everything clearly inside the radius is marked
    assert not np.any(nb[dist > r + 0.5])  # nothing clearly outside (ring spacing < 0.5 mm)
    # a closed surface has no boundary
    sv, sf, _ = _sphere_mesh()
    assert not near_boundary(sv, sf, radius_mm=r).any()
    # polyp-like curvature on a cut end and in the middle: only the middle one is a candidate
    H = np.zeros(len(verts))
    end = z < 3.0
    mid = np.abs(z - zmax / 2) < 1.5
    H[end | mid] = -0.25
    t_all = find_candidates(verts, faces, H, H, H)
    t = find_candidates(verts, faces, H, H, H, exclude=nb)
    assert len(t_all["z"]) == 2 and len(t["z"]) == 1
    assert t["z"][0] == pytest.approx(zmax / 2, abs=0.5)


def test_a_small_hole_is_not_a_cut():
    # marching cubes can leave a hole of a few faces where the lumen meets cleansed content; it
    # must not blank out everything within the patch radius (a paper-scale phantom lost three
    # polyps that way), while the long boundary of a cut end still counts
    from ctc_cad.tasks.candidates import boundary_vertices, near_boundary

    sv, sf, _ = _sphere_mesh()
    holed = np.delete(sf, [0, 1], axis=0)
    raw = boundary_vertices(holed, len(sv))
    assert raw.sum() >= 3  # the hole is there, and the plain edge test sees it
    assert not boundary_vertices(holed, len(sv), verts=sv, min_loop_mm=20.0).any()
    assert not near_boundary(sv, holed, radius_mm=10.0).any()
    assert near_boundary(sv, holed, radius_mm=10.0, min_loop_mm=0.0).sum() > raw.sum()
    verts, faces, zmax = _cut_tube()
    assert (
        near_boundary(verts, faces, radius_mm=5.0).sum()
        == near_boundary(verts, faces, radius_mm=5.0, min_loop_mm=0.0).sum()
    )


def test_candidate_rows_ids_voxels_and_lps():
    from ctc_cad.tasks.candidates import ROW_COLUMNS, candidate_rows

    spacing = np.array([1.25, 0.7, 0.8])
    origin = np.array([-123.375, 35.5, -20.0])
    kji = np.array([[10.0, 3.2, 7.0], [4.49, 5.51, 0.0]])
    zyx = origin + kji * spacing
    table = {
        "z": zyx[:, 0],
        "y": zyx[:, 1],
        "x": zyx[:, 2],
        "n_vertices": np.array([12, 9]),
        "mean_H": np.array([-0.2, -0.3]),
        "mean_SI": np.array([0.5, 0.4]),
        "area_mm2": np.array([20.0, 15.0]),
        "equivalent_diameter_mm": np.array([3.5, 3.1]),
    }
    rows = candidate_rows(
        table, dataset_id="P1_supine", method="kernel", spacing=spacing, origin=origin, polyp_id=["p1", ""]
    )
    assert [r["candidate_id"] for r in rows] == ["P1_supine-kernel-000", "P1_supine-kernel-001"]
    assert list(rows[0]) == list(ROW_COLUMNS)
    assert [(r["voxel_z"], r["voxel_y"], r["voxel_x"]) for r in rows] == [(10, 3, 7), (4, 6, 0)]
    # no affine: LPS is the volume frame, (x, y, z)
    assert [rows[0]["lps_x"], rows[0]["lps_y"], rows[0]["lps_z"]] == [zyx[0, 2], zyx[0, 1], zyx[0, 0]]
    # a DICOM-like affine: feet-first and a column direction that flips y
    row_dir, col_dir = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    normal = np.array([0.0, 0.0, -1.0])
    ipp0 = np.array([-20.0, 35.5, 200.0])
    A = np.eye(4)
    A[:3, 0], A[:3, 1], A[:3, 2], A[:3, 3] = normal * 1.25, col_dir * 0.7, row_dir * 0.8, ipp0
    rows = candidate_rows(
        table, dataset_id="d", method="m", spacing=spacing, origin=origin, lps_affine=A.ravel().tolist()
    )
    for r, (k, j, i) in zip(rows, kji, strict=True):
        want = ipp0 + k * 1.25 * normal + j * 0.7 * col_dir + i * 0.8 * row_dir
        np.testing.assert_allclose([r["lps_x"], r["lps_y"], r["lps_z"]], want, atol=1e-9)
    with pytest.raises(ValueError, match="lps_affine"):
        candidate_rows(table, dataset_id="d", method="m", spacing=spacing, origin=origin, lps_affine=[1, 2])
