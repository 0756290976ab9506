"""Synthetic CTC cohort: plan, determinism, slab exactness, anatomy and lesions seen in the image."""

import json
from collections import Counter

import numpy as np
import pytest
from scipy import ndimage

from ctc_cad.tasks import phantom as ph
from ctc_cad.tasks.evaluation import size_class

SEED = 7
N_PAT = 3


@pytest.fixture(scope="module")
def cohort():
    plan = ph.cohort_plan(N_PAT, seed=SEED)
    out = {}
    for entry in plan:
        pat = ph.patient_spec(entry, scale="test")
        for pos in ("supine", "prone"):
            spec = ph.dataset_spec(pat, pos)
            clean, labels = ph.render(spec, noise=False)
            noisy, _ = ph.render(spec)
            out[spec["dataset_id"]] = {
                "spec": spec,
                "gt": ph.ground_truth(spec),
                "clean": clean,
                "hu": noisy,
                "labels": labels,
            }
    return out


def _index(spec, mm):
    return np.rint((np.asarray(mm) - spec["origin"]) / spec["spacing"]).astype(int)


def _sample(vol, spec, mm):
    """Trilinear sample of a volume at a point in mm."""
    idx = (np.asarray(mm) - spec["origin"]) / spec["spacing"]
    return float(ndimage.map_coordinates(vol.astype(np.float64), idx[:, None], order=1)[0])


# ---- plan ------------------------------------------------------------------------------------


def test_default_plan_has_the_papers_53_polyps():
    plan = ph.cohort_plan(29, seed=0)
    polyps = [p for e in plan for p in e["polyps"]]
    assert Counter(p["size_class"] for p in polyps) == {"small": 5, "medium": 12, "large": 15, "mass": 21}
    # the diameters fall in their class by the evaluation's own edges
    assert all(size_class(p["diameter_mm"]) == p["size_class"] for p in polyps)
    shapes = Counter(p["shape"] for p in polyps)
    assert shapes["flat"] == 3 and 22 <= shapes["pedunculated"] <= 24 and shapes["sessile"] >= 26
    masses = [p for p in polyps if p["size_class"] == "mass"]
    assert sum(p["shape"] == "sessile" for p in masses) >= 0.8 * len(masses)
    assert sum(len(e["polyps"]) == 0 for e in plan) >= 1
    ids = [p["polyp_id"] for p in polyps]
    assert len(set(ids)) == 53 and all(
        i.startswith(e["patient_id"] + "-") for e in plan for i in (p["polyp_id"] for p in e["polyps"])
    )


@pytest.mark.parametrize("n, expect", [(4, None), (58, {"small": 10, "medium": 24, "large": 30, "mass": 42})])
def test_plan_scales_with_cohort_size(n, expect):
    counts = Counter(p["size_class"] for e in ph.cohort_plan(n, seed=1) for p in e["polyps"])
    if expect is None:
        assert all(counts[c] >= 1 for c in ("small", "medium", "large", "mass"))
    else:
        assert counts == expect


def test_bad_input_raises():
    with pytest.raises(ValueError, match="n_patients"):
        ph.cohort_plan(0)
    entry = ph.cohort_plan(2, seed=0)[0]
    with pytest.raises(ValueError, match="scale"):
        ph.patient_spec(entry, scale="huge")
    pat = ph.patient_spec(entry, scale="test")
    with pytest.raises(ValueError, match="position"):
        ph.dataset_spec(pat, "decubitus")
    spec = ph.dataset_spec(pat, "supine")
    with pytest.raises(ValueError, match="z0"):
        ph.render_block(spec, 5, 5)
    with pytest.raises(ValueError, match="z0"):
        ph.render_block(spec, 0, spec["shape"][0] + 1)


# ---- determinism and slab exactness ----------------------------------------------------------


def test_same_seed_same_dataset_rendered_alone(cohort):
    # rebuilt from scratch for one patient only: per-dataset seeds do not depend on the others
    entry = ph.cohort_plan(N_PAT, seed=SEED)[1]
    spec = ph.dataset_spec(ph.patient_spec(entry, scale="test"), "prone")
    ref = cohort[spec["dataset_id"]]
    hu, labels = ph.render(spec)
    assert np.array_equal(hu, ref["hu"]) and np.array_equal(labels, ref["labels"])
    assert json.dumps(ph.ground_truth(spec), sort_keys=True) == json.dumps(ref["gt"], sort_keys=True)
    other = ph.dataset_spec(ph.patient_spec(ph.cohort_plan(N_PAT, seed=SEED + 1)[1], scale="test"), "prone")
    assert other["shape"] != spec["shape"] or not np.array_equal(ph.render(other)[0], hu)


def test_slabs_equal_whole_volume(cohort):
    ref = cohort["P001_prone"]
    spec = ref["spec"]
    nz = spec["shape"][0]
    cuts = [0, 1, 8, 31, nz - 2, nz]
    parts = [ph.render_block(spec, a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    assert np.array_equal(np.concatenate([p[0] for p in parts]), ref["hu"])
    assert np.array_equal(np.concatenate([p[1] for p in parts]), ref["labels"])
    slabs = list(ph.render_slabs(spec, slab=13))
    assert [z0 for z0, _, _ in slabs] == list(range(0, nz, 13))
    assert np.array_equal(np.concatenate([h for _, h, _ in slabs]), ref["hu"])
    assert np.array_equal(np.concatenate([lab for _, _, lab in slabs]), ref["labels"])


# ---- acquisition -----------------------------------------------------------------------------


def test_spacing_psf_and_noise_vary_within_ranges(cohort):
    acq = [d["gt"]["acquisition"] for d in cohort.values()]
    dz = np.array([a["spacing"][0] for a in acq])
    dyx = np.array([a["spacing"][1] for a in acq])
    psf = np.array([a["psf_mm"] for a in acq])
    air = np.array([a["noise_hu"]["air"] for a in acq])
    tissue = np.array([a["noise_hu"]["tissue"] for a in acq])
    assert ((dz >= 1.0) & (dz <= 1.5)).all() and ((dyx >= 1.0) & (dyx <= 1.35)).all()
    assert ((psf >= 0.6) & (psf <= 1.0)).all()
    assert ((air >= 15) & (air <= 40)).all() and (tissue > air).all() and (tissue <= 60).all()
    for v in (dz, dyx, psf, air, tissue):
        assert np.ptp(v) > 0  # varies per dataset
    for d in cohort.values():
        nz, ny, nx = d["spec"]["shape"]
        assert 64 <= nz <= 96 and 96 <= ny == nx <= 128
        assert d["hu"].dtype == np.int16 and d["labels"].dtype == np.uint8


def test_noise_level_matches_the_acquisition(cohort):
    for d in cohort.values():
        noise = d["hu"].astype(np.float64) - d["clean"]
        out = ndimage.binary_erosion(d["labels"] == ph.LABELS["outside"], iterations=3)
        soft = ndimage.binary_erosion(d["labels"] == ph.LABELS["body"], iterations=2)
        nh = d["gt"]["acquisition"]["noise_hu"]
        assert abs(noise[out].std() / nh["air"] - 1) < 0.15
        assert abs(noise[soft].std() / nh["tissue"] - 1) < 0.15


# ---- anatomy ---------------------------------------------------------------------------------


def test_lumen_air_is_not_connected_to_outside_air(cohort):
    for d in cohort.values():
        lab = d["labels"]
        air, _ = ndimage.label(d["clean"] < -700)
        outside = set(np.unique(air[lab == ph.LABELS["outside"]])) - {0}
        lumen = set(np.unique(air[lab == ph.LABELS["lumen"]])) - {0}
        assert lumen and not (outside & lumen)
        # and the lumen holds most of the insufflated air (colon tube, not specks)
        assert (lab == ph.LABELS["lumen"]).sum() > 0.03 * lab.size


def test_folds_and_stool_present(cohort):
    n_stool = 0
    for d in cohort.values():
        counts = np.bincount(d["labels"].ravel(), minlength=11)
        assert counts[ph.LABELS["fold"]] > 100 and counts[ph.LABELS["wall"]] > 1000
        assert len(d["gt"]["folds"]) >= 3
        if d["gt"]["stool"]:
            assert counts[ph.LABELS["stool"]] > 0
        n_stool += len(d["gt"]["stool"])
        for f in d["gt"]["folds"]:
            assert 1.0 <= f["thickness_mm"] <= 4 and 0 < f["height_mm"] <= 12 and 120 <= f["arc_deg"] <= 270
    assert n_stool >= len(cohort)
    # a third of the folds are thin (1-2 mm), and those are tilted off the cross-section
    folds = folds_all(cohort)
    thin = [f for f in folds if f["tilt_deg"] > 0]
    assert 0.15 * len(folds) <= len(thin) <= 0.6 * len(folds)
    assert all(1.0 <= f["thickness_mm"] <= 2.0 and 8.0 <= f["tilt_deg"] <= 27.0 for f in thin)


def folds_all(cohort):
    return [f for d in cohort.values() for f in d["gt"]["folds"]]


def test_polyps_are_tissue_protruding_into_air(cohort):
    checked = 0
    for d in cohort.values():
        spec, lab, clean = d["spec"], d["labels"], d["clean"]
        for p in d["gt"]["polyps"]:
            centre, apex, n = (np.array(p[k]) for k in ("centre_mm", "apex_mm", "normal"))
            # label 5 around the centre, its centroid near the stated centre
            r = max(3.0, 0.6 * p["diameter_mm"])
            lo = np.maximum(_index(spec, centre - r), 0)
            hi = _index(spec, centre + r) + 1
            box = lab[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] == ph.LABELS["polyp"]
            assert box.sum() > 0, p["polyp_id"]
            cen = (np.argwhere(box) + lo).mean(axis=0) * spec["spacing"] + spec["origin"]
            assert np.linalg.norm(cen - centre) < 0.3 * p["diameter_mm"] + 1.5, p["polyp_id"]
            if p["submerged"]:
                continue
            # just inside the apex: tissue; a few mm beyond it along the normal: lumen air
            inside = apex - n * min(1.0, 0.4 * p["height_mm"])
            if p["shape"] != "flat":
                assert _sample(clean, spec, inside) > -450, p["polyp_id"]
            outside = [_sample(clean, spec, apex + n * t) for t in (2.5, 3.5, 4.5)]
            assert min(outside) < -800, (p["polyp_id"], outside)
            k = _index(spec, apex + n * 3.5)
            assert lab[tuple(k)] == ph.LABELS["lumen"], p["polyp_id"]
            checked += 1
    assert checked >= 3


def test_supine_and_prone_share_polyps_and_differ_by_a_turn(cohort):
    for pid in {d["spec"]["patient_id"] for d in cohort.values()}:
        sup, pro = cohort[f"{pid}_supine"]["gt"], cohort[f"{pid}_prone"]["gt"]
        assert [p["polyp_id"] for p in sup["polyps"]] == [p["polyp_id"] for p in pro["polyps"]]
        R = np.array(pro["transform"]["R"])
        assert R[1, 1] < -0.95 and R[2, 2] < -0.95  # turned ~180 deg about z
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-3)
        assert pro["transform"]["deform_amplitude_mm"] > 1.0
        for a, b in zip(sup["polyps"], pro["polyps"], strict=True):
            # same lesion, moved: its axis turns with the body (a pedunculated head also swings
            # towards gravity on its stalk, by up to ~31 deg each way)
            cos = np.dot(R @ np.array(a["normal"]), b["normal"])
            assert cos > (0.99 if a["shape"] != "pedunculated" else 0.5), (a["polyp_id"], cos)
            assert a["diameter_mm"] == b["diameter_mm"] and a["shape"] == b["shape"]


def test_fluid_on_the_dependent_side_with_a_flat_level(cohort):
    seen = 0
    for d in cohort.values():
        lab, spec = d["labels"], d["spec"]
        fluid = np.isin(lab, (ph.LABELS["fluid"], ph.LABELS["tagged_fluid"]))
        if not fluid.any():
            assert not d["gt"]["fluid"] or all(
                pl["s_range_mm"][1] - pl["s_range_mm"][0] < 5 for pl in d["gt"]["fluid"]
            )
            continue
        kind = ph.LABELS["tagged_fluid"] if d["gt"]["acquisition"]["tagged"] else ph.LABELS["fluid"]
        assert set(np.unique(lab[fluid])) == {kind}
        dy, oy = spec["spacing"][1], spec["origin"][1]
        air = lab == ph.LABELS["lumen"]
        # gravity is +y: no lumen air directly below fluid
        assert not (fluid[:, :-1, :] & air[:, 1:, :]).any()
        # fluid voxels under air: all at one pool level (flat air-fluid interface)
        top = fluid[:, 1:, :] & air[:, :-1, :]
        ys = oy + dy * (np.nonzero(top)[1] + 1)
        levels = np.array([pl["level_y_mm"] for pl in d["gt"]["fluid"]])
        gap = ys[:, None] - levels[None, :]
        assert (((gap > 0) & (gap <= dy + 1e-6)).any(axis=1)).all()
        # and the fluid HU is what the ground truth says (tagged bright, untagged water-like)
        deep = ndimage.binary_erosion(fluid, iterations=2)
        if deep.sum() > 20:
            assert abs(np.median(d["clean"][deep]) - d["gt"]["fluid"][0]["hu"]) < 40
        seen += 1
    assert seen >= 1


def test_no_polyp_submerged_in_both_positions():
    # the whole default cohort at test scale: every polyp also finds room in a short segment
    plan = ph.cohort_plan(29, seed=0)
    wet_any = 0
    for entry in plan:
        pat = ph.patient_spec(entry, scale="test")
        sup = ph.ground_truth(ph.dataset_spec(pat, "supine"))["polyps"]
        pro = ph.ground_truth(ph.dataset_spec(pat, "prone"))["polyps"]
        for a, b in zip(sup, pro, strict=True):
            assert not (a["submerged"] and b["submerged"]), a["polyp_id"]
            wet_any += a["submerged"] or b["submerged"]
    assert sum(len(e["polyps"]) for e in plan) > 10


def test_ground_truth_is_json_with_the_contract_keys(cohort):
    gt = cohort["P001_supine"]["gt"]
    text = json.dumps(gt)
    assert json.loads(text) == gt
    assert gt["patient_id"] == "P001" and gt["position"] == "supine"
    for p in gt["polyps"]:
        for key in (
            "polyp_id",
            "centre_mm",
            "apex_mm",
            "diameter_mm",
            "size_class",
            "shape",
            "on_fold",
            "patient_id",
            "position",
        ):
            assert key in p
    for key in ("folds", "stool", "fluid", "acquisition"):
        assert key in gt
    assert {"spacing", "psf_mm", "noise_hu"} <= set(gt["acquisition"])


def test_pedunculated_heads_hang_towards_gravity():
    plan = ph.cohort_plan(29, seed=0)
    n = 0
    for entry in plan[:10]:
        pat = ph.patient_spec(entry, scale="test")
        for pos in ("supine", "prone"):
            gt = ph.ground_truth(ph.dataset_spec(pat, pos))
            for p in gt["polyps"]:
                axis = np.array(p["normal"])
                base = np.array(p["base_mm"])
                centre = np.array(p["centre_mm"])
                wall = np.array(p["wall_normal"])
                if p["shape"] != "pedunculated":
                    assert np.allclose(axis, wall, atol=1e-3)
                    continue
                # head centre on the stalk axis (prone: up to the smooth deformation's shear)
                tol = 1e-3 if pos == "supine" else 0.1
                assert np.allclose(_unit(centre - base), axis, atol=tol)
                # the stalk leans towards +y (gravity) unless the wall normal already is vertical
                assert axis[1] >= wall[1] - 1e-3
                if abs(wall[1]) < 0.8:
                    assert axis[1] > wall[1] + 0.05
                assert np.dot(axis, wall) > 0.8
                n += 1
    assert n >= 5


def _unit(v):
    return v / np.linalg.norm(v)


def test_paper_scale_geometry_and_a_slab():
    entry = ph.cohort_plan(29, seed=0)[3]
    pat = ph.patient_spec(entry, scale="paper")
    assert 1100 < pat["length_mm"] < 1900
    r = pat["centreline"]["r"]
    assert r.min() >= 11.5 and r.max() <= 30.0
    spec = ph.dataset_spec(pat, "supine")
    nz, ny, nx = spec["shape"]
    assert ny == nx == 512 and 300 <= nz <= 450
    assert 0.6 <= spec["spacing"][1] <= 0.9 and 1.0 <= spec["spacing"][0] <= 1.5
    gt = ph.ground_truth(spec)
    assert gt["rectal_tube"] is not None and any(o["kind"] == "lung" for o in gt["other_air"])
    # the ileocecal valve: a fatty bump on the wall, labelled like a fold
    icv = next(d for d in gt["distractors"] if d["kind"] == "ileocecal_valve")
    k = _index(spec, icv["centre_mm"])
    hu, lab = ph.render_block(spec, k[0] - 1, k[0] + 2, noise=False)
    assert lab[1, k[1], k[2]] == ph.LABELS["fold"] and -80 < hu[1, k[1], k[2]] < -5
    # a slab through the middle of the colon renders with lumen air and wall in it
    z = int(nz * 0.45)
    hu, lab = ph.render_block(spec, z, z + 2)
    counts = np.bincount(lab.ravel(), minlength=11)
    assert counts[ph.LABELS["lumen"]] > 1000 and counts[ph.LABELS["wall"]] > 100
    assert counts[ph.LABELS["outside"]] > 1000


def test_synth_cohort_writes_stores(tmp_path):
    from ctc_cad.storage.volume import open_labels, open_volume, read_attrs
    from ctc_cad.workflows.synth import synth_cohort

    paths = synth_cohort(tmp_path, patients=1, seed=SEED)
    assert [p.name for p in paths] == ["P001_supine.zarr", "P001_prone.zarr"]
    a = read_attrs(paths[1])
    assert a["dataset_id"] == "P001_prone" and a["patient_id"] == "P001" and a["position"] == "prone"
    spec = ph.dataset_spec(ph.patient_spec(ph.cohort_plan(1, seed=SEED)[0], scale="test"), "prone")
    hu, labels = ph.render(spec)
    assert a["ground_truth"] == json.loads(json.dumps(ph.ground_truth(spec)))
    assert np.array_equal(open_volume(paths[1]).values, hu)
    assert np.array_equal(open_labels(paths[1]).values, labels)
    with pytest.raises(FileExistsError):
        synth_cohort(tmp_path, patients=1, seed=SEED)


# ---- what real CT has besides the colon ------------------------------------------------------


def test_bone_bladder_table_at_real_attenuation(cohort):
    for d in cohort.values():
        lab, clean, gt = d["labels"], d["clean"], d["gt"]
        anat = gt["anatomy"]
        bone = lab == ph.LABELS["bone"]
        assert bone.sum() > 500 and any(s["kind"] == "vertebral_body" for s in anat["solids"])
        core = ndimage.binary_erosion(bone)
        # cancellous 300-700 HU inside a 1000-1500 HU cortex (blurred: the peak is lower)
        assert 250 < np.median(clean[core]) < 900 and clean[bone].max() > 800
        if anat["bladder"] is not None and anat["bladder"]["contrast"]:
            inner = ndimage.binary_erosion(lab == ph.LABELS["bladder"], iterations=2)
            # (metal streaks cross it in prosthesis patients)
            assert abs(np.median(clean[inner]) - anat["bladder"]["hu"]) < 0.1 * anat["bladder"]["hu"] + 20
        # the table under the body in the scanner frame (+y), in both positions
        table = lab == ph.LABELS["table"]
        assert table.any()
        body_y = np.flatnonzero(np.isin(lab, (1, 2)).any(axis=(0, 2))).max()
        assert np.argwhere(table)[:, 1].mean() > body_y and not (table & np.isin(lab, (1, 2))).any()


def test_anatomy_is_the_same_supine_and_prone(cohort):
    for pid in {d["gt"]["patient_id"] for d in cohort.values()}:
        sup, pro = cohort[f"{pid}_supine"], cohort[f"{pid}_prone"]
        a, b = sup["gt"]["anatomy"], pro["gt"]["anatomy"]
        assert [s["kind"] for s in a["solids"]] == [s["kind"] for s in b["solids"]]
        # the same bones, turned with the body: the vertebral body is posterior (+y, towards
        # the table) supine and anterior (-y) prone
        va = next(s for s in a["solids"] if s["kind"] == "vertebral_body")
        vb = next(s for s in b["solids"] if s["kind"] == "vertebral_body")
        assert va["centre_mm"][1] > 15.0 and vb["centre_mm"][1] < -15.0
        n_a, n_b = ((d["labels"] == ph.LABELS["bone"]).sum() for d in (sup, pro))
        assert 0.6 < n_a / n_b < 1.6  # different fields of view along z, the same skeleton


def test_prosthesis_metal_streaks_and_padding():
    pats = (ph.patient_spec(e, scale="test") for s in range(20) for e in ph.cohort_plan(3, seed=s))
    pat = next(p for p in pats if p["extras"]["prosthesis"] is not None)
    spec = ph.dataset_spec(pat, "supine")
    hu, lab = ph.render(spec)
    clean, _ = ph.render(spec, noise=False)
    metal = lab == ph.LABELS["metal"]
    core = ndimage.binary_erosion(metal)  # the rim is blurred into its surroundings
    assert metal.sum() > 100 and core.sum() > 30 and (hu[core] >= 3000).mean() > 0.8
    gt = ph.ground_truth(spec)
    assert gt["anatomy"]["prosthesis"]["label"] == ph.LABELS["metal"] and gt["anatomy"]["streaks"]
    # streaks: soft tissue in the metal's slices varies far more than in slices away from it
    zs = np.flatnonzero(metal.any(axis=(1, 2)))
    soft = ndimage.binary_erosion(lab == ph.LABELS["body"], iterations=2)
    near, far = np.zeros_like(soft), np.zeros_like(soft)
    near[zs] = soft[zs]
    far[zs.max() + 15 :] = soft[zs.max() + 15 :]
    assert clean[near].std() > 2 * clean[far].std()
    # padding: exactly the pad value wherever the field of view is padded
    for s in range(6):
        for e in ph.cohort_plan(2, seed=s):
            sp = ph.dataset_spec(ph.patient_spec(e, scale="test"), "prone")
            if sp["extras"]["fov"] is not None:
                h, lb = ph.render_block(sp, 0, 3)
                pad = lb == ph.LABELS["fov_padding"]
                assert pad.any() and np.all(h[pad] == sp["extras"]["fov"]["pad_hu"])
                assert sp["extras"]["fov"]["pad_hu"] in (-3024.0, -2000.0)
                return
    raise AssertionError("no padded dataset found")


@pytest.mark.parametrize("slice_mm", [1.0, 1.25])
def test_fixed_slice_spacing_changes_only_the_sampling(slice_mm):
    """--slice-mm: a clinical reconstruction interval; the anatomy and its truth are the seed's."""
    entry = ph.cohort_plan(2, seed=11)[1]
    base = ph.dataset_spec(ph.patient_spec(entry, scale="paper"), "prone")
    spec = ph.dataset_spec(ph.patient_spec(entry, scale="paper", slice_mm=slice_mm), "prone")
    assert spec["spacing"][0] == slice_mm and spec["spacing"][1:] == base["spacing"][1:]
    assert spec["origin"] == base["origin"]  # same (fractional) table position
    # the same z coverage (to a slice), so thinner slices mean more of them
    cover, cover0 = spec["shape"][0] * slice_mm, base["shape"][0] * base["spacing"][0]
    assert spec["shape"][0] > 300 and cover >= min(cover0, 440.0) - slice_mm
    truth, truth0 = ph.ground_truth(spec), ph.ground_truth(base)
    assert [p["centre_mm"] for p in truth["polyps"]] == [p["centre_mm"] for p in truth0["polyps"]]


def test_slice_spacing_out_of_range_is_refused():
    entry = ph.cohort_plan(1, seed=0)[0]
    with pytest.raises(ValueError, match="slice_mm"):
        ph.patient_spec(entry, scale="test", slice_mm=5.0)


# ---- package layout and parameter tables -----------------------------------------------------


def test_public_names_and_parameter_tables():
    from ctc_cad.tasks.phantom import params

    for name in ph.__all__:
        assert getattr(ph, name) is not None, name
    assert ph.LABELS is params.LABELS and ph.SIZE_CLASSES is params.SIZE_CLASSES

    def plain(v, where):
        # a NumPy scalar in a table would promote the float32 image arithmetic to float64
        if isinstance(v, dict):
            for k, x in v.items():
                plain(x, f"{where}[{k!r}]")
        elif isinstance(v, (tuple, list)):
            for x in v:
                plain(x, where)
        else:
            assert type(v) in (int, float, str, bool), (where, type(v))

    tables = {k: v for k, v in vars(params).items() if k.isupper()}
    assert len(tables) > 40
    for k, v in tables.items():
        plain(v, k)
    # every (lo, hi) range of a table is ordered
    for k, v in tables.items():
        for rng in v.values() if isinstance(v, dict) else [v]:
            if isinstance(rng, tuple) and len(rng) == 2 and all(isinstance(x, float) for x in rng):
                assert rng[0] <= rng[1], (k, rng)
