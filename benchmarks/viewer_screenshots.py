"""Screenshots for docs/viewers.md: one dataset's viewer files opened in the viewers themselves.

    python benchmarks/viewer_screenshots.py RESULTS_DIR DATA_DIR --dataset ID [--out docs/figures]
        [--method two-stage] [--sr PATH | --dicom-run WORK] [--docs docs/viewers.md]

From a real run's outputs (``RESULTS_DIR/ID/``) and its input store (``DATA_DIR/ID.zarr``), headless:

- ``viewers_napari.png``: napari opens the store (its napari-ome-zarr plugin; the store's own
  reader if the plugin fails, which the picture's title then says) and ``points.csv`` (napari's
  built-in CSV reader, ``viewer.open``), exactly as a user would; the camera on the axial slice of
  the largest detected candidate of ``--method``; ``viewer.screenshot`` of the whole window;
- ``viewers_pyvista.png``: ``mesh.vtk`` read and rendered offscreen by PyVista (VTK, the library
  under ParaView and 3D Slicer), coloured by ``H_<method>``, the ``candidate_<method>`` vertices
  of the detected candidates outlined and the Slicer control points as spheres;
- ``viewers_markups_not_slicer.png``: 3D Slicer cannot be installed here, so the closest check:
  the ``.mrk.json`` control points, mapped from LPS back to the volume frame, drawn with
  matplotlib on the axial CT slice of the candidate (labelled as not Slicer);
- ``viewers_sr.txt``: the content tree of a DICOM SR read with highdicom (``--sr PATH``, the
  dataset's own ``sr.dcm`` if it has one, or ``--dicom-run WORK``: the store's CT written as a
  DICOM series with the tests' writer, ingested and run, for a synthetic dataset that has no SR);
  with ``--docs`` the tree also replaces the block between ``<!-- sr-tree -->`` and
  ``<!-- /sr-tree -->`` of that page.

Viewer packages are needed by this script only, never by the project or its tests:
``pip install 'napari[pyside6]' napari-ome-zarr pyvista`` (napari 0.9 calls its PyQt5 support
deprecated) and, as napari's OpenGL canvas needs a display, Debian's ``xvfb`` with the libraries
Qt's xcb platform loads (``libxcb-icccm4 libxcb-image0 libxcb-keysyms1 libxcb-render-util0
libxcb-xkb1 libxkbcommon-x11-0 libxcb-cursor0``). The script starts ``Xvfb`` itself when
``DISPLAY`` is unset (Qt's ``QT_QPA_PLATFORM=offscreen`` gives vispy no OpenGL context).
PyVista renders offscreen with no display at all. Every PNG is at most 1000 px
wide and saved as a palette PNG.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

CTC_CONTRAST = (-950.0, 550.0)  # tasks.views.CTC_WINDOW (level -200, width 1500) as napari limits
MAX_WIDTH = 1000
SR_BLOCK = "sr-tree"


# ----------------------------------------------------------------------------- pure helpers


def read_points(path: str | os.PathLike) -> list[dict]:
    """points.csv as a list of rows (strings), in file order."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def pick_candidate(rows: Sequence[Mapping], method: str) -> Mapping:
    """The candidate to point the cameras at: of ``method``'s rows of points.csv, a true polyp
    (``polyp_id`` set) before a false positive, then the most vertices, then the first.

    Raises
    ------
    ValueError
        If ``method`` has no row (nothing detected, or a method the run did not use).
    """
    mine = [r for r in rows if r["method"] == method]
    if not mine:
        methods = sorted({r["method"] for r in rows})
        raise ValueError(
            f"method: no detected candidate of {method!r} in points.csv (methods there: {methods})"
        )
    return max(mine, key=lambda r: (bool(r.get("polyp_id")), int(r["n_vertices"]), -mine.index(r)))


def slice_index(z_mm: float, *, origin: float, spacing: float, n: int) -> int:
    """The axial plane nearest to ``z_mm`` (volume frame), clipped to ``0 .. n - 1``."""
    if spacing <= 0:
        raise ValueError(f"spacing: must be positive, got {spacing}")
    return int(np.clip(round((z_mm - origin) / spacing), 0, n - 1))


def lps_to_zyx(attrs: Mapping, lps) -> np.ndarray:
    """LPS mm points (n, 3) back to the store's (z, y, x) mm frame: the inverse of
    ``storage.viewers.zyx_to_lps_linear``, used on the markups' control points."""
    from ctc_cad.storage.viewers import zyx_to_lps_linear

    M, t = zyx_to_lps_linear(attrs)
    lps = np.atleast_2d(np.asarray(lps, dtype=np.float64))
    return np.linalg.solve(M, (lps - t).T).T


def content_tree(items, depth: int = 0, *, max_groups: int | None = None) -> list[str]:
    """An SR content sequence (pydicom items) as indented lines, one per content item:
    ``<RelationshipType> <ValueType> (<concept name>) = <value>``, children indented below.
    With ``max_groups``, only the first that many "Measurement Group" containers of a level are
    listed, then one line saying how many were left out."""
    lines = []
    groups = 0
    for it in items:
        name = it.ConceptNameCodeSequence[0].CodeMeaning if "ConceptNameCodeSequence" in it else ""
        vt = it.ValueType
        if vt == "TEXT":
            value = repr(str(it.TextValue))
        elif vt == "UIDREF":
            value = str(it.UID)
        elif vt == "CODE":
            c = it.ConceptCodeSequence[0]
            value = f"{c.CodeMeaning} ({c.CodingSchemeDesignator} {c.CodeValue})"
        elif vt == "NUM":
            mv = it.MeasuredValueSequence[0]
            value = f"{float(mv.NumericValue):g} {mv.MeasurementUnitsCodeSequence[0].CodeValue}"
        elif vt == "SCOORD3D":
            xyz = ", ".join(f"{float(v):.2f}" for v in it.GraphicData)
            value = f"{it.GraphicType} ({xyz}) in {it.ReferencedFrameOfReferenceUID}"
        elif vt == "IMAGE":
            value = f"image {it.ReferencedSOPSequence[0].ReferencedSOPInstanceUID}"
        else:
            value = ""
        if vt == "CONTAINER" and name == "Measurement Group":
            groups += 1
            if max_groups is not None and groups > max_groups:
                continue
        rel = f"{it.RelationshipType} " if "RelationshipType" in it else ""
        lines.append("  " * depth + f"{rel}{vt} ({name})" + (f" = {value}" if value else ""))
        if "ContentSequence" in it:
            lines.extend(content_tree(it.ContentSequence, depth + 1, max_groups=max_groups))
    if max_groups is not None and groups > max_groups:
        lines.append("  " * depth + f"... {groups - max_groups} more Measurement Group(s), {groups} in all")
    return lines


def sr_text(path: str | os.PathLike, *, max_groups: int | None = None) -> str:
    """A DICOM SR file as text: its SOP class and series, then the content tree from the root
    container (read with highdicom, which checks it is a structured report); ``max_groups`` as
    in ``content_tree``."""
    import highdicom as hd

    sr = hd.sr.srread(path)
    root = sr.ConceptNameCodeSequence[0].CodeMeaning
    head = [
        f"{sr.SOPClassUID.name}, series {sr.SeriesNumber}, {type(sr).__name__} (highdicom)",
        f"CONTAINER ({root})",
    ]
    return "\n".join(head + content_tree(sr.ContentSequence, 1, max_groups=max_groups)) + "\n"


def replace_block(text: str, name: str, body: str) -> str:
    """``text`` with what lies between ``<!-- name -->`` and ``<!-- /name -->`` replaced by
    ``body`` (the markers kept).

    Raises
    ------
    ValueError
        If either marker is missing or they are out of order.
    """
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"text: no {start} ... {end} block")
    return text[: i + len(start)] + "\n" + body.rstrip("\n") + "\n" + text[j:]


def save_small_png(rgb: np.ndarray, path: Path, *, max_width: int = MAX_WIDTH, colours: int = 256) -> Path:
    """Write an (h, w, 3|4) uint8 image as a palette PNG at most ``max_width`` px wide."""
    from PIL import Image

    img = Image.fromarray(np.asarray(rgb)[..., :3].astype(np.uint8))
    if img.width > max_width:
        img = img.resize((max_width, round(img.height * max_width / img.width)), Image.Resampling.LANCZOS)
    img.quantize(colors=colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(
        path, optimize=True
    )
    return path


# ----------------------------------------------------------------------------- viewers


def _ensure_display() -> subprocess.Popen | None:
    """Start Xvfb on a free display when there is none (napari's vispy canvas needs an OpenGL
    context, which Qt's offscreen platform does not give: napari 0.9.2 with PySide6 6.12 fails
    in vispy's glGetParameter).

    Raises
    ------
    RuntimeError
        If there is no display and Xvfb is not installed.
    """
    if os.environ.get("DISPLAY"):
        return None
    if shutil.which("Xvfb") is None:
        raise RuntimeError("napari needs a display: set DISPLAY or install Xvfb (apt-get install xvfb)")
    for n in range(99, 120):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            break
    proc = subprocess.Popen(
        ["Xvfb", f":{n}", "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.environ["DISPLAY"] = f":{n}"
    for _ in range(50):
        if Path(f"/tmp/.X11-unix/X{n}").exists():
            break
        time.sleep(0.1)
    return proc


def napari_screenshot(store: Path, folder: Path, row: Mapping, out: Path) -> str:
    """Open the store and points.csv in napari as a user would; screenshot the window. Returns
    how the image was read (for the docs)."""
    import contextlib
    import io

    os.environ.setdefault("QT_API", "pyside6")  # napari warns that its PyQt5 support is deprecated
    import napari
    from qtpy.QtWidgets import QApplication

    from ctc_cad.storage.volume import open_volume, read_attrs

    attrs = read_attrs(store)
    origin, spacing = np.asarray(attrs["origin"], float), np.asarray(attrs["spacing"], float)
    viewer = napari.Viewer(title=f"napari: {store.name} + points.csv", show=True)
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # the plugin prints the store's whole metadata
            layers = viewer.open(str(store), plugin="napari-ome-zarr")
        how = "napari-ome-zarr"
        for layer in layers:
            # docs/viewers.md's caveat: the plugin drops the OME-Zarr translation; give it back
            layer.translate = origin
    except Exception as exc:  # the plugin missing or refusing the store: the store's own reader
        how = f"the store reader (napari-ome-zarr failed: {type(exc).__name__})"
        layers = [viewer.add_image(open_volume(store).values, name="CT", scale=spacing, translate=origin)]
    for layer in layers:
        if isinstance(layer, napari.layers.Image):
            layer.contrast_limits = CTC_CONTRAST
            layer.colormap = "gray"
        elif isinstance(layer, napari.layers.Labels):
            layer.visible = True
            layer.contour = 1  # the structures outlined, the CT readable under them
            layer.opacity = 0.6
    (pts,) = viewer.open(str(folder / "points.csv"))  # napari's built-in CSV reader
    pts.size = 5.0
    pts.projection_mode = "rescale_linear"  # points a few slices away shown smaller, not hidden
    pts.face_color = "method"
    pts.border_color = "white"
    # the chosen candidate named (several can sit on one polyp and their names would overlap)
    names = [c if c == row["candidate_id"] else "" for c in pts.features["candidate_id"]]
    pts.text = {"string": names, "color": "yellow", "size": 10, "anchor": "upper_left"}
    z, y, x = (float(row[f"axis-{i}"]) for i in range(3))
    viewer.dims.ndisplay = 2
    viewer.dims.set_point(0, z)
    viewer.layers.selection.active = pts
    viewer.window._qt_window.resize(1000, 680)
    QApplication.processEvents()  # let the resize reset the camera before it is set
    camera = viewer.scene.camera if hasattr(viewer, "scene") else viewer.camera
    camera.center = (y, x)
    camera.zoom = 6.5  # screen pixels per mm: about 100 mm of the slice around the candidate
    QApplication.processEvents()
    # napari's toast "Inconsistent units across layers" (the CSV points have no unit, the OME-Zarr
    # image is in millimetre; the units are then ignored, which is right here) covers the canvas
    from napari._qt.dialogs.qt_notification import NapariQtNotification

    for toast in viewer.window._qt_window.findChildren(NapariQtNotification):
        toast.close()
    QApplication.processEvents()
    img = viewer.screenshot(canvas_only=False, flash=False)
    viewer.close()
    save_small_png(img, out)
    return how


def pyvista_screenshot(folder: Path, dataset_id: str, method: str, row: Mapping, out: Path) -> None:
    """mesh.vtk in PyVista, offscreen: whole colon and a close-up from the lumen of ``row``.

    (Long only because the two panels' plotter settings are spelled out one keyword a line.)"""
    import pyvista as pv

    from ctc_cad.storage.viewers import markups_name, ply_name

    est = ply_name(method)
    mesh = pv.read(folder / "mesh.vtk")  # an UnstructuredGrid of triangles, as ParaView reads it
    surface = mesh.extract_surface(algorithm=None)  # PolyData, which VTK renders translucent
    doc = json.loads((folder / markups_name(dataset_id, method)).read_text())
    cps = np.array([c["position"] for c in doc["markups"][0]["controlPoints"]]).reshape(-1, 3)
    detected = {
        int(r["candidate_id"].rsplit("-", 1)[1])
        for r in read_points(folder / "points.csv")
        if r["method"] == method
    }
    label = np.asarray(mesh.point_data[f"candidate_{est}"])
    in_detected = np.isin(label, sorted(detected))
    k = int(row["candidate_id"].rsplit("-", 1)[1])
    # the LPS centroid of the chosen candidate: its control point (label = candidate_id)
    centre = next(
        np.asarray(c["position"])
        for c in doc["markups"][0]["controlPoints"]
        if c["label"] == row["candidate_id"]
    )
    n = np.asarray(mesh.point_data["Normals"])[label == k].mean(axis=0)
    n /= np.linalg.norm(n)
    pl = pv.Plotter(off_screen=True, shape=(1, 2), window_size=(1000, 500), border=False)
    bar = {
        "title": f"H_{est} (1/mm)",
        "vertical": False,
        "position_x": 0.25,
        "position_y": 0.04,
        "width": 0.5,
        "color": "black",
        "title_font_size": 14,
        "label_font_size": 12,
        "n_labels": 3,
        "fmt": "%.2f",
    }
    for col, close_up in enumerate((False, True)):
        pl.subplot(0, col)
        pl.set_background("white")
        pl.add_mesh(
            surface,
            scalars=f"H_{est}",
            cmap="coolwarm",
            clim=(-0.3, 0.3),
            opacity=1.0 if close_up else 0.35,  # the whole colon seen through, candidates inside
            scalar_bar_args=bar,
            show_scalar_bar=close_up,
        )
        pl.add_points(
            mesh.points[in_detected],
            color="black",
            point_size=2.0 if close_up else 1.0,
            render_points_as_spheres=False,
        )
        if len(cps):
            pl.add_mesh(
                pv.PolyData(cps).glyph(
                    geom=pv.Sphere(radius=0.8 if close_up else 2.5), scale=False, orient=False
                ),
                color="lime",
            )
        if close_up:
            pl.camera.focal_point = centre
            pl.camera.position = centre + 18.0 * n  # inside the lumen, looking at the wall
            pl.camera.up = np.cross(n, [1.0, 0.0, 0.0])
            pl.camera.view_angle = 60.0
            pl.reset_camera_clipping_range()
            pl.add_text(f"from the lumen: {row['candidate_id']}", font_size=9, color="black")
        else:
            pl.view_vector((0.3, -1.0, 0.4), viewup=(0, 0, 1))
            pl.camera.zoom(1.3)
            pl.add_text(f"mesh.vtk: H_{est}, detected candidates", font_size=9, color="black")
    img = pl.screenshot(return_img=True)
    pl.close()
    save_small_png(img, out)


def markups_figure(store: Path, folder: Path, dataset_id: str, method: str, row: Mapping, out: Path) -> None:
    """Not Slicer: the .mrk.json control points near the candidate's axial plane on that plane."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ctc_cad.storage.viewers import markups_name
    from ctc_cad.storage.volume import read_attrs, read_region

    attrs = read_attrs(store)
    spacing, origin, shape = attrs["spacing"], attrs["origin"], attrs["shape"]
    doc = json.loads((folder / markups_name(dataset_id, method)).read_text())
    cps = doc["markups"][0]["controlPoints"]
    zyx = lps_to_zyx(attrs, [c["position"] for c in cps])
    z = float(row["axis-0"])
    k = slice_index(z, origin=origin[0], spacing=spacing[0], n=shape[0])
    plane = read_region(store, [k, 0, 0], [k + 1, shape[1], shape[2]])[0]
    ext = [
        origin[2] - spacing[2] / 2,
        origin[2] + (shape[2] - 0.5) * spacing[2],
        origin[1] + (shape[1] - 0.5) * spacing[1],
        origin[1] - spacing[1] / 2,
    ]
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    ax.imshow(plane, cmap="gray", vmin=CTC_CONTRAST[0], vmax=CTC_CONTRAST[1], extent=ext)
    near = np.abs(zyx[:, 0] - (origin[0] + k * spacing[0])) <= 5.0
    for c, p in zip(cps, zyx, strict=True):
        if abs(p[0] - (origin[0] + k * spacing[0])) <= 5.0:
            ax.plot(p[2], p[1], "o", mfc="none", mec="lime", ms=12, mew=1.5)
            ax.annotate(
                c["label"], (p[2], p[1]), xytext=(8, 8), textcoords="offset points", color="lime", fontsize=7
            )
    ax.set(xlabel="x (mm)", ylabel="y (mm)")
    ax.set_title(
        f"NOT 3D Slicer: matplotlib stand-in. {markups_name(dataset_id, method)}\n"
        f"control points within 5 mm of axial plane {k} (z = {origin[0] + k * spacing[0]:.1f} mm): "
        f"{int(near.sum())} of {len(cps)}",
        fontsize=8,
    )
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())
    plt.close(fig)
    save_small_png(img, out)


def dicom_run(store: Path, work: Path, method: str) -> Path:
    """The store's CT as a DICOM series (the tests' writer), ingested and run: its sr.dcm."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_ingest import write_series  # the tests' DICOM writer

    from ctc_cad.storage.volume import open_volume, read_attrs
    from ctc_cad.workflows.cohort import run_cohort
    from ctc_cad.workflows.ingest import ingest

    attrs = read_attrs(store)
    hu = np.asarray(open_volume(store).values)
    series = work / "series"
    if not series.exists():
        write_series(series, hu, spacing=tuple(attrs["spacing"]), origin_lps=tuple(attrs["origin"][::-1]))
    dataset_id = f"{attrs['dataset_id']}_dicom"
    (work / "data").mkdir(parents=True, exist_ok=True)
    st = ingest(series, work / "data" / f"{dataset_id}.zarr", dataset_id=dataset_id, overwrite=True)
    run_cohort([st], work / "out", methods=f"kernel,{method}", progress=False)
    return work / "out" / dataset_id / "sr.dcm"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path, help="RESULTS_DIR of a run")
    ap.add_argument("data", type=Path, help="DATA_DIR holding ID.zarr")
    ap.add_argument("--dataset", required=True, help="dataset id (RESULTS_DIR/ID, DATA_DIR/ID.zarr)")
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    ap.add_argument("--method", default="two-stage", help="estimator to colour by and point at")
    g = ap.add_mutually_exclusive_group()
    g.add_argument(
        "--sr", type=Path, default=None, help="a DICOM SR to print (default: the dataset's sr.dcm)"
    )
    g.add_argument(
        "--dicom-run", type=Path, default=None, metavar="WORK", help="make one from the store's CT as DICOM"
    )
    ap.add_argument(
        "--docs", type=Path, default=None, help="page whose sr-tree block gets the SR's content tree"
    )
    ap.add_argument("--skip", default="", help="comma list of parts to skip: napari,pyvista,markups,sr")
    args = ap.parse_args(argv)
    folder, store = args.results / args.dataset, args.data / f"{args.dataset}.zarr"
    for p in (folder / "complete.json", folder / "points.csv", store):
        if not p.exists():
            ap.error(f"{p} not found (is {args.dataset!r} a finished dataset of this run?)")
    skip = {s for s in args.skip.split(",") if s}
    try:
        row = pick_candidate(read_points(folder / "points.csv"), args.method)
    except ValueError as exc:
        ap.error(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"candidate: {row['candidate_id']} ({row['n_vertices']} vertices, truth {row['polyp_id'] or '-'})")
    if "markups" not in skip:
        markups_figure(
            store, folder, args.dataset, args.method, row, args.out / "viewers_markups_not_slicer.png"
        )
        print("markups: matplotlib (not Slicer)")
    if "pyvista" not in skip:
        pyvista_screenshot(folder, args.dataset, args.method, row, args.out / "viewers_pyvista.png")
        print("mesh: pyvista")
    if "sr" not in skip:
        sr = args.sr or (folder / "sr.dcm")
        if args.dicom_run is not None:
            sr = dicom_run(store, args.dicom_run, args.method)
        if sr.exists():
            text = sr_text(sr)
            (args.out / "viewers_sr.txt").write_text(text)
            if args.docs is not None:
                short = sr_text(sr, max_groups=2)
                args.docs.write_text(replace_block(args.docs.read_text(), SR_BLOCK, f"```\n{short}```"))
            print(f"sr: {sr} ({text.count(chr(10))} lines)")
        else:
            print(f"sr: {sr} does not exist (not a DICOM input; use --dicom-run WORK): skipped")
    if "napari" not in skip:
        try:
            xvfb = _ensure_display()
        except RuntimeError as exc:
            print(f"napari: not made ({exc})", file=sys.stderr)
            return 1
        try:
            how = napari_screenshot(store, folder, row, args.out / "viewers_napari.png")
        finally:
            if xvfb is not None:
                xvfb.terminate()
        print(f"napari: image read by {how}")
    return 0


if __name__ == "__main__":
    tempfile.tempdir = None
    sys.exit(main())
