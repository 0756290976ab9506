"""Write a seeded synthetic CTC cohort: one volume store per patient and position.

``synth_cohort(out_dir)`` writes ``<out_dir>/P{i:03d}_{supine|prone}.zarr`` (dataset_id
``P{i:03d}_{position}``, patient_id ``P{i:03d}``) with HU, uint8 structure labels and the
ground truth in ``attrs["ground_truth"]``. Datasets are rendered slab by slab
(:func:`ctc_cad.tasks.phantom.render_slabs`) into a :class:`~ctc_cad.storage.volume.VolumeWriter`,
so a paper-scale dataset (512 x 512 x 300-450) never sits whole in memory. Datasets are
independent and may run on a few threads. ``stress=True`` writes the stress variant
(:func:`ctc_cad.tasks.phantom.dataset_spec`), recorded as ``attrs["variant"] = "stress"`` and in
the ground truth. ``progress(done, total, path, seconds)`` is called once per dataset written.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ctc_cad.storage.volume import VolumeWriter
from ctc_cad.tasks import phantom

__all__ = ["synth_cohort", "synth_dataset"]

_SLAB = {"test": 96, "paper": 16}

#: ``progress(done, total, path, seconds)``: after each dataset, in the order they finish
Progress = Callable[[int, int, Path, float], None]


def synth_dataset(
    out_dir, patient, position, *, scale="test", overwrite=False, slice_mm=None, stress=False
) -> Path:
    """Render and write one dataset of a patient of :func:`~ctc_cad.tasks.phantom.cohort_plan`.

    Parameters
    ----------
    out_dir : str or path-like
        Folder of the cohort.
    patient : dict
        An entry of ``cohort_plan(...)``.
    position : {"supine", "prone"}
    scale : {"test", "paper"}, keyword-only
    overwrite : bool, keyword-only
        Replace an existing store.
    slice_mm : float, optional, keyword-only
        Fixed slice spacing (mm) instead of the seeded one.
    stress : bool, keyword-only
        The stress variant: the stool's cues weakened, everything else the same.

    Returns
    -------
    path : pathlib.Path
        The committed store.
    """
    pat = phantom.patient_spec(patient, scale=scale, slice_mm=slice_mm)
    spec = phantom.dataset_spec(pat, position, stress=stress)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    path = Path(out_dir) / f"{spec['dataset_id']}.zarr"
    attrs = {
        "dataset_id": spec["dataset_id"],
        "patient_id": spec["patient_id"],
        "position": position,
        "source_format": "synthetic",
        "ground_truth": phantom.ground_truth(spec),
        "scale": scale,
    }
    if stress:  # absent for the default cohort, whose stores are unchanged
        attrs["variant"] = "stress"
    nz, ny, nx = spec["shape"]
    slab = _SLAB[scale]
    chunks = (min(nz, 32), min(ny, 256), min(nx, 256)) if scale == "paper" else None
    with VolumeWriter(
        path,
        spec["shape"],
        spacing=spec["spacing"],
        origin=spec["origin"],
        attrs=attrs,
        with_labels=True,
        label_names=phantom.LABELS,
        chunks=chunks,
        overwrite=overwrite,
    ) as w:
        for z0, hu, labels in phantom.render_slabs(spec, slab=slab):
            w.write(z0, hu, labels)
    return path


def synth_cohort(
    out_dir,
    *,
    patients=29,
    seed=0,
    scale="test",
    overwrite=False,
    threads=None,
    slice_mm=None,
    stress=False,
    progress: Progress | None = None,
) -> list[Path]:
    """Write a synthetic cohort of ``patients`` patients (two datasets each).

    Parameters
    ----------
    out_dir : str or path-like
        Folder to write into (created if absent).
    patients : int, keyword-only
        Number of patients; the default 29 carries the seed paper's 53 polyps.
    seed : int, keyword-only
        Cohort seed: the same seed gives the same cohort, dataset by dataset.
    scale : {"test", "paper"}, keyword-only
        "test": small volumes (~90 x 120 x 120) that render in well under a second;
        "paper": real abdomen scans (512 x 512 x 300-450 voxels).
    overwrite : bool, keyword-only
        Replace existing stores; otherwise an existing store raises FileExistsError.
    threads : int, optional, keyword-only
        Datasets rendered at once; default 2 at test scale, 1 at paper scale (memory).
    slice_mm : float, optional, keyword-only
        Every dataset at this slice spacing (mm), e.g. 1.0 or 1.25, instead of the seeded
        1.0-1.5 mm; the anatomy is that of the same seed.
    stress : bool, keyword-only
        The stress variant of the same cohort: no air pockets in stool, untagged stool at the
        polyps' attenuation, less tagging (docs/phantom.md, "Stress variant").
    progress : callable, optional, keyword-only
        Called as ``progress(done, total, path, seconds)`` after each dataset is written.

    Returns
    -------
    paths : list of pathlib.Path
        The stores, in patient then position order.
    """
    if scale not in ("test", "paper"):
        raise ValueError(f"scale must be 'test' or 'paper', got {scale!r}")
    plan = phantom.cohort_plan(patients, seed=seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not overwrite:
        for p in plan:
            for pos in ("supine", "prone"):
                path = out / f"{p['patient_id']}_{pos}.zarr"
                if path.exists():
                    raise FileExistsError(f"{path} exists (use overwrite)")
    jobs = [(p, pos) for p in plan for pos in ("supine", "prone")]
    lock = threading.Lock()
    done = 0

    def one(p, pos):
        nonlocal done
        t0 = time.perf_counter()
        path = synth_dataset(out, p, pos, scale=scale, overwrite=overwrite, slice_mm=slice_mm, stress=stress)
        if progress is not None:
            with lock:  # datasets finish out of order on threads: count them as they finish
                done += 1
                progress(done, len(jobs), path, time.perf_counter() - t0)
        return path

    n = threads or (2 if scale == "test" else 1)
    if n <= 1:
        return [one(p, pos) for p, pos in jobs]
    with ThreadPoolExecutor(max_workers=n) as ex:
        futures = [ex.submit(one, p, pos) for p, pos in jobs]
        return [f.result() for f in futures]
