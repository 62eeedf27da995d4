"""The `oamatcher-sfm` command line. Defaults come from the config dataclasses.

Each subcommand has one `_add_<name>(sub)` that declares its arguments and one
`_run_<name>(args)` that calls the Python API; nothing else lives here.
"""

from __future__ import annotations

import argparse
import logging
import sys

from . import __version__
from .errors import OAMatcherError

# ---- section: reconstruct / match / triangulate (sfm) -------------------------------

# ---- section: pairs / localize -------------------------------------------------------

# ---- section: train -----------------------------------------------------------------

# ---- section: eval-pose / eval-homography / show-matches ---------------------------

# ---- end of sections ----------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oamatcher-sfm",
        description="OAMatcher detector-free matching for COLMAP / pycolmap.",
    )
    parser.add_argument("--version", action="version", version=__version__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, value in sorted(globals().items()):
        if name.startswith("_add_") and callable(value):
            value(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="[%(asctime)s %(name)s %(levelname)s] %(message)s",
        datefmt="%H:%M:%S",
    )
    try:
        return int(args.func(args) or 0)
    except OAMatcherError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
