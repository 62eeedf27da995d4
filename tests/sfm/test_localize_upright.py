"""localize --upright search: a matcher that only works with the database images
turned by 180 degrees still localizes the query, through the turn and back."""

import numpy as np
from test_localize import GeometricMatcher, _errors, scene  # noqa: F401

from oamatcher_sfm.sfm.localize import LocalizeConfig, Queries, localize
from oamatcher_sfm.sfm.upright import UprightConfig


class UpsideDownMatcher:
    """GeometricMatcher's matches only when the database image is turned by 180
    degrees (keypoints1 then in the turned frame); random matches otherwise.

    `extract` reads the image id painted at the top-left pixel of the unturned
    image and the turn from the corner it has moved to."""

    def __init__(self, geometric, size):
        self.geo, (self.w, self.h) = geometric, size
        self.rng = np.random.default_rng(0)
        self.turns_seen = []

    def extract(self, image):
        h, w = image.shape[:2]
        corners = [image[0, 0], image[0, w - 1], image[h - 1, w - 1], image[h - 1, 0]]
        k = next(i for i, c in enumerate(corners) if tuple(c) != (128, 128, 128))
        c = corners[k]
        return int(c[0]) + 256 * int(c[1]), k

    def match_features(self, query, db):
        self.turns_seen.append(db[1])
        if db[1] != 2:
            n = 120
            return {
                "keypoints0": self.rng.uniform(0, [self.w, self.h], (n, 2)),
                "keypoints1": self.rng.uniform(0, [self.w, self.h], (n, 2)),
                "confidence": np.ones(n),
            }
        out = dict(self.geo.match_features(query[0], db[0]))
        kd = np.asarray(out["keypoints1"])
        out["keypoints1"] = np.stack([self.w - 1 - kd[:, 0], self.h - 1 - kd[:, 1]], 1)
        return out


def _localize(fixture, mode):
    model, pose, camera, root, db = fixture
    matcher = UpsideDownMatcher(
        GeometricMatcher(model, pose, camera), (camera.width, camera.height)
    )
    upright = UprightConfig(mode=mode, min_inliers=50)
    conf = LocalizeConfig(upright=upright, progress=False)
    queries = Queries(["query.png"], root / "q", {"query.png": camera}, db)
    (res,) = localize(model, root / "db", queries, matcher, conf)
    return res, matcher, pose


def test_search_localizes_through_the_turn(scene):  # noqa: F811
    res, matcher, pose = _localize(scene, "search")
    assert res.pose is not None, res.reason
    rot, pos = _errors(res.pose, pose)
    assert rot < 0.1 and pos < 0.02, (rot, pos)
    # 7 database images as given, the first at the three turns (found: 2), the
    # other six at that turn only (the per-pair rule before: 7 + 7 * 3).
    assert set(matcher.turns_seen) == {0, 1, 2, 3}
    assert matcher.turns_seen == [0] * 7 + [1, 2, 3] + [2] * 6
    plain, matcher, _ = _localize(scene, "exif")
    assert plain.pose is None and set(matcher.turns_seen) == {0}


class OneBlindMatcher(GeometricMatcher):
    """GeometricMatcher with random matches for one database image; counts the
    pairs it matches."""

    def __init__(self, *args, blind):
        super().__init__(*args)
        self.blind, self.calls = blind, 0

    def match_features(self, query_id, db_id):
        self.calls += 1
        if db_id != self.blind:
            return super().match_features(query_id, db_id)
        n, size = 120, (self.camera.width, self.camera.height)
        return {
            "keypoints0": self.rng.uniform(0, size, (n, 2)),
            "keypoints1": self.rng.uniform(0, size, (n, 2)),
            "confidence": np.ones(n),
        }


def test_an_upright_query_is_not_searched_for_its_weak_pairs(scene):  # noqa: F811
    model, pose, camera, root, db = scene
    blind = sorted(model.reg_image_ids())[0]
    matcher = OneBlindMatcher(model, pose, camera, blind=blind)
    upright = UprightConfig(mode="search", min_inliers=50)
    conf = LocalizeConfig(upright=upright, progress=False)
    queries = Queries(["query.png"], root / "q", {"query.png": camera}, db)
    (res,) = localize(model, root / "db", queries, matcher, conf)
    assert res.pose is not None, res.reason
    assert matcher.calls == 7  # the other pairs verify: none tried turned


class RecordingMatcher(GeometricMatcher):
    """GeometricMatcher that records the masks `extract` is given."""

    def __init__(self, *args):
        super().__init__(*args)
        self.masks = {}

    def extract(self, image, mask=None):
        image_id = super().extract(image)
        self.masks[image_id] = None if mask is None else mask.copy()
        return image_id


def test_masks_reach_the_matcher(scene, tmp_path):  # noqa: F811
    import cv2

    model, pose, camera, root, db = scene
    w, h = camera.width, camera.height
    top = np.zeros((h, w), np.uint8)
    top[: h // 2] = 255
    for name in db["query.png"]:
        cv2.imwrite(str(tmp_path / f"{name}.png"), top)
    (tmp_path / "q").mkdir()
    cv2.imwrite(str(tmp_path / "q" / "query.png.png"), top[::-1])
    matcher = RecordingMatcher(model, pose, camera)
    masks = {"masks": tmp_path, "query_masks": tmp_path / "q"}
    conf = LocalizeConfig(**masks, progress=False)
    queries = Queries(["query.png"], root / "q", {"query.png": camera}, db)
    (res,) = localize(model, root / "db", queries, matcher, conf)
    assert res.pose is not None
    query_mask = matcher.masks.pop(4)
    assert query_mask[h - 1].all() and not query_mask[0].any()
    assert len(matcher.masks) == 7
    assert all(m[0].all() and not m[h - 1].any() for m in matcher.masks.values())
