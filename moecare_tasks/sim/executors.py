"""Where independent shard jobs run: inline, a local process pool, or Ray (local or a cluster).

A job is a module-level function ``fn(task, tick)`` that does one shard's work and returns a
small result; ``tick(n)`` reports ``n`` units of progress (samples, say) while it works. An
executor runs a list of such jobs and yields their results as they finish (in any order) while
passing the ticks to the driver's ``on_tick``. The jobs carry everything they need in ``task``
and seed themselves from it, so what they produce does not depend on the executor, the number
of workers or the order in which they run.

Ray is optional (``pip install 'moecare-tasks[cluster]'``) and imported only when its executor
starts. A local Ray is started with ``num_cpus`` bounded by the worker count, without the
dashboard and bound to the loopback interface only, and is shut down when the executor closes;
given an address, the executor joins that cluster and leaves it running.
"""

from __future__ import annotations

import importlib.util
import multiprocessing as mp
import os
import queue
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Literal, Protocol

Tick = Callable[[int], None]
Job = Callable[[Any, Tick], Any]
BACKENDS = ("local", "ray")
# The jobs return small summaries (shards go to files), so a local Ray needs little shared memory.
LOCAL_OBJECT_STORE_BYTES = 256 * 1024**2
CLUSTER_EXTRA = "pip install 'moecare-tasks[cluster]' (or pip install 'ray>=2.61')"


class BackendUnavailable(RuntimeError):
    """The chosen backend cannot start (Ray not installed, or its cluster unreachable)."""


class ShardExecutor(Protocol):
    """Runs shard jobs; a context manager that starts and stops its workers."""

    description: str
    forks: bool
    """Whether its workers start as copies of this process (and have what it computed)."""

    def __enter__(self) -> ShardExecutor: ...

    def __exit__(self, *exc: object) -> None: ...

    def map_unordered(self, fn: Job, tasks: Sequence[Any], on_tick: Tick) -> Iterator[Any]:
        """Run ``fn(task, tick)`` for every task; yield the results as they finish."""
        ...


def run_job(fn: Job, task: Any, tick: Tick) -> Any:
    """One job, its numerical libraries (BLAS, OpenMP) held to one thread: a worker is one CPU,
    as a Ray task's is, and on the shards' small matrices BLAS threads cost more than they
    gain (README, "Datasets on a cluster"); the results do not depend on it."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return fn(task, tick)


class InlineExecutor:
    """Runs the jobs one after the other in this process."""

    description = "1 worker (inline)"
    forks = False

    def __enter__(self) -> InlineExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def map_unordered(self, fn: Job, tasks: Sequence[Any], on_tick: Tick) -> Iterator[Any]:
        for task in tasks:
            yield run_job(fn, task, on_tick)


_POOL_TICKS: dict[str, Any] = {}


def _pool_init(ticks) -> None:
    _POOL_TICKS["queue"] = ticks


def _pool_call(fn: Job, task: Any) -> tuple[Any, int]:
    """The job's result and how many ticks it put on the queue (the queue's feeder thread may
    still be sending them when the result is back)."""
    ticks, sent = _POOL_TICKS["queue"], 0

    def tick(n: int) -> None:
        nonlocal sent
        ticks.put(n)
        sent += 1

    return run_job(fn, task, tick), sent


class PoolExecutor:
    """A local pool of `workers` processes.

    Args:
        workers: processes.
        start_method: 'fork' (where the platform has it; cheap start) or 'spawn' (fresh
            interpreters: for a parent that has started threads, e.g. torch's).
    """

    def __init__(self, workers: int, start_method: Literal["fork", "spawn"] = "spawn"):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if start_method not in mp.get_all_start_methods():
            start_method = "spawn"
        self.workers = workers
        self._context = mp.get_context(start_method)
        self.forks = start_method == "fork"
        self.description = f"{workers} local processes"

    def __enter__(self) -> PoolExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def map_unordered(self, fn: Job, tasks: Sequence[Any], on_tick: Tick) -> Iterator[Any]:
        if not tasks:
            return
        ticks = self._context.Queue()
        sent = received = 0

        def take(timeout_s: float) -> bool:
            nonlocal received
            try:
                on_tick(ticks.get(timeout=timeout_s))
            except queue.Empty:
                return False
            received += 1
            return True

        processes = min(self.workers, len(tasks))
        with self._context.Pool(processes, _pool_init, (ticks,)) as pool:
            pending = [pool.apply_async(_pool_call, (fn, task)) for task in tasks]
            while pending:
                take(0.5)
                for job in [j for j in pending if j.ready()]:
                    pending.remove(job)
                    result, job_sent = job.get()
                    sent += job_sent
                    yield result
            # Every tick reaches on_tick before the workers stop (the pool's exit kills them,
            # and with them any ticks their queue threads have not sent yet); a worker that
            # died with ticks unsent must not hold the run, hence the bounded wait.
            while received < sent and take(5.0):
                pass


_RAY_CLUSTER_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
_UNSET = object()


def _ray_call(fn: Job, task: Any, ticks) -> Any:
    return run_job(fn, task, ticks.put)


class RayExecutor:
    """Ray tasks, one CPU each: a local Ray of `workers` CPUs, or the cluster at `address`.

    Args:
        workers: CPUs of the local Ray (ignored with an address: the cluster's CPUs decide).
        address: a running cluster ('auto' for the one on this machine, or 'HOST:PORT' of its
            head); None starts a local Ray on the loopback interface and stops it afterwards.
    """

    def __init__(self, workers: int, address: str | None = None):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers, self.address = workers, address
        self.forks = False
        self.description = (
            f"Ray at {address}" if address else f"local Ray with {workers} CPUs (loopback only)"
        )
        self._started = False
        self._ray: Any = None
        self._saved_cluster_flag: bool | None = None
        self._saved_env: Any = _UNSET

    def __enter__(self) -> RayExecutor:
        if self.address is None:
            # Ray binds its servers to the node's address; without clusters enabled that is
            # loopback. Read by Ray's processes as they import it (the ones ray.init starts
            # inherit it), and patched here in case this process imported Ray before.
            self._saved_env = os.environ.get(_RAY_CLUSTER_ENV)
            os.environ[_RAY_CLUSTER_ENV] = "0"
        try:
            import ray
        except ImportError as error:
            self._restore()
            raise BackendUnavailable(f"--backend ray needs Ray: {CLUSTER_EXTRA}") from error
        self._ray = ray
        if ray.is_initialized():
            self._restore()
            return self
        if self.address is None:
            from ray._private import ray_constants

            self._saved_cluster_flag = ray_constants.ENABLE_RAY_CLUSTER
            ray_constants.ENABLE_RAY_CLUSTER = False
            try:
                ray.init(
                    address="local",  # a new Ray here, never one named by RAY_ADDRESS
                    num_cpus=self.workers,
                    num_gpus=0,
                    object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                    include_dashboard=False,
                    log_to_driver=False,
                    configure_logging=False,
                )
            except BaseException:
                self._restore()
                raise
        else:
            try:
                ray.init(address=self.address, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as error:
                raise BackendUnavailable(
                    f"cannot join the Ray cluster at {self.address!r}: {error}"
                ) from error
            cpus = int(ray.cluster_resources().get("CPU", 0))
            self.description = f"Ray cluster at {self.address} ({cpus} CPUs)"
        self._started = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False
        self._restore()

    def _restore(self) -> None:
        """Undo the loopback settings for whatever this process does with Ray next."""
        if self._saved_env is not _UNSET:
            if self._saved_env is None:
                os.environ.pop(_RAY_CLUSTER_ENV, None)
            else:
                os.environ[_RAY_CLUSTER_ENV] = self._saved_env
            self._saved_env = _UNSET
        if self._saved_cluster_flag is not None:
            from ray._private import ray_constants

            ray_constants.ENABLE_RAY_CLUSTER = self._saved_cluster_flag
            self._saved_cluster_flag = None

    def map_unordered(self, fn: Job, tasks: Sequence[Any], on_tick: Tick) -> Iterator[Any]:
        if not tasks:
            return
        ray = self._ray
        from ray.util.queue import Queue

        ticks = Queue(actor_options={"num_cpus": 0})
        remote = ray.remote(num_cpus=1)(_ray_call)

        def drain() -> None:
            waiting = ticks.qsize()
            if waiting:
                for n in ticks.get_nowait_batch(waiting):
                    on_tick(n)

        pending = [remote.remote(fn, task, ticks) for task in tasks]
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                drain()
                for ref in ready:
                    yield ray.get(ref)
            drain()
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            ticks.shutdown()


def ray_installed() -> bool:
    """Whether Ray can be imported (without importing it)."""
    try:
        return importlib.util.find_spec("ray") is not None
    except ValueError:  # in sys.modules without a spec: a stand-in, not Ray
        return False


def make_executor(
    backend: str,
    workers: int = 1,
    address: str | None = None,
    start_method: Literal["fork", "spawn"] = "spawn",
) -> ShardExecutor:
    """The executor for `backend` ('local': inline for one worker, else a process pool;
    'ray': Ray tasks). Raises ValueError for an unknown backend or an address without Ray,
    BackendUnavailable when Ray is not installed."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if backend == "ray":
        if not ray_installed():
            raise BackendUnavailable(f"--backend ray needs Ray: {CLUSTER_EXTRA}")
        return RayExecutor(workers, address)
    if address is not None:
        raise ValueError("--address needs --backend ray")
    return InlineExecutor() if workers == 1 else PoolExecutor(workers, start_method)


class ProgressMeter:
    """Counts units done out of a total: a tqdm bar on a terminal, else a plain status line
    through `say` at most every `every_s` seconds (and at the end).

    Args:
        total: units to do.
        unit: their name ('samples', 'shards').
        label: what is being done, the lines' prefix.
        say: where status lines go.
        bar: draw a tqdm bar on stderr; None: when stderr is a terminal.
    """

    def __init__(
        self,
        total: int,
        unit: str,
        label: str,
        say: Callable[[str], None],
        bar: bool | None = None,
        every_s: float = 5.0,
    ):
        import time

        self._clock = time.monotonic
        self.total, self.unit, self.label, self.say = total, unit, label, say
        self.done = 0
        self._said = -1  # units done at the last line
        self.every_s = every_s
        self._start = self._last = self._clock()
        self._bar = None
        if bar is None:
            bar = sys.stderr.isatty()
        if bar and total > 0:
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit=unit, desc=label, file=sys.stderr)

    def update(self, n: int) -> None:
        """Add `n` units (capped at the total: a retried job reports its units again)."""
        n = max(0, min(n, self.total - self.done))
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
        elif self._clock() - self._last >= self.every_s:
            self._line()

    def _line(self) -> None:
        self._last, self._said = self._clock(), self.done
        elapsed = self._last - self._start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        self.say(
            f"{self.label}: {self.done}/{self.total} {self.unit}, {rate:.1f}/s, eta {eta:.0f} s"
        )

    def close(self) -> None:
        """Finish the bar, or say the last line."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.total > 0 and self._said != self.done:
            self._line()
