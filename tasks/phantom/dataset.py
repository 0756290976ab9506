"""One scan of a patient: pose (supine, or prone: turned, shifted, deformed), fluid pools, stool.

Gravity is +y (towards the table) in every dataset's frame. The dataset's draws come from the
stream ``(2, index, position)``, the table, field of view and streaks from ``(4, index,
position)`` (:mod:`.acquisition`), the noise from ``(3, index, position, slice)``.
"""

from __future__ import annotations

import math

import numpy as np

from .acquisition import acquisition, scanner_extras
from .frames import to_dataset_frame
from .geometry import perp_basis, rng_for, rotation, unit
from .params import (
    CENTRELINE_STEP_MM,
    FLUID_HU,
    LUMEN_AIR_HU,
    ORIGIN_JITTER_MM,
    P_TAGGED,
    POOLS,
    POSITIONS,
    PRONE,
    STOOL,
    STRESS,
    TEST_PELVIS_MM,
)

__all__ = ["dataset_spec"]

_DS = CENTRELINE_STEP_MM


def _pos_index(position):
    if position not in POSITIONS:
        raise ValueError(f"position must be 'supine' or 'prone', got {position!r}")
    return POSITIONS.index(position)


def dataset_spec(patient, position, *, stress=False):
    """One scan of a patient: acquisition, rigid+deformable pose, fluid pools, stool.

    Parameters
    ----------
    patient : dict
        From :func:`patient_spec`.
    position : {"supine", "prone"}
        The dataset's random stream derives from the patient's seed, index and position, so a
        dataset can be rebuilt alone.
    stress : bool, keyword-only
        The stress variant for robustness tests: the stool's cues are weakened (no air pockets,
        untagged stool at the polyps' attenuation, less of it tagged; :data:`.params.STRESS`),
        from a stream of its own, so that everything else (anatomy, pose, fluid, the stool's
        position, size and shape, the labels) is the default dataset's. Recorded as
        ``spec["variant"] = "stress"`` (absent by default).

    Returns
    -------
    spec : dict
        ``shape`` (nz, ny, nx), ``spacing`` (dz, dy, dx) mm, ``origin`` mm, ``acquisition``
        (PSF, noise), ``transform``, ``pools``, ``stool``, ... ; pass it to :func:`render_block`
        and :func:`ground_truth`.

    Notes
    -----
    Gravity is +y (towards the table) in every dataset's frame: fluid fills lumen voxels with
    y above a pool's flat level, so it lies posterior (patient frame) supine and anterior
    prone. A polyp whose apex is submerged in the supine dataset is kept dry in the prone one
    (any prone pool that would submerge it is dropped).
    """
    if not isinstance(patient, dict) or "centreline" not in patient:
        raise ValueError("patient must come from patient_spec()")
    if not isinstance(stress, bool):
        raise ValueError(f"stress must be True or False, got {stress!r}")
    spec = _dataset_core(patient, position, stress=stress)
    if position == "prone" and spec["pools"] and patient["polyps"]:
        sup = _dataset_core(patient, "supine", stress=stress)
        wet_sup = [submerged(sup, p) for p in patient["polyps"]]
        keep = []
        for pool in spec["pools"]:
            trial = dict(spec, pools=[pool])
            if not any(w and submerged(trial, p) for w, p in zip(wet_sup, patient["polyps"], strict=True)):
                keep.append(pool)
        spec["pools"] = keep
    return spec


def submerged(spec, polyp):
    """True if the polyp's apex (in this dataset's pose) lies under a fluid pool's level."""
    s_mm = polyp["s_mm"]
    p = to_dataset_frame(spec, spec["polyp_pose"][polyp["polyp_id"]]["apex"])[0]
    for pool in spec["pools"]:
        a, b = pool["s_range_mm"]
        if a <= s_mm <= b and p[1] > pool["level_y_mm"] - 1.0:
            return True
    return False


def _dataset_core(pat, position, *, stress=False):
    """The dataset before the supine/prone fluid check of :func:`dataset_spec`."""
    pi = _pos_index(position)
    rng = rng_for(pat["seed"], 2, pat["index"], pi)
    acq = acquisition(pat, rng)
    spec = _frame(pat, position, pi, acq, rng)
    spec["tagged"] = bool(rng.random() < P_TAGGED)
    spec["air_hu"] = float(rng.uniform(*LUMEN_AIR_HU))
    spec["fluid_hu"] = float(rng.uniform(*FLUID_HU["tagged" if spec["tagged"] else "untagged"]))
    # gravity (+y in the scanner) seen in the anatomy frame
    g_anat = np.asarray(spec["transform"]["R"]).T @ np.array([0.0, 1.0, 0.0])
    spec["polyp_pose"] = _polyp_poses(pat, g_anat)
    spec["pools"] = _pools(spec, rng)
    spec["stool"] = _stool(spec, rng, g_anat)
    if stress:  # its own stream: the draws above and below are the default's
        spec["variant"] = "stress"
        _weaken_stool_cues(spec["stool"], rng_for(pat["seed"], 6, pat["index"], pi))
    # table, field of view, metal streaks: their own stream (the draws above are unchanged)
    spec["extras"] = scanner_extras(spec, rng_for(pat["seed"], 4, pat["index"], pi))
    st = pat["extras"]["stomach"]
    if st is not None:  # stomach gas rises away from the table (smaller y), over its fluid
        R = np.asarray(spec["transform"]["R"])
        c = to_dataset_frame(spec, st["centre"])[0]
        theta = math.atan2(R[2, 1], R[1, 1])
        ry = math.hypot(st["radii_mm"][1] * math.cos(theta), st["radii_mm"][2] * math.sin(theta))
        spec["stomach_level_y_mm"] = float(c[1] - ry + 2.0 * ry * st["gas_fraction"])
    return spec


def _frame(pat, position, pi, acq, rng):
    """The dataset's grid and pose: supine is the anatomy frame; prone is turned ~180 deg about
    the long axis, tilted, slid on the table and smoothly deformed."""
    nz, ny, nx = acq["shape"]
    dz, dy, dx = acq["spacing"]
    paper = pat["scale"] == "paper"
    zmid = 0.5 * (pat["z_range_mm"][0] + pat["z_range_mm"][1])
    if position == "supine":
        R = np.eye(3)
        shift = np.zeros(3)
        deform = []
    else:
        turn, tilt = PRONE["turn_rad"], PRONE["tilt_rad"]
        R = rotation(np.pi + rng.uniform(-turn, turn), rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt))
        shift = np.array([rng.uniform(-m, m) for m in PRONE["shift_mm"]])
        lam = PRONE["deform_wavelength_mm"]["paper" if paper else "test"]
        deform = [
            [
                (
                    float(rng.uniform(*PRONE["deform_mm"])),
                    [float(v) for v in unit(rng.normal(size=3)) * 2 * np.pi / rng.uniform(*lam)],
                    float(rng.uniform(0, 2 * np.pi)),
                )
                for _ in range(2)
            ]
            for _ in range(3)
        ]
    pivot = np.array([zmid, 0.0, 0.0])
    pivot_ds = pivot + shift
    # z range of the scan: the colon fits, the body is centred in the field of view
    below = 0.0 if paper else TEST_PELVIS_MM
    j = ORIGIN_JITTER_MM
    origin = [
        float(np.round(pivot_ds[0] - zmid - below, 3)),
        float(np.round(-(ny - 1) / 2 * dy + rng.uniform(-j, j), 3)),
        float(np.round(-(nx - 1) / 2 * dx + rng.uniform(-j, j), 3)),
    ]
    return {
        "dataset_id": f"{pat['patient_id']}_{position}",
        "patient_id": pat["patient_id"],
        "position": position,
        "scale": pat["scale"],
        "patient": pat,
        "shape": [int(nz), int(ny), int(nx)],
        "spacing": [float(dz), float(dy), float(dx)],
        "origin": origin,
        "acquisition": acq,
        "transform": {
            "R": R.tolist(),
            "pivot": pivot.tolist(),
            "pivot_ds": pivot_ds.tolist(),
            "deform": deform,
        },
        "noise_key": [int(pat["seed"]), 3, int(pat["index"]), pi],
    }


def _polyp_poses(pat, g_anat):
    """Axis, frame, centre and apex of each polyp in this position (anatomy frame): pedunculated
    heads swing on their stalks towards gravity (up to ~30 deg)."""
    pose = {}
    for p in pat["polyps"]:
        n = np.asarray(p["normal"])
        axis = n
        if p["shape"] == "pedunculated":
            g_perp = g_anat - (g_anat @ n) * n
            axis = unit(n + PRONE["head_swing"] * g_perp)
        t1, t2 = perp_basis(axis)
        base = np.asarray(p["base"])
        if p["shape"] == "pedunculated":
            centre = base + axis * (p["stalk_mm"] + p["head_c_mm"])
        else:
            centre = np.asarray(p["centre"])
        pose[p["polyp_id"]] = {
            "axis": axis.tolist(),
            "t1": t1.tolist(),
            "t2": t2.tolist(),
            "centre": centre.tolist(),
            "apex": (base + axis * p["height_mm"]).tolist(),
        }
    return pose


def _pools(spec, rng):
    """Fluid pools at the colon's low points (largest y): a flat level, over the stretch of colon
    where the lumen dips below it."""
    pat = spec["patient"]
    paper = pat["scale"] == "paper"
    cl = pat["centreline"]
    R = np.asarray(spec["transform"]["R"])
    c_ds = to_dataset_frame(spec, cl["c"])
    tan_ds = cl["tan"] @ R.T
    bottom = c_ds[:, 1] + cl["r"] * np.sqrt(np.clip(1 - tan_ds[:, 1] ** 2, 0, 1))
    pools = []
    n_pools = int(rng.integers(*POOLS["n"]["paper"])) if paper else int(rng.choice(POOLS["n"]["test"]))
    max_len = POOLS["max_len_mm"]["paper" if paper else "test"]
    taken = np.zeros(len(bottom), dtype=bool)
    for _ in range(n_pools):
        i = int(rng.integers(len(bottom)))
        for _ in range(len(bottom)):  # walk downhill to the local low point
            nb = [j for j in (i - 1, i + 1) if 0 <= j < len(bottom)]
            j = max(nb, key=lambda j: bottom[j])
            if bottom[j] <= bottom[i]:
                break
            i = j
        if taken[i]:
            continue
        depth = float(rng.uniform(*POOLS["depth_frac"])) * 2 * float(cl["r"][i])
        for _ in range(20):
            level = float(bottom[i] - depth)
            wet = bottom > level
            lo = i
            while lo > 0 and wet[lo - 1]:
                lo -= 1
            hi = i
            while hi < len(wet) - 1 and wet[hi + 1]:
                hi += 1
            if (hi - lo) * _DS <= max_len:
                break
            depth *= 0.7
        if taken[lo : hi + 1].any():
            continue
        taken[lo : hi + 1] = True
        pools.append(
            {"level_y_mm": level, "s_range_mm": [float(cl["s"][lo]), float(cl["s"][hi])], "depth_mm": depth}
        )
    return pools


def _stool(spec, rng, g_anat):
    """Stool balls on the dependent wall, clear of the polyps and of each other."""
    pat = spec["patient"]
    paper = pat["scale"] == "paper"
    cl = pat["centreline"]
    stool = []
    n_stool = int(rng.integers(*STOOL["n"]["paper" if paper else "test"]))
    margin = STOOL["end_margin_mm"]["paper" if paper else "test"]
    for k in range(n_stool):
        for _ in range(STOOL["attempts"]):
            s_st = float(rng.uniform(margin, pat["length_mm"] - margin))
            i = int(round(s_st / _DS))
            gx, gy = g_anat @ cl["n1"][i], g_anat @ cl["n2"][i]
            phi = math.atan2(gy, gx) + float(rng.normal(0.0, STOOL["spread_rad"]))
            u = math.cos(phi) * cl["n1"][i] + math.sin(phi) * cl["n2"][i]
            D = float(rng.uniform(*STOOL["diameter_mm"]))
            D = min(D, STOOL["max_radius_frac"] * float(cl["r"][i]))
            R_s = D / 2
            centre = cl["c"][i] + u * (float(cl["r"][i]) - STOOL["sink"] * R_s)
            if any(
                np.linalg.norm(centre - np.array(p["base"])) < R_s + p["bound_mm"] + 2 for p in pat["polyps"]
            ):
                continue
            if any(np.linalg.norm(centre - np.array(o["centre"])) < R_s + o["radius_mm"] + 2 for o in stool):
                continue
            stool.append(_stool_ball(spec, rng, k, centre, R_s, D, s_st))
            break
    return stool


def _stool_ball(spec, rng, k, centre, R_s, D, s_st):
    """Shape (four random lobes), air pockets, tagging and HU of one stool ball."""
    lobes = [
        ([float(v) for v in unit(rng.normal(size=3))], float(rng.uniform(*STOOL["lobe_amp"])))
        for _ in range(STOOL["lobes"])
    ]
    pockets = []
    r_lo = STOOL["pocket_radius_mm"]
    for _ in range(int(rng.integers(*STOOL["pockets"]))):
        off = unit(rng.normal(size=3)) * R_s * float(rng.uniform(*STOOL["pocket_offset"]))
        pockets.append(
            (
                [float(v) for v in centre + off],
                float(rng.uniform(r_lo, STOOL["pocket_radius_frac"] * R_s + r_lo)),
            )
        )
    tagged = spec["tagged"] and rng.random() < STOOL["p_tagged"]
    return {
        "stool_id": f"{spec['patient_id']}-S{k + 1:02d}",
        "centre": centre.tolist(),
        "radius_mm": R_s,
        "diameter_mm": D,
        "lobes": lobes,
        "pockets": pockets,
        "tagged": bool(tagged),
        "s_mm": s_st,
        "hu": float(rng.uniform(*STOOL["hu"]["tagged" if tagged else "untagged"])),
    }


def _weaken_stool_cues(stool, rng):
    """The stress variant's stool (in place): no air pockets, less tagging, untagged stool at
    the polyps' attenuation (:data:`.params.STRESS`)."""
    mean, sd, lo, hi = STRESS["untagged_hu"]
    for st in stool:
        st["pockets"] = []
        if st["tagged"] and rng.random() < STRESS["p_keep_tagged"]:
            continue  # still tagged, at its default attenuation
        st["tagged"] = False
        st["hu"] = float(np.clip(rng.normal(mean, sd), lo, hi))
