"""The studio window (Open3D gui): the head in a 3D view and a panel of sliders, a thin layer over
studio.state.StudioState. Every handler is a method (on_slider, on_reset, ...) that tests call directly.

Open3D's gui runs Filament on Vulkan (libvulkan1 + mesa-vulkan-drivers: llvmpipe without a GPU) and needs
an X server (Xvfb will do). Handlers run on the gui's main thread; other threads go through
`app.post_to_main_thread`."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from ..errors import FacefitError
from . import scene as sc


class StudioWindow:
    """The window over a StudioState (state), configured by a StudioConfig (cfg). `update_seconds` holds,
    per head update, the time from the handler's start to the new geometry being in the scene."""

    def __init__(self, state, cfg, tc, title: str = "facefit studio"):
        import open3d.visualization.gui as gui
        import open3d.visualization.rendering as rendering

        from ..generic import load_generic_head

        self.gui, self.rendering = gui, rendering
        self.state, self.cfg, self.tc = state, cfg, tc
        self.faces = load_generic_head().faces
        self.app = gui.Application.instance
        self.window = self.app.create_window(title, cfg.window_width, cfg.window_height)
        self.update_seconds: list[float] = []
        self.synth_seconds: list[float] = []
        self.messages: list[str] = []
        self._refreshing = False
        self._shown: dict[str, float] = {}  # the value each slider was last set to by the panel
        self._generation = 0  # slider moves so far: a settle timer acts only if no move came after it
        self.settle_seconds: list[float] = []

        w = self.window
        em = w.theme.font_size
        self.scene_widget = gui.SceneWidget()
        self.scene_widget.scene = rendering.Open3DScene(w.renderer)
        self.scene_widget.scene.set_background(list(cfg.background))
        self.meshes = sc.head_meshes(state.vertices, self.faces, self._materials(), cfg.head_colour, v_down=False)
        self.mesh_materials = [self._material_record(m) for _n, m in self.meshes]
        self._add_head()
        self._setup_camera()

        self.panel = gui.ScrollableVert(0.25 * em, gui.Margins(0.5 * em, 0.5 * em, 0.5 * em, 0.5 * em))
        self._build_panel(em)
        w.add_child(self.scene_widget)
        w.add_child(self.panel)
        w.set_on_layout(self._on_layout)
        w.set_on_close(self._on_close)

    # -- scene ---------------------------------------------------------------------------------------
    def _materials(self):
        return None if self.state.texture is None else self.state.texture.materials

    def _material_record(self, mesh):
        mat = self.rendering.MaterialRecord()
        mat.shader = "defaultLit"
        if mesh.has_textures():
            import open3d as o3d

            # a new Image: the mesh's own list element cannot be handed over (pybind11 holder)
            mat.albedo_img = o3d.geometry.Image(np.ascontiguousarray(np.asarray(mesh.textures[0])))
        return mat

    def _add_head(self) -> None:
        s = self.scene_widget.scene
        for (name, mesh), mat in zip(self.meshes, self.mesh_materials):
            if s.has_geometry(name):
                s.remove_geometry(name)
            s.add_geometry(name, mesh, mat)

    def _setup_camera(self) -> None:
        V = self.state.vertices
        centre = 0.5 * (V.min(0) + V.max(0))
        front, up = sc.camera_pose(centre, np.eye(3), self.cfg.view)
        bbox = self.scene_widget.scene.bounding_box
        self.scene_widget.setup_camera(self.cfg.camera_fov_deg, bbox, centre.astype(np.float32))
        eye = centre + self.cfg.camera_distance_mm * front
        self.scene_widget.look_at(centre.astype(np.float32), eye.astype(np.float32), up.astype(np.float32))

    def update_head(self, t0: float | None = None) -> None:
        """Put the state's current head into the scene; records the time since t0 (the handler's start)."""
        sc.move_vertices(self.meshes, self.state.vertices, self.faces)
        self._add_head()
        if t0 is not None:
            self.update_seconds.append(time.perf_counter() - t0)
            self.synth_seconds.append(self.state.last_seconds)
        self._refresh_panel()

    # -- panel ---------------------------------------------------------------------------------------
    def _build_panel(self, em: float) -> None:
        gui, st = self.gui, self.state
        p = self.panel
        p.add_child(gui.Label(f"Model: {st.model.n_examples} fits, {len(st.sliders)} measurements"))
        self.start_label = gui.Label(f"Start: {st.start_label}")
        p.add_child(self.start_label)
        row = gui.Horiz(0.25 * em)
        self.start_combo = gui.Combobox()
        self.start_combo.add_item("average head")
        self._starts = [None]
        if st.start is not None:
            self.start_combo.add_item(st.start_label)
            self._starts.append(st.start)
            self.start_combo.selected_index = 1
        self.start_combo.set_on_selection_changed(self.on_start_selected)
        row.add_child(self.start_combo)
        b = gui.Button("Open person...")
        b.set_on_clicked(self.on_open_person)
        row.add_child(b)
        p.add_child(row)
        self.correlated_box = gui.Checkbox("correlated (unset measurements follow the database)")
        self.correlated_box.checked = st.correlated
        self.correlated_box.set_on_checked(self.on_correlated)
        p.add_child(self.correlated_box)
        self.refine_box = gui.Checkbox("exact (refine to the requested values; off: the paper's RBF alone, faster)")
        self.refine_box.checked = st.refine
        self.refine_box.set_on_checked(self.on_refine)
        p.add_child(self.refine_box)
        row = gui.Horiz(0.25 * em)
        for text, fn in (("Reset all", lambda: self.on_reset(None)), ("Save head...", self.on_save_head_dialog),
                         ("Screenshot...", self.on_screenshot_dialog)):
            b = gui.Button(text)
            b.set_on_clicked(fn)
            row.add_child(b)
        p.add_child(row)
        row = gui.Horiz(0.25 * em)
        for text, fn in (("Save settings...", self.on_save_params_dialog), ("Load settings...", self.on_load_params_dialog)):
            b = gui.Button(text)
            b.set_on_clicked(fn)
            row.add_child(b)
        p.add_child(row)
        self.status = gui.Label("")
        p.add_child(self.status)
        self.sliders: dict[str, object] = {}
        self.value_labels: dict[str, object] = {}
        self.region_panels: dict[str, object] = {}
        for region in st.regions:
            box = gui.CollapsableVert(f"{region} ({len(st.sliders_of(region))})", 0.25 * em,
                                      gui.Margins(0.5 * em, 0, 0, 0))
            b = gui.Button(f"Reset {region}")
            b.set_on_clicked(lambda r=region: self.on_reset(r))
            box.add_child(b)
            for spec in st.sliders_of(region):
                vl = gui.Label(self._label(spec))  # the slider draws its own value; a set one is marked in its label
                vl.tooltip = spec.name
                box.add_child(vl)
                s = gui.Slider(gui.Slider.DOUBLE)
                s.set_limits(spec.lo, spec.hi)
                s.tooltip = f"{spec.name}: database range {spec.lo:.2f} - {spec.hi:.2f} {spec.unit}"
                s.set_on_value_changed(lambda v, n=spec.name: self.on_slider(n, v))
                box.add_child(s)
                self.sliders[spec.name] = s
                self.value_labels[spec.name] = vl
            box.set_is_open(region == st.regions[0])
            self.region_panels[region] = box
            p.add_child(box)
        self._refresh_panel()

    def _label(self, spec, requested: bool = False) -> str:
        """A slider's label, wrapped to the panel's width (about 2 characters per font height), "* " when set."""
        import textwrap

        return "\n".join(textwrap.wrap(("* " if requested else "") + spec.label, int(1.8 * self.cfg.panel_width_em)))

    def _refresh_panel(self) -> None:
        """Every slider at the current head's value (setting double_value does not call the handler)."""
        st = self.state
        self._refreshing = True
        try:
            for spec in st.sliders:
                v = st.value(spec.name)
                self._shown[spec.name] = float(np.clip(v, spec.lo, spec.hi))
                self.sliders[spec.name].double_value = self._shown[spec.name]
                self.value_labels[spec.name].text = self._label(spec, spec.name in st.requests)
            self.start_label.text = f"Start: {st.start_label}"
            self.correlated_box.checked = st.correlated
            self.refine_box.checked = st.refine
            syn = st.synthesis
            gave = [r for r, g in syn.gave_way.items() if g]
            text = (f"{len(st.requests)} set{'' if st.exact else ' (preview: exact on release)'}; head in {1000 * (self.update_seconds[-1] if self.update_seconds else st.last_seconds):.0f} ms"
                    + (f"; bound gave way: {', '.join(gave)}" if gave else ""))
            if self.messages:
                text += f"\n{self.messages[-1]}"
            self.status.text = text
        finally:
            self._refreshing = False
        self.window.post_redraw()

    def _on_layout(self, ctx) -> None:
        r = self.window.content_rect
        pw = min(int(self.cfg.panel_width_em * self.window.theme.font_size), r.width // 2)
        self.scene_widget.frame = self.gui.Rect(r.x, r.y, r.width - pw, r.height)
        self.panel.frame = self.gui.Rect(r.get_right() - pw, r.y, pw, r.height)

    def _on_close(self) -> bool:
        if self.update_seconds:
            u = np.asarray(self.update_seconds) * 1000
            print(f"studio: {len(u)} head updates, handler to new geometry median {np.median(u):.1f} ms "
                  f"(max {u.max():.1f} ms)", file=sys.stderr)
        return True

    def _note(self, text: str) -> None:
        self.messages.append(text)
        print(f"studio: {text}", file=sys.stderr)
        self._refresh_panel()

    # -- handlers ------------------------------------------------------------------------------------
    def on_slider(self, name: str, value: float) -> None:
        shown = self._shown.get(name)
        if self._refreshing or (shown is not None and abs(value - shown) <= 1e-5 * max(1.0, abs(shown))):
            # a slider drawn for the first time reports the value the panel set, rounded to float32: no move
            return
        t0 = time.perf_counter()
        preview = self.state.refine and self.cfg.settle_seconds > 0
        try:
            self.state.set(name, value, preview=preview)
        except FacefitError as exc:
            self._note(str(exc))
            return
        self.update_head(t0)
        if preview:
            self._schedule_settle()

    def _schedule_settle(self) -> None:
        """After [studio] settle_seconds without another move, the exact (refined) head replaces the preview."""
        import threading

        self._generation += 1
        generation = self._generation

        def fire() -> None:
            self.app.post_to_main_thread(self.window, lambda: self.settle(generation))

        timer = threading.Timer(self.cfg.settle_seconds, fire)
        timer.daemon = True
        timer.start()

    def settle(self, generation: int | None = None) -> None:
        """Replace a preview head by the exact one (skipped when a newer move has come since: generation)."""
        if (generation is not None and generation != self._generation) or self.state.exact:
            return
        t0 = time.perf_counter()
        self.state.apply()
        self.update_head(None)
        self.settle_seconds.append(time.perf_counter() - t0)

    def on_reset(self, region: str | None) -> None:
        t0 = time.perf_counter()
        self.state.reset(region)
        self.update_head(t0)

    def on_correlated(self, checked: bool) -> None:
        if self._refreshing:
            return
        t0 = time.perf_counter()
        self.state.set_correlated(checked)
        self.update_head(t0)

    def on_refine(self, checked: bool) -> None:
        if self._refreshing:
            return
        t0 = time.perf_counter()
        self.state.set_refine(checked)
        self.update_head(t0)

    def on_start_selected(self, _text: str, index: int) -> None:
        t0 = time.perf_counter()
        self.state.set_start(self._starts[index])
        self.update_head(t0)

    def open_person(self, path: str) -> None:
        """Start from the head at path (a fit or synthesize folder, a file in one, or a mesh of the generic topology)."""
        from ..model.heads import read_head

        p = Path(path)
        if p.is_file() and p.suffix.lower() in (".npz", ".json"):
            p = p.parent
        try:
            head = read_head(p)
        except FacefitError as exc:
            self._note(str(exc))
            return
        self._starts.append(head)
        self.start_combo.add_item(Path(head.source).name)
        self.start_combo.selected_index = len(self._starts) - 1
        self.on_start_selected("", len(self._starts) - 1)

    def save_head(self, path: str) -> None:
        from .state import grey_texture

        try:
            out = self.state.save_head(path, grey=grey_texture(self.cfg.head_colour, self.cfg.grey_texture_size,
                                                                self.tc))
        except FacefitError as exc:
            self._note(str(exc))
            return
        self._note(f"saved the head in {out}")

    def save_params(self, path: str) -> None:
        try:
            self._note(f"saved the settings in {self.state.save_params(path)}")
        except FacefitError as exc:
            self._note(str(exc))

    def load_params(self, path: str) -> None:
        t0 = time.perf_counter()
        try:
            req = self.state.load_params(path)
        except FacefitError as exc:
            self._note(str(exc))
            return
        self.update_head(t0)
        self._note(f"loaded {len(req)} settings from {path}")

    def screenshot(self, path: str, done=None) -> None:
        """Render the 3D view into the PNG at path (asynchronously: Filament calls back on a later frame);
        done(path) is called once it is written."""
        from ..render import save_png

        def on_image(image) -> None:
            save_png(path, np.asarray(image)[..., :3])
            self._note(f"screenshot {path}")
            if done is not None:
                done(path)

        self.scene_widget.scene.scene.render_to_image(on_image)

    # -- file dialogs --------------------------------------------------------------------------------
    def _dialog(self, mode, title: str, on_done, filters=()) -> None:
        gui = self.gui
        dlg = gui.FileDialog(mode, title, self.window.theme)
        for f, desc in filters:
            dlg.add_filter(f, desc)

        def done(path: str) -> None:
            self.window.close_dialog()
            on_done(path)

        dlg.set_on_cancel(self.window.close_dialog)
        dlg.set_on_done(done)
        self.window.show_dialog(dlg)

    def on_open_person(self) -> None:
        self._dialog(self.gui.FileDialog.OPEN_DIR, "Start from a person (fit or synthesize folder)", self.open_person)

    def on_save_head_dialog(self) -> None:
        self._dialog(self.gui.FileDialog.SAVE, "Save the head into a folder", self.save_head)

    def on_save_params_dialog(self) -> None:
        self._dialog(self.gui.FileDialog.SAVE, "Save the slider settings", self.save_params, ((".json", "JSON"),))

    def on_load_params_dialog(self) -> None:
        self._dialog(self.gui.FileDialog.OPEN, "Load slider settings", self.load_params, ((".json", "JSON"),))

    def on_screenshot_dialog(self) -> None:
        self._dialog(self.gui.FileDialog.SAVE, "Save a screenshot", self.screenshot, ((".png", "PNG"),))


def check_display() -> None:
    """FacefitError when there is no display to open a window on (Linux without DISPLAY/WAYLAND_DISPLAY)."""
    import os

    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise FacefitError("the studio window needs a display ($DISPLAY is not set): run it on a desktop or under "
                           "xvfb-run, or give --screenshot PNG for a picture without a window")


def open_window(state, cfg, tc):
    """Initialise Open3D's gui and open the studio window (cfg: StudioConfig; tc: TextureConfig, the grey
    texture an untextured head is saved with; FacefitError when the gui cannot start)."""
    import open3d.visualization.gui as gui

    check_display()
    app = gui.Application.instance
    try:
        app.initialize()
        return StudioWindow(state, cfg, tc)
    except RuntimeError as exc:
        raise FacefitError(f"Open3D's window could not start ({exc}): install libvulkan1 and mesa-vulkan-drivers "
                           "(tools/setup.sh) and run on a display or under xvfb-run") from None
