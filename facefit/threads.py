"""Work beside the fit in a thread, where it runs outside the GIL (NumPy's sorts and large array
operations, SciPy's KD-tree build and queries): on 2 cores a scan surface's boundary and KD-tree cost
no wall time beside its smoothed normals (`python tools/bench_fit_wall.py`).

`in_thread(f, *args)` starts f(*args) at once in a daemon thread (the CLI's quick exit, cli.leave_now,
waits for no daemon thread) and returns a `Pending`; `.result()` waits for it and returns its value or
raises its exception. Only for functions whose result does not depend on when they run.
"""
from __future__ import annotations

import threading

import numpy as np


class Pending:
    """A call running in its own daemon thread (in_thread)."""

    def __init__(self, fn, *args):
        self._value = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(fn, args), daemon=True)
        self._thread.start()

    def _run(self, fn, args) -> None:
        try:
            self._value = fn(*args)
        except BaseException as e:  # handed to the caller of result()
            self._error = e

    def result(self):
        """The call's value (waiting for it), or its exception raised here."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value


def in_thread(fn, *args) -> Pending:
    """fn(*args) started in a daemon thread: a Pending."""
    return Pending(fn, *args)


def by_halves(fn, rows, min_rows: int = 512):
    """fn(rows) for a row-wise fn (each output row depends on its input row alone; rows (q, ...)): the
    first half in a thread, the second here, concatenated, when there are at least min_rows. The same
    arrays as fn(rows), on two cores when its work runs outside the GIL."""
    if len(rows) < min_rows:
        return fn(rows)
    half = len(rows) // 2
    first = in_thread(fn, rows[:half])
    second = fn(rows[half:])
    return np.concatenate([first.result(), second])
