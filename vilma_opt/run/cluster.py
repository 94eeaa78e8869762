"""The Dask cluster a batch runs on: an existing scheduler, or a local one sized to the machine."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from ..errors import BatchError

DEFAULT_ALLOWED_FAILURES = 2  # worker deaths tolerated per capture: a third death is an error row


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@contextmanager
def batch_client(
    scheduler: str | None = None,
    *,
    workers: int | None = None,
    allowed_failures: int = DEFAULT_ALLOWED_FAILURES,
    memory_limit: str | float | None = "auto",
    log_level: int = logging.CRITICAL,
) -> Iterator[Any]:
    """A dask.distributed ``Client``: on the scheduler at ``scheduler``, or on a local cluster.

    The local cluster has ``workers`` single-threaded worker processes (default: one per core),
    tolerates ``allowed_failures`` worker deaths per task, has no dashboard and closes on exit.
    An existing cluster is left running; its own ``allowed-failures`` setting applies.
    ``log_level``: the local cluster's logging (its errors are the rows' messages already).
    """
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="10s", set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise BatchError(
                f"{scheduler}: cannot reach the Dask scheduler ({' '.join(str(exc).split())})"
            ) from None
        try:
            yield client
        finally:
            client.close()
        return
    n = max(1, int(workers or available_cores()))
    cluster = LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=log_level,
        memory_limit=memory_limit,
        # no dashboard; the scheduler's HTTP server (health, metrics) on a free port, not 8787
        scheduler_kwargs={"allowed_failures": int(allowed_failures), "dashboard_address": ":0"},
    )
    try:
        client = Client(cluster, set_as_default=False)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()
