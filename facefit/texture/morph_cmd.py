"""`facefit morph A B --frames N --out DIR`: geometry and texture blended between two heads.

A and B: `facefit fit`, `facefit process` / `texture` or `facefit synthesize` output folders (any mix).
Writes DIR/frame_000.obj .. (each with .mtl and PNG textures; frame 0 is A, frame N-1 is B),
DIR/frame_000.png .. (renders), DIR/morph.gif (and/or morph.mp4) and DIR/morph.json."""
from __future__ import annotations

import sys


def add_arguments(parser) -> None:
    parser.add_argument("a", help="head A: a fit, process/texture or synthesize output folder")
    parser.add_argument("b", help="head B: a fit, process/texture or synthesize output folder")
    parser.add_argument("--frames", type=int, default=10, help="number of frames, A and B included (default 10, at least 2)")
    parser.add_argument("--out", required=True, help="output folder (written whole or not at all)")
    parser.add_argument("--video", choices=["gif", "mp4", "both"], help="animation format (default: [morph] video)")
    parser.add_argument("--no-render", action="store_true", help="write the OBJ frames only (no PNG renders or animation)")


def run(args) -> int:
    from ..config import load_config, section
    from .ears_config import MorphConfig
    from .morph import morph

    cfg = section(load_config(), "morph", MorphConfig)
    rep = morph(args.a, args.b, args.frames, args.out, cfg, video=args.video, render_frames=not args.no_render)
    print(f"morph {args.a} -> {args.b}: {rep['frames']} frames ({rep['a']['kind']} -> {rep['b']['kind']}, "
          f"layout {rep['layout']}) in {rep['seconds']['total']:.2f} s -> {args.out}", file=sys.stderr)
    return 0
