"""`facefit studio`: the state class without a display (requests, reset, correlated, params round trip,
saved head), the headless --screenshot, and the Open3D window under Xvfb driven through its handlers.

The model is built from a small simulated database's true heads saved as fits (seconds, as in
test_model.py); the texture folder is written by facefit's own exporter with a skin texture and two ear
textures, so the ear materials are exercised without a texture run."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

N_SUBJECTS = 6
QUIET_GUI = ("INFO", "Vulkan", "FEngine", "Selected", "Backend", "vkCreate", "CircularBuffer")


def _as_fit(truth_dir: Path, out: Path) -> None:
    """A truth head saved as a `facefit fit` output, in a random rigid pose (the model normalises it)."""
    from facefit.generic import load_generic_head
    from facefit.io import read_mesh
    from facefit.mesh import apply_transform, procrustes
    from facefit.register.fit import FitResult

    head = load_generic_head()
    V = read_mesh(truth_dir / "head.ply").vertices
    rng = np.random.default_rng(len(out.name))
    a = rng.uniform(-0.3, 0.3)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    V = V @ R.T + rng.uniform(-20, 20, 3)
    hfv = apply_transform(procrustes(V, head.vertices), V)
    n = len(V)
    lm = {k: V[i] for k, i in head.points("landmarks").items()}
    report = {"confidence": {"value": 0.9, "level": "high", "reasons": []}}
    FitResult(V, head.faces, np.full((n, 2), np.nan), np.ones(n, bool), np.zeros(n), np.eye(4), hfv, lm,
              report).save(out)


@pytest.fixture(scope="session")
def studio_model(facefit_home, tmp_path_factory) -> dict:
    """{"model": model folder, "fits": folder of fits, "texture": a textured-head folder with ear textures}."""
    from facefit.cli import main
    from facefit.generic import load_generic_head
    from facefit.texture.ears import EarTexture
    from facefit.texture.export import head_materials, write_textured_head
    from facefit.texture.fill import ear_faces, texture_layout
    from facefit.texture.head import texture_config

    root = tmp_path_factory.mktemp("studio")
    db = root / "db"
    assert main(["make-db", "--out", str(db), "--n", str(N_SUBJECTS), "--workers", "1", "--resolution", "low"]) == 0
    fits = root / "fits"
    for t in sorted((db / "truth").iterdir()):
        _as_fit(t, fits / t.name)
    model = root / "model"
    assert main(["build-model", str(fits), "--out", str(model)]) == 0
    # a textured head: a skin texture with a vertical colour ramp (so a picture of it is not flat) and ear textures
    head = load_generic_head()
    h, w = 64, 128
    skin = np.zeros((h, w, 3), np.uint8)
    skin[..., 0] = np.linspace(90, 230, h)[:, None]
    skin[..., 1] = 150
    skin[..., 2] = np.linspace(60, 120, w)[None, :]
    ef = np.flatnonzero(ear_faces(head))
    half = {"l": ef[head.vertices[head.faces[ef, 0], 0] > 0], "r": ef[head.vertices[head.faces[ef, 0], 0] <= 0]}
    ears = [EarTexture(s, f, np.full((len(f), 3, 2), 0.5), np.full((8, 8, 3), 40 if s == "l" else 200, np.uint8), {})
            for s, f in half.items()]
    mats = head_materials(len(head.faces), texture_layout(texture_config()).face_uv, skin, ears)
    tex = root / "texture"
    write_textured_head(tex, head.vertices, head.faces, mats)
    return {"model": model, "fits": fits, "texture": tex, "db": db}


@pytest.fixture(scope="session")
def loaded_model(studio_model):
    from facefit.model.shape_model import ShapeModel

    return ShapeModel.load(studio_model["model"])


def _state(loaded_model, start=None, texture=None, correlated=False):
    from facefit.studio.state import StudioState

    return StudioState(loaded_model, start, texture, correlated)


def _target(spec, share=0.8):
    return spec.lo + share * (spec.hi - spec.lo)


def test_sliders_cover_the_model_with_units_and_ranges(loaded_model):
    st = _state(loaded_model)
    names = [loaded_model.names[j] for reg in loaded_model.regions.values() for j in reg.rows]
    assert [s.name for s in st.sliders] == names and len(names) == 52
    assert st.regions == ("eyes", "nose", "mouth", "chin")
    for s in st.sliders:
        j = loaded_model.index(s.name)
        assert s.lo == pytest.approx(loaded_model.measurement_min[j]) and s.hi == pytest.approx(loaded_model.measurement_max[j])
        assert s.lo < s.hi and s.label.endswith("(mm)" if s.unit == "mm" else "(°)")
    assert next(s for s in st.sliders if s.name == "nose.width").label.startswith("Nose width")


def test_a_request_changes_that_measurement_and_reset_restores(loaded_model):
    st = _state(loaded_model)
    V0 = st.vertices.copy()
    spec = next(s for s in st.sliders if s.name == "nose.width")
    st.set(spec.name, _target(spec))
    rng = spec.hi - spec.lo
    measured = loaded_model.measure(st.vertices)[loaded_model.index(spec.name)]
    assert abs(measured - _target(spec)) < 0.02 * rng  # the new head, measured again, has the request
    assert st.value(spec.name) == pytest.approx(measured)
    assert np.abs(st.vertices - V0).max() > 0.1
    chin = next(s for s in st.sliders if s.name == "chin.height")
    st.set(chin.name, _target(chin, 0.2))
    st.reset("chin")  # a region's reset keeps the other regions' requests
    assert list(st.requests) == ["nose.width"]
    st.reset()
    assert st.requests == {} and np.array_equal(st.vertices, V0)
    st.set(spec.name, _target(spec), preview=True)  # the paper's RBF alone, as while a slider is dragged
    assert not st.exact
    st.apply()
    assert st.exact and abs(st.value(spec.name) - _target(spec)) < 0.02 * rng


def test_person_start_and_correlated(loaded_model, studio_model):
    from facefit.model.heads import read_head

    person = read_head(sorted(studio_model["fits"].iterdir())[1])
    st = _state(loaded_model, person)
    assert np.allclose(st.vertices, person.model_vertices)
    spec = next(s for s in st.sliders if s.name == "mouth.width")
    st.set(spec.name, _target(spec, 0.3))
    own, units = st.own_vertices()
    j = loaded_model.index(spec.name)
    assert abs(loaded_model.measure(own)[j] - _target(spec, 0.3)) < 0.02 * (spec.hi - spec.lo)  # in the person's own frame
    plain = st.values.copy()
    st.set_correlated(True)
    assert st.correlated and not np.allclose(st.values, plain)  # the unset measurements now follow the database
    st.set_start(None)
    assert st.requests == {} and np.array_equal(st.vertices, loaded_model.mean_head)


def test_bad_requests_are_refused(loaded_model):
    from facefit.errors import FacefitError

    st = _state(loaded_model)
    spec = st.sliders[0]
    with pytest.raises(FacefitError, match="outside the database range"):
        st.set(spec.name, spec.hi + 10 * (spec.hi - spec.lo))
    with pytest.raises(FacefitError, match="unknown measurement"):
        st.set("nose.widht", 30.0)
    assert st.requests == {}
    with pytest.raises(FacefitError, match="unknown region"):
        st.reset("cheeks")


def test_params_round_trip_and_synthesize_reads_them(loaded_model, studio_model, tmp_path):
    from facefit.cli import main
    from facefit.io import read_mesh

    st = _state(loaded_model)
    for name, share in (("nose.width", 0.7), ("chin.height", 0.3)):
        spec = next(s for s in st.sliders if s.name == name)
        st.set(name, _target(spec, share))
    p = st.save_params(tmp_path / "settings.json")
    other = _state(loaded_model)
    other.load_params(p)
    assert other.requests == pytest.approx(st.requests, abs=1e-5)
    assert np.allclose(other.vertices, st.vertices, atol=1e-3)
    # the same file drives `facefit synthesize --params`, which makes the same head
    assert main(["synthesize", str(studio_model["model"]), "--out", str(tmp_path / "syn"), "--params", str(p)]) == 0
    assert np.allclose(read_mesh(tmp_path / "syn" / "head.ply").vertices, st.vertices, atol=1e-3)


def test_the_command_and_the_window_read_a_params_file_alike(loaded_model, studio_model, tmp_path):
    """build_state (--params, --set) and StudioState.load_params read a file through one reader
    (read_params_settings): the same request, the file's "correlated" unless --correlated, a --set
    winning over the file's value; a plain {name: value} file has no flags."""
    import argparse

    from facefit.studio.state import read_params_settings
    from facefit.studio.studio_cmd import build_state
    from facefit.texture.head import texture_config

    st = _state(loaded_model)
    specs = {s.name: s for s in st.sliders}
    want = {"nose.width": _target(specs["nose.width"], 0.7), "chin.height": _target(specs["chin.height"], 0.3)}
    st.set_many(want)
    st.set_correlated(True)
    p = st.save_params(tmp_path / "settings.json")
    window = _state(loaded_model)
    window.load_params(p)
    args = argparse.Namespace(model=str(studio_model["model"]), start=None, units="auto", texture=None, params=str(p),
                              set=[], correlated=False, no_refine=False)
    cmd = build_state(args, texture_config())
    assert cmd.correlated and window.correlated
    assert cmd.requests == pytest.approx(window.requests) and window.requests == pytest.approx(want, abs=1e-5)
    chin = _target(specs["chin.height"], 0.6)
    cmd = build_state(argparse.Namespace(**{**vars(args), "set": [f"chin.height={chin}"]}), texture_config())
    assert cmd.requests == pytest.approx({**want, "chin.height": chin}, abs=1e-5)
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps(want))
    got = read_params_settings(plain, loaded_model, st.start_values, skip={"chin.height": 0.0})
    assert got.correlated is None and got.refine is None and got.requests == pytest.approx({"nose.width": want["nose.width"]})


def test_saved_head_loads_with_its_texture(loaded_model, studio_model, tmp_path):
    import trimesh

    from facefit.errors import FacefitError
    from facefit.model.heads import read_head
    from facefit.studio.state import grey_texture, load_head_texture
    from facefit.texture.export import read_textured_obj
    from facefit.texture.head import texture_config

    tex = load_head_texture(str(studio_model["texture"]), texture_config())
    assert sorted(m.name for m in tex.materials) == ["ear_l", "ear_r", "skin"]
    st = _state(loaded_model, texture=tex)
    spec = next(s for s in st.sliders if s.name == "nose.width")
    st.set(spec.name, _target(spec))
    out = st.save_head(tmp_path / "head")
    for f in ("head.ply", "landmarks.json", "measurements.json", "head.obj", "head.mtl", "head_texture.png", "ear_l.png",
              "ear_r.png", "head.glb", "head_colours.ply"):
        assert (out / f).is_file(), f
    assert np.allclose(read_head(out).own, st.vertices, atol=1e-3)  # `facefit measure/synthesize --start` read it
    th = read_textured_obj(out / "head.obj")
    assert sorted(th.materials) == ["ear_l", "ear_r", "skin"] and np.allclose(th.vertices, st.vertices, atol=1e-4)
    glb = trimesh.load(out / "head.glb", force="scene")
    assert sum(len(g.vertices) for g in glb.geometry.values()) >= len(st.vertices)
    doc = json.loads((out / "measurements.json").read_text())
    assert doc["requested"] == pytest.approx(st.requests) and len(doc["achieved"]) == len(loaded_model.names)
    # an untextured state saves with the plain texture; a folder the studio did not write is refused
    plain = _state(loaded_model)
    plain.save_head(tmp_path / "plain", grey=grey_texture((0.5, 0.5, 0.5), 4, texture_config()))
    assert (tmp_path / "plain" / "head.glb").is_file()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(FacefitError, match="not a folder this command wrote"):
        plain.save_head(tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def _picture_checks(path: Path) -> float:
    """The share of the picture's pixels that differ from its background (the corner pixel's colour);
    fails when the picture is flat."""
    from facefit.io.images import read_image_rgb

    img = read_image_rgb(path).astype(np.float64)
    fg = np.abs(img - img[0, 0]).max(-1) > 10
    assert img.std() > 10, f"{path} is nearly flat (std {img.std():.1f})"
    return float(fg.mean())


def test_screenshot_headless(studio_model, tmp_path, monkeypatch, capfd):
    from facefit.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)  # the picture needs no display (EGL)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    shot = tmp_path / "studio.png"
    args = ["studio", str(studio_model["model"]), "--texture", str(studio_model["texture"]), "--set", "nose.width=30"]
    capfd.readouterr()
    assert main(args + ["--screenshot", str(shot)]) == 0
    out, err = capfd.readouterr()
    assert "1 measurements set" in out, out + err
    share = _picture_checks(shot)
    assert 0.1 < share < 0.9, f"the head covers {share:.0%} of the picture"
    # without a display and without --screenshot: one line, exit 2
    assert main(args) == 2
    out, err = capfd.readouterr()
    assert "needs a display" in err and len(err.strip().splitlines()) == 1


@pytest.fixture
def display(start_display):
    return start_display("the studio window", "1600x1000x24")


DRIVER = textwrap.dedent('''
    """Open the studio window, then on the gui thread: move a slider through its handler, reset, screenshot."""
    import json, sys, threading, time
    import numpy as np
    from facefit.model.shape_model import ShapeModel
    from facefit.studio.gui import open_window
    from facefit.studio.state import StudioState, load_head_texture
    from facefit.studio.studio_cmd import studio_configs

    model_dir, texture_dir, shot = sys.argv[1:4]
    scfg, tc = studio_configs()
    state = StudioState(ShapeModel.load(model_dir), None, load_head_texture(texture_dir, tc))
    win = open_window(state, scfg, tc)
    app, out = win.app, {}

    def finish():
        time.sleep(1.0)  # a few more frames: a stray slider event would show up as a request
        for _ in range(300):  # the settle timer's exact head (0.25 s after the move; later on a busy machine)
            if state.exact:
                break
            time.sleep(0.1)
        out["requests_after_frames"] = dict(state.requests)
        out["exact_after_settle"] = state.exact  # the settle timer replaced the drag's preview
        spec = next(s for s in state.sliders if s.name == "nose.width")
        out["settled_error"] = abs(state.value("nose.width") - state.requests["nose.width"]) / (spec.hi - spec.lo)
        print("RESULT " + json.dumps(out), flush=True)
        app.post_to_main_thread(win.window, app.quit)

    def drive():
        name = "nose.width"
        spec = next(s for s in state.sliders if s.name == name)
        before = [np.asarray(m.vertices).copy() for _n, m in win.meshes]
        out["scene_has_head"] = all(win.scene_widget.scene.has_geometry(n) for n, _m in win.meshes)
        win.on_slider(name, spec.lo + 0.85 * (spec.hi - spec.lo))
        after = [np.asarray(m.vertices) for _n, m in win.meshes]
        out["moved_mm"] = float(max(np.abs(a - b).max() for a, b in zip(after, before)))
        out["state_matches_scene"] = bool(np.allclose(after[0], state.vertices))
        out["preview"] = not state.exact
        out["requested"] = dict(state.requests)
        out["slider_value"] = win.sliders[name].double_value
        out["measured"] = state.value(name)
        out["update_ms"] = [1000 * s for s in win.update_seconds]
        win.on_reset("nose")
        out["after_reset_requests"] = dict(state.requests)
        out["after_reset_at_start"] = bool(np.array_equal(state.vertices, state.start_vertices))
        win.on_slider(name, spec.lo + 0.85 * (spec.hi - spec.lo))
        win.screenshot(shot, done=lambda p: threading.Thread(target=finish, daemon=True).start())

    def later():
        time.sleep(2.0)  # let the window draw its first frames
        app.post_to_main_thread(win.window, drive)

    threading.Thread(target=later, daemon=True).start()
    app.run()
''')


def test_window_handlers_change_the_scene(studio_model, tmp_path, display):
    driver = tmp_path / "drive.py"
    driver.write_text(DRIVER)
    shot = tmp_path / "window.png"
    r = subprocess.run([sys.executable, str(driver), str(studio_model["model"]), str(studio_model["texture"]), str(shot)],
                       env=display, capture_output=True, text=True, timeout=240)
    log = "\n".join(ln for ln in (r.stdout + r.stderr).splitlines() if not any(q in ln for q in QUIET_GUI))
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert r.returncode == 0 and lines, f"the studio window did not run under Xvfb (Vulkan: libvulkan1, mesa-vulkan-drivers):\n{log}"
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["scene_has_head"]
    assert out["moved_mm"] > 0.1 and out["state_matches_scene"]  # the handler put a new head into the scene
    assert list(out["requested"]) == ["nose.width"]
    assert out["slider_value"] == pytest.approx(out["measured"], abs=1e-3)
    assert out["after_reset_requests"] == {} and out["after_reset_at_start"]
    # drawing the panel does not turn the sliders' own (float32) values into requests
    assert list(out["requests_after_frames"]) == ["nose.width"]
    # a slider move shows the fast preview; once the slider rests the exact head meets the request
    assert out["preview"] and out["exact_after_settle"] and out["settled_error"] < 0.02, out
    share = _picture_checks(shot)
    assert 0.1 < share < 0.9, f"the head covers {share:.0%} of the window's picture"
