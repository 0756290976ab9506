"""The scan of a dataset: voxel grid, PSF and noise, the table, the field of view, metal streaks."""

from __future__ import annotations

import math

import numpy as np

from .frames import to_dataset_frame
from .geometry import prim_points
from .params import ACQUISITION, FOV, NOISE_CORR_VOX, NOISE_HU, PSF_MM, STREAKS, TABLE, TEST_PELVIS_MM


def acquisition(pat, rng):
    """Grid (shape, spacing), PSF sigma (mm) and noise of one scan of the patient ``pat``.

    Paper scale: 512 x 512 pixels of 0.6-0.9 mm (wider if the body needs it), 1.0-1.5 mm slices
    covering 440-490 mm; test scale: a 96-128 pixel square at 1.0-1.3 mm. With ``slice_mm`` in
    the patient, that spacing and as many slices as the same coverage needs.
    """
    b = pat["body"]
    t = ACQUISITION[pat["scale"]]
    fixed = pat.get("slice_mm")
    if pat["scale"] == "paper":
        lo = max(t["pixel_mm"][0], (2 * b["ax"] + 40.0) / 512.0)
        dyx = float(np.round(rng.uniform(lo, max(lo, t["pixel_mm"][1])), 3))
        dz = float(np.round(rng.uniform(*t["slice_mm"]), 2))
        ny = nx = t["n_xy"]
        zlen = max(float(rng.uniform(*t["z_cover_mm"])), pat["z_range_mm"][1] + 30.0)
        if fixed is None:
            nz = int(np.clip(round(zlen / dz), *t["n_slices"]))
        else:  # a fixed reconstruction interval: as many slices as the coverage needs (thin slices, more)
            dz = fixed
            nz = int(np.clip(round(zlen / dz), *t["n_slices_fixed"]))
    else:
        dyx = float(np.round(rng.uniform(*t["pixel_mm"]), 3))
        nx = int(np.clip(math.ceil((2 * b["ax"] + 24.0) / dyx), *t["n_xy"]))
        dyx = max(dyx, (2 * b["ax"] + 16.0) / nx)
        ny = nx
        dz = float(np.round(rng.uniform(*t["slice_mm"]), 2))
        zlen = max(float(rng.uniform(*t["z_cover_mm"])), pat["z_range_mm"][1] + 10.0) + TEST_PELVIS_MM
        if fixed is None:
            nz = int(np.clip(math.ceil(zlen / dz), *t["n_slices"]))
        else:
            dz = fixed
            nz = int(np.clip(math.ceil(zlen / dz), *t["n_slices_fixed"]))
    return {
        "shape": [nz, ny, nx],
        "spacing": [dz, dyx, dyx],
        "psf_mm": float(np.round(rng.uniform(*PSF_MM), 3)),
        "noise_hu": {
            "air": float(np.round(rng.uniform(*NOISE_HU["air"]), 1)),
            "tissue": float(np.round(rng.uniform(*NOISE_HU["tissue"]), 1)),
        },
        "noise_corr_vox": float(rng.uniform(*NOISE_CORR_VOX)),
    }


def scanner_extras(spec, rng):
    """Per scan: the table under the body, the reconstruction field of view, metal streaks."""
    pat = spec["patient"]
    paper = pat["scale"] == "paper"
    scale = pat["scale"]
    return {
        "table": _table(spec, rng, scale),
        "fov": _fov(spec, rng),
        "streaks": _streaks(spec, rng, paper) if pat["extras"]["prosthesis"] is not None else None,
    }


def _table(spec, rng, scale):
    """The table top just under the body (+y) in the scanner frame: a shell round a foam core."""
    b = spec["patient"]["body"]
    R = np.asarray(spec["transform"]["R"])
    theta = math.atan2(R[2, 1], R[1, 1])
    half_y = math.hypot(b["ay"] * math.cos(theta), b["ax"] * math.sin(theta)) * (1.0 + b["wobble"])
    top = spec["transform"]["pivot_ds"][1] + half_y + float(rng.uniform(*TABLE["gap_mm"]))
    thick = float(rng.uniform(*TABLE["thick_mm"][scale]))
    return {
        "top_y_mm": float(top),
        "thick_mm": thick,
        "shell_mm": TABLE["shell_mm"][scale],
        "shell_hu": float(rng.uniform(*TABLE["shell_hu"])),
        "core_hu": float(rng.uniform(*TABLE["core_hu"])),
    }


def _fov(spec, rng):
    """The reconstruction circle when padded outside (60 %; a third of these truncate the body)."""
    _, ny, nx = spec["shape"]
    _, dy, dx = spec["spacing"]
    _, oy, ox = spec["origin"]
    cy, cx = oy + (ny - 1) / 2 * dy, ox + (nx - 1) / 2 * dx
    half = min(ny * dy, nx * dx) / 2
    u = rng.random()
    if u >= FOV["p_padded"]:
        return None
    radius = (
        half
        if u < FOV["p_full"]
        else float(rng.uniform(*FOV["truncating_radius"])) * spec["patient"]["body"]["ax"]
    )
    return {"centre_yx": [cy, cx], "radius_mm": float(radius), "pad_hu": float(rng.choice(FOV["pad_hu"]))}


def _streaks(spec, rng, paper):
    """Metal streaks: lines through the prosthesis head's axis at random angles, decaying away."""
    pro = spec["patient"]["extras"]["prosthesis"]
    pts = to_dataset_frame(spec, np.vstack([prim_points(p)[0] for p in pro["parts"]]))
    c = to_dataset_frame(spec, pro["parts"][0]["c"])[0]
    n = int(rng.integers(*STREAKS["n"]))
    return {
        "centre_yx": [float(c[1]), float(c[2])],
        "z_range_mm": [float(pts[:, 0].min()), float(pts[:, 0].max())],
        "angles": [float(v) for v in rng.uniform(0, np.pi, n)],
        "amps": [float(v) for v in rng.uniform(*STREAKS["amp_hu"], n) * rng.choice([-1.0, 1.0], n)],
        "width_mm": float(rng.uniform(*STREAKS["width_mm"])),
        "decay_mm": STREAKS["decay_mm"]["paper" if paper else "test"],
    }


def fov_outside(spec):
    """(ny, nx) bool: pixels outside the padded reconstruction circle, or None."""
    fov = spec["extras"]["fov"]
    if fov is None:
        return None
    _, ny, nx = spec["shape"]
    _, dy, dx = spec["spacing"]
    _, oy, ox = spec["origin"]
    y = oy + dy * np.arange(ny)[:, None] - fov["centre_yx"][0]
    x = ox + dx * np.arange(nx)[None, :] - fov["centre_yx"][1]
    return (y * y + x * x) > fov["radius_mm"] ** 2
