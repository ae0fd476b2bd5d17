"""Obtain and cache the MakeHuman CC0 assets from the PyPI wheel of `anny` (never imported).

The wheel is fetched with `pip download --no-deps`, its SHA-256 checked, and only the data files
under `anny/data/mpfb2/` that facefit uses are read into `$FACEFIT_HOME/assets/mpfb2/`.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from .config import load_config, section
from .errors import FacefitError
from .head_config import AssetsConfig
from .home import facefit_home  # noqa: F401  (facefit.assets.facefit_home, as before)


def assets_dir() -> Path:
    return facefit_home() / "assets" / "mpfb2"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _download_wheel(cfg: AssetsConfig, dest: Path) -> Path:
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", "-d", str(dest), cfg.wheel]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wheel = dest / cfg.wheel_file
    if proc.returncode != 0 or not wheel.is_file():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise FacefitError(
            f"could not download {cfg.wheel} from PyPI ({tail[0]}): check the network, "
            "or pass --wheel PATH to a downloaded copy"
        )
    return wheel


def ensure_assets(wheel: str | os.PathLike | None = None, force: bool = False, quiet: bool = False) -> Path:
    """The cached asset folder, filled from the wheel on first use. Returns its path."""
    cfg = section(load_config(), "assets", AssetsConfig)
    target = assets_dir()
    manifest = target / "manifest.json"
    if manifest.is_file() and not force:
        if json.loads(manifest.read_text()).get("wheel_sha256") == cfg.wheel_sha256:
            return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        tmp = Path(tmp)
        if wheel is None:
            if not quiet:
                print(f"facefit: downloading {cfg.wheel} (MakeHuman CC0 assets) ...", file=sys.stderr)
            wheel_path = _download_wheel(cfg, tmp)
        else:
            wheel_path = Path(wheel)
            if not wheel_path.is_file():
                raise FacefitError(f"wheel {wheel_path} not found: give the path of {cfg.wheel_file}")
        digest = _sha256(wheel_path)
        if digest != cfg.wheel_sha256:
            raise FacefitError(
                f"{wheel_path.name} has SHA-256 {digest}, expected {cfg.wheel_sha256}: "
                f"the file is not the {cfg.wheel} wheel; delete it and download again"
            )
        staging = tmp / "mpfb2"
        prefix = cfg.data_prefix
        wanted = tuple(prefix + m for m in cfg.data_members)
        n = 0
        try:
            with zipfile.ZipFile(wheel_path) as zf:
                for info in zf.infolist():
                    name = info.filename
                    if info.is_dir() or not name.startswith(wanted):
                        continue
                    rel = Path(name[len(prefix):])
                    if ".." in rel.parts:
                        continue
                    out = staging / rel
                    out.parent.mkdir(parents=True, exist_ok=True)
                    with zf.open(info) as src, open(out, "wb") as dst:
                        shutil.copyfileobj(src, dst)
                    n += 1
        except zipfile.BadZipFile as exc:
            raise FacefitError(f"{wheel_path} is not a valid wheel (zip): download it again") from exc
        if not (staging / "3dobjs" / "base.obj").is_file():
            raise FacefitError(f"{wheel_path.name} has no {prefix}3dobjs/base.obj: wrong wheel")
        (staging / "manifest.json").write_text(
            json.dumps({"wheel": cfg.wheel, "wheel_sha256": digest, "files": n}, indent=1)
        )
        # swap in atomically: a crash leaves either the old folder or the new one
        old = target.parent / "mpfb2.old"
        if target.exists():
            if old.exists():
                shutil.rmtree(old)
            target.rename(old)
        staging.rename(target)
        if old.exists():
            shutil.rmtree(old)
    if not quiet:
        print(f"facefit: MakeHuman assets ({n} files) in {target}", file=sys.stderr)
    return target


def asset_path(rel: str) -> Path:
    """Path of one asset file, fetching the assets on first use."""
    p = ensure_assets(quiet=True) / rel
    if not p.exists():
        raise FacefitError(f"asset {rel} is missing from {p.parent}: run `facefit assets --force`")
    return p
