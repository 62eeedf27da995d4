"""The pose benchmark's runs (`run_pose_eval`): which pairs share the match cache."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from oamatcher_sfm.data.scene_info import load_scene_info
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.eval.export import EvalJob
from oamatcher_sfm.eval.pose import run_pose_eval


class NoMatching:
    def match(self, image0, image1):
        raise AssertionError("nothing should be matched")


def _scene(folder, names):
    folder.mkdir(parents=True)
    raw = {
        "image_paths": np.array(names, dtype=object),
        "intrinsics": np.array([np.eye(3)] * len(names), dtype=object),
        "poses": np.array([np.eye(4)] * len(names), dtype=object),
        "pair_infos": [(np.array([0, 1]), 0.5, np.zeros(4))],
    }
    (folder / "scene_info.npz").write_bytes(pickle.dumps(raw, protocol=4))
    return load_scene_info(folder / "scene_info.npz")


def test_two_scenes_of_one_name_are_refused_before_matching(tmp_path):
    # Two exports into folders of the same name: the same image names, other photos.
    a = _scene(tmp_path / "site_a" / "export", ["images/1.jpg", "images/2.jpg"])
    b = _scene(tmp_path / "site_b" / "export", ["images/1.jpg", "images/2.jpg"])
    assert a.name == b.name == "export"
    job = EvalJob(output=tmp_path / "out", matcher="none", signature="none")
    with pytest.raises(DataError, match="both name the scene 'export'") as err:
        run_pose_eval([a, b], NoMatching(), job)
    assert f"{a.path} and {b.path}" in str(err.value)
    assert not (tmp_path / "out" / "matches.h5").exists()
