"""Viewer-ready files of a dataset's results, in the DICOM patient frame (LPS, mm).

RESULTS_DIR/<dataset_id>/mesh.ply                       the wall mesh (binary little-endian PLY):
                                                        LPS positions, lumen normals, per estimator
                                                        H, K, SI and the candidate each vertex is in
RESULTS_DIR/<dataset_id>/mesh.vtk                       the same mesh and arrays as legacy VTK (ParaView,
                                                        Slicer: VTK's PLY reader drops custom properties)
RESULTS_DIR/<dataset_id>/<dataset_id>.<method>.mrk.json 3D Slicer markups: one Fiducial list per
                                                        estimator, a control point per detected
                                                        candidate (label = candidate_id)
RESULTS_DIR/<dataset_id>/points.csv                     the detected candidates as a napari points
                                                        layer: axis-0, axis-1, axis-2 = z, y, x mm
                                                        (the volume frame of the OME-Zarr store)

docs/viewers.md says which viewer opens which file. The frame: with a store's ``lps_affine`` a
point p in the internal (z, y, x) mm frame is at ``A @ ((p - origin) / spacing, 1)`` in LPS
(``storage.ingest.zyx_mm_to_lps``); a store without it (synthetic, .npy) is taken to be in LPS
already, (x, y, z) = (x, y, z). Which candidates are "detected" is decided by the caller
(``tasks.candidates.detected_rows``): this module writes what it is given.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .ingest import zyx_mm_to_lps

__all__ = [
    "MESH_PLY",
    "MESH_VTK",
    "write_mesh_vtk",
    "NAPARI_POINTS",
    "SLICER_SCHEMA",
    "zyx_to_lps_linear",
    "mesh_to_lps",
    "ply_name",
    "write_mesh_ply",
    "markups_name",
    "slicer_markups",
    "write_slicer_markups",
    "write_napari_points",
    "NAPARI_COLUMNS",
]

MESH_PLY = "mesh.ply"
MESH_VTK = "mesh.vtk"
NAPARI_POINTS = "points.csv"
SLICER_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)
# napari's built-in CSV reader: 'index' first (dropped), every 'axis-N' column a coordinate,
# every other column a per-point property (napari_builtins.io.csv_to_layer_data)
NAPARI_COLUMNS = [
    "index",
    "axis-0",
    "axis-1",
    "axis-2",
    "candidate_id",
    "method",
    "n_vertices",
    "area_mm2",
    "equivalent_diameter_mm",
    "mean_H",
    "mean_SI",
    "polyp_id",
]


def zyx_to_lps_linear(attrs: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """The affine map from a store's internal (z, y, x) mm frame to LPS mm.

    Parameters
    ----------
    attrs : mapping
        Store attributes with ``spacing``, ``origin`` and optionally ``lps_affine``.

    Returns
    -------
    M : (3, 3) float64
        Linear part: ``lps = M @ p + t`` for a (z, y, x) point p.
    t : (3,) float64
    """
    if attrs.get("lps_affine") is None:
        return np.eye(3)[::-1].copy(), np.zeros(3)  # (z, y, x) -> (x, y, z)
    A = np.asarray(attrs["lps_affine"], dtype=np.float64).reshape(4, 4)
    spacing = np.asarray(attrs["spacing"], dtype=np.float64)
    origin = np.asarray(attrs["origin"], dtype=np.float64)
    M = A[:3, :3] / spacing  # column k scaled by 1 / spacing[k]
    return M, A[:3, 3] - M @ origin


def mesh_to_lps(attrs: Mapping, verts, faces, normals) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A (z, y, x) mesh in LPS, wound so that its faces keep facing the way they did.

    Parameters
    ----------
    attrs : mapping
        Store attributes (see :func:`zyx_to_lps_linear`).
    verts : (V, 3) float
        Vertex positions, (z, y, x) mm.
    faces : (F, 3) int
        Triangles; ``cross(v1 - v0, v2 - v0)`` points into the lumen (docs/surface.md).
    normals : (V, 3) float
        Unit normals into the lumen, (z, y, x).

    Returns
    -------
    verts_lps : (V, 3) float64
    faces_lps : (F, 3) int64
        The same triangles, with two corners swapped if the map reverses orientation (the plain
        (z, y, x) -> (x, y, z) swap does), so ``cross(v1 - v0, v2 - v0)`` in LPS still points
        into the lumen.
    normals_lps : (V, 3) float64
        Unit normals mapped by the inverse transpose of the linear part (NaN rows stay NaN).
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    normals = np.asarray(normals, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3 or normals.shape != verts.shape:
        raise ValueError(f"verts and normals must both be (V, 3), got {verts.shape}, {normals.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces.shape}")
    M, t = zyx_to_lps_linear(attrs)
    if attrs.get("lps_affine") is None:
        verts_lps = verts @ M.T + t
    else:
        verts_lps = zyx_mm_to_lps(attrs, verts)  # the same map as candidates.csv's lps_*
    n = normals @ np.linalg.inv(M)  # rows: (M^-T n)^T
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    faces_lps = faces[:, [0, 2, 1]] if np.linalg.det(M) < 0 else faces.copy()
    return verts_lps, faces_lps, n


def ply_name(estimator: str) -> str:
    """A PLY property-name token for an estimator: every run of non-alphanumerics becomes '_'
    (``two-stage@4/3`` -> ``two_stage_4_3``)."""
    return re.sub(r"[^0-9A-Za-z]+", "_", estimator).strip("_")


def write_mesh_ply(
    path: str | os.PathLike,
    verts_lps,
    faces,
    normals_lps,
    *,
    vertex_data: Mapping[str, np.ndarray],
    comments: Sequence[str] = (),
) -> None:
    """Write a triangle mesh as binary little-endian PLY with per-vertex properties (meshio).

    Parameters
    ----------
    path : path
        Target file (``.ply``).
    verts_lps : (V, 3) float
        Positions, written as double ``x, y, z``.
    faces : (F, 3) int
        Triangles (``vertex_indices`` lists).
    normals_lps : (V, 3) float
        Written as float ``nx, ny, nz`` (the PLY convention MeshLab and ParaView read).
    vertex_data : mapping of str to (V,) array
        Further vertex properties, written in their dtype (float32, int32, uint8 ...); names
        must be PLY tokens (letters, digits, '_').
    comments : sequence of str, keyword-only
        Header comment lines, after ``comment SPACE=LPS`` (the frame, as 3D Slicer reads it).
    """
    import meshio

    verts_lps = np.asarray(verts_lps, dtype=np.float64)
    nv = len(verts_lps)
    point_data: dict[str, np.ndarray] = {}
    for i, c in enumerate("xyz"):
        point_data[f"n{c}"] = np.asarray(normals_lps, dtype=np.float32)[:, i]
    for name, a in vertex_data.items():
        a = np.asarray(a)
        if not re.fullmatch(r"[A-Za-z_][0-9A-Za-z_]*", name) or name in point_data:
            raise ValueError(f"vertex property name {name!r} is not a free PLY token")
        if a.shape != (nv,):
            raise ValueError(f"vertex property {name} has shape {a.shape}, expected ({nv},)")
        point_data[name] = a
    mesh = meshio.Mesh(verts_lps, [("triangle", np.asarray(faces, dtype=np.int32))], point_data=point_data)
    meshio.write(Path(path), mesh, file_format="ply", binary=True)
    _set_ply_comments(Path(path), ["SPACE=LPS", *comments])


def write_mesh_vtk(
    path: str | os.PathLike, verts_lps, faces, normals_lps, *, vertex_data, title: str
) -> None:
    """The same mesh as legacy VTK 4.2 binary (meshio), for ParaView and 3D Slicer.

    VTK's PLY reader, which ParaView and Slicer use, keeps only positions and normals (VTK 9.7:
    the custom properties are dropped), so the per-vertex arrays reach them through this file:
    an unstructured grid of triangles with point data ``Normals`` (3 components) and every
    ``vertex_data`` array. The title line starts ``SPACE=LPS``, which Slicer reads.
    """
    import meshio

    point_data = {"Normals": np.asarray(normals_lps, dtype=np.float32)}
    point_data.update({k: np.asarray(v) for k, v in vertex_data.items()})
    mesh = meshio.Mesh(
        np.asarray(verts_lps, dtype=np.float64),
        [("triangle", np.asarray(faces, dtype=np.int32))],
        point_data=point_data,
    )
    path = Path(path)
    # 4.2, not meshio's default 5.1: VTK 9.7 cannot read 5.1's vtktypeint32 point data
    meshio.write(path, mesh, file_format="vtk42", binary=True)
    data = path.read_bytes()
    first = data.index(b"\n")
    second = data.index(b"\n", first + 1)
    line = f"SPACE=LPS {title}"[:255]
    if "\n" in line or not line.isascii():
        raise ValueError(f"VTK title must be one ASCII line, got {title!r}")
    path.write_bytes(data[: first + 1] + line.encode("ascii") + data[second:])


def _set_ply_comments(path: Path, comments: Sequence[str]) -> None:
    """Replace the PLY header's comments (meshio's carries a time stamp) by ours. 3D Slicer reads
    ``SPACE=LPS`` / ``SPACE=RAS`` from a model file's header comments."""
    data = path.read_bytes()
    end = data.index(b"end_header\n")
    lines = [ln for ln in data[:end].decode("ascii").split("\n") if ln and not ln.startswith("comment ")]
    for c in comments:
        if "\n" in c or not c.isascii():
            raise ValueError(f"PLY comment must be one ASCII line, got {c!r}")
    header = lines[:2] + [f"comment {c}" for c in comments] + lines[2:]
    path.write_bytes(("\n".join(header) + "\n").encode("ascii") + data[end:])


def markups_name(dataset_id: str, method: str) -> str:
    """File name of a dataset's markups for one estimator: ``<dataset_id>.<method>.mrk.json``
    (the method with :func:`ply_name`'s substitution, so it is a plain file name)."""
    return f"{dataset_id}.{ply_name(method)}.mrk.json"


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _description(row: Mapping) -> str:
    parts = [
        f"{row.get('method', '')}",
        f"{int(_num(row.get('n_vertices')))} vertices",
        f"area {_num(row.get('area_mm2')):.1f} mm2",
        f"equivalent diameter {_num(row.get('equivalent_diameter_mm')):.1f} mm",
        f"mean H {_num(row.get('mean_H')):.3f} /mm",
        f"mean SI {_num(row.get('mean_SI')):.2f}",
    ]
    if row.get("score") not in (None, ""):
        parts.append(f"score {_num(row['score']):.3f}")
    if row.get("polyp_id"):
        parts.append(f"truth {row['polyp_id']}")
    return ", ".join(parts)


def slicer_markups(rows: Sequence[Mapping], *, name: str) -> dict:
    """A 3D Slicer markups document (schema v1.0.3): one Fiducial list in LPS mm.

    Parameters
    ----------
    rows : sequence of mapping
        candidates.csv rows (``candidate_id``, ``lps_x``, ``lps_y``, ``lps_z``, sizes).
    name : str
        The markup's displayed name.

    Returns
    -------
    dict, JSON-able: ``{"@schema": ..., "markups": [{"type": "Fiducial", "coordinateSystem":
    "LPS", "controlPoints": [{"id", "label" (= candidate_id), "description", "position"}, ...]}]}``.
    """
    points = []
    for i, r in enumerate(rows):
        pos = [_num(r.get(k)) for k in ("lps_x", "lps_y", "lps_z")]
        if not all(math.isfinite(v) for v in pos):
            raise ValueError(f"candidate {r.get('candidate_id')!r} has no finite LPS position")
        points.append(
            {
                "id": str(i + 1),
                "label": str(r["candidate_id"]),
                "description": _description(r),
                "associatedNodeID": "",
                "position": pos,
                "orientation": [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0],
                "selected": True,
                "locked": True,
                "visibility": True,
                "positionStatus": "defined",
            }
        )
    return {
        "@schema": SLICER_SCHEMA,
        "markups": [
            {
                "type": "Fiducial",
                "name": str(name),
                "coordinateSystem": "LPS",
                "coordinateUnits": "mm",
                "locked": True,
                "fixedNumberOfControlPoints": False,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": len(points),
                "controlPoints": points,
                "measurements": [],
                "display": {"pointLabelsVisibility": True, "glyphType": "Sphere3D", "glyphSize": 5.0},
            }
        ],
    }


def write_slicer_markups(path: str | os.PathLike, rows: Sequence[Mapping], *, name: str) -> None:
    """Write :func:`slicer_markups` as ``.mrk.json``."""
    with open(path, "w") as f:
        json.dump(slicer_markups(rows, name=name), f, indent=2)


def write_napari_points(path: str | os.PathLike, rows: Sequence[Mapping]) -> None:
    """Write candidates as a CSV napari opens as a points layer (:data:`NAPARI_COLUMNS`).

    ``axis-0, axis-1, axis-2`` are the centroid's z, y, x in mm in the volume frame, the world
    coordinates napari gives an OME-Zarr image opened with its scale and translation (napari-ome-zarr);
    the other columns become point properties.
    """
    import csv

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(NAPARI_COLUMNS)
        for i, r in enumerate(rows):
            w.writerow(
                [i, repr(_num(r["z"])), repr(_num(r["y"])), repr(_num(r["x"]))]
                + ["" if r.get(c) is None else r.get(c) for c in NAPARI_COLUMNS[4:]]
            )


def write_viewer_files(
    folder: str | os.PathLike,
    *,
    frame: Mapping,
    mesh: Mapping[str, np.ndarray],
    per_vertex: Mapping[str, Mapping[str, np.ndarray]],
    detected: Sequence[Mapping],
    near_boundary=None,
    version: str = "unknown",
) -> dict:
    """Write a dataset's viewer files into ``folder`` (the module docstring lists them).

    Parameters
    ----------
    folder : path
        The dataset's results folder (or the temporary folder it is assembled in).
    frame : mapping
        Store attributes: ``dataset_id``, ``spacing``, ``origin``, optional ``lps_affine``.
    mesh : mapping
        ``verts`` (V, 3), ``faces`` (F, 3), ``normals`` (V, 3) in the (z, y, x) mm frame.
    per_vertex : mapping
        Per estimator name: ``H``, ``K``, ``SI`` (V,) float and ``label`` (V,) int, the
        candidate row (the ``k`` of its candidate_id) of each vertex, −1 if none; optional
        ``cap_label`` (V,) int, the same for the cap rule's candidates (``<est>-cap-<k>``). PLY
        properties ``H_<est>``, ``K_<est>``, ``SI_<est>`` (float32), ``candidate_<est>`` and
        ``cap_candidate_<est>`` (int32), with ``<est>`` = :func:`ply_name`.
    detected : sequence of mapping
        The detected candidates' candidates.csv rows, all estimators.
    near_boundary : (V,) array_like, optional
        Written as the uint8 property ``near_boundary``.
    version : str, keyword-only
        Software version recorded in the DICOM SR.

    Returns
    -------
    dict
        ``files``: the names written; ``sr``: ``"written"`` or why no ``sr.dcm`` was written
        (:func:`ctc_cad.storage.dicom_sr.sr_inputs_missing`, e.g. ``"not a DICOM input"``).
    """
    from .dicom_sr import NO_DETECTION, SR_FILE, sr_inputs_missing, write_structured_report

    folder = Path(folder)
    dataset_id = str(frame.get("dataset_id") or folder.name)
    verts_lps, faces_lps, normals_lps = mesh_to_lps(frame, mesh["verts"], mesh["faces"], mesh["normals"])
    data: dict[str, np.ndarray] = {}
    for est, vals in per_vertex.items():
        token = ply_name(est)
        for key in ("H", "K", "SI"):
            data[f"{key}_{token}"] = np.asarray(vals[key], dtype=np.float32)
        data[f"candidate_{token}"] = np.asarray(vals["label"], dtype=np.int32)
        if vals.get("cap_label") is not None:
            data[f"cap_candidate_{token}"] = np.asarray(vals["cap_label"], dtype=np.int32)
    if near_boundary is not None:
        data["near_boundary"] = np.asarray(near_boundary).astype(np.uint8)
    comments = [
        f"ctc-cad wall mesh of {dataset_id}: LPS mm; nx ny nz unit normal into the lumen; faces wound into the lumen",
        "H_<est> mean curvature 1/mm (polyp < 0), K_<est> Gaussian 1/mm^2, SI_<est> sphericity index",
        "candidate_<est>: k of candidate <dataset_id>-<est>-<k> in candidates.csv, -1 none",
        "cap_candidate_<est>: k of the cap rule's candidate <dataset_id>-<est>-cap-<k>, -1 none",
        *(f"estimator {ply_name(e)} = {e}" for e in per_vertex),
    ]
    write_mesh_ply(folder / MESH_PLY, verts_lps, faces_lps, normals_lps, vertex_data=data, comments=comments)
    title = f"ctc-cad wall mesh of {dataset_id}, mm, normals into the lumen"
    write_mesh_vtk(folder / MESH_VTK, verts_lps, faces_lps, normals_lps, vertex_data=data, title=title)
    written = [MESH_PLY, MESH_VTK]
    for est in per_vertex:
        rows = [r for r in detected if r.get("method") == est]
        name = markups_name(dataset_id, est)
        write_slicer_markups(folder / name, rows, name=f"{dataset_id} {est}")
        written.append(name)
    write_napari_points(folder / NAPARI_POINTS, list(detected))
    written.append(NAPARI_POINTS)
    why = sr_inputs_missing(frame) or (None if detected else NO_DETECTION)
    if why is None:
        write_structured_report(folder / SR_FILE, frame, list(detected), version=version)
        written.append(SR_FILE)
    return {"files": written, "sr": why or "written"}
