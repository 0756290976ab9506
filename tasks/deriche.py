"""Deriche-family derivative filters for the kernel curvature method.

The paper (Huang, Summers & Hara 2005, §2.1) estimates the partial derivatives of the CT volume
with "Deriche filters with the smoothing parameters α1 = 0.7 and α2 = 0.1" and kernel sizes
"9x9x3 or 9x9x5". We implement them as *truncated FIR* kernels of Deriche's exponential family,
renormalised on the truncated support so that they are exact on low-order polynomials
(docs/methods.md §a4). The recursive (IIR) form is kept only as a reference for tests
(:func:`iir_deriche`).

Conventions: axis order (z, y, x), spacing in mm, derivatives in HU/mm and HU/mm²,
correlation-form kernels (``scipy.ndimage.correlate1d``), ``mode="nearest"`` at borders.

Public functions: :func:`fir_kernel`, :func:`iir_deriche`, :func:`kernel_table`,
:func:`volume_derivatives`, :func:`derivatives_at`, :func:`gradient_at`, :func:`filter_halo`.

References
----------
R. Deriche, "Using Canny's criteria to derive a recursively implemented optimal edge detector",
IJCV 1(2), 1987. O. Monga, S. Benayoun, "Using partial derivatives of 3D images to extract typical
surface features", CVIU 61(2), 1995.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy import ndimage

from . import validate

__all__ = [
    "DERIVATIVES",
    "READINGS",
    "fir_kernel",
    "iir_deriche",
    "kernel_table",
    "choose_taps_z",
    "volume_derivatives",
    "derivatives_at",
    "gradient_at",
    "filter_halo",
]

#: Readings of the paper's "α1 = 0.7, α2 = 0.1" (docs/methods.md §a5):
#: "E" α1 for every factor of the gradient kernels, α2 for every factor of the Hessian kernels;
#: "A" α1 for the y and x factors, α2 for the z factor; "B" α1 for smoothing factors, α2 for
#: derivative factors.
READINGS = ("E", "A", "B")

#: The nine derivatives, name -> derivative orders along (z, y, x).
DERIVATIVES = {
    "z": (1, 0, 0),
    "y": (0, 1, 0),
    "x": (0, 0, 1),
    "zz": (2, 0, 0),
    "yy": (0, 2, 0),
    "xx": (0, 0, 2),
    "zy": (1, 1, 0),
    "zx": (1, 0, 1),
    "yx": (0, 1, 1),
}
_HESS_KEYS = ("zz", "yy", "xx", "zy", "zx", "yx")
# (row, col) of each Hessian entry in the (z, y, x) matrix
_HESS_IJ = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


# --------------------------------------------------------------------------------------------
# 1-D kernels


def _check_alpha(alpha):
    alpha = float(alpha)
    if not (np.isfinite(alpha) and alpha > 0):
        raise ValueError(f"alpha must be a positive finite number, got {alpha!r}")
    return alpha


def _check_order(order):
    if order not in (0, 1, 2):
        raise ValueError(f"order must be 0, 1 or 2, got {order!r}")
    return int(order)


def fir_kernel(alpha, taps, order):
    """Truncated Deriche kernel, renormalised on its support (docs/methods.md §a4).

    Parameters
    ----------
    alpha : float
        Deriche parameter per sample (> 0; larger is narrower).
    taps : int
        Odd kernel length >= 3; the support is ``j = -r..r`` with ``r = taps // 2``.
    order : {0, 1, 2}
        Derivative order.

    Returns
    -------
    kernel : (taps,) float64
        Correlation-form weights ``w[j + r]``: ``y[n] = sum_j w[j + r] * x[n + j]``.
        Moments: order 0 ``sum w = 1``; order 1 ``sum j w = 1`` (odd); order 2 ``sum w = 0``,
        ``sum j² w = 2`` (even). Hence exact on polynomials of degree 2 (degree 3 for order 2).

    Examples
    --------
    >>> np.round(fir_kernel(0.7, 3, 1), 12)
    array([-0.5,  0. ,  0.5])
    """
    alpha = _check_alpha(alpha)
    order = _check_order(order)
    if int(taps) != taps or taps < 3 or taps % 2 != 1:
        raise ValueError(f"taps must be an odd integer >= 3, got {taps!r}")
    r = int(taps) // 2
    j = np.arange(-r, r + 1, dtype=np.float64)
    aj = np.abs(j)
    w = np.exp(-alpha * aj)
    if order == 0:
        k = (1.0 + alpha * aj) * w
        return k / k.sum()
    if order == 1:
        k = j * w
        return k / np.dot(j, k)
    k2 = w.sum() / np.dot(aj, w)  # makes sum(k) = 0 exactly; -> sinh(alpha) for long support
    k = (1.0 - k2 * aj) * w
    k -= k.mean()  # remove the rounding residue of the zero sum
    return 2.0 * k / np.dot(j * j, k)


def _iir_coefficients(alpha, order):
    """(b_causal, b_anticausal, a) of the §a3 recurrences, lfilter layout."""
    e = math.exp(-alpha)
    a = np.array([1.0, -2.0 * e, e * e])
    if order == 0:
        k0 = (1.0 - e) ** 2 / (1.0 + 2.0 * alpha * e - e * e)
        bp = [k0, k0 * (alpha - 1.0) * e]
        bm = [0.0, k0 * (alpha + 1.0) * e, -k0 * e * e]
    elif order == 1:
        c = (1.0 - e) ** 3 / (2.0 * (1.0 + e))
        bp = [0.0, -c]
        bm = [0.0, c]
    else:
        k1 = -2.0 * (1.0 - e) ** 3 / (1.0 + e) ** 3
        k2 = (1.0 - e * e) / (2.0 * e)
        bp = [k1, -k1 * (1.0 + k2) * e]
        bm = [0.0, k1 * (1.0 - k2) * e, -k1 * e * e]
    return np.array(bp), np.array(bm), a


def _lfilter_steady(b, a, x, axis):
    """lfilter along ``axis`` started in the steady state of the first sample (edge extension)."""
    # imported here: scipy.signal takes about 0.6 s to import, and only this reference form
    # needs it; the mesh stage's gradient imports this module on its first slab
    from scipy import signal

    zi = signal.lfilter_zi(b, a)
    first = np.take(x, [0], axis=axis)
    shape = [1] * x.ndim
    shape[axis] = zi.size
    return signal.lfilter(b, a, x, axis=axis, zi=zi.reshape(shape) * first)[0]


def iir_deriche(x, alpha, order, *, axis=-1):
    """Recursive Deriche filter (causal + anti-causal, docs/methods.md §a3); reference only.

    Parameters
    ----------
    x : (..., n, ...) array_like
        Signal(s); filtered along ``axis``.
    alpha : float
        Deriche parameter per sample (> 0).
    order : {0, 1, 2}
        0 smoothing (unit DC gain), 1 first derivative (+slope on an increasing ramp),
        2 second derivative (exact on cubics).
    axis : int
        Axis to filter along.

    Returns
    -------
    y : float64 array, same shape as ``x``
        Per-sample derivative (no spacing division). Both passes start from the steady state of
        the edge sample (constant extension, as in ITK), so results are exact only at least
        ~10/alpha samples away from the borders.
    """
    alpha = _check_alpha(alpha)
    order = _check_order(order)
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 0 or x.shape[axis] < 3:
        raise ValueError("x must have at least 3 samples along axis")
    axis = axis % x.ndim
    bp, bm, a = _iir_coefficients(alpha, order)
    yp = _lfilter_steady(bp, a, x, axis)
    xr = np.flip(x, axis=axis)
    ym = np.flip(_lfilter_steady(bm, a, xr, axis), axis=axis)
    return yp + ym


# --------------------------------------------------------------------------------------------
# kernel tables


def _check_spacing(spacing):
    return np.asarray(validate.spacing3(spacing), dtype=np.float64)


def _kernel_sigma(alpha, taps):
    """Standard deviation (samples) of the order-0 FIR kernel."""
    k = fir_kernel(alpha, taps, 0)
    j = np.arange(taps) - taps // 2
    return math.sqrt(float(np.dot(j * j, k)))


def choose_taps_z(spacing, *, taps_xy=9, alpha1=0.7):
    """Number of z taps that matches the in-plane smoothing width in mm.

    The paper used 9x9x3 or 9x9x5 "depending on the ratio of spatial resolution". Rule: among
    odd ``taps_z`` in ``3..taps_xy``, pick the one whose order-0 kernel at ``alpha1`` has the
    standard deviation in mm (``sigma_z * dz``) closest, in ratio, to the in-plane one
    (``sigma_xy * mean(dy, dx)``). With 9 taps and alpha1 = 0.7 this gives 3 taps for
    dz/dxy >= 1.993, 5 taps for 1.364 <= dz/dxy < 1.993, 7 for 1.091 <= dz/dxy < 1.364 and
    9 below (isotropic). The paper's voxels (0.64-0.88 mm, 1.5 mm slices: ratio 1.70-2.34)
    fall on both sides of the 3/5 switch, as its "9x9x3 or 9x9x5" says.

    Parameters
    ----------
    spacing : (3,) float
        (dz, dy, dx) in mm.
    taps_xy : int
        In-plane kernel length.
    alpha1 : float
        Smoothing parameter used for the width match.

    Returns
    -------
    taps_z : int
    """
    dz, dy, dx = _check_spacing(spacing)
    target = _kernel_sigma(alpha1, taps_xy) * 0.5 * (dy + dx)
    best, best_err = 3, np.inf
    for t in range(3, int(taps_xy) + 1, 2):
        err = abs(math.log(_kernel_sigma(alpha1, t) * dz / target))
        if err < best_err - 1e-12:
            best, best_err = t, err
    return best


def _resolve_taps(spacing, taps_xy, taps_z, alpha1):
    if int(taps_xy) != taps_xy or taps_xy < 3 or taps_xy % 2 != 1:
        raise ValueError(f"taps_xy must be an odd integer >= 3, got {taps_xy!r}")
    if taps_z is None:
        taps_z = choose_taps_z(spacing, taps_xy=taps_xy, alpha1=alpha1)
    elif int(taps_z) != taps_z or taps_z < 3 or taps_z % 2 != 1:
        raise ValueError(f"taps_z must be an odd integer >= 3 or None, got {taps_z!r}")
    return int(taps_z), int(taps_xy), int(taps_xy)


def _factor_alphas(name, reading, alpha1, alpha2):
    """alpha of the (z, y, x) factors of derivative ``name`` under ``reading``."""
    orders = DERIVATIVES[name]
    if reading == "E":
        a = alpha1 if sum(orders) == 1 else alpha2
        return (a, a, a)
    if reading == "A":
        return (alpha2, alpha1, alpha1)
    if reading == "B":
        return tuple(alpha1 if o == 0 else alpha2 for o in orders)
    raise ValueError(f"reading must be one of {READINGS}, got {reading!r}")


def kernel_table(spacing, *, reading="E", alpha1=0.7, alpha2=0.1, taps_xy=9, taps_z=None):
    """Separable 1-D kernels of the nine derivatives.

    Parameters
    ----------
    spacing : (3,) float
        (dz, dy, dx) in mm; only used to choose ``taps_z`` when it is None
        (:func:`choose_taps_z`).
    reading : {"E", "A", "B"}
        How α1/α2 are assigned (docs/methods.md §a5, module constant :data:`READINGS`).
    alpha1, alpha2 : float
        Deriche parameters per sample.
    taps_xy : int
        Kernel length along y and x (odd).
    taps_z : int or None
        Kernel length along z (odd); None chooses it from the spacing.

    Returns
    -------
    table : dict
        ``table[name] = (kz, ky, kx)`` for ``name`` in :data:`DERIVATIVES`
        (``"z", "y", "x", "zz", "yy", "xx", "zy", "zx", "yx"``); each a correlation-form
        :func:`fir_kernel` in index units (divide the filtered result by
        ``prod(spacing**orders)`` for mm units).
    """
    alpha1 = _check_alpha(alpha1)
    alpha2 = _check_alpha(alpha2)
    if reading not in READINGS:
        raise ValueError(f"reading must be one of {READINGS}, got {reading!r}")
    taps = _resolve_taps(spacing, taps_xy, taps_z, alpha1)
    cache = {}
    table = {}
    for name, orders in DERIVATIVES.items():
        alphas = _factor_alphas(name, reading, alpha1, alpha2)
        factors = []
        for t, a, o in zip(taps, alphas, orders, strict=True):
            key = (t, a, o)
            if key not in cache:
                cache[key] = fir_kernel(a, t, o)
            factors.append(cache[key])
        table[name] = tuple(factors)
    return table


def filter_halo(spacing, *, taps_xy=9, taps_z=None, alpha1=0.7, interpolation="trilinear"):
    """Voxel half-widths a chunk must be read with so border points see full kernels.

    Parameters
    ----------
    spacing : (3,) float
        (dz, dy, dx) in mm.
    taps_xy, taps_z, alpha1 :
        As in :func:`kernel_table` (``alpha1`` only matters when ``taps_z`` is None).
    interpolation : {"trilinear", "nearest"}
        Trilinear interpolation needs one extra voxel.

    Returns
    -------
    halo : tuple of 3 int
        (hz, hy, hx) in voxels: derivatives at any point at least this far inside a chunk equal
        those computed on the whole volume.
    """
    _check_interpolation(interpolation)
    tz, ty, tx = _resolve_taps(spacing, taps_xy, taps_z, alpha1)
    extra = 1 if interpolation == "trilinear" else 0
    return (tz // 2 + extra, ty // 2 + extra, tx // 2 + extra)


def _check_interpolation(interpolation):
    if interpolation not in ("trilinear", "nearest"):
        raise ValueError(f"interpolation must be 'trilinear' or 'nearest', got {interpolation!r}")


def _scale(spacing, name):
    return float(np.prod(spacing ** np.array(DERIVATIVES[name], dtype=np.float64)))


# --------------------------------------------------------------------------------------------
# whole-volume derivatives


def _check_volume(volume):
    return validate.volume3d(volume, name="volume", numeric=True)


def volume_derivatives(
    volume, *, spacing, reading="E", alpha1=0.7, alpha2=0.1, taps_xy=9, taps_z=None, names=None
):
    """Gradient and Hessian of a whole volume by separable FIR correlation.

    Parameters
    ----------
    volume : (Z, Y, X) array
        CT volume in HU.
    spacing : (3,) float
        (dz, dy, dx) in mm.
    reading, alpha1, alpha2, taps_xy, taps_z :
        As in :func:`kernel_table`.
    names : iterable of str, optional
        Compute only these of :data:`DERIVATIVES` (default all nine).

    Returns
    -------
    out : dict
        ``"g"``: (3, Z, Y, X) float64 gradient (dI/dz, dI/dy, dI/dx) in HU/mm (only when all of
        "z", "y", "x" are computed); ``"zz", "yy", "xx", "zy", "zx", "yx"``: (Z, Y, X) float64
        Hessian entries in HU/mm². Borders use ``mode="nearest"``.

    Notes
    -----
    Holds up to ~20 float64 copies of the volume (shared intermediate passes): meant for chunks,
    phantoms and tests. At mesh vertices use :func:`derivatives_at`, which builds none.
    """
    volume = _check_volume(volume)
    spacing = _check_spacing(spacing)
    table = kernel_table(
        spacing, reading=reading, alpha1=alpha1, alpha2=alpha2, taps_xy=taps_xy, taps_z=taps_z
    )
    names = list(DERIVATIVES) if names is None else list(names)
    for n in names:
        if n not in DERIVATIVES:
            raise ValueError(f"unknown derivative name {n!r}; expected one of {list(DERIVATIVES)}")
    vol = volume.astype(np.float64, copy=False)
    # share the x pass, then the (x, y) passes, between derivatives
    xpass, xypass, res = {}, {}, {}
    for n in names:
        kz, ky, kx = table[n]
        kx_key = kx.tobytes()
        if kx_key not in xpass:
            xpass[kx_key] = ndimage.correlate1d(vol, kx, axis=2, mode="nearest")
        xy_key = (kx_key, ky.tobytes())
        if xy_key not in xypass:
            xypass[xy_key] = ndimage.correlate1d(xpass[kx_key], ky, axis=1, mode="nearest")
        out = ndimage.correlate1d(xypass[xy_key], kz, axis=0, mode="nearest")
        out /= _scale(spacing, n)
        res[n] = out
    if all(n in res for n in ("z", "y", "x")):
        res["g"] = np.stack([res.pop("z"), res.pop("y"), res.pop("x")])
    return res


# --------------------------------------------------------------------------------------------
# derivatives at points (gather + separable contraction, numba)


# ~100 lines: one numba kernel, the per-point loop nest (window, separable taps, trilinear
# weights) the JIT needs in one function
@njit(cache=True, nogil=True)
def _points_kernel(vol, pts, kz, ky, kx, pairs, derivs, nearest, out):  # pragma: no cover
    # For each point: copy the clamped (tz+1, ty+1, tx+1) block, fold the linear
    # interpolation weights into each 1-D kernel (trilinear x separable = separable),
    # then contract x, y, z sharing partial sums between derivatives.
    nzv, nyv, nxv = vol.shape
    tz = kz.shape[1]
    ty = ky.shape[1]
    tx = kx.shape[1]
    rz = tz // 2
    ry = ty // 2
    rx = tx // 2
    bz = tz + 1
    by = ty + 1
    bx = tx + 1
    nkz = kz.shape[0]
    nky = ky.shape[0]
    nkx = kx.shape[0]
    npair = pairs.shape[0]
    nder = derivs.shape[0]
    nrow = bz * by
    block = np.empty((bx, nrow))  # x-major, so the x contraction is a vectorisable axpy
    ez = np.empty((nkz, bz))
    ey = np.empty((nky, by))
    ex = np.empty((nkx, bx))
    sx = np.empty((nkx, nrow))
    sxy = np.empty((npair, bz))
    iz = np.empty(bz, np.int64)
    iy = np.empty(by, np.int64)
    ix = np.empty(bx, np.int64)
    for p in range(pts.shape[0]):
        pz = pts[p, 0]
        py = pts[p, 1]
        px = pts[p, 2]
        if nearest:
            z0 = int(math.floor(pz + 0.5))
            y0 = int(math.floor(py + 0.5))
            x0 = int(math.floor(px + 0.5))
            fz = 0.0
            fy = 0.0
            fx = 0.0
        else:
            z0 = int(math.floor(pz))
            y0 = int(math.floor(py))
            x0 = int(math.floor(px))
            fz = pz - z0
            fy = py - y0
            fx = px - x0
        for m in range(bz):
            iz[m] = min(max(z0 - rz + m, 0), nzv - 1)
        for m in range(by):
            iy[m] = min(max(y0 - ry + m, 0), nyv - 1)
        for m in range(bx):
            ix[m] = min(max(x0 - rx + m, 0), nxv - 1)
        for a in range(bz):
            for b in range(by):
                r = a * by + b
                for c in range(bx):
                    block[c, r] = vol[iz[a], iy[b], ix[c]]
        for k in range(nkz):
            ez[k, 0] = (1.0 - fz) * kz[k, 0]
            for m in range(1, tz):
                ez[k, m] = (1.0 - fz) * kz[k, m] + fz * kz[k, m - 1]
            ez[k, tz] = fz * kz[k, tz - 1]
        for k in range(nky):
            ey[k, 0] = (1.0 - fy) * ky[k, 0]
            for m in range(1, ty):
                ey[k, m] = (1.0 - fy) * ky[k, m] + fy * ky[k, m - 1]
            ey[k, ty] = fy * ky[k, ty - 1]
        for k in range(nkx):
            ex[k, 0] = (1.0 - fx) * kx[k, 0]
            for m in range(1, tx):
                ex[k, m] = (1.0 - fx) * kx[k, m] + fx * kx[k, m - 1]
            ex[k, tx] = fx * kx[k, tx - 1]
        for k in range(nkx):
            w = ex[k, 0]
            for r in range(nrow):
                sx[k, r] = block[0, r] * w
            for c in range(1, bx):
                w = ex[k, c]
                for r in range(nrow):
                    sx[k, r] += block[c, r] * w
        for q in range(npair):
            kxi = pairs[q, 0]
            kyi = pairs[q, 1]
            for a in range(bz):
                s = 0.0
                for b in range(by):
                    s += sx[kxi, a * by + b] * ey[kyi, b]
                sxy[q, a] = s
        for d in range(nder):
            q = derivs[d, 0]
            kzi = derivs[d, 1]
            s = 0.0
            for a in range(bz):
                s += sxy[q, a] * ez[kzi, a]
            out[p, d] = s


def _plan(table, names):
    """Deduplicated kernel stacks and index tables for :func:`_points_kernel`."""
    stacks = ([], [], [])
    keys = ({}, {}, {})

    def idx(axis, k):
        key = k.tobytes()
        if key not in keys[axis]:
            keys[axis][key] = len(stacks[axis])
            stacks[axis].append(k)
        return keys[axis][key]

    pair_keys, pairs, derivs = {}, [], []
    for n in names:
        kz, ky, kx = table[n]
        izk, iyk, ixk = idx(0, kz), idx(1, ky), idx(2, kx)
        if (ixk, iyk) not in pair_keys:
            pair_keys[(ixk, iyk)] = len(pairs)
            pairs.append((ixk, iyk))
        derivs.append((pair_keys[(ixk, iyk)], izk))
    kz, ky, kx = (np.ascontiguousarray(np.stack(s)) for s in stacks)
    return (kz, ky, kx, np.asarray(pairs, dtype=np.int64), np.asarray(derivs, dtype=np.int64))


def _check_points(points_idx, shape):
    try:
        pts = np.asarray(points_idx, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("points_idx must be a (N, 3) array of float voxel indices") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_idx must have shape (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points_idx contains NaN or infinite values")
    hi = np.asarray(shape, dtype=np.float64) - 1.0
    if pts.size and (np.any(pts < -0.5) or np.any(pts > hi + 0.5)):
        raise ValueError("points_idx lies outside the volume (more than 0.5 voxel beyond an edge)")
    # nearest-mode semantics for the interpolation too: the derivative field is extended
    # with its edge values
    return np.clip(pts, 0.0, hi)


def _derivs_at(volume, points_idx, spacing, names, interpolation, batch, kw):
    volume = _check_volume(volume)
    spacing = _check_spacing(spacing)
    _check_interpolation(interpolation)
    if int(batch) != batch or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    pts = _check_points(points_idx, volume.shape)
    table = kernel_table(spacing, **kw)
    kz, ky, kx, pairs, derivs = _plan(table, names)
    if not volume.dtype.isnative:  # numba reads native byte order only
        vol = np.ascontiguousarray(volume, dtype=np.float64)
    elif volume.dtype.kind in "iu" and volume.dtype.itemsize <= 2:
        vol = (
            np.ascontiguousarray(volume, dtype=np.int16)
            if volume.dtype == np.uint8
            else np.ascontiguousarray(volume)
        )
    elif volume.dtype == np.float32:
        vol = np.ascontiguousarray(volume)
    else:
        vol = np.ascontiguousarray(volume, dtype=np.float64)
    n = pts.shape[0]
    out = np.empty((n, len(names)), dtype=np.float64)
    if n == 0:
        return out
    # visiting points in memory order keeps the gathered blocks in cache
    cell = pts.astype(np.int64)  # pts >= 0 after clipping, so truncation is floor
    order = np.argsort((cell[:, 0] * vol.shape[1] + cell[:, 1]) * vol.shape[2] + cell[:, 2])
    nearest = interpolation == "nearest"
    buf = np.empty((min(batch, n), len(names)))
    for s in range(0, n, batch):
        sel = order[s : s + batch]
        res = buf[: sel.size]
        _points_kernel(vol, pts[sel], kz, ky, kx, pairs, derivs, nearest, res)
        out[sel] = res
    out /= np.array([_scale(spacing, nm) for nm in names])
    return out


def derivatives_at(
    volume,
    points_idx,
    *,
    spacing,
    reading="E",
    interpolation="trilinear",
    alpha1=0.7,
    alpha2=0.1,
    taps_xy=9,
    taps_z=None,
    batch=65536,
):
    """Gradient and Hessian at given points, computed only where needed (docs/methods.md §a6).

    For each point the clamped voxel neighbourhood is gathered and contracted with the
    separable kernels; the derivatives of the 8 surrounding voxels are trilinearly
    interpolated to the sub-voxel point. The result equals
    ``scipy.ndimage.map_coordinates(volume_derivatives(...)[...], points.T, order=1,
    mode="nearest")`` (``order=0`` for ``interpolation="nearest"``) up to rounding, without
    building any full-size derivative volume.

    Parameters
    ----------
    volume : (Z, Y, X) array
        CT volume in HU (int16, uint8, float32 or float64 are read directly; other dtypes are
        converted to float64).
    points_idx : (N, 3) float
        Points in voxel index coordinates (z, y, x). Must lie within 0.5 voxel of the volume;
        points beyond the edge voxel centres are clamped onto them.
    spacing : (3,) float
        (dz, dy, dx) in mm.
    reading, alpha1, alpha2, taps_xy, taps_z :
        As in :func:`kernel_table`.
    interpolation : {"trilinear", "nearest"}
        Trilinear interpolation of the 8 surrounding voxels' derivatives, or the nearest voxel
        (ties round up).
    batch : int
        Points per batch (bounds the scratch memory).

    Returns
    -------
    g : (N, 3) float64
        Gradient (dI/dz, dI/dy, dI/dx) in HU/mm.
    hess : (N, 3, 3) float64
        Symmetric Hessian in HU/mm², rows and columns in (z, y, x) order.
    """
    kw = dict(reading=reading, alpha1=alpha1, alpha2=alpha2, taps_xy=taps_xy, taps_z=taps_z)
    d = _derivs_at(volume, points_idx, spacing, list(DERIVATIVES), interpolation, batch, kw)
    g = np.ascontiguousarray(d[:, :3])
    hess = np.empty((d.shape[0], 3, 3))
    for col, (i, j) in enumerate(_HESS_IJ, start=3):
        hess[:, i, j] = d[:, col]
        hess[:, j, i] = d[:, col]
    return g, hess


def gradient_at(
    volume,
    points_idx,
    *,
    spacing,
    reading="E",
    interpolation="trilinear",
    alpha1=0.7,
    alpha2=0.1,
    taps_xy=9,
    taps_z=None,
    batch=65536,
):
    """Gradient only, at given points (for vertex normals: the lumen normal is -g/|g|).

    Parameters and semantics as in :func:`derivatives_at`.

    Returns
    -------
    g : (N, 3) float64
        Gradient (dI/dz, dI/dy, dI/dx) in HU/mm.
    """
    kw = dict(reading=reading, alpha1=alpha1, alpha2=alpha2, taps_xy=taps_xy, taps_z=taps_z)
    return _derivs_at(volume, points_idx, spacing, ["z", "y", "x"], interpolation, batch, kw)
