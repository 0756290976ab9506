"""OME-Zarr 0.5 conformance of every store the project writes, checked with ome-zarr-models (an
independent implementation of the spec): the image with its multiscale pyramid, the labels group
and its label image; the pyramid levels equal a whole-volume reference; old stores (a bare
labels array) still read."""

import nibabel as nib
import numpy as np
import pytest
import zarr
from ome_zarr_models.v05 import Image, ImageLabel, Labels
from test_ingest import write_series

from ctc_cad.storage import volume as vol
from ctc_cad.storage.volume import open_labels, open_volume, pyramid_factors, read_region, write_volume
from ctc_cad.workflows.ingest import ingest


def _validate(path, *, labels):
    """Validate with ome-zarr-models; return the (scale, translation) of each image level."""
    group = zarr.open_group(str(path), mode="r")
    image = Image.from_zarr(group)
    (ms,) = image.attributes.ome.multiscales
    assert [a.name for a in ms.axes] == ["z", "y", "x"]
    if labels:
        Labels.from_zarr(group["labels"])
        assert group["labels"].attrs["ome"]["labels"] == ["structures"]
        lab = ImageLabel.from_zarr(group["labels/structures"])
        assert lab.attributes.ome.image_label is not None
        assert group["labels/structures"].attrs["ome"]["image-label"]["source"] == {"image": "../../"}
        assert len(lab.attributes.ome.multiscales[0].datasets) == len(ms.datasets)
    else:
        assert "labels" not in group
    out = []
    for d in ms.datasets:
        scale, shift = d.coordinateTransformations
        out.append((np.array(scale.scale), np.array(shift.translation)))
    return out


def _reference_mean(a, f):
    pad = [(0, (-n) % k) for n, k in zip(a.shape, f, strict=True)]
    b = np.pad(a, pad, mode="edge").astype(np.float64)
    s = [n // k for n, k in zip(b.shape, f, strict=True)]
    return np.rint(b.reshape(s[0], f[0], s[1], f[1], s[2], f[2]).mean(axis=(1, 3, 5)))


def test_pyramid_factors_rule():
    assert pyramid_factors((437, 512, 512), (1.5, 0.7, 0.7)) == [(1, 1, 1), (1, 2, 2)]
    assert pyramid_factors((600, 1024, 1024), (0.6, 0.7, 0.7)) == [(1, 1, 1), (2, 2, 2), (4, 4, 4)]
    assert pyramid_factors((20, 256, 100), (1.0, 1.0, 1.0)) == [(1, 1, 1)]
    assert pyramid_factors((1, 1000, 1000), (0.1, 1.0, 1.0)) == [(1, 1, 1), (1, 2, 2), (1, 4, 4)]
    assert pyramid_factors((20, 40, 40), (1.0, 1.0, 1.0), target=16) == [(1, 1, 1), (2, 2, 2), (4, 4, 4)]


def test_synthetic_style_store_with_pyramid_and_labels(tmp_path):
    rng = np.random.default_rng(3)
    shape, spacing, origin = (37, 601, 517), (0.6, 0.7, 0.7), (-10.0, 5.0, -7.5)
    hu = rng.integers(-1024, 1500, size=shape).astype(np.int16)
    labels = rng.integers(0, 11, size=shape).astype(np.uint8)
    names = {"outside": 0, "wall": 3, "polyp": 5}
    p = tmp_path / "s.zarr"
    with vol.VolumeWriter(p, shape, spacing=spacing, origin=origin, with_labels=True, label_names=names) as w:
        for z0 in range(0, shape[0], w.chunks[0]):
            z1 = min(shape[0], z0 + w.chunks[0])
            w.write(z0, hu[z0:z1], labels[z0:z1])
    levels = _validate(p, labels=True)
    factors = pyramid_factors(shape, spacing)
    assert factors == [(1, 1, 1), (2, 2, 2), (4, 4, 4)] and len(levels) == 3
    g = zarr.open_group(str(p), mode="r")
    for i, f in enumerate(factors):
        # level data: cell means of the level before, over the whole volume though written slab
        # by slab (so within 1 HU of the level-0 cell mean), labels subsampled
        if i:
            step = tuple(a // b for a, b in zip(f, factors[i - 1], strict=True))
            np.testing.assert_array_equal(g[str(i)][...], _reference_mean(g[str(i - 1)][...], step))
            assert np.abs(g[str(i)][...] - _reference_mean(hu, f)).max() <= 1
        else:
            np.testing.assert_array_equal(g["0"][...], hu)
        np.testing.assert_array_equal(g[f"labels/structures/{i}"][...], labels[:: f[0], :: f[1], :: f[2]])
        # metadata: level voxel j sits at the centre of the cell it averages
        scale, shift = levels[i]
        np.testing.assert_allclose(scale, np.multiply(spacing, f))
        centre = np.asarray(origin) + (np.asarray(f) - 1) / 2 * np.asarray(spacing)
        np.testing.assert_allclose(shift, centre)
    props = g["labels/structures"].attrs["ome"]["image-label"]["properties"]
    assert props == [
        {"label-value": 0, "name": "outside"},
        {"label-value": 3, "name": "wall"},
        {"label-value": 5, "name": "polyp"},
    ]
    # readers keep using level 0, the labels from their new place
    v = open_volume(p)
    assert v.shape == shape
    np.testing.assert_array_equal(read_region(p, [3, 100, 50], [9, 130, 70]), hu[3:9, 100:130, 50:70])
    np.testing.assert_array_equal(open_labels(p).values, labels)
    np.testing.assert_array_equal(read_region(p, labels=True), labels)


def test_store_from_the_synthetic_generator(tmp_path, monkeypatch):
    from ctc_cad.tasks import phantom
    from ctc_cad.workflows.synth import synth_dataset

    monkeypatch.setattr(vol, "_PYRAMID_TARGET", 32)  # the test-scale phantom is small
    plan = phantom.cohort_plan(1, seed=2)[0]
    p = synth_dataset(tmp_path, plan, "supine", scale="test")
    levels = _validate(p, labels=True)
    assert len(levels) >= 2
    props = zarr.open_group(str(p), mode="r")["labels/structures"].attrs["ome"]["image-label"]["properties"]
    assert {d["name"]: d["label-value"] for d in props} == phantom.LABELS


def test_dicom_and_nifti_ingested_stores(tmp_path, monkeypatch):
    monkeypatch.setattr(vol, "_PYRAMID_TARGET", 16)
    rng = np.random.default_rng(5)
    hu = rng.integers(-1000, 1000, size=(12, 40, 36)).astype(np.int16)
    write_series(tmp_path / "series", hu, spacing=(0.8, 0.7, 0.7), origin_lps=(1.0, 2.0, 3.0))
    d = ingest(tmp_path / "series", tmp_path / "d.zarr", dataset_id="d")
    levels = _validate(d, labels=False)
    assert len(levels) == 3  # 40 -> 20 -> 10 in y
    np.testing.assert_array_equal(open_volume(d).values, hu)
    aff = np.diag([-0.7, -0.8, 1.5, 1.0])
    nib.save(
        nib.Nifti1Image(rng.integers(-1000, 1000, size=(34, 21, 6)).astype(np.int16), aff),
        tmp_path / "n.nii.gz",
    )
    n = ingest(tmp_path / "n.nii.gz", tmp_path / "n.zarr")
    # stored (z, y, x) = (6, 21, 34) at (1.5, 0.8, 0.7) mm: x 34 -> 17 -> 9, z never halved
    levels = _validate(n, labels=False)
    assert [tuple(np.round(s / levels[0][0]).astype(int)) for s, _ in levels] == [
        (1, 1, 1),
        (1, 2, 2),
        (1, 4, 4),
    ]


def test_old_store_with_a_bare_labels_array_still_reads(tmp_path):
    rng = np.random.default_rng(1)
    hu = rng.integers(-1000, 1000, size=(6, 10, 12)).astype(np.int16)
    labels = rng.integers(0, 11, size=hu.shape).astype(np.uint8)
    p = write_volume(tmp_path / "old.zarr", hu, spacing=(1.0, 1.0, 1.0), labels=labels)
    # rewrite it in the layout of stores written before the labels group (and before integrity
    # records), then of those written with an integrity record but a bare labels array
    g = zarr.open_group(str(p), mode="a")
    del g["labels"]
    g.create_array("labels", shape=hu.shape, dtype="uint8", chunks=hu.shape, fill_value=0)[...] = labels
    ctc = dict(g.attrs["ctc_cad"])
    ctc.pop("integrity", None)
    g.attrs["ctc_cad"] = ctc
    for integrity in (False, True):
        if integrity:
            ctc["integrity"] = vol._integrity_record(p, ctc, ["0", "labels"])
            g.attrs["ctc_cad"] = ctc
            assert vol.verify_store(p)["verified"]
        np.testing.assert_array_equal(open_labels(p).values, labels)
        np.testing.assert_array_equal(
            read_region(p, [1, 2, 3], [4, 5, 6], labels=True), labels[1:4, 2:5, 3:6]
        )
        np.testing.assert_array_equal(open_volume(p).values, hu)
    with pytest.raises(Exception, match="group at labels"):
        Image.from_zarr(zarr.open_group(str(p), mode="r"))  # why the new layout exists


def test_napari_ome_zarr_reads_the_pyramid_and_labels(tmp_path):
    """napari's OME-Zarr plugin (where installed; not a test dependency) opens a store as a
    multiscale image with every level and the labels group as a labels layer."""
    reader_mod = pytest.importorskip("napari_ome_zarr")
    rng = np.random.default_rng(0)
    hu = rng.integers(-1000, 1000, size=(20, 600, 520)).astype(np.int16)
    labels = rng.integers(0, 11, size=hu.shape).astype(np.uint8)
    p = write_volume(tmp_path / "n.zarr", hu, spacing=(0.6, 0.7, 0.7), origin=(-10, 5, -7.5), labels=labels)
    layers = reader_mod.napari_get_reader(str(p))(str(p))
    kinds = {kind: (data, meta) for data, meta, kind in layers}
    assert set(kinds) == {"image", "labels"}
    shapes = [tuple(d.shape) for d in kinds["image"][0]]
    assert shapes == [(20, 600, 520), (10, 300, 260), (5, 150, 130)]
    assert [tuple(d.shape) for d in kinds["labels"][0]] == shapes
    assert kinds["image"][1]["scale"] == pytest.approx([0.6, 0.7, 0.7])
    np.testing.assert_array_equal(np.asarray(kinds["labels"][0][0]), labels)
