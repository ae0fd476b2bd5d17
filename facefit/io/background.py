"""Read a scan in a forked child process while the parent goes on (`facefit fit` imports Open3D and
SciPy meanwhile: 0.4-0.5 s of a 150k-vertex fit's start on an idle machine, beside 0.2-0.3 s of
reading and 0.2 s of cleanup; the GIL keeps a thread from overlapping them, a second process does not).

`read_scan_in_background(path, then=f, ...)` forks at once and returns a `BackgroundScan`; `.result()`
waits and returns what `read_scan(path, ...)` returns, or raises what it raised (FacefitError with the
same message); `.then` holds f(mesh, info), the next step made in the child too (the fit's cleanup),
or None when f raised (the caller then makes that step itself and meets the error where it would have).
The arrays come back through a pipe as pickle protocol 5 out-of-band buffers (one copy in the child,
one in the parent). Where there is no fork (not POSIX), when the fork fails or the child dies, the
scan is read (and f run) in this process: the result is the same arrays either way.
"""
from __future__ import annotations

import os
import pickle
import struct
import sys

_HEADER = struct.Struct("<QQ")  # pickle length, number of out-of-band buffers
_LENGTH = struct.Struct("<Q")


def _write_all(fd: int, data) -> None:
    view = memoryview(data).cast("B")
    while len(view):
        view = view[os.write(fd, view):]


def _read_exactly(fd: int, n: int) -> bytearray | None:
    """n bytes from fd into a new bytearray (None: the pipe closed first)."""
    out = bytearray(n)
    view = memoryview(out)
    while len(view):
        got = os.readv(fd, [view])
        if got == 0:
            return None
        view = view[got:]
    return out


def _read_then(path, kwargs: dict, then) -> tuple:
    """(kind "ok" or "error", read_scan's result or its exception, seconds, then's result or None, its seconds)."""
    import time

    from . import read_scan

    t0 = time.perf_counter()
    try:
        result = read_scan(path, **kwargs)
    except BaseException as exc:  # noqa: BLE001 (any failure goes to the caller, which raises it)
        return "error", exc, time.perf_counter() - t0, None, 0.0
    t1 = time.perf_counter()
    extra = None
    if then is not None:
        try:
            extra = then(*result)
        except Exception:  # noqa: BLE001 (the caller makes that step itself, and meets the error there)
            extra = None
    return "ok", result, t1 - t0, extra, time.perf_counter() - t1


def _child(fd: int, path, kwargs: dict, then) -> None:
    """Read the scan (and run then) and send _read_then's tuple down fd."""
    message = _read_then(path, kwargs, then)
    # an unpicklable next step goes without it (the parent makes it); an unpicklable error as its text
    for attempt in (message, message[:3] + (None, 0.0)):
        buffers: list = []
        try:
            payload = pickle.dumps(attempt, protocol=5, buffer_callback=buffers.append)
            break
        except Exception as exc:  # noqa: BLE001
            failure = exc
    else:
        payload, buffers = pickle.dumps(("error", RuntimeError(repr(failure)), 0.0, None, 0.0), protocol=5), []
    raw = [b.raw() for b in buffers]
    _write_all(fd, _HEADER.pack(len(payload), len(raw)))
    _write_all(fd, payload)
    for r in raw:
        _write_all(fd, _LENGTH.pack(r.nbytes))
        _write_all(fd, r)


class BackgroundScan:
    """A scan being read by a child process (pid, the read end of its pipe), or read here on result()
    when the fork was not made (pid None). After result(): seconds how long the reading took and
    then_seconds the next step (in the child, or here), then that step's result (None: it failed, or
    there was none), in_child whether the child made them."""

    def __init__(self, path, kwargs: dict, pid: int | None, fd: int | None, then=None):
        self.path, self.kwargs, self.pid, self.fd, self._then = path, kwargs, pid, fd, then
        self.seconds: float | None = None
        self.then = None
        self.then_seconds = 0.0
        self.in_child = False

    def _receive(self):
        head = _read_exactly(self.fd, _HEADER.size)
        if head is None:
            return None
        n_payload, n_buffers = _HEADER.unpack(head)
        payload = _read_exactly(self.fd, n_payload)
        buffers = []
        for _ in range(n_buffers):
            size = _read_exactly(self.fd, _LENGTH.size)
            buf = None if size is None else _read_exactly(self.fd, _LENGTH.unpack(size)[0])
            if buf is None:
                return None
            buffers.append(buf)
        return None if payload is None else pickle.loads(payload, buffers=buffers)

    def result(self):
        """(mesh, info) as read_scan returns them; raises what read_scan raised."""
        if self.pid is None:
            return self._unpack(_read_then(self.path, self.kwargs, self._then))
        try:
            message = self._receive()
        finally:
            os.close(self.fd)
            os.waitpid(self.pid, 0)
            self.pid = None
        if message is None:  # the child died (killed, out of memory): read it here
            return self.result()
        self.in_child = True
        return self._unpack(message)

    def _unpack(self, message: tuple):
        kind, value, self.seconds, self.then, self.then_seconds = message
        if kind == "error":
            raise value
        return value


def read_scan_in_background(path, then=None, **kwargs) -> BackgroundScan:
    """Start reading the scan at path (read_scan's keyword arguments) in a forked child, and then
    then(mesh, info) there when given (its result must pickle); call .result() for (mesh, info), then
    .then. Fork before importing libraries that start threads (Open3D): a child of a multi-threaded
    process holds only the forking thread."""
    if not hasattr(os, "fork"):
        return BackgroundScan(path, kwargs, None, None, then)
    r, w = os.pipe()
    try:
        pid = os.fork()
    except OSError:
        os.close(r)
        os.close(w)
        return BackgroundScan(path, kwargs, None, None, then)
    if pid == 0:  # the child: read, send, leave without running the parent's exit handlers
        status = 0
        try:
            os.close(r)
            _child(w, path, kwargs, then)
        except BaseException:  # noqa: BLE001 (a broken pipe: the parent reads the scan itself)
            status = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(status)
    os.close(w)
    return BackgroundScan(path, kwargs, pid, r, then)
