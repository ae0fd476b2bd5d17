"""`facefit demo --out OUT`: the whole paper end to end on the embedded default data, results and pictures in OUT.

assets -> generic head picture -> make-db (simulated scans with ground truth) -> register (every
scan fitted) -> texture (every fit's full-head texture and ears, OUT/db/textures) -> build-model
(OUT/db/model) -> eigenmeshes (model-info's picture) -> mean texture -> synthesize (the average
head with the mean texture, and one person edited by a measurement with their own texture) ->
morph (two textured subjects) -> pictures -> summary (catalog counts, timings). The stages are
driven through their Python API (make_db, register_database, texture_database, ShapeModel,
synthesize_folder, morph); each is cached (the per-scan ones in the catalog, the others by a key
file in their folder), so a second run skips what is done.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .config import load_config, section
from .errors import FacefitError, check
from .pipeline.cache import (
    artifact_key,
    atomic_dir,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    check_writable_folder,
    is_complete,
    mark_complete,
)
from .pipeline.catalog import Catalog, stage_summary
from .pipeline.config import DemoConfig
from .pipeline.layout import DatabaseLayout
from .pipeline.stage import StageJob, run_stage


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output folder (database in OUT/db, pictures and summary in OUT)")
    p.add_argument("--n", type=int, default=None, help="number of simulated subjects (default: [demo] n_subjects)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: [pipeline] workers, 0 there: every CPU)")
    p.add_argument("--dask-scheduler", metavar="ADDRESS", default=None,
                   help="run the batch stages on a dask.distributed cluster at ADDRESS")
    p.add_argument("--resolution", choices=("full", "low"), default="full",
                   help="scan resolution of the simulated database (low: a small grid, for a quick look)")
    p.add_argument("--scanner", choices=("cylindrical", "structured-light"), default=None,
                   help="simulated scanner (default: [scanner] kind)")


def _note(msg: str) -> None:
    print(f"demo: {msg}", file=sys.stderr, flush=True)


def picture_generic_head(out: Path, size: int) -> Path:
    """OUT/generic_head.png: the generic head from three sides, its feature points drawn when annotated."""
    from .generic import load_generic_head
    from .render import montage, render, save_png

    head = load_generic_head()
    points = None
    try:
        fp = head.points("feature_points")
        points = {k: head.vertices[i] for k, i in fp.items()}
    except FacefitError:
        pass  # not annotated yet in this build
    views = ["front", "three_quarter", "left"]
    images = [render(head.mesh, v, size=(size, size), points=points) for v in views]
    return save_png(out / "generic_head.png", montage(images, titles=[f"generic head: {v}" for v in views]))


def _subject_view_transform(db: Path, scan_id: str, fit_npz: Path | None) -> np.ndarray:
    """4x4 taking scan coordinates to a head-like frame (face towards +z), for pictures only."""
    pose = DatabaseLayout(db).truth_dir(scan_id) / "pose.json"
    if pose.is_file():
        return np.linalg.inv(np.asarray(json.loads(pose.read_text())["scan_from_subject"], np.float64))
    if fit_npz is not None and fit_npz.is_file():
        T = np.load(fit_npz)["scan_from_head"]
        return np.linalg.inv(T)
    return np.eye(4)


def picture_scans_and_fits(db: Path, out: Path, scan_ids: list[str], size: int) -> Path | None:
    """OUT/scans_and_fits.png: per scan, the textured scan, its fitted generic head and the fit textured
    from the scan image through its per-vertex binding (grey: unbound), all in one view."""
    from .io import read_scan
    from .render import montage, render, save_png

    cat = Catalog(db)
    images, titles = [], []
    for sid in scan_ids:
        try:
            scan, _info = read_scan(cat.scan_path(sid))
        except (FacefitError, OSError) as exc:
            _note(f"no picture of {sid}: {exc}")
            continue
        fit_dir = DatabaseLayout(db).fit_dir(sid)
        T = _subject_view_transform(db, sid, fit_dir / "fit.npz")
        scan_h = scan.transformed(T)
        center, extent = scan_h.vertices.mean(0), 1.15 * float(np.ptp(scan_h.vertices, 0).max())
        images.append(render(scan_h, "three_quarter", size=(size, size), center=center, extent=extent))
        titles.append(f"{sid} scan")
        if (fit_dir / "fit.ply").is_file():
            fit, _ = read_scan(fit_dir / "fit.ply", units="mm")
            fit_h = fit.transformed(T).copy(vertex_colors=None, uv=None, texture=None)
            images.append(render(fit_h, "three_quarter", size=(size, size), center=center, extent=extent))
            titles.append(f"{sid} fit")
            # the fit resampled in the generic topology, textured from the scan's image through its binding
            uv = np.load(fit_dir / "fit.npz")["uv"] if (fit_dir / "fit.npz").is_file() else None
            textured = fit_h.copy(uv=uv, texture=scan.texture) if uv is not None and scan.texture is not None else fit_h
            images.append(render(textured, "three_quarter", size=(size, size), center=center, extent=extent,
                                 color=(0.6, 0.6, 0.6)))
            titles.append(f"{sid} fit, scan texture")
        else:
            images += [np.full((size, size, 3), 255, np.uint8)] * 2
            titles += [f"{sid}: no fit", ""]
    if not images:
        return None
    return save_png(out / "scans_and_fits.png", montage(images, columns=6, titles=titles))


def _head_views(folder: Path, views: list[str], size: int) -> list[np.ndarray]:
    """Renders (size, size, 3) uint8 of a textured head folder (texture / synthesize output) from each
    view, rigidly brought onto the generic head so that every head faces the camera alike."""
    from .generic import load_generic_head
    from .texture.morph import load_head, normalise_rigidly, render_textured

    generic = load_generic_head()
    head = load_head(folder)
    V = normalise_rigidly(head.vertices, generic.vertices)
    center = V.mean(0)
    extent = 1.1 * float(np.ptp(V, 0).max())
    if head.layout is None:  # no texture: shaded
        from .mesh import Mesh
        from .render import render

        return [render(Mesh(V, generic.faces), v, size=(size, size), center=center, extent=extent, smooth=True)
                for v in views]
    return [render_textured(V, generic.faces, head.layout, list(head.images), v, size, center, extent) for v in views]


def picture_heads(out_png: Path, heads: list[tuple[str, Path]], size: int, views=("front", "left"),
                  columns: int | None = None) -> Path | None:
    """A montage of textured heads [(title, folder)] each from the views; None when there are none."""
    from .render import montage, save_png

    tiles, titles = [], []
    for title, folder in heads:
        try:
            tiles += _head_views(folder, list(views), size)
        except (FacefitError, OSError) as exc:
            _note(f"no picture of {title}: {exc}")
            continue
        titles += [f"{title}: {v}" for v in views]
    if not tiles:
        return None
    return save_png(out_png, montage(tiles, columns=columns or min(len(tiles), 4 * len(views)), titles=titles))


def picture_morph(morph_dir: Path, out_png: Path, size: int) -> Path | None:
    """A montage of a morph's frames (the first view of each frame_NNN.png)."""
    import cv2

    from .io.images import read_image_rgb
    from .render import montage, save_png

    frames = sorted(morph_dir.glob("frame_[0-9][0-9][0-9].png"))
    tiles = []
    for f in frames:
        img = read_image_rgb(f)
        tile = np.ascontiguousarray(img[:, : img.shape[0]])  # frames are views side by side, each square
        tiles.append(cv2.resize(tile, (size, size), interpolation=cv2.INTER_AREA))
    if not tiles:
        return None
    titles = [f"frame {i}" + (" (A)" if i == 0 else " (B)" if i == len(tiles) - 1 else "") for i in range(len(tiles))]
    return save_png(out_png, montage(tiles, columns=len(tiles), titles=titles))


def build_model_job(job: StageJob) -> dict:
    """The shape model of a database's fits into job.artifact_dir (the build-model stage of the demo:
    `facefit build-model DB --out DB/model`). job.payload: {"db": path}. Returns the catalog metrics."""
    from .model.common import model_config
    from .model.heads import load_fits
    from .model.shape_model import ShapeModel

    cfg = model_config()
    heads, ids, excluded = load_fits(job.payload["db"], cfg.min_confidence, progress=False)
    for e in excluded:
        _note(f"build-model: left out {e['id']}: {e['reason']}")
    model = ShapeModel.build(heads, ids, cfg, excluded=excluded)
    model.save(job.artifact_dir)
    return {"fits": model.n_examples, "excluded": len(excluded),
            "eigenmeshes": {n: int(r.k) for n, r in model.regions.items()},
            "variance_kept": {n: round(float(r.variance_kept), 4) for n, r in model.regions.items()}}


def _cached_folder(folder: Path, key: str, make) -> str:
    """make(folder) unless folder already holds key (then 'cached'); the key goes in last ('made')."""
    if is_complete(folder, key):
        return "cached"
    make(folder)
    mark_complete(folder, key)
    return "made"


def _summary_markdown(summary: dict) -> str:
    lines = ["# facefit demo", "", f"database: `{summary['db']}`, {summary['n_requested']} subjects requested, "
             f"{summary['catalog'].get('scans', 0)} scans in the catalog, {summary['workers']} workers, "
             f"{summary.get('total_seconds', 0):.1f} s in all", "", "| stage | status | wall s | result |",
             "| --- | --- | --- | --- |"]
    for name, st in summary["stages"].items():
        lines.append(f"| {name} | {st.get('status', '')} | {st.get('seconds', 0):.1f} | {st.get('note', '')} |")
    lines += ["", "| catalog stage | counts | seconds per item (mean / max) |", "| --- | --- | --- |"]
    for name, st in summary["catalog"].get("stages", {}).items():
        secs = st.get("seconds")
        s = f"{secs['mean']:.2f} / {secs['max']:.2f}" if secs else "-"
        lines.append(f"| {name} | {', '.join(f'{k} {v}' for k, v in sorted(st['counts'].items()))} | {s} |")
        for sid, err in list(st.get("failures", {}).items())[:10]:
            lines.append(f"|  | {sid} failed: {err} | |")
    lines += ["", "pictures: " + ", ".join(f"`{p}`" for p in summary["pictures"])]
    if summary.get("outputs"):
        lines += ["", "outputs: " + ", ".join(f"{k} `{v}`" for k, v in summary["outputs"].items())]
    return "\n".join(lines) + "\n"


class _Skip(Exception):
    """A demo stage that cannot run because an earlier one gave it nothing (its note says why)."""


def run(args: argparse.Namespace) -> int:
    from .pipeline.executors import default_workers
    from .register.batch import register_database, summary_text
    from .synth.make_db import make_db

    cfg_all = load_config()
    cfg = section(cfg_all, "demo", DemoConfig)
    n = cfg.n_subjects if args.n is None else args.n
    check(n >= 1, f"--n {n} is not a positive number of subjects: give 1 or more")
    check(args.workers is None or args.workers >= 1, f"--workers {args.workers}: give 1 or more worker processes")
    out = check_writable_folder(Path(args.out).resolve(), "--out")
    db = DatabaseLayout(out / "db")
    workers = default_workers(args.workers)
    size = cfg.picture_size
    summary = {"db": str(db.root), "n_requested": n, "workers": workers, "stages": {}, "pictures": [], "outputs": {}}
    state: dict = {}
    t_start = time.perf_counter()

    def timed(name, fn):
        t0 = time.perf_counter()
        status = "ok"
        try:
            note = fn()
            if isinstance(note, tuple):
                status, note = note
        except _Skip as exc:
            status, note = "skipped", str(exc)
        except FacefitError as exc:
            status, note = "failed", str(exc)
        summary["stages"][name] = {"seconds": time.perf_counter() - t0, "status": status, "note": note or ""}
        _note(f"{name}: {status}: {note or 'done'} ({summary['stages'][name]['seconds']:.1f} s)")

    def picture(p: Path | None) -> str:
        if p is None:
            raise _Skip("nothing to draw")
        summary["pictures"].append(p.name)
        return p.name

    def assets():
        from .assets import ensure_assets

        return f"MakeHuman CC0 assets in {ensure_assets()}"

    def generic():
        return picture(picture_generic_head(out, size))

    def simulate():
        report = make_db(db.root, n, workers=workers, resolution=args.resolution, dask_scheduler=args.dask_scheduler,
                         scanner=args.scanner)
        failed = [r for r in report if "error" in r]
        for r in failed:
            _note(f"make-db: {r['id']}: {r['error']}")
        return f"{len(report) - len(failed)} scans in {db.root}" + (f", {len(failed)} failed" if failed else "")

    def register():
        result = register_database(db.root, workers=workers, dask_scheduler=args.dask_scheduler)
        print(summary_text(result))
        return f"{result.ok + result.cached}/{result.total} scans fitted"

    def texture():
        from .texture.batch import summary_text as texture_text
        from .texture.batch import texture_database

        result = texture_database(db.root, workers=workers, dask_scheduler=args.dask_scheduler, cfg=cfg_all)
        print(texture_text(result))
        done = [r for r in result.records if r.status in ("ok", "cached")]
        state["textured"] = {r.scan_id: r.key for r in done}
        summary["outputs"]["textures"] = str(db.textures)
        if not done:
            return "failed", f"0/{result.total} fits textured"
        return f"{len(done)}/{result.total} fits textured ({result.ok} made, {result.cached} cached)"

    def build_model():
        from .register.batch import annotation_files

        fit_dirs = sorted(p for p in db.fits.glob("*") if (p / "fit.npz").is_file() and not p.name.startswith("."))
        if not fit_dirs:
            raise _Skip("no fits")
        inputs = [p / f for p in fit_dirs for f in ("fit.npz", "report.json")] + annotation_files()
        key = artifact_key("build-model", inputs, {"model": cfg_all.get("model", {})})
        result = run_stage("build-model", Catalog(db.root), [StageJob("model", db.model, key, {"db": str(db.root)})],
                           build_model_job, workers=1)
        rec = result.records[0]
        if rec.status not in ("ok", "cached"):
            return "failed", rec.error or rec.status
        state["model_key"] = key
        summary["outputs"]["model"] = str(db.model)
        m = rec.metrics or {}
        regions = ", ".join(f"{r} {k}" for r, k in (m.get("eigenmeshes") or {}).items())
        return rec.status, f"{m.get('fits', '?')} fits ({m.get('excluded', '?')} left out); eigenmeshes {regions}"

    def need_model():
        if "model_key" not in state:
            raise _Skip("no shape model")
        from .model.shape_model import ShapeModel

        if "model" not in state:
            state["model"] = ShapeModel.load(db.model)
        return state["model"]

    def eigenmeshes():
        from .model.common import model_config
        from .model.info_cmd import export_eigenmeshes

        model = need_model()
        mcfg = model_config()
        folder = out / "eigenmeshes"
        status = _cached_folder(folder, state["model_key"],
                                lambda f: export_eigenmeshes(model, f, mcfg.export_sd, mcfg.export_components))
        atomic_write_bytes(out / "eigenmeshes.png", (folder / "eigenmeshes.png").read_bytes())
        summary["outputs"]["eigenmeshes"] = str(folder)
        return ("cached" if status == "cached" else "ok"), picture(out / "eigenmeshes.png")

    def mean_texture():
        from .render import save_png
        from .texture.mean import eye_file, mean_head_images

        textured = state.get("textured") or {}
        if not textured:
            raise _Skip("no textured fits")
        key = artifact_key("demo-mean-texture", sorted(f"{k}:{v}" for k, v in textured.items()), {})
        folder = out / "mean_texture"

        def make(f):
            images = mean_head_images([db.texture_dir(sid) for sid in textured])
            with atomic_dir(f) as tmp:
                save_png(tmp / "head_texture.png", images.skin)
                for side, image in images.eyes.items():
                    save_png(tmp / eye_file(side), image)

        status = _cached_folder(folder, key, make)
        state["mean_key"] = key
        summary["outputs"]["mean texture"] = str(folder / "head_texture.png")
        return ("cached" if status == "cached" else "ok"), f"mean of {len(textured)} textures"

    def synthesize():
        from .model.synthesize_cmd import synthesize_folder
        from .texture.mean import mean_head_images

        model = need_model()
        if "mean_key" not in state:
            raise _Skip("no mean texture")
        made, notes = [], []
        # the average head, with the database's mean texture
        avg = out / "synthesized" / "average"
        key = artifact_key("demo-synthesize", ["average", state["model_key"], state["mean_key"]], {})
        made.append(_cached_folder(avg, key, lambda f: synthesize_folder(
            model, f, {}, texture=mean_head_images([out / "mean_texture"]))))
        state["synthesized"] = [("average head, mean texture", avg)]
        # one person edited: a measurement scaled by [demo] edit_factor, within the database range
        start = next((sid for sid in model.example_ids if sid in state["textured"]), None)
        if start is None:
            notes.append("no textured person in the model to edit")
        else:
            j = model.index(cfg.edit_measurement)
            value = float(model.measure(_model_vertices(db.fit_dir(start)))[j])
            span = float(model.measurement_max[j] - model.measurement_min[j])
            target = min(value * cfg.edit_factor, float(model.measurement_max[j]) + 0.5 * model.config["range_margin"] * span)
            request = model.check_request({cfg.edit_measurement: target})
            edit = out / "synthesized" / f"{start}_edited"
            key = artifact_key("demo-synthesize", [start, state["model_key"], state["textured"][start],
                                                   json.dumps(request, sort_keys=True)], {})
            made.append(_cached_folder(edit, key, lambda f: synthesize_folder(
                model, f, request, start_path=db.fit_dir(start),
                texture=mean_head_images([db.texture_dir(start)]))))
            achieved = json.loads((edit / "measurements.json").read_text())["achieved"][cfg.edit_measurement]
            notes.append(f"{start} {cfg.edit_measurement} {value:.1f} -> {achieved:.1f} (asked {target:.1f})")
            state["synthesized"] += [(f"{start} as fitted", db.texture_dir(start)),
                                     (f"{start}, {cfg.edit_measurement} x{cfg.edit_factor:g}", edit)]
        summary["outputs"]["synthesized"] = str(out / "synthesized")
        status = "cached" if all(m == "cached" for m in made) else "ok"
        return status, f"{len(made)} heads: average; " + "; ".join(notes)

    def morph():
        from .texture.ears_config import MorphConfig
        from .texture.morph import morph as make_morph

        ids = list(state.get("textured") or {})
        if len(ids) < 2:
            raise _Skip("fewer than two textured fits")
        a, b = ids[0], ids[1]
        mcfg = section(cfg_all, "morph", MorphConfig)
        key = artifact_key("demo-morph", [state["textured"][a], state["textured"][b], str(cfg.morph_frames)],
                           {"morph": cfg_all.get("morph", {})})
        folder = out / "morph"
        status = _cached_folder(folder, key, lambda f: make_morph(db.texture_dir(a), db.texture_dir(b), cfg.morph_frames,
                                                                  f, mcfg))
        summary["outputs"]["morph"] = str(folder)
        state["morph"] = folder
        return ("cached" if status == "cached" else "ok"), f"{a} -> {b}, {cfg.morph_frames} frames"

    def pictures():
        ids = [s["scan_id"] for s in Catalog(db.root).scans()][: cfg.n_pictures]
        if not ids:
            raise _Skip("no scans")
        drawn = [picture_scans_and_fits(db.root, out, ids, size)]
        textured = list(state.get("textured") or {})[: cfg.n_textured_pictures]
        if textured:
            drawn.append(picture_heads(out / "textured_heads.png", [(s, db.texture_dir(s)) for s in textured], size))
        if state.get("synthesized"):
            drawn.append(picture_heads(out / "synthesized.png", state["synthesized"], size))
        if state.get("morph"):
            drawn.append(picture_morph(state["morph"], out / "morph.png", size))
        made = [picture(p) for p in drawn if p is not None]
        if not made:
            raise _Skip("nothing to draw")
        return ", ".join(made)

    timed("assets", assets)
    timed("generic head", generic)
    timed("make-db", simulate)
    timed("register", register)
    timed("texture", texture)
    timed("build-model", build_model)
    timed("eigenmeshes", eigenmeshes)
    timed("mean texture", mean_texture)
    timed("synthesize", synthesize)
    timed("morph", morph)
    timed("pictures", pictures)
    summary["total_seconds"] = time.perf_counter() - t_start
    summary["catalog"] = stage_summary(Catalog(db.root))
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.md", _summary_markdown(summary))
    print(_summary_markdown(summary))
    print(f"demo: results in {out}")
    failed = any(st.get("counts", {}).get("failed") for st in summary["catalog"].get("stages", {}).values())
    failed = failed or any(st["status"] == "failed" for st in summary["stages"].values())
    return 1 if failed else 0


def _model_vertices(fit_dir: Path) -> np.ndarray:
    """(n, 3) mm a fit's vertices in the model frame (model.heads.read_head)."""
    from .model.heads import read_head

    return read_head(fit_dir).model_vertices
