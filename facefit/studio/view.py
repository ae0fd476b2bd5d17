"""What `facefit view PATH` shows: a scan, a fit over its scan, a textured head, a synthesised head, or a
database's fits one after the other, each as named layers of legacy Open3D geometry that keys toggle.

`view_items(path)` finds what PATH is and returns loaders of ViewItems (a database's are loaded when
stepped to); the window (`run_window`) and the headless picture (`render_item`) draw the same layers."""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import FacefitError
from . import scene as sc


@dataclass
class Layer:
    """A toggled part of the view: name, the key that toggles it, geometries (legacy o3d), shown or not."""

    name: str
    key: str
    geometries: list
    visible: bool = True
    help: str = ""


@dataclass
class ViewItem:
    """One thing to look at: title, layers, centre (3,) and frame (3, 3) rows the head frame's x, y, z in
    the item's coordinates (the camera's front and up come from it), notes (what could not be shown)."""

    title: str
    layers: list
    centre: np.ndarray
    frame: np.ndarray
    notes: list = field(default_factory=list)

    def layer(self, name: str) -> Layer | None:
        return next((layer_ for layer_ in self.layers if layer_.name == name), None)

    def visible_geometries(self) -> list:
        return [g for layer_ in self.layers if layer_.visible for g in layer_.geometries]


def view_config():
    from ..config import load_config, section
    from .config import ViewConfig

    return section(load_config(), "view", ViewConfig)


def head_frame_of(vertices_mm: np.ndarray) -> np.ndarray:
    """(3, 3) rows the head frame's axes in the coordinates of a head in the generic topology (n, 3) mm."""
    from ..generic import load_generic_head
    from ..mesh import procrustes

    R = procrustes(np.asarray(vertices_mm, np.float64), load_generic_head().vertices)[:3, :3]
    return R / np.linalg.norm(R, axis=1, keepdims=True)


def _bbox_centre(points: np.ndarray) -> np.ndarray:
    P = np.asarray(points, np.float64)
    P = P[np.isfinite(P).all(1)]
    return 0.5 * (P.min(0) + P.max(0))


# -- the pieces ------------------------------------------------------------------------------------
def scan_geometry(mesh, cfg, as_points: bool = False):
    """Legacy geometry of a scan (facefit Mesh): a mesh with its texture, or its vertex colours, or plain;
    a point cloud when it has no faces or as_points (over a fit: where the scan's points show, the scan
    lies in front of the fit)."""
    if mesh.is_point_cloud or as_points:
        cols = mesh.vertex_colors
        if cols is None and mesh.uv is not None and mesh.texture is not None:
            from ..render import _sample_texture

            cols = _sample_texture(mesh.texture, np.nan_to_num(mesh.uv))
        if cols is None:
            cols = np.tile(np.asarray(cfg.scan_colour), (mesh.n_vertices, 1))
        return sc.point_cloud(mesh.vertices, cols)
    if mesh.uv is not None and mesh.texture is not None:
        return sc.textured_mesh(mesh.vertices, mesh.faces, np.nan_to_num(mesh.uv)[mesh.faces], mesh.texture)
    cols = mesh.vertex_colors if mesh.vertex_colors is not None else np.tile(np.asarray(cfg.scan_colour),
                                                                              (mesh.n_vertices, 1))
    return sc.triangle_mesh(mesh.vertices, mesh.faces, colours=cols)


def scan_item(path: Path, cfg, units: str = "auto") -> ViewItem:
    """A scan file: one layer, the scan."""
    from ..io import read_scan

    mesh, info = read_scan(path, units=units)
    kind = "points" if mesh.is_point_cloud else "mesh"
    layer = Layer("scan", "S", [scan_geometry(mesh, cfg)], True, f"the scan ({kind}, {mesh.n_vertices} vertices)")
    return ViewItem(f"scan {path}", [layer], _bbox_centre(mesh.vertices), np.eye(3))


def find_scan_of_fit(folder: Path) -> Path | None:
    """The scan a fit was made from: report.json's scan path (`facefit fit`), else the database's
    DB/scans/<id>/ scan when the fit is DB/fits/<id>."""
    import json

    from ..pipeline.layout import DatabaseLayout, scan_named_in_report

    try:
        report = json.loads((folder / "report.json").read_text())
    except (OSError, ValueError):
        report = {}
    named = scan_named_in_report(folder, report)
    if named is not None:
        return named
    if folder.parent.name == "fits":
        sd = DatabaseLayout(folder.parent.parent).scan_dir(folder.name)
        if sd.is_dir():
            scans = sorted(p for p in sd.iterdir() if p.stem == "scan" and p.suffix.lower() in (".obj", ".ply", ".off", ".stl"))
            if scans:
                return scans[0]
    return None


def landmark_layer(points: dict, cfg, scale_mm: float = 1.0) -> Layer:
    P = np.array([p for p in points.values() if np.all(np.isfinite(p))], np.float64).reshape(-1, 3)
    return Layer("landmarks", "L", [sc.spheres(P, cfg.landmark_radius_mm / scale_mm, cfg.landmark_colour)] if len(P) else [],
                 True, f"the {len(P)} landmarks as spheres")


def fit_item(folder: Path, cfg, scan_path: Path | None = None) -> ViewItem:
    """A fit folder: the fit coloured bound / unbound, the fit with its scan's texture, the scan, the landmarks."""
    from ..io import read_scan
    from ..register.fit import FitResult
    from ..texture.morph import fit_vertex_colors

    fit = FitResult.load(folder)
    V, F = fit.vertices, fit.faces
    bound = np.asarray(fit.bound, bool)
    cols = np.where(bound[:, None], np.asarray(cfg.bound_colour), np.asarray(cfg.unbound_colour))
    from ..mesh import vertex_normals

    N = vertex_normals(V, F)
    layers = [Layer("fit", "F", [sc.triangle_mesh(V, F, N, cols)], True,
                    f"the fit: {int(bound.sum())} vertices bound to the scan (blue), {int((~bound).sum())} not (orange)")]
    notes = []
    scan_path = scan_path or find_scan_of_fit(folder)
    scan = None
    if scan_path is None:
        notes.append("its scan was not found (give --scan)")
    else:
        try:
            scan, _ = read_scan(scan_path)
        except FacefitError as exc:
            notes.append(f"its scan {scan_path} could not be read ({exc})")
    if scan is not None and scan.texture is not None:
        ok = bound & np.isfinite(fit.uv).all(1)
        if ok.any():
            layers.append(Layer("texture", "T", [sc.triangle_mesh(V, F, N, fit_vertex_colors(fit, scan.texture))], False,
                                "the fit coloured from its scan's texture (unbound vertices filled)"))
    if scan is not None:
        layers.append(Layer("scan", "S", [scan_geometry(scan, cfg, as_points=True)], True,
                            f"the scan {scan_path.name} as points (shown where it lies in front of the fit)"))
    layers.append(landmark_layer(fit.landmarks, cfg))
    conf = (fit.report.get("confidence") or {}) if isinstance(fit.report.get("confidence"), dict) else {}
    title = f"fit {folder.name}" + (f" (confidence {conf['value']:.2f})" if "value" in conf else "")
    return ViewItem(title, layers, _bbox_centre(V), head_frame_of(V), notes)


def textured_item(folder: Path, cfg) -> ViewItem:
    """A `facefit texture`/`process`/`synthesize --texture` folder: its head.obj with every material (skin,
    ears), and its landmarks when the folder has them (process, synthesize)."""
    from ..io.units import UNIT_SCALE_MM
    from ..texture.export import read_textured_obj

    th = read_textured_obj(folder / "head.obj")
    scale = UNIT_SCALE_MM.get(th.units or "mm", 1.0)
    from ..mesh import vertex_normals

    N = vertex_normals(th.vertices, th.faces)
    geoms = []
    for k, name in enumerate(th.materials):
        f = np.flatnonzero(th.face_material == k)
        if len(f) and name in th.images:
            geoms.append(sc.textured_mesh(th.vertices, th.faces[f], th.face_uv[f], th.images[name], N))
    rest = np.flatnonzero(~np.isin(th.face_material, [k for k, n in enumerate(th.materials) if n in th.images]))
    if len(rest):
        geoms.append(sc.triangle_mesh(th.vertices, th.faces[rest], N,
                                      np.tile(np.asarray(cfg.head_colour), (len(th.vertices), 1))))
    layers = [Layer("head", "F", geoms, True, f"the textured head ({', '.join(th.materials)})")]
    lm = _folder_landmarks(folder, scale)
    if lm:
        layers.append(landmark_layer(lm, cfg, scale))
    frame = head_frame_of(th.vertices * scale) if len(th.vertices) == _generic_n() else np.eye(3)
    return ViewItem(f"textured head {folder.name}", layers, _bbox_centre(th.vertices), frame)


def head_item(folder: Path, cfg) -> ViewItem:
    """A `facefit synthesize` folder without texture: head.ply (its vertex colours if any) and landmarks."""
    from ..io import read_scan

    mesh, info = read_scan(folder / "head.ply")
    cols = mesh.vertex_colors if mesh.vertex_colors is not None else np.tile(np.asarray(cfg.head_colour),
                                                                              (mesh.n_vertices, 1))
    layers = [Layer("head", "F", [sc.triangle_mesh(mesh.vertices, mesh.faces, colours=cols)], True, "the head")]
    lm = _folder_landmarks(folder, 1.0, to_mm=True)
    if lm:
        layers.append(landmark_layer(lm, cfg))
    frame = head_frame_of(mesh.vertices) if mesh.n_vertices == _generic_n() else np.eye(3)
    return ViewItem(f"head {folder.name}", layers, _bbox_centre(mesh.vertices), frame)


def _generic_n() -> int:
    from ..generic import load_generic_head

    return load_generic_head().n_vertices


def _folder_landmarks(folder: Path, scale_mm: float, to_mm: bool = False) -> dict:
    """{name: (3,)} of folder/landmarks.json in the folder's units (to_mm: in mm), or {}."""
    from ..io import read_landmarks

    p = folder / "landmarks.json"
    if not p.is_file():
        return {}
    try:
        lm, units = read_landmarks(p)
    except FacefitError:
        return {}
    if not to_mm:
        return {k: np.asarray(v) / scale_mm for k, v in lm.items()}
    return {k: np.asarray(v) for k, v in lm.items()}


# -- what PATH is --------------------------------------------------------------------------------------
def view_items(path: str | Path, cfg, scan: str | None = None, units: str = "auto") -> tuple[str, list[tuple[str, Callable]]]:
    """(kind, [(label, loader)]) for PATH: "scan", "fit", "textured", "head" or "database" (one loader per
    fit, else per scan); each loader returns a ViewItem. FacefitError for anything else."""
    from ..pipeline.layout import DatabaseLayout

    p = Path(path)
    if not p.exists():
        raise FacefitError(f"{p} not found: give a scan file, a fit/texture/synthesize folder or a database")
    if p.is_file():
        return "scan", [(p.name, lambda: scan_item(p, cfg, units))]
    sp = Path(scan) if scan else None
    if sp is not None and not sp.is_file():
        raise FacefitError(f"--scan {sp} not found: give the scan file the fit was made from")
    if (p / "fit.npz").is_file():
        items = [(p.name, lambda: fit_item(p, cfg, sp))]
        if (p / "head.obj").is_file():  # a `process` output: the textured head as a second item
            items.append((f"{p.name} textured", lambda: textured_item(p, cfg)))
        return "fit", items
    if (p / "head.obj").is_file():
        return "textured", [(p.name, lambda: textured_item(p, cfg))]
    if (p / "head.ply").is_file():
        return "head", [(p.name, lambda: head_item(p, cfg))]
    if (p / "model.json").is_file():
        raise FacefitError(f"{p} is a shape model: open it with `facefit studio {p}`")
    layout = DatabaseLayout(p)
    if layout.fits.is_dir():
        fits = sorted(q for q in layout.fits.iterdir() if (q / "fit.npz").is_file())
        if fits:
            return "database", [(q.name, lambda q=q: fit_item(q, cfg)) for q in fits]
    if layout.scans.is_dir():
        scans = sorted(f for q in layout.scans.iterdir() if q.is_dir() for f in q.iterdir()
                       if f.stem == "scan" and f.suffix.lower() in (".obj", ".ply", ".off", ".stl"))
        if scans:
            return "database", [(f.parent.name, lambda f=f: scan_item(f, cfg)) for f in scans]
    raise FacefitError(f"{p} holds no scan, fit (fit.npz), textured head (head.obj), head (head.ply) or database "
                       "(fits/, scans/): give one of those")


def set_visible(item: ViewItem, names: list[str] | None) -> None:
    """Show exactly the layers named (None: leave the defaults); an unknown name is an error."""
    if names is None:
        return
    known = [layer_.name for layer_ in item.layers]
    for n in names:
        if n not in known:
            raise FacefitError(f"layer '{n}' is not in this view: it has {', '.join(known)}")
    for layer_ in item.layers:
        layer_.visible = layer_.name in names


def camera_of(item: ViewItem, view: str) -> tuple[np.ndarray, np.ndarray]:
    return sc.camera_pose(item.centre, item.frame, view)


def render_item(item: ViewItem, cfg) -> np.ndarray:
    """(h, w, 3) uint8: the item's visible layers rendered headlessly (EGL) from cfg.view."""
    front, up = camera_of(item, cfg.view)
    geoms = item.visible_geometries()
    if not geoms:
        raise FacefitError(f"nothing to draw: every layer of {item.title} is hidden")
    return sc.render_headless(geoms, cfg.screenshot_width, cfg.screenshot_height, item.centre, front, up, cfg.zoom,
                              cfg.background, cfg.point_size)


def describe(item: ViewItem) -> str:
    lines = [item.title] + [f"  [{layer_.key}] {layer_.name}: {layer_.help}{'' if layer_.visible else ' (hidden)'}"
                            for layer_ in item.layers]
    lines += [f"  note: {n}" for n in item.notes]
    return "\n".join(lines)


def run_window(items: list[tuple[str, Callable]], cfg, layers: list[str] | None = None) -> None:
    """The interactive viewer (legacy Open3D VisualizerWithKeyCallback): the layers' keys toggle them, N and B
    step to the next / previous item (a database's fits), H prints the keys, Q or Esc closes."""
    import open3d as o3d

    vis = o3d.visualization.VisualizerWithKeyCallback()
    if not vis.create_window(window_name="facefit view", width=cfg.window_width, height=cfg.window_height):
        raise FacefitError("Open3D could not open a window: run on a display or under xvfb-run, or give --screenshot")
    state = {"index": 0, "item": None}

    def show(index: int, first: bool = False) -> None:
        old = state["item"]
        if old is not None:
            for g in old.visible_geometries():
                vis.remove_geometry(g, reset_bounding_box=False)
        label, load = items[index]
        try:
            item = load()
        except FacefitError as exc:
            print(f"view: {label}: {exc}", file=sys.stderr)
            return
        if first:
            set_visible(item, layers)
        elif old is not None:  # keep what the user toggled where the new item has that layer
            shown = {layer_.name: layer_.visible for layer_ in old.layers}
            for layer_ in item.layers:
                layer_.visible = shown.get(layer_.name, layer_.visible)
        for g in item.visible_geometries():
            vis.add_geometry(g, reset_bounding_box=first)
        state["index"], state["item"] = index, item
        if first:
            ctl = vis.get_view_control()
            front, up = camera_of(item, cfg.view)
            ctl.set_lookat(item.centre)
            ctl.set_front(front)
            ctl.set_up(up)
            ctl.set_zoom(cfg.zoom)
        print(f"view: [{index + 1}/{len(items)}] {describe(item)}", flush=True)

    def toggle(name: str):
        def cb(v) -> bool:
            item = state["item"]
            layer = item.layer(name) if item else None
            if layer is None:
                return False
            layer.visible = not layer.visible
            for g in layer.geometries:
                (vis.add_geometry if layer.visible else vis.remove_geometry)(g, reset_bounding_box=False)
            print(f"view: {name} {'shown' if layer.visible else 'hidden'}", flush=True)
            return True
        return cb

    def step(d: int):
        def cb(v) -> bool:
            if len(items) > 1:
                show((state["index"] + d) % len(items))
            return True
        return cb

    def help_cb(v) -> bool:
        print(describe(state["item"]) + "\n  [N] next  [B] previous  [H] these keys  [Q] quit", flush=True)
        return True

    show(0, first=True)
    opt = vis.get_render_option()
    opt.background_color = np.asarray(cfg.background[:3], np.float64)
    opt.mesh_show_back_face = True
    opt.point_size = float(cfg.point_size)
    opt.mesh_shade_option = o3d.visualization.MeshShadeOption.Color  # smooth shading from the vertex normals
    for key, names in (("F", ("fit", "head")), ("T", ("texture",)), ("S", ("scan",)), ("L", ("landmarks",))):
        def cb(v, names=names) -> bool:
            item = state["item"]
            for n in names:
                if item and item.layer(n) is not None:
                    return toggle(n)(v)
            return False
        vis.register_key_callback(ord(key), cb)
    vis.register_key_callback(ord("N"), step(1))
    vis.register_key_callback(ord("B"), step(-1))
    vis.register_key_callback(ord("H"), help_cb)
    vis.run()
    vis.destroy_window()
