"""Calibrate the two-stage threshold tau on a synthetic cohort that is not the evaluation data.

Stage 1 (bicubic, r1) and stage 2 (quadratic, r2) are fitted once at every vertex; the two-stage
result for any tau is then the same selection ``tasks.patch.two_stage_curvature`` makes, so a
whole tau sweep costs two fits per vertex. For each tau the polyp filter (paper §3.1) and the
evaluation (paper §3.2) give sensitivity and false positives per dataset over N = 9..16.

Rule: among the tau values, take those reaching the highest sensitivity at N = 9, and of these
the one with the fewest false positives per dataset at the largest N that keeps that
sensitivity (ties: the larger tau, i.e. fewer refits).

    python benchmarks/calibrate_tau.py --patients 8 --seed 1 --out docs/figures

writes tau_calibration.csv / .png and tau_fit_error_by_structure.csv, and prints the choice.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from ctc_cad.storage.volume import open_labels, open_volume, read_attrs
from ctc_cad.tasks import patch
from ctc_cad.tasks.candidates import find_candidates
from ctc_cad.tasks.evaluation import cohort_metrics, match_candidates
from ctc_cad.tasks.neighbourhood import mesh_adjacency, pseudo_geodesic_neighbourhood
from ctc_cad.tasks.pipeline import prepare_surface
from ctc_cad.workflows.synth import synth_cohort

TAUS = [0.004, 0.006, 0.008, 0.01, 0.0125, 0.015, 0.02, 0.025, 0.03, 0.04, 0.05, 0.07, 0.1, np.inf]
LABEL_NAMES = {3: "wall", 4: "fold", 5: "polyp", 6: "stool", 7: "fluid", 8: "tagged"}


def dataset_fits(store, r1=5.0, r2=3.0):
    vol = open_volume(store)
    spacing, origin = vol.attrs["spacing"], vol.attrs["origin"]
    surf = prepare_surface(vol.values, spacing=spacing, origin=origin)
    v, f, n = surf["verts"], surf["faces"], surf["normals"]
    indptr, indices = mesh_adjacency(f, len(v))
    s1 = patch.fit_patches(
        v, n, pseudo_geodesic_neighbourhood(v, indptr, indices, r1), model="spline", radius_mm=r1
    )
    s2 = patch.fit_patches(
        v, n, pseudo_geodesic_neighbourhood(v, indptr, indices, r2), model="quadratic", radius_mm=r2
    )
    labels = open_labels(store)
    struct = np.full(len(v), -1, dtype=np.int16)
    if labels is not None:
        # the structure a vertex belongs to: the label 1 mm behind it, inside the tissue
        idx = np.round((v - n * 1.0 - np.asarray(origin)) / np.asarray(spacing)).astype(int)
        idx = np.clip(idx, 0, np.asarray(labels.shape) - 1)
        lab = labels.values
        struct = lab[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.int16)
    return {"verts": v, "faces": f, "s1": s1, "s2": s2, "struct": struct}


def combine(s1, s2, tau):
    """The two-stage selection of tasks.patch.two_stage_curvature, for one tau."""
    bad = patch.FLAG_GRAPH | patch.FLAG_NAN
    redo = ~(s1["fit_error"] <= tau) | ((s1["flag"] & bad) != 0)
    fail2 = (s2["flag"] & bad) != 0
    out = {}
    for k in ("k1", "k2", "H"):
        out[k] = np.where(redo, np.where(fail2, np.nan, s2[k]), s1[k])
    return out, redo


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--data", type=Path, default=None, help="existing calibration cohort folder")
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    args = ap.parse_args(argv)
    data = args.data
    if data is None:
        data = Path(tempfile.mkdtemp(prefix="tau-cal-")) / "data"
        synth_cohort(data, patients=args.patients, seed=args.seed, scale="test")
    stores = sorted(p for p in Path(data).glob("*.zarr"))
    fits, truths = {}, {}
    for s in stores:
        a = read_attrs(s)
        fits[a["dataset_id"]] = dataset_fits(s)
        gt = a.get("ground_truth") or {}
        truths[a["dataset_id"]] = {
            "patient_id": a["patient_id"],
            "position": a["position"],
            "polyps": gt.get("polyps", []),
        }
        print(f"fitted {a['dataset_id']}: {len(fits[a['dataset_id']]['verts'])} vertices", file=sys.stderr)

    # fit error of stage 1 by structure: what tau separates
    eps_rows = []
    for code, name in LABEL_NAMES.items():
        e = np.concatenate([d["s1"]["fit_error"][d["struct"] == code] for d in fits.values()])
        e = e[np.isfinite(e)]
        if len(e):
            q = np.percentile(e, [50, 90, 95, 99])
            eps_rows.append(
                {"structure": name, "n": len(e), "p50": q[0], "p90": q[1], "p95": q[2], "p99": q[3]}
            )

    rows = []
    for tau in TAUS:
        tables, refit = {}, []
        for did, d in fits.items():
            c, redo = combine(d["s1"], d["s2"], tau)
            refit.append(redo.mean())
            cand = find_candidates(d["verts"], d["faces"], c["H"], c["k1"], c["k2"], min_vertices=1)
            zyx = np.stack([cand["z"], cand["y"], cand["x"]], axis=1) if len(cand["z"]) else np.zeros((0, 3))
            pid = match_candidates(zyx, truths[did]["polyps"]) if truths[did]["polyps"] else [""] * len(zyx)
            tables[did] = {"n_vertices": np.asarray(cand["n_vertices"]), "polyp_id": list(pid)}
        m = cohort_metrics(tables, truths)
        for n, per in zip(m["n"], range(len(m["n"])), strict=True):
            rows.append(
                {
                    "tau": tau,
                    "N": int(n),
                    "sensitivity": float(m["sensitivity"][per]),
                    "fp_per_dataset": float(m["fp_per_dataset"][per]),
                    "refit_fraction": float(np.mean(refit)),
                }
            )
    best_sens = max(r["sensitivity"] for r in rows if r["N"] == 9)
    choice = None
    for tau in TAUS:
        rs = [r for r in rows if r["tau"] == tau]
        if rs[0]["sensitivity"] < best_sens - 1e-12:
            continue
        keep = [r for r in rs if r["sensitivity"] >= best_sens - 1e-12]
        op = max(keep, key=lambda r: r["N"])
        if (
            choice is None
            or op["fp_per_dataset"] < choice["fp_per_dataset"] - 1e-12
            or (abs(op["fp_per_dataset"] - choice["fp_per_dataset"]) <= 1e-12 and tau > choice["tau"])
        ):
            choice = op
    args.out.mkdir(parents=True, exist_ok=True)
    _write_csv(args.out / "tau_calibration.csv", rows)
    _write_csv(args.out / "tau_fit_error_by_structure.csv", eps_rows)
    _plot(rows, choice, args.out / "tau_calibration.png")
    print(
        json.dumps(
            {
                "choice": choice,
                "best_sensitivity_at_N9": best_sens,
                "fit_error": eps_rows,
                "datasets": len(fits),
                "seed": args.seed,
            },
            indent=1,
            default=float,
        )
    )


def _write_csv(path, rows):
    import csv

    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _plot(rows, choice, path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.6))
    ax1, ax2 = fig.subplots(1, 2)
    taus = sorted({r["tau"] for r in rows})
    x = [t if np.isfinite(t) else 0.2 for t in taus]
    for n in (9, 12, 16):
        sel = {r["tau"]: r for r in rows if r["N"] == n}
        ax1.plot(x, [sel[t]["sensitivity"] * 100 for t in taus], "o-", label=f"N = {n}")
        ax2.plot(x, [sel[t]["fp_per_dataset"] for t in taus], "o-", label=f"N = {n}")
    for ax in (ax1, ax2):
        ax.set_xscale("log")
        ax.set_xlabel("tau (fit error / r); rightmost: no refit")
        if choice:
            ax.axvline(choice["tau"] if np.isfinite(choice["tau"]) else 0.2, color="k", ls=":")
        ax.legend(fontsize=8)
    ax1.set_ylabel("sensitivity (%)")
    ax2.set_ylabel("false positives per dataset")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
