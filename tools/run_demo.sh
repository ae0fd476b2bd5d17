#!/usr/bin/env bash
# Install everything (tools/setup.sh), then run the main job, the whole paper end to end: a simulated
# scan database, every scan registered and textured, the shape model, two synthesised textured faces,
# a morph, a summary and pictures in ./out (or the folder given with --out). Extra arguments go to
# `facefit demo`, e.g. --n 12.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash tools/setup.sh
out=out
for arg in "$@"; do [ "$arg" = "--out" ] && out=""; done
if [ -n "$out" ]; then set -- --out "$out" "$@"; fi
exec .venv/bin/facefit demo "$@"
