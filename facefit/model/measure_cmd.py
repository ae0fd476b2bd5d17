"""`facefit measure HEAD --model MODEL [--out FILE]`: every catalogue measurement of one head."""
from __future__ import annotations

import json


def add_arguments(parser) -> None:
    parser.add_argument("head", metavar="HEAD", help="a `facefit fit` or `facefit synthesize` output folder, or a "
                        "PLY/OBJ mesh in the generic head's topology")
    parser.add_argument("--model", required=True, metavar="MODEL", help="model folder (or its model.json); its catalogue is measured")
    parser.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m"], help="units of a mesh HEAD "
                        "(default auto: the units the file declares, else detected from the head's size; a given "
                        "unit is checked against the size). The measurements are always in mm and degrees")
    parser.add_argument("--out", metavar="FILE", help="JSON file to write (default: stdout)")


def run(args) -> int:
    from pathlib import Path

    from ..errors import FacefitError
    from .heads import read_head
    from .shape_model import ShapeModel

    if args.out and Path(args.out).is_dir():
        raise FacefitError(f"--out {args.out} is a folder: give a file name")
    model = ShapeModel.load(args.model)
    head = read_head(args.head, args.units)
    values = model.measurer.as_dict(model.measure(head.model_vertices))
    doc = {"units": {"length": "mm", "angle": "deg"}, "measurements": values}
    if args.out:
        from ..pipeline.cache import atomic_write_json

        atomic_write_json(args.out, doc)
    else:
        from .common import print_result

        print_result(json.dumps(doc, indent=1))
    return 0
