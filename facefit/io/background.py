"""Read a scan in a forked child process while the parent goes on (`facefit fit` imports Open3D and
SciPy meanwhile: 0.4-0.5 s of a 150k-vertex fit's start on an idle machine, beside 0.2-0.3 s of
reading; the GIL keeps a thread from overlapping the two, a second process does not).

`read_scan_in_background(path, ...)` forks at once and returns a `BackgroundScan`; `.result()` waits
and returns what `read_scan(path, ...)` returns, or raises what it raised (FacefitError with the same
message). The arrays come back through a pipe as pickle protocol 5 out-of-band buffers (one copy in the
child, one in the parent). Where there is no fork (not POSIX), when the fork fails or the child dies,
the scan is read in this process: the result is the same arrays either way.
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


def _child(fd: int, path, kwargs: dict) -> None:
    """Read the scan and send ("ok", result, seconds) or ("error", exception, seconds) down fd."""
    import time

    from . import read_scan

    t0 = time.perf_counter()
    try:
        message = ("ok", read_scan(path, **kwargs), time.perf_counter() - t0)
    except BaseException as exc:  # noqa: BLE001 (any failure goes to the parent, which raises it)
        message = ("error", exc, time.perf_counter() - t0)
    buffers: list = []
    try:
        payload = pickle.dumps(message, protocol=5, buffer_callback=buffers.append)
    except Exception as exc:  # an unpicklable exception: its text still reaches the parent
        payload, buffers = pickle.dumps(("error", RuntimeError(repr(exc)), 0.0), protocol=5), []
    raw = [b.raw() for b in buffers]
    _write_all(fd, _HEADER.pack(len(payload), len(raw)))
    _write_all(fd, payload)
    for r in raw:
        _write_all(fd, _LENGTH.pack(r.nbytes))
        _write_all(fd, r)


class BackgroundScan:
    """A scan being read by a child process (pid, the read end of its pipe), or read here on result()
    when the fork was not made (pid None). seconds: how long the reading took (in the child, or
    here), known after result(); in_child whether the child read it."""

    def __init__(self, path, kwargs: dict, pid: int | None, fd: int | None):
        self.path, self.kwargs, self.pid, self.fd = path, kwargs, pid, fd
        self.seconds: float | None = None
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
            import time

            from . import read_scan

            t0 = time.perf_counter()
            try:
                return read_scan(self.path, **self.kwargs)
            finally:
                self.seconds = time.perf_counter() - t0
        try:
            message = self._receive()
        finally:
            os.close(self.fd)
            os.waitpid(self.pid, 0)
            self.pid = None
        if message is None:  # the child died (killed, out of memory): read it here
            return self.result()
        kind, value, self.seconds = message
        self.in_child = True
        if kind == "error":
            raise value
        return value


def read_scan_in_background(path, **kwargs) -> BackgroundScan:
    """Start reading the scan at path (read_scan's keyword arguments) in a forked child; call .result()
    for (mesh, info). Fork before importing libraries that start threads (Open3D): a child of a
    multi-threaded process holds only the forking thread."""
    if not hasattr(os, "fork"):
        return BackgroundScan(path, kwargs, None, None)
    r, w = os.pipe()
    try:
        pid = os.fork()
    except OSError:
        os.close(r)
        os.close(w)
        return BackgroundScan(path, kwargs, None, None)
    if pid == 0:  # the child: read, send, leave without running the parent's exit handlers
        status = 0
        try:
            os.close(r)
            _child(w, path, kwargs)
        except BaseException:  # noqa: BLE001 (a broken pipe: the parent reads the scan itself)
            status = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(status)
    os.close(w)
    return BackgroundScan(path, kwargs, pid, r)
