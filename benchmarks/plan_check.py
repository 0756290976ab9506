"""The cohort planning's check and fingerprint of every store in a folder, in one read of each
store's files (this code) or as two calls (``--two-reads``: ``verify_store`` and then
``results.store_fingerprint``, as planning did before; the only form older commits have).

    python benchmarks/plan_check.py DATA_FOLDER [--two-reads]

Whole processes are timed from outside (BENCHMARKS.md, "Planning and the split"):
``python benchmarks/pairs.py --vs 'OLD_VENV/bin/python benchmarks/plan_check.py DATA --two-reads' --
python benchmarks/plan_check.py DATA``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ctc_cad.storage import results as rs
from ctc_cad.storage import volume


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("--two-reads", action="store_true")
    args = ap.parse_args(argv)
    stores = sorted(Path(args.data).glob("*.zarr"))
    t, c = time.perf_counter(), time.process_time()
    for s in stores:
        if args.two_reads:
            volume.verify_store(s)
            rs.store_fingerprint(s)
        else:
            volume.verify_store(s, fingerprint=True)
    print(f"{len(stores)} stores: wall {time.perf_counter() - t:.2f} s, CPU {time.process_time() - c:.2f} s")


if __name__ == "__main__":
    main()
