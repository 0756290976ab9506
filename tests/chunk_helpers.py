"""One estimator run over mesh chunks, merged: what the workflow's curvature tasks compute."""

import numpy as np

from ctc_cad.tasks import meshchunks
from ctc_cad.tasks.adaptive import coarse_cells
from ctc_cad.tasks.pipeline import estimate


def chunk_parts(v, f, est, *, n_chunks=5, shared_cells=False):
    """The ``n_chunks`` balanced chunks with the estimator's halo (+1 mm) that own vertices;
    ``shared_cells``: the halo of chunks given the whole mesh's coarse cells, as the workflow's."""
    owner = meshchunks.balanced_owner(v, n_chunks)
    radius = est.vertex_radius_mm if shared_cells else est.radius_mm
    parts = meshchunks.split_mesh(v, f, owner, n_chunks=n_chunks, halo_mm=radius + 1.0)
    return [p for p in parts if len(p["own"])]


def chunked_estimate(v, n, f, est, *, n_chunks=5, shared_cells=False, **options):
    """``estimate`` on :func:`chunk_parts`, each chunk's own vertices merged back: (V,) k1,
    k2, H, K. ``shared_cells``: each chunk of an adaptive estimator gets the whole mesh's
    coarse cells (``tasks.adaptive.coarse_cells``) and the smaller halo, as in the workflow."""
    cells = coarse_cells(v, n, f) if shared_cells else None
    ids, vals = [], []
    for p in chunk_parts(v, f, est, n_chunks=n_chunks, shared_cells=shared_cells):
        ids.append(p["own_ids"])
        own_cells = None if cells is None else cells.of(p["vertex_ids"])
        vals.append(
            estimate(
                v[p["vertex_ids"]],
                n[p["vertex_ids"]],
                p["faces"],
                est,
                seeds=p["own"],
                cells=own_cells,
                **options,
            )
        )
    merged = meshchunks.merge_chunk_values(len(v), ids, vals)
    return {k: np.asarray(merged[k]) for k in ("k1", "k2", "H", "K")}
