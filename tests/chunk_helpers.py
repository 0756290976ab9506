"""One estimator run over mesh chunks, merged: what the workflow's curvature tasks compute."""

import numpy as np

from ctc_cad.tasks import meshchunks
from ctc_cad.tasks.pipeline import estimate


def chunk_parts(v, f, est, *, n_chunks=5):
    """The ``n_chunks`` balanced chunks with the estimator's halo (+1 mm) that own vertices."""
    owner = meshchunks.balanced_owner(v, n_chunks)
    parts = meshchunks.split_mesh(v, f, owner, n_chunks=n_chunks, halo_mm=est.radius_mm + 1.0)
    return [p for p in parts if len(p["own"])]


def chunked_estimate(v, n, f, est, *, n_chunks=5, **options):
    """``estimate`` on :func:`chunk_parts`, each chunk's own vertices merged back: (V,) k1,
    k2, H, K."""
    ids, vals = [], []
    for p in chunk_parts(v, f, est, n_chunks=n_chunks):
        ids.append(p["own_ids"])
        vals.append(
            estimate(v[p["vertex_ids"]], n[p["vertex_ids"]], p["faces"], est, seeds=p["own"], **options)
        )
    merged = meshchunks.merge_chunk_values(len(v), ids, vals)
    return {k: np.asarray(merged[k]) for k in ("k1", "k2", "H", "K")}
