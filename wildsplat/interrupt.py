"""Ctrl-C and SIGTERM end a command cleanly, also in the middle of a compiled kernel.

The default SIGINT handler raises ``KeyboardInterrupt`` at whatever bytecode runs next, and a
numba dispatcher that finds it set on return turns it into ``SystemError: ... returned a result
with an exception set``. Inside ``deferred()`` the handlers only note the signal; the interrupt is
raised when the block ends, between two kernel calls, where the state is whole.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from types import FrameType
from typing import TypeVar

from threadpoolctl import threadpool_limits
from tqdm import tqdm

T = TypeVar("T")
R = TypeVar("R")

_depth = 0
_pending = False
_seen = False


def _handler(signum: int, frame: FrameType | None) -> None:
    global _pending, _seen
    _seen = True
    if _depth:
        _pending = True
        return
    raise KeyboardInterrupt


def install() -> None:
    """SIGINT and SIGTERM raise ``KeyboardInterrupt``, held back inside ``deferred()`` blocks."""
    global _seen
    _seen = False
    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def check() -> None:
    """Raise the interrupt that a signal handler raised where Python drops exceptions (in a
    ``__del__`` or a weakref callback it only prints 'Exception ignored'): a stage that saw
    one is not finished. Seen once when the suite ran beside a benchmark: Ctrl-C while the
    ingest read its images, and the run went on to the end."""
    global _seen
    if _seen:
        _seen = False
        raise KeyboardInterrupt


@contextmanager
def deferred() -> Iterator[None]:
    """Hold an interrupt back until the block ends (no effect where ``install`` was not called:
    there the default handler raises at once)."""
    global _depth, _pending
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if not _depth and _pending:
            _pending = False
            raise KeyboardInterrupt


def is_interrupt(exc: BaseException) -> bool:
    """An interrupt, also one that a compiled extension wrapped into another exception."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def cores(threads: int) -> int:
    """The thread count of a ``--workers`` value: the count itself, or every core for -1."""
    return threads if threads > 0 else (os.cpu_count() or 1)


def thread_map(
    fn: Callable[[T], R], items: Sequence[T], threads: int, desc: str | None = None, progress: bool = False
) -> list[R]:
    """``[fn(x) for x in items]`` over ``threads`` threads, in order, with a progress bar when
    ``desc`` is given. On an interrupt the queued items never start (a plain executor would run
    them all before the interrupt could end the command). With more than one thread, BLAS runs
    one thread per call: its own threads and ours on the same cores only get in each other's way
    (the brute-force matching of fox's 1,225 pairs on two cores: 17.0 s, 10.7 s with one BLAS
    thread per call, 20.3 s on one core)."""
    if threads > 1:
        with threadpool_limits(limits=1, user_api="blas"):
            return _thread_map(fn, items, threads, desc, progress)
    return _thread_map(fn, items, threads, desc, progress)


def _thread_map(fn: Callable[[T], R], items: Sequence[T], threads: int, desc: str | None, progress: bool) -> list[R]:
    pool = ThreadPoolExecutor(max(threads, 1))
    try:
        results: Iterable[R] = pool.map(fn, items)
        if desc is not None:
            results = tqdm(results, total=len(items), desc=desc, disable=not progress, leave=False)
        return list(results)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)
