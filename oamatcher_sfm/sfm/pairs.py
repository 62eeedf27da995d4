"""Image pairs to match: selection strategies and the hloc pairs-file format.

A pair is a tuple `(name0, name1)` of image names relative to the image root, with
`/` as separator. Files hold one pair per line, `name0 name1`, as hloc writes them.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..errors import DataError

Pair = tuple[str, str]


def pairs_exhaustive(names: Sequence[str]) -> list[Pair]:
    """All unordered pairs `(names[i], names[j])`, i < j, in the order of `names`."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def pairs_sequential(names: Sequence[str], window: int) -> list[Pair]:
    """Each image with the next `window` images in the order of `names` (videos)."""
    if window < 1:
        raise ValueError(f"sequential pairs need a window of at least 1, got {window}")
    return [
        (a, names[j])
        for i, a in enumerate(names)
        for j in range(i + 1, min(i + 1 + window, len(names)))
    ]


def write_pairs(path: Path, pairs: Sequence[Pair]) -> Path:
    """Write `pairs` to `path`, one `name0 name1` line each."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def read_pairs(path: Path) -> list[Pair]:
    """Read a pairs file; blank lines and `#` comments are ignored.

    Raises:
        DataError: the file is missing or a line does not hold two names.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(
            f"pairs file {path} does not exist; write one `name0 name1` "
            "line per pair or use `oamatcher-sfm pairs`"
        )
    pairs = []
    for num, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise DataError(
                f"line {num} of pairs file {path} has {len(parts)} "
                "fields; each line must be `name0 name1`"
            )
        pairs.append((parts[0], parts[1]))
    return pairs
