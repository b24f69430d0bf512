"""Bounded read-ahead: ``prefetched(fn, items)`` yields ``fn(item)`` in order while the next few
items are computed in threads (image decoding releases the GIL), never holding more than
``ahead`` results: a stage that reads every frame overlaps its I/O with its work without holding
every decoded image."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


def prefetched(fn: Callable[[T], R], items: Iterable[T], ahead: int = 2, threads: int = 2) -> Iterator[R]:
    """``fn(item)`` for each item, in order, with up to ``ahead`` of them computed in advance by
    ``threads`` threads. An exception is raised at its item; the rest are cancelled."""
    it = iter(items)
    pending: deque[Future[R]] = deque()
    pool = ThreadPoolExecutor(max_workers=max(1, threads), thread_name_prefix="tagmap-prefetch")
    try:
        for item in it:
            pending.append(pool.submit(fn, item))
            if len(pending) > ahead:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for f in pending:
            f.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
