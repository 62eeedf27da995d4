"""The sfm subcommands: help, every bad-input message, resume through the CLI."""

import itertools
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from oamatcher_sfm.cli import main


@pytest.mark.parametrize("command", ["reconstruct", "match", "triangulate"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "--images" in out and "--output" in out


def _run(capsys, *args):
    rc = main(["reconstruct", "--no-progress", *map(str, args)])
    return rc, capsys.readouterr().err


def _noise(path, seed, size=(160, 120)):
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, (size[1] // 4, size[0] // 4, 3)).astype(np.uint8)
    cv2.imwrite(str(path), cv2.resize(img, size, interpolation=cv2.INTER_CUBIC))


def test_empty_and_single_image(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, err = _run(capsys, "--images", tmp_path / "empty", "--output", tmp_path / "o1")
    assert rc == 2 and "no usable image" in err and err.count("\n") == 1
    (tmp_path / "one").mkdir()
    _noise(tmp_path / "one" / "a.png", 0)
    rc, err = _run(capsys, "--images", tmp_path / "one", "--output", tmp_path / "o2")
    assert rc == 2 and "only one usable image (a.png)" in err
    rc, err = _run(capsys, "--images", tmp_path / "none", "--output", tmp_path / "o3")
    assert rc == 2 and "does not exist" in err


def test_bad_files_skipped_and_no_overlap(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    _noise(images / "a.png", 1)
    _noise(images / "b.png", 2)  # unrelated noise: no overlap with a.png
    (images / "notes.txt").write_text("not an image")
    (images / "garbage.jpg").write_bytes(b"\xff\xd8 this is no jpeg \xff\xd9")
    ok, enc = cv2.imencode(".jpg", np.full((64, 64, 3), 90, np.uint8))
    (images / "cut.jpg").write_bytes(enc.tobytes()[:300])
    _noise(images / "strip.png", 3, (1200, 40))  # 160x5 at --resize 160
    out = tmp_path / "out"
    rc, err = _run(
        capsys,
        "--images",
        images,
        "--output",
        out,
        "--matcher",
        "sift",
        "--resize",
        160,
    )
    assert rc == 2 and "may not overlap" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["images_found"] == 6 and summary["images_usable"] == 2
    assert set(summary["skipped"]) == {
        "notes.txt",
        "garbage.jpg",
        "cut.jpg",
        "strip.png",
    }
    assert "give --resize 480 or more" in summary["skipped"]["strip.png"]
    assert "truncated" in summary["skipped"]["cut.jpg"]
    assert "not an image file" in summary["skipped"]["notes.txt"]
    assert "skipping cut.jpg" in (out / "reconstruct.log").read_text()
    assert not summary.get("finished")


def test_weights_errors(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    for k in range(2):
        _noise(images / f"{k}.png", k)
    missing = tmp_path / "nothing.pt"
    rc, err = _run(
        capsys, "--images", images, "--output", tmp_path / "o", "--weights", missing
    )
    assert rc == 2 and f"weights file {missing} does not exist" in err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    rc, err = _run(
        capsys, "--images", images, "--output", tmp_path / "o", "--weights", bad
    )
    assert rc == 2 and "bad.pt" in err and "Traceback" not in err


def test_random_weights_plumbing_and_resume(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    for k in range(3):
        _noise(images / f"{k}.png", 7 + k, (128, 96))
    out = tmp_path / "out"
    args = [
        "--images",
        images,
        "--output",
        out,
        "--weights",
        "random",
        "--resize",
        "96",
    ]
    rc, _ = _run(capsys, *args)  # untrained: matches, but no model
    first = json.loads((out / "summary.json").read_text())
    assert first["match"]["matched"] == 3 and first["pairs"] == 3
    assert (out / "raw_matches.h5").exists() and (out / "features.h5").exists()
    rc2, _ = _run(capsys, *args)  # an unfinished run is resumed, nothing redone
    second = json.loads((out / "summary.json").read_text())
    assert rc == rc2 and second["match"]["skipped"] == 3
    assert second["match"]["matched"] == 0
    # Other matcher settings: every cached pair is matched again, none reused.
    _run(capsys, *args[:4], "--weights", "random", "--resize", "64")
    third = json.loads((out / "summary.json").read_text())
    assert third["match"]["matched"] == 3 and third["match"]["skipped"] == 0


def test_foreign_output_folder_is_left_alone(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    for k in range(2):
        _noise(images / f"{k}.png", k)
    out = tmp_path / "theirs"
    out.mkdir()
    (out / "database.db").write_bytes(b"someone else's database")
    rc, err = _run(capsys, "--images", images, "--output", out, "--matcher", "sift")
    assert rc == 2 and "holds no oamatcher-sfm run" in err
    assert (out / "database.db").read_bytes() == b"someone else's database"
    # --overwrite writes beside someone's files, never over them
    args = ["--images", images, "--output", out, "--matcher", "sift", "--overwrite"]
    rc, err = _run(capsys, *args)
    assert rc == 2 and "would replace its database.db; choose another" in err
    assert sorted(p.name for p in out.iterdir()) == ["database.db"]
    assert (out / "database.db").read_bytes() == b"someone else's database"


def test_match_command_shards(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    for k in range(3):
        _noise(images / f"{k}.png", 20 + k, (96, 64))
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("0.png 1.png\n0.png 2.png\n1.png 2.png\n")
    base = ["match", "--images", str(images), "--pairs-file", str(pairs),
            "--output", str(tmp_path / "m"), "--weights", "random", "--resize", "64",
            "--no-progress"]  # fmt: skip
    assert main([*base, "--shard", "0/2"]) == 0
    assert main([*base, "--shard", "1/2"]) == 0
    assert not (tmp_path / "m" / "features.h5").exists()
    assert main([*base, "--merge-shards", "2"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["pairs"] == 3
    assert (tmp_path / "m" / "features.h5").exists()
    assert (tmp_path / "m" / "matches.h5").exists()
    assert main([*base, "--shard", "2/2"]) == 2


BAD_ARGUMENTS = [
    (["reconstruct", "--num-pairs", "0"], "--num-pairs: must be 1 or more, got 0"),
    (["reconstruct", "--window", "0"], "--window: must be 1 or more, got 0"),
    (["reconstruct", "--resize", "0"], "--resize: must be 64 or more, got 0"),
    (["reconstruct", "--resize", "-5"], "--resize: must be 64 or more, got -5"),
    (["reconstruct", "--resize", "4"], "--resize: must be 64 or more, got 4"),
    (["reconstruct", "--camera-model", "FOO"], "--camera-model: invalid choice"),
    (["reconstruct", "--pairs", "nearest"], "--pairs: invalid choice"),
    (["reconstruct", "--device", "gpu"], "use auto, cpu, cuda or cuda:N"),
    (["reconstruct", "--min-model-size", "1"], "must be 2 or more, got 1"),
    (
        [
            "match",
            "--images",
            "x",
            "--pairs-file",
            "p",
            "--output",
            "o",
            "--resize",
            "4",
        ],
        "must be 64 or more",
    ),  # fmt: skip
    (["pairs", "--output", "p.txt", "--window", "0"], "must be 1 or more"),
    (
        ["reconstruct", "--merge-radius", "0"],
        "--merge-radius: must be a number above 0",
    ),
    (["pairs", "--output", "p.txt", "--max-distance", "-1"], "must be a number above"),
    (["pairs", "--output", "p.txt", "--max-angle", "nan"], "must be a number above 0"),
]


@pytest.mark.parametrize(("argv", "message"), BAD_ARGUMENTS)
def test_bad_arguments_fail_at_parse_time(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and "Traceback" not in err


def test_cuda_without_cuda_fails_at_parse_time(capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(SystemExit):
        main(["reconstruct", "--device", "cuda"])
    assert "no CUDA device on this machine" in capsys.readouterr().err


def test_show_matches_output_folder_fails_before_matching(tmp_path, capsys):
    _noise(tmp_path / "a.png", 0)
    with pytest.raises(SystemExit):
        main(["show-matches", str(tmp_path / "a.png"), str(tmp_path / "a.png"),
              "--output", f"{tmp_path}/", "--matcher", "sift"])  # fmt: skip
    assert "is a folder; give a file name" in capsys.readouterr().err


def test_unwritable_output_is_one_sentence(tmp_path, capsys, monkeypatch):
    import oamatcher_sfm.sfm.output as output

    def refuse(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(output.os, "open", refuse)
    images = tmp_path / "images"
    images.mkdir()
    for k in range(2):
        _noise(images / f"{k}.png", k)
    rc, err = _run(capsys, "--images", images, "--output", tmp_path / "o",
                   "--matcher", "sift")  # fmt: skip
    assert rc == 2 and "cannot write to --output" in err and err.count("\n") == 1


def test_truncated_cache_message_says_what_fixes_it(tmp_path):
    from oamatcher_sfm.errors import DataError
    from oamatcher_sfm.io import h5

    path = tmp_path / "raw_matches.h5"
    with h5.open_raw(path) as f:
        h5.write_raw(f, "a.png", "b.png", np.zeros((3, 2)), np.zeros((3, 2)), [1, 1, 1])
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DataError, match="delete it") as err:
        list(h5.iter_raw(path))
    assert "--overwrite" not in str(err.value)


def test_held_cache_message_says_what_fixes_it(tmp_path):
    import subprocess
    import sys

    from oamatcher_sfm.errors import DataError
    from oamatcher_sfm.io import h5

    path = tmp_path / "raw_matches.h5"
    h5.open_raw(path).close()
    hold = (
        "import h5py, sys, time; f = h5py.File(sys.argv[1], 'a'); "
        "print('open', flush=True); time.sleep(30)"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", hold, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout.readline().strip() == "open"
        with pytest.raises(DataError, match="open in another process") as err:
            h5.raw_done(path)
        assert "--overwrite" not in str(err.value)
    finally:
        child.kill()
        child.wait()


@pytest.mark.parametrize("method", ["covisibility", "spatial"])
def test_model_pairs_without_a_reference_say_which_option(method, tmp_path, capsys):
    _noise(tmp_path / "a.png", 0)
    out = tmp_path / "out"
    rc, err = _run(capsys, "--images", tmp_path, "--output", out, "--pairs", method)
    assert rc == 2 and "pass --reference MODEL" in err and err.count("\n") == 1
    assert not out.exists()


def _terminated_while_matching(argv: list[str], run_dir: Path) -> None:
    """Run `argv`, SIGTERM it a second after `run_dir/raw_matches.h5` appears, and
    check that it stopped as on Ctrl-C: status 130, the CLI's message, no COLMAP
    stack trace, the output lock released."""
    import signal
    import subprocess
    import time

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if (run_dir / "raw_matches.h5").is_file():  # matching has begun
            break
        time.sleep(0.1)
    time.sleep(1.0)
    assert proc.poll() is None, proc.stderr.read()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "rerun the same command to resume" in err and "Aborted at" not in err
    assert not (run_dir / ".oamatcher-sfm.lock").exists()  # released


def test_sigterm_stops_a_run_as_ctrl_c_and_the_rerun_resumes(tmp_path, capsys):
    # pycolmap installs COLMAP's failure handler for SIGTERM, which caught the
    # signal inside malloc, printed a stack trace and kept the run going, holding
    # its output lock; the CLI stops on it as on Ctrl-C instead.
    import sys

    images = tmp_path / "images"
    images.mkdir()
    for k in range(8):  # 28 pairs: matching lasts well beyond the signal
        _noise(images / f"{k}.png", 20 + k, (192, 256))
    out = tmp_path / "out"
    args = ["--images", images, "--output", out, "--weights", "random"]
    args += ["--resize", "256", "--no-progress"]
    argv = [sys.executable, "-m", "oamatcher_sfm.cli", "reconstruct", *map(str, args)]
    _terminated_while_matching(argv, out)
    _run(capsys, *args)  # the rerun takes the output and finishes the pairs
    summary = json.loads((out / "summary.json").read_text())
    assert summary["match"]["skipped"] + summary["match"]["matched"] == 28


def test_sigterm_stops_a_pipeline_script_as_ctrl_c(tmp_path):
    # The scripts of pipelines/ call the stages directly; they kept COLMAP's
    # SIGTERM handler ("*** Aborted at ...", a stack trace, exit -15) until they
    # ran inside cli.run_script.
    import sys

    images = tmp_path / "data" / "noise" / "images"
    images.mkdir(parents=True)
    for k in range(8):
        _noise(images / f"{k}.png", 40 + k, (192, 256))
    work = tmp_path / "work"
    script = Path(__file__).resolve().parents[2] / "pipelines" / "benchmark_sfm.py"
    argv = [sys.executable, str(script), "--data", str(tmp_path / "data")]
    argv += ["--matchers", "oamatcher", "--weights", "random", "--resize", "256"]
    argv += ["--scenes", "noise", "--work", str(work)]
    _terminated_while_matching(argv, work / "noise" / "oamatcher")


def test_run_script_statuses(capsys):
    from oamatcher_sfm.cli import run_script

    assert run_script(lambda: 3) == 3
    assert run_script(lambda: {"report": 1}) == 0  # scripts that return a report

    def interrupted():
        raise KeyboardInterrupt

    assert run_script(interrupted) == 130
    assert "rerun the same command to resume" in capsys.readouterr().err


def test_a_pipeline_script_says_a_user_error_in_one_sentence(tmp_path):
    # run_script let an OAMatcherError through: ship_checkpoint with a --run that
    # holds no model.pt printed a traceback ending in the sentence.
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[2] / "pipelines" / "ship_checkpoint.py"
    dest = tmp_path / "shipped.pt"
    argv = [sys.executable, str(script), "--run", str(tmp_path / "no_run")]
    proc = subprocess.run(
        [*argv, "--dest", str(dest)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 2
    want = f"error: checkpoint {tmp_path / 'no_run' / 'model.pt'} does not exist"
    assert proc.stderr.startswith(want)
    assert "Traceback" not in proc.stderr and not dest.exists()


def test_export_help_names_every_format():
    from oamatcher_sfm.sfm.commands import export
    from oamatcher_sfm.sfm.export import EXPORT_FORMATS

    description = export().description
    assert [f for f in EXPORT_FORMATS if f not in description] == []


def test_benchmarks_refuse_scenes_they_cannot_find_before_running(
    tmp_path, capsys, pipeline_script
):
    calls = {
        "benchmark_sfm": [
            (["--scenes", "nope"], "no scene nope with images/ in"),
            (["--data", str(tmp_path)], "no scene with sparse_gt/ in"),
            (["--data", str(tmp_path / "none")], "is not a folder"),
        ],
        "benchmark_localization": [
            (["--scenes", "nope"], "no scene nope with images/ and sparse_gt/"),
            (["--data", str(tmp_path)], "no scene fountain-P11, Herz-Jesus-P8"),
        ],
    }
    for script, cases in calls.items():
        main = pipeline_script(script).main
        for argv, message in cases:
            output = ["--output", str(tmp_path / "report.json")]
            with pytest.raises(SystemExit) as stop:
                main([*argv, *output, "--work", str(tmp_path / "work")])
            assert stop.value.code == 2 and message in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written


def test_max_matches_with_sift_is_one_sentence_before_anything_is_written(
    tmp_path, capsys
):
    from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, check_config

    images, out, ref = tmp_path / "im", tmp_path / "out", tmp_path / "ref"
    images.mkdir()
    for k in range(2):
        _noise(images / f"{k}.png", k)
    localize = ["localize", "--model", str(ref), "--queries", str(images)]
    commands = (["reconstruct"], ["triangulate", "--reference", str(ref)])
    # typed, the default 1024 is refused as another value is
    for command, cap in itertools.product(commands, ("500", "1024")):
        args = [*command, "--images", str(images), "--output", str(out)]
        assert main([*args, "--matcher", "sift", "--max-matches", cap]) == 2
        err = capsys.readouterr().err
        assert err == (
            f"error: --max-matches {cap} is for the oamatcher matcher, not sift (SIFT "
            "keeps every match its ratio test passes, as COLMAP does); leave it out "
            "with --matcher sift\n"
        )
        assert not out.exists()
        assert main([*args, "--matcher", "sift", "--precision", "auto"]) == 2
        assert capsys.readouterr().err == (
            "error: --precision is for the oamatcher matcher, not sift (SIFT runs in "
            "float32); leave it out with --matcher sift\n"
        )
    argv = [*localize, "--output", str(out / "poses.txt"), "--matcher", "sift"]
    assert main([*argv, "--max-matches", "500"]) == 2
    assert "--max-matches 500 is for the oamatcher" in capsys.readouterr().err
    assert not out.exists()
    # left out (the Python API cannot tell the default typed), or 'all': what
    # SIFT does anyway
    for max_matches in (1024, None):
        check_config(ReconstructConfig(matcher="sift", max_matches=max_matches))


def test_a_name_with_a_line_break_is_refused_before_the_pairs(
    tmp_path, capsys, monkeypatch
):
    from oamatcher_sfm.sfm import reconstruct

    def no_pairs(*args, **kwargs):
        raise AssertionError("pairs were selected before the names were checked")

    monkeypatch.setattr(reconstruct, "select_pairs", no_pairs)
    images = tmp_path / "im"
    images.mkdir()
    for k, name in enumerate(("a.png", "b\nc.png", "d.png")):
        _noise(images / name, k)
    argv = ["reconstruct", "--images", str(images), "--matcher", "sift"]
    assert main([*argv, "--output", str(tmp_path / "out"), "--no-progress"]) == 2
    assert capsys.readouterr().err == (
        "error: the image name 'b\\nc.png' holds a line break, which a list file "
        "(one entry a line) cannot hold; rename the image\n"
    )


def test_an_image_too_small_to_register_is_skipped_with_one_sentence(tmp_path, capsys):
    import shutil

    from oamatcher_sfm.data.sample import ensure_sample

    sample = ensure_sample(tmp_path / "cache" / "oamatcher-sfm" / "sample-v1")
    images = tmp_path / "images"
    images.mkdir()
    for name in ("000.jpg", "001.jpg", "002.jpg"):
        shutil.copy(sample / "images" / name, images / name)
    photo = cv2.imread(str(images / "000.jpg"))
    cv2.imwrite(str(images / "thumb.png"), photo[:20, :20])  # 3x3 cells
    cv2.imwrite(str(images / "small.png"), photo[:32, :32])  # 16 cells: kept
    out = tmp_path / "out"
    rc, err = _run(capsys, "--images", images, "--output", out, "--matcher", "sift")
    assert rc == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] == {
        "thumb.png": "it is too small to register (20x20: 9 cells of 8x8 px, so at "
        "most 9 matches, fewer than the 15 verified matches a pair needs)"
    }
    assert summary["images_found"] == 5 and summary["images_usable"] == 4
    log = (out / "reconstruct.log").read_text()
    assert "WARNING] skipping thumb.png: it is too small to register" in log
    assert summary["registered"] >= 3


def test_the_image_folder_a_run_records_is_absolute(tmp_path, capsys, monkeypatch):
    # export, localize and triangulate read it from wherever they run
    images = tmp_path / "photos"
    images.mkdir()
    for k in range(2):
        _noise(images / f"{k}.png", k)
    monkeypatch.chdir(tmp_path)
    _run(capsys, "--images", "photos", "--output", "out", "--matcher", "sift")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["images_dir"] == str(images)


def test_ctrl_c_while_the_command_line_is_read_is_one_word(monkeypatch, capsys):
    # a Ctrl-C in the seconds the imports take was a traceback of torch's or
    # pycolmap's import
    from oamatcher_sfm import cli

    def slow_imports():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", slow_imports)
    assert cli.main(["train", "--steps", "1"]) == 130
    assert capsys.readouterr().err == "interrupted\n"


def _ctrl_c_in_pycolmaps_import():
    """What `import pycolmap` raises when Ctrl-C lands in it (seen with
    `timeout -s INT`): its C++ module's ImportError, turned into a RuntimeError."""
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as err:
            raise ImportError("initialization failed") from err
    except ImportError as err:
        raise RuntimeError("Cannot import the C++ backend pycolmap._core.") from err


def test_ctrl_c_in_pycolmaps_import_is_one_line(monkeypatch, capsys):
    # It was a 40-line traceback ending in "pip install pycolmap/": while the
    # command line is read, and when the run's first pycolmap import (the
    # SIGTERM handler's) is interrupted.
    from contextlib import contextmanager

    from oamatcher_sfm import cli

    def slow_imports():
        _ctrl_c_in_pycolmaps_import()

    with monkeypatch.context() as patch:
        patch.setattr(cli, "build_parser", slow_imports)
        assert cli.main(["train", "--steps", "1"]) == 130
        assert capsys.readouterr().err == "interrupted\n"

    @contextmanager
    def pycolmap_loads():
        _ctrl_c_in_pycolmaps_import()
        yield

    monkeypatch.setattr(cli, "sigterm_as_ctrl_c", pycolmap_loads)
    assert cli.main(["pairs", "--images", "x", "--output", "y"]) == 130
    err = capsys.readouterr().err
    assert err == "interrupted; rerun the same command to resume\n"
    assert cli.run_script(lambda: None) == 130
    assert capsys.readouterr().err == err


def test_ctrl_c_while_the_command_line_module_loads_is_one_word():
    # The console script imports `oamatcher_sfm.cli` first (a third of a second
    # under load): a Ctrl-C there was a traceback of `import logging`.
    import subprocess
    import sys

    interrupt = (
        "import sys\n"
        "class Interrupt:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'argparse':\n"
        "            raise KeyboardInterrupt\n"
        "sys.meta_path.insert(0, Interrupt())\n"
        "from oamatcher_sfm.cli import main\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", interrupt], capture_output=True, text=True, timeout=60
    )
    assert (done.returncode, done.stderr) == (130, "interrupted\n")


# a SIGTERM sent as the imports start, or once pycolmap is loaded (COLMAP's
# handler installed), before the parser is built
_SIGTERM_IN_IMPORTS = """
import os, signal, sys
from oamatcher_sfm import cli
build = cli.build_parser
def build_terminated():
    if sys.argv[1] == "after":
        import pycolmap
    os.kill(os.getpid(), signal.SIGTERM)
    return build()
cli.build_parser = build_terminated
sys.exit(cli.main(["reconstruct", "--images", "x", "--output", "y"]))
"""


@pytest.mark.parametrize("when", ["before", "after"])
def test_sigterm_during_the_imports_is_one_word(tmp_path, when):
    # the first seconds ended with status -15 (SIGTERM's default), and once
    # pycolmap was loaded with COLMAP's stack dump ("*** Aborted at")
    import subprocess
    import sys

    argv = [sys.executable, "-c", _SIGTERM_IN_IMPORTS, when]
    run = subprocess.run(argv, capture_output=True, text=True, cwd=tmp_path)
    assert (run.returncode, run.stderr) == (130, "interrupted\n")
    assert not (tmp_path / "y").exists()
