"""Report: Fig. 8 PNG + CSV, tables next to the paper's, candidate snapshots, report.html."""

import base64
import csv
import io
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from hand_cohort import hand_truth, table
from skimage.measure import marching_cubes

from ctc_cad.storage import results as rs
from ctc_cad.tasks.evaluation import cohort_metrics, jsonable
from ctc_cad.workflows.figures import fig8_fp_vs_n, render_candidate
from ctc_cad.workflows.report import (
    PAPER,
    render_candidates_from_results,
    sensitivity_table,
    timing_table,
    write_report,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def two_methods():
    kernel, patch, gts = two_method_tables()
    return {"kernel": cohort_metrics(kernel, gts), "two-stage": cohort_metrics(patch, gts)}


def two_method_tables():
    gts = hand_truth()
    kernel = {
        "A": table([(10, "p1"), (20, ""), (9, "")]),
        "B": table([(15, "p2"), (12, "p1"), (30, "")]),
        "C": table([(11, "q1"), (16, "")]),
        "D": table([(14, ""), (13, "")]),
    }
    patch = {
        "A": table([(12, "p1")]),
        "B": table([(15, "p2"), (30, "")]),
        "C": table([(11, "q1")]),
        "D": table([]),
    }
    return kernel, patch, gts


def sphere_mesh(radius=6.0, spacing=1.0):
    g = np.arange(-10, 11) * spacing
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    verts, faces, _, _ = marching_cubes(np.sqrt(z**2 + y**2 + x**2), radius, spacing=(spacing,) * 3)
    verts += g[0]
    return verts, faces.astype(np.int64)


def png_size(path):
    data = Path(path).read_bytes()
    assert data[:8] == PNG_MAGIC
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_fig8_png_and_csv(tmp_path):
    ms = two_methods()
    png = fig8_fp_vs_n(ms, tmp_path / "fig8.png")
    w, h = png_size(png)
    assert w > 300 and h > 200
    with open(tmp_path / "fig8.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 16  # 2 methods x N = 9..16
    k9 = next(r for r in rows if r["method"] == "kernel" and r["n"] == "9")
    # kernel FPs at N=9: A 2, B 1, C 1, D 2 -> 6 / 4 datasets
    assert float(k9["fp_per_dataset"]) == 1.5 and float(k9["fp_per_patient"]) == 3.0
    with pytest.raises(ValueError, match="no methods"):
        fig8_fp_vs_n({}, tmp_path / "x.png")


def test_sensitivity_table_matched_and_paper_rows():
    rows = sensitivity_table(two_methods())
    by = {r["method"]: r for r in rows}
    # two-stage reaches 3/4 (up to N=11), kernel too (up to N=11): both at N=11
    assert by["kernel"]["n"] == 11 and by["two-stage"]["n"] == 11
    assert by["kernel"]["all"] == "3/4" and by["kernel"]["mass"] == "1/1"
    assert by["kernel"]["large"] == "0/1" and by["two-stage"]["small"] == "1/1"
    # FP/dataset at N=11: kernel A 1, B 1, C 1, D 2 -> 1.25; two-stage B 1 -> 0.25
    assert by["kernel"]["fp_per_dataset"] == 1.25 and by["two-stage"]["fp_per_dataset"] == 0.25
    paper_rows = [r for r in rows if r["method"].startswith("paper")]
    assert [r["fp_per_dataset"] for r in paper_rows] == [33.5, 18.6]
    assert all(r["all"] == "47/53" and r["sensitivity_pct"] == 88.7 for r in paper_rows)
    assert [paper_rows[0][c] for c in ("small", "medium", "large", "mass")] == [
        "3/5",
        "10/12",
        "14/15",
        "20/21",
    ]
    # an unreachable target leaves the method's cells empty
    assert sensitivity_table(two_methods(), target_sensitivity=1.0, paper=False)[0]["n"] == ""
    assert sum(PAPER["found"].values()) == PAPER["all"][0]


def test_timing_table_shares():
    rows = timing_table(
        {"mesh": 3.0, "curvature:kernel": 1.0},
        datasets={
            "A": {"timing": {"mesh": 1.0, "curvature:kernel": 0.5}},
            "B": {"timing": {"mesh": 2.0, "curvature:kernel": 0.5}},
        },
    )
    assert rows[0] == {"stage": "mesh", "total_s": 3.0, "n_datasets": 2, "mean_s": 1.5, "share_pct": 75.0}
    assert rows[-1]["stage"] == "total" and rows[-1]["total_s"] == 4.0
    # the dataflow's order whatever the dict's (a run's own times, or its JSON's sorted keys)
    times = {"candidates": 1.0, "curvature:two-stage": 1.0, "psf": 0.5, "curvature:kernel": 1.0, "mesh": 3.0}
    for order in (times, dict(sorted(times.items())), dict(reversed(times.items()))):
        assert [r["stage"] for r in timing_table(order)] == [
            "mesh",
            "psf",
            "curvature:kernel",
            "curvature:two-stage",
            "candidates",
            "total",
        ]


def test_render_candidate_sphere(tmp_path):
    verts, faces = sphere_mesh()
    H = np.full(len(verts), -1 / 6.0)
    png = render_candidate(
        verts,
        faces,
        H,
        verts[0],
        tmp_path / "snap.png",
        radius_mm=5,
        normal=verts[0] / np.linalg.norm(verts[0]),
        title="sphere",
    )
    assert png_size(png)[0] > 200
    with pytest.raises(ValueError, match="no mesh faces"):
        render_candidate(verts, faces, H, (100.0, 0, 0), tmp_path / "none.png")
    with pytest.raises(ValueError, match="H must have shape"):
        render_candidate(verts, faces, H[:-1], verts[0], tmp_path / "bad.png")


def img_sources(page):
    return re.findall(r'<img src="([^"]+)"', page)


def hrefs(page):
    return re.findall(r'<a href="([^"]+)"', page)


def embedded_pngs(page):
    """The page's images, decoded: every one must be an embedded PNG."""
    out = []
    for s in img_sources(page):
        assert s.startswith("data:image/png;base64,"), s[:40]
        out.append(base64.b64decode(s.split(",", 1)[1]))
    return out


_VOID = {"meta", "img", "br", "hr", "link", "input"}


def well_formed(page):
    """Every element closed in order (what a browser needs to lay the page out as meant)."""
    from html.parser import HTMLParser

    stack = []

    class P(HTMLParser):
        def handle_starttag(self, tag, attrs):
            if tag not in _VOID:
                stack.append(tag)

        def handle_endtag(self, tag):
            assert stack and stack[-1] == tag, f"</{tag}> closes <{stack[-1] if stack else None}>"
            stack.pop()

    P().feed(page)
    assert stack == [], stack


def no_external_resources(page):
    # nothing fetched or linked from elsewhere: no scheme, no absolute path, no protocol-relative URL
    assert "http" not in page and "//" not in re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", page)
    for attr in re.findall(r'(?:src|href)="([^"]+)"', page):
        assert attr.startswith("data:") or not (attr.startswith("/") or ":" in attr), attr


def report_summary():
    summary = {
        "methods": two_methods(),
        "timing_seconds": {"mesh": 2.0, "candidates": 0.5},
        "datasets": {d: {"status": "complete", "n_vertices": 100} for d in "ABCD"},
        "n_datasets": 4,
        "n_failed": 0,
        "wall_seconds": 3.2,
        "scheduler": "threads",
    }
    # as read back from summary.json (NaN -> null, arrays -> lists)
    return json.loads(json.dumps(jsonable(summary)))


def test_write_report_embeds_every_figure(tmp_path):
    verts, faces = sphere_mesh()
    extra = render_candidate(
        verts, faces, np.full(len(verts), -0.1), (0.0, 0.0, 6.0), tmp_path / "extra" / "cap.png", radius_mm=5
    )
    summary = report_summary()
    out = write_report(tmp_path, summary, {"a sphere cap": extra})
    assert out == tmp_path / "report.html"
    page = out.read_text()
    pngs = embedded_pngs(page)
    assert len(pngs) == 3  # Fig. 8, FROC, the extra figure
    assert all(p[:8] == PNG_MAGIC for p in pngs)
    assert extra.read_bytes() in pngs and (tmp_path / "fig8_fp_vs_n.png").read_bytes() in pngs
    assert 'alt="a sphere cap"' in page
    assert "47/53" in page and "33.50" in page and "two-stage" in page
    # two-stage vs kernel at 3/4: 0.25 vs 1.25 FP/dataset, both at N = 11 -> 80 % fewer
    assert "<td>P1/p1</td><td>12 (prone 12, supine 10)</td><td>12 (prone 0, supine 12)</td>" in page
    assert "Matched sensitivity: 75.0 %" in page
    assert "0.25 (N = 11) vs 1.25 (N = 11) FP/dataset, reduction 80.0 %" in page
    assert (tmp_path / "sensitivity_by_size.csv").is_file() and (tmp_path / "timing.csv").is_file()
    no_external_resources(page)
    well_formed(page)
    with pytest.raises(ValueError, match="does not exist"):
        write_report(tmp_path, summary, [tmp_path / "missing.png"])


def test_pages_link_both_ways_and_survive_a_move(tmp_path):
    out = write_report(tmp_path / "run", report_summary(), snapshots=0)
    page = out.read_text()
    links = [h for h in hrefs(page) if h.startswith("datasets/")]
    assert sorted(links) == [f"datasets/{d}.html" for d in "ABCD"]
    for h in links:
        sub = (out.parent / h).read_text()
        back = hrefs(sub)
        assert back[0] == "../report.html" and (out.parent / h).parent.joinpath(back[0]).resolve() == out
        no_external_resources(sub)
        well_formed(sub)
    # moved elsewhere (as when zipped and mailed), every link and image still resolves
    moved = tmp_path / "elsewhere" / "copy"
    shutil.copytree(out.parent, moved)
    shutil.rmtree(out.parent)
    for html in [moved / "report.html", *(moved / "datasets").glob("*.html")]:
        text = html.read_text()
        embedded_pngs(text)
        for h in hrefs(text):
            assert (html.parent / h).is_file(), (html, h)


def test_write_report_without_metrics_shows_the_failure(tmp_path):
    out = write_report(
        tmp_path, {"datasets": {"A": {"status": "failed", "stage": "mesh", "error": "ValueError: <bad>"}}}
    )
    page = out.read_text()
    assert "No cohort metrics" in page and "&lt;bad&gt;" in page and img_sources(page) == []
    sub = (tmp_path / "datasets" / "A.html").read_text()
    assert "Failed</strong> at stage <code>mesh</code>: ValueError: &lt;bad&gt;" in sub
    assert "<h2>Candidates</h2>" not in sub


def test_dataset_page_shows_lumen_summary_warnings_and_candidates(tmp_path):
    ddir = tmp_path / "A"
    ddir.mkdir()
    record = {
        "status": "complete",
        "n_vertices": 500,
        "timing": {"mesh": 1.5},
        "lumen": {
            "summary": [
                {"piece": 1, "kept": True, "reason": "colon"},
                {"piece": 2, "kept": False, "reason": "lung <air>"},
            ]
        },
        "warnings": ["slice spacing varies by 0.2 mm"],
    }
    rs.write_json(ddir / rs.COMPLETE, record)
    cols = ["method", "z", "y", "x", "n_vertices", "mean_H", "mean_SI", "polyp_id", "fp_source"]
    rows = [
        {
            "method": "kernel",
            "z": 1.0,
            "y": 2.0,
            "x": 3.0,
            "n_vertices": 30,
            "mean_H": -0.2,
            "mean_SI": 0.1,
            "polyp_id": "p1",
            "fp_source": "",
        },
        {
            "method": "kernel",
            "z": 9.0,
            "y": 9.0,
            "x": 9.0,
            "n_vertices": 10,
            "mean_H": -0.15,
            "mean_SI": 0.4,
            "polyp_id": "",
            "fp_source": "stool",
        },
        {
            "method": "kernel",
            "z": 5.0,
            "y": 5.0,
            "x": 5.0,
            "n_vertices": 3,
            "mean_H": -0.3,
            "mean_SI": 0.2,
            "polyp_id": "",
            "fp_source": "wall",
        },
    ]
    rs.write_csv(ddir / rs.CANDIDATES, cols, rows)
    summary = {"datasets": {"A": {"status": "complete", "n_vertices": 500, "timing": {"mesh": 1.5}}}}
    write_report(tmp_path, summary)
    sub = (tmp_path / "datasets" / "A.html").read_text()
    assert "<td>lung &lt;air&gt;</td>" in sub and "<th>reason</th>" in sub
    assert "<li>slice spacing varies by 0.2 mm</li>" in sub
    assert "<td>polyp p1</td>" in sub and "<td>FP: stool</td>" in sub
    assert "FP: wall" not in sub and "1 smaller clusters not" in sub  # below N = 9
    assert "<td>1.0, 2.0, 3.0</td>" in sub and "<td>-2.00</td>" in sub  # mm; cm^-1
    # no metrics: the smallest N of the sweep decides what is detected
    assert sub.count("yes (N ≥ 9)") == 2
    assert "not readable" in sub  # no store known: no CT planes, and the page says so
    well_formed(sub)


def test_dataset_page_gallery_of_ct_planes(tmp_path):
    from ctc_cad.storage.volume import write_volume

    # a 4 mm air bubble in tissue at a known place: the thumbnail's centre pixel is dark
    z, y, x = np.meshgrid(np.arange(30), np.arange(40), np.arange(40), indexing="ij")
    spacing, origin = (1.5, 0.75, 0.75), (10.0, -5.0, 0.0)
    pos = np.stack([z * 1.5 + 10.0, y * 0.75 - 5.0, x * 0.75], -1)
    centre = np.array([30.0, 10.0, 15.0])
    hu = np.where(np.linalg.norm(pos - centre, axis=-1) < 4.0, -1000, 40).astype(np.int16)
    store = write_volume(tmp_path / "A.zarr", hu, spacing=spacing, origin=origin, attrs={"dataset_id": "A"})
    ddir = tmp_path / "out" / "A"
    ddir.mkdir(parents=True)
    rs.write_json(ddir / rs.COMPLETE, {"status": "complete"})
    cols = ["method", "z", "y", "x", "n_vertices", "mean_H", "mean_SI", "polyp_id", "fp_source"]
    row = {
        "method": "kernel",
        "z": centre[0],
        "y": centre[1],
        "x": centre[2],
        "n_vertices": 40,
        "mean_H": -0.25,
        "mean_SI": 0.0,
        "polyp_id": "",
        "fp_source": "",
    }
    # the patient frame (here a made-up one: LPS = (x, -y, z)), size and classifier score
    cols += ["equivalent_diameter_mm", "lps_x", "lps_y", "lps_z", "score"]
    row.update(equivalent_diameter_mm=4.46, lps_x=centre[2], lps_y=-centre[1], lps_z=centre[0], score=0.8123)
    rs.write_csv(ddir / rs.CANDIDATES, cols, [row])
    # the run passes the store's path (summary.json has only its name): that one is read
    summary = {"datasets": {"A": {"status": "complete", "store": "A.zarr"}}}
    write_report(tmp_path / "out", summary, stores={"A": store})
    sub = (tmp_path / "out" / "datasets" / "A.html").read_text()
    assert "<th>LPS x, y, z (mm)</th>" in sub and "<td>15.0, -10.0, 30.0</td>" in sub
    assert "<td>4.5</td>" in sub and "<td>0.812</td>" in sub and "<th>score</th>" in sub
    assert 'alt="#1 kernel: FP, 40 vertices, 4.5 mm, LPS (15.0, -10.0, 30.0) mm"' in sub
    (png,) = embedded_pngs(sub)  # no mesh in the results folder: CT planes only
    from matplotlib.image import imread

    img = imread(io.BytesIO(png))
    # three tiles at 60/160 mm pixels: the axial one is the whole 30 mm x 30 mm slice (box
    # clipped to the volume), 80 x 80 px, and the coronal/sagittal ones are 45 mm tall
    p = 60.0 / 160
    t = int(round(40 * 0.75 / p))
    assert img.shape[0] == int(round(30 * 1.5 / p)) and img.shape[1] == 3 * t + 2 * 3
    ax = img[:t, :t, :3]
    # the voxel nearest the centroid (y index 20, x index 20) covers pixels [40, 42)
    r, c = 20 * 0.75 / p + 0.5, 20 * 0.75 / p + 0.5
    assert ax[int(r), int(c)].max() < 0.1  # air, window -200/1500: black
    assert ax[2, 2].min() > 0.5  # tissue at 40 HU: light grey
    red = (ax[..., 0] > 0.9) & (ax[..., 1] < 0.3)
    rr, cc = np.nonzero(red)
    assert red.any() and abs(np.hypot(rr - r, cc - c).mean() - 6.0 / p) < 0.5


def test_gallery_follows_the_classifier_when_it_decided(tmp_path):
    """With a ``detected`` column (a model scored the rows), only its marks get CT planes:
    a large cluster it rejected does not, whatever the paper's N says."""
    from ctc_cad.storage.volume import write_volume

    hu = np.full((30, 40, 40), 40, np.int16)
    store = write_volume(tmp_path / "A.zarr", hu, spacing=(1.5, 0.75, 0.75), origin=(10.0, -5.0, 0.0))
    ddir = tmp_path / "out" / "A"
    ddir.mkdir(parents=True)
    rs.write_json(ddir / rs.COMPLETE, {"status": "complete"})
    cols = [
        "method",
        "z",
        "y",
        "x",
        "n_vertices",
        "mean_H",
        "mean_SI",
        "polyp_id",
        "fp_source",
        "score",
        "detected",
    ]
    base = dict(method="kernel", z=30.0, y=10.0, x=15.0, mean_H=-0.25, mean_SI=0.9, polyp_id="", fp_source="")
    rows = [
        {**base, "n_vertices": 80, "score": 0.01, "detected": 0},  # large, rejected by the model
        {**base, "n_vertices": 20, "score": 0.9, "detected": 1, "polyp_id": "p1"},
        {**base, "method": "two-stage", "n_vertices": 50, "score": "", "detected": ""},  # not scored
    ]
    rs.write_csv(ddir / rs.CANDIDATES, cols, rows)
    write_report(tmp_path / "out", {"datasets": {"A": {"status": "complete"}}}, stores={"A": store})
    sub = (tmp_path / "out" / "datasets" / "A.html").read_text()
    assert len(embedded_pngs(sub)) == 1 and 'alt="#2 kernel: polyp p1, 20 vertices' in sub
    assert sub.count("yes (classifier)") == 1 and "yes (N ≥ 9)" in sub  # the two-stage row's N rule
    assert "detected candidates shown" not in sub
    well_formed(sub)


@pytest.mark.filterwarnings("ignore:The data type", "ignore:Consolidated metadata")
def test_snapshots_from_results_folder(tmp_path):
    import xarray as xr

    from ctc_cad.storage import results as rs

    verts, faces = sphere_mesh()
    normals = verts / np.linalg.norm(verts, axis=1, keepdims=True)
    ddir = tmp_path / "A"
    ddir.mkdir()
    np.savez(ddir / "mesh.npz", verts=verts, faces=faces, normals=normals)
    H = np.stack([np.full(len(verts), -1 / 6.0), np.full(len(verts), -0.2)])
    xr.Dataset(
        {"H": (("estimator", "vertex"), H)},
        coords={"estimator": ["kernel", "two-stage"], "vertex": np.arange(len(verts))},
    ).to_zarr(ddir / "curvature.zarr")
    cols = ["method", "z", "y", "x", "n_vertices", "mean_H", "mean_SI", "polyp_id", "fp_source"]
    rows = [
        {
            "method": "two-stage",
            "z": 0.0,
            "y": 0.0,
            "x": 6.0,
            "n_vertices": 40,
            "mean_H": -0.2,
            "mean_SI": 0.1,
            "polyp_id": "p1",
            "fp_source": "",
        },
        {
            "method": "two-stage",
            "z": 6.0,
            "y": 0.0,
            "x": 0.0,
            "n_vertices": 12,
            "mean_H": -0.2,
            "mean_SI": 0.3,
            "polyp_id": "",
            "fp_source": "fold",
        },
        {
            "method": "kernel",
            "z": 0.0,
            "y": 6.0,
            "x": 0.0,
            "n_vertices": 50,
            "mean_H": -0.17,
            "mean_SI": 0.0,
            "polyp_id": "p1",
            "fp_source": "",
        },
    ]
    rs.write_csv(ddir / rs.CANDIDATES, cols, rows)
    summary = {"methods": {"kernel": {}, "two-stage": {}}, "datasets": {"A": {"status": "complete"}}}
    figs = render_candidates_from_results(tmp_path, summary, max_images=2, method="two-stage")
    assert len(figs) == 2
    assert "polyp p1" in figs[0][0] and "two-stage" in figs[0][0] and "fold" in figs[1][0]
    # any method: the largest true positive is the kernel's 50-vertex one
    figs = render_candidates_from_results(tmp_path, summary, max_images=2)
    assert "kernel" in figs[0][0] and "50 vertices" in figs[0][0] and "fold" in figs[1][0]
    for _, p in figs:
        assert p.parent == tmp_path / "snapshots" and png_size(p)[0] > 200


def _text_inside_figure(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    box = fig.bbox
    texts = [t for ax in fig.axes for t in ax.texts] + [
        t for ax in fig.axes for t in (ax.title, ax.xaxis.label, ax.yaxis.label)
    ]
    for t in texts:
        e = t.get_window_extent(renderer)
        assert e.x0 >= box.x0 - 1 and e.x1 <= box.x1 + 1 and e.y0 >= box.y0 - 1 and e.y1 <= box.y1 + 1, (
            t.get_text()
        )
    return [t.get_text() for t in texts]


def test_fig8_scales_to_our_curves_and_keeps_labels_inside():
    from ctc_cad.workflows.figures import fig8_figure

    fig, rows = fig8_figure(two_methods())
    ax = fig.axes[0]
    top = ax.get_ylim()[1]
    ours = max(r["fp_per_dataset"] for r in rows)
    # the curves fill the axis instead of lying flat under the paper's 33.5
    assert ours <= top < 1.5 * ours
    texts = _text_inside_figure(fig)
    assert "paper kernel: 33.5 (off scale) ↑" in texts and "paper two-stage: 18.6 (off scale) ↑" in texts
    assert ax.get_xlim()[0] < 9 and ax.get_xlim()[1] > 16


def test_fig8_shows_the_paper_points_when_they_are_on_our_scale():
    from ctc_cad.workflows.figures import fig8_figure

    n = list(range(9, 17))
    m = {
        "n": n,
        "found": [40] * 8,
        "total": 53,
        "sensitivity": [40 / 53] * 8,
        "fp_per_dataset": [30.0 - k for k in range(8)],
        "fp_per_patient": [60.0 - 2 * k for k in range(8)],
        "by_size": {},
    }
    fig, _ = fig8_figure({"kernel": m})
    assert fig.axes[0].get_ylim()[1] > 33.5
    texts = _text_inside_figure(fig)
    assert "paper kernel: 33.5" in texts and "paper two-stage: 18.6" in texts  # stars, no arrows


def froc_summary_of_two_methods(n_boot=300):
    from ctc_cad.tasks.evaluation import froc_summary

    kernel, patch, gts = two_method_tables()
    summary = report_summary()
    summary["froc"] = {
        name: {"n_vertices": froc_summary(t, gts, n_boot=n_boot, seed=0)}
        for name, t in (("kernel", kernel), ("two-stage", patch))
    }
    return json.loads(json.dumps(jsonable(summary))), (kernel, patch, gts)


def test_cohort_page_froc_with_bands_and_size_class_intervals_from_summary(tmp_path):
    """The FROC figure with its bootstrap bands is on the page, and the size-class intervals
    shown are summary.json's, at exactly the cut N of the sensitivity table."""
    from ctc_cad.tasks.evaluation import froc_inputs, size_class_bootstrap
    from ctc_cad.workflows.figures import froc_ci_figure

    summary, (kernel, patch, gts) = froc_summary_of_two_methods()
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    page = write_report(tmp_path, summary, snapshots=0).read_text()
    assert 'alt="FROC: per-polyp sensitivity against false positives per dataset as the cluster-size' in page
    assert "per-patient bootstrap 95 % interval" in page
    assert len(embedded_pngs(page)) == 2  # Fig. 8 and the FROC
    assert "Sensitivity by size class with 95 % confidence intervals" in page
    back = json.loads((tmp_path / "summary.json").read_text())
    rows = rs.read_csv(tmp_path / "sensitivity_by_size_ci.csv")
    assert {r["method"] for r in rows} == {"kernel", "two-stage"}
    metrics = summary["methods"]
    for name, tables in (("kernel", kernel), ("two-stage", patch)):
        mine = [r for r in rows if r["method"] == name]
        n = int(mine[0]["n"])
        # independent of the curve's sampled thresholds: the same resamples at exactly N
        ref = size_class_bootstrap(froc_inputs(tables, gts), thresholds=[n], n_boot=300, seed=0)
        j = list(metrics[name]["n"]).index(n)
        curve = back["froc"][name]["n_vertices"]["curve"]
        for r in mine:
            cls = r["size"]
            if cls == "all":
                assert (
                    int(r["found"]) == metrics[name]["found"][j] and int(r["total"]) == metrics[name]["total"]
                )
                continue
            c = ref[cls]
            assert int(r["total"]) == c["total"] == metrics[name]["by_size"][cls]["total"]
            assert int(r["found"]) == int(c["found"][0]) == metrics[name]["by_size"][cls]["found"][j]
            if not c["total"]:
                assert r["sensitivity"] == r["ci_low"] == "" and "no polyps" in page
                continue
            lo, hi = c["sensitivity_ci"][0]
            assert float(r["ci_low"]) == pytest.approx(lo, abs=1e-12)
            assert float(r["ci_high"]) == pytest.approx(hi, abs=1e-12)
            # and those are summary.json's numbers, at one of its curve points
            k = [i for i, t in enumerate(curve["threshold"]) if t >= n][-1]
            assert curve["by_size"][cls]["sensitivity_ci"][k] == pytest.approx([lo, hi], abs=1e-12)
            cell = (
                f"{int(r['found'])}/{c['total']}: {100 * float(r['sensitivity']):.0f} % "
                f"({100 * lo:.0f}–{100 * hi:.0f})"
            )
            assert f"<td>{cell}</td>" in page, cell
    # sensitivity at a false-positive budget: summary.json's at_fp, cell for cell
    fp_rows = rs.read_csv(tmp_path / "sensitivity_at_fp.csv")
    assert len(fp_rows) == 2 * 2 * 7  # methods x (all, >= 6 mm) x levels
    for r in fp_rows:
        a = back["froc"][r["method"]]["n_vertices"]["at_fp"]["all" if r["polyps"] == "all" else "ge6mm"]
        k = a["fp_level"].index(float(r["fp_per_dataset"]))
        assert float(r["sensitivity"]) == pytest.approx(a["sensitivity"][k], abs=1e-12)
        assert [float(r["ci_low"]), float(r["ci_high"])] == pytest.approx(a["sensitivity_ci"][k], abs=1e-12)
    a = back["froc"]["kernel"]["n_vertices"]["at_fp"]["all"]
    k = a["fp_level"].index(3.0)
    lo, hi = a["sensitivity_ci"][k]
    assert f"<td>{100 * a['sensitivity'][k]:.0f} % ({100 * lo:.0f}–{100 * hi:.0f})</td>" in page
    assert "<th>≤ 3 FP</th>" in page
    # the figure: one step curve and one band per method, the curve's own numbers
    fig = froc_ci_figure(summary["froc"])
    ax = fig.axes[0]
    assert len(ax.collections) == 2
    for line, name in zip(ax.lines, ("kernel", "two-stage"), strict=True):
        c = summary["froc"][name]["n_vertices"]["curve"]
        np.testing.assert_allclose(line.get_xdata(), c["fp_per_dataset"])
        np.testing.assert_allclose(line.get_ydata(), 100 * np.array(c["sensitivity"]))
    no_external_resources(page)
    well_formed(page)


@pytest.mark.filterwarnings("ignore:The data type", "ignore:Consolidated metadata")
def test_gallery_shows_the_surface_patch_coloured_by_H(tmp_path):
    """With the dataset's mesh and curvature beside candidates.csv, each detected candidate also
    gets its surface patch: a sphere of H < 0 everywhere (red), framed in black."""
    import xarray as xr
    from matplotlib.image import imread

    from ctc_cad.storage.volume import write_volume

    verts, faces = sphere_mesh(radius=6.0)
    normals = verts / np.linalg.norm(verts, axis=1, keepdims=True)
    centre = np.array([0.0, 0.0, 6.0])  # on the sphere, +x side
    hu = np.full((21, 21, 21), -1000, np.int16)
    store = write_volume(tmp_path / "A.zarr", hu, spacing=(1.0, 1.0, 1.0), origin=(-10.0, -10.0, -10.0))
    ddir = tmp_path / "out" / "A"
    ddir.mkdir(parents=True)
    rs.write_json(ddir / rs.COMPLETE, {"status": "complete"})
    np.savez(ddir / "mesh.npz", verts=verts, faces=faces, normals=normals)
    xr.Dataset(
        {"H": (("estimator", "vertex"), np.full((1, len(verts)), -1 / 6.0))},
        coords={"estimator": ["kernel"], "vertex": np.arange(len(verts))},
    ).to_zarr(ddir / "curvature.zarr")
    cols = ["method", "z", "y", "x", "n_vertices", "mean_H", "mean_SI", "polyp_id", "fp_source"]
    row = dict(zip(cols, ["kernel", *centre, 40, -1 / 6.0, 1.0, "p1", ""], strict=True))
    rs.write_csv(ddir / rs.CANDIDATES, cols, [row])
    write_report(tmp_path / "out", {"datasets": {"A": {"status": "complete"}}}, stores={"A": store})
    sub = (tmp_path / "out" / "datasets" / "A.html").read_text()
    ct, patch = embedded_pngs(sub)
    assert 'alt="#1 kernel: polyp p1, 40 vertices: surface patch coloured by H"' in sub
    img = imread(io.BytesIO(patch))[..., :3]
    assert img.shape == (160, 160, 3)
    assert img[80, 80, 0] > 0.5 and img[80, 80, 0] > 1.5 * img[80, 80, 2]  # red: H < 0
    assert img[2, 2].max() < 0.05  # outside the patch: black
    well_formed(sub)
