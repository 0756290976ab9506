"""The figures of docs/viewers.md: the viewer files of one synthetic dataset, rendered headless.

No viewer runs here (3D Slicer, ParaView, MeshLab and napari need a display); the pictures are
matplotlib renders of exactly what those viewers read, as a stand-in:

- ``viewers_mesh.png``: mesh.ply read back with meshio, coloured by its ``H_two_stage`` vertex
  property, with the Slicer markups' control points (``<id>.two_stage.mrk.json``, LPS) drawn on
  it, whole colon and a close-up of the largest detected candidate whose ``candidate_two_stage``
  vertices are outlined;
- ``viewers_vtk.png``: mesh.vtk read and rendered offscreen by VTK (the library under ParaView
  and 3D Slicer; needs the ``peers`` extra), coloured by its ``H_two_stage`` point array, with
  the markups' control points as spheres;
- ``viewers_points.png``: an axial CT plane of the store placed in world mm by its OME-Zarr
  scale and translation (as napari-ome-zarr places it), with points.csv's ``axis-1, axis-2``
  drawn on it unconverted: the napari convention (volume frame, mm) puts them on the polyps.

    python benchmarks/viewer_figures.py [--out docs/figures] [--work DIR]

About a minute on 2 cores (one test-scale synthetic patient, supine only, two estimators).
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import meshio  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from ctc_cad.storage.volume import read_attrs, read_region  # noqa: E402
from ctc_cad.tasks import phantom  # noqa: E402
from ctc_cad.workflows.cohort import run_cohort  # noqa: E402
from ctc_cad.workflows.synth import synth_dataset  # noqa: E402


def _mesh_panel(ax, pts, faces, values, *, title, vlim=0.3, outline=None):
    tri = pts[faces]
    colours = plt.get_cmap("coolwarm")(np.clip((np.nanmean(values[faces], axis=1) + vlim) / (2 * vlim), 0, 1))
    coll = Poly3DCollection(tri, facecolors=colours, edgecolors="none", linewidths=0)
    ax.add_collection3d(coll)
    if outline is not None:
        ax.scatter(*pts[outline].T, s=0.4, c="k", alpha=0.5, depthshade=False)
    used = pts[np.unique(faces)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set(xlim=(c[0] - r, c[0] + r), ylim=(c[1] - r, c[1] + r), zlim=(c[2] - r, c[2] + r))
    ax.set_xlabel("L (mm)")
    ax.set_ylabel("P (mm)")
    ax.set_zlabel("S (mm)")
    ax.set_title(title, fontsize=9)


def mesh_figure(folder: Path, dataset_id: str, out: Path) -> None:
    m = meshio.read(folder / "mesh.ply")
    pts, faces = m.points, m.cells_dict["triangle"]
    H, label = m.point_data["H_two_stage"], m.point_data["candidate_two_stage"]
    doc = json.loads((folder / f"{dataset_id}.two_stage.mrk.json").read_text())
    cps = doc["markups"][0]["controlPoints"]
    fig = plt.figure(figsize=(11, 5.2))
    ax = fig.add_subplot(1, 2, 1, projection="3d", computed_zorder=False)
    step = max(1, len(faces) // 60000)  # every face would take minutes in mplot3d
    _mesh_panel(ax, pts, faces[::step], H, title=f"mesh.ply ({len(pts)} vertices): H_two_stage, markups")
    if cps:
        ax.scatter(
            *np.array([c["position"] for c in cps]).T,
            s=25,
            c="lime",
            edgecolors="k",
            depthshade=False,
            zorder=10,
        )
    ax.view_init(elev=20, azim=-60)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d", computed_zorder=False)
    if cps:
        sizes = {c["label"]: int(c["description"].split(", ")[1].split()[0]) for c in cps}
        best = max(cps, key=lambda c: sizes[c["label"]])
        k = int(best["label"].rsplit("-", 1)[1])
        centre = np.asarray(best["position"])
        near = np.linalg.norm(pts - centre, axis=1) < 15.0
        keep = near[faces].all(axis=1)
        sub = faces[keep]
        _mesh_panel(
            ax2,
            pts,
            sub,
            H,
            title=f"close-up from the lumen: {best['label']}",
            outline=np.flatnonzero(label == k),
        )
        ax2.scatter(*centre, s=60, c="lime", edgecolors="k", depthshade=False, zorder=10)
        n = np.array([m.point_data[c][label == k].mean() for c in ("nx", "ny", "nz")])
        ax2.view_init(
            elev=float(np.degrees(np.arcsin(np.clip(n[2] / np.linalg.norm(n), -1, 1)))),
            azim=float(np.degrees(np.arctan2(n[1], n[0]))),
        )
        fig.text(0.5, 0.04, f"control point description: {best['description']}", ha="center", fontsize=8)
    fig.colorbar(
        plt.cm.ScalarMappable(norm=plt.Normalize(-0.3, 0.3), cmap="coolwarm"),
        ax=[ax, ax2],
        shrink=0.6,
        label="H (1/mm)",
    )
    fig.savefig(out, dpi=110)
    plt.close(fig)


def points_figure(store: Path, folder: Path, out: Path) -> None:
    attrs = read_attrs(store)
    spacing, origin = np.asarray(attrs["spacing"]), np.asarray(attrs["origin"])
    with open(folder / "points.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    rows = [r for r in rows if r["method"] == "two-stage"]
    fig, axes = plt.subplots(1, min(3, max(1, len(rows))), figsize=(11, 4.2), squeeze=False)
    for ax, r in zip(axes[0], sorted(rows, key=lambda r: -int(r["n_vertices"]))[:3], strict=False):
        zmm, ymm, xmm = (float(r[f"axis-{i}"]) for i in range(3))
        k = int(round((zmm - origin[0]) / spacing[0]))
        plane = read_region(store, [k, 0, 0], [k + 1, attrs["shape"][1], attrs["shape"][2]])[0]
        # world extent of the plane from the OME-Zarr scale and translation (voxel centres)
        ext = [
            origin[2] - spacing[2] / 2,
            origin[2] + (plane.shape[1] - 0.5) * spacing[2],
            origin[1] + (plane.shape[0] - 0.5) * spacing[1],
            origin[1] - spacing[1] / 2,
        ]
        ax.imshow(plane, cmap="gray", vmin=-1000, vmax=500, extent=ext)
        ax.plot(xmm, ymm, "o", mfc="none", mec="lime", ms=14, mew=1.5)
        ax.set(
            xlim=(xmm - 30, xmm + 30),
            ylim=(ymm + 30, ymm - 30),
            xlabel="axis-2 = x (mm)",
            ylabel="axis-1 = y (mm)",
        )
        ax.set_title(
            f"{r['candidate_id']}\nz = {zmm:.1f} mm, {r['n_vertices']} vertices, truth {r['polyp_id'] or '-'}",
            fontsize=8,
        )
    fig.suptitle(
        "points.csv on the CT placed in mm by its OME-Zarr transforms (napari's view, translation applied)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def vtk_figure(folder: Path, dataset_id: str, out: Path) -> bool:
    """mesh.vtk read and rendered by VTK itself (the reader and renderer under ParaView and 3D
    Slicer), offscreen; the markups' control points as spheres. False if VTK is not installed."""
    try:
        import vtk
    except ImportError:
        return False
    reader = vtk.vtkDataSetReader()
    reader.SetFileName(str(folder / "mesh.vtk"))
    reader.Update()
    cps = json.loads((folder / f"{dataset_id}.two_stage.mrk.json").read_text())["markups"][0]["controlPoints"]
    lut = vtk.vtkColorTransferFunction()
    for v, rgb in ((-0.3, (0.23, 0.30, 0.75)), (0.0, (0.87, 0.87, 0.87)), (0.3, (0.71, 0.02, 0.15))):
        lut.AddRGBPoint(v, *rgb)
    panels = []
    best = max(cps, key=lambda c: int(c["description"].split(", ")[1].split()[0])) if cps else None
    for close_up in (False, True):
        window = vtk.vtkRenderWindow()
        window.SetOffScreenRendering(1)
        window.SetSize(560, 460)
        ren = vtk.vtkRenderer()
        ren.SetBackground(1, 1, 1)
        window.AddRenderer(ren)
        mapper = vtk.vtkDataSetMapper()
        mapper.SetInputConnection(reader.GetOutputPort())
        mapper.SetScalarModeToUsePointFieldData()
        mapper.SelectColorArray("H_two_stage")
        mapper.SetLookupTable(lut)
        mapper.SetScalarRange(-0.3, 0.3)
        actor = vtk.vtkActor()
        actor.SetMapper(mapper)
        ren.AddActor(actor)
        for c in cps:
            ball = vtk.vtkSphereSource()
            ball.SetCenter(*c["position"])
            ball.SetRadius(1.0 if close_up else 2.0)
            m = vtk.vtkPolyDataMapper()
            m.SetInputConnection(ball.GetOutputPort())
            a = vtk.vtkActor()
            a.SetMapper(m)
            a.GetProperty().SetColor(0.1, 0.9, 0.1)
            ren.AddActor(a)
        cam = ren.GetActiveCamera()
        if close_up and best is not None:
            mesh = reader.GetOutput()
            arr = mesh.GetPointData().GetArray("candidate_two_stage")
            lab = np.array([arr.GetValue(i) for i in range(arr.GetNumberOfTuples())])
            nrm = mesh.GetPointData().GetArray("Normals")
            k = int(best["label"].rsplit("-", 1)[1])
            n = np.array([nrm.GetTuple3(i) for i in np.flatnonzero(lab == k)]).mean(axis=0)
            centre = np.asarray(best["position"])
            cam.SetFocalPoint(*centre)
            cam.SetPosition(*(centre + 12.0 * n / np.linalg.norm(n)))  # inside the lumen
            cam.SetViewAngle(75)
            cam.SetViewUp(*np.cross(n, [1.0, 0.0, 0.0]))
            ren.ResetCameraClippingRange()
        else:
            cam.Elevation(-60)
            ren.ResetCamera()
            cam.Zoom(1.6)
        text = vtk.vtkTextActor()
        text.SetInput(
            f"close-up from the lumen: {best['label']}" if close_up and best else "mesh.vtk, H_two_stage"
        )
        text.GetTextProperty().SetColor(0, 0, 0)
        text.GetTextProperty().SetFontSize(16)
        ren.AddViewProp(text)
        window.Render()
        grab = vtk.vtkWindowToImageFilter()
        grab.SetInput(window)
        grab.Update()
        img = grab.GetOutput()
        nx, ny, _ = img.GetDimensions()
        from vtk.util.numpy_support import vtk_to_numpy

        pixels = vtk_to_numpy(img.GetPointData().GetScalars()).reshape(ny, nx, -1)[::-1]
        panels.append(pixels[..., :3])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for ax, px in zip(axes, panels, strict=True):
        ax.imshow(px)
        ax.axis("off")
    fig.colorbar(
        plt.cm.ScalarMappable(norm=plt.Normalize(-0.3, 0.3), cmap="coolwarm"),
        ax=axes,
        shrink=0.7,
        label="H (1/mm)",
    )
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="ctc-viewers-"))
    plan = phantom.cohort_plan(1, seed=4)[0]
    store = synth_dataset(work / "data", plan, "supine", scale="test", overwrite=True)
    run_cohort([store], work / "out", methods="kernel,two-stage", progress=False)
    dataset_id = read_attrs(store)["dataset_id"]
    folder = work / "out" / dataset_id
    args.out.mkdir(parents=True, exist_ok=True)
    mesh_figure(folder, dataset_id, args.out / "viewers_mesh.png")
    points_figure(store, folder, args.out / "viewers_points.png")
    if not vtk_figure(folder, dataset_id, args.out / "viewers_vtk.png"):
        print("vtk not installed (pip install 'ctc-cad[peers]'): viewers_vtk.png not made")
    print(f"results in {folder}; figures in {args.out}")


if __name__ == "__main__":
    main()
