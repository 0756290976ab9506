"""Seeded synthetic CT colonography (CTC) cohort: anatomy, lesions, acquisition, rendering.

A patient is a tortuous insufflated colon (a tube around a smooth 3-D centreline, lumen radius
varying along it) inside an elliptic body with subcutaneous fat, muscle, pericolic fat and
textured soft tissue, with haustral folds, polyps of the seed paper's size classes and shapes,
diverticula and (at paper scale) lung bases, a vertebral column and a rectal tube. Each patient
is scanned supine and prone: the prone dataset is the same colon turned ~180 degrees about the
body's long axis, shifted, tilted and smoothly deformed by a few mm; in each dataset fluid pools
lie on the dependent side (+y, towards the table) with flat air-fluid levels, and stool balls
lie on the dependent wall, so stool moves between positions while polyps do not.

The lumen is a signed-distance-like field: distance to the centreline polyline (a KD-tree over
0.5 mm samples gives distance, arclength and angle in a rotation-minimising frame) minus the
local radius, with folds, polyps, stool and diverticula combined as min/max of their own
distance fields. Partial volume is analytic (each field's occupancy ramps linearly over one
voxel), then a Gaussian point-spread function is applied with ``scipy.ndimage.gaussian_filter``
(sigma in voxels per axis) and correlated Gaussian noise whose standard deviation grows from air
to tissue. Rendering is per z-slab and exact: a slab equals the same slices of the whole volume.

Frames: the *anatomy frame* is the supine dataset's physical frame (mm, (z, y, x), y towards the
patient's back, z towards the head). Each dataset's physical frame is ``origin + index *
spacing``; :func:`to_dataset_frame` / :func:`to_anatomy_frame` map between them.

Typical use (one dataset rendered alone)::

    plan = cohort_plan(29, seed=0)
    pat = patient_spec(plan[2], scale="paper")
    ds = dataset_spec(pat, "prone")
    hu, labels = render_block(ds, 0, 32)        # slices 0..31
    truth = ground_truth(ds)

References
----------
Huang A, Summers RM, Hara AK. Surface curvature estimation for automatic colonic polyp
detection. Proc. SPIE 5746, Medical Imaging 2005. The published facts behind the numbers here
(HU, noise, PSF, sizes, shape mix) are collected in ``docs/phantom.md``.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

__all__ = [
    "LABELS",
    "SIZE_CLASSES",
    "PAPER_COUNTS",
    "cohort_plan",
    "patient_spec",
    "dataset_spec",
    "render_block",
    "render_slabs",
    "render",
    "ground_truth",
    "to_dataset_frame",
    "to_anatomy_frame",
    "halo_slices",
]

LABELS = {
    "outside": 0,
    "body": 1,
    "fat": 2,
    "wall": 3,
    "fold": 4,
    "polyp": 5,
    "stool": 6,
    "fluid": 7,
    "tagged_fluid": 8,
    "lumen": 9,
    "other_air": 10,
    "bone": 11,
    "metal": 12,
    "bladder": 13,
    "table": 14,
    "fov_padding": 15,
    "stomach_gas": 16,
    "small_bowel_gas": 17,
    "calcification": 18,
}
# diameter ranges (mm) drawn per class; the evaluation's class edges are 6, 10, 20 mm
SIZE_CLASSES = {"small": (3.0, 5.5), "medium": (6.0, 9.5), "large": (10.0, 19.5), "mass": (20.0, 32.0)}
PAPER_COUNTS = {"small": 5, "medium": 12, "large": 15, "mass": 21}  # seed paper, 29 patients
_PAPER_PATIENTS = 29
_SCALES = ("test", "paper")
_POSITIONS = ("supine", "prone")
_DS = 0.5  # centreline sample step, mm
_AIR_HU = -1000.0
_TEST_PELVIS_MM = 18.0  # test scale: slices below the colon segment for femoral heads, bladder

_L = LABELS


# ---------------------------------------------------------------------------------------------
# small geometry helpers


def _rng(seed, *key):
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key)))


def _ramp(sdf, width):
    """Occupancy of the region sdf < 0 over a voxel of size ``width`` (linear partial volume)."""
    return np.clip(0.5 - sdf / width, 0.0, 1.0)


def _lerp(a, b, t):
    return a + (b - a) * t


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perp_basis(n):
    """Two unit vectors completing ``n`` to an orthonormal frame."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = _unit(np.cross(n, a))
    return t1, np.cross(n, t1)


def _rotation(angle_z, tilt_y, tilt_x):
    """Rotation matrix in (z, y, x) components: about the long axis z, then two small tilts."""
    c, s = math.cos(angle_z), math.sin(angle_z)
    rz = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    c, s = math.cos(tilt_y), math.sin(tilt_y)
    ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # mixes z and x
    c, s = math.cos(tilt_x), math.sin(tilt_x)
    rx = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # mixes z and y
    return rz @ ry @ rx


def _ellipsoid_sdf(u, v, w, a, b, c):
    """Distance-like field of an axis-aligned ellipsoid (exact on the surface, ~Lipschitz 1)."""
    k0 = np.sqrt((u / a) ** 2 + (v / b) ** 2 + (w / c) ** 2)
    k1 = np.sqrt((u / a**2) ** 2 + (v / b**2) ** 2 + (w / c**2) ** 2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _capsule_sdf(pz, py, px, a, b, radius):
    """Distance to the segment a-b minus ``radius``; p components are arrays."""
    ab = b - a
    l2 = float(ab @ ab)
    t = ((pz - a[0]) * ab[0] + (py - a[1]) * ab[1] + (px - a[2]) * ab[2]) / l2
    t = np.clip(t, 0.0, 1.0)
    dz = pz - (a[0] + t * ab[0])
    dy = py - (a[1] + t * ab[1])
    dx = px - (a[2] + t * ab[2])
    return np.sqrt(dz * dz + dy * dy + dx * dx) - radius


# ---------------------------------------------------------------------------------------------
# cohort plan


def _check_scale(scale):
    if scale not in _SCALES:
        raise ValueError(f"scale must be one of {', '.join(_SCALES)}; got {scale!r}")


def _class_counts(n_patients):
    if n_patients == _PAPER_PATIENTS:
        return dict(PAPER_COUNTS)
    f = n_patients / _PAPER_PATIENTS
    counts = {k: int(round(v * f)) for k, v in PAPER_COUNTS.items()}
    if n_patients >= 4:
        counts = {k: max(1, v) for k, v in counts.items()}
    return counts


def cohort_plan(n_patients=29, *, seed=0):
    """Which polyps (size class, diameter, shape) each patient of a cohort has.

    For the default 29 patients the plan holds exactly the seed paper's 5 small (1-5 mm),
    12 medium (6-9 mm), 15 large (10-19 mm) and 21 mass (>= 20 mm) polyps; other cohort sizes
    scale these counts proportionally (at least one per class when ``n_patients >= 4``).
    Shapes follow the clinical mix (sessile ~50 %, pedunculated ~44 %, flat ~6 %; masses mostly
    sessile). Polyps are spread unevenly (some patients have none, at most 5 each).

    Parameters
    ----------
    n_patients : int
        Number of patients, >= 1.
    seed : int, keyword-only
        Cohort seed; every patient's and dataset's random stream derives from it.

    Returns
    -------
    plan : list of dict
        One entry per patient: ``patient_id`` ("P001"...), ``index`` (1-based), ``seed``,
        ``polyps`` (list of dicts ``polyp_id`` ("P001-01"), ``size_class``, ``diameter_mm``,
        ``shape`` in {"sessile", "pedunculated", "flat"}).

    Examples
    --------
    >>> plan = cohort_plan(29, seed=0)
    >>> sum(len(p["polyps"]) for p in plan)
    53
    """
    if isinstance(n_patients, bool) or not isinstance(n_patients, (int, np.integer)) or n_patients < 1:
        raise ValueError(f"n_patients must be a positive integer, got {n_patients!r}")
    n_patients = int(n_patients)
    rng = _rng(seed, 0)
    counts = _class_counts(n_patients)
    classes = [c for c in ("small", "medium", "large", "mass") for _ in range(counts[c])]
    n = len(classes)
    # shapes: masses mostly sessile; flat lesions among the non-masses
    shapes = ["sessile"] * n
    idx_mass = [i for i, c in enumerate(classes) if c == "mass"]
    idx_other = [i for i, c in enumerate(classes) if c != "mass"]
    n_flat = min(len(idx_other), int(round(0.06 * n)))
    n_ped = int(round(0.44 * n))
    n_ped_mass = min(len(idx_mass), int(round(0.15 * len(idx_mass))))
    n_ped_other = min(len(idx_other) - n_flat, n_ped - n_ped_mass)
    other = list(rng.permutation(idx_other))
    for i in other[:n_flat]:
        shapes[i] = "flat"
    for i in other[n_flat : n_flat + n_ped_other]:
        shapes[i] = "pedunculated"
    for i in list(rng.permutation(idx_mass))[:n_ped_mass]:
        shapes[i] = "pedunculated"
    diam = [float(rng.uniform(*SIZE_CLASSES[c])) for c in classes]
    for i, s in enumerate(shapes):
        if s == "flat":  # flat lesions are rarely large
            diam[i] = min(diam[i], 15.0)
    # overdispersed allocation: some patients none, a few several
    cap = 5
    if n > cap * n_patients:
        raise ValueError(f"{n} polyps do not fit {n_patients} patients at {cap} each")
    w = rng.gamma(1.2, size=n_patients)
    owner = np.empty(n, dtype=np.int64)
    load = np.zeros(n_patients, dtype=np.int64)
    for j in rng.permutation(n):
        p = w * (load < cap)
        k = int(rng.choice(n_patients, p=p / p.sum()))
        owner[j] = k
        load[k] += 1
    if n_patients >= 3 and (load > 0).all():
        # keep at least one polyp-free patient: move the lightest patient's polyps away
        k = int(np.argmin(load))
        for j in np.flatnonzero(owner == k):
            p = (w * (load < cap)).copy()
            p[k] = 0
            t = int(rng.choice(n_patients, p=p / p.sum()))
            owner[j] = t
            load[t] += 1
        load[k] = 0
    plan = []
    for k in range(n_patients):
        pid = f"P{k + 1:03d}"
        mine = sorted(np.flatnonzero(owner == k), key=lambda j: -diam[j])
        polyps = [
            {
                "polyp_id": f"{pid}-{m + 1:02d}",
                "size_class": classes[j],
                "diameter_mm": round(diam[j], 2),
                "shape": shapes[j],
            }
            for m, j in enumerate(mine)
        ]
        plan.append({"patient_id": pid, "index": k + 1, "seed": int(seed), "polyps": polyps})
    return plan


# ---------------------------------------------------------------------------------------------
# patient anatomy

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
    tan = _unit(np.gradient(c, axis=0))
    n1 = np.empty_like(tan)
    n1[0] = _perp_basis(tan[0])[0]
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


def _fold_height(fold_h, phi, phi0, arc, wamp=0.0, wfreq=0.0, wph=0.0):
    """Fold height over its arc: tapered ends, a crest that rises and falls (knobs)."""
    x = np.mod(phi - phi0, 2 * np.pi) / arc
    inside = (x > 0) & (x < 1)
    xc = np.clip(x, 0, 1)
    prof = np.sqrt(np.clip(np.sin(np.pi * xc), 0, 1)) * (1.0 + wamp * np.sin(wfreq * np.pi * xc + wph))
    return np.where(inside, fold_h * prof, 0.0)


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
    rng = _rng(seed, 1, index)
    paper = scale == "paper"

    # body: elliptic cross-section varying slowly along z
    if paper:
        ax = float(rng.uniform(140.0, 168.0))
        ay = ax * float(rng.uniform(0.68, 0.80))
        subq = float(rng.uniform(10.0, 25.0))
        muscle = float(rng.uniform(6.0, 10.0))
    else:
        ax = float(rng.uniform(54.0, 62.0))
        ay = ax * float(rng.uniform(0.78, 0.86))
        subq = float(rng.uniform(4.0, 7.0))
        muscle = float(rng.uniform(2.5, 4.0))
    body = {
        "ax": ax,
        "ay": ay,
        "subq_mm": subq,
        "muscle_mm": muscle,
        "wobble": float(rng.uniform(0.02, 0.05)),
        "wobble_len": float(rng.uniform(150, 300)),
        "wobble_phase": float(rng.uniform(0, 2 * np.pi)),
    }

    # colon centreline with clearance between loops; retry the perturbation if it fails
    course = _PAPER_COURSE if paper else _TEST_COURSE
    flip = 1.0 if (paper or rng.random() < 0.5) else -1.0
    wall_gap = 8.0 if paper else 7.0
    r_lo, r_hi = (12.0, 30.0) if paper else (12.0, 19.0)
    best = None
    for _attempt in range(25):
        jitter = rng.normal(0.0, 1.0, size=(len(course), 3))
        xs = flip * course[:, 0] * ax + jitter[:, 0] * (7.0 if paper else 2.5)
        ys = course[:, 1] * ay + jitter[:, 1] * (6.0 if paper else 2.0)
        zs = (course[:, 2] * 450.0 + 20.0 if paper else course[:, 2]) + jitter[:, 2] * (8.0 if paper else 2.0)
        ctrl = np.stack([zs, ys, xs], axis=1)
        s, c, t_at_s, chord = _resample_curve(ctrl)
        r_ctrl = course[:, 3] * float(rng.uniform(0.9, 1.1)) + rng.normal(0, 1.5, len(course))
        r = np.interp(t_at_s, chord, r_ctrl)
        # slow random variation of the calibre
        for _ in range(3):
            lam = float(rng.uniform(60, 200))
            r = r + float(rng.uniform(0.8, 2.0)) * np.sin(2 * np.pi * s / lam + rng.uniform(0, 2 * np.pi))
        r = ndimage.gaussian_filter1d(np.clip(r, r_lo, r_hi), 10.0 / _DS, mode="nearest")
        r, clearance = _limit_radius_by_clearance(s, c, r, wall_gap)
        # keep the colon inside the body, clear of the abdominal wall
        ell = np.sqrt((c[:, 2] / ax) ** 2 + (c[:, 1] / ay) ** 2)
        room = (1.0 - ell) * min(ax, ay) - subq - muscle - 4.0
        r = np.minimum(r, room)
        ok = r.min() >= r_lo - 0.5
        if best is None or r.min() > best[3].min():
            best = (s, c, t_at_s, r)
        if ok:
            break
    s, c, t_at_s, r = best
    r = np.maximum(r, r_lo)  # rarely, two loops then touch (as they do in real colons)
    tan, n1, n2 = _frames(c)
    length = float(s[-1])
    wall_mm = float(rng.uniform(1.5, 2.5))
    fat_band = float(rng.uniform(4.0, 9.0) if paper else rng.uniform(2.0, 4.0))

    # haustral folds: thin ridges every 20-40 mm over part of the circumference
    folds = []
    pos = float(rng.uniform(12.0, 30.0))
    k = 0
    while pos < length - 12.0:
        i = int(round(pos / _DS))
        tall = rng.random() < 0.25
        h = float(rng.uniform(8.0, 12.0) if tall else rng.uniform(3.0, 8.0))
        wamp = float(rng.uniform(0.0, 0.25))
        h = min(h, 0.45 * float(r[i])) / (1.0 + wamp)
        t = float(rng.uniform(1.5, 2.5) if tall else rng.uniform(2.0, 4.0))
        k += 1
        folds.append(
            {
                "fold_id": f"F{k:02d}",
                "s_mm": pos,
                "phi0": float(rng.uniform(0, 2 * np.pi)),
                "arc": float(np.deg2rad(rng.uniform(120.0, 270.0))),
                "height_mm": h,
                "thickness_mm": t,
                "wiggle": [wamp, float(rng.uniform(2.0, 5.0)), float(rng.uniform(0, 2 * np.pi))],
            }
        )
        pos += float(rng.uniform(20.0, 40.0))
    fold_s = np.array([f["s_mm"] for f in folds])

    def radial(i, phi):
        return math.cos(phi) * n1[i] + math.sin(phi) * n2[i]

    # polyps
    polyps = []
    margin = 25.0 if paper else 14.0
    for plan_p in patient["polyps"]:
        D, shape = float(plan_p["diameter_mm"]), plan_p["shape"]
        head_c = 0.45 * D  # pedunculated head: semi-axis along the stalk
        placed = spare = None
        for attempt in range(400):
            relax = min(1.7, 1.0 + attempt / 200.0)  # let a narrow colon take a big polyp after all
            on_fold = bool(folds) and D <= 15.0 and rng.random() < 0.25
            if on_fold:
                j = int(rng.integers(len(folds)))
                f = folds[j]
                phi = f["phi0"] + f["arc"] * float(rng.uniform(0.35, 0.65))
                s_p = f["s_mm"]
                i = int(round(s_p / _DS))
                base_depth = float(_fold_height(f["height_mm"], phi, f["phi0"], f["arc"], *f["wiggle"]))
            else:
                s_p = float(rng.uniform(margin, length - margin))
                i = int(round(s_p / _DS))
                phi = float(rng.uniform(0, 2 * np.pi))
                base_depth = 0.0
                if folds and D < 15.0:  # big lesions may swallow a fold
                    jn = int(np.argmin(np.abs(fold_s - s_p)))
                    if abs(fold_s[jn] - s_p) < folds[jn]["thickness_mm"] / 2 + D / 2 + 1.5:
                        continue
            if s_p < margin * 0.6 or s_p > length - margin * 0.6:
                continue
            room = float(r[i]) - base_depth
            if shape == "flat":
                h = float(rng.uniform(1.0, 2.5))
                stalk = 0.0
            elif shape == "sessile":
                ratio = float(np.clip(rng.normal(0.42, 0.12), 0.3, 0.8))
                if plan_p["size_class"] == "mass":
                    ratio = float(rng.uniform(0.3, 0.45))
                h = ratio * D
                stalk = 0.0
            else:
                stalk = float(rng.uniform(3.0, 10.0))
                h = stalk + 2 * head_c
            limit = 0.6 * room * relax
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
                    continue
            u = radial(i, phi)
            base = c[i] + u * (float(r[i]) - base_depth)
            gap = 4.0 if attempt < 300 else -0.2 * D  # crowded: synchronous lesions side by side
            clash = any(
                np.linalg.norm(base - np.array(q["base"])) < (D + q["diameter_mm"]) / 2 + gap for q in polyps
            )
            here = dict(
                s=s_p, phi=phi, base=base, normal=-u, h=h, stalk=stalk, on_fold=on_fold, head_c=head_c
            )
            if clash:
                spare = spare or here
                continue
            placed = here
            break
        placed = placed or spare  # a short test segment crowded with masses: let lesions touch
        if placed is None:
            raise ValueError(f"cannot place polyp {plan_p['polyp_id']} of {D:.1f} mm in this colon")
        n = placed["normal"]
        t1, t2 = _perp_basis(n)
        h, stalk = placed["h"], placed["stalk"]
        if shape == "pedunculated":
            centre = placed["base"] + n * (stalk + placed["head_c"])
            apex = placed["base"] + n * h
        else:
            centre = placed["base"] + n * (h / 2.0)
            apex = placed["base"] + n * h
        polyps.append(
            {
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
                "stalk_radius_mm": float(np.clip(0.22 * D, 1.2, 3.5)),
                "centre": centre.tolist(),
                "apex": apex.tolist(),
                "hu": float(np.clip(rng.normal(53.0, 24.0), 5.0, 110.0)),
                "bound_mm": float(h + D / 2 + 3.0),
                "lobules": _lobules(rng, shape, D, h),
            }
        )

    # diverticula: small air pockets through the wall, mostly in the sigmoid
    diverticula = []
    n_div = int(rng.integers(3, 11)) if paper else int(rng.integers(0, 3))
    for _ in range(n_div):
        for _ in range(50):
            s_d = (
                float(rng.uniform(0.15, 0.4) * length)
                if paper
                else float(rng.uniform(margin, length - margin))
            )
            i = int(round(s_d / _DS))
            phi = float(rng.uniform(0, 2 * np.pi))
            rd = float(rng.uniform(1.5, 4.0))
            u = radial(i, phi)
            centre = c[i] + u * (float(r[i]) + 0.5 * rd)
            if all(
                np.linalg.norm(centre - np.array(p["base"])) > rd + p["diameter_mm"] / 2 + 4 for p in polyps
            ):
                diverticula.append({"centre": centre.tolist(), "radius_mm": rd, "s_mm": s_d})
                break

    # fatty wall bumps the detector should not call polyps: ileocecal valve (paper), lipomas
    bumps = []
    wanted = [("ileocecal_valve", length - 45.0)] if paper else []
    wanted += [("lipoma", None)] * (int(rng.integers(0, 3)) if paper else int(rng.random() < 0.3))
    for kind, s_b in wanted:
        for _ in range(100):
            s_try = s_b if s_b is not None else float(rng.uniform(margin, length - margin))
            i = int(round(s_try / _DS))
            phi = float(rng.uniform(0, 2 * np.pi))
            D = float(rng.uniform(20, 28) if kind == "ileocecal_valve" else rng.uniform(6, 16))
            h = min(float(rng.uniform(0.3, 0.45)) * D, 0.5 * float(r[i]))
            u = radial(i, phi)
            base = c[i] + u * float(r[i])
            if any(
                np.linalg.norm(base - np.array(q["base"])) < (D + q["diameter_mm"]) / 2 + 3 for q in polyps
            ):
                continue
            n = -u
            t1, t2 = _perp_basis(n)
            bumps.append(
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
                    "hu": float(rng.uniform(-110, -70) if kind == "lipoma" else rng.uniform(-60, -20)),
                    "label": _L["fold"] if kind == "ileocecal_valve" else _L["fat"],
                }
            )
            break

    # other air the lumen segmentation must not take: small-bowel gas, lung bases (paper)
    tree = cKDTree(c)
    other_air = []
    n_sb = int(rng.integers(0, 3))
    for _ in range(n_sb):
        for _ in range(100):
            rad = np.array([rng.uniform(5, 10), rng.uniform(5, 12), rng.uniform(5, 12)]) * (
                1.6 if paper else 1.0
            )
            zc = float(rng.uniform(c[:, 0].min(), c[:, 0].max()))
            yc = float(rng.uniform(-0.6, 0.4) * ay)
            xc = float(rng.uniform(-0.6, 0.6) * ax)
            p = np.array([zc, yc, xc])
            dist, j = tree.query(p)
            ell = math.hypot(xc / ax, yc / ay)
            if (
                dist - r[j] - wall_mm - rad.max() > 6.0
                and (1 - ell) * min(ax, ay) > subq + muscle + rad.max() + 3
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

    # rectal tube at the rectal end (paper scale)
    tube = None
    if paper:
        tip = c[int(25 / _DS)]
        out = c[0] - tan[0] * 120.0
        tube = {
            "tip": tip.tolist(),
            "out": out.tolist(),
            "r_out_mm": 3.5,
            "r_in_mm": 2.0,
            "bulb_mm": 6.0,
            "hu": float(rng.uniform(80, 200)),
        }

    tissue = {
        "soft_hu": float(rng.uniform(35, 55)),
        "fat_hu": float(rng.uniform(-115, -85)),
        "wall_hu": float(rng.uniform(30, 50)),
        "muscle_hu": float(rng.uniform(45, 60)),
        "lung_hu": float(rng.uniform(-880, -820)),
        "fat_fraction": float(rng.uniform(0.3, 0.5)),
        "waves": [
            (
                [float(v) for v in _unit(rng.normal(size=3)) * 2 * np.pi / rng.uniform(25, 70)],
                float(rng.uniform(0, 2 * np.pi)),
            )
            for _ in range(6)
        ],
    }
    core = {
        "patient_id": patient["patient_id"],
        "index": index,
        "seed": seed,
        "scale": scale,
        "slice_mm": None if slice_mm is None else float(slice_mm),
        "body": body,
        "tissue": tissue,
        "centreline": {"s": s, "c": c, "tan": tan, "n1": n1, "n2": n2, "r": r},
        "length_mm": length,
        "wall_mm": wall_mm,
        "fat_band_mm": fat_band,
        "z_range_mm": [float((c[:, 0] - r).min()), top],
        "folds": folds,
        "polyps": polyps,
        "diverticula": diverticula,
        "other_air": other_air,
        "bumps": bumps,
        "rectal_tube": tube,
    }
    # what real CT has besides the colon, from its own stream (the colon and lesions above are
    # unchanged by it)
    rng_x = _rng(seed, 5, index)
    _thin_folds(folds, rng_x)
    core["extras"] = _anatomy_extras(core, rng_x)
    return core


# ---------------------------------------------------------------------------------------------
# what real CT has besides the colon: bone, metal, contrast-filled bladder, stomach gas


def _fib_sphere(n=48):
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    az = np.pi * (1.0 + 5**0.5) * i
    return np.stack([np.cos(polar), np.sin(polar) * np.sin(az), np.sin(polar) * np.cos(az)], axis=1)


_SPHERE = _fib_sphere()


def _prim_sdf(prim, qz, qy, qx):
    if prim["type"] == "column":  # elliptic cylinder along z between z0 and z1 (flat ends)
        f = _ellipsoid_sdf(qx - prim["x"], qy - prim["y"], np.zeros_like(qx), prim["rx"], prim["ry"], 1.0)
        return np.maximum(f, np.maximum(prim["z0"] - qz, qz - prim["z1"]))
    if prim["type"] == "ellipsoid":
        c, r = prim["c"], prim["r"]
        return _ellipsoid_sdf(qz - c[0], qy - c[1], qx - c[2], *r)
    return _capsule_sdf(qz, qy, qx, np.asarray(prim["a"]), np.asarray(prim["b"]), prim["r"])


def _prims_sdf(prims, qz, qy, qx):
    f = None
    for p in prims:
        g = _prim_sdf(p, qz, qy, qx)
        f = g if f is None else np.minimum(f, g)
    return f


def _parts_sdf(spec, prims, bx, qz, qy, qx, k0, k1):
    """Union of primitives on the box ``bx``, each evaluated on its own (smaller) box only."""
    f = np.full(qz[bx].shape, np.inf, dtype=np.float32)
    lo = np.array([s.start for s in bx])
    for p in prims:
        centre, bound = _bound([p])
        pb = _box(spec, centre, bound, k0, k1)
        if pb is None:
            continue
        a = np.maximum([s.start for s in pb], lo)
        b = np.minimum([s.stop for s in pb], [s.stop for s in bx])
        if np.any(b <= a):
            continue
        sub = tuple(slice(int(u), int(v)) for u, v in zip(a, b, strict=True))
        loc = tuple(slice(int(u - o), int(v - o)) for u, v, o in zip(a, b, lo, strict=True))
        f[loc] = np.minimum(f[loc], _prim_sdf(p, qz[sub], qy[sub], qx[sub]))
    return f


def _prim_points(prim):
    """Sample points of a primitive with the radius each stands for (for clearance tests)."""
    if prim["type"] == "column":  # its outline every 2 mm along z
        z = np.arange(prim["z0"], prim["z1"] + 2.0, 2.0)
        a = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
        zz = np.repeat(z, len(a))
        yy = prim["y"] + prim["ry"] * np.tile(np.sin(a), len(z))
        xx = prim["x"] + prim["rx"] * np.tile(np.cos(a), len(z))
        return np.stack([zz, yy, xx], axis=1), np.zeros(len(zz))
    if prim["type"] == "ellipsoid":
        c, r = np.asarray(prim["c"]), np.asarray(prim["r"])
        return np.vstack([c + _SPHERE * r, c]), np.r_[np.zeros(len(_SPHERE)), min(r)]
    a, b = np.asarray(prim["a"]), np.asarray(prim["b"])
    n = max(2, int(np.linalg.norm(b - a) / 2.0) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return a + t * (b - a), np.full(n, prim["r"])


def _bound(prims):
    pts, rad = zip(*(_prim_points(p) for p in prims), strict=True)
    pts, rad = np.vstack(pts), np.concatenate(rad)
    lo, hi = (pts - rad[:, None]).min(axis=0), (pts + rad[:, None]).max(axis=0)
    centre = (lo + hi) / 2
    return centre.tolist(), float(np.linalg.norm(hi - lo) / 2 + 1.0)


class _Room:
    """Clearance of new structures from the colon, the body outline and what is placed already."""

    def __init__(self, pat_core, margin):
        cl = pat_core["centreline"]
        self.tree = cKDTree(cl["c"])
        self.r = cl["r"] + pat_core["wall_mm"]
        self.body = pat_core["body"]
        self.margin = margin
        self.taken = []  # (points, radii) of placed structures

    def fits(self, prims, *, depth_mm, margin=None):
        m = self.margin if margin is None else margin
        pts, rad = zip(*(_prim_points(p) for p in prims), strict=True)
        pts, rad = np.vstack(pts), np.concatenate(rad)
        d, i = self.tree.query(pts)
        if np.min(d - self.r[i] - rad) < m:
            return False
        b = self.body
        shrink = 1.0 - b["wobble"]
        ell = np.sqrt((pts[:, 2] / (b["ax"] * shrink)) ** 2 + (pts[:, 1] / (b["ay"] * shrink)) ** 2)
        # depth under the outline along the ray from the body axis (0.9: the ray is not the normal)
        depth = 0.9 * np.hypot(pts[:, 1], pts[:, 2]) * (1.0 / np.maximum(ell, 1e-6) - 1.0)
        if np.min(depth - rad) < depth_mm:
            return False
        for tp, tr in self.taken:
            dd = np.linalg.norm(pts[:, None, :] - tp[None, :, :], axis=2)
            if np.min(dd - rad[:, None] - tr[None, :]) < 1.0:
                return False
        return True

    def take(self, prims):
        pts, rad = zip(*(_prim_points(p) for p in prims), strict=True)
        self.taken.append((np.vstack(pts), np.concatenate(rad)))


def _ell(c, r):
    return {"type": "ellipsoid", "c": [float(v) for v in c], "r": [float(v) for v in r]}


def _cap(a, b, r):
    return {"type": "capsule", "a": [float(v) for v in a], "b": [float(v) for v in b], "r": float(r)}


def _solid(kind, prims, *, label, cortex_mm, cortex_hu, marrow_hu, discs=None):
    centre, bound = _bound(prims)
    return {
        "kind": kind,
        "label": int(label),
        "parts": prims,
        "cortex_mm": float(cortex_mm),
        "cortex_hu": float(cortex_hu),
        "marrow_hu": float(marrow_hu),
        "discs": discs,
        "centre": centre,
        "bound_mm": bound,
    }


def _place_grid(room, make, *axes, depth_mm, margin=None):
    """The first ``make(*params)`` over the product of ``axes`` that fits; it is then taken."""
    for params in itertools.product(*axes):
        prims = make(*params)
        if prims and room.fits(prims, depth_mm=depth_mm, margin=margin):
            room.take(prims)
            return prims
    return None


def _place(room, make, tries, *, depth_mm, margin=None):
    """The first candidate ``make(k)`` (k = 0..tries-1) that fits; it is then taken."""
    for k in range(tries):
        prims = make(k)
        if prims and room.fits(prims, depth_mm=depth_mm, margin=margin):
            room.take(prims)
            return prims
    return None


def _anatomy_extras(core, rng):
    """Bones, a hip prosthesis (some patients), the bladder, stomach gas and an aorta with
    calcified plaques (paper scale), each clear of the colon by a few mm and inside the body.

    Attenuation (docs/phantom.md): vertebral cancellous bone 300-700 HU inside a 1000-1500 HU
    cortex, discs 70-100 HU; metal (CoCr/steel/Ti alloys) saturates the 12-bit scale (3071 HU);
    excreted iodinated contrast in the bladder 300-1000 HU; stomach gas above its fluid.
    """
    paper = core["scale"] == "paper"
    b = core["body"]
    ax, ay = b["ax"], b["ay"]
    k = 1.0 if paper else 0.4  # test scale: a body about 0.4 times the size
    cl = core["centreline"]
    zlo = float((cl["c"][:, 0] - cl["r"]).min())
    ztop = core["z_range_mm"][1]
    room = _Room(core, margin=(4.0 if paper else 2.5))
    for o in core["other_air"]:  # lungs and small-bowel gas are there already
        room.take([_ell(o["centre"], o["radii_mm"])])
    solids = []
    cortex_hu = float(rng.uniform(1000.0, 1500.0))
    marrow_hu = float(rng.uniform(300.0, 700.0))

    def bone(kind, prims, cortex_mm, marrow=None, discs=None):
        solids.append(
            _solid(
                kind,
                prims,
                label=_L["bone"],
                cortex_mm=cortex_mm,
                cortex_hu=cortex_hu,
                marrow_hu=marrow_hu if marrow is None else marrow,
                discs=discs,
            )
        )

    # vertebral column: an elliptic column behind the colon with discs every ~30 mm (paper)
    rx, ry = 20.0 * k, 16.0 * k
    depth_sub = b["subq_mm"] + b["muscle_mm"]
    zs = (zlo - 60.0 * k, ztop + 60.0 * k)
    ys = np.linspace(0.62 * ay, ay - depth_sub - ry - 1.0, 3)

    def column(dz, y):  # the lumbar column, starting higher where the rectum lies in front of it
        return [
            {"type": "column", "z0": zs[0] + dz, "z1": zs[1], "y": float(y), "x": 0.0, "ry": ry, "rx": rx}
        ]

    col = _place_grid(room, column, np.arange(0.0, 260.0 * k, 20.0 * k), ys, depth_mm=0.0)
    spine = None
    if col is not None:
        period = 30.0 * k
        discs = {"z0": float(rng.uniform(0, period)), "period": period, "thick": 8.0 * k, "hu": 85.0}
        bone("vertebral_body", col, 1.5 * k + 0.6, discs=discs)
        spine = {"y": col[0]["y"], "ry": ry, "rx": rx}

    # femoral heads and necks low in the pelvis, iliac wings above them
    z_f = zlo + (-10.0 if paper else -14.0)
    r_f = 23.0 * k
    heads = {}
    for side in (-1.0, 1.0):

        def head(j, side=side):
            x = side * (0.5 + 0.04 * (j % 4)) * ax
            z = z_f - 8.0 * k * (j // 4)
            c = np.array([z, 0.05 * ay, x])
            neck_end = c + np.array([-30.0 * k, 0.0, side * 25.0 * k])
            return [
                _ell(c, [r_f, r_f, r_f]),
                _cap(c, neck_end, 14.0 * k),
                _cap(neck_end, neck_end - [200.0 * k, 0, 0], 13.0 * k),
            ]

        got = _place(room, head, 12, depth_mm=b["subq_mm"])
        if got is not None:
            heads[side] = got
    for side in (-1.0, 1.0):

        def ilium(s, dz, xf, yf, side=side):
            rz = 50.0 * k * s
            c = np.array([z_f + r_f + rz - dz * k, yf * ay, side * xf * ax])
            return [_ell(c, [rz, 0.38 * ay * s, 8.0 * k + 1.0])]

        got = _place_grid(
            room,
            ilium,
            (1.0, 0.8, 0.6, 0.45),
            (0.0, 20.0, 40.0),
            (0.6, 0.7, 0.8),
            (0.25, 0.45, 0.6),
            depth_mm=depth_sub,
        )
        if got is not None:
            bone("ilium", got, 1.2 * k + 0.6)

    # a metal hip prosthesis (a quarter of patients) replaces one femoral head
    prosthesis = None
    if heads and rng.random() < 0.25:
        side = float(rng.choice(sorted(heads)))
        h = heads.pop(side)
        c, neck, shaft = h
        metal = [
            _ell(c["c"], [0.9 * r_f] * 3),
            _cap(c["c"], neck["b"], 6.0 * k + 0.5),
            _cap(neck["b"], np.asarray(neck["b"]) - [150.0 * k, 0, 0], 5.0 * k + 0.5),
        ]
        bone("femur", [shaft], 2.0 * k + 0.3, marrow=float(rng.uniform(-60, 40)))
        centre, bound = _bound(metal)
        prosthesis = {
            "kind": "hip_prosthesis",
            "side": side,
            "parts": metal,
            "hu": 12000.0,  # steel or CoCr on an extended scale; the 12-bit image saturates at 3071
            "centre": centre,
            "bound_mm": bound,
        }
    for _side, h in sorted(heads.items()):
        bone("femoral_head", h, 1.5 * k + 0.6)

    # lower ribs round the upper abdomen, in the muscle layer, running down towards the front
    ribs = 5 if paper else 2
    r_rib = 4.5 * k + 0.4
    for i in range(ribs):
        z_post = ztop + (10.0 - 25.0 * i) * k
        for side in (-1.0, 1.0):
            th = np.deg2rad(np.linspace(110.0, 220.0, 8))  # from beside the spine round the flank
            depth = b["subq_mm"] + 0.5 * b["muscle_mm"]
            rr_x, rr_y = ax - depth, ay - depth
            pts = np.stack(
                [
                    z_post - 25.0 * k * (th - th[0]) / (th[-1] - th[0]),
                    rr_y * np.sin(th),
                    side * rr_x * -np.cos(th),
                ],
                axis=1,
            )
            prims = [_cap(pts[j], pts[j + 1], r_rib) for j in range(len(pts) - 1)]
            if room.fits(prims, depth_mm=-r_rib - 1.0):
                room.take(prims)
                bone("rib", prims, 0.8 * k + 0.3, marrow=float(rng.uniform(250, 400)))

    # bladder (contrast-filled in most patients: excreted iodine), in front, low in the pelvis
    def bladder(s, dz, yf):
        c = [z_f + dz * k, yf * ay, 0.0]
        return [_ell(c, np.array([32.0, 26.0, 36.0]) * k * s)]

    got = _place_grid(
        room, bladder, (1.0, 0.85, 0.7, 0.55), (15.0, 25.0, 5.0), (-0.35, -0.45, -0.25), depth_mm=depth_sub
    )
    bladder_spec = None
    if got is not None:
        contrast = bool(rng.random() < 0.75)
        bladder_spec = {
            "centre": got[0]["c"],
            "radii_mm": got[0]["r"],
            "wall_mm": 2.5 * k + 0.5,
            "contrast": contrast,
            "hu": float(rng.uniform(300.0, 1000.0) if contrast else rng.uniform(5.0, 15.0)),
        }

    # stomach (paper: under the left lung base; test: when it fits): gas over fluid
    def stomach(s, dz, xf, yf):
        return [_ell([ztop - dz * k, yf * ay, xf * ax], np.array([45.0, 35.0, 45.0]) * k * s)]

    wanted = paper or rng.random() < 0.5
    grid = ((1.0, 0.75, 0.5, 0.35), (0.0, 20.0, 40.0, 60.0), (0.3, 0.15, 0.45, -0.3), (-0.35, -0.15, 0.05))
    got = _place_grid(room, stomach, *grid, depth_mm=depth_sub) if wanted else None
    stomach_spec = None
    if got is not None:
        stomach_spec = {
            "centre": got[0]["c"],
            "radii_mm": got[0]["r"],
            "wall_mm": 3.0 * k + 0.5,
            "gas_fraction": float(rng.uniform(0.3, 0.6)),
            "fluid_hu": float(rng.uniform(5.0, 30.0)),
        }

    # abdominal aorta with calcified plaques (paper scale)
    aorta = None
    if paper:
        y0 = spine["y"] - spine["ry"] - 14.0 if spine is not None else 0.3 * ay

        def vessel(dz, dy, xf):
            y_a = y0 - dy
            return [_cap([zlo + 120.0 + dz, y_a, xf * ax], [ztop + 40.0, y_a, xf * ax], 11.0)]

        got = _place_grid(
            room, vessel, np.arange(0.0, 200.0, 25.0), (0.0, 10.0, 20.0), (0.1, 0.0, -0.1), depth_mm=depth_sub
        )
        if got is not None:
            aorta = {"parts": got, "hu": float(rng.uniform(35, 50))}
            a, bb = np.asarray(got[0]["a"]), np.asarray(got[0]["b"])
            for _ in range(int(rng.integers(3, 9))):
                t = float(rng.uniform(0.0, 0.6))
                ang = float(rng.uniform(0, 2 * np.pi))
                c = a + t * (bb - a) + 10.5 * np.array([0.0, math.sin(ang), math.cos(ang)])
                rc = float(rng.uniform(1.5, 3.0))
                solids.append(
                    _solid(
                        "calcification",
                        [_ell(c, [rc * 1.5, rc, rc])],
                        label=_L["calcification"],
                        cortex_mm=0.0,
                        cortex_hu=float(rng.uniform(500, 1000)),
                        marrow_hu=0.0,
                    )
                )
    return {
        "solids": solids,
        "prosthesis": prosthesis,
        "bladder": bladder_spec,
        "stomach": stomach_spec,
        "aorta": aorta,
        "spine": spine,
    }


def _thin_folds(folds, rng):
    """A third of the folds thin (1-2 mm) and tilted up to 30 deg off the cross-section, so that
    they cross thick slices obliquely (drawn after the polyps: their placement is unchanged)."""
    for f in folds:
        thin = rng.random() < 0.35
        t, tilt, az = (
            float(rng.uniform(1.0, 2.0)),
            float(rng.uniform(0.15, 0.5)),
            float(rng.uniform(0, 2 * np.pi)),
        )
        if thin:
            f["thickness_mm"] = t
            f["tilt"] = [tilt, az]
        else:
            f["tilt"] = [0.0, 0.0]


def _dataset_extras(spec, rng):
    """Per scan: the table under the body, the reconstruction field of view, metal streaks."""
    pat = spec["patient"]
    b = pat["body"]
    paper = pat["scale"] == "paper"
    nz, ny, nx = spec["shape"]
    dz, dy, dx = spec["spacing"]
    oz, oy, ox = spec["origin"]
    R = np.asarray(spec["transform"]["R"])
    theta = math.atan2(R[2, 1], R[1, 1])
    half_y = math.hypot(b["ay"] * math.cos(theta), b["ax"] * math.sin(theta)) * (1.0 + b["wobble"])
    top = spec["transform"]["pivot_ds"][1] + half_y + float(rng.uniform(0.5, 2.0))
    thick = float(rng.uniform(40.0, 60.0) if paper else rng.uniform(8.0, 12.0))
    table = {
        "top_y_mm": float(top),
        "thick_mm": thick,
        "shell_mm": 2.0 if paper else 1.5,
        "shell_hu": float(rng.uniform(150.0, 300.0)),
        "core_hu": float(rng.uniform(-960.0, -900.0)),
    }
    cy, cx = oy + (ny - 1) / 2 * dy, ox + (nx - 1) / 2 * dx
    half = min(ny * dy, nx * dx) / 2
    u = rng.random()
    fov = None
    if u < 0.6:  # padded outside the reconstruction circle; a third of these truncate the body
        radius = half if u < 0.4 else float(rng.uniform(0.9, 0.97)) * b["ax"]
        fov = {
            "centre_yx": [cy, cx],
            "radius_mm": float(radius),
            "pad_hu": float(rng.choice([-3024.0, -2000.0])),
        }
    streaks = None
    pro = pat["extras"]["prosthesis"]
    if pro is not None:
        pts = to_dataset_frame(spec, np.vstack([_prim_points(p)[0] for p in pro["parts"]]))
        c = to_dataset_frame(spec, pro["parts"][0]["c"])[0]
        n = int(rng.integers(4, 8))
        streaks = {
            "centre_yx": [float(c[1]), float(c[2])],
            "z_range_mm": [float(pts[:, 0].min()), float(pts[:, 0].max())],
            "angles": [float(v) for v in rng.uniform(0, np.pi, n)],
            "amps": [float(v) for v in rng.uniform(300.0, 900.0, n) * rng.choice([-1.0, 1.0], n)],
            "width_mm": float(rng.uniform(0.8, 1.5)),
            "decay_mm": 60.0 if paper else 20.0,
        }
    return {"table": table, "fov": fov, "streaks": streaks}


def _fov_outside(spec):
    fov = spec["extras"]["fov"]
    if fov is None:
        return None
    _, ny, nx = spec["shape"]
    _, dy, dx = spec["spacing"]
    _, oy, ox = spec["origin"]
    y = oy + dy * np.arange(ny)[:, None] - fov["centre_yx"][0]
    x = ox + dx * np.arange(nx)[None, :] - fov["centre_yx"][1]
    return (y * y + x * x) > fov["radius_mm"] ** 2


def _render_extras(spec, hu, lab, qz, qy, qx, py, px, pz, k0, k1, w):
    """Solids, prosthesis, bladder, stomach, aorta on their boxes (after the colon), in place."""
    pat = spec["patient"]
    ex = pat["extras"]
    if ex["aorta"] is not None:
        a = ex["aorta"]
        c, bound = _bound(a["parts"])
        bx = _box(spec, c, bound, k0, k1)
        if bx is not None:
            f = _prims_sdf(a["parts"], qz[bx], qy[bx], qx[bx])
            hu[bx] = _lerp(hu[bx], a["hu"], _ramp(f, w))
            lab[bx][f < 0] = _L["body"]
    for s in ex["solids"]:
        bx = _box(spec, s["centre"], s["bound_mm"], k0, k1)
        if bx is None:
            continue
        f = _parts_sdf(spec, s["parts"], bx, qz, qy, qx, k0, k1)
        sub_hu = _lerp(hu[bx], s["cortex_hu"], _ramp(f, w))
        if s["cortex_mm"] > 0:
            sub_hu = _lerp(sub_hu, s["marrow_hu"], _ramp(f + s["cortex_mm"], w))
        sub_lab = lab[bx]
        sub_lab[f < 0] = s["label"]
        d = s["discs"]
        if d is not None:
            ph = np.mod(qz[bx] - d["z0"], d["period"]) - d["period"] / 2
            disc = np.clip(0.5 - (np.abs(ph) - d["thick"] / 2) / w, 0.0, 1.0)
            sub_hu = _lerp(sub_hu, d["hu"], (disc * _ramp(f, w)).astype(np.float32))
            sub_lab[(f < 0) & (disc > 0.5)] = _L["body"]
        hu[bx] = sub_hu
    pro = ex["prosthesis"]
    if pro is not None:
        bx = _box(spec, pro["centre"], pro["bound_mm"], k0, k1)
        if bx is not None:
            f = _prims_sdf(pro["parts"], qz[bx], qy[bx], qx[bx])
            hu[bx] = _lerp(hu[bx], pro["hu"], _ramp(f, w))
            lab[bx][f < 0] = _L["metal"]
    bl = ex["bladder"]
    if bl is not None:
        bx = _box(spec, bl["centre"], max(bl["radii_mm"]) + 3.0, k0, k1)
        if bx is not None:
            c, r = bl["centre"], bl["radii_mm"]
            f = _ellipsoid_sdf(qz[bx] - c[0], qy[bx] - c[1], qx[bx] - c[2], *r)
            hu[bx] = _lerp(hu[bx], pat["tissue"]["muscle_hu"], _ramp(f, w))
            hu[bx] = _lerp(hu[bx], bl["hu"], _ramp(f + bl["wall_mm"], w))
            sub = lab[bx]
            sub[f < 0] = _L["body"]
            sub[f + bl["wall_mm"] < 0] = _L["bladder"]
    st = ex["stomach"]
    if st is not None:
        bx = _box(spec, st["centre"], max(st["radii_mm"]) + 3.0, k0, k1)
        if bx is not None:
            c, r = st["centre"], st["radii_mm"]
            f = _ellipsoid_sdf(qz[bx] - c[0], qy[bx] - c[1], qx[bx] - c[2], *r)
            level = spec["stomach_level_y_mm"]
            gas = _ramp(py[bx] - level, w)  # gas above the level (smaller y: away from the table)
            content = _lerp(np.float32(st["fluid_hu"]), np.float32(spec["air_hu"]), gas)
            hu[bx] = _lerp(hu[bx], pat["tissue"]["wall_hu"], _ramp(f, w))
            hu[bx] = _lerp(hu[bx], content, _ramp(f + st["wall_mm"], w))
            sub = lab[bx]
            sub[f < 0] = _L["body"]
            sub[(f + st["wall_mm"] < 0) & (py[bx] < level)] = _L["stomach_gas"]
    sk = spec["extras"]["streaks"]
    if sk is not None:
        z0, z1 = sk["z_range_mm"]
        zf = np.clip(1.0 - np.maximum(z0 - pz[:, 0, 0], pz[:, 0, 0] - z1) / 3.0, 0.0, 1.0)  # 3 mm taper
        ks = np.flatnonzero(zf > 0)
        if len(ks):
            # the pattern is the same in every slice (the metal's axis is close to z): once in 2-D
            yy = py[0, :, :1] - np.float32(sk["centre_yx"][0])
            xx = px[0, :1, :] - np.float32(sk["centre_yx"][1])
            rho = np.sqrt(yy * yy + xx * xx)
            s2 = np.zeros(rho.shape, dtype=np.float32)
            for ang, amp in zip(sk["angles"], sk["amps"], strict=True):
                dline = np.float32(-math.sin(ang)) * yy + np.float32(math.cos(ang)) * xx
                s2 += np.float32(amp) * np.exp(-0.5 * (dline / np.float32(sk["width_mm"])) ** 2)
            s2 *= np.exp(-rho / np.float32(sk["decay_mm"]))
            sub, sl = hu[ks], lab[ks]
            # streaks in tissue only (not in the gas, not in the metal): a reconstruction artefact
            tissue = (sub > -500.0) & (sl != _L["metal"])
            hu[ks] = np.where(tissue, sub + s2[None] * zf[ks, None, None].astype(np.float32), sub)


def _render_table(spec, hu, lab, py, body_out):
    t = spec["extras"]["table"]
    d = py - t["top_y_mm"]
    shell = ((d >= 0) & (d < t["shell_mm"])) | ((d >= t["thick_mm"] - t["shell_mm"]) & (d < t["thick_mm"]))
    core = (d >= t["shell_mm"]) & (d < t["thick_mm"] - t["shell_mm"])
    shell = shell & body_out
    core = core & body_out
    hu[shell] = t["shell_hu"]
    hu[core] = t["core_hu"]
    lab[shell | core] = _L["table"]


# ---------------------------------------------------------------------------------------------
# datasets: acquisition, position, fluid, stool


def to_dataset_frame(spec, q):
    """Anatomy-frame points (N, 3) mm -> the dataset's physical frame (N, 3) mm."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    t = spec["transform"]
    R, piv, piv_ds = np.asarray(t["R"]), np.asarray(t["pivot"]), np.asarray(t["pivot_ds"])
    p0 = (q - piv) @ R.T + piv_ds
    p = p0.copy()
    for _ in range(
        30 if t["deform"] else 0
    ):  # p = p0 + D(p): a contraction, the displacement is smooth and small
        p = p0 + _displacement(t["deform"], p[:, 0], p[:, 1], p[:, 2]).T
    return p


def to_anatomy_frame(spec, p):
    """Dataset-frame points (N, 3) mm -> anatomy frame (N, 3) mm."""
    p = np.atleast_2d(np.asarray(p, dtype=np.float64))
    z, y, x = _anatomy_coords(spec, p[:, 0], p[:, 1], p[:, 2])
    return np.stack([z, y, x], axis=1)


def _displacement(deform, pz, py, px):
    out = []
    for comp in deform:
        v = 0.0
        for amp, w, ph in comp:
            v = v + amp * np.sin(w[0] * pz + w[1] * py + w[2] * px + ph)
        out.append(v + 0.0 * pz)
    return np.stack(out)


def _anatomy_coords(spec, pz, py, px):
    t = spec["transform"]
    if t["deform"]:
        d = _displacement(t["deform"], pz, py, px)
        pz, py, px = pz - d[0], py - d[1], px - d[2]
    R = [[float(v) for v in row] for row in t["R"]]  # python floats keep float32 grids float32
    a = [float(v) for v in t["pivot_ds"]]
    b = [float(v) for v in t["pivot"]]
    vz, vy, vx = pz - a[0], py - a[1], px - a[2]
    # q = R^T v + pivot, written out per element (no BLAS: slab-independent rounding)
    qz = R[0][0] * vz + R[1][0] * vy + R[2][0] * vx + b[0]
    qy = R[0][1] * vz + R[1][1] * vy + R[2][1] * vx + b[1]
    qx = R[0][2] * vz + R[1][2] * vy + R[2][2] * vx + b[2]
    return qz, qy, qx


def _acquisition(pat, rng):
    b = pat["body"]
    if pat["scale"] == "paper":
        lo = max(0.6, (2 * b["ax"] + 40.0) / 512.0)
        dyx = float(np.round(rng.uniform(lo, max(lo, 0.9)), 3))
        dz = float(np.round(rng.uniform(1.0, 1.5), 2))
        ny = nx = 512
        zlen = max(float(rng.uniform(440.0, 490.0)), pat["z_range_mm"][1] + 30.0)
        if pat.get("slice_mm") is None:
            nz = int(np.clip(round(zlen / dz), 300, 450))
        else:  # a fixed reconstruction interval: as many slices as the coverage needs (thin slices, more)
            dz = pat["slice_mm"]
            nz = int(np.clip(round(zlen / dz), 160, 1000))
    else:
        dyx = float(np.round(rng.uniform(1.0, 1.3), 3))
        nx = int(np.clip(math.ceil((2 * b["ax"] + 24.0) / dyx), 96, 128))
        dyx = max(dyx, (2 * b["ax"] + 16.0) / nx)
        ny = nx
        dz = float(np.round(rng.uniform(1.0, 1.5), 2))
        zlen = max(float(rng.uniform(84.0, 95.0)), pat["z_range_mm"][1] + 10.0) + _TEST_PELVIS_MM
        if pat.get("slice_mm") is None:
            nz = int(np.clip(math.ceil(zlen / dz), 64, 112))
        else:
            dz = pat["slice_mm"]
            nz = int(np.clip(math.ceil(zlen / dz), 32, 400))
    return {
        "shape": [nz, ny, nx],
        "spacing": [dz, dyx, dyx],
        "psf_mm": float(np.round(rng.uniform(0.6, 1.0), 3)),
        "noise_hu": {
            "air": float(np.round(rng.uniform(15.0, 25.0), 1)),
            "tissue": float(np.round(rng.uniform(28.0, 40.0), 1)),
        },
        "noise_corr_vox": float(rng.uniform(0.4, 0.7)),
    }


def _pos_index(position):
    if position not in _POSITIONS:
        raise ValueError(f"position must be 'supine' or 'prone', got {position!r}")
    return _POSITIONS.index(position)


def _dataset_core(pat, position):
    pi = _pos_index(position)
    rng = _rng(pat["seed"], 2, pat["index"], pi)
    acq = _acquisition(pat, rng)
    nz, ny, nx = acq["shape"]
    dz, dy, dx = acq["spacing"]
    paper = pat["scale"] == "paper"
    zmid = 0.5 * (pat["z_range_mm"][0] + pat["z_range_mm"][1])
    if position == "supine":
        R = np.eye(3)
        shift = np.zeros(3)
        deform = []
    else:
        # prone: turned ~180 deg about the long axis, tilted, slid on the table, deformed
        R = _rotation(np.pi + rng.uniform(-0.12, 0.12), rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05))
        shift = np.array([rng.uniform(-6, 6), rng.uniform(-5, 5), rng.uniform(-5, 5)])
        lam = (120.0, 250.0) if paper else (60.0, 120.0)
        deform = [
            [
                (
                    float(rng.uniform(0.8, 1.6)),
                    [float(v) for v in _unit(rng.normal(size=3)) * 2 * np.pi / rng.uniform(*lam)],
                    float(rng.uniform(0, 2 * np.pi)),
                )
                for _ in range(2)
            ]
            for _ in range(3)
        ]
    pivot = np.array([zmid, 0.0, 0.0])
    pivot_ds = pivot + shift
    # z range of the scan: the colon fits, the body is centred in the field of view
    below = 0.0 if paper else _TEST_PELVIS_MM
    origin = [
        float(np.round(pivot_ds[0] - zmid - below, 3)),
        float(np.round(-(ny - 1) / 2 * dy + rng.uniform(-3, 3), 3)),
        float(np.round(-(nx - 1) / 2 * dx + rng.uniform(-3, 3), 3)),
    ]
    spec = {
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
        "tagged": bool(rng.random() < 0.5),
    }
    spec["air_hu"] = float(rng.uniform(-1005.0, -990.0))
    spec["fluid_hu"] = float(rng.uniform(350.0, 900.0)) if spec["tagged"] else float(rng.uniform(2.0, 18.0))

    # gravity (+y in the scanner) seen in the anatomy frame
    g_anat = R.T @ np.array([0.0, 1.0, 0.0])
    # pedunculated heads swing on their stalks towards gravity (up to ~30 deg)
    pose = {}
    for p in pat["polyps"]:
        n = np.asarray(p["normal"])
        axis = n
        if p["shape"] == "pedunculated":
            g_perp = g_anat - (g_anat @ n) * n
            axis = _unit(n + 0.6 * g_perp)
        t1, t2 = _perp_basis(axis)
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
    spec["polyp_pose"] = pose
    cl = pat["centreline"]
    c_ds = to_dataset_frame(spec, cl["c"])
    tan_ds = cl["tan"] @ R.T
    bottom = c_ds[:, 1] + cl["r"] * np.sqrt(np.clip(1 - tan_ds[:, 1] ** 2, 0, 1))
    # fluid pools at the colon's low points (largest y), flat level, extent where the lumen dips below it
    pools = []
    n_pools = int(rng.integers(2, 6)) if paper else int(rng.choice([0, 1, 1, 2]))
    max_len = 250.0 if paper else 70.0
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
        depth = float(rng.uniform(0.15, 0.45)) * 2 * float(cl["r"][i])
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
    spec["pools"] = pools

    # stool balls on the dependent wall
    stool = []
    n_stool = int(rng.integers(6, 16)) if paper else int(rng.integers(1, 4))
    margin = 20.0 if paper else 12.0
    for k in range(n_stool):
        for _ in range(300):
            s_st = float(rng.uniform(margin, pat["length_mm"] - margin))
            i = int(round(s_st / _DS))
            gx, gy = g_anat @ cl["n1"][i], g_anat @ cl["n2"][i]
            phi = math.atan2(gy, gx) + float(rng.normal(0.0, 0.4))
            u = math.cos(phi) * cl["n1"][i] + math.sin(phi) * cl["n2"][i]
            D = float(rng.uniform(4.0, 15.0))
            D = min(D, 0.9 * float(cl["r"][i]))
            R_s = D / 2
            centre = cl["c"][i] + u * (float(cl["r"][i]) - 0.6 * R_s)
            if any(
                np.linalg.norm(centre - np.array(p["base"])) < R_s + p["bound_mm"] + 2 for p in pat["polyps"]
            ):
                continue
            if any(np.linalg.norm(centre - np.array(o["centre"])) < R_s + o["radius_mm"] + 2 for o in stool):
                continue
            lobes = [
                ([float(v) for v in _unit(rng.normal(size=3))], float(rng.uniform(-0.25, 0.3)))
                for _ in range(4)
            ]
            pockets = []
            for _ in range(int(rng.integers(1, 4))):
                off = _unit(rng.normal(size=3)) * R_s * float(rng.uniform(0.0, 0.45))
                pockets.append(([float(v) for v in centre + off], float(rng.uniform(0.8, 0.3 * R_s + 0.8))))
            tagged = spec["tagged"] and rng.random() < 0.5
            stool.append(
                {
                    "stool_id": f"{pat['patient_id']}-S{k + 1:02d}",
                    "centre": centre.tolist(),
                    "radius_mm": R_s,
                    "diameter_mm": D,
                    "lobes": lobes,
                    "pockets": pockets,
                    "tagged": bool(tagged),
                    "s_mm": s_st,
                    "hu": float(rng.uniform(400, 900) if tagged else rng.uniform(-60, 30)),
                }
            )
            break
    spec["stool"] = stool
    # table, field of view, metal streaks: their own stream (the draws above are unchanged)
    spec["extras"] = _dataset_extras(spec, _rng(pat["seed"], 4, pat["index"], pi))
    st = pat["extras"]["stomach"]
    if st is not None:  # stomach gas rises away from the table (smaller y), over its fluid
        c = to_dataset_frame(spec, st["centre"])[0]
        theta = math.atan2(R[2, 1], R[1, 1])
        ry = math.hypot(st["radii_mm"][1] * math.cos(theta), st["radii_mm"][2] * math.sin(theta))
        spec["stomach_level_y_mm"] = float(c[1] - ry + 2.0 * ry * st["gas_fraction"])
    return spec


def _submerged(spec, polyp):
    s_mm = polyp["s_mm"]
    p = to_dataset_frame(spec, spec["polyp_pose"][polyp["polyp_id"]]["apex"])[0]
    for pool in spec["pools"]:
        a, b = pool["s_range_mm"]
        if a <= s_mm <= b and p[1] > pool["level_y_mm"] - 1.0:
            return True
    return False


def dataset_spec(patient, position):
    """One scan of a patient: acquisition, rigid+deformable pose, fluid pools, stool.

    Parameters
    ----------
    patient : dict
        From :func:`patient_spec`.
    position : {"supine", "prone"}
        The dataset's random stream derives from the patient's seed, index and position, so a
        dataset can be rebuilt alone.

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
    spec = _dataset_core(patient, position)
    if position == "prone" and spec["pools"] and patient["polyps"]:
        sup = _dataset_core(patient, "supine")
        wet_sup = [_submerged(sup, p) for p in patient["polyps"]]
        keep = []
        for pool in spec["pools"]:
            trial = dict(spec, pools=[pool])
            if not any(w and _submerged(trial, p) for w, p in zip(wet_sup, patient["polyps"], strict=True)):
                keep.append(pool)
        spec["pools"] = keep
    return spec


# ---------------------------------------------------------------------------------------------
# rendering


def halo_slices(spec):
    """Slices of context each side a slab needs for the point-spread function."""
    sig = spec["acquisition"]["psf_mm"] / spec["spacing"][0]
    return int(math.ceil(4.0 * sig)) + 1


def _stool_sdf(st, qz, qy, qx):
    c = st["centre"]
    vz, vy, vx = qz - c[0], qy - c[1], qx - c[2]
    rho = np.sqrt(vz * vz + vy * vy + vx * vx)
    inv = 1.0 / np.maximum(rho, 1e-6)
    scale = 1.0
    for e, a in st["lobes"]:
        cosang = (vz * e[0] + vy * e[1] + vx * e[2]) * inv
        scale = scale + a * np.exp((cosang - 1.0) / 0.3)
    return (rho - st["radius_mm"] * scale) / 1.3  # /1.3: keep it roughly Lipschitz-1


def _polyp_sdf(p, qz, qy, qx, pose=None):
    b = [float(v) for v in p["base"]]
    if pose is not None:
        n, t1, t2 = ([float(v) for v in pose[k]] for k in ("axis", "t1", "t2"))
    else:
        n, t1, t2 = ([float(v) for v in p[k]] for k in ("normal", "t1", "t2"))
    D = p["diameter_mm"]
    vz, vy, vx = qz - b[0], qy - b[1], qx - b[2]
    w = vz * n[0] + vy * n[1] + vx * n[2]
    u = vz * t1[0] + vy * t1[1] + vx * t1[2]
    v = vz * t2[0] + vy * t2[1] + vx * t2[2]
    if p["shape"] == "pedunculated":
        hc = p["stalk_mm"] + p["head_c_mm"]
        head = _ellipsoid_sdf(u, v, w - hc, D / 2, D / 2, p["head_c_mm"])
        stalk = _capsule_sdf(w, u, v, np.array([-2.0, 0, 0]), np.array([hc, 0, 0]), p["stalk_radius_mm"])
        return np.minimum(head, stalk)
    # cap of an ellipsoid: height h above the wall plane, footprint diameter D on it
    h = p["height_mm"]
    e = 0.5 * h
    cc = h + e
    a = (D / 2) / math.sqrt(1 - (e / cc) ** 2)
    f = _ellipsoid_sdf(u, v, w + e, a, a, cc)
    for lu, lv, lr in p.get("lobules", ()):
        # a lobule: a ball centred half its radius under the cap's surface
        lw = _cap_height(lu, lv, a, cc, e) - 0.5 * lr
        f = np.minimum(f, np.sqrt((u - lu) ** 2 + (v - lv) ** 2 + (w - lw) ** 2) - lr)
    return f


def _cap_height(u, v, a, cc, e):
    """Height above the wall plane of the ellipsoid cap at footprint point (u, v)."""
    t = max(0.0, 1.0 - (u * u + v * v) / (a * a))
    return cc * math.sqrt(t) - e


def _lobules(rng, shape, D, h):
    """Surface lobulation of large sessile polyps and masses, as (u, v, radius) in mm.

    Real polyps of 10 mm and more, and masses above all, are lobulated rather than smooth domes
    (a smooth 20 mm dome of height 6 mm curves at H = -0.09 mm^-1, outside the paper's window,
    while the paper's kernel and patch methods found 20 of 21 masses). Each lobule protrudes by
    half its radius (at most 3 mm, inside the polyp's render bound).
    """
    if shape != "sessile" or D < 10.0:
        return []
    n = int(rng.integers(4, 9)) if D >= 20.0 else int(rng.integers(1, 4))
    out = []
    for _ in range(n):
        r = float(np.clip(rng.uniform(0.12, 0.22) * D, 2.5, 6.0))
        rho = float(rng.uniform(0.0, 0.32)) * D
        ang = float(rng.uniform(0.0, 2 * math.pi))
        out.append([rho * math.cos(ang), rho * math.sin(ang), r])
    return out


def _box(spec, centre_anat, radius, k0, k1):
    """Index box (slab-relative z, y, x slices) around an anatomy-frame sphere, or None."""
    p = to_dataset_frame(spec, centre_anat)[0]
    sp = np.asarray(spec["spacing"])
    org = np.asarray(spec["origin"])
    rad = radius + 1.0
    lo = np.floor((p - rad - org) / sp).astype(int)
    hi = np.ceil((p + rad - org) / sp).astype(int) + 1
    lo[0] -= k0
    hi[0] -= k0
    lim = np.array([k1 - k0, spec["shape"][1], spec["shape"][2]])
    lo = np.clip(lo, 0, lim)
    hi = np.clip(hi, 0, lim)
    if (hi <= lo).any():
        return None
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))


def _near_candidates(spec, tree, bound, k0, k1):
    """Flat indices of slab voxels that may lie within ``bound`` of the centreline.

    A coarse global grid (~4 mm) is queried first; a voxel is a candidate when its nearest
    coarse node is within bound + half the coarse cell diagonal (a superset, so the exact query
    on the candidates gives the same answer as querying every voxel).
    """
    nz, ny, nx = spec["shape"]
    sp = spec["spacing"]
    org = spec["origin"]
    st = [max(1, int(round(4.0 / s))) for s in sp]
    half = 0.5 * math.sqrt(sum((a * s) ** 2 for a, s in zip(st, sp, strict=True)))
    maps, nodes = [], []
    for ax, (lo, hi) in enumerate(((k0, k1), (0, ny), (0, nx))):
        node = np.rint(np.arange(lo, hi) / st[ax]).astype(np.int64)
        u, inv = np.unique(node, return_inverse=True)
        maps.append(inv)
        nodes.append(org[ax] + sp[ax] * (u * st[ax]).astype(np.float64))
    cz, cy, cx = np.meshgrid(*nodes, indexing="ij")
    qz, qy, qx = _anatomy_coords(spec, cz.ravel(), cy.ravel(), cx.ravel())
    d, _ = tree.query(np.stack([qz, qy, qx], axis=1), distance_upper_bound=bound + half)
    coarse = np.isfinite(d).reshape(cz.shape)
    fine = coarse[np.ix_(*maps)]
    return np.flatnonzero(fine)


def _raw(spec, k0, k1):
    """Pre-PSF HU (float32) and labels (uint8) of global slices k0..k1-1 (may exceed the volume)."""
    pat = spec["patient"]
    nz, ny, nx = spec["shape"]
    dz, dy, dx = spec["spacing"]
    oz, oy, ox = spec["origin"]
    w = float(np.cbrt(dz * dy * dx))  # partial-volume ramp width
    shp = (k1 - k0, ny, nx)
    f32 = np.float32
    z1d = oz + dz * np.arange(k0, k1, dtype=np.float64)
    y1d = oy + dy * np.arange(ny, dtype=np.float64)
    x1d = ox + dx * np.arange(nx, dtype=np.float64)
    pz = np.broadcast_to(z1d.astype(f32)[:, None, None], shp)
    py = np.broadcast_to(y1d.astype(f32)[None, :, None], shp)
    px = np.broadcast_to(x1d.astype(f32)[None, None, :], shp)
    qz, qy, qx = _anatomy_coords(spec, pz, py, px)
    qz, qy, qx = (np.ascontiguousarray(a) for a in (qz, qy, qx))
    tis = pat["tissue"]
    b = pat["body"]

    # body outline (ellipse, slow wobble along z), subcutaneous fat, muscle, textured interior
    wob = 1.0 + b["wobble"] * np.sin(2 * np.pi * qz / b["wobble_len"] + b["wobble_phase"])
    body_sdf = _ellipsoid_sdf(qx, qy, np.zeros_like(qx), b["ax"] * wob, b["ay"] * wob, 1.0)
    tex = 0.0
    for wv, ph in tis["waves"]:
        tex = tex + np.sin(wv[0] * qz + wv[1] * qy + wv[2] * qx + ph)
    tex = tex / math.sqrt(3.0)  # ~unit variance
    fat_thr = -0.5 + 1.0 * (0.5 - tis["fat_fraction"]) * 2
    fat_occ = np.clip((tex - fat_thr) * 2.0, 0.0, 1.0)  # soft fat/organ boundaries
    hu = _lerp(tis["soft_hu"] + 8.0 * np.sin(3.1 * tex), tis["fat_hu"], fat_occ)
    lab = np.where(fat_occ > 0.5, _L["fat"], _L["body"]).astype(np.uint8)
    band_m = -(body_sdf + b["subq_mm"] + b["muscle_mm"])
    hu = _lerp(hu, tis["muscle_hu"], _ramp(band_m, w))
    lab[band_m < 0] = _L["body"]
    band_f = -(body_sdf + b["subq_mm"])
    hu = _lerp(hu, tis["fat_hu"], _ramp(band_f, w))
    lab[band_f < 0] = _L["fat"]

    # colon: distance, arclength and angle from the centreline KD-tree
    cl = pat["centreline"]
    r_max = float(cl["r"].max())
    bound = r_max + pat["wall_mm"] + pat["fat_band_mm"] + 1.5
    tree = cKDTree(cl["c"])
    cand = _near_candidates(spec, tree, bound, k0, k1)
    pts = np.stack([qz.ravel()[cand], qy.ravel()[cand], qx.ravel()[cand]], axis=1).astype(np.float64)
    dist, idx = tree.query(pts, distance_upper_bound=bound)
    hit = np.isfinite(dist)
    near = cand[hit]
    i = idx[hit]
    vq = pts[hit] - cl["c"][i]
    del pts
    along = np.einsum("ij,ij->i", vq, cl["tan"][i])
    s = cl["s"][i] + along
    perp = vq - along[:, None] * cl["tan"][i]
    d = np.linalg.norm(perp, axis=1)
    ends = (s < 0) | (s > cl["s"][-1])  # rounded caps at blind ends
    d[ends] = np.linalg.norm(vq[ends], axis=1)
    s = np.clip(s, 0.0, cl["s"][-1])
    phi = np.arctan2(np.einsum("ij,ij->i", perp, cl["n2"][i]), np.einsum("ij,ij->i", perp, cl["n1"][i]))
    r = np.interp(s, cl["s"], cl["r"])
    nominal = d - r
    lumen_n = nominal.copy()
    fold_n = np.full(len(near), np.inf)
    if pat["folds"]:
        fs = np.array([f["s_mm"] for f in pat["folds"]])
        j = np.clip(np.searchsorted(fs, s), 1, len(fs) - 1) if len(fs) > 1 else np.zeros(len(s), int)
        if len(fs) > 1:
            j = np.where(np.abs(s - fs[j - 1]) < np.abs(s - fs[j]), j - 1, j)
        fh = np.array([f["height_mm"] for f in pat["folds"]])[j]
        ft = np.array([f["thickness_mm"] for f in pat["folds"]])[j]
        fphi = np.array([f["phi0"] for f in pat["folds"]])[j]
        farc = np.array([f["arc"] for f in pat["folds"]])[j]
        wig = np.array([f["wiggle"] for f in pat["folds"]])[j]
        tilt = np.array([f.get("tilt", [0.0, 0.0]) for f in pat["folds"]])[j]
        hgt = _fold_height(fh, phi, fphi, farc, wig[:, 0], wig[:, 1], wig[:, 2])
        # a tilted fold plane: oblique to the cross-section (and so to thick slices)
        ds_ = s - fs[j] - np.tan(tilt[:, 0]) * d * np.cos(phi - tilt[:, 1])
        rho = r - d  # depth into the lumen from the nominal wall
        hc = hgt - ft / 2
        fold_n = np.where(rho <= hc, np.abs(ds_), np.sqrt(ds_**2 + (rho - hc) ** 2)) - ft / 2
        lumen_n = np.maximum(lumen_n, -fold_n)

    def full(vals, fill):
        a = np.full(qz.size, fill, dtype=f32)
        a[near] = vals
        return a.reshape(shp)

    nominal_f = full(nominal, np.inf)
    lumen_fold = full(lumen_n, np.inf)  # lumen with folds, before polyps/stool
    lumen = lumen_fold.copy()
    s_f = full(s, np.nan)
    fold_f = full(fold_n, np.inf)
    del nominal, lumen_n, fold_n, vq, perp, d, s, phi, r, i, idx, dist
    wall_sdf = nominal_f - pat["wall_mm"]
    tissue_hu = np.full(shp, tis["wall_hu"], dtype=f32)

    # objects, each on its own index box
    polyp_lab = np.zeros(shp, dtype=bool)
    for p in pat["polyps"]:
        pose = spec["polyp_pose"][p["polyp_id"]]
        bx = _box(spec, pose["centre"], p["bound_mm"], k0, k1)
        if bx is None:
            continue
        f = _polyp_sdf(p, qz[bx], qy[bx], qx[bx], pose)
        lumen[bx] = np.maximum(lumen[bx], -f)
        tissue_hu[bx] = _lerp(tissue_hu[bx], p["hu"], _ramp(f + 1.0, w))
        polyp_lab[bx] |= (f < 0) & (lumen_fold[bx] < 0)
    bump_lab = []
    for bp in pat.get("bumps", []):
        bx = _box(spec, bp["centre"], bp["bound_mm"], k0, k1)
        if bx is None:
            continue
        f = _polyp_sdf(bp, qz[bx], qy[bx], qx[bx])
        lumen[bx] = np.maximum(lumen[bx], -f)
        tissue_hu[bx] = _lerp(tissue_hu[bx], bp["hu"], _ramp(f + 1.0, w))
        bump_lab.append((bx, (f < 0) & (lumen_fold[bx] < 0), bp["label"]))
    stool_lab = np.zeros(shp, dtype=bool)
    for st in spec["stool"]:
        bx = _box(spec, st["centre"], st["radius_mm"] * 1.4 + 2.0, k0, k1)
        if bx is None:
            continue
        f = _stool_sdf(st, qz[bx], qy[bx], qx[bx])
        lumen[bx] = np.maximum(lumen[bx], -f)
        shu = np.full(f.shape, st["hu"], dtype=f32)
        for cp, rp in st["pockets"]:
            pk = np.sqrt((qz[bx] - cp[0]) ** 2 + (qy[bx] - cp[1]) ** 2 + (qx[bx] - cp[2]) ** 2) - rp
            shu = _lerp(shu, -900.0, _ramp(pk, w))
        tissue_hu[bx] = _lerp(tissue_hu[bx], shu, _ramp(f, w))
        stool_lab[bx] |= (f < 0) & (lumen_fold[bx] < 0)
    for dv in pat["diverticula"]:
        bx = _box(spec, dv["centre"], dv["radius_mm"] + pat["wall_mm"] + 2, k0, k1)
        if bx is None:
            continue
        c = dv["centre"]
        f = np.sqrt((qz[bx] - c[0]) ** 2 + (qy[bx] - c[1]) ** 2 + (qx[bx] - c[2]) ** 2) - dv["radius_mm"]
        lumen[bx] = np.minimum(lumen[bx], f)
        wall_sdf[bx] = np.minimum(wall_sdf[bx], f - 0.7 * pat["wall_mm"])
    tube = pat["rectal_tube"]
    tube_solid = tube_air = None
    if tube is not None:
        tip, out = np.asarray(tube["tip"]), np.asarray(tube["out"])
        mid = (tip + out) / 2
        bx = _box(spec, mid, np.linalg.norm(tip - out) / 2 + tube["bulb_mm"] + 2, k0, k1)
        if bx is not None:
            shaft = _capsule_sdf(qz[bx], qy[bx], qx[bx], tip, out, tube["r_out_mm"])
            bulb = (
                np.sqrt((qz[bx] - tip[0]) ** 2 + (qy[bx] - tip[1]) ** 2 + (qx[bx] - tip[2]) ** 2)
                - tube["bulb_mm"]
            )
            solid = np.minimum(shaft, bulb)
            d_in = _unit(out - tip)
            air = _capsule_sdf(
                qz[bx], qy[bx], qx[bx], tip + d_in * (tube["bulb_mm"] + 2), out, tube["r_in_mm"]
            )
            lumen[bx] = np.maximum(lumen[bx], -solid)
            tube_solid, tube_air = (bx, solid), (bx, air)

    # fluid: flat level in the dataset frame (+y is down), within the pool's stretch of colon
    fluid_occ = np.zeros(shp, dtype=f32)
    fluid_hard = np.zeros(shp, dtype=bool)
    for pool in spec["pools"]:
        a, bb = pool["s_range_mm"]
        ins = (s_f >= a) & (s_f <= bb)
        lev = pool["level_y_mm"] - py
        fluid_occ = np.maximum(fluid_occ, np.where(ins, _ramp(lev, dy), f32(0.0)))
        fluid_hard |= ins & (lev < 0)
    content = _lerp(spec["air_hu"], spec["fluid_hu"], fluid_occ)

    hu = _lerp(hu, tis["fat_hu"], _ramp(nominal_f - pat["wall_mm"] - pat["fat_band_mm"], w))
    lab[nominal_f - pat["wall_mm"] - pat["fat_band_mm"] < 0] = _L["fat"]
    hu = _lerp(hu, tissue_hu, _ramp(wall_sdf, w))
    lab[wall_sdf < 0] = _L["wall"]
    lab[(fold_f < 0) & (nominal_f < 0)] = _L["fold"]
    for bx, m, value in bump_lab:
        sub = lab[bx]
        sub[m] = value
    lab[polyp_lab] = _L["polyp"]
    lab[stool_lab] = _L["stool"]
    hu = _lerp(hu, content, _ramp(lumen, w))
    in_lumen = lumen < 0
    lab[in_lumen] = _L["lumen"]
    lab[in_lumen & fluid_hard] = _L["tagged_fluid"] if spec["tagged"] else _L["fluid"]
    _render_extras(spec, hu, lab, qz, qy, qx, py, px, pz, k0, k1, w)
    if tube_solid is not None:
        bx, solid = tube_solid
        hu[bx] = _lerp(hu[bx], tube["hu"], _ramp(solid, w))
        sub = lab[bx]
        sub[solid < 0] = _L["body"]
        bx, air = tube_air
        hu[bx] = _lerp(hu[bx], _AIR_HU, _ramp(air, w))
        sub[air < 0] = _L["other_air"]
    for o in pat["other_air"]:
        bx = _box(spec, o["centre"], max(o["radii_mm"]) + 4, k0, k1)
        if bx is None:
            continue
        c, rr = o["centre"], o["radii_mm"]
        f = _ellipsoid_sdf(qz[bx] - c[0], qy[bx] - c[1], qx[bx] - c[2], *rr)
        sub = lab[bx]
        if o["kind"] == "lung":
            lung_hu = tis["lung_hu"] + 25.0 * np.sin(0.7 * qx[bx]) * np.sin(0.6 * qy[bx] + 0.5 * qz[bx])
            hu[bx] = _lerp(hu[bx], lung_hu, _ramp(f, w))
        else:
            hu[bx] = _lerp(hu[bx], tis["wall_hu"], _ramp(f - 1.5, w))
            hu[bx] = _lerp(hu[bx], spec["air_hu"], _ramp(f, w))
            sub[f - 1.5 < 0] = _L["body"]
        sub[f < 0] = _L["other_air"] if o["kind"] == "lung" else _L["small_bowel_gas"]
    hu = _lerp(_AIR_HU, hu, _ramp(body_sdf, w))
    lab[body_sdf >= 0] = _L["outside"]
    hu = np.asarray(hu, dtype=np.float32)
    _render_table(spec, hu, lab, py, _ramp(body_sdf, w) == 0)
    out_fov = _fov_outside(spec)
    if out_fov is not None:
        lab[:, out_fov] = _L["fov_padding"]
    return hu, lab


def _noise_slice(spec, k, shape2d):
    rng = np.random.default_rng(
        np.random.SeedSequence(spec["noise_key"][0], spawn_key=tuple(spec["noise_key"][1:]) + (int(k),))
    )
    n = rng.standard_normal(shape2d, dtype=np.float32)
    sig = spec["acquisition"]["noise_corr_vox"]
    # correlated in-plane like reconstructed CT noise, rescaled back to unit variance
    n = ndimage.gaussian_filter(n, sig, mode="wrap")
    delta = np.zeros((33, 33))
    delta[16, 16] = 1.0
    gain = math.sqrt(float((ndimage.gaussian_filter(delta, sig, mode="wrap") ** 2).sum()))
    return n * np.float32(1.0 / gain)


def _finish(spec, raw, k0, z0, z1, *, noise):
    """PSF-blur raw slices k0.. and return int16 HU of output slices z0..z1-1."""
    sp = np.asarray(spec["spacing"])
    sigma = spec["acquisition"]["psf_mm"] / sp
    blurred = ndimage.gaussian_filter(raw, sigma, mode="nearest", truncate=4.0)
    out = blurred[z0 - k0 : z1 - k0]
    if noise:
        nh = spec["acquisition"]["noise_hu"]
        tissue_frac = np.clip((out + 1000.0) / 1000.0, 0.0, 1.0)  # sigma: air at -1000, tissue from 0 HU
        std = nh["air"] + (nh["tissue"] - nh["air"]) * tissue_frac
        out = out + std * np.stack([_noise_slice(spec, k, out.shape[1:]) for k in range(z0, z1)])
    out = np.clip(np.rint(out), -1024, 3071).astype(np.int16)
    out_fov = _fov_outside(spec)
    if out_fov is not None:  # the scanner's padding outside its reconstruction circle
        out[:, out_fov] = np.int16(spec["extras"]["fov"]["pad_hu"])
    return out


def _check_range(spec, z0, z1):
    if not isinstance(spec, dict) or "transform" not in spec:
        raise ValueError("spec must come from dataset_spec()")
    nz = spec["shape"][0]
    if not (0 <= int(z0) < int(z1) <= nz):
        raise ValueError(f"slab z0={z0}, z1={z1} must satisfy 0 <= z0 < z1 <= {nz}")
    return int(z0), int(z1)


def render_block(spec, z0, z1, *, noise=True):
    """Render slices z0..z1-1 of a dataset: CT in HU and structure labels.

    Slab-exact: the result equals the same slices of :func:`render` (the PSF halo is rendered
    around the slab, the noise of each slice comes from its own seeded stream).

    Parameters
    ----------
    spec : dict
        From :func:`dataset_spec`.
    z0, z1 : int
        Slice range, ``0 <= z0 < z1 <= nz``.
    noise : bool, keyword-only
        Add CT noise (default). Without it the image is the noise-free PSF-blurred phantom.

    Returns
    -------
    hu : (z1 - z0, ny, nx) int16
        CT values in HU.
    labels : (z1 - z0, ny, nx) uint8
        Structure label of each voxel centre (:data:`LABELS`, docs/internal-api.md).
    """
    z0, z1 = _check_range(spec, z0, z1)
    h = halo_slices(spec)
    raw, lab = _raw(spec, z0 - h, z1 + h)
    return _finish(spec, raw, z0 - h, z0, z1, noise=noise), lab[h : h + z1 - z0].copy()


def render_slabs(spec, *, slab=32, noise=True):
    """Yield ``(z0, hu, labels)`` slabs covering the whole volume, each raw slice rendered once.

    For paper-scale volumes written slab by slab; results equal :func:`render_block` exactly.

    Parameters
    ----------
    spec : dict
        From :func:`dataset_spec`.
    slab : int, keyword-only
        Slices per yielded slab (the last may be shorter).
    noise : bool, keyword-only
        As in :func:`render_block`.
    """
    if not isinstance(slab, (int, np.integer)) or slab < 1:
        raise ValueError(f"slab must be a positive integer, got {slab!r}")
    nz = spec["shape"][0]
    h = halo_slices(spec)
    buf, blab = _raw(spec, -h, min(nz, slab) + h)
    k_buf = -h  # global index of buf[0]
    z0 = 0
    while z0 < nz:
        z1 = min(nz, z0 + slab)
        need = z1 + h
        have = k_buf + len(buf)
        if need > have:
            more, mlab = _raw(spec, have, need)
            buf = np.concatenate([buf, more])
            blab = np.concatenate([blab, mlab])
        yield z0, _finish(spec, buf, k_buf, z0, z1, noise=noise), blab[z0 - k_buf : z1 - k_buf].copy()
        drop = (z1 - h) - k_buf  # keep the halo for the next slab
        buf, blab = buf[drop:], blab[drop:]
        k_buf += drop
        z0 = z1


def render(spec, *, noise=True):
    """The whole dataset: ``(hu (nz, ny, nx) int16, labels (nz, ny, nx) uint8)``."""
    return render_block(spec, 0, spec["shape"][0], noise=noise)


# ---------------------------------------------------------------------------------------------
# ground truth


def _r3(v):
    return [round(float(x), 3) for x in np.asarray(v, dtype=np.float64).ravel()]


def _extras_truth(spec):
    """Bones, metal, bladder, stomach, table and field of view in the dataset's frame."""
    ex = spec["patient"]["extras"]
    dx = spec["extras"]

    def at(c):
        return _r3(to_dataset_frame(spec, c)[0])

    out = {
        "solids": [
            {"kind": s["kind"], "centre_mm": at(s["centre"]), "label": s["label"]} for s in ex["solids"]
        ],
        "prosthesis": None,
        "bladder": None,
        "stomach": None,
        "table": {k: round(float(v), 3) for k, v in dx["table"].items()},
        "fov": None,
        "streaks": dx["streaks"] is not None,
    }
    if ex["prosthesis"] is not None:
        out["prosthesis"] = {
            "side": "left" if ex["prosthesis"]["side"] > 0 else "right",
            "head_mm": at(ex["prosthesis"]["parts"][0]["c"]),
            "hu": ex["prosthesis"]["hu"],
            "label": _L["metal"],
        }
    if ex["bladder"] is not None:
        bl = ex["bladder"]
        out["bladder"] = {
            "centre_mm": at(bl["centre"]),
            "radii_mm": _r3(bl["radii_mm"]),
            "contrast": bl["contrast"],
            "hu": round(bl["hu"], 1),
            "label": _L["bladder"],
        }
    if ex["stomach"] is not None:
        out["stomach"] = {
            "centre_mm": at(ex["stomach"]["centre"]),
            "radii_mm": _r3(ex["stomach"]["radii_mm"]),
            "level_y_mm": round(spec["stomach_level_y_mm"], 3),
            "label": _L["stomach_gas"],
        }
    if dx["fov"] is not None:
        out["fov"] = {
            "centre_yx_mm": _r3(dx["fov"]["centre_yx"]),
            "radius_mm": round(dx["fov"]["radius_mm"], 3),
            "pad_hu": dx["fov"]["pad_hu"],
            "truncates_body": bool(dx["fov"]["radius_mm"] < spec["patient"]["body"]["ax"] * 1.05),
        }
    return out


def ground_truth(spec):
    """Ground truth of a dataset, JSON-able, positions in the dataset's own frame (mm).

    Parameters
    ----------
    spec : dict
        From :func:`dataset_spec`.

    Returns
    -------
    truth : dict
        ``patient_id``, ``dataset_id``, ``position``;
        ``polyps``: list of ``polyp_id`` (same in both positions), ``centre_mm`` [z, y, x],
        ``apex_mm``, ``base_mm``, ``normal`` (unit, base to apex: a pedunculated head swings
        towards gravity), ``wall_normal`` (unit, the wall's, into the lumen), ``diameter_mm``,
        ``height_mm``, ``size_class``, ``shape``, ``on_fold``, ``submerged`` (apex under
        fluid), ``patient_id``, ``position``;
        ``folds``: ``fold_id``, ``centre_mm`` (crest middle), ``height_mm``, ``thickness_mm``,
        ``arc_deg``; ``stool``: ``stool_id``, ``centre_mm``, ``diameter_mm``, ``tagged``;
        ``fluid``: ``level_y_mm`` (flat level, fluid at larger y), ``s_range_mm``, ``tagged``,
        ``hu``; ``diverticula``, ``other_air``, ``rectal_tube``;
        ``acquisition``: ``shape``, ``spacing``, ``origin``, ``psf_mm``, ``noise_hu``
        {air, tissue}, ``tagged``, ``scale``; ``transform``: the rigid part (R, pivots) and
        the deformation amplitude.
    """
    if not isinstance(spec, dict) or "transform" not in spec:
        raise ValueError("spec must come from dataset_spec()")
    pat = spec["patient"]
    R = np.asarray(spec["transform"]["R"])
    cl = pat["centreline"]
    polyps = []
    for p in pat["polyps"]:
        pose = spec["polyp_pose"][p["polyp_id"]]
        pts = to_dataset_frame(spec, [pose["centre"], pose["apex"], p["base"]])
        polyps.append(
            {
                "polyp_id": p["polyp_id"],
                "patient_id": spec["patient_id"],
                "position": spec["position"],
                "centre_mm": _r3(pts[0]),
                "apex_mm": _r3(pts[1]),
                "base_mm": _r3(pts[2]),
                "normal": _r3(R @ np.asarray(pose["axis"])),
                "wall_normal": _r3(R @ np.asarray(p["normal"])),
                "diameter_mm": round(float(p["diameter_mm"]), 2),
                "height_mm": round(p["height_mm"], 2),
                "size_class": p["size_class"],
                "shape": p["shape"],
                "on_fold": bool(p["on_fold"]),
                "submerged": bool(_submerged(spec, p)),
            }
        )
    folds = []
    for f in pat["folds"]:
        i = int(round(f["s_mm"] / _DS))
        phi = f["phi0"] + f["arc"] / 2
        u = math.cos(phi) * cl["n1"][i] + math.sin(phi) * cl["n2"][i]
        crest = cl["c"][i] + u * (cl["r"][i] - f["height_mm"])
        folds.append(
            {
                "fold_id": f["fold_id"],
                "centre_mm": _r3(to_dataset_frame(spec, crest)[0]),
                "height_mm": round(f["height_mm"], 2),
                "thickness_mm": round(f["thickness_mm"], 2),
                "arc_deg": round(float(np.rad2deg(f["arc"])), 1),
                "tilt_deg": round(float(np.rad2deg(np.arctan(f.get("tilt", [0.0])[0]))), 1),
            }
        )
    stool = [
        {
            "stool_id": st["stool_id"],
            "centre_mm": _r3(to_dataset_frame(spec, st["centre"])[0]),
            "diameter_mm": round(st["diameter_mm"], 2),
            "tagged": st["tagged"],
        }
        for st in spec["stool"]
    ]
    fluid = [
        {
            "level_y_mm": round(pl["level_y_mm"], 3),
            "s_range_mm": _r3(pl["s_range_mm"]),
            "tagged": spec["tagged"],
            "hu": round(spec["fluid_hu"], 1),
        }
        for pl in spec["pools"]
    ]
    div = [
        {
            "centre_mm": _r3(to_dataset_frame(spec, d["centre"])[0]),
            "diameter_mm": round(2 * d["radius_mm"], 2),
        }
        for d in pat["diverticula"]
    ]
    other = [
        {
            "kind": o["kind"],
            "centre_mm": _r3(to_dataset_frame(spec, o["centre"])[0]),
            "radii_mm": _r3(o["radii_mm"]),
        }
        for o in pat["other_air"]
    ]
    tube = None
    if pat["rectal_tube"] is not None:
        tube = {
            "tip_mm": _r3(to_dataset_frame(spec, pat["rectal_tube"]["tip"])[0]),
            "bulb_diameter_mm": 2 * pat["rectal_tube"]["bulb_mm"],
        }
    acq = spec["acquisition"]
    deform_amp = (
        float(sum(sum(a for a, _, _ in comp) for comp in spec["transform"]["deform"]) / 3.0)
        if spec["transform"]["deform"]
        else 0.0
    )
    return {
        "patient_id": spec["patient_id"],
        "dataset_id": spec["dataset_id"],
        "position": spec["position"],
        "polyps": polyps,
        "folds": folds,
        "stool": stool,
        "fluid": fluid,
        "diverticula": div,
        "distractors": [
            {
                "kind": bp["kind"],
                "centre_mm": _r3(to_dataset_frame(spec, bp["centre"])[0]),
                "diameter_mm": round(bp["diameter_mm"], 2),
                "label": bp["label"],
            }
            for bp in pat.get("bumps", [])
        ],
        "other_air": other,
        "rectal_tube": tube,
        "anatomy": _extras_truth(spec),
        "acquisition": {
            "shape": list(spec["shape"]),
            "spacing": _r3(spec["spacing"]),
            "origin": _r3(spec["origin"]),
            "psf_mm": acq["psf_mm"],
            "noise_hu": dict(acq["noise_hu"]),
            "tagged": spec["tagged"],
            "scale": spec["scale"],
            "colon_length_mm": round(pat["length_mm"], 1),
        },
        "transform": {
            "R": [_r3(row) for row in R],
            "pivot": _r3(spec["transform"]["pivot"]),
            "pivot_ds": _r3(spec["transform"]["pivot_ds"]),
            "deform_amplitude_mm": round(deform_amp, 2),
        },
        "generator": "ctc_cad.tasks.phantom",
    }
