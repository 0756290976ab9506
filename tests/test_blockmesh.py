"""The blocked mesh stage equals the unblocked one: z-slabs, labels merged across the slab
faces, the lumen rules on the merged components, per-slab meshing and a canonical merge give
bitwise the vertices, faces, normals, lumen report and colonic-content runs of
``tasks.pipeline.prepare_surface``, for any slab size (and not without the face merge or the
halo: the negative controls)."""

import json

import numpy as np
import pytest
from scipy import ndimage
from test_lumen import SP, _torso

from ctc_cad.tasks import blockmesh as bm
from ctc_cad.tasks import lumenblocks as lb
from ctc_cad.tasks import phantom as ph
from ctc_cad.tasks.lumen import NoColonicGasError, lumen_segmentation, mask_to_runs, outside_mask
from ctc_cad.tasks.pipeline import prepare_surface


def _reader(hu):
    def read(lo, hi):
        return hu[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]

    return read


def _blocked(hu, spacing, origin=(0.0, 0.0, 0.0), **kw):
    return bm.blocked_surface(_reader(hu), hu.shape, spacing=spacing, origin=origin, **kw)


def _assert_same(ref, out):
    for k in ("verts", "faces", "normals", "colonic_tagged"):
        assert ref[k].dtype == out[k].dtype and np.array_equal(ref[k], out[k]), k
    assert json.dumps(ref["lumen_report"]) == json.dumps(out["lumen_report"])


@pytest.fixture(scope="module")
def torso():
    hu, parts = _torso()
    return hu, prepare_surface(hu, spacing=SP)


@pytest.mark.parametrize("slab", [1, 2, 3, 7, 16, 40])
def test_blocked_surface_is_bitwise_prepare_surface_on_the_torso(torso, slab):
    # tagged fluid under gas, metal with a streak pocket, bone, a contrast bladder, lungs
    hu, ref = torso
    assert len(ref["verts"]) > 3000 and len(ref["colonic_tagged"]) > 100
    assert "(bone/metal)" in ref["lumen_report"]["summary"] and "lungs" in ref["lumen_report"]["summary"]
    _assert_same(ref, _blocked(hu, SP, slab_slices=slab))


def _phantom(pred):
    pats = (ph.patient_spec(e, scale="test") for s in range(20) for e in ph.cohort_plan(3, seed=s))
    pat = next(p for p in pats if pred(p))
    spec = ph.dataset_spec(pat, "supine")
    hu, _ = ph.render(spec)
    return spec, hu


@pytest.fixture(scope="module")
def phantoms():
    # a prosthesis (metal, streaks, the streak rule across slabs) and a tagged patient
    metal = _phantom(lambda p: p["extras"]["prosthesis"] is not None)
    tagged = _phantom(lambda p: ph.dataset_spec(p, "supine")["tagged"])
    out = []
    for spec, hu in (metal, tagged):
        ref = prepare_surface(hu, spacing=spec["spacing"], origin=spec["origin"])
        out.append((spec, hu, ref))
    return out


@pytest.mark.parametrize("slab", [5, 17, 64])
def test_blocked_surface_is_bitwise_prepare_surface_on_phantoms(phantoms, slab):
    for spec, hu, ref in phantoms:
        assert hu.dtype == np.int16 and len(ref["verts"]) > 5000
        _assert_same(ref, _blocked(hu, spec["spacing"], spec["origin"], slab_slices=slab))
    assert len(phantoms[1][2]["colonic_tagged"]) > 0  # the tagged one has colonic content


def _by_position(verts, faces, normals):
    """A mesh renumbered canonically (vertices in (z, y, x) order, faces rotated and sorted)."""
    o = np.lexsort((verts[:, 2], verts[:, 1], verts[:, 0]))
    inv = np.empty(len(o), np.int64)
    inv[o] = np.arange(len(o))
    f = inv[faces]
    f = np.take_along_axis(f, (np.argmin(f, axis=1)[:, None] + np.arange(3)) % 3, axis=1)
    return verts[o], f[np.lexsort((f[:, 2], f[:, 1], f[:, 0]))], normals[o]


@pytest.mark.parametrize("slab", [1, 5, 17])
def test_slab_surface_points_are_the_merge_renumbered(torso, phantoms, slab):
    """The sigma task's mesh from the slabs (no canonical sort) is the merged mesh's vertices,
    triangles and normals bit for bit in another numbering; with a gradient floor that leaves
    a third of the normals to the faces too (the default leaves none on these volumes)."""
    cases = [(SP, (0.0, 0.0, 0.0), torso[0])] + [(s["spacing"], s["origin"], hu) for s, hu, _ in phantoms]
    for sp, org, hu in cases:
        plan = bm.slab_plan(hu.shape, slab)
        seg = bm.segment(
            [bm.slab_stats(_reader(hu), hu.shape, z0, z1) for z0, z1 in plan],
            read=_reader(hu),
            shape=hu.shape,
            spacing=sp,
            origin=org,
        )
        blocks = [bm.slab_mesh(_reader(hu), hu.shape, z0, z1, seg, spacing=sp, origin=org) for z0, z1 in plan]
        g = np.linalg.norm(np.concatenate([g for _, _, g in blocks]), axis=1)
        # the default; a third of the normals from the faces; the small components kept
        for kw in ({}, {"eps": float(np.quantile(g, 0.3))}, {"min_component_vertices": 0}):
            ref = bm.merge_slab_meshes(blocks, spacing=sp, origin=org, **kw)
            got = bm.slab_surface_points(blocks, plan, spacing=sp, origin=org, **kw)
            assert len(got[0]) == len(ref[0]) > 3000 and len(got[1]) == len(ref[1])
            assert not np.array_equal(got[0], ref[0])  # another numbering
            for a, b in zip(_by_position(*got), ref, strict=True):
                assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    with pytest.raises(ValueError, match="plan"):
        bm.slab_surface_points(blocks, plan[:-1], spacing=sp, origin=org)
    with pytest.raises(ValueError, match="outside its slab"):
        bm.slab_surface_points(blocks, plan[::-1], spacing=sp, origin=org)


def test_slab_surface_points_needs_the_copies_matched(torso):
    # negative control: told the wrong planes, the copies two slabs share stay two vertices
    # (each slab's faces hold their own): more vertices than the merge's
    hu = torso[0]
    plan = bm.slab_plan(hu.shape, 7)
    read = _reader(hu)
    seg = bm.segment(
        [bm.slab_stats(read, hu.shape, z0, z1) for z0, z1 in plan], read=read, shape=hu.shape, spacing=SP
    )
    blocks = [bm.slab_mesh(read, hu.shape, z0, z1, seg, spacing=SP) for z0, z1 in plan]
    ref = bm.merge_slab_meshes(blocks, spacing=SP)
    assert len(bm.slab_surface_points(blocks, plan, spacing=SP)[0]) == len(ref[0])
    wrong = [(z0, z1 + 1000) for z0, z1 in plan]
    assert len(bm.slab_surface_points(blocks, wrong, spacing=SP)[0]) > len(ref[0])


def test_canonical_face_normals_ignore_the_numbering():
    from ctc_cad.tasks.surface import canonical_face_normals, merged_blocks, mesh_vertex_normals

    rng = np.random.default_rng(5)
    # a bumpy closed surface's marching-cubes mesh, canonical (merged_blocks' numbering)
    z, y, x = np.indices((24, 24, 24)) - 11.5
    field = np.sqrt(z**2 + y**2 + x**2) - 8.0 + 0.8 * rng.standard_normal((24, 24, 24))
    from ctc_cad.tasks.surface import marching_cubes_block

    v, f = marching_cubes_block(field.astype(np.float32) * 100.0, level=0.0)
    v, f, _ = merged_blocks([(v, f)])
    rows = rng.choice(len(v), 400, replace=False)
    ref = mesh_vertex_normals(v, f)[rows]
    assert np.array_equal(canonical_face_normals(v, f, rows), ref)
    # renumbered, the faces shuffled and rotated: the same bits (the plain sum's order
    # follows the numbering, so it differs in the last bit somewhere)
    perm = rng.permutation(len(v))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(v))
    f2 = inv[f][rng.permutation(len(f))]
    f2 = np.take_along_axis(f2, (rng.integers(0, 3, len(f2))[:, None] + np.arange(3)) % 3, axis=1)
    v2 = v[perm]
    assert np.array_equal(canonical_face_normals(v2, f2, inv[rows]), ref)
    plain = mesh_vertex_normals(v2, f2)[inv[rows]]
    np.testing.assert_allclose(plain, ref, atol=1e-12)
    assert not np.array_equal(plain, ref)


def test_without_the_face_merge_the_lumen_is_wrong(torso, monkeypatch):
    # negative control: labels not joined across slab faces split the colon into pieces
    hu, ref = torso
    monkeypatch.setattr(lb, "_face_pairs", lambda a, b, diagonal: np.zeros((0, 2), a.dtype))
    out = _blocked(hu, SP, slab_slices=7)
    assert json.dumps(out["lumen_report"]) != json.dumps(ref["lumen_report"])


def test_without_the_halo_the_mesh_is_wrong(torso, monkeypatch):
    # negative control: slabs read without the mesh halo give other normals (the gradient
    # filter and the cleansing see the slab's edge)
    hu, ref = torso
    monkeypatch.setattr(bm, "mesh_halo", lambda spacing: 0)
    out = _blocked(hu, SP, slab_slices=7)
    same = len(out["verts"]) == len(ref["verts"]) and np.array_equal(out["normals"], ref["normals"])
    assert not same


def _blobs(seed, dtype):
    """Random gas blobs in a body with outside air, tagged fluid filling the lower half of
    some (content), tagged bridges touching two gas blobs (the largest-label contact rule),
    lung-like pockets and a U-shaped gas tube that only joins through its bottom slices."""
    rng = np.random.default_rng(seed)
    shape = (30, 40, 44)
    hu = np.full(shape, 40.0)
    hu[:, :3, :] = -1000.0  # outside air along one side
    z, y, x = np.indices(shape)
    centres = []
    for k in range(12):
        c = rng.uniform((0, 8, 3), np.subtract(shape, (0, 3, 3)))
        r = rng.uniform(2.0, 4.5, 3)
        blob = (((z - c[0]) / r[0]) ** 2 + ((y - c[1]) / r[1]) ** 2 + ((x - c[2]) / r[2]) ** 2) < 1
        hu[blob] = -850.0 if k % 5 == 4 else -1000.0
        if k % 3 == 0:
            hu[blob & (y > c[1])] = 600.0  # tagged fluid under the gas
        centres.append(c)
    for c0, c1 in zip(centres[:4], centres[4:8], strict=True):  # tagged bridges between blobs
        t = np.linspace(0.0, 1.0, 40)[:, None]
        for p in np.rint(c0 + t * (c1 - c0)).astype(int):
            lo = np.clip(p - 1, 0, np.subtract(shape, 3))
            box = hu[lo[0] : lo[0] + 3, lo[1] : lo[1] + 3, lo[2] : lo[2] + 3]
            box[box > -700.0] = 600.0  # thick enough for the opening; the gas stays
    hu[2:28, 20:23, 8:12] = -1000.0  # a U: two columns joined at the bottom
    hu[2:28, 20:23, 30:34] = -1000.0
    hu[2:5, 20:23, 8:34] = -1000.0
    hu += rng.normal(0.0, 20.0, shape)
    return hu.astype(dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.int16])
@pytest.mark.parametrize("seed", range(4))
def test_slab_segmentation_equals_the_whole_volume_on_random_blobs(seed, dtype):
    hu = _blobs(seed, dtype)
    sp = (1.0, 1.0, 1.0)
    kw = dict(min_volume_mm3=5.0, lung_min_mm3=30.0, contact_mm=1.5)
    ref = lumen_segmentation(hu, spacing=sp, **kw)
    assert ref["colonic_tagged"].any() and ref["report"]["kept"]
    for slab in (1, 2, 5, 11, 30):
        slabs = [
            lb.slab_statistics(hu[max(a - 2, 0) : b + 2], z0=a, z1=b, ext_z0=max(a - 2, 0))
            for a, b in lb.slab_ranges(len(hu), slab)
        ]
        seg = lb.segment_slabs(slabs, read=_reader(hu), shape=hu.shape, spacing=sp, **kw)
        assert np.array_equal(seg["gas_runs"], mask_to_runs(ref["gas"])), slab
        assert np.array_equal(seg["colonic_runs"], mask_to_runs(ref["colonic_tagged"])), slab
        assert json.dumps(seg["report"]) == json.dumps(ref["report"]), slab
        # the slabs' outside air, kept for the mesh pass, is the volume's
        outside = np.concatenate([s["outside_runs"] for s in slabs])
        assert np.array_equal(outside, mask_to_runs(outside_mask(hu))), slab


@pytest.mark.parametrize("diagonal", [False, True])
def test_merged_labels_are_numbered_as_ndimage_label_numbers_the_whole_volume(diagonal):
    rng = np.random.default_rng(3)
    structure = np.ones((3, 3, 3), bool) if diagonal else None
    for _ in range(5):
        mask = ndimage.binary_opening(rng.random((23, 17, 19)) < 0.55)
        ref, n = ndimage.label(mask, structure=structure)
        for slab in (1, 4, 9):
            parts, labs = [], []
            for a, b in lb.slab_ranges(len(mask), slab):
                lab, m = ndimage.label(mask[a:b], structure=structure)
                parts.append({"n": m, "first": lab[0], "last": lab[-1]})
                labs.append(lab)
            luts, n_merged = lb.merge_slab_labels(parts, diagonal=diagonal)
            assert n_merged == n
            assert np.array_equal(
                np.concatenate([lut[lab] for lut, lab in zip(luts, labs, strict=True)]), ref
            )


def test_label_runs_round_trip_and_match_mask_runs():
    rng = np.random.default_rng(0)
    lab, _ = ndimage.label(rng.random((7, 11, 13)) < 0.4)
    runs, values = lb.labels_to_runs(lab, z0=5)
    assert np.array_equal(runs[:, 0] - 5, mask_to_runs(lab > 0)[:, 0])
    assert np.array_equal(np.delete(runs, 0, axis=1), np.delete(mask_to_runs(lab > 0), 0, axis=1))
    assert np.array_equal(lb.runs_to_labels(runs, values, (5, 0, 0), (12, 11, 13)), lab)
    assert np.array_equal(lb.runs_to_labels(runs, values, (7, 2, 3), (10, 9, 13)), lab[2:5, 2:9, 3:])


@pytest.mark.parametrize("dtype", [np.float32, np.int16, np.float64])
def test_median_from_slab_histograms_is_np_median(dtype):
    rng = np.random.default_rng(1)
    for n in (1, 2, 7, 10, 501):
        vals = rng.normal(-900, 60, n).astype(dtype)
        cut = sorted(rng.integers(0, n + 1, 2))
        slabs = []
        for part in np.split(vals, cut):
            lab = np.ones((1, 1, len(part)), np.int32)
            slabs.append({"histogram": lb._value_histogram(part.reshape(1, 1, -1), lab)})
        luts = [np.array([0, 1])] * len(slabs)
        got = lb._median_lookup(slabs, luts)(1)
        assert got == np.median(vals) and np.asarray(got).dtype == np.median(vals).dtype


def test_no_colonic_gas_and_bad_slabs_fail_clearly():
    hu = np.full((12, 20, 20), 40.0, np.float32)
    with pytest.raises(NoColonicGasError, match="no colonic gas found"):
        _blocked(hu, SP, slab_slices=5)
    with pytest.raises(ValueError, match="slab_slices"):
        lb.slab_ranges(10, 0)
    with pytest.raises(ValueError, match="cover"):
        lb.segment_slabs([], read=_reader(hu), shape=hu.shape, spacing=SP)


def test_label_counts_from_runs_equal_bincount():
    from scipy import ndimage

    from ctc_cad.tasks.lumenblocks import _run_counts, labels_to_runs

    rng = np.random.default_rng(3)
    for shape in [(1, 1, 1), (4, 9, 7), (9, 16, 33)]:
        lab, n = ndimage.label(rng.random(shape) < 0.4, structure=np.ones((3, 3, 3), bool))
        runs, values = labels_to_runs(lab, z0=5)
        assert np.array_equal(
            _run_counts(runs, values, n, lab.size), np.bincount(lab.ravel(), minlength=n + 1)
        )


@pytest.mark.parametrize("scheduler", ["threads", "synchronous"])
def test_the_graphs_slab_tasks_give_the_same_mesh(phantoms, tmp_path, monkeypatch, scheduler):
    """The workflow runs the four steps as tasks (the slabs in parallel on two threads) and its
    mesh task's surface is prepare_surface's, bit for bit, and the one-call _mesh_surface's."""
    import dask

    from ctc_cad.storage.volume import read_region, write_volume
    from ctc_cad.workflows import dataset as ds

    spec, hu, _ = phantoms[0]  # the prosthesis: the streak rule reads across slabs
    store = write_volume(tmp_path / "m.zarr", hu, spacing=spec["spacing"], origin=spec["origin"])
    monkeypatch.setattr(bm, "slab_slices_for", lambda shape, **kw: 9)
    plan = bm.slab_plan(hu.shape)
    assert len(plan) >= 3
    ref = prepare_surface(read_region(store), spacing=spec["spacing"], origin=spec["origin"])
    task = ds._mesh_tasks(str(store), hu.shape, "t", None)[0]
    (surf,) = dask.compute(task, scheduler=scheduler, num_workers=2)
    one_call = ds._mesh_surface(str(store))
    for out in (surf, one_call):
        assert not isinstance(out, ds.Failure), out
        _assert_same(ref, {**out, "lumen_report": out["lumen"]})
        assert out["seconds"] > 0
