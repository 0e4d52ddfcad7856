"""Where many independent runs go (a replay of each log of an archive, the runs of a Monte Carlo): one after another in
this process, on ``jobs`` local worker processes (a Dask ``LocalCluster`` on loopback), or on an existing Dask
distributed cluster (``tcp://HOST:8786``). Dask distributed is the engine, from the ``[tools]`` extra; this module
only chooses it and hands back one standard :class:`concurrent.futures.Future` per call, in the order given.

On a cluster the workers import ``fn`` by its module name and open files by their paths: they need the project
installed and the files at the same paths (a shared filesystem).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from companion.extras import need

CONNECT_TIMEOUT_S = 10.0
# The scheduler's HTTP endpoint (health, metrics; no dashboard) on a free loopback port, not the default 8787 that a
# second cluster on the machine would find taken. One thread per worker: the runs are single-threaded Python (the
# GIL), processes give the parallelism.
LOOPBACK_SCHEDULER = {"dashboard": False, "dashboard_address": "127.0.0.1:0"}


class ClusterError(OSError):
    """The executor cannot be had (Dask missing, a scheduler that does not answer or cannot start); one line for
    the user. An OSError: what stops it is the machine or the network, not the runs."""


def describe(jobs: int, cluster: str | None) -> str:
    if cluster:
        return f"on the Dask cluster {cluster}"
    return "serially in this process" if jobs <= 1 else f"on {jobs} local worker processes (Dask LocalCluster)"


@contextlib.contextmanager
def _executor(jobs: int, cluster: str | None) -> Iterator[cf.Executor]:
    why = need("--jobs / --cluster", "distributed")
    if why is not None:
        raise ClusterError(why)
    from distributed import Client, LocalCluster

    with contextlib.ExitStack() as stack:
        try:
            if cluster:
                client = stack.enter_context(Client(cluster, timeout=CONNECT_TIMEOUT_S))
            else:
                local = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                                     silence_logs=logging.ERROR, scheduler_kwargs=LOOPBACK_SCHEDULER)  # fmt: skip
                stack.enter_context(local)
                client = stack.enter_context(Client(local))
        except (OSError, TimeoutError) as e:
            raise ClusterError(f"cannot start or reach the Dask scheduler {describe(jobs, cluster)}: {e}") from None
        # pure=False: every call runs, even two with equal arguments (a run is a measurement, not a cached value)
        yield client.get_executor(pure=False)


def run_all(fn: Callable[..., Any], calls: Sequence[tuple], jobs: int = 1, cluster: str | None = None,
            progress: str | None = None) -> list[cf.Future]:  # fmt: skip
    """``fn(*args)`` for each ``args`` of ``calls``; one finished Future each, in the order of ``calls`` (its
    result, or the exception the call raised, or the one the cluster raised for it, e.g. a worker that died).
    ``progress``: the label of a bar on a terminal (tqdm, when installed)."""
    with _bar(len(calls), progress) as bar:
        if jobs <= 1 and not cluster:
            out = []
            for args in calls:
                f: cf.Future = cf.Future()
                try:
                    f.set_result(fn(*args))
                except Exception as e:  # handed back in its Future, as a worker's would be
                    f.set_exception(e)
                out.append(f)
                bar.update()
            return out
        with _executor(jobs, cluster) as ex:
            futures = [ex.submit(fn, *args) for args in calls]
            for _ in cf.as_completed(futures):
                bar.update()
            return futures


class _NoBar:
    def update(self, n: int = 1) -> None:
        return None


@contextlib.contextmanager
def _bar(total: int, label: str | None) -> Iterator[Any]:
    if label is None or total < 2 or not sys.stderr.isatty() or need("", "tqdm") is not None:
        yield _NoBar()
        return
    from tqdm import tqdm

    with tqdm(total=total, desc=label, unit="run", leave=False, file=sys.stderr) as bar:
        yield bar
