"""`facefit <command>`: one subcommand per stage.

The convention, for every command (a new stage adds one line to COMMANDS):
- the command is a module `<area>/<name>_cmd.py` (e.g. facefit/synth/make_db_cmd.py) with
  `add_arguments(parser)` and `run(args) -> int`; it parses and checks its options and calls the
  stage's Python API beside it (synth/make_db.py's make_db), which scripts and the demo call too;
- it is imported only when its command runs (importing every stage costs start-up time);
- its results go to stdout, progress and warnings to stderr; exit 0 on success, 1 when some items
  of a batch failed (recorded in the catalog), 2 on bad input: a FacefitError, printed as one line;
- inputs and the output location are checked before any work (pipeline.cache.check_writable_folder);
- a per-scan batch stage runs through pipeline.stage.run_stage over DatabaseLayout(db)'s folders;
- a thin script in tools/ (tools/fit.py) runs `facefit <command>`.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# before numpy loads: the fits solve many small (~350 x 350) systems, which multi-threaded BLAS only
# slows down, badly so on a busy machine (one prior fit: 0.47 s on one thread, 3.6 s on two threads
# at load 3 on 2 cores); Open3D's own threads are not affected. A user's setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
if "numpy" not in sys.modules and os.environ["OPENBLAS_NUM_THREADS"] == os.environ["MKL_NUM_THREADS"] == "1":
    # BLAS starts on one thread in this process and its children: fit_scan need not limit it (8 ms)
    os.environ["FACEFIT_BLAS_ONE_THREAD"] = "1"

from . import __version__
from .deferred_imports import defer_numpy_submodules, deferred_plotting_imports, plain_scipy_docstrings
from .errors import FacefitError

# (command, module, one-line help); modules are imported only when their command runs
COMMANDS = [
    ("assets", "facefit.assets_cmd", "download (hash-checked) and cache the MakeHuman CC0 assets"),
    ("make-db", "facefit.synth.make_db_cmd", "simulate a database of face scans (cylindrical or structured light) with ground truth"),
    ("clean", "facefit.clean_cmd", "clean a scan (NaNs, degenerate faces, islands, outliers, spikes) and report"),
    ("fit", "facefit.register.fit_cmd", "fit the generic head to one scan"),
    ("register", "facefit.register.register_cmd", "fit every scan of a database (process pool or Dask)"),
    ("landmarks", "facefit.io.landmarks_cmd", "edit (Open3D picking window) or convert landmark files"),
    ("status", "facefit.status_cmd", "what a database holds and what each stage did (catalog counts, timings, errors)"),
    ("build-model", "facefit.model.build_cmd", "build the anthropometric shape model (region PCA + RBF) from fits"),
    ("model-info", "facefit.model.info_cmd", "a shape model's regions, eigenmeshes and measurement catalogue; export eigenmeshes"),
    ("measure", "facefit.model.measure_cmd", "the catalogue's anthropometric measurements of one head"),
    ("synthesize", "facefit.model.synthesize_cmd", "a new head (or an edited person) from anthropometric measurements"),
    ("demo", "facefit.demo_cmd", "the main job on the embedded default data, results and pictures in one folder"),
    ("texture", "facefit.texture.texture_cmd", "the full-head cylindrical texture and ear textures of a fit (head.obj, head.glb, ...)"),
    ("process", "facefit.texture.process_cmd", "fit + texture + ears of one scan in one go"),
    ("morph", "facefit.texture.morph_cmd", "morph between two heads (geometry and texture): OBJ frames, renders, GIF/MP4"),
    ("studio", "facefit.studio.studio_cmd", "the anthropometric slider window: make or edit a head by its measurements (Open3D)"),
    ("view", "facefit.studio.view_cmd", "inspect a scan, a fit over its scan, a textured head or a database's fits (Open3D)"),
]


def _requested_command(argv: list[str]) -> str | None:
    """The command named in argv (its first word that is not an option or --config's value), or None."""
    words = iter(argv)
    for a in words:
        if a == "--config":
            next(words, None)
        elif not a.startswith("-"):
            return a
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; with argv, only the requested command's module is imported for its arguments
    (importing every stage's module costs 0.2 s of each command's start)."""
    parser = argparse.ArgumentParser(prog="facefit", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"facefit {__version__}")
    parser.add_argument("--config", help="TOML file merged over the default configuration (configs/default.toml)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = None if argv is None else _requested_command(argv)
    for name, module, help_text in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if argv is None or name == wanted:
            importlib.import_module(module).add_arguments(p)
    return parser


def keep_freed_memory() -> None:
    """Let glibc's malloc keep and reuse freed memory (mallopt): by default each array of 128 kB or more
    is mapped anew and returned when freed, so the fit's many large temporaries fault their pages in
    again every time (~100k page faults, 0.1 s of system time a fit). Nothing on other C libraries."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3
        libc.mallopt(m_mmap_threshold, 512 << 20)
        libc.mallopt(m_trim_threshold, 1 << 30)
        libc.mallopt(m_top_pad, 64 << 20)
    except (OSError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    """Run `facefit ARGV`; returns the exit status. Without argv (the process's entry: the `facefit`
    script, `python -m facefit.cli`) a command that returns ends the process at once (leave_now)."""
    if argv is None:
        keep_freed_memory()
        leave_now(_main(sys.argv[1:]))
    return _main(list(argv))


def leave_now(status: int) -> None:
    """End the process with status after the atexit handlers and a flush of stdout and stderr, without
    the interpreter's teardown (freeing every module and array, Open3D's and its threads' shutdown:
    0.1-0.25 s after a fit, `python tools/bench_fit_wall.py`). Every output file is closed by then
    (atomic writes); while another non-daemon Python thread runs, the normal exit waits for it."""
    import atexit
    import threading

    if any(t.is_alive() and not t.daemon and t is not threading.main_thread() for t in threading.enumerate()):
        sys.exit(status)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing left to say
            pass
    os._exit(status)


def _main(argv: list[str]) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    saved_config = os.environ.get("FACEFIT_CONFIG")
    if args.config:
        # through the environment, so that spawned worker processes read the same configuration
        os.environ["FACEFIT_CONFIG"] = args.config
    try:
        from .config import load_config

        load_config()  # a bad configuration is refused before any work
        defer_numpy_submodules()  # before scipy loads: 0.05-0.07 s of CPU
        with deferred_plotting_imports(), plain_scipy_docstrings():  # 0.35 s and 0.07 s of every command's start
            return int(importlib.import_module(args._module).run(args) or 0)
    except FacefitError as exc:
        print(f"facefit {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"facefit {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # a reader that stopped early (`facefit status DB --fits | head`) is no error, as for any Unix
        # filter; stdout goes to /dev/null so that the interpreter's own flush at exit does not fail again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    finally:
        # main() may be called in-process (demo, tests): leave the environment as it was
        if saved_config is None:
            os.environ.pop("FACEFIT_CONFIG", None)
        else:
            os.environ["FACEFIT_CONFIG"] = saved_config


if __name__ == "__main__":
    sys.exit(main())
