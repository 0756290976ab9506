"""Mesh-chunk ownership is exact for every origin, spacing and chunk size (property tests).

Vertices are put where marching cubes puts them: two coordinates on voxel planes
(origin + index * spacing, computed as the mesher does) and the third between two planes or
exactly on one, so whole planes of vertices sit on the values where chunk edges fall.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctc_cad.tasks import meshchunks

SLICE_SPACINGS = [1.25, 1.0, 0.625, 0.8, 1.5, 2.5, 3.0]


@st.composite
def lattice_meshes(draw):
    """Vertices on a CT lattice of random origin and spacing, and random triangles."""
    origin = np.array(
        [
            draw(st.floats(-600, 600, allow_nan=False).map(lambda v: round(v, 3))),
            draw(st.floats(-300, 300, allow_nan=False)),
            draw(st.floats(-300, 300, allow_nan=False)),
        ]
    )
    dz = draw(st.one_of(st.sampled_from(SLICE_SPACINGS), st.floats(0.3, 5.0)))
    dxy = draw(st.floats(0.3, 1.2))
    spacing = np.array([dz, dxy, dxy])
    shape = np.array([draw(st.integers(2, 400)), draw(st.integers(2, 60)), draw(st.integers(2, 60))])
    n = draw(st.integers(1, 400))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, shape, size=(n, 3)).astype(np.float64)
    axis = rng.integers(0, 3, size=n)
    frac = np.where(rng.random(n) < 0.5, 0.0, rng.random(n))  # half of them exactly on a plane
    idx[np.arange(n), axis] = np.minimum(idx[np.arange(n), axis] + frac, shape[axis] - 1)
    verts = origin + idx * spacing
    faces = rng.integers(0, n, size=(max(1, n // 2), 3)) if n >= 3 else np.zeros((0, 3), np.int64)
    return verts, faces.astype(np.int64), origin, spacing, shape


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    mesh=lattice_meshes(),
    chunk_mm=st.one_of(st.sampled_from([100.0, 25.0, 40.0, 50.0, 10.0]), st.floats(0.5, 400.0)),
)
def test_grid_owner_exactly_one_cell(mesh, chunk_mm):
    verts, _, origin, spacing, shape = mesh
    extent = (shape - 1) * spacing
    counts = np.maximum(1, np.ceil(extent / chunk_mm)).astype(int)
    owner = meshchunks.grid_owner(verts, origin, chunk_mm=chunk_mm, counts=counts)
    assert owner.shape == (len(verts),) and owner.min() >= 0 and owner.max() < counts.prod()
    # the cell is the half-open interval of one edges array on every axis
    cell = np.stack(np.unravel_index(owner, tuple(counts)), axis=1)
    for a in range(3):
        edges = np.concatenate([[-np.inf], origin[a] + chunk_mm * np.arange(1, counts[a]), [np.inf]])
        v = verts[:, a]
        assert np.all(edges[cell[:, a]] <= v) and np.all(v < edges[cell[:, a] + 1])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mesh=lattice_meshes(), n_chunks=st.integers(1, 20), halo_mm=st.floats(0.0, 8.0))
def test_balanced_split_owns_every_vertex_once_with_complete_halos(mesh, n_chunks, halo_mm):
    verts, faces, *_ = mesh
    owner = meshchunks.balanced_owner(verts, n_chunks)
    sizes = np.bincount(owner, minlength=n_chunks)
    assert len(sizes) == n_chunks and sizes.max() - sizes.min() <= 1
    parts = meshchunks.split_mesh(verts, faces, owner, n_chunks=n_chunks, halo_mm=halo_mm)
    owned = np.concatenate([p["own_ids"] for p in parts])
    assert np.array_equal(np.sort(owned), np.arange(len(verts)))  # exactly once each
    for c, p in enumerate(parts):
        assert np.all(owner[p["own_ids"]] == c)
        if not len(p["own_ids"]):
            continue
        # every vertex within halo_mm of an owned vertex is in the submesh ... (one exactly at
        # halo_mm may fall on either side of the box's rounded bounds, min - halo_mm and
        # max + halo_mm: the workflow's halo has a 1 mm margin beyond any radius)
        d = np.linalg.norm(verts[:, None, :] - verts[None, p["own_ids"], :], axis=2).min(axis=1)
        near = np.flatnonzero((d <= halo_mm - 1e-9) | (d == 0.0))
        assert np.isin(near, p["vertex_ids"]).all()
        # ... with its complete 1-ring: every face touching it, relabelled in global order
        touching = faces[np.isin(faces, near).any(axis=1)]
        sub = {tuple(f) for f in p["vertex_ids"][p["faces"]].tolist()}
        assert {tuple(f) for f in touching.tolist()} <= sub
        # the submesh is the halo box's vertices plus its faces' corners, ids ascending, and
        # the local indices point back at the global ids
        lo, hi = verts[p["own_ids"]].min(axis=0) - halo_mm, verts[p["own_ids"]].max(axis=0) + halo_mm
        box = np.all((verts >= lo) & (verts <= hi), axis=1)
        in_faces = faces[box[faces].any(axis=1)]
        want = np.union1d(np.flatnonzero(box), in_faces.ravel())
        np.testing.assert_array_equal(p["vertex_ids"], want)
        np.testing.assert_array_equal(p["vertex_ids"][p["faces"]], in_faces)
        np.testing.assert_array_equal(p["vertex_ids"][p["own"]], p["own_ids"])


@settings(max_examples=100, deadline=None)
@given(
    n=st.integers(0, 300),
    n_chunks=st.integers(1, 20),
    z0=st.sampled_from([-123.375, -14.165, -0.104, 0.0, 37.5]),
    dz=st.sampled_from([1.25, 1.0]),
)
def test_whole_planes_of_ties_split_by_vertex_id(n, n_chunks, z0, dz):
    """Every vertex on one of a few planes: the k-d cut cannot separate by position."""
    rng = np.random.default_rng(n)
    verts = np.zeros((n, 3))
    verts[:, 0] = z0 + rng.integers(0, 3, n) * dz
    owner = meshchunks.balanced_owner(verts, n_chunks)
    sizes = np.bincount(owner, minlength=n_chunks)
    assert len(sizes) == n_chunks and sizes.sum() == n and sizes.max() - sizes.min() <= 1


def test_the_old_two_way_edges_double_owned_a_plane_and_the_grid_does_not():
    # lower edge lo + i*c and upper edge (lo + (i-1)*c) + c differ in the last bit here: the
    # plane z = lo + 300 mm (slice 240 at 1.25 mm) was owned by two boxes
    lo, c = -14.165, 100.0
    assert lo + 3 * c != (lo + 2 * c) + c
    z = lo + np.arange(400) * 1.25
    z[240] = lo + 3 * c  # the plane exactly on the edge
    lower = [-np.inf] + [lo + i * c for i in range(1, 5)]  # the old chunk_grid's two formulas
    upper = [lo + i * c + c for i in range(4)] + [np.inf]
    old = sum(np.count_nonzero((z >= a) & (z < b)) for a, b in zip(lower, upper, strict=True))
    assert old == len(z) + 1  # the old grid owned the edge plane's vertex twice
    verts = np.c_[z, np.zeros_like(z), np.zeros_like(z)]
    owner = meshchunks.grid_owner(verts, [lo, 0, 0], chunk_mm=c, counts=[5, 1, 1])
    assert np.bincount(owner, minlength=5).sum() == len(z)
    assert owner[240] == 3


def test_chunk_count_and_bad_input():
    assert meshchunks.chunk_count([96.0, 137.0, 137.0], chunk_mm=110.0) == 4
    assert meshchunks.chunk_count([96.0, 137.0, 137.0], chunk_mm=80.0) == 8
    assert meshchunks.chunk_count([360.0, 360.0, 360.0], chunk_mm=100.0) == meshchunks.MAX_CHUNKS
    assert meshchunks.chunk_count([0.0, 0.0, 0.0], chunk_mm=100.0) == 1
    with pytest.raises(ValueError, match="chunk_mm"):
        meshchunks.chunk_count([1.0, 1.0, 1.0], chunk_mm=0.0)
    with pytest.raises(ValueError, match="n_chunks"):
        meshchunks.balanced_owner(np.zeros((3, 3)), 0)
    with pytest.raises(ValueError, match="owner"):
        meshchunks.split_mesh(
            np.zeros((3, 3)), np.zeros((0, 3), int), np.array([0, 1, 2]), n_chunks=2, halo_mm=1.0
        )


@pytest.mark.parametrize("chunk_mm,expect", [(None, 16), (250.0, 8), (1e4, 1)])
def test_graph_has_a_bounded_fixed_number_of_tasks(tmp_path, chunk_mm, expect):
    """A paper-scale extent (450 x 360 x 360 mm): at most 16 chunk tasks + 1 merge per estimator."""
    from ctc_cad.storage.volume import write_volume
    from ctc_cad.tasks.methods import parse_methods
    from ctc_cad.workflows.dataset import dataset_graph

    store = write_volume(tmp_path / "s.zarr", np.zeros((10, 9, 9), np.int16), spacing=(50.0, 45.0, 45.0))
    graph = dataset_graph(store, tmp_path / "out" / "s", parse_methods("kernel,two-stage"), chunk_mm=chunk_mm)
    keys = [str(k) for k in dict(graph.__dask_graph__())]
    for est in ("kernel", "two-stage"):
        per_est = [k for k in keys if k.startswith((f"curvature-{est}-", f"merge-{est}-"))]
        assert len(per_est) == expect + 1 <= 20


def _reference_owner(verts, n_chunks):
    # balanced_owner's definition with a full sort at every cut (by coordinate, ties by id)
    nv = len(verts)
    sizes = np.full(n_chunks, nv // n_chunks)
    sizes[: nv % n_chunks] += 1
    owner = np.empty(nv, np.int64)
    stack = [(np.arange(nv), 0, n_chunks)]
    while stack:
        ids, first, count = stack.pop()
        if count == 1:
            owner[ids] = first
            continue
        left = count // 2
        n_left = int(sizes[first : first + left].sum())
        if len(ids):
            pts = verts[ids]
            axis = int(np.argmax(pts.max(axis=0) - pts.min(axis=0)))
            ids = ids[np.lexsort((ids, pts[:, axis]))]
        stack.append((ids[:n_left], first, left))
        stack.append((ids[n_left:], first + left, count - left))
    return owner


def _reference_split(verts, faces, owner, n_chunks, halo_mm):
    # split_mesh's definition with whole-mesh masks per chunk
    out = []
    for c in range(n_chunks):
        own_ids = np.flatnonzero(owner == c)
        if len(own_ids) == 0:
            out.append(None)
            continue
        lo, hi = verts[own_ids].min(axis=0) - halo_mm, verts[own_ids].max(axis=0) + halo_mm
        inside = np.all((verts >= lo) & (verts <= hi), axis=1)
        keep = inside[faces].any(axis=1) if len(faces) else np.zeros(0, bool)
        member = inside.copy()
        member[faces[keep].ravel()] = True
        ids = np.flatnonzero(member)
        local = np.full(len(verts), -1)
        local[ids] = np.arange(len(ids))
        out.append((ids, local[faces[keep]].reshape(-1, 3), local[own_ids], own_ids))
    return out


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mesh=lattice_meshes(), n_chunks=st.integers(1, 20), halo_mm=st.floats(0.0, 30.0))
def test_compiled_split_is_the_definition(mesh, n_chunks, halo_mm):
    """The linear-time cut (a partition, only the tie at the cut sorted) and the compiled halo
    pass give exactly the owners and chunks of the definition: on lattice meshes, with whole
    planes of tied coordinates, empty chunks and halos from none to the whole mesh."""
    verts, faces, *_ = mesh
    owner = meshchunks.balanced_owner(verts, n_chunks)
    assert np.array_equal(owner, _reference_owner(verts, n_chunks))
    chunks = meshchunks.split_mesh(verts, faces, owner, n_chunks=n_chunks, halo_mm=halo_mm)
    for got, want in zip(chunks, _reference_split(verts, faces, owner, n_chunks, halo_mm), strict=True):
        if want is None:
            assert len(got["own"]) == 0 and len(got["vertex_ids"]) == 0
            continue
        for key, value in zip(("vertex_ids", "faces", "own", "own_ids"), want, strict=True):
            assert got[key].dtype == np.int64 and np.array_equal(got[key], value), key


def test_split_refuses_coordinates_that_cannot_be_compared():
    verts = np.zeros((6, 3))
    verts[3, 1] = np.nan
    with pytest.raises(ValueError, match="verts"):
        meshchunks.balanced_owner(verts, 2)
    with pytest.raises(ValueError, match="verts"):
        meshchunks.split_mesh(
            verts, np.zeros((0, 3), np.int64), np.zeros(6, np.int64), n_chunks=1, halo_mm=1.0
        )
