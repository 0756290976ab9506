"""The run's warm-up task (``workflows.dataset._warm_up``, ``tasks.pipeline.warm_up``)."""

import json
import subprocess
import sys
import textwrap

from ctc_cad.tasks.methods import parse_methods
from ctc_cad.workflows.dataset import dataset_graph
from ctc_cad.workflows.synth import synth_cohort

METHODS = "kernel,adaptive-psf,two-stage"

# in a fresh process (nothing compiled loaded yet): the workflow on one dataset, synchronous,
# noting every compiled (numba) function that gains a signature while a curvature chunk, a
# merge or the coarse cells task runs
CHILD = textwrap.dedent(
    """
    import importlib, json, pkgutil, sys
    from dask.callbacks import Callback
    from numba.core.registry import CPUDispatcher
    import ctc_cad.tasks as T
    from ctc_cad.workflows.cohort import run_cohort

    mods = [importlib.import_module(f"ctc_cad.tasks.{m.name}") for m in pkgutil.iter_modules(T.__path__)]

    def signatures():
        return {
            f"{m.__name__}.{k}": len(v.signatures)
            for m in mods for k, v in vars(m).items() if isinstance(v, CPUDispatcher)
        }

    loaded, before = [], {}

    class Watch(Callback):
        def _pretask(self, key, dsk, state):
            before[key] = signatures()

        def _posttask(self, key, result, dsk, state, worker_id):
            name = key if isinstance(key, str) else str(key)
            if name.startswith(("curvature-", "merge-", "cells-")):
                after = signatures()
                loaded.extend(f"{name}: {k}" for k, n in after.items() if n > before[key].get(k, 0))

    with Watch():
        summary = run_cohort([sys.argv[1]], sys.argv[2], methods=sys.argv[3], scheduler="synchronous")
    print(json.dumps({"failed": summary["n_failed"], "loaded": loaded}))
    """
)


def test_the_chunks_find_their_compiled_functions_loaded(tmp_path):
    """After the warm-up task, no curvature chunk, merge or coarse cells task loads (or
    compiles) a compiled function: the warm-up's small surface calls each with the workflow's
    types."""
    store = sorted(synth_cohort(tmp_path / "data", patients=1, seed=11, scale="test"))[0]
    g = dataset_graph(store, tmp_path / "g", parse_methods(METHODS), finish=False)
    warm = [k for k in g["surf"].__dask_graph__() if str(k).startswith("warm-")]
    assert not warm  # the warm-up is not upstream of the mesh ...
    split = g["merged"]["kernel"].__dask_graph__()
    assert any(str(k).startswith("warm-") for k in split)  # ... but of the chunks
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(store), str(tmp_path / "out"), METHODS],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["failed"] == 0
    assert got["loaded"] == []
