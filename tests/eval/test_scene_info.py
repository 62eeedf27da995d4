"""The scene-info loader on the real LoFTR MegaDepth-1500 and staged files."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from oamatcher_sfm.data.scene_info import load_scene_info, load_scene_infos
from oamatcher_sfm.errors import DataError


def test_megadepth1500_files(shared_data):
    infos = load_scene_infos(shared_data / "megadepth1500_scene_info")
    assert [i.name for i in infos] == [
        "0015_0.1_0.3",
        "0015_0.3_0.5",
        "0022_0.1_0.3",
        "0022_0.3_0.5",
        "0022_0.5_0.7",
    ]
    assert sum(len(i) for i in infos) == 1500
    pair = infos[0].pair(0)
    assert (pair.index0, pair.index1) == (580, 1398)
    assert pair.image0 == "Undistorted_SfM/0015/images/2248320068_7553a48263_o.jpg"
    assert pair.depth0.endswith(".h5")
    assert pair.overlap == pytest.approx(0.2325796031)
    assert pair.K0.shape == (3, 3) and pair.K0[2, 2] == 1.0
    # The bin of each file holds: 0.1 < overlap <= 0.3 for the first file.
    overlaps = [p.overlap for p in infos[0].pairs()]
    assert 0.1 <= min(overlaps) and max(overlaps) <= 0.3
    assert len(infos[0].pairs(min_overlap=0.2)) < 300


def test_relative_pose_matches_pairs_txt(shared_data):
    folder = shared_data / "pose" / "scannet_sample"
    info = load_scene_info(folder / "scene_info.npz")
    assert info.name == "scannet_sample" and len(info) == 15
    lines = (folder / "pairs.txt").read_text().splitlines()
    for pair, line in zip(info.pairs(), lines, strict=True):
        fields = line.split()
        assert [pair.image0, pair.image1] == fields[:2]
        np.testing.assert_allclose(pair.K0.ravel(), np.float64(fields[2:11]))
        T = np.float64(fields[20:36]).reshape(4, 4)
        np.testing.assert_allclose(pair.T_0to1, T, atol=1e-8)
        np.testing.assert_allclose(pair.T_1to0 @ pair.T_0to1, np.eye(4), atol=1e-9)


def test_strecha_scene_info(shared_data):
    info = load_scene_info(shared_data / "strecha" / "fountain-P11" / "scene_info.npz")
    assert info.name == "fountain-P11" and len(info) == 41
    pair = info.pair(0)
    assert pair.image0 == "images/0000.jpg" and pair.depth0 is None
    R = pair.T_0to1[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_bad_files_raise_data_error(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        load_scene_info(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a pickle")
    with pytest.raises(DataError, match="cannot read"):
        load_scene_info(bad)
    wrong = tmp_path / "wrong.npz"
    wrong.write_bytes(pickle.dumps({"image_paths": []}))
    with pytest.raises(DataError, match=r"lacks the keys .* \(it holds image_paths\)"):
        load_scene_info(wrong)
    # LoFTR's ScanNet-1500 test.npz: a list of pairs, named as such
    scannet = tmp_path / "test.npz"
    np.savez(scannet, name=np.array([[711, 0, 1680, 1995]]), rel_pose=np.eye(4)[:3])
    with pytest.raises(DataError, match="it is LoFTR's ScanNet-1500 pair list") as err:
        load_scene_info(scannet)
    assert "(it holds name, rel_pose)" in str(err.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="no scene-info"):
        load_scene_infos(empty)


def test_missing_entry_of_a_used_image(tmp_path):
    raw = {
        "image_paths": np.array(["a.jpg", None], dtype=object),
        "depth_paths": np.array([None, None], dtype=object),
        "intrinsics": np.array([np.eye(3), np.eye(3)], dtype=object),
        "poses": np.array([np.eye(4), np.eye(4)], dtype=object),
        "pair_infos": [(np.array([0, 1]), 0.5, np.zeros(4))],
    }
    path = tmp_path / "scene.npz"
    path.write_bytes(pickle.dumps(raw, protocol=4))
    info = load_scene_info(path)
    with pytest.raises(DataError, match="image_paths\\[1\\] is missing"):
        info.pairs()


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("image_paths", 5),
        ("pair_infos", 5),
        ("intrinsics", np.array(["K", "K"], dtype=object)),
        ("pair_infos", [(np.array([0, 1]), "high", np.zeros(4))]),
    ],
)
def test_values_of_the_wrong_kind_are_one_sentence(tmp_path, key, value):
    raw = {
        "image_paths": np.array(["a.jpg", "b.jpg"], dtype=object),
        "intrinsics": np.array([np.eye(3), np.eye(3)], dtype=object),
        "poses": np.array([np.eye(4), np.eye(4)], dtype=object),
        "pair_infos": [(np.array([0, 1]), 0.5, np.zeros(4))],
    }
    path = tmp_path / "scene.npz"
    path.write_bytes(pickle.dumps({**raw, key: value}, protocol=4))
    with pytest.raises(DataError, match="is malformed") as err:
        load_scene_info(path)
    assert str(err.value).startswith(f"scene-info file {path} is malformed (")


@pytest.mark.parametrize("key", ["intrinsics", "poses"])
def test_a_matrix_with_nan_is_refused(tmp_path, key):
    K, T = np.eye(3), np.eye(4)
    bad = {"intrinsics": K.copy(), "poses": T.copy()}[key]
    bad[0, 0] = np.nan
    raw = {
        "image_paths": np.array(["a.jpg", "b.jpg"], dtype=object),
        "intrinsics": np.array([K, K], dtype=object),
        "poses": np.array([T, T], dtype=object),
        "pair_infos": [(np.array([0, 1]), 0.5, np.zeros(4))],
    }
    raw[key] = np.array([raw[key][0], bad], dtype=object)
    path = tmp_path / "scene.npz"
    path.write_bytes(pickle.dumps(raw, protocol=4))
    with pytest.raises(DataError, match="holds NaN or infinity") as err:
        load_scene_info(path)
    assert str(err.value).startswith(f"{path}: a ")


def test_a_scene_info_saved_by_np_savez_with_byte_paths(tmp_path):
    # np.savez's layout (an NpzFile of arrays) with the names as fixed-width bytes,
    # as a scene-info made under Python 2 reads: names as text, not "b'a.jpg'"
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    T1 = np.eye(4)
    T1[:3, 3] = (1.0, 0.0, 0.0)
    pair_infos = np.empty(1, dtype=object)
    pair_infos[0] = (np.array([1, 0]), 0.4, np.zeros(4))
    path = tmp_path / "scene.npz"
    paths = np.array([b"images/a.jpg", "images/é b.jpg".encode()])
    intrinsics, poses = np.stack([K, 2 * K]), np.stack([np.eye(4), T1])
    np.savez(
        path,
        image_paths=paths,
        intrinsics=intrinsics,
        poses=poses,
        pair_infos=pair_infos,
    )
    (pair,) = load_scene_info(path).pairs()
    assert (pair.image0, pair.image1) == ("images/é b.jpg", "images/a.jpg")
    assert pair.overlap == 0.4
    assert np.array_equal(pair.K0, 2 * K) and np.array_equal(pair.K1, K)
    assert np.allclose(pair.T_0to1[:3, 3], (-1.0, 0.0, 0.0))
