"""The `oamatcher-sfm` command line: it parses and dispatches, nothing else.

Every subcommand is a `Command` (`options.py`) declared by tables, flag -> field:
the SfM ones in `sfm/commands.py`, the eval ones in `eval/commands.py`, training in
`train/arguments.py`. What a command does is its module's `main(conf, job)`.
"""

from __future__ import annotations

import sys

try:  # the console script imports this module first: a Ctrl-C there is one word
    import argparse
    import logging
    import os
    import signal
    from collections.abc import Callable
    from contextlib import contextmanager

    from . import __version__
    from .errors import DISK_FULL, DiskFullError, OAMatcherError, interrupted
    from .options import Command, Parser
except KeyboardInterrupt:
    print("interrupted", file=sys.stderr)
    raise SystemExit(130) from None

RESUME = "interrupted; rerun the same command to resume"


def commands() -> list[Command]:
    """Every subcommand, by name."""
    from .eval import commands as eval_commands
    from .sfm import commands as sfm_commands
    from .train import arguments as train_arguments

    found = [*sfm_commands.commands(), *eval_commands.commands()]
    found.append(train_arguments.command())
    return sorted(found, key=lambda command: command.name)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oamatcher-sfm",
        description="OAMatcher detector-free matching for COLMAP / pycolmap.",
    )
    parser.add_argument("--version", action="version", version=__version__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in commands():
        command.add_to(sub)
    return parser


def _set_up_logging(args: argparse.Namespace) -> None:
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="[%(asctime)s %(name)s %(levelname)s] %(message)s",
        datefmt="%H:%M:%S",
    )
    if args.command_spec.quiet_colmap and not args.verbose:
        import pycolmap  # COLMAP's INFO lines only with --verbose

        pycolmap.logging.minloglevel = 1


def broken_pipe() -> int:
    """The exit status when stdout's reader has gone (``... | head``): stdout is
    pointed at /dev/null so that the interpreter's last flush stays quiet."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 141  # 128 + SIGPIPE, what a shell reports for a killed writer


@contextmanager
def sigterm_as_ctrl_c():
    """Inside the block SIGTERM (`kill`, `timeout`, a job scheduler) stops a
    command as Ctrl-C does; the handler before is restored after it.

    Loading pycolmap installs COLMAP's failure handler for SIGTERM, which prints a
    stack trace from inside C code and can hang there (seen: caught inside malloc,
    the run went on computing and kept its output lock). Python's handler instead
    raises KeyboardInterrupt in the main thread, so locks are released and caches
    kept; training puts its own handler over it while it fits.
    """
    import pycolmap  # noqa: F401  (COLMAP's handler first, then Python's over it)

    old = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if old is None else old)


def run_script(main: Callable[[], object]) -> int:
    """The entry point of a `pipelines/` script: `main()` inside
    `sigterm_as_ctrl_c()` (`timeout` or a scheduler's SIGTERM stops it as Ctrl-C
    does, instead of COLMAP's handler printing a stack trace from inside C code
    and possibly running on), and Ctrl-C or SIGTERM ending it with the CLI's
    message and status 130, and an `OAMatcherError` with its sentence and status
    2, as the CLI does. The exit status: what `main()` returns if it is an int,
    else 0 (some scripts return their report)."""
    try:
        with sigterm_as_ctrl_c():
            status = main()
        return status if isinstance(status, int) else 0
    except OAMatcherError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except BaseException as err:
        if not interrupted(err):
            raise
        print(RESUME, file=sys.stderr)
        return 130


@contextmanager
def sigterm_after_imports():
    """SIGTERM held back inside the block (the seconds of imports), then Python's
    handler installed (Ctrl-C's) and SIGTERM let through: one sent meanwhile
    stops the command as Ctrl-C does, as the block ends. Until Python's handler
    is in place, SIGTERM ends the process with status -15, or in COLMAP's stack
    dump once loading pycolmap has installed COLMAP's handler (then also after
    a handler installed before the imports)."""
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.default_int_handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, held)  # a SIGTERM held: here


def main(argv: list[str] | None = None) -> int:
    """The command line; the SIGTERM handler found is restored after it."""
    old = signal.getsignal(signal.SIGTERM)
    try:
        return _main(argv)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if old is None else old)


def _main(argv: list[str] | None) -> int:
    try:
        with sigterm_after_imports():  # building the parser imports torch, pycolmap
            parser = build_parser()
        args = parser.parse_args(argv)
    except BaseException as err:
        if not interrupted(err):
            raise
        print("interrupted", file=sys.stderr)  # nothing started, nothing to resume
        return 130
    try:
        _set_up_logging(args)
        with sigterm_as_ctrl_c():
            return int(args.func(args) or 0)
    except OAMatcherError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except PermissionError as err:
        print(
            f"error: permission denied: {err.filename}; choose a folder you can "
            "write to (or fix its permissions)",
            file=sys.stderr,
        )
        return 2
    except BrokenPipeError:
        return broken_pipe()
    except BaseException as err:
        if isinstance(err, OSError) and err.errno in DISK_FULL:  # not io/lists'
            print(f"error: {DiskFullError(err.filename or 'a file')}", file=sys.stderr)
            return 2
        if not interrupted(err):
            raise
        print(RESUME, file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
