"""COLMAP model folders: a model folder itself, or a `reconstruct` / `triangulate`
run output (`sparse/0` the largest model, `sparse/1`... the others, and the
`summary.json` that records the image folder).

Below `sfm/` and `eval/`, so that every command that reads a model (export,
localize, triangulate, pairs, the SfM accuracy) accepts the same folders.
"""

from __future__ import annotations

import json
from pathlib import Path

import pycolmap

from ..errors import DataError
from .h5 import check_space


def model_bytes(rec: pycolmap.Reconstruction) -> int:
    """About the bytes of `rec` in COLMAP's binary files and a PLY of its points:
    24 a keypoint, 8 a track element, 66 a point (51 in points3D.bin, 15 its PLY
    vertex), 256 an image, frame or camera (its name, pose, header)."""
    keypoints = sum(im.num_points2D() for im in rec.images.values())
    track = rec.compute_num_observations()
    others = rec.num_images() + rec.num_cameras() + rec.num_frames()
    return 24 * keypoints + 8 * track + 66 * rec.num_points3D() + 256 * others


def check_model_space(folder: Path, models: list) -> None:
    """Stop before writing `models` (binary, and a PLY of the first) into
    `folder` where its disk may not hold them (`io/h5.check_space`): COLMAP's
    writers say nothing of a full disk, and leave empty or cut files.

    Raises:
        DiskFullError: less is free than they take and 32 MiB.
    """
    check_space(Path(folder), sum(model_bytes(m) for m in models))


def is_model(path: Path, with_images: bool = False) -> bool:
    """Whether `path` holds a COLMAP model: cameras.bin or cameras.txt; with
    `with_images`, also the images file of the same format beside it (a search
    among other folders, which may hold cameras alone)."""
    if with_images:
        return any(
            (path / f"cameras.{ext}").is_file() and (path / f"images.{ext}").is_file()
            for ext in ("bin", "txt")
        )
    return (path / "cameras.bin").exists() or (path / "cameras.txt").exists()


def run_models(model: Path) -> list[Path]:
    """The model folders of a `reconstruct` output, `sparse/0` (the largest) first
    and the others by number; none for a model folder or anything else."""
    sparse = Path(model) / "sparse"
    if is_model(Path(model)) or not is_model(sparse / "0"):
        return []
    found = [p for p in sparse.iterdir() if p.name.isdigit() and is_model(p)]
    return sorted(found, key=lambda p: int(p.name))


def resolve_model(model: Path) -> tuple[Path, Path | None]:
    """A COLMAP model folder and, for a `reconstruct` or `triangulate` output, its
    image folder.

    Accepts a model folder (cameras.bin / .txt), or a run output with `sparse/0`
    and `summary.json` (whose `images_dir` is returned, as for a model folder
    `sparse/K` of a run); `run_models` lists the other models of a run.

    Raises:
        DataError: no model is found at `model`.
    """
    model = Path(model)
    if is_model(model):
        return model, _recorded_images(summary_of(model))
    if is_model(model / "sparse" / "0"):
        return model / "sparse" / "0", _recorded_images(summary_of(model))
    raise DataError(
        f"no COLMAP model in {model} (no cameras.bin/.txt there or in sparse/0); "
        "pass a model folder or the --output of `oamatcher-sfm reconstruct`"
    )


def summary_of(model: Path) -> Path:
    """The summary.json of the run that `model` is (or is a `sparse/K` of)."""
    if is_model(model) and model.parent.name == "sparse":
        return model.parent.parent / "summary.json"
    return model / "summary.json"


def _recorded_images(summary: Path) -> Path | None:
    """The `images_dir` a run's `summary` records; None without one."""
    try:
        return Path(json.loads(summary.read_text())["images_dir"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def read_model(model_dir: Path) -> pycolmap.Reconstruction:
    """The COLMAP model in `model_dir` (a folder `resolve_model` found). A model
    of poses only without its points3D file (COLMAP's known-poses recipe writes
    an empty one; people leave it out) is read as one with no point.

    Raises:
        DataError: pycolmap cannot read it (a truncated or corrupt file).
    """
    try:
        ext = _without_points(Path(model_dir))
        if ext is None:
            return pycolmap.Reconstruction(str(model_dir))
        return _read_poses_only(Path(model_dir), ext)
    # a corrupt file's counts and ids surface as any of these from pycolmap
    except (RuntimeError, ValueError, IndexError, MemoryError) as err:
        raise DataError(
            f"cannot read the COLMAP model in {model_dir} ({err}); repair it or "
            "export it again from COLMAP"
        ) from err


def _without_points(folder: Path) -> str | None:
    """The format (bin, txt) of the cameras and images files of `folder` when its
    points3D file of that format is not there, else None."""
    for ext in ("bin", "txt"):
        there = [(folder / f"{n}.{ext}").is_file() for n in MODEL_FILES]
        if there == [True, True, False]:
            return ext
    return None


MODEL_FILES = ("cameras", "images", "points3D")  # rigs and frames: optional
NO_POINTS = {"bin": (0).to_bytes(8, "little"), "txt": b""}  # an empty points3D


def _read_poses_only(folder: Path, ext: str) -> pycolmap.Reconstruction:
    """The model of `folder`, read from a copy with an empty points3D file."""
    import shutil
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        for name in ("cameras", "images", "rigs", "frames"):
            if (folder / f"{name}.{ext}").is_file():
                shutil.copyfile(folder / f"{name}.{ext}", Path(tmp) / f"{name}.{ext}")
        (Path(tmp) / f"points3D.{ext}").write_bytes(NO_POINTS[ext])
        model = pycolmap.Reconstruction(tmp)
    for image in model.images.values():  # keypoints of points the file held
        for idx in image.get_observation_point2D_idxs():
            image.reset_point3D_for_point2D(idx)
    return model
