"""Share a compiled kernel's rows out over threads that never hand work over through Python.

The batch world's particle filters are independent rows, each robot drawing from its own
generator, so which thread computes a row changes no number. Three measurements on this
project's 2-core VM shaped the design:

- waking a thread blocked on ``threading.Event`` takes 12 us at the median and 66 us at
  the 90th percentile, and a thread that wants the GIL back after a ``nogil`` call waits as
  long again: an Event round trip per tick cost 100 us with an empty kernel, and sharing
  the filters' rows that way gained 10 % instead of the 1.9x two free-running threads reach;
- numba's ``parallel=True`` is fastest with GNU OpenMP, which aborts any process that forks
  after using it (``qbot sim --jobs``, the pty emulators), and was 2.6x slower than one
  thread with numba's fork-safe work queue.

So each helper thread stays inside one ``nogil`` compiled loop (``serve``) for as long as
ticks keep coming, and the ticks are handed over through a small int64 control array with
atomic operations::

    ctrl[CLAIMS]   rows of this tick taken from the front (the caller) and from the back
                   (helpers), two 32-bit counts in one word; ctrl[DONE] rows finished
    ctrl[ASLEEP]   how many helpers stopped spinning to sleep on their Events
    ctrl[STOP]     leave; ctrl[IDLE] empty polls before a helper sleeps (~1 ms, measured)

The caller posts a tick, works on rows itself (``work``), and spins until every row of the
tick is done (at most one row's time, a few us). A helper claims rows while there are any,
spins while there are none, and after about a millisecond without work goes to sleep on
its Event (the caller wakes it when it next posts; the announce-then-recheck order of
ASLEEP and CLAIMS means no wake-up is lost). A claim is a compare-and-swap on CLAIMS, so
rows are never claimed twice; the caller reopens CLAIMS only after every row of the last
tick is done, so a helper never works on a tick that is not current.

A kernel written for it, ``kernel(ctrl, helper, *args)``, is called with ``helper`` True on
the helper threads and False on the caller, and loops::

    i = claim(ctrl, n, helper)
    while i >= 0:
        ...row i...
        row_done(ctrl)
        i = claim(ctrl, n, helper)
    finish(ctrl, n, helper)
"""

from __future__ import annotations

import os
import platform
import threading
import time
import weakref
from collections.abc import Callable

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

CLAIMS, DONE, ASLEEP, STOP, IDLE = range(5)
#: how long a helper spins without work before it sleeps on its Event
IDLE_SECONDS = 0.001


def _pointer(context, builder, signature, args):
    aryty = signature.args[0]
    ary = context.make_array(aryty)(context, builder, args[0])
    return cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])


@intrinsic
def atomic_load(typingctx, arr, idx):
    """``arr[idx]`` of an int64 array, loaded atomically (never hoisted out of a loop)."""
    def codegen(context, builder, signature, args):
        return builder.load_atomic(_pointer(context, builder, signature, args), "seq_cst", 8)
    return types.int64(arr, types.intp), codegen


@intrinsic
def atomic_store(typingctx, arr, idx, val):
    """``arr[idx] = val`` atomically."""
    def codegen(context, builder, signature, args):
        builder.store_atomic(args[2], _pointer(context, builder, signature, args), "seq_cst", 8)
        return context.get_dummy_value()
    return types.none(arr, types.intp, types.int64), codegen


@intrinsic
def atomic_add(typingctx, arr, idx, val):
    """``arr[idx] += val`` atomically; returns the old value."""
    def codegen(context, builder, signature, args):
        return builder.atomic_rmw("add", _pointer(context, builder, signature, args), args[2], "seq_cst")
    return types.int64(arr, types.intp, types.int64), codegen


@intrinsic
def atomic_cas(typingctx, arr, idx, expected, new):
    """Set ``arr[idx] = new`` if it holds ``expected``; True if it did."""
    def codegen(context, builder, signature, args):
        pair = builder.cmpxchg(_pointer(context, builder, signature, args), args[2], args[3],
                               "seq_cst", "seq_cst")
        return builder.extract_value(pair, 1)
    return types.boolean(arr, types.intp, types.int64, types.int64), codegen


_ARCH = platform.machine().lower()


@intrinsic
def cpu_relax(typingctx):
    """A spin-wait hint (x86 ``pause``, ARM ``yield``): a spinning thread leaves the core's
    execution units to its sibling (the two vCPUs here behave like one core's two threads)."""
    def codegen(context, builder, signature, args):
        mod = builder.module
        if _ARCH in ("x86_64", "amd64"):
            fn = cgutils.get_or_insert_function(mod, ir.FunctionType(ir.VoidType(), []), "llvm.x86.sse2.pause")
            builder.call(fn, [])
        elif _ARCH in ("aarch64", "arm64"):  # hint #1 is YIELD
            fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(32)])
            fn = cgutils.get_or_insert_function(mod, fnty, "llvm.aarch64.hint")
            builder.call(fn, [ir.Constant(ir.IntType(32), 1)])
        return context.get_dummy_value()
    return types.none(), codegen


@numba.njit(inline="always")
def _try_claim(ctrl, n, from_back):
    """A row of the posted tick, or -1 if all its rows are claimed.

    CLAIMS packs the rows taken from the front (low 32 bits: the caller's) and from the back
    (high 32 bits: the helpers'), so each thread keeps to the same rows tick after tick, and
    their data stays in its core's cache.
    """
    while True:
        word = atomic_load(ctrl, CLAIMS)
        front = word & 0xFFFFFFFF
        back = word >> 32
        if front + back >= n:
            return -1
        if from_back:
            if atomic_cas(ctrl, CLAIMS, word, word + (1 << 32)):
                return n - 1 - back
        elif atomic_cas(ctrl, CLAIMS, word, word + 1):
            return front


@numba.njit(inline="always")
def row_done(ctrl):
    atomic_add(ctrl, DONE, 1)


@numba.njit(inline="always")
def work_claim(ctrl, n):
    """The caller's next row of the tick it posted, -1 when none is left."""
    return _try_claim(ctrl, n, False)


@numba.njit(inline="always")
def wait_done(ctrl, n):
    """Spin until every row of the posted tick is done (helpers finish their last row)."""
    while atomic_load(ctrl, DONE) < n and not atomic_load(ctrl, STOP):
        cpu_relax()


@numba.njit(inline="always")
def serve_claim(ctrl, n):
    """A helper's next row: spins for work; -1 to stop or, after ctrl[IDLE] polls, to sleep."""
    idle = 0
    while True:
        if atomic_load(ctrl, STOP):
            return -1
        row = _try_claim(ctrl, n, True)
        if row >= 0:
            return row
        cpu_relax()
        idle += 1
        if idle >= atomic_load(ctrl, IDLE):
            atomic_add(ctrl, ASLEEP, 1)  # announce, then look once more: no lost wake-up
            row = _try_claim(ctrl, n, True)
            if row >= 0:
                atomic_add(ctrl, ASLEEP, -1)
                return row
            return -1


@numba.njit(inline="always")
def claim(ctrl, n, helper):
    """The next row for this thread: serve_claim on a helper, work_claim on the caller."""
    return serve_claim(ctrl, n) if helper else work_claim(ctrl, n)


@numba.njit(inline="always")
def finish(ctrl, n, helper):
    """The caller waits for the rows still in other hands; a helper returns at once."""
    if not helper:
        wait_done(ctrl, n)


@numba.njit(nogil=True, cache=True)
def post(ctrl):
    """Post a tick (its inputs are in place); True if a helper sleeps and must be woken."""
    atomic_store(ctrl, DONE, 0)
    atomic_store(ctrl, CLAIMS, 0)  # the rows are open for claims from here on
    return atomic_load(ctrl, ASLEEP) != 0


@numba.njit(nogil=True, cache=True)
def _awake(ctrl):
    atomic_add(ctrl, ASLEEP, -1)


@numba.njit(nogil=True, cache=True)
def _polls(ctrl, count):
    """``count`` empty polls, as a spinning helper makes them (to time them)."""
    seen = 0
    for _ in range(count):
        seen += atomic_load(ctrl, STOP)
        cpu_relax()
    return seen


_idle_polls: int | None = None


def idle_polls() -> int:
    """Polls in IDLE_SECONDS on this machine (``pause`` takes 10 to 140 cycles by CPU model)."""
    global _idle_polls
    if _idle_polls is None:
        ctrl = np.zeros(8, np.int64)
        _polls(ctrl, 10)
        count, took = 1000, 0.0
        while took < 0.002 and count < 1 << 30:
            count *= 4
            t0 = time.perf_counter()
            _polls(ctrl, count)
            took = time.perf_counter() - t0
        for _ in range(4):  # the fastest of a few: a preempted measurement would spin too short
            t0 = time.perf_counter()
            _polls(ctrl, count)
            took = min(took, time.perf_counter() - t0)
        _idle_polls = max(1000, int(count * IDLE_SECONDS / took))
    return _idle_polls


@numba.njit(nogil=True, cache=True)
def _stop(ctrl):
    atomic_store(ctrl, STOP, 1)


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _help(ctrl: np.ndarray, go: threading.Event, kernel: Callable, args: tuple, errors: list) -> None:
    try:
        while not ctrl[STOP]:
            kernel(ctrl, True, *args)  # returns to stop, or to sleep (counted in ASLEEP) when idle
            if ctrl[STOP]:
                return
            go.wait()
            go.clear()
            _awake(ctrl)
    except BaseException as exc:  # pragma: no cover - the kernels do not raise
        errors.append(exc)
        _stop(ctrl)  # the caller stops waiting for rows this helper held


def _shutdown(ctrl: np.ndarray, go: list[threading.Event], helpers: list[threading.Thread], pid: int) -> None:
    _stop(ctrl)
    if os.getpid() != pid:  # a forked child: the helpers (and their Events' waiters) stayed behind
        return
    for ev in go:
        ev.set()
    for h in helpers:
        if h is not threading.current_thread():
            h.join()


class RowThreads:
    """One kernel's rows shared by the caller and ``threads - 1`` helper threads.

    Parameters
    ----------
    kernel
        the compiled kernel (see the module docstring), called as ``kernel(ctrl, helper,
        *args)``; ``args`` are fixed for the object's lifetime (arrays the caller refills
        between ticks).
    args
        the arguments after ``ctrl``.
    threads
        threads to use, the caller's own included (1: no helper, the caller does every row).
    rows
        the number of rows, if known: no more threads than rows are started.

    The helpers stop on :meth:`close`, on leaving a ``with`` block, or when the object is
    garbage-collected. While ticks keep coming a helper spins between them (a busy core);
    give ``threads=1`` where cores are shared with other work, e.g. one process per job.
    A process forked while helpers run gets none (the caller then does every row, and
    Python 3.12+ warns about forking a multi-threaded process).
    """

    def __init__(self, kernel: Callable, args: tuple, threads: int = 1, rows: int | None = None):
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
        if rows is not None:
            threads = max(1, min(threads, rows))
        self.threads = threads
        self._pid = os.getpid()
        self.ctrl = np.zeros(8, np.int64)
        self.ctrl[CLAIMS] = 1 << 62  # no tick posted: nothing to claim
        self.ctrl[IDLE] = idle_polls() if threads > 1 else 0
        self._kernel, self._args = kernel, args
        #: do every row on the caller, the helpers left idle (they sleep after IDLE_SECONDS);
        #: :class:`ThreadChoice` sets it where the helpers would make the ticks slower
        self.solo = False
        self._solo_ctrl = np.zeros(8, np.int64)
        self._solo_ctrl[CLAIMS] = 1 << 62
        self._errors: list[BaseException] = []
        self._go = [threading.Event() for _ in range(threads - 1)]
        if threads > 1:
            # compile (or load) what the helpers call here, on this thread: a helper holding
            # numba's compiler lock when the process forks would leave the child deadlocked
            probe = np.zeros(8, np.int64)
            probe[STOP] = 1
            kernel(probe, True, *args)  # returns at once: STOP
            post(probe)
            _awake(probe)
            _stop(probe)
        helpers = [threading.Thread(target=_help, args=(self.ctrl, go, kernel, args, self._errors),
                                    name=f"rows-{k + 1}", daemon=True) for k, go in enumerate(self._go)]
        for h in helpers:
            h.start()
        self._finalizer = weakref.finalize(self, _shutdown, self.ctrl, self._go, helpers, self._pid)

    @property
    def helpers(self) -> int:
        """Helper threads beside the caller (threads - 1)."""
        return len(self._go)

    def run(self) -> None:
        """One tick: post it, work on its rows, return when all are done."""
        if self._errors:  # pragma: no cover - the kernels do not raise
            raise self._errors[0]
        if self.ctrl[STOP]:
            raise RuntimeError("RowThreads is closed")
        if self.solo and self._go:
            post(self._solo_ctrl)  # a control array no helper watches
            self._kernel(self._solo_ctrl, False, *self._args)
            return
        if post(self.ctrl) and os.getpid() == self._pid:  # a forked child has no helpers: it
            for go in self._go:                            # does every row itself
                go.set()
        self._kernel(self.ctrl, False, *self._args)
        if self._errors:  # pragma: no cover - the kernels do not raise
            raise self._errors[0]

    def close(self) -> None:
        """Stop the helper threads (idempotent)."""
        self._finalizer()

    def __enter__(self) -> "RowThreads":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ThreadChoice:
    """Keeps a :class:`RowThreads` on its helpers only while they make the ticks faster.

    Helpers do not always pay: on a machine whose two vCPUs are one core's two hardware
    threads, a helper spinning beside the caller's serial work (the neighbour tables, the
    triggers, Python) slows it, and under load from other processes the helper waits for a
    core; the batch world was measured slower on two threads than on one at every size then.
    So the caller times whole ticks (``tick(ns)`` after each) in windows of ``window`` ticks,
    alternately with the helpers and without (:attr:`RowThreads.solo`), ``rounds`` windows of
    each at the start and one of each every ``every`` ticks after, the first tick after a
    switch left out; it keeps the helpers only if the mean tick with them is shorter than the
    mean without (the mean, not the median: a thread that loses its core for a scheduler slice
    makes a few long ticks, which is the cost). No number depends on it (which thread computes
    a row changes nothing).
    """

    def __init__(self, rows: RowThreads, window: int = 100, rounds: int = 3, every: int = 3000):
        if window < 3 or rounds < 1 or every < 1:
            raise ValueError("window >= 3, rounds >= 1 and every >= 1")
        self.rows = rows
        self.window, self.rounds, self.every = window, rounds, every
        self.active = rows.helpers > 0  #: False: one thread only, nothing to choose
        self.speedup = float("nan")  #: mean tick alone / mean tick with the helpers, last probe
        self.probes = 0  #: probes finished
        self._times: dict[bool, list[int]] = {False: [], True: []}
        self._plan: list[bool] = []  # the solo setting of each window of the current probe
        self._left = 0  # ticks left in the current window (or until the next probe)
        self._skip = False
        self._probing = False
        if self.active:
            self._start_probe(self.rounds)

    @property
    def threads(self) -> int:
        """Threads the rows run on now."""
        return 1 if (self.rows.solo or not self.active) else self.rows.threads

    def _start_probe(self, rounds: int) -> None:
        self._probing = True
        self._times = {False: [], True: []}
        self._plan = [False, True] * rounds
        self._next_window()

    def _next_window(self) -> None:
        self.rows.solo = self._plan.pop(0)
        self._left = self.window
        self._skip = True

    def tick(self, ns: int) -> None:
        """The wall time of the tick that just ended, in ns."""
        if not self.active:
            return
        self._left -= 1
        if not self._probing:
            if self._left <= 0:
                self._start_probe(1)
            return
        if self._skip:  # the tick after a switch: helpers waking or going idle
            self._skip = False
        else:
            self._times[self.rows.solo].append(ns)
        if self._left > 0:
            return
        if self._plan:
            self._next_window()
        else:
            self._decide()

    def _decide(self) -> None:
        shared = float(np.mean(self._times[False]))
        alone = float(np.mean(self._times[True]))
        self.speedup = alone / shared if shared > 0 else float("nan")
        self.rows.solo = not (shared < alone)
        self._probing = False
        self.probes += 1
        self._left = self.every

    def describe(self) -> str:
        """One line: the threads used and why."""
        if not self.active:
            return f"{self.rows.threads} thread"
        if not self.probes:
            return f"{self.rows.threads} threads (not yet measured)"
        if self.rows.solo:
            return (f"1 thread of {self.rows.threads}: with the helpers a tick took {1 / self.speedup:.2f}x "
                    f"as long (last of {self.probes} measurements)")
        return (f"{self.rows.threads} threads: {self.speedup:.2f}x one thread's speed "
                f"(last of {self.probes} measurements)")
