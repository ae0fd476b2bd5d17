"""The artifact cache: atomic writes, content digests, artifact keys and completion markers.

A stage writes its artifact into a folder; the folder is complete when its `.key` file (written
last) holds the artifact key, a hash of the stage name, its inputs' contents, its configuration and
the facefit version. A rerun with the same key skips the item; any change makes a new key.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Iterator

from ..errors import FacefitError

KEY_FILE = ".key"


TEMP_MARK = ".tmp."


def _temp_sibling(path: Path, suffix: str = "") -> Path:
    """A unique temporary name in the same folder as `path` (same filesystem, so os.replace is atomic):
    `<stem>.tmp.<pid>.<random><suffix>`, the pattern that .gitignore and stale_temporaries recognise."""
    stem = path.stem if suffix else path.name
    return path.with_name(f"{stem}{TEMP_MARK}{os.getpid()}.{secrets.token_hex(4)}{suffix}")


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _temp_pid(name: str) -> int | None:
    """The writer's pid in a temporary name made by _temp_sibling, or None."""
    head = name.split(TEMP_MARK, 1)[1].split(".", 1)[0] if TEMP_MARK in name else ""
    return int(head) if head.isdigit() else None


def stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """The temporary files and folders directly in `folder` whose writer process is gone from this
    machine (left by a killed run), sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    out = []
    for p in folder.iterdir():
        pid = _temp_pid(p.name)
        if pid is not None and pid != os.getpid() and not pid_alive(pid):
            out.append(p)
    return sorted(out)


def remove_temporaries(folder: str | os.PathLike, only: Path | None = None) -> int:
    """Remove the temporaries of artifact folder `folder`: its `<name>.tmp.*` siblings and the
    `*.tmp.*` files inside it (or just `only`). Call it only while no one else writes the folder
    (the stage runner holds the scan's claim). Returns how many were removed."""
    folder = Path(folder)
    if only is not None:
        victims = [only]
    else:
        victims = list(folder.parent.glob(f"{folder.name}{TEMP_MARK}*")) if folder.parent.is_dir() else []
        if folder.is_dir():
            victims += [p for p in folder.iterdir() if TEMP_MARK in p.name]
    for p in victims:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
    return len(victims)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary file path beside `path` (same suffix); os.replace it onto `path` on success.

    If the body raises, the temporary file is removed and `path` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path, path.suffix)
    try:
        yield tmp
        if not tmp.exists():
            raise FacefitError(f"nothing was written to the temporary file for {path}: the writer must write the yielded path")
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically (temp file in the same folder, fsync, os.replace)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: object) -> Path:
    """Write `obj` as indented, key-sorted JSON to `path` atomically (numpy scalars/arrays allowed)."""
    return atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True, default=_json_default) + "\n")


def _json_default(obj):
    # numpy values without importing numpy here
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; on success it replaces `path` (old contents removed).

    If the body raises, the temporary folder is removed and `path` is left as it was. Readers see
    either the old folder or the new one, except for the instant between two renames.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path)
    tmp.mkdir()
    try:
        yield tmp
        old = None
        if path.exists():
            # a folder cannot be os.replace'd onto a non-empty folder: move the old one aside first
            old = Path(f"{_temp_sibling(path)}.old")
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def check_writable_folder(path: str | os.PathLike, what: str = "the output folder", marker: str | None = None,
                          make: bool = True) -> Path:
    """Check output folder `path` before any work (every command's one check): a FacefitError naming
    `what` (e.g. "--out") when it is a file, when it cannot be written, or, with `marker` (a file the
    command itself writes there), when it is a non-empty folder without that file: a command that
    replaces its folder whole must never take a user's other folder.

    make=True: the folder is made (with its parents) and a file tried in it. make=False: nothing is
    made (an atomic_dir or staged writer makes it when the work succeeds, so a failed command leaves
    no folder behind); the nearest existing folder above `path`, where that writer puts its temporary
    folder, and `path` itself when it exists must be writable."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FacefitError(f"{what} {path} is a file: give a folder (a new or an existing one)")
    if marker and path.is_dir() and any(path.iterdir()) and not (path / marker).exists():
        raise FacefitError(f"{what} {path} exists and is not a folder this command wrote (no {marker} in it): give a "
                           "new or empty folder")
    if not make:
        parent = path.resolve().parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        for folder in [parent] + ([path] if path.is_dir() else []):
            if not os.access(folder, os.W_OK):
                raise FacefitError(f"{what} {path} cannot be written (no write access to {folder}): give a folder you "
                                   "may write")
        return path
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = _temp_sibling(path / ".write-test")
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise FacefitError(f"{what} {path} cannot be written ({exc.strerror or exc}): give a folder you may write") from None
    return path


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 hex digest of a file's bytes."""
    path = Path(path)
    if not path.is_file():
        raise FacefitError(f"cannot hash {path}: it is not a file; give an existing input file")
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def tree_digest(path: str | os.PathLike) -> str:
    """SHA-256 over a folder's files (relative names and contents), ignoring `.key` and temp files."""
    path = Path(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        rel = f.relative_to(path).as_posix()
        if f.name == KEY_FILE or ".tmp." in f.name:
            continue
        h.update(rel.encode() + b"\0" + file_digest(f).encode() + b"\0")
    return h.hexdigest()


def _input_digest(item) -> str:
    if isinstance(item, bytes):
        return "b:" + hashlib.sha256(item).hexdigest()
    if isinstance(item, os.PathLike):
        p = Path(item)
        if p.is_dir():
            return "d:" + tree_digest(p)
        return "f:" + file_digest(p)
    if isinstance(item, str):
        return "s:" + hashlib.sha256(item.encode()).hexdigest()
    raise FacefitError(f"artifact_key input of type {type(item).__name__}: give a Path, str or bytes")


def artifact_key(stage: str, inputs: list, config: dict) -> str:
    """The cache key of one artifact: SHA-256 hex over stage, inputs, config and facefit.__version__.

    inputs: a list of pathlib.Path (hashed by content; a folder by its files), str (hashed as
    text, e.g. a scan id or a parameter) or bytes (hashed as given). Order matters.
    config: a JSON-serialisable dict (the stage's configuration section).
    """
    from .. import __version__

    if not isinstance(stage, str) or not stage:
        raise FacefitError("artifact_key needs a stage name: give a non-empty string")
    try:
        cfg_text = json.dumps(config, sort_keys=True, default=_json_default)
    except TypeError as exc:
        raise FacefitError(f"artifact_key config is not JSON serialisable ({exc}): pass plain values") from exc
    h = hashlib.sha256()
    for part in (f"facefit {__version__}", f"stage {stage}", f"config {cfg_text}"):
        h.update(part.encode() + b"\n")
    for item in inputs:
        h.update(_input_digest(item).encode() + b"\n")
    return h.hexdigest()


def is_complete(artifact_dir: str | os.PathLike, key: str) -> bool:
    """True when `artifact_dir/.key` exists and holds `key` (the artifact was finished for this key)."""
    marker = Path(artifact_dir) / KEY_FILE
    try:
        return marker.read_text().strip() == key
    except (FileNotFoundError, NotADirectoryError):
        return False


def mark_complete(artifact_dir: str | os.PathLike, key: str) -> None:
    """Write `artifact_dir/.key` (atomically, and after every other file of the artifact)."""
    artifact_dir = Path(artifact_dir)
    if not artifact_dir.is_dir():
        raise FacefitError(f"cannot mark {artifact_dir} complete: the folder does not exist; write the artifact first")
    atomic_write_text(artifact_dir / KEY_FILE, key + "\n")
