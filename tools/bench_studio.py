#!/usr/bin/env python3
"""How fast the studio window updates the head, and (--figure) a picture of the whole window.

    python tools/bench_studio.py MODEL [--texture SOURCE] [--start HEAD] [--moves 60] [--no-refine] [--figure PNG] [--json FILE]

Opens the real `facefit studio` window (on $DISPLAY, else on an Xvfb it starts itself) and, on the
gui thread, calls the slider handler `--moves` times, cycling through every measurement with random
values in its database range. Prints, per move, the time from the handler's start to the new head
geometry being in the Open3D scene (the figure docs/studio.md reports), and the share of it spent in
the shape model's synthesize. With --figure (needs the Xvfb this script starts: no $DISPLAY) the
window, after a few slider moves, is read from Xvfb's framebuffer into a PNG.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import numpy as np  # noqa: E402


def start_xvfb(fbdir: str, size: str = "1600x1000x24"):
    """An Xvfb whose screen is also a file in fbdir (Xvfb_screen0, XWD): (process, display)."""
    read_end, write_end = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(write_end), "-screen", "0", size, "-fbdir", fbdir, "-br"],
                            pass_fds=(write_end,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as fh:
        number = fh.readline().strip().decode()
    if not number.isdigit():
        proc.kill()
        raise SystemExit("bench_studio: Xvfb did not start (apt install xvfb)")
    return proc, f":{number}"


def read_xwd(path: Path) -> np.ndarray:
    """(h, w, 3) uint8 of an XWD file (Xvfb's framebuffer: 32 bits per pixel, TrueColor)."""
    raw = Path(path).read_bytes()
    head = np.frombuffer(raw[:100], ">u4")
    header_size, width, height = int(head[0]), int(head[4]), int(head[5])
    byte_order, bpp, bytes_per_line, ncolors = int(head[7]), int(head[11]), int(head[12]), int(head[19])
    if bpp != 32:
        raise SystemExit(f"bench_studio: XWD with {bpp} bits per pixel is not read here")
    start = header_size + 12 * ncolors
    px = np.frombuffer(raw[start:start + bytes_per_line * height], np.uint8).reshape(height, bytes_per_line // 4, 4)[:, :width]
    return px[..., [2, 1, 0]] if byte_order == 0 else px[..., [1, 2, 3]]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--texture")
    ap.add_argument("--start")
    ap.add_argument("--moves", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-refine", action="store_true", help="the paper's RBF alone (the window's 'exact' off)")
    ap.add_argument("--figure", help="PNG of the whole window (Xvfb started here)")
    ap.add_argument("--json", help="write the figures as JSON")
    ap.add_argument("--no-window", action="store_true", help="the same moves on the StudioState alone (no gui): the "
                    "synthesis without the scene")
    ap.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.no_window:
        return state_only(args)
    if not args._child and (args.figure or not os.environ.get("DISPLAY")):
        # the window runs in a child on our own Xvfb, whose framebuffer file gives the whole window's picture
        with tempfile.TemporaryDirectory() as fbdir:
            xvfb, disp = start_xvfb(fbdir)
            runtime = Path(fbdir) / "xdg"
            runtime.mkdir(mode=0o700)
            env = dict(os.environ, DISPLAY=disp, XDG_RUNTIME_DIR=str(runtime), BENCH_STUDIO_FBDIR=fbdir)
            try:
                r = subprocess.run([sys.executable, __file__, *sys.argv[1:], "--_child"], env=env)
            finally:
                xvfb.terminate()
                xvfb.wait(timeout=10)
        return r.returncode
    return child(args)


def moves(state, n: int, rng):
    """n slider moves as (name, value): every measurement in turn, random values inside its range."""
    specs = state.sliders
    for k in range(n):
        s = specs[k % len(specs)]
        yield k, s.name, float(rng.uniform(s.lo + 0.1 * (s.hi - s.lo), s.hi - 0.1 * (s.hi - s.lo)))


def state_only(args) -> int:
    from facefit.model.heads import read_head
    from facefit.model.shape_model import ShapeModel
    from facefit.studio.state import StudioState

    state = StudioState(ShapeModel.load(args.model), read_head(args.start) if args.start else None, None,
                        refine=not args.no_refine)
    t = []
    for k, name, value in moves(state, args.moves, np.random.default_rng(args.seed)):
        state.set(name, value)
        t.append(state.last_seconds)
        if k % 10 == 9:
            state.reset(None)
    t = np.asarray(t) * 1000
    result = {"moves": len(t), "synthesize_ms_median": float(np.median(t)), "synthesize_ms_p90": float(np.percentile(t, 90)),
              "refine": state.refine, "window": False, "load_1min": os.getloadavg()[0]}
    print(json.dumps(result, indent=1))
    return 0


def child(args) -> int:
    from facefit.model.heads import read_head
    from facefit.model.shape_model import ShapeModel
    from facefit.studio.gui import open_window
    from facefit.studio.state import StudioState, load_head_texture
    from facefit.studio.studio_cmd import studio_configs

    model = ShapeModel.load(args.model)
    scfg, tc = studio_configs()
    state = StudioState(model, read_head(args.start) if args.start else None,
                        load_head_texture(args.texture, tc) if args.texture else None, refine=not args.no_refine)
    win = open_window(state, scfg, tc)
    app, rng, result = win.app, np.random.default_rng(args.seed), {}

    def measure():
        for k, name, value in moves(state, args.moves, rng):
            win.on_slider(name, value)
            win.settle()  # what the settle timer does once the slider rests (nothing when the move was exact)
            if k % 10 == 9:
                win.on_reset(None)  # keep the request small, as a user moving a few sliders does
        u = np.asarray(win.update_seconds) * 1000  # the handlers' updates (the settles' are in settle_seconds)
        y = np.asarray(win.synth_seconds) * 1000
        result.update({"moves": int(len(u)), "update_ms_median": float(np.median(u)), "update_ms_p90": float(np.percentile(u, 90)),
                       "update_ms_max": float(u.max()), "synthesize_ms_median": float(np.median(y)),
                       "scene_ms_median": float(np.median(u - y)), "refine": state.refine,
                       "settle_ms_median": float(np.median(win.settle_seconds) * 1000) if win.settle_seconds else None,
                       "settle_ms_p90": float(np.percentile(win.settle_seconds, 90) * 1000) if win.settle_seconds else None,
                       "textured": state.texture is not None, "load_1min": os.getloadavg()[0]})
        win.on_reset(None)
        if args.figure:
            for name, share in (("nose.width", 0.85), ("chin.height", 0.25)):
                s = next(x for x in state.sliders if x.name == name)
                win.on_slider(name, s.lo + share * (s.hi - s.lo))
            win.region_panels["eyes"].set_is_open(False)
            win.region_panels["nose"].set_is_open(True)
            win.window.set_needs_layout()
        threading.Thread(target=finish, daemon=True).start()

    def finish():
        time.sleep(4.0 if args.figure else 0.5)  # let the window draw the new state
        if args.figure:
            from facefit.render import save_png

            img = read_xwd(Path(os.environ["BENCH_STUDIO_FBDIR"]) / "Xvfb_screen0")
            on = np.argwhere(img.max(-1) > 0)
            (y0, x0), (y1, x1) = on.min(0), on.max(0) + 1
            save_png(args.figure, img[y0:y1, x0:x1])
            result["figure"] = args.figure
        print(json.dumps(result, indent=1), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
        app.post_to_main_thread(win.window, app.quit)
        time.sleep(10.0)
        os._exit(0)  # a quit posted while llvmpipe is busy can go unserved: the figures are out, end here

    def later():
        time.sleep(2.0)
        app.post_to_main_thread(win.window, measure)

    threading.Thread(target=later, daemon=True).start()
    app.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
