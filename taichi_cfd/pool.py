"""The Dask pool every set of independent runs uses: campaign episodes, closed-loop phases, the demo's stages.

Independent runs scale better across processes than one run across threads, so the pool is a
``LocalCluster`` of ``workers`` processes of one thread each (started on first use), or a running
scheduler (its address). Every task runs with one solver thread, so the numbers do not depend on
the pool's size. Nothing here imports Dask until the pool starts.
"""

from __future__ import annotations

from taichi_cfd.config import ConfigError

# dask.distributed is imported in Pool.start: the modules that make a Pool start without Dask


def check_workers(workers, default: str = "") -> None:
    """Refuse a worker count that is not an integer >= 1 (None: the caller's default, ``default``
    says which, e.g. "one per {solver.threads} cores")."""
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"workers = {workers!r} must be an integer >= 1" + (f" (None: {default})" if default else ""))


class Pool:
    """A Dask LocalCluster started on first use - ``workers`` processes of one thread each - or a
    running scheduler (``scheduler``: its address), for campaigns and closed loops (independent
    runs scale better across processes than one run across threads). Every task runs with one
    solver and one torch thread, so the numbers do not depend on the pool's size."""

    def __init__(self, workers: int, scheduler: str | None = None):
        self.workers, self.scheduler, self.cluster, self.client = workers, scheduler, None, None

    def start(self):
        """The pool's ``dask.distributed.Client``, the cluster started first where there is none."""
        if self.client is None:
            from dask.distributed import Client, LocalCluster

            if self.scheduler:
                self.client = Client(self.scheduler)
            else:
                self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                            dashboard_address=":0", silence_logs=40)
                self.client = Client(self.cluster)
        return self.client

    @property
    def address(self) -> str:
        return self.scheduler or self.start().scheduler.address

    def submit(self, fn, *args, key: str, retries: int | None = None):
        """``fn(*args)`` as a task named ``key`` (never cached by key: ``pure=False``); ``retries``:
        how often the scheduler reruns it when its worker dies (None: Dask's default)."""
        return self.start().submit(fn, *args, key=key, pure=False, retries=retries)

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None
