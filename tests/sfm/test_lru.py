"""The pipelines' one LRU cache."""

from oamatcher_sfm.sfm.lru import LRU


def test_keeps_the_most_recently_used_and_recomputes_the_dropped():
    calls = []
    lru = LRU(lambda k: calls.append(k) or k * 10, 2)
    assert [lru(1), lru(2), lru(1), lru(3)] == [10, 20, 10, 30]  # 2 is dropped
    assert lru(1) == 10 and calls == [1, 2, 3]
    assert lru(2) == 20 and calls == [1, 2, 3, 2]
    made = []
    assert lru.get("a", lambda: made.append("a") or "A") == "A"
    assert lru.get("a", lambda: made.append("b") or "B") == "A" and made == ["a"]
