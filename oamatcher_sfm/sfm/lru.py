"""The one small cache of the pipelines: the last few values of an expensive function
(features, pixels, masks, pyramids of an image), least recently used dropped first."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any


def nbytes(value: Any) -> int:
    """Bytes of the arrays and tensors in ``value`` (nested dicts, lists, tuples)."""
    if isinstance(value, dict):
        return sum(nbytes(v) for v in value.values())
    if isinstance(value, list | tuple):
        return sum(nbytes(v) for v in value)
    n = getattr(value, "nbytes", None)
    return int(n) if isinstance(n, int) else 0


class LRU:
    """``lru(key)`` is ``fn(key)``, kept for the ``size`` most recently used keys
    (and, with ``max_bytes``, no more than that many bytes of arrays, the newest
    value always kept); ``lru.get(key, make)`` is the same with a per-call
    ``make()``."""

    def __init__(
        self,
        fn: Callable[[Any], Any] | None,
        size: int,
        max_bytes: int | None = None,
    ):
        self.fn, self.size, self.max_bytes = fn, max(1, int(size)), max_bytes
        self.items: OrderedDict[Hashable, Any] = OrderedDict()
        self.sizes: dict[Hashable, int] = {}
        self.total = 0  # sum of self.sizes

    def __call__(self, key: Hashable) -> Any:
        return self.get(key, lambda: self.fn(key))

    def get(self, key: Hashable, make: Callable[[], Any]) -> Any:
        if key in self.items:
            self.items.move_to_end(key)
            return self.items[key]
        value = self.items[key] = make()
        self.sizes[key] = nbytes(value) if self.max_bytes is not None else 0
        self.total += self.sizes[key]
        while len(self.items) > self.size or (
            len(self.items) > 1 and self.total > (self.max_bytes or 0)
        ):
            old, _ = self.items.popitem(last=False)
            self.total -= self.sizes.pop(old)
        return value
