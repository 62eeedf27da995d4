"""pipelines/match_statistics.py: pair sets and the statistics on real photos."""

FOUNTAIN = "strecha/fountain-P11/images/0003.jpg"
HERZ = "strecha/Herz-Jesus-P8/images/0002.jpg"


def test_scene_pairs_sample_reconstructed_scenes_only(pipeline_script, tmp_path):
    stats = pipeline_script("match_statistics")
    for name, sparse in (("a", True), ("b", False)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "pairs.txt").write_text("x.jpg y.jpg\ny.jpg z.jpg\n\n")
        if sparse:
            (tmp_path / name / "sparse").mkdir()
    pairs = stats.scene_pairs(tmp_path, per_scene=5)
    assert sorted(p[0].name for p in pairs) == ["x.jpg", "y.jpg"]  # both, b skipped
    assert {p[0].parent for p in pairs} == {tmp_path / "a" / "images"}
    assert len(stats.scene_pairs(tmp_path, per_scene=1)) == 1


def test_a_photo_against_itself_keeps_more_confident_matches(
    pipeline_script, shared_data
):
    stats = pipeline_script("match_statistics")
    matcher = stats.make("shipped")
    same = (shared_data / FOUNTAIN, shared_data / FOUNTAIN)
    other = (shared_data / FOUNTAIN, shared_data / HERZ)
    a = stats.statistics(matcher, [same], size=(320, 240))
    b = stats.statistics(matcher, [other], size=(320, 240))
    for s in (a, b):
        above = list(s["per_pair_above"].values())
        assert above == sorted(above, reverse=True)  # counts fall with the threshold
        assert s["mutual_nn_per_pair"] >= above[0]
        q = s["confidence_q10_q50_q90"]
        assert 0 <= q[0] <= q[1] <= q[2] <= 1
    # 40 x 30 cells: nearly every cell matches itself, confidently
    assert a["mutual_nn_per_pair"] > 0.9 * 1200 and a["covisible_share"] > 0.9
    assert a["per_pair_above"]["0.5"] > 3 * b["per_pair_above"]["0.5"]
    assert a["confidence_q10_q50_q90"][1] > b["confidence_q10_q50_q90"][1]
