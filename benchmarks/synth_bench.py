"""Time, store size and peak memory of synthetic CTC dataset generation.

    python benchmarks/synth_bench.py test  [--patients 4] [--out DIR]
    python benchmarks/synth_bench.py paper [--patient 1] [--position supine] [--out DIR]
    python benchmarks/synth_bench.py figures [--paper-store DIR/P001_supine.zarr]

``figures`` writes docs/figures/phantom_*.png (slices at W1500/L-300 and a 3-D view).

Prints one JSON line per dataset (render seconds, write seconds, shape, store MiB) and the
process's peak resident memory. Run each scale in its own process so the peak is its own.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ctc_cad.tasks import phantom
from ctc_cad.workflows.synth import synth_dataset


def _mib(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def bench_test(out: Path, patients: int, seed: int) -> list[dict]:
    rows = []
    for entry in phantom.cohort_plan(patients, seed=seed):
        for pos in ("supine", "prone"):
            t0 = time.perf_counter()
            spec = phantom.dataset_spec(phantom.patient_spec(entry, scale="test"), pos)
            t1 = time.perf_counter()
            c1 = time.process_time()
            phantom.render(spec)
            t2 = time.perf_counter()
            cpu = time.process_time() - c1  # robust to other jobs on a shared machine
            path = synth_dataset(out, entry, pos, scale="test", overwrite=True)
            t3 = time.perf_counter()
            rows.append(
                {
                    "dataset": spec["dataset_id"],
                    "shape": spec["shape"],
                    "spec_s": round(t1 - t0, 3),
                    "render_s": round(t2 - t1, 3),
                    "render_cpu_s": round(cpu, 3),
                    "render_and_write_s": round(t3 - t2, 3),
                    "store_mib": round(_mib(path), 2),
                }
            )
    return rows


def bench_paper(out: Path, patient: int, position: str, seed: int) -> list[dict]:
    entry = phantom.cohort_plan(29, seed=seed)[patient - 1]
    t0 = time.perf_counter()
    spec = phantom.dataset_spec(phantom.patient_spec(entry, scale="paper"), position)
    t1 = time.perf_counter()
    c1 = time.process_time()
    path = synth_dataset(out, entry, position, scale="paper", overwrite=True)
    t2 = time.perf_counter()
    cpu = time.process_time() - c1
    return [
        {
            "dataset": spec["dataset_id"],
            "shape": spec["shape"],
            "spacing": spec["spacing"],
            "voxels_M": round(float(np.prod(spec["shape"])) / 1e6, 1),
            "spec_s": round(t1 - t0, 3),
            "render_and_write_s": round(t2 - t1, 2),
            "render_and_write_cpu_s": round(cpu, 2),
            "store_mib": round(_mib(path), 1),
            "colon_length_mm": round(spec["patient"]["length_mm"]),
        }
    ]


WINDOW = {"vmin": -300 - 750, "vmax": -300 + 750}  # W1500 / L-300


def _slice_pair(ax_row, hu, lab, spacing, c, title, np_):
    """Axial and coronal slice through voxel c with the label outline of polyps (red), folds (yellow)."""
    dz, dy, dx = spacing
    a, b = ax_row
    a.imshow(hu[c[0]], cmap="gray", **WINDOW, aspect=dy / dx)
    b.imshow(hu[:, c[1]], cmap="gray", **WINDOW, aspect=dz / dx, origin="lower")
    for axis, img in ((a, lab[c[0]]), (b, lab[:, c[1]])):
        axis.contour(img == phantom.LABELS["polyp"], levels=[0.5], colors="r", linewidths=0.7)
        axis.contour(img == phantom.LABELS["fold"], levels=[0.5], colors="y", linewidths=0.5)
        axis.set_xticks([])
        axis.set_yticks([])
    a.set_title(f"{title}: axial z={c[0]}", fontsize=8)
    b.set_title(f"{title}: coronal y={c[1]}", fontsize=8)


def make_figures(out_dir: Path, paper_store: str | None, seed: int = 0) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from scipy import ndimage
    from skimage.measure import marching_cubes

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    plan = phantom.cohort_plan(29, seed=seed)
    entry = next(e for e in plan if len(e["polyps"]) >= 2)
    pat = phantom.patient_spec(entry, scale="test")
    fig, axs = plt.subplots(2, 2, figsize=(8, 8))
    keep = {}
    for row, pos in enumerate(("supine", "prone")):
        spec = phantom.dataset_spec(pat, pos)
        hu, lab = phantom.render(spec)
        gt = phantom.ground_truth(spec)
        p = gt["polyps"][0]
        c = np.rint((np.array(p["centre_mm"]) - spec["origin"]) / spec["spacing"]).astype(int)
        _slice_pair(
            axs[row],
            hu,
            lab,
            spec["spacing"],
            c,
            f"{spec['dataset_id']} {p['polyp_id']} {p['shape']} {p['diameter_mm']:.0f} mm",
            np,
        )
        keep[pos] = (spec, lab)
    fig.suptitle("test scale, W1500/L-300; red: polyp label, yellow: fold label", fontsize=9)
    fig.tight_layout()
    path = out_dir / "phantom_test_slices.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    if paper_store:
        from ctc_cad.storage.volume import open_labels, open_volume, read_attrs

        attrs = read_attrs(paper_store)
        vol = open_volume(paper_store)
        labels = open_labels(paper_store)
        spacing, origin = attrs["spacing"], attrs["origin"]
        polyps = sorted(attrs["ground_truth"]["polyps"], key=lambda q: -q["diameter_mm"])
        fig, axs = plt.subplots(len(polyps[:2]), 2, figsize=(10, 5.2 * len(polyps[:2])), squeeze=False)
        for row, p in enumerate(polyps[:2]):
            c = np.rint((np.array(p["centre_mm"]) - origin) / np.array(spacing)).astype(int)
            hu = np.asarray(vol.values)
            lab = np.asarray(labels.values)
            _slice_pair(
                axs[row],
                hu,
                lab,
                spacing,
                c,
                f"{attrs['dataset_id']} {p['polyp_id']} {p['shape']} {p['diameter_mm']:.0f} mm",
                np,
            )
        fig.suptitle(f"paper scale {attrs['shape']} voxels, spacing {spacing} mm, W1500/L-300", fontsize=9)
        fig.tight_layout()
        path = out_dir / "phantom_paper_slices.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    # 3-D: the colon's inner surface at -500 HU (noise-free), decimated by marching-cubes steps
    spec, lab = keep["supine"]
    clean, _ = phantom.render(spec, noise=False)
    colon = np.isin(lab, (phantom.LABELS["lumen"], phantom.LABELS["fluid"], phantom.LABELS["tagged_fluid"]))
    mask = ndimage.binary_dilation(colon, iterations=3)
    verts, faces, _, _ = marching_cubes(
        clean.astype(np.float32), -500.0, spacing=tuple(spec["spacing"]), mask=mask, step_size=1
    )
    # cut away the anterior half (small y) to look into the tube at folds and polyps
    cut = np.median(verts[:, 1])
    faces = faces[verts[faces][:, :, 1].mean(axis=1) > cut]
    fig = plt.figure(figsize=(7, 7))
    ax = fig.add_subplot(projection="3d")
    ax.view_init(elev=8, azim=-95)  # from the front, into the posterior half
    tri = verts[faces][:, :, ::-1]  # (x, y, z) for matplotlib
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
    light = np.abs(nrm @ np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5]))
    colours = np.clip(0.25 + 0.75 * light, 0, 1)[:, None] * np.array([0.9, 0.62, 0.52])
    mesh = Poly3DCollection(tri, linewidths=0.0)
    mesh.set_facecolor(colours)
    ax.add_collection3d(mesh)
    for i, (lo, hi) in enumerate(zip(verts.min(0)[::-1], verts.max(0)[::-1], strict=True)):
        getattr(ax, "set_" + "xyz"[i] + "lim")(lo, hi)
    gt = phantom.ground_truth(spec)
    for p in gt["polyps"]:
        z, y, x = np.array(p["apex_mm"]) - spec["origin"]
        ax.text(x, y, z, p["polyp_id"][-2:], color="b", fontsize=8)
    ax.set_xlabel("x mm")
    ax.set_ylabel("y mm")
    ax.set_zlabel("z mm")
    ax.set_title(
        f"{spec['dataset_id']}: lumen surface at -500 HU, anterior half cut away ({len(faces)} faces)",
        fontsize=9,
    )
    path = out_dir / "phantom_3d.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scale", choices=("test", "paper", "figures"))
    ap.add_argument("--paper-store", default=None)
    ap.add_argument("--patients", type=int, default=4)
    ap.add_argument("--patient", type=int, default=1)
    ap.add_argument("--position", default="supine", choices=("supine", "prone"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.scale == "figures":
        for p in make_figures(
            Path(__file__).resolve().parents[1] / "docs" / "figures", args.paper_store, seed=args.seed
        ):
            print(p)
        return 0
    tmp = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="synth_bench_"))
    try:
        if args.scale == "test":
            rows = bench_test(tmp, args.patients, args.seed)
        else:
            rows = bench_paper(tmp, args.patient, args.position, args.seed)
        for r in rows:
            print(json.dumps(r))
        summary = {"scale": args.scale, "datasets": len(rows), "peak_rss_mib": round(_peak_mib(), 1)}
        if args.scale == "test":
            for k in ("render_s", "render_cpu_s", "render_and_write_s", "store_mib"):
                v = np.array([r[k] for r in rows])
                summary[k + "_median"] = round(float(np.median(v)), 3)
                summary[k + "_max"] = round(float(v.max()), 3)
        summary["load_average"] = [round(x, 2) for x in __import__("os").getloadavg()]
        summary["machine"] = {
            "nproc": subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip(),
            "python": sys.version.split()[0],
            "numpy": np.__version__,
        }
        print(json.dumps(summary))
    finally:
        if not args.out:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
