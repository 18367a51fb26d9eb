"""Timing shared by the benchmarks (run as scripts, so this folder is on ``sys.path``)."""

import time

import jax


def warm_time(fn, reps: int, warmup: int = 1) -> float:
    """Seconds per call of ``fn()`` over ``reps`` calls, after ``warmup`` calls (the first compiles),
    each waited for."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(fn())
    return (time.perf_counter() - t0) / reps
