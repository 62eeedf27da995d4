"""The benchmark scripts of pipelines/: what they report when a run fails, and the
checks made before any work."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.eval.scene_results import failed


def _finished_run(folder, gt):
    """What an earlier benchmark left in `folder`: a finished run of the GT."""
    shutil.copytree(gt, folder / "sparse" / "0")
    summary = {"finished": True, "registered": 8, "points3D": 1234, "time_s": 9.0}
    (folder / "summary.json").write_text(json.dumps(summary))


def test_a_failed_rerun_reports_its_own_figures_not_the_earlier_run(
    shared_data, tmp_path, pipeline_script, monkeypatch
):
    bench = pipeline_script("benchmark_sfm")
    scene = shared_data / "strecha" / "Herz-Jesus-P8"
    output = tmp_path / "work" / "sift"
    _finished_run(output, scene / "sparse_gt")

    def fails(images, out, conf):  # as reconstruct fails replacing a finished run
        (out / "summary.failed.json").write_text('{"registered": 0, "time_s": 2.0}')
        raise DataError("the mapper made no model of 3 or more images")

    monkeypatch.setattr(bench, "reconstruct", fails)
    args = bench.argparse.Namespace(gt_intrinsics=False, sift_resize=None)
    result = bench.run_one(scene, "sift", output, bench.ReconstructConfig(), args)
    assert result["error"] == "the mapper made no model of 3 or more images"
    assert result["registered"] == 0 and result["time_s"] == 2.0
    assert result["points3D"] is None and "center_error_median" not in result

    def refused(images, out, conf):  # before it writes anything (folder in use)
        raise DataError(f"{out} is in use by another run")

    monkeypatch.setattr(bench, "reconstruct", refused)
    (output / "summary.failed.json").unlink()
    result = bench.run_one(scene, "sift", output, bench.ReconstructConfig(), args)
    assert result["error"] == f"{output} is in use by another run"
    assert result["registered"] is None and result["time_s"] is None


def test_a_match_time_of_pairs_read_from_the_cache_is_null_with_its_reason(
    shared_data, tmp_path, pipeline_script, monkeypatch
):
    bench = pipeline_script("benchmark_sfm")
    scene = shared_data / "strecha" / "Herz-Jesus-P8"
    output = tmp_path / "work" / "oamatcher"
    counts = {"pairs": 28, "skipped": 0, "matched": 28}

    def reconstruct(images, out, conf):  # its summary, as a finished run gives it
        if not out.exists():
            _finished_run(out, scene / "sparse_gt")
        times = {"match": 0.05 if counts["skipped"] else 110.0, "mapping": 6.5}
        return {"registered": 8, "time_s": times, "match": dict(counts)}

    monkeypatch.setattr(bench, "reconstruct", reconstruct)
    args = bench.argparse.Namespace(gt_intrinsics=False, scale_search=(), rectify=False)
    result = bench.run_one(scene, "oamatcher", output, bench.ReconstructConfig(), args)
    assert result["time_s"] == {"match": 110.0, "mapping": 6.5}
    assert "match_time_error" not in result
    # a rerun (other code, or a resumed run) reads the pairs from raw_matches.h5:
    # 0.05 s is the cache's time, not the matcher's
    counts.update(skipped=28, matched=0)
    result = bench.run_one(scene, "oamatcher", output, bench.ReconstructConfig(), args)
    assert result["time_s"] == {"match": None, "mapping": 6.5}
    assert result["match_time_error"].startswith(
        "28 of 28 pairs were read from raw_matches.h5 of an earlier run"
    )
    assert f"delete {output} and {output}.result.json" in result["match_time_error"]
    assert not failed(result)  # the other figures stand: stored and reused


def _strict(text: str):
    """`text` parsed as strict JSON (Infinity / NaN tokens refused)."""

    def refuse(token):
        raise ValueError(f"{token} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_benchmark_speed_prints_strict_json_and_refuses_zero_repeats(
    tmp_path, pipeline_script, monkeypatch, capsys
):
    bench = pipeline_script("benchmark_speed")
    with pytest.raises(SystemExit) as stop:
        bench.main(["--repeats", "0", "--real-only"])
    assert stop.value.code == 2
    assert "argument --repeats: must be 1 or more, got 0" in capsys.readouterr().err
    with pytest.raises(DataError, match="--out .* is a folder"):
        bench.main(["--real-only", "--out", str(tmp_path)])
    # a configuration that never ran a pair: no time, no speed-up
    row = {"model": "real", "seconds_per_pair": {"a": float("inf")}}
    row["speedup_vs_kornia_loftr_fp32"] = {"a": float("nan")}
    monkeypatch.setattr(bench, "_spawn", lambda spec: row)
    out = tmp_path / "speed.json"
    bench.main(["--real-only", "--real-threads", "1", "--out", str(out)])
    printed = _strict(capsys.readouterr().out)
    assert printed == _strict(out.read_text())
    assert printed["results"][0]["seconds_per_pair"] == {"a": None}
    assert printed["results"][0]["speedup_vs_kornia_loftr_fp32"] == {"a": None}


def test_benchmark_reports_are_strict_json_where_a_figure_is_missing(
    shared_data, tmp_path, pipeline_script, monkeypatch, capsys
):
    nan = float("nan")  # recall_at_k of no scorable query, a mean of no pair
    loc = pipeline_script("benchmark_localization")
    recall = loc.recall_at_k({"q": ["a"]}, {})
    assert recall["mAP"] != recall["mAP"]  # NaN, as the scripts met it
    report = {"summary": {"sift": {"recall": recall}}, "scenes": {}}
    monkeypatch.setattr(loc, "run", lambda conf: report)
    out = tmp_path / "loc.json"
    assert loc.main(["--scenes", "fountain-P11", "--output", str(out)]) == 0
    assert _strict(out.read_text())["summary"]["sift"]["recall"]["mAP"] is None
    assert _strict(capsys.readouterr().out.split("\n-> ")[0])["sift"]["recall"] == {
        "num_queries": 0.0,
        "recall@1": None,
        "recall@3": None,
        "recall@5": None,
        "mAP": None,
    }
    sfm = pipeline_script("benchmark_sfm")
    row = {"registered": 0, "mean_reprojection_error": nan}
    monkeypatch.setattr(sfm, "run_one", lambda *args: row)
    out = tmp_path / "sfm.json"
    argv = ["--scenes", "Herz-Jesus-P8", "--matchers", "sift", "--output", str(out)]
    assert sfm.main([*argv, "--work", str(tmp_path / "work")]) == 0
    scene = _strict(out.read_text())["scenes"]["Herz-Jesus-P8"]["sift"]
    assert scene == {"registered": 0, "mean_reprojection_error": None}
    assert _strict(capsys.readouterr().out.splitlines()[0])["Herz-Jesus-P8"] == {
        "sift": scene
    }


def _stubbed_benchmarks(pipeline_script, monkeypatch):
    """(name, module, argv, runs) of the two SfM benchmarks, each with the
    function that runs a scene replaced by one that records its call in runs."""
    cases = {
        "benchmark_sfm": ["--scenes", "Herz-Jesus-P8", "--matchers", "sift"],
        "benchmark_localization": ["--scenes", "Herz-Jesus-P8", "--matchers"],
    }
    for script, argv in cases.items():
        bench, ran = pipeline_script(script), []
        monkeypatch.setattr(bench, "run_one" if "sfm" in script else "run", ran.append)
        yield script, bench, argv, ran


def test_an_output_that_cannot_be_written_is_refused_before_any_scene_runs(
    tmp_path, pipeline_script, monkeypatch
):
    (tmp_path / "a_file").write_text("")
    for _, bench, argv, ran in _stubbed_benchmarks(pipeline_script, monkeypatch):
        work = ["--work", str(tmp_path / "work")]
        with pytest.raises(DataError, match=f"--output {tmp_path} is a folder"):
            bench.main([*argv, *work, "--output", str(tmp_path)])
        below_a_file = tmp_path / "a_file" / "r.json"
        message = f"--output {below_a_file} lies under the file .*a_file, not a folder"
        with pytest.raises(DataError, match=message):
            bench.main([*argv, *work, "--output", str(below_a_file)])
        assert ran == [] and not (tmp_path / "work").exists()


def test_numeric_options_are_one_sentence_at_parse_time(pipeline_script, capsys):
    cases = {
        "benchmark_sfm": (["--max-matches", "many"], "--max-matches: 'many' is not"),
        "benchmark_upright": (["--max-pairs", "0"], "--max-pairs: must be 1 or more"),
        "benchmark_localization": (["--num-db", "0"], "--num-db: must be 1 or more"),
    }
    for script, (argv, message) in cases.items():
        with pytest.raises(SystemExit) as stop:
            pipeline_script(script).main(argv)
        assert stop.value.code == 2 and message in capsys.readouterr().err


def test_localization_options_are_checked_before_the_scenes_run(
    pipeline_script, capsys
):
    main = pipeline_script("benchmark_localization").main
    cases = (
        (["--matchers", "superglue"], "--matchers: invalid choice: 'superglue'"),
        (["--retrieval", "netvlad"], "--retrieval: invalid choice: 'netvlad'"),
        (["--query-crop", "0"], "--query-crop: must be a fraction above 0"),
        (["--query-crop", "1.5"], "--query-crop: must be a fraction above 0"),
    )
    for argv, message in cases:
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2 and message in capsys.readouterr().err


def test_localization_links_images_by_absolute_paths_and_drops_stale_links(
    shared_data, tmp_path, pipeline_script, monkeypatch
):
    link = pipeline_script("benchmark_localization")._link
    images = shared_data / "strecha" / "Herz-Jesus-P8" / "images"
    old = tmp_path / "old"
    old.mkdir()
    for name in ("0000.jpg", "0005.jpg"):
        (old / name).write_bytes(b"other data")
    dest = link(["0000.jpg", "0005.jpg"], old, tmp_path / "db")  # an earlier run
    monkeypatch.chdir(images.parent)
    link(["0000.jpg", "0001.jpg"], Path("images"), dest)  # --data given relative
    assert sorted(p.name for p in dest.iterdir()) == ["0000.jpg", "0001.jpg"]
    for name in ("0000.jpg", "0001.jpg"):
        assert (dest / name).readlink() == images / name
        assert (dest / name).read_bytes() == (images / name).read_bytes()
    (dest / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="notes.txt is not a link this benchmark"):
        link(["0000.jpg"], images, dest)


def test_a_second_benchmark_into_one_work_folder_is_refused_before_it_runs(
    tmp_path, pipeline_script, monkeypatch
):
    from oamatcher_sfm.sfm.output import OutputLock

    work = tmp_path / "work"
    for script, bench, argv, ran in _stubbed_benchmarks(pipeline_script, monkeypatch):
        out = tmp_path / f"{script}.json"
        with OutputLock(work, f".{script}.lock"):  # the first benchmark, running
            with pytest.raises(DataError, match=f"--work {work} is .* another run"):
                bench.main([*argv, "--work", str(work), "--output", str(out)])
        assert ran == [] and not out.exists()


def test_eval_scripts_refuse_an_unknown_matcher_before_the_first_one_runs(
    pipeline_script, monkeypatch, capsys
):
    # eval_homography imports eval_pose as its neighbour, as when run as a script
    monkeypatch.syspath_prepend(str(Path(__file__).parents[2] / "pipelines"))
    for script in ("eval_pose", "eval_homography"):
        bench = pipeline_script(script)
        monkeypatch.setattr(bench, "run", lambda *args: pytest.fail("it ran"))
        with pytest.raises(SystemExit) as stop:
            bench.main(["--matchers", "sift", "superpoint"])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and "invalid choice: 'superpoint'" in err


def test_eval_pose_gives_two_checkpoints_of_one_name_a_folder_each(
    tmp_path, pipeline_script, monkeypatch
):
    # before, both ran into oamatcher-run-model: the second was refused ("the
    # match cache ... was made with other matcher settings"), and --overwrite
    # would have dropped the first one's results
    bench, outputs = pipeline_script("eval_pose"), []

    def eval_pose(args):
        out = Path(args[args.index("--output") + 1])
        out.mkdir(parents=True, exist_ok=True)
        figures = {"auc@5": 0.1, "auc@10": 0.2, "auc@20": 0.3, "precision@1": 0.5}
        figures.update(pairs=1, failures=0, matches_per_pair=9, time_per_pair_s=1.0)
        (out / "summary.json").write_text(json.dumps(figures))
        outputs.append(out.name)
        return 0

    monkeypatch.setattr(bench, "cli", eval_pose)
    monkeypatch.setitem(bench.DATASETS, "strecha", ("megadepth", []))
    monkeypatch.delitem(bench.DATASETS, "scannet_sample")
    for folder, data in (("x", b"a checkpoint"), ("y", b"another checkpoint")):
        weights = tmp_path / folder / "run" / "model.pt"
        weights.parent.mkdir(parents=True)
        weights.write_bytes(data)
        code = bench.run(tmp_path / "eval", ["oamatcher"], str(weights), "cpu", False)
        assert code == 0
    assert outputs == ["oamatcher-run-model-8c51bcbc", "oamatcher-run-model-59a28b73"]
    missing = tmp_path / "run" / "none.pt"  # eval-pose names it
    assert bench.run_name("oamatcher", str(missing)) == "oamatcher-run-none"


def test_scripts_refuse_a_bad_path_before_the_first_run(
    tmp_path, pipeline_script, capsys
):
    (tmp_path / "a_file").write_text("")
    stats = pipeline_script("match_statistics")
    stats.make = lambda *args: pytest.fail("a checkpoint was loaded")
    with pytest.raises(SystemExit) as stop:
        stats.main(["--weights", "shipped", str(tmp_path / "none.pt")])
    assert stop.value.code == 2
    assert f"--weights {tmp_path / 'none.pt'} is not a file" in capsys.readouterr().err
    presets = pipeline_script("compare_presets")
    presets.start = lambda *args: pytest.fail("a training run started")
    with pytest.raises(SystemExit) as stop:
        presets.main(["--out", str(tmp_path / "a_file" / "runs")])
    assert stop.value.code == 2
    assert f"{tmp_path / 'a_file'} is a file" in capsys.readouterr().err


def test_localization_refuses_a_scene_without_images_before_any_runs(
    shared_data, tmp_path, pipeline_script, capsys
):
    scene = tmp_path / "data" / "strecha" / "Herz-Jesus-P8"
    shutil.copytree(
        shared_data / "strecha" / "Herz-Jesus-P8" / "sparse_gt", scene / "sparse_gt"
    )
    main = pipeline_script("benchmark_localization").main
    argv = ["--data", str(tmp_path / "data"), "--scenes", "Herz-Jesus-P8"]
    with pytest.raises(SystemExit) as stop:
        main([*argv, "--work", str(tmp_path / "work")])
    assert stop.value.code == 2
    assert (
        "no scene Herz-Jesus-P8 with images/ and sparse_gt/" in capsys.readouterr().err
    )
    assert not (tmp_path / "work").exists()


def test_gt_intrinsics_without_a_ground_truth_is_refused_before_any_scene_runs(
    shared_data, tmp_path, pipeline_script, capsys
):
    bench = pipeline_script("benchmark_sfm")
    bench.run_one = lambda *args: pytest.fail("a scene ran")
    argv = ["--data", str(shared_data / "sfm"), "--scenes", "sacre_coeur"]
    with pytest.raises(SystemExit) as stop:
        bench.main([*argv, "--gt-intrinsics", "--work", str(tmp_path / "work")])
    assert stop.value.code == 2
    assert (
        "--gt-intrinsics needs sparse_gt/, which sacre_coeur" in capsys.readouterr().err
    )


def test_an_accuracy_that_cannot_be_computed_is_null_with_its_reason(
    shared_data, tmp_path, pipeline_script, monkeypatch
):
    bench = pipeline_script("benchmark_sfm")
    scene = shared_data / "strecha" / "Herz-Jesus-P8"
    output = tmp_path / "work" / "sift"

    def reconstructs(images, out, conf):
        _finished_run(out, scene / "sparse_gt")
        return json.loads((out / "summary.json").read_text())

    def degenerate(model, gt):
        raise DataError("the camera centres are degenerate (collinear); cannot align")

    monkeypatch.setattr(bench, "reconstruct", reconstructs)
    monkeypatch.setattr(bench, "compare_to_ground_truth", degenerate)
    args = bench.argparse.Namespace(gt_intrinsics=False, sift_resize=None)
    result = bench.run_one(scene, "sift", output, bench.ReconstructConfig(), args)
    assert result["registered"] == 8 and result["center_error_median"] is None
    assert result["accuracy_error"].startswith("the camera centres are degenerate")


def test_localization_goes_on_past_a_model_it_cannot_align(
    shared_data, tmp_path, pipeline_script, monkeypatch
):
    import pycolmap

    bench = pipeline_script("benchmark_localization")
    gt_dir = shared_data / "strecha" / "Herz-Jesus-P8" / "sparse_gt"

    def reconstructs(images, out, conf, matcher=None):
        _finished_run(out, gt_dir)
        return {"registered": 8}

    def degenerate(model, gt):
        raise DataError("the camera centres are degenerate (collinear); cannot align")

    monkeypatch.setattr(bench, "reconstruct", reconstructs)
    monkeypatch.setattr(bench, "compare_to_ground_truth", degenerate)
    conf = bench.BenchConfig(work=tmp_path)
    gt = pycolmap.Reconstruction(str(gt_dir))
    out = bench.bench_matcher("sift", conf, ["0001.jpg"], gt, tmp_path)
    assert out["error"] == (
        "model could not be aligned to GT: the camera centres are degenerate "
        "(collinear); cannot align"
    )
    assert out["recall"] == {"0.25m,2deg": 0.0, "0.5m,5deg": 0.0, "5.0m,10deg": 0.0}


def test_a_localization_sfm_time_of_pairs_read_from_the_cache_is_null_with_its_reason(
    shared_data, tmp_path, pipeline_script, monkeypatch
):
    bench = pipeline_script("benchmark_localization")
    gt_dir = shared_data / "strecha" / "Herz-Jesus-P8" / "sparse_gt"
    counts = {"pairs": 10, "skipped": 0, "matched": 10}

    def reconstructs(images, out, conf, matcher=None):  # a finished run's summary
        if not out.exists():
            _finished_run(out, gt_dir)
        return {"registered": 5, "match": dict(counts)}

    def unaligned(model, gt):  # the sfm figures are all this test reads
        raise DataError("the camera centres are degenerate (collinear); cannot align")

    monkeypatch.setattr(bench, "reconstruct", reconstructs)
    monkeypatch.setattr(bench, "compare_to_ground_truth", unaligned)
    conf = bench.BenchConfig(work=tmp_path)
    gt = bench.pycolmap.Reconstruction(str(gt_dir))
    out = bench.bench_matcher("sift", conf, ["0001.jpg"], gt, tmp_path)
    assert out["sfm"]["time_s"] >= 0 and "time_error" not in out["sfm"]
    # a rerun under another key (--num-db 3) reads the 10 pairs from
    # raw_matches.h5: its time is the cache's, not the matcher's
    counts.update(skipped=10, matched=0)
    out = bench.bench_matcher("sift", conf, ["0001.jpg"], gt, tmp_path)
    assert out["sfm"]["time_s"] is None and out["sfm"]["registered"] == 5
    assert out["sfm"]["time_error"] == (
        "10 of 10 pairs were read from raw_matches.h5 of an earlier run, so the "
        f"match time is not the matcher's; delete {tmp_path / 'sift'} and "
        f"{tmp_path / 'sift'}.result.json to time it"
    )


def test_an_interrupted_benchmark_keeps_the_scenes_it_ran(
    tmp_path, pipeline_script, monkeypatch
):
    bench = pipeline_script("benchmark_sfm")

    def run_one(scene, matcher, output, conf, args):
        if scene.name == "fountain-P11":
            raise KeyboardInterrupt
        return {"registered": 8}

    monkeypatch.setattr(bench, "run_one", run_one)
    out = tmp_path / "sfm.json"
    argv = ["--scenes", "Herz-Jesus-P8", "fountain-P11", "--matchers", "sift"]
    with pytest.raises(KeyboardInterrupt):
        bench.main([*argv, "--work", str(tmp_path / "work"), "--output", str(out)])
    report = _strict(out.read_text())
    assert report["finished"] is False
    assert report["scenes"] == {"Herz-Jesus-P8": {"sift": {"registered": 8}}}
    monkeypatch.setattr(bench, "run_one", lambda *args: {"registered": 11})
    bench.main([*argv, "--work", str(tmp_path / "work"), "--output", str(out)])
    report = _strict(out.read_text())
    assert report["finished"] is True
    assert report["scenes"] == {  # the scene it had run reused, not run again
        "Herz-Jesus-P8": {"sift": {"registered": 8}},
        "fountain-P11": {"sift": {"registered": 11}},
    }


def _two_scenes(shared_data, folder):
    """`folder` holding copies of the two Strecha scenes (their files' stamps are
    part of what a stored result is keyed on)."""
    for name in ("Herz-Jesus-P8", "fountain-P11"):
        shutil.copytree(shared_data / "strecha" / name, folder / name)
    return folder


def test_a_rerun_reuses_the_scenes_made_from_the_same_data_weights_and_options(
    shared_data, tmp_path, pipeline_script, monkeypatch, caplog
):
    bench, calls = pipeline_script("benchmark_sfm"), []

    def run_one(scene, matcher, output, conf, args):
        calls.append((scene.name, matcher))
        return {"registered": len(calls)}

    monkeypatch.setattr(bench, "run_one", run_one)
    weights, out = tmp_path / "w.pt", tmp_path / "sfm.json"
    weights.write_bytes(b"a checkpoint")  # hashed only: the runs are stubbed
    argv = [
        "--data",
        str(_two_scenes(shared_data, tmp_path / "data")),
        "--weights",
        str(weights),
    ]
    argv += ["--matchers", "oamatcher", "sift", "--work", str(tmp_path / "work")]

    def figures(*options):
        assert bench.main([*argv, *options, "--output", str(out)]) == 0
        report = _strict(out.read_text())
        assert report["finished"] is True
        return [
            [r["registered"] for r in s.values()] for s in report["scenes"].values()
        ]

    assert figures() == [[1, 2], [3, 4]]  # Herz-Jesus-P8, fountain-P11
    with caplog.at_level(logging.INFO):
        assert figures() == [[1, 2], [3, 4]] and len(calls) == 4
    assert caplog.text.count("reused") == 4
    assert "Herz-Jesus-P8/oamatcher.result.json (same data" in caplog.text
    weights.write_bytes(b"another checkpoint")  # SIFT never loads it
    assert figures() == [[5, 2], [6, 4]]
    assert figures("--max-matches", "100") == [[7, 2], [8, 4]]  # oamatcher's
    assert figures("--max-matches", "100", "--sift-resize", "320") == [[7, 9], [8, 10]]
    image = tmp_path / "data" / "fountain-P11" / "images" / "0000.jpg"
    image.write_bytes(image.read_bytes() + b"\0")  # the data changed: that scene
    assert figures("--max-matches", "100", "--sift-resize", "320") == [
        [7, 9],
        [11, 12],
    ]
    assert len(calls) == 12


def test_a_corrupt_or_failed_scene_result_is_run_again(
    shared_data, tmp_path, pipeline_script, monkeypatch, caplog
):
    bench, calls = pipeline_script("benchmark_sfm"), []

    def run_one(scene, matcher, output, conf, args):
        calls.append(scene.name)
        if len(calls) == 2:  # fountain-P11, first time: an error is not kept
            return {"registered": 0, "error": "the mapper made no model"}
        return {"registered": len(calls)}

    monkeypatch.setattr(bench, "run_one", run_one)
    work, out = tmp_path / "work", tmp_path / "sfm.json"
    argv = [
        "--data",
        str(_two_scenes(shared_data, tmp_path / "data")),
        "--matchers",
        "sift",
    ]
    argv += ["--work", str(work), "--output", str(out)]
    bench.main(argv)
    assert calls == ["Herz-Jesus-P8", "fountain-P11"]
    bench.main(argv)  # the failure tried again, the finished scene reused
    assert calls == ["Herz-Jesus-P8", "fountain-P11", "fountain-P11"]
    stored = work / "Herz-Jesus-P8" / "sift.result.json"
    for broken in (stored.read_text()[:40], '{"key": {}}', "[1, 2]"):
        stored.write_text(broken)  # cut short, or not a stored result
        with caplog.at_level(logging.WARNING):
            bench.main(argv)
        assert f"{stored} cannot be read" in caplog.text
        caplog.clear()
    report = _strict(out.read_text())["scenes"]
    assert report == {
        "Herz-Jesus-P8": {"sift": {"registered": 6}},
        "fountain-P11": {"sift": {"registered": 3}},
    }
    assert calls.count("Herz-Jesus-P8") == 4 and calls.count("fountain-P11") == 2
    assert _strict(stored.read_text())["result"] == {"registered": 6}


def test_a_localization_rerun_reuses_each_part_made_the_same_way(
    shared_data, tmp_path, pipeline_script, monkeypatch, caplog
):
    bench, calls = pipeline_script("benchmark_localization"), []

    def retrieval(conf, scene, db, queries, matcher):
        calls.append(scene.name)
        return {"gist": len(calls)}

    def localization(name, conf, queries, gt, work):
        calls.append(name)
        return {"localized": len(calls), "recall": {}}

    monkeypatch.setattr(bench, "bench_retrieval", retrieval)
    monkeypatch.setattr(bench, "bench_matcher", localization)
    monkeypatch.setattr(bench, "bench_collection", lambda conf, matcher: {})
    weights, out = tmp_path / "w.pt", tmp_path / "loc.json"
    weights.write_bytes(b"a checkpoint")
    _two_scenes(shared_data, tmp_path / "data" / "strecha")
    argv = ["--data", str(tmp_path / "data"), "--weights"]
    argv += [str(weights), "--scenes", "Herz-Jesus-P8", "fountain-P11"]
    argv += ["--retrieval", "gist", "--work", str(tmp_path / "work")]

    def figures(*options):
        assert bench.main([*argv, *options, "--output", str(out)]) == 0
        scenes = _strict(out.read_text())["scenes"].values()
        return [
            [
                s["retrieval"]["gist"],
                s["oamatcher"]["localized"],
                s["sift"]["localized"],
            ]
            for s in scenes
        ]

    assert figures() == [[1, 2, 3], [4, 5, 6]]  # Herz-Jesus-P8, fountain-P11
    with caplog.at_level(logging.INFO):
        assert figures() == [[1, 2, 3], [4, 5, 6]] and len(calls) == 6
    assert caplog.text.count("reused") == 6
    weights.write_bytes(b"another checkpoint")  # neither gist nor SIFT loads it
    assert figures() == [[1, 7, 3], [4, 8, 6]]
    assert figures("--num-db", "3") == [[1, 9, 10], [4, 11, 12]]
    assert figures("--num-db", "3", "--retrieval", "gist", "vocab_tree") == [
        [13, 9, 10],
        [14, 11, 12],
    ]


def test_an_interrupted_localization_benchmark_keeps_the_scenes_it_ran(
    tmp_path, pipeline_script, monkeypatch
):
    bench = pipeline_script("benchmark_localization")
    localized = {"0001.jpg": {"rotation_error_deg": 1.0, "position_error_m": 0.1}}

    def bench_scene(conf, name, retrieval_matcher):
        if name == "fountain-P11":
            raise KeyboardInterrupt
        return {"queries": ["0001.jpg", "0004.jpg"], "sift": {"per_query": localized}}

    monkeypatch.setattr(bench, "bench_scene", bench_scene)
    out = tmp_path / "loc.json"
    argv = ["--scenes", "Herz-Jesus-P8", "fountain-P11", "--matchers", "sift"]
    argv += ["--retrieval", "gist"]
    with pytest.raises(KeyboardInterrupt):
        bench.main([*argv, "--work", str(tmp_path / "work"), "--output", str(out)])
    report = _strict(out.read_text())
    assert report["finished"] is False and list(report["scenes"]) == ["Herz-Jesus-P8"]
    assert report["summary"] == {
        "sift": {
            "queries": 2,
            "localized": 1,
            "recall": {"0.25m,2deg": 0.5, "0.5m,5deg": 0.5, "5.0m,10deg": 0.5},
        }
    }
    monkeypatch.setattr(bench, "bench_collection", lambda conf, matcher: {})
    work = ["--work", str(tmp_path / "work"), "--output", str(out)]
    bench.main(["--scenes", "Herz-Jesus-P8", *argv[3:], *work])
    assert _strict(out.read_text())["finished"] is True


def test_upright_and_speed_read_data_from_data_and_name_what_it_lacks(
    tmp_path, pipeline_script, monkeypatch, capsys
):
    upright, speed = (
        pipeline_script("benchmark_upright"),
        pipeline_script("benchmark_speed"),
    )
    monkeypatch.setattr(upright, "make_matcher", lambda *args: pytest.fail("loaded"))
    monkeypatch.setattr(speed, "_spawn", lambda spec: pytest.fail("a row ran"))
    data = tmp_path / "data"
    cases = (
        (upright, "fountain-P11/scene_info.npz, Herz-Jesus-P8/scene_info.npz"),
        (speed, "strecha/fountain-P11/images/0003.jpg, strecha/fountain-P11/"),
    )
    for bench, lacks in cases:
        with pytest.raises(SystemExit) as stop:
            bench.main(["--data", str(data)])
        assert stop.value.code == 2
        assert f"--data {data} has no {lacks}" in capsys.readouterr().err
    seen = []

    def load_scene_infos(path):  # as a scene-info file that cannot be read
        seen.append(path)
        raise DataError(f"{path} is not a scene-info file")

    for scene in ("fountain-P11", "Herz-Jesus-P8"):
        (data / scene).mkdir(parents=True)
        (data / scene / "scene_info.npz").write_bytes(b"")
    monkeypatch.setattr(upright, "make_matcher", lambda *args: None)
    monkeypatch.setattr(upright, "load_scene_infos", load_scene_infos)
    with pytest.raises(DataError, match="is not a scene-info file"):
        upright.main(["--data", str(data)])
    assert seen == [data / "fountain-P11" / "scene_info.npz"]


def test_speed_matches_the_pairs_of_data(tmp_path, pipeline_script, monkeypatch):
    import cv2
    import numpy as np

    speed = pipeline_script("benchmark_speed")
    data, ramp = tmp_path / "data", np.arange(48 * 64).reshape(48, 64) % 256
    for k, name in enumerate([*speed.REAL_PAIR, "homography/graf/img1.png"]):
        (data / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(data / name), ((ramp + k) % 256).astype(np.uint8))
    (data / "homography/graf/img2.png").write_bytes(
        (data / "homography/graf/img1.png").read_bytes()
    )
    x0, x1 = speed._real_pair(64, 48, str(data))
    assert x0.shape == (1, 1, 48, 64)
    assert float(x0[0, 0, 0, 1]) == pytest.approx(1 / 255)  # ramp, image 0
    assert float(x1[0, 0, 0, 1]) == pytest.approx(2 / 255)  # ramp + 1
    g0, g1 = speed._input_pair(64, 48, str(data))
    assert float(g0[0, 0, 0, 1]) == float(g1[0, 0, 0, 1]) == pytest.approx(3 / 255)
    rows = []
    monkeypatch.setattr(speed, "_spawn", lambda spec: rows.append(spec) or {})
    monkeypatch.chdir(tmp_path)  # the workers run in the repository: paths absolute
    speed.main(["--data", "data", "--real-only", "--real-threads", "1"])
    assert [row["data"] for row in rows] == [str(data)]


def test_every_localization_option_reaches_the_config_it_runs(
    tmp_path, pipeline_script, monkeypatch
):
    bench, confs = pipeline_script("benchmark_localization"), []
    monkeypatch.setattr(
        bench, "run", lambda conf: confs.append(conf) or {"summary": {}}
    )
    out = tmp_path / "r.json"
    argv = ["--scenes", "fountain-P11", "--matchers", "sift", "--weights", "random"]
    argv += ["--resize", "320", "--num-db", "3", "--retrieval", "gist", "vocab_tree"]
    argv += ["--query-crop", "0.5", "--scale-search", "0.5", "0.25"]
    bench.main([*argv, "--work", str(tmp_path), "--output", str(out)])
    assert confs == [
        bench.BenchConfig(
            scenes=("fountain-P11",),
            matchers=("sift",),
            weights="random",
            resize=320,
            num_db=3,
            retrieval=("gist", "vocab_tree"),
            work=tmp_path,
            query_crop=0.5,
            scale_search=(0.5, 0.25),
            output=out,
        )
    ]


def test_the_localization_report_lies_in_its_work_folder_unless_told(
    tmp_path, pipeline_script, monkeypatch
):
    bench = pipeline_script("benchmark_localization")
    monkeypatch.setattr(bench, "run", lambda conf: {"summary": {}})
    argv = ["--scenes", "fountain-P11", "--matchers", "--retrieval", "gist"]
    for work in ("a", "b"):  # two benchmarks, each its own report
        bench.main([*argv, "--work", str(tmp_path / work)])
    reports = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*.json"))
    assert [p.as_posix() for p in reports] == ["a/results.json", "b/results.json"]


def test_upright_scenes_without_pairs_are_one_sentence(
    tmp_path, pipeline_script, monkeypatch, capsys
):
    # min() of no pairs raised a ValueError after the checkpoint had loaded
    import numpy as np

    upright = pipeline_script("benchmark_upright")
    monkeypatch.setattr(upright, "make_matcher", lambda *args: pytest.fail("loaded"))
    data = tmp_path / "data"
    for scene in ("fountain-P11", "Herz-Jesus-P8"):
        (data / scene).mkdir(parents=True)
        np.savez(
            data / scene / "scene_info.npz",
            image_paths=np.array(["images/0000.jpg"], dtype=object),
            intrinsics=np.array([np.eye(3)], dtype=object),
            poses=np.array([np.eye(4)], dtype=object),
            pair_infos=np.array([], dtype=object),
        )
    assert upright.run_script(lambda: upright.main(["--data", str(data)])) == 2
    assert capsys.readouterr().err == (
        "error: the scene-info files fountain-P11/scene_info.npz, "
        f"Herz-Jesus-P8/scene_info.npz under --data {data} hold no image pair "
        "(empty pair_infos); stage the Strecha scenes again\n"
    )
