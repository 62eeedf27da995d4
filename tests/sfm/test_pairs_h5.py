import h5py
import numpy as np
import pytest

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.io import h5
from oamatcher_sfm.sfm.pairs import (
    pairs_exhaustive,
    pairs_sequential,
    read_pairs,
    write_pairs,
)


def test_pairs_and_file_round_trip(tmp_path):
    names = ["a.jpg", "b.jpg", "c.jpg", "d.jpg"]
    assert len(pairs_exhaustive(names)) == 6
    assert pairs_sequential(names, 2) == [
        ("a.jpg", "b.jpg"),
        ("a.jpg", "c.jpg"),
        ("b.jpg", "c.jpg"),
        ("b.jpg", "d.jpg"),
        ("c.jpg", "d.jpg"),
    ]
    path = write_pairs(tmp_path / "pairs.txt", pairs_exhaustive(names))
    assert read_pairs(path) == pairs_exhaustive(names)
    (tmp_path / "bad.txt").write_text("a.jpg b.jpg\nc.jpg\n")
    with pytest.raises(DataError, match="line 2"):
        read_pairs(tmp_path / "bad.txt")
    with pytest.raises(DataError, match="does not exist"):
        read_pairs(tmp_path / "none.txt")


def test_names_to_pair_like_hloc():
    assert h5.names_to_pair("x/a.jpg", "y/b.jpg") == "x-a.jpg/y-b.jpg"
    assert h5.names_to_pair("x/a.jpg", "y/b.jpg", "_") == "x-a.jpg_y-b.jpg"


def test_matches_h5_keys_are_hlocs_and_older_files_are_read(tmp_path):
    # hloc writes, and looks a pair up first, as `name0/name1`, with
    # '/' in names written '-'; some of its code (localize_inloc) and scripts
    # index that key directly, which the flat `name0_name1` key failed
    m0 = np.array([2, -1, 0], np.int32)
    pairs = {
        ("x/a b.jpg", "y.jpg"): (m0, np.full(3, 0.25)),
        ("y.jpg", "z.jpg"): (m0, np.ones(3)),
    }
    h5.write_matches(tmp_path / "m.h5", pairs)
    with h5py.File(tmp_path / "m.h5") as f:
        assert f["x-a b.jpg/y.jpg/matches0"].dtype == np.int32
        np.testing.assert_array_equal(f["x-a b.jpg"]["y.jpg"]["matches0"], m0)
        assert f["y.jpg/z.jpg/matching_scores0"].dtype == np.float16
        assert sorted(f) == ["x-a b.jpg", "y.jpg"]
    idx, sc = h5.read_matches(tmp_path / "m.h5", "y.jpg", "x/a b.jpg")  # reversed
    np.testing.assert_array_equal(idx, [[2, 0], [0, 2]])
    np.testing.assert_allclose(sc, [0.25, 0.25])
    # a matches.h5 of hloc's older layout (and of this project's earlier runs)
    with h5py.File(tmp_path / "old.h5", "w") as f:
        f.create_group("x-a b.jpg_y.jpg").create_dataset("matches0", data=m0)
        f["x-a b.jpg_y.jpg"].create_dataset("matching_scores0", data=np.ones(3))
    idx, _ = h5.read_matches(tmp_path / "old.h5", "x/a b.jpg", "y.jpg")
    np.testing.assert_array_equal(idx, [[0, 2], [2, 0]])


def test_hloc_layout_round_trip(tmp_path):
    feats = {"x/a.jpg": (np.array([[1.0, 2.0], [3.0, 4.0]]), np.ones(2), (10, 20))}
    h5.write_features(tmp_path / "f.h5", feats)
    k, s = h5.read_features(tmp_path / "f.h5", "x/a.jpg")
    assert k.dtype == np.float32 and k.shape == (2, 2)
    m0 = np.array([1, -1, 0], np.int32)
    h5.write_matches(tmp_path / "m.h5", {("x/a.jpg", "b"): (m0, np.ones(3) * 0.5)})
    idx, sc = h5.read_matches(tmp_path / "m.h5", "b", "x/a.jpg")  # reversed order
    np.testing.assert_array_equal(idx, [[1, 0], [0, 2]])
    np.testing.assert_allclose(sc, [0.5, 0.5])


def test_shards_merge_deterministically(tmp_path):
    rng = np.random.default_rng(0)
    data = {(f"i{k}", f"i{k + 1}"): rng.normal(size=(5, 2)) for k in range(6)}
    shards = []
    for s in range(2):
        path = tmp_path / f"raw.shard{s}.h5"
        with h5.open_raw(path, "sig") as f:
            for n, ((a, b), k) in enumerate(reversed(data.items())):
                if n % 2 == s:
                    h5.write_raw(f, a, b, k, k + 1, np.ones(5))
        shards.append(path)
    out1 = h5.merge_raw_shards(shards, tmp_path / "m1.h5")
    out2 = h5.merge_raw_shards(shards[::-1], tmp_path / "m2.h5")
    r1, r2 = list(h5.iter_raw(out1)), list(h5.iter_raw(out2))
    assert [x[:2] for x in r1] == sorted(data) == [x[:2] for x in r2]
    for x in r1:
        np.testing.assert_allclose(x[2], data[x[:2]].astype(np.float32))
    assert set(h5.raw_done(out1)) == {h5.raw_key(a, b) for a, b in data}
    with pytest.raises(DataError, match="other matcher settings"):
        h5.open_raw(out1, "other")


def test_names_with_spaces_hash_and_unicode_round_trip(tmp_path):
    names = ["a b.jpg", "#1.jpg", "x#y.jpg", "dir one/é ü.png", "it's.jpg", "plain.jpg"]
    pairs = pairs_exhaustive(names)
    path = write_pairs(tmp_path / "pairs.txt", pairs)
    assert read_pairs(path) == pairs
    # Plain names stay in hloc's format, readable by any hloc tool.
    assert "plain.jpg" in path.read_text().splitlines()[-1].split()
    (tmp_path / "hloc.txt").write_text("a.jpg b.jpg  # a comment\n\n# c.jpg d.jpg\n")
    assert read_pairs(tmp_path / "hloc.txt") == [("a.jpg", "b.jpg")]
    (tmp_path / "bad.txt").write_text('"a b.jpg c.jpg\n')
    with pytest.raises(DataError, match="line 1"):
        read_pairs(tmp_path / "bad.txt")


def test_a_pairs_file_that_is_a_folder_or_missing_is_named_so(tmp_path):
    with pytest.raises(DataError, match=r"pairs file .* is a folder; write one"):
        read_pairs(tmp_path)
    with pytest.raises(DataError, match=r"pairs file .*none.txt does not exist"):
        read_pairs(tmp_path / "none.txt")


def test_a_name_with_a_line_break_is_refused_not_written_unreadable(tmp_path):
    path = tmp_path / "pairs.txt"
    with pytest.raises(DataError, match=r"'b\\nc.jpg' holds a line break"):
        write_pairs(path, [("a.jpg", "b\nc.jpg")])
    assert not path.exists()


def _disk_with(monkeypatch, free: int) -> None:
    """The disk of every h5 file written has `free` bytes left."""
    import shutil

    usage = shutil.disk_usage("/")
    monkeypatch.setattr(h5.shutil, "disk_usage", lambda _: usage._replace(free=free))


def test_a_cache_on_a_full_disk_stops_whole_and_the_rerun_resumes(
    tmp_path, monkeypatch
):
    # HDF5 out of space mid-write ended the process (a segfault in flush): no
    # sentence, no summary, the lock left
    from types import SimpleNamespace

    from oamatcher_sfm.errors import DiskFullError
    from oamatcher_sfm.eval.export import MatchCache

    raw, k = tmp_path / "raw_matches.h5", np.zeros((1000, 2))  # 20 kB a pair
    with h5.open_raw(raw, "sig") as f:
        h5.write_raw(f, "a", "b", k, k, np.ones(1000))
        with monkeypatch.context() as full:
            _disk_with(full, h5.MIN_FREE_BYTES + 19_999)
            with pytest.raises(DiskFullError, match=f"disk is full: {raw} could"):
                h5.write_raw(f, "b", "c", k, k, np.ones(1000))
            _disk_with(full, h5.MIN_FREE_BYTES - 1)
            with pytest.raises(DiskFullError, match="raw_matches.h5 could not"):
                h5.open_raw(raw, "sig")
    assert set(h5.raw_done(raw)) == {h5.raw_key("a", "b")}  # b c: never begun
    with h5.open_raw(raw, "sig") as f:  # space freed: the rerun goes on
        h5.write_raw(f, "b", "c", k, k, np.ones(1000))
    assert len(h5.raw_done(raw)) == 2
    # hloc's files: the old pair is kept whole, no partial file left
    merged = SimpleNamespace(
        keypoints={"a": k, "b": k}, scores={"a": np.ones(1000), "b": np.ones(1000)}
    )
    merged.matches = {("a", "b"): (np.array([[0, 1]]), np.ones(1))}
    sizes = {"a": (640, 480), "b": (640, 480)}
    h5.write_hloc(tmp_path, merged, sizes)
    before = {n: (tmp_path / n).read_bytes() for n in ("features.h5", "matches.h5")}
    with monkeypatch.context() as full:
        _disk_with(full, h5.MIN_FREE_BYTES + 10_000)  # 2000 keypoints: 24 kB
        with pytest.raises(DiskFullError, match="features.h5 could not be written"):
            h5.write_hloc(tmp_path, merged, sizes)
        with MatchCache(tmp_path / "eval" / "matches.h5", "sig") as cache:
            result = {"keypoints0": k, "keypoints1": k, "scores": np.ones(1000)}
            with pytest.raises(DiskFullError, match="eval/matches.h5 could not"):
                cache.write("a_b", result | {"time_s": 1, "size0": (4, 3)})
            assert "a_b" not in cache
    assert {n: (tmp_path / n).read_bytes() for n in before} == before
    assert not list(tmp_path.glob(".*partial"))


def test_free_space_is_judged_only_where_the_disk_reports_a_size(tmp_path, monkeypatch):
    # some FUSE mounts report 0 bytes of 0: check_space refused every run there;
    # a cache in a folder not made yet raised FileNotFoundError
    import shutil

    usage = shutil.disk_usage("/")
    monkeypatch.setattr(
        h5.shutil, "disk_usage", lambda _: usage._replace(total=0, used=0, free=0)
    )
    h5.check_space(tmp_path / "raw_matches.h5", 10**6)  # no size: not judged
    monkeypatch.setattr(h5.shutil, "disk_usage", shutil.disk_usage)
    h5.check_space(tmp_path / "not" / "made" / "raw_matches.h5")
