"""The process limit that compiled XLA programs run into (memory maps), and the one cache that
keeps set-up objects within it.

On a CPU every compiled program holds its machine code in a few memory maps per kernel (a
fit set-up, about 8,000; a batch of tape measurements, about 1,300). Linux allows a process
``vm.max_map_count`` maps (65,530 by default); past that, XLA cannot load the next program
and aborts the whole process ("LLVM compilation error: Cannot allocate memory").

Set-up objects (:class:`springjax.Measurer`, :class:`springjax.Fitter`) hold their compiled
programs for as long as they live. A user who measures or fits many bodies keeps one; the
one-shot functions (:func:`springjax.measure`, :func:`springjax.fit_measurements`) find theirs
in :data:`SETUPS`, the only place in springjax that holds set-ups for the process and the
only place that drops them: least recently used first, when a kind has too many, or when the
process runs short of maps.
"""

import ctypes
import ctypes.util
import gc
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any

__all__ = ["SETUPS", "SetupCache", "map_pressure", "memory_maps", "release_free_memory"]


def release_free_memory() -> None:
    """Hand the heap memory this process has freed back to the system (glibc's
    ``malloc_trim``; nothing elsewhere).

    Compiling an XLA program takes several hundred MB of temporaries that the C allocator
    keeps after they are freed; a long job whose memory must stay flat (a streamed training)
    calls this once its programs are compiled, so that the memory they took is not held for
    the rest of the run.
    """
    name = ctypes.util.find_library("c")
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError, TypeError):  # not glibc
        pass


def memory_maps() -> tuple[int, int] | None:
    """(maps this process holds, the most it may hold), or ``None`` where unknown (not Linux).

    >>> used, limit = memory_maps() or (0, 1)
    >>> 0 <= used <= limit
    True
    """
    try:
        limit = int(Path("/proc/sys/vm/max_map_count").read_text())
        with open("/proc/self/maps", "rb") as f:
            used = sum(1 for _ in f)
    except (OSError, ValueError):
        return None
    return used, limit


def map_pressure(share: float = 0.5) -> bool:
    """Whether this process holds more than ``share`` of the memory maps it may hold."""
    maps = memory_maps()
    return maps is not None and maps[0] > share * maps[1]


class SetupCache:
    """A least-recently-used store of set-up objects, each built for an owner (a template or a
    model) and a key of settings.

    An entry matches when its owner *is* the owner asked for (identity, not equality: models
    hold arrays, and an ``id`` can be reused once its object is gone; each entry keeps its
    owner alive) and its key equals the key asked for. Before a new set-up is built, the
    oldest entries of every kind are dropped while the process is short of memory maps
    (``pressure``); after it, the oldest of its kind while that kind has more than its limit.

    Args:
        limits: the most entries of each kind kept, e.g. ``{"fit": 4}``.
        pressure: whether the process is short of maps (default :func:`map_pressure`).

    Example:
        >>> cache = SetupCache({"square": 2}, pressure=lambda: False)
        >>> owner = object()
        >>> cache.get("square", owner, 3, lambda: 3 * 3)
        9
        >>> cache.get("square", owner, 3, lambda: 0)  # found, not built again
        9
    """

    def __init__(self, limits: dict[str, int], *, pressure: Callable[[], bool] = map_pressure):
        self.limits = dict(limits)
        self.pressure = pressure
        self.entries: list[tuple[str, Any, Hashable, Any]] = []  # (kind, owner, key, set-up), oldest first

    def get(self, kind: str, owner: Any, key: Hashable, build: Callable[[], Any]) -> Any:
        """The set-up of ``kind`` for ``owner`` and ``key``, built by ``build()`` when there is none."""
        if kind not in self.limits:
            raise ValueError(f"unknown set-up kind {kind!r}; known: {sorted(self.limits)}")
        for i, (k, o, key_i, setup) in enumerate(self.entries):
            if k == kind and o is owner and key_i == key:
                self.entries.append(self.entries.pop(i))
                return setup
        self.make_room()
        setup = build()
        self.entries.append((kind, owner, key, setup))
        mine = [i for i, e in enumerate(self.entries) if e[0] == kind]
        for i in reversed(mine[: max(0, len(mine) - self.limits[kind])]):
            del self.entries[i]
        return setup

    def make_room(self) -> None:
        """Drop the oldest set-ups, of any kind, while the process is short of memory maps."""
        if not self.pressure():
            return
        while self.entries and self.pressure():
            del self.entries[0]
            gc.collect()  # compiled programs are freed with the last reference to them

    def clear(self) -> None:
        """Drop every set-up."""
        self.entries.clear()


# The kinds and how many of each one process keeps: a fit set-up holds about 8,000 maps once
# run single and batched (16 of them aborted the process), a measurement set-up about 1,300 per
# batch size it has run, a weight form (P+1)³ floats and the measurement indices of a template
# a few MB of index arrays.
SETUPS = SetupCache({"fit": 4, "fit_solve": 4, "fit_data": 4, "fit_eval": 2, "measure": 8, "indices": 4})
