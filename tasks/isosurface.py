"""Isosurface curvature from image derivatives (the paper's kernel method, docs/methods.md §b).

Curvature of the isosurface through a point follows from the gradient g and Hessian H of the
image there (Thirion & Gourdon; Monga & Benayoun). We report it in the *lumen convention*
(the paper's "sign correction"): the surface normal is the lumen normal n_L = -g/|g|, pointing
toward lower HU (air), so a polyp bulging into the air has k2 <= k1 < 0, H < 0 and K > 0, and
the air-filled colon tube seen from inside has H > 0. No separate normal function is needed:
the lumen normal is ``-g / |g|`` with g from :func:`ctc_cad.tasks.deriche.gradient_at`.

Public functions: :func:`isosurface_curvature`, :func:`kernel_curvature`.
"""

from __future__ import annotations

import numpy as np

from . import validate
from .deriche import _check_spacing, derivatives_at

__all__ = ["DEFAULT_EPS", "isosurface_curvature", "kernel_curvature"]

#: Gradient floor in HU/mm below which curvature is undefined (NaN): 1 % of the gradient of
#: a blurred air-tissue edge seen through the default kernels (a 1000 HU step with a 0.6 mm
#: PSF at 1.5/0.7/0.7 mm reads 250-305 HU/mm on the wall shell; docs/kernel.md).
DEFAULT_EPS = 3.0


def isosurface_curvature(g, hess, *, eps=DEFAULT_EPS):
    """Principal, mean and Gaussian curvature of the isosurface, lumen convention.

    With S = |g|² tr(H) - gᵀHg and adj(H) the adjugate:
    H_L = S / (2|g|³), K = gᵀ adj(H) g / |g|⁴, k1,2 = H_L ± sqrt(max(H_L² - K, 0)).

    Parameters
    ----------
    g : (..., 3) float
        Gradient in (z, y, x) order, HU/mm.
    hess : (..., 3, 3) float
        Hessian in (z, y, x) order, HU/mm² (symmetrised here).
    eps : float
        Gradient floor in HU/mm; where |g| < eps every curvature is NaN (the thin-fold failure
        the paper describes).

    Returns
    -------
    out : dict of (...) float64 arrays
        ``k1``, ``k2`` (k1 >= k2) and ``H`` in mm⁻¹, ``K`` in mm⁻², ``grad_norm`` in HU/mm.
        Lumen convention: a sphere of tissue of radius R in air gives k1 = k2 = H = -1/R.

    Examples
    --------
    I = 25 - r² (a ball of radius 5 mm, high inside) at the point (0, 0, 4) mm:

    >>> out = isosurface_curvature(np.array([-8.0, 0, 0]), -2 * np.eye(3))
    >>> float(out["H"]), float(out["K"]), float(out["k1"]), float(out["grad_norm"])
    (-0.25, 0.0625, -0.25, 8.0)
    """
    g = np.asarray(g, dtype=np.float64)
    hess = np.asarray(hess, dtype=np.float64)
    if g.ndim < 1 or g.shape[-1] != 3:
        raise ValueError(f"g must have shape (..., 3), got {g.shape}")
    if hess.shape != g.shape + (3,):
        raise ValueError(f"hess must have shape {g.shape + (3,)}, got {hess.shape}")
    eps = float(eps)
    if not (eps >= 0 and np.isfinite(eps)):
        raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
    gz, gy, gx = g[..., 0], g[..., 1], g[..., 2]
    hzz, hyy, hxx = hess[..., 0, 0], hess[..., 1, 1], hess[..., 2, 2]
    hzy = 0.5 * (hess[..., 0, 1] + hess[..., 1, 0])
    hzx = 0.5 * (hess[..., 0, 2] + hess[..., 2, 0])
    hyx = 0.5 * (hess[..., 1, 2] + hess[..., 2, 1])
    g2 = gz * gz + gy * gy + gx * gx
    gn = np.sqrt(g2)
    bad = ~(gn >= eps) | (gn == 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (
            gx * gx * (hyy + hzz)
            + gy * gy * (hxx + hzz)
            + gz * gz * (hxx + hyy)
            - 2.0 * (gx * gy * hyx + gx * gz * hzx + gy * gz * hzy)
        )
        mean = s / (2.0 * g2 * gn)
        adj_xx = hyy * hzz - hzy * hzy
        adj_yy = hxx * hzz - hzx * hzx
        adj_zz = hxx * hyy - hyx * hyx
        adj_xy = hzx * hzy - hyx * hzz
        adj_xz = hyx * hzy - hzx * hyy
        adj_yz = hyx * hzx - hxx * hzy
        gauss = (
            gx * gx * adj_xx
            + gy * gy * adj_yy
            + gz * gz * adj_zz
            + 2.0 * (gx * gy * adj_xy + gx * gz * adj_xz + gy * gz * adj_yz)
        ) / (g2 * g2)
    root = np.sqrt(np.maximum(mean * mean - gauss, 0.0))
    out = {"k1": mean + root, "k2": mean - root, "H": mean, "K": gauss}
    out = {k: np.where(bad, np.nan, v) for k, v in out.items()}
    out["grad_norm"] = gn
    return out


def kernel_curvature(
    volume,
    verts_mm,
    *,
    spacing,
    origin=(0.0, 0.0, 0.0),
    reading="E",
    eps=DEFAULT_EPS,
    interpolation="trilinear",
    alpha1=0.7,
    alpha2=0.1,
    taps_xy=9,
    taps_z=None,
):
    """Kernel-method curvature of the CT isosurface at mesh vertices.

    Derivatives come from :func:`ctc_cad.tasks.deriche.derivatives_at` (Deriche FIR kernels,
    only at the vertices), curvature from :func:`isosurface_curvature`. The lumen normal at a
    vertex is ``-g/|g|``.

    Parameters
    ----------
    volume : (Z, Y, X) array
        CT volume (or a chunk of it, read with :func:`~ctc_cad.tasks.deriche.filter_halo`) in HU.
    verts_mm : (V, 3) float
        Vertex positions in mm, (z, y, x), in the volume's frame.
    spacing : (3,) float
        (dz, dy, dx) in mm.
    origin : (3,) float
        Physical position (mm) of voxel index (0, 0, 0) of ``volume``.
    reading, interpolation, alpha1, alpha2, taps_xy, taps_z :
        As in :func:`~ctc_cad.tasks.deriche.derivatives_at`.
    eps : float
        Gradient floor in HU/mm (NaN curvature below it).

    Returns
    -------
    out : dict of (V,) float64 arrays
        ``k1``, ``k2``, ``H`` (mm⁻¹), ``K`` (mm⁻²), ``grad_norm`` (HU/mm); lumen convention.
    """
    spacing = _check_spacing(spacing)
    origin = np.asarray(validate.origin3(origin), dtype=np.float64)
    verts = validate.points3(verts_mm, name="verts_mm")
    pts = (verts - origin) / spacing
    g, hess = derivatives_at(
        volume,
        pts,
        spacing=spacing,
        reading=reading,
        interpolation=interpolation,
        alpha1=alpha1,
        alpha2=alpha2,
        taps_xy=taps_xy,
        taps_z=taps_z,
    )
    return isosurface_curvature(g, hess, eps=eps)
