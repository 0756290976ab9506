"""Scheduler choice: local threads / synchronous, a LocalCluster with the dashboard, or an
existing cluster at tcp://HOST:PORT. Library code builds graphs; this is where they run."""

from __future__ import annotations

import contextlib
import logging
import os
import sys

import dask

log = logging.getLogger("ctc_cad")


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
) -> list:
    """Compute a list of delayed objects on the chosen scheduler, with a progress bar.

    Returns the results in order. A result that raised (a lost worker, say) comes back as the
    exception instance, so one dataset never takes the others down.
    """
    workers = workers or _default_workers()
    if scheduler in ("threads", "synchronous") and performance_report is None:
        from dask.diagnostics import ProgressBar

        # redirected to a log: a line every 10 s instead of a redraw every 0.1 s
        bar = (
            ProgressBar(out=sys.stderr, dt=0.1 if sys.stderr.isatty() else 10.0)
            if progress
            else contextlib.nullcontext()
        )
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
    )


def _compute_distributed(delayeds, *, scheduler, workers, performance_report, dashboard_address, progress):
    from distributed import Client, LocalCluster, wait
    from distributed import performance_report as perf_report

    if not log.isEnabledFor(logging.INFO):
        # the scheduler's and nannies' INFO chatter hides the progress bar
        logging.getLogger("distributed").setLevel(logging.WARNING)
    cluster = None
    if scheduler.startswith("tcp://") or scheduler.startswith("tls://"):
        client = Client(scheduler, timeout="20s")
    elif scheduler in ("processes", "threads", "synchronous"):
        processes = scheduler == "processes"
        total = _total_memory()
        cluster = LocalCluster(
            n_workers=workers if processes else 1,
            threads_per_worker=1 if processes else workers,
            processes=processes,
            dashboard_address=dashboard_address,
            # bounded memory per worker: an equal share of the machine
            memory_limit=int(0.8 * total / (workers if processes else 1)) if total else "auto",
            silence_logs=logging.ERROR,
        )
        client = Client(cluster)
    else:
        raise ValueError(
            f"unknown scheduler {scheduler!r}; use threads, synchronous, processes or tcp://HOST:PORT"
        )
    try:
        print(f"Dask dashboard: {client.dashboard_link}", file=sys.stderr, flush=True)
        ctx = (
            perf_report(filename=str(performance_report)) if performance_report else contextlib.nullcontext()
        )
        with ctx:
            futures = client.compute(delayeds)
            if progress:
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
        client.close()
        if cluster is not None:
            cluster.close()


def _total_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return None
