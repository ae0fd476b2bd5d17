"""`facefit model-info MODEL [--json] [--export-eigenmeshes DIR]`: what a shape model holds."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def add_arguments(parser) -> None:
    parser.add_argument("model", metavar="MODEL", help="model folder from `facefit build-model` (or its model.json)")
    parser.add_argument("--json", action="store_true", help="machine-readable summary on stdout")
    parser.add_argument("--export-eigenmeshes", metavar="DIR", help="write each region's mean and mean +- 3 "
                        "([model] export_sd) standard deviations per component as PLY meshes (mm, the model's frame), "
                        "and eigenmeshes.png (the paper's Fig. 7)")


def region_submesh(region_vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(f, 3) faces (renumbered into region_vertices (n_F,)) of the generic faces with every corner in the region."""
    lut = np.full(faces.max() + 1, -1, np.int64)
    lut[region_vertices] = np.arange(len(region_vertices))
    f = lut[faces]
    return f[(f >= 0).all(1)]


def eigenmesh_head(model, region: str, component: int, sd: float) -> np.ndarray:
    """(n, 3) the average head with one region moved sd standard deviations along one eigenmesh, blended (Eq. 13)."""
    reg = model.regions[region]
    d = (sd * np.sqrt(reg.eigenvalues[component]) * reg.basis[component]).reshape(-1, 3)
    return model.mean_head + reg.blend.weight[:, None] * d[reg.blend.nearest]


def export_eigenmeshes(model, out: Path, sd: float, n_picture: int) -> Path:
    """Region meshes (PLY, mm, model frame) and eigenmeshes.png into out (written atomically as a folder)."""
    from ..generic import load_generic_head
    from ..io import write_mesh
    from ..mesh import Mesh
    from ..pipeline.cache import atomic_dir
    from ..render import montage, render, save_png

    head = load_generic_head()
    with atomic_dir(out) as tmp:
        tiles, titles = [], []
        for name, reg in model.regions.items():
            faces = region_submesh(reg.vertices, head.faces)
            (tmp / name).mkdir()
            write_mesh(tmp / name / "mean.ply", Mesh(reg.mean, faces))
            for j in range(reg.k):
                step = sd * np.sqrt(reg.eigenvalues[j]) * reg.basis[j]
                for sign, tag in ((-1, "minus"), (1, "plus")):
                    write_mesh(tmp / name / f"pc{j + 1:02d}_{tag}{sd:g}sd.ply", Mesh(reg.shape(np.zeros(reg.k)) +
                                                                                    sign * step.reshape(-1, 3), faces))
            # the front for eyes and mouth; a three-quarter view for the nose and the chin, whose shapes show in profile
            P = reg.mean
            centre = P.mean(0)
            extent = float(np.clip(1.3 * np.ptp(P[:, :2], axis=0).max(), 90.0, 140.0))
            view = np.array([0.6, 0.05, 0.8]) if name in ("nose", "chin") else "front"
            for j in range(min(n_picture, reg.k)):
                for s in (-sd, 0.0, sd):
                    V = eigenmesh_head(model, name, j, s)
                    tiles.append(render(Mesh(V, head.faces), view=view, size=(220, 220), center=centre, extent=extent,
                                        smooth=True))
                    titles.append(f"{name} {j + 1}: {s:+g} sd" if s else f"{name} {j + 1}: mean")
        save_png(tmp / "eigenmeshes.png", montage(tiles, columns=3 * n_picture, titles=titles))
    return out


def run(args) -> int:
    from ..pipeline.cache import check_writable_folder
    from .common import model_config, print_result
    from .shape_model import ShapeModel

    if args.export_eigenmeshes:
        check_writable_folder(args.export_eigenmeshes, "--export-eigenmeshes", marker="eigenmeshes.png", make=False)
    model = ShapeModel.load(args.model)
    summary = model.summary()
    if args.export_eigenmeshes:
        cfg = model_config()
        export_eigenmeshes(model, Path(args.export_eigenmeshes), cfg.export_sd, cfg.export_components)
    if args.json:
        print_result(json.dumps({"regions": summary["regions"], "measurements": summary["measurements"],
                                 "examples": summary["examples"], "excluded": summary["excluded"],
                                 "excluded_fits": model.excluded}, indent=1))
        return 0
    lines = [f"{args.model}: {summary['examples']} fits ({summary['excluded']} left out), generic head "
             f"{summary['generic_head']}"]
    lines += [f"  left out {e.get('id')}: {e.get('reason')}" for e in model.excluded]
    for name, r in summary["regions"].items():
        lines.append(f"  {name:6s} {r['vertices']:5d} vertices  {r['eigenmeshes']:3d} of {r['components_all']} "
                     f"eigenmeshes  {100 * r['variance_kept']:.1f}% of the variance  {len(r['measurements'])} measurements")
    lines.append(f"  {'measurement':36s} {'type':12s} {'landmarks':16s} {'min':>8s} {'max':>8s}")
    for n, m in summary["measurements"].items():
        lines.append(f"  {n:36s} {m['type']:12s} {'-'.join(m['landmarks']):16s} {m['min']:8.2f} {m['max']:8.2f} "
                     f"{m['unit']}")
    if args.export_eigenmeshes:
        lines.append(f"eigenmeshes written to {args.export_eigenmeshes}")
    print_result("\n".join(lines))
    return 0
