"""What real CT has besides the colon: bones, a hip prosthesis, the bladder, stomach gas, the aorta.

Each structure is placed on a small grid of positions and sizes and kept only where it clears
the colon wall by a few mm, lies inside the body and overlaps nothing placed before
(:class:`_Room`). Attenuation and its sources are in :mod:`.params` (``BONE_HU``, ``METAL_HU``,
``BLADDER_HU``, ...) and docs/phantom.md.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.spatial import cKDTree

from .geometry import bound, cap, ell, prim_points
from .params import (
    AORTA_HU,
    BLADDER_HU,
    BONE_HU,
    CALCIFICATION,
    LABELS,
    METAL_HU,
    ORGAN_MARGIN_MM,
    ORGAN_SIZE,
    P_BLADDER_CONTRAST,
    P_PROSTHESIS,
    P_STOMACH_TEST,
    STOMACH,
)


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
        pts, rad = zip(*(prim_points(p) for p in prims), strict=True)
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
        pts, rad = zip(*(prim_points(p) for p in prims), strict=True)
        self.taken.append((np.vstack(pts), np.concatenate(rad)))

    def place_grid(self, make, *axes, depth_mm, margin=None):
        """The first ``make(*params)`` over the product of ``axes`` that fits; it is then taken."""
        return self.place(make, itertools.product(*axes), depth_mm=depth_mm, margin=margin, star=True)

    def place(self, make, params, *, depth_mm, margin=None, star=False):
        """The first candidate ``make(p)`` for p in ``params`` that fits; it is then taken."""
        for p in params:
            prims = make(*p) if star else make(p)
            if prims and self.fits(prims, depth_mm=depth_mm, margin=margin):
                self.take(prims)
                return prims
        return None


def _solid(kind, prims, *, label, cortex_mm, cortex_hu, marrow_hu, discs=None):
    centre, bnd = bound(prims)
    return {
        "kind": kind,
        "label": int(label),
        "parts": prims,
        "cortex_mm": float(cortex_mm),
        "cortex_hu": float(cortex_hu),
        "marrow_hu": float(marrow_hu),
        "discs": discs,
        "centre": centre,
        "bound_mm": bnd,
    }


class _Site:
    """What the placement of every structure needs: the body, the colon's extent, the room."""

    def __init__(self, core, rng):
        self.paper = core["scale"] == "paper"
        self.b = core["body"]
        self.ax, self.ay = self.b["ax"], self.b["ay"]
        self.k = ORGAN_SIZE[core["scale"]]
        cl = core["centreline"]
        self.zlo = float((cl["c"][:, 0] - cl["r"]).min())
        self.ztop = core["z_range_mm"][1]
        self.depth_sub = self.b["subq_mm"] + self.b["muscle_mm"]
        self.z_f = self.zlo + (-10.0 if self.paper else -14.0)  # femoral heads' level
        self.r_f = 23.0 * self.k  # femoral head radius
        self.room = _Room(core, margin=ORGAN_MARGIN_MM[core["scale"]])
        for o in core["other_air"]:  # lungs and small-bowel gas are there already
            self.room.take([ell(o["centre"], o["radii_mm"])])
        self.rng = rng
        self.solids = []
        self.cortex_hu = float(rng.uniform(*BONE_HU["cortex"]))
        self.marrow_hu = float(rng.uniform(*BONE_HU["marrow"]))

    def bone(self, kind, prims, cortex_mm, marrow=None, discs=None):
        self.solids.append(
            _solid(
                kind,
                prims,
                label=LABELS["bone"],
                cortex_mm=cortex_mm,
                cortex_hu=self.cortex_hu,
                marrow_hu=self.marrow_hu if marrow is None else marrow,
                discs=discs,
            )
        )


def anatomy_extras(core, rng):
    """Bones, a hip prosthesis (some patients), the bladder, stomach gas and an aorta with
    calcified plaques (paper scale), each clear of the colon by a few mm and inside the body.

    Attenuation (docs/phantom.md): vertebral cancellous bone 300-700 HU inside a 1000-1500 HU
    cortex, discs 70-100 HU; metal (CoCr/steel/Ti alloys) saturates the 12-bit scale (3071 HU);
    excreted iodinated contrast in the bladder 300-1000 HU; stomach gas above its fluid.
    """
    site = _Site(core, rng)
    spine = _spine(site)
    heads = _femoral_heads(site)
    _iliac_wings(site)
    prosthesis = _prosthesis(site, heads)
    for _side, h in sorted(heads.items()):
        site.bone("femoral_head", h, 1.5 * site.k + 0.6)
    _ribs(site)
    bladder = _bladder(site)
    stomach = _stomach(site)
    aorta = _aorta(site, spine) if site.paper else None
    return {
        "solids": site.solids,
        "prosthesis": prosthesis,
        "bladder": bladder,
        "stomach": stomach,
        "aorta": aorta,
        "spine": spine,
    }


def _spine(site):
    """The lumbar column: an elliptic column behind the colon with discs every ~30 mm."""
    k, ay = site.k, site.ay
    rx, ry = 20.0 * k, 16.0 * k
    zs = (site.zlo - 60.0 * k, site.ztop + 60.0 * k)
    ys = np.linspace(0.62 * ay, ay - site.depth_sub - ry - 1.0, 3)

    def column(dz, y):  # the lumbar column, starting higher where the rectum lies in front of it
        return [
            {"type": "column", "z0": zs[0] + dz, "z1": zs[1], "y": float(y), "x": 0.0, "ry": ry, "rx": rx}
        ]

    col = site.room.place_grid(column, np.arange(0.0, 260.0 * k, 20.0 * k), ys, depth_mm=0.0)
    if col is None:
        return None
    period = 30.0 * k
    discs = {
        "z0": float(site.rng.uniform(0, period)),
        "period": period,
        "thick": 8.0 * k,
        "hu": BONE_HU["disc"],
    }
    site.bone("vertebral_body", col, 1.5 * k + 0.6, discs=discs)
    return {"y": col[0]["y"], "ry": ry, "rx": rx}


def _femoral_heads(site):
    """Femoral heads with neck and shaft low in the pelvis, by side (not yet added as bone)."""
    k, r_f = site.k, site.r_f
    heads = {}
    for side in (-1.0, 1.0):

        def head(j, side=side):
            x = side * (0.5 + 0.04 * (j % 4)) * site.ax
            z = site.z_f - 8.0 * k * (j // 4)
            c = np.array([z, 0.05 * site.ay, x])
            neck_end = c + np.array([-30.0 * k, 0.0, side * 25.0 * k])
            return [
                ell(c, [r_f, r_f, r_f]),
                cap(c, neck_end, 14.0 * k),
                cap(neck_end, neck_end - [200.0 * k, 0, 0], 13.0 * k),
            ]

        got = site.room.place(head, range(12), depth_mm=site.b["subq_mm"])
        if got is not None:
            heads[side] = got
    return heads


def _iliac_wings(site):
    """Iliac wings above the femoral heads, where they fit beside the colon."""
    k = site.k
    for side in (-1.0, 1.0):

        def ilium(s, dz, xf, yf, side=side):
            rz = 50.0 * k * s
            c = np.array([site.z_f + site.r_f + rz - dz * k, yf * site.ay, side * xf * site.ax])
            return [ell(c, [rz, 0.38 * site.ay * s, 8.0 * k + 1.0])]

        got = site.room.place_grid(
            ilium,
            (1.0, 0.8, 0.6, 0.45),
            (0.0, 20.0, 40.0),
            (0.6, 0.7, 0.8),
            (0.25, 0.45, 0.6),
            depth_mm=site.depth_sub,
        )
        if got is not None:
            site.bone("ilium", got, 1.2 * k + 0.6)


def _prosthesis(site, heads):
    """A metal hip prosthesis (a quarter of patients) replacing one femoral head, or None."""
    rng, k = site.rng, site.k
    if not (heads and rng.random() < P_PROSTHESIS):
        return None
    side = float(rng.choice(sorted(heads)))
    c, neck, shaft = heads.pop(side)
    metal = [
        ell(c["c"], [0.9 * site.r_f] * 3),
        cap(c["c"], neck["b"], 6.0 * k + 0.5),
        cap(neck["b"], np.asarray(neck["b"]) - [150.0 * k, 0, 0], 5.0 * k + 0.5),
    ]
    site.bone("femur", [shaft], 2.0 * k + 0.3, marrow=float(rng.uniform(*BONE_HU["femur_marrow"])))
    centre, bnd = bound(metal)
    return {
        "kind": "hip_prosthesis",
        "side": side,
        "parts": metal,
        "hu": METAL_HU,
        "centre": centre,
        "bound_mm": bnd,
    }


def _ribs(site):
    """Lower ribs round the upper abdomen, in the muscle layer, running down towards the front."""
    k, b = site.k, site.b
    r_rib = 4.5 * k + 0.4
    for i in range(5 if site.paper else 2):
        z_post = site.ztop + (10.0 - 25.0 * i) * k
        for side in (-1.0, 1.0):
            th = np.deg2rad(np.linspace(110.0, 220.0, 8))  # from beside the spine round the flank
            depth = b["subq_mm"] + 0.5 * b["muscle_mm"]
            rr_x, rr_y = site.ax - depth, site.ay - depth
            pts = np.stack(
                [
                    z_post - 25.0 * k * (th - th[0]) / (th[-1] - th[0]),
                    rr_y * np.sin(th),
                    side * rr_x * -np.cos(th),
                ],
                axis=1,
            )
            prims = [cap(pts[j], pts[j + 1], r_rib) for j in range(len(pts) - 1)]
            if site.room.fits(prims, depth_mm=-r_rib - 1.0):
                site.room.take(prims)
                site.bone("rib", prims, 0.8 * k + 0.3, marrow=float(site.rng.uniform(*BONE_HU["rib_marrow"])))


def _bladder(site):
    """The bladder in front, low in the pelvis: contrast-filled in most patients (excreted iodine)."""
    k = site.k

    def bladder(s, dz, yf):
        c = [site.z_f + dz * k, yf * site.ay, 0.0]
        return [ell(c, np.array([32.0, 26.0, 36.0]) * k * s)]

    got = site.room.place_grid(
        bladder, (1.0, 0.85, 0.7, 0.55), (15.0, 25.0, 5.0), (-0.35, -0.45, -0.25), depth_mm=site.depth_sub
    )
    if got is None:
        return None
    contrast = bool(site.rng.random() < P_BLADDER_CONTRAST)
    return {
        "centre": got[0]["c"],
        "radii_mm": got[0]["r"],
        "wall_mm": 2.5 * k + 0.5,
        "contrast": contrast,
        "hu": float(
            site.rng.uniform(*BLADDER_HU["contrast"]) if contrast else site.rng.uniform(*BLADDER_HU["urine"])
        ),
    }


def _stomach(site):
    """The stomach (paper: under the left lung base; test: when it fits): gas over fluid."""
    k = site.k

    def stomach(s, dz, xf, yf):
        return [ell([site.ztop - dz * k, yf * site.ay, xf * site.ax], np.array([45.0, 35.0, 45.0]) * k * s)]

    wanted = site.paper or site.rng.random() < P_STOMACH_TEST
    grid = ((1.0, 0.75, 0.5, 0.35), (0.0, 20.0, 40.0, 60.0), (0.3, 0.15, 0.45, -0.3), (-0.35, -0.15, 0.05))
    got = site.room.place_grid(stomach, *grid, depth_mm=site.depth_sub) if wanted else None
    if got is None:
        return None
    return {
        "centre": got[0]["c"],
        "radii_mm": got[0]["r"],
        "wall_mm": 3.0 * k + 0.5,
        "gas_fraction": float(site.rng.uniform(*STOMACH["gas_fraction"])),
        "fluid_hu": float(site.rng.uniform(*STOMACH["fluid_hu"])),
    }


def _aorta(site, spine):
    """The abdominal aorta in front of the spine with calcified plaques (paper scale)."""
    rng = site.rng
    y0 = spine["y"] - spine["ry"] - 14.0 if spine is not None else 0.3 * site.ay

    def vessel(dz, dy, xf):
        y_a = y0 - dy
        return [cap([site.zlo + 120.0 + dz, y_a, xf * site.ax], [site.ztop + 40.0, y_a, xf * site.ax], 11.0)]

    got = site.room.place_grid(
        vessel, np.arange(0.0, 200.0, 25.0), (0.0, 10.0, 20.0), (0.1, 0.0, -0.1), depth_mm=site.depth_sub
    )
    if got is None:
        return None
    aorta = {"parts": got, "hu": float(rng.uniform(*AORTA_HU))}
    a, bb = np.asarray(got[0]["a"]), np.asarray(got[0]["b"])
    for _ in range(int(rng.integers(*CALCIFICATION["n"]))):
        t = float(rng.uniform(*CALCIFICATION["along"]))
        ang = float(rng.uniform(0, 2 * np.pi))
        c = a + t * (bb - a) + 10.5 * np.array([0.0, math.sin(ang), math.cos(ang)])
        rc = float(rng.uniform(*CALCIFICATION["radius_mm"]))
        site.solids.append(
            _solid(
                "calcification",
                [ell(c, [rc * 1.5, rc, rc])],
                label=LABELS["calcification"],
                cortex_mm=0.0,
                cortex_hu=float(rng.uniform(*CALCIFICATION["hu"])),
                marrow_hu=0.0,
            )
        )
    return aorta
