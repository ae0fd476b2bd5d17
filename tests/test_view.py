"""`facefit view`: headless screenshots of a fit over its scan (layers: bound/unbound colouring, scan
texture on the fit, the scan, landmarks), a textured head, a scan and a database; bad input; and the
window under Xvfb driven by keys (xdotool)."""
from __future__ import annotations

import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="session")
def fitted(small_db, tmp_path_factory) -> dict:
    """One scan of small_db fitted (`facefit fit`) and textured (`facefit texture`)."""
    from facefit.cli import main
    from facefit.pipeline.catalog import Catalog

    cat = Catalog(small_db)
    scan = Path(cat.scan_path(cat.scans()[0]["scan_id"]))
    root = tmp_path_factory.mktemp("view")
    fit, tex = root / "fit", root / "tex"
    assert main(["fit", str(scan), "--out", str(fit)]) == 0
    assert main(["texture", str(fit), "--scan", str(scan), "--out", str(tex)]) == 0
    return {"scan": scan, "fit": fit, "texture": tex, "root": root}


@pytest.fixture
def view(monkeypatch, capfd):
    """Run `facefit view ARGS` in this process without a display: (status, stdout, stderr)."""
    from facefit.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)

    def run(args):
        capfd.readouterr()
        rc = main(["view", *map(str, args)])
        out, err = capfd.readouterr()
        return subprocess.CompletedProcess(args, rc, out, err)

    return run


def _picture(path: Path) -> np.ndarray:
    from facefit.io.images import read_image_rgb

    img = read_image_rgb(path)
    fg = np.abs(img.astype(np.float64) - 255).max(-1) > 10  # the [view] background is white
    assert 0.05 < fg.mean() < 0.9, f"{path}: {fg.mean():.1%} of the pixels show something"
    assert img.std() > 10
    return img


def _share(img: np.ndarray, rgb, tol: float = 60) -> float:
    """Share of pixels near the colour rgb (0-255), the shading allowed for by tol."""
    return float((np.abs(img.astype(np.float64) - np.asarray(rgb, np.float64)).max(-1) < tol).mean())


def test_fit_layers_headless(fitted, tmp_path, view):
    from facefit.studio.view import view_config

    cfg = view_config()
    red = np.asarray(cfg.landmark_colour) * 255
    blue = np.asarray(cfg.bound_colour) * 255
    shots = {}
    for name, layers in (("all", None), ("fit", "fit"), ("marks", "fit,landmarks"), ("texture", "texture"),
                         ("scan", "scan")):
        shot = tmp_path / f"{name}.png"
        r = view([fitted["fit"], "--screenshot", shot] + (["--layers", layers] if layers else []))
        assert r.returncode == 0, r.stderr
        shots[name] = _picture(shot)
    assert "[L] landmarks: the 38 landmarks" in r.stdout and "[S] scan" in r.stdout and "[T] texture" in r.stdout
    assert _share(shots["fit"], blue) > 0.05  # bound vertices in their colour
    assert _share(shots["marks"], red) > _share(shots["fit"], red) + 0.001  # the spheres show
    assert _share(shots["texture"], blue) < 0.2 * _share(shots["fit"], blue)  # the scan's colours, not the binding's
    assert np.abs(shots["scan"].astype(float) - shots["fit"].astype(float)).mean() > 5


def test_texture_scan_and_database_headless(fitted, tmp_path, view):
    r = view([fitted["texture"], "--screenshot", tmp_path / "tex.png"])
    assert r.returncode == 0, r.stderr
    assert "textured head" in r.stdout and "ear_l" in r.stdout
    img = _picture(tmp_path / "tex.png")
    assert len(np.unique(img.reshape(-1, 3) // 16, axis=0)) > 20  # a texture, not one flat colour
    r = view([fitted["scan"], "--screenshot", tmp_path / "scan.png"])
    assert r.returncode == 0, r.stderr
    _picture(tmp_path / "scan.png")
    # a database: its fits, chosen by id or index
    db = tmp_path / "db"
    for k in ("a01", "a02"):
        shutil.copytree(fitted["fit"], db / "fits" / k)
    r = view([db, "--id", "a02", "--screenshot", tmp_path / "db.png"])
    assert r.returncode == 0, r.stderr
    assert ": database; fit a02 (confidence" in r.stdout.splitlines()[0]
    _picture(tmp_path / "db.png")
    r = view([db, "--index", "5", "--screenshot", tmp_path / "db5.png"])
    assert r.returncode == 2 and "has 2 items" in r.stderr


def test_bad_input(fitted, tmp_path, view):
    cases = [
        ([tmp_path / "nothing"], "not found"),
        ([tmp_path], "holds no scan"),
        ([fitted["fit"], "--screenshot", tmp_path / "x.jpg"], "give a .png"),
        ([fitted["fit"], "--layers", "hair", "--screenshot", tmp_path / "x.png"], "layer 'hair' is not in this view"),
        ([fitted["fit"]], "needs a display"),
    ]
    for args, text in cases:
        r = view(args)
        assert r.returncode == 2 and text in r.stderr, (args, r.stderr)
        assert len([ln for ln in r.stderr.splitlines() if "facefit view" in ln]) == 1, r.stderr
    model = tmp_path / "model"
    model.mkdir()
    (model / "model.json").write_text("{}")
    r = view([model, "--screenshot", tmp_path / "m.png"])
    assert r.returncode == 2 and "facefit studio" in r.stderr


@pytest.fixture
def display(start_display):
    return start_display("the viewer window", "1400x1000x24", ("Xvfb", "xdotool"))


class _Lines:
    """The app's output lines, collected by a thread, so that the test waits on what the window says."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self._new = threading.Condition()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream):
        for line in stream:
            with self._new:
                self.lines.append(line)
                self._new.notify_all()

    def wait_for(self, text: str, timeout: float = 30.0) -> bool:
        with self._new:
            return self._new.wait_for(lambda: any(text in ln for ln in self.lines), timeout=timeout)


def test_window_keys(fitted, tmp_path, display):
    db = tmp_path / "db"
    for k in ("a01", "a02"):
        shutil.copytree(fitted["fit"], db / "fits" / k)
    app = subprocess.Popen([sys.executable, "-m", "facefit.cli", "view", str(db)], env=display, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True, bufsize=1)
    lines = _Lines(app.stdout)
    try:
        assert lines.wait_for("[1/2]", timeout=90), "".join(lines.lines)
        found = subprocess.run(["xdotool", "search", "--sync", "--onlyvisible", "--name", "facefit view"], env=display,
                               capture_output=True, text=True, timeout=60)
        win = found.stdout.split()[0]
        for key, said in (("l", "landmarks hidden"), ("s", "scan hidden"), ("n", "[2/2]"), ("l", "landmarks shown")):
            for _attempt in range(10):  # the first key may arrive before the window takes input
                subprocess.run(["xdotool", "key", "--window", win, key], env=display, timeout=30)
                if lines.wait_for(said, timeout=2.0):
                    break
            assert lines.wait_for(said, timeout=0.1), "".join(lines.lines)
        subprocess.run(["xdotool", "key", "--window", win, "q"], env=display, timeout=30)
        app.wait(timeout=60)
    finally:
        if app.poll() is None:
            app.kill()
    assert app.returncode == 0, "".join(lines.lines)
