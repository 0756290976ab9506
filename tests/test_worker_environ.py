"""Worker processes of the local cluster keep glibc's adaptive mmap threshold and run without
numpy's transparent-huge-page advice, as the command line's own process does; that process
runs its BLAS libraries on one thread each (the scheduler's threads are the parallelism)."""

import os
import subprocess
import sys

import dask
import pytest

from ctc_cad.workflows.schedulers import _close_local, _local_client, worker_environ


def test_worker_environ_drops_the_trim_threshold_and_keeps_the_rest(monkeypatch):
    monkeypatch.delenv("NUMPY_MADVISE_HUGEPAGE", raising=False)
    cfg = {"distributed.nanny.pre-spawn-environ": {"MALLOC_TRIM_THRESHOLD_": 65536, "OMP_NUM_THREADS": 1}}
    off = {"NUMPY_MADVISE_HUGEPAGE": "0"}
    with dask.config.set(cfg):
        assert worker_environ() == {"OMP_NUM_THREADS": 1, **off}
        with dask.config.set({"ctc_cad.worker-malloc-trim-threshold": 131072}):
            assert worker_environ() == {"OMP_NUM_THREADS": 1, "MALLOC_TRIM_THRESHOLD_": 131072, **off}
        # the user's own setting reaches the workers unchanged (they inherit it)
        monkeypatch.setenv("NUMPY_MADVISE_HUGEPAGE", "1")
        assert worker_environ() == {"OMP_NUM_THREADS": 1}


_STATE = """
import sys
from ctc_cad.workflows.schedulers import no_numpy_hugepages
off = no_numpy_hugepages()
try:
    from numpy._core.multiarray import _set_madvise_hugepage
except ImportError:  # numpy 1.26
    from numpy.core.multiarray import _set_madvise_hugepage
was = _set_madvise_hugepage(True)  # returns the state before
print(off, was)
"""


@pytest.mark.parametrize(
    ("setting", "want"),
    [(None, "True False"), ("1", "False True"), ("0", "True False"), ("00", "True False")],
)
def test_no_numpy_hugepages_turns_the_advice_off_unless_the_user_chose(setting, want):
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    if setting is not None:
        env["NUMPY_MADVISE_HUGEPAGE"] = setting
    out = subprocess.run([sys.executable, "-c", _STATE], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == want.split()


@pytest.mark.parametrize("switch", ["no_numpy_hugepages", "single_threaded_blas"])
def test_the_command_line_sets_its_process_up_first(monkeypatch, tmp_path, capsys, switch):
    """Both process switches run before any command, even one that then fails."""
    from ctc_cad.workflows import cli

    calls = []
    monkeypatch.setattr(cli, switch, lambda: calls.append(1) or True)
    assert cli.main(["run", str(tmp_path / "absent"), "--out", str(tmp_path / "out")]) == 2
    assert calls == [1]
    assert "ctc-cad: error:" in capsys.readouterr().err


_BLAS = """
import json
import numpy
from threadpoolctl import threadpool_info
def threads():
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
before = threads()  # numpy's BLAS only: scipy's is loaded by the call (or not at all)
from ctc_cad.workflows.schedulers import single_threaded_blas
applied = single_threaded_blas()
import scipy.linalg
print(json.dumps([before, applied, threads()]))
"""


@pytest.mark.parametrize(
    "setting", [None, ("OPENBLAS_NUM_THREADS", "2"), ("OMP_NUM_THREADS", "2"), ("OPENBLAS_NUM_THREADS", "")]
)
def test_single_threaded_blas_unless_the_user_chose(setting):
    import json

    from ctc_cad.workflows.schedulers import BLAS_THREAD_ENV

    names = {v for vs in BLAS_THREAD_ENV.values() for v in vs}
    env = {k: v for k, v in os.environ.items() if k not in names}
    if setting is not None:
        env[setting[0]] = setting[1]
    out = subprocess.run([sys.executable, "-c", _BLAS], env=env, capture_output=True, text=True, check=True)
    before, applied, after = json.loads(out.stdout)
    assert len(before) >= 1 and len(after) >= len(before)  # PyPI wheels: numpy's and scipy's own
    if setting is None or not setting[1]:  # unset, or set empty (no choice made): limited
        assert applied and after == [1] * len(after)  # scipy's library too, loaded by the call
        if len(os.sched_getaffinity(0)) > 1:
            assert max(before) > 1  # so the limit changed something here
    else:  # the user's variable stands: the libraries keep what they read from it
        assert not applied and after == [min(2, len(os.sched_getaffinity(0)))] * len(after)


@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_local_cluster_workers_start_without_the_trim_threshold(monkeypatch):
    monkeypatch.delenv("NUMPY_MADVISE_HUGEPAGE", raising=False)
    client, cluster = _local_client("processes", workers=1, dashboard_address=None, memory_limit=None)
    try:
        env = client.run(
            lambda: tuple(
                os.environ.get(k)
                for k in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "NUMPY_MADVISE_HUGEPAGE")
            )
        )
        assert list(env.values()) == [(None, "1", "0")]  # Dask's other settings still reach the worker
    finally:
        _close_local(client, cluster)
