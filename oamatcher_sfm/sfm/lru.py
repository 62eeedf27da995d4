"""The one small cache of the pipelines: the last few values of an expensive function
(features, pixels, masks, pyramids of an image), least recently used dropped first."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any


class LRU:
    """``lru(key)`` is ``fn(key)``, kept for the ``size`` most recently used keys;
    ``lru.get(key, make)`` is the same with a per-call ``make()``."""

    def __init__(self, fn: Callable[[Any], Any] | None, size: int):
        self.fn, self.size = fn, max(1, int(size))
        self.items: OrderedDict[Hashable, Any] = OrderedDict()

    def __call__(self, key: Hashable) -> Any:
        return self.get(key, lambda: self.fn(key))

    def get(self, key: Hashable, make: Callable[[], Any]) -> Any:
        if key in self.items:
            self.items.move_to_end(key)
            return self.items[key]
        value = self.items[key] = make()
        while len(self.items) > self.size:
            self.items.popitem(last=False)
        return value
