"""`Command`: inputs fill the job (required without a default), options the config
(defaults from it, or the preset's values); every CLI command builds its defaults."""

from __future__ import annotations

import argparse
import subprocess
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

from oamatcher_sfm.cli import build_parser, commands
from oamatcher_sfm.options import Command


@dataclass(frozen=True)
class Inner:
    size: int = 3


@dataclass(frozen=True)
class Conf:
    name: str = "a"
    inner: Inner = field(default_factory=Inner)


@dataclass(frozen=True)
class Job:
    source: Path
    output: Path = Path("out")
    force: bool = False


def _command(presets=None) -> Command:
    return Command(
        name="demo",
        help="demo",
        main=lambda conf, job: (conf, job),
        job=Job,
        inputs={
            "source": ("source", {"type": Path}),
            "--output": ("output", {"type": Path}),
            "--force": ("force", {"action": "store_true"}),
        },
        config=Conf,
        options={"--name": ("name", {}), "--size": ("inner__size", {"type": int})},
        presets=presets,
    )


def _parse(command: Command, argv: list[str]):
    parser = argparse.ArgumentParser()
    command.add_to(parser.add_subparsers())
    args = parser.parse_args(["demo", *argv])
    return args.func(args)


def test_inputs_fill_the_job_and_options_the_config():
    conf, job = _parse(_command(), ["src"])
    assert job == Job(Path("src")) and conf == Conf()
    conf, job = _parse(_command(), ["src", "--force", "--size", "5", "--name", "b"])
    assert job == Job(Path("src"), force=True)
    assert conf == Conf("b", Inner(5))


def test_a_field_without_a_default_is_required(capsys):
    command = Command(
        name="demo",
        help="demo",
        main=lambda conf, job: (conf, job),
        job=Job,
        inputs={"--source": ("source", {"type": Path})},
        config=Conf,
    )
    with pytest.raises(SystemExit):
        _parse(command, [])
    assert "--source" in capsys.readouterr().err
    assert _parse(command, ["--source", "s"])[1].source == Path("s")


def test_options_left_out_keep_the_presets_values():
    presets = {"big": lambda: Conf("big", Inner(9)), "small": Conf}
    conf, _ = _parse(_command(presets), ["src"])
    assert conf == Conf("big", Inner(9))  # the first preset is the default
    conf, _ = _parse(_command(presets), ["src", "--preset", "small", "--size", "4"])
    assert conf == Conf("a", Inner(4))


def _help(capsys, monkeypatch, command: str) -> str:
    """The --help of `command`, its runs of spaces and line breaks as one space."""
    monkeypatch.setenv("COLUMNS", "1000")  # one line per flag
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_help_names_the_dataclass_defaults(capsys, monkeypatch):
    from oamatcher_sfm.sfm.pairs import PairsConfig
    from oamatcher_sfm.sfm.reconstruct import ReconstructConfig

    conf, text = PairsConfig(), _help(capsys, monkeypatch, "pairs")
    assert (
        "--num-pairs K pairs per image for retrieval / covisibility / spatial "
        f"(default: {conf.num_pairs}) --window WINDOW sequential: next N "
        f"(default: {conf.window}) --loop-closures K"
    ) in text
    assert "--overwrite replace an existing pairs file --num-pairs" in text  # switch
    assert "computed at (default: 1024) --max-distance MAX_DISTANCE" in text
    text = _help(capsys, monkeypatch, "reconstruct")
    assert ReconstructConfig().max_matches == 1024
    assert "or 'all' (default: 1024) --scale-search" in text
    assert "bundle adjustment (default: --no-post-refine) --mapper" in text
    assert "--output OUTPUT (default: outputs/reconstruct) --matcher" in text  # input
    assert "default: 840 for oamatcher, the stored size for sift --max-matches" in text
    assert "or 'all' (default: all)" in _help(capsys, monkeypatch, "localize")
    for command in commands():  # no argparse dest as a metavar (PAIRS__WINDOW)
        assert "__" not in _help(capsys, monkeypatch, command.name), command.name


def test_check_given_sees_the_options_typed_also_with_their_default():
    seen = []
    command = replace(_command(), check_given=lambda conf, given: seen.append(given))
    assert _parse(command, ["src"]) == (Conf(), Job(Path("src")))
    assert _parse(command, ["src", "--size", "3"])[0] == Conf()  # 3: the default
    conf, job = _parse(command, ["src", "--name", "b", "--output", "out"])
    assert conf.name == "b" and job == Job(Path("src"))  # out: the default
    assert seen == [{"source"}, {"source", "--size"}, {"source", "--name", "--output"}]


def test_oamatcher_options_typed_with_sift_are_refused_all_but_max_matches_all():
    from oamatcher_sfm.errors import DataError
    from oamatcher_sfm.matcher import check_given_matcher_options
    from oamatcher_sfm.sfm.reconstruct import ReconstructConfig

    sift = ReconstructConfig(matcher="sift", max_matches=None)
    check_given_matcher_options(sift, frozenset({"--max-matches", "--resize"}))
    check_given_matcher_options(ReconstructConfig(), frozenset({"--precision"}))
    with pytest.raises(DataError, match="^--rectify is for the oamatcher matcher"):
        check_given_matcher_options(sift, frozenset({"--rectify", "--device"}))


@pytest.mark.parametrize("command", commands(), ids=lambda c: c.name)
def test_every_option_key_is_a_config_field(command):
    base = command.presets[next(iter(command.presets))]() if command.presets else None
    conf = base if base is not None else command.config()
    for flag, (key, _) in command.options.items():
        obj = conf
        for part in key.split("__"):
            assert hasattr(obj, part), (command.name, flag, key)
            obj = getattr(obj, part)


def test_cli_defaults_are_the_dataclasses():
    from oamatcher_sfm.sfm.localize import LocalizeJob, LocalizeRunConfig

    argv = ["localize", "--model", "m", "--queries", "q", "--output", "p.txt"]
    args = build_parser().parse_args(argv)
    command = replace(args.command_spec, main=lambda conf, job: (conf, job))
    conf, job = command.run(args)
    assert conf == LocalizeRunConfig()
    assert job == LocalizeJob(Path("m"), Path("q"), Path("p.txt"))


def test_a_reader_that_leaves_ends_the_command_quietly():
    """``oamatcher-sfm ... | head``: the writer exits with 141 (SIGPIPE's status)
    and no traceback, also at the interpreter's last flush."""
    child = (
        "import sys\n"
        "from oamatcher_sfm.cli import broken_pipe\n"
        "try:\n"
        "    for _ in range(20000):\n"
        "        print('x' * 100)\n"
        "except BrokenPipeError:\n"
        "    sys.exit(broken_pipe())\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", child], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    proc.stdout.read(10)
    proc.stdout.close()
    assert proc.wait(timeout=60) == 141
    assert proc.stderr.read() == b""


def test_a_pairs_file_ending_in_a_slash_is_refused_at_parse_time(tmp_path, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["pairs", "--output", f"{tmp_path}/pairs/"])
    err = capsys.readouterr().err
    assert f"--output: {tmp_path}/pairs/ is a folder; give a file name such as" in err
    args = build_parser().parse_args(["pairs", "--output", f"{tmp_path}/p.txt"])
    assert args.output == tmp_path / "p.txt"


def test_a_poses_file_ending_in_a_slash_is_refused_at_parse_time(tmp_path, capsys):
    argv = ["localize", "--model", "m", "--queries", "q", "--output"]
    with pytest.raises(SystemExit):
        build_parser().parse_args([*argv, f"{tmp_path}/poses/"])
    err = capsys.readouterr().err
    assert (
        f"--output: {tmp_path}/poses/ is a folder; give a file name such as "
        f"{tmp_path / 'poses' / 'poses.txt'}"
    ) in err
    assert build_parser().parse_args([*argv, "p.txt"]).output == Path("p.txt")
