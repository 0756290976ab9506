"""Report figures (matplotlib): Fig. 8, the FROC curve, candidate patches in 3-D, CT thumbnails.

Every figure is drawn with matplotlib's object API on the Agg canvas (no pyplot, no global
backend switch, safe in worker threads). A ``*_figure`` function returns the
:class:`~matplotlib.figure.Figure` (tests inspect it); the plain name writes a PNG, and where the
figure shows numbers a CSV with the same stem beside it. :func:`png_bytes` gives the PNG in
memory, for pages that embed their images.

The geometry (camera angles, patch selection, CT planes and windows) is in
:mod:`ctc_cad.tasks.views`; this module only draws.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from ctc_cad.storage import results as rs
from ctc_cad.tasks import views

__all__ = [
    "PAPER_OPERATING_POINTS",
    "as_metrics",
    "save_png",
    "png_bytes",
    "fig8_figure",
    "fig8_fp_vs_n",
    "froc_figure",
    "froc_ci_figure",
    "candidate_figure",
    "render_candidate",
    "ct_thumbnail",
    "patch_view_png",
]

#: Huang, Summers & Hara 2005, Fig. 8: (N, FP per dataset) where each method found 47/53.
PAPER_OPERATING_POINTS = {"kernel": (13, 33.5), "two-stage": (16, 18.6)}


def as_metrics(m: dict) -> dict:
    """A metrics dict with numeric arrays (lists and None from summary.json -> arrays and NaN)."""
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


def save_png(fig: Figure, path, *, dpi: int = 110) -> Path:
    """Write a figure as PNG (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=dpi)
    return path


def png_bytes(fig: Figure, *, dpi: int = 110) -> bytes:
    """The figure as PNG bytes."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


# ---- Fig. 8 -------------------------------------------------------------------------------


def fig8_figure(metrics_by_method: dict, *, paper: bool = True) -> tuple[Figure, list[dict]]:
    """The paper's Fig. 8 (false positives per dataset against N) and its numbers.

    The y axis is scaled to this run's curves. The paper's operating points are drawn as stars
    where they fit in that range (up to 1.6× the largest of our values) and otherwise as
    arrows at the top edge labelled with their value, so a cohort with far fewer false
    positives than the paper's is not flattened against the bottom of the plot.

    Returns
    -------
    fig : Figure
    rows : list of dict
        One per (method, N): ``method``, ``n``, ``fp_per_dataset``, ``fp_per_patient``,
        ``found``, ``total``, ``sensitivity``.
    """
    if not metrics_by_method:
        raise ValueError("fig8_fp_vs_n: no methods to plot")
    fig = Figure(figsize=(7.0, 4.4), layout="constrained")
    ax = fig.add_subplot()
    rows: list[dict] = []
    n_all: list[int] = []
    ours: list[float] = []
    for name, m in metrics_by_method.items():
        m = as_metrics(m)
        ax.plot(m["n"], m["fp_per_dataset"], marker="o", label=name)
        n_all += m["n"].tolist()
        ours += [v for v in m["fp_per_dataset"].tolist() if np.isfinite(v)]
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
    n_lo, n_hi = (min(n_all), max(n_all)) if n_all else (9, 16)
    top = 1.15 * max(ours) if ours and max(ours) > 0 else 1.0
    if paper:
        n_lo, n_hi, top = _paper_points(ax, n_lo, n_hi, top)
    ax.set_xlim(n_lo - 0.5, n_hi + 0.5)
    ax.set_ylim(0, top)
    ax.set_xlabel("threshold N (minimum vertices per cluster)")
    ax.set_ylabel("false positives per dataset")
    ax.set_title("False positives vs vertex-count threshold (cf. paper Fig. 8)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    return fig, rows


def _paper_points(ax, n_lo, n_hi, top):
    """Draw the paper's operating points on Fig. 8: stars where they fit the run's y range (up
    to 1.6x the largest value), else labelled arrows at the top edge. Returns the widened x range
    and the y top."""
    points = PAPER_OPERATING_POINTS.items()
    n_lo, n_hi = min([n_lo] + [n for _, (n, _) in points]), max([n_hi] + [n for _, (n, _) in points])
    fits = all(fp <= 1.6 * top / 1.15 for _, (_, fp) in points)
    if fits:
        top = max(top, 1.1 * max(fp for _, (_, fp) in points))
    for name, (n, fp) in points:
        # labels point inwards so the right-most one is not cut off by the frame
        ha = "right" if n > (n_lo + n_hi) / 2 else "left"
        dx = -6 if ha == "right" else 6
        if fits:
            ax.plot([n], [fp], marker="*", markersize=12, linestyle="none", color="0.3")
            ax.annotate(
                f"paper {name}: {fp:g}",
                (n, fp),
                textcoords="offset points",
                xytext=(dx, 4),
                ha=ha,
                fontsize=8,
                color="0.3",
            )
        else:
            ax.annotate(
                f"paper {name}: {fp:g} (off scale) ↑",
                (n, top),
                xytext=(n, 0.9 * top),
                arrowprops={"arrowstyle": "->", "color": "0.3"},
                ha=ha,
                va="top",
                fontsize=8,
                color="0.3",
            )
    return n_lo, n_hi, top


def fig8_fp_vs_n(metrics_by_method: dict, path, *, paper: bool = True) -> Path:
    """:func:`fig8_figure` written as PNG, with a CSV of the same stem beside it.

    Parameters
    ----------
    metrics_by_method : dict of str -> metrics dict
        One :func:`ctc_cad.tasks.evaluation.cohort_metrics` result per estimator name.
    path : path-like
        PNG to write; the CSV has columns method, n, fp_per_dataset, fp_per_patient, found,
        total, sensitivity.
    paper : bool, keyword-only
        Also mark the paper's two operating points (kernel 33.5 at N = 13, two-stage 18.6 at
        N = 16).

    Returns
    -------
    png : Path
    """
    fig, rows = fig8_figure(metrics_by_method, paper=paper)
    png = save_png(fig, path)
    rs.write_csv(png.with_suffix(".csv"), list(rows[0]) if rows else ["method"], rows)
    return png


def froc_figure(metrics_by_method: dict) -> Figure:
    """Per-polyp sensitivity against false positives per dataset, one point per N (an FROC).

    The points of a method are its thresholds N (labelled at both ends); higher N moves a
    curve to the left (fewer false positives) and, eventually, down.
    """
    if not metrics_by_method:
        raise ValueError("froc_figure: no methods to plot")
    fig = Figure(figsize=(6.0, 4.2), layout="constrained")
    ax = fig.add_subplot()
    xmax = 0.0
    for k, (name, m) in enumerate(metrics_by_method.items()):
        m = as_metrics(m)
        x, y = m["fp_per_dataset"], 100 * m["sensitivity"]
        (line,) = ax.plot(x, y, marker="o", markersize=4, label=name)
        xmax = max([xmax] + [v for v in x.tolist() if np.isfinite(v)])
        ends = [0, len(x) - 1] if len(x) else []
        if len(ends) == 2 and x[0] == x[-1] and y[0] == y[-1]:
            ends = [0]  # every N on one point: one label for the range
        for j in ends:
            if np.isfinite(x[j]) and np.isfinite(y[j]):
                label = f"N={int(m['n'][j])}" if len(ends) == 2 else f"N={int(m['n'][0])}–{int(m['n'][-1])}"
                ax.annotate(
                    label,
                    (x[j], y[j]),
                    textcoords="offset points",
                    xytext=(0, -12 - 9 * k),  # one row per method, so equal points stay readable
                    ha="center",
                    fontsize=7,
                    color=line.get_color(),
                )
    _finish_froc_axes(
        ax, 1.15 * xmax if xmax > 0 else 1.0, "FROC: sensitivity against false positives, N = 9…16"
    )
    return fig


def _finish_froc_axes(ax, x_right: float, title: str) -> None:
    """Limits, labels, grid and legend shared by the FROC figures."""
    ax.set_xlim(0, x_right)
    ax.set_ylim(0, 105)
    ax.set_xlabel("false positives per dataset")
    ax.set_ylabel("per-polyp sensitivity (%)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")


def froc_ci_figure(froc_by_method: dict, *, marks: dict | None = None, fp_max: float | None = None) -> Figure:
    """FROC curves with their per-patient bootstrap 95 % bands, from summary.json's ``froc``.

    Parameters
    ----------
    froc_by_method : dict
        ``summary["froc"]``: {method: {"n_vertices": entry, optionally "score": entry}}, each
        entry from :func:`ctc_cad.tasks.evaluation.froc_summary` (``curve`` with
        ``threshold``, ``sensitivity``, ``sensitivity_ci``, ``fp_per_dataset``). The paper's
        size filter (``n_vertices``) is drawn solid with its band; a classifier's score, where
        present, dashed with its band.
    marks : dict of str -> (str, float, float), optional, keyword-only
        Per method, an operating point to mark on its size-filter curve: (label, false
        positives per dataset, sensitivity 0-1), e.g. the report's matched-sensitivity N.
    fp_max : float, optional, keyword-only
        Right end of the x axis (default: the largest false-positive rate drawn, at most 4× the
        largest marked one, so a long tail of tiny clusters does not squash the useful part).

    Returns
    -------
    fig : Figure
    """
    if not froc_by_method:
        raise ValueError("froc_ci_figure: no methods to plot")
    fig = Figure(figsize=(6.4, 4.4), layout="constrained")
    ax = fig.add_subplot()
    right, marked = 0.0, []
    for name, entries in froc_by_method.items():
        colour = None
        for score, style in (("n_vertices", "-"), ("score", "--")):
            entry = (entries or {}).get(score)
            if not entry:
                continue
            c = entry["curve"]
            x = np.asarray(c["fp_per_dataset"], dtype=np.float64)
            y = 100 * np.asarray(c["sensitivity"], dtype=np.float64)
            ci = 100 * np.asarray(c["sensitivity_ci"], dtype=np.float64).reshape(-1, 2)
            if not x.size:
                continue
            label = name if score == "n_vertices" else f"{name}, classifier score"
            (line,) = ax.plot(x, y, style, drawstyle="steps-post", label=label, color=colour, lw=1.4)
            colour = line.get_color()
            ax.fill_between(x, ci[:, 0], ci[:, 1], step="post", color=colour, alpha=0.15, lw=0)
            right = max([right] + [v for v in x.tolist() if np.isfinite(v)])
            if score == "n_vertices" and marks and name in marks:
                label_n, fp, sens = marks[name]
                ax.plot([fp], [100 * sens], "o", color=colour, markersize=5)
                ax.annotate(
                    label_n,
                    (fp, 100 * sens),
                    textcoords="offset points",
                    xytext=(4, -11),
                    fontsize=7,
                    color=colour,
                )
                marked.append(float(fp))
    if fp_max is None:
        fp_max = min(right, 4 * max(marked)) if marked and max(marked) > 0 else right
    _finish_froc_axes(ax, fp_max * 1.05 if fp_max > 0 else 1.0, "FROC with per-patient bootstrap 95 % bands")
    return fig


# ---- a candidate's surface patch in 3-D -----------------------------------------------------


def candidate_figure(
    verts,
    faces,
    H,
    centre,
    radius_mm: float = 15,
    *,
    normal=None,
    title: str | None = None,
    h_range_cm: float = 4.0,
    size_in: tuple[float, float] = (5.0, 4.4),
) -> Figure:
    """The mesh patch around a candidate, faces coloured by mean curvature (see render_candidate)."""
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    H = np.asarray(H, dtype=np.float64)
    centre = np.asarray(centre, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {verts.shape}")
    if H.shape != (len(verts),):
        raise ValueError(f"H must have shape ({len(verts)},), got {H.shape}")
    if centre.shape != (3,):
        raise ValueError(f"centre must be (z, y, x), got {centre.shape}")
    sel = views.faces_within(verts, faces, centre, radius_mm)
    if len(sel) == 0:
        raise ValueError(f"no mesh faces within {radius_mm} mm of the candidate at {centre.tolist()}")
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # registers the 3-D projection

    xyz = verts[:, ::-1]  # plot axes are x, y, z
    face_h = H[sel].mean(axis=1) * 10.0  # mm⁻¹ -> cm⁻¹
    norm = Normalize(-h_range_cm, h_range_cm)
    cmap = colormaps["coolwarm_r"]  # polyp-like (H < 0) red
    colours = cmap(norm(np.nan_to_num(face_h, nan=0.0)))
    colours[~np.isfinite(face_h)] = (0.6, 0.6, 0.6, 1.0)

    fig = Figure(figsize=size_in)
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
        elev, azim = views.oblique_view_angles(normal)
        ax.view_init(elev=elev, azim=azim)
    sm = ScalarMappable(norm=norm, cmap=cmap)
    sm.set_array([])
    fig.colorbar(sm, ax=ax, shrink=0.7, label="H (cm⁻¹); grey: no estimate (NaN)")
    ax.set_title(
        f"{title + ': ' if title else ''}box ±{radius_mm:g} mm around "
        f"(z, y, x) = ({centre[0]:.1f}, {centre[1]:.1f}, {centre[2]:.1f}) mm",
        fontsize=8,
    )
    return fig


def render_candidate(
    verts, faces, H, centre, path, radius_mm: float = 15, *, normal=None, title=None, h_range_cm=4.0
) -> Path:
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
        side, 35° off the normal, looking onto the wall as a colonoscopist would
        (:func:`ctc_cad.tasks.views.oblique_view_angles`).
    title : str, optional, keyword-only
    h_range_cm : float, keyword-only
        Colour scale ±h_range_cm in cm⁻¹ (default 4: a 5 mm-radius cap reads −2 cm⁻¹).

    Returns
    -------
    png : Path
    """
    fig = candidate_figure(
        verts, faces, H, centre, radius_mm, normal=normal, title=title, h_range_cm=h_range_cm
    )
    return save_png(fig, path)


# ---- CT thumbnails ------------------------------------------------------------------------


def ct_thumbnail(
    block,
    centre_idx,
    *,
    spacing,
    outline_mm: float = 6.0,
    window=views.CTC_WINDOW,
    pixel_mm: float | None = None,
) -> bytes:
    """Axial, coronal and sagittal CT planes through a voxel, side by side, as PNG bytes.

    The planes are shown in a CT colonography window with square pixels in mm (nearest
    neighbour), rows along the first named axis (axial: y down, x right; coronal: z down, x
    right; sagittal: z down, y right), and a red circle of radius ``outline_mm`` around the
    point. Drawn directly into an RGB array (no axes), which is fast enough for one thumbnail per
    candidate.

    Parameters
    ----------
    block : (Z, Y, X) array_like
        CT in HU around the point (:func:`ctc_cad.tasks.views.box_around`).
    centre_idx : (3,) int
        The point's voxel in ``block``.
    spacing : (3,) float, keyword-only
        (dz, dy, dx) in mm.
    outline_mm : float, keyword-only
        Radius of the circle drawn around the point.
    window : (level, width), keyword-only
        Display window in HU.
    pixel_mm : float, optional, keyword-only
        Output pixel size; default the smallest voxel size.

    Returns
    -------
    png : bytes
    """
    from matplotlib.image import imsave

    dz, dy, dx = (float(s) for s in spacing)
    p = min(dz, dy, dx) if pixel_mm is None else float(pixel_mm)
    planes = views.orthogonal_planes(np.asarray(block), centre_idx)
    k, j, i = (int(v) for v in centre_idx)
    geometry = {  # row/column sizes (mm) and the point's (row, col) in each plane
        "axial": (dy, dx, (j, i)),
        "coronal": (dz, dx, (k, i)),
        "sagittal": (dz, dy, (k, j)),
    }
    tiles = []
    for name in ("axial", "coronal", "sagittal"):
        row_mm, col_mm, (r0, c0) = geometry[name]
        img, (sr, sc) = views.square_pixels(planes[name], row_mm, col_mm, p)
        grey = views.ct_window(img, level=window[0], width=window[1])
        rgb = np.repeat(grey[..., None], 3, axis=2)
        # the voxel (r0, c0) covers output pixels [r0 * sr, (r0 + 1) * sr): its centre in pixel indices
        centre_px = ((r0 + 0.5) * sr - 0.5, (c0 + 0.5) * sc - 0.5)
        mask = views.ring(grey.shape, centre_px, outline_mm / p, width_px=1.5)
        rgb[mask] = (1.0, 0.15, 0.1)
        tiles.append(rgb)
    h = max(t.shape[0] for t in tiles)
    gap = np.ones((h, 3, 3))
    row = []
    for t in tiles:
        pad = np.ones((h - t.shape[0], t.shape[1], 3))
        row += [np.concatenate([t, pad], axis=0), gap]
    buf = io.BytesIO()
    imsave(buf, np.concatenate(row[:-1], axis=1), format="png")
    return buf.getvalue()


def patch_view_png(
    verts, faces, H, centre, normal, *, radius_mm: float = 15.0, h_range_cm: float = 4.0, px: int = 160
) -> bytes:
    """A candidate's surface patch seen from the lumen, faces coloured by mean curvature, as PNG.

    A fast 2-D drawing of :func:`ctc_cad.tasks.views.patch_projection` (orthographic, 35° off
    the normal, far faces first, shaded by how squarely each face looks at the camera), cheap
    enough for one picture per detected candidate; :func:`render_candidate` is the slower 3-D
    figure with axes and a colour bar.

    Parameters
    ----------
    verts : (V, 3) array_like of float
        Vertices in mm, (z, y, x).
    faces : (F, 3) array_like of int
    H : (V,) array_like of float
        Mean curvature, mm⁻¹ (colour scale ±``h_range_cm`` cm⁻¹, polyp-like H < 0 red; NaN grey).
    centre, normal : (3,) array_like of float
        The candidate's centroid and the direction into the lumen there, (z, y, x).
    radius_mm : float, keyword-only
        Faces within this distance of ``centre`` are drawn; the picture spans ±radius_mm.
    h_range_cm : float, keyword-only
    px : int, keyword-only
        Width and height of the picture in pixels.

    Returns
    -------
    png : bytes
    """
    from matplotlib.collections import PolyCollection

    H = np.asarray(H, dtype=np.float64)
    if H.shape != (len(np.asarray(verts)),):
        raise ValueError(f"H must have shape ({len(np.asarray(verts))},), got {H.shape}")
    view = views.patch_projection(verts, faces, centre, normal, radius_mm)
    face_h = 10.0 * H[view["faces"]].mean(axis=1)  # cm⁻¹
    rgba = colormaps["coolwarm_r"](Normalize(-h_range_cm, h_range_cm)(np.nan_to_num(face_h)))
    rgba[~np.isfinite(face_h)] = (0.6, 0.6, 0.6, 1.0)
    rgba[:, :3] *= (0.35 + 0.65 * np.abs(view["facing"]))[:, None]
    fig = Figure(figsize=(px / 100, px / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.add_collection(PolyCollection(view["xy"], facecolors=rgba, edgecolors="none", antialiased=False))
    ax.set_xlim(-radius_mm, radius_mm)
    ax.set_ylim(-radius_mm, radius_mm)
    ax.set_aspect("equal")
    ax.set_facecolor("black")
    ax.set_axis_off()
    fig.patch.set_facecolor("black")
    return png_bytes(fig, dpi=100)
