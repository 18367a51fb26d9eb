"""Batch work on a distributed engine: Ray actors that keep their compiled programs warm.

springjax's batch jobs (:func:`springjax.register_many`, :func:`springjax.tables.fit_table`)
are loops over independent items: scans, or chunks of people. :class:`RayExecutor` runs such
a loop on `Ray <https://docs.ray.io>`_ (the ``[distributed]`` extra): it starts a local Ray
cluster on this machine, or joins one at ``address``, and keeps N worker processes (actors)
for the executor's lifetime. A worker compiles its JAX programs on its first item and keeps
them for the next ones; the objects every item shares (the template, the model) are sent to
each worker once, not once per item.

Why Ray and not Dask distributed: an actor is a process that is ours for as long as we hold
it, with the state we put in it, which is what warm compiled programs need; Ray restarts an
actor whose process died and resubmits the call it was running (``max_task_retries``),
which is the retry a long batch needs; and a local cluster starts with one call, with the
same code path as a cluster.

The driver (the process that made the executor) keeps every guarantee of the serial loops:
it decides which items are still to do, writes each result atomically as it arrives, and
records a broken item without stopping the run. A worker never writes the outputs, so the
output folder need not be shared with a cluster's nodes (the inputs must be readable there).
"""

import os
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from typing import Any, NamedTuple

from .errors import InputError

__all__ = ["Outcome", "RayExecutor"]


class Outcome(NamedTuple):
    """One item's result from :meth:`RayExecutor.map`.

    Attributes:
        position: the item's position in the items given.
        ok: the call returned (``value`` is its result) rather than raised or lost its worker
            (``value`` is then the message, ``"TypeName: what went wrong"``).
        value: the result, or the message.
    """

    position: int
    ok: bool
    value: Any


class _Worker:
    """One worker process's state: the shared objects, unpacked once (by their object id),
    and whatever the functions it runs keep in their own module-level caches."""

    def __init__(self, setup: Callable[[], None] | None):
        self._shared: dict[str, Any] = {}
        if setup is not None:
            setup()

    def ready(self) -> int:
        return os.getpid()

    def call(self, fn: Callable[[Any, Any], Any], shared_box: list, item: Any) -> tuple[bool, Any]:
        import ray  # noqa: PLC0415 (optional: the [distributed] extra)

        (ref,) = shared_box  # boxed, so that Ray hands over the reference, not a fresh copy
        key = ref.hex()
        if key not in self._shared:
            self._shared = {key: ray.get(ref)}  # one shared set at a time: the newest map's
        try:
            return True, fn(self._shared[key], item)
        except Exception as err:  # an item's failure is its result; the worker goes on
            return False, f"{type(err).__name__}: {err}"


def _use_compile_cache() -> None:
    """A worker's set-up: JAX's persistent compilation cache, as the driver's CLI has it, so
    that workers on one machine share what one of them compiled."""
    from .compile_cache import use_compile_cache  # noqa: PLC0415 (runs in the worker process)

    use_compile_cache()


class RayExecutor:
    """N Ray workers (actors) that run a batch's items, each keeping its compiled programs.

    Use it as a context manager, and pass it as ``executor=`` to
    :func:`springjax.register_many` or :func:`springjax.tables.fit_table`::

        with RayExecutor(workers=2) as ex:                      # a local cluster on this machine
            sj.register_many(t, "scans/", "out/", executor=ex)

        with RayExecutor(address="ray://head:10001") as ex:     # a running cluster
            fit_table(model, "people.csv", "fits.parquet", executor=ex)

    A local cluster (no ``address``, and no Ray already running in this process) is started on
    entry and shut down on exit; a cluster that was joined is left running. On a cluster every
    node needs springjax installed (``pip install springjax[distributed]``) and the inputs
    at the same paths.

    Args:
        workers: worker processes (default: one per CPU of the cluster). Each takes one CPU.
        address: a Ray cluster to join (``"ray://host:10001"``, ``"auto"``, or ``host:port``
            on a cluster node); ``None`` starts a local one (or uses ``$RAY_ADDRESS``).
        retries: how many times an item is run again after its worker died under it (killed,
            out of memory); the worker is restarted each time. After that the item is a
            failure, recorded as such, and the run goes on. An exception the item raises is
            never retried: it is that item's result.
        setup: a function each worker runs once when it starts (default: turn on JAX's
            persistent compilation cache in the springjax cache folder).
    """

    def __init__(
        self,
        workers: int | None = None,
        *,
        address: str | None = None,
        retries: int = 2,
        setup: Callable[[], None] | None = _use_compile_cache,
    ):
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise InputError(f"workers must be a positive whole number, got {workers!r}")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise InputError(f"retries must be a whole number >= 0, got {retries!r}")
        if address is not None and not isinstance(address, str):
            raise InputError(f"address must be a string such as 'ray://host:10001', got {address!r}")
        self.requested = workers
        self.address = address
        self.retries = retries
        self._setup = setup
        self._actors: list = []
        self._started = False
        self._remote: Any = None
        self.startup_seconds = float("nan")

    def __enter__(self) -> "RayExecutor":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def workers(self) -> int:
        """The number of worker processes (after :meth:`start`)."""
        return len(self._actors)

    def start(self) -> None:
        """Start (or join) the cluster and the workers, and wait until every worker is up."""
        if self._actors:
            return
        try:
            import ray  # noqa: PLC0415 (optional: the [distributed] extra)
        except ImportError as err:
            raise InputError("the distributed engine needs Ray: pip install 'springjax[distributed]'") from err
        t0 = time.perf_counter()
        if not ray.is_initialized():
            local = self.address is None and "RAY_ADDRESS" not in os.environ
            cpus = max(os.cpu_count() or 1, self.requested or 1) if local else None
            with warnings.catch_warnings():
                # Ray starts its processes by fork + exec; JAX's warning about forking a
                # multithreaded process is for a fork that goes on running Python.
                warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
                ray.init(
                    address=self.address,
                    num_cpus=cpus,
                    include_dashboard=False,
                    log_to_driver=False,
                    configure_logging=False,
                )
            self._started = True
        n = self.requested or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._remote = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=self.retries)(_Worker)
        self._actors = [self._remote.remote(self._setup) for _ in range(n)]
        ray.get([a.ready.remote() for a in self._actors])
        self.startup_seconds = time.perf_counter() - t0

    def close(self) -> None:
        """Stop the workers, and the local cluster if this executor started it."""
        import ray  # noqa: PLC0415 (optional: the [distributed] extra)

        for a in self._actors:
            ray.kill(a, no_restart=True)
        self._actors = []
        if self._started:
            ray.shutdown()
            self._started = False

    def map(self, fn: Callable[[Any, Any], Any], items: Iterable, shared: Any = None) -> Iterator[Outcome]:
        """``fn(shared, item)`` for every item, on the workers; outcomes as they finish.

        ``fn`` must be importable by the workers (a module-level function of an installed
        package) and return something picklable. ``shared`` is sent to each worker once and
        unpacked once there, so a model in it is one object for all of that worker's items
        (and its compiled programs are reused). Each worker runs one item at a time; an item
        goes to the first worker that is free.

        Yields:
            An :class:`Outcome` per item, in the order they finish. A raised exception, or a
            worker lost more than ``retries`` times, is an outcome with ``ok=False``; the
            other items carry on.
        """
        import ray  # noqa: PLC0415 (optional: the [distributed] extra)

        if not self._actors:
            raise InputError("the executor is not started: use it as `with RayExecutor(...) as ex:`")
        todo = list(enumerate(items))[::-1]
        box = [ray.put(shared)]
        running: dict = {}  # future -> (slot, index)

        def submit(slot: int) -> None:
            if todo:
                i, item = todo.pop()
                running[self._actors[slot].call.remote(fn, box, item)] = (slot, i)

        for slot in range(len(self._actors)):
            submit(slot)
        while running:
            (done,), _ = ray.wait(list(running), num_returns=1)
            slot, i = running.pop(done)
            try:
                ok, value = ray.get(done)
            except ray.exceptions.RayActorError as err:
                ok, value = False, f"the worker died {self.retries + 1} times running this item ({type(err).__name__})"
                # the slot gets a fresh worker, so that one bad item does not cost the run a worker
                ray.kill(self._actors[slot], no_restart=True)
                self._actors[slot] = self._remote.remote(self._setup)
            submit(slot)
            yield Outcome(i, ok, value)
