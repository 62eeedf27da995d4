"""Shared fixtures. Tests that need the staged data read it from ../shared/data.

Without the data those tests skip, unless OAMATCHER_REQUIRE_DATA=1 (set by CI),
where a missing folder is an error so that nothing passes vacuously.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

_DEFAULT = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = Path(os.environ.get("OAMATCHER_SHARED_DATA", _DEFAULT))
    if not (root / "README.md").exists():
        if os.environ.get("OAMATCHER_REQUIRE_DATA") == "1":
            pytest.fail(f"staged data not found at {root} (OAMATCHER_SHARED_DATA)")
        pytest.skip(f"staged data not found at {root}")
    return root


@pytest.fixture(scope="session")
def pipeline_script():
    """A script of ``pipelines/`` as a module: ``pipeline_script("train_campaign")``."""
    import importlib.util

    def load(name: str):
        path = Path(__file__).resolve().parents[1] / "pipelines" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
