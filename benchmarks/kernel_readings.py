"""Calibration of the kernel method's mean curvature on a CT-like ball (docs/methods.md §a5).

Prints the ratio H_L / (-1/r) at shell voxels (|r - R| < 0.35 mm) of an analytic erfc ball
(1000 HU step, Gaussian PSF), grid 1.5/0.7/0.7 mm (z, y, x), for the readings A, B, E of
"alpha1 = 0.7, alpha2 = 0.1" and the kernel sizes 9x9x3 and 9x9x5.

    python benchmarks/kernel_readings.py            # ratio table
    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 \\
        python benchmarks/kernel_readings.py --speed  # + vertices/s
"""

import argparse
import time

import numpy as np
from scipy import special

from ctc_cad.tasks.deriche import derivatives_at
from ctc_cad.tasks.isosurface import isosurface_curvature, kernel_curvature

SPACING = np.array([1.5, 0.7, 0.7])
OFFSET = np.array([0.31, 0.17, -0.12])  # ball centre off the voxel grid, mm


def ball(radius, psf, noise=0.0, seed=0):
    shape = tuple(int(np.ceil(2 * (radius + 5.0) / s)) + 1 for s in SPACING)
    centre = (np.array(shape) - 1) / 2 * SPACING + OFFSET
    x = np.stack(np.indices(shape, dtype=float), -1) * SPACING - centre
    r = np.sqrt((x**2).sum(-1))
    vol = -1000 + 1000 * 0.5 * special.erfc((r - radius) / (np.sqrt(2) * psf))
    if noise:
        vol = vol + np.random.default_rng(seed).normal(0, noise, vol.shape)
    shell = np.abs(r - radius) < 0.35
    return vol, np.argwhere(shell) * SPACING, r[shell]


def ratio(radius, reading, taps_z, psf=0.6, noise=0.0):
    vol, verts, r = ball(radius, psf, noise)
    h = kernel_curvature(vol, verts, spacing=SPACING, reading=reading, taps_z=taps_z)["H"]
    q = h * -r
    return q.mean(), q.std()


def table():
    print(
        f"erfc ball, PSF 0.6 mm, spacing {tuple(float(s) for s in SPACING)} mm (z, y, x); "
        "mean (SD) of H_L / (-1/r) at voxels with |r - R| < 0.35 mm"
    )
    print()
    print("| kernel | R | A | B | E |")
    print("|---|---|---|---|---|")
    for taps_z in (3, 5):
        for radius in (3.0, 5.0):
            cells = []
            for reading in ("A", "B", "E"):
                m, s = ratio(radius, reading, taps_z)
                cells.append(f"{m:.3f} ({s:.3f})")
            print(f"| 9×9×{taps_z} | {radius:g} mm | " + " | ".join(cells) + " |")
    print()
    m_n, _ = ratio(5.0, "E", 3, noise=30.0)
    m_a, _ = ratio(5.0, "A", 3, psf=2.0)
    m_e, _ = ratio(5.0, "E", 3, psf=2.0)
    print(f"R = 5 mm, 9×9×3: E with 30 HU white noise {m_n:.3f}; PSF 2 mm: A {m_a:.3f}, E {m_e:.3f}")


def speed(n=500_000, shape=(400, 512, 512)):
    """Time the point path on random points (numbers depend on the machine's load)."""
    rng = np.random.default_rng(0)
    vol = rng.integers(-1024, 1000, size=shape, dtype=np.int16)
    pts = rng.uniform(0, np.array(shape) - 1, size=(n, 3))
    derivatives_at(vol, pts[:10], spacing=SPACING)  # numba compile / cache load
    wall = cpu = np.inf
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        g, hess = derivatives_at(vol, pts, spacing=SPACING)
        isosurface_curvature(g, hess)
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)  # robust to a shared machine
    print(
        f"derivatives_at + isosurface_curvature, {n} random points in a {shape} int16 volume, "
        f"9×9×3, trilinear, best of 3: wall {wall:.2f} s = {n / wall:,.0f} vertices/s; "
        f"CPU {cpu:.2f} s = {n / cpu:,.0f} vertices/s"
    )


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", action="store_true", help="also time the point path")
    args = ap.parse_args()
    table()
    if args.speed:
        speed()
