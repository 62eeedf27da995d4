#!/usr/bin/env bash
# Creates .venv with the known-good versions and installs oamatcher-sfm into it.
# torch is installed first and pinned: a bare `torch` requirement with nothing
# installed would pull a multi-GB CUDA build. GPU users: install your torch
# build first (any 2.x), then `pip install -e .` keeps it.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -c constraints.txt -e ".[test]"
