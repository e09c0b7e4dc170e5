"""Where the jobs of an experiment run: a local process pool (default) or a Ray cluster.

A job is a picklable value and the work a module-level function of it alone (no shared state, no files read
beyond the package), so both executors return the same numbers for the same jobs; they differ only in where the
processes live. ``run`` yields ``(index, result)`` as jobs finish, in any order: callers key results by job.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

EXECUTORS = ("local", "ray")


class ExecutorError(RuntimeError):
    """An executor that cannot start, with one line saying why."""


class LocalExecutor:
    """A process pool on this machine."""

    name = "local"

    def __init__(self, workers: int = 2):
        self.workers = workers

    def describe(self) -> str:
        return f"local process pool, {self.workers} workers"

    def run(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        with ProcessPoolExecutor(max_workers=self.workers) as pool:
            futures = {pool.submit(fn, job): i for i, job in enumerate(jobs)}
            for fut in as_completed(futures):
                yield futures[fut], fut.result()


class RayExecutor:
    """One Ray task per job (1 CPU each) on the cluster at ``address``, or on a local Ray instance with
    ``workers`` CPUs when no address is given. A Ray session opened by the caller is used as it is."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int = 2):
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ExecutorError("the ray executor needs Ray: pip install -e '.[cluster]'") from None
        self.address = address
        self.workers = workers

    def describe(self) -> str:
        return f"Ray cluster at {self.address}" if self.address else f"local Ray instance, {self.workers} CPUs"

    def _init(self) -> bool:
        """Connect (or start a local instance); True when this executor opened the session and must close it."""
        import ray

        if ray.is_initialized():
            return False
        if self.address:
            import gsrc_mav

            # The cluster's workers run this driver's copy of the package, so results do not depend on what the
            # nodes have installed (only the dependencies must be there: pip install 'gsrc-mav[cluster]').
            ray.init(address=self.address, runtime_env={"py_modules": [gsrc_mav]}, log_to_driver=False)
        else:
            ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False)
        return True

    def run(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        import ray

        opened = self._init()
        try:
            remote = ray.remote(num_cpus=1, max_retries=0)(fn)
            refs = {remote.remote(job): i for i, job in enumerate(jobs)}
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                yield refs[done[0]], ray.get(done[0])
        finally:
            if opened:
                ray.shutdown()


def make_executor(kind: str = "local", workers: int = 2, address: str | None = None):
    if kind == "local":
        if address:
            raise ExecutorError("--ray-address needs --executor ray")
        return LocalExecutor(workers)
    if kind == "ray":
        return RayExecutor(address, workers)
    raise ExecutorError(f"unknown executor {kind!r}; known: {', '.join(EXECUTORS)}")
