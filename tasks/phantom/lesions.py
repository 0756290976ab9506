"""Lesions on the colon wall: polyps, lobules, diverticula and fatty bumps (ileocecal valve, lipomas).

Each function draws from the patient's anatomy stream in a fixed order (the cohort is defined
by that order: changing it changes every patient after the change).
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import perp_basis
from .params import (
    BUMP_HEIGHT_RATIO,
    CENTRELINE_STEP_MM,
    DIVERTICULA,
    ICV,
    LABELS,
    LIPOMA,
    LOBULES,
    POLYP,
)
from .sdf import fold_height

_DS = CENTRELINE_STEP_MM


def radial(cl, i, phi):
    """Unit vector from centreline sample ``i`` towards angle ``phi`` of its frame."""
    return math.cos(phi) * cl["n1"][i] + math.sin(phi) * cl["n2"][i]


def place_polyps(rng, planned, cl, folds, margin):
    """The planned polyps placed on the wall: position, size, pose, attenuation.

    Parameters
    ----------
    rng : numpy.random.Generator
        The patient's anatomy stream.
    planned : list of dict
        ``cohort_plan()[i]["polyps"]``.
    cl : dict
        Centreline ``s``, ``c``, ``n1``, ``n2``, ``r`` (arrays, mm).
    folds : list of dict
        The patient's folds.
    margin : float
        Distance (mm) kept from the colon's blind ends.
    """
    polyps = []
    for plan_p in planned:
        placed = _site(rng, plan_p, cl, folds, margin, polyps)
        if placed is None:
            D = float(plan_p["diameter_mm"])
            raise ValueError(f"cannot place polyp {plan_p['polyp_id']} of {D:.1f} mm in this colon")
        polyps.append(_polyp(rng, plan_p, placed))
    return polyps


def _site(rng, plan_p, cl, folds, margin, polyps):
    """Position and height of a polyp on the wall, clear of folds and of the polyps before it."""
    D = float(plan_p["diameter_mm"])
    r, c, length = cl["r"], cl["c"], float(cl["s"][-1])
    fold_s = np.array([f["s_mm"] for f in folds])
    head_c = POLYP["head_frac"] * D  # pedunculated head: semi-axis along the stalk
    spare = None
    for attempt in range(POLYP["attempts"]):
        relax = min(1.7, 1.0 + attempt / 200.0)  # let a narrow colon take a big polyp after all
        on_fold = bool(folds) and D <= POLYP["on_fold_max_mm"] and rng.random() < POLYP["p_on_fold"]
        if on_fold:
            f = folds[int(rng.integers(len(folds)))]
            phi = f["phi0"] + f["arc"] * float(rng.uniform(*POLYP["on_fold_arc"]))
            s_p = f["s_mm"]
            i = int(round(s_p / _DS))
            base_depth = float(fold_height(f["height_mm"], phi, f["phi0"], f["arc"], *f["wiggle"]))
        else:
            s_p = float(rng.uniform(margin, length - margin))
            i = int(round(s_p / _DS))
            phi = float(rng.uniform(0, 2 * np.pi))
            base_depth = 0.0
            if folds and D < POLYP["on_fold_max_mm"]:  # big lesions may swallow a fold
                jn = int(np.argmin(np.abs(fold_s - s_p)))
                if abs(fold_s[jn] - s_p) < folds[jn]["thickness_mm"] / 2 + D / 2 + 1.5:
                    continue
        if s_p < margin * 0.6 or s_p > length - margin * 0.6:
            continue
        limit = POLYP["max_room_frac"] * (float(r[i]) - base_depth) * relax
        h, stalk, head_c = _height(rng, plan_p, limit, attempt, head_c)
        if h is None:
            continue
        u = radial(cl, i, phi)
        base = c[i] + u * (float(r[i]) - base_depth)
        gap = POLYP["clash_gap_mm"] if attempt < 300 else -0.2 * D  # crowded: lesions side by side
        clash = any(
            np.linalg.norm(base - np.array(q["base"])) < (D + q["diameter_mm"]) / 2 + gap for q in polyps
        )
        here = dict(s=s_p, phi=phi, base=base, normal=-u, h=h, stalk=stalk, on_fold=on_fold, head_c=head_c)
        if not clash:
            return here
        spare = spare or here
    return spare  # a short test segment crowded with masses: let lesions touch


def _height(rng, plan_p, limit, attempt, head_c):
    """Height, stalk length and head semi-axis (mm) of a polyp under ``limit``; height None if
    it does not fit (the head semi-axis, squashed for later attempts, is returned either way)."""
    D, shape = float(plan_p["diameter_mm"]), plan_p["shape"]
    if shape == "flat":
        h = float(rng.uniform(*POLYP["flat_height_mm"]))
        stalk = 0.0
    elif shape == "sessile":
        mean, sd, lo, hi = POLYP["sessile_ratio"]
        ratio = float(np.clip(rng.normal(mean, sd), lo, hi))
        if plan_p["size_class"] == "mass":
            ratio = float(rng.uniform(*POLYP["mass_ratio"]))
        h = ratio * D
        stalk = 0.0
    else:
        stalk = float(rng.uniform(*POLYP["stalk_mm"]))
        h = stalk + 2 * head_c
    if h > limit:
        if shape == "pedunculated" and attempt >= 200:
            # a big head squashed in a narrow colon
            head_c = max((0.25 if attempt < 300 else 0.15) * D, (limit - 1.5) / 2)
        if shape == "pedunculated" and limit - 2 * head_c >= 1.5:
            stalk = limit - 2 * head_c
            h = stalk + 2 * head_c
        elif shape == "sessile" and limit / D >= (0.25 if attempt < 200 else 0.1):
            h = limit
        else:
            return None, stalk, head_c
    return h, stalk, head_c


def _polyp(rng, plan_p, placed):
    """The polyp's record (anatomy frame) at its placed site."""
    D, shape = float(plan_p["diameter_mm"]), plan_p["shape"]
    n = placed["normal"]
    t1, t2 = perp_basis(n)
    h, stalk = placed["h"], placed["stalk"]
    if shape == "pedunculated":
        centre = placed["base"] + n * (stalk + placed["head_c"])
    else:
        centre = placed["base"] + n * (h / 2.0)
    apex = placed["base"] + n * h
    hu_mean, hu_sd, hu_lo, hu_hi = POLYP["hu"]
    frac, r_lo, r_hi = POLYP["stalk_radius"]
    return {
        **plan_p,
        "s_mm": placed["s"],
        "phi": placed["phi"],
        "on_fold": placed["on_fold"],
        "base": placed["base"].tolist(),
        "normal": n.tolist(),
        "t1": t1.tolist(),
        "t2": t2.tolist(),
        "height_mm": float(h),
        "stalk_mm": float(stalk),
        "head_c_mm": float(placed["head_c"]),
        "stalk_radius_mm": float(np.clip(frac * D, r_lo, r_hi)),
        "centre": centre.tolist(),
        "apex": apex.tolist(),
        "hu": float(np.clip(rng.normal(hu_mean, hu_sd), hu_lo, hu_hi)),
        "bound_mm": float(h + D / 2 + POLYP["bound_margin_mm"]),
        "lobules": lobules(rng, shape, D, h),
    }


def lobules(rng, shape, D, h):
    """Surface lobulation of large sessile polyps and masses, as (u, v, radius) in mm.

    Real polyps of 10 mm and more, and masses above all, are lobulated rather than smooth domes
    (a smooth 20 mm dome of height 6 mm curves at H = -0.09 mm^-1, outside the paper's window,
    while the paper's kernel and patch methods found 20 of 21 masses). Each lobule protrudes by
    half its radius (at most 3 mm, inside the polyp's render bound).
    """
    if shape != "sessile" or D < LOBULES["min_diameter_mm"]:
        return []
    n = int(rng.integers(*LOBULES["n_mass"])) if D >= 20.0 else int(rng.integers(*LOBULES["n"]))
    out = []
    for _ in range(n):
        r = float(np.clip(rng.uniform(*LOBULES["radius_frac"]) * D, *LOBULES["radius_mm"]))
        rho = float(rng.uniform(*LOBULES["offset_frac"])) * D
        ang = float(rng.uniform(0.0, 2 * math.pi))
        out.append([rho * math.cos(ang), rho * math.sin(ang), r])
    return out


def diverticula(rng, cl, polyps, *, paper, margin):
    """Small air pockets through the wall, mostly in the sigmoid (paper scale)."""
    out = []
    length = float(cl["s"][-1])
    lo, hi = DIVERTICULA["n"]["paper" if paper else "test"]
    for _ in range(int(rng.integers(lo, hi))):
        for _ in range(50):
            s_d = (
                float(rng.uniform(*DIVERTICULA["sigmoid_frac"]) * length)
                if paper
                else float(rng.uniform(margin, length - margin))
            )
            i = int(round(s_d / _DS))
            phi = float(rng.uniform(0, 2 * np.pi))
            rd = float(rng.uniform(*DIVERTICULA["radius_mm"]))
            centre = cl["c"][i] + radial(cl, i, phi) * (float(cl["r"][i]) + 0.5 * rd)
            if all(
                np.linalg.norm(centre - np.array(p["base"])) > rd + p["diameter_mm"] / 2 + 4 for p in polyps
            ):
                out.append({"centre": centre.tolist(), "radius_mm": rd, "s_mm": s_d})
                break
    return out


def bumps(rng, cl, polyps, *, paper, margin):
    """Fatty wall bumps the detector should not call polyps: ileocecal valve (paper), lipomas."""
    length = float(cl["s"][-1])
    wanted = [("ileocecal_valve", length - ICV["from_end_mm"])] if paper else []
    n_lipoma = int(rng.integers(*LIPOMA["n_paper"])) if paper else int(rng.random() < LIPOMA["p_test"])
    wanted += [("lipoma", None)] * n_lipoma
    out = []
    for kind, s_b in wanted:
        spec = ICV if kind == "ileocecal_valve" else LIPOMA
        for _ in range(100):
            s_try = s_b if s_b is not None else float(rng.uniform(margin, length - margin))
            i = int(round(s_try / _DS))
            phi = float(rng.uniform(0, 2 * np.pi))
            D = float(rng.uniform(*spec["diameter_mm"]))
            h = min(float(rng.uniform(*BUMP_HEIGHT_RATIO)) * D, 0.5 * float(cl["r"][i]))
            u = radial(cl, i, phi)
            base = cl["c"][i] + u * float(cl["r"][i])
            if any(
                np.linalg.norm(base - np.array(q["base"])) < (D + q["diameter_mm"]) / 2 + 3 for q in polyps
            ):
                continue
            n = -u
            t1, t2 = perp_basis(n)
            out.append(
                {
                    "kind": kind,
                    "shape": "sessile",
                    "diameter_mm": D,
                    "height_mm": h,
                    "base": base.tolist(),
                    "normal": n.tolist(),
                    "t1": t1.tolist(),
                    "t2": t2.tolist(),
                    "centre": (base + n * h / 2).tolist(),
                    "bound_mm": h + D / 2 + 3.0,
                    "s_mm": s_try,
                    "hu": float(rng.uniform(*spec["hu"])),
                    "label": LABELS["fold"] if kind == "ileocecal_valve" else LABELS["fat"],
                }
            )
            break
    return out
