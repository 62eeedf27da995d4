"""Exports of a model for what people do next: COLMAP, PLY, nerfstudio, MVS / 3DGS.

`export_model(model, output, conf, images)` writes one format into `output`:

    colmap-text   cameras.txt, images.txt, points3D.txt (+ rigs.txt, frames.txt)
    colmap-bin    the same in COLMAP's binary format
    ply           points.ply (xyz + rgb of every 3D point)
    nerfstudio    transforms.json (+ sparse_pc.ply, the points to start splats from)
    undistorted   images/, sparse/ (PINHOLE cameras), stereo/: COLMAP's undistorter,
                  the input of COLMAP MVS and of Gaussian-splatting trainers
    scene-info    the same, and scene_info.npz: LoFTR's scene-info file of the
                  undistorted model (`scene_info_of`), so that `eval-pose` measures
                  matchers on one's own reconstruction (a pseudo ground truth, as
                  MegaDepth's are COLMAP models: it favours the matcher that made it)

nerfstudio frames: `transform_matrix` is camera-to-world in nerfstudio's camera
axes (x right, y up, z backwards: OpenCV's y and z negated); the world frame is the
model's own (`applied_transform` is the identity), so `sparse_pc.ply` fits it as is.
`main` is `oamatcher-sfm export`.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import shutil
from collections import Counter
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import DataError, DiskFullError, ImageError
from ..io import colmap_model
from ..io.h5 import check_space
from ..io.images import is_deep, read_image
from ..io.lists import write_bytes
from . import poses
from .output import (
    LOCK_NAME,
    STAGING_NAME,
    OutputLock,
    Staging,
    starting_over,
    unstaged,
)

logger = logging.getLogger(__name__)

EXPORT_FORMATS = (
    "colmap-text",
    "colmap-bin",
    "ply",
    "nerfstudio",
    "undistorted",
    "scene-info",
)
UNDISTORTED = ("undistorted", "scene-info")  # the formats that read the images
# the formats that name the images: their paths must lead to them
NAME_IMAGES = ("nerfstudio", *UNDISTORTED)

# COLMAP camera model -> (nerfstudio camera_model, names of its distortion params)
_NERFSTUDIO_MODELS = {
    "SIMPLE_PINHOLE": ("OPENCV", ()),
    "PINHOLE": ("OPENCV", ()),
    "SIMPLE_RADIAL": ("OPENCV", ("k1",)),
    "RADIAL": ("OPENCV", ("k1", "k2")),
    "OPENCV": ("OPENCV", ("k1", "k2", "p1", "p2")),
    "OPENCV_FISHEYE": ("OPENCV_FISHEYE", ("k1", "k2", "k3", "k4")),
}


# What each format writes: the only entries --overwrite removes.
_WRITTEN = {
    "colmap-text": tuple(f"{n}.txt" for n in ("cameras", "images", "points3D")),
    "colmap-bin": tuple(f"{n}.bin" for n in ("cameras", "images", "points3D")),
    "ply": ("points.ply",),
    "nerfstudio": ("transforms.json", "sparse_pc.ply"),
    "undistorted": ("images", "sparse", "stereo"),
}
_WRITTEN["colmap-text"] += ("rigs.txt", "frames.txt")
_WRITTEN["colmap-bin"] += ("rigs.bin", "frames.bin")
_WRITTEN["undistorted"] += ("run-colmap-geometric.sh", "run-colmap-photometric.sh")
_WRITTEN["scene-info"] = (*_WRITTEN["undistorted"], "scene_info.npz")


@dataclass(frozen=True)
class ExportConfig:
    """format: one of EXPORT_FORMATS; overwrite: write into a non-empty folder;
    max_image_size: undistorted images' longer side at most this (-1: as is);
    copy: how undistorted images are placed (copy, softlink, hardlink);
    min_shared: scene-info pairs are the images that see this many 3D points or
    more together."""

    format: str = "colmap-text"
    overwrite: bool = False
    max_image_size: int = -1
    copy: str = "copy"
    min_shared: int = 15


def check_export_folder(
    output: Path, fmt: str, overwrite: bool, inputs: tuple[Path, ...] = ()
) -> None:
    """Refuse an `output` that format `fmt` may not be written into: a file, a
    non-empty folder without `overwrite`, or one where `overwrite` would remove
    what holds `inputs` (the model and images being exported: a project folder
    has its own `images/` and `sparse/`). Writes nothing.

    Raises:
        DataError: one of these.
    """
    output = Path(output)
    if output.exists() and not output.is_dir():
        raise DataError(f"--output {output} is a file; give a folder")
    ours = (LOCK_NAME, STAGING_NAME)
    if output.is_dir() and any(p.name not in ours for p in output.iterdir()):
        if not overwrite:
            raise DataError(
                f"--output {output} is not empty; pass --overwrite to write into it "
                "(replacing an earlier export) or choose another folder"
            )
        for name in _WRITTEN[fmt]:
            _check_not_input(output / name, inputs)


def prepare_export_folder(
    output: Path, fmt: str, overwrite: bool, inputs: tuple[Path, ...] = ()
) -> Path:
    """Create `output`, checked by `check_export_folder`; with `overwrite`, remove
    what format `fmt` writes there (and nothing else).

    Raises:
        DataError: as `check_export_folder`.
    """
    output = Path(output)
    check_export_folder(output, fmt, overwrite, inputs)
    if overwrite:
        for name in _WRITTEN[fmt]:
            path = output / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            elif path.exists() or path.is_symlink():
                path.unlink()
    output.mkdir(parents=True, exist_ok=True)
    return output


def _check_not_input(path: Path, inputs: tuple[Path, ...]) -> None:
    """Raises DataError: removing `path` would remove one of `inputs` or part of
    it (a link at `path` is removed, not what it points to)."""
    where = path.parent.resolve() / path.name
    for read in inputs:
        read = Path(read).resolve()
        if where == read or where in read.parents or read in where.parents:
            raise DataError(
                f"--overwrite would delete {path}, which is or holds part of the model "
                f"or images being exported ({read}); choose another --output"
            )


def nerfstudio_intrinsics(camera: pycolmap.Camera) -> dict:
    """nerfstudio's intrinsics keys (fl_x, fl_y, cx, cy, w, h, camera_model, k...).

    Raises:
        DataError: a camera model nerfstudio has no equivalent for.
    """
    name = camera.model.name
    if name not in _NERFSTUDIO_MODELS:
        raise DataError(
            f"camera {camera.camera_id} is {name}, which nerfstudio cannot read; "
            "export --format undistorted first and convert that model"
        )
    model, dist_names = _NERFSTUDIO_MODELS[name]
    k = camera.calibration_matrix()
    out = {
        "camera_model": model,
        "fl_x": float(k[0, 0]),
        "fl_y": float(k[1, 1]),
        "cx": float(k[0, 2]),
        "cy": float(k[1, 2]),
        "w": int(camera.width),
        "h": int(camera.height),
    }
    extra = np.asarray(camera.params)[list(camera.extra_params_idxs())]
    out.update({n: float(v) for n, v in zip(dist_names, extra, strict=True)})
    if model == "OPENCV":
        out.update({n: out.get(n, 0.0) for n in ("k1", "k2", "p1", "p2")})
    return out


def nerfstudio_transform(cam_from_world: pycolmap.Rigid3d) -> np.ndarray:
    """4x4 camera-to-world with nerfstudio's camera axes (OpenCV's y, z negated)."""
    c2w = np.eye(4)
    c2w[:3] = cam_from_world.inverse().matrix()
    c2w[:3, 1:3] *= -1
    return c2w


def nerfstudio_frames(
    model: pycolmap.Reconstruction, output: Path, images: Path | None
) -> dict:
    """The transforms.json dict: shared intrinsics on top when there is one camera,
    else per frame; `file_path` relative to `output` (the bare names without
    `images`, which `export_model` refuses: nerfstudio could not open them)."""
    ids = sorted(model.reg_image_ids(), key=lambda i: model.images[i].name)
    cameras = {model.images[i].camera_id for i in ids}
    shared = len(cameras) == 1
    frames = []
    for i in ids:
        image = model.images[i]
        path = image.name
        if images is not None:
            path = os.path.relpath(
                Path(images).resolve() / image.name, output.resolve()
            )
        frame = {
            "file_path": Path(path).as_posix(),
            "transform_matrix": nerfstudio_transform(image.cam_from_world()).tolist(),
            "colmap_im_id": int(i),
        }
        if not shared:
            frame.update(nerfstudio_intrinsics(model.cameras[image.camera_id]))
        frames.append(frame)
    out = nerfstudio_intrinsics(model.cameras[cameras.pop()]) if shared else {}
    out["frames"] = frames
    out["applied_transform"] = np.eye(4)[:3].tolist()
    out["ply_file_path"] = "sparse_pc.ply"
    return out


def undistort(
    rec: pycolmap.Reconstruction, job: ExportJob, output: Path, conf: ExportConfig
) -> None:
    """COLMAP's undistorter of the model `rec` of `job`: output/images,
    output/sparse, output/stereo; the files of more than 8 bits per sample
    undistorted again from their pixels as the project reads them
    (`undistort_deep`)."""
    options = undistort_options(conf)
    pycolmap.undistort_images(
        str(output),
        str(job.model),
        str(job.images),
        output_type="COLMAP",
        copy_policy=getattr(pycolmap.FileCopyType, conf.copy),
        undistort_options=options,
    )
    undistort_deep(rec, Path(job.images), output / "images", options)


def undistort_options(conf: ExportConfig) -> pycolmap.UndistortCameraOptions:
    """COLMAP's undistorter options of `conf` (the longer side at most
    `max_image_size`)."""
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = conf.max_image_size
    return options


# COLMAP writes JPEGs at quality 100, which take a share of the RGB bytes
# that grows with the photo's detail (two thirds for a noise image)
JPEG_SHARE = 0.5


def undistorted_bytes(
    rec: pycolmap.Reconstruction, images: Path, conf: ExportConfig
) -> int:
    """About the bytes of `rec` undistorted (`undistort`): its model, and each
    registered image at its undistorted camera's size as COLMAP writes it
    (`undistorted_image_bytes`)."""
    options = undistort_options(conf)
    total = colmap_model.model_bytes(rec)
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        camera = rec.cameras[image.camera_id]
        path = Path(images) / image.name
        total += undistorted_image_bytes(path, camera, options, conf.copy)
    return total


def undistorted_image_bytes(
    path: Path,
    camera: pycolmap.Camera,
    options: pycolmap.UndistortCameraOptions,
    copy: str,
) -> int:
    """About the bytes the undistorted `path` takes: none for a link and the
    file's for a copy (a camera that needs no undistortion nor resizing, an
    image of 8 bits per sample: COLMAP places the file), else its RGB pixels at
    the undistorted camera's size, `JPEG_SHARE` of them in a JPEG."""
    as_is = camera.is_undistorted() and options.max_image_size < 0
    if as_is and not is_deep(path):
        return path.stat().st_size if copy == "copy" else 0
    undistorted = pycolmap.undistort_camera(options, camera)
    nbytes = 3 * undistorted.width * undistorted.height
    if path.suffix.lower() in (".jpg", ".jpeg"):
        return int(JPEG_SHARE * nbytes)
    return nbytes


def undistort_deep(
    rec: pycolmap.Reconstruction,
    images: Path,
    output: Path,
    options: pycolmap.UndistortCameraOptions,
) -> list[str]:
    """Write into `output` the registered images of `rec` whose files in `images`
    have more than 8 bits per sample (`io/images.is_deep`), 8-bit, from the stored
    pixels `read_image` reads, as COLMAP's undistorter makes an image (its warp
    and camera, `undistort_image`; the pixels as they are where the camera needs
    no undistortion nor resizing, where it copies or links the file). COLMAP's
    reader keeps the high byte of such files (12-bit data in a 16-bit file nearly
    black), as do MVS and splatting trainers given the copy. Returns their names.

    Raises:
        DiskFullError: the disk filled while an image was written (`write_bitmap`).
        DataError: an image cannot be written.
    """
    written = []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.images[image_id]
        if not is_deep(images / image.name):
            continue
        bitmap = pycolmap.Bitmap.from_array(read_image(images / image.name, False))
        camera = rec.cameras[image.camera_id]
        if not camera.is_undistorted() or options.max_image_size >= 0:
            bitmap, _ = pycolmap.undistort_image(options, bitmap, camera)
        write_bitmap(bitmap, output / image.name)
        written.append(image.name)
    return written


def write_bitmap(bitmap: pycolmap.Bitmap, target: Path) -> None:
    """`bitmap` written to `target` by COLMAP's writer (in place of a link or a
    file there), and read back whole: on a full disk FreeImage cuts the file
    short and `Bitmap.write` still says it wrote it.

    Raises:
        DiskFullError: the file did not come out whole, and its disk holds less
            than the bitmap's pixels.
        DataError: it did not, for another reason.
    """
    target.unlink(missing_ok=True)  # a link (copy="softlink") is not written to
    if bitmap.write(str(target)) and _reads_back(target, bitmap):
        return
    full = shutil.disk_usage(target.parent).free < bitmap.pitch * bitmap.height
    target.unlink(missing_ok=True)
    if full:
        raise DiskFullError(target)
    raise DataError(f"cannot write {target}; check that its folder is writable")


def _reads_back(path: Path, bitmap: pycolmap.Bitmap) -> bool:
    """Whether `path` reads as an image of `bitmap`'s size."""
    try:
        shape = read_image(path, False).shape
    except ImageError:
        return False
    return shape[:2] == (bitmap.height, bitmap.width)


def export_model(
    model: Path,
    output: Path,
    conf: ExportConfig = ExportConfig(),
    images: Path | None = None,
) -> list[Path]:
    """Write the model (a COLMAP model folder, or a `reconstruct` output, whose
    image folder is then the default `images`) to `output` in `conf.format`;
    returns the files (or folders) written. One export at a time writes into
    `output` (`OutputLock`), whole or not at all.

    Raises:
        DataError: unknown format, an unreadable model, a non-empty output
            without overwrite, images missing where the format needs them, a model
            nerfstudio cannot read, or another run writing into `output`.
        DiskFullError: the disk of `output` may not hold the export, or filled
            while it was written (nothing is moved in).
    """
    if conf.format not in EXPORT_FORMATS:
        raise DataError(
            f"unknown --format {conf.format!r}; use one of {EXPORT_FORMATS}"
        )
    check_options(conf)
    model_dir, found = colmap_model.resolve_model(model)
    if conf.format in NAME_IMAGES:
        images = poses.image_folder(model, images, found)
    images = images if images is not None else found
    others = colmap_model.run_models(model)[1:]
    if others:
        logger.warning(
            "%s holds %d models: exporting the largest, %s (pass --model %s for "
            "another)",
            model,
            len(others) + 1,
            model_dir,
            others[0],
        )
    if conf.format in NAME_IMAGES and (images is None or not Path(images).is_dir()):
        does = "reads" if conf.format in UNDISTORTED else "writes the paths of"
        raise DataError(
            f"--format {conf.format} {does} the images: pass --images DIR (got "
            f"{images})"
        )
    rec = read_model(model_dir)
    if conf.format in NAME_IMAGES:
        check_images(rec, Path(images), sizes=conf.format in UNDISTORTED)
    if conf.format == "colmap-text":
        check_text_names(rec)
    job = ExportJob(model_dir, Path(output), None if images is None else Path(images))
    inputs = tuple(p for p in (job.model, job.images) if p is not None)
    check_export_folder(job.output, conf.format, conf.overwrite, inputs)
    with starting_over(), OutputLock(job.output):  # a rerun exports anew
        # Written beside the folder's entries and moved in whole at the end, so an
        # interrupted or failed export leaves the folder as it was.
        staging = Staging(job.output)  # replaces one of an export that was killed
        try:
            names = _write(rec, staging.dir, conf, job)
            prepare_export_folder(job.output, conf.format, conf.overwrite, inputs)
            for entry in sorted(staging.dir.iterdir()):
                os.replace(entry, job.output / entry.name)
        except DiskFullError as err:
            shown = unstaged(err, staging)  # named where it was to go
            if shown is err:
                raise
            raise shown from err
        finally:
            staging.discard()
    return [job.output / name for name in names]


MODEL_FORMATS = ("colmap-text", "colmap-bin", "ply", "nerfstudio")
TEXT_FACTOR = 2  # colmap-text: 1.57x the binary files' bytes on a synthetic model


def check_room(rec: pycolmap.Reconstruction, output: Path, fmt: str) -> None:
    """Stop before COLMAP's writers where the disk of `output` may not hold the
    model in `fmt` (one of `MODEL_FORMATS`): they say nothing of a full disk and
    leave empty or cut files.

    Raises:
        DiskFullError: less is free than the model takes and `io/h5.check_space`'s
            margin.
    """
    nbytes = colmap_model.model_bytes(rec)
    check_space(output, TEXT_FACTOR * nbytes if fmt == "colmap-text" else nbytes)


def _write(
    rec: pycolmap.Reconstruction, stage: Path, conf: ExportConfig, job: ExportJob
) -> list[str]:
    """Write `conf.format` into the folder `stage` (`job.output` once moved);
    returns the names of what is listed to the user."""
    if conf.format in MODEL_FORMATS:
        check_room(rec, job.output, conf.format)
    else:
        check_space(job.output, undistorted_bytes(rec, job.images, conf))
    if conf.format in ("colmap-text", "colmap-bin"):
        write = rec.write_text if conf.format == "colmap-text" else rec.write_binary
        write(str(stage))
        return [n for n in _WRITTEN[conf.format] if (stage / n).exists()]
    if conf.format == "ply":
        rec.export_PLY(str(stage / "points.ply"))
        return ["points.ply"]
    if conf.format == "nerfstudio":
        frames = nerfstudio_frames(rec, job.output, job.images)
        (stage / "transforms.json").write_text(json.dumps(frames, indent=2))
        rec.export_PLY(str(stage / "sparse_pc.ply"))
        return ["transforms.json", "sparse_pc.ply"]
    undistort(rec, job, stage, conf)
    if conf.format == "undistorted":
        return ["images", "sparse"]
    info = scene_info_of(pycolmap.Reconstruction(str(stage / "sparse")), conf)
    if not info["pair_infos"]:  # eval-pose would have nothing to measure
        raise DataError(
            f"no two images of the model in {job.model} see {conf.min_shared} 3D "
            "points together; lower --min-shared (or triangulate points first)"
        )
    # a pickled dict, as LoFTR's
    write_bytes(stage / "scene_info.npz", pickle.dumps(info, protocol=4))
    return ["images", "sparse", "scene_info.npz"]


def read_model(model_dir: Path) -> pycolmap.Reconstruction:
    """The model in `model_dir` (`colmap_model.read_model`), with a registered
    image or more.

    Raises:
        DataError: it cannot be read, or registers no image.
    """
    rec = colmap_model.read_model(model_dir)
    if rec.num_reg_images() == 0:
        raise DataError(f"the model in {model_dir} has no registered image to export")
    return rec


# flag: (its field, the formats that use it, why (with the --format asked))
FORMAT_ONLY = {
    "--max-image-size": (
        "max_image_size",
        UNDISTORTED,
        "--format undistorted and scene-info, which write images; --format {} "
        "writes none",
    ),
    "--min-shared": (
        "min_shared",
        ("scene-info",),
        "--format scene-info, which lists image pairs; --format {} lists none",
    ),
}


def check_options(conf: ExportConfig) -> None:
    """Refuse the options `conf.format` has no use for, set to other values than
    their defaults (they would be ignored).

    Raises:
        DataError: --max-image-size or --min-shared with a format that does not
            use it.
    """
    default = ExportConfig()
    changed = [
        flag
        for flag, (key, _, _) in FORMAT_ONLY.items()
        if getattr(conf, key) != getattr(default, key)
    ]
    check_given_options(conf, frozenset(changed))


def check_given_options(conf: ExportConfig, given: frozenset[str]) -> None:
    """`Command.check_given` of `export`: refuse the options typed (`given`, also
    with their default value) that `conf.format` has no use for.

    Raises:
        DataError: the first such option, in one sentence.
    """
    for flag, (_, formats, why) in FORMAT_ONLY.items():
        if flag in given and conf.format not in formats:
            raise DataError(f"{flag} is for {why.format(conf.format)}")


def check_images(
    rec: pycolmap.Reconstruction, images: Path, sizes: bool = True
) -> None:
    """Every registered image of `rec` is a file in `images` that COLMAP reads at
    its camera's size (its undistorter skips a missing one with a log line,
    leaving a model and a scene_info.npz that name images that are not there,
    and aborts the whole process on one of another size); without `sizes`,
    only that the files are there (nerfstudio opens them itself).

    Raises:
        DataError: an image is missing, unreadable or of another size.
    """
    names = [rec.images[i].name for i in rec.reg_image_ids()]
    missing = sorted(n for n in names if not (images / n).is_file())
    if missing:
        raise DataError(
            f"{len(missing)} of the {len(names)} images of the model are not in "
            f"--images {images} (first: {missing[0]}); give the folder the model "
            "was made from"
        )
    for i in rec.reg_image_ids() if sizes else ():
        image, camera = rec.images[i], rec.cameras[rec.images[i].camera_id]
        bitmap = pycolmap.Bitmap.read(str(images / image.name), False)
        size = None if bitmap is None else (bitmap.width, bitmap.height)
        if size != (camera.width, camera.height):
            found = "cannot be read" if size is None else f"is {size[0]}x{size[1]}"
            raise DataError(
                f"image {images / image.name} {found} but its camera in the model "
                f"is {camera.width}x{camera.height}; give the images the model "
                "was made from"
            )


def check_text_names(rec: pycolmap.Reconstruction) -> None:
    """No image name of `rec` holds whitespace, where COLMAP's text reader cuts a
    name (`a b.jpg` is read back as `a`).

    Raises:
        DataError: a name does.
    """
    names = sorted(im.name for im in rec.images.values())
    spaced = [n for n in names if any(c.isspace() for c in n)]
    if spaced:
        raise DataError(
            f"{len(spaced)} image names hold spaces (first: {spaced[0]!r}), which "
            "COLMAP's text format cannot read back; use --format colmap-bin"
        )


def scene_info_of(rec: pycolmap.Reconstruction, conf: ExportConfig) -> dict:
    """LoFTR's scene-info dict of a model with PINHOLE cameras: its registered
    images (`images/<name>`, in name order), K as COLMAP's camera gives it (the
    principal point not shifted to pixel centres: LoFTR's and D2-Net's files and
    the staged ones hold COLMAP's K, and `eval-pose` and training read every file
    alike), world-to-camera poses, and every pair of images that see
    `conf.min_shared` 3D points or more together, whose overlap is the shared
    points over the fewer points of the two (a co-visibility score in [0, 1])."""
    images = sorted((im for im in rec.images.values() if im.has_pose), key=_name)
    index = {im.image_id: k for k, im in enumerate(images)}
    seen = np.zeros(len(images), np.int64)
    shared: Counter = Counter()
    for point in rec.points3D.values():
        ids = sorted({index[e.image_id] for e in point.track.elements})
        seen[ids] += 1
        shared.update(combinations(ids, 2))
    intrinsics, cams_from_world = [], []
    for im in images:
        K = rec.cameras[im.camera_id].calibration_matrix()
        T = np.eye(4)
        T[:3] = im.cam_from_world().matrix()
        intrinsics.append(K)
        cams_from_world.append(T)
    pairs = [
        (np.array([i, j]), float(n / max(1, min(seen[i], seen[j]))), np.zeros(4))
        for (i, j), n in sorted(shared.items())
        if n >= conf.min_shared
    ]
    return {
        "image_paths": _objects([f"images/{im.name}" for im in images]),
        "depth_paths": _objects([None] * len(images)),
        "intrinsics": _objects(intrinsics),
        "poses": _objects(cams_from_world),
        "pair_infos": pairs,
    }


def _name(image: pycolmap.Image) -> str:
    return image.name


def _objects(values: list) -> np.ndarray:
    """An object array of `values` (what LoFTR's files hold)."""
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


@dataclass(frozen=True)
class ExportJob:
    """What `oamatcher-sfm export` reads and writes."""

    model: Path  # a COLMAP model folder, or the output of `reconstruct`
    output: Path  # the folder to write
    images: Path | None = None  # the image folder (default: the run's)


def main(conf: ExportConfig, job: ExportJob) -> int:
    """Export the model of `job` and list what was written."""
    for path in export_model(job.model, job.output, conf, job.images):
        print(path)
    return 0
