"""The files around poses: model folders, query lists and hloc pose files.

Poses are written in hloc's format, `name qw qx qy qz tx ty tz` (cam_from_world);
query lists hold `name` or hloc's `name MODEL WIDTH HEIGHT PARAMS...` lines; names
are quoted as `io/lists.py` says.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import DataError
from ..io.lists import quote_name, read_lines, split_line, write_lines


def _is_model(path: Path) -> bool:
    return (path / "cameras.bin").exists() or (path / "cameras.txt").exists()


def run_models(model: Path) -> list[Path]:
    """The model folders of a `reconstruct` output, `sparse/0` (the largest) first
    and the others by number; none for a model folder or anything else."""
    sparse = Path(model) / "sparse"
    if _is_model(Path(model)) or not _is_model(sparse / "0"):
        return []
    found = [p for p in sparse.iterdir() if p.name.isdigit() and _is_model(p)]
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
    if _is_model(model):
        return model, _recorded_images(_summary_of(model))
    if _is_model(model / "sparse" / "0"):
        return model / "sparse" / "0", _recorded_images(_summary_of(model))
    raise DataError(
        f"no COLMAP model in {model} (no cameras.bin/.txt there or in sparse/0); "
        "pass a model folder or the --output of `oamatcher-sfm reconstruct`"
    )


def _summary_of(model: Path) -> Path:
    """The summary.json of the run that `model` is (or is a `sparse/K` of)."""
    if _is_model(model) and model.parent.name == "sparse":
        return model.parent.parent / "summary.json"
    return model / "summary.json"


def _recorded_images(summary: Path) -> Path | None:
    """The `images_dir` a run's `summary` records; None without one."""
    try:
        return Path(json.loads(summary.read_text())["images_dir"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def image_folder(model: Path, given: Path | None, recorded: Path | None) -> Path | None:
    """The image folder of the model `model`: `given` (--images), else the one its
    run recorded (`resolve_model`); None when neither is known.

    Raises:
        DataError: the folder is not there (a recorded relative path is read
            from where the command runs).
    """
    if given is not None:
        if not Path(given).is_dir():
            raise DataError(f"--images {given} is not a folder; pass the image folder")
        return Path(given)
    if recorded is not None and not recorded.is_dir():
        raise DataError(
            f"the image folder {recorded} that {_summary_of(Path(model))} "
            "records is not a folder from here (a relative path is read from where "
            "the command runs); pass --images"
        )
    return recorded


def read_model(model_dir: Path) -> pycolmap.Reconstruction:
    """The COLMAP model in `model_dir` (a folder `resolve_model` found).

    Raises:
        DataError: pycolmap cannot read it (a truncated or corrupt file).
    """
    try:
        return pycolmap.Reconstruction(str(model_dir))
    # a corrupt file's counts and ids surface as any of these from pycolmap
    except (RuntimeError, ValueError, IndexError, MemoryError) as err:
        raise DataError(
            f"cannot read the COLMAP model in {model_dir} ({err}); repair it or "
            "export it again from COLMAP"
        ) from err


def read_query_list(path: Path) -> tuple[list[str], dict[str, pycolmap.Camera]]:
    """Names, and cameras where given, from a query list.

    Lines are `name` or hloc's `name MODEL WIDTH HEIGHT PARAMS...`.

    Raises:
        DataError: the list is missing or not text, or a line has a camera that
            COLMAP does not accept.
    """
    names, cameras = [], {}
    for num, line in enumerate(read_lines(path, "query list"), 1):
        parts = split_line(line, path, num)
        if not parts:
            continue
        names.append(parts[0])
        if len(parts) == 1:
            continue
        try:
            model, w, h = parts[1], int(parts[2]), int(parts[3])
            if w < 1 or h < 1:
                raise ValueError("the width and height must be positive")
            camera = pycolmap.Camera.create_from_model_name(0, model, 1.0, w, h)
            camera.params = [float(p) for p in parts[4:]]
            if not camera.verify_params():
                raise ValueError("wrong number of parameters")
            focal = camera.params[camera.focal_length_idxs()]
            if not np.isfinite(camera.params).all() or (focal <= 0).any():
                raise ValueError("the parameters must be finite, the focal positive")
        except (IndexError, ValueError) as err:
            raise DataError(
                f"line {num} of {path}: `{line.strip()}` is not `name MODEL W H "
                f"PARAMS...` ({err})"
            ) from err
        cameras[parts[0]] = camera
    return names, cameras


def poses_text(poses: Mapping[str, pycolmap.Rigid3d]) -> str:
    """`name qw qx qy qz tx ty tz` per localized query (hloc's format)."""
    lines = []
    for name, pose in poses.items():
        quat = np.asarray(pose.rotation.quat, np.float64)
        x, y, z, w = quat / np.linalg.norm(quat)
        t = pose.translation
        lines.append(f"{quote_name(name)} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]}\n")
    return "".join(lines)


def write_poses(path: Path, poses: Mapping[str, pycolmap.Rigid3d]) -> Path:
    """`poses_text(poses)` written to `path` whole or not at all."""
    return write_lines(path, [poses_text(poses)])


def read_poses(path: Path) -> dict[str, pycolmap.Rigid3d]:
    """Read a poses file written by `write_poses` (or hloc).

    Raises:
        DataError: the file is missing or not text, or a line is not a pose.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"poses file {path} does not exist")
    poses = {}
    for num, line in enumerate(read_lines(path, "poses file"), 1):
        parts = split_line(line, path, num)
        if not parts:
            continue
        try:
            if len(parts) != 8:
                raise ValueError(f"{len(parts)} fields")
            values = np.array([float(v) for v in parts[1:]])
            if not np.isfinite(values).all():
                raise ValueError("a value is not finite")
            qw, qx, qy, qz, tx, ty, tz = values
            if np.linalg.norm(values[:4]) < 1e-12:
                raise ValueError("the quaternion is zero")
        except ValueError as err:
            raise DataError(
                f"line {num} of {path} is not `name qw qx qy qz tx ty tz` ({err})"
            ) from err
        quat = np.array([qx, qy, qz, qw])
        rot = pycolmap.Rotation3d(quat / np.linalg.norm(quat))
        poses[parts[0]] = pycolmap.Rigid3d(rot, np.array([tx, ty, tz]))
    return poses
