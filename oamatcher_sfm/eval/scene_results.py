"""The benchmarks' results of one scene, kept so a rerun reuses what is finished,
and their reports, written after each scene.

A benchmark of pipelines/ stops part way when it is interrupted; its rerun with
the same --work picks each result up again, but only one made by the same thing:
every result is stored with the key it was made under (the scene's files, the
weights' sha256, the options, the code's sources, the host and its thread count)
and reused only under an equal key. One made
otherwise, a file that cannot be read, or a result that failed is run again. The
files are written whole or not at all (`io/lists.write_text`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import platform
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch

from .. import __version__
from ..io.images import file_digest
from ..io.lists import write_text
from ..matcher import DEFAULT_WEIGHTS
from .export import to_json

logger = logging.getLogger(__name__)
PACKAGE = Path(__file__).resolve().parents[1]


def files_identity(folder: Path) -> list[list[Any]]:
    """[name relative to `folder`, size, mtime_ns] of each file under it, sorted:
    what a scene's results are made from, without reading every image."""
    rows = []
    for path in sorted(Path(folder).rglob("*")):
        if path.is_file():
            name, stat = path.relative_to(folder).as_posix(), path.stat()
            rows.append([name, stat.st_size, stat.st_mtime_ns])
    return rows


def weights_identity(weights: str | Path | None) -> str:
    """The sha256 of the checkpoint `weights` names (None: the shipped one), or
    "random"; a missing file as "missing PATH" (its run fails with its own
    message)."""
    if weights == "random":
        return "random"
    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    return file_digest(path) if path.is_file() else f"missing {path}"


def sources_digest(roots: Iterable[Path]) -> str:
    """sha256 over the `.py` files under `roots` (each file's path relative to its
    root, then its bytes), in sorted order."""
    digest = hashlib.sha256()
    for root in roots:
        for path in sorted(Path(root).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0")
            digest.update(path.read_bytes())
    return digest.hexdigest()


@functools.cache
def code_identity() -> str:
    """The digest of the package's sources and, in a source checkout, of the
    pipelines/ scripts beside it: a result made by other code is run again (the
    version alone stays the same across commits)."""
    scripts = PACKAGE.parent / "pipelines"
    return sources_digest([PACKAGE, *([scripts] if scripts.is_dir() else [])])


def result_key(**parts: Any) -> dict[str, Any]:
    """`parts` as the JSON they are stored as, with the package version, the
    code's digest and the machine the figures (times among them) come from."""
    machine = {"host": platform.node(), "threads": torch.get_num_threads()}
    made_by = {"version": __version__, "code": code_identity(), "machine": machine}
    return json.loads(to_json({**made_by, **parts}))


def stored_result(path: Path, key: dict[str, Any]) -> dict[str, Any] | None:
    """The result stored in `path` under `key`; None where there is none, it was
    made under another key, or the file cannot be read (with a warning)."""
    if not path.is_file():
        return None
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
        old_key, result = stored["key"], stored["result"]
        if not isinstance(result, dict):
            raise TypeError(f"the result is a {type(result).__name__}, not an object")
    except (OSError, ValueError, KeyError, TypeError) as err:
        logger.warning("%s cannot be read (%s); it is run again", path, err)
        return None
    if old_key != key:
        logger.info("%s was made with other data, weights or options: run again", path)
        return None
    return result


def reuse_or_run(
    path: Path, key: dict[str, Any], run: Callable[[], dict[str, Any]]
) -> dict[str, Any]:
    """The result stored in `path` under `key` (logged as reused), else `run()`'s,
    stored there under `key` unless it failed (an `error` in it or its values):
    a rerun tries a failure again."""
    result = stored_result(path, key)
    if result is not None:
        logger.info("reused %s (same data, weights and options)", path)
        return result
    path.unlink(missing_ok=True)  # not left to describe what `run` replaces
    result = run()
    if not failed(result):
        write_text(path, to_json({"key": key, "result": result}))
    return result


def failed(result: dict[str, Any]) -> bool:
    """Whether `result`, or a dict among its values, holds an `error`."""
    parts = [result, *(v for v in result.values() if isinstance(v, dict))]
    return any("error" in part for part in parts)


def cached_matching(counts: dict[str, Any] | None, output: Path) -> str | None:
    """Why the match time of the reconstruction in `output` is not the matcher's:
    some of its pairs (`counts`, its summary's `match`) were read from the
    raw_matches.h5 of an earlier run there (a rerun under another key, a resumed
    or a failed part); None where every pair was matched now."""
    counts = counts or {}
    skipped = counts.get("skipped", 0)
    if not skipped:
        return None
    return (
        f"{skipped} of {counts.get('pairs')} pairs were read from raw_matches.h5 "
        "of an earlier run, so the match time is not the matcher's; delete "
        f"{output} and {output}.result.json to time it"
    )


def write_report(path: Path, report: dict[str, Any], finished: bool) -> None:
    """`report` as strict JSON in `path` (whole or not at all) with `finished`:
    written after each scene, so an interrupted benchmark keeps the scenes it ran."""
    write_text(path, to_json(report | {"finished": finished}))
