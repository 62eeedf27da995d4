"""The output folder of a run: one run at a time, old results replaced at the end.

- `OutputLock`: `output/.oamatcher-sfm.lock` holds the process id, host, start time
  and command of the run that writes there; a second run is refused with those
  facts, and the lock of a process that is gone (same host) is taken over.
- `check_output`: a finished run is replaced only with `overwrite`, a folder of
  someone else's files never; nothing is written or deleted.
- `Staging`: a run writes its derived files into `output/.staging` and moves them
  into place at the end (`commit`), so a run that fails before (bad weights,
  no overlap) leaves the previous results as they were.
- `recorded(output, summary)`: the `Run` a pipeline fills (summary, stage times,
  staging), closed by `finish_run` however it ends: a summary that says
  `finished`, or where and why it `stopped`.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import (
    DISK_FULL,
    DataError,
    DiskFullError,
    OAMatcherError,
    interrupted,
    one_line,
)
from ..io.lists import write_text

logger = logging.getLogger(__name__)

LOCK_NAME = ".oamatcher-sfm.lock"
STAGING_NAME = ".staging"
DERIVED = (
    "pairs.txt",
    "features.h5",
    "matches.h5",
    "database.db",
    "sparse",
    "points.ply",
    "model.png",
    "pairs.png",
)
_UNREADABLE_LOCK_AGE_S = 60.0  # a lock being written is read back in well under this


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _read_lock(path: Path) -> dict | None:
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) else None


class OutputLock:
    """Exclusive use of an output folder by this process (a context manager).

    `taken_over` says whose stale lock was replaced (None: there was none), for
    the run's log, which is opened only once the folder is ours; `flag`: the
    option that names the folder, for the messages.

    Raises:
        DataError: another live run holds the folder, or it cannot be written.
    """

    def __init__(self, output: Path, name: str = LOCK_NAME, flag: str = "--output"):
        self.output, self.flag = Path(output), flag
        self.path = self.output / name
        self.info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": " ".join(sys.argv),
        }
        self.taken_over: str | None = None
        # the folders this lock makes, deepest first: removed again if left empty
        self.made: list[Path] = []

    def __enter__(self) -> OutputLock:
        try:
            self.made = [
                p for p in (self.output, *self.output.parents) if not p.exists()
            ]
            self.output.mkdir(parents=True, exist_ok=True)
            self._acquire()
        except PermissionError as err:
            raise DataError(
                f"cannot write to {self.flag} {self.output} ({err.strerror}); choose "
                "a folder you can write to"
            ) from err
        except (FileExistsError, NotADirectoryError) as err:  # it, or a parent
            raise DataError(
                f"{self.flag} {self.output} is a file or lies under one "
                f"({err.filename}); give a folder"
            ) from err
        return self

    def _acquire(self) -> None:
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                self._take_over_if_stale()
                continue
            self._write(fd)
            return
        raise DataError(f"cannot take the lock {self.path}; remove it and run again")

    def _write(self, fd: int) -> None:
        """The lock's facts into the new lock file `fd`; a lock not written whole
        is removed (a rerun would take an empty one for another run's).

        Raises:
            DiskFullError: the disk is full (the folders the lock made removed).
        """
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(self.info, f)
        except OSError as err:
            self.path.unlink(missing_ok=True)
            self._remove_made()
            if err.errno in DISK_FULL:
                raise DiskFullError(self.path) from err
            raise

    def _take_over_if_stale(self) -> None:
        other = _read_lock(self.path)
        if other is None:
            try:
                age = time.time() - self.path.stat().st_mtime
            except FileNotFoundError:
                return
            if age < _UNREADABLE_LOCK_AGE_S:
                raise DataError(
                    f"{self.flag} {self.output} is being locked by another run "
                    f"({self.path}); wait for it or choose another {self.flag}"
                )
        elif other.get("host") != self.info["host"] or _alive(int(other["pid"])):
            raise DataError(
                f"{self.flag} {self.output} is in use by another run (pid "
                f"{other.get('pid')} on {other.get('host')}, started "
                f"{other.get('started')}: {other.get('command')}); wait for it to "
                f"finish or choose another {self.flag} (if it is gone, delete "
                f"{self.path})"
            )
        whose = "unreadable" if other is None else f"pid {other.get('pid')}"
        self.taken_over = (
            f"taking over the lock {self.path} of a run that is gone ({whose})"
        )
        self.path.unlink(missing_ok=True)

    def __exit__(self, *exc) -> None:
        if _read_lock(self.path) == self.info:
            self.path.unlink(missing_ok=True)
        self._remove_made()

    def _remove_made(self) -> None:
        for folder in self.made:  # a run refused or stopped before writing leaves none
            try:
                folder.rmdir()
            except OSError:  # not empty (the run wrote there), or gone
                break


def finished(output: Path) -> bool:
    """A summary.json of a run that got to the end (not failed or interrupted)."""
    try:
        return bool(json.loads((Path(output) / "summary.json").read_text())["finished"])
    except (OSError, ValueError, KeyError, TypeError):
        return False


def check_output(output: Path, overwrite: bool, inputs: tuple[Path, ...] = ()) -> None:
    """Refuse a finished run without `overwrite`, a file, a folder of foreign
    files, or one where the derived files replaced at the end would remove
    `inputs` (what the run reads: `--output proj` of a COLMAP project whose
    reference model is `proj/sparse/0`); writes nothing.

    Raises:
        DataError: one of these.
    """
    output = Path(output)
    for name in DERIVED:
        where = output.resolve() / name
        for read in map(Path.resolve, map(Path, inputs)):
            if where == read or where in read.parents:
                raise DataError(
                    f"--output {output} would replace {output / name}, which holds "
                    f"{read} that the run reads; choose another --output"
                )
    if output.exists() and not output.is_dir():
        raise DataError(f"--output {output} is a file; give a folder")
    if finished(output) and not overwrite:
        raise DataError(
            f"{output} already holds a finished run (summary.json); pass --overwrite "
            "to replace it (cached matches are reused) or choose another --output"
        )
    ours = any((output / n).exists() for n in ("summary.json", "reconstruct.log"))
    if output.is_dir() and _foreign_files(output) and not ours:
        if not overwrite:
            raise DataError(
                f"--output {output} is not empty and holds no oamatcher-sfm run; "
                "choose an empty folder or pass --overwrite to write into it"
            )
        # --overwrite writes beside someone's files, never over them: the end of
        # the run replaces these names, failed or not
        taken = [n for n in DERIVED if (output / n).exists()]
        if taken:
            raise DataError(
                f"--output {output} holds no oamatcher-sfm run, and the run would "
                f"replace its {', '.join(taken)}; choose another --output"
            )


def _foreign_files(output: Path) -> bool:
    return any(p.name not in (LOCK_NAME, STAGING_NAME) for p in output.iterdir())


class Staging:
    """Derived files of a run, written beside the old ones and swapped in at the end."""

    def __init__(self, output: Path):
        self.output = Path(output)
        self.dir = self.output / STAGING_NAME
        if self.dir.exists():
            shutil.rmtree(self.dir)  # left by a run that was killed
        self.dir.mkdir(parents=True)

    def __truediv__(self, name: str) -> Path:
        return self.dir / name

    def commit(self) -> None:
        """Replace the derived files of `output` with the staged ones."""
        for name in DERIVED:
            _remove(self.output / name)
            if (self.dir / name).exists():
                (self.dir / name).replace(self.output / name)
        shutil.rmtree(self.dir, ignore_errors=True)

    def discard(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def write_summary(output: Path, summary: dict, name: str = "summary.json") -> None:
    """Write output/summary.json atomically (a reader never sees half a file)."""
    write_text(Path(output) / name, json.dumps(summary, indent=2, default=str))


@contextmanager
def run_log(
    output: Path, lock: OutputLock | None = None, name: str = "reconstruct.log"
):
    """Every INFO and higher record of the package appended to `output/name`
    (first, that `lock` took over a stale lock, if it did)."""
    handler = logging.FileHandler(Path(output) / name, mode="a", encoding="utf-8")
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("[%(asctime)s %(levelname)s] %(message)s"))
    package = logging.getLogger("oamatcher_sfm")
    level = package.level
    if package.getEffectiveLevel() > logging.INFO:
        package.setLevel(logging.INFO)
    package.addHandler(handler)
    if lock is not None and lock.taken_over:
        logger.warning(lock.taken_over)
    try:
        yield handler
    finally:
        package.removeHandler(handler)
        package.setLevel(level)
        handler.close()


def finish_run(
    output: Path, summary: dict, staging: Staging | None, replacing: bool
) -> None:
    """Swap the staged files in (a finished run, or nothing to protect), else drop
    them and keep the previous run; then write the summary beside it (as
    summary.failed.json when the previous run is kept; the one of an earlier
    failed rerun is removed once summary.json is replaced)."""
    done = bool(summary.get("finished"))
    keep = done or not replacing
    if staging is not None and keep:
        staging.commit()
    elif staging is not None:
        staging.discard()
    name = "summary.json" if keep else "summary.failed.json"
    if not keep:
        logger.warning("the previous run in %s is kept (see %s)", output, name)
    write_summary(output, summary, name)
    if keep:  # a failed rerun's summary, of a run this one has replaced
        (Path(output) / "summary.failed.json").unlink(missing_ok=True)


class StageTimer:
    """Seconds spent in each named stage, for summary.json, and the stage an
    error or interrupt stopped (`stopped_in`)."""

    def __init__(self):
        self.times: dict[str, float] = {}
        self._stopped: tuple[BaseException, str] | None = None

    @contextmanager
    def stage(self, name: str):
        start = time.perf_counter()
        logger.info("stage %s", name)
        try:
            yield
        except BaseException as err:
            if self._stopped is None or self._stopped[0] is not err:
                self._stopped = (err, name)  # the innermost stage it left
            raise
        finally:
            self.times[name] = round(time.perf_counter() - start, 3)

    def stopped_in(self, err: BaseException) -> str | None:
        """The stage `err` was raised in; None: between stages."""
        if self._stopped is not None and self._stopped[0] is err:
            return self._stopped[1]
        return None


@dataclass
class Run:
    """One run as it goes: its folder, the summary it fills, the seconds of each
    stage and the staging folder of its derived files (once there is one)."""

    output: Path
    summary: dict
    timer: StageTimer = field(default_factory=StageTimer)
    stage: Staging | None = None


@contextmanager
def recorded(
    output: Path, summary: dict, stage: Staging | None = None, resumes: bool = True
) -> Iterator[Run]:
    """The `Run` of a pipeline in the locked `output`: its summary says how it ended
    (`finished` true; or false, with where and why it `stopped`, and the `error`
    of a failure, a full disk as `unstaged` says it: `resumes`, whether a rerun
    goes on from what it wrote) and `finish_run` swaps the staged files in (or
    keeps the previous run) and writes it, whatever happens."""
    run = Run(Path(output), summary, stage=stage)
    replacing = finished(output)
    try:
        yield run
        summary["finished"] = True
    except BaseException as err:
        shown = unstaged(err, run.stage, resumes)
        summary.update(finished=False, stopped=stopped(err, run.timer, shown))
        if not interrupted(err):  # an interrupted run resumes; a failed one is named
            summary["error"] = (
                str(shown) if isinstance(shown, OAMatcherError) else one_line(shown)
            )
        if shown is not err:
            raise shown from err
        raise
    finally:
        summary["time_s"] = run.timer.times
        finish_run(output, summary, run.stage, replacing)


def stopped(
    err: BaseException, timer: StageTimer, shown: BaseException | None = None
) -> dict:
    """Where and why a run stopped, for its summary: `stage` (None: between
    stages) and `reason`, "interrupted" (Ctrl-C, SIGTERM) or the line of the
    error (of `shown`, the error as the user is told it, when given)."""
    reason = "interrupted" if interrupted(err) else one_line(shown or err)
    return {"stage": timer.stopped_in(err), "reason": reason}


def placed(path: Path) -> Path:
    """Where a run puts `path`: a staged file (`OUTPUT/.staging/features.h5`,
    which the run moves or drops at its end) at its place in the output
    (`OUTPUT/features.h5`), the staging folder itself at `OUTPUT`; any other
    path as it is."""
    path = Path(path)
    for folder in (path, *path.parents):
        if folder.name == STAGING_NAME:
            return folder.parent / path.relative_to(folder)
    return path


def unstaged(
    err: BaseException, staging: Staging | None, resumes: bool = True
) -> BaseException:
    """`err`, a full disk named for the file the user knows (a file staged in
    `staging` by its place in the output, `placed`), and said to start over
    when rerun unless the run `resumes`; any other error as it is."""
    if not isinstance(err, DiskFullError):
        return err
    path, resumes = err.path, resumes and err.resumes
    if staging is not None and path.is_relative_to(staging.dir):
        path = placed(path)
    if (path, resumes) == (err.path, err.resumes):
        return err
    return DiskFullError(path, resumes)


@contextmanager
def starting_over(applies: bool = True) -> Iterator[None]:
    """A full disk in the block said to start over when rerun, where it
    `applies`: a run that keeps nothing its rerun reuses (`reconstruct
    --matcher sift`, whose COLMAP features are not cached; `export`)."""
    try:
        yield
    except DiskFullError as err:
        shown = unstaged(err, None, not applies)
        if shown is err:
            raise
        raise shown from err
