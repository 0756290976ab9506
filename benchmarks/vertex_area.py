"""Mean vertex area of the wall mesh at CT resolutions, and what the paper's N = 9-16 vertices
mean in mm² there (docs/workflow.md, "Candidate size").

The mesh is the pipeline's own (tasks.pipeline.prepare_surface) of an air-filled ball of radius
20 mm in soft tissue, which averages over every orientation of the wall to the voxel grid.

    python benchmarks/vertex_area.py
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ctc_cad.tasks.candidates import equivalent_diameter, vertex_areas
from ctc_cad.tasks.pipeline import prepare_surface

RESOLUTIONS = [  # (label, (dz, dy, dx) mm)
    ("paper, finest (1.5 mm slices, 0.64 mm pixels)", (1.5, 0.64, 0.64)),
    ("paper, middle (1.5 mm, 0.76 mm)", (1.5, 0.76, 0.76)),
    ("paper, coarsest (1.5 mm, 0.88 mm)", (1.5, 0.88, 0.88)),
    ("1.25 mm slices, 0.7 mm pixels", (1.25, 0.7, 0.7)),
    ("1.0 mm slices, 0.7 mm pixels", (1.0, 0.7, 0.7)),
    ("0.625 mm slices, 0.7 mm pixels", (0.625, 0.7, 0.7)),
]
R = 20.0


def mean_vertex_area(spacing):
    half = R + 6.0
    n = [int(2 * half / s) + 1 for s in spacing]
    grids = np.meshgrid(*[np.arange(k) * s - half for k, s in zip(n, spacing, strict=True)], indexing="ij")
    r = np.sqrt(sum(g**2 for g in grids))
    hu = ndimage.gaussian_filter(np.where(r < R, -1000.0, 40.0), 0.7)
    surf = prepare_surface(hu, spacing=spacing)
    a = vertex_areas(surf["verts"], surf["faces"])
    return float(a.mean()), len(a), float(a.sum())


def main():
    print("| resolution | mean vertex area (mm²) | N = 9 | N = 16 | 4πR² check |")
    print("|---|---|---|---|---|")
    for label, sp in RESOLUTIONS:
        m, nv, total = mean_vertex_area(sp)
        cells = []
        for N in (9, 16):
            cells.append(f"{N * m:.1f} mm² (d ≈ {float(equivalent_diameter(N * m)):.1f} mm)")
        print(f"| {label} | {m:.3f} | {cells[0]} | {cells[1]} | {total / (4 * np.pi * R**2):.3f} |")


if __name__ == "__main__":
    main()
