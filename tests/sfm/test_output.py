"""The output folder: one run at a time, old results kept until the new ones exist."""

import json
import os
import shutil
import socket
import subprocess
import sys

import cv2
import pytest

from oamatcher_sfm.cli import main
from oamatcher_sfm.data.sample import ensure_sample
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.sfm.output import OutputLock

LOCK = ".oamatcher-sfm.lock"


def _copy_sample(tmp_path_factory, names):
    cache = tmp_path_factory.mktemp("cache")
    sample = ensure_sample(cache / "oamatcher-sfm" / "sample-v1")
    root = tmp_path_factory.mktemp("photos")
    for k, name in enumerate(names):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(sample / "images" / f"00{k}.jpg", root / name)
    return root


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Three overlapping photos of the embedded sample, named as people name them."""
    names = ["my photo 1.jpg", "#2 façade.jpg", "été/3 (copy).jpg"]
    return _copy_sample(tmp_path_factory, names)


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """The same photos under plain names."""
    return _copy_sample(tmp_path_factory, ["0.jpg", "1.jpg", "2.jpg"])


def _reconstruct(capsys, images, out, *extra):
    args = ["reconstruct", "--images", str(images), "--output", str(out)]
    rc = main([*args, "--matcher", "sift", "--no-progress", *map(str, extra)])
    return rc, capsys.readouterr().err


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_names_with_spaces_hash_and_accents_end_to_end(photos, tmp_path, capsys):
    out = tmp_path / "run"
    rc, err = _reconstruct(capsys, photos, out)
    assert rc == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["registered"] == 3 and s["verified_pairs"] == 3
    assert s["unregistered"] == []
    assert not (out / LOCK).exists() and not (out / ".staging").exists()


def test_a_second_run_on_a_locked_folder_is_refused(plain, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    other = {
        "pid": os.getppid(),
        "host": socket.gethostname(),
        "started": "2026-12-15 07:00:00",
        "command": "oamatcher-sfm reconstruct",
    }
    (out / LOCK).write_text(json.dumps(other))
    rc, err = _reconstruct(capsys, plain, out)
    assert rc == 2 and err.count("\n") == 1
    assert f"in use by another run (pid {os.getppid()} on" in err
    assert sorted(p.name for p in out.iterdir()) == [LOCK]  # nothing touched
    # The lock of a process that is gone is taken over, and the log says so.
    other["pid"] = _dead_pid()
    (out / LOCK).write_text(json.dumps(other))
    rc, err = _reconstruct(capsys, plain, out)
    assert rc == 0, err
    assert "taking over the lock" in (out / "reconstruct.log").read_text()
    assert not (out / LOCK).exists()


def test_overwrite_keeps_the_old_model_until_the_new_one_exists(
    plain, tmp_path, capsys
):
    out = tmp_path / "run"
    assert _reconstruct(capsys, plain, out)[0] == 0
    before = {p.name: p.stat().st_mtime_ns for p in (out / "sparse" / "0").iterdir()}
    summary = (out / "summary.json").read_text()
    rc, err = _reconstruct(
        capsys, plain, out, "--overwrite", "--matcher", "oamatcher", "--weights",
        tmp_path / "missing.pt",
    )  # fmt: skip
    assert rc == 2 and "missing.pt does not exist" in err
    after = {p.name: p.stat().st_mtime_ns for p in (out / "sparse" / "0").iterdir()}
    assert after == before and (out / "summary.json").read_text() == summary
    assert (out / "database.db").exists() and (out / "features.h5").exists()
    # A run that fails later (no verified pair) keeps the old model too.
    rc, err = _reconstruct(capsys, plain, out, "--overwrite", "--camera-mode",
                           "single", "--camera-params", "1,2,3,4")  # fmt: skip
    assert rc == 2, err
    assert (out / "summary.json").read_text() == summary
    assert json.loads((out / "summary.failed.json").read_text())["error"]
    after = {p.name: p.stat().st_mtime_ns for p in (out / "sparse" / "0").iterdir()}
    assert after == before


def test_tiny_and_corrupt_images_are_skipped_without_a_traceback(
    plain, tmp_path, capsys
):
    images = tmp_path / "images"
    shutil.copytree(plain, images)
    cv2.imwrite(str(images / "dot.png"), cv2.UMat(1, 1, cv2.CV_8UC3).get())
    data = bytearray((images / "0.jpg").read_bytes())
    for k in range(len(data) // 2, len(data) // 2 + 64):
        data[k] ^= 0x5A
    (images / "flipped.jpg").write_bytes(bytes(data))
    out = tmp_path / "run"
    rc, err = _reconstruct(capsys, images, out)
    assert rc == 0 and "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["images_found"] == 5 and s["registered"] == 3
    assert "too small" in s["skipped"]["dot.png"]
    assert "corrupt" in s["skipped"]["flipped.jpg"]


def test_python_api_run_log_has_the_info_lines(plain, tmp_path, monkeypatch):
    import logging

    from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, reconstruct

    root = logging.getLogger()
    monkeypatch.setattr(root, "level", logging.WARNING)  # a fresh interpreter's
    out = tmp_path / "api"
    conf = ReconstructConfig(matcher="sift", progress=False)
    assert reconstruct(plain, out, conf)["registered"] == 3
    log = (out / "reconstruct.log").read_text()
    assert "INFO] stage read_images" in log and "registered 3 of 3 images" in log
    assert logging.getLogger("oamatcher_sfm").level == logging.NOTSET  # restored


def test_two_overlapping_photos_make_a_model_without_options(
    tmp_path_factory, tmp_path, capsys
):
    cache = tmp_path_factory.mktemp("cache")
    sample = ensure_sample(cache / "oamatcher-sfm" / "sample-v1")
    images = tmp_path / "two"
    images.mkdir()
    for name in ("000.jpg", "002.jpg"):
        shutil.copy(sample / "images" / name, images / name)
    rc, err = _reconstruct(capsys, images, tmp_path / "run")
    assert rc == 0, err
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["registered"] == 2 and s["points3D"] > 100
    rc, err = _reconstruct(capsys, images, tmp_path / "strict", "--min-model-size", 3)
    assert rc == 2 and err.count("\n") == 1
    assert f"--min-model-size 3 is more than the 2 usable images of {images}" in err
    s = json.loads((tmp_path / "strict" / "summary.json").read_text())
    assert "match" not in s["time_s"]  # refused before any matching


def test_an_output_that_is_a_file_is_one_sentence(tmp_path, capsys):
    from oamatcher_sfm.sfm.output import OutputLock

    (tmp_path / "notes.txt").write_text("mine")
    for out in (tmp_path / "notes.txt", tmp_path / "notes.txt" / "run"):
        with pytest.raises(DataError, match="is a file or lies under one"):
            OutputLock(out).__enter__()
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\n")
    argv = ["match", "--images", str(tmp_path), "--pairs-file", str(pairs),
            "--output", str(tmp_path / "notes.txt"), "--weights", "random"]  # fmt: skip
    assert main(argv) == 2
    assert "Traceback" not in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_an_output_inside_a_file_is_one_sentence(tmp_path, capsys):
    from oamatcher_sfm.sfm.output import OutputLock

    notes = tmp_path / "notes.txt"
    notes.write_text("kept")
    with pytest.raises(DataError, match="is a file or lies under one") as err:
        with OutputLock(notes / "run"):
            pass
    assert str(notes / "run") in str(err.value) and notes.read_text() == "kept"
    model = tmp_path / "model"  # `export` goes through the same lock
    model.mkdir()
    (model / "cameras.txt").write_text("1 PINHOLE 100 80 90 90 50 40\n")
    (model / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (model / "points3D.txt").write_text("")
    argv = ["export", "--model", model, "--output", notes / "run", "--format", "ply"]
    assert main([str(a) for a in argv]) == 2
    assert "is a file or lies under one" in capsys.readouterr().err


def _project(project):
    """COLMAP's layout, images/ and sparse/0 inside, of a synthetic model."""
    import numpy as np
    import pycolmap

    reference = project / "sparse" / "0"
    reference.mkdir(parents=True)
    pycolmap.set_random_seed(1)
    opts = pycolmap.SyntheticDatasetOptions(num_frames_per_rig=3, num_points3D=40)
    opts.camera_width, opts.camera_height = 160, 120
    rec = pycolmap.synthesize_dataset(opts)
    rec.write_binary(str(reference))
    (project / "images").mkdir()
    rng = np.random.default_rng(0)
    for image in rec.images.values():
        pixels = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
        cv2.imwrite(str(project / "images" / image.name), pixels)
    return reference


def test_triangulate_never_replaces_the_reference_it_reads(tmp_path, capsys):
    from oamatcher_sfm.sfm.output import check_output

    project = tmp_path / "project"
    reference = _project(project)
    before = {p.name: p.read_bytes() for p in reference.iterdir()}
    argv = ["triangulate", "--reference", reference, "--images", project / "images"]
    argv += ["--output", project, "--overwrite", "--matcher", "sift"]
    assert main([str(a) for a in argv]) == 2
    assert reference.is_dir()  # refused before matching (a failed run removed it)
    assert {p.name: p.read_bytes() for p in reference.iterdir()} == before
    err = capsys.readouterr().err
    assert f"would replace {project / 'sparse'}, which holds {reference}" in err
    check_output(project / "sparse" / "0", True, (reference,))  # beside it: fine


def test_triangulate_takes_a_run_as_reference_as_export_and_localize_do(
    tmp_path, capsys
):
    run = tmp_path / "run"  # a reconstruct output: sparse/0 and its image folder
    _project(run)
    (run / "summary.json").write_text(json.dumps({"images_dir": str(run / "images")}))
    argv = ["triangulate", "--reference", run, "--output", tmp_path / "tri"]
    assert main([str(a) for a in [*argv, "--matcher", "sift", "--no-progress"]]) == 2
    # read, its images found and matched: the noise photos do not verify
    assert "no pair of the 6 images has verified matches" in capsys.readouterr().err
    summary = json.loads((tmp_path / "tri" / "summary.json").read_text())
    assert summary["reference"] == str(run / "sparse" / "0")
    assert summary["images_dir"] == str(run / "images")


def test_a_run_that_writes_nothing_leaves_no_folder_behind(tmp_path):
    # a localize refused for a missing model made newdir/sub and left them empty
    out = tmp_path / "newdir" / "sub"
    with pytest.raises(DataError, match="refused"):
        with OutputLock(out):
            assert out.is_dir()
            raise DataError("refused")
    assert not (tmp_path / "newdir").exists()
    with OutputLock(out):  # one that writes keeps its folder, the lock gone
        (out / "result.txt").write_text("x")
    assert sorted(p.name for p in out.iterdir()) == ["result.txt"]
    (tmp_path / "mine").mkdir()
    with OutputLock(tmp_path / "mine"):  # a folder it did not make stays
        pass
    assert (tmp_path / "mine").is_dir()


def test_an_interrupted_or_failed_run_says_where_and_why_it_stopped(
    plain, tmp_path, capsys, monkeypatch
):
    # summary.json had no `finished` at all, nor the stage or the reason
    from oamatcher_sfm.sfm import reconstruct as pipeline

    out, verify = tmp_path / "run", pipeline.verify

    def ctrl_c(*args):
        raise KeyboardInterrupt  # SIGTERM is one too (cli.sigterm_as_ctrl_c)

    def broken(*args):
        raise RuntimeError("database is locked\n  at colmap::Database")

    monkeypatch.setattr(pipeline, "verify", ctrl_c)
    assert _reconstruct(capsys, plain, out)[0] == 130
    s = json.loads((out / "summary.json").read_text())
    assert s["finished"] is False and "error" not in s  # it resumes
    assert s["stopped"] == {"stage": "verify", "reason": "interrupted"}
    assert s["pairs"] == 3 and "match" in s["time_s"]
    monkeypatch.setattr(pipeline, "verify", broken)
    with pytest.raises(RuntimeError):
        _reconstruct(capsys, plain, out)
    s = json.loads((out / "summary.json").read_text())
    why = "RuntimeError: database is locked"
    assert s["finished"] is False and s["error"] == why
    assert s["stopped"] == {"stage": "verify", "reason": why}
    monkeypatch.setattr(pipeline, "verify", verify)
    assert _reconstruct(capsys, plain, out)[0] == 0
    done = (out / "summary.json").read_text()
    assert json.loads(done)["finished"] is True and "stopped" not in json.loads(done)
    # a rerun stopped at once keeps the finished run's summary
    monkeypatch.setattr(pipeline, "verify", ctrl_c)
    assert _reconstruct(capsys, plain, out, "--overwrite")[0] == 130
    assert (out / "summary.json").read_text() == done
    s = json.loads((out / "summary.failed.json").read_text())
    assert s["stopped"] == {"stage": "verify", "reason": "interrupted"}
    # a rerun that finishes: the failed rerun's summary goes (it stayed, beside)
    monkeypatch.setattr(pipeline, "verify", verify)
    assert _reconstruct(capsys, plain, out, "--overwrite")[0] == 0
    assert not (out / "summary.failed.json").exists()


def test_a_stop_is_put_in_the_innermost_stage_it_left():
    from oamatcher_sfm.sfm.output import StageTimer

    timer = StageTimer()
    with pytest.raises(KeyboardInterrupt) as stop:
        with timer.stage("mapping"), timer.stage("post_mapping"):
            raise KeyboardInterrupt
    assert timer.stopped_in(stop.value) == "post_mapping"
    assert set(timer.times) == {"mapping", "post_mapping"}
    assert timer.stopped_in(KeyboardInterrupt()) is None  # raised between stages


@pytest.mark.parametrize(
    ("setting", "named"),
    [
        ({"max_matches": 2.5}, "max_matches 2.5: give a whole number or None"),
        ({"resize_max": "320"}, "resize_max '320': give a whole number or None"),
        ({"scale_search": 0.5}, "scale_search 0.5: give relative scales"),
        ({"device": "mps"}, "device 'mps': use auto, cpu or cuda"),
        ({"weights": "missing.pt"}, "weights file missing.pt does not exist"),
    ],
)
def test_a_bad_matcher_setting_of_the_python_api_leaves_no_folder(
    tmp_path, monkeypatch, setting, named
):
    # Each reached make_matcher only once the run had written reconstruct.log and
    # summary.json into its new folder, or raised a bare TypeError ('320' < 64,
    # a float not iterable) or ValueError from Matcher.
    from dataclasses import replace

    from oamatcher_sfm.errors import CheckpointError
    from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, reconstruct

    monkeypatch.chdir(tmp_path)
    (tmp_path / "photos").mkdir()
    conf = replace(ReconstructConfig(progress=False), **setting)
    with pytest.raises((DataError, CheckpointError), match=named):
        reconstruct(tmp_path / "photos", tmp_path / "run", conf)
    assert not (tmp_path / "run").exists()


def _hloc_files_do_not_fit(monkeypatch):
    """`io/h5.check_space` finds no room for features.h5 (a full disk)."""
    from oamatcher_sfm.errors import DiskFullError
    from oamatcher_sfm.io import h5

    check_space = h5.check_space

    def full_for_features(path, nbytes=0):
        if path.name == "features.h5":
            raise DiskFullError(path)
        check_space(path, nbytes)

    monkeypatch.setattr(h5, "check_space", full_for_features)


def test_a_full_disk_names_the_output_file_not_the_staged_one(
    plain, tmp_path, capsys, monkeypatch
):
    # it named OUTPUT/.staging/features.h5, which the run moves or drops
    out = tmp_path / "run"
    _hloc_files_do_not_fit(monkeypatch)
    rc, err = _reconstruct(capsys, plain, out)
    said = f"the disk is full: {out / 'features.h5'} could not be written"
    assert rc == 2 and f"error: {said}" in err and ".staging" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["error"].startswith(said) and s["stopped"]["reason"] == s["error"]


@pytest.mark.parametrize(
    "case", [("write_hloc", "hloc_files"), ("write_models", "write_models")]
)
def test_a_stop_while_writing_the_outputs_names_the_stage(
    plain, tmp_path, capsys, monkeypatch, case
):
    # both ran between stages: the summary said "stage": null
    from oamatcher_sfm.io import h5
    from oamatcher_sfm.sfm import mapping

    stops, stage = case

    def ctrl_c(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(h5 if stops == "write_hloc" else mapping, stops, ctrl_c)
    assert _reconstruct(capsys, plain, tmp_path / "run")[0] == 130
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["stopped"] == {"stage": stage, "reason": "interrupted"}
    assert stage in s["time_s"] and "match" in s["time_s"]


def test_a_database_unreadable_at_the_pictures_keeps_the_new_run(
    plain, tmp_path, capsys, monkeypatch
):
    # pycolmap's RuntimeError at pairs.png: rc 1 and a traceback, and a rerun's
    # new model dropped for the previous one (summary.failed.json)
    from oamatcher_sfm.sfm import plots

    out = tmp_path / "run"
    assert _reconstruct(capsys, plain, out)[0] == 0
    counts = plots.pair_counts

    def cut_short(database):
        database.write_bytes(database.read_bytes()[:100] + b"\0" * 8192)
        for side in ("-wal", "-shm"):
            database.with_name(database.name + side).unlink(missing_ok=True)
        return counts(database)

    monkeypatch.setattr(plots, "pair_counts", cut_short)
    rc, err = _reconstruct(capsys, plain, out, "--overwrite", "--min-model-size", 3)
    log = (out / "reconstruct.log").read_text()
    assert rc == 0 and "Traceback" not in err
    assert log.count("pairs.png not drawn (the run goes on without it)") == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["finished"] and s["registered"] == 3
    assert s["config"]["mapper"]["min_model_size"] == 3  # the new run's
    assert (
        not (out / "summary.failed.json").exists() and not (out / "pairs.png").exists()
    )
    assert (out / "model.png").is_file() and (out / "sparse" / "0").is_dir()


def test_a_full_disk_at_the_pictures_finishes_the_run_without_them(
    plain, tmp_path, capsys, monkeypatch
):
    # 'the disk is full: OUTPUT/model.png could not be written', rc 2, and a
    # summary.json of a run that did not finish, beside its written model
    import errno
    import pathlib

    write = pathlib.Path.write_bytes

    def full_at_png(path, data):
        if path.name.endswith(".partial") and ".png." in path.name:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return write(path, data)

    monkeypatch.setattr(pathlib.Path, "write_bytes", full_at_png)
    out = tmp_path / "run"
    rc, err = _reconstruct(capsys, plain, out)
    assert rc == 0 and "error" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["finished"] and s["registered"] == 3
    log = (out / "reconstruct.log").read_text()
    for picture in ("pairs.png", "model.png"):
        said = f"{picture} not written (the run goes on without it): the disk is "
        assert log.count(f"{said}full: {out / picture} could not be written\n") == 1
        assert not (out / picture).exists()
    assert (out / "sparse" / "0" / "images.bin").is_file()


def test_a_full_disk_says_a_sift_run_starts_over_when_rerun(
    plain, tmp_path, capsys, monkeypatch
):
    # '... and rerun the same command to resume', though --matcher sift caches
    # nothing: its rerun extracts and matches again
    import collections
    import shutil

    from oamatcher_sfm.errors import DiskFullError

    def no_room(path):
        return collections.namedtuple("Usage", "total used free")(10**9, 10**9, 0)

    monkeypatch.setattr(shutil, "disk_usage", no_room)
    out = tmp_path / "run"
    rc, err = _reconstruct(capsys, plain, out)
    sentence = (
        f"the disk is full: {out / 'database.db'} could not be written (what was "
        "there is kept); free space or choose another folder, and rerun the same "
        "command (it starts over)"
    )
    assert rc == 2 and err.splitlines()[-1] == f"error: {sentence}"
    assert json.loads((out / "summary.json").read_text())["error"] == sentence
    assert str(DiskFullError(out)).endswith("rerun the same command to resume")


def test_a_full_disk_at_the_lock_leaves_no_lock_behind(tmp_path, monkeypatch):
    # the lock's json.dump failed after its file was made: an empty lock left,
    # 'the disk is full: a file could not be written', and a rerun within a
    # minute refused as 'being locked by another run'
    import errno

    from oamatcher_sfm.errors import DiskFullError

    made = os.fdopen

    class Full:
        def __init__(self, f):
            self.f = f

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    monkeypatch.setattr(os, "fdopen", lambda fd, mode: Full(made(fd, mode)))
    out = tmp_path / "new" / "run"
    with pytest.raises(DiskFullError, match=f"^the disk is full: {out / LOCK} could"):
        with OutputLock(out):
            pass
    assert list(tmp_path.iterdir()) == []  # neither the lock nor its folders
    monkeypatch.undo()
    with OutputLock(out) as lock:  # the rerun, once there is room
        assert json.loads((out / LOCK).read_text()) == lock.info
