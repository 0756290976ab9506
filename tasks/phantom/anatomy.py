"""A patient's anatomy: body, colon centreline and radius, folds, lesions, other air, organs.

Everything is in the *anatomy frame*: the supine dataset's physical frame (mm, (z, y, x), y
towards the patient's back, z towards the head). The colon and its lesions come from the
patient's stream ``(1, index)``; bones, organs and thin folds from ``(5, index)``, drawn after
them, so that adding those left the colon of every patient unchanged.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

from . import lesions
from .geometry import perp_basis, rng_for, unit
from .organs import anatomy_extras
from .params import (
    BODY,
    BODY_WOBBLE,
    BODY_WOBBLE_LEN_MM,
    CALIBRE_AMPLITUDE_MM,
    CALIBRE_WAVELENGTH_MM,
    CALIBRE_WAVES,
    CENTRELINE_STEP_MM,
    COLON,
    COLON_ATTEMPTS,
    FAT_FRACTION,
    FOLD,
    P_TEST_FLIP,
    RADIUS_JITTER_MM,
    RADIUS_SCALE,
    RECTAL_TUBE,
    SCALES,
    SMALL_BOWEL,
    TEXTURE_WAVELENGTH_MM,
    TEXTURE_WAVES,
    THIN_FOLD,
    TISSUE_HU,
    WALL_MM,
)

__all__ = ["patient_spec"]

_DS = CENTRELINE_STEP_MM

# Colon course in body-normalised coordinates (x / a_x, y / a_y, z / 430 mm) with base radii (mm):
# rectum, sigmoid loop, descending, splenic flexure, transverse (sagging), hepatic flexure,
# ascending, caecum. +x is the patient's left, +y posterior, +z cranial.
_PAPER_COURSE = np.array(
    [
        # x,    y,     z,    r
        [0.00, 0.50, 0.05, 21],
        [0.02, 0.42, 0.15, 22],
        [0.12, 0.15, 0.22, 16],
        [-0.05, -0.10, 0.20, 15],
        [-0.25, -0.25, 0.28, 15],
        [-0.05, -0.42, 0.36, 15],
        [0.25, -0.30, 0.30, 15],
        [0.48, -0.05, 0.30, 16],
        [0.66, 0.20, 0.42, 18],
        [0.66, 0.25, 0.62, 18],
        [0.58, 0.05, 0.83, 20],
        [0.42, -0.35, 0.80, 22],
        [0.25, -0.50, 0.58, 24],
        [0.00, -0.45, 0.48, 24],
        [-0.25, -0.50, 0.58, 24],
        [-0.45, -0.30, 0.80, 24],
        [-0.62, 0.05, 0.77, 25],
        [-0.68, 0.20, 0.60, 26],
        [-0.64, 0.15, 0.42, 27],
        [-0.52, -0.08, 0.28, 29],
    ]
)
# test scale: a short inverted-U segment (z in mm)
_TEST_COURSE = np.array(
    [
        [-0.45, 0.20, 20, 15],
        [-0.50, 0.00, 42, 15],
        [-0.32, -0.20, 60, 16],
        [0.00, -0.28, 67, 16],
        [0.34, -0.12, 60, 15],
        [0.46, 0.12, 42, 15],
        [0.32, 0.25, 20, 14],
    ]
)


def _check_scale(scale):
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {', '.join(SCALES)}; got {scale!r}")


def patient_spec(patient, *, scale="test", slice_mm=None):
    """A patient's anatomy: colon centreline and radius, folds, polyps, diverticula, fatty
    bumps (ileocecal valve, lipomas), other air (small bowel, lungs), body.

    Parameters
    ----------
    patient : dict
        One entry of :func:`cohort_plan` (``patient_id``, ``index``, ``seed``, ``polyps``).
    scale : {"test", "paper"}, keyword-only
        "paper": a whole colon (~1.2-1.6 m) in a real abdomen (512 x 512 x 300-450 voxels);
        "test": a short (~0.2 m) segment in a small volume that renders in a fraction of a second.
    slice_mm : float, optional, keyword-only
        Slice spacing of both positions' scans (mm, 0.5-3.0), instead of the seeded 1.0-1.5 mm:
        for cohorts at a fixed clinical reconstruction interval (1.0, 1.25 mm). Every other draw,
        and so the anatomy, is unchanged.

    Returns
    -------
    spec : dict
        Anatomy in the anatomy frame (mm, (z, y, x)); pass it to :func:`dataset_spec`.
    """
    _check_scale(scale)
    if slice_mm is not None and not (isinstance(slice_mm, (int, float)) and 0.5 <= slice_mm <= 3.0):
        raise ValueError(f"slice_mm must be a number of mm in 0.5-3.0, got {slice_mm!r}")
    if not isinstance(patient, dict) or not {"patient_id", "index", "seed", "polyps"} <= set(patient):
        raise ValueError("patient must be an entry of cohort_plan() (patient_id, index, seed, polyps)")
    seed, index = int(patient["seed"]), int(patient["index"])
    rng = rng_for(seed, 1, index)
    paper = scale == "paper"
    body = _body(rng, scale)
    cl = _colon(rng, body, scale)
    wall_mm = float(rng.uniform(*WALL_MM))
    fat_band = float(rng.uniform(*COLON[scale]["fat_band_mm"]))
    folds = _folds(rng, cl)
    margin = COLON[scale]["end_margin_mm"]
    polyps = lesions.place_polyps(rng, patient["polyps"], cl, folds, margin)
    diverticula = lesions.diverticula(rng, cl, polyps, paper=paper, margin=margin)
    bumps = lesions.bumps(rng, cl, polyps, paper=paper, margin=margin)
    other_air = _other_air(rng, cl, body, wall_mm, paper=paper)
    c, r = cl["c"], cl["r"]
    core = {
        "patient_id": patient["patient_id"],
        "index": index,
        "seed": seed,
        "scale": scale,
        "slice_mm": None if slice_mm is None else float(slice_mm),
        "body": body,
        "tissue": None,
        "centreline": cl,
        "length_mm": float(cl["s"][-1]),
        "wall_mm": wall_mm,
        "fat_band_mm": fat_band,
        "z_range_mm": [float((c[:, 0] - r).min()), float((c[:, 0] + r).max())],
        "folds": folds,
        "polyps": polyps,
        "diverticula": diverticula,
        "other_air": other_air,
        "bumps": bumps,
        "rectal_tube": _rectal_tube(rng, cl) if paper else None,
    }
    core["tissue"] = _tissue(rng)
    # what real CT has besides the colon, from its own stream (the colon and lesions above are
    # unchanged by it)
    rng_x = rng_for(seed, 5, index)
    _thin_folds(folds, rng_x)
    core["extras"] = anatomy_extras(core, rng_x)
    return core


def _body(rng, scale):
    """Elliptic cross-section (semi-axes ax, ay mm) wobbling slowly along z, fat and muscle layers."""
    t = BODY[scale]
    ax = float(rng.uniform(*t["ax_mm"]))
    ay = ax * float(rng.uniform(*t["ay_frac"]))
    subq = float(rng.uniform(*t["subq_mm"]))
    muscle = float(rng.uniform(*t["muscle_mm"]))
    return {
        "ax": ax,
        "ay": ay,
        "subq_mm": subq,
        "muscle_mm": muscle,
        "wobble": float(rng.uniform(*BODY_WOBBLE)),
        "wobble_len": float(rng.uniform(*BODY_WOBBLE_LEN_MM)),
        "wobble_phase": float(rng.uniform(0, 2 * np.pi)),
    }


def _colon(rng, body, scale):
    """Centreline samples, frames and radius: a jittered course with clearance between loops.

    The perturbation is redrawn (up to ``COLON_ATTEMPTS`` times) until no radius had to shrink
    below the minimum; otherwise the best try is kept.
    """
    paper = scale == "paper"
    ax, ay = body["ax"], body["ay"]
    course = _PAPER_COURSE if paper else _TEST_COURSE
    flip = 1.0 if (paper or rng.random() < P_TEST_FLIP) else -1.0
    t = COLON[scale]
    r_lo, r_hi = t["radius_mm"]
    jx, jy, jz = t["jitter_mm"]
    best = None
    for _attempt in range(COLON_ATTEMPTS):
        jitter = rng.normal(0.0, 1.0, size=(len(course), 3))
        xs = flip * course[:, 0] * ax + jitter[:, 0] * jx
        ys = course[:, 1] * ay + jitter[:, 1] * jy
        zs = (course[:, 2] * 450.0 + 20.0 if paper else course[:, 2]) + jitter[:, 2] * jz
        ctrl = np.stack([zs, ys, xs], axis=1)
        s, c, t_at_s, chord = _resample_curve(ctrl)
        r_ctrl = course[:, 3] * float(rng.uniform(*RADIUS_SCALE)) + rng.normal(
            0, RADIUS_JITTER_MM, len(course)
        )
        r = np.interp(t_at_s, chord, r_ctrl)
        # slow random variation of the calibre
        for _ in range(CALIBRE_WAVES):
            lam = float(rng.uniform(*CALIBRE_WAVELENGTH_MM))
            amp = float(rng.uniform(*CALIBRE_AMPLITUDE_MM))
            r = r + amp * np.sin(2 * np.pi * s / lam + rng.uniform(0, 2 * np.pi))
        r = ndimage.gaussian_filter1d(np.clip(r, r_lo, r_hi), 10.0 / _DS, mode="nearest")
        r, _clearance = _limit_radius_by_clearance(s, c, r, t["loop_gap_mm"])
        # keep the colon inside the body, clear of the abdominal wall
        ell = np.sqrt((c[:, 2] / ax) ** 2 + (c[:, 1] / ay) ** 2)
        room = (1.0 - ell) * min(ax, ay) - body["subq_mm"] - body["muscle_mm"] - 4.0
        r = np.minimum(r, room)
        ok = r.min() >= r_lo - 0.5
        if best is None or r.min() > best[2].min():
            best = (s, c, r)
        if ok:
            break
    s, c, r = best
    r = np.maximum(r, r_lo)  # rarely, two loops then touch (as they do in real colons)
    tan, n1, n2 = _frames(c)
    return {"s": s, "c": c, "tan": tan, "n1": n1, "n2": n2, "r": r}


def _resample_curve(ctrl):
    """Arclength-uniform samples (step _DS) of a C2 spline through control points."""
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ctrl, axis=0), axis=1))]
    spl = CubicSpline(chord, ctrl, bc_type="natural")
    t = np.linspace(0.0, chord[-1], int(chord[-1] / 0.1) + 2)
    pts = spl(t)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    s = np.arange(0.0, arc[-1], _DS)
    c = np.stack([np.interp(s, arc, pts[:, i]) for i in range(3)], axis=1)
    t_at_s = np.interp(s, arc, t)
    return s, c, t_at_s, chord


def _frames(c):
    """Unit tangents and a rotation-minimising (parallel-transport) normal frame."""
    tan = unit(np.gradient(c, axis=0))
    n1 = np.empty_like(tan)
    n1[0] = perp_basis(tan[0])[0]
    for i in range(1, len(tan)):
        v = n1[i - 1] - (n1[i - 1] @ tan[i]) * tan[i]
        n1[i] = v / np.linalg.norm(v)
    n2 = np.cross(tan, n1)
    return tan, n1, n2


def _limit_radius_by_clearance(s, c, r, gap):
    """Shrink radii where non-adjacent parts of the colon come close (no touching loops)."""
    step = max(1, int(4.0 / _DS))
    sub = np.arange(0, len(s), step)
    cs, rs, ss = c[sub], r[sub], s[sub]
    dist = np.linalg.norm(cs[:, None] - cs[None], axis=2)
    far = np.abs(ss[:, None] - ss[None]) > 2.0 * (rs[:, None] + rs[None] + gap)
    dist = np.where(far, dist, np.inf)
    limit = (dist.min(axis=1) - gap) / 2.0
    lim_full = np.interp(s, ss, np.minimum(limit, 1e9))
    lim_full = ndimage.minimum_filter1d(lim_full, int(30 / _DS) | 1)
    return np.minimum(r, lim_full), float(limit.min())


def _folds(rng, cl):
    """Haustral folds: thin ridges every 20-40 mm over part of the circumference."""
    folds = []
    length = float(cl["s"][-1])
    pos = float(rng.uniform(*FOLD["first_mm"]))
    k = 0
    while pos < length - FOLD["end_margin_mm"]:
        i = int(round(pos / _DS))
        tall = rng.random() < FOLD["p_tall"]
        h = float(rng.uniform(*FOLD["tall_height_mm"]) if tall else rng.uniform(*FOLD["height_mm"]))
        wamp = float(rng.uniform(*FOLD["crest_wiggle"]))
        h = min(h, FOLD["max_height_frac"] * float(cl["r"][i])) / (1.0 + wamp)
        t = float(rng.uniform(*FOLD["tall_thickness_mm"]) if tall else rng.uniform(*FOLD["thickness_mm"]))
        k += 1
        folds.append(
            {
                "fold_id": f"F{k:02d}",
                "s_mm": pos,
                "phi0": float(rng.uniform(0, 2 * np.pi)),
                "arc": float(np.deg2rad(rng.uniform(*FOLD["arc_deg"]))),
                "height_mm": h,
                "thickness_mm": t,
                "wiggle": [
                    wamp,
                    float(rng.uniform(*FOLD["wiggle_cycles"])),
                    float(rng.uniform(0, 2 * np.pi)),
                ],
            }
        )
        pos += float(rng.uniform(*FOLD["spacing_mm"]))
    return folds


def _thin_folds(folds, rng):
    """A third of the folds thin (1-2 mm) and tilted up to 30 deg off the cross-section, so that
    they cross thick slices obliquely (drawn after the polyps: their placement is unchanged)."""
    for f in folds:
        thin = rng.random() < THIN_FOLD["p"]
        t, tilt, az = (
            float(rng.uniform(*THIN_FOLD["thickness_mm"])),
            float(rng.uniform(*THIN_FOLD["tilt_rad"])),
            float(rng.uniform(0, 2 * np.pi)),
        )
        if thin:
            f["thickness_mm"] = t
            f["tilt"] = [tilt, az]
        else:
            f["tilt"] = [0.0, 0.0]


def _other_air(rng, cl, body, wall_mm, *, paper):
    """Air the lumen segmentation must not take: small-bowel gas, lung bases (paper)."""
    c, r = cl["c"], cl["r"]
    ax, ay = body["ax"], body["ay"]
    tree = cKDTree(c)
    other_air = []
    for _ in range(int(rng.integers(*SMALL_BOWEL["n"]))):
        for _ in range(100):
            rad = np.array([rng.uniform(*lim) for lim in SMALL_BOWEL["radii_mm"]]) * (
                SMALL_BOWEL["paper_factor"] if paper else 1.0
            )
            zc = float(rng.uniform(c[:, 0].min(), c[:, 0].max()))
            yc = float(rng.uniform(*SMALL_BOWEL["y_frac"]) * ay)
            xc = float(rng.uniform(*SMALL_BOWEL["x_frac"]) * ax)
            p = np.array([zc, yc, xc])
            dist, j = tree.query(p)
            ell = math.hypot(xc / ax, yc / ay)
            if (
                dist - r[j] - wall_mm - rad.max() > 6.0
                and (1 - ell) * min(ax, ay) > body["subq_mm"] + body["muscle_mm"] + rad.max() + 3
            ):
                other_air.append({"kind": "small_bowel", "centre": p.tolist(), "radii_mm": rad.tolist()})
                break
    top = float((c[:, 0] + r).max())
    if paper:
        for side in (-1.0, 1.0):
            rad = np.array([110.0, 0.55 * ay, 0.33 * ax])
            near = np.abs(c[:, 2] - side * 0.5 * ax) < 0.45 * ax
            floor = float((c[near, 0] + r[near]).max()) + 15.0 if near.any() else top
            centre = np.array([floor + rad[0], 0.15 * ay, side * 0.5 * ax])
            other_air.append({"kind": "lung", "centre": centre.tolist(), "radii_mm": rad.tolist()})
    return other_air


def _rectal_tube(rng, cl):
    """The rectal tube at the rectal end (paper scale): a shaft with a bulbous tip."""
    t = RECTAL_TUBE
    tip = cl["c"][int(t["tip_mm"] / _DS)]
    out = cl["c"][0] - cl["tan"][0] * t["length_mm"]
    return {
        "tip": tip.tolist(),
        "out": out.tolist(),
        "r_out_mm": t["r_out_mm"],
        "r_in_mm": t["r_in_mm"],
        "bulb_mm": t["bulb_mm"],
        "hu": float(rng.uniform(*t["hu"])),
    }


def _tissue(rng):
    """Attenuation of the tissues and the texture of the organ/fat interior."""
    return {
        "soft_hu": float(rng.uniform(*TISSUE_HU["soft"])),
        "fat_hu": float(rng.uniform(*TISSUE_HU["fat"])),
        "wall_hu": float(rng.uniform(*TISSUE_HU["wall"])),
        "muscle_hu": float(rng.uniform(*TISSUE_HU["muscle"])),
        "lung_hu": float(rng.uniform(*TISSUE_HU["lung"])),
        "fat_fraction": float(rng.uniform(*FAT_FRACTION)),
        "waves": [
            (
                [
                    float(v)
                    for v in unit(rng.normal(size=3)) * 2 * np.pi / rng.uniform(*TEXTURE_WAVELENGTH_MM)
                ],
                float(rng.uniform(0, 2 * np.pi)),
            )
            for _ in range(TEXTURE_WAVES)
        ],
    }
