"""Run independent compiled calls on one thread per CPU core.

A compiled springjax program (a fit, a batch of measurements) runs its many small operations
one after another on one core; XLA runs programs called from different threads side by side.
On an accelerator programs run one at a time, so there everything stays on one thread.
"""

import concurrent.futures
import os
from collections.abc import Callable, Sequence

import jax


def workers(n_calls: int) -> int:
    """Threads for ``n_calls`` compiled calls: the CPU cores this process may use, on a CPU
    backend, and never more than there are calls.

    >>> workers(1)
    1
    """
    if n_calls < 2 or jax.default_backend() != "cpu":
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, n_calls))


def run_calls(run: Callable, calls: Sequence) -> list:
    """``[run(c) for c in calls]``, on :func:`workers` threads; results in the order of ``calls``.

    With more than one thread each result is waited for on its thread (``block_until_ready``),
    so the threads do the work instead of queueing it. jit compiles a program once when
    several threads first call it together.
    """
    n = workers(len(calls))
    if n == 1:
        return [run(c) for c in calls]

    def ready(call):
        return jax.block_until_ready(run(call))

    with concurrent.futures.ThreadPoolExecutor(n) as pool:
        return list(pool.map(ready, calls))
