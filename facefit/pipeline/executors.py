"""Executors: run one function over many items, in this process, a process pool, or on a Dask cluster.

An exception in one item is captured (its message kept) and never stops the batch; results come
back in the order of the items. `fn` must be a module-level function (it is pickled to spawned
worker processes or Dask workers), and so must every item and result.
"""
from __future__ import annotations

import os
import sys
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from functools import partial
from typing import Any, Callable, Iterator

from ..errors import FacefitError


def error_message(exc: BaseException) -> str:
    """One line for a captured exception: the message of a FacefitError, else 'Type: message (file:line)'."""
    if isinstance(exc, FacefitError):
        return str(exc)
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" ({os.path.basename(tb[-1].filename)}:{tb[-1].lineno})" if tb else ""
    text = " ".join(str(exc).split()) or "no message"
    return f"{type(exc).__name__}: {text}{where}"


def call_captured(fn: Callable, item: Any) -> tuple[Any, str | None]:
    """fn(item) -> (result, None), or (None, error message) if it raised."""
    try:
        return fn(item), None
    except Exception as exc:  # noqa: BLE001 - the point is to keep the batch going
        return None, error_message(exc)


def timed_call(fn: Callable, item: Any) -> tuple[Any, float]:
    """(fn(item), wall-clock seconds). Exceptions propagate (wrap with call_captured)."""
    t0 = time.perf_counter()
    out = fn(item)
    return out, time.perf_counter() - t0


def _progress(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc or None, file=sys.stderr, unit="item", dynamic_ncols=True, mininterval=0.5)


def _run_serial(fn, items, desc):
    out = []
    with _progress(len(items), desc) as bar:
        for item in items:
            out.append(call_captured(fn, item))
            bar.update()
    return out


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def worker_thread_limits(n_workers: int) -> Iterator[None]:
    """Spawned workers share the cores: each gets cores // n_workers BLAS / OpenMP threads (unless the
    user set them). A pool of processes each running all-core BLAS thrashes: a 350 x 350 solve took
    0.24 s instead of 3 ms in a 2-worker batch on 2 cores."""
    per = str(max(1, (os.cpu_count() or 1) // max(1, n_workers)))
    saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    for k in THREAD_VARIABLES:
        os.environ.setdefault(k, per)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _pool_round(task, items, todo, n_workers, out, bar) -> list[int]:
    """Run items[todo] on a fresh spawn pool; fill `out`; return the indices lost to a dead worker."""
    import multiprocessing as mp

    # spawn, not fork: Open3D/Embree threads and a forked copy of them do not mix
    ctx = mp.get_context("spawn")
    broken = []
    with worker_thread_limits(min(n_workers, len(todo))), \
            ProcessPoolExecutor(max_workers=min(n_workers, len(todo)), mp_context=ctx) as pool:
        futures = {pool.submit(task, items[i]): i for i in todo}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i = futures[fut]
                try:
                    out[i] = fut.result()
                    bar.update()
                except BrokenProcessPool:
                    broken.append(i)
                except Exception as exc:  # noqa: BLE001 - e.g. an item or result that cannot be pickled
                    out[i] = (None, error_message(exc))
                    bar.update()
    return sorted(broken)


def _run_pool(fn, items, workers, desc):
    out: list = [None] * len(items)
    task = partial(call_captured, fn)
    with _progress(len(items), desc) as bar:
        todo = _pool_round(task, items, list(range(len(items))), workers, out, bar)
        # A worker died (crash, out of memory) and took the pool with it. Which item killed it is
        # unknown, so the unfinished items go again through a one-worker pool, in order: there the
        # first unfinished item of a broken round is the one that was running, so it is reported
        # failed and the rest are retried.
        while todo:
            lost = _pool_round(task, items, todo, 1, out, bar)
            if lost:
                out[lost[0]] = (None, "the worker process died on this item (crash or out of memory)")
                bar.update()
                lost = lost[1:]
            todo = lost
    return out


def _run_dask(fn, items, address, desc):
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        raise FacefitError("--dask-scheduler needs dask.distributed: pip install 'facefit[cluster]'") from exc
    from ..config import load_config, section
    from .config import PipelineConfig

    timeout = section(load_config(), "pipeline", PipelineConfig).dask_connect_timeout_s
    try:
        client = Client(address, timeout=f"{timeout}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise FacefitError(
            f"cannot connect to the Dask scheduler at {address} ({exc}): start one (`dask scheduler`, `dask worker ADDRESS`) "
            "or leave out --dask-scheduler"
        ) from exc
    out: list = [None] * len(items)
    try:
        futures = client.map(partial(call_captured, fn), items, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        with _progress(len(items), desc) as bar:
            for fut in as_completed(futures):
                i = index[fut.key]
                try:
                    out[i] = fut.result()
                except Exception as exc:  # noqa: BLE001 - a lost worker, an unpicklable result
                    out[i] = (None, error_message(exc))
                bar.update()
    finally:
        client.close()
    return out


def run_batch(fn: Callable, items: list, workers: int = 1, dask_scheduler: str | None = None,
              desc: str = "") -> list[tuple[Any, Any, str | None]]:
    """Run fn over items; returns [(item, result or None, error message or None)] in item order.

    workers: 1 runs in this process; > 1 uses a spawn-based process pool of that many workers.
    dask_scheduler: address of a dask.distributed scheduler ("tcp://host:8786"); overrides workers.
    """
    items = list(items)
    if not callable(fn):
        raise FacefitError("run_batch needs a function: pass a module-level callable")
    if not isinstance(workers, int) or workers < 1:
        raise FacefitError(f"workers must be a positive integer, got {workers!r}: pass --workers 1 or more")
    if not items:
        return []
    if dask_scheduler:
        pairs = _run_dask(fn, items, dask_scheduler, desc)
    elif workers == 1:
        pairs = _run_serial(fn, items, desc)
    else:
        pairs = _run_pool(fn, items, workers, desc)
    return [(item, res, err) for item, (res, err) in zip(items, pairs)]


def default_workers(requested: int | None = None) -> int:
    """`requested` workers, or when it is None/0 the [pipeline] workers setting, 0 there meaning
    every CPU this process may use."""
    if requested:
        return int(requested)
    from ..config import load_config, section
    from .config import PipelineConfig

    configured = section(load_config(), "pipeline", PipelineConfig).workers
    if configured > 0:
        return configured
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)
