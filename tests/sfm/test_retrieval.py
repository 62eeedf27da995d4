"""Retrieval on real photos: overlapping images first, other scenes last."""

import os
from dataclasses import replace

import numpy as np
import pytest
import torch

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.sfm.retrieval import (
    ImageSet,
    RetrievalConfig,
    backbone_descriptor,
    gist_descriptor,
    rank_by_descriptors,
    rank_images,
    recall_at_k,
)


@pytest.fixture(scope="module")
def mixed(shared_data, tmp_path_factory):
    """Fountain's even frames, all of Herz-Jesus and Sacre-Coeur as the database;
    fountain's odd frames (never indexed) as queries."""
    root = tmp_path_factory.mktemp("mixed")
    sources = {
        "fountain": shared_data / "strecha/fountain-P11/images",
        "herz": shared_data / "strecha/Herz-Jesus-P8/images",
        "sacre": shared_data / "sfm/sacre_coeur/images",
    }
    db, queries = [], []
    for scene, src in sources.items():
        (root / scene).mkdir()
        for i, path in enumerate(sorted(src.iterdir())):
            os.symlink(path, root / scene / path.name)
            name = f"{scene}/{path.name}"
            (queries if scene == "fountain" and i % 2 else db).append(name)
    return root, db, queries


def _neighbours(query: str) -> set[str]:
    i = int(query.split("/")[1][:4])
    return {f"fountain/{i - 1:04d}.jpg", f"fountain/{i + 1:04d}.jpg"}


def test_vocab_tree_ranks_sequence_neighbours_first(mixed):
    root, db, queries = mixed
    conf = RetrievalConfig(method="vocab_tree", resize_max=640, max_features=1024)
    ranking = rank_images(ImageSet(root, db), ImageSet(root, queries), conf)
    assert set(ranking) == set(queries)
    for q in queries:
        assert len(ranking[q]) == len(db) and q not in ranking[q]
        # The two frames beside the query (GT angle < 20 deg) come first.
        assert set(ranking[q][:2]) == _neighbours(q), (q, ranking[q][:3])
        # The scene fills the head of the ranking (fountain has 6 database
        # frames). Not the whole top 3: the tree differs between machines, and
        # on an AVX-512 CPU (not on the AVX2 one) a Sacre-Coeur photo ranks third
        # for the last frame, whose third-nearest frame is 3 frames away.
        top = [d for d in ranking[q][:5] if d.startswith("fountain/")]
        assert len(top) >= 3, ranking[q]


def test_vocab_tree_depth_is_the_head_of_the_full_ranking(mixed):
    # One seeded vocabulary: the ranking of a shallower request is the head of
    # the full one (which the test above checks), every query filled.
    root, db, queries = mixed
    conf = RetrievalConfig(method="vocab_tree", resize_max=640, max_features=1024)
    full = rank_images(ImageSet(root, db), ImageSet(root, queries), conf)
    top = rank_images(
        ImageSet(root, db), ImageSet(root, queries), replace(conf, depth=3)
    )
    assert top == {q: full[q][:3] for q in queries}


def test_vocab_tree_reruns_rank_the_same(shared_data, tmp_path):
    # A user rerunning `pairs --method retrieval` gets the same pairs file (and
    # so the raw-match cache's pairs): the vocabulary's k-means and the query
    # give the same ranking in the same order, near-ties included. 18 photos of
    # two scenes at 320 px; with two threads, reruns ordered 17 of the 18
    # rankings differently.
    for scene in ("sfm/sacre_coeur/images", "strecha/Herz-Jesus-P8/images"):
        for path in sorted((shared_data / scene).iterdir()):
            os.symlink(path, tmp_path / path.name)
    names = sorted(p.name for p in tmp_path.iterdir())
    conf = RetrievalConfig(resize_max=320, max_features=512)
    first = rank_images(ImageSet(tmp_path, names), conf=conf)
    assert len(first) == 18 and all(len(r) == 17 for r in first.values())
    assert rank_images(ImageSet(tmp_path, names), conf=conf) == first


def test_gist_top1_is_a_neighbour(mixed):
    root, db, queries = mixed
    gist = RetrievalConfig(method="gist")
    ranking = rank_images(ImageSet(root, db), ImageSet(root, queries), gist)
    for q in queries:
        assert ranking[q][0] in _neighbours(q), (q, ranking[q][:3])


def test_rank_by_descriptors_centres_and_excludes_self():
    # a = (10, 1, 0, 0), b = (10, 0, 1, 0), c = (10, .9, 0, 1); after centring on
    # the mean, cos(a, b) = -0.59, cos(a, c) = -0.03, cos(b, c) = -0.79.
    desc = np.array([[10, 1, 0, 0], [10, 0, 1, 0], [10, 0.9, 0, 1]], float)
    names = ["a", "b", "c"]
    ranking = rank_by_descriptors(desc, names, desc, names)
    assert ranking == {"a": ["c", "b"], "b": ["a", "c"], "c": ["a", "b"]}


def test_rank_by_descriptors_depth_and_blocks_keep_the_full_order(monkeypatch):
    from oamatcher_sfm.sfm import retrieval

    # Queries a few at a time; every ranking below takes the same products.
    monkeypatch.setattr(retrieval, "RANK_BLOCK", 7)
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(40, 6)).astype(np.float32)
    desc[10:20] = desc[0]  # ten exact ties with image 0: broken by database order
    names = [f"i{j:02d}" for j in range(40)]
    full = rank_by_descriptors(desc, names, desc, names)
    assert full["i00"][:10] == names[10:20]  # its copies, before everything else
    assert all(len(r) == 39 and q not in r for q, r in full.items())
    for depth in (0, 1, 5, 12, 39, 100):
        top = rank_by_descriptors(desc, names, desc, names, depth=depth)
        assert top == {q: r[:depth] for q, r in full.items()}
    q = rng.normal(size=(3, 6)).astype(np.float32)
    q[0] = desc[0]  # a query of its own, named like a database image
    others = rank_by_descriptors(desc, names, q, names[:3], exclude_self=False)
    assert others["i00"][:11] == ["i00"] + names[10:20]
    top = rank_by_descriptors(desc, names, q, names[:3], False, depth=4)
    assert top == {k: r[:4] for k, r in others.items()}


def test_recall_at_k_hand_computed():
    ranking = {"q1": ["a", "b", "c"], "q2": ["c", "a", "b"], "q3": ["a"]}
    relevant = {"q1": {"b", "c"}, "q2": {"a"}, "q3": set()}
    out = recall_at_k(ranking, relevant, ks=(1, 2))
    assert out["num_queries"] == 2  # q3 has nothing relevant
    assert out["recall@1"] == pytest.approx((0 + 0) / 2)
    assert out["recall@2"] == pytest.approx((1 / 2 + 1 / 1) / 2)
    # AP(q1) = (1/2 + 2/3) / 2, AP(q2) = 1/2
    assert out["mAP"] == pytest.approx(((1 / 2 + 2 / 3) / 2 + 1 / 2) / 2)


def test_global_descriptors_are_unit_vectors():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (90, 130, 3), dtype=np.uint8)
    g = gist_descriptor(image)
    assert g.shape == (8 * 20 + 48,) and np.linalg.norm(g) == pytest.approx(1, 1e-5)
    coarse = torch.randn(1, 6, 8, 16)  # Matcher.extract: (1, h, w, C)
    mask = torch.ones(1, 6, 8, dtype=torch.bool)
    mask[:, :, 6:] = False  # padding columns
    b = backbone_descriptor({"coarse": coarse, "mask": mask})
    assert b.shape == (32,) and np.linalg.norm(b) == pytest.approx(1, 1e-5)
    coarse[:, :, 6:] = 100.0  # padding does not count
    np.testing.assert_allclose(backbone_descriptor({"coarse": coarse, "mask": mask}), b)
    with pytest.raises(DataError, match="keys"):
        backbone_descriptor({"other": torch.zeros(1, 2, 2, 2)})


@pytest.mark.parametrize("method", ["gist", "vocab_tree"])
def test_unreadable_images_are_skipped_not_fatal(shared_data, tmp_path, caplog, method):
    src = sorted((shared_data / "strecha/fountain-P11/images").iterdir())[:3]
    for path in src:
        os.symlink(path, tmp_path / path.name)
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    names = sorted(p.name for p in tmp_path.iterdir())
    conf = RetrievalConfig(method=method, resize_max=320, max_features=512)
    ranking = rank_images(ImageSet(tmp_path, names), conf=conf)
    assert ranking["broken.jpg"] == []  # it retrieves nothing ...
    good = [p.name for p in src]
    for q in good:  # ... and nothing retrieves it
        assert sorted(ranking[q]) == sorted(set(good) - {q})
    assert "retrieval skips broken.jpg" in caplog.text
    with pytest.raises(DataError, match="no readable database images"):
        rank_images(ImageSet(tmp_path, ["broken.jpg"]), conf=conf)


def test_unknown_method_and_empty_database(tmp_path):
    with pytest.raises(DataError, match="unknown retrieval method"):
        netvlad = RetrievalConfig(method="netvlad")
        rank_images(ImageSet(tmp_path, ["a.jpg"]), conf=netvlad)
    with pytest.raises(DataError, match="no database images"):
        rank_images(ImageSet(tmp_path, []))
    # flat grey photos: no SIFT feature to train the vocabulary on
    import cv2

    for name in "ab":
        cv2.imwrite(str(tmp_path / f"{name}.png"), np.full((64, 64, 3), 128, np.uint8))
    with pytest.raises(DataError, match="hold 0 SIFT features, too few"):
        rank_images(ImageSet(tmp_path, ["a.png", "b.png"]))


def test_the_vocabulary_trains_on_a_bounded_seeded_subset(monkeypatch, tmp_path):
    import pycolmap

    from oamatcher_sfm.sfm import retrieval

    rng = np.random.default_rng(0)
    desc = rng.integers(0, 255, (1000, 128), dtype=np.uint8)
    sizes = [300, 0, 450, 250]  # one image without features
    database = pycolmap.Database.open(str(tmp_path / "r.db"))
    cam = pycolmap.Camera.create_from_model_id(
        0, pycolmap.CameraModelId.PINHOLE, 1.0, 1, 1
    )
    cam_id, counts, start = database.write_camera(cam), {}, 0
    for k, n in enumerate(sizes):
        image_id = database.write_image(pycolmap.Image(name=f"{k}", camera_id=cam_id))
        part = pycolmap.FeatureDescriptors(
            pycolmap.FeatureExtractorType.SIFT, desc[start : start + n]
        )
        database.write_descriptors(image_id, part)
        counts[image_id], start = n, start + n
    # Under the bound: all of them, in image order.
    np.testing.assert_array_equal(retrieval._training_set(database, counts), desc)
    monkeypatch.setattr(retrieval, "VOCAB_TRAINING", 100)
    rows = retrieval._training_rows(1000)
    np.testing.assert_array_equal(rows, retrieval._training_rows(1000))  # seeded
    assert len(set(rows.tolist())) == 100 and rows.min() >= 0 and rows.max() < 1000
    # Read back image by image: the same rows of the whole collection.
    np.testing.assert_array_equal(retrieval._training_set(database, counts), desc[rows])
    database.close()


def test_vocab_tree_on_a_few_images_prints_no_faiss_warning(shared_data, capfd):
    # 4 images of 1024 features: k-means gets fewer than the 39 descriptors a
    # word faiss asks for, and its "WARNING clustering" lines are left out.
    root = shared_data / "strecha/fountain-P11/images"
    names = sorted(p.name for p in root.iterdir())[:4]
    conf = RetrievalConfig(method="vocab_tree", resize_max=320, max_features=1024)
    ranking = rank_images(ImageSet(root, names), conf=conf)
    err = capfd.readouterr().err
    assert "WARNING clustering" not in err, err
    # Still a ranking of the other three for each (its order is checked on the
    # larger set above).
    assert {q: sorted(r) for q, r in ranking.items()} == {
        q: sorted(set(names) - {q}) for q in names
    }


def test_a_stored_ranking_is_reused_until_what_it_ranks_changes(
    shared_data, tmp_path, monkeypatch
):
    import shutil

    from oamatcher_sfm.sfm import retrieval

    src = sorted((shared_data / "strecha/fountain-P11/images").iterdir())[:5]
    for path in src:
        shutil.copy(path, tmp_path / path.name)
    names = [p.name for p in src]
    db, queries = ImageSet(tmp_path, names[:4]), ImageSet(tmp_path, names[4:])
    gist, store = RetrievalConfig(method="gist"), tmp_path / "out" / "ranking.json"
    calls = []
    monkeypatch.setattr(
        retrieval,
        "rank_images",
        lambda *args, **kw: calls.append(args) or rank_images(*args, **kw),
    )
    first = retrieval.stored_ranking(store, db, queries, gist)
    assert first == rank_images(db, queries, gist) and len(calls) == 1
    assert first["0004.jpg"][0] == "0003.jpg"  # its neighbour in the sequence
    # a rerun reads it back, even when the file has other bytes
    assert retrieval.stored_ranking(store, db, queries, gist) == first
    assert len(calls) == 1
    # another option, another query image or another database: ranked again
    retrieval.stored_ranking(store, db, queries, replace(gist, resize_max=640))
    assert len(calls) == 2
    shutil.copy(src[0], tmp_path / names[4])  # the query is now a copy of 0000
    again = retrieval.stored_ranking(store, db, queries, gist)
    assert len(calls) == 3 and again["0004.jpg"][0] == "0000.jpg"
    assert retrieval.stored_ranking(store, db, queries, gist) == again
    assert len(calls) == 3
    other_db = ImageSet(tmp_path, names[:3])
    fewer = retrieval.stored_ranking(store, other_db, queries, gist)
    assert sorted(fewer["0004.jpg"]) == ["0000.jpg", "0001.jpg", "0002.jpg"]
    # a file cut short is ranked again, not an error
    store.write_text(store.read_text()[:20])
    assert retrieval.stored_ranking(store, db, queries, gist) == again
    assert len(calls) == 5
