"""`facefit build-model INPUT --out MODEL`: the shape model from a registered database or a folder of fits."""
from __future__ import annotations

import sys


def add_arguments(parser) -> None:
    parser.add_argument("input", metavar="INPUT", help="a database after `facefit register`, or a folder whose "
                        "subfolders each hold a `facefit fit` output")
    parser.add_argument("--out", required=True, metavar="MODEL", help="model folder to write (replaced atomically)")


def run(args) -> int:
    from ..pipeline.cache import check_writable_folder
    from .common import model_config
    from .heads import load_fits
    from .shape_model import ShapeModel

    cfg = model_config()
    out = check_writable_folder(args.out, "build-model --out", marker="model.json", make=False)
    heads, ids, excluded = load_fits(args.input, cfg.min_confidence, progress=sys.stderr.isatty())
    for e in excluded:
        print(f"build-model: left out {e['id']}: {e['reason']}", file=sys.stderr)
    model = ShapeModel.build(heads, ids, cfg, excluded=excluded)
    model.save(out)
    parts = ", ".join(f"{n} {r.k} eigenmeshes ({100 * r.variance_kept:.1f}%)" for n, r in model.regions.items())
    print(f"{out}: {model.n_examples} fits ({len(excluded)} left out); {parts}; built in {model.info['build_seconds']:.2f} s")
    return 0
