"""User-facing errors: each message is one sentence naming the file and the fix."""

from __future__ import annotations

import errno
from collections.abc import Iterator
from pathlib import Path

DISK_FULL = (errno.ENOSPC, errno.EDQUOT)  # no space left, or over the quota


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


class DiskFullError(OAMatcherError):
    """A file not written because its disk (or the user's quota) is full; what
    was there before is kept. `resumes`: whether a rerun of the command goes on
    from what it wrote (false: it starts over, `sfm/output.starting_over`)."""

    def __init__(self, path: str | Path, resumes: bool = True):
        self.path, self.resumes = Path(path), resumes
        rerun = "to resume" if resumes else "(it starts over)"
        super().__init__(
            f"the disk is full: {self.path} could not be written (what was there "
            "is kept); free space or choose another folder, and rerun the same "
            f"command {rerun}"
        )


def _chain(err: BaseException | None) -> Iterator[BaseException]:
    """`err`, then the errors it was raised from or while handling, each once."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        yield err
        seen.add(id(err))
        err = err.__cause__ or err.__context__


def interrupted(err: BaseException) -> bool:
    """Whether `err` is a Ctrl-C (or SIGTERM, `cli.sigterm_as_ctrl_c`), or an
    error raised because of one: an import interrupted in C code fails as an
    ImportError, which pycolmap's turns into a RuntimeError."""
    return any(isinstance(e, KeyboardInterrupt) for e in _chain(err))


def disk_full(err: BaseException) -> bool:
    """Whether `err` is, or was raised because of, an OSError of a full disk or
    quota (`DISK_FULL`): torch.save's own error of one is a RuntimeError."""
    return any(isinstance(e, OSError) and e.errno in DISK_FULL for e in _chain(err))


def one_line(err: BaseException) -> str:
    """`err` in one line, for a summary: the first line of an `OAMatcherError`'s
    sentence, else of the error's text after its type (`OSError: [Errno 28] ...`)."""
    lines = str(err).strip().splitlines()
    first = lines[0] if lines else ""
    if isinstance(err, OAMatcherError):
        return first
    return f"{type(err).__name__}: {first}" if first else type(err).__name__
