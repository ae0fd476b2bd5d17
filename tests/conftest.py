"""Shared fixtures.

FACEFIT_HOME: the tests use the assets that tools/setup.sh fetched (`facefit assets`), in
$FACEFIT_HOME or, by default, the user cache ~/.cache/facefit. A user's FACEFIT_CONFIG is ignored so
that every test sees configs/default.toml.

small_db: a small simulated database (facefit make-db at low resolution), built once per session
and only when a test asks for it; registered_db: a copy of it with every scan registered.
"""
from __future__ import annotations

import os
from pathlib import Path

# as the `facefit` command does (facefit/cli.py): one BLAS thread for the fits' small solves
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest  # noqa: E402

# the test database: few subjects, coarse scans, so the whole suite stays fast on 2 cores
SMALL_DB_SUBJECTS = 3


def pytest_configure(config):
    from facefit.assets import facefit_home

    os.environ.pop("FACEFIT_CONFIG", None)
    # pin the resolved home so subprocesses and spawned workers use the same cache
    os.environ["FACEFIT_HOME"] = str(facefit_home())


def _flat_grid(n: int = 15, spacing: float = 1.0):
    """A flat n x n grid in the z = 0 plane: vertices (n^2, 3), faces (2 (n-1)^2, 3) facing +z."""
    import numpy as np

    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    F = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return V, F


@pytest.fixture(scope="session")
def flat_grid():
    """flat_grid(n=15, spacing=1.0) -> (vertices (n^2, 3), faces (2 (n-1)^2, 3)): a flat grid facing +z."""
    return _flat_grid


@pytest.fixture(scope="session")
def facefit_home() -> Path:
    """The FACEFIT_HOME folder with the MakeHuman assets in it (fetched on first use)."""
    from facefit.assets import ensure_assets
    from facefit.assets import facefit_home as home

    ensure_assets(quiet=True)
    return home()


@pytest.fixture(scope="session")
def head(facefit_home):
    """The generic head (a module's own `head` fixture takes precedence there)."""
    from facefit.generic import load_generic_head

    return load_generic_head()


@pytest.fixture(scope="session")
def texture_cfg(facefit_home):
    """The [texture] configuration (facefit.texture.head.texture_config)."""
    from facefit.texture.head import texture_config

    return texture_config()


@pytest.fixture(scope="session")
def small_db(facefit_home, tmp_path_factory) -> Path:
    """A database folder made by `facefit make-db` with SMALL_DB_SUBJECTS low-resolution scans."""
    from facefit.cli import main

    db = tmp_path_factory.mktemp("small_db") / "db"
    rc = main(["make-db", "--out", str(db), "--n", str(SMALL_DB_SUBJECTS), "--resolution", "low", "--workers", "1"])
    assert rc == 0, f"make-db failed with status {rc}"
    return db


@pytest.fixture(scope="session")
def registered_db(small_db, tmp_path_factory) -> Path:
    """A copy of small_db with every scan registered (`facefit register`)."""
    import shutil

    from facefit.cli import main

    db = tmp_path_factory.mktemp("registered") / "db"
    shutil.copytree(small_db, db)
    assert main(["register", str(db), "--workers", "1"]) == 0
    return db


@pytest.fixture
def start_display(tmp_path):
    """start(what, screen, tools) -> env with DISPLAY on a fresh Xvfb (it picks a free display number and
    writes it to a pipe once it accepts clients). The windows are part of what facefit ships and
    tools/setup.sh installs Xvfb and xdotool, so a missing tool or a failed start fails the test."""
    import shutil
    import subprocess

    procs = []

    def start(what: str, screen: str = "1400x1000x24", tools: tuple = ("Xvfb",)) -> dict:
        missing = [t for t in tools if not shutil.which(t)]
        if missing:
            pytest.fail(f"{' and '.join(missing)} not installed: {what} cannot be tested (run tools/setup.sh)")
        read_end, write_end = os.pipe()
        proc = subprocess.Popen(["Xvfb", "-displayfd", str(write_end), "-screen", "0", screen],
                                pass_fds=(write_end,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(proc)
        os.close(write_end)
        with os.fdopen(read_end, "rb") as fh:
            number = fh.readline().strip()
        if not number.isdigit():
            pytest.fail(f"Xvfb did not start: no display for {what}")
        runtime = tmp_path / f"xdg{len(procs)}"
        runtime.mkdir(mode=0o700)
        return dict(os.environ, DISPLAY=f":{number.decode()}", XDG_RUNTIME_DIR=str(runtime))

    yield start
    for proc in procs:
        proc.terminate()
        proc.wait(timeout=10)
