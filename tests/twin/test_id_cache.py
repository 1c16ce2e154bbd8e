"""Values kept per living object, by identity (``twin.id_cache``)."""

import gc

import numpy as np

from twin.id_cache import IdCache


def test_a_value_is_made_once_per_object_and_goes_with_it() -> None:
    cache: IdCache[np.ndarray, float] = IdCache()
    made: list[int] = []

    def make(a: np.ndarray) -> float:
        made.append(id(a))
        return float(a.sum())

    a, b = np.ones(3), np.ones(3)  # equal values, two objects
    assert cache.get(a, make) == 3.0 and cache.get(a, make) == 3.0
    assert cache.get(b, make) == 3.0
    assert made == [id(a), id(b)] and len(cache) == 2
    del a
    gc.collect()
    assert len(cache) == 1  # no strong reference kept: the entry left with its array
    for _ in range(50):  # new arrays, some at a freed id: each gets its own value
        c = np.full(3, 2.0)
        assert cache.get(c, make) == 6.0
        del c
    assert len(cache) == 1
