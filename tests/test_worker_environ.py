"""Worker processes of the local cluster keep glibc's adaptive mmap threshold."""

import os

import dask
import pytest

from ctc_cad.workflows.schedulers import _close_local, _local_client, worker_environ


def test_worker_environ_drops_the_trim_threshold_and_keeps_the_rest():
    cfg = {"distributed.nanny.pre-spawn-environ": {"MALLOC_TRIM_THRESHOLD_": 65536, "OMP_NUM_THREADS": 1}}
    with dask.config.set(cfg):
        assert worker_environ() == {"OMP_NUM_THREADS": 1}
        with dask.config.set({"ctc_cad.worker-malloc-trim-threshold": 131072}):
            assert worker_environ() == {"OMP_NUM_THREADS": 1, "MALLOC_TRIM_THRESHOLD_": 131072}


@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_local_cluster_workers_start_without_the_trim_threshold():
    client, cluster = _local_client("processes", workers=1, dashboard_address=None, memory_limit=None)
    try:
        env = client.run(
            lambda: (os.environ.get("MALLOC_TRIM_THRESHOLD_"), os.environ.get("OMP_NUM_THREADS"))
        )
        assert list(env.values()) == [(None, "1")]  # Dask's other settings still reach the worker
    finally:
        _close_local(client, cluster)
