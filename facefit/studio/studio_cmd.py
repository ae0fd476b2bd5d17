"""`facefit studio MODEL [--start HEAD] [--texture SOURCE] [--params FILE] [--set NAME=VALUE ...]
[--correlated] [--no-refine] [--screenshot PNG]`: the anthropometric modelling window.

Sliders per measurement of the model (grouped by region), the head updated on every move
(ShapeModel.synthesize, as `facefit synthesize`), reset, correlated, start from the average or a
person, save the head / the settings, screenshots. With --screenshot the head (with the settings given)
is rendered headlessly into PNG and the command exits: no display needed."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import FacefitError


def add_arguments(parser) -> None:
    parser.add_argument("model", metavar="MODEL", help="model folder from `facefit build-model` (or its model.json)")
    parser.add_argument("--start", metavar="HEAD", help="edit this person: a `facefit fit`/`process` output folder, a "
                        "`facefit synthesize` output folder or a PLY/OBJ mesh in the generic topology (default: the "
                        "average head)")
    parser.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m"], help="units of a mesh --start")
    parser.add_argument("--texture", metavar="SOURCE", help="texture the head: a `facefit texture`/`process` output "
                        "folder (its skin and ear textures), mean:DB (the mean texture of DB/textures/*), or a folder "
                        "of textured heads (their mean)")
    parser.add_argument("--params", metavar="FILE", help="initial slider settings: a file the studio saved, or any "
                        "`facefit synthesize --params` file")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="an initial slider setting in the measurement's unit; repeat for more; wins over --params")
    parser.add_argument("--correlated", action="store_true", help="unset measurements follow the set ones as the "
                        "database's covariance predicts (the window's checkbox)")
    parser.add_argument("--no-refine", action="store_true", help="the paper's RBF alone, no refinement (faster "
                        "updates, requests met only roughly; the window's 'exact' checkbox)")
    parser.add_argument("--screenshot", metavar="PNG", help="render the head headlessly into PNG and exit (no window)")


def build_state(args, tc):
    """The StudioState of the command's arguments (inputs checked, the initial settings applied); tc:
    the [texture] section (TextureConfig) a --texture is laid out by."""
    from ..model.heads import read_head
    from ..model.shape_model import ShapeModel
    from ..model.synthesize_cmd import parse_sets, read_params
    from .state import StudioState, load_head_texture, read_params_settings

    read_params(args.params)  # a bad file is refused before the model loads
    sets = parse_sets(args.set)
    model = ShapeModel.load(args.model)
    start = read_head(args.start, args.units) if args.start else None
    texture = load_head_texture(args.texture, tc) if args.texture else None
    state = StudioState(model, start, texture, correlated=args.correlated, refine=not args.no_refine)
    params = {}
    if args.params:
        # the file's "correlated" holds unless --correlated; its "refine" is the window's alone (--no-refine here)
        got = read_params_settings(args.params, model, state.start_values, skip=sets)
        if got.correlated is not None and not args.correlated:
            state.correlated = got.correlated
        params = got.requests
        if got.uncontrolled:
            print(f"studio: --params: {len(got.uncontrolled)} measurements of features this model has no region for "
                  "left as they are", file=sys.stderr)
    if params or sets or state.correlated or not state.refine:
        state.set_many({**params, **sets})
    return state


def studio_config():
    """The [studio] section (StudioConfig)."""
    return studio_configs()[0]


def studio_configs():
    """(the [studio] section, the [texture] section): StudioConfig, TextureConfig of one load_config()."""
    from ..config import load_config, section
    from ..texture.head import texture_config
    from .config import StudioConfig

    cfg = load_config()
    return section(cfg, "studio", StudioConfig), texture_config(cfg)


def render_state(state, cfg):
    """(h, w, 3) uint8: the state's head rendered headlessly from cfg.view (legacy Visualizer through EGL)."""
    import numpy as np

    from ..generic import load_generic_head
    from . import scene as sc

    V = state.vertices
    meshes = sc.head_meshes(V, load_generic_head().faces, None if state.texture is None else state.texture.materials,
                            cfg.head_colour)
    centre = 0.5 * (V.min(0) + V.max(0))
    front, up = sc.camera_pose(centre, np.eye(3), cfg.view)
    return sc.render_headless([m for _n, m in meshes], cfg.screenshot_width, cfg.screenshot_height, centre, front, up,
                              zoom=cfg.screenshot_zoom, background=cfg.background)


def run(args) -> int:
    from .state import check_file_target

    cfg, tc = studio_configs()
    if args.screenshot:
        shot = Path(args.screenshot)
        if shot.suffix.lower() != ".png":
            raise FacefitError(f"--screenshot {shot}: give a .png file")
        check_file_target(shot, "--screenshot")
    else:
        from .gui import check_display

        check_display()
    state = build_state(args, tc)
    if args.screenshot:
        from ..render import save_png

        save_png(shot, render_state(state, cfg))
        print(f"{shot}: {state.start_label}, {len(state.requests)} measurements set; head in "
              f"{1000 * state.last_seconds:.1f} ms")
        return 0
    from .gui import open_window

    win = open_window(state, cfg, tc)
    print(f"studio: {len(state.sliders)} sliders over {', '.join(state.regions)}; start {state.start_label}",
          file=sys.stderr)
    win.app.run()
    return 0
