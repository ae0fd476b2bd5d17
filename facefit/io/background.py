"""Read a scan in a forked child process while the parent goes on (`facefit fit` imports Open3D and
SciPy meanwhile: 0.4-0.5 s of a 150k-vertex fit's start on an idle machine, beside 0.2-0.3 s of
reading and 0.2 s of cleanup; the GIL keeps a thread from overlapping them, a second process does not).

`read_scan_in_background(path, then=f, ...)` forks at once and returns a `BackgroundScan`; `.result()`
waits and returns what `read_scan(path, ...)` returns, or raises what it raised (FacefitError with the
same message); `.then` holds f(mesh, info), the next step made in the child too (the fit's cleanup),
or None when f raised (the caller then makes that step itself and meets the error where it would have).

The result comes back as pickle protocol 5 with its arrays out of band: through the pipe when they
are small; when they are large (a scan of millions of vertices: 200 MB and more), written by the
child into a file in shared memory (/dev/shm; unlinked by the parent before the fork, so nothing is
left behind whatever happens) that the parent maps copy-on-write: one copy instead of two and no
pipe round trips. Where there is no fork (not POSIX), when the fork fails or the child dies, the scan
is read (and f run) in this process: the result is the same arrays either way.
"""
from __future__ import annotations

import os
import pickle
import struct
import sys

_HEADER = struct.Struct("<QQQ")  # pickle length, number of out-of-band buffers, 1: they are in the shared file
_LENGTH = struct.Struct("<QQ")  # a buffer's offset in the shared file (0 in the pipe) and length
_SHARED_MIN_BYTES = 16 << 20  # out-of-band buffers of at least this much in all go through the shared file
_SHARED_DIRS = ("/dev/shm",)  # tmpfs: the file's pages are memory, never written to a disk
_ALIGN = 64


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


def _child(fd: int, shared_fd: int | None, path, kwargs: dict, then) -> None:
    """Read the scan (and run then) and send _read_then's tuple down fd, its large arrays in shared_fd."""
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
    shared = shared_fd is not None and sum(r.nbytes for r in raw) >= _SHARED_MIN_BYTES
    places, offset = [], 0
    for r in raw:
        places.append((offset if shared else 0, r.nbytes))
        if shared:
            _pwrite_all(shared_fd, r, offset)
            offset += -(-r.nbytes // _ALIGN) * _ALIGN
    _write_all(fd, _HEADER.pack(len(payload), len(raw), int(shared)))
    _write_all(fd, payload)
    for (off, n), r in zip(places, raw):
        _write_all(fd, _LENGTH.pack(off, n))
        if not shared:
            _write_all(fd, r)


def _pwrite_all(fd: int, data, offset: int) -> None:
    view = memoryview(data).cast("B")
    while len(view):
        done = os.pwrite(fd, view, offset)
        view, offset = view[done:], offset + done


class BackgroundScan:
    """A scan being read by a child process (pid, the read end of its pipe, the shared file's
    descriptor), or read here on result() when the fork was not made (pid None). After result():
    seconds how long the reading took and then_seconds the next step (in the child, or here), then
    that step's result (None: it failed, or there was none), in_child whether the child made them."""

    def __init__(self, path, kwargs: dict, pid: int | None, fd: int | None, then=None, shared_fd: int | None = None):
        self.path, self.kwargs, self.pid, self.fd, self._then = path, kwargs, pid, fd, then
        self.shared_fd = shared_fd
        self.seconds: float | None = None
        self.then = None
        self.then_seconds = 0.0
        self.in_child = False

    def _receive(self):
        import mmap

        head = _read_exactly(self.fd, _HEADER.size)
        if head is None:
            return None
        n_payload, n_buffers, shared = _HEADER.unpack(head)
        payload = _read_exactly(self.fd, n_payload)
        places, buffers = [], []
        for _ in range(n_buffers):
            place = _read_exactly(self.fd, _LENGTH.size)
            if place is None:
                return None
            off, n = _LENGTH.unpack(place)
            places.append((off, n))
            if not shared:
                buf = _read_exactly(self.fd, n)
                if buf is None:
                    return None
                buffers.append(buf)
        if payload is None:
            return None
        if shared:
            size = max((off + n for off, n in places), default=0)
            # copy-on-write: the arrays are writable, and a write copies only its page
            whole = memoryview(mmap.mmap(self.shared_fd, size, flags=mmap.MAP_PRIVATE,
                                         prot=mmap.PROT_READ | mmap.PROT_WRITE)) if size else memoryview(bytearray())
            buffers = [whole[off:off + n] for off, n in places]
        return pickle.loads(payload, buffers=buffers)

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
            if self.shared_fd is not None:  # a mapping made of it stays valid
                os.close(self.shared_fd)
                self.shared_fd = None
        if message is None:  # the child died (killed, out of memory): read it here
            return self.result()
        self.in_child = True
        return self._unpack(message)

    def _unpack(self, message: tuple):
        kind, value, self.seconds, self.then, self.then_seconds = message
        if kind == "error":
            raise value
        return value


def _shared_file() -> int | None:
    """A descriptor of a new, already unlinked file in shared memory (None: there is none)."""
    import tempfile

    for folder in _SHARED_DIRS:
        if os.path.isdir(folder) and os.access(folder, os.W_OK):
            try:
                fd, name = tempfile.mkstemp(prefix="facefit-scan-", dir=folder)
            except OSError:
                continue
            os.unlink(name)
            return fd
    return None


def read_scan_in_background(path, then=None, **kwargs) -> BackgroundScan:
    """Start reading the scan at path (read_scan's keyword arguments) in a forked child, and then
    then(mesh, info) there when given (its result must pickle); call .result() for (mesh, info), then
    .then. Fork before importing libraries that start threads (Open3D): a child of a multi-threaded
    process holds only the forking thread."""
    if not hasattr(os, "fork"):
        return BackgroundScan(path, kwargs, None, None, then)
    shared_fd = _shared_file()
    r, w = os.pipe()
    try:
        pid = os.fork()
    except OSError:
        for fd in (r, w) if shared_fd is None else (r, w, shared_fd):
            os.close(fd)
        return BackgroundScan(path, kwargs, None, None, then)
    if pid == 0:  # the child: read, send, leave without running the parent's exit handlers
        status = 0
        try:
            os.close(r)
            _child(w, shared_fd, path, kwargs, then)
        except BaseException:  # noqa: BLE001 (a broken pipe: the parent reads the scan itself)
            status = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(status)
    os.close(w)
    return BackgroundScan(path, kwargs, pid, r, then, shared_fd)
