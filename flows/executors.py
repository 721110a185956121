"""Where a job's independent tasks run: in this process, in local worker processes, or on a Ray cluster.

Each executor takes a module-level function and its (picklable) arguments and hands back a
`concurrent.futures.Future`, so a job schedules the same way on all three:

    in-process   `--workers 1` (default): each task runs when it is submitted
    processes    `--workers N`: a spawn-context ProcessPoolExecutor of N fresh interpreters
    ray          `--executor ray [--ray-address ADDR]`: Ray tasks of one CPU each; without an
                 address a local Ray of N CPUs is started (and stopped) for the job

Workers open the store by its path: on a cluster it is a path every node mounts. The catalog
stays consistent because every write holds an exclusive lock on catalog.duckdb.lock for its
short transaction (storage/catalog.py); see docs/architecture.md for where that lock holds.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import os
from collections.abc import Callable, Iterator

EXECUTORS = ("local", "ray")


class InProcess:
    """Runs each task at once, in this process: the serial schedule. A task's unexpected error is raised
    here, with its trace, as it always was in the serial run."""

    workers = 1

    def submit(self, fn: Callable, *args) -> cf.Future:
        future: cf.Future = cf.Future()
        future.set_result(fn(*args))
        return future

    def close(self) -> None:
        pass


class Processes:
    """N local worker processes, started fresh (spawn) so no lock, connection or thread pool is inherited."""

    def __init__(self, workers: int):
        import multiprocessing

        self.workers = workers
        threads = max(1, (os.cpu_count() or 1) // workers)
        self._pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_share_cores, initargs=(threads,))

    def submit(self, fn: Callable, *args) -> cf.Future:
        return self._pool.submit(fn, *args)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _share_cores(threads: int) -> None:
    """In a fresh worker, before numpy or torch load: their thread pools split the cores among the workers
    instead of each taking them all (a variable the user set wins)."""
    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, str(threads))


class RayCluster:
    """Ray tasks of one CPU each, on the cluster at `address` or on a local Ray of `workers` CPUs."""

    def __init__(self, workers: int, address: str | None):
        try:
            import ray
        except ImportError:
            raise ValueError("--executor ray needs the ray package (pip install ray; `make setup` installs it)") from None
        self._ray = ray
        self._started = not ray.is_initialized()
        if address:
            _reachable(address)
        if self._started:
            here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
            env = {"env_vars": {"PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}}
            try:
                if address:
                    ray.init(address=address, runtime_env=env, log_to_driver=False, configure_logging=False)
                else:
                    ray.init(num_cpus=workers, runtime_env=env, include_dashboard=False, log_to_driver=False,
                             configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = address or "a local Ray"
                raise ValueError(f"--executor ray: could not start or reach {where}: "
                                 f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
        self.workers = workers if not address else max(1, int(ray.cluster_resources().get("CPU", workers)))
        self._remote: dict[Callable, object] = {}

    def submit(self, fn: Callable, *args) -> cf.Future:
        remote = self._remote.get(fn)
        if remote is None:
            remote = self._remote[fn] = self._ray.remote(num_cpus=1, max_retries=0)(fn)
        return remote.remote(*args).future()

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()


def _reachable(address: str, timeout_s: float = 5.0) -> None:
    """A one-line error now for a HOST:PORT (or ray://HOST:PORT) nothing answers at, instead of Ray's long retries."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto", "local": Ray finds the cluster itself
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ValueError(f"--ray-address {address}: no Ray cluster answers there ({exc.strerror or exc})") from None


@contextlib.contextmanager
def executor(kind: str = "local", workers: int = 1, address: str | None = None) -> Iterator[InProcess | Processes | RayCluster]:
    """The executor a job's options name; closed (workers stopped) when the block ends."""
    if kind not in EXECUTORS:
        raise ValueError(f"unknown executor {kind!r}; use one of {', '.join(EXECUTORS)}")
    if workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    if address and kind != "ray":
        raise ValueError("--ray-address needs --executor ray")
    ex = RayCluster(workers, address) if kind == "ray" else Processes(workers) if workers > 1 else InProcess()
    try:
        yield ex
    finally:
        ex.close()
