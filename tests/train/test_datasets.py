"""Training datasets: MegaDepth scene-info pairs (real metadata, a tiny fake root)
and self-supervised homography pairs from the staged photos."""

from __future__ import annotations

import pickle

import cv2
import h5py
import numpy as np
import pytest
import torch

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.train.datasets.homography import (
    HomographyConfig,
    HomographyPairs,
    list_photos,
)
from oamatcher_sfm.train.datasets.megadepth import (
    MegaDepthConfig,
    MegaDepthPairs,
    scale_intrinsics,
)
from oamatcher_sfm.train.groundtruth import HomographyWarp, coarse_gt, warp_homography
from oamatcher_sfm.train.sampling import collate


def test_megadepth_real_scene_info_parses_and_names_missing_image(
    shared_data, tmp_path
):
    ds = MegaDepthPairs(shared_data / "megadepth1500_scene_info", root=tmp_path)
    assert len(ds) == 1500
    name, pair = ds.pairs[0]
    assert name == "0015_0.1_0.3" and pair.K0.shape == (3, 3)
    with pytest.raises(DataError) as err:
        ds[0]
    first = ds.pairs[ds.pair_of(0)][1].image0
    assert str(tmp_path / first) in str(err.value)
    assert "Undistorted_SfM" in str(err.value)


def _fake_megadepth(tmp_path):
    """Two 200x100 views of a plane at 5 m, camera 1 shifted 0.25 m right."""
    rng = np.random.default_rng(0)
    img = (rng.uniform(0, 255, (100, 200, 3))).astype(np.uint8)
    K = np.array([[100.0, 0, 99.5], [0, 100.0, 49.5], [0, 0, 1]])
    T1 = np.eye(4)
    T1[0, 3] = -0.25
    for k in range(2):
        (tmp_path / "img").mkdir(exist_ok=True)
        (tmp_path / "depth").mkdir(exist_ok=True)
        cv2.imwrite(str(tmp_path / f"img/{k}.png"), img)
        with h5py.File(tmp_path / f"depth/{k}.h5", "w") as f:
            f["depth"] = np.full((100, 200), 5.0, np.float32)
    info = {
        "image_paths": np.array(["img/0.png", "img/1.png"], dtype=object),
        "depth_paths": np.array(["depth/0.h5", "depth/1.h5"], dtype=object),
        "intrinsics": np.array([K, K], dtype=object),
        "poses": np.array([np.eye(4), T1], dtype=object),
        "pair_infos": [(np.array([0, 1]), 0.5, np.zeros(4))],
    }
    with open(tmp_path / "scene.npz", "wb") as f:
        pickle.dump(info, f, protocol=4)
    return K


def test_megadepth_fake_root_resize_pad_and_gt(tmp_path):
    K = _fake_megadepth(tmp_path)
    ds = MegaDepthPairs(tmp_path / "scene.npz", tmp_path, MegaDepthConfig(max_side=80))
    item = ds[0]
    assert item["image0"].shape == (1, 80, 80) and item["depth0"].shape == (80, 80)
    assert item["mask0"].shape == (10, 10)
    assert item["mask0"][:5].all() and not item["mask0"][5:].any()  # 40 rows of 80
    assert torch.allclose(item["depth0"][:40], torch.tensor(5.0))
    assert (item["depth0"][40:] == 0).all() and (item["image0"][0, 40:] == 0).all()
    assert np.allclose(item["K0"].numpy(), scale_intrinsics(K, 0.4, 0.4), atol=1e-5)
    assert np.isclose(item["K0"][0, 2].item(), (99.5 + 0.5) * 0.4 - 0.5)
    gt = coarse_gt(collate([item]))
    # shift = -f' tx / z = -40 * 0.25 / 5 = -2 px: 8j + 3.5 -> 8j + 1.5, cell j
    assert gt.i_ids.numel() == 50 and torch.equal(gt.i_ids, gt.j_ids)
    assert (gt.i_ids < 50).all()  # only the 5 unpadded rows
    assert torch.allclose(gt.w_pt0[0, 0], torch.tensor([1.5, 3.5]), atol=1e-4)


def test_megadepth_names_missing_depth(tmp_path):
    _fake_megadepth(tmp_path)
    (tmp_path / "depth/1.h5").unlink()
    ds = MegaDepthPairs(tmp_path / "scene.npz", tmp_path, MegaDepthConfig(max_side=80))
    with pytest.raises(DataError, match="depth/1.h5"):
        ds[0]


def test_megadepth_an_unreadable_depth_is_one_sentence_and_kept(tmp_path):
    # a `depth` group read as an empty array (cv2.resize's traceback next), and a
    # file of junk said no more than h5py's words
    _fake_megadepth(tmp_path)
    ds = MegaDepthPairs(tmp_path / "scene.npz", tmp_path, MegaDepthConfig(max_side=80))
    depth = tmp_path / "depth" / "1.h5"
    for junk in (b"", b"not an h5!", depth.read_bytes()[:800]):
        depth.write_bytes(junk)
        with pytest.raises(DataError, match=r"depth/1.h5 .*: fetch it again") as err:
            ds[0]
        assert "\n" not in str(err.value) and depth.read_bytes() == junk
    for bad in ({"depth/x": 1}, {"depth": np.ones(5)}):  # a group, 1-D
        with h5py.File(depth, "w") as f:
            f.update(bad)
        with pytest.raises(DataError, match="holds no 2-D dataset `depth`"):
            ds[0]


def test_homography_pairs_exact_gt_and_determinism(shared_data):
    photos = list_photos(shared_data / "train_photos", exclude="val")
    assert len(photos) == 400
    assert len(list_photos(shared_data / "train_photos", only="val")) == 100
    ds = HomographyPairs(photos, seed=3)
    a, b = ds[7], HomographyPairs(photos, seed=3)[7]
    assert torch.equal(a["image1"], b["image1"]) and torch.equal(
        a["H_0to1"], b["H_0to1"]
    )
    assert a["image0"].shape == (1, 240, 320) and a["image0"].dtype == torch.float32
    assert not torch.equal(ds[8]["image0"], a["image0"])
    # H_0to1 @ H_1to0 = identity, and points round-trip through both warps
    prod = a["H_0to1"].double() @ a["H_1to0"].double()
    assert torch.allclose(
        prod / prod[2, 2], torch.eye(3, dtype=torch.float64), atol=1e-5
    )
    pts = torch.tensor([[100.0, 80.0], [200.5, 150.25]])
    b = torch.zeros(2).long()
    w, _ = warp_homography(pts, b, HomographyWarp(a["H_0to1"][None], (240, 320)))
    back, _ = warp_homography(w, b, HomographyWarp(a["H_1to0"][None], (240, 320)))
    assert torch.allclose(back, pts, atol=1e-2)
    # exactness: image 1 sampled at the warp of image-0 pixels looks like image 0
    # (up to the photometric changes): high correlation on valid pixels
    H = a["H_0to1"].double().numpy()
    warped = cv2.warpPerspective(a["image0"][0].numpy(), H, (320, 240))
    ok = cv2.warpPerspective(a["valid0"].numpy().astype(np.uint8), H, (320, 240)) > 0
    ok &= a["valid1"].numpy()
    corr = np.corrcoef(warped[ok], a["image1"][0].numpy()[ok])[0, 1]
    assert ok.mean() > 0.2 and corr > 0.6
    gt = coarse_gt(collate([a]))
    assert gt.i_ids.numel() > 100


def test_synthetic_depth_pairs_gt_is_photo_consistent():
    from oamatcher_sfm.train.datasets.synthetic import (
        SyntheticConfig,
        SyntheticDepthPairs,
    )

    ds = SyntheticDepthPairs(SyntheticConfig(height=96, width=128), seed=2)
    item = ds[3]
    assert item["image0"].shape == (1, 96, 128) and item["depth0"].shape == (96, 128)
    assert torch.equal(ds[3]["image1"], item["image1"])  # deterministic
    gt = coarse_gt(collate([item]))
    assert gt.i_ids.numel() > 20
    # the GT warp of a cell centre lands on the same surface point: intensities of
    # image 0 at cell centres and of image 1 at their warps agree
    from oamatcher_sfm.train.groundtruth import cell_centres

    c = cell_centres(12, 16)[gt.i_ids]
    w = gt.w_pt0[0, gt.i_ids]
    img0, img1 = item["image0"][0].numpy(), item["image1"][0].numpy()
    a = img0[np.rint(c[:, 1]).long(), np.rint(c[:, 0]).long()]
    b = img1[
        np.rint(w[:, 1]).long().clamp(0, 95), np.rint(w[:, 0]).long().clamp(0, 127)
    ]
    assert np.corrcoef(a, b)[0, 1] > 0.7


def test_alternating_pairs_one_kind_per_batch():
    from oamatcher_sfm.train.datasets.synthetic import AlternatingPairs

    a = [("a", k) for k in range(100)]
    b = [("b", k) for k in range(100)]
    mixed = AlternatingPairs([a, b], batch_size=2)
    got = [mixed[n] for n in range(8)]
    assert got == [("a", 0), ("a", 1), ("b", 0), ("b", 1),
                   ("a", 2), ("a", 3), ("b", 2), ("b", 3)]  # fmt: skip


def test_homography_pairs_leave_out_unreadable_photos(shared_data, tmp_path, caplog):
    good = (shared_data / "train_photos" / "train" / "100075.jpg").read_bytes()
    (tmp_path / "a_truncated.jpg").write_bytes(good[:5000])
    (tmp_path / "b_text.jpg").write_text("not an image")
    (tmp_path / "c_good.jpg").write_bytes(good)
    photos = list_photos(tmp_path)
    ds = HomographyPairs(photos, HomographyConfig(height=64, width=64), seed=1)
    alone = HomographyPairs(photos[2:], HomographyConfig(height=64, width=64))
    # photos 0 and 1 cannot be read: each stands for the next readable one
    assert np.array_equal(ds._photo(0), alone._photo(0))
    assert np.array_equal(ds._photo(1), alone._photo(0))
    assert ds[0]["image0"].shape == (1, 64, 64)
    warned = " ".join(r.getMessage() for r in caplog.records)
    assert "a_truncated.jpg" in warned and "b_text.jpg" in warned
    with pytest.raises(DataError, match="no photo of the 2 from .* is readable"):
        HomographyPairs(photos[:2])[0]


def test_the_figures_of_a_reconstruct_output_are_not_photos(
    shared_data, tmp_path, caplog
):
    # `train --data` of a folder holding a `reconstruct --output` (or of that
    # output itself) trained on its model.png and pairs.png plots
    import pycolmap

    options = pycolmap.SyntheticDatasetOptions(num_frames_per_rig=2, num_points3D=20)
    run = tmp_path / "run"
    (run / "sparse" / "0").mkdir(parents=True)
    pycolmap.synthesize_dataset(options).write(str(run / "sparse" / "0"))
    for name in ("model.png", "pairs.png"):
        cv2.imwrite(str(run / name), np.full((64, 64, 3), 200, np.uint8))
    photo = tmp_path / "photo.jpg"
    photo.write_bytes((shared_data / "train_photos/train/100075.jpg").read_bytes())
    with caplog.at_level("WARNING"):
        assert list_photos(tmp_path) == [photo]
    assert "2 figure(s) that `oamatcher-sfm reconstruct` drew" in caplog.text
    with pytest.raises(DataError) as err:
        list_photos(run)
    assert str(err.value).endswith(
        "pass the folder of its photos as --data, or train on the reconstruction "
        f"with --preset colmap --data {run}."
    )
    (run / "sparse" / "0" / "cameras.bin").unlink()  # not a run: plain pictures
    assert list_photos(run) == [run / "model.png", run / "pairs.png"]


def test_homography_pairs_keep_a_bounded_photo_cache(tmp_path, monkeypatch):
    from oamatcher_sfm.train.datasets import homography

    rng = np.random.default_rng(0)
    for k in range(6):  # 120x160 gray: 19,200 bytes each once decoded
        texture = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
        big = cv2.resize(texture, (160, 120), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(tmp_path / f"p{k}.png"), big)
    photos = list_photos(tmp_path)
    cfg = HomographyConfig(height=64, width=64)
    unbounded = HomographyPairs(photos, cfg, seed=4)
    monkeypatch.setattr(homography, "PHOTO_CACHE_BYTES", 50_000)
    bounded = HomographyPairs(photos, cfg, seed=4)
    for n in range(12):
        a, b = unbounded[n], bounded[n]
        assert torch.equal(a["image0"], b["image0"])
        assert torch.equal(a["image1"], b["image1"])
    assert len(unbounded._cache.items) == 6  # every photo drawn in 12 pairs
    assert len(bounded._cache.items) == 2 and bounded._cache.total == 2 * 19_200
