"""The benchmarks' stored scene results (`eval/scene_results.py`): what they are
keyed on, and which are stored."""

from __future__ import annotations

import json
import logging

import torch

from oamatcher_sfm.eval import scene_results as sr
from oamatcher_sfm.io.images import file_digest
from oamatcher_sfm.matcher import DEFAULT_WEIGHTS


def test_a_scene_is_known_by_its_files_names_sizes_and_stamps(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "b.jpg").write_bytes(b"12345")
    (tmp_path / "a.txt").write_bytes(b"")
    rows = sr.files_identity(tmp_path)
    assert [row[:2] for row in rows] == [["a.txt", 0], ["images/b.jpg", 5]]
    assert rows[1][2] == (tmp_path / "images" / "b.jpg").stat().st_mtime_ns


def test_weights_are_known_by_the_sha256_of_their_file(tmp_path):
    assert sr.weights_identity(None) == file_digest(DEFAULT_WEIGHTS)
    assert sr.weights_identity("random") == "random"
    (tmp_path / "w.pt").write_bytes(b"abc")
    assert sr.weights_identity(tmp_path / "w.pt") == (
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    )
    assert sr.weights_identity(tmp_path / "no.pt") == f"missing {tmp_path / 'no.pt'}"


def test_a_result_is_keyed_on_the_code_and_machine_that_made_it(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("x = 1\n")
    (tmp_path / "pkg" / "notes.txt").write_text("not code")
    before = sr.sources_digest([tmp_path / "pkg"])
    (tmp_path / "pkg" / "notes.txt").write_text("still not code")
    assert sr.sources_digest([tmp_path / "pkg"]) == before
    (tmp_path / "pkg" / "a.py").write_text("x = 2\n")
    assert sr.sources_digest([tmp_path / "pkg"]) != before
    key = sr.result_key(scene=[])
    assert (
        key["code"]
        == sr.code_identity()
        == sr.sources_digest([sr.PACKAGE, sr.PACKAGE.parent / "pipelines"])
    )
    assert key["machine"]["threads"] == torch.get_num_threads()


def test_a_result_is_reused_only_under_its_key_and_a_failure_is_not_kept(
    tmp_path, caplog
):
    path, runs = tmp_path / "sift.result.json", []

    def run(result):
        return lambda: runs.append(result) or result

    key = sr.result_key(scene=[["a.jpg", 5, 1]], options={"crop": (0.5,)})
    assert key["options"] == {"crop": [0.5]}  # as stored: JSON
    fresh = {"x": 1, "mean": float("inf")}  # a mean of nothing
    assert sr.reuse_or_run(path, key, run(fresh)) is fresh
    stored = {"x": 1, "mean": None}
    assert json.loads(path.read_text()) == {"key": key, "result": stored}
    with caplog.at_level(logging.INFO):
        assert sr.reuse_or_run(path, key, run({"x": 2})) == stored
        other = sr.result_key(scene=[["a.jpg", 6, 1]], options={"crop": (0.5,)})
        assert sr.reuse_or_run(path, other, run({"x": 3})) == {"x": 3}
    assert "was made with other data, weights or options" in caplog.text
    assert len(runs) == 2
    failure = {"sfm": {"error": "the mapper made no model"}}
    assert sr.reuse_or_run(path, key, run(failure)) == failure
    assert not path.exists()  # neither the failure nor the result it replaced
    assert sr.failed({"recall": {"a": 1}}) is False
