#!/usr/bin/env python
"""Benchmark `facefit make-db`: wall time for N subjects and the mean time per scan by stage.

    python tools/bench_make_db.py --n 186 --workers 2 [--resolution full] [--out DIR]

Without --out the database goes to a temporary folder that is removed afterwards.
"""
import argparse
import shutil
import sys
import tempfile
import time

import numpy as np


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
        t = time.perf_counter()
        report = make_db(out, args.n, args.seed, args.workers, args.resolution)
        wall = time.perf_counter() - t
        done = [r for r in report if "timings" in r and not r.get("skipped")]
        failed = [r for r in report if "error" in r]
        print(f"make-db: {len(done)} scans ({args.resolution}), {len(failed)} failed, {args.workers} workers: "
              f"{wall:.1f} s wall, {wall / max(len(report), 1):.2f} s per scan")
        if done:
            stages = ["population", "albedo", "ray_casting", "writing"]
            mean = {s: float(np.mean([r["timings"].get(s, 0.0) for r in done])) for s in stages}
            print("mean per scan in a worker: " + ", ".join(f"{s} {v:.2f} s" for s, v in mean.items())
                  + f", total {sum(mean.values()):.2f} s")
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
