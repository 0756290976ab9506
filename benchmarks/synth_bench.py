"""Time, store size and peak memory of synthetic CTC dataset generation.

    python benchmarks/synth_bench.py test  [--patients 4] [--out DIR]
    python benchmarks/synth_bench.py paper [--patient 1] [--position supine] [--out DIR]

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
            phantom.render(spec)
            t2 = time.perf_counter()
            path = synth_dataset(out, entry, pos, scale="test", overwrite=True)
            t3 = time.perf_counter()
            rows.append({"dataset": spec["dataset_id"], "shape": spec["shape"], "spec_s": round(t1 - t0, 3),
                         "render_s": round(t2 - t1, 3), "render_and_write_s": round(t3 - t2, 3),
                         "store_mib": round(_mib(path), 2)})
    return rows


def bench_paper(out: Path, patient: int, position: str, seed: int) -> list[dict]:
    entry = phantom.cohort_plan(29, seed=seed)[patient - 1]
    t0 = time.perf_counter()
    spec = phantom.dataset_spec(phantom.patient_spec(entry, scale="paper"), position)
    t1 = time.perf_counter()
    path = synth_dataset(out, entry, position, scale="paper", overwrite=True)
    t2 = time.perf_counter()
    return [{"dataset": spec["dataset_id"], "shape": spec["shape"], "spacing": spec["spacing"],
             "voxels_M": round(float(np.prod(spec["shape"])) / 1e6, 1), "spec_s": round(t1 - t0, 3),
             "render_and_write_s": round(t2 - t1, 2), "store_mib": round(_mib(path), 1),
             "colon_length_mm": round(spec["patient"]["length_mm"])}]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scale", choices=("test", "paper"))
    ap.add_argument("--patients", type=int, default=4)
    ap.add_argument("--patient", type=int, default=1)
    ap.add_argument("--position", default="supine", choices=("supine", "prone"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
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
            for k in ("render_s", "render_and_write_s", "store_mib"):
                v = np.array([r[k] for r in rows])
                summary[k + "_median"] = round(float(np.median(v)), 3)
                summary[k + "_max"] = round(float(v.max()), 3)
        summary["machine"] = {"nproc": subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip(),
                              "python": sys.version.split()[0], "numpy": np.__version__}
        print(json.dumps(summary))
    finally:
        if not args.out:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
