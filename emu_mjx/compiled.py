"""A bounded table of compiled programs, owned by whoever compiles them.

JAX compiles a jitted function once per argument shapes; building the function itself
(tracing a closure over a backend's model, a camera, feature settings) is what the
project's objects keep for reuse. Each keeps them in a `CompiledCache` of its own, keyed
by value (frozen settings, shapes), holding the ``max_size`` most recently used: no
process-wide cache, nothing keyed by ``id``.
"""

from __future__ import annotations

import collections
from typing import Callable, Hashable

__all__ = ["CompiledCache"]


class CompiledCache:
    """The ``max_size`` most recently used values of ``build(key)``; `compilations` counts
    the builds (a key evicted and asked for again is built again)."""

    def __init__(self, max_size: int):
        if int(max_size) < 1:
            raise ValueError(f"max_size: expected >= 1, got {max_size}")
        self.max_size = int(max_size)
        self.compilations = 0
        self._items: collections.OrderedDict = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def values(self) -> tuple:
        """The values held, least recently used first."""
        return tuple(self._items.values())

    def get(self, key: Hashable, build: Callable[[Hashable], object]):
        """The value of ``key``, built by ``build(key)`` on first use (or after eviction)."""
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = self._items[key] = build(key)
        self.compilations += 1
        while len(self._items) > self.max_size:
            self._items.popitem(last=False)
        return value
