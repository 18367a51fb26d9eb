"""The memory-map guard and the one cache of set-up objects that keeps the process within it."""

import sys

import pytest

from springjax import _limits


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_memory_maps_are_counted():
    used, limit = _limits.memory_maps()
    assert 0 < used < limit
    assert _limits.map_pressure(0.0) and not _limits.map_pressure(1.0)


def test_set_ups_are_found_by_owner_identity_and_key():
    cache = _limits.SetupCache({"a": 2}, pressure=lambda: False)
    one, other = [1], [1]  # equal, but not the same owner
    built = []

    def build(value):
        built.append(value)
        return value

    assert cache.get("a", one, "k", lambda: build("first")) == "first"
    assert cache.get("a", one, "k", lambda: build("again")) == "first"
    assert cache.get("a", other, "k", lambda: build("other")) == "other"
    assert built == ["first", "other"]
    with pytest.raises(ValueError, match="unknown set-up kind 'b'"):
        cache.get("b", one, "k", lambda: None)


def test_each_kind_keeps_its_most_recent_set_ups():
    cache = _limits.SetupCache({"fit": 2, "measure": 1}, pressure=lambda: False)
    owner = object()
    for i in range(3):
        cache.get("fit", owner, i, lambda i=i: f"fit {i}")
    cache.get("fit", owner, 1, lambda: "rebuilt")  # used again: now the most recent
    cache.get("measure", owner, 0, lambda: "measure 0")
    cache.get("fit", owner, 3, lambda: "fit 3")
    assert [e[3] for e in cache.entries] == ["fit 1", "measure 0", "fit 3"]


def test_short_of_maps_the_oldest_set_ups_of_any_kind_are_dropped():
    left = iter([True, True, True, False])  # short of maps until two set-ups are gone
    cache = _limits.SetupCache({"fit": 4, "measure": 4}, pressure=lambda: next(left))
    owner = object()
    cache.entries = [("measure", owner, 0, "m0"), ("fit", owner, 0, "f0"), ("fit", owner, 1, "f1")]
    cache.make_room()
    assert [e[3] for e in cache.entries] == ["f1"]
    cache.pressure = lambda: False
    cache.get("fit", owner, 2, lambda: "f2")  # not short: nothing dropped
    assert [e[3] for e in cache.entries] == ["f1", "f2"]
