"""The cyclic garbage collector moved between ticks (``SlackCollector``): garbage still goes."""

import gc
import weakref

from labd.daemon.control import SlackCollector


class _Node:
    partner: "_Node"


def _cycle() -> weakref.ref[_Node]:
    a, b = _Node(), _Node()
    a.partner, b.partner = b, a
    return weakref.ref(a)


def test_cyclic_garbage_made_between_ticks_is_freed_by_the_collection_after_a_tick() -> None:
    before = gc.get_threshold()
    collector = SlackCollector()
    collector.take()
    try:
        assert gc.get_threshold()[0] >= SlackCollector.SAFETY_THRESHOLD
        refs = [_cycle() for _ in range(2000)]  # past the normal threshold of 700 objects
        collector.collect()
        assert all(ref() is None for ref in refs)
        assert sum(collector.collections) == 1
        collector.collect()  # nothing new since: no collection
        assert sum(collector.collections) == 1
    finally:
        collector.release()
    assert gc.get_threshold() == before
