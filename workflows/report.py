"""Report figures, tables and the HTML report of a cohort run.

Figures are drawn with matplotlib's object API on the Agg canvas (no pyplot, no global backend
switch, safe in worker threads). Every figure function writes a PNG and, where the figure shows
numbers, a CSV with the same stem beside it. :func:`write_report` turns ``summary.json``'s
content (``workflows/cohort.py``) into a self-contained ``report.html`` whose images are
referenced by relative paths.

Metrics dicts are those of :func:`ctc_cad.tasks.evaluation.cohort_metrics`, either in memory
(numpy arrays) or read back from ``summary.json`` (lists, ``None`` for NaN).
"""

from __future__ import annotations

import html
import math
import os
import time
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ctc_cad.storage import results as rs
from ctc_cad.tasks.evaluation import (
    FP_CATEGORIES,
    SIZE_CLASSES,
    fp_at_matched_sensitivity,
    operating_point,
)

__all__ = [
    "PAPER",
    "fig8_fp_vs_n",
    "common_target",
    "sensitivity_table",
    "write_sensitivity_table",
    "timing_table",
    "write_timing_table",
    "render_candidate",
    "render_candidates_from_results",
    "write_report",
]

# Huang, Summers & Hara 2005, §3.2 and Fig. 8: 29 patients, 58 datasets.
PAPER = {
    "found": {"small": 3, "medium": 10, "large": 14, "mass": 20},
    "total": {"small": 5, "medium": 12, "large": 15, "mass": 21},
    "all": (47, 53),
    "operating_points": {"kernel": (13, 33.5), "two-stage": (16, 18.6)},  # (N, FP per dataset)
    "n_datasets": 58,
    "n_patients": 29,
}


def _metrics(m):
    """A metrics dict with numeric arrays (None from JSON -> NaN)."""
    out = dict(m)
    for key in ("n", "found", "fp_total", "tp_candidates"):
        if key in out:
            out[key] = np.asarray(out[key], dtype=np.int64)
    for key in ("sensitivity", "fp_per_dataset", "fp_per_patient"):
        if key in out:
            out[key] = np.asarray(out[key], dtype=np.float64)
    out["by_size"] = {
        name: {
            "total": int(c["total"]),
            "found": np.asarray(c["found"], dtype=np.int64),
            "sensitivity": np.asarray(c["sensitivity"], dtype=np.float64),
        }
        for name, c in m.get("by_size", {}).items()
    }
    return out


def _save(fig, path):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def _fmt(v, digits=1):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


# ---- Fig. 8 -------------------------------------------------------------------------------


def fig8_fp_vs_n(metrics_by_method, path, *, paper=True):
    """The paper's Fig. 8: false positives per dataset against the vertex-count threshold N.

    Parameters
    ----------
    metrics_by_method : dict of str -> metrics dict
        One :func:`cohort_metrics` result per method (estimator name).
    path : path-like
        PNG to write; a CSV with the same stem (method, n, fp_per_dataset, fp_per_patient,
        found, total, sensitivity) is written beside it.
    paper : bool, keyword-only
        Also mark the paper's two operating points (kernel 33.5 at N = 13, two-stage 18.6 at
        N = 16).

    Returns
    -------
    png : Path
    """
    if not metrics_by_method:
        raise ValueError("fig8_fp_vs_n: no methods to plot")
    fig = Figure(figsize=(6.4, 4.2))
    ax = fig.add_subplot()
    rows = []
    for name, m in metrics_by_method.items():
        m = _metrics(m)
        ax.plot(m["n"], m["fp_per_dataset"], marker="o", label=name)
        for j, n in enumerate(m["n"].tolist()):
            rows.append(
                {
                    "method": name,
                    "n": n,
                    "fp_per_dataset": float(m["fp_per_dataset"][j]),
                    "fp_per_patient": float(m["fp_per_patient"][j]),
                    "found": int(m["found"][j]),
                    "total": int(m["total"]),
                    "sensitivity": float(m["sensitivity"][j]),
                }
            )
    if paper:
        for name, (n, fp) in PAPER["operating_points"].items():
            ax.plot([n], [fp], marker="*", markersize=12, linestyle="none", color="0.3")
            ax.annotate(
                f"paper {name}", (n, fp), textcoords="offset points", xytext=(5, 4), fontsize=8, color="0.3"
            )
    ax.set_xlabel("threshold N (minimum vertices per cluster)")
    ax.set_ylabel("false positives per dataset")
    ax.set_title("False positives vs vertex-count threshold (cf. paper Fig. 8)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = _save(fig, path)
    rs.write_csv(png.with_suffix(".csv"), list(rows[0]) if rows else ["method"], rows)
    return png


# ---- tables -------------------------------------------------------------------------------


def common_target(metrics_by_method):
    """The highest sensitivity every method reaches at some N (0 if one finds nothing)."""
    reach = []
    for m in metrics_by_method.values():
        m = _metrics(m)
        reach.append(m["found"].max() / m["total"] if m["total"] and m["found"].size else 0.0)
    return min(reach) if reach else 0.0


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
    ms = {k: _metrics(v) for k, v in metrics_by_method.items()}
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
        ``curvature:<method>``, ``candidates``).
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
    for stage, secs in timing_seconds.items():
        secs = float(secs)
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


def write_timing_table(timing_seconds, path, *, datasets=None):
    """:func:`timing_table` written as CSV; returns the rows."""
    rows = timing_table(timing_seconds, datasets=datasets)
    rs.write_csv(path, list(rows[0]), rows)
    return rows


# ---- candidate snapshots ------------------------------------------------------------------


def render_candidate(verts, faces, H, centre, path, radius_mm=15, *, normal=None, title=None, h_range_cm=4.0):
    """Picture of the mesh patch around a candidate, faces coloured by mean curvature.

    Parameters
    ----------
    verts : (V, 3) array_like of float
        Vertices in mm, (z, y, x).
    faces : (F, 3) array_like of int
    H : (V,) array_like of float
        Mean curvature in mm⁻¹ (shown in cm⁻¹; NaN faces grey).
    centre : (3,) array_like of float
        Candidate centroid in mm, (z, y, x).
    path : path-like
        PNG to write.
    radius_mm : float
        Faces whose three vertices lie within this distance of ``centre`` are drawn.
    normal : (3,) array_like of float, optional, keyword-only
        Direction into the lumen at the candidate (z, y, x); the camera sits on the lumen
        side, 35° off the normal, looking onto the wall as a colonoscopist would.
    title : str, optional, keyword-only
    h_range_cm : float, keyword-only
        Colour scale ±h_range_cm in cm⁻¹ (default 4: a 5 mm-radius cap reads −2 cm⁻¹).

    Returns
    -------
    png : Path
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    H = np.asarray(H, dtype=np.float64)
    centre = np.asarray(centre, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {verts.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if H.shape != (len(verts),):
        raise ValueError(f"H must have shape ({len(verts)},), got {H.shape}")
    if centre.shape != (3,):
        raise ValueError(f"centre must be (z, y, x), got {centre.shape}")
    if not radius_mm > 0:
        raise ValueError(f"radius_mm must be positive, got {radius_mm}")
    inside = np.linalg.norm(verts - centre, axis=1) <= radius_mm
    sel = faces[inside[faces].all(axis=1)]
    if len(sel) == 0:
        raise ValueError(f"no mesh faces within {radius_mm} mm of the candidate at {centre.tolist()}")

    from matplotlib import colormaps
    from matplotlib.colors import Normalize
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    xyz = verts[:, ::-1]  # plot axes are x, y, z
    face_h = H[sel].mean(axis=1) * 10.0  # mm⁻¹ -> cm⁻¹
    norm = Normalize(-h_range_cm, h_range_cm)
    cmap = colormaps["coolwarm_r"]  # polyp-like (H < 0) red
    colours = cmap(norm(np.nan_to_num(face_h, nan=0.0)))
    colours[~np.isfinite(face_h)] = (0.6, 0.6, 0.6, 1.0)

    fig = Figure(figsize=(5.0, 4.4))
    ax = fig.add_subplot(projection="3d")
    # shading makes the bump readable; the colour carries H
    coll = Poly3DCollection(
        xyz[sel], facecolors=colours, edgecolors=(0, 0, 0, 0.1), linewidths=0.2, shade=True
    )
    ax.add_collection3d(coll)
    c = centre[::-1]
    for setter, k in ((ax.set_xlim, 0), (ax.set_ylim, 1), (ax.set_zlim, 2)):
        setter(c[k] - radius_mm, c[k] + radius_mm)
    ax.set_box_aspect((1, 1, 1))
    ax.set_axis_off()  # ticks are unreadable in a view along the normal; the title gives the scale
    if normal is not None:
        n = np.asarray(normal, dtype=np.float64)[::-1]  # x, y, z
        if n.shape != (3,) or not np.linalg.norm(n) > 0:
            raise ValueError(f"normal must be a non-zero (z, y, x) vector, got {normal}")
        n = n / np.linalg.norm(n)
        # an oblique view (35° off the normal) shows a bump as a bump, not as a disc
        a = np.eye(3)[np.argmin(np.abs(n))]
        t = np.cross(n, a)
        n = n + np.tan(np.radians(35)) * t / np.linalg.norm(t)
        n /= np.linalg.norm(n)
        # matplotlib's camera sits along (elev, azim); put it on the lumen side
        ax.view_init(
            elev=float(np.degrees(np.arcsin(np.clip(n[2], -1, 1)))),
            azim=float(np.degrees(np.arctan2(n[1], n[0]))),
        )
    sm = _scalar_mappable(cmap, norm)
    fig.colorbar(sm, ax=ax, shrink=0.7, label="H (cm⁻¹); grey: no estimate (NaN)")
    ax.set_title(
        f"{title + ': ' if title else ''}box ±{radius_mm:g} mm around "
        f"(z, y, x) = ({centre[0]:.1f}, {centre[1]:.1f}, {centre[2]:.1f}) mm",
        fontsize=8,
    )
    return _save(fig, path)


def _scalar_mappable(cmap, norm):
    from matplotlib.cm import ScalarMappable

    sm = ScalarMappable(norm=norm, cmap=cmap)
    sm.set_array([])
    return sm


def render_candidates_from_results(results_dir, summary, *, method=None, max_images=4, radius_mm=15.0):
    """Snapshots of a few candidates from a results folder (true positives first).

    Reads ``<dataset>/mesh.npz``, ``candidates.csv`` and ``curvature.zarr`` of the completed
    datasets, picks up to ``max_images`` candidates of ``method`` (default: of any method in the
    summary) — the largest true positives (half the images), then the largest false
    positives — and renders each with :func:`render_candidate` into ``results_dir/snapshots``.

    Returns
    -------
    figures : list of (caption, Path)
    """
    import xarray as xr

    results_dir = Path(results_dir)
    methods = [method] if method else list(summary.get("methods", {}))
    if not methods:
        return []
    picks = []
    for dataset_id, entry in sorted(summary.get("datasets", {}).items()):
        if entry.get("status") not in ("complete", "skipped"):
            continue
        csv_path = results_dir / dataset_id / rs.CANDIDATES
        if not csv_path.exists():
            continue
        for r in rs.read_csv(csv_path):
            if r.get("method") in methods:
                picks.append((dataset_id, r))
    tps = sorted((p for p in picks if p[1].get("polyp_id")), key=lambda p: -int(p[1]["n_vertices"]))
    fps = sorted((p for p in picks if not p[1].get("polyp_id")), key=lambda p: -int(p[1]["n_vertices"]))
    chosen = tps[: max(1, max_images // 2)]
    chosen += fps[: max_images - len(chosen)]
    figures = []
    cache = {}
    for dataset_id, r in chosen:
        method = r["method"]
        if (dataset_id, method) not in cache:
            mesh = rs.load_mesh(results_dir / dataset_id)
            with xr.open_zarr(results_dir / dataset_id / "curvature.zarr") as ds:
                H = np.asarray(ds["H"].sel(estimator=method).values, dtype=np.float64)
            cache[dataset_id, method] = (mesh, H)
        mesh, H = cache[dataset_id, method]
        centre = np.array([float(r["z"]), float(r["y"]), float(r["x"])])
        normal = None
        if "normals" in mesh:
            near = np.linalg.norm(mesh["verts"] - centre, axis=1) <= 3.0
            if near.any():
                normal = mesh["normals"][near].mean(axis=0)
                if not np.linalg.norm(normal) > 0:
                    normal = None
        what = f"polyp {r['polyp_id']}" if r.get("polyp_id") else f"FP ({r.get('fp_source') or 'unlabelled'})"
        caption = (
            f"{dataset_id}, {method}: {what}, {r['n_vertices']} vertices, "
            f"mean H {10 * float(r['mean_H']):.2f} cm⁻¹, mean SI {float(r['mean_SI']):.2f}"
        )
        name = f"{dataset_id}_{method}_{len(figures)}".replace("/", "-").replace("@", "at")
        png = render_candidate(
            mesh["verts"],
            mesh["faces"],
            H,
            centre,
            results_dir / "snapshots" / f"{name}.png",
            radius_mm=radius_mm,
            normal=normal,
            title=what,
        )
        figures.append((caption, png))
    return figures


# ---- HTML ---------------------------------------------------------------------------------

_CSS = """
body { font-family: sans-serif; margin: 2em auto; max-width: 62em; color: #222; }
table { border-collapse: collapse; margin: 0.6em 0 1.4em; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
tr.paper td { color: #666; font-style: italic; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; max-width: 30em; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #444; }
.note { color: #555; font-size: 0.9em; }
"""


def _html_table(rows, *, row_class=None):
    if not rows:
        return "<p class='note'>(none)</p>"
    cols = list(rows[0])
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(str(c))}</th>" for c in cols) + "</tr>"]
    for r in rows:
        cls = row_class(r) if row_class else None
        attr = f" class='{cls}'" if cls else ""
        out.append(
            f"<tr{attr}>" + "".join(f"<td>{html.escape(_fmt(r.get(c), 2))}</td>" for c in cols) + "</tr>"
        )
    out.append("</table>")
    return "\n".join(out)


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


def write_report(results_dir, summary, figures=None, *, snapshots=4):
    """Write ``results_dir/report.html`` (+ its PNG and CSV files) from a run summary.

    Parameters
    ----------
    results_dir : path-like
        The results folder; the report and its figures go here.
    summary : dict
        ``summary.json``'s content: ``methods`` ({name: cohort metrics}), ``datasets``,
        ``timing_seconds``, and optionally ``n_datasets``, ``n_failed``, ``wall_seconds``,
        ``scheduler``.
    figures : dict of caption -> path, or sequence of paths / (caption, path), optional
        Extra figures to show (they must exist); images are referenced relative to
        ``results_dir``.
    snapshots : int, keyword-only
        Also render up to this many candidate snapshots from the results folder (0: none).
        A snapshot that cannot be rendered is reported in the page, not raised.

    Returns
    -------
    report : Path
    """
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    extra = _figure_list(figures)
    for _, p in extra:
        if not p.is_file():
            raise ValueError(f"figure {p} does not exist")
    methods = summary.get("methods") or {}
    parts = [f"<h1>ctc-cad report</h1><p class='note'>written {time.strftime('%Y-%m-%d %H:%M:%S')}</p>"]

    info = [
        ("datasets", summary.get("n_datasets", len(summary.get("datasets", {})))),
        ("failed", summary.get("n_failed", "")),
        ("scheduler", summary.get("scheduler", "")),
        ("wall time (s)", _fmt(summary.get("wall_seconds"), 1)),
    ]
    parts.append(_html_table([{"item": k, "value": v} for k, v in info]))

    shown = []  # (caption, path) of generated figures
    if methods:
        png = fig8_fp_vs_n(methods, results_dir / "fig8_fp_vs_n.png")
        shown.append(
            (
                "False positives per dataset against the threshold N (paper Fig. 8); "
                "numbers in fig8_fp_vs_n.csv",
                png,
            )
        )
        rows = write_sensitivity_table(methods, results_dir / "sensitivity_by_size.csv")
        parts.append("<h2>Sensitivity by polyp size at matched sensitivity</h2>")
        parts.append(
            "<p class='note'>Each method at the largest N reaching the highest sensitivity "
            "all methods reach; a polyp counts once per patient, found in either position. "
            "Paper rows: Huang, Summers &amp; Hara 2005 (29 patients, 58 datasets).</p>"
        )
        parts.append(
            _html_table(rows, row_class=lambda r: "paper" if str(r["method"]).startswith("paper") else None)
        )
        target = common_target(methods)
        parts.append(f"<p class='note'>Matched sensitivity: {100 * target:.1f} %.</p>")
        base = "kernel" if "kernel" in methods else next(iter(methods))
        for name in methods:
            if name == base:
                continue
            c = fp_at_matched_sensitivity(
                _metrics(methods[base]), _metrics(methods[name]), target_sensitivity=target
            )
            if c["a"] and c["b"]:
                parts.append(
                    f"<p>{html.escape(name)} vs {html.escape(base)} at {100 * target:.1f} %: "
                    f"{c['b']['fp_per_dataset']:.2f} (N = {c['b']['n']}) vs "
                    f"{c['a']['fp_per_dataset']:.2f} (N = {c['a']['n']}) FP/dataset, reduction "
                    f"{_fmt(100 * c['fp_reduction'], 1) or 'undefined'} % "
                    "(paper: 18.6 vs 33.5, 44.5 %).</p>"
                )
        polyp_rows = _polyp_rows(methods)
        if polyp_rows:
            parts.append(
                "<h2>Per polyp: largest cluster hitting it</h2><p class='note'>A polyp is "
                "found for every N up to this size; per position in brackets.</p>"
            )
            parts.append(_html_table(polyp_rows))
        parts.append("<h2>Against the threshold N</h2>")
        for name, m in methods.items():
            m = _metrics(m)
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
            parts.append(f"<h3>{html.escape(name)}</h3>" + _html_table(per_n))
            src = m.get("fp_sources")
            if src:
                names = [c for c in FP_CATEGORIES + ("unlabelled",) if c in src]
                src_rows = [
                    {"N": int(n), **{c: int(np.asarray(src[c])[j]) for c in names}}
                    for j, n in enumerate(m["n"].tolist())
                ]
                parts.append("<p class='note'>False positives by source</p>" + _html_table(src_rows))
    else:
        parts.append("<p class='note'>No cohort metrics (no completed dataset with ground truth).</p>")

    timing = summary.get("timing_seconds") or {}
    if timing:
        rows = write_timing_table(timing, results_dir / "timing.csv", datasets=summary.get("datasets"))
        parts.append("<h2>Time per stage</h2>" + _html_table(rows))

    ds_rows = [
        {
            "dataset": k,
            "status": v.get("status", ""),
            "stage": v.get("stage", ""),
            "vertices": v.get("n_vertices", ""),
            "error": v.get("error", ""),
        }
        for k, v in sorted((summary.get("datasets") or {}).items())
    ]
    parts.append("<h2>Datasets</h2>" + _html_table(ds_rows))

    snap_note = ""
    if snapshots and methods:
        try:
            shown += render_candidates_from_results(results_dir, summary, max_images=snapshots)
        except Exception as exc:  # noqa: BLE001 - pictures are optional, numbers are not
            snap_note = f"<p class='note'>candidate snapshots not rendered: {html.escape(str(exc))}</p>"

    parts.append("<h2>Figures</h2>")
    for caption, p in shown + extra:
        rel = Path(os.path.relpath(p.resolve(), results_dir.resolve())).as_posix()
        parts.append(
            f"<figure><img src='{html.escape(rel)}' alt='{html.escape(caption)}'>"
            f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        )
    parts.append(snap_note)

    page = (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        f"<title>ctc-cad report</title><style>{_CSS}</style></head><body>\n"
        + "\n".join(parts)
        + "\n</body></html>\n"
    )
    out = results_dir / "report.html"
    tmp = results_dir / ".report.html.tmp"
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, out)
    return out
