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
    task = ds._mesh_tasks(str(store), hu.shape, "t", None)
    (surf,) = dask.compute(task, scheduler=scheduler, num_workers=2)
    one_call = ds._mesh_surface(str(store))
    for out in (surf, one_call):
        assert not isinstance(out, ds.Failure), out
        _assert_same(ref, {**out, "lumen_report": out["lumen"]})
        assert out["seconds"] > 0
