"""The memory-map guard that keeps many compiled programs from aborting the process."""

import sys
import types

import pytest

from springjax import _limits
from springjax import fitting as F


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_memory_maps_are_counted():
    used, limit = _limits.memory_maps()
    assert 0 < used < limit
    assert _limits.map_pressure(0.0) and not _limits.map_pressure(1.0)


def test_short_of_maps_the_oldest_compiled_fits_are_dropped(monkeypatch):
    saved = list(F._CORES.entries.items())
    cleared = []
    monkeypatch.setattr(F, "_measure_fn", types.SimpleNamespace(cache_clear=lambda: cleared.append(True)))
    try:
        F._CORES.entries.clear()
        for i in range(3):
            F._CORES.put(("a model", i), None, f"programs {i}")
        left = iter([True, True, True, False])  # short of maps until two fits are gone
        monkeypatch.setattr(F, "map_pressure", lambda: next(left))
        F._make_room()
        assert list(F._CORES.entries) == [("a model", 2)]
        assert cleared == [True]  # and the measurement programs
        monkeypatch.setattr(F, "map_pressure", lambda: False)
        F._make_room()
        assert list(F._CORES.entries) == [("a model", 2)]  # not short: nothing dropped
        assert cleared == [True]
    finally:
        F._CORES.entries.clear()
        F._CORES.entries.update(saved)
