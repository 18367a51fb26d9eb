"""The process limit that compiled XLA programs run into: memory maps.

On a CPU every compiled program holds its machine code in a few memory maps per kernel (a
fit set-up, about 8,000; a batch of tape measurements, about 1,300). Linux allows a process
``vm.max_map_count`` maps (65,530 by default); past that, XLA cannot load the next program
and aborts the whole process ("LLVM compilation error: Cannot allocate memory"). The caches
of compiled programs check :func:`map_pressure` and drop their oldest programs in time.
"""

from pathlib import Path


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
