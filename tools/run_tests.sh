#!/usr/bin/env bash
# Install everything (tools/setup.sh), lint the tree (ruff: pyflakes, pycodestyle, import order; the
# rules are in pyproject.toml), then run the whole test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash tools/setup.sh
.venv/bin/ruff check .
exec .venv/bin/python -m pytest -q "$@"
