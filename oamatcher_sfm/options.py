"""The command line declared by tables: argument types and `Command`.

A subcommand is a `Command`: two tables of flags and the function it runs. Each
table maps a flag to the field it sets (`section__field` for a nested one) and to
its argparse settings:

- `inputs` set the fields of the command's job, a frozen dataclass of what the run
  reads and writes (and its switches); a field without a default is a required
  flag;
- `options` set the fields of the command's config, whose values are the
  defaults, so the CLI cannot drift from the Python API: an option left out sets
  nothing. With `presets`, `--preset` picks the config and the options left out
  keep its values.

`main(conf, job)` runs the command and returns its exit status. Values are checked
when they are parsed, by the types below: one sentence each, no traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

# (field, argparse keyword arguments; "aliases": other flags of the same option)
Option = tuple[str, dict[str, Any]]
Table = Mapping[str, Option]


# ---- argument types: checked at parse time -------------------------------------------


def at_least(low: int) -> Callable[[str], int]:
    """An argparse type: a whole number `low` or more."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not a whole number"
            ) from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be {low} or more, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


positive = at_least(1)
pixels = at_least(64)  # a longer side to match at; the 1/8 grid needs cells


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def real(low: float, above: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number `low` or more (`above`: more than `low`)."""

    def parse(text: str) -> float:
        value = _number(text)
        if not math.isfinite(value) or value < low or (above and value == low):
            bound = f"a number above {low:g}" if above else f"{low:g} or more"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {text}")
        return value

    parse.__name__ = f"number {'>' if above else '>='} {low:g}"
    return parse


positive_number = real(0, above=True)  # a threshold, a radius


def fraction(text: str) -> float:
    """An argparse type: a number from 0 up to, not including, 1 (an overlap)."""
    value = _number(text)
    if not 0 <= value < 1:  # NaN fails too
        raise argparse.ArgumentTypeError(
            f"must be a number from 0 up to (not including) 1, got {text}"
        )
    return value


def one_or_more_or_minus_one(unit: str, minus_one: str) -> Callable[[str], int]:
    """An argparse type: a whole number of `unit`s, 1 or more, or -1 (what
    `minus_one` says it means)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1 and value != -1:
            raise argparse.ArgumentTypeError(
                f"{text!r}: use 1 {unit} or more, or -1 {minus_one}"
            )
        return value

    return parse


threads = one_or_more_or_minus_one("thread", "for every core")
side_or_as_is = one_or_more_or_minus_one("pixel", "to keep the size")


def positive_or_all(text: str) -> int | None:
    """An argparse type: a whole number 1 or more, or `all` (None: no limit)."""
    return None if text == "all" else positive(text)


def device(text: str) -> str:
    """An argparse type: auto, cpu, cuda or cuda:N, with CUDA present for the last
    two."""
    kind, _, index = text.partition(":")
    if text in ("auto", "cpu"):
        return text
    if kind != "cuda" or (index and not index.isdigit()):
        raise argparse.ArgumentTypeError(f"{text!r}: use auto, cpu, cuda or cuda:N")
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        raise argparse.ArgumentTypeError(
            f"{text}: no CUDA device on this machine; use --device cpu (or auto)"
        )
    if index and int(index) >= count:
        raise argparse.ArgumentTypeError(
            f"{text}: this machine has CUDA devices cuda:0 to cuda:{count - 1}"
        )
    return text


def file_output(example: str) -> Callable[[str], Path]:
    """An argparse type: a file to write; a name ending in / is a folder (`Path`
    would drop the slash and write a file of the folder's name). `example`: a
    file name for the message."""

    def parse(text: str) -> Path:
        if text.endswith(("/", "\\")):
            raise argparse.ArgumentTypeError(
                f"{text} is a folder; give a file name such as {Path(text) / example}"
            )
        return Path(text)

    parse.__name__ = "file"
    return parse


def image_output(text: str) -> Path:
    """An argparse type: a PNG / JPEG file to write (not a folder)."""
    path = Path(text)
    if text.endswith(("/", "\\")) or path.is_dir():
        raise argparse.ArgumentTypeError(
            f"{text} is a folder; give a file name such as {path / 'matches.png'}"
        )
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise argparse.ArgumentTypeError(f"{text}: give a .png or .jpg file name")
    return path


def check_data(
    parser: argparse.ArgumentParser, data: Path, needed: list[str], what: str
) -> None:
    """Stop the script (exit 2) before any work when the folder `data` (its
    --data, `what`: the folder it should be) lacks one of `needed`, paths relative
    to it, in one sentence."""
    missing = [name for name in needed if not (Path(data) / name).exists()]
    if missing:
        parser.error(
            f"--data {data} has no {', '.join(missing)}; pass {what} with --data"
        )


# ---- table -> argparse -> config -----------------------------------------------------


def add_options(p: argparse.ArgumentParser, table: Table, conf: Any = None) -> None:
    """Declare the flags of `table` on `p`, their help naming the values of the
    config `conf` as defaults (None: with presets, whose values differ). A flag
    left out sets nothing: the config (`config_from_args`) keeps its value, and
    `given_flags` can tell a default typed from a flag left out."""
    for flag, (key, kwargs) in table.items():
        if conf is not None:
            kwargs = with_default(flag, kwargs, _get(conf, key))
        kwargs = {**kwargs, "default": argparse.SUPPRESS}
        if "choices" not in kwargs and "action" not in kwargs:  # not PAIRS__WINDOW
            kwargs.setdefault("metavar", key.rsplit("__", 1)[-1].upper())
        p.add_argument(flag, *kwargs.pop("aliases", ()), dest=key, **kwargs)


def with_default(flag: str, kwargs: Mapping[str, Any], value: Any) -> dict:
    """The argparse settings `kwargs` of `flag` with its default `value` named at
    the end of the help, so that --help says what leaving it out means; not for
    a switch, a value of None or () (a help says what they mean), or a help
    that names its default already."""
    kwargs, action = dict(kwargs), kwargs.get("action")
    text = kwargs.get("help") or ""
    if value is None and kwargs.get("type") is positive_or_all:
        value = "all"
    if (
        action in ("store_true", "store_false")
        or value is None
        or value == ()
        or text == argparse.SUPPRESS
        or "default" in text.lower()
    ):
        return kwargs
    if action is argparse.BooleanOptionalAction:
        shown = flag if value else f"--no-{flag.removeprefix('--')}"
    elif isinstance(value, tuple | list):
        shown = " ".join(str(v) for v in value)
    else:
        shown = str(value)
    shown = shown.replace("%", "%%")  # argparse %-formats the help
    kwargs["help"] = f"{text} (default: {shown})".lstrip()
    return kwargs


def config_from_args(args: argparse.Namespace, table: Table, conf: Any) -> Any:
    """`conf` with every field of `table` that `args` holds set from it."""
    for key, _ in table.values():
        if hasattr(args, key):
            conf = _set(conf, key.split("__"), getattr(args, key))
    return conf


def given_flags(args: argparse.Namespace, table: Table) -> frozenset[str]:
    """The flags of `table` typed on the command line (declared by `add_options`
    or as inputs), also those typed with their default value."""
    return frozenset(flag for flag, (key, _) in table.items() if hasattr(args, key))


def _get(conf: Any, key: str) -> Any:
    for part in key.split("__"):
        conf = getattr(conf, part)
    return conf


def _set(conf: Any, path: list[str], value: Any) -> Any:
    """Copy of the frozen dataclass `conf` with the nested field `path` set."""
    head, *rest = path
    if rest:
        value = _set(getattr(conf, head), rest, value)
    return dataclasses.replace(conf, **{head: value})


# ---- the command ---------------------------------------------------------------------


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class Parser(argparse.ArgumentParser):
    """The parser of a subcommand: an argument before `--` that begins with '-',
    is no flag (nor the start of one) and names an existing file (`-a.jpg`) is
    read as that file, as `./-a.jpg`; argparse would take it for an unknown flag
    and report the positional argument it leaves out as missing. One that looks
    like a path and names no file is the error, named."""

    unknown: tuple[str, ...] = ()  # such arguments of the last parse, no file

    def parse_known_args(self, args=None, namespace=None):
        if args is not None:
            args = list(args)
            end = args.index("--") if "--" in args else len(args)
            args[:end] = [self._dashed_file(a) for a in args[:end]]
            self.unknown = tuple(a for a in args[:end] if self._is_unknown(a))
        return super().parse_known_args(args, namespace)

    def error(self, message: str):
        paths = [a for a in self.unknown if any(c in a for c in "./")]
        # the errors such an argument makes: a flag unknown, or the name or value
        # it was meant as missing (others are told as argparse tells them)
        told = ("unrecognized", "required", "expected one argument")
        if paths and any(words in message for words in told):
            message = (
                f"{paths[0]} begins with '-' but is no option and no existing "
                f"file; write a file name that begins with '-' as ./{paths[0]}"
            )
        super().error(message)

    def _is_unknown(self, arg: str) -> bool:
        if arg[:1] != "-" or arg == "-" or _is_number(arg):  # a value, to argparse
            return False
        flags = self._option_string_actions
        return not any(f.startswith(arg.split("=")[0]) for f in flags)

    def _dashed_file(self, arg: str) -> str:
        if self._is_unknown(arg) and Path(arg).is_file():
            return f"./{arg}"
        return arg


@dataclasses.dataclass(frozen=True)
class Command:
    """One subcommand: its tables, its job and config, and `main(conf, job)`."""

    name: str
    help: str
    main: Callable[[Any, Any], int]
    job: type
    inputs: Table
    config: Callable[[], Any]
    options: Table = dataclasses.field(default_factory=dict)
    presets: Mapping[str, Callable[[], Any]] | None = None
    preset_help: str | None = None
    description: str | None = None
    quiet_colmap: bool = False  # COLMAP's INFO lines only with --verbose
    # check_given(conf, flags typed, inputs' and options'): refuses (or warns of)
    # an option typed that the run has no use for, before `main`; `main`'s own
    # checks see only values, and cannot tell a default typed from one left out
    check_given: Callable[[Any, frozenset[str]], None] | None = None
    # check_given gets the job instead of the config (the evals keep the matcher
    # and its options on the job)
    check_job: bool = False

    def add_to(self, sub: Any) -> argparse.ArgumentParser:
        """The subparser of this command on `sub` (`add_subparsers()`)."""
        p = sub.add_parser(self.name, help=self.help, description=self.description)
        self.declare(p)
        p.set_defaults(func=self.run, command_spec=self)
        return p

    def declare(self, p: argparse.ArgumentParser) -> None:
        """Declare the inputs, the preset and the options on `p`."""
        fields = {f.name: f for f in dataclasses.fields(self.job)}
        for flag, (key, kwargs) in self.inputs.items():
            _add_input(p, flag, key, fields[key], kwargs)
        if self.presets:
            names = list(self.presets)
            p.add_argument(
                "--preset",
                choices=sorted(names),
                default=names[0],
                help=self.preset_help,
            )
        add_options(p, self.options, None if self.presets else self.config())

    def run(self, args: argparse.Namespace) -> int:
        """Build the job and the config from `args`, check the options typed
        (`check_given`) and run `main`."""
        keys = [key for key, _ in self.inputs.values() if hasattr(args, key)]
        job = self.job(**{key: getattr(args, key) for key in keys})
        base = self.presets[args.preset]() if self.presets else self.config()
        conf = config_from_args(args, self.options, base)
        if self.check_given is not None:
            given = given_flags(args, {**self.inputs, **self.options})
            self.check_given(job if self.check_job else conf, given)
        return self.main(conf, job)


def _add_input(
    p: argparse.ArgumentParser, flag: str, key: str, f: dataclasses.Field, kwargs: dict
) -> None:
    """The flag (or positional argument) of the job field `f`: required without a
    default, else left out of `args` when not typed (`Command.run` leaves the
    field its default; `given_flags` sees what was typed)."""
    kwargs = dict(kwargs)
    default = f.default
    if f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
    if not flag.startswith("-"):  # positional: named after the field
        assert flag == key, (flag, key)
    elif default is dataclasses.MISSING:
        kwargs.update(dest=key, required=True)
    else:
        kwargs = with_default(flag, kwargs, default)
        kwargs.update(dest=key, default=argparse.SUPPRESS)
    p.add_argument(flag, *kwargs.pop("aliases", ()), **kwargs)
