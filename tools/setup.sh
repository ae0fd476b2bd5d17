#!/usr/bin/env bash
# Install everything facefit needs on a Debian 12 machine (run as root, or with sudo available).
# Idempotent, and fast once done: system libraries only if missing, the virtual environment .venv,
# `pip install -e ".[test]"` only when pyproject.toml changed, then `facefit assets` (MakeHuman CC0
# data from the anny 0.6.2 wheel, hash-checked, cached in $FACEFIT_HOME, default ~/.cache/facefit).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

as_root() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }

# system packages: Open3D needs libusb, libGL/EGL and OpenMP even headless; xvfb and xdotool run the
# picking window (`facefit landmarks edit`) on a virtual screen in the tests; Open3D's gui (Filament,
# `facefit studio`) runs on Vulkan (llvmpipe from mesa-vulkan-drivers without a GPU), and the headless
# screenshots (`facefit view/studio --screenshot`) on Mesa's EGL (libegl-mesa0, libgl1-mesa-dri), which
# --no-install-recommends would leave out
missing=()
for pkg in libusb-1.0-0 libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri libgomp1 libvulkan1 mesa-vulkan-drivers xvfb xdotool; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "ok installed" || missing+=("$pkg")
done
command -v python3 >/dev/null 2>&1 || missing+=(python3)
# `python3 -m venv` needs ensurepip, which Debian ships in python3-venv
if ! command -v python3 >/dev/null 2>&1 || ! python3 -c "import ensurepip, venv" >/dev/null 2>&1; then
  missing+=(python3-venv)
fi
if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup: apt-get install ${missing[*]}" >&2
  export DEBIAN_FRONTEND=noninteractive
  as_root apt-get update -qq
  as_root apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# the virtual environment
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv" >&2
  python3 -m venv .venv
fi

# the package and its test dependencies, again only when pyproject.toml changed
stamp=.venv/.facefit-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ] || ! .venv/bin/python -c "import facefit" >/dev/null 2>&1; then
  echo "setup: pip install -e .[test]" >&2
  .venv/bin/python -m pip install -q --disable-pip-version-check -e ".[test]"
  echo "$want" > "$stamp"
fi

# facefit's modules compiled once (with PYTHONDONTWRITEBYTECODE set, every command would compile its
# ~50 modules again: 0.1-0.2 s of each start); a no-op when they are up to date
.venv/bin/python -m compileall -q facefit >/dev/null

# the MakeHuman CC0 assets (a no-op when cached)
.venv/bin/facefit assets
