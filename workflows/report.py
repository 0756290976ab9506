"""The HTML report of a cohort run: a cohort page and one page per dataset.

:func:`write_report` turns ``summary.json``'s content (``workflows/cohort.py``) and the results
folder (read through :mod:`ctc_cad.storage.results`) into

- ``report.html``: run facts, Fig. 8, the FROC curve, sensitivity by size class at matched
  sensitivity next to the paper's, per-polyp and per-N tables, false-positive sources, time per
  stage, and the datasets with their status, linking to
- ``datasets/<dataset_id>.html``: the dataset's completion facts (timing, lumen pieces kept and
  dropped, acquisition warnings, or the failure's stage and error), its candidates table and a
  gallery of CT planes through every detected candidate's centroid.

The pages are jinja2 templates (``workflows/templates/``, installed as package data); tables are
prepared here as lists of cells, figures by :mod:`ctc_cad.workflows.figures`. Every image is
embedded as a base64 ``data:`` URI and the pages use no external resource, so the report can be
moved, zipped and mailed and opens without a network. The numbers behind the figures and tables
are written beside ``report.html`` as CSV (``fig8_fp_vs_n.csv``, ``sensitivity_by_size.csv``,
``timing.csv``) with Fig. 8 as a PNG.

Metrics dicts are those of :func:`ctc_cad.tasks.evaluation.cohort_metrics`, either in memory
(numpy arrays) or read back from ``summary.json`` (lists, ``None`` for NaN).
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
import time
from pathlib import Path
from urllib.parse import quote

import jinja2
import numpy as np

from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import RegionReader
from ctc_cad.tasks import views
from ctc_cad.tasks.candidates import classifier_verdict, is_paper_rule
from ctc_cad.tasks.evaluation import (
    FP_CATEGORIES,
    SIZE_CLASSES,
    common_target_sensitivity,
    fp_at_matched_sensitivity,
    operating_point,
    operating_thresholds,
)

from . import figures as fg
from .figures import as_metrics

__all__ = [
    "PAPER",
    "common_target",
    "sensitivity_table",
    "write_sensitivity_table",
    "timing_table",
    "write_timing_table",
    "render_candidates_from_results",
    "point_at",
    "size_ci_rows",
    "at_fp_rows",
    "dataset_page_name",
    "detection_thresholds",
    "write_report",
]

# Huang, Summers & Hara 2005, §3.2 and Fig. 8: 29 patients, 58 datasets.
PAPER = {
    "found": {"small": 3, "medium": 10, "large": 14, "mass": 20},
    "total": {"small": 5, "medium": 12, "large": 15, "mass": 21},
    "all": (47, 53),
    "operating_points": fg.PAPER_OPERATING_POINTS,  # (N, FP per dataset)
    "n_datasets": 58,
    "n_patients": 29,
}

TEMPLATES = Path(__file__).with_name("templates")


def _fmt(v, digits=1):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


# ---- tables -------------------------------------------------------------------------------


def common_target(metrics_by_method):
    """The highest sensitivity every method reaches at some N (0 if one finds nothing):
    :func:`ctc_cad.tasks.evaluation.common_target_sensitivity`."""
    return common_target_sensitivity(metrics_by_method)


def sensitivity_table(metrics_by_method, *, target_sensitivity=None, paper=True):
    """Per-polyp sensitivity by size class at each method's operating point, next to the paper's.

    Each method is read at the largest N whose sensitivity reaches the target (fewest false
    positives at that sensitivity). The default target is the highest sensitivity that every
    method reaches, so the rows compare methods at the same sensitivity, as the paper does.

    Parameters
    ----------
    metrics_by_method : dict of str -> metrics dict
    target_sensitivity : float, optional, keyword-only
    paper : bool, keyword-only
        Append the paper's rows (kernel and two-stage: 3/5, 10/12, 14/15, 20/21, 47/53).

    Returns
    -------
    rows : list of dict
        Columns ``method``, ``n``, one "found/total" string per size class, ``all``,
        ``sensitivity_pct``, ``fp_per_dataset``, ``fp_per_patient``.
    """
    ms = {k: as_metrics(v) for k, v in metrics_by_method.items()}
    if target_sensitivity is None and ms:
        target_sensitivity = common_target(ms)
    rows = []
    for name, m in ms.items():
        op = operating_point(m, target_sensitivity=target_sensitivity)
        row = {
            "method": name,
            "n": "",
            "all": "",
            "sensitivity_pct": "",
            "fp_per_dataset": "",
            "fp_per_patient": "",
        }
        for cls, _, _ in SIZE_CLASSES:
            row[cls] = ""
        if op is not None:
            j = int(np.flatnonzero(m["n"] == op["n"])[0])
            row.update(
                n=op["n"],
                all=f"{op['found']}/{op['total']}",
                sensitivity_pct=round(100 * op["sensitivity"], 1),
                fp_per_dataset=round(op["fp_per_dataset"], 2),
                fp_per_patient=round(op["fp_per_patient"], 2),
            )
            for cls, _, _ in SIZE_CLASSES:
                c = m["by_size"][cls]
                row[cls] = f"{int(c['found'][j])}/{c['total']}"
        rows.append(row)
    if paper:
        f, t = PAPER["all"]
        for name, (n, fp) in PAPER["operating_points"].items():
            row = {
                "method": f"paper: {name}",
                "n": n,
                "all": f"{f}/{t}",
                "sensitivity_pct": round(100 * f / t, 1),
                "fp_per_dataset": fp,
                "fp_per_patient": "",
            }
            for cls, _, _ in SIZE_CLASSES:
                row[cls] = f"{PAPER['found'][cls]}/{PAPER['total'][cls]}"
            rows.append(row)
    order = (
        ["method", "n"]
        + [c for c, _, _ in SIZE_CLASSES]
        + ["all", "sensitivity_pct", "fp_per_dataset", "fp_per_patient"]
    )
    return [{k: r[k] for k in order} for r in rows]


def write_sensitivity_table(metrics_by_method, path, **kwargs):
    """:func:`sensitivity_table` written as CSV; returns the rows."""
    rows = sensitivity_table(metrics_by_method, **kwargs)
    rs.write_csv(path, list(rows[0]) if rows else ["method"], rows)
    return rows


def timing_table(timing_seconds, *, datasets=None):
    """Time per stage: total, mean per dataset and share of the total.

    Parameters
    ----------
    timing_seconds : dict of str -> float
        Seconds per stage summed over datasets (``summary["timing_seconds"]``: ``mesh``,
        ``curvature:<method>``, ``psf`` (with ``adaptive-psf``: the blur measurement),
        ``candidates``).
    datasets : dict, optional, keyword-only
        ``summary["datasets"]``; entries with a ``timing`` dict give the dataset count per
        stage (otherwise the mean is not reported).

    Returns
    -------
    rows : list of dict
        ``stage``, ``total_s``, ``n_datasets``, ``mean_s``, ``share_pct``; a ``total`` row last.
    """
    counts = {}
    for entry in (datasets or {}).values():
        for stage in (entry or {}).get("timing", {}) or {}:
            counts[stage] = counts.get(stage, 0) + 1
    total = float(sum(float(v) for v in timing_seconds.values()))
    rows = []
    for stage in _in_dataflow_order(timing_seconds):
        secs = float(timing_seconds[stage])
        n = counts.get(stage)
        rows.append(
            {
                "stage": stage,
                "total_s": round(secs, 3),
                "n_datasets": n or "",
                "mean_s": round(secs / n, 3) if n else "",
                "share_pct": round(100 * secs / total, 1) if total > 0 else "",
            }
        )
    rows.append(
        {
            "stage": "total",
            "total_s": round(total, 3),
            "n_datasets": "",
            "mean_s": "",
            "share_pct": 100.0 if total > 0 else "",
        }
    )
    return rows


def _in_dataflow_order(timing: dict) -> list[str]:
    """Stage names as the dataflow runs them (mesh, psf, curvature by name, candidates, then
    any other by name): the same rows whether the times come from the run or from its JSON,
    whose keys are sorted."""
    rank = {"mesh": 0, "psf": 1, "candidates": 3}
    return sorted(timing, key=lambda k: (2 if k.startswith("curvature:") else rank.get(k, 4), k))


def write_timing_table(timing_seconds, path, *, datasets=None):
    """:func:`timing_table` written as CSV; returns the rows."""
    rows = timing_table(timing_seconds, datasets=datasets)
    rs.write_csv(path, list(rows[0]), rows)
    return rows


# ---- candidate snapshots (3-D patches) ----------------------------------------------------


def _candidate_rows(results_dir: Path, summary: dict, methods) -> list[tuple[str, dict]]:
    picks = []
    for dataset_id, entry in sorted(summary.get("datasets", {}).items()):
        if entry.get("status") not in ("complete", "skipped"):
            continue
        csv_path = results_dir / dataset_id / rs.CANDIDATES
        if not csv_path.exists():
            continue
        for r in rs.read_csv(csv_path):
            if r.get("method") in methods and is_paper_rule(r):  # the paper's clusters
                picks.append((dataset_id, r))
    return picks


def _centroid(r: dict) -> np.ndarray:
    return np.array([float(r["z"]), float(r["y"]), float(r["x"])])


def _distinct(picks, *, key, min_sep_mm=10.0, limit):
    """Up to ``limit`` picks, no two of the same ``key`` or within ``min_sep_mm`` in one dataset."""
    chosen: list[tuple[str, dict]] = []
    for ds, r in picks:
        if len(chosen) >= limit:
            break
        k = key(ds, r)
        if k is not None and any(key(d2, r2) == k for d2, r2 in chosen):
            continue
        c = _centroid(r)
        if any(d2 == ds and np.linalg.norm(_centroid(r2) - c) < min_sep_mm for d2, r2 in chosen):
            continue
        chosen.append((ds, r))
    return chosen


def render_candidates_from_results(results_dir, summary, *, method=None, max_images=4, radius_mm=15.0):
    """Snapshots of a few distinct candidates from a results folder (true positives first).

    Reads ``<dataset>/mesh.npz``, ``candidates.csv`` and ``curvature.zarr`` of the completed
    datasets, picks up to ``max_images`` candidates of ``method`` (default: of any method in the
    summary) — the largest true positives (half the images, one per polyp), then the largest
    false positives (at least 10 mm apart within a dataset, so two methods' view of one stool
    ball is shown once) — and renders each with
    :func:`ctc_cad.workflows.figures.render_candidate` into ``results_dir/snapshots``.

    Returns
    -------
    figures : list of (caption, Path)
    """
    results_dir = Path(results_dir)
    methods = [method] if method else list(summary.get("methods", {}))
    if not methods:
        return []
    picks = _candidate_rows(results_dir, summary, methods)
    by_size = sorted(picks, key=lambda p: -int(p[1]["n_vertices"]))
    tps = [p for p in by_size if p[1].get("polyp_id")]
    fps = [p for p in by_size if not p[1].get("polyp_id")]
    # a polyp is one polyp in both of its patient's series: show it once
    patient = {}
    for ds in {ds for ds, _ in tps}:
        entry = summary.get("datasets", {}).get(ds) or {}
        patient[ds] = (
            entry.get("patient_id") or (rs.read_completion(results_dir / ds) or {}).get("patient_id") or ds
        )
    chosen = _distinct(
        tps, key=lambda ds, r: (patient.get(ds, ds), r["polyp_id"]), limit=max(1, max_images // 2)
    )
    chosen += _distinct(fps, key=lambda ds, r: None, limit=max_images - len(chosen))
    shown = []
    meshes: dict = {}
    curvature: dict = {}
    for dataset_id, r in chosen:
        method = r["method"]
        if dataset_id not in meshes:
            mesh = rs.load_mesh(results_dir / dataset_id)
            meshes[dataset_id] = (mesh, views.MeshPatches(mesh["verts"], mesh["faces"]))
        if (dataset_id, method) not in curvature:
            curvature[dataset_id, method] = _read_H(results_dir / dataset_id, method)
        mesh, index = meshes[dataset_id]
        centre = _centroid(r)
        near, normal = _near_candidate(index, mesh, centre, radius_mm)
        what = f"polyp {r['polyp_id']}" if r.get("polyp_id") else f"FP ({r.get('fp_source') or 'unlabelled'})"
        caption = (
            f"{dataset_id}, {method}: {what}, {r['n_vertices']} vertices, "
            f"mean H {10 * float(r['mean_H']):.2f} cm⁻¹, mean SI {float(r['mean_SI']):.2f}"
        )
        name = f"{dataset_id}_{method}_{len(shown)}".replace("/", "-").replace("@", "at")
        png = fg.render_candidate(
            near["verts"],
            near["faces"],
            curvature[dataset_id, method][near["ids"]],
            centre,
            results_dir / "snapshots" / f"{name}.png",
            radius_mm=radius_mm,
            normal=normal,
            title=what,
        )
        shown.append((caption, png))
    return shown


def _near_candidate(index: views.MeshPatches, mesh: dict, centre, radius_mm: float):
    """The mesh within ``radius_mm`` of a candidate (``index.around``) and the lumen normal
    there (mean of the vertex normals within 3 mm; None without usable normals): the same
    picture as from the whole mesh, without passes over all of it."""
    near = index.around(centre, max(radius_mm, 3.0))
    normals = mesh.get("normals")
    if normals is None or np.shape(normals) != np.shape(mesh["verts"]):
        return near, None
    return near, views.mean_normal_near(near["verts"], normals[near["ids"]], centre, 3.0)


def _read_H(dataset_dir: Path, method: str) -> np.ndarray:
    # the report reads results only through storage, which owns the curvature.zarr schema
    ds = rs.read_curvature(dataset_dir)
    return np.asarray(ds["H"].sel(estimator=method).values, dtype=np.float64)


# ---- pages --------------------------------------------------------------------------------


def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES),
        autoescape=True,
        undefined=jinja2.StrictUndefined,  # a missing variable is a bug, not an empty cell
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["fmt"] = _fmt
    return env


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def dataset_page_name(dataset_id: str) -> str:
    """File name of a dataset's page inside ``datasets/`` (characters outside [A-Za-z0-9._-] -> _)."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", str(dataset_id)).lstrip(".") or "_"
    return f"{safe}.html"


def _table(rows, *, classes=None, links=None):
    """Rows of dicts -> {'columns', 'rows' (cells), 'classes'}; links: {column: fn(row) -> href}."""
    if not rows:
        return {"columns": [], "rows": [], "classes": []}
    cols = list(rows[0])
    out = []
    for r in rows:
        cells = []
        for c in cols:
            text = _fmt(r.get(c), 2)
            href = links[c](r) if links and c in links else None
            cells.append({"text": text, "href": href} if href else text)
        out.append(cells)
    return {"columns": cols, "rows": out, "classes": [classes(r) if classes else None for r in rows]}


def _polyp_rows(methods):
    names = sorted({k for m in methods.values() for k in (m.get("best_n") or {})})
    rows = []
    for key in names:
        row = {"polyp": key}
        for method, m in methods.items():
            per = (m.get("best_n") or {}).get(key)
            if per is None:
                row[method] = ""
                continue
            detail = ", ".join(f"{pos} {n}" for pos, n in sorted(per.items()))
            row[method] = f"{max(per.values(), default=0)} ({detail})"
        rows.append(row)
    return rows


def _figure_list(figures):
    if figures is None:
        return []
    if isinstance(figures, dict):
        items = list(figures.items())
    else:
        items = [(Path(f).stem, f) if isinstance(f, (str, os.PathLike)) else tuple(f) for f in figures]
    return [(str(cap), Path(p)) for cap, p in items]


def _structured(value):
    """A JSON-like value as something the templates show: a table, a list or a text."""
    if isinstance(value, dict):
        return {
            "kind": "table",
            "table": _table([{"item": k, "value": _short(v)} for k, v in value.items()]),
        }
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        cols = list(dict.fromkeys(k for v in value for k in v))
        rows = [{c: _short(v.get(c, "")) for c in cols} for v in value]
        return {"kind": "table", "table": _table(rows)}
    if isinstance(value, list):
        return {"kind": "list", "items": [_short(v) for v in value]}
    return {"kind": "text", "text": _short(value)}


def _short(v) -> str:
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True, default=str)
    return _fmt(v, 3) if isinstance(v, float) else str(v)


def _cohort_sections(results_dir: Path, methods: dict, froc: dict) -> dict:
    """Tables, comparisons and figures of the cohort page (empty when no metrics)."""
    if not methods:
        return {"sensitivity": None, "size_ci": None, "at_fp": None}
    fig8_png = fg.fig8_fp_vs_n(methods, results_dir / "fig8_fp_vs_n.png")
    rows = write_sensitivity_table(methods, results_dir / "sensitivity_by_size.csv")
    ci_rows = size_ci_rows(methods, froc)
    if ci_rows:
        rs.write_csv(results_dir / "sensitivity_by_size_ci.csv", list(ci_rows[0]), ci_rows)
    size_ci = _size_ci_table(ci_rows)
    fp_rows = at_fp_rows({k: v for k, v in froc.items() if k in methods or k == "detector"})
    if fp_rows:
        rs.write_csv(results_dir / "sensitivity_at_fp.csv", list(fp_rows[0]), fp_rows)
    target = common_target(methods)
    base = "kernel" if "kernel" in methods else next(iter(methods))
    comparisons = []
    for name in methods:
        if name == base:
            continue
        c = fp_at_matched_sensitivity(
            as_metrics(methods[base]), as_metrics(methods[name]), target_sensitivity=target
        )
        if c["a"] and c["b"]:
            comparisons.append(
                f"{name} vs {base} at {100 * target:.1f} %: "
                f"{c['b']['fp_per_dataset']:.2f} (N = {c['b']['n']}) vs "
                f"{c['a']['fp_per_dataset']:.2f} (N = {c['a']['n']}) FP/dataset, reduction "
                f"{_fmt(100 * c['fp_reduction'], 1) or 'undefined'} % (paper: 18.6 vs 33.5, 44.5 %)."
            )
    per_method = []
    for name, m in methods.items():
        m = as_metrics(m)
        per_n = [
            {
                "N": int(n),
                "found": f"{int(m['found'][j])}/{m['total']}",
                "sensitivity %": 100 * float(m["sensitivity"][j]),
                "FP/dataset": float(m["fp_per_dataset"][j]),
                "FP/patient": float(m["fp_per_patient"][j]),
            }
            for j, n in enumerate(m["n"].tolist())
        ]
        src = m.get("fp_sources")
        src_rows = []
        if src:
            names = [c for c in FP_CATEGORIES + ("unlabelled",) if c in src]
            src_rows = [
                {"N": int(n), **{c: int(np.asarray(src[c])[j]) for c in names}}
                for j, n in enumerate(m["n"].tolist())
            ]
        per_method.append(
            {"name": name, "per_n": _table(per_n), "sources": _table(src_rows) if src_rows else None}
        )
    return {
        "sensitivity": _table(
            rows, classes=lambda r: "paper" if str(r["method"]).startswith("paper") else None
        ),
        "target_pct": f"{100 * target:.1f}",
        "comparisons": comparisons,
        "polyps": _table(_polyp_rows(methods)),
        "per_method": per_method,
        "figures": [
            (
                "False positives per dataset against the threshold N (paper Fig. 8); "
                "numbers in fig8_fp_vs_n.csv",
                _data_uri(fig8_png.read_bytes()),
            ),
            _froc_figure(methods, froc),
        ],
        "size_ci": _table(size_ci) if size_ci else None,
        "at_fp": _table(_at_fp_table(fp_rows)) if fp_rows else None,
    }


def _froc_figure(methods: dict, froc: dict) -> tuple[str, str]:
    """The FROC with bootstrap bands from summary.json's ``froc`` (else the N = 9…16 points)."""
    if not any((froc.get(name) or {}).get("n_vertices") for name in methods):
        return (
            "FROC: per-polyp sensitivity against false positives per dataset, one point per N",
            _data_uri(fg.png_bytes(fg.froc_figure(methods))),
        )
    marks = {}
    for row in sensitivity_table(methods, paper=False):
        if row["n"] != "":
            m = as_metrics(methods[row["method"]])
            j = int(np.flatnonzero(m["n"] == row["n"])[0])
            marks[row["method"]] = (
                f"N={row['n']}",
                float(m["fp_per_dataset"][j]),
                float(m["sensitivity"][j]),
            )
    fig = fg.froc_ci_figure({k: v for k, v in froc.items() if k in methods or k == "detector"}, marks=marks)
    caption = (
        "FROC: per-polyp sensitivity against false positives per dataset as the cluster-size "
        "threshold falls (solid; dashed: the classifier's score where candidates were scored), "
        "shaded: per-patient bootstrap 95 % interval; dots: the matched-sensitivity N of the table"
    )
    return caption, _data_uri(fg.png_bytes(fig))


def point_at(thresholds, n: float) -> int | None:
    """Index of a summary FROC curve's point for "score ≥ n": its smallest threshold ≥ n.

    Sensitivity changes only at polyp scores, and a summary curve has every polyp score among
    its thresholds (:func:`ctc_cad.tasks.evaluation.froc_thresholds`), so that point has
    exactly the sensitivity, per size class too, and the bootstrap interval of the cut at n
    (its false positives may be fewer). None when no threshold reaches n: nothing is found.
    """
    t = np.asarray(thresholds, dtype=np.float64)
    ok = np.flatnonzero(t >= n - 1e-9)
    return int(ok[-1]) if ok.size else None


def size_ci_rows(methods: dict, froc: dict) -> list[dict]:
    """Sensitivity by size class with bootstrap 95 % intervals at each method's table N.

    Read from summary.json's ``froc[method]["n_vertices"]`` (the paper's size filter) at
    :func:`point_at` the N of the method's :func:`sensitivity_table` row.

    Returns
    -------
    rows : list of dict
        One per (method, class), classes of :data:`SIZE_CLASSES` then ``all``: ``method``,
        ``n``, ``size``, ``found``, ``total``, ``sensitivity``, ``ci_low``, ``ci_high``
        (fractions; empty where the class has no polyp).
    """
    rows = []
    for row in sensitivity_table(methods, paper=False):
        entry = (froc.get(row["method"]) or {}).get("n_vertices")
        if row["n"] == "" or not entry:
            continue
        c = entry["curve"]
        j = point_at(c["threshold"], row["n"])
        parts = [(cls, c["by_size"].get(cls)) for cls, _, _ in SIZE_CLASSES]
        parts.append(
            (
                "all",
                {
                    "total": entry["total"],
                    "sensitivity": c["sensitivity"],
                    "sensitivity_ci": c["sensitivity_ci"],
                },
            )
        )
        for cls, part in parts:
            if not part or "sensitivity_ci" not in part:
                continue  # a summary written before the per-class intervals
            total = int(part["total"])
            sens: float | str
            lo: float | str
            hi: float | str
            if not total:
                sens, lo, hi = "", "", ""
            elif j is None:
                sens, lo, hi = 0.0, 0.0, 0.0
            else:
                sens = part["sensitivity"][j]
                lo, hi = part["sensitivity_ci"][j]
            rows.append(
                {
                    "method": row["method"],
                    "n": row["n"],
                    "size": cls,
                    "found": int(round(float(sens) * total)) if total else 0,
                    "total": total,
                    "sensitivity": sens,
                    "ci_low": lo,
                    "ci_high": hi,
                }
            )
    return rows


def at_fp_rows(froc: dict) -> list[dict]:
    """Sensitivity with its bootstrap 95 % interval at fixed false-positive rates, per method.

    From summary.json's ``froc[method][score]["at_fp"]`` (all polyps and polyps ≥ 6 mm, at 1,
    2, 3, 4, 6, 8 and 10 false positives per dataset): the highest sensitivity of any threshold
    keeping at most that many false positives per dataset.

    Returns
    -------
    rows : list of dict
        ``method``, ``score`` (``n_vertices``: the paper's size filter; ``score``: a
        classifier's), ``polyps`` (``all`` or ``>= 6 mm``), ``fp_per_dataset``,
        ``sensitivity``, ``ci_low``, ``ci_high``, ``threshold``.
    """
    rows = []
    for method, entries in froc.items():
        for score, entry in (entries or {}).items():
            for key, label in (("all", "all"), ("ge6mm", ">= 6 mm")):
                a = (entry.get("at_fp") or {}).get(key)
                if not a:
                    continue
                for k, level in enumerate(a["fp_level"]):
                    lo, hi = a["sensitivity_ci"][k]
                    rows.append(
                        {
                            "method": method,
                            "score": score,
                            "polyps": label,
                            "fp_per_dataset": level,
                            "sensitivity": a["sensitivity"][k],
                            "ci_low": lo,
                            "ci_high": hi,
                            "threshold": a["threshold"][k],
                        }
                    )
    return rows


def _at_fp_table(rows: list[dict]) -> list[dict]:
    """at_fp_rows as one row per (method, score, polyps), one column per false-positive rate."""
    out: dict[tuple, dict] = {}
    for r in rows:
        name = r["method"] if r["score"] == "n_vertices" else f"{r['method']} (classifier)"
        t = out.setdefault((name, r["polyps"]), {"method": name, "polyps": r["polyps"]})
        cell = ""
        if r["sensitivity"] is not None and r["ci_low"] is not None:
            cell = f"{100 * r['sensitivity']:.0f} % ({100 * r['ci_low']:.0f}–{100 * r['ci_high']:.0f})"
        t[f"≤ {r['fp_per_dataset']:g} FP"] = cell
    return list(out.values())


def _size_ci_table(rows: list[dict]) -> list[dict]:
    """size_ci_rows as one row per method: "found/total: sens % (lo–hi)" per class."""
    out: dict[str, dict] = {}
    for r in rows:
        t = out.setdefault(r["method"], {"method": r["method"], "N": r["n"]})
        if r["total"]:
            t[r["size"]] = (
                f"{r['found']}/{r['total']}: {100 * r['sensitivity']:.0f} % "
                f"({100 * r['ci_low']:.0f}–{100 * r['ci_high']:.0f})"
            )
        else:
            t[r["size"]] = "no polyps"
    return list(out.values())


def detection_thresholds(methods: dict) -> dict:
    """Per method, the N at which its candidates count as detected in the pages: the N of its
    row in :func:`sensitivity_table` (matched sensitivity), else the smallest N of the sweep
    (:func:`ctc_cad.tasks.evaluation.operating_thresholds`)."""
    return operating_thresholds(methods)


def _dataset_context(results_dir, dataset_id, entry, detect_n, *, gallery, min_n, store=None):
    """Everything the dataset page shows (reads the completion record and candidates)."""
    ddir = results_dir / dataset_id
    record = rs.read_completion(ddir) or {}
    status = entry.get("status", record.get("status", ""))
    facts = {
        "status": status,
        "patient": entry.get("patient_id") or record.get("patient_id") or "",
        "position": entry.get("position") or record.get("position") or "",
        "vertices": entry.get("n_vertices", record.get("n_vertices", "")),
        "faces": record.get("n_faces", ""),
        "completed at": record.get("completed_at", ""),
        # adaptive-psf: the blur it undid, or why it undid none
        "PSF sigma (mm)": ""
        if record.get("psf_sigma_mm") is None
        else round(float(record["psf_sigma_mm"]), 3),
        "PSF correction": record.get("psf_note", ""),
    }
    timing = entry.get("timing") or record.get("timing") or {}
    lumen = record.get("lumen")
    lumen = lumen.get("summary") if isinstance(lumen, dict) else None
    warnings = list(record.get("warnings") or entry.get("warnings") or [])
    failure = None
    if status == "failed":
        failure = {"stage": entry.get("stage", ""), "error": entry.get("error", "")}
    rows, n_small = [], 0
    if status in ("complete", "skipped") and (ddir / rs.CANDIDATES).exists():
        for r in rs.read_csv(ddir / rs.CANDIDATES):
            if not is_paper_rule(r) and r.get("score") in (None, ""):
                continue  # the cap rule's spots are the classifier's input, shown once scored
            if int(r["n_vertices"]) < min_n:
                n_small += 1
            else:
                rows.append(r)
    store = store or entry.get("store") or record.get("store")
    table, shots, note = _candidates_and_gallery(
        rows,
        detect_n,
        store,
        gallery=gallery,
        min_n=min_n,
        patches=_patcher(ddir) if rows and gallery else None,
    )
    return {
        "dataset_id": dataset_id,
        "facts": _table([{"item": k, "value": v} for k, v in facts.items() if v not in ("", None)]),
        "timing": _table(
            [{"stage": k, "seconds": round(float(timing[k]), 3)} for k in _in_dataflow_order(timing)]
        ),
        "lumen": _structured(lumen) if lumen is not None else None,
        "warnings": [_short(w) for w in warnings],
        "failure": failure,
        "candidates": table,
        "n_small": n_small,
        "min_n": min_n,
        "gallery": shots,
        "gallery_note": note,
    }


def _candidates_and_gallery(rows, detect_n, store, *, gallery, min_n, patches=None):
    """The candidates table (by method, largest first) and CT thumbnails of the detected ones."""
    rows = sorted(rows, key=lambda r: (r["method"], -int(r["n_vertices"])))
    table_rows, shots = [], []
    thumbs = _thumbnailer(store) if rows and gallery else None
    scored = any(r.get("score") not in (None, "") for r in rows)
    # rows a classifier decided (its "detected" column): the gallery shows its marks only, a
    # few per dataset, not every cluster over the paper's N (60 pictures cost ~10 s a page)
    decided = any(classifier_verdict(r) is not None for r in rows)
    n_eligible = 0
    for k, r in enumerate(rows, 1):
        n = int(r["n_vertices"])
        n_detect = detect_n.get(r["method"], min_n)
        if r.get("polyp_id"):
            truth = f"polyp {r['polyp_id']}"
        else:
            truth = f"FP: {r['fp_source']}" if r.get("fp_source") else "FP"
        # the patient frame a viewer jumps to, and the size a radiologist reports
        lps = _numbers(r, ("lps_x", "lps_y", "lps_z"))
        size = _numbers(r, ("equivalent_diameter_mm",))
        row = {
            "#": k,
            "method": r["method"] if is_paper_rule(r) else f"{r['method']} ({r['rule']} rule)",
            "z, y, x (mm)": f"{float(r['z']):.1f}, {float(r['y']):.1f}, {float(r['x']):.1f}",
            "LPS x, y, z (mm)": ", ".join(f"{v:.1f}" for v in lps) if lps else "",
            "vertices": n,
            "size (mm)": f"{size[0]:.1f}" if size else "",
            "mean H (cm⁻¹)": f"{10 * float(r['mean_H']):.2f}",
            "mean SI": f"{float(r['mean_SI']):.2f}",
        }
        if scored:
            row["score"] = f"{float(r['score']):.3f}" if r.get("score") not in (None, "") else ""
        row["truth"] = truth
        verdict = classifier_verdict(r)
        if verdict is not None:
            is_detected = verdict
            row["detected"] = "yes (classifier)" if is_detected else ""
        else:
            paper_n = is_paper_rule(r) and n >= n_detect
            is_detected = paper_n and not decided
            row["detected"] = f"yes (N ≥ {n_detect})" if paper_n else ""
        table_rows.append(row)
        n_eligible += is_detected
        if is_detected and thumbs is not None and len(shots) < gallery:
            img = thumbs(_centroid(r))
            if img is not None:
                where = f", LPS ({row['LPS x, y, z (mm)']}) mm" if lps else ""
                what = f"{n} vertices" + (f", {size[0]:.1f} mm" if size else "")
                patch = patches(r["method"], _centroid(r)) if patches is not None else None
                shots.append(
                    {
                        "caption": f"#{k} {r['method']}: {truth}, {what}{where}",
                        "src": _data_uri(img),
                        "patch": _data_uri(patch) if patch is not None else "",
                    }
                )
    note = ""
    if thumbs is None and rows and gallery:
        note = "CT planes not shown: the input store is not readable from here."
    elif thumbs is not None and n_eligible > len(shots):
        note = f"CT planes of the first {len(shots)} detected candidates shown."
    return _table(table_rows), shots, note


def _numbers(row: dict, keys) -> list[float] | None:
    """The row's values of ``keys`` as floats, or None if any is missing or empty (older tables)."""
    try:
        return [float(row[k]) for k in keys]
    except (KeyError, TypeError, ValueError):
        return None


def _patcher(dataset_dir: Path, *, radius_mm: float = 15.0):
    """A function (method, centroid) -> PNG bytes of the candidate's surface patch coloured by
    that method's H, or None when the dataset's mesh or curvature table cannot be read."""
    try:
        mesh = rs.load_mesh(dataset_dir)
        curvature = rs.read_curvature(dataset_dir)
    except Exception:  # noqa: BLE001 - no mesh, no patch views; the CT planes stay
        return None
    cache: dict[str, np.ndarray] = {}
    index: list = []  # the mesh's views.MeshPatches, built at the first patch drawn

    def patch(method, centre):
        if method not in cache:
            if method not in list(curvature["estimator"].values):
                return None
            cache[method] = np.asarray(curvature["H"].sel(estimator=method).values, dtype=np.float64)
        if not index:
            try:
                index.append(views.MeshPatches(mesh["verts"], mesh["faces"]))
            except ValueError:  # a malformed mesh (non-finite vertices): no patch views
                index.append(None)
        if index[0] is None:
            return None
        near, normal = _near_candidate(index[0], mesh, centre, radius_mm)
        if normal is None or not len(views.faces_within(near["verts"], near["faces"], centre, radius_mm)):
            return None
        return fg.patch_view_png(
            near["verts"], near["faces"], cache[method][near["ids"]], centre, normal, radius_mm=radius_mm
        )

    return patch


def _thumbnailer(store, *, half_mm=30.0):
    """A function centroid (mm) -> PNG bytes of CT planes through it, or None if unreadable."""
    if not store:
        return None
    try:
        reader = RegionReader(store)  # opened once for every thumbnail
        attrs = reader.attrs
        spacing, origin, shape = attrs["spacing"], attrs["origin"], attrs["shape"]
    except Exception:  # noqa: BLE001 - moved or deleted input: the page says so
        return None

    def thumb(centre):
        lo, hi, idx = views.box_around(centre, half_mm, spacing=spacing, origin=origin, shape=shape)
        if lo is None:
            return None
        block = reader.read(lo, hi)
        # about 160 pixels across each plane, whatever the voxel size
        return fg.ct_thumbnail(block, idx, spacing=spacing, pixel_mm=2 * half_mm / 160)

    return thumb


def write_report(results_dir, summary, figures=None, *, snapshots=4, gallery=20, stores=None):
    """Write ``results_dir/report.html`` and ``results_dir/datasets/*.html`` from a run summary.

    Parameters
    ----------
    results_dir : path-like
        The results folder; the pages, their CSV files and Fig. 8's PNG go here.
    summary : dict
        ``summary.json``'s content: ``methods`` ({name: cohort metrics}), ``datasets``,
        ``timing_seconds``, and optionally ``n_datasets``, ``n_failed``, ``wall_seconds``,
        ``scheduler``.
    figures : dict of caption -> path, or sequence of paths / (caption, path), optional
        Extra PNG figures for the cohort page (they must exist; they are embedded).
    snapshots : int, keyword-only
        Also render up to this many candidate snapshots (3-D patches) from the results folder
        (0: none). A snapshot that cannot be rendered is reported in the page, not raised.
    gallery : int, keyword-only
        At most this many CT thumbnails per dataset page (0: none).
    stores : dict of str -> path, optional, keyword-only
        Each dataset's input store, where the gallery reads its CT (the run passes them:
        ``summary.json`` records only the store's name, never its path). Without it the
        recorded name is tried relative to the working folder.

    Returns
    -------
    report : Path
        The cohort page.
    """
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    extra = _figure_list(figures)
    for _, p in extra:
        if not p.is_file():
            raise ValueError(f"figure {p} does not exist")
    methods = summary.get("methods") or {}
    datasets = summary.get("datasets") or {}
    env = _environment()
    written = time.strftime("%Y-%m-%d %H:%M:%S")

    cohort = _cohort_sections(results_dir, methods, summary.get("froc") or {})
    shown = list(cohort.pop("figures", []))
    snaps, snap_note = _snapshots(results_dir, summary, snapshots) if methods else ([], "")
    shown += snaps + [(caption, _data_uri(p.read_bytes())) for caption, p in extra]

    timing = summary.get("timing_seconds") or {}
    timing_rows = write_timing_table(timing, results_dir / "timing.csv", datasets=datasets) if timing else []

    detect_n = detection_thresholds(methods)
    min_n = min([int(min(np.asarray(m.get("n", [9])).tolist() or [9])) for m in methods.values()] or [9])
    ds_rows = _write_dataset_pages(
        env,
        results_dir,
        datasets,
        detect_n,
        gallery=gallery,
        min_n=min_n,
        written=written,
        stores=stores or {},
    )
    page = env.get_template("cohort.html").render(
        title="ctc-cad report",
        written=written,
        info=_table([{"item": k, "value": v} for k, v in _run_facts(summary, timing)]),
        datasets=_table(
            ds_rows, links={"dataset": lambda r: "datasets/" + quote(dataset_page_name(r["dataset"]))}
        ),
        timing=_table(timing_rows) if timing_rows else None,
        figures=shown,
        snapshot_note=snap_note,
        min_n=min_n,
        **cohort,
    )
    out = results_dir / "report.html"
    _write_text(out, page)
    return out


def _snapshots(results_dir: Path, summary: dict, limit: int) -> tuple[list, str]:
    """Up to ``limit`` candidate snapshots as (caption, data URI), and a note if they failed."""
    shown: list[tuple[str, str]] = []
    if not limit:
        return shown, ""
    try:
        for caption, png in render_candidates_from_results(results_dir, summary, max_images=limit):
            shown.append((caption, _data_uri(png.read_bytes())))
    except Exception as exc:  # noqa: BLE001 - pictures are optional, numbers are not
        return shown, f"candidate snapshots not rendered: {exc}"
    return shown, ""


def _run_facts(summary: dict, timing: dict) -> list[tuple[str, object]]:
    """The cohort page's run facts. A rerun that reused datasets names them, and the time of
    every result comes from the completion records: this run's wall time alone would make a
    rerun of a finished cohort look like a cohort computed in a second."""
    datasets = summary.get("datasets") or {}
    skipped = sorted(k for k, e in datasets.items() if (e or {}).get("status") == "skipped")
    computed = sum(1 for e in datasets.values() if (e or {}).get("status") == "complete")
    facts: list[tuple[str, object]] = [
        ("datasets", summary.get("n_datasets", len(datasets))),
        ("computed in this run", computed),
    ]
    if skipped:
        facts.append(("skipped (already complete)", f"{len(skipped)}: {', '.join(skipped)}"))
    facts += [
        ("failed", summary.get("n_failed", "")),
        ("scheduler", summary.get("scheduler", "")),
        ("wall time of this run (s)", _fmt(summary.get("wall_seconds"), 1)),
    ]
    if timing:
        facts.append(
            (
                "stage time of all results (s, from each dataset's complete.json)",
                _fmt(float(sum(float(v) for v in timing.values())), 1),
            )
        )
    return facts


def _write_dataset_pages(env, results_dir, datasets, detect_n, *, gallery, min_n, written, stores):
    """Write ``datasets/<id>.html`` for every dataset (and drop pages of older runs' datasets).

    Returns the cohort page's dataset rows.
    """
    pages = results_dir / "datasets"
    pages.mkdir(exist_ok=True)
    ds_rows, names = [], set()
    for dataset_id, entry in sorted(datasets.items()):
        entry = entry or {}
        ctx = _dataset_context(
            results_dir,
            dataset_id,
            entry,
            detect_n,
            gallery=gallery,
            min_n=min_n,
            store=stores.get(dataset_id),
        )
        page = env.get_template("dataset.html").render(
            title=f"ctc-cad: {dataset_id}", written=written, cohort_href="../report.html", **ctx
        )
        names.add(dataset_page_name(dataset_id))
        _write_text(pages / dataset_page_name(dataset_id), page)
        ds_rows.append(
            {
                "dataset": dataset_id,
                "status": entry.get("status", ""),
                "stage": entry.get("stage", ""),
                "vertices": entry.get("n_vertices", ""),
                f"clusters ≥ {min_n} vertices": len(ctx["candidates"]["rows"]) or "",
                # a skipped dataset's time is that of the run that computed it (complete.json)
                "stage time (s)": round(sum(float(v) for v in (entry.get("timing") or {}).values()), 1) or "",
                "warnings": len(ctx["warnings"]) or "",
                "error": entry.get("error", ""),
            }
        )
    for old in pages.glob("*.html"):
        if old.name not in names:
            old.unlink()
    return ds_rows


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
