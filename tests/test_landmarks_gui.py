"""`facefit landmarks edit` for real: the Open3D picking window under Xvfb, driven by xdotool
(shift+click on the scan, then q). Skipped where Xvfb or xdotool is not installed."""
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(not (shutil.which("Xvfb") and shutil.which("xdotool")),
                                reason="needs Xvfb and xdotool (tools/setup.sh installs them)")


@pytest.fixture
def display(tmp_path):
    num = 90 + os.getpid() % 100
    proc = subprocess.Popen(["Xvfb", f":{num}", "-screen", "0", "1400x1000x24"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    runtime = tmp_path / "xdg"
    runtime.mkdir(mode=0o700)
    env = dict(os.environ, DISPLAY=f":{num}", XDG_RUNTIME_DIR=str(runtime))
    yield env
    proc.terminate()
    proc.wait(timeout=10)


def _xdo(env, *args):
    return subprocess.run(["xdotool", *args], env=env, capture_output=True, text=True, timeout=60)


def test_pick_two_points_and_save(small_db, tmp_path, display):
    from facefit.io import read_landmarks, read_scan
    from facefit.pipeline.catalog import Catalog

    scan_path = Catalog(small_db).scan_path(Catalog(small_db).scans()[0]["scan_id"])
    out = tmp_path / "picked.json"
    cmd = [sys.executable, "-m", "facefit.cli", "landmarks", "edit", str(scan_path), "--names", "prn,sn",
           "--out", str(out)]
    app = subprocess.Popen(cmd, env=display, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        found = _xdo(display, "search", "--sync", "--name", "facefit landmarks")
        win = found.stdout.split()[0]
        time.sleep(2.0)  # let the first frame render
        # the scan fills the middle of the window: two shift+clicks near the centre
        for dx, dy in ((0, 0), (10, 25)):
            _xdo(display, "mousemove", "--window", win, str(640 + dx), str(450 + dy))
            _xdo(display, "keydown", "shift")
            _xdo(display, "click", "1")
            _xdo(display, "keyup", "shift")
            time.sleep(0.5)
        _xdo(display, "key", "--window", win, "q")
        log, _ = app.communicate(timeout=60)
    finally:
        if app.poll() is None:
            app.kill()
    assert app.returncode == 0, log
    landmarks, units = read_landmarks(out)
    assert list(landmarks) == ["prn", "sn"] and units == "mm"
    scan, _ = read_scan(scan_path)
    for p in landmarks.values():  # saved points are scan vertices
        assert np.linalg.norm(scan.vertices - p, axis=1).min() < 1e-3
    assert np.linalg.norm(landmarks["prn"] - landmarks["sn"]) > 0
