"""Colon-wall surface: analytic erfc phantoms, chunked == unchunked, lumen rules, cleansing."""

import numpy as np
import pytest
from scipy import ndimage
from scipy.special import erfc

from ctc_cad.tasks import surface as S
from ctc_cad.tasks.lumen import lumen_segmentation, mask_to_runs, runs_to_mask

SPACING = np.array([1.5, 0.7, 0.7])
AIR, TISSUE = -1000.0, 40.0
PSF = 0.6

try:
    from ctc_cad.tasks.deriche import gradient_at
except ImportError:  # deriche not there yet: central differences, trilinear

    def gradient_at(volume, points_idx, *, spacing, reading="E"):
        g = np.gradient(np.asarray(volume, np.float64), *spacing)
        pts = np.asarray(points_idx, np.float64).T
        return np.stack([ndimage.map_coordinates(c, pts, order=1, mode="nearest") for c in g], axis=1)


def _coords(shape, spacing=SPACING):
    z, y, x = np.indices(shape, dtype=np.float64)
    return z * spacing[0], y * spacing[1], x * spacing[2]


def erfc_ball(shape, centre, radius, *, spacing=SPACING):
    """Tissue ball in air, radial erfc edge of PSF sigma: exactly the midpoint at r = radius."""
    z, y, x = _coords(shape, spacing)
    r = np.sqrt((z - centre[0]) ** 2 + (y - centre[1]) ** 2 + (x - centre[2]) ** 2)
    return AIR + (TISSUE - AIR) * 0.5 * erfc((r - radius) / (np.sqrt(2) * PSF))


def erfc_tube(shape, axis_yx, radius, *, spacing=SPACING):
    """Air tube along z in tissue."""
    _, y, x = _coords(shape, spacing)
    rho = np.sqrt((y - axis_yx[0]) ** 2 + (x - axis_yx[1]) ** 2)
    return TISSUE + (AIR - TISSUE) * 0.5 * erfc((rho - radius) / (np.sqrt(2) * PSF))


def face_normals(v, f):
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


@pytest.fixture(scope="module")
def ball():
    shape = (16, 26, 26)
    centre = (np.array(shape) - 1) / 2 * SPACING + np.array([0.13, -0.07, 0.21])
    hu = erfc_ball(shape, centre, 5.0)
    return hu, centre


def test_ball_radius_on_true_edge_and_winding_into_air(ball):
    hu, c = ball
    v, f = S.wall_mesh(hu, spacing=SPACING, lumen=hu < -700)
    r = np.linalg.norm(v - c, axis=1)
    assert len(v) > 300
    assert abs(r.mean() - 5.0) < 0.1
    assert np.all(np.abs(r - 5.0) < 0.25)
    # lumen = the air outside the ball: every face's cross product points away from the centre
    out = np.einsum("ij,ij->i", face_normals(v, f), v[f].mean(axis=1) - c)
    assert np.all(out > 0)


def test_binary_mask_mesh_is_biased_and_rough(ball):
    # meshing the air mask (hu < -700, the lumen threshold) instead of the grayscale CT grows
    # the ball (docs/phantom.md, "Sources": about 1 mm on diameters) and leaves voxel steps on the surface
    hu, c = ball
    mask = np.where(hu < -700, -1000.0, 1000.0)
    v, _ = S.wall_mesh(mask, spacing=SPACING, lumen=mask < 0, level=0.0)
    v0, _ = S.wall_mesh(hu, spacing=SPACING, lumen=hu < -700)
    r_mask, r_gray = np.linalg.norm(v - c, axis=1), np.linalg.norm(v0 - c, axis=1)
    assert r_mask.mean() - 5.0 > 0.2
    assert r_mask.std() > 4 * r_gray.std()


def test_ball_normals_from_gradient_point_into_air(ball):
    hu, c = ball
    v, f = S.wall_mesh(hu, spacing=SPACING, lumen=hu < -700)
    n = S.surface_normals(hu, v, f, spacing=SPACING, gradient_fn=gradient_at)
    radial = (v - c) / np.linalg.norm(v - c, axis=1)[:, None]
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", n, radial) > np.cos(np.radians(10)))
    m = S.mesh_vertex_normals(v, f)
    assert np.all(np.einsum("ij,ij->i", m, radial) > np.cos(np.radians(20)))


def test_tube_radius_and_normals_toward_axis():
    shape = (12, 40, 40)
    axis = np.array([19.5 * 0.7 + 0.11, 19.5 * 0.7 - 0.17])
    hu = erfc_tube(shape, axis, 6.0)
    v, f = S.wall_mesh(hu, spacing=SPACING, lumen=hu < -700)
    d = v[:, 1:] - axis
    rho = np.linalg.norm(d, axis=1)
    assert abs(rho.mean() - 6.0) < 0.1
    inward = -d / rho[:, None]
    fc = v[f].mean(axis=1)[:, 1:] - axis
    fn = face_normals(v, f)
    assert np.all(np.einsum("ij,ij->i", fn[:, 1:], -fc) > 0)
    n = S.surface_normals(hu, v, f, spacing=SPACING, gradient_fn=gradient_at)
    # away from the z borders the normal is radial, toward the axis (into the air)
    inner = (v[:, 0] > 3.0) & (v[:, 0] < (shape[0] - 1) * SPACING[0] - 3.0)
    cos = np.einsum("ij,ij->i", n[inner, 1:], inward[inner])
    assert np.all(cos > np.cos(np.radians(10)))
    assert np.all(np.einsum("ij,ij->i", n[:, 1:], inward) > 0)


@pytest.mark.parametrize("block_shape", [(3, 5, 7), (4, 4, 4), (7, 11, 2)])
def test_chunked_mesh_is_bitwise_the_unchunked_mesh(ball, block_shape):
    hu, _ = ball
    rng = np.random.default_rng(7)
    noisy = (hu + rng.normal(0.0, 60.0, hu.shape)).astype(np.float32)
    lumen = noisy < -700
    v0, f0 = S.wall_mesh(noisy, spacing=SPACING, lumen=lumen, min_component_vertices=0)
    v1, f1 = S.wall_mesh(
        noisy, spacing=SPACING, lumen=lumen, block_shape=block_shape, min_component_vertices=0
    )
    assert len(v0) > 300
    assert np.array_equal(v0, v1) and np.array_equal(f0, f1)


def test_chunked_mesh_bitwise_on_pure_noise_every_lewiner_case():
    # noise around the level hits the ambiguous cases, interior vertices and values exactly at
    # the level; 1-cube blocks put every shared vertex on a block face
    rng = np.random.default_rng(1)
    hu = rng.normal(S.DEFAULT_LEVEL, 300.0, (10, 11, 12)).astype(np.float32)
    hu[5, 5, 5] = S.DEFAULT_LEVEL
    hu[2, 3, 4] = np.float32(S.DEFAULT_LEVEL + 1e-3)
    lumen = np.ones(hu.shape, bool)
    kw = dict(spacing=SPACING, lumen=lumen, min_component_vertices=0)
    v0, f0 = S.wall_mesh(hu, **kw)
    idx = v0 / SPACING
    assert np.any(np.all(idx != np.floor(idx), axis=1))  # some interior (centre) vertices
    for bs in [(1, 1, 1), (2, 3, 5), (9, 10, 11)]:
        v1, f1 = S.wall_mesh(hu, block_shape=bs, **kw)
        assert np.array_equal(v0, v1) and np.array_equal(f0, f1)
    # and the mesh is skimage's Lewiner mesh up to float32 rounding of its vertices
    from skimage.measure import marching_cubes

    vs, fs, _, _ = marching_cubes(hu, S.DEFAULT_LEVEL, spacing=tuple(SPACING))
    assert len(vs) == len(v0) and len(fs) == len(f0)


def test_merge_is_canonical_by_hand():
    # one quad split over two "blocks", listed in a scrambled order
    a = (np.array([[0.0, 1.0, 0.5], [0.0, 0.0, 0.5], [1.0, 0.0, 0.5]]), np.array([[0, 1, 2]]))
    b = (np.array([[1.0, 1.0, 0.5], [1.0, 0.0, 0.5], [0.0, 1.0, 0.5]]), np.array([[2, 1, 0]]))
    v, f = S.merge_mesh_blocks([a, b])
    assert np.array_equal(v, [[0, 0, 0.5], [0, 1, 0.5], [1, 0, 0.5], [1, 1, 0.5]])
    # (0,1,.5)->(0,0,.5)->(1,0,.5) is (1, 0, 2) rotated to (0, 2, 1); second: (1, 2, 3)
    assert np.array_equal(f, [[0, 2, 1], [1, 2, 3]])
    v2, f2 = S.merge_mesh_blocks([b, a])
    assert np.array_equal(v, v2) and np.array_equal(f, f2)
    # orientation kept: the cross products equal the originals'
    orig = np.concatenate([face_normals(*a), face_normals(*b)])
    assert np.array_equal(face_normals(v, f), orig)


@pytest.mark.parametrize("n_verts", [400, 3_000_000])  # indices in 21 bits (one sort key), or not
def test_canonical_faces_are_the_unique_rotated_rows(n_verts):
    """The merge's faces: degenerate ones dropped, each rotated to start at its smallest index,
    then the distinct rows in lexicographic order, as np.unique(axis=0) of the rotated rows."""
    rng = np.random.default_rng(7)
    f = rng.integers(0, n_verts, (20_000, 3))
    f = np.concatenate([f, f[:5000][:, [1, 2, 0]], f[:2000][:, [2, 0, 1]], [[3, 3, 5], [1, 2, 1]]])
    f = f[rng.permutation(len(f))]
    keep = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    rot = np.take_along_axis(keep, (np.argmin(keep, axis=1)[:, None] + np.arange(3)) % 3, axis=1)
    got = S._canonical_faces(f)
    assert got.dtype == np.int64 and np.array_equal(got, np.unique(rot, axis=0))
    assert len(got) < len(keep)  # the rotated copies went


def test_mesh_vertex_normals_bitwise_the_numpy_formula(ball):
    """The compiled sum is np.cross of the edges, np.add.at over each corner in turn."""
    verts, faces = S.wall_mesh(ball[0], spacing=SPACING, lumen=ball[0] < -700)
    for v, f in ((verts, faces), (np.random.default_rng(8).normal(size=(300, 3)) * 50.0, None)):
        if f is None:
            f = np.random.default_rng(9).integers(0, len(v), (2000, 3))
        acc = np.zeros_like(v)
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        for i in range(3):
            np.add.at(acc, f[:, i], fn)
        norm = np.linalg.norm(acc, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            want = acc / norm[:, None]
        want[norm == 0] = np.nan
        got = S.mesh_vertex_normals(v, f)
        assert np.array_equal(got.view(np.int64), want.view(np.int64))


def _torso(shape=(20, 60, 64), spacing=SPACING, noise=20.0, seed=0):
    """Body (ellipse in y, x) in outside air; colon tube along z; lung; small-bowel gas; a
    noise pocket."""
    rng = np.random.default_rng(seed)
    z, y, x = _coords(shape, spacing)
    cy, cx = (shape[1] - 1) * spacing[1] / 2, (shape[2] - 1) * spacing[2] / 2
    hu = np.full(shape, AIR)
    body = ((y - cy) / (0.42 * shape[1] * spacing[1])) ** 2 + (
        (x - cx) / (0.42 * shape[2] * spacing[2])
    ) ** 2 < 1
    hu[body] = TISSUE
    colon = (y - (cy - 5.0)) ** 2 + (x - (cx - 6.0)) ** 2 < 5.0**2  # touches both z borders
    hu[colon] = AIR
    lung = ((z - 10.0) ** 2 + (y - (cy + 5.0)) ** 2 + (x - (cx + 7.0)) ** 2) < 4.5**2
    hu[lung] = -850.0
    bowel = ((z - 15.0) ** 2 + (y - (cy + 8.0)) ** 2 + (x - (cx - 7.0)) ** 2) < 3.5**2
    hu[bowel] = AIR
    pocket = (np.abs(z - 4.5) < 1.6) & (np.abs(y - (cy - 12)) < 1.1) & (np.abs(x - (cx + 2)) < 1.1)
    hu[pocket] = AIR
    hu = ndimage.gaussian_filter(hu, PSF / spacing, mode="nearest")
    hu += rng.normal(0.0, noise, shape)
    return hu.astype(np.float32), dict(body=body, colon=colon, lung=lung, bowel=bowel, pocket=pocket)


def test_lumen_mask_keeps_colon_drops_outside_air_lung_bowel_and_pockets():
    hu, parts = _torso()
    assert parts["pocket"].sum() >= 1
    lumen = S.lumen_mask(hu, spacing=SPACING)
    colon_core = ndimage.binary_erosion(parts["colon"])
    assert lumen[colon_core].all()
    assert not lumen[~parts["body"]].any()  # outside-body air
    for name in ("lung", "bowel", "pocket"):
        assert not lumen[parts[name]].any(), name
    assert not lumen[~ndimage.binary_dilation(parts["colon"], iterations=2)].any()
    # each rule is what removes its structure
    no_lung = S.lumen_mask(hu, spacing=SPACING, lung_hu=None)
    assert no_lung[ndimage.binary_erosion(parts["lung"])].all()
    no_frac = S.lumen_mask(hu, spacing=SPACING, min_fraction=0.0, stomach_mm=None)
    assert no_frac[ndimage.binary_erosion(parts["bowel"])].all()
    assert not no_frac[parts["pocket"]].any()
    no_min = S.lumen_mask(hu, spacing=SPACING, min_fraction=0.0, min_volume_mm3=0.0, lung_hu=None)
    assert no_min[parts["pocket"] & (hu < -700)].any()


def _fluid_tube(shape=(12, 44, 44), radius=6.0, level_mm=1.5, tagged=600.0, noise=10.0):
    """Air tube along z in tissue, tagged fluid in it below an air-fluid level (gravity +y)."""
    z, y, x = _coords(shape)
    cy, cx = (shape[1] - 1) * SPACING[1] / 2 + 0.13, (shape[2] - 1) * SPACING[2] / 2 - 0.09
    rho = np.sqrt((y - cy) ** 2 + (x - cx) ** 2)
    hu = np.full(shape, TISSUE)
    inside = rho < radius
    hu[inside] = AIR
    hu[inside & (y > cy + level_mm)] = tagged
    hu = ndimage.gaussian_filter(hu, PSF / SPACING, mode="nearest")
    hu += np.random.default_rng(3).normal(0.0, noise, shape)
    return hu.astype(np.float32), (cy, cx), cy + level_mm


def test_cleansing_removes_the_air_fluid_level_and_keeps_the_wall():
    hu, (cy, cx), y_level = _fluid_tube()
    radius = 6.0

    def interior_level_vertices(v):
        rho = np.hypot(v[:, 1] - cy, v[:, 2] - cx)
        return np.sum((np.abs(v[:, 1] - y_level) < 1.0) & (rho < radius - 1.5))

    raw, _ = S.wall_mesh(hu, spacing=SPACING, lumen=S.lumen_mask(hu, spacing=SPACING))
    assert interior_level_vertices(raw) > 50  # without cleansing the level is meshed
    clean = S.cleanse_tagged(hu, spacing=SPACING)
    assert clean.dtype == np.float32 and clean.max() < 200
    lumen = S.lumen_mask(clean, spacing=SPACING)
    v, f = S.wall_mesh(clean, spacing=SPACING, lumen=lumen)
    assert interior_level_vertices(v) == 0
    rho = np.hypot(v[:, 1] - cy, v[:, 2] - cx)
    under = v[:, 1] > y_level + 2.0  # wall under the fluid
    above = v[:, 1] < y_level - 2.0  # wall above, in air
    assert under.sum() > 100 and above.sum() > 100
    # under the fluid the wall is where it is in air (the voxelised phantom itself puts the
    # air side 0.05 mm inside R)
    assert np.all(np.abs(rho[under] - radius) < 0.35)
    assert abs(rho[under].mean() - radius) < 0.1
    assert abs(rho[under].mean() - rho[above].mean()) < 0.15
    assert np.all(np.abs(rho[above] - radius) < 0.35)
    # the wall stays closed except in the groove along the contact line: no vertex far inside
    assert np.all(rho > radius - 1.6)
    # idempotent: cleansing a cleansed volume changes nothing
    assert np.array_equal(S.cleanse_tagged(clean, spacing=SPACING), clean)


def test_cleansing_is_local_within_its_halo():
    # given the (global) colonic mask, a region with the halo cleanses like the whole volume;
    # the mask travels as run-length code and is decoded for the region alone
    hu, _, _ = _fluid_tube()
    colonic = lumen_segmentation(hu, spacing=SPACING)["colonic_tagged"]
    assert colonic.any()
    runs = mask_to_runs(colonic)
    assert np.array_equal(runs_to_mask(runs, (0, 0, 0), hu.shape), colonic)
    full = S.cleanse_tagged(hu, spacing=SPACING)
    assert np.array_equal(full, S.cleanse_tagged(hu, spacing=SPACING, colonic=colonic))
    h = np.array(S.cleanse_halo(SPACING))
    lo, hi = np.array([2, 20, 9]), np.array([9, 40, 30])
    a, b = np.maximum(lo - h, 0), np.minimum(hi + h, hu.shape)
    part = S.cleanse_tagged(
        hu[a[0] : b[0], a[1] : b[1], a[2] : b[2]], spacing=SPACING, colonic=runs_to_mask(runs, a, b)
    )
    inner = part[lo[0] - a[0] : hi[0] - a[0], lo[1] - a[1] : hi[1] - a[1], lo[2] - a[2] : hi[2] - a[2]]
    assert np.array_equal(inner, full[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]])
    assert not np.array_equal(full, hu)


def test_cleansing_ignores_isolated_bright_noise():
    hu = np.full((10, 12, 12), TISSUE, np.float32)
    hu[:, 6:, :] = AIR
    hu[5, 5, 5] = 400.0  # one bright voxel in the wall next to the air
    clean = S.cleanse_tagged(hu, spacing=SPACING)
    assert np.array_equal(clean, hu)


def test_vertex_normals_gradient_and_fallback():
    # square of two triangles in the plane z = 0, wound so the cross product is +z
    v = np.array([[0.0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    fn = face_normals(v, f)
    assert np.all(fn[:, 0] > 0)
    m = S.mesh_vertex_normals(v, f)
    assert np.allclose(m, [[1, 0, 0]] * 4)
    g = np.array([[-50.0, 0, 0], [0, 0, 2.0], [0, 30, 40], [1e-3, 0, 0]])
    n = S.vertex_normals(v, f, gradient=g, eps=3.0)
    assert np.allclose(n[0], [1, 0, 0])  # -g/|g|
    assert np.allclose(n[2], [0, -0.6, -0.8])
    assert np.allclose(n[1], m[1]) and np.allclose(n[3], m[3])  # |g| <= eps: mesh normal
    assert np.allclose(S.vertex_normals(v, f), m)


def test_vertex_normals_fallback_on_a_ball_matches_gradient_side(ball):
    hu, c = ball
    v, f = S.wall_mesh(hu, spacing=SPACING, lumen=hu < -700)
    g = gradient_at(hu, v / SPACING, spacing=tuple(SPACING))
    g[::3] *= 1e-4  # weak gradient on every third vertex
    n = S.vertex_normals(v, f, gradient=g, eps=S.NORMAL_EPS)
    weak = np.linalg.norm(g, axis=1) <= S.NORMAL_EPS
    assert weak.sum() >= len(v) // 3
    assert np.allclose(n[weak], S.mesh_vertex_normals(v, f)[weak])
    assert np.all(np.einsum("ij,ij->i", n, v - c) > 0)


def test_remove_small_components():
    hu = erfc_ball((16, 30, 30), (11.0, 10.0, 10.0), 5.0)
    hu = np.maximum(hu, erfc_ball((16, 30, 30), (11.0, 17.5, 17.5), 1.0))
    v_all, _ = S.wall_mesh(hu, spacing=SPACING, lumen=hu < -700, min_component_vertices=0)
    v, f = S.wall_mesh(hu, spacing=SPACING, lumen=hu < -700, min_component_vertices=100)
    assert len(v) < len(v_all)
    assert np.all(np.linalg.norm(v - [11.0, 10.0, 10.0], axis=1) < 5.3)
    assert f.max() == len(v) - 1


def test_large_component_vertices_equal_scipys_connected_components():
    # the compiled union-find against scipy's sparse-graph components (the reference), on
    # random triangle soups from many small pieces to one, and unreferenced vertices
    from scipy import sparse
    from scipy.sparse import csgraph

    rng = np.random.default_rng(0)
    mixed = 0
    for nv, nf in [(10, 3), (1000, 300), (1000, 1000), (20000, 6000), (20000, 20000)]:
        faces = rng.integers(0, nv, (nf, 3))
        rows, cols = np.r_[faces[:, 0], faces[:, 1]], np.r_[faces[:, 1], faces[:, 2]]
        g = sparse.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(nv, nv))
        _, comp = csgraph.connected_components(g, directed=False)
        used = np.zeros(nv, bool)
        used[faces.ravel()] = True
        size = np.bincount(comp[used], minlength=nv)
        for m in (1, 2, 7, 60):
            want = used & (size[comp] >= m)
            got = S.large_component_vertices(np.zeros((nv, 3)), faces, min_vertices=m)
            assert np.array_equal(got, want), (nv, nf, m)
            mixed += 0 < want.sum() < used.sum()  # some pieces dropped, some kept
    assert mixed >= 5


def test_empty_and_bad_input():
    hu = np.full((6, 6, 6), AIR)
    v, f = S.wall_mesh(hu, spacing=SPACING, lumen=np.ones(hu.shape, bool))
    assert v.shape == (0, 3) and f.shape == (0, 3)
    with pytest.raises(ValueError, match="3-D"):
        S.wall_mesh(np.zeros((4, 4)), spacing=SPACING)
    with pytest.raises(ValueError, match="spacing"):
        S.lumen_mask(hu, spacing=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="lumen"):
        S.wall_mesh(hu, spacing=SPACING, lumen=np.ones((5, 5, 5), bool))
    with pytest.raises(ValueError, match="block_shape"):
        S.wall_mesh(hu, spacing=SPACING, lumen=hu < 0, block_shape=(0, 4, 4))
    with pytest.raises(ValueError, match="NaN"):
        S.cleanse_tagged(np.full((4, 4, 4), np.nan))
    with pytest.raises(ValueError, match="offset_idx"):
        S.marching_cubes_block(hu, level=-480.0, offset_idx=(0.5, 0, 0))
    with pytest.raises(ValueError, match="gradient"):
        S.vertex_normals(np.zeros((3, 3)), np.array([[0, 1, 2]]), gradient=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="faces"):
        S.mesh_vertex_normals(np.zeros((3, 3)), np.array([[0, 1, 3]]))


@pytest.mark.parametrize("dtype", [np.int16, np.float32, np.float64])
def test_conditioned_block_equals_the_numpy_rule(dtype):
    """The one-pass conditioning: float32 ``v - level``, clipped, pushed off zero."""
    from ctc_cad.tasks.surface import _CLIP_HU, _PUSH_HU, _conditioned

    rng = np.random.default_rng(2)
    block = rng.normal(-400.0, 1500.0, (9, 10, 11)).astype(dtype)
    block.flat[:40] = (-400.0 + rng.normal(0.0, 0.5, 40)).astype(dtype)  # near the level
    for level in (-400.0, -400.3):
        want = np.array(block, dtype=np.float32) - np.float32(level)
        np.clip(want, -_CLIP_HU, _CLIP_HU, out=want)
        want[(want > 0) & (want < _PUSH_HU)] = _PUSH_HU
        want[(want <= 0) & (want > -_PUSH_HU)] = -_PUSH_HU
        got = _conditioned(block, level)
        assert got.dtype == np.float32 and np.array_equal(got, want)
