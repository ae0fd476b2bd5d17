#!/usr/bin/env python3
"""A picture of a morph for docs/ears_and_morph.md: `count` of a `facefit morph` output's rendered frames
side by side (each frame_NNN.png holds the [morph] render_views), with t under each.

    python tools/figure_morph.py MORPH_DIR --count 5 --out docs/figures/morph_sequence.png
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("morph_dir")
    ap.add_argument("--count", type=int, default=5)
    ap.add_argument("--view", type=int, default=0, help="which of the frame's views (0: the first)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    import cv2
    import numpy as np

    from facefit.render import montage, save_png

    d = Path(args.morph_dir)
    n = json.loads((d / "morph.json").read_text())["frames"]
    picks = np.unique(np.round(np.linspace(0, n - 1, args.count)).astype(int))
    tiles, titles = [], []
    for i in picks:
        img = cv2.imread(str(d / f"frame_{i:03d}.png"))[..., ::-1]
        h = img.shape[0]
        views = img.shape[1] // h
        tiles.append(np.concatenate([img[:, v * h:(v + 1) * h] for v in range(views)], 0) if args.view < 0
                     else img[:, args.view * h:(args.view + 1) * h])
        titles.append(f"frame {i}: t = {i / (n - 1):.2f}")
    save_png(args.out, montage(tiles, len(tiles), titles))
    return 0


if __name__ == "__main__":
    sys.exit(main())
