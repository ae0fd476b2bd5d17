"""`facefit landmarks edit` for real: the Open3D picking window under Xvfb, driven by xdotool
(shift+click on the scan, then q). Xvfb and xdotool missing is a failure (tools/setup.sh installs them)."""
import subprocess
import sys
import threading

import numpy as np
import pytest


@pytest.fixture
def display(start_display):
    return start_display("the landmark window", "1400x1000x24", ("Xvfb", "xdotool"))


def _xdo(env, *args):
    return subprocess.run(["xdotool", *args], env=env, capture_output=True, text=True, timeout=60)


class _Lines:
    """The app's output lines, collected by a thread, so that the test waits on what the window says."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self._new = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream):
        for line in stream:
            with self._new:
                self.lines.append(line)
                self._new.notify_all()

    def wait_for(self, text: str, count: int = 1, timeout: float = 30.0) -> bool:
        """Wait until `count` lines contain `text` (or timeout); whether they do."""
        with self._new:
            return self._new.wait_for(lambda: sum(text in ln for ln in self.lines) >= count, timeout=timeout)


def test_pick_two_points_and_save(small_db, tmp_path, display):
    from facefit.io import read_landmarks, read_scan
    from facefit.pipeline.catalog import Catalog

    scan_path = Catalog(small_db).scan_path(Catalog(small_db).scans()[0]["scan_id"])
    out = tmp_path / "picked.json"
    cmd = [sys.executable, "-m", "facefit.cli", "landmarks", "edit", str(scan_path), "--names", "prn,sn",
           "--out", str(out)]
    app = subprocess.Popen(cmd, env=display, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    lines = _Lines(app.stdout)
    try:
        found = _xdo(display, "search", "--sync", "--onlyvisible", "--name", "facefit landmarks")
        win = found.stdout.split()[0]
        # the scan fills the middle of the window: two shift+clicks near the centre, each repeated until
        # Open3D reports the pick (the first frame may not be drawn when the window shows)
        for k, (dx, dy) in enumerate(((0, 0), (10, 25)), start=1):
            for _attempt in range(20):
                _xdo(display, "mousemove", "--window", win, str(640 + dx), str(450 + dy))
                _xdo(display, "keydown", "shift")
                _xdo(display, "click", "1")
                _xdo(display, "keyup", "shift")
                if lines.wait_for("Picked point", count=k, timeout=1.0):
                    break
            assert lines.wait_for("Picked point", count=k, timeout=0.1), "".join(lines.lines)
        _xdo(display, "key", "--window", win, "q")
        app.wait(timeout=60)
    finally:
        if app.poll() is None:
            app.kill()
    log = "".join(lines.lines)
    assert app.returncode == 0, log
    landmarks, units = read_landmarks(out)
    assert list(landmarks) == ["prn", "sn"] and units == "mm"
    scan, _ = read_scan(scan_path)
    for p in landmarks.values():  # saved points are scan vertices
        assert np.linalg.norm(scan.vertices - p, axis=1).min() < 1e-3
    assert np.linalg.norm(landmarks["prn"] - landmarks["sn"]) > 0
