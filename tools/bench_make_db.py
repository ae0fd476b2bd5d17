#!/usr/bin/env python
"""Benchmark `facefit make-db`: wall and CPU time for N subjects, the time per scan by stage, memory per worker.

    python tools/bench_make_db.py --n 186 --workers 2 [--resolution full] [--out DIR]

Without --out the database goes to a temporary folder that is removed afterwards. CPU time is what the
worker processes (and this one) used: on a machine shared with other jobs it is the honest measure,
wall time also counts waiting for the cores.
"""
import argparse
import os
import resource
import shutil
import sys
import tempfile
import time

import numpy as np


def _cpu_seconds() -> float:
    """CPU seconds (user + system) of this process and its finished children."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def main(argv=None) -> int:
    from facefit.synth.make_db import make_db

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=186)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--resolution", choices=["full", "low"], default="full")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    out = args.out or tempfile.mkdtemp(prefix="facefit_bench_db_")
    try:
        cpu0, t = _cpu_seconds(), time.perf_counter()
        report = make_db(out, args.n, args.seed, args.workers, args.resolution)
        wall, cpu = time.perf_counter() - t, _cpu_seconds() - cpu0
        done = [r for r in report if "timings" in r and not r.get("skipped")]
        failed = [r for r in report if "error" in r]
        n = max(len(report), 1)
        print(f"make-db: {len(done)} scans made ({args.resolution}), {len(report) - len(done) - len(failed)} cached, "
              f"{len(failed)} failed, {args.workers} workers on {os.cpu_count()} CPUs (load average before the end "
              f"{os.getloadavg()[0]:.1f})")
        print(f"wall {wall:.1f} s ({wall / n:.2f} s per scan); CPU {cpu:.1f} s ({cpu / n:.2f} s per scan, "
              f"all processes)")
        if done:
            stages = list(dict.fromkeys(k for r in done for k in r["timings"]))
            mean = {s: float(np.mean([r["timings"].get(s, 0.0) for r in done])) for s in stages}
            print("mean wall per scan in a worker: " + ", ".join(f"{s} {v:.3f} s" for s, v in mean.items())
                  + f", total {sum(mean.values()):.3f} s")
            # the first scan of each worker pays the per-process setup (caches); the rest are steady
            workers = {}
            for r in done:
                w = r.get("worker")
                if w:
                    workers.setdefault(w["pid"], []).append(r)
            steady = [r for rs in workers.values() for r in rs[1:]]
            if steady:
                sm = {s: float(np.mean([r["timings"].get(s, 0.0) for r in steady])) for s in stages}
                print(f"steady state (after each worker's first scan): {sum(sm.values()):.3f} s wall per scan: "
                      + ", ".join(f"{s} {v:.3f} s" for s, v in sm.items()))
                first = [rs[0] for rs in workers.values()]
                print(f"first scan of a worker (setup included): "
                      f"{np.mean([sum(r['timings'].values()) for r in first]):.3f} s")
            for pid, rs in sorted(workers.items()):
                w = rs[-1]["worker"]
                print(f"  worker {pid}: {len(rs)} scans, CPU {w['cpu_s']:.1f} s, peak memory {w['max_rss_mb']:.0f} MB")
            parts = {}
            for r in done:
                for k, v in (r.get("worker") or {}).get("scan_parts", {}).items():
                    parts.setdefault(k, []).append(v)
            if parts:
                print("  scan: " + ", ".join(f"{k} {np.mean(v):.3f} s" for k, v in parts.items()))
            nv = [r["meta"]["n_vertices"] for r in done]
            print(f"scan vertices: min {min(nv)}, median {int(np.median(nv))}, max {max(nv)}")
        for r in failed:
            print(f"  {r['id']}: {r['error']}", file=sys.stderr)
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
