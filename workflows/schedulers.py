"""Scheduler choice: local threads / synchronous, a LocalCluster with the dashboard, or an
existing cluster at tcp://HOST:PORT. Library code builds graphs; this is where they run.

Nothing here waits forever (docs/robustness.md): reaching a tcp:// scheduler is bounded by
``connect_timeout`` (a scheduler that accepts and never answers, a stopped one, an unreachable
address), a cluster with no workers is reported after ``worker_timeout``, and while the graph runs
a lost scheduler or a cluster left without workers ends the run after the same bounds; each
raises :class:`SchedulerError` with one line.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import dask

log = logging.getLogger("ctc_cad")

DEFAULT_CONNECT_TIMEOUT = 5.0  # seconds to reach a tcp:// scheduler (dask.config ctc_cad.connect-timeout)
DEFAULT_WORKER_TIMEOUT = 10.0  # seconds a cluster may have no worker (ctc_cad.worker-timeout)


class SchedulerError(RuntimeError):
    """The cluster cannot run the graph: unreachable, silent, lost, or without workers."""


def check_scheduler(scheduler: str) -> str:
    """``scheduler`` if it names one we can use, else a one-line ValueError (checked before any work)."""
    if scheduler in ("threads", "synchronous", "processes") or (
        isinstance(scheduler, str) and scheduler.startswith(("tcp://", "tls://")) and len(scheduler) > 6
    ):
        return scheduler
    raise ValueError(
        f"unknown scheduler {scheduler!r}; use threads, synchronous, processes or tcp://HOST:PORT"
    )


def task_memory_budget(memory_limit: int | None, workers: int | None, scheduler: str) -> int | None:
    """Memory one task may use: the worker's limit shared among the tasks it runs at once (the
    threads of the ``threads`` scheduler's single process; one task a worker otherwise)."""
    if memory_limit is None:
        return None
    if scheduler == "threads":
        return int(memory_limit / (workers or _default_workers()))
    return int(memory_limit)


def parse_memory_limit(value, workers: int | None, scheduler: str) -> int | None:
    """Bytes a worker may use: ``value`` (int, or text such as ``"4GiB"``), else an equal share of
    80 % of the machine's memory among the local workers; None for a remote cluster (its workers
    set their own limits)."""
    from dask.utils import parse_bytes

    if value not in (None, "", "auto"):
        n = parse_bytes(value) if isinstance(value, str) else int(value)
        if n <= 0:
            raise ValueError(f"memory limit must be positive, got {value!r}")
        return int(n)
    if "://" in scheduler:
        return None
    total = _total_memory()
    if not total:
        return None
    n_proc = (workers or _default_workers()) if scheduler == "processes" else 1
    return int(0.8 * total / n_proc)


def _default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def compute_all(
    delayeds: list,
    *,
    scheduler: str = "threads",
    workers: int | None = None,
    performance_report=None,
    dashboard_address: str = "127.0.0.1:8787",
    progress: bool = True,
    memory_limit: int | None = None,
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
    worker_timeout: float = DEFAULT_WORKER_TIMEOUT,
) -> list:
    """Compute a list of delayed objects on the chosen scheduler, with a progress bar.

    Returns the results in order. A result that raised (a lost worker, say) comes back as the
    exception instance, so one dataset never takes the others down. ``memory_limit`` (bytes per
    worker) is enforced by the local cluster's nannies (``processes``); ``connect_timeout`` and
    ``worker_timeout`` (seconds) bound every wait on a cluster.

    Raises
    ------
    SchedulerError
        The cluster could not be reached, has no workers, or was lost during the run.
    """
    workers = workers or _default_workers()
    if scheduler in ("threads", "synchronous") and performance_report is None:
        # redirected to a log: a line every 10 s instead of a redraw every 0.1 s
        bar = _progress_bar(0.1 if sys.stderr.isatty() else 10.0) if progress else contextlib.nullcontext()
        cfg: dict = {"scheduler": scheduler}
        if scheduler == "threads":
            cfg["num_workers"] = workers
        with bar, dask.config.set(cfg):
            try:
                return list(dask.compute(*delayeds))
            except Exception:
                # our tasks never raise (they return Failure); fall back to one at a time so a
                # bug in one dataset is isolated
                out = []
                for d in delayeds:
                    try:
                        out.append(dask.compute(d)[0])
                    except Exception as exc:  # noqa: BLE001
                        out.append(exc)
                return out
    return _compute_distributed(
        delayeds,
        scheduler=scheduler,
        workers=workers,
        performance_report=performance_report,
        dashboard_address=dashboard_address,
        progress=progress,
        memory_limit=memory_limit,
        connect_timeout=float(connect_timeout),
        worker_timeout=float(worker_timeout),
    )


def _progress_bar(every: float):
    """dask's ProgressBar drawing every ``every`` seconds, but ending as soon as the graph ends
    (its timer thread sleeps ``dt`` between draws and is joined at the end: dt = 10 s made every
    run last up to 10 s longer)."""
    from dask.diagnostics import ProgressBar

    class _Bar(ProgressBar):
        def _timer_func(self):  # dask's loop, with a short sleep and a separate drawing period
            last = -float("inf")
            while self._running:
                elapsed = time.perf_counter() - self._start_time
                if elapsed > self._minimum and elapsed - last >= every:
                    self._update_bar(elapsed)
                    last = elapsed
                time.sleep(0.05)

    return _Bar(out=sys.stderr, dt=0.05)


async def _probe(address: str, timeout: float) -> None:
    from distributed.comm import connect

    comm = await connect(address, timeout=timeout)
    try:
        await comm.write({"op": "identity"})
        reply = await comm.read()
    finally:
        comm.abort()
    if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
        raise SchedulerError(f"{address} answered, but not as a Dask scheduler")


def probe_scheduler(address: str, *, timeout: float = DEFAULT_CONNECT_TIMEOUT) -> None:
    """Ask ``address`` for its identity; raise :class:`SchedulerError` unless a Dask scheduler
    answers within ``timeout`` seconds. ``distributed.Client`` alone can wait forever on a peer
    that accepts the connection and never speaks."""

    async def bounded():
        await asyncio.wait_for(_probe(address, timeout), timeout)

    t0 = time.monotonic()
    try:
        asyncio.run(bounded())
    except SchedulerError:
        raise
    except TimeoutError:
        raise SchedulerError(
            f"no answer from the scheduler at {address} within {timeout:g} s (ctc_cad.connect-timeout)"
        ) from None
    except Exception as exc:  # noqa: BLE001 - refused, unreachable, reset, a non-Dask peer
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SchedulerError(
            f"cannot reach the scheduler at {address} ({time.monotonic() - t0:.0f} s): {text[:160]}"
        ) from None


def _connect(address: str, *, connect_timeout: float, worker_timeout: float):
    from distributed import Client

    probe_scheduler(address, timeout=connect_timeout)
    with dask.config.set({"distributed.comm.timeouts.connect": f"{connect_timeout}s"}):
        try:
            client = Client(address, timeout=f"{connect_timeout}s")
        except Exception as exc:  # noqa: BLE001
            raise SchedulerError(
                f"cannot connect to the scheduler at {address}: {type(exc).__name__}"
            ) from None
    try:
        client.wait_for_workers(1, timeout=worker_timeout)
    except Exception:  # noqa: BLE001 - distributed raises TimeoutError (or OSError if lost)
        _close(client, connect_timeout)
        raise SchedulerError(
            f"the scheduler at {address} has no workers after {worker_timeout:g} s (ctc_cad.worker-timeout)"
        ) from None
    return client


def _close(client, timeout: float) -> None:
    with contextlib.suppress(Exception):
        client.close(timeout=timeout)


def _watch(client, futures, *, address: str, connect_timeout: float, worker_timeout: float, progress: bool):
    """Wait for the futures, ending the run if the scheduler is lost, stops answering, or has no
    workers for too long; a text line of progress every 10 s (1 s on a terminal)."""
    from distributed import wait

    # scheduler_info is a synchronous call to the scheduler: run it where its wait can be bounded
    pool = ThreadPoolExecutor(1, thread_name_prefix="ctc-cad-watch")
    lost_since = idle_since = None
    last_note, n_done_noted = time.monotonic(), -1
    try:
        while True:
            try:
                wait(futures, timeout=1.0)
                return
            except TimeoutError:
                pass
            now = time.monotonic()
            if client.status != "running":
                lost_since = lost_since or now
                if now - lost_since > connect_timeout:
                    raise SchedulerError(f"lost the scheduler at {address} during the run")
            else:
                lost_since = None
                try:
                    info = pool.submit(client.scheduler_info, n_workers=-1).result(timeout=connect_timeout)
                except Exception:  # noqa: BLE001 - a timeout or a lost connection
                    raise SchedulerError(
                        f"the scheduler at {address} stopped answering during the run"
                    ) from None
                idle_since = (idle_since or now) if not info.get("workers") else None
                if idle_since is not None and now - idle_since > worker_timeout:
                    raise SchedulerError(
                        f"the cluster at {address} has had no workers for {worker_timeout:g} s"
                    )
            n_done = sum(f.done() for f in futures)
            if (
                progress
                and n_done != n_done_noted
                and now - last_note > (1.0 if sys.stderr.isatty() else 10.0)
            ):
                print(f"ctc-cad: {n_done} of {len(futures)} datasets done", file=sys.stderr, flush=True)
                last_note, n_done_noted = now, n_done
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _compute_distributed(
    delayeds,
    *,
    scheduler,
    workers,
    performance_report,
    dashboard_address,
    progress,
    memory_limit,
    connect_timeout,
    worker_timeout,
):
    from distributed import performance_report as perf_report
    from distributed import wait

    remote = scheduler.startswith("tcp://") or scheduler.startswith("tls://")
    if not log.isEnabledFor(logging.INFO):
        # the scheduler's and nannies' INFO chatter hides the progress bar
        logging.getLogger("distributed").setLevel(logging.WARNING)
    if remote:
        client = _connect(scheduler, connect_timeout=connect_timeout, worker_timeout=worker_timeout)
        cluster = None
    else:
        client, cluster = _local_client(
            scheduler, workers=workers, dashboard_address=dashboard_address, memory_limit=memory_limit
        )
    try:
        print(f"Dask dashboard: {client.dashboard_link}", file=sys.stderr, flush=True)
        ctx = (
            perf_report(filename=str(performance_report)) if performance_report else contextlib.nullcontext()
        )
        with ctx:
            futures = client.compute(delayeds)
            if remote:
                _watch(
                    client,
                    futures,
                    address=scheduler,
                    connect_timeout=connect_timeout,
                    worker_timeout=worker_timeout,
                    progress=progress,
                )
            elif progress:
                from distributed import progress as dprogress

                dprogress(futures, interval="100ms" if sys.stderr.isatty() else "10s")
                print(file=sys.stderr)
            wait(futures)
            out = []
            for f in futures:
                try:
                    out.append(f.result())
                except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker
                    out.append(exc)
        return out
    finally:
        if remote:
            _close(client, connect_timeout)
        else:
            _close_local(client, cluster)


def _local_client(scheduler, *, workers, dashboard_address, memory_limit):
    """A client of a new ``LocalCluster`` for ``processes``, ``threads`` or ``synchronous``."""
    from distributed import Client, LocalCluster

    if scheduler not in ("processes", "threads", "synchronous"):
        raise ValueError(
            f"unknown scheduler {scheduler!r}; use threads, synchronous, processes or tcp://HOST:PORT"
        )
    processes = scheduler == "processes"
    with dask.config.set({"distributed.nanny.pre-spawn-environ": worker_environ()}):
        cluster = LocalCluster(
            n_workers=workers if processes else 1,
            threads_per_worker=1 if processes else workers,
            processes=processes,
            dashboard_address=dashboard_address,
            # bounded memory per worker (the nanny restarts a worker beyond it): an equal share
            # of the machine unless --memory-limit says otherwise
            memory_limit=memory_limit or parse_memory_limit(None, workers, scheduler) or "auto",
            silence_logs=logging.ERROR,
        )
    return Client(cluster), cluster


#: numpy's switch for its transparent-huge-page advice (checked when numpy is imported).
HUGEPAGE_ENV = "NUMPY_MADVISE_HUGEPAGE"


def no_numpy_hugepages() -> bool:
    """Stop numpy asking the kernel for transparent huge pages in this process, unless
    ``NUMPY_MADVISE_HUGEPAGE`` is set (the user's choice stands); True when the advice is off.

    numpy advises huge pages (``madvise``) for every array of 4 MB or more. The tasks allocate
    and free slab- and volume-sized temporaries by the hundred, and each fresh 2 MB page is
    zeroed (and, under the kernel's default ``defrag`` policy for advised memory, compacted)
    in the page fault: on a paper-scale dataset that was 3.2 of a kernel run's 5.8 s of system
    time, and the run took 1.2 times as long, with the same user time
    (BENCHMARKS.md, "Numpy's huge pages"). Without the advice the same memory comes in 4 kB
    pages; results do not change.
    """
    import importlib

    # numpy 2's module, then numpy 1.26's (whose numpy._core, when present, is a stub)
    for name in ("numpy._core.multiarray", "numpy.core.multiarray"):
        try:
            toggle = importlib.import_module(name)._set_madvise_hugepage
            break
        except (ImportError, AttributeError):
            continue
    else:  # pragma: no cover - a numpy without the switch
        return False
    value = os.environ.get(HUGEPAGE_ENV)
    if value is None:
        toggle(False)
        return True
    try:
        # applied, not only read: Dask's nanny also writes the workers' environment into this
        # process's, so the variable may be set without numpy having seen it at import
        on = int(value) != 0
    except ValueError:
        return False
    toggle(on)
    return not on


#: The variables each BLAS reads for its thread count (threadpoolctl's ``internal_api``); one
#: the user set (non-empty) is a choice we keep for that library.
BLAS_THREAD_ENV = {
    "openblas": ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS"),
    "mkl": ("MKL_NUM_THREADS", "OMP_NUM_THREADS"),
    "blis": ("BLIS_NUM_THREADS", "OMP_NUM_THREADS"),
}


def single_threaded_blas() -> bool:
    """One thread for each BLAS library loaded in this process, except one whose thread
    variable (:data:`BLAS_THREAD_ENV`) the user set; True when at least one was limited.

    The threaded scheduler already runs a task on every core, and OpenBLAS (numpy's and
    scipy's, two libraries) keeps a pool of a thread per core of its own, whose threads spin
    while they wait for work: 1.3-1.4 % of a paper-scale run's CPU samples, for BLAS work that
    is small matrices (BENCHMARKS.md, "BLAS threads"); on more cores, more threads than cores
    compete. Dask gives its worker processes the same limit through the environment
    (``distributed.nanny.pre-spawn-environ``); here the libraries are already loaded, so the
    limit is set through threadpoolctl. scipy.linalg is imported first so that scipy's own
    OpenBLAS is loaded, and limited, too. (An OpenBLAS built on OpenMP sets OpenMP's thread
    count with its own, which would limit OpenMP code in this process as well; the PyPI wheels
    use their own threads.) A BLAS may split a long dot product between its threads, so a sum's
    last bit can depend on the thread count; on the paper-scale benchmark dataset the
    curvature tables and candidates are byte-identical either way.
    """
    import scipy.linalg  # noqa: F401 - loads scipy's own OpenBLAS, so the limit reaches it
    from threadpoolctl import ThreadpoolController

    limited = False
    for lib in ThreadpoolController().select(user_api="blas").lib_controllers:
        if any(os.environ.get(v) for v in BLAS_THREAD_ENV.get(lib.internal_api, ("OMP_NUM_THREADS",))):
            continue  # the user's choice for this library stands
        lib.set_num_threads(1)  # kept for the process's life
        limited = True
    return limited


#: What a run imports beyond the command line's own modules: the tasks', the results' and the
#: report's, with the libraries they load (1 300-1 450 modules: scipy, pandas through
#: xarray, distributed, meshio, zarr, numba). A module not named here is imported by its
#: task, as before.
RUN_MODULES = (
    "ctc_cad.workflows.cohort",
    "ctc_cad.workflows.dataset",
    "ctc_cad.workflows.classify",
    "ctc_cad.workflows.report",
    "ctc_cad.tasks.pipeline",
    "ctc_cad.tasks.adaptive",
    "ctc_cad.tasks.psf",
    "ctc_cad.tasks.deriche",
    "ctc_cad.tasks.patch",
    "ctc_cad.tasks.features",
    "ctc_cad.tasks.matching",
    "ctc_cad.tasks.classifier",
    "ctc_cad.storage.viewers",
    "ctc_cad.storage.dicom_sr",
    "scipy.optimize",
    "scipy.spatial",
    "xarray",
    "distributed",
)


def preload_run_modules(modules=RUN_MODULES) -> None:
    """For a command-line process, before its run: import ``modules`` with the cyclic garbage
    collector paused, then move every object it tracks into its permanent generation
    (``gc.freeze``), so that its full passes during the run walk only what the run makes.

    Imported lazily by the tasks, these modules made most of the up to 280 000 objects every
    full pass walked (0.03-0.3 s each, holding every scheduler thread): a paper-scale run spent
    1.3 s in the collector and 0.3 s more at exit, 0.5 s with this (BENCHMARKS.md, "The garbage
    collector"). Modules live as long as the process, so little that could be freed is kept
    (the imports' own cyclic garbage, about 1 700 objects; a collection first to free it would
    cost a full pass); the objects the run makes are still collected. A module that fails to
    import is left to its task, which imports it again and fails its dataset with the reason.
    Not for a library caller's process (``run_cohort`` does not call it): freezing is the
    process's choice.
    """
    import gc
    import importlib

    enabled = gc.isenabled()
    gc.disable()
    try:
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception as exc:  # noqa: BLE001 - its task imports it again and says why
                log.debug("preload of %s failed: %s", name, exc)
    finally:
        gc.freeze()
        if enabled:
            gc.enable()


def worker_environ() -> dict:
    """The environment a local cluster's nanny gives its worker processes: Dask's, without
    ``MALLOC_TRIM_THRESHOLD_``, and ``NUMPY_MADVISE_HUGEPAGE=0`` unless set already (as
    :func:`no_numpy_hugepages` for this process).

    Dask sets that variable (65536) so workers hand freed memory back at once; setting it also
    turns off glibc's adaptive mmap threshold, so every array over 128 kB is a fresh mmap whose
    pages fault in again. The mesh and candidates tasks allocate slab-sized temporaries by the
    hundred: with the variable, the 58-dataset cohort spent 360 of its 1380 CPU seconds in the
    kernel (BENCHMARKS.md, "Cohort speed"). Worker memory stays bounded by the slab either way.
    A value set in the ``ctc_cad.worker-malloc-trim-threshold`` config is kept.
    """
    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    keep = dask.config.get("ctc_cad.worker-malloc-trim-threshold", default=None)
    if keep is not None:
        env["MALLOC_TRIM_THRESHOLD_"] = keep
    if HUGEPAGE_ENV not in env and os.environ.get(HUGEPAGE_ENV) is None:
        env[HUGEPAGE_ENV] = "0"
    return env


def _close_local(client, cluster) -> None:
    # the progress bar's feed is cancelled at shutdown, which the scheduler logs as an
    # ERROR with a traceback: not an error of the run; and on a loaded machine a nanny warns
    # that it killed a worker slow to exit, after every result was written
    quiet = {"distributed.scheduler": logging.CRITICAL, "distributed.nanny": logging.ERROR}
    levels = {name: logging.getLogger(name).level for name in quiet}
    for name, lvl in quiet.items():
        logging.getLogger(name).setLevel(lvl)
    try:
        if cluster is not None:
            _retire_workers(cluster)
        client.close()
        if cluster is not None:
            cluster.close()
    finally:
        for name, lvl in levels.items():
            logging.getLogger(name).setLevel(lvl)


def _retire_workers(cluster, timeout: float = 10.0) -> None:
    # workers first, while the scheduler still answers: closing the scheduler under them lets a
    # worker's heartbeat meet a closed socket, which it logs as an ERROR with a traceback
    try:
        cluster.scale(0)
        deadline = time.monotonic() + timeout
        while cluster.workers and time.monotonic() < deadline:
            time.sleep(0.05)
    except Exception as exc:  # noqa: BLE001 - cluster.close() below still ends them
        log.debug("retiring workers before shutdown: %s", exc)


def _total_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return None
