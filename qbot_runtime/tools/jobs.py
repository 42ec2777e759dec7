"""One way to run simulations in worker processes, for ``qbot sim`` and ``qbot sweep``.

Workers are *spawned* (not forked): a forked child of a process whose batch-world helper
threads or numba's compiler hold a lock would inherit the lock held. Each worker keeps to one
thread per simulation (:func:`one_thread_per_job`): the batch world would otherwise use every
core in every worker. Results come back as they finish; on an error or Ctrl-C the runs that
have not started are dropped and nothing waits for them.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable, Iterable, Iterator, TypeVar

T = TypeVar("T")


def one_thread_per_job() -> None:
    """A worker's initializer (also called by a cluster task): simulations made by this
    thread use one thread."""
    from qbot_runtime.registry import resolve

    try:
        set_default_threads = resolve("sim.set_default_threads")
    except ImportError:  # pragma: no cover - the simulator is not installed
        return
    set_default_threads(1)


def pool_map(fn: Callable[..., object], items: Iterable[T], jobs: int,
             args: Callable[[T], tuple] = lambda item: (item,)) -> Iterator[tuple[T, object]]:
    """``(item, fn(*args(item)))`` for every item, in the order they finish, over ``jobs``
    spawned worker processes."""
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=one_thread_per_job)
    finished = False
    try:
        futures = {pool.submit(fn, *args(item)): item for item in items}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
        finished = True
    finally:  # on Ctrl-C, an error or close(): drop what has not started, do not wait
        pool.shutdown(wait=finished, cancel_futures=True)
