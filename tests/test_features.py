"""Candidate features on analytic shapes: a hemisphere cap and a ridge on a plane, filled volumes."""

import numpy as np
import pytest

from ctc_cad.tasks.features import (
    FEATURE_NAMES,
    air_fluid_levels,
    candidate_features,
    curvedness,
    gravity_direction,
    shape_index,
)

Y0 = 20.0  # the wall plane y = Y0; the lumen (air) is at y < Y0, tissue at y > Y0
H_STEP = 0.25


def height_field(height, extent=16.0, step=H_STEP):
    """A mesh y = Y0 - h(z, x) over a square grid, normals into the lumen (-y side)."""
    g = np.arange(-extent, extent + step / 2, step)
    zz, xx = np.meshgrid(g, g, indexing="ij")
    h = height(zz, xx)
    verts = np.stack([zz.ravel() + 30.0, (Y0 - h).ravel(), xx.ravel() + 30.0], axis=1)
    n = len(g)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    i = i.ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + n], 1), np.stack([i + 1, i + n + 1, i + n], 1)])
    # normals: -grad of F = y - Y0 + h (the lumen is F < 0), normalised
    dz, dx = np.gradient(h, step, step)
    nrm = -np.stack([dz.ravel(), np.ones(h.size), dx.ravel()], axis=1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return verts, faces, nrm, zz.ravel(), xx.ravel()


def cap(r):
    return lambda z, x: np.sqrt(np.maximum(r * r - z * z - x * x, 0.0))


def flat_curvature(nv, **values):
    return {k: np.full(nv, values.get(k, 0.0)) for k in ("H", "K", "k1", "k2")}


def volume_with(fill_cap, r, fill_tissue=40.0, spacing=0.5):
    """HU volume of air above the plane, tissue below and a hemisphere of radius r filled."""
    shape = (120, 100, 120)
    z, y, x = np.meshgrid(*[np.arange(s) * spacing for s in shape], indexing="ij")
    hu = np.where(y < Y0, -1000.0, fill_tissue)
    ball = (z - 30.0) ** 2 + (y - Y0) ** 2 + (x - 30.0) ** 2 < r * r
    hu = np.where(ball & (y < Y0), fill_cap, hu)
    return hu.astype(np.float32), (spacing,) * 3, (0.0, 0.0, 0.0)


def test_shape_index_and_curvedness_known_values():
    np.testing.assert_allclose(shape_index([-0.2, 0.0, 0.3, 0.2], [-0.2, -0.4, -0.3, 0.2]), [1, 0.75, 0.5, 0])
    np.testing.assert_allclose(shape_index(-0.4, 0.0), 0.75)  # order does not matter
    np.testing.assert_allclose(curvedness(-0.2, -0.2), 0.2)
    assert np.isnan(shape_index(np.nan, 0.1))


def test_hemisphere_cap_height_radius_elongation_one_and_tagged_fill():
    r = 6.0
    verts, faces, nrm, zz, xx = height_field(cap(r))
    rho = np.hypot(zz, xx)
    labels = np.where(rho < 0.9 * r, 0, -1)
    curv = flat_curvature(len(verts), H=-1 / r, K=1 / r**2, k1=-1 / r, k2=-1 / r)
    hu, sp, org = volume_with(500.0, r)
    f = candidate_features(verts, faces, nrm, labels, curv, hu, spacing=sp, origin=org, gravity=(0, 1, 0))
    assert list(f) == list(FEATURE_NAMES)
    assert f["height_mm"][0] == pytest.approx(r, abs=0.1)
    assert f["elongation"][0] == pytest.approx(1.0, abs=0.03)
    assert f["tagged_fraction"][0] > 0.97 and f["air_fraction"][0] == 0.0
    assert f["hu_mean"][0] == pytest.approx(500.0, rel=0.03)
    np.testing.assert_allclose(
        [f["mean_H"][0], f["sd_H"][0], f["mean_shape_index"][0]], [-1 / r, 0, 1], atol=1e-12
    )
    np.testing.assert_allclose(f["mean_curvedness"][0], 1 / r)
    # cap area 2 pi r^2 (1 - cos(asin(0.9))) of a sphere
    assert f["area_mm2"][0] == pytest.approx(2 * np.pi * r * r * (1 - np.sqrt(1 - 0.81)), rel=0.03)
    # the plane faces up (-y) against gravity +y: the dependent wall
    assert f["normal_gravity_cos"][0] == pytest.approx(-1.0, abs=0.01) and f["dependent"][0] == 1.0
    g = candidate_features(verts, faces, nrm, labels, curv, hu, spacing=sp, origin=org, gravity=(0, -1, 0))
    assert g["dependent"][0] == 0.0
    # soft tissue instead of tagged stool, and one with an air pocket inside
    hu40, _, _ = volume_with(40.0, r)
    f40 = candidate_features(verts, faces, nrm, labels, curv, hu40, spacing=sp, origin=org)
    assert f40["tagged_fraction"][0] == 0.0 and f40["hu_mean"][0] == pytest.approx(40.0, abs=1.0)
    assert f40["hu_sd"][0] < 1.0 and f40["texture_hu_per_mm"][0] < 1.0
    assert np.isnan(f40["normal_gravity_cos"][0]) and np.isnan(f40["fluid_distance_mm"][0])
    z, y, x = np.meshgrid(*[np.arange(s) * 0.5 for s in hu40.shape], indexing="ij")
    pocket = (z - 30.0) ** 2 + (y - (Y0 - 4.0)) ** 2 + (x - 30.0) ** 2 < 2.5**2
    hu_air = np.where(pocket, -1000.0, hu40).astype(np.float32)
    fa = candidate_features(verts, faces, nrm, labels, curv, hu_air, spacing=sp, origin=org)
    assert fa["air_fraction"][0] > 0.1 and fa["texture_hu_per_mm"][0] > 50.0


def test_ridge_is_elongated_and_as_high_as_its_radius():
    r, half_len = 3.0, 12.0
    ridge = lambda z, x: np.where(np.abs(z) <= half_len, np.sqrt(np.maximum(r * r - x * x, 0.0)), 0.0)  # noqa: E731
    verts, faces, nrm, zz, xx = height_field(ridge)
    labels = np.where((np.abs(xx) < 0.9 * r) & (np.abs(zz) < half_len - 1.0), 0, -1)
    curv = flat_curvature(len(verts), H=-0.5 / r, K=0.0, k1=0.0, k2=-1 / r)
    f = candidate_features(verts, faces, nrm, labels, curv)
    # tangent-plane PCA of a 22 x 5.4 mm strip: sqrt of the variance ratio ~ 22 / 5.4 / ~1
    assert f["elongation"][0] > 3.5
    assert f["height_mm"][0] == pytest.approx(r, abs=0.15)
    np.testing.assert_allclose(f["mean_shape_index"][0], 0.75)
    assert np.isnan(f["hu_mean"][0])  # no volume given


def test_given_vertex_areas_give_the_same_features():
    """``areas=`` (made once per dataset by the workflow) gives the features computed without
    it, bit for bit; scaled areas move only the area-weighted ones; bad areas are refused even
    when there is no candidate."""
    from ctc_cad.tasks.candidates import vertex_areas

    verts, faces, nrm, zz, xx = height_field(cap(4.0))
    labels = np.where(np.hypot(zz, xx) < 3.0, 0, -1)
    curv = flat_curvature(len(verts), H=-0.25, K=0.0625, k1=-0.25, k2=-0.25)
    plain = candidate_features(verts, faces, nrm, labels, curv)
    given = candidate_features(verts, faces, nrm, labels, curv, areas=vertex_areas(verts, faces))
    for name, col in plain.items():
        np.testing.assert_array_equal(given[name], col, err_msg=name)
    with pytest.raises(ValueError, match="areas must have shape"):
        candidate_features(verts, faces, nrm, np.full(len(verts), -1), curv, areas=np.ones(2))
    with pytest.raises(ValueError, match="areas must be finite and non-negative"):
        candidate_features(verts, faces, nrm, labels, curv, areas=-vertex_areas(verts, faces))


def test_two_candidates_and_empty():
    verts, faces, nrm, zz, xx = height_field(cap(4.0))
    labels = np.full(len(verts), -1)
    labels[np.hypot(zz, xx) < 3.0] = 1
    labels[np.hypot(zz - 10.0, xx - 10.0) < 2.0] = 0  # a patch of flat wall
    f = candidate_features(verts, faces, nrm, labels, flat_curvature(len(verts)))
    assert f["height_mm"][1] == pytest.approx(4.0, abs=0.15)
    assert abs(f["height_mm"][0]) < 0.05 and f["elongation"][0] == pytest.approx(1.0, abs=0.05)
    e = candidate_features(verts, faces, nrm, np.full(len(verts), -1), flat_curvature(len(verts)))
    assert all(v.shape == (0,) for v in e.values())
    with pytest.raises(ValueError, match="spacing"):
        candidate_features(verts, faces, nrm, labels, flat_curvature(len(verts)), np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="curvature"):
        candidate_features(verts, faces, nrm, labels, {"H": np.zeros(len(verts))})


def test_air_fluid_level_found_and_distance():
    sp = (1.0, 1.0, 1.0)
    hu = np.full((40, 40, 40), -1000.0, dtype=np.float32)
    zz, yy, xx = np.meshgrid(np.arange(40.0), np.arange(40.0), np.arange(40.0), indexing="ij")
    hu[yy > 26 + (xx - 20)] = 40.0  # a sloping wall: 40 mm² facing up in every plane
    hu[5:35, 25:40, 5:35] = np.where(hu[5:35, 25:40, 5:35] > 0, 40.0, 600.0)  # tagged pool, level y = 25
    hu[10:14, 18:22, 10:14] = 300.0  # a floating tagged blob: its top is a small patch only
    pts = air_fluid_levels(hu, spacing=sp, origin=(0, 0, 0), gravity=(0, 1, 0))
    # only the level's plane (the pool and where the wall crosses that plane), not the slope
    assert np.all(pts[:, 1] == 25.0) and len(pts) >= 500
    # blurred: a voxel of intermediate HU between air and fluid still makes a level
    blurred = hu.copy()
    blurred[5:35, 24, 5:35] = -160.0
    pb = air_fluid_levels(blurred, spacing=sp, origin=(0, 0, 0), gravity=(0, 1, 0))
    assert np.all(pb[:, 1] == 25.0) and len(pb) >= 500
    assert len(air_fluid_levels(blurred, spacing=sp, origin=(0, 0, 0), gravity=(0, 1, 0), reach_mm=1.0)) == 0
    assert len(air_fluid_levels(hu, spacing=sp, origin=(0, 0, 0), gravity=None)) == 0
    assert len(air_fluid_levels(hu, spacing=sp, origin=(0, 0, 0), gravity=(0, 0.7, 0.7))) == 0
    # a curved bowl facing up holds more than 50 mm² in some planes but is no spike: no level
    bowl = np.where((zz - 20) ** 2 + (yy - 5) ** 2 + (xx - 20) ** 2 > 28**2, 40.0, -1000.0)
    assert len(air_fluid_levels(bowl, spacing=sp, origin=(0, 0, 0), gravity=(0, 1, 0))) == 0
    # untagged fluid (water) makes a level too
    water = np.where(hu == 600.0, 5.0, hu).astype(np.float32)
    assert len(air_fluid_levels(water, spacing=sp, origin=(0, 0, 0), gravity=(0, 1, 0))) >= 500
    # prone in a DICOM frame: gravity -y; the pool's level is then not below air
    assert len(air_fluid_levels(hu, spacing=sp, origin=(0, 0, 0), gravity=(0, -1, 0))) == 0
    verts, faces, nrm, zz, xx = height_field(cap(3.0), extent=4.0)
    labels = np.where(np.hypot(zz, xx) < 2.0, 0, -1)
    f = candidate_features(
        verts, faces, nrm, labels, flat_curvature(len(verts)), fluid_points=pts, gravity=(0, 1, 0)
    )
    c = verts[labels == 0].mean(axis=0)
    ref = np.min(np.linalg.norm(pts - c, axis=1))
    assert f["fluid_distance_mm"][0] == pytest.approx(ref)


def test_gravity_direction_positions_and_affine():
    np.testing.assert_array_equal(gravity_direction("supine"), [0, 1, 0])
    np.testing.assert_array_equal(gravity_direction("prone"), [0, -1, 0])
    np.testing.assert_array_equal(gravity_direction("prone", synthetic=True), [0, 1, 0])
    assert gravity_direction("unknown") is None
    # an axial series with rows along -y (flipped): affine voxel (k, j, i) -> (x, y, z)
    A = np.array([[0, 0, 0.7, 0], [0, -0.7, 0, 0], [1.25, 0, 0, 0], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(gravity_direction("supine", lps_affine=A), [0, -1, 0])


def _interface_reference(hu, axis, down, reach):
    """Interface voxels by whole-array shifts (the straightforward form of the rule)."""
    from ctc_cad.tasks.features import AIR_HU, FLUID_HU

    tagged, air = hu > FLUID_HU, hu < AIR_HU
    n = hu.shape[axis]
    iface = np.zeros(hu.shape, dtype=bool)
    for k in range(1, min(reach, n - 1) + 1):
        here, above = [slice(None)] * 3, [slice(None)] * 3
        here[axis] = slice(k, None) if down > 0 else slice(None, n - k)
        above[axis] = slice(None, n - k) if down > 0 else slice(k, None)
        iface[tuple(here)] |= tagged[tuple(here)] & air[tuple(above)]
    one, prev = [slice(None)] * 3, [slice(None)] * 3
    one[axis] = slice(1, None) if down > 0 else slice(None, n - 1)
    prev[axis] = slice(None, n - 1) if down > 0 else slice(1, None)
    iface[tuple(one)] &= ~tagged[tuple(prev)]
    return iface


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("down", [1, -1])
def test_interface_voxels_equal_the_array_rule(axis, down):
    from ctc_cad.tasks.features import _interface_voxels

    rng = np.random.default_rng(axis * 7 + down + 1)
    hu = rng.choice(np.array([-1000, -600, -50, 40, 300], np.int16), size=(7, 9, 11))
    for reach in (1, 2, 3):
        want = _interface_reference(hu, axis, down, reach)
        r = min(reach, hu.shape[axis] - 1)
        counts, _ = _interface_voxels(hu, axis, down, r, np.zeros(0, np.bool_))
        assert np.array_equal(counts, want.sum(axis=tuple(a for a in range(3) if a != axis)))
        keep = rng.random(hu.shape[axis]) < 0.5
        shape = [1, 1, 1]
        shape[axis] = -1
        _, pts = _interface_voxels(hu, axis, down, r, keep)
        assert np.array_equal(pts, np.argwhere(want & keep.reshape(shape)))
