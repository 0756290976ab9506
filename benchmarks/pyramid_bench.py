"""Cost of the OME-Zarr multiscale pyramid when a store is written (BENCHMARKS.md).

A paper-sized int16 volume (437 x 512 x 512, 1.0 x 0.7 x 0.7 mm: one extra level, 437 x 256 x
256) written by ``storage.volume.write_volume`` with and without the pyramid, twice each.

    python benchmarks/pyramid_bench.py
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from ctc_cad.storage import volume as vol


def main() -> None:
    rng = np.random.default_rng(0)
    _, y, x = np.ogrid[:437, :512, :512]
    body = np.where((y - 256) ** 2 + (x - 256) ** 2 < 200**2, 40, -1000)
    hu = (body + rng.integers(-20, 20, size=(437, 512, 512))).astype(np.int16)
    root = Path(tempfile.mkdtemp(prefix="ctc-pyramid-"))
    try:
        for target in (10**9, vol._PYRAMID_TARGET) * 2:
            saved, vol._PYRAMID_TARGET = vol._PYRAMID_TARGET, target
            path = root / "v.zarr"
            shutil.rmtree(path, ignore_errors=True)
            t, c = time.perf_counter(), time.process_time()
            vol.write_volume(path, hu, spacing=(1.0, 0.7, 0.7))
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            vol._PYRAMID_TARGET = saved
            mib = sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20
            name = "level 0 only" if target == 10**9 else "with pyramid"
            print(f"{name}: wall {wall:.1f} s, CPU {cpu:.1f} s, {mib:.0f} MiB")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
