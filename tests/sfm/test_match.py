import cv2
import h5py
import numpy as np
import pytest

from oamatcher_sfm.baselines import SiftConfig, SiftMatcher
from oamatcher_sfm.cli import main
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.io import h5
from oamatcher_sfm.sfm.images import scan_images
from oamatcher_sfm.sfm.match import (
    _LRU,
    MatchConfig,
    MatchJob,
    MatchRunConfig,
    cache_friendly_order,
    match_folder,
    match_pairs,
    parse_shard,
    shard_from_env,
    shard_pairs,
)
from oamatcher_sfm.sfm.pairs import pairs_exhaustive, write_pairs


class Exploding:
    """A matcher that must not be called: every pair is already cached (it has
    the identity `signature` of the matcher that filled the cache)."""

    def __init__(self, signature: str):
        self.signature = lambda: signature

    def match(self, image0, image1):
        raise AssertionError("a cached pair was matched again")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("images")
    rng = np.random.default_rng(0)
    canvas = cv2.resize(
        rng.uniform(0, 255, (80, 110, 3)).astype(np.uint8), (440, 320), cv2.INTER_CUBIC
    )
    for k in range(4):
        cv2.imwrite(
            str(root / f"{k}.png"), canvas[8 * k : 8 * k + 240, 20 * k :][:, :320]
        )
    return root


def test_resume_skips_finished_pairs(folder, tmp_path):
    infos, _ = scan_images(folder, progress=False)
    by_name = {i.name: i for i in infos}
    pairs = pairs_exhaustive(sorted(by_name))
    raw = tmp_path / "raw.h5"
    sift = SiftMatcher()
    first = match_pairs(sift, by_name, pairs[:3], raw, MatchConfig(progress=False))
    assert (first.matched, first.skipped) == (3, 0)
    # An interrupted write: a group without the `complete` flag is redone.
    with h5py.File(raw, "a") as f:
        f.create_group(h5.raw_key(*pairs[3]))
    again = match_pairs(sift, by_name, pairs, raw, MatchConfig(progress=False))
    assert (again.matched, again.skipped, again.pairs) == (3, 3, 6)
    quiet = MatchConfig(progress=False)
    last = match_pairs(Exploding(sift.signature()), by_name, pairs, raw, quiet)
    assert (last.matched, last.skipped) == (0, 6)
    assert [p[:2] for p in h5.iter_raw(raw, pairs)] == pairs
    # Another matcher (another signature): every pair is matched again.
    other = Counting(sift)
    again = match_pairs(other, by_name, pairs, raw, MatchConfig(progress=False))
    assert (again.matched, again.skipped, other.calls) == (6, 0, 6)


def _truncate(path, keep=0.5):
    """What a full disk or a power cut leaves: the head of the file."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return data[: int(len(data) * keep)]


def test_an_unreadable_cache_is_moved_aside_and_matched_again(folder, tmp_path, caplog):
    infos, _ = scan_images(folder, progress=False)
    by_name = {i.name: i for i in infos}
    pairs = pairs_exhaustive(sorted(by_name))
    raw, sift, quiet = tmp_path / "raw.h5", SiftMatcher(), MatchConfig(progress=False)
    match_pairs(sift, by_name, pairs[:3], raw, quiet)
    head = _truncate(raw)
    stats = match_pairs(sift, by_name, pairs, raw, quiet)
    assert (stats.matched, stats.skipped) == (6, 0)
    assert [p[:2] for p in h5.iter_raw(raw, pairs)] == pairs
    aside = tmp_path / "raw.unreadable.h5"
    assert aside.read_bytes() == head  # kept as it was, for whoever wants it
    assert f"{raw} cannot be read" in caplog.text and str(aside) in caplog.text
    # Again: the first one set aside is not replaced.
    head2 = _truncate(raw, 0.3)
    assert match_pairs(sift, by_name, pairs, raw, quiet).matched == 6
    assert aside.read_bytes() == head
    assert (tmp_path / "raw.unreadable-2.h5").read_bytes() == head2
    # A readable cache is left where it is.
    assert match_pairs(sift, by_name, pairs, raw, quiet).skipped == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "raw.h5",
        "raw.unreadable-2.h5",
        "raw.unreadable.h5",
    ]


def test_an_unreadable_shard_is_moved_aside_and_named(folder, tmp_path):
    names = sorted(p.name for p in folder.glob("*.png"))
    pairs_path = write_pairs(tmp_path / "pairs.txt", pairs_exhaustive(names))
    out = tmp_path / "sharded"
    for i in range(2):
        match_folder(MatchJob(folder, pairs_path, out, (i, 2)), matcher=SiftMatcher())
    shard = out / "raw_matches.shard-1-of-2.h5"
    _truncate(shard)
    merge = MatchJob(folder, pairs_path, out, merge_shards=2)
    with pytest.raises(DataError, match=r"shard-1-of-2.h5 cannot be read.*--shard 1/2"):
        match_folder(merge)
    assert (out / "raw_matches.shard-1-of-2.unreadable.h5").exists()
    match_folder(MatchJob(folder, pairs_path, out, (1, 2)), matcher=SiftMatcher())
    assert match_folder(merge)["tracks"]["num_tracks"] > 100


class Counting:
    """SIFT under another identity, counting the pairs it matches."""

    def __init__(self, inner):
        self.inner, self.calls = inner, 0

    def signature(self) -> str:
        return "counting " + self.inner.signature()

    def match(self, image0, image1):
        self.calls += 1
        return self.inner.match(image0, image1)


def test_a_photo_replaced_in_place_rematches_only_its_pairs(folder, tmp_path):
    import shutil

    root = tmp_path / "images"
    shutil.copytree(folder, root)
    infos, _ = scan_images(root, progress=False)
    pairs = pairs_exhaustive(sorted(i.name for i in infos))
    raw, sift = tmp_path / "raw.h5", SiftMatcher()
    match_pairs(
        sift, {i.name: i for i in infos}, pairs, raw, MatchConfig(progress=False)
    )
    before = {p[:2]: p[2] for p in h5.iter_raw(raw, pairs)}
    # 1.png becomes another photo under the same name.
    image = cv2.imread(str(root / "1.png"))
    cv2.imwrite(str(root / "1.png"), np.ascontiguousarray(image[::-1, ::-1]))
    infos, _ = scan_images(root, progress=False)
    by_name = {i.name: i for i in infos}
    counting = Counting(sift)
    counting.signature = sift.signature  # the same matcher identity
    stats = match_pairs(counting, by_name, pairs, raw, MatchConfig(progress=False))
    assert (stats.matched, stats.skipped, counting.calls) == (3, 3, 3)
    digests = {i.name: i.digest for i in infos}
    after = {p[:2]: p[2] for p in h5.iter_raw(raw, pairs, digests)}
    assert sorted(after) == sorted(pairs)
    for a, b in pairs:
        changed = "1.png" in (a, b)
        assert changed != np.array_equal(before[(a, b)], after[(a, b)]), (a, b)
    # A folder of other photos with the same names: nothing old is used.
    for name in ("0.png", "2.png", "3.png"):
        image = cv2.imread(str(root / name))
        cv2.imwrite(str(root / name), np.ascontiguousarray(image[:, ::-1]))
    fresh = {i.name: i.digest for i in scan_images(root, progress=False)[0]}
    assert list(h5.iter_raw(raw, pairs, fresh)) == []


def test_pair_keys_do_not_collide(tmp_path):
    rng = np.random.default_rng(3)
    (tmp_path / "x").mkdir()
    for name in ("x/y.png", "x-y.png", "z.png"):
        cv2.imwrite(str(tmp_path / name), rng.integers(0, 255, (40, 60), np.uint8))
    pairs = [("x/y.png", "z.png"), ("x-y.png", "z.png")]
    raw = tmp_path / "raw.h5"
    with h5.open_raw(raw) as f:
        for k, (a, b) in enumerate(pairs):
            pts = np.full((k + 1, 2), float(k))
            h5.write_raw(f, a, b, pts, pts, np.ones(k + 1))
    got = {p[:2]: len(p[2]) for p in h5.iter_raw(raw, pairs)}
    assert got == {pairs[0]: 1, pairs[1]: 2}
    # hloc's matches.h5 cannot tell these two pairs apart: refused, naming both.
    with pytest.raises(DataError, match="x/y.png.*x-y.png"):
        h5.check_pair_keys(pairs)
    h5.check_pair_keys([("x/y.png", "z.png"), ("a b.png", "z.png")])


def test_shards_give_the_same_result(folder, tmp_path):
    names = sorted(p.name for p in folder.glob("*.png"))
    pairs_path = write_pairs(tmp_path / "pairs.txt", pairs_exhaustive(names))
    whole = match_folder(
        MatchJob(folder, pairs_path, tmp_path / "whole"), matcher=SiftMatcher()
    )
    for i in range(3):
        job = MatchJob(folder, pairs_path, tmp_path / "sharded", shard=(i, 3))
        match_folder(job, matcher=SiftMatcher())
    merged = match_folder(
        MatchJob(folder, pairs_path, tmp_path / "sharded", merge_shards=3)
    )
    assert whole["tracks"] == merged["tracks"] and whole["tracks"]["num_tracks"] > 100
    for name in names:
        k1, _ = h5.read_features(tmp_path / "whole" / "features.h5", name)
        k2, _ = h5.read_features(tmp_path / "sharded" / "features.h5", name)
        np.testing.assert_array_equal(k1, k2)


def test_a_merge_takes_each_pair_from_the_shard_of_its_block(folder, tmp_path):
    # The pairs file loses its last pair between shard runs: its 3rd pair moves
    # from block 0 to block 1, and shard 0 still holds it as first matched (at
    # --resize 160); the shards are rerun at 200. The merge takes each pair from
    # its block's shard, as a whole run at 200 matches them.
    names = sorted(p.name for p in folder.glob("*.png"))
    pairs = pairs_exhaustive(names)
    first = write_pairs(tmp_path / "first.txt", pairs)
    edited = write_pairs(tmp_path / "edited.txt", pairs[:-1])
    assert [len(shard_pairs(pairs[:-1], (i, 2))) for i in range(2)] == [2, 3]
    out = tmp_path / "s"
    for i in range(2):
        job = MatchJob(folder, first, out, (i, 2))
        match_folder(job, matcher=SiftMatcher(SiftConfig(resize_max=160)))
    now = SiftMatcher(SiftConfig(resize_max=200))
    for i in range(2):
        match_folder(MatchJob(folder, edited, out, (i, 2)), matcher=now)
    merged = match_folder(MatchJob(folder, edited, out, merge_shards=2))
    whole = match_folder(MatchJob(folder, edited, tmp_path / "whole"), matcher=now)
    assert merged["tracks"] == whole["tracks"] and whole["tracks"]["num_tracks"] > 100
    done = h5.raw_done(out / "raw_matches.h5")
    assert sorted(done) == sorted(h5.raw_key(a, b) for a, b in pairs[:-1])
    (signature,) = {sig for _, _, sig in done.values()}
    assert signature.startswith(now.signature())


def test_a_merge_of_shards_matched_with_other_settings_names_them(folder, tmp_path):
    # it said 'the shards [...] were matched with different matcher settings',
    # not which shard nor which setting
    names = sorted(p.name for p in folder.glob("*.png"))
    pairs_path = write_pairs(tmp_path / "pairs.txt", pairs_exhaustive(names))
    out = tmp_path / "s"
    for i, ratio in enumerate((0.8, 0.7)):
        sift = SiftMatcher(SiftConfig(resize_max=160, ratio=ratio))
        match_folder(MatchJob(folder, pairs_path, out, (i, 2)), matcher=sift)
    with pytest.raises(DataError) as err:
        match_folder(MatchJob(folder, pairs_path, out, merge_shards=2))
    assert str(err.value) == (
        f"{out / 'raw_matches.shard-1-of-2.h5'} was matched with ratio=0.7, "
        f"{out / 'raw_matches.shard-0-of-2.h5'} with ratio=0.8; match the shards "
        "again with the same options (`--shard i/n` each), then merge"
    )
    assert not (out / "raw_matches.h5").exists()


def test_a_merge_names_the_matching_options_it_does_not_use(folder, tmp_path, caplog):
    names = sorted(p.name for p in folder.glob("*.png"))
    pairs_path = write_pairs(tmp_path / "pairs.txt", pairs_exhaustive(names))
    sift = SiftMatcher(SiftConfig(resize_max=160))
    whole = match_folder(MatchJob(folder, pairs_path, tmp_path / "whole"), matcher=sift)
    for i in range(2):
        match_folder(MatchJob(folder, pairs_path, tmp_path / "s", (i, 2)), matcher=sift)
    merge = MatchJob(folder, pairs_path, tmp_path / "s", merge_shards=2)
    assert match_folder(merge)["tracks"] == whole["tracks"]
    assert "not used" not in caplog.text
    # matching options typed for a merge do nothing: one warning line names
    # them, also --max-matches typed with its default value (1024)
    args = ["match", "--images", str(folder), "--pairs-file", str(pairs_path)]
    args += ["--output", str(tmp_path / "s"), "--merge-shards", "2", "--no-progress"]
    typed = ["--weights", "other.pt", "--max-matches", "1024", "--precision", "fp32"]
    assert MatchRunConfig().max_matches == 1024
    assert main([*args, "--resize", "160"]) == 0
    assert "not used" not in caplog.text  # --resize: the merge checks it
    assert main([*args, *typed]) == 0
    warned = "--weights, --precision, --max-matches given here are not used"
    assert caplog.text.count(warned) == 1
    for name in names:
        k1, _ = h5.read_features(tmp_path / "whole" / "features.h5", name)
        k2, _ = h5.read_features(tmp_path / "s" / "features.h5", name)
        np.testing.assert_array_equal(k1, k2)


def test_a_merge_called_from_python_names_the_settings_it_does_not_use(
    folder, tmp_path, caplog
):
    # The Python API cannot tell a value typed from a default: it names the
    # matching settings away from MatchRunConfig's defaults, and a matcher given.
    names = sorted(p.name for p in folder.glob("*.png"))
    pairs_path = write_pairs(tmp_path / "pairs.txt", pairs_exhaustive(names))
    sift = SiftMatcher(SiftConfig(resize_max=160))
    for i in range(2):
        match_folder(MatchJob(folder, pairs_path, tmp_path / "s", (i, 2)), matcher=sift)
    merge = MatchJob(folder, pairs_path, tmp_path / "s", merge_shards=2)
    assert "not used" not in caplog.text
    other = MatchRunConfig(precision="fp32", max_matches=2048, resize_max=160)
    tracks = match_folder(merge, other)["tracks"]
    warned = "precision, max_matches of the MatchRunConfig given are not used"
    assert caplog.text.count(warned) == 1
    caplog.clear()
    assert match_folder(merge, matcher=sift)["tracks"] == tracks
    assert caplog.text.count("the matcher given is not used") == 1
    caplog.clear()
    assert match_folder(merge, MatchRunConfig(resize_max=160))["tracks"] == tracks
    assert "not used" not in caplog.text  # resize_max: the merge checks it


def test_shard_arguments(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "2")
    assert shard_from_env() == (2, 4)
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert shard_from_env() is None
    assert parse_shard("1/4") == (1, 4) and parse_shard(None) is None
    for bad in ("4/4", "x", "1/0", "-1/2"):
        with pytest.raises(DataError, match="i/n"):
            parse_shard(bad)
    pairs = [(str(k), "x") for k in range(10)]
    blocks = [shard_pairs(pairs, (i, 3)) for i in range(3)]
    assert sum(blocks, []) == pairs and [len(b) for b in blocks] == [3, 4, 3]


@pytest.mark.parametrize(("shard", "merge"), [((0, 2), 2), (None, 0), (None, -1)])
def test_merge_shards_needs_a_count_and_no_shard(tmp_path, shard, merge):
    pairs = write_pairs(tmp_path / "pairs.txt", [("a.png", "b.png")])
    job = MatchJob(tmp_path, pairs, tmp_path / "out", shard, merge)
    with pytest.raises(DataError, match=f"--merge-shards {merge} must be a count"):
        match_folder(job, matcher=object())
    assert not (tmp_path / "out").exists()


def _extractions(seq, size):
    calls = []
    lru = _LRU(calls.append, size)
    for a, b in seq:
        lru(a), lru(b)
    return len(calls)


def test_cache_friendly_order_saves_feature_extractions():
    names = [f"{k:02d}" for k in range(30)]
    pairs = pairs_exhaustive(names)
    order = cache_friendly_order(pairs, 6)
    assert sorted(order) == sorted(pairs) and len(order) == len(pairs)
    # 30 images, 435 pairs, 6 cached: the list order extracts 449 times, this
    # one 119 (each image at least once: 30)
    assert (_extractions(pairs, 6), _extractions(order, 6)) == (449, 119)
    assert _extractions(cache_friendly_order(pairs, 30), 30) == 30
    # a sequential list is already cache friendly and stays so
    seq = [(a, b) for i, a in enumerate(names) for b in names[i + 1 : i + 4]]
    assert _extractions(cache_friendly_order(seq, 6), 6) == 30


def test_lru_bounds_bytes_and_keeps_the_newest():
    lru = _LRU(lambda k: {"a": np.zeros(k, np.uint8)}, 10, max_bytes=100)
    for k in (40, 50, 30):
        lru(k)
    assert list(lru.items) == [50, 30]  # 120 bytes > 100: 40 dropped
    lru(500)  # larger than the bound alone: kept, every other dropped
    assert list(lru.items) == [500]


class FixedMatcher:
    """Keypoints a pixel or two apart from one pair to the next (the images' grey
    levels seed the jitter), from a matcher that resizes to 840."""

    class conf:  # noqa: N801 - stands in for a MatcherConfig
        resize_max = 840

    def signature(self) -> str:
        return "fixed"

    def match(self, image0, image1):
        rng = np.random.default_rng(0)
        h, w = image0.shape[:2]
        base = rng.uniform(5, [w - 5, h - 5], (3000, 2))
        jitter = np.random.default_rng([int(image0.mean()), int(image1.mean())])
        k0 = base + jitter.uniform(-1.2, 1.2, base.shape)
        k1 = base + jitter.uniform(-1.2, 1.2, base.shape)
        return {"keypoints0": k0, "keypoints1": k1, "confidence": np.ones(3000)}


def test_merged_shards_use_the_matching_scale_of_a_single_run(tmp_path):
    root = tmp_path / "images"
    root.mkdir()
    for k in range(3):
        cv2.imwrite(str(root / f"{k}.png"), np.full((900, 1200), 40 * k, np.uint8))
    pairs_path = write_pairs(
        tmp_path / "pairs.txt", pairs_exhaustive(["0.png", "1.png", "2.png"])
    )
    whole = match_folder(
        MatchJob(root, pairs_path, tmp_path / "whole"), matcher=FixedMatcher()
    )
    for i in range(2):
        job = MatchJob(root, pairs_path, tmp_path / "sharded", shard=f"{i}/2")
        match_folder(job, matcher=FixedMatcher())
    merged = match_folder(MatchJob(root, pairs_path, tmp_path / "sharded", None, 2))
    # A merge radius of 2 px instead of 2 * 1200 / 840 px gives other tracks.
    unscaled = match_folder(
        MatchJob(root, pairs_path, tmp_path / "unscaled"),
        matcher=SiftLike(FixedMatcher()),
    )
    assert whole["tracks"] == merged["tracks"]
    assert whole["tracks"] != unscaled["tracks"]


class FixedAt1200(FixedMatcher):
    class conf:  # noqa: N801 - stands in for a MatcherConfig
        resize_max = 1200


def test_merged_shards_use_the_size_they_were_matched_at(tmp_path):
    # shards matched at --resize 1200 were merged with the merge run's own
    # --resize (default 840): another merge radius than a single run's, silently
    from oamatcher_sfm.sfm.match import MatchRunConfig

    root = tmp_path / "images"
    root.mkdir()
    for k in range(3):
        cv2.imwrite(str(root / f"{k}.png"), np.full((1200, 1600), 40 * k, np.uint8))
    names = ["0.png", "1.png", "2.png"]
    pairs_path = write_pairs(tmp_path / "pairs.txt", pairs_exhaustive(names))
    whole = match_folder(
        MatchJob(root, pairs_path, tmp_path / "whole"), matcher=FixedAt1200()
    )
    out = tmp_path / "sharded"
    for i in range(2):
        match_folder(MatchJob(root, pairs_path, out, f"{i}/2"), matcher=FixedAt1200())
    merge = MatchJob(root, pairs_path, out, None, 2)
    at_840 = MatchRunConfig(resize_max=840)
    with pytest.raises(DataError) as e:
        match_folder(merge, at_840)
    assert str(e.value) == (
        f"{out / 'raw_matches.shard-0-of-2.h5'} was matched at --resize 1200, not "
        "at the --resize 840 of this merge; merge without --resize (the shards' "
        "size is used) or match the shards again at it"
    )
    assert not (out / "matches.h5").exists()
    assert match_folder(merge)["tracks"] == whole["tracks"]
    assert (
        match_folder(merge, MatchRunConfig(resize_max=1200))["tracks"]
        == (whole["tracks"])
    )
    h5.set_raw_resize(out / "raw_matches.shard-1-of-2.h5", 840)  # another size
    two = r"shard-1-of-2.h5 was matched at --resize 840 and .*0-of-2.h5 at --resize 12"
    with pytest.raises(DataError, match=two):
        match_folder(merge)


class SiftLike:
    """The same matches from a matcher that does not resize."""

    def __init__(self, inner):
        self.inner = inner

    def signature(self) -> str:
        return "fixed unscaled"

    def match(self, image0, image1):
        return self.inner.match(image0, image1)


class NoisyTruth:
    """A dense matcher whose matches are the true ones (the crops' offsets are
    known) plus about a pixel of noise in image 1, as a coarse-to-fine model's."""

    def __init__(self, offsets):
        self.offsets = offsets  # {image bytes: (x, y) of the crop in the canvas}
        self.rng = np.random.default_rng(5)

    def match(self, image0, image1):
        o0, o1 = (np.array(self.offsets[i.tobytes()]) for i in (image0, image1))
        xs, ys = np.meshgrid(np.arange(20, 300, 8.0) + 3.5, np.arange(20, 220, 8.0))
        k0 = np.stack([xs.ravel(), ys.ravel()], 1)
        k1 = k0 + o0 - o1
        ok = ((k1 > 20) & (k1 < [300, 220])).all(1)
        k0, k1 = k0[ok], k1[ok] + self.rng.normal(0, 0.8, (ok.sum(), 2))
        return {"keypoints0": k0, "keypoints1": k1, "confidence": np.ones(len(k0))}


def test_match_writes_refined_keypoints(folder, tmp_path):
    from dataclasses import replace

    from oamatcher_sfm.io.images import read_image
    from oamatcher_sfm.sfm.match import MatchRunConfig

    names = sorted(p.name for p in folder.glob("*.png"))
    offsets = {
        read_image(folder / n).tobytes(): (20 * k, 8 * k) for k, n in enumerate(names)
    }
    pairs_path = write_pairs(tmp_path / "pairs.txt", pairs_exhaustive(names))
    base = replace(MatchRunConfig(), progress=False)
    errors = {}
    for on in (False, True):
        conf = replace(
            base,
            refine=replace(base.refine, enabled=on),
            tracks=replace(base.tracks, enabled=on),
        )
        out = tmp_path / str(on)
        match_folder(MatchJob(folder, pairs_path, out), conf, NoisyTruth(offsets))
        err = []
        for a, b in pairs_exhaustive(names):
            m, _ = h5.read_matches(out / "matches.h5", a, b)
            ka, _ = h5.read_features(out / "features.h5", a)
            kb, _ = h5.read_features(out / "features.h5", b)
            shift = np.subtract(
                offsets_of(offsets, folder, a), offsets_of(offsets, folder, b)
            )
            err.append(np.linalg.norm(ka[m[:, 0]] + shift - kb[m[:, 1]], axis=1))
        errors[on] = float(np.median(np.concatenate(err)))
    assert errors[False] > 0.5
    assert errors[True] < 0.15


def _pair_keys(path):
    """The keys of the pairs of a matches.h5: the groups holding `matches0`."""
    keys = []
    with h5py.File(path) as f:
        f.visititems(lambda k, obj: keys.append(k) if "matches0" in obj else None)
    return sorted(keys)


def offsets_of(offsets, folder, name):
    from oamatcher_sfm.io.images import read_image

    return np.array(offsets[read_image(folder / name).tobytes()])


def test_match_refuses_a_folder_another_run_holds(tmp_path):
    from oamatcher_sfm.errors import DataError
    from oamatcher_sfm.sfm.match import MatchJob, match_folder
    from oamatcher_sfm.sfm.output import OutputLock

    out = tmp_path / "out"
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\n")
    with OutputLock(out), pytest.raises(DataError, match="in use by another run"):
        match_folder(MatchJob(tmp_path, pairs, out), matcher=object())
    # a shard takes only its own lock, so shards of one folder run side by side
    with OutputLock(out, ".oamatcher-sfm.shard0of2.lock"):
        with pytest.raises(DataError, match="in use by another run"):
            match_folder(MatchJob(tmp_path, pairs, out, (0, 2)), matcher=object())
        # shard 1 is let in: it gets as far as the images (missing here)
        with pytest.raises(DataError, match="has two usable images"):
            match_folder(MatchJob(tmp_path, pairs, out, (1, 2)), matcher=object())
    assert not list(out.glob("*.lock"))


def test_no_merge_while_a_shard_run_writes_its_cache(folder, tmp_path):
    from oamatcher_sfm.sfm.output import OutputLock

    pairs = write_pairs(tmp_path / "pairs.txt", pairs_exhaustive(["0.png", "1.png"]))
    out = tmp_path / "out"
    for i in range(2):
        match_folder(MatchJob(folder, pairs, out, (i, 2)), matcher=SiftMatcher())
    merge = MatchJob(folder, pairs, out, merge_shards=2)
    # shard 1 run again (say, its images changed): the merge would copy a cache
    # being rewritten; refused, naming that run
    with OutputLock(out, ".oamatcher-sfm.shard1of2.lock"):
        with pytest.raises(DataError, match=r"in use by another run \(pid \d+"):
            match_folder(merge)
    assert not (out / "raw_matches.h5").exists()
    assert match_folder(merge)["pairs"] == 1 and not list(out.glob(".*.lock"))


def test_pairs_of_an_image_with_itself_are_left_out(folder, tmp_path, caplog):
    pairs = [("0.png", "1.png"), ("2.png", "2.png"), ("1.png", "2.png")]
    pairs_path = write_pairs(tmp_path / "pairs.txt", pairs)
    out = tmp_path / "out"
    result = match_folder(MatchJob(folder, pairs_path, out), matcher=SiftMatcher())
    assert result["pairs"] == 2 and result["match"]["matched"] == 2
    assert "1 pairs of an image with itself" in caplog.text and "2.png" in caplog.text
    assert _pair_keys(out / "matches.h5") == ["0.png/1.png", "1.png/2.png"]


@pytest.mark.parametrize("text", ["", "# no pairs yet\n", "0.png 0.png\n"])
def test_a_pairs_file_of_no_pairs_is_refused(folder, tmp_path, text):
    (tmp_path / "pairs.txt").write_text(text)
    job = MatchJob(folder, tmp_path / "pairs.txt", tmp_path / "out")
    with pytest.raises(DataError, match=r"pairs.txt holds no pair of two images"):
        match_folder(job, matcher=SiftMatcher())
    assert not (tmp_path / "out" / "features.h5").exists()


def test_a_pairs_file_of_no_usable_images_is_refused(folder, tmp_path):
    # a wrong --images: the run wrote a features.h5 and a matches.h5 of nothing
    # and ended with status 0; hloc's import then found no pair in them
    pairs = write_pairs(tmp_path / "pairs.txt", [("0.png", "1.png")])
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    job = MatchJob(elsewhere, pairs, tmp_path / "out")
    with pytest.raises(DataError, match=r"none of the 1 pairs .* \(0.png: no such"):
        match_folder(job, matcher=SiftMatcher())
    assert not (tmp_path / "out" / "features.h5").exists()
    # a pair with one missing image among usable ones is still left out alone
    both = [("0.png", "1.png"), ("1.png", "gone.png")]
    pairs = write_pairs(tmp_path / "both.txt", both)
    job = MatchJob(folder, pairs, tmp_path / "out")
    result = match_folder(job, matcher=SiftMatcher())
    assert (result["match"]["matched"], result["match"]["missing"]) == (1, 1)
    assert _pair_keys(tmp_path / "out" / "matches.h5") == ["0.png/1.png"]


def test_a_shard_that_was_interrupted_is_not_merged(folder, tmp_path):
    names = sorted(p.name for p in folder.glob("*.png"))
    pairs = pairs_exhaustive(names)
    pairs_path = write_pairs(tmp_path / "pairs.txt", pairs)
    out = tmp_path / "sharded"
    for i in range(2):
        match_folder(MatchJob(folder, pairs_path, out, (i, 2)), matcher=SiftMatcher())
    with h5py.File(out / "raw_matches.shard-1-of-2.h5", "a") as f:
        del f[h5.raw_key(*pairs[-1])]  # the pair in progress when it stopped
    merge = MatchJob(folder, pairs_path, out, merge_shards=2)
    with pytest.raises(DataError, match=r"shard-1-of-2.h5 lacks 1 pairs.*--shard 1/2"):
        match_folder(merge)
    assert not (out / "matches.h5").exists()
    again = match_folder(
        MatchJob(folder, pairs_path, out, (1, 2)), matcher=SiftMatcher()
    )
    assert (again["match"]["matched"], again["match"]["skipped"]) == (1, 2)
    assert match_folder(merge)["tracks"]["num_tracks"] > 100
    assert len(_pair_keys(out / "matches.h5")) == len(pairs)


@pytest.mark.parametrize(
    ("name", "hint"),
    [
        ("./0.png", "write 0.png"),
        ("../images/0.png", "keep to the images"),
        ("{folder}/0.png", "write 0.png"),  # was 'keep to the images under it'
    ],
)
def test_a_pairs_file_names_each_image_one_way(folder, tmp_path, name, hint):
    # `./0.png` beside `0.png` is one file under two names: h5py stores both as
    # `0.png`, and the second features.h5 group would fail at the end of the run.
    name = name.format(folder=folder)
    pairs_path = tmp_path / "pairs.txt"
    pairs_path.write_text(f"0.png 1.png\n{name} 2.png\n")
    with pytest.raises(DataError, match=f"names the image '{name}'.*{hint}"):
        match_folder(MatchJob(folder, pairs_path, tmp_path / "out"), matcher=object())
    assert not (tmp_path / "out" / "raw_matches.h5").exists()


def test_features_of_another_tool_in_the_output_are_not_replaced(folder, tmp_path):
    pairs_path = write_pairs(tmp_path / "pairs.txt", [("0.png", "1.png")])
    out = tmp_path / "hloc"
    out.mkdir()
    h5.write_features(
        out / "features.h5", {"0.png": (np.ones((7, 2)), np.ones(7), (320, 240))}
    )
    before = (out / "features.h5").read_bytes()
    with pytest.raises(DataError, match="holds features.h5 without the raw_matches"):
        match_folder(MatchJob(folder, pairs_path, out), matcher=SiftMatcher())
    assert (out / "features.h5").read_bytes() == before
    # A run of this command is redone in place, its hloc files replaced.
    mine = tmp_path / "mine"
    match_folder(MatchJob(folder, pairs_path, mine), matcher=SiftMatcher())
    again = match_folder(MatchJob(folder, pairs_path, mine), matcher=SiftMatcher())
    assert again["match"]["skipped"] == 1
    with h5py.File(mine / "features.h5") as f:
        assert sorted(f) == ["0.png", "1.png"]


def test_repeats_of_a_pair_are_matched_once(folder, tmp_path, caplog):
    pairs_path = tmp_path / "pairs.txt"
    pairs_path.write_text("0.png 1.png\n1.png 0.png\n0.png 1.png\n1.png 2.png\n")
    out = tmp_path / "out"
    result = match_folder(MatchJob(folder, pairs_path, out), matcher=SiftMatcher())
    assert result["pairs"] == 2 and result["match"]["matched"] == 2
    assert "left out 2 repeats of a pair" in caplog.text
    assert _pair_keys(out / "matches.h5") == ["0.png/1.png", "1.png/2.png"]


def test_a_match_run_stopped_while_writing_keeps_the_hloc_files_whole(
    folder, tmp_path, monkeypatch
):
    pairs_path = write_pairs(tmp_path / "pairs.txt", [("0.png", "1.png")])
    out = tmp_path / "out"
    match_folder(MatchJob(folder, pairs_path, out), matcher=SiftMatcher())
    before = {n: (out / n).read_bytes() for n in ("features.h5", "matches.h5")}
    # a rerun with another pair list, Ctrl-C once features.h5 is written
    pairs_path = write_pairs(
        tmp_path / "pairs.txt", [("0.png", "1.png"), ("1.png", "2.png")]
    )

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(h5, "write_matches", interrupted)
    with pytest.raises(KeyboardInterrupt):
        match_folder(MatchJob(folder, pairs_path, out), matcher=SiftMatcher())
    assert {n: (out / n).read_bytes() for n in before} == before
    assert sorted(p.name for p in out.iterdir()) == [
        "features.h5",
        "matches.h5",
        "raw_matches.h5",
    ]
    monkeypatch.undo()
    again = match_folder(MatchJob(folder, pairs_path, out), matcher=SiftMatcher())
    assert again["match"]["skipped"] == 2  # both pairs were in the raw cache
    with h5py.File(out / "features.h5") as f:
        assert sorted(f) == ["0.png", "1.png", "2.png"]


def test_caches_of_16_bit_photos_by_the_older_reader_are_matched_again(tmp_path):
    # the raw cache was keyed on the files' bytes only: pairs of a 12-bit photo in
    # a 16-bit PNG, matched when it was read as 17 grey levels, were reused
    import hashlib

    rng = np.random.default_rng(1)
    canvas = cv2.resize(rng.integers(0, 256, (40, 60, 3), np.uint8), (330, 240))
    for k, name in enumerate(("a.png", "b.png", "c.png")):
        crop = canvas[:, 10 * k : 10 * k + 300]
        cv2.imwrite(
            str(tmp_path / name), crop.astype(np.uint16) * 16 if k == 2 else crop
        )
    infos = {i.name: i for i in scan_images(tmp_path, progress=False)[0]}
    pairs = pairs_exhaustive(sorted(infos))
    raw, sift = tmp_path / "raw.h5", SiftMatcher()
    match_pairs(sift, infos, pairs, raw, MatchConfig(progress=False))
    with h5py.File(raw, "a") as f:  # as the older reader keyed them
        for a, b in pairs:
            for attr, name in (("hash0", a), ("hash1", b)):
                data = (tmp_path / name).read_bytes()
                f[h5.raw_key(a, b)].attrs[attr] = hashlib.sha256(data).hexdigest()
    counting = Counting(sift)
    counting.signature = sift.signature  # the same matcher identity
    stats = match_pairs(counting, infos, pairs, raw, MatchConfig(progress=False))
    assert (stats.matched, stats.skipped, counting.calls) == (2, 1, 2)
    assert (
        len(list(h5.iter_raw(raw, pairs, {n: i.digest for n, i in infos.items()}))) == 3
    )
    again = match_pairs(
        Exploding(sift.signature()), infos, pairs, raw, MatchConfig(progress=False)
    )
    assert (again.matched, again.skipped) == (0, 3)
