"""Anatomy-aware lumen: only colonic tagged content is cleansed; bone, metal, contrast-filled
organs never become lumen; every gas component is reported; no colonic gas is a clear error."""

import json

import numpy as np
import pytest
from scipy import ndimage

from ctc_cad.tasks import phantom as ph
from ctc_cad.tasks import surface as S
from ctc_cad.tasks.lumen import (
    NoColonicGasError,
    colonic_lumen,
    lumen_segmentation,
    mask_to_runs,
    runs_to_mask,
    tagged_mask,
)
from ctc_cad.tasks.pipeline import prepare_surface

SP = np.array([1.25, 0.8, 0.8])
AIR, TISSUE = -1000.0, 40.0


def _grid(shape, sp=SP):
    z, y, x = np.indices(shape, dtype=np.float64)
    return z * sp[0], y * sp[1], x * sp[2]


def _torso(*, colon=True, noise=15.0, seed=0):
    """Body in outside air with: an air tube along z with tagged fluid (600 HU) below a flat
    level; a metal cylinder (3071 HU) touching nothing, with a dark streak pocket beside it; a
    bone ring (1200 HU cortex, 450 HU marrow); a contrast-filled bladder (700 HU); lungs."""
    shape = (40, 110, 130)
    z, y, x = _grid(shape)
    cy, cx = 44.0, 52.0
    hu = np.full(shape, AIR)
    body = ((y - cy) / 40.0) ** 2 + ((x - cx) / 48.0) ** 2 < 1
    hu[body] = TISSUE
    parts = {"body": body}
    rho = np.hypot(y - (cy - 8.0), x - (cx - 18.0))
    tube = (rho < 9.0) if colon else np.zeros(shape, bool)
    level = cy - 6.0  # gravity +y: fluid at y > level
    parts["fluid"] = tube & (y > level)
    parts["gas"] = tube & ~parts["fluid"]
    hu[parts["gas"]] = AIR
    hu[parts["fluid"]] = 600.0
    parts["metal"] = (np.hypot(y - (cy + 14.0), x - (cx + 26.0)) < 4.0) & (z > 8) & (z < 40)
    hu[parts["metal"]] = 3071.0
    # photon starvation beside the metal: a dark pocket that reads as gas
    parts["streak"] = (np.hypot(y - (cy + 14.0), x - (cx + 33.5)) < 2.2) & (z > 15) & (z < 35)
    hu[parts["streak"]] = AIR
    r_bone = np.hypot(y - (cy + 22.0), x - cx)
    parts["bone"] = r_bone < 8.0
    hu[parts["bone"]] = 450.0
    hu[(r_bone >= 6.5) & (r_bone < 8.0)] = 1200.0
    parts["bladder"] = ((z - 25.0) / 12.0) ** 2 + ((y - (cy - 20.0)) / 9.0) ** 2 + (
        (x - (cx + 22.0)) / 11.0
    ) ** 2 < 1
    hu[parts["bladder"]] = 700.0
    parts["lung"] = ((z - 22.0) / 16.0) ** 2 + ((y - (cy + 5.0)) / 10.0) ** 2 + (
        (x - (cx - 36.0)) / 7.0
    ) ** 2 < 1
    hu[parts["lung"]] = -850.0
    hu = ndimage.gaussian_filter(hu, 0.7 / SP, mode="nearest")
    hu += np.random.default_rng(seed).normal(0.0, noise, shape)
    return hu.astype(np.float32), parts


@pytest.fixture(scope="module")
def torso():
    hu, parts = _torso()
    return hu, parts, colonic_lumen(hu, spacing=SP)


def test_tagged_fluid_under_gas_is_cleansed_metal_bone_bladder_are_not(torso):
    hu, parts, out = torso
    clean, lumen, colonic = out["clean"], out["lumen"], out["colonic_tagged"]
    core = {k: ndimage.binary_erosion(v, iterations=2) for k, v in parts.items()}
    # the fluid under the level is colonic content: cleansed to air and part of the lumen
    assert colonic[core["fluid"]].all()
    assert (clean[core["fluid"]] < -700).all() and lumen[core["fluid"]].all()
    assert lumen[core["gas"]].all()
    # metal, bone and the bladder: not content, not a voxel changed, never lumen
    for name in ("metal", "bone", "bladder"):
        near = ndimage.binary_dilation(parts[name], iterations=2)
        assert not colonic[near].any(), name
        assert np.array_equal(clean[near], hu[near]), name
        assert not lumen[near].any(), name
    assert not lumen[parts["lung"]].any() and not lumen[parts["streak"]].any()
    assert not lumen[~ndimage.binary_dilation(parts["gas"] | parts["fluid"], iterations=2)].any()


def test_the_test_would_catch_cleansing_of_all_tagged_voxels(torso):
    # the rule it replaces (every thick tagged structure is cleansed) turns the bladder into air
    hu, parts, _ = torso
    everything = tagged_mask(hu) & (hu <= 2000)
    clean = S.cleanse_tagged(hu, spacing=SP, colonic=everything)
    assert (clean[ndimage.binary_erosion(parts["bladder"], iterations=2)] < -700).all()


def test_every_gas_component_is_reported_with_its_reason(torso):
    hu, parts, out = torso
    rep = out["report"]
    json.dumps(rep)  # JSON-serialisable as it is
    assert len(rep["kept"]) == 1
    kept = rep["kept"][0]
    vox = float(np.prod(SP)) / 1000.0
    # thresholds at -700 and 200 HU leave out the partial-volume layers (the tube is r = 9 mm)
    assert 0.75 < kept["gas_ml"] / (parts["gas"].sum() * vox) <= 1.0
    assert 0.6 < kept["content_ml"] / (parts["fluid"].sum() * vox) <= 1.0
    assert kept["volume_ml"] == pytest.approx(kept["gas_ml"] + kept["content_ml"], abs=2e-3)
    assert np.allclose(kept["centroid_mm"][1:], [44.0 - 8.0 - 3.0, 52.0 - 18.0], atol=3.0)
    reasons = {d["reason"] for d in rep["dropped"]}
    assert {"lungs", "outside air", "bone/metal"} <= reasons
    lung = next(d for d in rep["dropped"] if d["reason"] == "lungs")
    inner = ndimage.binary_erosion(parts["lung"]).sum() * vox
    assert inner <= lung["volume_ml"] <= parts["lung"].sum() * vox
    assert rep["summary"].startswith("lumen: 1 piece, ")
    assert "lungs" in rep["summary"] and "outside air" in rep["summary"] and "(bone/metal)" in rep["summary"]


def test_lung_like_thin_channel_is_not_called_lungs():
    # a 2 mm channel of air (a rectal tube) has lung-like median HU from partial volume
    shape = (30, 60, 60)
    z, y, x = _grid(shape)
    hu = np.full(shape, TISSUE)
    hu[np.hypot(y - 20, x - 20) < 9] = AIR  # colon
    channel = (np.hypot(y - 35, x - 35) < 1.2) & (z > 3) & (z < 27)
    hu[channel] = AIR
    hu = ndimage.gaussian_filter(hu, 0.7 / SP, mode="nearest").astype(np.float32)
    rep = lumen_segmentation(hu, spacing=SP, min_volume_mm3=10.0)["report"]
    assert [d["reason"] for d in rep["dropped"]] == ["small"] and rep["dropped"][0]["count"] == 1


def test_without_size_rules_bright_structures_still_never_become_lumen(torso):
    hu, parts, _ = torso
    out = colonic_lumen(hu, spacing=SP, min_fraction=0.0, min_volume_mm3=0.0, lung_hu=None)
    for name in ("metal", "bone", "bladder"):
        assert not out["lumen"][parts[name]].any(), name
    assert out["lumen"][ndimage.binary_erosion(parts["lung"], iterations=2)].all()  # lung rule off


def test_gas_free_volume_fails_clearly():
    hu, _ = _torso(colon=False)
    hu[hu < -700] = np.where(hu[hu < -700] > -900, 40.0, hu[hu < -700])  # no lungs either
    with pytest.raises(NoColonicGasError, match="no colonic gas found"):
        prepare_surface(hu, spacing=SP)
    with pytest.raises(ValueError, match="no colonic gas found"):
        colonic_lumen(hu, spacing=SP)


def test_runs_round_trip_and_regions():
    rng = np.random.default_rng(1)
    m = ndimage.binary_dilation(rng.random((9, 13, 17)) > 0.93)
    runs = mask_to_runs(m)
    assert runs.dtype == np.int32 and runs.shape[1] == 4
    assert np.array_equal(runs_to_mask(runs, (0, 0, 0), m.shape), m)
    for lo, hi in [((2, 3, 4), (7, 11, 9)), ((0, 0, 16), (9, 13, 17)), ((4, 4, 4), (4, 9, 9))]:
        assert np.array_equal(runs_to_mask(runs, lo, hi), m[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]])
    with pytest.raises(ValueError, match="bool"):
        mask_to_runs(m.astype(np.uint8))


def test_stomach_near_the_lungs_is_dropped():
    shape = (60, 60, 60)
    z, y, x = _grid(shape, np.array([1.0, 1.0, 1.0]))
    hu = np.full(shape, TISSUE)
    colon = np.hypot(y - 20, x - 20) < 8  # along z, through the whole crop
    hu[colon] = AIR
    lung = (z > 48) & (np.hypot(y - 40, x - 40) < 10)
    hu[lung] = -850.0
    stomach = ((z - 36) ** 2 + (y - 42) ** 2 + (x - 42) ** 2) < 8**2  # 2.1 ml, 18 % of the colon
    hu[stomach] = AIR
    seg = lumen_segmentation(hu, spacing=(1.0, 1.0, 1.0))
    assert seg["gas"][colon].all() and not seg["gas"][stomach].any()
    assert "stomach" in {d["reason"] for d in seg["report"]["dropped"]}
    seg = lumen_segmentation(hu, spacing=(1.0, 1.0, 1.0), stomach_mm=None)
    assert seg["gas"][stomach].all()


# ---- on the phantom: bone, metal, bladder contrast, table, field of view ----------------------


@pytest.fixture(scope="module")
def phantom_prosthesis():
    """Test-scale patient with a metal hip prosthesis and a contrast-filled bladder."""
    pats = (ph.patient_spec(e, scale="test") for s in range(20) for e in ph.cohort_plan(3, seed=s))
    pat = next(
        p
        for p in pats
        if p["extras"]["prosthesis"] is not None and (p["extras"]["bladder"] or {}).get("contrast")
    )
    out = {}
    for pos in ("supine", "prone"):
        spec = ph.dataset_spec(pat, pos)
        hu, lab = ph.render(spec)
        out[pos] = (spec, hu, lab)
    return out


_WRONG = (11, 12, 13, 14, 16, 17, 18)  # bone, metal, bladder, table, stomach, small bowel, plaque


def test_no_wall_vertex_on_bone_metal_or_contrast_organs(phantom_prosthesis):
    for spec, hu, lab in phantom_prosthesis.values():
        surf = prepare_surface(hu, spacing=spec["spacing"], origin=spec["origin"])
        idx = np.rint((surf["verts"] - spec["origin"]) / spec["spacing"]).astype(int)
        vl = lab[tuple(idx.T)]
        assert len(vl) > 5000
        assert not np.isin(vl, _WRONG).any(), np.bincount(vl[np.isin(vl, _WRONG)])
        # and within a voxel of them neither (vertices sit between voxel centres)
        near = ndimage.binary_dilation(np.isin(lab, (11, 12, 13, 18)))
        assert not near[tuple(idx.T)].any()
        assert surf["lumen_report"]["kept"] and json.dumps(surf["lumen_report"])


def test_bladder_contrast_and_prosthesis_never_become_lumen(phantom_prosthesis):
    for spec, hu, lab in phantom_prosthesis.values():
        out = colonic_lumen(hu, spacing=spec["spacing"], min_fraction=0.0, min_volume_mm3=0.0)
        assert (lab == ph.LABELS["metal"]).sum() > 200 and (lab == ph.LABELS["bladder"]).sum() > 200
        assert hu[lab == ph.LABELS["metal"]].max() >= 3000
        for name in ("metal", "bladder", "bone"):
            m = lab == ph.LABELS[name]
            assert not out["lumen"][m].any(), name
            assert not out["colonic_tagged"][m].any(), name
        # the tagged fluid is cleansed where it lies under gas
        if spec["tagged"] and (lab == ph.LABELS["tagged_fluid"]).sum() > 100:
            core = ndimage.binary_erosion(lab == ph.LABELS["tagged_fluid"], iterations=2)
            assert out["lumen"][core].mean() > 0.95


def test_gas_free_pelvic_crop_with_bone_fails_clearly(phantom_prosthesis):
    spec, hu, lab = phantom_prosthesis["supine"]
    colon = np.isin(lab, (ph.LABELS["lumen"], ph.LABELS["fluid"], ph.LABELS["tagged_fluid"]))
    z_colon = np.flatnonzero(colon.any(axis=(1, 2))).min()
    crop = slice(0, z_colon - 2)
    assert np.isin(lab[crop], (11, 12, 13)).sum() > 500  # femoral heads, prosthesis, bladder
    with pytest.raises(NoColonicGasError, match="no colonic gas found"):
        prepare_surface(hu[crop], spacing=spec["spacing"], origin=spec["origin"])


def test_padding_and_table_are_outside_air():
    # a dataset whose field of view truncates the body, padded at -3024 or -2000 HU
    for seed in range(6):
        for entry in ph.cohort_plan(3, seed=seed):
            pat = ph.patient_spec(entry, scale="test")
            spec = ph.dataset_spec(pat, "supine")
            fov = spec["extras"]["fov"]
            if fov is not None and fov["radius_mm"] < pat["body"]["ax"]:
                break
        else:
            continue
        break
    hu, lab = ph.render(spec)
    pad = lab == ph.LABELS["fov_padding"]
    assert pad.any() and np.all(hu[pad] == fov["pad_hu"])
    # the body reaches the edge of the field of view (truncated)
    body = np.isin(lab, (1, 2))
    assert (ndimage.binary_dilation(pad) & body).any()
    assert (lab == ph.LABELS["table"]).any()
    seg = lumen_segmentation(hu, spacing=spec["spacing"])
    assert not seg["gas"][pad | (lab == ph.LABELS["table"])].any()
    assert seg["gas"][lab == ph.LABELS["lumen"]].mean() > 0.9
