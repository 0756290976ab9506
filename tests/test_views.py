"""View geometry of the review pictures (tasks/views.py): camera, patch, CT planes, window."""

import numpy as np
import pytest

from ctc_cad.tasks import views


def camera_direction(elev, azim):
    """Unit vector from the view centre to matplotlib's camera, in (z, y, x)."""
    e, a = np.radians(elev), np.radians(azim)
    xyz = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return xyz[::-1]


@pytest.mark.parametrize("tilt", [0.0, 20.0, 35.0, 60.0])
def test_camera_sits_on_the_lumen_side_at_the_tilt(tilt):
    rng = np.random.default_rng(1)
    for n in rng.normal(size=(20, 3)):
        d = camera_direction(*views.oblique_view_angles(n * 3.0, tilt_deg=tilt))
        u = n / np.linalg.norm(n)
        assert np.degrees(np.arccos(np.clip(d @ u, -1, 1))) == pytest.approx(tilt, abs=1e-5)


def test_camera_bad_input():
    with pytest.raises(ValueError, match="non-zero"):
        views.oblique_view_angles((0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="tilt_deg"):
        views.oblique_view_angles((1.0, 0, 0), tilt_deg=90)
    with pytest.raises(ValueError, match="3 finite"):
        views.oblique_view_angles((1.0, 0))


def test_faces_within_and_mean_normal():
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0]], float)
    faces = np.array([[0, 1, 2], [1, 2, 3]])
    assert views.faces_within(verts, faces, (0, 0, 0), 2.0).tolist() == [[0, 1, 2]]
    assert len(views.faces_within(verts, faces, (50, 0, 0), 2.0)) == 0
    normals = np.array([[0, 0, 1], [0, 0, 1], [0, 1, 0], [1, 0, 0]], float)
    n = views.mean_normal_near(verts, normals, (0, 0, 0), 1.5)
    np.testing.assert_allclose(n, np.array([0, 1, 2]) / np.sqrt(5))
    assert views.mean_normal_near(verts, normals, (50, 0, 0), 1.0) is None
    with pytest.raises(ValueError, match="outside verts"):
        views.faces_within(verts, faces + 1, (0, 0, 0), 2.0)


def test_box_around_clips_to_the_volume():
    kw = {"spacing": (1.5, 0.7, 0.7), "origin": (-3.0, 0.0, 0.0), "shape": (20, 50, 50)}
    lo, hi, idx = views.box_around((-3.0, 0.0, 34.3), 7.0, **kw)
    assert lo == (0, 0, 39) and hi == (6, 11, 50) and idx == (0, 0, 10)
    assert views.box_around((-6.0, 0.0, 0.0), 7.0, **kw) == (None, None, None)  # outside


def test_planes_and_square_pixels():
    block = np.arange(4 * 5 * 6).reshape(4, 5, 6)
    p = views.orthogonal_planes(block, (1, 2, 3))
    assert p["axial"].shape == (5, 6) and p["coronal"].shape == (4, 6) and p["sagittal"].shape == (4, 5)
    assert p["coronal"][1, 3] == p["sagittal"][1, 2] == p["axial"][2, 3] == block[1, 2, 3]
    # 1.5 mm rows, 0.5 mm columns -> 3x as many rows, each input row repeated 3 times
    img, scale = views.square_pixels(p["coronal"], 1.5, 0.5)
    assert img.shape == (12, 6) and scale == (3.0, 1.0)
    assert (img[0:3] == p["coronal"][0]).all() and (img[9:12] == p["coronal"][3]).all()
    with pytest.raises(ValueError, match="outside the block"):
        views.orthogonal_planes(block, (4, 0, 0))


def test_window_and_ring():
    g = views.ct_window(np.array([-2000.0, -950.0, -200.0, 550.0, 3000.0]))
    np.testing.assert_allclose(g, [0.0, 0.0, 0.5, 1.0, 1.0])
    m = views.ring((41, 41), (20, 20), 10.0, width_px=1.0)
    rr, cc = np.nonzero(m)
    assert np.all(np.abs(np.hypot(rr - 20, cc - 20) - 10.0) <= 0.5) and m.sum() > 50


def _plane_mesh(n=21, step=1.0):
    """A flat square grid in the plane z = 0 (mm, (z, y, x) vertices), two triangles a cell."""
    g = (np.arange(n) - n // 2) * step
    y, x = np.meshgrid(g, g, indexing="ij")
    verts = np.stack([np.zeros(x.size), y.ravel(), x.ravel()], axis=1)
    k = np.arange(n * n).reshape(n, n)
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return verts, faces


def test_patch_projection_of_a_plane_seen_along_its_normal_is_the_plane():
    verts, faces = _plane_mesh()
    v = views.patch_projection(verts, faces, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 5.0, tilt_deg=0.0)
    assert len(v["faces"]) == len(views.faces_within(verts, faces, (0, 0, 0), 5.0)) > 0
    # camera on +z looking down, up = +y: the picture is (x, y), not mirrored
    np.testing.assert_allclose(v["xy"], verts[v["faces"]][..., [2, 1]], atol=1e-12)
    np.testing.assert_allclose(v["depth"], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(v["facing"]), 1.0)


@pytest.mark.parametrize("tilt", [20.0, 35.0, 60.0])
def test_patch_projection_tilted_foreshortens_and_orders_far_to_near(tilt):
    verts, faces = _plane_mesh()
    v = views.patch_projection(verts, faces, (0.0, 0.0, 0.0), (2.0, 0.0, 0.0), 8.0, tilt_deg=tilt)
    # a plane seen at the tilt: every face is cos(tilt) facing, areas shrink by cos(tilt)
    np.testing.assert_allclose(np.abs(v["facing"]), np.cos(np.radians(tilt)), atol=1e-12)
    xy = v["xy"]
    e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
    area2d = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    np.testing.assert_allclose(area2d, 0.5 * np.cos(np.radians(tilt)), atol=1e-12)
    assert np.all(np.diff(v["depth"]) >= 0)  # painter's order: far first
    # orthographic: distances in the picture never exceed those in space
    p = verts[v["faces"]]
    assert np.all(
        np.linalg.norm(xy[:, 0] - xy[:, 1], axis=1) <= np.linalg.norm(p[:, 0] - p[:, 1], axis=1) + 1e-12
    )


def test_patch_projection_of_a_bump_puts_its_top_nearest():
    """A spherical cap on the plane, seen down the normal: its faces are the nearest, drawn last."""
    verts, faces = _plane_mesh(n=41, step=0.5)
    r = np.hypot(verts[:, 1], verts[:, 2])
    verts[:, 0] = np.where(r < 3.0, np.sqrt(np.maximum(3.0**2 - r**2, 0.0)), 0.0)
    v = views.patch_projection(verts, faces, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 9.0, tilt_deg=0.0)
    on_cap = (r[v["faces"]] < 2.5).all(axis=1)
    assert on_cap[-10:].all() and not on_cap[:10].any()
    with pytest.raises(ValueError, match="non-zero"):
        views.patch_projection(verts, faces, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 5.0)


def _blob_mesh(seed=0):
    """A marching-cubes ball with a bump, its vertices renumbered at random and faces shuffled."""
    from skimage.measure import marching_cubes

    z, y, x = np.mgrid[-12:13, -12:13, -12:13].astype(float)
    field = 9.0 - np.sqrt(z**2 + y**2 + x**2) + 3.0 * np.exp(-((z - 7) ** 2 + y**2 + x**2) / 8.0)
    verts, faces, normals, _ = marching_cubes(field, 0.0, spacing=(1.5, 0.7, 0.7))
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(verts))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    faces = inv[faces][rng.permutation(len(faces))]
    return verts[perm].astype(np.float64), faces.astype(np.int64), normals[perm].astype(np.float64)


def test_mesh_patches_give_the_whole_mesh_answers_bit_for_bit():
    """faces_within, mean_normal_near and patch_projection on MeshPatches.around's submesh are
    the whole mesh's (the report draws candidates from the submesh)."""
    verts, faces, normals = _blob_mesh()
    index = views.MeshPatches(verts, faces)
    rng = np.random.default_rng(3)
    for k, i in enumerate(rng.integers(0, len(verts), 25)):
        centre = verts[i] + rng.normal(scale=2.0, size=3)
        radius = 6.0 if k % 2 else float(np.linalg.norm(verts[(i + 7) % len(verts)] - centre))
        near = index.around(centre, radius)  # even k: a vertex exactly on the sphere
        ids = near["ids"]
        assert np.all(np.diff(ids) > 0)
        assert np.array_equal(ids, np.flatnonzero(np.linalg.norm(verts - centre, axis=1) <= radius))
        whole = views.faces_within(verts, faces, centre, radius)
        assert len(whole) > 0
        assert np.array_equal(ids[near["faces"]], whole)
        for r in (radius, 0.5 * radius):
            assert np.array_equal(
                ids[views.faces_within(near["verts"], near["faces"], centre, r)],
                views.faces_within(verts, faces, centre, r),
            )
            a = views.mean_normal_near(verts, normals, centre, r)
            b = views.mean_normal_near(near["verts"], normals[ids], centre, r)
            assert (a is None and b is None) or a.tobytes() == b.tobytes()
        n = normals[i]
        pw = views.patch_projection(verts, faces, centre, n, radius)
        pl = views.patch_projection(near["verts"], near["faces"], centre, n, radius)
        assert np.array_equal(ids[pl["faces"]], pw["faces"])
        for key in ("xy", "depth", "facing"):
            assert pl[key].tobytes() == pw[key].tobytes()
    far = index.around(verts.max(axis=0) + 50.0, 3.0)
    assert len(far["ids"]) == 0 and far["faces"].shape == (0, 3)
    with pytest.raises(ValueError, match="radius_mm"):
        index.around(verts[0], 0.0)
    with pytest.raises(ValueError, match="outside verts"):
        views.MeshPatches(verts, faces + len(verts))


def test_patch_picture_from_the_submesh_is_the_same_png():
    from ctc_cad.workflows import figures as fg

    verts, faces, normals = _blob_mesh(seed=1)
    H = np.random.default_rng(2).normal(scale=0.1, size=len(verts))
    H[::17] = np.nan
    index = views.MeshPatches(verts, faces)
    centre = verts[np.argmax(verts[:, 0])]
    near = index.around(centre, 8.0)
    ids = near["ids"]
    whole = fg.patch_view_png(verts, faces, H, centre, normals[0] + 1.0, radius_mm=8.0)
    local = fg.patch_view_png(near["verts"], near["faces"], H[ids], centre, normals[0] + 1.0, radius_mm=8.0)
    assert whole == local
