"""Text files of image names (pairs, query lists, poses): one line per entry, fields
split by whitespace, `#` comments: a `#` at the start of a line or after
whitespace, outside quotes, starts one (`photo#1.jpg` is a name), in every list
(`strip_comment`).

A name the reader would not take back as written (`needs_quotes`: one that
starts with `#`, or holds whitespace, a quote or a backslash) is written in
shell quotes (`'a b.jpg' c.jpg`), so every name survives the round trip; all
others, `photo#1.jpg` among them, are written as they are, so the files stay
readable by hloc and COLMAP, whose readers split lines at spaces and know no
quotes. Files are written whole or not at all (a temporary file beside them,
then renamed), so an interrupted run never leaves half a list.
"""

from __future__ import annotations

import os
import re
import shlex
from collections.abc import Iterable
from pathlib import Path

from ..errors import DISK_FULL, DataError, DiskFullError

QUOTING = "'\"\\"  # the characters that quote or escape in a list line


def check_one_line(names: Iterable[str]) -> None:
    """Refuse image names a list file cannot hold, before any work is done on
    them (`quote_name` refuses them too, when the file is written).

    Raises:
        DataError: the first name that holds a line break.
    """
    for name in names:
        if "\n" in name or "\r" in name:
            raise DataError(
                f"the image name {name!r} holds a line break, which a list file "
                "(one entry a line) cannot hold; rename the image"
            )


def needs_quotes(name: str) -> bool:
    """Whether `split_line` would read `name`, written bare, as something else:
    an empty name, one that starts with `#` (a comment, `strip_comment`), or
    one that holds whitespace (two fields) or a `QUOTING` character."""
    return not name or name[0] == "#" or any(c.isspace() or c in QUOTING for c in name)


def quote_name(name: str) -> str:
    """`name` as a field of a list line: as it is, or in shell quotes where it
    `needs_quotes`.

    Raises:
        DataError: `name` holds a line break, which no line can hold.
    """
    check_one_line((name,))
    return shlex.quote(name) if needs_quotes(name) else name


def strip_comment(line: str, quotes: bool = True) -> str:
    """`line` up to its comment: a `#` at its start or after whitespace (as the
    shell reads them; shlex cuts `photo#1.jpg` at the `#`). With `quotes`, a `#`
    inside quotes or after a backslash is part of a name; without, quotes are
    letters (an image list's unquoted line is one name as written)."""
    quote, escaped, field_start = "", False, True
    for k, c in enumerate(line):
        literal = escaped or bool(quote)  # this character is part of a name
        if escaped:
            escaped = False
        elif quote:
            quote = "" if c == quote else quote
            escaped = c == "\\" and quote == '"'
        elif c == "#" and field_start:
            return line[:k]
        elif quotes and c in QUOTING:
            quote, escaped = ("", True) if c == "\\" else (c, False)
        field_start = c.isspace() and not (literal or quote or escaped)
    return line


def split_line(line: str, path: Path, num: int) -> list[str]:
    """The fields of line `num` of `path` (none for a blank or comment line):
    shell quoting, and `strip_comment`'s comments.

    Raises:
        DataError: an unclosed quote, or a backslash outside quotes before a
            letter of a name (a Windows path, which the shell rules would read
            with the backslashes dropped: `sub\\a.jpg` as `suba.jpg`).
    """
    line = strip_comment(line)
    stray = STRAY_BACKSLASH.search(QUOTED.sub("", line))
    if stray:
        name = next(f for f in line.split() if stray.group() in f)
        raise DataError(
            f"line {num} of {path} names '{name}': names use '/' between folders "
            f"(write {name.replace(chr(92), '/')}), and a name holding a backslash "
            "is written in quotes"
        )
    try:
        return shlex.split(line, comments=False)
    except ValueError as err:
        raise DataError(
            f"line {num} of {path} cannot be read ({err}); quote names with "
            "spaces as 'a b.jpg'"
        ) from err


# the quoted parts of a line, and a backslash outside them that escapes nothing
# the shell rules would need escaped (whitespace, a quote, a backslash, a '#')
QUOTED = re.compile(r"'[^']*'" + r'|"(?:\\.|[^"\\])*"')
STRAY_BACKSLASH = re.compile(r"\\[^\s'\"\\#]")


def read_lines(path: Path, what: str) -> list[str]:
    """The lines of the list file `path` (`what` names it in the messages).

    A byte-order mark, as Windows editors write, is not taken for part of the
    first name.

    Raises:
        DataError: `path` is not a readable file of UTF-8 text.
    """
    try:
        return Path(path).read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as err:
        raise DataError(
            f"{what} {path} is not a text file (byte {err.start} is not UTF-8); "
            "pass a list with one entry per line"
        ) from err
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError) as err:
        raise DataError(
            f"{what} {path} is not a file; pass a list with one entry per line"
        ) from err


def write_lines(path: Path, lines: Iterable[str]) -> Path:
    """Write `lines` (each ending in a newline) to `path` atomically."""
    write_text(path, "".join(lines))
    return Path(path)


def write_text(path: Path, text: str) -> None:
    """Write `text` (UTF-8) to `path` whole or not at all (`write_bytes`)."""
    write_bytes(path, text.encode("utf-8"))


def write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` whole or not at all (a same-folder temporary file,
    then `os.replace`), creating the folder.

    Raises:
        DiskFullError: the disk is full (the file at `path` is kept).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as err:
        if err.errno in DISK_FULL:  # named for `path`, not the temporary file
            raise DiskFullError(path) from err
        raise
    finally:
        tmp.unlink(missing_ok=True)


def append_text(path: Path, text: str) -> None:
    """Append `text` (UTF-8) to `path` whole or not at all: on a full disk the
    file is cut back to what it held (a log's last line never half written).

    Raises:
        DiskFullError: the disk is full (the file is as it was).
    """
    path = Path(path)
    size = path.stat().st_size if path.exists() else None
    try:
        with open(path, "a", encoding="utf-8") as f:
            f.write(text)
    except OSError as err:
        if err.errno not in DISK_FULL:
            raise
        if size is None:
            path.unlink(missing_ok=True)
        else:
            os.truncate(path, size)
        raise DiskFullError(path) from err


def check_new(path: Path, overwrite: bool, what: str) -> None:
    """Refuse to replace an existing file unless asked to, before any work.

    Raises:
        DataError: `path` exists and `overwrite` is False, or is a folder (no
            file can replace it, and the run would fail only at its end), or
            lies under a file (its folder cannot be made).
    """
    if Path(path).is_dir():
        raise DataError(f"{what} {path} is a folder; pass the path of a file in it")
    above = next((p for p in Path(path).parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise DataError(
            f"{what} {path} lies under the file {above}, not a folder; choose a "
            "path in a folder"
        )
    if Path(path).exists() and not overwrite:
        raise DataError(
            f"{what} {path} already exists; pass --overwrite to replace it or "
            "choose another path"
        )
