"""Rendering a dataset slab by slab: analytic partial volume, PSF, CT noise, the 12-bit scale.

Partial volume is analytic (each structure's occupancy ramps linearly over one voxel across its
signed distance), then a Gaussian point-spread function is applied with
``scipy.ndimage.gaussian_filter`` (sigma in voxels per axis) and correlated Gaussian noise whose
standard deviation grows from air to tissue. Rendering is per z-slab and exact: a slab equals
the same slices of the whole volume (the PSF halo is rendered around it, the noise of each slice
comes from its own seeded stream, and no reduction depends on the slab's extent).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from .acquisition import fov_outside
from .geometry import lerp, ramp
from .params import AIR_HU, HU_RANGE, LABELS, SOFT_TEXTURE_HU
from .render_colon import colon, paint, paint_tube
from .render_extras import paint_organs, paint_other_air, paint_table
from .sdf import ellipsoid_sdf
from .voxels import Grid, grid

__all__ = ["halo_slices", "render", "render_block", "render_slabs"]

_L = LABELS


def halo_slices(spec):
    """Slices of context each side a slab needs for the point-spread function."""
    sig = spec["acquisition"]["psf_mm"] / spec["spacing"][0]
    return int(math.ceil(4.0 * sig)) + 1


def _body(spec, g: Grid):
    """Body outline field, and the HU and labels of the textured interior, muscle and fat layers."""
    pat = spec["patient"]
    tis, b, w = pat["tissue"], pat["body"], g.w
    qz, qy, qx = g.qz, g.qy, g.qx
    # body outline (ellipse, slow wobble along z), subcutaneous fat, muscle, textured interior
    wob = 1.0 + b["wobble"] * np.sin(2 * np.pi * qz / b["wobble_len"] + b["wobble_phase"])
    body_sdf = ellipsoid_sdf(qx, qy, np.zeros_like(qx), b["ax"] * wob, b["ay"] * wob, 1.0)
    tex = 0.0
    for wv, ph in tis["waves"]:
        tex = tex + np.sin(wv[0] * qz + wv[1] * qy + wv[2] * qx + ph)
    tex = tex / math.sqrt(3.0)  # ~unit variance
    fat_thr = -0.5 + 1.0 * (0.5 - tis["fat_fraction"]) * 2
    fat_occ = np.clip((tex - fat_thr) * 2.0, 0.0, 1.0)  # soft fat/organ boundaries
    hu = lerp(tis["soft_hu"] + SOFT_TEXTURE_HU * np.sin(3.1 * tex), tis["fat_hu"], fat_occ)
    lab = np.where(fat_occ > 0.5, _L["fat"], _L["body"]).astype(np.uint8)
    band_m = -(body_sdf + b["subq_mm"] + b["muscle_mm"])
    hu = lerp(hu, tis["muscle_hu"], ramp(band_m, w))
    lab[band_m < 0] = _L["body"]
    band_f = -(body_sdf + b["subq_mm"])
    hu = lerp(hu, tis["fat_hu"], ramp(band_f, w))
    lab[band_f < 0] = _L["fat"]
    return body_sdf, hu, lab


def _raw(spec, k0, k1):
    """Pre-PSF HU (float32) and labels (uint8) of global slices k0..k1-1 (may exceed the volume).

    The order of the layers matters (each is painted over the ones before): body, colon and its
    objects, organs, rectal tube, other air, the air outside the body, the table, the padding.
    """
    g = grid(spec, k0, k1)
    body_sdf, hu, lab = _body(spec, g)
    c = colon(spec, g)
    hu = paint(spec, g, c, hu, lab)
    paint_organs(spec, g, hu, lab)
    paint_tube(spec, g, c, hu, lab)
    paint_other_air(spec, g, hu, lab)
    hu = lerp(AIR_HU, hu, ramp(body_sdf, g.w))
    lab[body_sdf >= 0] = _L["outside"]
    hu = np.asarray(hu, dtype=np.float32)
    paint_table(spec, hu, lab, g.py, ramp(body_sdf, g.w) == 0)
    out_fov = fov_outside(spec)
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
    out = np.clip(np.rint(out), *HU_RANGE).astype(np.int16)
    out_fov = fov_outside(spec)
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
