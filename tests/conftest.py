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
    import sys

    def load(name: str):
        path = Path(__file__).resolve().parents[1] / "pipelines" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # where dataclasses look their module up
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture(scope="session")
def tilted_photo(shared_data):
    """``tilted_photo(x, y)`` -> (photo, copy, H): a real photo and a copy of it seen
    tilted far back, the copy's top corners at (x w, y h) and ((1 - x) w, y h), its
    bottom ones at the photo's; H (3, 3) maps the photo's pixels to the copy's."""
    import cv2
    import numpy as np

    from oamatcher_sfm.io.images import read_image

    photo = read_image(shared_data / "train_photos" / "test" / "100007.jpg")
    h, w = photo.shape[:2]
    corners = np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])

    def make(x: float, y: float):
        top = [[x * w, y * h], [(1 - x) * w, y * h], [w - 1, h - 1], [0, h - 1]]
        H = cv2.getPerspectiveTransform(corners, np.float32(top)).astype(np.float64)
        return photo, cv2.warpPerspective(photo, H, (w, h)), H

    return make


class CountingMatcher:
    """A matcher that reuses features (`extract` / `match_features`), counting the
    pairs it matches in ``calls``."""

    def __init__(self, matcher):
        self.inner, self.calls = matcher, 0
        self.conf = matcher.conf

    def extract(self, image, **kw):
        return self.inner.extract(image, **kw)

    def match_features(self, f0, f1):
        self.calls += 1
        return self.inner.match_features(f0, f1)

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.fixture
def counting():
    """``counting(matcher)``: `matcher` wrapped to count its network matches
    (`CountingMatcher`)."""
    return CountingMatcher


@pytest.fixture
def disk_with_room(monkeypatch):
    """``disk_with_room(module, room)``: the files ``module`` opens for writing
    take ``room`` bytes in all, then raise the OSError of a full disk (ENOSPC)."""
    import builtins
    import errno

    def fill(module, room: int) -> None:
        left = [room]

        class Filling:
            def __init__(self, f):
                self.f = f

            def write(self, data) -> int:
                n = min(len(data), left[0])
                text = isinstance(data, str)  # a text file: its characters
                self.f.write(data[:n] if text else bytes(memoryview(data)[:n]))
                left[0] -= n
                if n < len(data):
                    raise OSError(errno.ENOSPC, "No space left on device")
                return n

            def __getattr__(self, name):
                return getattr(self.f, name)

            def __enter__(self):
                return self

            def __exit__(self, *exc) -> None:
                self.f.close()

        def opened(path, mode="r", *args, **kwargs):
            f = builtins.open(path, mode, *args, **kwargs)
            return Filling(f) if "w" in mode or "a" in mode else f

        monkeypatch.setattr(module, "open", opened, raising=False)

    return fill
