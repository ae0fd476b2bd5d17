"""The command line: help for every command, bad input exits 2 with one line, the thin tool scripts."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import facefit
from facefit.cli import COMMANDS, main

ROOT = Path(__file__).resolve().parents[1]


def _one_line_error(capsys, command: str) -> str:
    err = capsys.readouterr().err.strip()
    lines = err.splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert lines[0].startswith(f"facefit {command}: error: "), lines[0]
    # "what is wrong: what to do"
    assert lines[0].count(":") >= 3, lines[0]
    return lines[0]


def test_top_level_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name, _module, help_text in COMMANDS:
        assert name in out
        assert help_text.split()[0] in out


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"facefit {facefit.__version__}"


@pytest.mark.parametrize("name", [c[0] for c in COMMANDS])
def test_each_command_help(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: facefit {name}")


def test_unknown_command_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["no-such-stage"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_missing_config_file_exits_2(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("FACEFIT_CONFIG", raising=False)
    rc = main(["--config", str(tmp_path / "missing.toml"), "demo", "--out", str(tmp_path / "o"), "--n", "1"])
    assert rc == 2
    assert "missing.toml" in _one_line_error(capsys, "demo")


def test_fit_on_missing_file_exits_2(tmp_path, capsys):
    rc = main(["fit", str(tmp_path / "no_scan.obj"), "--out", str(tmp_path / "fit")])
    assert rc == 2
    assert "no_scan.obj" in _one_line_error(capsys, "fit")
    assert not (tmp_path / "fit").exists()


@pytest.mark.parametrize("content, message", [(b"", "is empty"), (b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "NaN")])
def test_fit_on_a_bad_scan_exits_2_and_leaves_no_folder(tmp_path, capsys, content, message):
    scan = tmp_path / "scan.obj"
    scan.write_bytes(content)
    rc = main(["fit", str(scan), "--out", str(tmp_path / "fit")])
    assert rc == 2
    assert message in _one_line_error(capsys, "fit")
    assert not (tmp_path / "fit").exists()


def test_make_db_with_no_subjects_exits_2(tmp_path, capsys):
    rc = main(["make-db", "--out", str(tmp_path / "db"), "--n", "0"])
    assert rc == 2
    assert "--n 0" in _one_line_error(capsys, "make-db")


@pytest.mark.parametrize("command", [["make-db", "--out", "{out}", "--n", "1"], ["demo", "--out", "{out}", "--n", "1"],
                                     ["register", "{db}"], ["fit", "{scan}", "--out", "{out}"]])
def test_zero_workers_or_an_unwritable_output_exits_2_before_any_work(tmp_path, capsys, command):
    """--workers 0, --out an existing file, --out a folder that cannot be written: one line, exit 2, at once."""
    import os
    import time

    from facefit.pipeline.catalog import Catalog

    Catalog(tmp_path / "db")
    scan = tmp_path / "scan.obj"
    scan.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    locked = tmp_path / "locked"
    locked.mkdir()
    os.chmod(locked, 0o500)
    fill = {"db": str(tmp_path / "db"), "scan": str(scan)}
    cases = [] if command[0] == "fit" else \
        [[c.format(out=str(tmp_path / "new"), **fill) for c in command] + ["--workers", "0"]]
    if "{out}" in command:
        cases += [[c.format(out=str(a_file), **fill) for c in command],
                  [c.format(out=str(locked / "sub"), **fill) for c in command]]
    try:
        for argv in cases:
            if os.geteuid() == 0 and str(locked) in " ".join(argv):
                continue  # root may write anywhere
            t0 = time.perf_counter()
            assert main(argv) == 2, argv
            line = _one_line_error(capsys, command[0])
            assert ("--workers 0" in line) or ("--out" in line), line
            assert time.perf_counter() - t0 < 5.0
    finally:
        os.chmod(locked, 0o700)


def test_status_failed_with_an_unknown_stage_exits_2(tmp_path, capsys):
    from facefit.pipeline.catalog import Catalog

    Catalog(tmp_path).record("register", "s1", "ok")
    assert main(["status", str(tmp_path), "--failed", "NOSTAGE"]) == 2
    assert "register" in _one_line_error(capsys, "status")


def test_status_with_a_missing_config_file_exits_2(tmp_path, capsys):
    from facefit.pipeline.catalog import Catalog

    Catalog(tmp_path)
    assert main(["--config", str(tmp_path / "nofile.toml"), "status", str(tmp_path)]) == 2
    assert "nofile.toml" in _one_line_error(capsys, "status")


@pytest.mark.parametrize("text,expected", [("[rbf]\nkernal = \"gaussian\"\n", "did you mean kernel"),
                                           ("[nosuch]\nx = 1\n", "unknown section nosuch"),
                                           ("[demo]\nn_subjects = 0\n", "demo.n_subjects = 0 is outside"),
                                           ("[scanner]\npose = \"sideways\"\n", "scanner.pose"),
                                           ("[pipeline]\nworkers = -1\n", "pipeline.workers")])
def test_a_configuration_with_a_typo_or_a_bad_value_is_refused_when_read(tmp_path, capsys, text, expected):
    cfg = tmp_path / "my.toml"
    cfg.write_text(text)
    assert main(["--config", str(cfg), "status", str(tmp_path)]) == 2
    assert expected in _one_line_error(capsys, "status")


def test_a_checked_configuration_is_stamped_and_a_changed_one_checked_again(tmp_path, monkeypatch):
    """load_config records a configuration that passed its checks (config.checked_stamp) and skips them
    for the same files and code; a file changed to a bad value is refused all the same, and a bad one
    never gets a stamp."""
    import facefit.config as C
    from facefit.errors import FacefitError

    monkeypatch.setenv("FACEFIT_HOME", str(tmp_path / "home"))
    user = tmp_path / "my.toml"
    user.write_text("[demo]\nn_subjects = 3\n")
    C._validated_once.cache_clear()
    C.load_config(str(user))
    stamp = C.checked_stamp(str(C.DEFAULT_CONFIG), str(user))
    assert stamp is not None and stamp.is_file()
    assert C.checked_stamp(str(C.DEFAULT_CONFIG)).is_file()
    assert C.load_config(str(user))["demo"]["n_subjects"] == 3  # from the stamp: the same merge
    user.write_text("[demo]\nn_subjects = 0\n")
    for _ in range(2):
        C._read_toml.cache_clear()  # as a new process: the files read again
        C._merged_checked.cache_clear()
        with pytest.raises(FacefitError, match="n_subjects = 0 is outside"):
            C.load_config(str(user))
        assert not C.checked_stamp(str(C.DEFAULT_CONFIG), str(user)).exists()
    C._read_toml.cache_clear()
    C._merged_checked.cache_clear()


def test_demo_with_no_subjects_exits_2(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "out"), "--n", "0"]) == 2
    assert "--n 0" in _one_line_error(capsys, "demo")


# the demo end to end (every stage, cached second run): tests/test_demo.py


def test_status_on_folder_without_catalog_exits_2(tmp_path, capsys):
    assert main(["status", str(tmp_path)]) == 2
    assert "catalog.sqlite" in _one_line_error(capsys, "status")


def test_status_reports_catalog_counts(tmp_path, capsys):
    from facefit.pipeline.catalog import Catalog

    cat = Catalog(tmp_path)
    cat.add_scan("s1", "scans/s1/scan.obj")
    cat.add_scan("s2", "scans/s2/scan.obj")
    cat.record("register", "s1", "ok", seconds=2.0)
    cat.record("register", "s2", "failed", seconds=1.0, error="no face: check the scan")
    assert main(["status", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "2 scans" in out and "register: failed 1, ok 1; 2.00 s mean" in out
    assert main(["status", str(tmp_path), "--failed", "register"]) == 0
    assert capsys.readouterr().out.strip() == "s2\tno face: check the scan"


def test_register_on_folder_without_catalog_exits_2(tmp_path, capsys):
    rc = main(["register", str(tmp_path / "nothing_here")])
    assert rc == 2
    _one_line_error(capsys, "register")


@pytest.mark.parametrize("script,stage", [("tools/fit.py", "fit"), ("tools/register.py", "register"),
                                          ("tools/assets.py", "assets")])
def test_thin_tool_scripts_forward_to_the_cli(script, stage):
    proc = subprocess.run([sys.executable, str(ROOT / script), "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: facefit {stage}")


def test_module_entry_point_exit_status():
    proc = subprocess.run([sys.executable, "-m", "facefit.cli", "status", "/nonexistent/db"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("facefit status: error:")


def test_command_runs_blas_on_one_thread_unless_told():
    """The fits' small solves are slower on multi-threaded BLAS: the command sets one thread before
    numpy loads, and a user's own setting wins."""
    import os

    code = ("import facefit.cli, numpy, os; "
            "print(os.environ['OPENBLAS_NUM_THREADS'], numpy.__config__ is not None, "
            "os.environ.get('FACEFIT_BLAS_ONE_THREAD'))")
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "FACEFIT_BLAS_ONE_THREAD")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "True", "1"]  # and fit_scan knows it need not limit BLAS
    env["OPENBLAS_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["2", "True", "None"]


def test_commands_import_open3d_without_its_plotting_packages():
    """cli.main defers dash/plotly (0.35 s of every command's start); Open3D's draw_plotly still works."""
    code = (
        "import sys\n"
        "from facefit.deferred_imports import deferred_plotting_imports, _Placeholder\n"
        "with deferred_plotting_imports():\n"
        "    import open3d as o3d\n"
        "    assert isinstance(sys.modules['dash'], _Placeholder), 'dash was imported for real'\n"
        "    assert not any(n.startswith('dash.') for n in sys.modules), 'a dash submodule was imported'\n"
        "assert 'dash' not in sys.modules and 'plotly' not in sys.modules\n"
        "import numpy as np\n"
        "dp = sys.modules['open3d.visualization.draw_plotly']\n"
        "pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.rand(10, 3)))\n"
        "assert type(dp.get_plotly_fig([pc])).__name__ == 'Figure'\n"
        "import dash\n"
        "assert not isinstance(dash, _Placeholder) and dash.__version__\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_only_the_requested_commands_module_is_imported():
    code = (
        "import sys\n"
        "from facefit.cli import main\n"
        "try:\n"
        "    main(['--config', 'fit', 'status', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "loaded = [m for m in ('facefit.register.fit_cmd', 'facefit.synth.make_db_cmd', 'facefit.demo_cmd', 'numpy') if m in sys.modules]\n"
        "print('status' if 'facefit.status_cmd' in sys.modules else 'no status', loaded)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip().splitlines()[-1] == "status []", out.stdout + out.stderr[-2000:]


def test_the_package_ships_its_data_and_default_configuration():
    """`pip install .` (not editable) must carry facefit/data (the default configuration, the
    annotation files): every file there matches a package-data pattern, and configs/default.toml
    is a link to the shipped file, so the two cannot drift apart."""
    import fnmatch
    import tomllib

    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["facefit"]
    data = sorted(p.relative_to(ROOT / "facefit").as_posix() for p in (ROOT / "facefit" / "data").iterdir())
    assert "data/default.toml" in data and len(data) >= 5
    assert [f for f in data if not any(fnmatch.fnmatch(f, pat) for pat in patterns)] == []
    link = ROOT / "configs" / "default.toml"
    assert link.is_symlink() and link.resolve() == (ROOT / "facefit" / "data" / "default.toml").resolve()


def test_commands_run_from_any_folder_with_the_shipped_defaults(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("FACEFIT_CONFIG", raising=False)
    from facefit.config import DEFAULT_CONFIG

    assert DEFAULT_CONFIG.is_file() and DEFAULT_CONFIG.parent.name == "data"
    assert main(["status", "nowhere"]) == 2  # reached the command: the configuration was found and valid
    assert "nowhere" in _one_line_error(capsys, "status")
