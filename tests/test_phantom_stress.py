"""The stress variant of the phantom: the stool's cues are really weakened, nothing else changes."""

import numpy as np
import pytest
from scipy import ndimage, stats

from ctc_cad.tasks import phantom as ph
from ctc_cad.tasks.phantom.params import POLYP

SEED = 5
STOOL = ph.LABELS["stool"]


@pytest.fixture(scope="module")
def pairs():
    """(default, stress) dataset specs of 24 test-scale patients, both positions."""
    out = []
    for entry in ph.cohort_plan(24, seed=SEED):
        pat = ph.patient_spec(entry, scale="test")
        for pos in ("supine", "prone"):
            out.append((ph.dataset_spec(pat, pos), ph.dataset_spec(pat, pos, stress=True)))
    return out


@pytest.fixture(scope="module")
def rendered(pairs):
    """Noise-free renders of six (default, stress) pairs with stool in both positions."""
    picked = [(d, s) for d, s in pairs if len(d["stool"]) >= 2][:6]
    return [(d, s, ph.render(d, noise=False), ph.render(s, noise=False)) for d, s in picked]


def test_recorded_as_the_stress_variant(pairs):
    d, s = pairs[0]
    assert s["variant"] == "stress" and ph.ground_truth(s)["variant"] == "stress"
    # the default cohort carries no variant key at all (its stores and truth are unchanged)
    assert "variant" not in d and "variant" not in ph.ground_truth(d)
    with pytest.raises(ValueError, match="stress"):
        ph.dataset_spec(d["patient"], "supine", stress="yes")


def test_everything_but_the_stool_cues_is_the_default(pairs):
    for d, s in pairs:
        for key in ("shape", "spacing", "origin", "transform", "pools", "polyp_pose", "tagged", "extras"):
            assert s[key] == d[key], key
        assert [(a["centre"], a["diameter_mm"], a["lobes"]) for a in s["stool"]] == [
            (a["centre"], a["diameter_mm"], a["lobes"]) for a in d["stool"]
        ]
        gd, gs = ph.ground_truth(d), ph.ground_truth(s)
        assert gs["polyps"] == gd["polyps"] and gs["fluid"] == gd["fluid"] and gs["folds"] == gd["folds"]


def test_no_air_pockets_and_less_tagging(pairs):
    stool_d = [a for d, _ in pairs for a in d["stool"]]
    stool_s = [a for _, s in pairs for a in s["stool"]]
    assert len(stool_s) > 40 and all(a["pockets"] == [] for a in stool_s)
    assert all(a["pockets"] for a in stool_d)  # every default stool ball has 1-3
    # tagging is only ever removed, and most of it is
    assert all(not b["tagged"] or a["tagged"] for a, b in zip(stool_d, stool_s, strict=True))
    n_d, n_s = sum(a["tagged"] for a in stool_d), sum(a["tagged"] for a in stool_s)
    assert n_d >= 10 and n_s < 0.5 * n_d


def test_untagged_stool_attenuation_is_the_polyps(pairs):
    hu_s = np.array([a["hu"] for _, s in pairs for a in s["stool"] if not a["tagged"]])
    hu_d = np.array([a["hu"] for d, _ in pairs for a in d["stool"] if not a["tagged"]])
    hu_p = np.array([p["hu"] for d, _ in pairs if d["position"] == "supine" for p in d["patient"]["polyps"]])
    _, _, lo, hi = POLYP["hu"]
    assert len(hu_s) > 30 and len(hu_p) > 15
    assert lo <= hu_s.min() and hu_s.max() <= hi
    # the same distribution as the polyps' (not rejected), unlike the default stool's (rejected)
    assert stats.ks_2samp(hu_s, hu_p).pvalue > 0.05
    assert stats.ks_2samp(hu_d, hu_p).pvalue < 1e-3


def _cores(lab):
    """Stool voxels at least 2 voxels inside the stool (clear of the PSF blur from the lumen)."""
    return ndimage.binary_erosion(lab == STOOL, iterations=2)


def test_no_air_inside_stool_in_the_image(rendered):
    air_d = air_s = n = 0
    for _, _, (hu_d, lab_d), (hu_s, lab_s) in rendered:
        assert np.array_equal(lab_d, lab_s)  # the same labels: only the attenuation changed
        core = _cores(lab_s)
        n += core.sum()
        air_s += (hu_s[core] < -500).sum()
        air_d += (hu_d[core] < -500).sum()
    assert n > 200
    assert air_s == 0  # no gas inside any stress stool
    assert air_d > 0  # while the default's pockets show as gas


def test_stool_in_the_image_overlaps_polyp_attenuation(rendered):
    stool_hu, polyp_hu = [], []
    for *_, (hu, lab) in rendered:
        core = _cores(lab)
        lab_cc, n = ndimage.label(core)
        for k in range(1, n + 1):
            stool_hu.append(float(np.median(hu[lab_cc == k])))
        polyp = ndimage.binary_erosion(lab == ph.LABELS["polyp"], iterations=1)
        if polyp.any():
            polyp_hu.append(hu[polyp])
    polyp_hu = np.concatenate(polyp_hu)
    p5, p95 = np.percentile(polyp_hu, [5, 95])
    untagged = [h for h in stool_hu if h < 300]  # tagged stool (400-900 HU) aside
    assert len(untagged) >= 4
    # most untagged stool reads inside the polyps' own HU range in the image
    assert np.mean([(p5 <= h <= p95) for h in untagged]) >= 0.75


def _near_stool(spec, margin_mm):
    """Voxels within a stool ball's bound (lobes: 1.4 radii, as rendered) plus ``margin_mm``."""
    axes = [
        o + sp * np.arange(n) for o, sp, n in zip(spec["origin"], spec["spacing"], spec["shape"], strict=True)
    ]
    z, y, x = np.meshgrid(*axes, indexing="ij", sparse=True)
    near = np.zeros(spec["shape"], dtype=bool)
    for st in spec["stool"]:
        c = ph.to_dataset_frame(spec, st["centre"])[0]
        near |= (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= (
            1.4 * st["radius_mm"] + margin_mm
        ) ** 2
    return near


def test_outside_the_stool_the_image_is_the_defaults(rendered):
    for d, _, (hu_d, lab_d), (hu_s, _) in rendered:
        # beyond the PSF's reach (4 sigma and a voxel) of every stool ball (including the part
        # sunk into the wall, which has no stool label), the noise-free images are equal
        near = _near_stool(d, 4 * d["acquisition"]["psf_mm"] + max(d["spacing"]))
        assert np.array_equal(hu_d[~near], hu_s[~near])
        assert not np.array_equal(hu_d[near], hu_s[near])
        assert (lab_d[near] == STOOL).sum() == (lab_d == STOOL).sum()  # the bound holds the stool


def test_synth_stress_cohort_records_the_variant(tmp_path):
    from ctc_cad.storage.volume import read_attrs
    from ctc_cad.workflows.cli import main

    assert main(["-q", "synth", str(tmp_path / "s"), "--patients", "1", "--seed", str(SEED), "--stress"]) == 0
    a = read_attrs(tmp_path / "s" / "P001_prone.zarr")
    assert a["variant"] == "stress" and a["ground_truth"]["variant"] == "stress"
    assert main(["-q", "synth", str(tmp_path / "d"), "--patients", "1", "--seed", str(SEED)]) == 0
    b = read_attrs(tmp_path / "d" / "P001_prone.zarr")
    assert "variant" not in b and "variant" not in b["ground_truth"]
