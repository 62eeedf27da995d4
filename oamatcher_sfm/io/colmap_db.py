"""COLMAP database writing and reading.

Keypoints enter as project-convention points (OpenCV: the centre of the top-left
pixel is 0, 0) and are stored as COLMAP points (the corner is 0, 0) through
`io.geometry.to_colmap`, where the half-pixel shift is defined; `read_keypoints`
undoes it. Each image gets a trivial rig
and frame, as COLMAP >= 3.12 expects.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import pycolmap

from ..errors import DataError, DiskFullError, OAMatcherError, interrupted
from .geometry import from_colmap, to_colmap
from .stderr import with_stderr

CAMERA_MODES = ("auto", "single", "per_folder", "per_image")
SQLITE = "SQLite error:"  # how COLMAP words SQLite's failures
SQLITE_FULL = "database or disk is full"  # SQLITE_FULL: no space left, or the quota
CAMERA_MODELS = tuple(
    n for n in dir(pycolmap.CameraModelId) if n.isupper() and n != "INVALID"
)


@dataclass(frozen=True)
class CameraConfig:
    """How cameras are made for the database.

    mode: `single` (one camera for all, all images the same size), `per_folder`,
      `per_image`, or `auto` (one per folder, size and EXIF focal; COLMAP's
      AUTO differs: it shares a camera across folders by EXIF make, model,
      focal and size, and gives an image without EXIF make and model one
      of its own).
    model: a COLMAP camera model name.
    focal_prior: focal = focal_prior * max(w, h) when EXIF has none (COLMAP's 1.2).
    params: known intrinsics of `model` in COLMAP's convention (e.g. PINHOLE
      "fx,fy,cx,cy"), for every camera; None: EXIF or the prior.
    """

    mode: str = "auto"
    model: str = "SIMPLE_RADIAL"
    focal_prior: float = 1.2
    params: str | None = None


class ImageRecord(Protocol):
    """What the database needs of an image (see `sfm.images.ImageInfo`)."""

    name: str
    width: int
    height: int
    focal: float | None

    @property
    def folder(self) -> str: ...


def _camera_key(image: ImageRecord, mode: str) -> tuple:
    if mode == "single":
        return ()
    if mode == "per_folder":
        return (image.folder, image.width, image.height)
    if mode == "per_image":
        return (image.name,)
    if mode == "auto":
        return (image.folder, image.width, image.height, image.focal)
    choices = ", ".join(CAMERA_MODES)
    raise DataError(f"unknown camera mode {mode!r}; use one of {choices}")


def check_camera_config(conf: CameraConfig) -> None:
    """Check the mode, model and known params before any work is done.

    Raises:
        DataError: an unknown mode or model, a focal prior not above 0, or params
            that do not fit the model.
    """
    if conf.mode not in CAMERA_MODES:
        choices = ", ".join(CAMERA_MODES)
        raise DataError(f"unknown camera mode {conf.mode!r}; use one of {choices}")
    if conf.model not in CAMERA_MODELS:
        models = ", ".join(CAMERA_MODELS)
        raise DataError(f"unknown camera model {conf.model!r}; use one of {models}")
    if not conf.focal_prior > 0:  # also NaN
        raise DataError(
            f"the focal prior {conf.focal_prior} must be a positive factor of the "
            "longer image side (COLMAP's is 1.2)"
        )
    probe = _Probe("probe", 100, 100, None, "")
    make_camera(probe, conf)


@dataclass(frozen=True)
class _Probe:
    name: str
    width: int
    height: int
    focal: float | None
    folder: str


def make_camera(image: ImageRecord, conf: CameraConfig) -> pycolmap.Camera:
    """A camera for `image`: known params, else EXIF focal length, else the prior.

    Raises:
        DataError: `params` do not fit the camera model.
    """
    focal = image.focal or conf.focal_prior * max(image.width, image.height)
    camera = pycolmap.Camera.create_from_model_name(
        0, conf.model, focal, image.width, image.height
    )
    camera.has_prior_focal_length = image.focal is not None
    if conf.params is not None:
        try:
            values = [float(v) for v in conf.params.split(",")]
        except ValueError:
            values = []
        fits = len(values) == len(camera.params) and np.isfinite(values).all()
        if fits:
            camera.params = values
            fits = (camera.params[camera.focal_length_idxs()] > 0).all()
        if not fits:
            raise DataError(
                f"--camera-params {conf.params!r} must be {len(camera.params)} "
                f"comma-separated numbers for {conf.model} ({camera.params_info}), "
                "finite, the focal lengths positive"
            )
        camera.has_prior_focal_length = True
    return camera


def _write_camera(db: pycolmap.Database, camera: pycolmap.Camera):
    """Write a camera and its one-sensor rig (a sensor belongs to one rig)."""
    camera_id = db.write_camera(camera)
    rig = pycolmap.Rig()
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id))
    return camera_id, db.write_rig(rig)


def _write_image(db: pycolmap.Database, name: str, camera_id: int, rig_id: int):
    """Write an image and its frame (one image per frame)."""
    image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
    frame = pycolmap.Frame()
    frame.rig_id = rig_id
    sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id)
    frame.add_data_id(pycolmap.data_t(sensor, image_id))
    db.write_frame(frame)
    return image_id


def check_sizes(images: Sequence[ImageRecord], conf: CameraConfig) -> None:
    """Refuse cameras shared by images of several sizes.

    Known params are given once for every camera, and a principal point fits one
    image size only: kept fixed, it would put the others' off their centre.

    Raises:
        DataError: `single` mode or `params` with images of several sizes.
    """
    sizes = sorted({(i.width, i.height) for i in images}, reverse=True)
    if len(sizes) < 2:
        return
    if conf.mode == "single":
        raise DataError(
            "--camera-mode single needs all images the same size; use auto or per_image"
        )
    if conf.params is not None:
        listed = ", ".join(f"{w}x{h}" for w, h in sizes[:3])
        raise DataError(
            f"--camera-params {conf.params!r} are for every camera, but the images "
            f"are of {len(sizes)} sizes ({listed}); reconstruct the images of "
            "one size (--image-list) or leave --camera-params out"
        )


def sqlite_reason(text: str) -> str:
    """SQLite's reason in what COLMAP said (the last `SQLite error: ...`, without
    its source line and "Trying next registered factory"), else `text`'s first
    line: pycolmap's own error when it opens no database is only "No registered
    database factory succeeded.", the reason being in the warning it logs."""
    reasons = [line.split(SQLITE, 1)[1] for line in text.splitlines() if SQLITE in line]
    if not reasons:
        return text.strip().partition("\n")[0]
    return reasons[-1].split(". Trying next registered factory")[0].strip()


def database_error(path: Path, text: str) -> OAMatcherError:
    """The sentence for a database that SQLite could not open or write (`text`:
    what COLMAP said): a full disk, or its reason."""
    reason = sqlite_reason(text)
    if SQLITE_FULL in reason:
        return DiskFullError(path)
    return DataError(
        f"cannot open or write the COLMAP database {path} (SQLite: {reason}); check "
        "the file and that its folder can be written"
    )


def _attempt_open(path: Path) -> pycolmap.Database | RuntimeError:
    try:
        return pycolmap.Database.open(str(path))
    except RuntimeError as err:  # returned, so that what COLMAP logged is kept
        return err


@contextmanager
def opened(path: Path) -> Iterator[pycolmap.Database]:
    """`pycolmap.Database.open(path)` for writing, closed after the block; SQLite's
    failures to open it (COLMAP's warnings then dropped) or to write it are one
    sentence.

    Raises:
        DiskFullError: SQLite found the disk (or the quota) full.
        DataError: another failure of SQLite, with its reason.
    """
    db, said = with_stderr(lambda: _attempt_open(path))
    if isinstance(db, RuntimeError):
        raise database_error(path, f"{db}\n{said}") from db
    if said:
        os.write(2, said.encode())
    try:
        with db:
            yield db
    except RuntimeError as err:
        if interrupted(err) or SQLITE not in str(err):
            raise
        raise database_error(path, str(err)) from err


@contextmanager
def _new_database(path: Path) -> Iterator[pycolmap.Database]:
    """A new database at `path`, open; removed again when writing it fails (bad
    camera params, a full disk, Ctrl-C), so no half-written database is left behind.

    Raises:
        DataError: the file exists, or SQLite cannot make it (`opened`).
        DiskFullError: the disk is full.
    """
    path = Path(path)
    if path.exists():
        raise DataError(f"database {path} already exists; remove it first")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with opened(path) as db:
            yield db
    except BaseException:
        for suffix in ("", "-journal", "-wal", "-shm"):  # SQLite's side files
            path.with_name(path.name + suffix).unlink(missing_ok=True)
        raise


def create_database(
    path: Path, images: Sequence[ImageRecord], conf: CameraConfig = CameraConfig()
) -> dict[str, int]:
    """Write cameras, rigs, frames and images into a new database at `path`.

    Returns `{image name: image_id}`.

    Raises:
        DataError: the file exists, cameras shared by images of several sizes
            (`check_sizes`), or params that do not fit the model (`make_camera`);
            the database is not left behind.
    """
    check_sizes(images, conf)
    cameras: dict[tuple, tuple[int, int]] = {}
    ids = {}
    with _new_database(path) as db:
        for image in images:
            key = _camera_key(image, conf.mode)
            if key not in cameras:
                cameras[key] = _write_camera(db, make_camera(image, conf))
            ids[image.name] = _write_image(db, image.name, *cameras[key])
    return ids


def create_database_from_model(
    path: Path, reconstruction: pycolmap.Reconstruction
) -> dict[str, int]:
    """A new database with the cameras, rigs, frames and images of a known model,
    their ids kept.

    `pycolmap.triangulate_points` pairs database and model images by name, but
    cameras, rigs and frames by id, and refuses a rig or frame whose sensors or
    images differ from the model's: a rig of several cameras, or a model whose
    ids are not those a fresh database would count (a subset of a model, rigs
    listed out of camera order). Returns `{image name: image_id}`.
    """
    with _new_database(path) as db:
        for camera_id in sorted(reconstruction.cameras):
            db.write_camera(reconstruction.cameras[camera_id], use_camera_id=True)
        for rig_id in sorted(reconstruction.rigs):
            db.write_rig(reconstruction.rigs[rig_id], use_rig_id=True)
        ids = {}
        for image_id in sorted(reconstruction.images):
            image = reconstruction.images[image_id]
            record = pycolmap.Image(name=image.name, camera_id=image.camera_id)
            record.image_id = image_id
            ids[image.name] = db.write_image(record, use_image_id=True)
        for frame_id in sorted(reconstruction.frames):
            db.write_frame(reconstruction.frames[frame_id], use_frame_id=True)
    return ids


def write_keypoints(
    path: Path, name_to_id: Mapping[str, int], keypoints: Mapping[str, np.ndarray]
) -> None:
    """Write project-convention keypoints `{name: (N, 2)}` in COLMAP's convention."""
    with opened(path) as db:
        for name, kpts in keypoints.items():
            pts = to_colmap(np.asarray(kpts, np.float64)).astype(np.float32)
            db.write_keypoints(name_to_id[name], pts.reshape(-1, 2))


def move_keypoints(path: Path, positions: Mapping[int, np.ndarray]) -> None:
    """Set the positions `{image_id: (N, 2)}` (COLMAP's convention, as a model's
    points2D are) of the keypoints of those images; other columns (SIFT's affine
    shape, which a shift leaves as it is) are kept."""
    with opened(path) as db:
        for image_id, xy in positions.items():
            kpts = np.array(db.read_keypoints(image_id), np.float32)
            kpts[:, :2] = xy
            db.update_keypoints(image_id, kpts)


def write_matches(
    path: Path,
    name_to_id: Mapping[str, int],
    matches: Iterable[tuple[str, str, np.ndarray]],
) -> int:
    """Write `(name0, name1, (K, 2) keypoint indices)` matches; returns pairs written.

    A pair given twice (in either order) is an error, as COLMAP stores one per pair.
    """
    n = 0
    with opened(path) as db:
        for name0, name1, idx in matches:
            id0, id1 = name_to_id[name0], name_to_id[name1]
            if db.exists_matches(id0, id1):
                raise DataError(f"pair ({name0}, {name1}) is listed twice")
            db.write_matches(id0, id1, np.asarray(idx, np.uint32).reshape(-1, 2))
            n += 1
    return n


def read_image_ids(path: Path) -> dict[str, int]:
    """`{image name: image_id}` of a database."""
    with pycolmap.Database.open(str(path)) as db:
        return {image.name: image.image_id for image in db.read_all_images()}


def read_keypoints(path: Path, image_id: int) -> np.ndarray:
    """(N, 2) float64 keypoints of an image, in the project's convention."""
    with pycolmap.Database.open(str(path)) as db:
        return from_colmap(db.read_keypoints(image_id)[:, :2].astype(np.float64))


def read_matches(path: Path, id0: int, id1: int, verified: bool = False) -> np.ndarray:
    """(K, 2) keypoint indices of a pair (the inliers when `verified`)."""
    with pycolmap.Database.open(str(path)) as db:
        if verified:
            m = db.read_two_view_geometry(id0, id1).inlier_matches
        else:
            m = db.read_matches(id0, id1)
    return np.asarray(m, np.int64).reshape(-1, 2)
