"""User-facing errors: each message is one sentence naming the file and the fix."""

from __future__ import annotations

from pathlib import Path


class OAMatcherError(Exception):
    """Base of every error a user can fix; the CLI prints it without a traceback."""


class ImageError(OAMatcherError):
    """An image that cannot be read (missing, corrupt, truncated, not an image)."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot read image {self.path}: {reason}")


class CheckpointError(OAMatcherError):
    """A weights file that is missing, tampered, truncated or does not fit."""


class DataError(OAMatcherError):
    """A dataset, pairs file, model folder or h5 cache that is missing or malformed."""
