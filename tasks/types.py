"""Typed results passed between the stages: mesh, curvature, candidates, cohort metrics.

- :class:`SurfaceMesh`: made by ``tasks.pipeline.prepare_surface`` and the workflow's split task,
  read by ``tasks.pipeline.estimate`` (which uses its cached adjacency);
- :class:`CurvatureTable`: made by ``tasks.pipeline.estimate``, read by the candidates, the
  features and ``storage.results.curvature_dataset``;
- :class:`CandidateTable`: made by ``tasks.candidates.find_candidates``, read by
  ``candidate_rows`` and the features;
- :class:`CohortMetrics`: made by ``tasks.evaluation.method_metrics`` (``cohort_metrics`` gives
  its dict for summary.json, :meth:`CohortMetrics.from_dict` reads that back), read by the
  operating-point functions of ``tasks.evaluation``.

They are frozen dataclasses of numpy arrays (mm, (z, y, x), curvature in mm⁻¹, lumen convention:
``docs/internal-api.md``), checked once when made, and they pickle (they travel to Dask
workers). Arrays already of the right dtype are not copied: do not modify them in place.

Each also reads as a mapping of its fields (``mesh["verts"]``, ``{**table}``), the keys of the
dicts these stages returned before, so code written against those dicts keeps working. Optional
fields that are None are not keys. Equality is identity (arrays have no single truth value);
compare fields with ``np.testing``.

Examples
--------
>>> import numpy as np
>>> from ctc_cad.tasks.types import SurfaceMesh
>>> mesh = SurfaceMesh(
...     verts=np.eye(3), faces=np.array([[0, 1, 2]]), normals=np.tile([1.0, 0.0, 0.0], (3, 1))
... )
>>> indptr, indices = mesh.adjacency  # built on first use, then kept with the mesh
>>> indices[indptr[0] : indptr[1]].tolist(), mesh.n_vertices, sorted(mesh)
([1, 2], 3, ['faces', 'normals', 'verts'])
"""

from __future__ import annotations

import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from . import validate

__all__ = [
    "SurfaceMesh",
    "CurvatureTable",
    "CandidateTable",
    "SizeClassMetrics",
    "CohortMetrics",
    "CURVATURE_FIELDS",
    "CANDIDATE_FIELDS",
]

CURVATURE_FIELDS = ("k1", "k2", "H", "K")
# per-candidate columns of a CandidateTable, in order (``labels`` is per vertex)
CANDIDATE_FIELDS = (
    "z",
    "y",
    "x",
    "n_vertices",
    "mean_H",
    "mean_SI",
    "n_si_defined",
    "area_mm2",
    "equivalent_diameter_mm",
)
_INT_CANDIDATE_FIELDS = ("n_vertices", "n_si_defined")

# one lock for every mesh's first adjacency build: the threaded scheduler may run two
# estimators of one chunk at once, and the build is fast (a compiled pass), so sharing is cheap
_ADJACENCY_LOCK = threading.Lock()


class _FieldMapping(Mapping):
    """Read-only mapping view of a dataclass's fields (the former dict keys)."""

    def _keys(self) -> tuple[str, ...]:
        return tuple(f.name for f in fields(self) if getattr(self, f.name) is not None)  # type: ignore[arg-type]

    def __getitem__(self, key: str) -> Any:
        if key not in self._keys():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys())

    def __len__(self) -> int:
        return len(self._keys())

    # arrays have no single truth value: equality is identity (Mapping would compare items)
    __eq__ = object.__eq__
    __hash__ = object.__hash__


def _set(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)  # frozen: conversion in __post_init__ only


@dataclass(frozen=True, eq=False)
class SurfaceMesh(_FieldMapping):
    """A triangle mesh of the colon wall with unit normals into the lumen.

    Parameters
    ----------
    verts : (V, 3) float64
        Vertex positions, mm, (z, y, x), in the volume's frame; finite.
    faces : (F, 3) int64
        Triangles as vertex indices in 0..V-1.
    normals : (V, 3) float64
        Unit normals pointing into the lumen (toward air).
    lumen_report : dict, optional
        JSON-able record of every gas component kept or dropped (``tasks.lumen``).
    colonic_tagged : (R, 4) int32, optional
        Run-length code of the colonic tagged voxels (``tasks.lumen.mask_to_runs``).
    clean : (Z, Y, X) array, optional
        The cleansed CT the mesh was taken from (the unchunked pipeline's kernel method); the
        workflow never carries it (no volume travels through the scheduler).

    Attributes
    ----------
    adjacency : (indptr (V + 1,), indices (E2,)) int64
        The CSR vertex adjacency (``tasks.neighbourhood.mesh_adjacency``), built on first use
        and kept, so every estimator on this mesh reuses it.
    """

    verts: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    lumen_report: dict | None = None
    colonic_tagged: np.ndarray | None = None
    clean: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        verts = validate.points3(self.verts, name="verts", finite=True)
        _set(self, "verts", verts)
        _set(self, "faces", validate.faces3(self.faces, len(verts)))
        normals = validate.points3(self.normals, name="normals")
        if normals.shape != verts.shape:
            raise ValueError(f"normals must have shape {verts.shape} to match verts, got {normals.shape}")
        _set(self, "normals", normals)
        if self.clean is not None:
            _set(self, "clean", validate.volume3d(self.clean, name="clean"))

    @property
    def n_vertices(self) -> int:
        """V, the number of vertices."""
        return int(self.verts.shape[0])

    @property
    def adjacency(self) -> tuple[np.ndarray, np.ndarray]:
        """``(indptr, indices)``: CSR vertex adjacency, built once per mesh."""
        cached = self.__dict__.get("_adjacency")
        if cached is None:
            from .neighbourhood import mesh_adjacency

            with _ADJACENCY_LOCK:
                cached = self.__dict__.get("_adjacency")
                if cached is None:
                    cached = mesh_adjacency(self.faces, self.n_vertices)
                    self.__dict__["_adjacency"] = cached  # a cache, not a field: frozen stays true
        return cached

    def replace(self, **changes) -> SurfaceMesh:
        """A copy with some fields replaced (the adjacency is kept unless verts or faces change)."""
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        kw.update(changes)
        out = SurfaceMesh(**kw)
        if "faces" not in changes and "verts" not in changes and "_adjacency" in self.__dict__:
            out.__dict__["_adjacency"] = self.__dict__["_adjacency"]
        return out


@dataclass(frozen=True, eq=False)
class CurvatureTable(_FieldMapping):
    """Curvature by one estimator at S vertices (all of a mesh, or seeds of it).

    Parameters
    ----------
    method : str
        The estimator's name (the ``estimator`` coordinate of curvature.zarr).
    columns : dict of str -> (S, ...) ndarray
        ``k1 >= k2``, ``H`` (mm⁻¹), ``K`` (mm⁻²) and the estimator's extras (``fit_error``,
        ``flag``, ``grad_norm``, ...), in the estimator's order; NaN where it failed.

    As a mapping it is its ``columns`` (the dict ``estimate`` returned before), so
    ``table["H"]``, ``table.extras`` and ``dict(table)`` all work.
    """

    method: str
    columns: dict[str, np.ndarray]

    def __post_init__(self) -> None:
        cols = {str(k): np.asarray(v) for k, v in dict(self.columns).items()}
        missing = [k for k in CURVATURE_FIELDS if k not in cols]
        if missing:
            raise ValueError(f"columns of {self.method!r} lack {missing}")
        n = cols["H"].shape[:1]
        bad = [k for k, v in cols.items() if v.shape[:1] != n]
        if bad:
            raise ValueError(f"columns of {self.method!r} {bad} do not have {n[0] if n else 0} rows like H")
        _set(self, "columns", cols)

    def _keys(self) -> tuple[str, ...]:
        return tuple(self.columns)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.columns[key]

    @property
    def k1(self) -> np.ndarray:
        """(S,) larger principal curvature, mm⁻¹."""
        return self.columns["k1"]

    @property
    def k2(self) -> np.ndarray:
        """(S,) smaller principal curvature, mm⁻¹."""
        return self.columns["k2"]

    @property
    def H(self) -> np.ndarray:
        """(S,) mean curvature, mm⁻¹ (polyp: H < 0)."""
        return self.columns["H"]

    @property
    def K(self) -> np.ndarray:
        """(S,) Gaussian curvature, mm⁻²."""
        return self.columns["K"]

    @property
    def n_rows(self) -> int:
        """S, the vertices the table covers."""
        return int(self.columns["H"].shape[0])

    @property
    def extras(self) -> dict[str, np.ndarray]:
        """The columns beyond k1, k2, H, K."""
        return {k: v for k, v in self.columns.items() if k not in CURVATURE_FIELDS}

    def drop(self, *keys: str) -> CurvatureTable:
        """The table without some extras (absent keys are ignored)."""
        return CurvatureTable(self.method, {k: v for k, v in self.columns.items() if k not in keys})


@dataclass(frozen=True, eq=False)
class CandidateTable(_FieldMapping):
    """Polyp candidates of one estimator on one mesh (``tasks.candidates.find_candidates``).

    One row per kept cluster, sorted by centroid (z, y, x); the ``(C,)`` columns are those of
    :data:`CANDIDATE_FIELDS` (float64 but ``n_vertices``, ``n_si_defined`` int64) and
    ``labels`` (V,) int64 gives each vertex's row, −1 for none.
    """

    z: np.ndarray
    y: np.ndarray
    x: np.ndarray
    n_vertices: np.ndarray
    mean_H: np.ndarray
    mean_SI: np.ndarray
    n_si_defined: np.ndarray
    area_mm2: np.ndarray
    equivalent_diameter_mm: np.ndarray
    labels: np.ndarray

    def __post_init__(self) -> None:
        n = None
        for name in CANDIDATE_FIELDS:
            dtype = np.int64 if name in _INT_CANDIDATE_FIELDS else np.float64
            a = np.asarray(getattr(self, name), dtype=dtype)
            if a.ndim != 1 or (n is not None and a.shape[0] != n):
                raise ValueError(f"candidate column {name} must be 1-D with {n} rows, got shape {a.shape}")
            n = a.shape[0]
            _set(self, name, a)
        labels = np.asarray(self.labels, dtype=np.int64)
        if labels.ndim != 1 or (labels.size and labels.max() >= (n or 0)):
            raise ValueError(f"labels must be a (V,) array of rows in -1..{(n or 0) - 1}")
        _set(self, "labels", labels)

    @classmethod
    def empty(cls, n_vertices: int) -> CandidateTable:
        """No candidates on a mesh of ``n_vertices`` (every label −1)."""
        cols = {c: np.empty(0) for c in CANDIDATE_FIELDS}
        return cls(**cols, labels=np.full(int(n_vertices), -1, dtype=np.int64))

    @property
    def n_rows(self) -> int:
        """C, the number of candidates."""
        return int(self.n_vertices.shape[0])

    @property
    def centroids(self) -> np.ndarray:
        """(C, 3) float64 cluster centroids, mm, (z, y, x)."""
        return np.stack([self.z, self.y, self.x], axis=1).reshape(-1, 3)

    def select(self, keep) -> CandidateTable:
        """The rows where ``keep`` (C,) is true, in order; ``labels`` renumbered (−1: dropped)."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (self.n_rows,):
            raise ValueError(f"keep must have shape ({self.n_rows},), got {keep.shape}")
        new_row = np.full(self.n_rows + 1, -1, dtype=np.int64)  # slot -1 maps "no candidate"
        new_row[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
        labels = np.where(self.labels >= 0, new_row[self.labels], -1)
        return CandidateTable(**{c: getattr(self, c)[keep] for c in CANDIDATE_FIELDS}, labels=labels)


@dataclass(frozen=True, eq=False)
class SizeClassMetrics(_FieldMapping):
    """Polyps of one size class: ``total`` once per patient, ``found`` and ``sensitivity`` (L,)."""

    total: int
    found: np.ndarray
    sensitivity: np.ndarray


def _ints(v) -> np.ndarray:
    return np.asarray(v, dtype=np.int64).reshape(-1)


def _floats(v) -> np.ndarray:
    # summary.json writes NaN as null
    return np.asarray(
        [np.nan if x is None else x for x in np.asarray(v, dtype=object).reshape(-1)], dtype=np.float64
    )


@dataclass(frozen=True, eq=False)
class CohortMetrics(_FieldMapping):
    """Sensitivity and false positives of one method against the threshold N (L thresholds).

    The fields are the keys of ``tasks.evaluation.cohort_metrics``'s dict (that function's
    docstring defines each); :meth:`to_dict` gives that dict, :meth:`from_dict` reads it back,
    also from summary.json (lists, null for NaN). ``fp_sources`` is None when no candidate
    table had an ``fp_source`` column.
    """

    n: np.ndarray
    n_datasets: int
    n_patients: int
    total: int
    found: np.ndarray
    sensitivity: np.ndarray
    by_size: dict[str, SizeClassMetrics]
    fp_total: np.ndarray
    fp_per_dataset: np.ndarray
    fp_per_patient: np.ndarray
    tp_candidates: np.ndarray
    best_n: dict[str, dict[str, int]]
    missed: list[list[str]]
    fp_sources: dict[str, np.ndarray] | None = None

    def __post_init__(self) -> None:
        for name in ("n", "found", "fp_total", "tp_candidates"):
            _set(self, name, _ints(getattr(self, name)))
        for name in ("sensitivity", "fp_per_dataset", "fp_per_patient"):
            _set(self, name, _floats(getattr(self, name)))
        L = self.n.shape[0]
        for name in ("found", "sensitivity", "fp_total", "fp_per_dataset", "fp_per_patient", "tp_candidates"):
            if getattr(self, name).shape != (L,):
                raise ValueError(f"metrics {name} must have one value per threshold ({L})")
        _set(self, "n_datasets", int(self.n_datasets))
        _set(self, "n_patients", int(self.n_patients))
        _set(self, "total", int(self.total))
        _set(
            self,
            "by_size",
            {
                k: v
                if isinstance(v, SizeClassMetrics)
                else SizeClassMetrics(int(v["total"]), _ints(v["found"]), _floats(v["sensitivity"]))
                for k, v in self.by_size.items()
            },
        )
        if self.fp_sources is not None:
            _set(self, "fp_sources", {k: _ints(v) for k, v in self.fp_sources.items()})

    def _keys(self) -> tuple[str, ...]:
        keys = tuple(f.name for f in fields(self) if f.name != "fp_sources")
        return (("fp_sources",) if self.fp_sources is not None else ()) + keys

    @property
    def n_thresholds(self) -> int:
        """L, the number of thresholds N."""
        return int(self.n.shape[0])

    def to_dict(self) -> dict:
        """The plain dict of ``cohort_metrics`` (numpy arrays inside; summary.json's form once
        made JSON-safe)."""
        out = {k: getattr(self, k) for k in self._keys()}
        out["by_size"] = {k: dict(v) for k, v in self.by_size.items()}
        return out

    @classmethod
    def from_dict(cls, m: Mapping) -> CohortMetrics:
        """From a :meth:`to_dict` dict, or its JSON form read back from summary.json."""
        if isinstance(m, CohortMetrics):
            return m
        names = {f.name for f in fields(cls)}
        missing = sorted(names - set(m) - {"fp_sources"})
        if missing:
            raise ValueError(f"metrics lack {missing}")
        kw = {k: m[k] for k in names if k in m}
        kw["missed"] = [list(x) for x in kw["missed"]]
        kw["best_n"] = {str(k): {str(p): int(n) for p, n in v.items()} for k, v in kw["best_n"].items()}
        return cls(**kw)
