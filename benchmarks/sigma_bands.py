"""Could the σ task's bands be chosen before the mesh exists, from the lumen alone?

    python benchmarks/sigma_bands.py DATA_DIR RESULTS_DIR

For every ``DATA_DIR/*.zarr`` with a finished ``RESULTS_DIR/<id>/mesh.npz`` (a ``ctc-cad run``
of it): the bands the σ task reads (``tasks.psf.profile_picks`` on the mesh), against the bands
the same rule picks from the z-extent of the kept gas and the colonic content (the mesh
stage's lumen step, ``workflows.dataset._mesh_lumen``; the wall lies within a voxel of them). Prints each dataset
and how many agree. If most do, σ's store reads could start with the slab meshes, where they
would not run beside the serial mesh merge (BENCHMARKS.md, "The σ task beside the mesh
merge"); a dataset where they differ would need the reads made again.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ctc_cad.storage.volume import RegionReader
from ctc_cad.tasks import blockmesh
from ctc_cad.tasks.psf import PROFILE_BANDS, profile_picks
from ctc_cad.workflows import dataset as wd


def predicted_bands(store: str) -> list[int]:
    """The bands the σ task's rule picks from the z-extent of the kept gas and the colonic
    content (plus a voxel each side)."""
    attrs = RegionReader(store).attrs
    plan = blockmesh.slab_plan(attrs["shape"])
    seg = wd._mesh_lumen(store, [wd._mesh_statistics(store, z0, z1) for z0, z1 in plan])
    # the kept gas and the colonic content (cleansed content that becomes air joins the
    # lumen the wall is meshed around); the runs' first column is the slice
    z = np.concatenate([seg["gas_runs"][:, 0], seg["colonic_runs"][:, 0]])
    band_mm, every = float(PROFILE_BANDS[0]), int(PROFILE_BANDS[1])
    zmm = attrs["origin"][0] + np.array([z.min() - 1, z.max() + 1]) * attrs["spacing"][0]
    held = np.arange(np.floor(zmm[0] / band_mm), np.floor(zmm[1] / band_mm) + 1).astype(int)
    stride = max(1, min(every, len(held) // 3))
    return sorted((held[1::stride] if stride > 1 else held).tolist())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("results")
    args = ap.parse_args(argv)
    same = n = 0
    for store in sorted(Path(args.data).glob("*.zarr")):
        mesh = Path(args.results) / store.stem / "mesh.npz"
        if not mesh.exists():
            continue
        m = np.load(mesh)
        actual = sorted(set(profile_picks(m["verts"], m["faces"])[1].tolist()))
        pred = predicted_bands(str(store))
        n += 1
        same += pred == actual
        print(
            f"{store.stem}: the σ task's bands {actual}, from the lumen {pred}",
            "" if pred == actual else "DIFFER",
        )
    print(f"{same} of {n} datasets: the bands from the lumen are the σ task's")


if __name__ == "__main__":
    main()
