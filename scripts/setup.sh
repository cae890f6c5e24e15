#!/usr/bin/env bash
# Sets up .venv with everything dmps-verify needs (CPU PyTorch pinned first, so that no CUDA
# build is pulled in), then installs the project in editable mode with its dev, bench and ray extras.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --disable-pip-version-check torch==2.13.0
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[dev,bench,ray]"
