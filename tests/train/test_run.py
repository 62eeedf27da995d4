"""`train.run`: the datasets a training config builds."""

from __future__ import annotations

from oamatcher_sfm.train.config import preset
from oamatcher_sfm.train.run import build_datasets


def test_a_photo_folder_of_one_photo_trains_on_it(shared_data, tmp_path):
    photo = shared_data / "train_photos" / "train" / "100075.jpg"
    (tmp_path / "only.jpg").write_bytes(photo.read_bytes())
    cfg = preset("homography").replace(
        data__root=str(tmp_path), data__height=64, data__width=64, data__val_pairs=1
    )
    train, val = build_datasets(cfg)
    assert [p.name for p in train.photos] == ["only.jpg"]
    assert train[0]["image0"].shape == (1, 64, 64) and len(val) == 1
