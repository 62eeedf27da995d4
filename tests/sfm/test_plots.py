"""model.png and pairs.png on pycolmap's synthetic scene: what is drawn where."""

import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.sfm import plots
from oamatcher_sfm.sfm.plots import PlotConfig


@pytest.fixture()
def scene(tmp_path):
    """6 images, exhaustive synthetic matches in a database, one image unregistered."""
    pycolmap.set_random_seed(5)
    opts = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=6, num_points3D=200
    )
    opts.inlier_match_ratio = 0.7  # tentative matches outnumber the inliers
    db_path = tmp_path / "database.db"
    with pycolmap.Database.open(str(db_path)) as db:
        rec = pycolmap.synthesize_dataset(opts, db)
        ids, geoms = db.read_two_view_geometries()
        assert len(ids) == 15
    for point in rec.points3D.values():
        point.color = np.array([0, 255, 0], np.uint8)  # pure green, easy to find
    names = sorted(im.name for im in rec.images.values())
    return rec, db_path, names


def test_scene_axes_follow_a_rotation_of_the_world(scene):
    rec, _, _ = scene
    axes = plots.scene_axes(rec)
    assert np.allclose(axes @ axes.T, np.eye(3), atol=1e-9)
    ups = [-rec.images[i].cam_from_world().rotation.matrix()[1] for i in rec.images]
    # Most cameras' image "up" lies within 60 degrees of the picture's up.
    assert sum(u @ axes[2] > np.cos(np.pi / 3) for u in ups) >= 4
    rot = pycolmap.Rotation3d(
        np.array([0.3, -0.2, 0.5, 0.8]) / np.linalg.norm([0.3, -0.2, 0.5, 0.8])
    )
    rec.transform(pycolmap.Sim3d(2.0, rot, np.array([1.0, 2.0, 3.0])))
    turned = plots.scene_axes(rec)
    assert np.allclose(turned[2], rot.matrix() @ axes[2], atol=1e-6)


def test_model_png_draws_points_and_cameras_where_they_are(scene, tmp_path):
    rec, db_path, names = scene
    paths = plots.write_pictures(tmp_path, rec, db_path, names)
    assert [p.name for p in paths] == ["pairs.png", "model.png"]
    img = cv2.imread(str(tmp_path / "model.png"))
    conf = PlotConfig()
    assert img.shape == (40 + conf.view_size, 2 * conf.view_size + 2, 3)
    green = (img[..., 1] == 255) & (img[..., 0] == 0) & (img[..., 2] == 0)
    left, right = green[40:, : conf.view_size], green[40:, conf.view_size + 2 :]
    assert left.sum() > 300 and right.sum() > 300  # the points, in both views
    # Each camera centre is drawn in the camera colour at its projection.
    right_ax, forward, up = plots.scene_axes(rec)
    top = np.stack([right_ax, forward])
    view = plots._View(top, plots._points(rec)[0], plots._centres(rec), conf.view_size)
    for i in rec.reg_image_ids():
        x, y = np.round(view(rec.images[i].projection_center())[0]).astype(int)
        patch = img[40 + y - 2 : 40 + y + 3, x - 2 : x + 3].reshape(-1, 3)
        assert any(np.abs(patch.astype(int) - plots.CAMERA).sum(1) < 60)


def test_pairs_png_marks_inliers_and_unregistered(scene, tmp_path):
    rec, db_path, names = scene
    missing = names[2]
    rec.deregister_frame(rec.images[_id(rec, missing)].frame_id)
    tentative, verified = plots.pair_counts(db_path)
    assert len(tentative) == len(verified) == 15
    assert all(verified[p] < tentative[p] for p in verified)
    plots.write_pictures(tmp_path, rec, db_path, names)
    img = cv2.imread(str(tmp_path / "pairs.png"))
    cell, pad = 640 // 6 if 640 // 6 < 44 else 44, 40

    def colour(r, c):
        return tuple(int(v) for v in img[pad + r * cell + 5, pad + c * cell + 5])

    assert colour(2, 2) == plots.NOT_REGISTERED and colour(0, 0) == plots.REGISTERED
    lo, top = plots.count_scale([*tentative.values(), *verified.values()])
    assert (lo, top) == (26, 260)  # a decade below the largest count
    count = verified[(names[0], names[1])]
    assert colour(0, 1) == plots._colour(count, lo, top)  # above: verified inliers
    assert colour(1, 0) == plots._colour(tentative[(names[0], names[1])], lo, top)


def test_no_model_still_draws_the_pairs(scene, tmp_path):
    _, db_path, names = scene
    paths = plots.write_pictures(tmp_path, None, db_path, names)
    assert [p.name for p in paths] == ["pairs.png"]
    assert not (tmp_path / "model.png").exists()


def _id(rec, name):
    return next(i for i, im in rec.images.items() if im.name == name)


def _ring(rec):
    """Every camera on a ring around the origin, looking at it, upright (+z up)."""
    for k, image_id in enumerate(sorted(rec.reg_image_ids())):
        a = 2 * np.pi * k / rec.num_reg_images()
        centre = 5.0 * np.array([np.cos(a), np.sin(a), 0.2])
        z = -centre / np.linalg.norm(centre)
        x = np.cross([0.0, 0.0, -1.0], z)
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z])  # rows: camera x, y (down), z
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rot), -rot @ centre)
        image = rec.images[image_id]
        rec.frames[image.frame_id].set_cam_from_world(image.camera_id, pose)


def test_up_ignores_photos_stored_turned(scene):
    rec, _, _ = scene
    _ring(rec)
    before = plots.scene_axes(rec)
    assert np.allclose(before[2], [0, 0, 1], atol=1e-9)
    ids = sorted(rec.reg_image_ids())
    for image_id, quarter in ((ids[1], 1), (ids[3], 2)):
        image = rec.images[image_id]
        c, s = np.cos(quarter * np.pi / 2), np.sin(quarter * np.pi / 2)
        rz = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])),
            np.zeros(3),
        )  # the image turned about the optical axis
        pose = rz * image.cam_from_world()
        rec.frames[image.frame_id].set_cam_from_world(image.camera_id, pose)
    after = plots.scene_axes(rec)
    assert np.allclose(after[2], before[2], atol=1e-9)
    naive = -np.mean(
        [rec.images[i].cam_from_world().rotation.matrix()[1] for i in ids], axis=0
    )
    tilt = np.degrees(np.arccos(naive @ before[2] / np.linalg.norm(naive)))
    assert tilt > 10  # what the plain mean of the image axes would have drawn


_PICTURES = """
import sys
{first}
import numpy as np
from oamatcher_sfm.sfm.plots import write_pictures
import pycolmap
out = sys.argv[1]
db = out + "/database.db"
with pycolmap.Database.open(db):
    pass
print(len(write_pictures(out, None, db, ["a.jpg", "b.jpg"])))
"""


@pytest.mark.parametrize(
    ("first", "written"), [("import oamatcher_sfm", 1), ("import pycolmap", 0)]
)
def test_pictures_survive_pycolmap_imported_first(tmp_path, first, written):
    # pycolmap's libz crashes PNG writing when it is loaded before zlib / cv2:
    # the pictures are then skipped with a warning, the process lives on.
    code = _PICTURES.format(first=first)
    proc = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split()[-1] == str(written)
    assert (tmp_path / "pairs.png").exists() == bool(written)


_HOLD_LOCKED = """
import sqlite3, sys
db = sqlite3.connect(sys.argv[1], isolation_level=None)
db.execute("PRAGMA locking_mode=EXCLUSIVE")
db.execute("BEGIN EXCLUSIVE")
db.execute("UPDATE images SET name = name")
print("locked", flush=True)
sys.stdin.read()
"""


def test_a_locked_or_corrupt_database_leaves_pairs_png_out_with_one_warning(
    scene, tmp_path, caplog
):
    # pycolmap's RuntimeError 'No registered database factory succeeded.'
    # stopped the run at its pictures, after its model was written
    rec, db_path, names = scene
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_LOCKED, str(db_path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline() == "locked\n"
        paths = plots.write_pictures(tmp_path / "locked", rec, db_path, names)
    finally:
        holder.communicate("")
    assert [p.name for p in paths] == ["model.png"] and paths[0].is_file()
    said = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert said == [
        "pairs.png not drawn (the run goes on without it): cannot open or write the "
        f"COLMAP database {db_path} (SQLite: database is locked); check the file "
        "and that its folder can be written"
    ]
    caplog.clear()
    db_path.write_bytes(db_path.read_bytes()[:100] + b"\0" * 8192)
    cut = plots.write_pictures(tmp_path / "cut", rec, db_path, names)
    assert cut == [tmp_path / "cut" / "model.png"]
    assert "(SQLite: database disk image is malformed)" in caplog.text
    assert not (tmp_path / "cut" / "pairs.png").exists()


def _full_at(monkeypatch, picture):
    """A disk that fills as `picture` is written (OSError errno 28)."""
    import errno
    import pathlib

    write = pathlib.Path.write_bytes

    def full(path, data):
        if path.name.startswith(f".{picture}."):  # io/lists.write_bytes' temporary
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return write(path, data)

    monkeypatch.setattr(pathlib.Path, "write_bytes", full)


def test_a_picture_that_cannot_be_written_is_left_out_named_where_the_run_puts_it(
    scene, tmp_path, caplog, monkeypatch
):
    # a full disk at model.png stopped the run after its model was written, and
    # the database's warning named OUTPUT/.staging/database.db, gone after the run
    rec, db_path, names = scene
    out = tmp_path / "run"
    staged = out / ".staging"
    staged.mkdir(parents=True)
    database = staged / "database.db"
    database.write_bytes(db_path.read_bytes()[:100] + b"\0" * 8192)
    _full_at(monkeypatch, "model.png")
    assert plots.write_pictures(staged, rec, database, names) == []
    said = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert said == [
        "pairs.png not drawn (the run goes on without it): cannot open or write the "
        f"COLMAP database {out / 'database.db'} (SQLite: database disk image is "
        "malformed); check the file and that its folder can be written",
        "model.png not written (the run goes on without it): the disk is full: "
        f"{out / 'model.png'} could not be written",
    ]
    assert sorted(p.name for p in staged.iterdir()) == ["database.db"]
    caplog.clear()
    database.write_bytes(db_path.read_bytes())
    assert plots.write_pictures(staged, rec, database, names) == [staged / "pairs.png"]
    assert len(caplog.records) == 1 and cv2.imread(str(staged / "pairs.png")).size
